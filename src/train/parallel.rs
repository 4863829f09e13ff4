//! Data-parallel training on the CPU's cores: the pairs of a step split into shards, one thread and one replica of
//! the model each, the shards' gradients summed in a fixed order (docs/models.md, "Data-parallel steps").
//!
//! Why threads of whole forward/backward passes and not candle's thread pool: candle's CPU pool spins while it
//! waits (docs/benchmarks.md), so the trainer runs candle at one thread; a step is linear in its pairs (0.85 s for
//! 4 GarmentTracking `tiny` pairs, 0.46 s for 2, 0.24 s for 1), so two shards of two pairs take one core each for
//! the time of one half-batch.
//!
//! A replica shares every parameter tensor with the model (one storage, so one optimiser step updates all) and
//! owns its BatchNorm running statistics, which training-mode forwards update in place: each shard updates its
//! replica's, and after the step all replicas take the shards' size-weighted mean. BatchNorm normalises each
//! shard with that shard's statistics (as PyTorch's DistributedDataParallel without SyncBatchNorm), so a sharded
//! step is not the unsharded step's arithmetic; the number of shards is part of a run's recipe ([`super::TrainReport::shards`]).

use std::collections::HashMap;

use crate::Result;
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::VarMap;

/// Whether the variable `name` is a BatchNorm running statistic (state a forward updates, not a parameter).
pub fn is_running_statistic(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

/// A [`VarMap`] for a replica of the model whose variables live in `varmap`: the same parameter variables (shared
/// storage) and copies of the BatchNorm running statistics. Build the replica from it with the model's
/// constructor and `VarBuilder::from_varmap` (every name already exists, so nothing is drawn).
pub fn replica_varmap(varmap: &VarMap) -> Result<VarMap> {
    let replica = VarMap::new();
    {
        let source = varmap.data().lock().expect("VarMap lock poisoned");
        let mut target = replica.data().lock().expect("VarMap lock poisoned");
        for (name, var) in source.iter() {
            let var = if is_running_statistic(name) {
                Var::from_tensor(&var.as_tensor().copy()?)?
            } else {
                var.clone()
            };
            target.insert(name.clone(), var);
        }
    }
    Ok(replica)
}

/// `count` replicas of the model whose variables live in `varmap`, each `build` over a [`replica_varmap`]: what
/// [`super::train_data_parallel`] takes for `count + 1` shards.
pub fn replicas<M>(
    varmap: &VarMap,
    count: usize,
    dtype: candle_core::DType,
    device: &candle_core::Device,
    build: impl Fn(candle_nn::VarBuilder) -> Result<M>,
) -> Result<Vec<(M, VarMap)>> {
    (0..count)
        .map(|_| {
            let vm = replica_varmap(varmap)?;
            let m = build(candle_nn::VarBuilder::from_varmap(&vm, dtype, device))?;
            Ok((m, vm))
        })
        .collect()
}

/// The running statistics of `varmaps` (the model's first, then each replica's), by name, in name order.
pub(super) struct RunningStatistics {
    /// Per name: the variable in each varmap.
    vars: Vec<Vec<Var>>,
}

impl RunningStatistics {
    /// Collects the running statistics of every varmap. Fails unless every replica's varmap holds the model's
    /// names, the model's parameter variables themselves (else the optimiser would not move the replica) and
    /// running statistics of its own (else two shards would update one in place) — what [`replica_varmap`] gives.
    pub(super) fn new(varmaps: &[&VarMap]) -> Result<Self> {
        let maps: Vec<HashMap<String, Var>> = varmaps
            .iter()
            .map(|v| v.data().lock().expect("VarMap lock poisoned").clone())
            .collect();
        for (j, m) in maps.iter().enumerate().skip(1) {
            if m.len() != maps[0].len() {
                return Err(crate::Error::invalid(format!(
                    "replica {j} has {} variables, the model {}: build it from parallel::replica_varmap",
                    m.len(),
                    maps[0].len()
                )));
            }
            for (name, var) in &maps[0] {
                let shared = m
                    .get(name)
                    .map(|r| r.as_tensor().id() == var.as_tensor().id());
                let fault = match (shared, is_running_statistic(name)) {
                    (None, _) => Some("lacks"),
                    (Some(false), false) => Some("has its own copy of the parameter"),
                    (Some(true), true) => Some("shares the running statistic"),
                    _ => None,
                };
                if let Some(fault) = fault {
                    return Err(crate::Error::invalid(format!(
                        "replica {j} {fault} {name}: build it from parallel::replica_varmap"
                    )));
                }
            }
        }
        let mut names: Vec<&String> = maps[0].keys().filter(|n| is_running_statistic(n)).collect();
        names.sort();
        let mut vars = Vec::with_capacity(names.len());
        for name in names {
            let per_map = maps
                .iter()
                .map(|m| {
                    m.get(name).cloned().ok_or_else(|| {
                        crate::Error::invalid(format!(
                            "replica varmap lacks the running statistic {name}"
                        ))
                    })
                })
                .collect::<Result<Vec<Var>>>()?;
            vars.push(per_map);
        }
        Ok(RunningStatistics { vars })
    }

    /// Every replica takes the model's statistics (before a run, so all shards start from the same state).
    pub(super) fn broadcast_first(&self) -> Result<()> {
        for per_map in &self.vars {
            for v in &per_map[1..] {
                v.set(per_map[0].as_tensor())?;
            }
        }
        Ok(())
    }

    /// Every varmap takes `Σ_j weights[j]·stat_j` (after a step: the shards' size-weighted mean; a fixed order).
    pub(super) fn average(&self, weights: &[f64]) -> Result<()> {
        for per_map in &self.vars {
            let mean = weighted_sum(
                per_map
                    .iter()
                    .map(|v| v.as_tensor().clone())
                    .zip(weights.iter().copied()),
            )?;
            for v in per_map {
                v.set(&mean)?;
            }
        }
        Ok(())
    }
}

/// `Σ_j w_j·t_j` over the `(t_j, w_j)` terms, summed in order.
fn weighted_sum(terms: impl IntoIterator<Item = (Tensor, f64)>) -> Result<Tensor> {
    let mut sum: Option<Tensor> = None;
    for (t, w) in terms {
        let term = t.affine(w, 0.0)?;
        sum = Some(match sum {
            None => term,
            Some(s) => (s + term)?,
        });
    }
    sum.ok_or_else(|| crate::Error::invalid("weighted sum of no tensors"))
}

/// The gradient of `Σ_j weights[j]·L_j` from the shards' gradient stores, for every variable of `vars` that has a
/// gradient in any shard (a variable a shard's loss does not reach contributes zero there).
pub(super) fn merge_gradients(
    mut shards: Vec<GradStore>,
    weights: &[f64],
    vars: &[Var],
) -> Result<GradStore> {
    let mut merged = shards.remove(0);
    for var in vars {
        let t = var.as_tensor();
        let present: Vec<(Tensor, f64)> = std::iter::once(merged.remove(t))
            .chain(shards.iter_mut().map(|store| store.remove(t)))
            .zip(weights.iter().copied())
            .filter_map(|(g, w)| g.map(|g| (g, w)))
            .collect();
        if !present.is_empty() {
            merged.insert(t, weighted_sum(present)?);
        }
    }
    Ok(merged)
}

/// Contiguous shard sizes of a batch of `batch` pairs over at most `shards` shards, none empty, larger first.
pub fn shard_sizes(batch: usize, shards: usize) -> Vec<usize> {
    let shards = shards.clamp(1, batch.max(1));
    let (base, extra) = (batch / shards, batch % shards);
    (0..shards).map(|j| base + usize::from(j < extra)).collect()
}

/// One single-thread rayon pool per shard (none for one shard, which runs on the caller's pool as [`super::train`]
/// always has).
pub(super) fn shard_pools(shards: usize) -> Result<Vec<rayon::ThreadPool>> {
    if shards < 2 {
        return Ok(Vec::new());
    }
    crate::threads::one_thread_pools(shards, "gaptdar-shard")
}
