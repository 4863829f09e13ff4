//! CPU vs CUDA parity (built with `--features cuda`): every custom op, forward and backward, in f32 and f64, and
//! each model's loss on the same weights and batch, all within 1e-4 relative (max |gpu − cpu| / max |cpu|).
//!
//! Each test prints `SKIP` and passes when no CUDA device is present (a build machine; scripts/gpu-check.sh runs
//! them on a GPU). Without the `cuda` feature the file compiles to nothing.

#![cfg(feature = "cuda")]

mod nn_common;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::contracts::{PairBatch, Trainable};
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::nn::sparse::{sparse_conv, ConvPath, CoordSet, Direction, KernelMap};
use nn_common::*;
use rand::Rng;

const TOL: f64 = 1e-4;

/// CUDA device 0, or `None` after printing why the test is skipped.
fn gpu(test: &str) -> Option<Device> {
    match Device::new_cuda(0) {
        Ok(d) => Some(d),
        Err(e) => {
            let why = e.to_string();
            eprintln!(
                "SKIP {test}: no CUDA device ({})",
                why.lines().next().unwrap_or("")
            );
            None
        }
    }
}

fn check(what: &str, gpu: &Tensor, cpu: &Tensor) {
    assert_eq!(gpu.dims(), cpu.dims(), "{what}: shapes differ");
    let e = rel_err(&flat(gpu), &flat(cpu));
    eprintln!("{what}: rel err {e:.2e}");
    assert!(e <= TOL, "{what}: rel err {e:.3e} > {TOL:e}");
}

/// `f` on CPU variables and on CUDA copies of them: outputs and the gradients of a fixed random projection of
/// the output with respect to every input.
fn fwd_bwd_parity(
    what: &str,
    dev: &Device,
    inputs: &[Tensor],
    f: impl Fn(&[Tensor]) -> gaptdar::Result<Tensor>,
) {
    let run = |d: &Device| {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(&t.to_device(d).unwrap()).unwrap())
            .collect();
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let y = f(&ts).unwrap();
        // a projection with no ties and no symmetry, the same on both devices
        let r = rand_t(&mut rng(7), y.dims(), y.dtype())
            .to_device(d)
            .unwrap();
        let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gs: Vec<Tensor> = vars
            .iter()
            .map(|v| {
                grads
                    .get(v)
                    .expect("gradient")
                    .to_device(&Device::Cpu)
                    .unwrap()
            })
            .collect();
        (y.to_device(&Device::Cpu).unwrap(), gs)
    };
    let (yc, gc) = run(&Device::Cpu);
    let (yg, gg) = run(dev);
    check(&format!("{what} forward"), &yg, &yc);
    for (i, (a, b)) in gg.iter().zip(&gc).enumerate() {
        check(&format!("{what} grad of input {i}"), a, b);
    }
}

#[test]
fn scatter_max_forward_and_backward() {
    let Some(dev) = gpu("scatter_max_forward_and_backward") else {
        return;
    };
    let mut g = rng(1);
    let (n, c, size) = (6000, 24, 700);
    // some voxels left empty, many shared
    let index: Vec<u32> = (0..n)
        .map(|_| g.random_range(0..size as u32 - 50))
        .collect();
    for dt in [DType::F32, DType::F64] {
        // values on a coarse lattice, so that ties (first point wins) occur
        let src = (rand_t(&mut g, &[n, c], DType::F64) * 8.0)
            .unwrap()
            .round()
            .unwrap()
            .to_dtype(dt)
            .unwrap();
        fwd_bwd_parity(&format!("scatter_max {dt:?}"), &dev, &[src], |t| {
            gaptdar::nn::grid::scatter_max(&t[0], &index, size)
        });
    }
}

/// Two batches of random sites in a 20³ box.
fn coords(seed: u64, n: usize) -> Vec<[i32; 4]> {
    let mut g = rng(seed);
    let mut v: Vec<[i32; 4]> = (0..n)
        .map(|_| {
            [
                g.random_range(0..2),
                g.random_range(0..20),
                g.random_range(0..20),
                g.random_range(0..20),
            ]
        })
        .collect();
    v.sort();
    v.dedup();
    v
}

#[test]
fn sparse_conv_forward_and_backward() {
    let Some(dev) = gpu("sparse_conv_forward_and_backward") else {
        return;
    };
    let fine = CoordSet::new(coords(2, 3000), 1).unwrap();
    let coarse = fine.downsample();
    let cases: Vec<(&str, Arc<KernelMap>, Direction)> = vec![
        (
            "submanifold k3",
            Arc::new(KernelMap::build(&fine, &fine, 1, 3).unwrap()),
            Direction::FineToCoarse,
        ),
        (
            "submanifold k1",
            Arc::new(KernelMap::build(&fine, &fine, 1, 1).unwrap()),
            Direction::FineToCoarse,
        ),
        (
            "strided k3 s2",
            Arc::new(KernelMap::build(&fine, &coarse, 2, 3).unwrap()),
            Direction::FineToCoarse,
        ),
        (
            "transposed k3 s2",
            Arc::new(KernelMap::build(&fine, &coarse, 2, 3).unwrap()),
            Direction::CoarseToFine,
        ),
    ];
    let mut g = rng(3);
    for (name, map, dir) in cases {
        for dt in [DType::F32, DType::F64] {
            let (cin, cout) = (7, 12);
            let x = rand_t(&mut g, &[map.n_in(dir), cin], dt);
            let w = rand_t(&mut g, &[map.offsets.len(), cin, cout], dt);
            fwd_bwd_parity(&format!("sparse conv {name} {dt:?}"), &dev, &[x, w], |t| {
                sparse_conv(&t[0], &t[1], &map, dir, ConvPath::Fused)
            });
        }
    }
}

