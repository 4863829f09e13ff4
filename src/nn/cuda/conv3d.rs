//! The fused dense conv3d on CUDA: the `cuda_fwd` of `Conv3dValid`, `Conv3dBwdX` and `Conv3dBwdW`
//! (src/nn/conv3d_cpu.rs), on the same channels-last, pre-padded layout.
//!
//! The CPU kernel's idea carries over unchanged: in the flattened padded volume, output row `r` reads input row
//! `r + off(tap)` for every tap, so each tap is one GEMM over a contiguous block of rows. On the GPU the block spans
//! all batches at once (rows `b·vol + …`; rows whose window wraps into the next line, plane or batch are computed
//! and dropped), so a conv is k³ cuBLAS GEMMs plus a weight re-layout and a row compaction kernel.

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::driver::{CudaSlice, CudaView, PushKernelArg};
use candle_core::cuda_backend::WrapErr;
use candle_core::{CudaDevice, CudaStorage, DType, Layout, Shape};

use super::{func, gemm, launch_cfg, same_device, storage, u32_of, view, zeros, Float, GemmArgs};
use crate::nn::conv3d_cpu::Geo;

impl Geo {
    /// [`Geo::new`] and the bounds of the CUDA kernels' `u32` arguments.
    fn checked(x: &Shape, w: &Shape) -> candle_core::Result<Self> {
        let g = Geo::new(x, w)?;
        // the largest buffer: the gradient rows with their front padding (≤ one more volume)
        u32_of((g.b + 1) * g.vol() * g.c.max(g.o), "conv3d")?;
        u32_of(g.o * g.c * g.k3(), "conv3d")?;
        Ok(g)
    }
    /// Virtual output rows over all batches: up to the last valid output row of the last batch.
    fn rows(&self) -> usize {
        (self.b - 1) * self.vol() + self.l()
    }
    fn out_elems(&self) -> usize {
        let (d, h, w) = self.out();
        self.b * d * h * w * self.o
    }
}

/// A (O, C, k³) weight as per-tap (C × O) row-major blocks, or back (`to_taps = false`).
fn relayout_w<T: Float>(
    dev: &CudaDevice,
    g: Geo,
    src: &CudaView<'_, T>,
    to_taps: bool,
) -> candle_core::Result<CudaSlice<T>> {
    let n = g.o * g.c * g.k3();
    let mut dst = zeros::<T>(dev, n)?;
    let f = func::<T>(
        dev,
        if to_taps {
            "conv3d_w_to_taps"
        } else {
            "conv3d_taps_to_w"
        },
    )?;
    let (o, c, k3) = (g.o as u32, g.c as u32, g.k3() as u32);
    let stream = dev.cuda_stream();
    let mut b = stream.launch_builder(&f);
    b.arg(src).arg(&o).arg(&c).arg(&k3).arg(&mut dst);
    // SAFETY: src and dst hold O·C·k³ elements (Geo::checked checked the count fits u32).
    unsafe { b.launch(launch_cfg(n as u32)) }.w()?;
    Ok(dst)
}

/// Dense gradient (B, D, H, W, O) → virtual rows (`front` zero rows, then B·vol rows, zeros where no output).
fn grad_rows<T: Float>(
    dev: &CudaDevice,
    g: Geo,
    grad: &CudaView<'_, T>,
    front: usize,
) -> candle_core::Result<CudaSlice<T>> {
    let mut rows = zeros::<T>(
        dev,
        u32_of((front + g.b * g.vol()) * g.o, "conv3d")? as usize,
    )?;
    let (d, h, w) = g.out();
    let n = g.out_elems();
    let f = func::<T>(dev, "conv3d_dense_to_rows")?;
    let a = [g.b, d, h, w, g.hp, g.wp, g.vol(), g.o, front].map(|v| v as u32);
    let stream = dev.cuda_stream();
    let mut b = stream.launch_builder(&f);
    b.arg(grad);
    for v in &a {
        b.arg(v);
    }
    b.arg(&mut rows);
    // SAFETY: grad holds the n output elements; every row index is < front + B·vol.
    unsafe { b.launch(launch_cfg(n as u32)) }.w()?;
    Ok(rows)
}

