//! Training on frame pairs (k, k+1) from any VR-Folding-layout roots, real or generated.
//!
//! - Pairs: consecutive samples of one video, both inside grip intervals ([`Dataset::frame_pairs`]), from the
//!   train split of every root; validation uses the val split (or, for roots too small to have one, a seeded
//!   tenth of the train pairs, said in the report).
//! - Per pair ([`pairs`]), GarmentTracking's pipeline and augmentation (`tracking_dataset.py`): both frames through
//!   [`crate::data::sample::sample_frame`]; `M` area-weighted surface samples with one seed for both frames, so the targets are exact
//!   correspondences; a rotation about world Y by U(−180°, 180°) shared by both frames and the targets; frame k's
//!   NOCS perturbed `(y − 0.5)⊙s + 0.5 + o` with `s ~ U(0.8, 1.2)³`, `o ~ U(0, 0.1)³`; the mesh queries
//!   perturbed `(q − 0.5)⊙s' + 0.5` with `s' ~ U(0.8, 1.2)³` while their target stays `q`.
//! - Targets beyond the pair's points (winding numbers, GT planes) from [`targets`], as the model's
//!   [`crate::contracts::PairSizes`] asks.
//! - AdamW with linear warm-up and cosine decay to a tenth of the peak rate, a step budget and an optional
//!   wall-clock budget, periodic validation.

pub mod card;
pub mod pairs;
pub mod parallel;
pub mod targets;

pub use card::{model_card, CardInfo};
pub use pairs::{pair_batch, pair_batch_between, pair_batch_with, Augment};
pub use targets::{grip_target, volume_targets, Targets};

