//! Point blocks and attention: naive loops, f64 finite differences, invariances, weight sharing.
#![allow(clippy::needless_range_loop, clippy::cloned_ref_to_slice_refs)]

mod nn_common;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::nn::attention::*;
use gaptdar::nn::point::*;
use nn_common::*;
use rand::{Rng, SeedableRng};

fn pts(seed: u64, n: usize) -> Vec<[f32; 3]> {
    let mut r = rng(seed);
    (0..n)
        .map(|_| {
            [
                r.random_range(0.0..1.0),
                r.random_range(0.0..1.0),
                r.random_range(0.0..0.3),
            ]
        })
        .collect()
}

fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum()
}

#[test]
fn shared_mlp_eval_matches_manual_and_train_has_fd_gradients() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let mlp = SharedMlp::new(&[3, 5, 4], MlpOrder::BnRelu, true, vb.pp("m")).unwrap();
    let mut r = rng(1);
    let x = rand_t(&mut r, &[2, 7, 3], DType::F64);
    let y = flat(&mlp.forward_t(&x, false).unwrap());
    let data = vm.data().lock().unwrap();
    let (w0, b0, w1, b1) = (
        flat(data["m.layers.0.weight"].as_tensor()),
        flat(data["m.layers.0.bias"].as_tensor()),
        flat(data["m.layers.1.weight"].as_tensor()),
        flat(data["m.layers.1.bias"].as_tensor()),
    );
    drop(data);
    let xv = flat(&x);
    for p in 0..14 {
        let h: Vec<f64> = (0..5)
            .map(|o| {
                ((0..3).map(|i| w0[o * 3 + i] * xv[p * 3 + i]).sum::<f64>() + b0[o])
                    / (1.0f64 + 1e-5).sqrt()
            })
            .map(|v| v.max(0.0))
            .collect();
        for o in 0..4 {
            let want = (0..5).map(|i| w1[o * 5 + i] * h[i]).sum::<f64>() + b1[o];
            assert!((y[p * 4 + o] - want).abs() < 1e-12);
        }
    }
    // FD on seeded weights (eval check above used the default BN parameters)
    seed_vars(&vm, 21, 0.6);
    let xv = var(x);
    let mut vars = vec![xv.clone()];
    // weights, biases and BN affine parameters; running statistics do not enter a training-mode output
    let data = vm.data().lock().unwrap();
    vars.extend(
        data.iter()
            .filter(|(k, _)| !k.contains("running_"))
            .map(|(_, v)| v.clone()),
    );
    drop(data);
    let e = grad_check(
        &vars,
        &|| mlp.forward_t(xv.as_tensor(), true).unwrap(),
        20,
        2,
    );
    assert!(e < 1e-6, "mlp fd {e}");
}