fn fwd<T: Float>(
    g: Geo,
    dev: &CudaDevice,
    x: &CudaView<'_, T>,
    w: &CudaView<'_, T>,
) -> candle_core::Result<CudaSlice<T>> {
    let taps = relayout_w(dev, g, w, true)?;
    let (rows, c, o) = (g.rows(), g.c, g.o);
    let mut virt = zeros::<T>(dev, rows * o)?;
    for kk in 0..g.k3() {
        let off = g.tap_off(kk);
        // column-major: virtᵀ (O × rows) += tap (O × C) · X[off..]ᵀ (C × rows)
        let args = GemmArgs {
            transa: false,
            transb: false,
            m: o,
            n: rows,
            k: c,
            lda: o,
            ldb: c,
            ldc: o,
        };
        let a = taps.slice(kk * c * o..(kk + 1) * c * o);
        let bx = x.slice(off * c..(off + rows) * c);
        let mut cv = virt.slice_mut(..);
        gemm(dev, &args, &a, &bx, T::ONE, &mut cv)?;
    }
    let n = g.out_elems();
    let mut out = zeros::<T>(dev, n)?;
    let (d, h, wd) = g.out();
    let f = func::<T>(dev, "conv3d_rows_to_dense")?;
    let a = [g.b, d, h, wd, g.hp, g.wp, g.vol(), o].map(|v| v as u32);
    let stream = dev.cuda_stream();
    let mut b = stream.launch_builder(&f);
    b.arg(&virt);
    for v in &a {
        b.arg(v);
    }
    b.arg(&mut out);
    // SAFETY: every virtual row read is < rows; out holds n elements.
    unsafe { b.launch(launch_cfg(n as u32)) }.w()?;
    Ok(out)
}

fn bwd_x<T: Float>(
    g: Geo,
    dev: &CudaDevice,
    gr: &CudaView<'_, T>,
    w: &CudaView<'_, T>,
) -> candle_core::Result<CudaSlice<T>> {
    let taps = relayout_w(dev, g, w, true)?;
    let offmax = g.tap_off(g.k3() - 1);
    let gv = grad_rows(dev, g, gr, offmax)?;
    let (n, c, o) = (g.b * g.vol(), g.c, g.o);
    let mut gx = zeros::<T>(dev, n * c)?;
    for kk in 0..g.k3() {
        let off = g.tap_off(kk);
        // dx[q] += gv[q − off] · tapᵀ; column-major: dxᵀ (C × n) += tapᵀ (C × O) · gv[offmax − off..]ᵀ (O × n)
        let args = GemmArgs {
            transa: true,
            transb: false,
            m: c,
            n,
            k: o,
            lda: o,
            ldb: o,
            ldc: c,
        };
        let a = taps.slice(kk * c * o..(kk + 1) * c * o);
        let bg = gv.slice((offmax - off) * o..(offmax - off + n) * o);
        let mut cv = gx.slice_mut(..);
        gemm(dev, &args, &a, &bg, T::ONE, &mut cv)?;
    }
    Ok(gx)
}

