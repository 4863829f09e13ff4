//! The contracts between the layers: what a tracker sees and returns ([`Observation`], [`Prediction`],
//! [`PoseTracker`]), and what a trainable model is fed ([`PairBatch`], [`PairSizes`], [`Trainable`]).
//!
//! This module imports nothing of the crate but its error type, so that the data, model, tracking and training
//! layers can all depend on it without depending on each other (docs/architecture.md).

use crate::{Error, Result};
use candle_core::Tensor;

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
    /// Their colours in \[0,1\].
    pub prev_rgb: &'a [[f32; 3]],
    /// Frame k's NOCS: GT (possibly noised) on the first step, the tracker's own predictions after.
    pub prev_nocs: &'a [[f32; 3]],
    /// The canonical NOCS of the M tracked mesh queries.
    pub mesh_nocs: &'a [[f32; 3]],
    /// Whether this step's refined mesh NOCS will be carried forward.
    pub refine_mesh: bool,
}

/// Fails with a typed error on an empty or non-finite point set; `what` names the set in the message. (Every
/// layer checks its point sets with this one function; `geom::knn` re-exports it.)
pub fn check_points<const K: usize>(points: &[[f32; K]], what: &str) -> Result<()> {
    if points.is_empty() {
        return Err(Error::invalid(format!("{what}: empty point set")));
    }
    if let Some(i) = points.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(Error::invalid(format!(
            "{what}: point {i} is not finite ({:?})",
            points[i]
        )));
    }
    Ok(())
}

/// The fuzzing harness of the observation boundary (`fuzz/fuzz_targets/observation.rs`, replayed by
/// `tests/fuzz_regressions.rs`): the input's bytes as little-endian f32 triples, split into the six point sets of
/// an [`Observation`] by its first six bytes, then validated. Any input must give `Ok` or an `Err`, never a panic.
/// Returns the observation's parts when valid, so the fuzz target can also step a tracker on them.
#[allow(clippy::type_complexity)]
pub fn fuzz_observation(data: &[u8]) -> Result<[Vec<[f32; 3]>; 6]> {
    if data.len() < 6 {
        return Err(Error::invalid("too short"));
    }
    let (head, body) = data.split_at(6);
    let rows: Vec<[f32; 3]> = body
        .chunks_exact(12)
        .map(|c| {
            let f = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
            [f(0), f(4), f(8)]
        })
        .collect();
    let mut parts: [Vec<[f32; 3]>; 6] = Default::default();
    let mut at = 0usize;
    for (i, part) in parts.iter_mut().enumerate() {
        let n = (head[i] as usize).min(rows.len() - at.min(rows.len()));
        *part = rows[at..at + n].to_vec();
        at += n;
    }
    let [points, rgb, prev_points, prev_rgb, prev_nocs, mesh_nocs] = &parts;
    Observation {
        step: 0,
        points,
        rgb,
        prev_points,
        prev_rgb,
        prev_nocs,
        mesh_nocs,
        refine_mesh: false,
    }
    .validate()?;
    Ok(parts)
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

/// The mesh queries a step tracks: the model's refined mesh NOCS on the steps whose refined queries are carried
/// forward ([`Observation::refine_mesh`]), else the carried ones — the released code's rule, in one place for
/// every model (the tracking loop then carries what the model returned in [`Prediction::refined_mesh_nocs`]).
pub fn tracked_queries(
    refine_mesh: bool,
    carried: &[[f32; 3]],
    refined: &[[f32; 3]],
) -> Vec<[f32; 3]> {
    if refine_mesh {
        refined.to_vec()
    } else {
        carried.to_vec()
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
    /// from the reported `nocs` (the fusion models with a report decoding window report the expectation of their
    /// NOCS distribution and carry its sharp mode); `None` = carry `nocs`.
    pub carried_nocs: Option<Vec<[f32; 3]>>,
    /// The 2D plane view, for models that deform in a plane (GaPT-DAR).
    pub plane_view: Option<PlaneView>,
    /// The reconstructed complete surface, for models that build one (GarmentNets' marching-cubes mesh), when
    /// [`PoseTracker::set_surface_extraction`] asked for it.
    pub surface: Option<Surface>,
}

impl Prediction {
    /// Checks the lengths of every part against the observation it answers; `model` names the tracker.
    pub fn check_against(&self, model: &str, obs: &Observation) -> Result<()> {
        let bad = |what: String| Err(Error::invalid(format!("{model}: {what}")));
        let parts = [
            (
                "predicted",
                "NOCS for",
                "points",
                Some(self.nocs.len()),
                obs.points.len(),
            ),
            (
                "predicted",
                "positions for",
                "mesh queries",
                Some(self.mesh_points.len()),
                obs.mesh_nocs.len(),
            ),
            (
                "carried",
                "NOCS for",
                "points",
                self.carried_nocs.as_ref().map(Vec::len),
                obs.points.len(),
            ),
            (
                "refined",
                "of",
                "mesh queries",
                self.refined_mesh_nocs.as_ref().map(Vec::len),
                obs.mesh_nocs.len(),
            ),
        ];
        for (verb, link, what, got, want) in parts {
            if let Some(got) = got.filter(|&g| g != want) {
                return bad(format!("{verb} {got} {link} {want} {what}"));
            }
        }
        Ok(())
    }
}

/// A reconstructed garment surface: a task-space triangle mesh whose every vertex carries its NOCS.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Surface {
    /// Task-space vertex positions (metres).
    pub verts: Vec<[f32; 3]>,
    /// Triangles as vertex indices.
    pub faces: Vec<[u32; 3]>,
    /// NOCS of each vertex.
    pub nocs: Vec<[f32; 3]>,
}

/// GaPT-DAR's projection plane for one frame, in normalised observed-plane coordinates (≈ [−1, 1]²): the
/// observed points, the mesh queries before the TPS (their mesh-plane projection) and after it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlaneView {
    /// The observed points.
    pub observed: Vec<[f32; 2]>,
    /// The mesh queries projected on the mesh plane, before the TPS.
    pub mesh_before: Vec<[f32; 2]>,
    /// The mesh queries after the TPS.
    pub mesh_after: Vec<[f32; 2]>,
    /// The observed plane's unit normal (task space, the upper hemisphere): scored against the GT plane by the
    /// tracking loop (`FrameRecord::plane_angle_deg`).
    pub normal: [f32; 3],
    /// Mesh queries the TPS put outside [−1, 1]², the depth grid: they add nothing to its splats and read the
    /// depth at the nearest border cell.
    pub queries_outside: usize,
}

