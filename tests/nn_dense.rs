//! Dense 3D ops and grid ops against naive loops and f64 finite differences; UNet3D structure.

#![allow(
    clippy::identity_op,
    clippy::erasing_op,
    clippy::too_many_arguments,
    clippy::cloned_ref_to_slice_refs,
    clippy::needless_range_loop
)]

mod nn_common;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::nn::dense3d::*;
use gaptdar::nn::grid::*;
use nn_common::*;
use rand::Rng;

fn naive_conv3d(
    x: &[f64],
    (b, c, d, h, w): (usize, usize, usize, usize, usize),
    wt: &[f64],
    o: usize,
    k: usize,
    p: usize,
) -> Vec<f64> {
    let (od, oh, ow) = (d + 2 * p - k + 1, h + 2 * p - k + 1, w + 2 * p - k + 1);
    let mut out = vec![0.0; b * o * od * oh * ow];
    for bi in 0..b {
        for oc in 0..o {
            for z in 0..od {
                for y in 0..oh {
                    for xx in 0..ow {
                        let mut s = 0.0;
                        for ic in 0..c {
                            for a in 0..k {
                                for bb in 0..k {
                                    for cc in 0..k {
                                        let (zi, yi, xi) = (
                                            z as isize + a as isize - p as isize,
                                            y as isize + bb as isize - p as isize,
                                            xx as isize + cc as isize - p as isize,
                                        );
                                        if zi < 0
                                            || yi < 0
                                            || xi < 0
                                            || zi >= d as isize
                                            || yi >= h as isize
                                            || xi >= w as isize
                                        {
                                            continue;
                                        }
                                        let xv = x[(((bi * c + ic) * d + zi as usize) * h
                                            + yi as usize)
                                            * w
                                            + xi as usize];
                                        s += xv * wt[(((oc * c + ic) * k + a) * k + bb) * k + cc];
                                    }
                                }
                            }
                        }
                        out[(((bi * o + oc) * od + z) * oh + y) * ow + xx] = s;
                    }
                }
            }
        }
    }
    out
}

#[test]
fn conv3d_fused_and_composed_match_naive_and_fd() {
    let mut r = rng(1);
    type Conv = fn(&Tensor, &Tensor, usize) -> gaptdar::Result<Tensor>;
    let paths: [(&str, Conv); 2] = [("fused", conv3d), ("composed", conv3d_composed)];
    for (k, p) in [(3usize, 1usize), (1, 0), (3, 0)] {
        let dims = (2, 3, 4, 5, 6);
        let x = rand_t(&mut r, &[2, 3, 4, 5, 6], DType::F64);
        let w = rand_t(&mut r, &[4, 3, k, k, k], DType::F64);
        let want = naive_conv3d(&flat(&x), dims, &flat(&w), 4, k, p);
        for (name, f) in paths {
            let y = f(&x, &w, p).unwrap();
            let o = 4 + 2 * p - k + 1;
            assert_eq!(y.dims(), &[2, 4, o, o + 1, o + 2]);
            assert!(rel_err(&flat(&y), &want) < 1e-12, "{name} k{k} p{p}");
            let (xv, wv) = (var(x.clone()), var(w.clone()));
            let e = grad_check(
                &[xv.clone(), wv.clone()],
                &|| f(xv.as_tensor(), wv.as_tensor(), p).unwrap(),
                25,
                2,
            );
            assert!(e < 1e-6, "{name} k{k} p{p} fd {e}");
        }
        // f32 fused equals f32 composed
        let (x32, w32) = (
            x.to_dtype(DType::F32).unwrap(),
            w.to_dtype(DType::F32).unwrap(),
        );
        let a = flat(&conv3d(&x32, &w32, p).unwrap());
        let b = flat(&conv3d_composed(&x32, &w32, p).unwrap());
        assert!(rel_err(&a, &b) < 1e-5);
    }
}