#[test]
fn conv3d_forward_and_backward() {
    let Some(dev) = gpu("conv3d_forward_and_backward") else {
        return;
    };
    let mut g = rng(4);
    // (x shape, weight shape, padding): the UNet3D's 3³ "same" conv, its 1³ head, and an odd-sized 5³ valid one
    let cases = [
        ([2, 5, 9, 8, 7], [6, 5, 3, 3, 3], 1),
        ([1, 8, 6, 6, 6], [4, 8, 1, 1, 1], 0),
        ([2, 3, 7, 9, 6], [2, 3, 5, 5, 5], 0),
    ];
    for (xs, ws, pad) in cases {
        for dt in [DType::F32, DType::F64] {
            let x = rand_t(&mut g, &xs, dt);
            let w = rand_t(&mut g, &ws, dt);
            fwd_bwd_parity(
                &format!("conv3d {xs:?} ⊛ {ws:?} pad {pad} {dt:?}"),
                &dev,
                &[x, w],
                |t| gaptdar::nn::dense3d::conv3d(&t[0], &t[1], pad),
            );
        }
    }
}

/// A generated 3-frame Shirt folding video (no fixture files: the test binary runs on a GPU machine alone).
fn dataset() -> (Dataset, tempfile::TempDir) {
    let tmp = tempfile::tempdir().unwrap();
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 3;
    g.seed = 99;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    gaptdar::synth::output::write_root(tmp.path(), Category::Shirt, &[video]).unwrap();
    (Dataset::open(tmp.path()).unwrap(), tmp)
}

/// The CUDA model gets the CPU model's weights, variable by variable.
fn copy_weights(from: &VarMap, to: &VarMap, dev: &Device) {
    let src = from.data().lock().unwrap();
    let dst = to.data().lock().unwrap();
    assert_eq!(
        src.len(),
        dst.len(),
        "the two builds have different variables"
    );
    for (name, v) in src.iter() {
        dst[name]
            .set(&v.as_tensor().to_device(dev).unwrap())
            .unwrap();
    }
}

/// Builds `M` on both devices with the same weights and compares the evaluation loss on one batch (the whole
/// forward pass, including every custom op the model uses); prints the largest gradient difference.
fn model_parity<M: Trainable>(
    what: &str,
    dev: &Device,
    build: impl Fn(VarBuilder) -> gaptdar::Result<M>,
    prepare: impl Fn(&mut M),
) {
    let (ds, _tmp) = dataset();
    let (vc, vg) = (VarMap::new(), VarMap::new());
    let mut mc = build(VarBuilder::from_varmap(&vc, DType::F32, &Device::Cpu)).unwrap();
    let mut mg = build(VarBuilder::from_varmap(&vg, DType::F32, dev)).unwrap();
    copy_weights(&vc, &vg, dev);
    prepare(&mut mc);
    prepare(&mut mg);
    let mut batch = PairBatch::default();
    batch.extend(
        gaptdar::train::pair_batch(
            &ds,
            0,
            mc.pair_sizes(),
            5,
            gaptdar::train::Augment::RELEASED,
        )
        .unwrap(),
    );
    let (lc, _) = mc.loss_t(&batch, false).unwrap();
    let (lg, _) = mg.loss_t(&batch, false).unwrap();
    check(
        &format!("{what} loss"),
        &lg.to_device(&Device::Cpu).unwrap(),
        &lc,
    );
    let (gc, gg) = (lc.backward().unwrap(), lg.backward().unwrap());
    let (src, dst) = (vc.data().lock().unwrap(), vg.data().lock().unwrap());
    let mut worst = (0f64, String::new());
    for (name, v) in src.iter() {
        if let (Some(a), Some(b)) = (gc.get(v), gg.get(&dst[name])) {
            let e = rel_err(&flat(&b.to_device(&Device::Cpu).unwrap()), &flat(a));
            if e > worst.0 {
                worst = (e, name.clone());
            }
        }
    }
    // informational: a max-pool or argmax that flips on a rounding difference routes a gradient elsewhere
    eprintln!(
        "{what}: largest gradient rel err {:.2e} ({})",
        worst.0, worst.1
    );
}

#[test]
fn garmenttracking_forward() {
    let Some(dev) = gpu("garmenttracking_forward") else {
        return;
    };
    use gaptdar::models::garmenttracking::{Config, GarmentTracking};
    let mut cfg = Config::tiny();
    cfg.fusion.num_points = 512;
    cfg.fusion.num_mesh_queries = 512;
    model_parity(
        "garmenttracking tiny",
        &dev,
        |vb| GarmentTracking::new(&cfg, vb),
        |_| {},
    );
}

#[test]
fn gaptdar_forward() {
    let Some(dev) = gpu("gaptdar_forward") else {
        return;
    };
    use gaptdar::models::gaptdar::{Config, GaptDar};
    let mut cfg = Config::tiny();
    cfg.fusion.num_points = 512;
    cfg.fusion.num_mesh_queries = 512;
    model_parity("gaptdar tiny", &dev, |vb| GaptDar::new(&cfg, vb), |_| {});
}

#[test]
fn garmentnets_forward_both_stages() {
    let Some(dev) = gpu("garmentnets_forward_both_stages") else {
        return;
    };
    use gaptdar::models::garmentnets::{Config, GarmentNets, Stage};
    let cfg = Config::tiny();
    for stage in [Stage::Canonical, Stage::Volume] {
        model_parity(
            &format!("garmentnets tiny {stage:?}"),
            &dev,
            |vb| GarmentNets::new(&cfg, vb),
            |m| m.set_stage(stage),
        );
    }
}
