//! Output through the VR-Folding writer ([`crate::data::vrfolding::Writer`]), so one reader serves real and
//! synthetic data.

use std::path::Path;

use crate::data::vrfolding::{sample_key, Frame, Mesh, SampleAttrs, Writer};
use crate::data::{Category, WindingVolume};
use crate::synth::garment::canonical_box;
use crate::synth::SynthVideo;
use crate::Result;

/// Creates a category root at `root` whose `summary/cloth_canonical_aabb_union` is the category's constant box.
pub fn open_writer(root: &Path, category: Category) -> Result<Writer> {
    Writer::create(root, canonical_box(category))
}

/// The VR-Folding frames of `video`. Keys are `<instance>_<Cat>_<video>_<frame>` with consecutive frame ids;
/// `scale` is 1 (synthetic garments are in metres); no hand poses are stored (there are no VR hands).
pub fn to_frames(video: &SynthVideo) -> Vec<Frame> {
    let g = &video.garment;
    video
        .frames
        .iter()
        .map(|f| {
            let key = sample_key(video.instance, g.category, video.video, f.index as u32);
            Frame {
                attrs: SampleAttrs::new(&key, video.video, video.instance, &g.name, 1.0),
                key,
                points: f.cloud.points.clone(),
                nocs: f.cloud.nocs.clone(),
                rgb: f.cloud.rgb.clone(),
                cls: f.cloud.cls.clone(),
                sizes: f.cloud.sizes.clone(),
                mesh: Mesh {
                    verts: f.sim.verts.clone(),
                    nocs_verts: g.nocs.clone(),
                    faces: g.faces.clone(),
                },
                left_grip: f.sim.grips[0].clone(),
                right_grip: f.sim.grips[1].clone(),
                hand_pose: None,
            }
        })
        .collect()
}

/// Writes `videos` into a new category root at `root` (summary included) — a whole generated data set.
pub fn write_root(root: &Path, category: Category, videos: &[SynthVideo]) -> Result<()> {
    let mut w = open_writer(root, category)?;
    for v in videos {
        write_video(&mut w, v)?;
    }
    w.finish()?;
    Ok(())
}

/// Resolution of the winding-number volume written per instance (GarmentNets' target; the original's is 128³,
/// 64³ keeps a generated root small and matches the `tiny()` decoding grid).
pub const WINDING_VOLUME_RES: usize = 64;

/// Writes every frame of `video`, and its instance's winding-number volume
/// (`instances/<id>/volume/nocs_winding_number_field/64`) unless the root already has it.
pub fn write_video(w: &mut Writer, video: &SynthVideo) -> Result<()> {
    let frames = to_frames(video);
    for f in &frames {
        w.write_frame(f)?;
    }
    if let Some(f) = frames.first() {
        let instance = crate::data::vrfolding::parse_sample_key(&f.key)?
            .instance
            .to_string();
        if !w.has_winding_volume(&instance) {
            let v =
                WindingVolume::from_mesh(&f.mesh.nocs_verts, &f.mesh.faces, WINDING_VOLUME_RES)?;
            w.write_winding_volume(&instance, &v)?;
        }
    }
    Ok(())
}

/// Writes `video` as a depth folder ([`crate::data::depth_folder`]) into the new folder `dir`: per frame and
/// camera a 16-bit millimetre depth image, the colour image and the garment mask, NOCS images for the first
/// frame, `cameras.json` and the canonical NOCS mesh — what a live RGB-D rig with a garment segmenter would
/// record. Rendered afresh from the simulation (every pixel, without depth noise).
pub fn write_depth_folder(
    dir: &Path,
    cfg: &crate::synth::GenConfig,
    video: &SynthVideo,
) -> Result<()> {
    use crate::data::depth_folder::{
        image_path, DepthCamera, DepthFolderMeta, DEPTH_FOLDER_FORMAT,
    };
    use crate::geom::depth::{CameraPose, Pinhole};
    use crate::Error;
    const DEPTH_SCALE: f32 = 0.001;
    for kind in ["depth", "color", "mask", "nocs"] {
        let d = dir.join(kind);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    let save = |img: image::DynamicImage, path: &Path| {
        img.save(path)
            .map_err(|e| Error::invalid(format!("writing {}: {e}", path.display())))
    };
    for (i, frame) in video.frames.iter().enumerate() {
        for (k, cam) in video.cameras.iter().enumerate() {
            let view = crate::synth::render_view(
                cfg,
                cam,
                &video.garment,
                &frame.sim.verts,
                video.colour_jitter,
            )?;
            let (w, h) = (view.width as u32, view.height as u32);
            // Millimetres; beyond 65.535 m (never, for these rigs) no reading.
            let depth: Vec<u16> = view
                .depth
                .iter()
                .map(|&d| {
                    let mm = (d / DEPTH_SCALE).round();
                    if (1.0..=65535.0).contains(&mm) {
                        mm as u16
                    } else {
                        0
                    }
                })
                .collect();
            let depth = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, depth)
                .ok_or_else(|| Error::invalid("depth image size"))?;
            save(depth.into(), &image_path(dir, "depth", i, k))?;
            let rgb: Vec<u8> = view.rgb.iter().flatten().copied().collect();
            let rgb = image::RgbImage::from_raw(w, h, rgb)
                .ok_or_else(|| Error::invalid("colour image size"))?;
            save(rgb.into(), &image_path(dir, "color", i, k))?;
            let mask: Vec<u8> = view
                .cls
                .iter()
                .map(|&c| if c == 0 { 255 } else { 0 })
                .collect();
            let mask = image::GrayImage::from_raw(w, h, mask)
                .ok_or_else(|| Error::invalid("mask image size"))?;
            save(mask.into(), &image_path(dir, "mask", i, k))?;
            if i == 0 {
                let nocs: Vec<u16> = view
                    .nocs
                    .iter()
                    .flatten()
                    .map(|&n| (n.clamp(0.0, 1.0) * 65535.0).round() as u16)
                    .collect();
                let nocs = image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(w, h, nocs)
                    .ok_or_else(|| Error::invalid("NOCS image size"))?;
                save(nocs.into(), &image_path(dir, "nocs", i, k))?;
            }
        }
    }
    let g = &video.garment;
    crate::geom::io::write_ply_ascii(
        &dir.join("canonical_nocs.ply"),
        &crate::geom::TriMesh {
            verts: g.nocs.clone(),
            faces: g.faces.clone(),
        },
    )?;
    let meta = DepthFolderMeta {
        format: DEPTH_FOLDER_FORMAT.into(),
        category: g.category.slug().into(),
        fps: cfg.fps,
        frames: video.frames.len(),
        depth_scale: DEPTH_SCALE,
        cameras: video
            .cameras
            .iter()
            .map(|c| DepthCamera {
                width: c.intr.width,
                height: c.intr.height,
                intrinsics: Pinhole {
                    fx: c.intr.fx,
                    fy: c.intr.fy,
                    cx: c.intr.cx,
                    cy: c.intr.cy,
                },
                pose: CameraPose {
                    rot: c.rot,
                    eye: c.eye,
                },
            })
            .collect(),
    };
    let path = dir.join("cameras.json");
    let json = serde_json::to_string_pretty(&meta)
        .map_err(|e| Error::invalid(format!("cameras.json: {e}")))?;
    std::fs::write(&path, json + "\n").map_err(|e| Error::io(&path, e))?;
    Ok(())
}
