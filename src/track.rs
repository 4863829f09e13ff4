//! The model-independent tracking loop: GarmentTracking's `predict_tracking_gt.py` / `predict_tracking_noise.py`
//! protocol behind one trait that every model of the zoo implements.
//!
//! Per video (tracking resets at a video's start and continues across its grip intervals):
//! 1. the frames inside grip intervals are kept (optionally subsampled by a frame-keep ratio, keeping the first
//!    and last, for the robustness study);
//! 2. each frame's garment points are presampled, voxel-downsampled and sampled to a fixed count ([`sample_frame`]);
//! 3. the first frame is the initialisation: its points carry their GT NOCS (noised at the chosen level), and the
//!    canonical mesh is sampled to M surface queries (their NOCS mesh-scale-noised at that level);
//! 4. each step k → k+1 hands the tracker an [`Observation`] and takes its [`Prediction`]: NOCS for frame k+1's
//!    points and a task-space position for every mesh query. The predicted NOCS become the next step's previous
//!    NOCS; for the first `max_refine_mesh_step` steps the refined mesh NOCS replace the queries;
//! 5. each step is scored against GT by [`GtCorrespondence`].
//!
//! ```no_run
//! use gaptdar::data::Dataset;
//! use gaptdar::track::{track_video, NearestNeighborTracker, TrackOptions};
//! let ds = Dataset::open("data/shirt-folding.zarr/Tshirt")?;
//! let mut tracker = NearestNeighborTracker;
//! let run = track_video(&ds, &ds.videos()[0], &mut tracker, &TrackOptions::default())?;
//! println!("{:?}", run.report().summary);
//! # Ok::<(), gaptdar::Error>(())
//! ```

use crate::data::sample::{keep_frames, sample_indices, voxel_unique, NocsNoise, SurfaceSamples};
use crate::data::{Dataset, Frame, Video};
use crate::geom::knn::{check_points, propagate, NearestNeighbors};
use crate::metrics::{FrameRecord, Report};
use crate::train::PairSizes;
use crate::{Error, Result};
use std::time::Instant;

/// What a tracker may see at step k → k+1.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Step number, from 0 (the first step after the initial frame).
    pub step: usize,
    /// Frame k+1's sampled points, task space, metres.
    pub points: &'a [[f32; 3]],
    /// Their colours in \[0,1\].
    pub rgb: &'a [[f32; 3]],
    /// Frame k's sampled points.
    pub prev_points: &'a [[f32; 3]],
    pub prev_rgb: &'a [[f32; 3]],
    /// Frame k's NOCS: GT (possibly noised) on the first step, the tracker's own predictions after.
    pub prev_nocs: &'a [[f32; 3]],
    /// The canonical NOCS of the M tracked mesh queries.
    pub mesh_nocs: &'a [[f32; 3]],
    /// Whether this step's refined mesh NOCS will be carried forward.
    pub refine_mesh: bool,
}

impl Observation<'_> {
    /// Fails with a typed error on empty, mismatched or non-finite input.
    pub fn validate(&self) -> Result<()> {
        check_points(self.points, "observation points")?;
        check_points(self.prev_points, "previous points")?;
        check_points(self.prev_nocs, "previous NOCS")?;
        check_points(self.mesh_nocs, "mesh NOCS queries")?;
        if self.rgb.len() != self.points.len() || self.prev_rgb.len() != self.prev_points.len() {
            return Err(Error::invalid(
                "observation: colours and points differ in length",
            ));
        }
        if self.prev_nocs.len() != self.prev_points.len() {
            return Err(Error::invalid(format!(
                "observation: {} previous NOCS for {} previous points",
                self.prev_nocs.len(),
                self.prev_points.len()
            )));
        }
        Ok(())
    }
}

