//! Sparse conv: golden fixtures (torch float64 dense conv3d), naive loops, f64 finite differences, caching,
//! batch norm over active sites, voxelisation.

#![allow(
    clippy::identity_op,
    clippy::erasing_op,
    clippy::too_many_arguments,
    clippy::cloned_ref_to_slice_refs,
    clippy::needless_range_loop
)]

mod nn_common;

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::nn::sparse::*;
use nn_common::*;
use rand::Rng;

const GOLDEN: &str = "../shared/fixtures/sparse_conv/sparse_conv_golden.safetensors";
const SHEET: &str = "../shared/fixtures/bench_sheet/sheet_points.safetensors";

fn golden() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(GOLDEN, &Device::Cpu)
        .expect("golden fixture (../shared) missing")
}

fn coords_of(t: &Tensor) -> Vec<Coord> {
    t.to_vec2::<i32>()
        .unwrap()
        .into_iter()
        .map(|r| [0, r[0], r[1], r[2]])
        .collect()
}

fn vb_with(w: &Tensor) -> VarBuilder<'static> {
    let mut m = HashMap::new();
    m.insert("kernel".to_string(), w.clone());
    VarBuilder::from_tensors(m, DType::F32, &Device::Cpu)
}

fn k_of(w: &Tensor) -> usize {
    match w.dim(0).unwrap() {
        27 => 3,
        125 => 5,
        1 => 1,
        k => panic!("unexpected K {k}"),
    }
}

#[test]
fn golden_submanifold_k3_k5() {
    let g = golden();
    for name in ["subm3", "subm5"] {
        let w = &g[&format!("{name}.weight")];
        let (_, cin, cout) = w.dims3().unwrap();
        let x = SparseTensor::from_coords(
            coords_of(&g[&format!("{name}.coords")]),
            g[&format!("{name}.features")].clone(),
        )
        .unwrap();
        let want = flat(&g[&format!("{name}.output")]);
        for path in [ConvPath::Fused, ConvPath::Composed] {
            let conv = SparseConv3d::new(cin, cout, k_of(w), 1, false, vb_with(w))
                .unwrap()
                .with_path(path);
            let y = conv.forward(&x).unwrap();
            assert_eq!(y.coords(), x.coords());
            let e = rel_err(&flat(y.features()), &want);
            assert!(e <= 1e-4, "{name} {path:?}: rel err {e}");
        }
    }
}

#[test]
fn golden_strided_k3_s2() {
    let g = golden();
    let w = &g["down3.weight"];
    let (_, cin, cout) = w.dims3().unwrap();
    let x = SparseTensor::from_coords(coords_of(&g["down3.coords"]), g["down3.features"].clone())
        .unwrap();
    let want_coords = coords_of(&g["down3.out_coords"]);
    let want = g["down3.output"].to_vec2::<f32>().unwrap();
    for path in [ConvPath::Fused, ConvPath::Composed] {
        let conv = SparseConv3d::new(cin, cout, 3, 2, false, vb_with(w))
            .unwrap()
            .with_path(path);
        let y = conv.forward(&x).unwrap();
        assert_eq!(y.stride(), 2);
        assert_eq!(y.len(), want_coords.len(), "site count (unique floor(c/2))");
        // our rows follow first appearance; match the fixture's rows by coordinate
        let got = y.features().to_vec2::<f32>().unwrap();
        let mut a = Vec::new();
        let mut b = Vec::new();
        for (j, c) in want_coords.iter().enumerate() {
            let r = y.coord_set().row(c).expect("fixture output site missing") as usize;
            a.extend(got[r].iter().map(|&v| v as f64));
            b.extend(want[j].iter().map(|&v| v as f64));
        }
        let e = rel_err(&a, &b);
        assert!(e <= 1e-4, "down3 {path:?}: rel err {e}");
    }
}

