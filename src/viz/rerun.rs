//! A tracked video as a [Rerun](https://rerun.io) recording (feature `rerun`; `track --rerun out.rrd`), opened with
//! the Rerun viewer (`rerun out.rrd`). Per frame, on the `frame` timeline (the step index; the sample key is logged
//! as text):
//!
//! | entity | what |
//! | --- | --- |
//! | `world/observed` | the observed points, coloured by their predicted NOCS |
//! | `world/predicted` | the predicted complete garment (the mesh queries), coloured by their NOCS |
//! | `world/ground_truth/queries` | the queries' ground-truth positions, same colours |
//! | `world/ground_truth/mesh` | the ground-truth mesh (when the dataset is given) |
//! | `world/plane/normal`, `world/plane/gt_normal` | GaPT-DAR's projection-plane normal and the GT plane's, from the observed centroid |
//! | `world/surface` | GarmentNets' reconstructed surface, coloured by NOCS |
//! | `metrics/D_corr_cm`, `metrics/D_chamf_cm`, `metrics/D_nocs_cm`, `metrics/plane_angle_deg` | the frame's errors |

use rerun::RecordingStream;

use crate::data::Dataset;
use crate::track::TrackRun;
use crate::{Error, Result};

fn colours(nocs: &[[f32; 3]]) -> Vec<rerun::Color> {
    nocs.iter()
        .map(|&n| {
            let [r, g, b] = super::nocs_color(n);
            rerun::Color::from_rgb(r, g, b)
        })
        .collect()
}

/// A triangle mesh coloured by its vertices' NOCS.
fn mesh(verts: &[[f32; 3]], faces: &[[u32; 3]], nocs: &[[f32; 3]]) -> rerun::Mesh3D {
    rerun::Mesh3D::new(verts.iter().copied())
        .with_triangle_indices(faces.iter().map(|f| rerun::TriangleIndices(f.into())))
        .with_vertex_colors(colours(nocs))
}

fn err(e: impl std::fmt::Display) -> Error {
    Error::Plot(format!("rerun: {e}"))
}

/// Logs every kept frame of `run` into `rec`; with `ds` (the dataset the run tracked) also each frame's GT mesh.
pub fn log_run(rec: &RecordingStream, run: &TrackRun, ds: Option<&Dataset>) -> Result<()> {
    rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Y_UP())
        .map_err(err)?;
    for (step, (frame, record)) in run.frames.iter().zip(&run.records).enumerate() {
        rec.set_time_sequence("frame", step as i64);
        let pred = &frame.prediction;
        rec.log(
            "key",
            &rerun::TextLog::new(format!("{} ({})", record.key, run.model)),
        )
        .map_err(err)?;
        rec.log(
            "world/observed",
            &rerun::Points3D::new(frame.input.points.iter().copied())
                .with_colors(colours(&pred.nocs))
                .with_radii([0.002]),
        )
        .map_err(err)?;
        let query_colours = colours(&frame.mesh_nocs);
        rec.log(
            "world/predicted",
            &rerun::Points3D::new(pred.mesh_points.iter().copied())
                .with_colors(query_colours.clone())
                .with_radii([0.002]),
        )
        .map_err(err)?;
        rec.log(
            "world/ground_truth/queries",
            &rerun::Points3D::new(frame.gt_mesh_points.iter().copied())
                .with_colors(query_colours)
                .with_radii([0.002]),
        )
        .map_err(err)?;
        if let Some(ds) = ds {
            let i = ds.index_of(&record.key).ok_or_else(|| {
                Error::invalid(format!("frame {} is not in the dataset given", record.key))
            })?;
            let gt = ds.read_frame(i)?;
            rec.log(
                "world/ground_truth/mesh",
                &mesh(&gt.mesh.verts, &gt.mesh.faces, &gt.mesh.nocs_verts),
            )
            .map_err(err)?;
        }
        if let Some(view) = &pred.plane_view {
            let n = frame.input.points.len().max(1) as f32;
            let centre =
                [0, 1, 2].map(|k| frame.input.points.iter().map(|p| p[k]).sum::<f32>() / n);
            let arrow = |v: [f32; 3]| v.map(|c| 0.2 * c);
            rec.log(
                "world/plane/normal",
                &rerun::Arrows3D::from_vectors([arrow(view.normal)])
                    .with_origins([centre])
                    .with_colors([rerun::Color::from_rgb(0, 0, 0)]),
            )
            .map_err(err)?;
            if let Some(gt) = frame.gt_plane_normal {
                rec.log(
                    "world/plane/gt_normal",
                    &rerun::Arrows3D::from_vectors([arrow(gt)])
                        .with_origins([centre])
                        .with_colors([rerun::Color::from_rgb(0, 160, 0)]),
                )
                .map_err(err)?;
            }
        }
        if let Some(s) = &pred.surface {
            rec.log("world/surface", &mesh(&s.verts, &s.faces, &s.nocs))
                .map_err(err)?;
        }
        let scalar = |name: &str, v: f64| {
            rec.log(format!("metrics/{name}"), &rerun::Scalars::single(v))
                .map_err(err)
        };
        scalar("D_corr_cm", 100.0 * record.d_corr)?;
        scalar("D_chamf_cm", 100.0 * record.d_chamf)?;
        scalar("D_nocs_cm", 100.0 * record.d_nocs)?;
        if let Some(a) = record.plane_angle_deg {
            scalar("plane_angle_deg", a)?;
        }
    }
    Ok(())
}

/// Writes `run` as a recording file at `path` (`.rrd`), flushed and closed when this returns.
pub fn save_run(path: &std::path::Path, run: &TrackRun, ds: Option<&Dataset>) -> Result<()> {
    let rec = rerun::RecordingStreamBuilder::new("gaptdar")
        .save(path)
        .map_err(|e| Error::Plot(format!("rerun: writing {}: {e}", path.display())))?;
    log_run(&rec, run, ds)?;
    rec.flush_blocking()
        .map_err(|e| Error::Plot(format!("rerun: writing {}: {e}", path.display())))?;
    Ok(())
}
