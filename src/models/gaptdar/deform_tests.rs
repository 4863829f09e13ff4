//! The residual switches against the plain computation on the same weights, and the coverage fit.
use super::*;
use crate::geom::local_frame::{fit_clouds, LocalFrame};
use crate::geom::rotate_y;
use crate::models::gaptdar::Config;
use candle_nn::{VarBuilder, VarMap};

fn model(svd_prior: bool, residual: bool, vm: &VarMap) -> GaptDar {
    let mut cfg = Config::tiny();
    cfg.vote_svd_prior = svd_prior;
    // the plain sum and random residuals (the unsigned prior and the zero start have tests of their own)
    cfg.vote_prior_unsigned = false;
    cfg.vote_zero_init = false;
    cfg.vote_residual_bound = 0.0;
    cfg.depth_residual = residual;
    GaptDar::new(&cfg, VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu)).unwrap()
}

/// A `tiny()` model with `edit` applied to its config, on fresh variables (returned to set or read them).
fn tiny_with(edit: fn(&mut Config)) -> (VarMap, Config, GaptDar) {
    let vm = VarMap::new();
    let mut cfg = Config::tiny();
    edit(&mut cfg);
    let net = GaptDar::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    (vm, cfg, net)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

fn cloud(n: usize, tilt: f32, seed: f32) -> Vec<[f32; 3]> {
    // points on the plane y = tilt·x (+ a little deterministic noise off it)
    (0..n)
        .map(|i| {
            let (x, z) = (
                ((i as f32 * 0.37 + seed).sin()) * 0.3,
                ((i as f32 * 0.73).cos()) * 0.2,
            );
            [x, tilt * x + 0.002 * (i as f32).sin(), z]
        })
        .collect()
}

/// The votes of one pair in world coordinates (its local frame the world's).
fn world_votes(
    net: &GaptDar,
    features: &Tensor,
    pos2: &Tensor,
    aligned: &Tensor,
    queries: &Tensor,
) -> (Tensor, Tensor) {
    net.votes(
        features,
        pos2,
        aligned,
        queries,
        &[LocalFrame::WORLD],
        false,
    )
    .unwrap()
}

#[test]
fn svd_prior_adds_each_streams_svd_normal_to_the_normal_votes_only() {
    let vm = VarMap::new();
    let (plain, prior) = (model(false, false, &vm), model(true, false, &vm));
    let dev = Device::Cpu;
    let (n, m) = (64, 48);
    let f = plain.cfg.fusion.feature_dim;
    let features = Tensor::randn(0f32, 1.0, (1, n, f), &dev).unwrap();
    let (pts, mesh) = (cloud(n, 0.5, 0.1), cloud(m, -0.2, 0.7));
    let pos2 = rows(&pts, 1, &dev).unwrap();
    let aligned = rows(&mesh, 1, &dev).unwrap();
    let queries = Tensor::rand(0f32, 1.0, (1, m, 3), &dev).unwrap();
    let a = world_votes(&plain, &features, &pos2, &aligned, &queries);
    let b = world_votes(&prior, &features, &pos2, &aligned, &queries);
    for ((va, vb), p) in [(&a.0, &b.0, &pts), (&a.1, &b.1, &mesh)].map(|(x, y, p)| ((x, y), p)) {
        let u = Plane::svd(p).unwrap().normal();
        let d: Vec<Vec<Vec<f32>>> = (vb - va).unwrap().to_vec3().unwrap();
        for row in &d[0] {
            for k in 0..3 {
                assert!((row[k] - u[k]).abs() < 1e-5, "{row:?} vs {u:?}");
            }
            assert!(row[3..].iter().all(|x| x.abs() < 1e-6), "{row:?}");
        }
    }
}

#[test]
fn zero_initialised_votes_give_each_streams_svd_plane() {
    let vm = VarMap::new();
    let mut cfg = Config::tiny();
    cfg.vote_zero_init = true;
    let net = GaptDar::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    assert!(net.cfg.vote_svd_prior);
    let dev = Device::Cpu;
    let (n, m) = (64, 48);
    let features = Tensor::randn(0f32, 1.0, (1, n, net.cfg.fusion.feature_dim), &dev).unwrap();
    let (pts, mesh) = (cloud(n, 0.5, 0.1), cloud(m, -0.2, 0.7));
    let pos2 = rows(&pts, 1, &dev).unwrap();
    let aligned = rows(&mesh, 1, &dev).unwrap();
    let queries = Tensor::rand(0f32, 1.0, (1, m, 3), &dev).unwrap();
    let votes = world_votes(&net, &features, &pos2, &aligned, &queries);
    for (raw, p) in [(&votes.0, &pts), (&votes.1, &mesh)] {
        let pt = rows(p, 1, &dev).unwrap();
        let (normal, _) = vote_plane(&pt, &VoteHeads::from_raw(raw).unwrap()).unwrap();
        let got: Vec<f32> = normal.flatten_all().unwrap().to_vec1().unwrap();
        let want = crate::geom::plane::orient_up(Plane::svd(p).unwrap().normal().map(f64::from));
        let angle = got
            .iter()
            .zip(want)
            .map(|(a, b)| f64::from(*a) * b)
            .sum::<f64>()
            .clamp(-1.0, 1.0)
            .acos();
        assert!(angle < 1e-3, "voted {got:?} vs SVD {want:?}");
        // and the offsets and heat logits start at zero
        let rest: Vec<Vec<Vec<f32>>> = raw.narrow(2, 3, 4).unwrap().to_vec3().unwrap();
        assert!(rest[0].iter().flatten().all(|x| *x == 0.0));
    }
}

/// Votes of `net` for the cloud `pts` (observed) and `mesh` turned by `yaw` about +Y, each stream's frame fitted as
/// the fusion stage fits it; the same features and queries for every yaw (the fused features are yaw-invariant).
fn turned_votes(
    net: &GaptDar,
    features: &Tensor,
    queries: &Tensor,
    pts: &[[f32; 3]],
    mesh: &[[f32; 3]],
    yaw: f32,
) -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    let (pts, mesh) = (rotate_y(pts, yaw), rotate_y(mesh, yaw));
    let (_, frames) = fit_clouds(&pts, 1, true, true);
    let pos2 = rows(&pts, 1, &dev).unwrap();
    let aligned = rows(&mesh, 1, &dev).unwrap();
    net.votes(features, &pos2, &aligned, queries, &frames, false)
        .unwrap()
}

