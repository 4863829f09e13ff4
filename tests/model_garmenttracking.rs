//! GarmentTracking: a tiny model learns one frame pair, save → load is bit-identical, and it tracks through
//! the shared loop.

use candle_core::{DType, Device};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use gaptdar::contracts::PoseTracker;
use gaptdar::data::sample::sample_frame;
use gaptdar::data::sample::SurfaceSamples;
use gaptdar::data::Dataset;
use gaptdar::models::fusion::{Batch, NocsDecoding, NocsHead};
use gaptdar::models::garmenttracking::{Config, GarmentTracking};
use gaptdar::track::{track_video, TrackOptions};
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
    // A fixed draw (`nn::init::seeded_var_builder`), so that the 10× bar below does not depend on candle's unseeded
    // initialisation.
    let model = GarmentTracking::new(
        &cfg,
        gaptdar::nn::init::seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu),
    )
    .unwrap();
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
    let cfg2: Config = ck.config().unwrap();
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
    assert!(cfg.fusion.canonical_yaw);
    // Without it a turn changes the loss (faintly, with these weights: compare against that).
    let mut plain = cfg.clone();
    plain.fusion.canonical_yaw = false;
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

/// Sets every variable whose name starts with `prefix` to zero; returns how many there were.
fn zero_vars(vm: &VarMap, prefix: &str) -> usize {
    let data = vm.data().lock().unwrap();
    let mut count = 0;
    for (name, v) in data.iter() {
        if name.starts_with(prefix) {
            v.set(&v.as_tensor().zeros_like().unwrap()).unwrap();
            count += 1;
        }
    }
    count
}

#[test]
fn logit_prior_peaks_at_the_bin_of_the_previous_nocs() {
    use gaptdar::models::fusion::nocs_log_prior;
    use gaptdar::nn::bins::nocs_bin;
    let bins = 64;
    let nocs: Vec<[f32; 3]> = (0..200)
        .map(|i| {
            // Inside [0, 1): at exactly 1 the top two bins' centres tie (bin 63 holds only p ≥ 1).
            let t = i as f32 / 199.0 * 0.995;
            [t, (t * 7.3).fract(), (0.999 - t * 0.5).max(0.0)]
        })
        .collect();
    // One row of bins·3 values per point, and the first argmax of one axis' column.
    let table = |sigma: f64, eps: f64| {
        let prior = nocs_log_prior(&nocs, bins, sigma, eps, 2, &Device::Cpu).unwrap();
        assert_eq!(prior.dims(), &[2, 100, bins, 3]);
        prior
            .reshape((nocs.len(), bins * 3))
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
    };
    let argmax = |col: &[f32]| {
        (0..bins)
            .max_by(|&x, &y| col[x].total_cmp(&col[y]).then(y.cmp(&x)))
            .unwrap()
    };
    let v = table(0.05, 0.0);
    for (i, p) in nocs.iter().enumerate() {
        for a in 0..3 {
            let col: Vec<f32> = (0..bins).map(|j| v[i][j * 3 + a]).collect();
            assert_eq!(
                argmax(&col),
                nocs_bin(p[a], bins),
                "point {i} axis {a}: {}",
                p[a]
            );
            // The naive formula at an arbitrary bin.
            let c = (17.0 + 0.5) / 63.0;
            let want = -(c - p[a] as f64).powi(2) / (2.0 * 0.05 * 0.05);
            assert!(
                (col[17] as f64 - want).abs() < 1e-4,
                "{} vs {want}",
                col[17]
            );
        }
    }
    // The robust mixture: the naive ln((1 − ε)·g_j/Σg + ε/bins), the same argmax, far bins at ≈ ln(ε/bins).
    let (sigma, eps) = (0.02, 0.15);
    let robust = table(sigma, eps);
    for (i, p) in nocs.iter().enumerate() {
        for a in 0..3 {
            let g: Vec<f64> = (0..bins)
                .map(|j| {
                    let c = (j as f64 + 0.5) / 63.0;
                    (-(c - p[a] as f64).powi(2) / (2.0 * sigma * sigma)).exp()
                })
                .collect();
            let z: f64 = g.iter().sum();
            for j in 0..bins {
                let want = ((1.0 - eps) * g[j] / z + eps / bins as f64).ln();
                let got = robust[i][j * 3 + a] as f64;
                assert!(
                    (got - want).abs() < 1e-4,
                    "point {i} axis {a} bin {j}: {got} vs {want}"
                );
            }
            let col: Vec<f32> = (0..bins).map(|j| robust[i][j * 3 + a]).collect();
            assert_eq!(
                argmax(&col),
                nocs_bin(p[a], bins),
                "robust: point {i} axis {a}"
            );
            let floor = (eps / bins as f64).ln() as f32;
            assert!(col.iter().all(|&v| v >= floor - 1e-4));
        }
    }
}