#[test]
fn max_pool_and_upsample_match_naive_and_fd() {
    let mut r = rng(3);
    let x = rand_t(&mut r, &[1, 2, 4, 6, 2], DType::F64);
    let y = max_pool3d_2(&x).unwrap();
    assert_eq!(y.dims(), &[1, 2, 2, 3, 1]);
    let xv = flat(&x);
    let yv = flat(&y);
    let mut j = 0;
    for c in 0..2 {
        for z in 0..2 {
            for yy in 0..3 {
                let mut m = f64::NEG_INFINITY;
                for (a, b, cc) in itertools(2) {
                    m = m.max(xv[((c * 4 + 2 * z + a) * 6 + 2 * yy + b) * 2 + cc]);
                }
                assert_eq!(yv[j], m);
                j += 1;
            }
        }
    }
    let v = var(x.clone());
    assert!(
        grad_check(
            &[v.clone()],
            &|| max_pool3d_2(v.as_tensor()).unwrap(),
            30,
            4
        ) < 1e-6
    );
    // nearest upsample to a non-integer size follows floor(dst·in/out)
    let u = upsample_nearest3d(&x, (8, 9, 3)).unwrap();
    assert_eq!(u.dims(), &[1, 2, 8, 9, 3]);
    let uv = flat(&u);
    for c in 0..2 {
        for z in 0..8 {
            for yy in 0..9 {
                for xx in 0..3 {
                    let src = ((c * 4 + z * 4 / 8) * 6 + yy * 6 / 9) * 2 + xx * 2 / 3;
                    assert_eq!(uv[((c * 8 + z) * 9 + yy) * 3 + xx], xv[src]);
                }
            }
        }
    }
    let v = var(x);
    assert!(
        grad_check(
            &[v.clone()],
            &|| upsample_nearest3d(v.as_tensor(), (8, 12, 4)).unwrap(),
            30,
            5
        ) < 1e-6
    );
}

fn itertools(n: usize) -> Vec<(usize, usize, usize)> {
    let mut v = Vec::new();
    for a in 0..n {
        for b in 0..n {
            for c in 0..n {
                v.push((a, b, c));
            }
        }
    }
    v
}

#[test]
fn group_norm_matches_naive_and_fd() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let gn = GroupNorm::new(2, 4, 1e-5, vb.pp("gn")).unwrap();
    let mut r = rng(6);
    // non-trivial affine parameters
    for (name, v) in vm.data().lock().unwrap().iter() {
        let n = v.elem_count();
        v.set(&Tensor::from_vec(rand_vec(&mut r, n), n, &Device::Cpu).unwrap())
            .unwrap();
        assert!(name.starts_with("gn."));
    }
    let x = rand_t(&mut r, &[2, 4, 3, 2, 2], DType::F64)
        .affine(2.0, 0.5)
        .unwrap();
    let y = flat(&gn.forward(&x).unwrap());
    let xv = flat(&x);
    let data = vm.data().lock().unwrap();
    let wv = flat(data["gn.weight"].as_tensor());
    let bv = flat(data["gn.bias"].as_tensor());
    drop(data);
    let sp = 12;
    for b in 0..2 {
        for g in 0..2 {
            let s: Vec<f64> = (0..2 * sp).map(|i| xv[(b * 4 + g * 2) * sp + i]).collect();
            let m = s.iter().sum::<f64>() / s.len() as f64;
            let var_ = s.iter().map(|v| (v - m).powi(2)).sum::<f64>() / s.len() as f64;
            for i in 0..2 * sp {
                let ch = g * 2 + i / sp;
                let want = (s[i] - m) / (var_ + 1e-5).sqrt() * wv[ch] + bv[ch];
                assert!((y[(b * 4 + g * 2) * sp + i] - want).abs() < 1e-10);
            }
        }
    }
    let xv = var(x);
    let mut vars = vec![xv.clone()];
    vars.extend(vm.all_vars());
    assert!(grad_check(&vars, &|| gn.forward(xv.as_tensor()).unwrap(), 20, 7) < 1e-6);
}