#[test]
fn votes_in_the_local_frame_turn_with_the_garment() {
    let vm = VarMap::new();
    let mut cfg = Config::tiny();
    assert!(cfg.votes_local_frame && cfg.vote_svd_prior);
    // random residuals: zero ones turn trivially
    cfg.vote_zero_init = false;
    let local = GaptDar::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    cfg.votes_local_frame = false;
    let world = GaptDar::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let dev = Device::Cpu;
    let (n, m) = (64, 48);
    let features = Tensor::randn(0f32, 1.0, (1, n, cfg.fusion.feature_dim), &dev).unwrap();
    let queries = Tensor::rand(0f32, 1.0, (1, m, 3), &dev).unwrap();
    // an elongated, tilted cloud: its canonical yaw is well defined
    let (pts, mesh) = (cloud(n, 0.5, 0.1), cloud(m, -0.2, 0.7));
    let yaw = 1.1f32;
    // worst disagreement between the votes of the turned garment and the turned votes of the garment
    let gap = |net: &GaptDar| -> f32 {
        let (a0, a1) = turned_votes(net, &features, &queries, &pts, &mesh, 0.0);
        let (b0, b1) = turned_votes(net, &features, &queries, &pts, &mesh, yaw);
        let mut worst = 0f32;
        for (a, b) in [(a0, b0), (a1, b1)] {
            let a: Vec<Vec<f32>> = a.squeeze(0).unwrap().to_vec2().unwrap();
            let b: Vec<Vec<f32>> = b.squeeze(0).unwrap().to_vec2().unwrap();
            for (ra, rb) in a.iter().zip(&b) {
                let want_n = rotate_y(&[[ra[0], ra[1], ra[2]]], yaw)[0];
                let want_o = rotate_y(&[[ra[3], ra[4], ra[5]]], yaw)[0];
                let want = [want_n.as_slice(), want_o.as_slice(), &ra[6..]].concat();
                for (w, g) in want.iter().zip(rb) {
                    worst = worst.max((w - g).abs());
                }
            }
        }
        worst
    };
    let (equivariant, not) = (gap(&local), gap(&world));
    assert!(equivariant < 1e-4, "local-frame votes off by {equivariant}");
    // the check can fail: task-space votes do not turn with the garment
    assert!(not > 1e-2, "task-space votes turned too ({not})");
}

