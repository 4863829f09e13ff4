//! The fused sparse conv on CUDA: the `cuda_fwd` of `SparseConvOp` and `WeightGradOp` (src/nn/sparse/ops.rs).
//!
//! Per kernel offset: gather the input rows (kernel) → one cuBLAS GEMM with that offset's weight → scatter-add the
//! products into the output rows (kernel); the centre offset of a submanifold map (the identity pairs) is one GEMM
//! straight into the output. The weight gradient gathers both sides and runs one GEMM per offset into its slice of
//! dW. The backward reuses these through the CPU op's `bwd` (the reversed map and the transposed weight), exactly
//! as on the CPU.
//!
//! Rulebooks are built on the CPU (`KernelMap`, cached per `SparseContext`) and uploaded once per (map, device):
//! the device copy is cached here, keyed by the map's allocation and freed once the map is dropped.

use std::sync::{Arc, Mutex, Weak};

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::driver::{CudaSlice, CudaView, CudaViewMut, PushKernelArg};
use candle_core::cuda_backend::{DeviceId, WrapErr};
use candle_core::{CudaDevice, CudaStorage, DType, Layout, Shape};

use super::{func, gemm, launch_cfg, same_device, storage, u32_of, view, zeros, Float, GemmArgs};
use crate::nn::sparse::{Direction, KernelMap};

/// A kernel map's pairs on one device: every offset's fine and coarse rows, concatenated in offset order.
struct DeviceMap {
    fine: CudaSlice<u32>,
    coarse: CudaSlice<u32>,
    /// Offset `kk`'s pairs are `start[kk]..start[kk + 1]`.
    start: Vec<usize>,
}

impl DeviceMap {
    /// (input rows, output rows) of offset `kk` in direction `dir`, as on the host (`KernelMap::pairs`).
    fn pairs(&self, kk: usize, dir: Direction) -> (CudaView<'_, u32>, CudaView<'_, u32>) {
        let r = self.start[kk]..self.start[kk + 1];
        let (f, c) = (self.fine.slice(r.clone()), self.coarse.slice(r));
        match dir {
            Direction::FineToCoarse => (f, c),
            Direction::CoarseToFine => (c, f),
        }
    }
}

type CacheEntry = (Weak<KernelMap>, DeviceId, Arc<DeviceMap>);

// A Weak keeps the map's allocation (not the map) alive, so its address cannot be reused by a new map while the
// entry exists; entries of dropped maps are pruned on every lookup, releasing their device memory.
static MAPS: Mutex<Vec<CacheEntry>> = Mutex::new(Vec::new());

fn device_map(map: &Arc<KernelMap>, dev: &CudaDevice) -> candle_core::Result<Arc<DeviceMap>> {
    let weak = Arc::downgrade(map);
    {
        let mut cache = MAPS.lock().unwrap_or_else(|e| e.into_inner());
        cache.retain(|(w, _, _)| w.strong_count() > 0);
        if let Some((_, _, m)) = cache
            .iter()
            .find(|(w, id, _)| w.ptr_eq(&weak) && *id == dev.id())
        {
            return Ok(m.clone());
        }
    }
    let total = map.num_pairs();
    u32_of(total, "sparse conv rulebook")?;
    let (mut fine, mut coarse) = (Vec::with_capacity(total), Vec::with_capacity(total));
    let mut start = Vec::with_capacity(map.offsets.len() + 1);
    for p in &map.offsets {
        start.push(fine.len());
        fine.extend_from_slice(&p.fine);
        coarse.extend_from_slice(&p.coarse);
    }
    start.push(fine.len());
    // no zero-length device buffers: a map without pairs keeps one unused row
    if fine.is_empty() {
        fine.push(0);
        coarse.push(0);
    }
    let m = Arc::new(DeviceMap {
        fine: dev.clone_htod(&fine)?,
        coarse: dev.clone_htod(&coarse)?,
        start,
    });
    MAPS.lock()
        .unwrap_or_else(|e| e.into_inner())
        .push((weak, dev.id(), m.clone()));
    Ok(m)
}

/// Which row kernel [`move_rows`] launches.
#[derive(Clone, Copy)]
enum RowMove {
    /// `dst[j] = src[rows[j]]`.
    Gather,
    /// `dst[rows[j]] += src[j]`.
    ScatterAdd,
}

