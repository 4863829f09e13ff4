//! Training on frame pairs (k, k+1) from any VR-Folding-layout roots, real or generated.
//!
//! - Pairs: consecutive samples of one video, both inside grip intervals ([`Dataset::frame_pairs`]), from the
//!   train split of every root; validation uses the val split (or, for roots too small to have one, a seeded
//!   tenth of the train pairs, said in the report).
//! - Per pair, GarmentTracking's pipeline and augmentation (`tracking_dataset.py`): both frames through
//!   [`sample_frame`]; `M` area-weighted surface samples with one seed for both frames, so the targets are exact
//!   correspondences; a rotation about world Y by U(−180°, 180°) shared by both frames and the targets; frame k's
//!   NOCS perturbed `(y − 0.5)⊙s + 0.5 + o` with `s ~ U(0.8, 1.2)³`, `o ~ U(0, 0.1)³`; the mesh queries
//!   perturbed `(q − 0.5)⊙s' + 0.5` with `s' ~ U(0.8, 1.2)³` while their target stays `q`.
//! - AdamW with linear warm-up and cosine decay to a tenth of the peak rate, a step budget and an optional
//!   wall-clock budget, periodic validation.

use crate::data::sample::{rotate_y, NocsNoise, SurfaceSamples};
use crate::data::vrfolding::parse_sample_key;
use crate::data::{Dataset, Split};
use crate::track::sample_frame;
use crate::{Error, Result};
use candle_core::Tensor;
use candle_nn::{Optimizer, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// A batch of `B` frame pairs, rows flattened batch-major: what the fusion-stage models train on.
#[derive(Debug, Clone, Default)]
pub struct PairBatch {
    pub batch_size: usize,
    pub pos1: Vec<[f32; 3]>,
    pub rgb1: Vec<[f32; 3]>,
    /// Frame k's NOCS (augmented GT in training, the previous prediction in tracking).
    pub nocs1: Vec<[f32; 3]>,
    pub pos2: Vec<[f32; 3]>,
    pub rgb2: Vec<[f32; 3]>,
    /// The mesh NOCS queries (scale-perturbed GT in training).
    pub mesh_nocs: Vec<[f32; 3]>,
    /// Targets: frame k+1's GT point NOCS, the GT mesh NOCS of the queries, their task-space positions.
    pub gt_nocs2: Vec<[f32; 3]>,
    pub gt_mesh_nocs: Vec<[f32; 3]>,
    pub gt_mesh_points: Vec<[f32; 3]>,
    /// Per pair: frame k+1's sample key, its complete mesh as stored (task space and NOCS, *not* rotated), and
    /// the augmentation's rotation about Y (radians, 0 without augmentation) that the points and targets above
    /// carry — for targets that need the whole surface (GaPT-DAR's ground-truth planes, cached by key). Empty
    /// where a batch is built by hand.
    pub keys2: Vec<String>,
    pub meshes2: Vec<std::sync::Arc<crate::data::Mesh>>,
    pub y_rotations: Vec<f32>,
    /// GarmentNets' shape targets, where [`PairSizes::volume`] asks for them: NOCS query points of frame k+1's
    /// canonical volume and the instance's winding number there (trilinear from its winding-number volume).
    pub volume_queries: Vec<[f32; 3]>,
    pub volume_wnf: Vec<f32>,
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
        self.keys2.extend(o.keys2);
        self.meshes2.extend(o.meshes2);
        self.y_rotations.extend(o.y_rotations);
        self.volume_queries.extend(o.volume_queries);
        self.volume_wnf.extend(o.volume_wnf);
    }
}

/// The per-frame sizes a model trains at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairSizes {
    pub num_presample: usize,
    pub num_points: usize,
    pub num_mesh_queries: usize,
    pub voxel_size: f32,
    /// Winding-number targets (GarmentNets); `None` for the tracking models.
    pub volume: Option<VolumeSampling>,
}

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

