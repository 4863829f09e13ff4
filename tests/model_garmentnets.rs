//! GarmentNets: each stage learns one frame (stage 2 with stage 1 frozen), save → load is bit-identical, the
//! winding-number targets come from the root's stored volume, and bad input gets typed errors.

use candle_core::{DType, Device};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use gaptdar::contracts::PoseTracker;
use gaptdar::contracts::Trainable;
use gaptdar::data::{Dataset, WindingVolume};
use gaptdar::models::garmentnets::{Config, GarmentNets, Stage};
use gaptdar::track::{track_video, TrackOptions};
use gaptdar::train::{pair_batch, Augment};
use std::path::PathBuf;

fn fixture_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt")
}

fn fixture() -> Dataset {
    Dataset::open(fixture_root()).unwrap()
}

fn test_config() -> Config {
    let mut c = Config::tiny();
    c.num_points = 256;
    c.num_mesh_queries = 256;
    c.training.volume_queries.count = 256;
    c.inference.surface_resolution = 24;
    c
}

/// A model drawn from a fixed seed (`nn::init::seeded_var_builder`), so that the training bars below do not depend on
/// candle's unseeded initialisation.
fn model(cfg: &Config) -> (GarmentNets, VarMap) {
    let vm = VarMap::new();
    let m = GarmentNets::new(
        cfg,
        gaptdar::nn::init::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu),
    )
    .unwrap();
    (m, vm)
}