#[test]
fn with_a_zero_head_the_logit_prior_carries_the_nearest_previous_nocs() {
    use gaptdar::nn::bins::{decode_bins, nocs_bin, to_rows};
    let ds = fixture();
    let cfg = test_config();
    assert!(cfg.fusion.nocs_logit_prior > 0.0);
    let vm = VarMap::new();
    let m =
        GarmentTracking::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    assert!(zero_vars(&vm, "predictor.nocs_layer.") > 0);
    let b = pair_batch(&ds, 1, &cfg);
    let got = to_rows(&decode_bins(&m.forward(&b, false).unwrap().logits).unwrap()).unwrap();
    let carried = gaptdar::geom::knn::propagate(&b.pos1, &b.nocs1, &b.pos2).unwrap();
    for (g, c) in got.iter().zip(&carried) {
        for a in 0..3 {
            let want = nocs_bin(c[a], 64) as f32 / 63.0;
            assert!((g[a] - want).abs() < 1e-6, "{g:?} vs {c:?}");
        }
    }
    // Without the prior the same zero head predicts bin 0 everywhere (argmax of equal logits).
    let mut plain = cfg.clone();
    plain.fusion.nocs_logit_prior = 0.0;
    let vm0 = VarMap::new();
    let m0 = GarmentTracking::new(
        &plain,
        VarBuilder::from_varmap(&vm0, DType::F32, &Device::Cpu),
    )
    .unwrap();
    zero_vars(&vm0, "predictor.nocs_layer.");
    let flat = to_rows(&decode_bins(&m0.forward(&b, false).unwrap().logits).unwrap()).unwrap();
    assert!(flat.iter().all(|p| *p == [0.0; 3]));
}

