//! The model-independent tracking loop: GarmentTracking's `predict_tracking_gt.py` / `predict_tracking_noise.py`
//! protocol behind one trait that every model of the zoo implements.
//!
//! Per video (tracking resets at a video's start and continues across its grip intervals):
//! 1. the frames inside grip intervals are kept (optionally subsampled by a frame-keep ratio, keeping the first
//!    and last, for the robustness study);
//! 2. each frame's garment points are presampled, voxel-downsampled and sampled to a fixed count
//!    ([`sample_frame`]);
//! 3. the first frame is the initialisation: its points carry their GT NOCS (noised at the chosen level), and the
//!    canonical mesh is sampled to M surface queries (their NOCS mesh-scale-noised at that level);
//! 4. each step k → k+1 hands the tracker an [`Observation`] and takes its [`Prediction`]: NOCS for frame k+1's
//!    points and a task-space position for every mesh query. The predicted NOCS become the next step's previous
//!    NOCS; for the first `max_refine_mesh_step` steps the refined mesh NOCS replace the queries;
//! 5. each step is scored against GT by [`GtCorrespondence`].
//!
//! ```no_run
//! use gaptdar::data::Dataset;
//! use gaptdar::models::NearestNeighborTracker;
//! use gaptdar::track::{track_video, TrackOptions};
//! let ds = Dataset::open("data/shirt-folding.zarr/Tshirt")?;
//! let mut tracker = NearestNeighborTracker;
//! let run = track_video(&ds, &ds.videos()[0], &mut tracker, &TrackOptions::default())?;
//! println!("{:?}", run.report().summary);
//! # Ok::<(), gaptdar::Error>(())
//! ```

use crate::contracts::{
    Observation, PairSizes, PoseTracker, Prediction, MAX_PER_FRAME, NUM_PRESAMPLE,
};
use crate::data::sample::{keep_frames, sample_frame, NocsNoise, SampledFrame, SurfaceSamples};
use crate::data::{Dataset, Frame, Video};
use crate::geom::gt_plane::{gt_plane, GtPlaneOptions};
use crate::geom::knn::NearestNeighbors;
use crate::geom::TriMesh;
use crate::metrics::{plane_angle_deg, surface_chamfer, FrameRecord, Report};
use crate::{Error, Result};
use std::time::Instant;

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
    /// How predicted query positions are scored.
    pub gt: GtCorrespondence,
    /// Track only frames inside grip intervals, as GarmentTracking's evaluation does.
    pub grip_intervals_only: bool,
    /// Seed of the sampling, the noise and the frame-keep choice (mixed with each video's id).
    pub seed: u64,
}

impl TrackOptions {
    /// Checks every option (a typed error naming it): what [`track_video`] does before any work, and what a
    /// caller can do before generating or reading data.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::invalid(format!("tracking options: {m}")));
        NocsNoise::level(self.noise_level)?;
        if !(self.frame_keep > 0.0 && self.frame_keep <= 1.0) {
            return bad(format!(
                "frame-keep ratio must be in (0, 1], got {}",
                self.frame_keep
            ));
        }
        for (name, v) in [
            ("points", self.num_points),
            ("mesh queries", self.num_mesh_queries),
            ("presampled points", self.num_presample),
        ] {
            if v == 0 || v > MAX_PER_FRAME {
                return bad(format!("{v} {name} per frame (1 to {MAX_PER_FRAME})"));
            }
        }
        if !(self.voxel_size > 0.0 && self.voxel_size <= 1.0) {
            return bad(format!(
                "voxel size {} m must be in (0, 1]",
                self.voxel_size
            ));
        }
        Ok(())
    }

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
            num_presample: NUM_PRESAMPLE,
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

/// What one step produced, kept for pictures and PLY export.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackedFrame {
    /// The frame's sampled input and its GT NOCS.
    pub input: SampledFrame,
    /// What the tracker returned.
    pub prediction: Prediction,
    /// The mesh query NOCS used this step.
    pub mesh_nocs: Vec<[f32; 3]>,
    /// GT task-space positions of the queries (by [`TrackOptions::gt`]).
    pub gt_mesh_points: Vec<[f32; 3]>,
    /// Seconds the tracker's `step` took.
    pub seconds: f64,
    /// The frame's GT projection plane normal, for trackers that project onto a plane (GaPT-DAR).
    pub gt_plane_normal: Option<[f32; 3]>,
}