/// `s.count` volume queries for one frame (seeded) and their winding numbers from `volume`.
pub fn volume_targets(
    s: &VolumeSampling,
    mesh: &crate::data::Mesh,
    volume: &crate::data::WindingVolume,
    seed: u64,
) -> Result<(Vec<[f32; 3]>, Vec<f32>)> {
    use rand_distr::{Distribution, Normal};
    let near =
        ((s.count as f32 * s.near_surface_fraction.clamp(0.0, 1.0)).round() as usize).min(s.count);
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let mut q: Vec<[f32; 3]> = Vec::with_capacity(s.count);
    if near > 0 {
        let normal = Normal::new(0.0f32, s.near_surface_sigma.max(0.0))
            .map_err(|e| Error::Config(format!("near-surface sigma: {e}")))?;
        let on = SurfaceSamples::new(&mesh.nocs_verts, &mesh.faces, near, seed.wrapping_add(1))?
            .eval(&mesh.nocs_verts);
        q.extend(
            on.into_iter()
                .map(|p| p.map(|x| (x + normal.sample(&mut r)).clamp(0.0, 1.0))),
        );
    }
    while q.len() < s.count {
        q.push([r.random::<f32>(), r.random::<f32>(), r.random::<f32>()]);
    }
    let wnf = q.iter().map(|&p| volume.sample(p)).collect();
    Ok((q, wnf))
}

/// The training augmentation of a pair: GarmentTracking's Y rotation and frame-k NOCS perturbation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    /// Turn both frames and the targets by one random angle about Y.
    pub rotate: bool,
    /// Scale of the released code's NOCS perturbation ranges (1: scale U(0.8, 1.2), offset U(0, 0.1), on both the
    /// frame-k NOCS and the mesh queries; 0.25: U(0.95, 1.05), U(0, 0.025); 0: none).
    pub nocs_noise: f32,
}

impl Augment {
    /// No augmentation.
    pub const NONE: Augment = Augment {
        rotate: false,
        nocs_noise: 0.0,
    };
    /// The released code's augmentation.
    pub const RELEASED: Augment = Augment {
        rotate: true,
        nocs_noise: 1.0,
    };

    fn is_none(&self) -> bool {
        !self.rotate && self.nocs_noise == 0.0
    }
}

impl std::fmt::Display for Augment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (r, n) = (self.rotate, self.nocs_noise);
        if self.is_none() {
            write!(f, "none")
        } else if *self == Augment::RELEASED {
            write!(f, "released (Y turn, NOCS noise ×1)")
        } else {
            write!(f, "{}NOCS noise ×{n}", if r { "Y turn, " } else { "" })
        }
    }
}

/// One pair `(k, k+1)` of `ds` as a batch of one, with `augment` applied.
pub fn pair_batch(
    ds: &Dataset,
    k: usize,
    sizes: PairSizes,
    seed: u64,
    augment: Augment,
) -> Result<PairBatch> {
    pair_batch_between(ds, k, k + 1, sizes, seed, augment)
}

/// The pair `(k, k2)` of `ds` (frame k2 plays frame k+1) as a batch of one, with `augment` applied.
pub fn pair_batch_between(
    ds: &Dataset,
    k: usize,
    k2: usize,
    sizes: PairSizes,
    seed: u64,
    augment: Augment,
) -> Result<PairBatch> {
    let (f1, f2) = (ds.read_frame(k)?, ds.read_frame(k2)?);
    let s1 = sample_frame(
        &f1,
        sizes.num_presample,
        sizes.voxel_size,
        sizes.num_points,
        seed,
    )?;
    let s2 = sample_frame(
        &f2,
        sizes.num_presample,
        sizes.voxel_size,
        sizes.num_points,
        seed ^ 0x9e37_79b9,
    )?;
    if f2.mesh.nocs_verts.len() != f1.mesh.nocs_verts.len() {
        return Err(Error::invalid(format!(
            "{} and {}: mesh topology changes within a video",
            f1.key, f2.key
        )));
    }
    let q = SurfaceSamples::new(
        &f2.mesh.nocs_verts,
        &f2.mesh.faces,
        sizes.num_mesh_queries,
        seed.wrapping_add(7),
    )?;
    let gt_mesh_nocs = q.eval(&f2.mesh.nocs_verts);
    let mut gt_mesh_points = q.eval(&f2.mesh.verts);
    let mut y_rotation = 0.0;
    let (mut pos1, mut pos2) = (s1.points, s2.points);
    let (mut nocs1, mut mesh_nocs) = (s1.gt_nocs, gt_mesh_nocs.clone());
    if !augment.is_none() {
        let mut r = ChaCha8Rng::seed_from_u64(seed.wrapping_add(11));
        let angle = r.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        if augment.rotate {
            pos1 = rotate_y(&pos1, angle);
            pos2 = rotate_y(&pos2, angle);
            gt_mesh_points = rotate_y(&gt_mesh_points, angle);
            y_rotation = angle;
        }
        // Training perturbs scale and offset only (no per-point σ), as the released dataset code.
        let noise = NocsNoise {
            pc_sigma: 0.0,
            ..NocsNoise::scaled(augment.nocs_noise)
        };
        nocs1 = noise.apply_points(&nocs1, seed.wrapping_add(13));
        mesh_nocs = noise.apply_mesh(&mesh_nocs, seed.wrapping_add(17));
    }
    let (volume_queries, volume_wnf) = match &sizes.volume {
        Some(vs) => {
            let instance = parse_sample_key(&f2.key)?.instance.to_string();
            let volume = ds.winding_volume(&instance, &f2.mesh, vs.resolution)?;
            volume_targets(vs, &f2.mesh, &volume, seed.wrapping_add(19))?
        }
        None => (Vec::new(), Vec::new()),
    };
    Ok(PairBatch {
        batch_size: 1,
        volume_queries,
        volume_wnf,
        pos1,
        rgb1: s1.rgb,
        nocs1,
        pos2,
        rgb2: s2.rgb,
        mesh_nocs,
        gt_nocs2: s2.gt_nocs,
        gt_mesh_nocs,
        gt_mesh_points,
        keys2: vec![f2.key.clone()],
        meshes2: vec![std::sync::Arc::new(f2.mesh.clone())],
        y_rotations: vec![y_rotation],
    })
}