use crate::contracts::{PairBatch, Trainable};
use crate::data::{Dataset, Split};
use crate::{Error, Result};
use candle_nn::{Optimizer, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Options of [`train`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    /// Optimiser steps (the schedule's length).
    pub steps: usize,
    /// Stop after this many minutes of wall time, whatever `steps` says.
    pub minutes: Option<f64>,
    /// Pairs per step.
    pub batch_size: usize,
    /// Peak learning rate (AdamW).
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Steps of linear warm-up.
    pub warmup_steps: usize,
    /// Validate every this many steps (and at the end).
    pub val_every: usize,
    /// Pairs per validation.
    pub val_pairs: usize,
    /// The augmentation of training pairs (validation always uses the released one).
    pub augment: Augment,
    /// Train on pairs up to this many samples apart ([`Dataset::frame_pairs_strided`]); 1 = consecutive pairs, as
    /// released. Validation always uses consecutive pairs.
    pub max_stride: usize,
    /// Seed of the pair choice and of every pair's sampling.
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
    /// Steps done.
    pub step: usize,
    /// Steps planned.
    pub steps: usize,
    /// This step's weighted loss.
    pub loss: f32,
    /// This step's loss terms, by name.
    pub terms: Vec<(&'static str, f32)>,
    /// This step's learning rate.
    pub lr: f64,
    /// The validation loss, on the steps that validate.
    pub val_loss: Option<f32>,
    /// Wall time since training started, seconds.
    pub elapsed_s: f64,
}

/// The outcome of a run, for the model card.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainReport {
    /// Steps done.
    pub steps: usize,
    /// Wall time, seconds.
    pub wall_seconds: f64,
    /// Training pairs available.
    pub train_pairs: usize,
    /// Validation pairs available.
    pub val_pairs: usize,
    /// Whether validation pairs came from the val split (false: held out of train, the roots had no val split).
    pub val_from_split: bool,
    /// The last step's training loss.
    pub final_train_loss: f32,
    /// `(step, mean validation loss)`.
    pub val_history: Vec<(usize, f32)>,
    /// The options of the run.
    pub options: TrainOptions,
    /// Data-parallel shards of each step ([`train_data_parallel`]; 1 = [`train`]).
    pub shards: usize,
}

/// `(root, k, k2)` pairs of `roots`: training pairs (strides up to `opts.max_stride`) of the train split, and
/// validation pairs of the val split — or, for roots without one, a seeded tenth of the consecutive train pairs
/// (the flag says which).
#[allow(clippy::type_complexity)]
fn split_pairs(
    roots: &[Dataset],
    opts: &TrainOptions,
) -> Result<(Vec<(usize, usize, usize)>, Vec<(usize, usize, usize)>, bool)> {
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
    Ok((train_pairs, val_pairs, val_from_split))
}

/// Trains `model` (whose variables live in `varmap`) on the frame pairs of `roots`, one thread
/// ([`train_data_parallel`] with no replicas).
pub fn train<M: Trainable + Sync>(
    model: &M,
    varmap: &VarMap,
    roots: &[Dataset],
    opts: &TrainOptions,
    progress: impl FnMut(&Progress),
) -> Result<TrainReport> {
    train_data_parallel(model, varmap, &[], roots, opts, progress)
}

/// One pair of a step: `(root, k, k2, sampling seed)`.
type Pick = (usize, usize, usize, u64);

/// What one shard of a step gives back: its loss, its loss terms and the gradients of its loss.
type ShardOutcome = (
    f32,
    Vec<(&'static str, f32)>,
    candle_core::backprop::GradStore,
);

/// As [`train`], with each step's pairs split into `1 + replicas.len()` shards run on as many threads, `model`
/// taking the first ([`parallel`]: each replica built like `model` — same config, same training stage — from a
/// [`parallel::replica_varmap`] of `varmap`; BatchNorm statistics per shard; fails on a replica that does not
/// share `model`'s parameters or shares its running statistics).
/// The pairs, their sampling and the schedule are those of [`train`] with the same options; the step's gradient
/// is the shard-size-weighted mean of the shards' gradients.
pub fn train_data_parallel<M: Trainable + Sync>(
    model: &M,
    varmap: &VarMap,
    replicas: &[(M, VarMap)],
    roots: &[Dataset],
    opts: &TrainOptions,
    mut progress: impl FnMut(&Progress),
) -> Result<TrainReport> {
    if !replicas.is_empty() && opts.batch_size < 2 * (replicas.len() + 1) {
        return Err(Error::Config(format!(
            "{} shards need a batch of at least {} pairs (got {}): a shard of one pair gives the BatchNorm layers \
             over per-pair features one row, whose variance is 0/0",
            replicas.len() + 1,
            2 * (replicas.len() + 1),
            opts.batch_size
        )));
    }
    let (train_pairs, val_pairs, val_from_split) = split_pairs(roots, opts)?;
    let models: Vec<&M> = std::iter::once(model)
        .chain(replicas.iter().map(|(m, _)| m))
        .collect();
    let varmaps: Vec<&VarMap> = std::iter::once(varmap)
        .chain(replicas.iter().map(|(_, v)| v))
        .collect();
    let statistics = parallel::RunningStatistics::new(&varmaps)?;
    let pools = parallel::shard_pools(models.len())?;
    statistics.broadcast_first()?;
    let sizes = model.pair_sizes();
    let targets = Targets::new();
    let params = candle_nn::ParamsAdamW {
        lr: opts.lr,
        weight_decay: opts.weight_decay,
        ..Default::default()
    };
    let vars = varmap.all_vars();
    let mut opt = candle_nn::AdamW::new(vars.clone(), params)?;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let start = Instant::now();
    let mut val_history = Vec::new();
    let mut last_loss = f32::NAN;
    let mut step = 0;
    let batch_of = |picks: &[Pick], augment: Augment| -> Result<PairBatch> {
        let mut batch = PairBatch::default();
        for &(r, k, k2, seed) in picks {
            batch.extend(pair_batch_with(
                &targets, &roots[r], k, k2, sizes, seed, augment,
            )?);
        }
        Ok(batch)
    };
    let validate = || -> Result<f32> {
        let n = val_pairs.len().min(opts.val_pairs.max(1));
        let picks: Vec<Pick> = val_pairs[..n]
            .iter()
            .enumerate()
            .map(|(i, &(r, k, k2))| (r, k, k2, opts.seed.wrapping_add(i as u64)))
            .collect();
        // Inference mode, as Lightning validates: single pairs through training-mode BatchNorm would overwrite
        // its running statistics with the variance of one row (NaN; docs/bad-input.md). The released augmentation
        // whatever the run's, so validation losses compare across runs. Nothing is updated, so the shards' pairs
        // may run on any replica; the sum runs in pair order.
        let shard = |m: &M, picks: &[Pick]| -> Result<Vec<f32>> {
            picks
                .iter()
                .map(|p| m.validation_loss(&batch_of(std::slice::from_ref(p), Augment::RELEASED)?))
                .collect()
        };
        let losses = on_shards(&models, &pools, &picks, shard)?;
        Ok(losses.into_iter().flatten().sum::<f32>() / n as f32)
    };
    while step < opts.steps {
        if opts
            .minutes
            .is_some_and(|m| start.elapsed().as_secs_f64() > m * 60.0)
        {
            break;
        }
        let _span = tracing::info_span!("train.step", step).entered();
        let picks: Vec<Pick> = (0..opts.batch_size.max(1))
            .map(|_| {
                let (r, k, k2) = train_pairs[rng.random_range(0..train_pairs.len())];
                (r, k, k2, rng.random())
            })
            .collect();
        let lr = learning_rate(step, opts.steps, opts.lr, opts.warmup_steps);
        opt.set_learning_rate(lr);
        let shard = |m: &M, picks: &[Pick]| -> Result<ShardOutcome> {
            let (loss, terms) = m.loss(&batch_of(picks, opts.augment)?)?;
            let value = loss.to_scalar::<f32>()?;
            if !value.is_finite() {
                return Err(Error::invalid(format!(
                    "training diverged at step {step}: loss {value}"
                )));
            }
            let grads = tracing::info_span!("train.backward").in_scope(|| loss.backward())?;
            Ok((value, terms, grads))
        };
        let outcomes = on_shards(&models, &pools, &picks, shard)?;
        let (loss, terms, grads) = if outcomes.len() == 1 {
            outcomes.into_iter().next().expect("one shard")
        } else {
            let weights: Vec<f64> = parallel::shard_sizes(picks.len(), models.len())
                .into_iter()
                .map(|s| s as f64 / picks.len() as f64)
                .collect();
            let loss = outcomes
                .iter()
                .zip(&weights)
                .map(|(o, &w)| o.0 as f64 * w)
                .sum::<f64>() as f32;
            let mut terms: Vec<(&'static str, f32)> =
                outcomes[0].1.iter().map(|&(name, _)| (name, 0.0)).collect();
            for (o, &w) in outcomes.iter().zip(&weights) {
                for ((_, sum), &(_, v)) in terms.iter_mut().zip(&o.1) {
                    *sum += (v as f64 * w) as f32;
                }
            }
            let grads = parallel::merge_gradients(
                outcomes.into_iter().map(|o| o.2).collect(),
                &weights,
                &vars,
            )?;
            statistics.average(&weights)?;
            (loss, terms, grads)
        };
        last_loss = loss;
        opt.step(&grads)?;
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
        shards: models.len(),
    })
}

/// Runs `work` on contiguous shards of `picks` ([`parallel::shard_sizes`]), shard `j` on `models[j]` inside
/// `pools[j]` (one thread each, so a shard's rayon work stays on its own core and splits as at one thread,
/// whatever `RAYON_NUM_THREADS` says): the first from this thread, the others from scoped threads; the outcomes in
/// shard order (the first error, in shard order). One shard runs here, without a pool.
fn on_shards<M: Sync, T: Send>(
    models: &[&M],
    pools: &[rayon::ThreadPool],
    picks: &[Pick],
    work: impl Fn(&M, &[Pick]) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let sizes = parallel::shard_sizes(picks.len(), models.len());
    let mut chunks = Vec::with_capacity(sizes.len());
    let mut at = 0;
    for s in sizes {
        chunks.push(&picks[at..at + s]);
        at += s;
    }
    if chunks.len() == 1 {
        return Ok(vec![work(models[0], chunks[0])?]);
    }
    crate::threads::run_in_pools(&pools[..chunks.len()], "training shard", |j| {
        work(models[j], chunks[j])
    })
}