#[test]
fn golden_transposed_k3_s2() {
    let g = golden();
    let w = &g["up3.weight"];
    let (_, cin, cout) = w.dims3().unwrap();
    let ctx = SparseContext::new();
    let coarse = Arc::new(CoordSet::new(coords_of(&g["up3.coords"]), 2).unwrap());
    let fine = Arc::new(CoordSet::new(coords_of(&g["up3.out_coords"]), 1).unwrap());
    let x = SparseTensor::new(coarse, g["up3.features"].clone(), ctx.clone()).unwrap();
    let n_fine = fine.len();
    let target = SparseTensor::new(
        fine,
        Tensor::zeros((n_fine, 1), DType::F32, &Device::Cpu).unwrap(),
        ctx,
    )
    .unwrap();
    let want = flat(&g["up3.output"]);
    for path in [ConvPath::Fused, ConvPath::Composed] {
        let conv = SparseConvTranspose3d::new(cin, cout, 3, false, vb_with(w))
            .unwrap()
            .with_path(path);
        let y = conv.forward(&x, &target).unwrap();
        assert_eq!(y.coords(), target.coords());
        let e = rel_err(&flat(y.features()), &want);
        assert!(e <= 1e-4, "up3 {path:?}: rel err {e}");
    }
}

/// Random blob of sites in two batches.
fn random_sites(seed: u64, n: usize, extent: i32) -> Vec<Coord> {
    let mut r = rng(seed);
    let mut seen = std::collections::HashSet::new();
    let mut v = Vec::new();
    while v.len() < n {
        let c = [
            r.random_range(0..2),
            r.random_range(0..extent),
            r.random_range(0..extent),
            r.random_range(0..extent / 2),
        ];
        if seen.insert(c) {
            v.push(c);
        }
    }
    v
}

/// Naive loop: out[o] = Σ_kk x[i]·W[kk] with fine(i) = step·coarse(o) + d (fine→coarse), or the reverse.
fn naive(
    fine: &[Coord],
    coarse: &[Coord],
    step: i32,
    k: usize,
    x: &[f64],
    w: &[f64],
    cin: usize,
    cout: usize,
    up: bool,
) -> Vec<f64> {
    let fidx: HashMap<Coord, usize> = fine.iter().enumerate().map(|(i, c)| (*c, i)).collect();
    let n_out = if up { fine.len() } else { coarse.len() };
    let mut out = vec![0.0; n_out * cout];
    for (o, c) in coarse.iter().enumerate() {
        for (kk, d) in kernel_offsets(k).iter().enumerate() {
            let q = [
                c[0],
                step * c[1] + d[0],
                step * c[2] + d[1],
                step * c[3] + d[2],
            ];
            if let Some(&i) = fidx.get(&q) {
                let (src, dst) = if up { (o, i) } else { (i, o) };
                for a in 0..cin {
                    for b in 0..cout {
                        out[dst * cout + b] += x[src * cin + a] * w[(kk * cin + a) * cout + b];
                    }
                }
            }
        }
    }
    out
}

#[test]
fn naive_loops_all_kinds_and_kernels_both_paths() {
    let sites = random_sites(1, 300, 12);
    let fine = Arc::new(CoordSet::new(sites.clone(), 1).unwrap());
    let coarse = Arc::new(fine.downsample());
    let mut r = rng(2);
    let (cin, cout) = (5, 7);
    for k in [1usize, 3, 5] {
        let kv = k * k * k;
        let w = rand_t(&mut r, &[kv, cin, cout], DType::F64);
        for (name, fset, cset, step, up) in [
            ("subm", &fine, &fine, 1, false),
            ("down", &fine, &coarse, 2, false),
            ("up", &fine, &coarse, 2, true),
        ] {
            let map = Arc::new(KernelMap::build(fset, cset, step, k).unwrap());
            let n_in = if up { cset.len() } else { fset.len() };
            let x = rand_t(&mut r, &[n_in, cin], DType::F64);
            let dir = if up {
                Direction::CoarseToFine
            } else {
                Direction::FineToCoarse
            };
            let want = naive(
                fset.coords(),
                cset.coords(),
                step as i32,
                k,
                &flat(&x),
                &flat(&w),
                cin,
                cout,
                up,
            );
            assert!(
                want.iter().any(|v| v.abs() > 1e-3),
                "degenerate case {name} k{k}"
            );
            let fused = flat(&sparse_conv(&x, &w, &map, dir, ConvPath::Fused).unwrap());
            let comp = flat(&sparse_conv(&x, &w, &map, dir, ConvPath::Composed).unwrap());
            assert!(rel_err(&fused, &want) < 1e-12, "{name} k{k} fused");
            assert!(rel_err(&comp, &want) < 1e-12, "{name} k{k} composed");
            // f32 fused equals f32 composed
            let x32 = x.to_dtype(DType::F32).unwrap();
            let w32 = w.to_dtype(DType::F32).unwrap();
            let a = flat(&sparse_conv(&x32, &w32, &map, dir, ConvPath::Fused).unwrap());
            let b = flat(&sparse_conv(&x32, &w32, &map, dir, ConvPath::Composed).unwrap());
            assert!(rel_err(&a, &b) < 1e-5, "{name} k{k} f32 fused vs composed");
        }
    }
}