#[test]
fn layer_depth_l1_is_the_mean_l1_and_trains_the_head_alone() {
    let (vm, cfg, net) = tiny_with(|c| c.layer_depth = true);
    let dev = Device::Cpu;
    let head = net
        .layer_head
        .as_ref()
        .expect("layer_depth builds the head");
    let c = cfg.pointnet2d[1];
    let x = candle_core::Var::randn(0f32, 1.0, (1, 4, c + 5), &dev).unwrap();
    // depths 1, 2, −3, 0.5 against 0, 4, −4, −1 (cm): errors 1, −2, 1, 1.5, mean |·| = 5.5 / 4
    let depth = candle_core::Var::new(&[[[1.0f32], [2.0], [-3.0], [0.5]]], &dev).unwrap();
    let gt = Tensor::new(&[[[0.0f32], [4.0], [-4.0], [-1.0]]], &dev).unwrap();
    let l = layer_depth_l1(head, x.as_tensor(), depth.as_tensor(), &gt).unwrap();
    assert!((l.to_scalar::<f32>().unwrap() - 1.375).abs() < 1e-6);
    let grads = l.backward().unwrap();
    // Nothing reaches the map's read-out or the head's inputs (the mesh features and the map behind them).
    assert!(grads.get(depth.as_tensor()).is_none(), "read-out detached");
    assert!(grads.get(x.as_tensor()).is_none(), "inputs detached");
    // The zero-initialised last layer: residual 0, tanh' = 1, so d/dbias = mean sign(error) = (1 − 1 + 1 + 1) / 4,
    // the same pull however large each error.
    let bias = vm.data().lock().unwrap()["layer_head.layers.2.bias"].clone();
    let g = grads.get(bias.as_tensor()).expect("the head learns");
    let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
    assert!((g[0] - 0.5).abs() < 1e-6, "{g:?}");
}

#[test]
fn layer_depth_starts_at_the_map_and_is_bounded() {
    let (vm, cfg, net) = tiny_with(|c| c.layer_depth = true);
    let dev = Device::Cpu;
    let (n, m) = (60, 40);
    let c = cfg.pointnet2d[1];
    let sw2 = Tensor::rand(-0.9f32, 0.9, (1, n, 2), &dev).unwrap();
    let point_nocs = Tensor::rand(0f32, 1.0, (1, n, 3), &dev).unwrap();
    let queries = Tensor::rand(0f32, 1.0, (1, m, 3), &dev).unwrap();
    let fm = Tensor::randn(0f32, 1.0, (1, m, c), &dev).unwrap();
    let warped = Tensor::rand(-0.9f32, 0.9, (1, m, 2), &dev).unwrap();
    let depth = Tensor::rand(-5f32, 5.0, (1, m, 1), &dev).unwrap();
    let x = net
        .layer_inputs(&sw2, &point_nocs, &queries, &warped, &fm, &depth)
        .unwrap();
    let head = net
        .layer_head
        .as_ref()
        .expect("layer_depth builds the head");
    let run = || layer_depth(head, &x, depth.clone()).unwrap();
    // The last layer starts at zero: the map's depth alone.
    assert_eq!(max_abs_diff(&run(), &depth), 0.0);
    // The disagreement channels: one observed point with NOCS (0.2, 0.4, 0.6) and a query warped onto it with NOCS
    // (0.5, 0.5, 0.5) read (0.3, 0.1, −0.1); a query far from it reads its own NOCS (nothing observed there) and
    // zero density.
    let one = Tensor::new(&[[[0.1f32, -0.2]]], &dev).unwrap();
    let one_nocs = Tensor::new(&[[[0.2f32, 0.4, 0.6]]], &dev).unwrap();
    let q = Tensor::new(&[[[0.5f32, 0.5, 0.5], [0.5, 0.5, 0.5]]], &dev).unwrap();
    let at = Tensor::new(&[[[0.1f32, -0.2], [0.8, 0.8]]], &dev).unwrap();
    let f2 = Tensor::zeros((1, 2, c), DType::F32, &dev).unwrap();
    let d2 = Tensor::zeros((1, 2, 1), DType::F32, &dev).unwrap();
    let x: Vec<Vec<f32>> = net
        .layer_inputs(&one, &one_nocs, &q, &at, &f2, &d2)
        .unwrap()
        .squeeze(0)
        .unwrap()
        .to_vec2()
        .unwrap();
    let near = &x[0][c..c + 4];
    for (got, want) in near.iter().zip([0.3f32, 0.1, -0.1]) {
        assert!((got - want).abs() < 1e-5, "{near:?}");
    }
    assert!(
        near[3] > 0.1,
        "density where the point was splatted: {near:?}"
    );
    let far = &x[1][c..c + 4];
    assert_eq!(far, &[0.5, 0.5, 0.5, 0.0], "{far:?}");
    // A saturated head moves each query by the bound exactly, never more.
    let vars = vm.data().lock().unwrap();
    vars["layer_head.layers.2.bias"]
        .set(&Tensor::new(&[1e3f32], &dev).unwrap())
        .unwrap();
    drop(vars);
    let moved: Vec<Vec<f32>> = (run() - &depth)
        .unwrap()
        .squeeze(0)
        .unwrap()
        .to_vec2()
        .unwrap();
    for d in &moved {
        assert!((d[0] - LAYER_DEPTH_CM).abs() < 1e-4, "{d:?}");
    }
    // Without the switch there is no head (checkpoints before it load as they were trained).
    let mut off = Config::tiny();
    off.layer_depth = false;
    let off = GaptDar::new(
        &off,
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &dev),
    )
    .unwrap();
    assert!(off.layer_head.is_none());
}

