//! GarmentTracking: a tiny model learns one frame pair, save → load is bit-identical, and it tracks through
//! the shared loop.

use candle_core::{DType, Device};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use gaptdar::data::sample::SurfaceSamples;
use gaptdar::data::Dataset;
use gaptdar::models::garmenttracking::{Batch, Config, GarmentTracking};
use gaptdar::track::{sample_frame, track_video, PoseTracker, TrackOptions};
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
    c
}

fn pair_batch(ds: &Dataset, k: usize, cfg: &Config) -> Batch {
    let (f1, f2) = (ds.read_frame(k).unwrap(), ds.read_frame(k + 1).unwrap());
    let s1 = sample_frame(&f1, 8000, cfg.fusion.voxel_size, cfg.fusion.num_points, 1).unwrap();
    let s2 = sample_frame(&f2, 8000, cfg.fusion.voxel_size, cfg.fusion.num_points, 2).unwrap();
    let q = SurfaceSamples::new(
        &f2.mesh.nocs_verts,
        &f2.mesh.faces,
        cfg.fusion.num_mesh_queries,
        3,
    )
    .unwrap();
    let mesh_nocs = q.eval(&f2.mesh.nocs_verts);
    Batch {
        batch_size: 1,
        pos1: s1.points,
        rgb1: s1.rgb,
        nocs1: s1.gt_nocs,
        pos2: s2.points,
        rgb2: s2.rgb,
        mesh_nocs: mesh_nocs
            .iter()
            .map(|p| p.map(|x| (x - 0.5) * 1.1 + 0.5))
            .collect(),
        gt_nocs2: s2.gt_nocs,
        gt_mesh_nocs: mesh_nocs,
        gt_mesh_points: q.eval(&f2.mesh.verts),
        ..Default::default()
    }
}

#[test]
fn overfits_one_pair_and_round_trips_through_a_checkpoint() {
    let ds = fixture();
    let cfg = test_config();
    let vm = VarMap::new();
    let model =
        GarmentTracking::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let batch = pair_batch(&ds, 1, &cfg);
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let first = model.forward_train(&batch).unwrap();
    let l0 = first.total.to_scalar::<f32>().unwrap();
    let mut last = l0;
    for _ in 0..60 {
        let l = model.forward_train(&batch).unwrap();
        last = l.total.to_scalar::<f32>().unwrap();
        opt.backward_step(&l.total).unwrap();
    }
    eprintln!("loss {l0} -> {last}");
    assert!(last.is_finite() && last * 10.0 < l0, "loss {l0} -> {last}");

    // Save → load → identical inference.
    let dir = tempfile::tempdir().unwrap();
    let ck = gaptdar::hub::save(dir.path(), &cfg, &vm, "card").unwrap();
    let cfg2: Config = ck.config("garmenttracking").unwrap();
    assert_eq!(cfg2, cfg);
    let vm2 = VarMap::new();
    let model2 = GarmentTracking::new(
        &cfg2,
        VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu),
    )
    .unwrap();
    ck.load_weights(&vm2).unwrap();
    let a = model.forward(&batch, false).unwrap();
    let b = model2.forward(&batch, false).unwrap();
    let diff = (a.refined_logits - b.refined_logits)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(diff, 0.0);
    // A checkpoint of another shape is refused with the mismatch listed.
    let mut other = cfg.clone();
    other.fusion.feature_dim = 32;
    let vm3 = VarMap::new();
    GarmentTracking::new(
        &other,
        VarBuilder::from_varmap(&vm3, DType::F32, &Device::Cpu),
    )
    .unwrap();
    assert!(matches!(
        ck.load_weights(&vm3),
        Err(gaptdar::Error::WeightsMismatch { .. })
    ));
}