#[test]
fn unet3d_paper_parameter_count_and_small_forward_backward() {
    let vm = VarMap::new();
    let _ = UNet3D::new(
        &UNet3DConfig::paper(),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let n: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
    // (cin, cout) of every SingleConv of pytorch-3dunet's UNet3D(128, 128, f_maps=32, 4 levels)
    let convs = [
        (128, 128),
        (128, 32),
        (32, 32),
        (32, 64),
        (64, 64),
        (64, 128),
        (128, 128),
        (128, 256),
        (384, 128),
        (128, 128),
        (192, 64),
        (64, 64),
        (96, 32),
        (32, 32),
    ];
    let want: usize = convs.iter().map(|(i, o)| i * o * 27 + 2 * i).sum::<usize>() + 32 * 128 + 128;
    assert_eq!(n, want);
    assert!(
        (n as f64 / 4.6e6 - 1.0).abs() < 0.01,
        "GarmentNets brief: ≈4.6 M params, got {n}"
    );
    assert!(vm
        .data()
        .lock()
        .unwrap()
        .contains_key("encoders.0.basic_module.SingleConv1.groupnorm.weight"));
    assert!(vm
        .data()
        .lock()
        .unwrap()
        .contains_key("decoders.2.basic_module.SingleConv2.conv.weight"));

    let vm = VarMap::new();
    let net = UNet3D::new(
        &UNet3DConfig::small(),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )
    .unwrap();
    seed_vars(&vm, 25, 0.05);
    let mut r = rng(8);
    let x = rand_t(&mut r, &[1, 32, 8, 8, 8], DType::F32);
    let y = net.forward(&x).unwrap();
    assert_eq!(y.dims(), &[1, 32, 8, 8, 8]);
    let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    for v in vm.all_vars() {
        let s = g
            .get(v.as_tensor())
            .expect("grad")
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(s.is_finite() && s > 0.0);
    }
    // full f64 FD check on a tiny net (2 levels)
    let vm = VarMap::new();
    let cfg = UNet3DConfig {
        in_channels: 2,
        out_channels: 2,
        f_maps: 4,
        num_levels: 2,
        num_groups: 2,
    };
    let net = UNet3D::new(&cfg, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu)).unwrap();
    seed_vars(&vm, 24, 0.5);
    let x = var(rand_t(&mut r, &[1, 2, 4, 4, 4], DType::F64));
    let mut vars = vec![x.clone()];
    vars.extend(vm.all_vars());
    let e = grad_check(&vars, &|| net.forward(x.as_tensor()).unwrap(), 6, 9);
    assert!(e < 1e-5, "unet fd {e}");
}

