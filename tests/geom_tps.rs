//! The TPS warp of `gaptdar::geom::tps`: identity at θ = 0, exact affine reproduction, interpolation of the
//! control points, agreement with a per-sample TPS solve written out naively, and f64 finite-difference
//! gradients with respect to θ and the points (also at a point on a control point, where U(0) is hit).

mod nn_common;

use candle_core::{DType, Device, Tensor};
use gaptdar::geom::tps::{kernel, Tps};
use nalgebra::{DMatrix, DVector};
use nn_common::{flat, grad_check, rand_t, rand_vec, rng, var};

fn tensor(v: Vec<f64>, shape: &[usize]) -> Tensor {
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Points spread over and slightly beyond [−1, 1]², including control points of a 4 × 4 grid exactly.
fn test_points(seed: u64, b: usize, m: usize) -> Tensor {
    let mut r = rng(seed);
    let mut v: Vec<f64> = rand_vec(&mut r, b * m * 2)
        .iter()
        .map(|x| 1.2 * x)
        .collect();
    v[0] = -1.0;
    v[1] = -1.0;
    v[2] = 1.0 / 3.0;
    v[3] = 1.0;
    tensor(v, &[b, m, 2])
}

#[test]
fn zero_offsets_are_the_identity() {
    for g in [2, 4, 6] {
        let tps = Tps::new(g).unwrap();
        let p = test_points(1, 2, 50);
        let theta = Tensor::zeros((2, g * g, 2), DType::F64, &Device::Cpu).unwrap();
        let out = tps.warp(&p, &theta).unwrap();
        assert_eq!(flat(&out), flat(&p), "g = {g}");
        let p32 = p.to_dtype(DType::F32).unwrap();
        let out32 = tps
            .warp(&p32, &theta.to_dtype(DType::F32).unwrap())
            .unwrap();
        assert_eq!(flat(&out32), flat(&p32), "g = {g}, f32");
    }
}

#[test]
fn affine_offsets_reproduce_the_affine_map() {
    let g = 5;
    let tps = Tps::new(g).unwrap();
    let (a, t) = ([[1.3, -0.4], [0.25, 0.8]], [0.1, -0.35]);
    let affine = |p: [f64; 2]| {
        [
            a[0][0] * p[0] + a[0][1] * p[1] + t[0],
            a[1][0] * p[0] + a[1][1] * p[1] + t[1],
        ]
    };
    // θ_i = A c_i + t − c_i, for two batch elements (the second one the identity)
    let mut theta = Vec::new();
    for c in tps.control_points() {
        let q = affine(*c);
        theta.extend([q[0] - c[0], q[1] - c[1]]);
    }
    theta.extend(vec![0.0; g * g * 2]);
    let theta = tensor(theta, &[2, g * g, 2]);
    let p = test_points(2, 2, 200);
    let out = flat(&tps.warp(&p, &theta).unwrap());
    let inp = flat(&p);
    for i in 0..200 {
        let want = affine([inp[2 * i], inp[2 * i + 1]]);
        for k in 0..2 {
            assert!(
                (out[2 * i + k] - want[k]).abs() < 1e-10,
                "point {i}: {} vs {}",
                out[2 * i + k],
                want[k]
            );
        }
        // second batch element: identity
        let j = 200 + i;
        assert!((out[2 * j] - inp[2 * j]).abs() < 1e-12);
    }
    // f32: the same to f32 precision
    let out32 = flat(
        &tps.warp(
            &p.to_dtype(DType::F32).unwrap(),
            &theta.to_dtype(DType::F32).unwrap(),
        )
        .unwrap(),
    );
    for i in 0..200 {
        let want = affine([inp[2 * i], inp[2 * i + 1]]);
        for k in 0..2 {
            assert!((out32[2 * i + k] - want[k]).abs() < 2e-5);
        }
    }
}

/// Solves the TPS for targets `c_i + θ_i` from scratch (LU of L, kernel in plain loops) and evaluates it.
fn naive_tps(g: usize, theta: &[f64], points: &[f64]) -> Vec<f64> {
    let n = g * g;
    let step = 2.0 / (g - 1) as f64;
    let c: Vec<[f64; 2]> = (0..n)
        .map(|k| [-1.0 + step * (k % g) as f64, -1.0 + step * (k / g) as f64])
        .collect();
    let mut l = DMatrix::<f64>::zeros(n + 3, n + 3);
    for i in 0..n {
        for j in 0..n {
            let d2 = (c[i][0] - c[j][0]).powi(2) + (c[i][1] - c[j][1]).powi(2);
            l[(i, j)] = if d2 == 0.0 { 0.0 } else { d2 * d2.ln() };
        }
        for (k, v) in [1.0, c[i][0], c[i][1]].into_iter().enumerate() {
            l[(i, n + k)] = v;
            l[(n + k, i)] = v;
        }
    }
    let lu = l.lu();
    let coef: Vec<DVector<f64>> = (0..2)
        .map(|axis| {
            let rhs = DVector::from_fn(n + 3, |i, _| {
                if i < n {
                    c[i][axis] + theta[2 * i + axis]
                } else {
                    0.0
                }
            });
            lu.solve(&rhs).unwrap()
        })
        .collect();
    points
        .chunks(2)
        .flat_map(|p| {
            (0..2)
                .map(|axis| {
                    let w = &coef[axis];
                    let mut f = w[n] + w[n + 1] * p[0] + w[n + 2] * p[1];
                    for i in 0..n {
                        f += w[i] * kernel((p[0] - c[i][0]).powi(2) + (p[1] - c[i][1]).powi(2));
                    }
                    f
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn matches_a_naive_tps_solve_and_interpolates_the_controls() {
    let g = 4;
    let tps = Tps::new(g).unwrap();
    let mut r = rng(3);
    let theta_v: Vec<f64> = rand_vec(&mut r, 2 * g * g * 2)
        .iter()
        .map(|x| 0.3 * x)
        .collect();
    let theta = tensor(theta_v.clone(), &[2, g * g, 2]);
    let p = test_points(4, 2, 64);
    let out = flat(&tps.warp(&p, &theta).unwrap());
    let inp = flat(&p);
    for bi in 0..2 {
        let th = &theta_v[bi * g * g * 2..(bi + 1) * g * g * 2];
        let want = naive_tps(g, th, &inp[bi * 128..(bi + 1) * 128]);
        for (k, w) in want.iter().enumerate() {
            let got = out[bi * 128 + k];
            assert!(
                (got - w).abs() < 1e-10,
                "batch {bi}, entry {k}: {got} vs {w}"
            );
        }
    }
    // at the control points themselves the warp hits c_i + θ_i
    let controls: Vec<f64> = tps.control_points().iter().flatten().copied().collect();
    let cp = tensor(
        [controls.clone(), controls.clone()].concat(),
        &[2, g * g, 2],
    );
    let at = flat(&tps.warp(&cp, &theta).unwrap());
    for (k, v) in at.iter().enumerate() {
        let want = controls[k % (g * g * 2)] + theta_v[k];
        assert!((v - want).abs() < 1e-10, "control entry {k}: {v} vs {want}");
    }
}

#[test]
fn gradients_match_finite_differences() {
    let g = 3;
    let tps = Tps::new(g).unwrap();
    let mut r = rng(5);
    let theta = var((rand_t(&mut r, &[2, g * g, 2], DType::F64) * 0.3).unwrap());
    let mut pts = flat(&test_points(6, 2, 12));
    // one query exactly on a control point (U(0) and its derivative)
    pts[2] = 0.0;
    pts[3] = 0.0;
    let points = var(tensor(pts, &[2, 12, 2]));
    let f = || tps.warp(points.as_tensor(), theta.as_tensor()).unwrap();
    let err = grad_check(&[theta.clone(), points.clone()], &f, 60, 7);
    assert!(err < 1e-5, "worst relative FD error {err}");
    // no NaN anywhere in the gradient at the coincident point
    let loss = f().sqr().unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let gp = flat(grads.get(points.as_tensor()).unwrap());
    assert!(gp.iter().all(|v| v.is_finite()));
}

#[test]
fn rejects_bad_shapes() {
    assert!(Tps::new(1).is_err());
    let tps = Tps::new(3).unwrap();
    let p = Tensor::zeros((1, 4, 2), DType::F32, &Device::Cpu).unwrap();
    let wrong_count = Tensor::zeros((1, 8, 2), DType::F32, &Device::Cpu).unwrap();
    let wrong_batch = Tensor::zeros((2, 9, 2), DType::F32, &Device::Cpu).unwrap();
    let wrong_dtype = Tensor::zeros((1, 9, 2), DType::F64, &Device::Cpu).unwrap();
    for theta in [&wrong_count, &wrong_batch, &wrong_dtype] {
        assert!(tps.warp(&p, theta).is_err());
    }
    let p3 = Tensor::zeros((1, 4, 3), DType::F32, &Device::Cpu).unwrap();
    assert!(tps
        .warp(
            &p3,
            &Tensor::zeros((1, 9, 2), DType::F32, &Device::Cpu).unwrap()
        )
        .is_err());
}

#[test]
fn affine_theta_makes_the_warp_that_affine_map() {
    // y = A x + t with a rotation, shear and shift; θ from the fit must warp every point onto y (f32).
    let (a, t) = ([[0.8f32, -0.5], [0.4, 1.1]], [0.1f32, -0.2]);
    let mut r = rng(31);
    let xs: Vec<[f32; 2]> = rand_vec(&mut r, 2 * 40)
        .chunks(2)
        .map(|c| [c[0] as f32 * 0.9, c[1] as f32 * 0.9])
        .collect();
    let map = |p: [f32; 2]| {
        [
            a[0][0] * p[0] + a[0][1] * p[1] + t[0],
            a[1][0] * p[0] + a[1][1] * p[1] + t[1],
        ]
    };
    let ys: Vec<[f32; 2]> = xs.iter().map(|&p| map(p)).collect();
    let tps = Tps::new(4).unwrap();
    let theta = tps.affine_theta(&xs, &ys, 1).unwrap();
    let w = warp_rows(&tps, &xs, &theta);
    for (i, y) in ys.iter().enumerate() {
        for k in 0..2 {
            assert!(
                (w[i][k] - y[k]).abs() < 1e-4,
                "point {i}: {} vs {}",
                w[i][k],
                y[k]
            );
        }
    }
    // Too few points or mismatched sets are typed errors.
    assert!(tps.affine_theta(&xs[..2], &ys[..2], 1).is_err());
    assert!(tps.affine_theta(&xs, &ys[1..], 1).is_err());
}

/// Warps `xs` by `theta` (one batch element, f32).
fn warp_rows(tps: &Tps, xs: &[[f32; 2]], theta: &[f32]) -> Vec<[f32; 2]> {
    let g2 = tps.control_points().len();
    let dev = Device::Cpu;
    let pts = Tensor::from_vec(
        xs.iter().flatten().copied().collect::<Vec<f32>>(),
        (1, xs.len(), 2),
        &dev,
    )
    .unwrap();
    let th = Tensor::from_vec(theta.to_vec(), (1, g2, 2), &dev).unwrap();
    let w: Vec<f32> = tps
        .warp(&pts, &th)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    w.chunks(2).map(|c| [c[0], c[1]]).collect()
}

#[test]
fn fit_theta_recovers_a_tps_warp_and_falls_back_to_its_prior() {
    let tps = Tps::new(4).unwrap();
    let mut r = rng(41);
    // a genuinely non-affine warp: random control displacements of ±0.15
    let truth: Vec<f32> = rand_vec(&mut r, 16 * 2)
        .iter()
        .map(|v| 0.15 * *v as f32)
        .collect();
    let xs: Vec<[f32; 2]> = rand_vec(&mut r, 2 * 400)
        .chunks(2)
        .map(|c| [c[0] as f32, c[1] as f32])
        .collect();
    let ys = warp_rows(&tps, &xs, &truth);
    let prior = vec![0f32; 32];
    // a tiny ridge: the correspondences decide, θ comes back
    let fit = tps.fit_theta(&xs, &ys, 1, &prior, 1e-6).unwrap();
    let worst = fit
        .iter()
        .zip(&truth)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-3, "θ recovered to {worst}");
    // the affine fit alone cannot reproduce it (the test would pass for an affine warp too otherwise)
    let affine = tps.affine_theta(&xs, &ys, 1).unwrap();
    let off = warp_rows(&tps, &xs, &affine)
        .iter()
        .zip(&ys)
        .map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()))
        .fold(0f32, f32::max);
    assert!(off > 0.02, "the truth is nearly affine: {off}");
    // a huge ridge: θ stays at the prior
    let stiff = tps.fit_theta(&xs, &ys, 1, &affine, 1e9).unwrap();
    assert!(stiff.iter().zip(&affine).all(|(a, b)| (a - b).abs() < 1e-5));
    // no correspondence near a corner: its control point stays near the prior with a moderate ridge
    let half: Vec<usize> = (0..xs.len()).filter(|&i| xs[i][0] < 0.0).collect();
    let (hx, hy): (Vec<_>, Vec<_>) = half.iter().map(|&i| (xs[i], ys[i])).unzip();
    let partial = tps.fit_theta(&hx, &hy, 1, &prior, 0.1).unwrap();
    // control point (x = 1, y = 1) is index 15
    assert!(
        partial[30].abs() < 0.3 && partial[31].abs() < 0.3,
        "{:?}",
        &partial[30..]
    );
    // typed errors: a prior of the wrong size, a zero ridge
    assert!(tps.fit_theta(&xs, &ys, 1, &prior[..30], 0.1).is_err());
    assert!(tps.fit_theta(&xs, &ys, 1, &prior, 0.0).is_err());
}

#[test]
fn the_affine_ridge_keeps_the_identity_across_a_collapsed_set() {
    // every source point on the line y = 0 (tracked NOCS collapsed), targets spread in y
    let tps = Tps::new(4).unwrap();
    let xs: Vec<[f32; 2]> = (0..50).map(|i| [-0.9 + 0.036 * i as f32, 0.0]).collect();
    let ys: Vec<[f32; 2]> = xs
        .iter()
        .enumerate()
        .map(|(i, p)| [p[0], if i % 2 == 0 { 0.3 } else { -0.3 }])
        .collect();
    let theta = tps.affine_theta_ridge(&xs, &ys, 1, 0.01).unwrap();
    // the warp of a point off the line: its y keeps (about) the identity instead of being sent to 0
    let w = warp_rows(&tps, &[[0.2, 0.8]], &theta);
    assert!((w[0][1] - 0.8).abs() < 0.05, "{w:?}");
    assert!((w[0][0] - 0.2).abs() < 0.05, "{w:?}");
    // along the line the fit still follows the data (here: the identity in x)
    let on = warp_rows(&tps, &[[0.5, 0.0]], &theta);
    assert!((on[0][0] - 0.5).abs() < 1e-2, "{on:?}");
}

#[test]
fn design_warps_as_the_tps_and_fits_as_fit_theta_on_repeated_rows() {
    let tps = Tps::new(5).unwrap();
    let mut r = rng(43);
    let pts: Vec<[f32; 2]> = rand_vec(&mut r, 2 * 300)
        .chunks(2)
        .map(|c| [1.1 * c[0] as f32, 1.1 * c[1] as f32])
        .collect();
    let theta: Vec<f32> = rand_vec(&mut r, 25 * 2)
        .iter()
        .map(|v| 0.1 * *v as f32)
        .collect();
    let design = tps.design(&pts).unwrap();
    assert_eq!(design.len(), 300);
    // the warp: the candle TPS in f64 against the design's product (both from the same f32 inputs)
    let want = warp_rows(&tps, &pts, &theta);
    let got = design.warp(&theta).unwrap();
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()))
        .fold(0f32, f32::max);
    assert!(worst < 1e-5, "design warp off by {worst}");
    // the fit: pairs with repeated rows (as the coverage fit makes them) against fit_theta on the gathered points
    let rows: Vec<usize> = (0..700)
        .map(|j| (j * 37 + j / 3) % 300 / (1 + j % 2))
        .collect();
    let to: Vec<[f32; 2]> = rows
        .iter()
        .map(|&k| [pts[k][0] + 0.05 * (k % 7) as f32, pts[k][1] - 0.03])
        .collect();
    let from: Vec<[f32; 2]> = rows.iter().map(|&k| pts[k]).collect();
    for ridge in [1e-3, 0.1, 10.0] {
        let a = design.fit(&rows, &to, &theta, ridge).unwrap();
        let b = tps.fit_theta(&from, &to, 1, &theta, ridge).unwrap();
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs() as f64 / (1.0 + y.abs() as f64))
            .fold(0f64, f64::max);
        // both solve the same f64 system; only the summation order and the final f32 rounding differ
        assert!(worst < 1e-6, "ridge {ridge}: design fit off by {worst}");
    }
    // typed errors: a row out of range, fewer than 3 pairs, a prior of the wrong size, a zero ridge
    assert!(design.fit(&[0, 1, 300], &to[..3], &theta, 0.1).is_err());
    assert!(design.fit(&rows[..2], &to[..2], &theta, 0.1).is_err());
    assert!(design.fit(&rows, &to, &theta[..48], 0.1).is_err());
    assert!(design.fit(&rows, &to, &theta, 0.0).is_err());
    assert!(design.warp(&theta[..10]).is_err());
}