#[test]
fn query_residual_starts_at_zero_and_is_bounded() {
    let (vm, cfg, net) = tiny_with(|c| c.query_residual = true);
    let dev = Device::Cpu;
    let m = 40;
    let c = cfg.pointnet2d[1];
    let fm = Tensor::randn(0f32, 1.0, (1, m, c), &dev).unwrap();
    let warped = Tensor::rand(-0.9f32, 0.9, (1, m, 2), &dev).unwrap();
    let depth = Tensor::rand(-5f32, 5.0, (1, m, 1), &dev).unwrap();
    // The last layer starts at zero: the TPS and the map alone.
    let (w0, d0) = net
        .query_offsets(&fm, warped.clone(), depth.clone())
        .unwrap();
    assert_eq!(max_abs_diff(&w0, &warped), 0.0);
    assert_eq!(max_abs_diff(&d0, &depth), 0.0);
    // A saturated head moves each query by the bounds exactly, never more.
    let vars = vm.data().lock().unwrap();
    vars["query_head.layers.2.bias"]
        .set(&Tensor::new(&[1e3f32, -1e3, 1e3], &dev).unwrap())
        .unwrap();
    drop(vars);
    let (w1, d1) = net
        .query_offsets(&fm, warped.clone(), depth.clone())
        .unwrap();
    let dw: Vec<Vec<f32>> = (&w1 - &warped)
        .unwrap()
        .squeeze(0)
        .unwrap()
        .to_vec2()
        .unwrap();
    let dd: Vec<Vec<f32>> = (&d1 - &depth)
        .unwrap()
        .squeeze(0)
        .unwrap()
        .to_vec2()
        .unwrap();
    for (a, d) in dw.iter().zip(&dd) {
        assert!(
            (a[0] - 0.1).abs() < 1e-5 && (a[1] + 0.1).abs() < 1e-5,
            "{a:?}"
        );
        assert!((d[0] - 2.0).abs() < 1e-4, "{d:?}");
    }
    // Without the switch there is no head (old checkpoints load as they were trained).
    let plain = model(false, false, &vm);
    assert!(plain.query_head.is_none());
}

#[test]
fn depth_residual_adds_the_splatted_observed_depth() {
    let vm = VarMap::new();
    let (plain, residual) = (model(false, false, &vm), model(false, true, &vm));
    let dev = Device::Cpu;
    let (n, m) = (80, 30);
    // observed (a, b, d) in metres and their normalised (a, b); warped queries and their features
    let sw = Tensor::rand(-0.5f32, 0.5, (1, n, 3), &dev).unwrap();
    let sw2 = (sw.narrow(2, 0, 2).unwrap() * 1.5).unwrap();
    let warped = Tensor::rand(-0.9f32, 0.9, (1, m, 2), &dev).unwrap();
    let c = plain.cfg.pointnet2d[1];
    let fm = Tensor::randn(0f32, 1.0, (1, m, c), &dev).unwrap();
    let (map_a, _) = plain.depth_map(&sw, &sw2, &warped, &fm).unwrap();
    let (map_b, _) = residual.depth_map(&sw, &sw2, &warped, &fm).unwrap();
    let hw = plain.cfg.depth_grid;
    let vals = Tensor::cat(
        &[
            (sw.narrow(2, 2, 1).unwrap() * 100.0).unwrap(),
            Tensor::ones((1, n, 1), DType::F32, &dev).unwrap(),
        ],
        2,
    )
    .unwrap();
    let (mean, _) = splat_bilinear(&sw2, &vals, &GridBox::unit(), hw, hw)
        .unwrap()
        .mean(1e-3)
        .unwrap();
    let want = mean.narrow(1, 0, 1).unwrap();
    let diff = max_abs_diff(&(map_b - map_a).unwrap(), &want);
    assert!(diff < 1e-4, "{diff}");
    // and the observed depth is not zero (the comparison is not vacuous)
    assert!(
        want.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 1.0
    );
}