#[test]
fn pointnet_global_feature_is_permutation_invariant_2d_and_3d() {
    for dim in [2usize, 3] {
        let vm = VarMap::new();
        let net = PointNet::new(
            &[dim, 16, 32],
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let mut r = rng(3);
        let x = rand_t(&mut r, &[1, 50, dim], DType::F32);
        let perm: Vec<u32> = (0..50u32).map(|i| (i * 17) % 50).collect();
        let xp = x
            .index_select(&Tensor::new(perm.as_slice(), &Device::Cpu).unwrap(), 1)
            .unwrap();
        let (g, p1) = net.forward_t(&x, false).unwrap();
        let (gp, _) = net.forward_t(&xp, false).unwrap();
        assert_eq!(g.dims(), &[1, 32]);
        assert_eq!(p1.dims(), &[1, 50, 16]);
        assert!(rel_err(&flat(&g), &flat(&gp)) < 1e-6);
    }
}

#[test]
fn fps_ball_query_knn_match_brute_force() {
    let p = pts(4, 300);
    let idx = farthest_point_sampling(&p, 40, 5).unwrap();
    assert_eq!(idx[0], 5);
    for j in 1..idx.len() {
        let mind = |i: usize| {
            idx[..j]
                .iter()
                .map(|&s| d2(&p[i], &p[s as usize]))
                .fold(f32::INFINITY, f32::min)
        };
        let best = (0..p.len()).map(mind).fold(f32::NEG_INFINITY, f32::max);
        assert_eq!(mind(idx[j] as usize), best, "step {j}");
    }
    let centres: Vec<[f32; 3]> = idx.iter().map(|&i| p[i as usize]).collect();
    let (rad, k) = (0.15f32, 8);
    let (nb, counts) = ball_query(&p, &centres, rad, k).unwrap();
    for (ci, c) in centres.iter().enumerate() {
        let within: Vec<u32> = (0..p.len() as u32)
            .filter(|&i| d2(&p[i as usize], c) <= rad * rad)
            .collect();
        let row = &nb[ci * k..(ci + 1) * k];
        let take = within.len().min(k);
        assert_eq!(&row[..take], &within[..take]);
        assert_eq!(counts[ci], take);
        assert!(row[take..].iter().all(|&v| v == within[0]));
    }
    let q = pts(5, 20);
    let (ki, kd) = knn(&p, &q, 3).unwrap();
    for (t, qq) in q.iter().enumerate() {
        let mut all: Vec<(f32, u32)> = p
            .iter()
            .enumerate()
            .map(|(i, s)| (d2(s, qq), i as u32))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for j in 0..3 {
            assert_eq!(ki[t * 3 + j], all[j].1);
            assert_eq!(kd[t * 3 + j], all[j].0);
        }
    }
}

#[test]
fn knn_interpolation_weights_and_set_abstraction_gradients() {
    let p = pts(6, 60);
    let q = pts(7, 15);
    let mut r = rng(8);
    let x = rand_t(&mut r, &[60, 4], DType::F64);
    let y = flat(&knn_interpolate(&x, &p, &q, 3).unwrap());
    let xv = flat(&x);
    let (ki, kd) = knn(&p, &q, 3).unwrap();
    for t in 0..15 {
        let w: Vec<f64> = (0..3)
            .map(|j| 1.0 / (kd[t * 3 + j] as f64).max(1e-16))
            .collect();
        let s: f64 = w.iter().sum();
        for c in 0..4 {
            let want: f64 = (0..3)
                .map(|j| w[j] / s * xv[ki[t * 3 + j] as usize * 4 + c])
                .sum();
            assert!((y[t * 4 + c] - want).abs() < 1e-6);
        }
    }
    // interpolating at the sources with k = 1 returns the features
    let same = knn_interpolate(&x, &p, &p, 1).unwrap();
    assert!(rel_err(&flat(&same), &xv) < 1e-12);
    // SA: shapes and FD gradients w.r.t. the input features
    let vm = VarMap::new();
    let sa = SetAbstraction::new(
        0.5,
        0.3,
        16,
        &[4 + 3, 8, 8],
        VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu),
    )
    .unwrap();
    seed_vars(&vm, 22, 0.6);
    let (centres, idx, f) = sa.forward_t(&x, &p, false).unwrap();
    assert_eq!((centres.len(), idx.len()), (30, 30));
    assert_eq!(f.dims(), &[30, 8]);
    let xvar = var(x);
    let e = grad_check(
        &[xvar.clone()],
        &|| sa.forward_t(xvar.as_tensor(), &p, false).unwrap().2,
        30,
        9,
    );
    assert!(e < 1e-6, "sa fd {e}");
    let fp = FeaturePropagation::new(
        3,
        &[8 + 4, 8],
        VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu).pp("fp"),
    )
    .unwrap();
    let out = fp
        .forward_t(&f, &centres, xvar.as_tensor(), &p, false)
        .unwrap();
    assert_eq!(out.dims(), &[60, 8]);
}

