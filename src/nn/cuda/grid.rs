//! Scatter-max on CUDA: the forward and the backward of [`crate::nn::grid::scatter_max`].
//!
//! The voxel of every point is known on the host (the op carries it), so the host groups the points by voxel
//! (a stable sort: input order within a voxel, which the first-maximum tie rule needs) and uploads that CSR; one
//! thread per (occupied voxel, channel) then scans its points. No atomics, and the result is bit-identical to the
//! CPU kernel's. The grouping is redone by the backward (O(N log N) on the host, small next to the model).

use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::driver::{CudaSlice, PushKernelArg};
use candle_core::cuda_backend::WrapErr;
use candle_core::{CpuStorage, CudaDevice, CudaStorage, CustomOp2, DType, Layout, Shape, Tensor};

use super::{func, launch_cfg, same_device, storage, u32_of, view, zeros, Float};

/// The points of each occupied voxel, on the device.
struct Csr {
    vox: CudaSlice<u32>,
    start: CudaSlice<u32>,
    pts: CudaSlice<u32>,
    nvox: u32,
}

fn csr(dev: &CudaDevice, index: &[u32]) -> candle_core::Result<Csr> {
    u32_of(index.len(), "scatter-max")?;
    let mut pts: Vec<u32> = (0..index.len() as u32).collect();
    pts.sort_by_key(|&p| index[p as usize]);
    let (mut vox, mut start) = (Vec::new(), Vec::new());
    for (j, &p) in pts.iter().enumerate() {
        let v = index[p as usize];
        if vox.last() != Some(&v) {
            vox.push(v);
            start.push(j as u32);
        }
    }
    start.push(pts.len() as u32);
    let nvox = vox.len() as u32;
    // no zero-length device buffers: no points keeps one unused entry (nvox = 0 launches nothing)
    if pts.is_empty() {
        pts.push(0);
        vox.push(0);
    }
    Ok(Csr {
        vox: dev.clone_htod(&vox)?,
        start: dev.clone_htod(&start)?,
        pts: dev.clone_htod(&pts)?,
        nvox,
    })
}

fn fwd<T: Float>(
    s: &CudaStorage,
    l: &Layout,
    index: &[u32],
    size: usize,
    c: usize,
) -> candle_core::Result<CudaStorage> {
    let dev = s.device();
    let x = view::<T>(s, l, "scatter-max")?;
    let total = u32_of(size * c, "scatter-max")?;
    let mut out = zeros::<T>(dev, total as usize)?;
    let g = csr(dev, index)?;
    let work = u32_of(g.nvox as usize * c, "scatter-max")?;
    if work > 0 {
        let f = func::<T>(dev, "scatter_max_fwd")?;
        let c32 = c as u32;
        let stream = dev.cuda_stream();
        let mut b = stream.launch_builder(&f);
        b.arg(&x)
            .arg(&g.vox)
            .arg(&g.start)
            .arg(&g.pts)
            .arg(&g.nvox)
            .arg(&c32)
            .arg(&mut out);
        // SAFETY: x holds N·c elements, out size·c, the CSR indexes N points into size voxels (checked by the caller).
        unsafe { b.launch(launch_cfg(work)) }.w()?;
    }
    Ok(storage(out, dev))
}

/// `cuda_fwd` of `ScatterMax`: `src` (N, C) contiguous → (size, C).
pub(crate) fn scatter_max_fwd(
    index: &[u32],
    size: usize,
    s: &CudaStorage,
    l: &Layout,
) -> candle_core::Result<(CudaStorage, Shape)> {
    let (_, c) = l.shape().dims2()?;
    let st = match s.dtype() {
        DType::F32 => fwd::<f32>(s, l, index, size, c)?,
        DType::F64 => fwd::<f64>(s, l, index, size, c)?,
        dt => candle_core::bail!("scatter-max supports f32 and f64, got {dt:?}"),
    };
    Ok((st, Shape::from((size, c))))
}

/// The gradient of `ScatterMax` with respect to `src` on CUDA: `grad` (size, C) → (N, C).
pub(crate) fn scatter_max_bwd(
    src: &Tensor,
    grad: &Tensor,
    index: &Arc<Vec<u32>>,
    size: usize,
) -> candle_core::Result<Tensor> {
    src.contiguous()?.apply_op2(
        &grad.contiguous()?,
        ScatterMaxBwd {
            index: index.clone(),
            size,
        },
    )
}

/// (src (N, C), grad (size, C)) → grad_src (N, C); CUDA only (the CPU backward is composed, src/nn/grid.rs).
struct ScatterMaxBwd {
    index: Arc<Vec<u32>>,
    size: usize,
}

fn bwd<T: Float>(
    s1: &CudaStorage,
    l1: &Layout,
    s2: &CudaStorage,
    l2: &Layout,
    index: &[u32],
    size: usize,
) -> candle_core::Result<CudaStorage> {
    let dev = same_device(s1, s2, "scatter-max backward")?;
    let (n, c) = l1.shape().dims2()?;
    if l2.shape().dims2()? != (size, c) {
        candle_core::bail!(
            "scatter-max backward: gradient shape {:?}, expected ({size}, {c})",
            l2.shape()
        );
    }
    let x = view::<T>(s1, l1, "scatter-max backward")?;
    let gr = view::<T>(s2, l2, "scatter-max backward")?;
    let mut out = zeros::<T>(dev, u32_of(n * c, "scatter-max")? as usize)?;
    let g = csr(dev, index)?;
    let work = u32_of(g.nvox as usize * c, "scatter-max")?;
    if work > 0 {
        let f = func::<T>(dev, "scatter_max_bwd")?;
        let c32 = c as u32;
        let stream = dev.cuda_stream();
        let mut b = stream.launch_builder(&f);
        b.arg(&x)
            .arg(&g.vox)
            .arg(&g.start)
            .arg(&g.pts)
            .arg(&g.nvox)
            .arg(&c32)
            .arg(&gr)
            .arg(&mut out);
        // SAFETY: as the forward; grad holds size·c elements and out N·c.
        unsafe { b.launch(launch_cfg(work)) }.w()?;
    }
    Ok(storage(out, dev))
}

impl CustomOp2 for ScatterMaxBwd {
    fn name(&self) -> &'static str {
        "scatter-max-grad"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        candle_core::bail!("scatter-max-grad is the CUDA backward; the CPU backward is composed")
    }

    fn cuda_fwd(
        &self,
        s1: &CudaStorage,
        l1: &Layout,
        s2: &CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CudaStorage, Shape)> {
        if self.index.len() != l1.shape().dims2()?.0 {
            candle_core::bail!(
                "scatter-max backward: {} indices for {:?}",
                self.index.len(),
                l1.shape()
            );
        }
        let st = match s1.dtype() {
            DType::F32 => bwd::<f32>(s1, l1, s2, l2, &self.index, self.size)?,
            DType::F64 => bwd::<f64>(s1, l1, s2, l2, &self.index, self.size)?,
            dt => candle_core::bail!("scatter-max supports f32 and f64, got {dt:?}"),
        };
        Ok((st, l1.shape().clone()))
    }
}