/// The result of tracking one video.
#[derive(Debug, Clone)]
pub struct TrackRun {
    /// The tracker's name.
    pub model: String,
    /// The video tracked.
    pub video_id: String,
    /// How the frames were scored.
    pub gt: GtCorrespondence,
    /// The initial frame.
    pub first: SampledFrame,
    /// The steps after the initial frame that were kept (all of them, for [`track_video`]).
    pub frames: Vec<TrackedFrame>,
    /// Every step's metrics.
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

/// GT task-space positions of the tracked queries in `frame` (by [`TrackOptions::gt`]): the same surface samples
/// on the new mesh (exact), or the position of the fresh GT surface sample nearest to each tracked NOCS
/// (GarmentTracking's protocol; NaN for a non-finite query).
fn gt_query_positions(
    opts: &TrackOptions,
    queries: &SurfaceSamples,
    frame: &Frame,
    tracked_nocs: &[[f32; 3]],
    fseed: u64,
) -> Result<Vec<[f32; 3]>> {
    Ok(match opts.gt {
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
    })
}

/// A tracker and its state — the previous frame's points and NOCS, the tracked mesh queries — for a caller that
/// feeds frames as they come (a depth camera, a robot's loop): start from a first frame whose NOCS are known,
/// then [`TrackingSession::update`] with each new frame's points. [`track_video`] is this loop over a stored
/// video, plus scoring.
///
/// ```
/// use gaptdar::models::NearestNeighborTracker;
/// use gaptdar::track::TrackingSession;
/// let first = vec![[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]];
/// let nocs = vec![[0.2, 0.5, 0.5], [0.8, 0.5, 0.5]];
/// let queries = vec![[0.25, 0.5, 0.5]];
/// let mut session = TrackingSession::start(NearestNeighborTracker, first.clone(), vec![[0.5; 3]; 2], nocs, queries)?;
/// // The garment moved 1 cm along x.
/// let moved: Vec<[f32; 3]> = first.iter().map(|p| [p[0] + 0.01, p[1], p[2]]).collect();
/// let step = session.update(moved, vec![[0.5; 3]; 2])?;
/// assert_eq!(step.prediction.nocs[1], [0.8, 0.5, 0.5]);
/// assert_eq!(step.prediction.mesh_points, vec![[0.01, 0.0, 0.0]]);
/// # Ok::<(), gaptdar::Error>(())
/// ```
#[derive(Debug)]
pub struct TrackingSession<T: PoseTracker> {
    tracker: T,
    prev_points: Vec<[f32; 3]>,
    prev_rgb: Vec<[f32; 3]>,
    prev_nocs: Vec<[f32; 3]>,
    mesh_nocs: Vec<[f32; 3]>,
    step: usize,
    max_refine_mesh_step: usize,
}

/// What one [`TrackingSession::update`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionStep {
    /// The tracker's prediction for the new frame.
    pub prediction: Prediction,
    /// The mesh query NOCS this step tracked (the refined ones on the steps that refine).
    pub mesh_nocs: Vec<[f32; 3]>,
    /// Seconds the tracker's `step` took.
    pub seconds: f64,
}

impl<T: PoseTracker> TrackingSession<T> {
    /// A session whose first frame has `points` (task space, metres), `rgb` (\[0,1\]) and known `nocs` (e.g. from
    /// registering the canonical mesh to it), tracking the mesh queries `mesh_nocs` (canonical NOCS of the points
    /// of the complete garment to place, e.g. surface samples of the canonical mesh).
    pub fn start(
        tracker: T,
        points: Vec<[f32; 3]>,
        rgb: Vec<[f32; 3]>,
        nocs: Vec<[f32; 3]>,
        mesh_nocs: Vec<[f32; 3]>,
    ) -> Result<Self> {
        let session = TrackingSession {
            tracker,
            prev_points: points,
            prev_rgb: rgb,
            prev_nocs: nocs,
            mesh_nocs,
            step: 0,
            max_refine_mesh_step: 0,
        };
        // The first frame's parts as the first observation will see them.
        Observation {
            step: 0,
            points: &session.prev_points,
            rgb: &session.prev_rgb,
            prev_points: &session.prev_points,
            prev_rgb: &session.prev_rgb,
            prev_nocs: &session.prev_nocs,
            mesh_nocs: &session.mesh_nocs,
            refine_mesh: false,
        }
        .validate()?;
        Ok(session)
    }

    /// Carries the model's refined mesh NOCS forward for the first `steps` updates (GarmentTracking's protocol
    /// with noisy first-frame NOCS: 1 for folding, 15 for flattening; 0, the default, for exact ones).
    pub fn with_mesh_refinement(mut self, steps: usize) -> Self {
        self.max_refine_mesh_step = steps;
        self
    }

