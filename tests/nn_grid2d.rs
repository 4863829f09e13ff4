//! 2-D grid ops of `gaptdar::nn::grid2d` against naive loops and hand-computed values: bilinear splat and
//! read-out (and that one is the other's adjoint), Sobel responses, `L_c` (eq. 5) and `L_g` (eq. 6), plus f64
//! finite-difference gradients of every op.

mod nn_common;

use candle_core::{DType, Device, Tensor};
use gaptdar::nn::grid2d::{
    bilinear_sample, depth_log_l1, sobel, sobel_gradient_loss, splat_bilinear, GridBox,
};
use nn_common::{flat, grad_check, rand_t, rand_vec, rng, var};

fn tensor(v: Vec<f64>, shape: &[usize]) -> Tensor {
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

const AREA: GridBox = GridBox {
    min: [-1.0, -0.5],
    max: [1.5, 1.0],
};

/// Continuous pixel coordinates `(column, row)` of a plane point, as the module documents.
fn to_pixel(p: [f64; 2], h: usize, w: usize) -> [f64; 2] {
    [
        (p[0] - f64::from(AREA.min[0])) / f64::from(AREA.max[0] - AREA.min[0]) * (w - 1) as f64,
        (p[1] - f64::from(AREA.min[1])) / f64::from(AREA.max[1] - AREA.min[1]) * (h - 1) as f64,
    ]
}

/// Points spread over the box and a little beyond it.
fn points(seed: u64, b: usize, n: usize) -> Vec<f64> {
    let mut r = rng(seed);
    rand_vec(&mut r, b * n * 2)
        .chunks(2)
        .flat_map(|v| [0.25 + 1.4 * v[0], 0.25 + 0.85 * v[1]])
        .collect()
}

#[test]
fn splat_matches_a_naive_loop() {
    let (b, n, c, h, w) = (2, 40, 3, 5, 7);
    let p = points(1, b, n);
    let mut r = rng(2);
    let v = rand_vec(&mut r, b * n * c);
    let splat = splat_bilinear(
        &tensor(p.clone(), &[b, n, 2]),
        &tensor(v.clone(), &[b, n, c]),
        &AREA,
        h,
        w,
    )
    .unwrap();
    let (mut sum, mut weight) = (vec![0.0; b * c * h * w], vec![0.0; b * h * w]);
    let mut outside = 0;
    for bi in 0..b {
        for i in 0..n {
            let r = bi * n + i;
            let [x, y] = to_pixel([p[2 * r], p[2 * r + 1]], h, w);
            let (x0, y0) = (x.floor(), y.floor());
            if !(0.0..(w - 1) as f64).contains(&x) || !(0.0..(h - 1) as f64).contains(&y) {
                outside += 1;
            }
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let (cx, cy) = (x0 as i64 + dx, y0 as i64 + dy);
                if cx < 0 || cy < 0 || cx >= w as i64 || cy >= h as i64 {
                    continue;
                }
                let wx = if dx == 0 { 1.0 - (x - x0) } else { x - x0 };
                let wy = if dy == 0 { 1.0 - (y - y0) } else { y - y0 };
                let pix = cy as usize * w + cx as usize;
                weight[bi * h * w + pix] += wx * wy;
                for ch in 0..c {
                    sum[(bi * c + ch) * h * w + pix] += wx * wy * v[r * c + ch];
                }
            }
        }
    }
    assert!(
        outside > 3,
        "the test should exercise points outside the box ({outside})"
    );
    let (gs, gw) = (flat(&splat.sum), flat(&splat.weight));
    assert_eq!(splat.sum.dims(), [b, c, h, w]);
    assert!(gs.iter().zip(&sum).all(|(a, b)| (a - b).abs() < 1e-12));
    assert!(gw.iter().zip(&weight).all(|(a, b)| (a - b).abs() < 1e-12));
}

#[test]
fn splat_mean_recovers_a_constant_field() {
    // every point carries the value 2.5: where any weight lands the mean is 2.5, elsewhere masked to 0
    let p = points(3, 1, 30);
    let v = vec![2.5; 30];
    let splat = splat_bilinear(
        &tensor(p, &[1, 30, 2]),
        &tensor(v, &[1, 30, 1]),
        &AREA,
        6,
        6,
    )
    .unwrap();
    let (mean, mask) = splat.mean(1e-3).unwrap();
    let (m, k, wt) = (flat(&mean), flat(&mask), flat(&splat.weight));
    for i in 0..36 {
        if wt[i] >= 1e-3 {
            assert_eq!(k[i], 1.0);
            assert!((m[i] - 2.5).abs() < 1e-12);
        } else {
            assert_eq!((k[i], m[i]), (0.0, 0.0));
        }
    }
    assert!(k.contains(&0.0) && k.contains(&1.0));
    assert!(splat.mean(0.0).is_err());
}

