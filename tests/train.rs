//! The trainer: pairs, augmentation, schedule, budgets, validation.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::contracts::PairSizes;
use gaptdar::data::Dataset;
use gaptdar::models::garmenttracking::{Config, GarmentTracking};
use gaptdar::train::*;
use std::path::PathBuf;

fn fixture() -> Dataset {
    Dataset::open(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt"),
    )
    .unwrap()
}

const SIZES: PairSizes = PairSizes {
    num_presample: 8000,
    num_points: 128,
    num_mesh_queries: 100,
    voxel_size: 0.005,
    volume: None,
    planes: None,
    grip: None,
};

#[test]
fn pair_batches_are_exact_correspondences_and_augment_consistently() {
    let ds = fixture();
    let plain = pair_batch(&ds, 1, SIZES, 5, Augment::NONE).unwrap();
    assert_eq!(plain.pos1.len(), 128);
    assert_eq!(plain.gt_mesh_points.len(), 100);
    assert_eq!(
        plain.mesh_nocs, plain.gt_mesh_nocs,
        "no perturbation without augmentation"
    );
    let aug = pair_batch(&ds, 1, SIZES, 5, Augment::RELEASED).unwrap();
    // The same points and targets, rotated about Y by one angle: heights and radii are kept.
    for (a, b) in plain
        .pos2
        .iter()
        .zip(&aug.pos2)
        .chain(plain.gt_mesh_points.iter().zip(&aug.gt_mesh_points))
    {
        assert!((a[1] - b[1]).abs() < 1e-6);
        assert!(
            ((a[0] * a[0] + a[2] * a[2]).sqrt() - (b[0] * b[0] + b[2] * b[2]).sqrt()).abs() < 1e-5
        );
    }
    let angle = |p: [f32; 3]| p[2].atan2(p[0]);
    let d0 = angle(aug.pos1[0]) - angle(plain.pos1[0]);
    let d1 = angle(aug.gt_mesh_points[0]) - angle(plain.gt_mesh_points[0]);
    assert!(
        ((d0 - d1 + 3.0 * std::f32::consts::PI) % (2.0 * std::f32::consts::PI)
            - std::f32::consts::PI)
            .abs()
            < 1e-4
    );
    // NOCS targets untouched; inputs perturbed.
    assert_eq!(aug.gt_nocs2, plain.gt_nocs2);
    assert_eq!(aug.gt_mesh_nocs, plain.gt_mesh_nocs);
    assert_ne!(aug.nocs1, plain.nocs1);
    assert_ne!(aug.mesh_nocs, plain.mesh_nocs);
}

#[test]
fn nocs_noise_scales_the_perturbation_and_zero_keeps_the_rotation_only() {
    let ds = fixture();
    let plain = pair_batch(&ds, 1, SIZES, 5, Augment::NONE).unwrap();
    let with = |k: f32| {
        let a = Augment {
            rotate: true,
            nocs_noise: k,
        };
        pair_batch(&ds, 1, SIZES, 5, a).unwrap()
    };
    let released = pair_batch(&ds, 1, SIZES, 5, Augment::RELEASED).unwrap();
    assert_eq!(with(1.0).nocs1, released.nocs1);
    // Clean NOCS, the same turn as the released augmentation.
    let clean = with(0.0);
    assert_eq!(clean.nocs1, plain.nocs1);
    assert_eq!(clean.mesh_nocs, plain.mesh_nocs);
    assert_eq!(clean.pos2, released.pos2);
    // A quarter of the ranges: the largest change of a previous NOCS is smaller, and nonzero.
    let shift = |b: &gaptdar::contracts::PairBatch| {
        b.nocs1
            .iter()
            .zip(&plain.nocs1)
            .flat_map(|(a, p)| (0..3).map(move |i| (a[i] - p[i]).abs()))
            .fold(0f32, f32::max)
    };
    let (quarter, full) = (shift(&with(0.25)), shift(&released));
    assert!(quarter > 0.0 && quarter < full, "{quarter} vs {full}");
    assert!(quarter <= 0.25 * 0.2 * 0.5 + 0.025 + 1e-6, "{quarter}");
    assert_eq!(Augment::NONE.to_string(), "none");
    assert_eq!(with(0.0).nocs1.len(), 128);
}