/// The offset-attention formula, per element.
fn naive_attention(
    q: &[f64],
    k: &[f64],
    v: &[f64],
    nq: usize,
    nk: usize,
    d: usize,
    w: [&[f64]; 4],
) -> Vec<f64> {
    let lin = |x: &[f64], n: usize, w: &[f64]| -> Vec<f64> {
        let mut o = vec![0.0; n * d];
        for i in 0..n {
            for a in 0..d {
                o[i * d + a] = (0..d).map(|b| w[a * d + b] * x[i * d + b]).sum();
            }
        }
        o
    };
    let norm = |x: &mut Vec<f64>, n: usize| {
        for i in 0..n {
            let s = (0..d)
                .map(|a| x[i * d + a].powi(2))
                .sum::<f64>()
                .sqrt()
                .max(1e-12);
            for a in 0..d {
                x[i * d + a] /= s;
            }
        }
    };
    let (mut qq, mut kk, vv) = (lin(q, nq, w[0]), lin(k, nk, w[1]), lin(v, nk, w[2]));
    norm(&mut qq, nq);
    norm(&mut kk, nk);
    let mut a = vec![0.0; nq * nk];
    for i in 0..nq {
        let s: Vec<f64> = (0..nk)
            .map(|j| (0..d).map(|c| qq[i * d + c] * kk[j * d + c]).sum())
            .collect();
        let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
        for j in 0..nk {
            a[i * nk + j] = (s[j] - m).exp() / z;
        }
    }
    for j in 0..nk {
        let col: f64 = (0..nq).map(|i| a[i * nk + j]).sum();
        for i in 0..nq {
            a[i * nk + j] /= 1e-9 + col;
        }
    }
    let mut off = vec![0.0; nq * d];
    for i in 0..nq {
        for c in 0..d {
            off[i * d + c] =
                q[i * d + c] - (0..nk).map(|j| a[i * nk + j] * vv[j * d + c]).sum::<f64>();
        }
    }
    lin(&off, nq, w[3])
        .into_iter()
        .map(|x| x.max(0.0))
        .collect()
}

#[test]
fn offset_attention_matches_formula_and_fd() {
    let vm = VarMap::new();
    let att = OffsetAttention::new(
        6,
        VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu).pp("a"),
    )
    .unwrap();
    seed_vars(&vm, 23, 0.6);
    let mut r = rng(10);
    let (nq, nk, d) = (9, 7, 6);
    let q = rand_t(&mut r, &[1, nq, d], DType::F64);
    let k = rand_t(&mut r, &[1, nk, d], DType::F64);
    let v = rand_t(&mut r, &[1, nk, d], DType::F64);
    let y = flat(&att.forward(&q, &k, &v).unwrap());
    let data = vm.data().lock().unwrap();
    let ws: Vec<Vec<f64>> = ["a.WQ", "a.WK", "a.WV", "a.WT"]
        .iter()
        .map(|n| flat(data[*n].as_tensor()))
        .collect();
    drop(data);
    let want = naive_attention(
        &flat(&q),
        &flat(&k),
        &flat(&v),
        nq,
        nk,
        d,
        [&ws[0], &ws[1], &ws[2], &ws[3]],
    );
    assert!(rel_err(&y, &want) < 1e-12);
    assert!(want.iter().any(|&x| x > 0.0));
    let (qv, kv, vv) = (var(q), var(k), var(v));
    let mut vars = vec![qv.clone(), kv.clone(), vv.clone()];
    vars.extend(vm.all_vars());
    let e = grad_check(
        &vars,
        &|| {
            att.forward(qv.as_tensor(), kv.as_tensor(), vv.as_tensor())
                .unwrap()
        },
        15,
        11,
    );
    assert!(e < 1e-6, "attention fd {e}");
}