/// A garment pose tracker: every model of the zoo implements this, and the tracking loop, `eval` and the
/// examples use nothing else.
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

impl<P: PoseTracker + ?Sized> PoseTracker for &mut P {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn step(&mut self, obs: &Observation) -> Result<Prediction> {
        (**self).step(obs)
    }
    fn sizes(&self) -> Option<PairSizes> {
        (**self).sizes()
    }
    fn set_surface_extraction(&mut self, on: bool) {
        (**self).set_surface_extraction(on)
    }
}

impl<P: PoseTracker + ?Sized> PoseTracker for Box<P> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn step(&mut self, obs: &Observation) -> Result<Prediction> {
        (**self).step(obs)
    }
    fn sizes(&self) -> Option<PairSizes> {
        (**self).sizes()
    }
    fn set_surface_extraction(&mut self, on: bool) {
        (**self).set_surface_extraction(on)
    }
}

/// A plane in task space as plain numbers: unit normal and pivot (a training target; `geom::plane::Plane` is
/// the checked type the models build from it).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlaneTarget {
    /// Unit normal.
    pub normal: [f32; 3],
    /// A point on the plane.
    pub pivot: [f32; 3],
}

/// GaPT-DAR's ground-truth planes of one pair's frame k+1: the task-space surface's (turned by the pair's
/// augmentation, like its points) and the rest (NOCS) surface's (pivot in NOCS units).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PairPlanes {
    /// The plane of the task-space mesh.
    pub observed: PlaneTarget,
    /// The plane of the rest mesh.
    pub rest: PlaneTarget,
}

/// A batch of `B` frame pairs, rows flattened batch-major: what the trainable models are fed in training (with
/// targets) and what the fusion-stage models build from an [`Observation`] in tracking (inputs only).
#[derive(Debug, Clone, Default)]
pub struct PairBatch {
    /// Pairs in the batch.
    pub batch_size: usize,
    /// Frame k's points (B·N rows).
    pub pos1: Vec<[f32; 3]>,
    /// Frame k's colours.
    pub rgb1: Vec<[f32; 3]>,
    /// Frame k's NOCS (augmented GT in training, the previous prediction in tracking).
    pub nocs1: Vec<[f32; 3]>,
    /// Frame k+1's points.
    pub pos2: Vec<[f32; 3]>,
    /// Frame k+1's colours.
    pub rgb2: Vec<[f32; 3]>,
    /// The mesh NOCS queries (scale-perturbed GT in training; B·M rows).
    pub mesh_nocs: Vec<[f32; 3]>,
    /// Target: frame k+1's GT point NOCS.
    pub gt_nocs2: Vec<[f32; 3]>,
    /// Target: the GT mesh NOCS of the queries.
    pub gt_mesh_nocs: Vec<[f32; 3]>,
    /// Target: the queries' task-space positions.
    pub gt_mesh_points: Vec<[f32; 3]>,
    /// GaPT-DAR's plane targets, one per pair, where [`PairSizes::planes`] asks for them.
    pub gt_planes: Vec<PairPlanes>,
    /// GarmentNets' shape targets, where [`PairSizes::volume`] asks for them: NOCS query points of frame k+1's
    /// canonical volume and the instance's winding number there (trilinear from its winding-number volume).
    pub volume_queries: Vec<[f32; 3]>,
    /// The winding number at each volume query.
    pub volume_wnf: Vec<f32>,
    /// GarmentNets' grip-point targets, one per pair, where [`PairSizes::grip`] asks for them: the NOCS of frame
    /// k+1's grip point by the [`GripTarget`] rule; `None` for a frame that rule gives no target (no hand grips).
    pub gt_grip_nocs: Vec<Option<[f32; 3]>>,
}