/// A regular n × n grid over [−h, h]², as (1, n², 2).
fn grid(n: usize, h: f32) -> Tensor {
    let v: Vec<f32> = (0..n * n)
        .flat_map(|k| {
            let (i, j) = (k / n, k % n);
            let at = |t: usize| -h + 2.0 * h * t as f32 / (n - 1) as f32;
            [at(i), at(j)]
        })
        .collect();
    Tensor::from_vec(v, (1, n * n, 2), &Device::Cpu).unwrap()
}

/// Mean distance from each row of `from` to its nearest row of `to` (both (1, K, 2)).
fn directed(from: &Tensor, to: &Tensor) -> f32 {
    let (a, b) = (to_rows2(from).unwrap(), to_rows2(to).unwrap());
    a.iter()
        .map(|p| {
            b.iter()
                .map(|q| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
                .fold(f32::MAX, f32::min)
        })
        .sum::<f32>()
        / a.len() as f32
}

#[test]
fn coverage_fit_spreads_the_queries_over_the_footprint_and_keeps_a_covering_warp() {
    let vm = VarMap::new();
    let gd = model(true, true, &vm);
    let g2 = gd.cfg.tps_grid * gd.cfg.tps_grid;
    let zero = Tensor::zeros((1, g2, 2), DType::F32, &Device::Cpu).unwrap();
    // Queries on [−0.5, 0.5]², observed points on [−0.8, 0.8]²: the identity warp leaves the rim uncovered.
    let (sm2, sw2) = (grid(12, 0.5), grid(15, 0.8));
    let before = directed(&sw2, &gd.tps.warp(&sm2, &zero).unwrap());
    let theta = gd
        .coverage_fit(&sw2, &sm2, zero.clone(), 5, &[0.4])
        .unwrap();
    let warped = gd.tps.warp(&sm2, &theta).unwrap();
    let after = directed(&sw2, &warped);
    assert!(after < 0.4 * before, "completeness {before} -> {after}");
    // ... without pushing queries out of it (accuracy stays within the point spacing, 0.11)
    assert!(
        directed(&warped, &sw2) < 0.08,
        "{}",
        directed(&warped, &sw2)
    );
    // A warp that already covers the footprint (queries = observed points) is a fixed point.
    let theta = gd
        .coverage_fit(&sw2, &sw2, zero.clone(), 5, &[0.4])
        .unwrap();
    assert!(
        max_abs_diff(&theta, &zero) < 1e-4,
        "{}",
        max_abs_diff(&theta, &zero)
    );
}

#[test]
fn an_unsigned_prior_gives_the_same_votes_for_either_sign_of_the_svd_normal() {
    let dev = Device::Cpu;
    let residual = Tensor::new(
        &[[[0.3f32, 0.1, -0.2], [0.0, 0.0, 0.0], [-0.1, 0.4, 0.05]]],
        &dev,
    )
    .unwrap();
    let s = Tensor::new(&[[[0.0f32, 0.6, 0.8]; 3]], &dev).unwrap();
    let neg = s.neg().unwrap();
    let unsigned = |p: &Tensor| add_prior(&residual, p, true).unwrap();
    let votes: Vec<Vec<f32>> = unsigned(&s).squeeze(0).unwrap().to_vec2().unwrap();
    // r·s = 0.06 − 0.16 < 0: −s; a zero residual: +s; r·s = 0.28 > 0: +s
    let want = [[0.3, -0.5, -1.0], [0.0, 0.6, 0.8], [-0.1, 1.0, 0.85]];
    for (got, want) in votes.iter().zip(want) {
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{votes:?}");
        }
    }
    // the second row differs (the zero residual's tie goes to the prior as given); the others do not
    let flipped: Vec<Vec<f32>> = unsigned(&neg).squeeze(0).unwrap().to_vec2().unwrap();
    for i in [0, 2] {
        assert_eq!(votes[i], flipped[i]);
    }
    // the signed sum is not sign-free: it can fail
    let a = add_prior(&residual, &s, false).unwrap();
    let b = add_prior(&residual, &neg, false).unwrap();
    assert!(max_abs_diff(&a, &b) > 1.0);
}

