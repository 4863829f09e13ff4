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
