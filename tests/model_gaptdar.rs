//! GaPT-DAR: a small model learns one frame pair, save → load is bit-identical, every ablation tracks through
//! the shared loop, and bad batches get typed errors.

use candle_core::{DType, Device};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use gaptdar::contracts::PoseTracker;
use gaptdar::contracts::{PairBatch, Trainable};
use gaptdar::data::Dataset;
use gaptdar::models::gaptdar::{Config, Deformation, GaptDar, Projection};
use gaptdar::track::{track_video, TrackOptions};
use gaptdar::train::{pair_batch, Augment};
use std::path::PathBuf;

fn fixture() -> Dataset {
    Dataset::open(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt"),
    )
    .unwrap()
}

fn test_config() -> Config {
    let mut c = Config::tiny();
    c.fusion.num_points = 256;
    c.fusion.num_mesh_queries = 256;
    c.training.gt_plane_candidates = 64;
    c.training.gt_plane_resolution = 32;
    c
}

/// A model drawn from a fixed seed (`nn::init::seeded_var_builder`), so that the training test below does not
/// depend on candle's unseeded initialisation.
fn model(cfg: &Config) -> (GaptDar, VarMap) {
    let vm = VarMap::new();
    let vb = gaptdar::nn::init::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu);
    let m = GaptDar::new(cfg, vb).unwrap();
    (m, vm)
}

#[test]
fn overfits_one_pair_and_round_trips_through_a_checkpoint() {
    let ds = fixture();
    // The model's own loss (without the auxiliary direct3d head, which only serves the ablation).
    let mut cfg = test_config();
    cfg.training.aux_direct_head = false;
    let (model, vm) = model(&cfg);
    let batch = pair_batch(&ds, 1, model.pair_sizes(), 5, Augment::RELEASED).unwrap();
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let l0 = model.forward_train(&batch).unwrap();
    let first = l0.total.to_scalar::<f32>().unwrap();
    let mut last = first;
    for _ in 0..60 {
        let l = model.forward_train(&batch).unwrap();
        last = l.total.to_scalar::<f32>().unwrap();
        opt.backward_step(&l.total).unwrap();
    }
    let terms = model.forward_train(&batch).unwrap().terms;
    eprintln!("loss {first} -> {last}; {:?} -> {terms:?}", l0.terms);
    // ≥ 5×: the SVD-prior votes and the observed-depth residual start the loss lower than plain heads would.
    // Measured with the seeded draw of `model` (seed 0): 13.95 → 2.45 (5.7×, two threads), → 2.71 (5.2×, one);
    // with candle's unseeded initialisation before session 15, 4.98–12× (a CI run failed this bar at 4.98×).
    assert!(
        last.is_finite() && last * 5.0 < first,
        "loss {first} -> {last}"
    );
    // The deformation terms themselves fall, not only the fusion stage's.
    let get = |t: &[(&str, f32)], k: &str| t.iter().find(|x| x.0 == k).unwrap().1;
    assert!(
        get(&terms, "gd") < 0.5 * get(&l0.terms, "gd"),
        "{:?} -> {terms:?}",
        l0.terms
    );

    let dir = tempfile::tempdir().unwrap();
    let ck = gaptdar::hub::save(dir.path(), &cfg, &vm, "card").unwrap();
    let mut loaded = GaptDar::from_pretrained(dir.path().to_str().unwrap(), &Device::Cpu).unwrap();
    let mut original = model.clone();
    let opts = TrackOptions {
        max_refine_mesh_step: 1,
        ..TrackOptions::default()
    }
    .with_sizes(original.sizes().unwrap());
    let a = track_video(&ds, &ds.videos()[0], &mut original, &opts).unwrap();
    let b = track_video(&ds, &ds.videos()[0], &mut loaded, &opts).unwrap();
    assert_eq!(a.records, b.records, "save → load changes the outputs");
    // A GarmentTracking checkpoint is refused by name.
    assert!(ck
        .config::<gaptdar::models::garmenttracking::Config>()
        .is_err());
}

