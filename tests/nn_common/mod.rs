//! Helpers shared by the nn tests: seeded random tensors, relative errors, f64 finite differences.
#![allow(dead_code)]

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn rand_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
}

pub fn rand_t(rng: &mut ChaCha8Rng, shape: &[usize], dtype: DType) -> Tensor {
    let n = shape.iter().product();
    Tensor::from_vec(rand_vec(rng, n), shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

pub fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

/// max |a − b| / max |b| (b the reference).
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let scale = b.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-30);
    let d = a.iter().zip(b).fold(0f64, |m, (x, y)| m.max((x - y).abs()));
    d / scale
}

/// Checks d(Σ f(vars)·R)/d var against central differences at up to `probes` entries of each var (f64).
/// Returns the worst relative error (|analytic − numeric| / max(1e-3, |numeric|)).
pub fn grad_check(vars: &[Var], f: &dyn Fn() -> Tensor, probes: usize, seed: u64) -> f64 {
    let mut r = rng(seed);
    let out = f();
    let weights = rand_t(&mut r, out.dims(), DType::F64);
    let loss = |o: &Tensor| -> f64 {
        (o * &weights)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let l = (out * &weights).unwrap().sum_all().unwrap();
    let grads = l.backward().unwrap();
    let eps = 1e-6;
    let mut worst = 0f64;
    for v in vars {
        let g = grads
            .get(v.as_tensor())
            .expect("no gradient reached a variable");
        let g = flat(g);
        let base = flat(v.as_tensor());
        let n = base.len();
        for p in 0..probes.min(n) {
            let idx = if probes >= n { p } else { r.random_range(0..n) };
            let mut plus = base.clone();
            plus[idx] += eps;
            v.set(&Tensor::from_vec(plus, v.dims(), &Device::Cpu).unwrap())
                .unwrap();
            let lp = loss(&f());
            let mut minus = base.clone();
            minus[idx] -= eps;
            v.set(&Tensor::from_vec(minus, v.dims(), &Device::Cpu).unwrap())
                .unwrap();
            let lm = loss(&f());
            v.set(&Tensor::from_vec(base.clone(), v.dims(), &Device::Cpu).unwrap())
                .unwrap();
            let num = (lp - lm) / (2.0 * eps);
            let e = (g[idx] - num).abs() / num.abs().max(1e-3);
            worst = worst.max(e);
        }
    }
    worst
}

pub fn var(t: Tensor) -> Var {
    Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap()
}