fn bwd_w<T: Float>(
    g: Geo,
    dev: &CudaDevice,
    x: &CudaView<'_, T>,
    gr: &CudaView<'_, T>,
) -> candle_core::Result<CudaSlice<T>> {
    let gv = grad_rows(dev, g, gr, 0)?;
    let (rows, c, o) = (g.rows(), g.c, g.o);
    let mut dtaps = zeros::<T>(dev, g.k3() * c * o)?;
    for kk in 0..g.k3() {
        let off = g.tap_off(kk);
        // dtap (C × O) = X[off..]ᵀ · gv; column-major: dtapᵀ (O × C) = gvᵀ (O × rows) · X[off..] (rows × C)
        let args = GemmArgs {
            transa: false,
            transb: true,
            m: o,
            n: c,
            k: rows,
            lda: o,
            ldb: c,
            ldc: o,
        };
        let a = gv.slice(..rows * o);
        let bx = x.slice(off * c..(off + rows) * c);
        let mut cv = dtaps.slice_mut(kk * c * o..(kk + 1) * c * o);
        gemm(dev, &args, &a, &bx, T::ZERO, &mut cv)?;
    }
    let dt = dtaps.slice(..);
    relayout_w(dev, g, &dt, false)
}

/// Which of the three ops.
#[derive(Clone, Copy)]
pub(crate) enum Conv3dPass {
    /// x (B, Dp, Hp, Wp, C) ⊛ w → (B, D, H, W, O).
    Forward,
    /// (grad (B, D, H, W, O), w) → dx with the given padded input shape.
    GradX,
    /// (x, grad) → dw with the given weight shape.
    GradW,
}

/// The `cuda_fwd` of the three conv3d ops; `shape` is the x shape for [`Conv3dPass::GradX`], the weight shape for
/// [`Conv3dPass::GradW`], unused for the forward.
pub(crate) fn conv3d(
    pass: Conv3dPass,
    shape: &[usize],
    s1: &CudaStorage,
    l1: &Layout,
    s2: &CudaStorage,
    l2: &Layout,
) -> candle_core::Result<(CudaStorage, Shape)> {
    let dev = same_device(s1, s2, "fused conv3d")?;
    let g = match pass {
        Conv3dPass::Forward => Geo::checked(l1.shape(), l2.shape())?,
        Conv3dPass::GradX => Geo::checked(&Shape::from(shape), l2.shape())?,
        Conv3dPass::GradW => Geo::checked(l1.shape(), &Shape::from(shape))?,
    };
    let (d, h, w) = g.out();
    let grad_shape = Shape::from(vec![g.b, d, h, w, g.o]);
    if g.b == 0 || g.c == 0 || g.o == 0 {
        // nothing to multiply: all-zero results (and no "last row" to compute for an empty batch)
        let shape = match pass {
            Conv3dPass::Forward => grad_shape,
            _ => Shape::from(shape),
        };
        let n = shape.elem_count();
        let st = match s1.dtype() {
            DType::F32 => storage(zeros::<f32>(dev, n)?, dev),
            DType::F64 => storage(zeros::<f64>(dev, n)?, dev),
            dt => candle_core::bail!("fused conv3d supports f32 and f64, got {dt:?}"),
        };
        return Ok((st, shape));
    }
    let expect = |l: &Layout, s: &Shape| {
        if l.shape() != s {
            candle_core::bail!("fused conv3d: gradient {:?}, expected {s:?}", l.shape());
        }
        Ok(())
    };
    macro_rules! run {
        ($t:ty) => {{
            let a = view::<$t>(s1, l1, "fused conv3d")?;
            let b = view::<$t>(s2, l2, "fused conv3d")?;
            match pass {
                Conv3dPass::Forward => (storage(fwd(g, dev, &a, &b)?, dev), grad_shape.clone()),
                Conv3dPass::GradX => {
                    expect(l1, &grad_shape)?;
                    (storage(bwd_x(g, dev, &a, &b)?, dev), Shape::from(shape))
                }
                Conv3dPass::GradW => {
                    expect(l2, &grad_shape)?;
                    (storage(bwd_w(g, dev, &a, &b)?, dev), Shape::from(shape))
                }
            }
        }};
    }
    Ok(match (s1.dtype(), s2.dtype()) {
        (DType::F32, DType::F32) => run!(f32),
        (DType::F64, DType::F64) => run!(f64),
        dts => candle_core::bail!("fused conv3d supports f32 and f64, got {dts:?}"),
    })
}