#[test]
fn every_ablation_tracks_and_bad_batches_are_typed_errors() {
    let ds = fixture();
    let cfg = test_config();
    let (base, _vm) = model(&cfg);
    for (p, d) in [
        (Projection::Voting, Deformation::Tps2d),
        (Projection::Svd, Deformation::Tps2d),
        (Projection::Xoz, Deformation::Tps2d),
        (Projection::Voting, Deformation::Direct3d),
    ] {
        let mut m = base.clone().with_ablation(p, d);
        let opts = TrackOptions::default().with_sizes(m.sizes().unwrap());
        let run = track_video(&ds, &ds.videos()[0], &mut m, &opts).unwrap();
        assert!(
            run.records
                .iter()
                .all(|r| r.d_corr.is_finite() && r.d_nocs.is_finite()),
            "{p:?} {d:?}"
        );
        assert_eq!(m.name(), "gaptdar");
    }
    // A batch without GT plane targets (built by hand) cannot be trained on.
    let mut b = pair_batch(&ds, 1, base.pair_sizes(), 1, Augment::NONE).unwrap();
    b.gt_planes.clear();
    let e = base.forward_train(&b).unwrap_err();
    assert!(e.to_string().contains("pair_batch"), "{e}");
    // NaN input is refused before the network runs.
    let mut nan = pair_batch(&ds, 1, base.pair_sizes(), 1, Augment::NONE).unwrap();
    nan.pos2[3][1] = f32::NAN;
    assert!(base
        .forward_train(&nan)
        .unwrap_err()
        .to_string()
        .contains("not finite"));
    let _ = PairBatch::default();
}