/// A model the trainer can train.
pub trait Trainable {
    /// The sizes of a training pair.
    fn pair_sizes(&self) -> PairSizes;
    /// The weighted total loss and its named terms.
    fn loss(&self, batch: &PairBatch) -> Result<(Tensor, Vec<(&'static str, f32)>)>;
}

/// Options of [`train`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    pub steps: usize,
    /// Stop after this many minutes of wall time, whatever `steps` says.
    pub minutes: Option<f64>,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_steps: usize,
    /// Validate every this many steps (and at the end).
    pub val_every: usize,
    /// Pairs per validation.
    pub val_pairs: usize,
    pub augment: Augment,
    /// Train on pairs up to this many samples apart ([`Dataset::frame_pairs_strided`]); 1 = consecutive pairs, as
    /// released. Validation always uses consecutive pairs.
    pub max_stride: usize,
    pub seed: u64,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            steps: 2000,
            minutes: None,
            batch_size: 4,
            lr: 1e-3,
            weight_decay: 1e-4,
            warmup_steps: 100,
            val_every: 200,
            val_pairs: 16,
            augment: Augment::RELEASED,
            max_stride: 1,
            seed: 0,
        }
    }
}

/// Learning rate at `step`: linear warm-up, then cosine from `lr` down to `lr / 10` at `total`.
pub fn learning_rate(step: usize, total: usize, lr: f64, warmup: usize) -> f64 {
    if step < warmup {
        return lr * (step + 1) as f64 / warmup as f64;
    }
    let t = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    let floor = lr / 10.0;
    floor + (lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * t.min(1.0)).cos())
}

/// What the trainer reports after each step.
#[derive(Debug, Clone)]
pub struct Progress {
    pub step: usize,
    pub steps: usize,
    pub loss: f32,
    pub terms: Vec<(&'static str, f32)>,
    pub lr: f64,
    pub val_loss: Option<f32>,
    pub elapsed_s: f64,
}

/// The outcome of a run, for the model card.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainReport {
    pub steps: usize,
    pub wall_seconds: f64,
    pub train_pairs: usize,
    pub val_pairs: usize,
    /// Whether validation pairs came from the val split (false: held out of train, the roots had no val split).
    pub val_from_split: bool,
    pub final_train_loss: f32,
    /// `(step, mean validation loss)`.
    pub val_history: Vec<(usize, f32)>,
    pub options: TrainOptions,
}

