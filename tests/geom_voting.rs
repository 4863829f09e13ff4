//! Voting aggregation and losses (`gaptdar::models::gaptdar::voting`) against naive per-point loops, the GT round trip
//! (perfect votes give back the GT plane), sign invariance (a plane has no sign), and f64 finite-difference
//! gradients.

mod nn_common;

use candle_core::{DType, Device, Tensor};
use gaptdar::geom::gt_plane::{heat_targets, offset_targets};
use gaptdar::models::gaptdar::voting::{vote_losses, vote_plane, VoteHeads, VoteTargets};
use nn_common::{flat, grad_check, rand_t, rng, var};

fn t3(v: &[Vec<[f64; 3]>]) -> Tensor {
    let (b, n) = (v.len(), v[0].len());
    Tensor::from_vec(
        v.iter().flatten().flatten().copied().collect::<Vec<f64>>(),
        (b, n, 3),
        &Device::Cpu,
    )
    .unwrap()
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|c| c / l)
}

/// The principal axis of `Σ w n nᵀ` by power iteration (naive reference for the aggregation's sign alignment).
fn principal_axis(w: &[f64], n: &[[f64; 3]]) -> [f64; 3] {
    let mut m = [[0.0; 3]; 3];
    for (wi, v) in w.iter().zip(n) {
        for r in 0..3 {
            for c in 0..3 {
                m[r][c] += wi * v[r] * v[c];
            }
        }
    }
    let mut x = [0.3, 0.5, 0.7];
    for _ in 0..500 {
        x = unit([0, 1, 2].map(|r| (0..3).map(|c| m[r][c] * x[c]).sum::<f64>()));
    }
    x
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Batch 0 has confident points (logit > 0); batch 1 has none (the heat-weighted fallback).
fn example() -> (Tensor, VoteHeads, Vec<Vec<f64>>) {
    let mut r = rng(21);
    let points = rand_t(&mut r, &[2, 5, 3], DType::F64);
    let normals = t3(&[
        vec![
            [0.0, 2.0, 0.0],
            [0.1, 0.5, 0.0],
            [5.0, 0.0, 0.0],
            [0.0, 1.0, 1.0],
            [0.0, 0.0, -3.0],
        ],
        vec![
            [0.0, 1.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.3, 0.3, 0.3],
            [-1.0, 0.2, 0.0],
        ],
    ]);
    let offsets = rand_t(&mut r, &[2, 5, 3], DType::F64);
    let logits = vec![
        vec![2.0, 0.7, -1.0, 3.5, -0.2],
        vec![-0.3, -2.0, -0.9, -0.1, -4.0],
    ];
    let heat = Tensor::from_vec(logits.concat(), (2, 5), &Device::Cpu).unwrap();
    (
        points,
        VoteHeads {
            normals,
            offsets,
            heat_logits: heat,
        },
        logits,
    )
}

#[test]
fn vote_plane_matches_a_naive_aggregation() {
    let (points, heads, logits) = example();
    let (normals, pivots) = vote_plane(&points, &heads).unwrap();
    let (n, o, p) = (flat(&heads.normals), flat(&heads.offsets), flat(&points));
    let (got_n, got_p) = (flat(&normals), flat(&pivots));
    for b in 0..2 {
        let any = logits[b].iter().any(|&x| sigmoid(x) > 0.5);
        let w: Vec<f64> = (0..5)
            .map(|i| {
                if any {
                    f64::from(u8::from(sigmoid(logits[b][i]) > 0.5))
                } else {
                    sigmoid(logits[b][i])
                }
            })
            .collect();
        let ns: Vec<[f64; 3]> = (0..5)
            .map(|i| unit([0, 1, 2].map(|k| n[(b * 5 + i) * 3 + k])))
            .collect();
        let axis = principal_axis(&w, &ns);
        let mut s = [0.0; 3];
        for i in 0..5 {
            let d: f64 = (0..3).map(|k| ns[i][k] * axis[k]).sum();
            let sign = if d < 0.0 { -1.0 } else { 1.0 };
            for k in 0..3 {
                s[k] += w[i] * sign * ns[i][k];
            }
        }
        // the plane's sign convention: the upper hemisphere
        let s = gaptdar::geom::plane::orient_up(s);
        let want = unit(s);
        let best = (0..5)
            .max_by(|&i, &j| logits[b][i].total_cmp(&logits[b][j]))
            .unwrap();
        for k in 0..3 {
            assert!(
                (got_n[b * 3 + k] - want[k]).abs() < 1e-9,
                "batch {b} normal"
            );
            let pv = p[(b * 5 + best) * 3 + k] + o[(b * 5 + best) * 3 + k];
            assert!((got_p[b * 3 + k] - pv).abs() < 1e-12, "batch {b} pivot");
        }
    }
    // batch 0: points 0, 1 and 3 vote; 2 and 4 do not
    let (a, b, c) = (
        unit([0.0, 2.0, 0.0]),
        unit([0.1, 0.5, 0.0]),
        unit([0.0, 1.0, 1.0]),
    );
    let manual = unit([0, 1, 2].map(|k| a[k] + b[k] + c[k]));
    assert!((0..3).all(|k| (got_n[k] - manual[k]).abs() < 1e-9));
}

#[test]
fn perfect_votes_give_back_the_gt_plane() {
    let pts: Vec<[f32; 3]> = (0..30)
        .map(|i| {
            [
                0.05 * i as f32,
                0.2 * (0.3 * i as f32).sin(),
                0.001 * (i * i) as f32,
            ]
        })
        .collect();
    let q = [0.7f32, 0.1, 0.4];
    let u = unit([0.2, 0.9, -0.1]);
    let heat = heat_targets(&pts, q, 0.1).unwrap();
    let offs = offset_targets(&pts, q);
    // logits = logit(heat), normals = u everywhere, offsets = the targets
    let logits: Vec<f32> = heat
        .iter()
        .map(|&h| (h / (1.0 - h).max(1e-6)).max(1e-12).ln())
        .collect();
    let dev = Device::Cpu;
    let raw: Vec<f32> = (0..30)
        .flat_map(|i| {
            [
                u[0] as f32,
                u[1] as f32,
                u[2] as f32,
                offs[i][0],
                offs[i][1],
                offs[i][2],
                logits[i],
            ]
        })
        .collect();
    let raw = Tensor::from_vec(raw, (1, 30, 7), &dev).unwrap();
    let heads = VoteHeads::from_raw(&raw).unwrap();
    let points = Tensor::from_vec(
        pts.iter().flatten().copied().collect::<Vec<f32>>(),
        (1, 30, 3),
        &dev,
    )
    .unwrap();
    let (n, p) = vote_plane(&points, &heads).unwrap();
    let (n, p) = (flat(&n), flat(&p));
    for k in 0..3 {
        assert!((n[k] - u[k]).abs() < 1e-6, "{n:?} vs {u:?}");
        assert!((p[k] - f64::from(q[k])).abs() < 1e-6, "{p:?} vs {q:?}");
    }
    // and zero loss on the normal and offset terms
    let targets = VoteTargets {
        normals: Tensor::new(&[[u[0] as f32, u[1] as f32, u[2] as f32]], &dev).unwrap(),
        offsets: Tensor::from_vec(
            offs.iter().flatten().copied().collect::<Vec<f32>>(),
            (1, 30, 3),
            &dev,
        )
        .unwrap(),
        heat: Tensor::from_vec(heat, (1, 30), &dev).unwrap(),
    };
    let l = vote_losses(&heads, &targets).unwrap();
    assert!(l.normal.to_scalar::<f32>().unwrap().abs() < 1e-6);
    assert!(l.offset.to_scalar::<f32>().unwrap().abs() < 1e-7);
}

#[test]
fn vote_losses_match_naive_formulas() {
    let (_, heads, logits) = example();
    let mut r = rng(22);
    let targets = VoteTargets {
        normals: Tensor::new(&[[0.0f64, 1.0, 0.0], [0.6, 0.0, 0.8]], &Device::Cpu).unwrap(),
        offsets: rand_t(&mut r, &[2, 5, 3], DType::F64),
        heat: ((rand_t(&mut r, &[2, 5], DType::F64) + 1.0).unwrap() * 0.5).unwrap(),
    };
    let l = vote_losses(&heads, &targets).unwrap();
    let (n, o, to, th, tn) = (
        flat(&heads.normals),
        flat(&heads.offsets),
        flat(&targets.offsets),
        flat(&targets.heat),
        flat(&targets.normals),
    );
    let (mut ln, mut lo, mut lh) = (0.0, 0.0, 0.0);
    for b in 0..2 {
        for i in 0..5 {
            let ni = unit([0, 1, 2].map(|k| n[(b * 5 + i) * 3 + k]));
            ln += 1.0 - (0..3).map(|k| ni[k] * tn[b * 3 + k]).sum::<f64>().abs();
            lo += (0..3)
                .map(|k| (o[(b * 5 + i) * 3 + k] - to[(b * 5 + i) * 3 + k]).abs())
                .sum::<f64>();
            let (s, t) = (sigmoid(logits[b][i]), th[b * 5 + i]);
            lh -= t * s.ln() + (1.0 - t) * (1.0 - s).ln();
        }
    }
    for (got, want) in [
        (&l.normal, ln / 10.0),
        (&l.offset, lo / 10.0),
        (&l.heat, lh / 10.0),
    ] {
        let got = got.to_scalar::<f64>().unwrap();
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    }
    // shape errors
    let bad = VoteTargets {
        heat: Tensor::zeros((2, 4), DType::F64, &Device::Cpu).unwrap(),
        ..targets
    };
    assert!(vote_losses(&heads, &bad).is_err());
    assert!(
        VoteHeads::from_raw(&Tensor::zeros((1, 4, 6), DType::F32, &Device::Cpu).unwrap()).is_err()
    );
}

#[test]
fn a_plane_has_no_sign_flipped_votes_give_the_same_plane_and_loss() {
    let (points, heads, _) = example();
    let raw = heads.normals.to_vec3::<f64>().unwrap();
    // flip every other point's normal
    let flipped: Vec<Vec<[f64; 3]>> = raw
        .iter()
        .map(|row| {
            row.iter()
                .enumerate()
                .map(|(i, v)| {
                    let s = if i % 2 == 0 { -1.0 } else { 1.0 };
                    [s * v[0], s * v[1], s * v[2]]
                })
                .collect()
        })
        .collect();
    let other = VoteHeads {
        normals: t3(&flipped),
        ..heads.clone()
    };
    let (n1, p1) = vote_plane(&points, &heads).unwrap();
    let (n2, p2) = vote_plane(&points, &other).unwrap();
    let (n1, n2) = (flat(&n1), flat(&n2));
    assert!(
        n1.iter().zip(&n2).all(|(a, b)| (a - b).abs() < 1e-12),
        "{n1:?} vs {n2:?}"
    );
    assert_eq!(flat(&p1), flat(&p2));
    // normals on the upper hemisphere
    assert!(n1[1] > 0.0 && n1[4] >= 0.0);
    // a naive mean of the flipped votes would have cancelled: batch 0's normals 0 and 1 point the other way
    let targets = VoteTargets {
        normals: Tensor::new(&[[0.0f64, 1.0, 0.0], [0.6, 0.0, 0.8]], &Device::Cpu).unwrap(),
        offsets: Tensor::zeros((2, 5, 3), DType::F64, &Device::Cpu).unwrap(),
        heat: Tensor::zeros((2, 5), DType::F64, &Device::Cpu).unwrap(),
    };
    let (l1, l2) = (
        vote_losses(&heads, &targets)
            .unwrap()
            .normal
            .to_scalar::<f64>()
            .unwrap(),
        vote_losses(&other, &targets)
            .unwrap()
            .normal
            .to_scalar::<f64>()
            .unwrap(),
    );
    assert!((l1 - l2).abs() < 1e-12 && l1 > 0.1, "{l1} vs {l2}");
}

#[test]
fn vote_gradients_match_finite_differences() {
    let (points, heads, _) = example();
    let (p, n, o, h) = (
        var(points),
        var(heads.normals),
        var(heads.offsets),
        var(heads.heat_logits),
    );
    let heads_of = || VoteHeads {
        normals: n.as_tensor().clone(),
        offsets: o.as_tensor().clone(),
        heat_logits: h.as_tensor().clone(),
    };
    let aggregate = || {
        let (normals, pivots) = vote_plane(p.as_tensor(), &heads_of()).unwrap();
        Tensor::cat(&[&normals, &pivots], 1).unwrap()
    };
    let err = grad_check(
        &[p.clone(), n.clone(), o.clone(), h.clone()],
        &aggregate,
        40,
        23,
    );
    assert!(err < 1e-5, "vote_plane: worst relative FD error {err}");
    let mut r = rng(24);
    let targets = VoteTargets {
        // no vote at cos = 0 with its target, where 1 − |cos| has its kink
        normals: Tensor::new(&[[0.2f64, 0.9, 0.39], [0.6, 0.3, 0.74]], &Device::Cpu).unwrap(),
        offsets: rand_t(&mut r, &[2, 5, 3], DType::F64),
        heat: ((rand_t(&mut r, &[2, 5], DType::F64) + 1.0).unwrap() * 0.5).unwrap(),
    };
    let losses = || {
        let l = vote_losses(&heads_of(), &targets).unwrap();
        Tensor::stack(&[&l.normal, &l.offset, &l.heat], 0).unwrap()
    };
    let err = grad_check(&[n.clone(), o.clone(), h.clone()], &losses, 40, 25);
    assert!(err < 1e-5, "vote_losses: worst relative FD error {err}");
}