fn fit(
    model: &GarmentNets,
    vm: &VarMap,
    batch: &gaptdar::contracts::PairBatch,
    steps: usize,
) -> (f32, f32) {
    let mut opt = candle_nn::AdamW::new(
        vm.all_vars(),
        candle_nn::ParamsAdamW {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let first = model.loss(batch).unwrap().0.to_scalar::<f32>().unwrap();
    for _ in 0..steps {
        let (l, _) = model.loss(batch).unwrap();
        opt.backward_step(&l).unwrap();
    }
    (
        first,
        model.loss(batch).unwrap().0.to_scalar::<f32>().unwrap(),
    )
}

#[test]
fn both_stages_overfit_one_frame_and_stage_two_leaves_stage_one_alone() {
    let ds = fixture();
    let cfg = test_config();
    let (mut model, vm) = model(&cfg);

    // Stage 1: cross-entropy over 64 bins per axis.
    let batch = pair_batch(&ds, 1, model.pair_sizes(), 5, Augment::RELEASED).unwrap();
    assert!(
        batch.volume_queries.is_empty(),
        "stage 1 draws no volume targets"
    );
    let (first, last) = fit(&model, &vm, &batch, 80);
    eprintln!("stage 1: {first} -> {last}");
    assert!(
        last.is_finite() && last * 10.0 < first,
        "stage 1 loss {first} -> {last}"
    );

    // Stage 2: winding number + warp, stage 1 frozen.
    model.set_stage(Stage::Volume);
    let batch = pair_batch(&ds, 1, model.pair_sizes(), 5, Augment::RELEASED).unwrap();
    assert_eq!(
        batch.volume_queries.len(),
        cfg.training.volume_queries.count
    );
    let logits = |m: &GarmentNets| {
        m.canonical(&batch.pos2, &batch.rgb2, 1, false)
            .unwrap()
            .logits
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let before = logits(&model);
    let (first, last) = fit(&model, &vm, &batch, 80);
    eprintln!("stage 2: {first} -> {last}");
    assert!(
        last.is_finite() && last * 10.0 < first,
        "stage 2 loss {first} -> {last}"
    );
    assert_eq!(before, logits(&model), "stage 2 must not change stage 1");

    // Save → load: identical tracking, surfaces included.
    let dir = tempfile::tempdir().unwrap();
    gaptdar::hub::save(dir.path(), &cfg, &vm, "card").unwrap();
    let mut loaded =
        GarmentNets::from_pretrained(dir.path().to_str().unwrap(), &Device::Cpu).unwrap();
    let mut original = model.clone();
    let opts = TrackOptions::default().with_sizes(model.sizes().unwrap());
    let video = &ds.videos()[0];
    original.set_surface_extraction(true);
    loaded.set_surface_extraction(true);
    let a = track_video(&ds, video, &mut original, &opts).unwrap();
    let b = track_video(&ds, video, &mut loaded, &opts).unwrap();
    assert!(!a.frames.is_empty());
    for (x, y) in a.frames.iter().zip(&b.frames) {
        assert_eq!(x.prediction, y.prediction);
        assert!(
            x.prediction.surface.is_some(),
            "surface extraction was asked for"
        );
    }
    assert_eq!(format!("{:?}", a.records), format!("{:?}", b.records)); // NaN-safe
    assert!(a.records.iter().all(|r| r.surface_chamf.is_some()));
}

#[test]
fn winding_targets_come_from_the_stored_volume() {
    let ds = fixture();
    let mut cfg = test_config();
    cfg.training.volume_queries.near_surface_fraction = 0.5;
    let (mut model, _) = model(&cfg);
    model.set_stage(Stage::Volume);
    let batch = pair_batch(&ds, 1, model.pair_sizes(), 3, Augment::NONE).unwrap();
    // The fixture stores a 128³ placeholder field (a block of ones, mean 1/64), not the sheet's winding number.
    let stored = WindingVolume::read(&fixture_root().join("instances/00001"))
        .unwrap()
        .unwrap();
    assert_eq!(stored.res, 128);
    let mean = stored.values.iter().map(|&v| v as f64).sum::<f64>() / stored.values.len() as f64;
    assert!((mean - 1.0 / 64.0).abs() < 1e-9, "{mean}");
    for (q, w) in batch.volume_queries.iter().zip(&batch.volume_wnf) {
        assert!(q.iter().all(|x| (0.0..=1.0).contains(x)));
        assert_eq!(*w, stored.sample(*q));
    }
    // Same seed, same targets.
    let again = pair_batch(&ds, 1, model.pair_sizes(), 3, Augment::NONE).unwrap();
    assert_eq!(batch.volume_queries, again.volume_queries);
}

#[test]
fn bad_input_gets_typed_errors() {
    let ds = fixture();
    let cfg = test_config();
    let (mut model, _) = model(&cfg);
    let mut batch = pair_batch(&ds, 1, model.pair_sizes(), 5, Augment::RELEASED).unwrap();
    batch.pos2[3][1] = f32::NAN;
    let e = model.loss(&batch).unwrap_err().to_string();
    assert!(e.contains("not finite"), "{e}");
    batch.pos2.pop();
    let e = model.loss(&batch).unwrap_err().to_string();
    assert!(e.contains("rows"), "{e}");
    // A tracking observation of the wrong size.
    let opts = TrackOptions::default();
    let e = track_video(&ds, &ds.videos()[0], &mut model, &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("expects 256 points"), "{e}");
    // A config that names another model.
    let mut other = cfg.clone();
    other.model = "garmenttracking".into();
    let vm = VarMap::new();
    assert!(GarmentNets::new(
        &other,
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)
    )
    .is_err());
}

#[test]
fn generated_roots_store_each_instances_winding_volume() {
    use gaptdar::data::{Category, Task};
    let dir = tempfile::tempdir().unwrap();
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 3;
    g.seed = 7;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    let root = dir.path().join("Tshirt");
    gaptdar::synth::output::write_root(&root, Category::Shirt, &[video]).unwrap();
    let ds = Dataset::open(&root).unwrap();
    let instance = &ds.instances()[0];
    let stored = WindingVolume::read(&root.join("instances").join(instance))
        .unwrap()
        .expect("the generator writes instances/<id>/volume/nocs_winding_number_field/64");
    assert_eq!(stored.res, gaptdar::synth::output::WINDING_VOLUME_RES);
    let frame = ds.read_frame(0).unwrap();
    // The stored field is the winding number of the instance's canonical mesh (tree, ≤ 5e-3 from exact).
    let mesh = gaptdar::geom::TriMesh {
        verts: frame.mesh.nocs_verts.clone(),
        faces: frame.mesh.faces.clone(),
    };
    let r = stored.res;
    for &(x, y, z) in &[
        (5usize, 40usize, 33usize),
        (32, 32, 32),
        (60, 3, 17),
        (20, 50, 31),
    ] {
        let p = [x, y, z].map(|i| i as f32 / (r - 1) as f32);
        let exact = gaptdar::geom::winding::winding_number_exact(&mesh, p);
        let v = stored.values[(x * r + y) * r + z];
        assert!(
            (v - exact).abs() < 5e-3,
            "({x},{y},{z}): stored {v}, exact {exact}"
        );
    }
    // About 1 inside the sewn body, about 0 at the cube's corners, far from the garment (an open mesh's field
    // is not confined to [0, 1] near its openings, so only these two ends are asserted).
    let max = stored.values.iter().cloned().fold(f32::MIN, f32::max);
    assert!(max > 0.8, "max {max}");
    for c in 0..8 {
        let i = [c & 4, c & 2, c & 1].map(|b| if b > 0 { r - 1 } else { 0 });
        let v = stored.values[(i[0] * r + i[1]) * r + i[2]];
        assert!(v.abs() < 0.05, "corner {i:?}: {v}");
    }
    // The dataset serves the stored volume (the same values), not a recomputed one.
    let served = ds.winding_volume(instance, &frame.mesh, 8).unwrap();
    assert_eq!(served.res, r);
    assert_eq!(served.values, stored.values);
}

#[test]
fn canonical_yaw_makes_the_estimate_independent_of_the_garments_yaw() {
    use gaptdar::data::sample::rotate_y;
    let ds = fixture();
    let cfg = test_config();
    assert!(cfg.canonical_yaw);
    let (net, _) = model(&cfg);
    let batch = pair_batch(&ds, 1, net.pair_sizes(), 5, Augment::NONE).unwrap();
    let queries = &batch.gt_mesh_nocs;
    let logits = |m: &GarmentNets, pos: &[[f32; 3]]| -> Vec<f32> {
        m.canonical(pos, &batch.rgb2, 1, false)
            .unwrap()
            .logits
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let max_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let (l0, a) = (
        logits(&net, &batch.pos2),
        net.infer(&batch.pos2, &batch.rgb2, queries, false).unwrap(),
    );
    // Without it the network sees the turn (an untrained network only faintly: compare against that).
    let mut plain = cfg.clone();
    plain.canonical_yaw = false;
    let (m2, _) = model(&plain);
    let seen = max_diff(
        &logits(&m2, &batch.pos2),
        &logits(&m2, &rotate_y(&batch.pos2, 1.3)),
    );
    assert!(seen > 1e-5, "logits differ by only {seen}");
    for angle in [0.7f32, 2.9, -1.6] {
        let turned = rotate_y(&batch.pos2, angle);
        // The same canonical estimate (logits equal up to float rounding) ...
        let d = max_diff(&l0, &logits(&net, &turned));
        eprintln!("angle {angle}: {d} (without canonical yaw: {seen})");
        assert!(
            d * 20.0 < seen,
            "angle {angle}: logits differ by {d}, without canonical yaw {seen}"
        );
        // ... and the complete garment turned with the input.
        let b = net.infer(&turned, &batch.rgb2, queries, false).unwrap();
        let want = rotate_y(&a.mesh_points, angle);
        let err = want
            .iter()
            .zip(&b.mesh_points)
            .map(|(w, g)| (0..3).map(|k| (w[k] - g[k]).abs()).fold(0f32, f32::max))
            .fold(0f32, f32::max);
        assert!(err < 1e-4, "angle {angle}: positions differ by {err} m");
    }
}

#[test]
fn the_decoded_field_is_the_winding_number_decoder_on_the_grid() {
    let cfg = test_config();
    let (m, vm) = model(&cfg);
    // trained-looking BatchNorm statistics, so that folding them into the maps is exercised
    {
        use rand::{Rng, SeedableRng};
        let mut r = rand::rngs::StdRng::seed_from_u64(3);
        let data = vm.data().lock().unwrap();
        let mut named: Vec<_> = data.iter().collect();
        named.sort_by(|a, b| a.0.cmp(b.0)); // the map's order is not seeded
        for (name, var) in named {
            if !name.contains(".bn.") {
                continue;
            }
            let (lo, hi) = if name.ends_with("running_var") {
                (0.2f32, 3.0)
            } else {
                (-1.0, 1.0)
            };
            let v: Vec<f32> = (0..var.elem_count())
                .map(|_| r.random_range(lo..hi))
                .collect();
            var.set(&candle_core::Tensor::from_vec(v, var.shape(), var.device()).unwrap())
                .unwrap();
        }
    }
    let frame = fixture().read_frame(0).unwrap();
    let n = cfg.num_points;
    let pos: Vec<[f32; 3]> = frame.points.iter().take(n).copied().collect();
    let rgb = vec![[0.5f32; 3]; pos.len()];
    let c = m.canonical(&pos, &rgb, 1, false).unwrap();
    let nocs =
        gaptdar::nn::bins::to_rows(&gaptdar::nn::bins::decode_bins(&c.logits).unwrap()).unwrap();
    let confidence = gaptdar::models::garmentnets::bin_confidence(&c.logits).unwrap();
    let volume = m.feature_volume(&c, &nocs, &confidence, false).unwrap();
    let field = m.decode_field(&volume).unwrap();
    let r = cfg.inference.surface_resolution;
    let step = 1.0 / (r - 1) as f32;
    let grid: Vec<[f32; 3]> = (0..r * r * r)
        .map(|i| [i / (r * r), (i / r) % r, i % r].map(|v| v as f32 * step))
        .collect();
    let want = m
        .winding_number(&volume, &grid, false)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(field.len(), want.len());
    let scale = want.iter().fold(0f32, |a, v| a.max(v.abs()));
    let spread =
        want.iter().fold(f32::MAX, |a, v| a.min(*v)) - want.iter().fold(f32::MIN, |a, v| a.max(*v));
    assert!(
        scale > 0.05 && spread.abs() > 1e-3,
        "a degenerate field: {scale} {spread}"
    );
    for (i, (a, b)) in field.iter().zip(&want).enumerate() {
        assert!(
            (a - b).abs() <= 1e-5 * scale.max(1.0),
            "grid point {i}: {a} vs {b}"
        );
    }
    // a batch of two volumes is refused (the surface is one frame's)
    let two = candle_core::Tensor::cat(&[&volume, &volume], 0).unwrap();
    assert!(m.decode_field(&two).is_err());
}