#[test]
fn norms_match_naive_and_fd() {
    let mut r = rng(12);
    let x = rand_t(&mut r, &[2, 5, 4], DType::F64);
    let w = rand_t(&mut r, &[4], DType::F64);
    let b = rand_t(&mut r, &[4], DType::F64);
    let ln = flat(&layer_norm(&x, &w, &b, 1e-5).unwrap());
    let inn = flat(&instance_norm_points(&x, 1e-5).unwrap());
    let (xv, wv, bv) = (flat(&x), flat(&w), flat(&b));
    for bi in 0..2 {
        for n in 0..5 {
            let row: Vec<f64> = (0..4).map(|c| xv[(bi * 5 + n) * 4 + c]).collect();
            let m = row.iter().sum::<f64>() / 4.0;
            let var_ = row.iter().map(|v| (v - m).powi(2)).sum::<f64>() / 4.0;
            for c in 0..4 {
                assert!(
                    (ln[(bi * 5 + n) * 4 + c]
                        - ((row[c] - m) / (var_ + 1e-5).sqrt() * wv[c] + bv[c]))
                        .abs()
                        < 1e-12
                );
            }
        }
        for c in 0..4 {
            let col: Vec<f64> = (0..5).map(|n| xv[(bi * 5 + n) * 4 + c]).collect();
            let m = col.iter().sum::<f64>() / 5.0;
            let var_ = col.iter().map(|v| (v - m).powi(2)).sum::<f64>() / 5.0;
            for n in 0..5 {
                assert!(
                    (inn[(bi * 5 + n) * 4 + c] - (col[n] - m) / (var_ + 1e-5).sqrt()).abs() < 1e-12
                );
            }
        }
    }
    let (xv, wv, bv) = (var(x), var(w), var(b));
    assert!(
        grad_check(
            &[xv.clone(), wv.clone(), bv.clone()],
            &|| layer_norm(xv.as_tensor(), wv.as_tensor(), bv.as_tensor(), 1e-5).unwrap(),
            20,
            13
        ) < 1e-6
    );
    assert!(
        grad_check(
            &[xv.clone()],
            &|| instance_norm_points(xv.as_tensor(), 1e-5).unwrap(),
            20,
            14
        ) < 1e-6
    );
}