#[test]
fn schedule_warms_up_then_decays_to_a_tenth() {
    assert!((learning_rate(0, 100, 1e-3, 10) - 1e-4).abs() < 1e-12);
    assert!((learning_rate(9, 100, 1e-3, 10) - 1e-3).abs() < 1e-12);
    assert!((learning_rate(10, 100, 1e-3, 10) - 1e-3).abs() < 1e-12);
    assert!((learning_rate(100, 100, 1e-3, 10) - 1e-4).abs() < 1e-12);
    let mid = learning_rate(55, 100, 1e-3, 10);
    assert!((mid - 5.5e-4).abs() < 1e-9, "{mid}");
}

#[test]
fn trains_and_reports() {
    let ds = fixture();
    let mut cfg = Config::tiny();
    cfg.fusion.num_points = SIZES.num_points;
    cfg.fusion.num_mesh_queries = SIZES.num_mesh_queries;
    let vm = VarMap::new();
    // A fixed draw (`nn::init::seeded_var_builder`): the loss bar below must not depend on candle's unseeded init.
    let model = GarmentTracking::new(
        &cfg,
        gaptdar::nn::init::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let opts = TrainOptions {
        steps: 60,
        batch_size: 2,
        lr: 3e-3,
        warmup_steps: 3,
        val_every: 10,
        val_pairs: 2,
        augment: Augment::NONE,
        ..TrainOptions::default()
    };
    let mut losses = Vec::new();
    let report = train(&model, &vm, &[ds], &opts, |p| losses.push(p.loss)).unwrap();
    assert_eq!(report.steps, 60);
    assert_eq!(losses.len(), 60);
    // The fixture has no val split (2 instances): validation holds out train pairs instead.
    assert!(!report.val_from_split);
    assert_eq!(report.train_pairs + report.val_pairs, 3);
    let early: f32 = losses[..5].iter().sum::<f32>() / 5.0;
    let late: f32 = losses[55..].iter().sum::<f32>() / 5.0;
    // The weights are a seeded draw; the margin was also measured over three unseeded draws (0.50–0.56 at 60
    // steps; 30 steps gave up to 0.77 and once failed CI), so it is not tuned to the one draw.
    eprintln!("loss {early} -> {late} ({:.2})", late / early);
    assert!(late < early * 0.75, "{early} -> {late}");
    // Validation (single pairs) ran in inference mode: every BatchNorm running statistic is still finite. (In
    // training mode the mesh head's BatchNorm, over one row per pair, stored the 0/0 variance of one row — the
    // NaN that the bundled fusion checkpoints carry, docs/bad-input.md.)
    assert!(report.val_history.len() >= 6);
    for (name, var) in vm.data().lock().unwrap().iter() {
        let v = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            v.iter().all(|x| x.is_finite()),
            "{name} is not finite after training"
        );
    }
    // A wall-clock budget stops early.
    let r = train(
        &model,
        &vm,
        &[fixture()],
        &TrainOptions {
            steps: 1000,
            minutes: Some(0.0),
            ..opts
        },
        |_| {},
    )
    .unwrap();
    assert_eq!(r.steps, 0);
    // Strides up to 3 add the fixture's one pair two frames apart, (1, 3), to training; the held-out validation
    // pairs stay consecutive, so the split of the three consecutive pairs is the same as above.
    let r3 = train(
        &model,
        &vm,
        &[fixture()],
        &TrainOptions {
            steps: 0,
            max_stride: 3,
            ..opts
        },
        |_| {},
    )
    .unwrap();
    assert_eq!(r3.train_pairs, report.train_pairs + 1);
    assert_eq!(r3.val_pairs, report.val_pairs);
}

/// Every variable of `vm`, by name, as raw f32 values.
fn weights(vm: &VarMap) -> Vec<(String, Vec<f32>)> {
    let mut w: Vec<_> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            )
        })
        .collect();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    w
}