/// The kernel base, naively: the k NOCS-nearest points by brute force, Gaussian weights, and the nearest gap.
fn naive_base(
    nocs: &[[f32; 3]],
    pos: &[[f32; 3]],
    q: [f32; 3],
    k: usize,
    sigma: f64,
) -> ([f64; 3], f64) {
    let d = |a: [f32; 3]| {
        (0..3)
            .map(|i| (a[i] as f64 - q[i] as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let mut order: Vec<usize> = (0..nocs.len()).collect();
    order.sort_by(|&a, &b| d(nocs[a]).total_cmp(&d(nocs[b])).then(a.cmp(&b)));
    let d0 = d(nocs[order[0]]);
    let (mut acc, mut wsum) = ([0f64; 3], 0.0);
    for &j in &order[..k] {
        let w = (-(d(nocs[j]).powi(2) - d0 * d0) / (2.0 * sigma * sigma)).exp();
        (0..3).for_each(|a| acc[a] += w * pos[j][a] as f64);
        wsum += w;
    }
    (acc.map(|v| v / wsum), d0)
}

#[test]
fn warp_base_matches_a_naive_kernel_average() {
    use gaptdar::models::garmenttracking::nocs_kernel_base;
    let ds = fixture();
    let cfg = test_config();
    let b = pair_batch(&ds, 1, &cfg);
    // Two batch elements: the pair and the pair with its points reversed.
    let mut nocs = b.gt_nocs2.clone();
    nocs.extend(b.gt_nocs2.iter().rev());
    let mut pos = b.pos2.clone();
    pos.extend(b.pos2.iter().rev());
    let queries: Vec<[f32; 3]> = b
        .gt_mesh_nocs
        .iter()
        .chain(&b.gt_mesh_nocs)
        .copied()
        .collect();
    for (k, sigma) in [(1usize, 0.02f32), (8, 0.02), (8, 1e3)] {
        let (base, gap) = nocs_kernel_base(&nocs, &pos, &queries, 2, k, sigma).unwrap();
        let m = queries.len() / 2;
        for (i, q) in queries.iter().enumerate() {
            let e = i / m;
            let n = nocs.len() / 2;
            let (want, d0) = naive_base(
                &nocs[e * n..(e + 1) * n],
                &pos[e * n..(e + 1) * n],
                *q,
                k,
                sigma as f64,
            );
            assert!((gap[i] as f64 - d0).abs() < 1e-6, "gap {} vs {d0}", gap[i]);
            for a in 0..3 {
                assert!(
                    (base[i][a] as f64 - want[a]).abs() < 1e-5,
                    "k {k} σ {sigma} query {i}: {:?} vs {want:?}",
                    base[i]
                );
            }
        }
    }
}

#[test]
fn with_a_zero_decoder_the_warp_field_places_queries_at_the_base() {
    use gaptdar::models::garmenttracking::nocs_kernel_base;
    let ds = fixture();
    let cfg = test_config();
    assert!(cfg.warp.warp_base_knn > 0);
    let vm = VarMap::new();
    let m =
        GarmentTracking::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    assert!(zero_vars(&vm, "warp.decoder.") > 0);
    let b = pair_batch(&ds, 1, &cfg);
    let out = m.forward(&b, false).unwrap();
    let warped = m
        .warp(&out.features, &b.gt_nocs2, &b.pos2, &b.gt_mesh_nocs, false)
        .unwrap();
    let got = gaptdar::nn::bins::to_rows(&warped).unwrap();
    let (want, _) = nocs_kernel_base(
        &b.gt_nocs2,
        &b.pos2,
        &b.gt_mesh_nocs,
        1,
        cfg.warp.warp_base_knn,
        cfg.warp.warp_base_sigma,
    )
    .unwrap();
    for (g, w) in got.iter().zip(&want) {
        for a in 0..3 {
            assert!((g[a] - w[a]).abs() < 1e-5, "{g:?} vs {w:?}");
        }
    }
}

#[test]
fn new_options_default_off_in_old_configs_and_are_checked() {
    let mut v = serde_json::to_value(Config::tiny()).unwrap();
    for k in [
        "nocs_logit_prior",
        "nocs_prior_floor",
        "warp_base_knn",
        "warp_base_sigma",
        "inference",
    ] {
        assert!(v.as_object_mut().unwrap().remove(k).is_some(), "{k}");
    }
    let old: Config = serde_json::from_value(v).unwrap();
    assert_eq!(old.fusion.nocs_logit_prior, 0.0);
    assert_eq!(old.fusion.nocs_prior_floor, 0.0);
    assert_eq!(old.inference.decoding.soft_decode_window, 0);
    assert_eq!(old.inference.decoding.tracked_nocs_head, NocsHead::Refined);
    assert_eq!(old.inference.decoding.report_decode_window, None);
    assert_eq!(old.warp.warp_base_knn, 0);
    assert_eq!(Config::paper().warp.warp_base_knn, 0);
    assert_eq!(Config::paper().fusion.nocs_logit_prior, 0.0);
    let build = |c: &Config| {
        let vm = VarMap::new();
        GarmentTracking::new(c, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).map(|_| ())
    };
    let mut bad = test_config();
    bad.fusion.nocs_logit_prior = -0.1;
    assert!(
        matches!(build(&bad), Err(gaptdar::Error::Config(m)) if m.contains("nocs_logit_prior"))
    );
    for floor in [1.0, -0.1, f64::NAN] {
        let mut bad = test_config();
        bad.fusion.nocs_prior_floor = floor;
        assert!(
            matches!(build(&bad), Err(gaptdar::Error::Config(m)) if m.contains("nocs_prior_floor")),
            "{floor}"
        );
    }
    let mut bad = test_config();
    bad.inference.decoding.soft_decode_window = bad.fusion.nocs_bins;
    assert!(
        matches!(build(&bad), Err(gaptdar::Error::Config(m)) if m.contains("soft_decode_window"))
    );
    let mut bad = test_config();
    bad.inference.decoding.report_decode_window = Some(bad.fusion.nocs_bins);
    assert!(
        matches!(build(&bad), Err(gaptdar::Error::Config(m)) if m.contains("report_decode_window"))
    );
    let mut bad = test_config();
    bad.warp.warp_base_sigma = 0.0;
    assert!(matches!(build(&bad), Err(gaptdar::Error::Config(m)) if m.contains("warp_base_sigma")));
}

#[test]
fn soft_decoding_matches_a_naive_windowed_mean() {
    use gaptdar::nn::bins::{decode_bins, decode_bins_soft};
    let (b, n, bins) = (2usize, 5usize, 64usize);
    // Deterministic pseudo-random logits with one clear peak per point and axis.
    let mut data = vec![0f32; b * n * bins * 3];
    for (i, v) in data.iter_mut().enumerate() {
        let (point, j, a) = (i / (bins * 3), (i / 3) % bins, i % 3);
        let peak = (point * 13 + a * 29) % bins;
        let noise = ((i as f32 * 0.618).fract() - 0.5) * 0.8;
        *v = -((j as f32 - peak as f32).powi(2)) / 6.0 + noise;
    }
    let logits =
        candle_core::Tensor::from_vec(data.clone(), (b, n, bins, 3), &Device::Cpu).unwrap();
    let argmax = gaptdar::nn::bins::to_rows(&decode_bins(&logits).unwrap()).unwrap();
    for w in [0usize, 1, 3, 63] {
        let got = decode_bins_soft(&logits, w).unwrap();
        assert_eq!(got.len(), b * n);
        for (p, g) in got.iter().enumerate() {
            for a in 0..3 {
                let col: Vec<f64> = (0..bins)
                    .map(|j| data[(p * bins + j) * 3 + a] as f64)
                    .collect();
                let top = (0..bins)
                    .max_by(|&x, &y| col[x].total_cmp(&col[y]).then(y.cmp(&x)))
                    .unwrap();
                assert!((argmax[p][a] - top as f32 / 63.0).abs() < 1e-6);
                let (lo, hi) = (top.saturating_sub(w), (top + w).min(bins - 1));
                let z: f64 = (lo..=hi).map(|j| col[j].exp()).sum();
                let want = (lo..=hi)
                    .map(|j| col[j].exp() * (j as f64 + 0.5) / 63.0)
                    .sum::<f64>()
                    / z;
                let want = want.clamp(0.0, 1.0);
                assert!(
                    (g[a] as f64 - want).abs() < 1e-5,
                    "w {w} point {p} axis {a}: {} vs {want}",
                    g[a]
                );
                if w == 0 {
                    // The argmax bin's centre: half a bin above the released decoding.
                    assert!((g[a] - (top as f32 + 0.5) / 63.0).abs() < 1e-6 || top == 63);
                }
            }
        }
    }
}

#[test]
fn tracked_nocs_heads_decode_their_logits_and_the_ensemble_the_geometric_mean() {
    use gaptdar::models::fusion::Output;
    let (n, bins) = (7usize, 64usize);
    // Two heads with peaks a few bins apart, so the ensemble differs from both.
    let head = |shift: usize, seed: f32| -> Vec<f32> {
        (0..n * bins * 3)
            .map(|i| {
                let (point, j, a) = (i / (bins * 3), (i / 3) % bins, i % 3);
                let peak = ((point * 11 + a * 23 + shift) % (bins - 8)) as f32;
                let noise = ((i as f32 * seed).fract() - 0.5) * 0.6;
                -((j as f32 - peak).powi(2)) / 5.0 + noise
            })
            .collect()
    };
    let (stage1, refined) = (head(0, 0.618), head(3, 0.414));
    let t = |d: &[f32]| candle_core::Tensor::from_vec(d.to_vec(), (1, n, bins, 3), &Device::Cpu);
    let out = Output {
        logits: t(&stage1).unwrap(),
        refined_logits: t(&refined).unwrap(),
        refined_mesh_nocs: candle_core::Tensor::zeros((1, 1, 3), DType::F32, &Device::Cpu).unwrap(),
        features: candle_core::Tensor::zeros((1, n, 1), DType::F32, &Device::Cpu).unwrap(),
    };
    // Naive: per point and axis, the windowed mean of bin centres under the weights `weight(j)`.
    let naive = |weight: &dyn Fn(usize, usize, usize) -> f64, w: usize| -> Vec<[f64; 3]> {
        (0..n)
            .map(|p| {
                [0, 1, 2].map(|a| {
                    let top = (0..bins)
                        .max_by(|&x, &y| {
                            weight(p, x, a).total_cmp(&weight(p, y, a)).then(y.cmp(&x))
                        })
                        .unwrap();
                    let (lo, hi) = (top.saturating_sub(w), (top + w).min(bins - 1));
                    let z: f64 = (lo..=hi).map(|j| weight(p, j, a)).sum();
                    let m: f64 = (lo..=hi)
                        .map(|j| weight(p, j, a) * (j as f64 + 0.5) / 63.0)
                        .sum();
                    (m / z).clamp(0.0, 1.0)
                })
            })
            .collect()
    };
    let softmax = |d: &[f32], p: usize, j: usize, a: usize| -> f64 {
        let at = |j: usize| d[(p * bins + j) * 3 + a] as f64;
        let z: f64 = (0..bins).map(|k| at(k).exp()).sum();
        at(j).exp() / z
    };
    let assert_close = |got: &[[f32; 3]], want: &[[f64; 3]], what: &str| {
        for (p, (g, e)) in got.iter().zip(want).enumerate() {
            for a in 0..3 {
                assert!(
                    (g[a] as f64 - e[a]).abs() < 1e-5,
                    "{what} point {p} axis {a}: {} vs {}",
                    g[a],
                    e[a]
                );
            }
        }
    };
    // A head's weight of bin j for point p, axis a.
    type BinWeight<'a> = Box<dyn Fn(usize, usize, usize) -> f64 + 'a>;
    for w in [1usize, 2] {
        let mut cfg = NocsDecoding {
            soft_decode_window: w,
            ..NocsDecoding::default()
        };
        let cases: [(NocsHead, BinWeight); 3] = [
            (
                NocsHead::Refined,
                Box::new(|p, j, a| softmax(&refined, p, j, a)),
            ),
            (
                NocsHead::Stage1,
                Box::new(|p, j, a| softmax(&stage1, p, j, a)),
            ),
            (
                NocsHead::Ensemble,
                Box::new(|p, j, a| (softmax(&stage1, p, j, a) * softmax(&refined, p, j, a)).sqrt()),
            ),
        ];
        let mut decoded = Vec::new();
        for (h, weight) in &cases {
            cfg.tracked_nocs_head = *h;
            let got = cfg.tracked_point_nocs(&out).unwrap();
            assert_close(&got, &naive(weight.as_ref(), w), &format!("{h:?} w {w}"));
            decoded.push(got);
        }
        assert!(
            decoded[2] != decoded[0] && decoded[2] != decoded[1],
            "the ensemble is its own decoding"
        );
        // Reporting: off, or the same window, reports the tracked NOCS and carries nothing else; window 63 reports
        // the whole expectation of the same head's distribution and carries the tracked NOCS.
        let tracked = cfg.tracked_point_nocs(&out).unwrap();
        for report in [None, Some(w)] {
            cfg.report_decode_window = report;
            assert_eq!(
                cfg.reported_point_nocs(&out, tracked.clone()).unwrap(),
                (tracked.clone(), None)
            );
        }
        cfg.report_decode_window = Some(63);
        let (reported, carried) = cfg.reported_point_nocs(&out, tracked.clone()).unwrap();
        assert_eq!(carried.as_ref(), Some(&tracked));
        assert_close(&reported, &naive(cases[2].1.as_ref(), 63), "report 63,");
        assert_ne!(reported, tracked);
    }
}