/// What a tracker returns for one step.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Prediction {
    /// NOCS of each of the observation's `points`.
    pub nocs: Vec<[f32; 3]>,
    /// Task-space position of each mesh query.
    pub mesh_points: Vec<[f32; 3]>,
    /// Refined NOCS of the mesh queries, where the model refines them.
    pub refined_mesh_nocs: Option<Vec<[f32; 3]>>,
    /// The NOCS of the same points to carry to the next step (its [`Observation::prev_nocs`]) where they differ
    /// from the reported `nocs` (the fusion models with `FusionConfig::report_decode_window` set report the
    /// expectation of their NOCS distribution and carry its sharp mode); `None` = carry `nocs`.
    pub carried_nocs: Option<Vec<[f32; 3]>>,
    /// The 2D plane view, for models that deform in a plane (GaPT-DAR).
    pub plane_view: Option<PlaneView>,
    /// The reconstructed complete surface, for models that build one (GarmentNets' marching-cubes mesh), when
    /// [`PoseTracker::set_surface_extraction`] asked for it.
    pub surface: Option<Surface>,
}

/// A reconstructed garment surface: a task-space triangle mesh whose every vertex carries its NOCS.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Surface {
    /// Task-space mesh (metres).
    pub mesh: crate::geom::TriMesh,
    /// NOCS of each vertex.
    pub nocs: Vec<[f32; 3]>,
}

/// GaPT-DAR's projection plane for one frame, in normalised observed-plane coordinates (≈ [−1, 1]²): the
/// observed points, the mesh queries before the TPS (their mesh-plane projection) and after it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlaneView {
    pub observed: Vec<[f32; 2]>,
    pub mesh_before: Vec<[f32; 2]>,
    pub mesh_after: Vec<[f32; 2]>,
}

/// A garment pose tracker: every model of the zoo implements this, and `track`, `eval` and the examples use
/// nothing else.
pub trait PoseTracker {
    /// A short name for reports (`garmenttracking`, `gaptdar`, ...).
    fn name(&self) -> &str;
    /// One step k → k+1.
    fn step(&mut self, obs: &Observation) -> Result<Prediction>;
    /// The per-frame sizes the tracker needs (points, queries, voxel), where it has fixed ones.
    fn sizes(&self) -> Option<PairSizes> {
        None
    }
    /// Asks models that can reconstruct a complete surface to return it in [`Prediction::surface`] (off by
    /// default: it costs time). Models without one ignore it.
    fn set_surface_extraction(&mut self, _on: bool) {}
}

/// How a step's predicted query positions are scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GtCorrespondence {
    /// GarmentTracking's protocol (the papers' numbers): each tracked query NOCS is matched to the nearest of M
    /// fresh GT NOCS surface samples of the new frame, and that sample's task-space position is the target.
    NearestNocs,
    /// The same surface sample (face, barycentric) placed on the new frame's mesh: exact correspondences,
    /// available because VR-Folding's topology is fixed per instance.
    Exact,
}

/// Options of the tracking loop.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrackOptions {
    /// Garment points drawn per frame before voxel downsampling (GarmentTracking: 8000).
    pub num_presample: usize,
    /// Points per frame after voxel downsampling (paper: 4000).
    pub num_points: usize,
    /// Voxel edge of the downsampling, metres (GarmentTracking: 2.5 mm).
    pub voxel_size: f32,
    /// Mesh surface queries (paper: 6000).
    pub num_mesh_queries: usize,
    /// First-frame noise level 0–3 (GaPT-DAR Table 3).
    pub noise_level: u32,
    /// Fraction of frames kept (1, 1/2, 1/4, 1/6, 1/8 in the robustness study).
    pub frame_keep: f64,
    /// Steps during which refined mesh NOCS are carried (0 for GT init; 1 folding / 15 flattening with noise).
    pub max_refine_mesh_step: usize,
    pub gt: GtCorrespondence,
    /// Track only frames inside grip intervals, as GarmentTracking's evaluation does.
    pub grip_intervals_only: bool,
    pub seed: u64,
}

impl TrackOptions {
    /// These options with a tracker's per-frame sizes (points, queries, voxel, presample).
    pub fn with_sizes(self, sizes: PairSizes) -> Self {
        TrackOptions {
            num_presample: sizes.num_presample,
            num_points: sizes.num_points,
            num_mesh_queries: sizes.num_mesh_queries,
            voxel_size: sizes.voxel_size,
            ..self
        }
    }
}

