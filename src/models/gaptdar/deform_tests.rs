//! The residual switches against the plain computation on the same weights, and the coverage fit.
use super::*;
use crate::models::gaptdar::Config;
use candle_nn::{VarBuilder, VarMap};

fn model(svd_prior: bool, residual: bool, vm: &VarMap) -> GaptDar {
    let mut cfg = Config::tiny();
    cfg.vote_svd_prior = svd_prior;
    cfg.depth_residual = residual;
    GaptDar::new(&cfg, VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu)).unwrap()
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
    let a = plain
        .votes(&features, &pos2, &aligned, &queries, false)
        .unwrap();
    let b = prior
        .votes(&features, &pos2, &aligned, &queries, false)
        .unwrap();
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
    let votes = net
        .votes(&features, &pos2, &aligned, &queries, false)
        .unwrap();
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

#[test]
fn query_residual_starts_at_zero_and_is_bounded() {
    let vm = VarMap::new();
    let mut cfg = Config::tiny();
    cfg.query_residual = true;
    let net = GaptDar::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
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