    /// Tracks the next frame: its `points` and `rgb` (any count the tracker takes; the fusion models need their
    /// configured `num_points`, see [`PoseTracker::sizes`]). The prediction's NOCS become the next step's
    /// previous NOCS.
    pub fn update(&mut self, points: Vec<[f32; 3]>, rgb: Vec<[f32; 3]>) -> Result<SessionStep> {
        let refine_mesh = self.step < self.max_refine_mesh_step;
        let obs = Observation {
            step: self.step,
            points: &points,
            rgb: &rgb,
            prev_points: &self.prev_points,
            prev_rgb: &self.prev_rgb,
            prev_nocs: &self.prev_nocs,
            mesh_nocs: &self.mesh_nocs,
            refine_mesh,
        };
        obs.validate()?;
        let t = Instant::now();
        let prediction = self.tracker.step(&obs)?;
        let seconds = t.elapsed().as_secs_f64();
        prediction.check_against(self.tracker.name(), &obs)?;
        // The queries this step tracked: refined where the model refines, else the carried ones.
        let tracked = prediction
            .refined_mesh_nocs
            .clone()
            .unwrap_or_else(|| self.mesh_nocs.clone());
        if refine_mesh {
            self.mesh_nocs = tracked.clone();
        }
        self.prev_nocs = prediction
            .carried_nocs
            .clone()
            .unwrap_or_else(|| prediction.nocs.clone());
        self.prev_points = points;
        self.prev_rgb = rgb;
        self.step += 1;
        Ok(SessionStep {
            prediction,
            mesh_nocs: tracked,
            seconds,
        })
    }

    /// Updates done so far.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// The mesh query NOCS the next update tracks.
    pub fn mesh_nocs(&self) -> &[[f32; 3]] {
        &self.mesh_nocs
    }

    /// The tracker.
    pub fn tracker(&self) -> &T {
        &self.tracker
    }

    /// The tracker, mutably (e.g. to switch surface extraction on).
    pub fn tracker_mut(&mut self) -> &mut T {
        &mut self.tracker
    }

    /// Ends the session, giving the tracker back.
    pub fn into_tracker(self) -> T {
        self.tracker
    }
}

/// How [`track_video`] starts a video: its first tracked frame sampled, with the NOCS and mesh queries the tracker
/// is handed.
#[derive(Debug, Clone)]
pub struct InitialFrame {
    /// The first frame's sampled points (and their GT NOCS).
    pub first: SampledFrame,
    /// Their NOCS as handed to the tracker: GT, noised at [`TrackOptions::noise_level`].
    pub nocs: Vec<[f32; 3]>,
    /// The mesh queries' NOCS as handed to the tracker: canonical surface samples, mesh-scale-noised.
    pub mesh_nocs: Vec<[f32; 3]>,
    /// Where the queries sit on the mesh (face, barycentric), for exact GT correspondences.
    pub queries: SurfaceSamples,
}

/// The initial frame of `video` as [`track_video`] builds it (seeded by the options' seed and the video id): GT
/// point NOCS (noised), canonical surface queries (scale-noised).
pub fn initial_frame(ds: &Dataset, video: &Video, opts: &TrackOptions) -> Result<InitialFrame> {
    let frames = tracked_frames(ds, video, opts)?;
    let f0_index = *frames
        .first()
        .ok_or_else(|| Error::invalid(format!("video {}: no trackable frame", video.video_id)))?;
    let vseed = opts.seed ^ video_seed(&video.video_id);
    let noise = NocsNoise::level(opts.noise_level)?;
    let f0 = ds.read_frame(f0_index)?;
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
    let mesh_nocs = noise.apply_mesh(&queries.eval(&f0.mesh.nocs_verts), vseed);
    let nocs = noise.apply_points(&first.gt_nocs, vseed.wrapping_add(1));
    Ok(InitialFrame {
        first,
        nocs,
        mesh_nocs,
        queries,
    })
}

/// Tracks one video with `tracker`, keeping every frame.
pub fn track_video(
    ds: &Dataset,
    video: &Video,
    tracker: &mut dyn PoseTracker,
    opts: &TrackOptions,
) -> Result<TrackRun> {
    track_video_each(ds, video, tracker, opts, |_, _| true)
}

/// Tracks `videos` of `ds` on `threads` threads, video `i` on thread `i mod threads`, each thread with a tracker
/// of its own from `make` and inside a one-thread rayon pool, and calls `done(i)` as video `i` ends. Videos are
/// independent (each is seeded by its id and starts a fresh session), so the runs are those of [`track_video`] at
/// one rayon thread, whatever `threads` is; the outcomes come in video order. Fails as a whole only when a
/// tracker cannot be built (or a thread panics); a video that cannot be tracked is its own `Err`.
pub fn track_videos(
    ds: &Dataset,
    videos: &[&Video],
    make: impl Fn() -> Result<Box<dyn PoseTracker>> + Sync,
    opts: &TrackOptions,
    threads: usize,
    done: impl Fn(usize) + Sync,
) -> Result<Vec<Result<TrackRun>>> {
    let threads = threads.clamp(1, videos.len().max(1));
    let pools = crate::threads::one_thread_pools(threads, "gaptdar-tracking")?;
    let finished = crate::threads::run_in_pools(&pools, "tracking", |j| {
        let mut tracker = make()?;
        Ok((j..videos.len())
            .step_by(threads)
            .map(|i| {
                let run = track_video(ds, videos[i], tracker.as_mut(), opts);
                done(i);
                (i, run)
            })
            .collect::<Vec<_>>())
    })?;
    let mut outcomes: Vec<Option<Result<TrackRun>>> = (0..videos.len()).map(|_| None).collect();
    for (i, run) in finished.into_iter().flatten() {
        outcomes[i] = Some(run);
    }
    Ok(outcomes
        .into_iter()
        .map(|o| o.expect("each video is tracked by one thread"))
        .collect())
}