/// Trains `model` (whose variables live in `varmap`) on the frame pairs of `roots`.
pub fn train(
    model: &impl Trainable,
    varmap: &VarMap,
    roots: &[Dataset],
    opts: &TrainOptions,
    mut progress: impl FnMut(&Progress),
) -> Result<TrainReport> {
    let mut train_pairs = Vec::new();
    let mut val_pairs = Vec::new();
    for (r, ds) in roots.iter().enumerate() {
        train_pairs.extend(
            ds.frame_pairs_strided(Split::Train, opts.max_stride.max(1))?
                .into_iter()
                .map(|(k, k2)| (r, k, k2)),
        );
        val_pairs.extend(
            ds.frame_pairs(Split::Val)?
                .into_iter()
                .map(|(k, k2)| (r, k, k2)),
        );
    }
    let val_from_split = !val_pairs.is_empty();
    if !val_from_split {
        // Hold out every tenth consecutive train pair, seeded, so validation still measures unseen frames (longer
        // strides stay in training: validation uses consecutive pairs only).
        let mut r = ChaCha8Rng::seed_from_u64(opts.seed ^ 0x5eed);
        let (mut t, mut v) = (Vec::new(), Vec::new());
        for p in train_pairs {
            if p.2 == p.1 + 1 && r.random_range(0..10) == 0 {
                v.push(p)
            } else {
                t.push(p)
            }
        }
        train_pairs = t;
        val_pairs = v;
    }
    if train_pairs.is_empty() {
        return Err(Error::invalid(
            "no training pairs: the roots have no consecutive frames inside grip intervals",
        ));
    }
    let sizes = model.pair_sizes();
    let params = candle_nn::ParamsAdamW {
        lr: opts.lr,
        weight_decay: opts.weight_decay,
        ..Default::default()
    };
    let mut opt = candle_nn::AdamW::new(varmap.all_vars(), params)?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let start = Instant::now();
    let mut val_history = Vec::new();
    let mut last_loss = f32::NAN;
    let mut step = 0;
    let validate = || -> Result<f32> {
        let mut sum = 0.0;
        let n = val_pairs.len().min(opts.val_pairs.max(1));
        for (i, &(r, k, k2)) in val_pairs.iter().take(n).enumerate() {
            let b = pair_batch_between(
                &roots[r],
                k,
                k2,
                sizes,
                opts.seed.wrapping_add(i as u64),
                // The released augmentation whatever the run's, so validation losses compare across runs.
                Augment::RELEASED,
            )?;
            sum += model.loss(&b)?.0.to_scalar::<f32>()?;
        }
        Ok(sum / n as f32)
    };
    while step < opts.steps {
        if opts
            .minutes
            .is_some_and(|m| start.elapsed().as_secs_f64() > m * 60.0)
        {
            break;
        }
        let mut batch = PairBatch::default();
        for _ in 0..opts.batch_size.max(1) {
            let (r, k, k2) = train_pairs[rng.random_range(0..train_pairs.len())];
            batch.extend(pair_batch_between(
                &roots[r],
                k,
                k2,
                sizes,
                rng.random(),
                opts.augment,
            )?);
        }
        let lr = learning_rate(step, opts.steps, opts.lr, opts.warmup_steps);
        opt.set_learning_rate(lr);
        let (loss, terms) = model.loss(&batch)?;
        last_loss = loss.to_scalar::<f32>()?;
        if !last_loss.is_finite() {
            return Err(Error::invalid(format!(
                "training diverged at step {step}: loss {last_loss}"
            )));
        }
        opt.backward_step(&loss)?;
        step += 1;
        let val_loss =
            if !val_pairs.is_empty() && (step % opts.val_every.max(1) == 0 || step == opts.steps) {
                let v = validate()?;
                val_history.push((step, v));
                Some(v)
            } else {
                None
            };
        progress(&Progress {
            step,
            steps: opts.steps,
            loss: last_loss,
            terms,
            lr,
            val_loss,
            elapsed_s: start.elapsed().as_secs_f64(),
        });
    }
    if val_history.last().is_none_or(|&(s, _)| s != step) && !val_pairs.is_empty() {
        val_history.push((step, validate()?));
    }
    Ok(TrainReport {
        steps: step,
        wall_seconds: start.elapsed().as_secs_f64(),
        train_pairs: train_pairs.len(),
        val_pairs: val_pairs.len(),
        val_from_split,
        final_train_loss: last_loss,
        val_history,
        options: opts.clone(),
    })
}

