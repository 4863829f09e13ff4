//! The ones-product broadcasts of `gaptdar::nn::ops` equal candle's broadcasts and have f64 finite-difference
//! gradients.

mod nn_common;

/// A named case: the variables and the function whose gradient is checked.
type Case<'a> = (&'a str, Vec<candle_core::Var>, Box<dyn Fn() -> Tensor + 'a>);

use candle_core::{DType, Tensor};
use gaptdar::nn::ops;
use nn_common::{flat, grad_check, rand_t, rng, var};

fn close(a: &Tensor, b: &Tensor) {
    assert_eq!(a.dims(), b.dims());
    let (a, b) = (flat(a), flat(b));
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-12, "{x} vs {y}");
    }
}

#[test]
fn ones_products_equal_broadcasts() {
    let mut r = rng(1);
    let x = rand_t(&mut r, &[2, 5, 4], DType::F64);
    let c = rand_t(&mut r, &[4], DType::F64);
    close(
        &ops::add_bias(&x, &c).unwrap(),
        &x.broadcast_add(&c).unwrap(),
    );
    close(
        &ops::mul_channels(&x, &c).unwrap(),
        &x.broadcast_mul(&c).unwrap(),
    );
    close(&ops::sum_points(&x).unwrap(), &x.sum_keepdim(1).unwrap());
    close(&ops::mean_points(&x).unwrap(), &x.mean_keepdim(1).unwrap());
    close(&ops::max_points(&x).unwrap(), &x.max(1).unwrap());
    let g = rand_t(&mut r, &[2, 4], DType::F64);
    close(
        &ops::expand_points(&g, 5).unwrap(),
        &g.unsqueeze(1).unwrap().broadcast_as((2, 5, 4)).unwrap(),
    );
    close(
        &ops::repeat_rows(&c, 3).unwrap(),
        &c.unsqueeze(0).unwrap().broadcast_as((3, 4)).unwrap(),
    );
    // Channels-first (B, C, D, H, W).
    let v = rand_t(&mut r, &[2, 3, 2, 3, 2], DType::F64);
    let (w, b) = (
        rand_t(&mut r, &[3], DType::F64),
        rand_t(&mut r, &[3], DType::F64),
    );
    let shape = (1, 3, 1, 1, 1);
    let want = v
        .broadcast_mul(&w.reshape(shape).unwrap())
        .unwrap()
        .broadcast_add(&b.reshape(shape).unwrap())
        .unwrap();
    close(&ops::channel_affine(&v, Some(&w), Some(&b)).unwrap(), &want);
    assert!(ops::channel_affine(&c, Some(&w), None).is_err());
}

#[test]
fn ones_products_have_fd_gradients() {
    let mut r = rng(2);
    let x = var(rand_t(&mut r, &[2, 5, 4], DType::F64));
    let c = var(rand_t(&mut r, &[4], DType::F64));
    let g = var(rand_t(&mut r, &[2, 1, 4], DType::F64));
    let v = var(rand_t(&mut r, &[2, 3, 2, 2, 2], DType::F64));
    let w = var(rand_t(&mut r, &[3], DType::F64));
    let b = var(rand_t(&mut r, &[3], DType::F64));
    let (xt, ct, gt) = (x.as_tensor(), c.as_tensor(), g.as_tensor());
    let cases: Vec<Case> = vec![
        (
            "add_bias",
            vec![x.clone(), c.clone()],
            Box::new(|| ops::add_bias(xt, ct).unwrap()),
        ),
        (
            "mul_channels",
            vec![x.clone(), c.clone()],
            Box::new(|| ops::mul_channels(xt, ct).unwrap()),
        ),
        (
            "mean_points",
            vec![x.clone()],
            Box::new(|| ops::mean_points(xt).unwrap()),
        ),
        (
            "max_points",
            vec![x.clone()],
            Box::new(|| ops::max_points(xt).unwrap()),
        ),
        (
            "expand_points",
            vec![g.clone()],
            Box::new(|| ops::expand_points(gt, 6).unwrap()),
        ),
        (
            "channel_affine",
            vec![v.clone(), w.clone(), b.clone()],
            Box::new(|| {
                ops::channel_affine(v.as_tensor(), Some(w.as_tensor()), Some(b.as_tensor()))
                    .unwrap()
            }),
        ),
    ];
    for (i, (name, vars, f)) in cases.iter().enumerate() {
        let err = grad_check(vars, f.as_ref(), 20, 10 + i as u64);
        assert!(err < 1e-6, "{name}: relative gradient error {err}");
    }
}

/// A BatchNorm of `c` channels in its own VarMap, with seeded affine parameters and running statistics.
fn seeded_batch_norm(
    c: usize,
    dtype: DType,
    seed: u64,
) -> (candle_nn::BatchNorm, candle_nn::VarMap) {
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, dtype, &candle_core::Device::Cpu);
    let cfg = candle_nn::BatchNormConfig {
        eps: 1e-5,
        remove_mean: true,
        affine: true,
        momentum: 0.1,
    };
    let bn = candle_nn::batch_norm(c, cfg, vb).unwrap();
    nn_common::seed_vars(&vm, seed, 1.5);
    let mut r = rng(seed + 1);
    let data = vm.data().lock().unwrap();
    for (name, lo) in [("running_mean", -1.0), ("running_var", 0.5)] {
        let v = &data[name];
        let t = (rand_t(&mut r, &[c], DType::F64).abs().unwrap() + lo).unwrap();
        v.set(&t.to_dtype(dtype).unwrap()).unwrap();
    }
    drop(data);
    (bn, vm)
}