/// Tracks one video with `tracker`, handing each step's frame and metrics to `keep` as they come; the run keeps
/// the frames for which it returns `true` (every record is kept). A long video tracked with `|_, _| false` holds
/// no frame data, so its memory stays flat (the soak benchmark, `examples/bench_soak.rs`).
pub fn track_video_each(
    ds: &Dataset,
    video: &Video,
    tracker: &mut dyn PoseTracker,
    opts: &TrackOptions,
    mut keep: impl FnMut(&TrackedFrame, &FrameRecord) -> bool,
) -> Result<TrackRun> {
    opts.validate()?;
    let frames = tracked_frames(ds, video, opts)?;
    if frames.len() < 2 {
        return Err(Error::invalid(format!(
            "video {}: {} trackable frame(s); tracking needs at least 2",
            video.video_id,
            frames.len()
        )));
    }
    let vseed = opts.seed ^ video_seed(&video.video_id);
    let aabb = ds.canonical_aabb();
    let model = tracker.name().to_string();
    let InitialFrame {
        first,
        nocs,
        mesh_nocs,
        queries,
    } = initial_frame(ds, video, opts)?;
    let mut session = TrackingSession::start(
        tracker,
        first.points.clone(),
        first.rgb.clone(),
        nocs,
        mesh_nocs,
    )?
    .with_mesh_refinement(opts.max_refine_mesh_step);

    let mut out = Vec::with_capacity(frames.len() - 1);
    let mut records = Vec::with_capacity(frames.len() - 1);
    for (step, &fi) in frames.iter().enumerate().skip(1).map(|(s, f)| (s - 1, f)) {
        let _span = tracing::info_span!("track.step", step).entered();
        let frame = ds.read_frame(fi)?;
        let fseed = vseed.wrapping_add(fi as u64 * 7919);
        let cur = sample_frame(
            &frame,
            opts.num_presample,
            opts.voxel_size,
            opts.num_points,
            fseed,
        )?;
        debug_assert_eq!(session.steps(), step);
        let SessionStep {
            prediction: pred,
            mesh_nocs: tracked_nocs,
            seconds,
        } = session.update(cur.points.clone(), cur.rgb.clone())?;
        let gt_mesh_points = gt_query_positions(opts, &queries, &frame, &tracked_nocs, fseed)?;
        let mut record = FrameRecord::compute(
            &cur.key,
            &pred.nocs,
            &cur.gt_nocs,
            &pred.mesh_points,
            &gt_mesh_points,
            &aabb,
        )?;
        if let Some(s) = &pred.surface {
            record.surface_chamf = Some(surface_chamfer(&s.verts, &s.faces, &frame.mesh, fseed)?);
        }
        let mut gt_plane_normal = None;
        if let Some(view) = &pred.plane_view {
            let gt = frame_gt_plane(&frame)?;
            record.plane_angle_deg = Some(plane_angle_deg(view.normal, gt));
            record.queries_outside = Some(view.queries_outside);
            gt_plane_normal = Some(gt);
        }
        let frame = TrackedFrame {
            input: cur,
            prediction: pred,
            mesh_nocs: tracked_nocs,
            gt_mesh_points,
            seconds,
            gt_plane_normal,
        };
        if keep(&frame, &record) {
            out.push(frame);
        }
        records.push(record);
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

/// The frame's GT projection plane normal: [`gt_plane`] of its task-space mesh with the CPU preset's search (256
/// candidates ≈ 9° apart on a 64² raster, ≈ 40 ms a frame; the planes GaPT-DAR `tiny()` trains on).
fn frame_gt_plane(frame: &Frame) -> Result<[f32; 3]> {
    let mesh = TriMesh {
        verts: frame.mesh.verts.clone(),
        faces: frame.mesh.faces.clone(),
    };
    let opts = GtPlaneOptions {
        candidates: 256,
        resolution: 64,
    };
    Ok(gt_plane(&mesh, &opts)?.plane.normal())
}