/// Builds a model from seeded weights, trains it three steps (each step's pairs over `shards` threads) and returns
/// its weights.
fn trained_from_seed<M: gaptdar::contracts::Trainable + Sync>(
    build: impl Fn(VarBuilder) -> M,
    seed: u64,
    batch_size: usize,
    shards: usize,
) -> Vec<(String, Vec<f32>)> {
    let vm = VarMap::new();
    let model = build(gaptdar::nn::init::seeded_var_builder(
        &vm,
        seed,
        DType::F32,
        &Device::Cpu,
    ));
    let replicas = parallel::replicas(&vm, shards - 1, DType::F32, &Device::Cpu, |vb| {
        Ok(build(vb))
    })
    .unwrap();
    let opts = TrainOptions {
        steps: 3,
        batch_size,
        lr: 3e-3,
        warmup_steps: 1,
        val_every: 100,
        seed,
        ..TrainOptions::default()
    };
    train_data_parallel(&model, &vm, &replicas, &[fixture()], &opts, |_| {}).unwrap();
    for (_, r) in &replicas {
        let (a, b) = (weights(r), weights(&vm));
        let differ: Vec<&str> = a
            .iter()
            .zip(&b)
            // Bit patterns: the refiner's mesh-head BatchNorm carries NaN running variances (docs/bad-input.md).
            .filter(|(x, y)| {
                x.0 != y.0
                    || x.1
                        .iter()
                        .map(|v| v.to_bits())
                        .ne(y.1.iter().map(|v| v.to_bits()))
            })
            .map(|(x, _)| x.0.as_str())
            .collect();
        assert!(
            a.len() == b.len() && differ.is_empty(),
            "a replica's variables left the model's: {differ:?}"
        );
    }
    weights(&vm)
}

#[test]
fn the_same_seed_trains_the_same_weights() {
    let gt = |vb: VarBuilder| {
        let mut cfg = Config::tiny();
        cfg.fusion.num_points = SIZES.num_points;
        cfg.fusion.num_mesh_queries = SIZES.num_mesh_queries;
        GarmentTracking::new(&cfg, vb).unwrap()
    };
    let gd = |vb: VarBuilder| {
        let mut cfg = gaptdar::models::gaptdar::Config::tiny();
        cfg.fusion.num_points = SIZES.num_points;
        cfg.fusion.num_mesh_queries = SIZES.num_mesh_queries;
        gaptdar::models::gaptdar::GaptDar::new(&cfg, vb).unwrap()
    };
    let a = trained_from_seed(gt, 11, 2, 1);
    assert_eq!(
        a,
        trained_from_seed(gt, 11, 2, 1),
        "GarmentTracking: same seed, other weights"
    );
    assert_ne!(a, trained_from_seed(gt, 12, 2, 1));
    let b = trained_from_seed(gd, 11, 2, 1);
    assert_eq!(
        b,
        trained_from_seed(gd, 11, 2, 1),
        "GaPT-DAR: same seed, other weights"
    );
    // Two shards of two pairs: deterministic too, and another network than one shard of four (BatchNorm per shard:
    // the shard count is a recipe). Compared bit for bit, so that a NaN would count as equal to itself.
    let bits = |w: Vec<(String, Vec<f32>)>| -> Vec<(String, Vec<u32>)> {
        w.into_iter()
            .map(|(n, v)| (n, v.into_iter().map(f32::to_bits).collect()))
            .collect()
    };
    let sharded = bits(trained_from_seed(gt, 11, 4, 2));
    assert_eq!(
        sharded,
        bits(trained_from_seed(gt, 11, 4, 2)),
        "GarmentTracking, two shards: same seed, other weights"
    );
    assert_ne!(sharded, bits(trained_from_seed(gt, 11, 4, 1)));
}

/// A model whose loss is a mean over pairs with nothing batch-coupled (a linear map of frame k's points onto
/// frame k+1's GT NOCS), plus a BatchNorm whose output the loss ignores, so the sharded step must give the
/// unsharded step's gradient and the running mean of all the step's rows.
struct LinearProbe {
    weight: candle_core::Tensor,
    bn: candle_nn::BatchNorm,
}

impl LinearProbe {
    fn new(vb: VarBuilder) -> Self {
        LinearProbe {
            weight: vb
                .get_with_hints((3, 3), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)
                .unwrap(),
            bn: candle_nn::batch_norm(3, 1e-5, vb.pp("bn")).unwrap(),
        }
    }
}