#[test]
fn a_bounded_residual_is_the_residual_near_zero_and_never_beyond_the_bound() {
    let dev = Device::Cpu;
    let x = Tensor::new(&[-50f32, -0.3, -0.001, 0.0, 0.002, 0.05, 7.0], &dev).unwrap();
    let y: Vec<f32> = bounded(&x, 0.1).unwrap().to_vec1().unwrap();
    let xs: Vec<f32> = x.to_vec1().unwrap();
    for (a, b) in xs.iter().zip(&y) {
        assert!(b.abs() <= 0.1 + 1e-7, "{b}");
        assert_eq!(a.signum(), b.signum());
        assert!((b - 0.1 * (a / 0.1).tanh()).abs() < 1e-6);
    }
    assert!((y[2] - -0.001).abs() < 1e-6 && (y[4] - 0.002).abs() < 1e-6);
    assert!((y[0] + 0.1).abs() < 1e-6 && (y[6] - 0.1).abs() < 1e-6);
    // β = 0: unbounded
    assert_eq!(bounded(&x, 0.0).unwrap().to_vec1::<f32>().unwrap(), xs);
}

#[test]
fn deform_on_features_lets_the_deformation_loss_reach_the_fused_features() {
    for on in [false, true] {
        let vm = VarMap::new();
        let mut cfg = Config::tiny();
        cfg.deform_on_features = on;
        let net =
            GaptDar::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        // The regressor's last layer starts at zero (θ = its start), which would stop every gradient: draw it.
        for (name, var) in vm.data().lock().unwrap().iter() {
            if name.starts_with("regressor.") {
                var.set(&var.randn_like(0.0, 0.1).unwrap()).unwrap();
            }
        }
        let dev = Device::Cpu;
        let (n, m) = (64, 48);
        let features =
            candle_core::Var::randn(0f32, 1.0, (1, n, cfg.fusion.feature_dim), &dev).unwrap();
        let sw2 = Tensor::rand(-0.9f32, 0.9, (1, n, 2), &dev).unwrap();
        let sm2 = Tensor::rand(-0.9f32, 0.9, (1, m, 2), &dev).unwrap();
        let point_nocs = Tensor::rand(0f32, 1.0, (1, n, 3), &dev).unwrap();
        let queries = Tensor::rand(0f32, 1.0, (1, m, 3), &dev).unwrap();
        let (theta, _) = net
            .tps_theta(
                &sw2,
                &sm2,
                &point_nocs,
                &queries,
                features.as_tensor(),
                None,
                true,
            )
            .unwrap();
        let grads = theta.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let reached = grads.get(features.as_tensor()).map(|g| {
            g.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        });
        if on {
            assert!(reached.is_some_and(|g| g > 0.0), "{reached:?}");
        } else {
            assert!(reached.is_none(), "{reached:?}");
        }
    }
}

#[test]
fn coverage_ridge_is_checked_where_inference_options_are_set() {
    let (_vm, cfg, mut net) = tiny_with(|_| {});
    // absent: the start's ridge, as before the option existed; it round-trips through config.json as absent
    assert_eq!(cfg.inference.coverage_ridge, None);
    let json = serde_json::to_value(cfg.inference).unwrap();
    assert!(json.get("coverage_ridge").is_none(), "{json}");
    for bad in [0.0, -0.1, f32::NAN, f32::INFINITY] {
        let opts = crate::models::gaptdar::InferenceOptions {
            coverage_ridge: Some(bad),
            ..cfg.inference
        };
        let err = net.set_inference(opts).unwrap_err().to_string();
        assert!(err.contains("coverage_ridge"), "{bad}: {err}");
    }
    // a bad option leaves the model as it was; a good one is taken
    assert_eq!(net.config().inference.coverage_ridge, None);
    let good = crate::models::gaptdar::InferenceOptions {
        coverage_ridge: Some(0.05),
        ..cfg.inference
    };
    net.set_inference(good).unwrap();
    assert_eq!(net.config().inference.coverage_ridge, Some(0.05));
}