/// Moves `n` rows of `c` elements between `src` and `dst` through `rows` ([`RowMove`]).
fn move_rows<T: Float>(
    dev: &CudaDevice,
    how: RowMove,
    src: &CudaView<'_, T>,
    rows: &CudaView<'_, u32>,
    n: usize,
    c: usize,
    dst: &mut CudaSlice<T>,
) -> candle_core::Result<()> {
    let (kernel, what) = match how {
        RowMove::Gather => ("gather_rows", "sparse conv gather"),
        RowMove::ScatterAdd => ("scatter_add_rows", "sparse conv scatter"),
    };
    let work = u32_of(n * c, what)?;
    if work == 0 {
        return Ok(());
    }
    let f = func::<T>(dev, kernel)?;
    let (n32, c32) = (n as u32, c as u32);
    let stream = dev.cuda_stream();
    let mut b = stream.launch_builder(&f);
    b.arg(src).arg(rows).arg(&n32).arg(&c32).arg(dst);
    // SAFETY: gather: rows holds n indices < src's rows (the kernel map's row counts were checked against the
    // shapes) and dst holds ≥ n·c elements; scatter-add: the same with the roles of src and dst swapped.
    unsafe { b.launch(launch_cfg(work)) }.w()?;
    Ok(())
}

/// Largest non-identity offset of `map` (the gather buffers' row count).
fn max_pairs(map: &KernelMap) -> usize {
    map.offsets
        .iter()
        .filter(|p| !p.identity)
        .map(|p| p.fine.len())
        .max()
        .unwrap_or(0)
}

#[allow(clippy::too_many_arguments)]
fn conv_t<T: Float>(
    map: &Arc<KernelMap>,
    dir: Direction,
    transposed_w: bool,
    s1: &CudaStorage,
    l1: &Layout,
    s2: &CudaStorage,
    l2: &Layout,
) -> candle_core::Result<(CudaStorage, Shape)> {
    let dev = same_device(s1, s2, "sparse conv")?;
    let (n_in, cin) = l1.shape().dims2()?;
    let (k, a, b) = l2.shape().dims3()?;
    // (K, a, b): W_k is (cin × cout) = (a × b), or W_kᵀ = (b × a) for the transposed-weight op of the backward
    let (wcin, cout) = if transposed_w { (b, a) } else { (a, b) };
    if n_in != map.n_in(dir) || k != map.offsets.len() || wcin != cin {
        candle_core::bail!(
            "sparse conv: shapes {:?} {:?} do not fit the kernel map",
            l1.shape(),
            l2.shape()
        );
    }
    let n_out = map.n_out(dir);
    let x = view::<T>(s1, l1, "sparse conv")?;
    let w = view::<T>(s2, l2, "sparse conv")?;
    let dm = device_map(map, dev)?;
    let mut out = zeros::<T>(dev, u32_of(n_out * cout, "sparse conv")? as usize)?;
    let p_max = max_pairs(map);
    let mut gbuf = zeros::<T>(dev, p_max * cin)?;
    let mut rbuf = zeros::<T>(dev, p_max * cout)?;
    for kk in 0..k {
        let p = map.offsets[kk].fine.len();
        if p == 0 {
            continue;
        }
        let wk = w.slice(kk * a * b..(kk + 1) * a * b);
        // column-major: C (cout × rows) = op(W_k) (cout × cin) · X (cin × rows). W_k, stored row-major (a × b),
        // reads as column-major (b × a) with ld = b: already (cout × cin) for the plain op, transposed for the
        // transposed-weight op of the backward
        let g = |rows: usize| GemmArgs {
            transa: transposed_w,
            transb: false,
            m: cout,
            n: rows,
            k: cin,
            lda: b,
            ldb: cin,
            ldc: cout,
        };
        if map.offsets[kk].identity {
            let mut o: CudaViewMut<'_, T> = out.slice_mut(..);
            gemm(dev, &g(n_out), &wk, &x, T::ONE, &mut o)?;
            continue;
        }
        let (ins, outs) = dm.pairs(kk, dir);
        move_rows(dev, RowMove::Gather, &x, &ins, p, cin, &mut gbuf)?;
        {
            let gv = gbuf.slice(..p * cin);
            let mut rv = rbuf.slice_mut(..p * cout);
            gemm(dev, &g(p), &wk, &gv, T::ZERO, &mut rv)?;
        }
        move_rows(
            dev,
            RowMove::ScatterAdd,
            &rbuf.slice(..),
            &outs,
            p,
            cout,
            &mut out,
        )?;
    }
    Ok((storage(out, dev), Shape::from((n_out, cout))))
}