#[test]
fn both_models_share_one_fusion_stage() {
    // GarmentTracking's stages 1–2 and GaPT-DAR's §4.1 are one implementation on one config: built on the same
    // variables (tensor names predictor.*, refiner.* in both) they give identical outputs for the same batch.
    let ds = fixture();
    let mut gt_cfg = gaptdar::models::garmenttracking::Config::tiny();
    gt_cfg.fusion.num_points = 256;
    gt_cfg.fusion.num_mesh_queries = 256;
    let cfg = test_config();
    // One preset: the same fusion config and decoding in both models' tiny() (GarmentTracking's run T1).
    assert_eq!(
        cfg.fusion, gt_cfg.fusion,
        "the presets' fusion stages drifted apart"
    );
    assert_eq!(cfg.inference.decoding, gt_cfg.inference.decoding);
    assert!(cfg.fusion.canonical_yaw && cfg.fusion.nocs_logit_prior > 0.0);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let gt = gaptdar::models::garmenttracking::GarmentTracking::new(&gt_cfg, vb.clone()).unwrap();
    let before = vm.all_vars().len();
    let gd = GaptDar::new(&cfg, vb).unwrap();
    let gt_names: Vec<String> = vm
        .data()
        .lock()
        .unwrap()
        .keys()
        .filter(|k| k.starts_with("predictor.") || k.starts_with("refiner."))
        .cloned()
        .collect();
    assert!(gt_names.len() > 20, "{}", gt_names.len());
    assert!(vm.all_vars().len() > before, "GaPT-DAR adds its own heads");
    let batch = pair_batch(&ds, 1, gd.pair_sizes(), 3, Augment::RELEASED).unwrap();
    let (a, b) = (
        gt.fusion().forward(&batch, false).unwrap(),
        gd.fusion().forward(&batch, false).unwrap(),
    );
    let same = |x: &candle_core::Tensor, y: &candle_core::Tensor| {
        assert_eq!(x.dims(), y.dims());
        let d = (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
    };
    same(&a.logits, &b.logits);
    same(&a.refined_logits, &b.refined_logits);
    same(&a.refined_mesh_nocs, &b.refined_mesh_nocs);
    same(&a.features, &b.features);
    // And the outputs depend on the weights (the comparison is not vacuous).
    let other = VarMap::new();
    let gt2 = gaptdar::models::garmenttracking::GarmentTracking::new(
        &gt_cfg,
        VarBuilder::from_varmap(&other, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let c = gt2.fusion().forward(&batch, false).unwrap();
    let d = (&a.logits - &c.logits)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(d > 0.0);
}

#[test]
fn aux_warp_field_trains_the_fusion_stage_as_garmenttracking_does() {
    // With `aux_warp_field`, GaPT-DAR's loss reaches its fusion stage through exactly GarmentTracking's terms
    // (CE, refined CE, mesh NOCS, warp field; the voting, TPS and depth heads see it detached or not at all), and a
    // seeded draw builds the fusion stage and the warp field first in both models: same seed, same weights, same
    // gradients. Without the switch the fusion stage's gradient differs (the comparison is not vacuous).
    use candle_core::{Tensor, Var};
    use std::collections::HashMap;
    let ds = fixture();
    let mut gt_cfg = gaptdar::models::garmenttracking::Config::tiny();
    gt_cfg.fusion.num_points = 256;
    gt_cfg.fusion.num_mesh_queries = 256;
    let mut cfg = test_config();
    cfg.aux_warp_field = Some(gt_cfg.warp.clone());
    let seeded =
        |vm: &VarMap| gaptdar::nn::init::seeded_var_builder(vm, 7, DType::F32, &Device::Cpu);
    let (vm_gt, vm_gd, vm_off) = (VarMap::new(), VarMap::new(), VarMap::new());
    let gt =
        gaptdar::models::garmenttracking::GarmentTracking::new(&gt_cfg, seeded(&vm_gt)).unwrap();
    let gd = GaptDar::new(&cfg, seeded(&vm_gd)).unwrap();
    let off = GaptDar::new(&test_config(), seeded(&vm_off)).unwrap();
    let batch = pair_batch(&ds, 1, gd.pair_sizes(), 3, Augment::RELEASED).unwrap();
    let shared = |vm: &VarMap| -> HashMap<String, Var> {
        vm.data()
            .lock()
            .unwrap()
            .iter()
            .filter(|(k, _)| {
                ["predictor.", "refiner.", "warp."]
                    .iter()
                    .any(|p| k.starts_with(p))
            })
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    };
    let (vars_gt, vars_gd, vars_off) = (shared(&vm_gt), shared(&vm_gd), shared(&vm_off));
    assert_eq!(vars_gt.len(), vars_gd.len());
    assert!(vars_gt.keys().any(|k| k.starts_with("warp.")));
    let max_abs = |t: &Tensor| {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    for (k, v) in &vars_gt {
        let d = max_abs(&(v.as_tensor() - vars_gd[k].as_tensor()).unwrap());
        assert_eq!(d, 0.0, "{k}: the seeded draws differ");
    }
    let grads = |m: &dyn Trainable| m.loss_t(&batch, true).unwrap().0.backward().unwrap();
    let (g_gt, g_gd, g_off) = (grads(&gt), grads(&gd), grads(&off));
    let (mut worst, mut off_diff, mut compared) = (0f32, 0f32, 0);
    for (k, v) in &vars_gt {
        let Some(a) = g_gt.get(v.as_tensor()) else {
            continue;
        };
        let b = g_gd
            .get(vars_gd[k].as_tensor())
            .expect("GaPT-DAR's fusion stage gets a gradient");
        let scale = max_abs(a).max(1e-6);
        worst = worst.max(max_abs(&(a - b).unwrap()) / scale);
        compared += 1;
        if let Some(c) = vars_off.get(k).and_then(|v| g_off.get(v.as_tensor())) {
            off_diff = off_diff.max(max_abs(&(a - c).unwrap()) / scale);
        }
    }
    eprintln!(
        "{compared} tensors: relative gradient gap {worst:.2e} (without the switch {off_diff:.2e})"
    );
    assert!(compared > 20, "{compared}");
    assert!(worst < 1e-4, "relative gradient gap {worst}");
    assert!(
        off_diff > 1e-2,
        "without the switch the gradients agree too: {off_diff}"
    );
}