#[test]
fn fusion_transformer_shares_self_attention_and_is_seeded() {
    let build = |seed| {
        let vm = VarMap::new();
        let t = FusionTransformer::new(
            8,
            8,
            0.1,
            seed,
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        // seeded weights (candle's VarMap init is not seeded), so that this test is deterministic
        let mut r = rng(99);
        let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        for k in names {
            if k.contains("running_") {
                continue;
            }
            let v = vm.data().lock().unwrap()[&k].clone();
            v.set(&(rand_t(&mut r, v.dims(), DType::F32) * 0.6).unwrap())
                .unwrap();
        }
        (vm, t)
    };
    let (vm, t) = build(0);
    let keys: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    assert_eq!(
        keys.iter().filter(|k| k.ends_with(".WQ")).count(),
        2,
        "one shared self-attention + one cross-attention: {keys:?}"
    );
    assert!(
        keys.iter().any(|k| k == "self_attn.WQ")
            && keys.iter().any(|k| k == "decoder.cross_attn.WQ")
    );
    let mut r = rng(15);
    let f1 = rand_t(&mut r, &[1, 30, 8], DType::F32);
    let p1 = rand_t(&mut r, &[1, 30, 6], DType::F32);
    let f2 = rand_t(&mut r, &[1, 20, 8], DType::F32);
    let p2 = rand_t(&mut r, &[1, 20, 3], DType::F32);
    let y = t.forward_t(&f1, &p1, &f2, &p2, true).unwrap();
    // the template reaches the output (cross-attention), and the shared weights get gradient
    let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    let data = vm.data().lock().unwrap();
    for k in [
        "self_attn.WQ",
        "self_attn.ffn.linear1.weight",
        "encoder.self_posembed.position_embedding_head.0.weight",
        "decoder.cross_attn.WV",
    ] {
        let s = g
            .get(data[k].as_tensor())
            .unwrap_or_else(|| panic!("no grad {k}"))
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(s > 0.0, "{k}: {s}");
    }
    drop(data);
    // same seed, same weights ⇒ same training-mode output (dropout is seeded)
    let (vm2, t2) = build(0);
    for (k, v) in vm.data().lock().unwrap().iter() {
        vm2.data().lock().unwrap()[k].set(v.as_tensor()).unwrap();
    }
    let (vm3, t3) = build(0);
    for (k, v) in vm.data().lock().unwrap().iter() {
        vm3.data().lock().unwrap()[k].set(v.as_tensor()).unwrap();
    }
    let a = flat(&t2.forward_t(&f1, &p1, &f2, &p2, true).unwrap());
    let b = flat(&t3.forward_t(&f1, &p1, &f2, &p2, true).unwrap());
    assert_eq!(a, b);
    let e = flat(&t2.forward_t(&f1, &p1, &f2, &p2, false).unwrap());
    assert_ne!(a, e, "dropout is active in training");
}

#[test]
fn batched_pointnet2_equals_per_cloud_runs_and_has_fd_gradients() {
    let cfg = PointNet2Config {
        in_channels: 3,
        sa1: SaLevel {
            ratio: 0.5,
            radius: 0.3,
            k: 8,
            mlp: vec![8, 8],
        },
        sa2: SaLevel {
            ratio: 0.5,
            radius: 0.5,
            k: 8,
            mlp: vec![8, 16],
        },
        global_mlp: vec![16],
        fp3: vec![8],
        fp2: vec![8],
        fp1: vec![8],
        pyg: Default::default(),
    };
    let vm = VarMap::new();
    let net = PointNet2::new(&cfg, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu)).unwrap();
    seed_vars(&vm, 41, 0.6);
    let (pa, pb) = (pts(30, 40), pts(31, 25));
    let mut r = rng(32);
    let (xa, xb) = (
        rand_t(&mut r, &[40, 3], DType::F64),
        rand_t(&mut r, &[25, 3], DType::F64),
    );
    let x = Tensor::cat(&[&xa, &xb], 0).unwrap();
    let pos: Vec<[f32; 3]> = pa.iter().chain(&pb).copied().collect();
    // Eval mode: BatchNorm uses running statistics, so batching must not change any row.
    let (h, g) = net.forward_t(&x, &pos, &[40, 25], false).unwrap();
    assert_eq!(h.dims(), &[65, 8]);
    assert_eq!(g.dims(), &[2, 16]);
    let (ha, ga) = net.forward_t(&xa, &pa, &[40], false).unwrap();
    let (hb, gb) = net.forward_t(&xb, &pb, &[25], false).unwrap();
    let hv = flat(&h);
    assert!(rel_err(&hv[..40 * 8], &flat(&ha)) < 1e-12);
    assert!(rel_err(&hv[40 * 8..], &flat(&hb)) < 1e-12);
    let gv = flat(&g);
    assert!(rel_err(&gv[..16], &flat(&ga)) < 1e-12);
    assert!(rel_err(&gv[16..], &flat(&gb)) < 1e-12);
    // The second cloud's features do not reach the first cloud's outputs.
    let xb2 = (xb.clone() + 1.0).unwrap();
    let (h2, _) = net
        .forward_t(
            &Tensor::cat(&[&xa, &xb2], 0).unwrap(),
            &pos,
            &[40, 25],
            false,
        )
        .unwrap();
    assert_eq!(flat(&h2)[..40 * 8], hv[..40 * 8]);
    // Gradients with respect to the input features against f64 finite differences.
    let xvar = var(x);
    let e = grad_check(
        &[xvar.clone()],
        &|| {
            net.forward_t(xvar.as_tensor(), &pos, &[40, 25], false)
                .unwrap()
                .0
        },
        30,
        12,
    );
    assert!(e < 1e-6, "pointnet2 fd {e}");
    // Bad cloud sizes are typed errors.
    assert!(net.forward_t(&xa, &pa, &[30], false).is_err());
}

#[test]
fn chamfer_distance_matches_the_metric_and_finite_differences() {
    use gaptdar::nn::chamfer::chamfer_distance;
    // Value: against the metric's own loop on two sets of different sizes, per batch element.
    let (a0, b0, a1, b1) = (pts(11, 40), pts(12, 25), pts(13, 40), pts(14, 25));
    let t = |v: Vec<&Vec<[f32; 3]>>| {
        let n = v[0].len();
        let flat: Vec<f32> = v.iter().flat_map(|s| s.iter().flatten().copied()).collect();
        Tensor::from_vec(flat, (v.len(), n, 3), &Device::Cpu).unwrap()
    };
    let got = chamfer_distance(&t(vec![&a0, &a1]), &t(vec![&b0, &b1]))
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    let want = 0.5
        * (gaptdar::metrics::d_chamfer(&a0, &b0).unwrap()
            + gaptdar::metrics::d_chamfer(&a1, &b1).unwrap());
    assert!((got - want).abs() < 1e-6, "chamfer {got} vs metric {want}");
    // Gradient: f64 central differences w.r.t. both sets (random points: no ties within ±1e-6).
    let mut r = rng(15);
    let p = candle_core::Var::from_tensor(&rand_t(&mut r, &[2, 9, 3], DType::F64)).unwrap();
    let g = candle_core::Var::from_tensor(&rand_t(&mut r, &[2, 6, 3], DType::F64)).unwrap();
    let f = || chamfer_distance(p.as_tensor(), g.as_tensor()).unwrap();
    let worst = grad_check(&[p.clone(), g.clone()], &f, 54, 16);
    assert!(worst < 1e-4, "chamfer gradient rel. error {worst}");
    // Shapes are checked.
    assert!(chamfer_distance(&t(vec![&a0]), &t(vec![&b0, &b1])).is_err());
}