impl Default for TrackOptions {
    fn default() -> Self {
        TrackOptions {
            num_presample: 8000,
            num_points: 4000,
            voxel_size: 0.0025,
            num_mesh_queries: 6000,
            noise_level: 0,
            frame_keep: 1.0,
            max_refine_mesh_step: 0,
            gt: GtCorrespondence::NearestNocs,
            grip_intervals_only: true,
            seed: 0,
        }
    }
}

/// One frame's model input: sampled garment points with colours and their GT NOCS.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledFrame {
    pub key: String,
    pub points: Vec<[f32; 3]>,
    pub rgb: Vec<[f32; 3]>,
    pub gt_nocs: Vec<[f32; 3]>,
}

/// GarmentTracking's per-frame input pipeline: garment points (cls 0) → `presample` of them at random → one
/// per `voxel` cell → `count` at random (seeded). Where fewer than `count` cells are occupied, points repeat
/// (GarmentTracking asserts instead; small synthetic frames need the padding).
pub fn sample_frame(
    frame: &Frame,
    presample: usize,
    voxel: f32,
    count: usize,
    seed: u64,
) -> Result<SampledFrame> {
    let fg = frame.foreground();
    if fg.is_empty() {
        return Err(Error::invalid(format!(
            "frame {}: no garment points (cls 0)",
            frame.key
        )));
    }
    let all: Vec<[f32; 3]> = fg.iter().map(|&i| frame.points[i]).collect();
    check_points(&all, &format!("frame {} points", frame.key))?;
    let pre: Vec<usize> = sample_indices(fg.len(), presample.min(fg.len()), seed)
        .into_iter()
        .map(|j| fg[j])
        .collect();
    let pts: Vec<[f32; 3]> = pre.iter().map(|&i| frame.points[i]).collect();
    let keep = voxel_unique(&pts, voxel)?;
    let pick = sample_indices(keep.len(), count, seed.wrapping_add(1));
    let idx: Vec<usize> = pick.iter().map(|&j| pre[keep[j]]).collect();
    Ok(SampledFrame {
        key: frame.key.clone(),
        points: idx.iter().map(|&i| frame.points[i]).collect(),
        rgb: idx
            .iter()
            .map(|&i| frame.rgb[i].map(|c| f32::from(c) / 255.0))
            .collect(),
        gt_nocs: idx.iter().map(|&i| frame.nocs[i]).collect(),
    })
}

/// What one step produced, kept for pictures and PLY export.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackedFrame {
    pub input: SampledFrame,
    pub prediction: Prediction,
    /// The mesh query NOCS used this step.
    pub mesh_nocs: Vec<[f32; 3]>,
    /// GT task-space positions of the queries (by [`TrackOptions::gt`]).
    pub gt_mesh_points: Vec<[f32; 3]>,
    /// Seconds the tracker's `step` took.
    pub seconds: f64,
}

/// The result of tracking one video.
#[derive(Debug, Clone)]
pub struct TrackRun {
    pub model: String,
    pub video_id: String,
    pub gt: GtCorrespondence,
    /// The initial frame.
    pub first: SampledFrame,
    pub frames: Vec<TrackedFrame>,
    pub records: Vec<FrameRecord>,
}

impl TrackRun {
    /// Metrics over this run's frames.
    pub fn report(&self) -> Report {
        Report::new(self.records.clone())
    }

    /// Steps per second of the tracker alone (sampling and scoring excluded).
    pub fn fps(&self) -> f64 {
        let s: f64 = self.frames.iter().map(|f| f.seconds).sum();
        if s > 0.0 {
            self.frames.len() as f64 / s
        } else {
            f64::NAN
        }
    }
}

/// The frames of `video` the loop visits: inside grip intervals (if asked), then frame-keep subsampled.
pub fn tracked_frames(ds: &Dataset, video: &Video, opts: &TrackOptions) -> Result<Vec<usize>> {
    let mut frames: Vec<usize> = video.frames.clone().collect();
    if opts.grip_intervals_only {
        let ids = ds.grip_interval_ids()?;
        frames.retain(|&i| ids[i] >= 0);
    }
    let seed = opts.seed ^ video_seed(&video.video_id);
    let keep = keep_frames(frames.len(), opts.frame_keep, seed)?;
    Ok(keep.into_iter().map(|p| frames[p]).collect())
}