#[test]
fn sample_matches_a_naive_loop_and_hits_pixel_values() {
    let (b, m, c, h, w) = (2, 50, 2, 4, 6);
    let mut r = rng(4);
    let map = rand_vec(&mut r, b * c * h * w);
    let p = points(5, b, m);
    let out = flat(
        &bilinear_sample(
            &tensor(map.clone(), &[b, c, h, w]),
            &tensor(p.clone(), &[b, m, 2]),
            &AREA,
        )
        .unwrap(),
    );
    for bi in 0..b {
        for q in 0..m {
            let r = bi * m + q;
            let [x, y] = to_pixel([p[2 * r], p[2 * r + 1]], h, w);
            let (x, y) = (x.clamp(0.0, (w - 1) as f64), y.clamp(0.0, (h - 1) as f64));
            let (x0, y0) = (x.floor().min((w - 2) as f64), y.floor().min((h - 2) as f64));
            let (fx, fy) = (x - x0, y - y0);
            let (x0, y0) = (x0 as usize, y0 as usize);
            for ch in 0..c {
                let at = |yy: usize, xx: usize| map[((bi * c + ch) * h + yy) * w + xx];
                let want = (1.0 - fx) * (1.0 - fy) * at(y0, x0)
                    + fx * (1.0 - fy) * at(y0, x0 + 1)
                    + (1.0 - fx) * fy * at(y0 + 1, x0)
                    + fx * fy * at(y0 + 1, x0 + 1);
                assert!(
                    (out[r * c + ch] - want).abs() < 1e-12,
                    "batch {bi}, query {q}, channel {ch}"
                );
            }
        }
    }
    // at a pixel centre the read-out is that pixel: (row 2, column 3)
    let centre = [
        f64::from(AREA.min[0]) + 3.0 * f64::from(AREA.max[0] - AREA.min[0]) / 5.0,
        f64::from(AREA.min[1]) + 2.0 * f64::from(AREA.max[1] - AREA.min[1]) / 3.0,
    ];
    let one = tensor(vec![centre[0], centre[1]], &[1, 1, 2]);
    let map0 = tensor(map[..c * h * w].to_vec(), &[1, c, h, w]);
    let got = flat(&bilinear_sample(&map0, &one, &AREA).unwrap());
    assert!(
        (got[0] - map[2 * w + 3]).abs() < 1e-12 && (got[1] - map[h * w + 2 * w + 3]).abs() < 1e-12
    );
}

#[test]
fn splat_is_the_adjoint_of_the_read_out() {
    // ⟨splat(v), M⟩ = ⟨v, sample(M)⟩ for points inside the box
    let (b, n, c, h, w) = (2, 25, 3, 5, 4);
    let mut r = rng(6);
    let p: Vec<f64> = rand_vec(&mut r, b * n * 2)
        .chunks(2)
        .flat_map(|v| [0.25 + 1.2 * v[0], 0.25 + 0.7 * v[1]])
        .collect();
    let (pt, v) = (
        tensor(p, &[b, n, 2]),
        rand_t(&mut r, &[b, n, c], DType::F64),
    );
    let map = rand_t(&mut r, &[b, c, h, w], DType::F64);
    let lhs = (splat_bilinear(&pt, &v, &AREA, h, w).unwrap().sum * &map)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    let rhs = (bilinear_sample(&map, &pt, &AREA).unwrap() * &v)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert!(
        (lhs - rhs).abs() < 1e-12 * lhs.abs().max(1.0),
        "{lhs} vs {rhs}"
    );
}

/// The 4 × 4 map the hand-computed Sobel values below refer to (rows top to bottom).
const MAP: [f64; 16] = [
    1., 2., 0., 4., 3., 1., 5., 2., 0., 2., 2., 1., 4., 0., 3., 3.,
];

#[test]
fn sobel_against_hand_computed_values() {
    let (gx, gy) = sobel(&tensor(MAP.to_vec(), &[1, 1, 4, 4])).unwrap();
    assert_eq!(gx.dims(), [1, 1, 2, 2]);
    assert_eq!(flat(&gx), [5.0, 3.0, 5.0, 2.0]);
    assert_eq!(flat(&gy), [1.0, 1.0, -3.0, -4.0]);
    assert!(sobel(&Tensor::zeros((1, 1, 2, 5), DType::F32, &Device::Cpu).unwrap()).is_err());
    assert!(sobel(&Tensor::zeros((1, 2, 4, 4), DType::F32, &Device::Cpu).unwrap()).is_err());
}