/// `cuda_fwd` of `SparseConvOp`: x (N_in, Cin), w (K, a, b) → (N_out, Cout).
pub(crate) fn conv(
    map: &Arc<KernelMap>,
    dir: Direction,
    transposed_w: bool,
    s1: &CudaStorage,
    l1: &Layout,
    s2: &CudaStorage,
    l2: &Layout,
) -> candle_core::Result<(CudaStorage, Shape)> {
    match (s1.dtype(), s2.dtype()) {
        (DType::F32, DType::F32) => conv_t::<f32>(map, dir, transposed_w, s1, l1, s2, l2),
        (DType::F64, DType::F64) => conv_t::<f64>(map, dir, transposed_w, s1, l1, s2, l2),
        dts => candle_core::bail!("fused sparse conv supports f32 and f64 only, got {dts:?}"),
    }
}

#[allow(clippy::too_many_arguments)]
fn weight_grad_t<T: Float>(
    map: &Arc<KernelMap>,
    dir: Direction,
    transposed_w: bool,
    s1: &CudaStorage,
    l1: &Layout,
    s2: &CudaStorage,
    l2: &Layout,
) -> candle_core::Result<(CudaStorage, Shape)> {
    let dev = same_device(s1, s2, "sparse conv weight grad")?;
    let (n_in, cin) = l1.shape().dims2()?;
    let (n_out, cout) = l2.shape().dims2()?;
    if n_in != map.n_in(dir) || n_out != map.n_out(dir) {
        candle_core::bail!(
            "sparse conv weight grad: shapes {:?} {:?} do not fit the kernel map",
            l1.shape(),
            l2.shape()
        );
    }
    let k = map.offsets.len();
    let x = view::<T>(s1, l1, "sparse conv weight grad")?;
    let g = view::<T>(s2, l2, "sparse conv weight grad")?;
    let dm = device_map(map, dev)?;
    // dW_k = P_kᵀ Q_k (ca × cb): non-transposed (X_kᵀ G_k, Cin × Cout), transposed (G_kᵀ X_k, Cout × Cin)
    let (ca, cb) = if transposed_w {
        (cout, cin)
    } else {
        (cin, cout)
    };
    let mut dw = zeros::<T>(
        dev,
        u32_of(k * ca * cb, "sparse conv weight grad")? as usize,
    )?;
    let p_max = max_pairs(map);
    let mut gp = zeros::<T>(dev, p_max * ca)?;
    let mut gq = zeros::<T>(dev, p_max * cb)?;
    for kk in 0..k {
        let p = map.offsets[kk].fine.len();
        if p == 0 {
            continue;
        }
        // column-major: dW_kᵀ (cb × ca) = Q_kᵀ (cb × P) · P_k (P × ca)
        let args = GemmArgs {
            transa: false,
            transb: true,
            m: cb,
            n: ca,
            k: p,
            lda: cb,
            ldb: ca,
            ldc: cb,
        };
        let mut dst = dw.slice_mut(kk * ca * cb..(kk + 1) * ca * cb);
        let (pt, qt) = if transposed_w { (&g, &x) } else { (&x, &g) };
        if map.offsets[kk].identity {
            gemm(dev, &args, qt, pt, T::ZERO, &mut dst)?;
            continue;
        }
        let (ins, outs) = dm.pairs(kk, dir);
        let (pr, qr) = if transposed_w {
            (outs, ins)
        } else {
            (ins, outs)
        };
        move_rows(dev, RowMove::Gather, pt, &pr, p, ca, &mut gp)?;
        move_rows(dev, RowMove::Gather, qt, &qr, p, cb, &mut gq)?;
        let (pv, qv) = (gp.slice(..p * ca), gq.slice(..p * cb));
        gemm(dev, &args, &qv, &pv, T::ZERO, &mut dst)?;
    }
    Ok((storage(dw, dev), Shape::from((k, ca, cb))))
}

/// `cuda_fwd` of `WeightGradOp`: x (N_in, Cin), grad (N_out, Cout) → dW (K, Cin, Cout) (or (K, Cout, Cin)).
pub(crate) fn weight_grad(
    map: &Arc<KernelMap>,
    dir: Direction,
    transposed_w: bool,
    s1: &CudaStorage,
    l1: &Layout,
    s2: &CudaStorage,
    l2: &Layout,
) -> candle_core::Result<(CudaStorage, Shape)> {
    match (s1.dtype(), s2.dtype()) {
        (DType::F32, DType::F32) => weight_grad_t::<f32>(map, dir, transposed_w, s1, l1, s2, l2),
        (DType::F64, DType::F64) => weight_grad_t::<f64>(map, dir, transposed_w, s1, l1, s2, l2),
        dts => candle_core::bail!("fused sparse conv supports f32 and f64 only, got {dts:?}"),
    }
}