impl gaptdar::contracts::Trainable for LinearProbe {
    fn pair_sizes(&self) -> PairSizes {
        SIZES
    }
    fn loss_t(
        &self,
        batch: &gaptdar::contracts::PairBatch,
        train: bool,
    ) -> gaptdar::Result<(candle_core::Tensor, Vec<(&'static str, f32)>)> {
        use candle_core::{ModuleT, Tensor};
        let rows =
            |v: &[[f32; 3]]| Tensor::from_vec(v.concat(), (v.len(), 3), &Device::Cpu).unwrap();
        let x = rows(&batch.pos1);
        let mse = (x.matmul(&self.weight)? - rows(&batch.gt_nocs2))?
            .sqr()?
            .mean_all()?;
        let ignored = (self.bn.forward_t(&x, train)?.sum_all()? * 0.0)?;
        let loss = (mse + ignored)?;
        let value = loss.to_scalar::<f32>()?;
        Ok((loss, vec![("mse", value)]))
    }
}

#[test]
fn a_sharded_step_gives_the_unsharded_gradient_and_running_mean() {
    let opts = TrainOptions {
        steps: 3,
        batch_size: 8,
        lr: 1e-2,
        warmup_steps: 1,
        val_every: 100,
        seed: 4,
        ..TrainOptions::default()
    };
    let run = |shards: usize| {
        let vm = VarMap::new();
        let model = LinearProbe::new(gaptdar::nn::init::seeded_var_builder(
            &vm,
            7,
            DType::F32,
            &Device::Cpu,
        ));
        let replicas = parallel::replicas(&vm, shards - 1, DType::F32, &Device::Cpu, |vb| {
            Ok(LinearProbe::new(vb))
        })
        .unwrap();
        let mut losses = Vec::new();
        let report = train_data_parallel(&model, &vm, &replicas, &[fixture()], &opts, |p| {
            losses.push(p.loss)
        })
        .unwrap();
        assert_eq!(report.shards, shards);
        // Every replica ends with the model's running statistics.
        for (_, r) in &replicas {
            let a = r.data().lock().unwrap()["bn.running_var"]
                .as_tensor()
                .to_vec1::<f32>()
                .unwrap();
            let b = vm.data().lock().unwrap()["bn.running_var"]
                .as_tensor()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(a, b);
        }
        (weights(&vm), losses)
    };
    let (one, losses_one) = run(1);
    let (two, losses_two) = run(2);
    let (four, _) = run(4);
    for (shards, other) in [(2, &two), (4, &four)] {
        for ((name, a), (_, b)) in one.iter().zip(other.iter()) {
            if name == "bn.running_var" {
                continue; // per-shard variances leave out the between-shard spread (docs/models.md, "Data-parallel steps")
            }
            let gap = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max);
            assert!(gap < 1e-5, "{shards} shards: {name} differs by {gap}");
        }
    }
    for (a, b) in losses_one.iter().zip(&losses_two) {
        assert!((a - b).abs() < 1e-5 * a.abs().max(1.0), "losses {a} vs {b}");
    }
    // The weights moved, so the comparison is not of the initial draw with itself.
    let vm = VarMap::new();
    let _ = LinearProbe::new(gaptdar::nn::init::seeded_var_builder(
        &vm,
        7,
        DType::F32,
        &Device::Cpu,
    ));
    let start = weights(&vm);
    let at = start.iter().position(|(n, _)| n == "weight").unwrap();
    // A shard of one pair is refused (its per-pair BatchNorm would see one row).
    let vm = VarMap::new();
    let model = LinearProbe::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu));
    let r = parallel::replica_varmap(&vm).unwrap();
    let replica = LinearProbe::new(VarBuilder::from_varmap(&r, DType::F32, &Device::Cpu));
    let small = TrainOptions {
        batch_size: 3,
        ..opts.clone()
    };
    let e = train_data_parallel(&model, &vm, &[(replica, r)], &[fixture()], &small, |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least 4 pairs"), "{e}");
    // A replica that shares everything (a clone) or nothing (its own draw) is refused.
    let vm = VarMap::new();
    let model = LinearProbe::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu));
    let own = VarMap::new();
    let strangers = [
        (
            LinearProbe::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)),
            vm.clone(),
        ),
        (
            LinearProbe::new(VarBuilder::from_varmap(&own, DType::F32, &Device::Cpu)),
            own.clone(),
        ),
    ];
    for (stranger, fault) in strangers
        .into_iter()
        .zip(["shares the running statistic", "own copy"])
    {
        let e = train_data_parallel(&model, &vm, &[stranger], &[fixture()], &opts, |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains(fault), "{e}");
    }
    let moved = start[at]
        .1
        .iter()
        .zip(&one[at].1)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(moved > 1e-3, "training moved the weight by {moved}");
}