#[test]
fn batches_do_not_mix() {
    let mut sites = random_sites(3, 200, 10);
    sites.retain(|c| c[0] == 0);
    let n = sites.len();
    let mut both = sites.clone();
    both.extend(sites.iter().map(|c| [1, c[1], c[2], c[3]]));
    let mut r = rng(4);
    let x0 = rand_t(&mut r, &[n, 3], DType::F64);
    let x1 = rand_t(&mut r, &[n, 3], DType::F64);
    let w = rand_t(&mut r, &[27, 3, 4], DType::F64);
    let one = Arc::new(CoordSet::new(sites, 1).unwrap());
    let two = Arc::new(CoordSet::new(both, 1).unwrap());
    let m1 = Arc::new(KernelMap::build(&one, &one, 1, 3).unwrap());
    let m2 = Arc::new(KernelMap::build(&two, &two, 1, 3).unwrap());
    let y0 = sparse_conv(&x0, &w, &m1, Direction::FineToCoarse, ConvPath::Fused).unwrap();
    let y1 = sparse_conv(&x1, &w, &m1, Direction::FineToCoarse, ConvPath::Fused).unwrap();
    let x = Tensor::cat(&[&x0, &x1], 0).unwrap();
    let y = sparse_conv(&x, &w, &m2, Direction::FineToCoarse, ConvPath::Fused).unwrap();
    let want = Tensor::cat(&[&y0, &y1], 0).unwrap();
    assert!(rel_err(&flat(&y), &flat(&want)) < 1e-12);
}

#[test]
fn finite_difference_gradients_f64() {
    let sites = random_sites(5, 120, 8);
    let fine = Arc::new(CoordSet::new(sites, 1).unwrap());
    let coarse = Arc::new(fine.downsample());
    let mut r = rng(6);
    for k in [3usize, 5] {
        for (fset, cset, step, dir) in [
            (&fine, &fine, 1, Direction::FineToCoarse),
            (&fine, &coarse, 2, Direction::FineToCoarse),
            (&fine, &coarse, 2, Direction::CoarseToFine),
        ] {
            let map = Arc::new(KernelMap::build(fset, cset, step, k).unwrap());
            let x = var(rand_t(&mut r, &[map.n_in(dir), 4], DType::F64));
            let w = var(rand_t(&mut r, &[k * k * k, 4, 3], DType::F64));
            for path in [ConvPath::Fused, ConvPath::Composed] {
                let f = || sparse_conv(x.as_tensor(), w.as_tensor(), &map, dir, path).unwrap();
                let e = grad_check(&[x.clone(), w.clone()], &f, 25, 7);
                assert!(e < 1e-6, "k{k} step{step} {dir:?} {path:?}: fd rel err {e}");
            }
        }
    }
}

#[test]
fn kernel_maps_are_cached_and_shared_by_the_transposed_conv() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let sites = random_sites(8, 400, 14);
    let n = sites.len();
    let x = SparseTensor::from_coords(
        sites,
        Tensor::ones((n, 2), DType::F32, &Device::Cpu).unwrap(),
    )
    .unwrap();
    let c1 = SparseConv3d::new(2, 4, 3, 1, false, vb.pp("a")).unwrap();
    let c2 = SparseConv3d::new(4, 4, 3, 1, false, vb.pp("b")).unwrap();
    let down = SparseConv3d::new(4, 4, 3, 2, false, vb.pp("d")).unwrap();
    let up = SparseConvTranspose3d::new(4, 4, 3, false, vb.pp("u")).unwrap();
    let y = c2.forward(&c1.forward(&x).unwrap()).unwrap();
    assert_eq!(
        x.context().num_kernel_maps(),
        1,
        "two subm k3 layers share one map"
    );
    let d = down.forward(&y).unwrap();
    let d2 = down.forward(&y).unwrap();
    assert!(
        Arc::ptr_eq(d.coord_set(), d2.coord_set()),
        "downsampled set is cached"
    );
    assert_eq!(x.context().num_kernel_maps(), 2);
    let u = up.forward(&d, &y).unwrap();
    assert_eq!(
        x.context().num_kernel_maps(),
        2,
        "transposed conv reuses the strided map"
    );
    assert_eq!(u.coords(), x.coords());
    // the downsampled sites are exactly unique(floor(c/2)) per batch
    let want: std::collections::HashSet<Coord> = x
        .coords()
        .iter()
        .map(|c| {
            [
                c[0],
                c[1].div_euclid(2),
                c[2].div_euclid(2),
                c[3].div_euclid(2),
            ]
        })
        .collect();
    let got: std::collections::HashSet<Coord> = d.coords().iter().copied().collect();
    assert_eq!(got, want);
}