#[test]
fn scatter_max_matches_naive_with_empty_voxels_and_fd() {
    let mut r = rng(10);
    let (n, c, size) = (60, 3, 27);
    let src = rand_t(&mut r, &[n, c], DType::F64);
    // voxels 0..20 only, so 21..26 stay empty
    let idx: Vec<u32> = (0..n).map(|_| r.random_range(0..20)).collect();
    let y = flat(&scatter_max(&src, &idx, size).unwrap());
    let s = flat(&src);
    for v in 0..size {
        for ch in 0..c {
            let vals: Vec<f64> = (0..n)
                .filter(|&i| idx[i] as usize == v)
                .map(|i| s[i * c + ch])
                .collect();
            let want = if vals.is_empty() {
                0.0
            } else {
                vals.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            };
            assert_eq!(y[v * c + ch], want);
        }
    }
    assert!(y[21 * c..].iter().all(|&v| v == 0.0));
    let sv = var(src);
    let e = grad_check(
        &[sv.clone()],
        &|| scatter_max(sv.as_tensor(), &idx, size).unwrap(),
        60,
        11,
    );
    assert!(e < 1e-6, "scatter max fd {e}");
    // volume layout b·d³ + ix·d² + iy·d + iz, indexed [b, c, ix, iy, iz]
    let pts = [[0.0f32, 0.5, 1.0], [0.99, 0.0, 0.3]];
    let gi = grid_index(&pts, Some(&[1, 0]), 4).unwrap();
    assert_eq!(gi, vec![64 + (0 * 16 + 1 * 4 + 3), 2 * 16 + 0 + 0]);
    let f = Tensor::new(&[[1.0f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap();
    let vol = scatter_max_volume(&f, &gi, 2, 4).unwrap();
    assert_eq!(vol.dims(), &[2, 2, 4, 4, 4]);
    let at = |b: usize, ch: usize, x: usize, y: usize, z: usize| {
        vol.get(b)
            .unwrap()
            .get(ch)
            .unwrap()
            .get(x)
            .unwrap()
            .get(y)
            .unwrap()
            .get(z)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    assert_eq!(at(1, 1, 0, 1, 3), 2.0);
    assert_eq!(at(0, 0, 2, 0, 0), 3.0);
    assert_eq!(vol.sum_all().unwrap().to_scalar::<f32>().unwrap(), 10.0);
}

/// torch grid_sample (5-D, bilinear, align_corners=True, border), written per query.
fn naive_sample(vol: &[f64], (c, d, h, w): (usize, usize, usize, usize), q: [f64; 3]) -> Vec<f64> {
    let clampf = |v: f64, s: usize| v.max(0.0).min((s - 1) as f64);
    let ix = clampf((q[0] + 1.0) / 2.0 * (w - 1) as f64, w);
    let iy = clampf((q[1] + 1.0) / 2.0 * (h - 1) as f64, h);
    let iz = clampf((q[2] + 1.0) / 2.0 * (d - 1) as f64, d);
    let (x0, y0, z0) = (ix.floor(), iy.floor(), iz.floor());
    let mut out = vec![0.0; c];
    for (dz, dy, dx) in itertools(2) {
        let (xc, yc, zc) = (x0 + dx as f64, y0 + dy as f64, z0 + dz as f64);
        let wgt = (1.0 - (ix - xc).abs()) * (1.0 - (iy - yc).abs()) * (1.0 - (iz - zc).abs());
        if xc > (w - 1) as f64 || yc > (h - 1) as f64 || zc > (d - 1) as f64 || wgt <= 0.0 {
            continue;
        }
        for ch in 0..c {
            out[ch] += wgt * vol[((ch * d + zc as usize) * h + yc as usize) * w + xc as usize];
        }
    }
    out
}

#[test]
fn trilinear_sampling_matches_naive_is_exact_on_linear_fields_and_fd() {
    let mut r = rng(12);
    let (b, c, d, h, w) = (2, 3, 4, 5, 6);
    let vol = rand_t(&mut r, &[b, c, d, h, w], DType::F64);
    let m = 40;
    // include out-of-range queries (border clamp)
    let q: Vec<f64> = (0..b * m * 3).map(|_| r.random_range(-1.2..1.2)).collect();
    let grid = Tensor::from_vec(q.clone(), (b, m, 3), &Device::Cpu).unwrap();
    let s = flat(&trilinear_sample(&vol, &grid).unwrap());
    let vv = flat(&vol);
    for bi in 0..b {
        for j in 0..m {
            let qq = [
                q[(bi * m + j) * 3],
                q[(bi * m + j) * 3 + 1],
                q[(bi * m + j) * 3 + 2],
            ];
            let want = naive_sample(
                &vv[bi * c * d * h * w..(bi + 1) * c * d * h * w],
                (c, d, h, w),
                qq,
            );
            for ch in 0..c {
                assert!((s[(bi * m + j) * c + ch] - want[ch]).abs() < 1e-12);
            }
        }
    }
    // a field linear in the voxel indices is reproduced exactly inside the volume
    let mut lin = Vec::new();
    for z in 0..d {
        for y in 0..h {
            for x in 0..w {
                lin.push(1.0 + 2.0 * x as f64 - 0.5 * y as f64 + 3.0 * z as f64);
            }
        }
    }
    let lv = Tensor::from_vec(lin, (1, 1, d, h, w), &Device::Cpu).unwrap();
    let qi: Vec<f64> = (0..m * 3).map(|_| r.random_range(-1.0..1.0)).collect();
    let g = Tensor::from_vec(qi.clone(), (1, m, 3), &Device::Cpu).unwrap();
    let sl = flat(&trilinear_sample(&lv, &g).unwrap());
    for j in 0..m {
        let px = (qi[j * 3] + 1.0) / 2.0 * (w - 1) as f64;
        let py = (qi[j * 3 + 1] + 1.0) / 2.0 * (h - 1) as f64;
        let pz = (qi[j * 3 + 2] + 1.0) / 2.0 * (d - 1) as f64;
        assert!((sl[j] - (1.0 + 2.0 * px - 0.5 * py + 3.0 * pz)).abs() < 1e-12);
    }
    // gradients to the volume and the query points (queries inside, away from the clamp's kink)
    let qin: Vec<f64> = (0..b * m * 3)
        .map(|_| r.random_range(-0.95..0.95))
        .collect();
    let vv = var(vol);
    let gv = var(Tensor::from_vec(qin, (b, m, 3), &Device::Cpu).unwrap());
    let e = grad_check(
        &[vv.clone(), gv.clone()],
        &|| trilinear_sample(vv.as_tensor(), gv.as_tensor()).unwrap(),
        40,
        13,
    );
    assert!(e < 1e-6, "trilinear fd {e}");
}

#[test]
fn host_trilinear_rows_match_naive_sampling_and_the_tensor_op() {
    let mut r = rng(21);
    // a size-1 axis included: both corners on it are 0
    for (b, c, d, h, w) in [(2, 5, 4, 3, 6), (1, 2, 1, 4, 3)] {
        let vol = rand_t(&mut r, &[b, c, d, h, w], DType::F32);
        let m = 300;
        // out-of-range queries (border clamp) and exact corners
        let mut q: Vec<[f32; 3]> = (0..b * m)
            .map(|_| [0; 3].map(|_: i32| r.random_range(-1.3f32..1.3)))
            .collect();
        q[0] = [-1.0, -1.0, -1.0];
        q[1] = [1.0, 1.0, 1.0];
        let rows = vol.permute((0, 2, 3, 4, 1)).unwrap().flatten_all().unwrap();
        let rows = rows.to_vec1::<f32>().unwrap();
        let host = trilinear_sample_rows(&rows, [b, d, h, w, c], &q).unwrap();
        let flatq: Vec<f32> = q.iter().flatten().copied().collect();
        let grid = Tensor::from_vec(flatq, (b, m, 3), &Device::Cpu).unwrap();
        let op = trilinear_sample(&vol, &grid)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let vv: Vec<f64> = vol
            .to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let per = c * d * h * w;
        for (i, qi) in q.iter().enumerate() {
            let bi = i / m;
            let want = naive_sample(
                &vv[bi * per..(bi + 1) * per],
                (c, d, h, w),
                qi.map(f64::from),
            );
            for ch in 0..c {
                let got = host[i * c + ch];
                assert!((f64::from(got) - want[ch]).abs() < 1e-5, "query {i}");
                assert!(
                    (got - op[i * c + ch]).abs() < 1e-6,
                    "query {i} against the op"
                );
            }
        }
    }
    // the wrong number of values, and a non-finite query, are typed errors
    assert!(trilinear_sample_rows(&[0.0; 7], [1, 2, 2, 2, 1], &[[0.0; 3]]).is_err());
    assert!(trilinear_sample_rows(&[0.0; 8], [1, 2, 2, 2, 1], &[[f32::NAN, 0.0, 0.0]]).is_err());
}
