//! SparseResUNet: parameter count of the paper preset, output sites and point order, translation equivariance,
//! gradients to every weight, a training step, determinism.

#![allow(
    clippy::identity_op,
    clippy::erasing_op,
    clippy::too_many_arguments,
    clippy::cloned_ref_to_slice_refs,
    clippy::needless_range_loop
)]

mod nn_common;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use gaptdar::nn::resunet::{ResUNetConfig, SparseResUNet};
use gaptdar::nn::sparse::{VoxelReduce, Voxelization};
use nn_common::*;
use rand::Rng;

fn cloud(seed: u64, n: usize) -> (Vec<[f32; 3]>, Tensor) {
    let mut r = rng(seed);
    let pts: Vec<[f32; 3]> = (0..n)
        .map(|_| {
            let u: f32 = r.random_range(0.0..0.3);
            let v: f32 = r.random_range(0.0..0.2);
            [u, v, 0.03 * (u * 30.0).sin()]
        })
        .collect();
    let f = rand_t(&mut r, &[n, 3], DType::F32);
    (pts, f)
}

#[test]
fn paper_preset_has_the_upstream_parameter_count() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let _net = SparseResUNet::new(&ResUNetConfig::paper(), vb).unwrap();
    let data = vm.data().lock().unwrap();
    // trainable = everything except BN running statistics
    let n: usize = data
        .iter()
        .filter(|(k, _)| !k.contains("running_"))
        .map(|(_, v)| v.elem_count())
        .sum();
    // hand count: convs 3·64·125 + 64·64·27 + 64·128·27 + 128·256·27 + 256·128·27 + 256·64·27 + 128·64·27
    // + 128·64 + 64·64 (+64 bias); blocks 2·27·(64² + 64² + 128² + 256² + 128² + 64² + 64²); BN 2·C each
    let convs = 3 * 64 * 125
        + 27 * (64 * 64 + 64 * 128 + 128 * 256 + 256 * 128 + 256 * 64 + 128 * 64)
        + 128 * 64
        + 64 * 64
        + 64;
    let blocks = 2 * 27 * (64 * 64 * 4 + 128 * 128 * 2 + 256 * 256);
    let bn_c = 64 + 64 + 128 + 256 + 128 + 64 + 64; // stage norms
    let bn_blocks = 2 * (64 + 64 + 128 + 256 + 128 + 64 + 64);
    let want = convs + blocks + 2 * (bn_c + bn_blocks);
    assert_eq!(n, want);
    // the anchors' spconv rebuild of the same network has 9.00 M parameters
    assert!((n as f64 / 9.0e6 - 1.0).abs() < 0.01, "{n}");
    assert!(
        data.contains_key("conv4_tr.kernel")
            && data.contains_key("block2_tr.norm2.bn.running_var")
            && data.contains_key("final.bias")
    );
}

#[test]
fn output_follows_points_and_is_translation_equivariant() {
    let (pts, f) = cloud(1, 1500);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let net = SparseResUNet::new(&ResUNetConfig::small(), vb).unwrap();
    let vox = Voxelization::new(&pts, None, &f, 0.01, [0.0; 3], VoxelReduce::Mean).unwrap();
    let out = net.forward_t(vox.tensor(), false).unwrap();
    assert_eq!(out.coords(), vox.tensor().coords());
    let per_point = flat(&vox.to_points(out.features()).unwrap());
    assert!(per_point.iter().all(|v| v.is_finite()));
    // shift by 8 voxels (a multiple of the deepest stride): identical features
    let shifted: Vec<[f32; 3]> = pts
        .iter()
        .map(|p| [p[0] + 0.08, p[1] - 0.16, p[2] + 0.24])
        .collect();
    let vox2 = Voxelization::new(&shifted, None, &f, 0.01, [0.0; 3], VoxelReduce::Mean).unwrap();
    let out2 = net.forward_t(vox2.tensor(), false).unwrap();
    let pp2 = flat(&vox2.to_points(out2.features()).unwrap());
    assert!(
        rel_err(&pp2, &per_point) < 1e-5,
        "{}",
        rel_err(&pp2, &per_point)
    );
    // reversed point order: per-point outputs are the reversed rows
    let rev_pts: Vec<[f32; 3]> = pts.iter().rev().copied().collect();
    let n = pts.len();
    let ids = Tensor::from_vec((0..n as u32).rev().collect::<Vec<_>>(), n, &Device::Cpu).unwrap();
    let rev_f = f.index_select(&ids, 0).unwrap();
    // First-point reduction would change with order; Mean does not
    let vox3 =
        Voxelization::new(&rev_pts, None, &rev_f, 0.01, [0.0; 3], VoxelReduce::Mean).unwrap();
    let out3 = net.forward_t(vox3.tensor(), false).unwrap();
    let pp3 = vox3
        .to_points(out3.features())
        .unwrap()
        .index_select(&ids, 0)
        .unwrap();
    assert!(rel_err(&flat(&pp3), &per_point) < 1e-5);
}

#[test]
fn gradients_reach_every_weight_and_training_lowers_the_loss() {
    let (pts, f) = cloud(2, 800);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let net = SparseResUNet::new(&ResUNetConfig::small(), vb).unwrap();
    let vox = Voxelization::new(&pts, None, &f, 0.01, [0.0; 3], VoxelReduce::Mean).unwrap();
    let target = Tensor::from_vec(
        pts.iter().flatten().map(|v| v * 10.0).collect::<Vec<f32>>(),
        (pts.len(), 3),
        &Device::Cpu,
    )
    .unwrap();
    let loss_of = || {
        let out = net.forward_t(vox.tensor(), true).unwrap();
        let pp = vox
            .to_points(out.features())
            .unwrap()
            .narrow(1, 0, 3)
            .unwrap();
        candle_nn::loss::mse(&pp, &target).unwrap()
    };
    let loss = loss_of();
    let grads = loss.backward().unwrap();
    for (name, v) in vm.data().lock().unwrap().iter() {
        if name.contains("running_") {
            continue;
        }
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let s = g
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(s.is_finite() && s > 0.0, "{name}: |grad| = {s}");
    }
    let mut opt = candle_nn::AdamW::new_lr(vm.all_vars(), 1e-2).unwrap();
    let l0 = loss.to_scalar::<f32>().unwrap();
    let mut l = l0;
    for _ in 0..15 {
        let loss = loss_of();
        l = loss.to_scalar::<f32>().unwrap();
        opt.backward_step(&loss).unwrap();
    }
    assert!(l < 0.5 * l0, "loss {l0} -> {l}");
}

#[test]
fn same_weights_same_input_same_output() {
    let (pts, f) = cloud(3, 1000);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let net = SparseResUNet::new(&ResUNetConfig::small(), vb).unwrap();
    let run = || {
        let vox = Voxelization::new(&pts, None, &f, 0.01, [0.0; 3], VoxelReduce::Mean).unwrap();
        flat(net.forward_t(vox.tensor(), false).unwrap().features())
    };
    assert_eq!(run(), run());
}