/// What a model card records about a training run.
#[derive(Debug, Clone)]
pub struct CardInfo<'a> {
    /// `garmenttracking`, `gaptdar`, ...
    pub model: &'a str,
    /// `tiny`, `paper`, ...
    pub preset: &'a str,
    pub category: crate::data::Category,
    /// One line per training root: path, provenance attrs, videos, frames, pairs.
    pub data: Vec<String>,
    /// The exact command that produced the checkpoint.
    pub command: &'a str,
    pub report: &'a TrainReport,
    /// For models trained in stages (GarmentNets): each stage's name and report, one table row each; empty
    /// for single-stage training (`report` is the row).
    pub stages: Vec<(String, TrainReport)>,
    pub parameters: usize,
    pub hardware: String,
    /// Test-split metrics of this checkpoint, from this run.
    pub metrics: Option<&'a crate::metrics::Summary>,
    /// How the metrics were measured (split, videos, GT protocol, options).
    pub metrics_protocol: String,
}

/// A HuggingFace model card (YAML front matter, then the run's facts and numbers).
pub fn model_card(c: &CardInfo) -> String {
    let mut s = String::new();
    let slug = c.category.slug();
    s += &format!(
        "---\nlibrary_name: gaptdar\ntags:\n- garment-tracking\n- point-cloud\n- nocs\n- {}\n- candle\ndatasets:\n- synthetic-vr-folding\nlicense: mit\n---\n\n",
        c.model
    );
    s += &format!("# {}-{slug}\n\n", c.model);
    s += &format!(
        "A `{}` checkpoint for the **{}** category, preset `{}` ({} parameters), trained by gaptdar on CPU.\n\n",
        c.model, c.category, c.preset, c.parameters
    );
    s += "## Training data\n\n";
    for d in &c.data {
        s += &format!("- {d}\n");
    }
    let r = c.report;
    s += &format!(
        "\n{} training pairs{}, {} validation pairs ({}).\n\n",
        r.train_pairs,
        if r.options.max_stride > 1 {
            format!(" (frame strides 1–{})", r.options.max_stride)
        } else {
            String::new()
        },
        r.val_pairs,
        if r.val_from_split {
            "the val split"
        } else {
            "held out of the train split: the roots have no val split"
        }
    );
    s += "## Training\n\n";
    s += &format!("```sh\n{}\n```\n\n", c.command);
    s += "| stage | steps | wall time | batch | peak lr | weight decay | warm-up | augmentation | final train loss | hardware |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    let single = [("all".to_string(), r.clone())];
    let stages: &[(String, TrainReport)] = if c.stages.is_empty() {
        &single
    } else {
        &c.stages
    };
    for (name, r) in stages {
        s += &format!(
            "| {name} | {} | {:.1} min | {} | {} | {} | {} | {} | {:.4} | {} |\n",
            r.steps,
            r.wall_seconds / 60.0,
            r.options.batch_size,
            r.options.lr,
            r.options.weight_decay,
            r.options.warmup_steps,
            r.options.augment,
            r.final_train_loss,
            c.hardware
        );
    }
    s += "\n";
    for (name, r) in stages {
        if !r.val_history.is_empty() {
            s += &format!("Validation loss ({name}): ");
            s += &r
                .val_history
                .iter()
                .map(|(st, v)| format!("{v:.4} @ {st}"))
                .collect::<Vec<_>>()
                .join(", ");
            s += "\n\n";
        }
    }
    s += "## Metrics\n\n";
    match c.metrics {
        Some(m) => {
            s += &format!("{}\n\n", c.metrics_protocol);
            if let Some(sc) = m.surface_chamf_cm {
                s += &format!(
                    "Reconstructed-surface Chamfer distance to the GT mesh: {sc:.2} cm.\n\n"
                );
            }
            s += "| frames | D_nocs (cm) | D_chamf (cm) | D_corr (cm) | A@3cm | A@5cm | A@8cm | A@10cm | A@15cm |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
            let a = |k: &str| m.accuracy.get(k).copied().unwrap_or(f64::NAN);
            s += &format!(
                "| {} | {:.2} | {:.2} | {:.2} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                m.frames,
                m.d_nocs_cm,
                m.d_chamf_cm,
                m.d_corr_cm,
                a("A@3cm"),
                a("A@5cm"),
                a("A@8cm"),
                a("A@10cm"),
                a("A@15cm")
            );
        }
        None => s += "Not measured in this run.\n",
    }
    s
}