#[test]
fn sobel_gradient_loss_against_hand_computed_values() {
    // gt integers, pred = gt − MAP: the absolute error map is MAP exactly
    let gt: Vec<f64> = (0..16).map(|i| ((i * 7) % 5) as f64 - 2.0).collect();
    let pred: Vec<f64> = gt.iter().zip(MAP).map(|(g, m)| g - m).collect();
    let (pt, gtt) = (tensor(pred, &[1, 1, 4, 4]), tensor(gt, &[1, 1, 4, 4]));
    let l = |v: f64| (v + 1.0).ln();
    let all = sobel_gradient_loss(&pt, &gtt, None)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    let want = (l(5.0) + l(1.0) + l(3.0) + l(1.0) + l(5.0) + l(3.0) + l(2.0) + l(4.0)) / 4.0;
    assert!((all - want).abs() < 1e-12, "{all} vs {want}");
    // pixel (3, 3) invalid: the output whose 3 × 3 window holds it, (1, 1), drops out
    let mut mask = vec![1.0; 16];
    mask[15] = 0.0;
    let masked = sobel_gradient_loss(&pt, &gtt, Some(&tensor(mask, &[1, 1, 4, 4])))
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    let want = (l(5.0) + l(1.0) + l(3.0) + l(1.0) + l(5.0) + l(3.0)) / 3.0;
    assert!((masked - want).abs() < 1e-12, "{masked} vs {want}");
    assert!(sobel_gradient_loss(&pt, &gtt.reshape((1, 1, 2, 8)).unwrap(), None).is_err());
}

#[test]
fn depth_log_l1_against_hand_computed_values() {
    let pred = tensor(vec![1.0, 2.0, 3.0], &[3]);
    let gt = tensor(vec![1.5, 0.0, 3.0], &[3]);
    let all = depth_log_l1(&pred, &gt, None)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert!((all - (1.5f64.ln() + 3f64.ln()) / 3.0).abs() < 1e-12);
    let mask = tensor(vec![1.0, 0.0, 1.0], &[3]);
    let masked = depth_log_l1(&pred, &gt, Some(&mask))
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert!((masked - 1.5f64.ln() / 2.0).abs() < 1e-12);
    let none = tensor(vec![0.0; 3], &[3]);
    assert_eq!(
        depth_log_l1(&pred, &gt, Some(&none))
            .unwrap()
            .to_scalar::<f64>()
            .unwrap(),
        0.0
    );
    assert!(depth_log_l1(&pred, &tensor(vec![0.0; 2], &[2]), None).is_err());
}

#[test]
fn gradients_match_finite_differences() {
    let (b, n, c, h, w) = (2, 12, 2, 4, 5);
    let mut r = rng(7);
    let pts = var(tensor(points(8, b, n), &[b, n, 2]));
    let vals = var(rand_t(&mut r, &[b, n, c], DType::F64));
    let splat = || {
        let s = splat_bilinear(pts.as_tensor(), vals.as_tensor(), &AREA, h, w).unwrap();
        Tensor::cat(&[&s.sum, &s.weight], 1).unwrap()
    };
    let err = grad_check(&[pts.clone(), vals.clone()], &splat, 48, 9);
    assert!(err < 1e-5, "splat: {err}");
    let mean = || {
        let s = splat_bilinear(pts.as_tensor(), vals.as_tensor(), &AREA, h, w).unwrap();
        s.mean(0.05).unwrap().0
    };
    let err = grad_check(&[pts.clone(), vals.clone()], &mean, 48, 10);
    assert!(err < 1e-5, "splat mean: {err}");
    let map = var(rand_t(&mut r, &[b, c, h, w], DType::F64));
    let sample = || bilinear_sample(map.as_tensor(), pts.as_tensor(), &AREA).unwrap();
    let err = grad_check(&[map.clone(), pts.clone()], &sample, 48, 11);
    assert!(err < 1e-5, "sample: {err}");
    let depth = var(rand_t(&mut r, &[b, 1, 6, 7], DType::F64));
    let gt = rand_t(&mut r, &[b, 1, 6, 7], DType::F64);
    let mask = rand_t(&mut r, &[b, 1, 6, 7], DType::F64)
        .ge(-0.6)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap();
    let sob = || {
        let (gx, gy) = sobel(depth.as_tensor()).unwrap();
        Tensor::cat(&[&gx, &gy], 1).unwrap()
    };
    let err = grad_check(std::slice::from_ref(&depth), &sob, 60, 12);
    assert!(err < 1e-5, "sobel: {err}");
    let lg = || sobel_gradient_loss(depth.as_tensor(), &gt, Some(&mask)).unwrap();
    let err = grad_check(std::slice::from_ref(&depth), &lg, 60, 13);
    assert!(err < 1e-5, "L_g: {err}");
    let lc = || depth_log_l1(depth.as_tensor(), &gt, Some(&mask)).unwrap();
    let err = grad_check(std::slice::from_ref(&depth), &lc, 60, 14);
    assert!(err < 1e-5, "L_c: {err}");
}