fn video_seed(video_id: &str) -> u64 {
    // Like GarmentTracking's `seed = video_id` for val/test sampling; non-numeric ids hash their bytes.
    video_id.parse::<u64>().unwrap_or_else(|_| {
        video_id.bytes().fold(1469598103934665603u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(1099511628211)
        })
    })
}

fn check_prediction(model: &str, p: &Prediction, obs: &Observation) -> Result<()> {
    let bad = |what: String| Err(Error::invalid(format!("{model}: {what}")));
    if p.nocs.len() != obs.points.len() {
        return bad(format!(
            "predicted {} NOCS for {} points",
            p.nocs.len(),
            obs.points.len()
        ));
    }
    if p.mesh_points.len() != obs.mesh_nocs.len() {
        return bad(format!(
            "predicted {} positions for {} mesh queries",
            p.mesh_points.len(),
            obs.mesh_nocs.len()
        ));
    }
    if let Some(c) = &p.carried_nocs {
        if c.len() != obs.points.len() {
            return bad(format!(
                "carried {} NOCS for {} points",
                c.len(),
                obs.points.len()
            ));
        }
    }
    if let Some(r) = &p.refined_mesh_nocs {
        if r.len() != obs.mesh_nocs.len() {
            return bad(format!(
                "refined {} of {} mesh queries",
                r.len(),
                obs.mesh_nocs.len()
            ));
        }
    }
    Ok(())
}

/// Tracks one video with `tracker`.
pub fn track_video(
    ds: &Dataset,
    video: &Video,
    tracker: &mut dyn PoseTracker,
    opts: &TrackOptions,
) -> Result<TrackRun> {
    let frames = tracked_frames(ds, video, opts)?;
    if frames.len() < 2 {
        return Err(Error::invalid(format!(
            "video {}: {} trackable frame(s); tracking needs at least 2",
            video.video_id,
            frames.len()
        )));
    }
    let vseed = opts.seed ^ video_seed(&video.video_id);
    let noise = NocsNoise::level(opts.noise_level)?;
    let aabb = ds.canonical_aabb();
    let model = tracker.name().to_string();

    // The initial frame: GT point NOCS (noised), canonical surface queries (scale-noised).
    let f0 = ds.read_frame(frames[0])?;
    let first = sample_frame(
        &f0,
        opts.num_presample,
        opts.voxel_size,
        opts.num_points,
        vseed,
    )?;
    let queries = SurfaceSamples::new(
        &f0.mesh.nocs_verts,
        &f0.mesh.faces,
        opts.num_mesh_queries,
        vseed,
    )?;
    let mut mesh_nocs = noise.apply_mesh(&queries.eval(&f0.mesh.nocs_verts), vseed);
    let mut prev = first.clone();
    let mut prev_nocs = noise.apply_points(&first.gt_nocs, vseed.wrapping_add(1));

    let mut out = Vec::with_capacity(frames.len() - 1);
    let mut records = Vec::with_capacity(frames.len() - 1);
    for (step, &fi) in frames.iter().enumerate().skip(1).map(|(s, f)| (s - 1, f)) {
        let frame = ds.read_frame(fi)?;
        let fseed = vseed.wrapping_add(fi as u64 * 7919);
        let cur = sample_frame(
            &frame,
            opts.num_presample,
            opts.voxel_size,
            opts.num_points,
            fseed,
        )?;
        let refine_mesh = step < opts.max_refine_mesh_step;
        let obs = Observation {
            step,
            points: &cur.points,
            rgb: &cur.rgb,
            prev_points: &prev.points,
            prev_rgb: &prev.rgb,
            prev_nocs: &prev_nocs,
            mesh_nocs: &mesh_nocs,
            refine_mesh,
        };
        obs.validate()?;
        let t = Instant::now();
        let pred = tracker.step(&obs)?;
        let seconds = t.elapsed().as_secs_f64();
        check_prediction(&model, &pred, &obs)?;
        // The queries this step tracked: refined where the model refines, else the carried ones.
        let tracked_nocs = pred
            .refined_mesh_nocs
            .clone()
            .unwrap_or_else(|| mesh_nocs.clone());
        let gt_mesh_points = match opts.gt {
            GtCorrespondence::Exact => queries.eval(&frame.mesh.verts),
            GtCorrespondence::NearestNocs => {
                let fresh = SurfaceSamples::new(
                    &frame.mesh.nocs_verts,
                    &frame.mesh.faces,
                    opts.num_mesh_queries,
                    fseed,
                )?;
                let nn = NearestNeighbors::new(&fresh.eval(&frame.mesh.nocs_verts))?;
                let sim = fresh.eval(&frame.mesh.verts);
                tracked_nocs
                    .iter()
                    .map(|q| {
                        if q.iter().all(|x| x.is_finite()) {
                            sim[nn.nearest(*q).0]
                        } else {
                            [f32::NAN; 3]
                        }
                    })
                    .collect()
            }
        };
        let mut record = FrameRecord::compute(
            &cur.key,
            &pred.nocs,
            &cur.gt_nocs,
            &pred.mesh_points,
            &gt_mesh_points,
            &aabb,
        )?;
        if let Some(s) = &pred.surface {
            record.surface_chamf = Some(surface_chamfer(&s.mesh, &frame.mesh, fseed)?);
        }
        records.push(record);
        if refine_mesh {
            mesh_nocs = tracked_nocs.clone();
        }
        prev_nocs = pred
            .carried_nocs
            .clone()
            .unwrap_or_else(|| pred.nocs.clone());
        out.push(TrackedFrame {
            input: cur.clone(),
            prediction: pred,
            mesh_nocs: tracked_nocs,
            gt_mesh_points,
            seconds,
        });
        prev = cur;
    }
    Ok(TrackRun {
        model,
        video_id: video.video_id.clone(),
        gt: opts.gt,
        first,
        frames: out,
        records,
    })
}