#[test]
fn batch_norm_over_active_sites() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let bn = SparseBatchNorm::new(3, 0.1, 1e-5, vb.pp("norm")).unwrap();
    let mut r = rng(9);
    let sites = random_sites(10, 50, 10);
    let f = (rand_t(&mut r, &[50, 3], DType::F64) * 3.0).unwrap();
    let x = SparseTensor::from_coords(sites, f.clone()).unwrap();
    let y = bn.forward_t(&x, true).unwrap();
    let fv = f.to_vec2::<f64>().unwrap();
    let yv = y.features().to_vec2::<f64>().unwrap();
    for c in 0..3 {
        let m = fv.iter().map(|r| r[c]).sum::<f64>() / 50.0;
        let v = fv.iter().map(|r| (r[c] - m).powi(2)).sum::<f64>() / 50.0;
        for i in 0..50 {
            let want = (fv[i][c] - m) / (v + 1e-5).sqrt();
            assert!((yv[i][c] - want).abs() < 1e-9);
        }
        let rm = bn.inner().running_mean().to_vec1::<f64>().unwrap()[c];
        assert!(
            (rm - 0.1 * m).abs() < 1e-12,
            "running mean updated with momentum 0.1"
        );
        let rv = bn.inner().running_var().to_vec1::<f64>().unwrap()[c];
        assert!(
            (rv - (0.9 + 0.1 * v * 50.0 / 49.0)).abs() < 1e-12,
            "unbiased running var"
        );
    }
    assert!(vm
        .data()
        .lock()
        .unwrap()
        .contains_key("norm.bn.running_mean"));
    // eval uses the running statistics
    let ye = bn.forward_t(&x, false).unwrap();
    assert!(rel_err(&flat(ye.features()), &flat(y.features())) > 1e-2);
}

#[test]
fn sheet_voxel_counts_match_the_anchors() {
    let t =
        candle_core::safetensors::load(SHEET, &Device::Cpu).expect("bench sheet fixture missing");
    for (key, voxel, want) in [
        ("points_4000", 0.025, 1061),
        ("points_4000", 0.0125, 2555),
        ("points_16000", 0.025, 1290),
        ("points_16000", 0.0125, 4447),
    ] {
        let pts: Vec<[f32; 3]> = t[key]
            .to_vec2::<f32>()
            .unwrap()
            .into_iter()
            .map(|r| [r[0], r[1], r[2]])
            .collect();
        let vox = voxelize_min_corner(&pts, voxel, DType::F32).unwrap();
        assert_eq!(vox.tensor().len(), want, "{key} at {voxel}");
        // mean xyz per voxel lies inside its cell, and points map back in input order
        let per_point = vox
            .to_points(vox.tensor().features())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (p, q) in pts.iter().zip(&per_point) {
            for a in 0..3 {
                assert!((p[a] - q[a]).abs() <= voxel * 1.0001);
            }
        }
    }
}

#[test]
fn invalid_inputs_are_errors_not_panics() {
    assert!(CoordSet::new(vec![[0, 1, 1, 1], [0, 1, 1, 1]], 1).is_err());
    let f = Tensor::ones((3, 2), DType::F32, &Device::Cpu).unwrap();
    assert!(SparseTensor::from_coords(vec![[0, 0, 0, 0]], f.clone()).is_err());
    let pts = [[0.0f32, f32::NAN, 0.0], [0.0; 3], [1.0; 3]];
    assert!(Voxelization::new(&pts, None, &f, 0.1, [0.0; 3], VoxelReduce::Mean).is_err());
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    assert!(SparseConv3d::new(2, 2, 4, 1, false, vb.pp("x")).is_err());
    let x = SparseTensor::from_coords(vec![[0, 0, 0, 0], [0, 1, 0, 0], [0, 2, 0, 0]], f).unwrap();
    let c = SparseConv3d::new(3, 2, 3, 1, false, vb.pp("y")).unwrap();
    assert!(c.forward(&x).is_err(), "channel mismatch is an error");
}