#[test]
fn fused_batch_norm_is_candles_batch_norm_with_its_running_statistics_and_gradients() {
    use gaptdar::nn::batch_norm::batch_norm_rows;
    let mut r = rng(31);
    for dtype in [DType::F64, DType::F32] {
        let tol = if dtype == DType::F64 { 1e-10 } else { 2e-5 };
        for relu in [false, true] {
            let (p, c) = (37, 5);
            let x0 = (rand_t(&mut r, &[p, c], DType::F64) * 3.0).unwrap();
            let x0 = (x0 + 0.7).unwrap().to_dtype(dtype).unwrap();
            let weights = rand_t(&mut r, &[p, c], dtype);
            let (ours, vm_ours) = seeded_batch_norm(c, dtype, 7);
            let (theirs, vm_theirs) = seeded_batch_norm(c, dtype, 7);
            let run = |bn: &candle_nn::BatchNorm, vm: &candle_nn::VarMap, fused: bool| {
                let x = candle_core::Var::from_tensor(&x0).unwrap();
                let y = if fused {
                    batch_norm_rows(bn, x.as_tensor(), true, relu).unwrap()
                } else {
                    let y = candle_core::ModuleT::forward_t(bn, x.as_tensor(), true).unwrap();
                    if relu {
                        y.relu().unwrap()
                    } else {
                        y
                    }
                };
                let grads = (&y * &weights)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let data = vm.data().lock().unwrap();
                let mut out = vec![
                    flat(&y),
                    flat(grads.get(x.as_tensor()).unwrap()),
                    flat(grads.get(data["weight"].as_tensor()).unwrap()),
                    flat(grads.get(data["bias"].as_tensor()).unwrap()),
                ];
                out.push(flat(data["running_mean"].as_tensor()));
                out.push(flat(data["running_var"].as_tensor()));
                out
            };
            let a = run(&ours, &vm_ours, true);
            let b = run(&theirs, &vm_theirs, false);
            let what = ["y", "dx", "dgamma", "dbeta", "running mean", "running var"];
            for ((name, u), v) in what.iter().zip(&a).zip(&b) {
                let scale = v.iter().fold(1f64, |m, x| m.max(x.abs()));
                for (s, t) in u.iter().zip(v) {
                    assert!(
                        (s - t).abs() < tol * scale,
                        "{dtype:?} relu {relu} {name}: {s} vs {t}"
                    );
                }
            }
            // some outputs are cut by the ReLU, so that its mask is exercised
            if relu {
                assert!(a[0].iter().filter(|v| **v == 0.0).count() > 5);
            }
            // inference reads the running statistics as candle does
            let e = batch_norm_rows(&ours, &x0, false, relu).unwrap();
            let want = candle_core::ModuleT::forward_t(&theirs, &x0, false).unwrap();
            let want = if relu { want.relu().unwrap() } else { want };
            // (the two running statistics differ by rounding after one update each)
            for (s, t) in flat(&e).iter().zip(&flat(&want)) {
                assert!(
                    (s - t).abs() < tol * t.abs().max(1.0),
                    "inference: {s} vs {t}"
                );
            }
        }
    }
    // f64 central differences through the fused op, to x, γ and β
    let (bn, vm) = seeded_batch_norm(4, DType::F64, 11);
    let x = var(rand_t(&mut r, &[23, 4], DType::F64));
    let (g, b) = {
        let data = vm.data().lock().unwrap();
        (data["weight"].clone(), data["bias"].clone())
    };
    for relu in [false, true] {
        let e = grad_check(
            &[x.clone(), g.clone(), b.clone()],
            &|| batch_norm_rows(&bn, x.as_tensor(), true, relu).unwrap(),
            40,
            5,
        );
        assert!(e < 1e-6, "relu {relu}: fd {e}");
    }
}

#[test]
fn exp_affine_is_affine_then_exp_and_has_fd_gradients() {
    let mut r = rng(41);
    for dtype in [DType::F32, DType::F64] {
        // more elements than one parallel chunk, and a strided input
        let x = rand_t(&mut r, &[3, 150, 80], dtype)
            .transpose(1, 2)
            .unwrap();
        let got = ops::exp_affine(&x, 2.5, -2.5).unwrap();
        let want = x.affine(2.5, -2.5).unwrap().exp().unwrap();
        assert_eq!(got.dims(), want.dims());
        assert_eq!(flat(&got), flat(&want), "{dtype:?}");
    }
    let x = var(rand_t(&mut r, &[7, 9], DType::F64));
    let e = grad_check(
        std::slice::from_ref(&x),
        &|| ops::exp_affine(x.as_tensor(), 1.7, -0.4).unwrap(),
        30,
        2,
    );
    assert!(e < 1e-6, "fd {e}");
}