/// Chamfer distance (metres, symmetric, as D_chamf) between a reconstructed task-space surface and the frame's
/// GT mesh, each sampled at 10 000 area-weighted points (GarmentNets' `chamfer_symmetrical_sim_no_hole`); NaN
/// for an empty surface.
pub fn surface_chamfer(
    surface: &crate::geom::TriMesh,
    gt: &crate::data::Mesh,
    seed: u64,
) -> Result<f64> {
    const SAMPLES: usize = 10_000;
    if surface.faces.is_empty() {
        return Ok(f64::NAN);
    }
    let pred =
        SurfaceSamples::new(&surface.verts, &surface.faces, SAMPLES, seed)?.eval(&surface.verts);
    let truth =
        SurfaceSamples::new(&gt.verts, &gt.faces, SAMPLES, seed.wrapping_add(1))?.eval(&gt.verts);
    crate::metrics::d_chamfer(&pred, &truth)
}

/// A non-learned baseline: nearest-neighbour propagation. Each new point takes the NOCS of its nearest previous
/// point (in task space); each mesh query is placed at the new point whose NOCS is nearest to the query's. It
/// tracks small motions, drifts on large ones, and cannot place parts of the garment it does not see — the
/// floor that learned trackers must beat, and a model-free way to exercise the loop.
#[derive(Debug, Clone, Copy, Default)]
pub struct NearestNeighborTracker;

impl PoseTracker for NearestNeighborTracker {
    fn name(&self) -> &str {
        "nn-propagation"
    }

    fn step(&mut self, obs: &Observation) -> Result<Prediction> {
        let nocs = propagate(obs.prev_points, obs.prev_nocs, obs.points)?;
        let canonical = NearestNeighbors::new(&nocs)?;
        let mesh_points = obs
            .mesh_nocs
            .iter()
            .map(|q| obs.points[canonical.nearest(*q).0])
            .collect();
        Ok(Prediction {
            nocs,
            mesh_points,
            refined_mesh_nocs: None,
            carried_nocs: None,
            plane_view: None,
            surface: None,
        })
    }
}