#[test]
fn tracks_through_the_shared_loop() {
    let ds = fixture();
    let cfg = test_config();
    let vm = VarMap::new();
    let mut model =
        GarmentTracking::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    assert_eq!(model.name(), "garmenttracking");
    let opts = TrackOptions {
        num_points: cfg.fusion.num_points,
        num_mesh_queries: cfg.fusion.num_mesh_queries,
        voxel_size: cfg.fusion.voxel_size,
        max_refine_mesh_step: 1,
        ..TrackOptions::default()
    };
    let run = track_video(&ds, &ds.videos()[0], &mut model, &opts).unwrap();
    assert_eq!(run.records.len(), 2);
    assert!(run
        .records
        .iter()
        .all(|r| r.d_nocs.is_finite() && r.d_corr.is_finite()));
    let run2 = track_video(&ds, &ds.videos()[0], &mut model, &opts).unwrap();
    assert_eq!(run.records, run2.records, "deterministic on CPU");
    // Wrong sizes are a typed error naming the expected sizes.
    let e = track_video(
        &ds,
        &ds.videos()[0],
        &mut model,
        &TrackOptions {
            num_points: 100,
            ..opts
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("expects 256 points"), "{e}");
}

#[test]
fn search_prior_widens_the_search_embedding() {
    let mut cfg = test_config();
    cfg.fusion.search_nocs_prior = true;
    let vm = VarMap::new();
    GarmentTracking::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    // The search positional embedding reads [xyz, prior NOCS]: 6 inputs.
    let name = "predictor.transformer.decoder.self_posembed.position_embedding_head.0.weight";
    let w = vm.data().lock().unwrap()[name].as_tensor().dims().to_vec();
    assert_eq!(w, vec![cfg.fusion.d_model, 6]);
    // A checkpoint without the prior does not load into a model with it: the embedding is mis-shaped.
    let mut plain = test_config();
    plain.fusion.search_nocs_prior = false;
    let vm0 = VarMap::new();
    GarmentTracking::new(
        &plain,
        VarBuilder::from_varmap(&vm0, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let ck = gaptdar::hub::save(dir.path(), &plain, &vm0, "card").unwrap();
    match ck.load_weights(&vm) {
        Err(gaptdar::Error::WeightsMismatch { mis_shaped, .. }) => {
            assert!(mis_shaped.iter().any(|m| m.0 == name), "{mis_shaped:?}")
        }
        other => panic!("expected WeightsMismatch, got {other:?}"),
    }
}

#[test]
fn canonical_yaw_makes_the_loss_independent_of_the_garments_yaw() {
    use gaptdar::data::sample::rotate_y;
    let ds = fixture();
    let loss = |cfg: &Config, angle: f32| -> f32 {
        let vm = VarMap::new();
        let m = GarmentTracking::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))
            .unwrap();
        // Identical weights for every call: fill every variable deterministically, in name order.
        let data = vm.data().lock().unwrap();
        let mut named: Vec<_> = data.iter().collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        for (i, (_, v)) in named.iter().enumerate() {
            let n = v.elem_count();
            let vals: Vec<f32> = (0..n)
                .map(|j| (((j * 31 + i * 17) % 97) as f32 / 97.0 - 0.5) * 0.2)
                .collect();
            v.set(&candle_core::Tensor::from_vec(vals, v.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
        let mut b = pair_batch(&ds, 1, cfg);
        b.pos1 = rotate_y(&b.pos1, angle);
        b.pos2 = rotate_y(&b.pos2, angle);
        b.gt_mesh_points = rotate_y(&b.gt_mesh_points, angle);
        m.forward_train(&b)
            .unwrap()
            .total
            .to_scalar::<f32>()
            .unwrap()
    };
    let cfg = test_config();
    assert!(cfg.canonical_yaw);
    // Without it a turn changes the loss (faintly, with these weights: compare against that).
    let mut plain = cfg.clone();
    plain.canonical_yaw = false;
    let seen = (loss(&plain, 0.0) - loss(&plain, 0.9)).abs();
    assert!(seen > 0.0);
    let base = loss(&cfg, 0.0);
    for angle in [0.9f32, -2.2] {
        let d = (loss(&cfg, angle) - base).abs();
        eprintln!("angle {angle}: {d} (without canonical yaw: {seen})");
        assert!(
            d * 10.0 < seen,
            "angle {angle}: loss moves by {d}, without canonical yaw by {seen}"
        );
    }
}