/// Sets every BatchNorm's running statistics and affine parameters of `vm` to values far from their defaults.
fn perturb_batch_norms(vm: &VarMap, seed: u64) {
    let mut r = rand::rngs::StdRng::seed_from_u64(seed);
    let data = vm.data().lock().unwrap();
    let mut named: Vec<_> = data.iter().collect();
    named.sort_by(|a, b| a.0.cmp(b.0)); // the map's order is not seeded
    for (name, var) in named {
        let (lo, hi) = if name.ends_with("running_var") {
            (0.2f32, 3.0)
        } else if name.contains(".bn.") {
            (-1.5, 1.5)
        } else {
            continue;
        };
        let n = var.elem_count();
        let v: Vec<f32> = (0..n).map(|_| r.random_range(lo..hi)).collect();
        var.set(&Tensor::from_vec(v, var.shape(), var.device()).unwrap())
            .unwrap();
    }
}

#[test]
fn folded_mlp_is_the_inference_mlp_for_both_orders() {
    let dev = Device::Cpu;
    let mut r = rand::rngs::StdRng::seed_from_u64(5);
    let x: Vec<f32> = (0..40 * 6).map(|_| r.random_range(-2.0f32..2.0)).collect();
    let x = Tensor::from_vec(x, (40, 6), &dev).unwrap();
    for order in [MlpOrder::BnRelu, MlpOrder::ReluBn] {
        for plain_last in [true, false] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let mlp = SharedMlp::new(&[6, 16, 8, 3], order, plain_last, vb).unwrap();
            // seeded weights (candle's initialisation is not), then trained-looking BatchNorms
            seed_vars(&vm, 4, 0.8);
            perturb_batch_norms(&vm, 9);
            let want = mlp.forward_t(&x, false).unwrap();
            let folded = mlp.folded().unwrap();
            // a last ReluBn BatchNorm stands alone as a diagonal map
            let maps = 3 + usize::from(order == MlpOrder::ReluBn && !plain_last);
            assert_eq!(folded.len(), maps);
            let got = folded.forward(&x).unwrap();
            let (g, w) = (flat(&got), flat(&want));
            let gap = g
                .iter()
                .zip(&w)
                .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
            let scale = w.iter().fold(0f64, |m, v| m.max(v.abs()));
            assert!(scale > 0.1, "{order:?}: a degenerate output {scale}");
            assert!(
                gap < 1e-5 * scale.max(1.0),
                "{order:?} plain_last {plain_last}: {gap}"
            );
            // the first map's affine part, then the rest, is the whole
            let split = folded
                .forward_after_affine(0, &folded.affine(0, &x).unwrap())
                .unwrap();
            let same = (split - &got).unwrap().abs().unwrap().max_all().unwrap();
            assert_eq!(same.to_scalar::<f32>().unwrap(), 0.0);
            // and on host rows, in blocks (40 rows: one partial block)
            let mut pre = folded
                .affine(0, &x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let rows = folded.forward_rows_after_affine(0, &mut pre).unwrap();
            assert_eq!(rows.len(), g.len());
            for (a, b) in rows.iter().zip(&g) {
                assert!(
                    (f64::from(*a) - b).abs() < 1e-5 * scale.max(1.0),
                    "host rows {a} vs {b}"
                );
            }
            assert!(folded.forward_rows_after_affine(0, &mut pre[..7]).is_err());
        }
    }
}