impl PairBatch {
    /// Appends the pairs of `o` (batch-major rows).
    pub fn extend(&mut self, o: PairBatch) {
        self.batch_size += o.batch_size;
        self.pos1.extend(o.pos1);
        self.rgb1.extend(o.rgb1);
        self.nocs1.extend(o.nocs1);
        self.pos2.extend(o.pos2);
        self.rgb2.extend(o.rgb2);
        self.mesh_nocs.extend(o.mesh_nocs);
        self.gt_nocs2.extend(o.gt_nocs2);
        self.gt_mesh_nocs.extend(o.gt_mesh_nocs);
        self.gt_mesh_points.extend(o.gt_mesh_points);
        self.gt_planes.extend(o.gt_planes);
        self.volume_queries.extend(o.volume_queries);
        self.volume_wnf.extend(o.volume_wnf);
        self.gt_grip_nocs.extend(o.gt_grip_nocs);
    }
}

/// The per-frame sizes a model trains and tracks at, and the extra targets its training needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairSizes {
    /// Garment points drawn per frame before voxel downsampling.
    pub num_presample: usize,
    /// Points per frame after downsampling.
    pub num_points: usize,
    /// Mesh queries per frame.
    pub num_mesh_queries: usize,
    /// Voxel edge of the downsampling, metres.
    pub voxel_size: f32,
    /// Winding-number targets (GarmentNets); `None` for the tracking models.
    pub volume: Option<VolumeSampling>,
    /// Ground-truth plane targets (GaPT-DAR); `None` for the others.
    pub planes: Option<PlaneSearch>,
    /// Grip-point targets (GarmentNets with the released grip head); `None` for the others.
    pub grip: Option<GripTarget>,
}

/// Which point of a frame's mesh is its grip-point target ([`PairBatch::gt_grip_nocs`]; GarmentNets' global
/// head, docs/compatibility.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripTarget {
    /// Mesh vertex 0's NOCS on every frame, gripped or not: what the released code trains GarmentNets on
    /// VR-Folding with (GarmentTracking 83d3a08, `datasets/static_dataset.py`: `grip_vertex_idx: 0`, marked
    /// "TODO"), since VR-Folding stores no single grip vertex.
    #[default]
    FirstVertex,
    /// The held point: the mean NOCS of the left hand's grip vertex ids if it grips, else the right hand's; no
    /// target on a frame where neither hand grips. GarmentNets' own meaning (its garments hang from one gripped
    /// vertex, `cloth_nocs_verts[grip_vertex_idx]`), carried over to two hands.
    Held,
}

/// GarmentTracking's input pipeline draws this many garment points per frame before voxel downsampling
/// (`num_pc_sample: 8000` in its configs).
pub const NUM_PRESAMPLE: usize = 8000;

/// The most points or mesh queries per frame the tracking loop and the configs accept (far above any preset:
/// `paper()` tracks 6000), so a mistyped size is an error and not an allocation of gigabytes.
pub const MAX_PER_FRAME: usize = 1_000_000;

/// How GarmentNets' canonical-volume queries are drawn per frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VolumeSampling {
    /// Queries per frame.
    pub count: usize,
    /// Fraction of them near the surface: an area-weighted point of the canonical mesh plus N(0, σ²) per axis;
    /// the rest uniform in \[0,1\]³ (GarmentNets' default is all uniform).
    pub near_surface_fraction: f32,
    /// σ of the near-surface offsets, NOCS units.
    pub near_surface_sigma: f32,
    /// Resolution of the winding-number volume computed for instances whose root stores none.
    pub resolution: usize,
}

/// How GaPT-DAR's ground-truth planes are searched (the plane of least lost area over a Fibonacci hemisphere
/// of candidate normals, docs/gaptdar.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PlaneSearch {
    /// Candidate normals.
    pub candidates: usize,
    /// Raster resolution of the lost-area measure.
    pub resolution: usize,
}

/// A model the trainer can train.
pub trait Trainable {
    /// The sizes and targets of a training pair.
    fn pair_sizes(&self) -> PairSizes;
    /// The weighted total loss and its named terms, in training mode (`train`: BatchNorm uses and updates batch
    /// statistics, dropout on) or inference mode (running statistics, nothing updated).
    fn loss_t(&self, batch: &PairBatch, train: bool) -> Result<(Tensor, Vec<(&'static str, f32)>)>;
    /// The training loss ([`Trainable::loss_t`] in training mode).
    fn loss(&self, batch: &PairBatch) -> Result<(Tensor, Vec<(&'static str, f32)>)> {
        self.loss_t(batch, true)
    }
    /// The loss in inference mode, as PyTorch Lightning validates (`model.eval()`): what the trainer's validation
    /// reports.
    fn validation_loss(&self, batch: &PairBatch) -> Result<f32> {
        Ok(self.loss_t(batch, false)?.0.to_scalar::<f32>()?)
    }
}
