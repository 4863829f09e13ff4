//! The sparse convolution kernels: a composed candle path (index_select → matmul → index_add, any device) and a
//! fused CPU path (a [`candle_core::CustomOp2`] with its own backward: gather → one GEMM per offset → scatter),
//! whose `cuda_fwd` (src/nn/cuda/sparse.rs, the `cuda` feature) runs the same steps with cuBLAS.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::kmap::{Direction, KernelMap};
use crate::{Error, Result};

/// Which implementation a sparse conv runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ConvPath {
    /// Fused on CPU (and, with the `cuda` feature, CUDA) tensors of dtype f32/f64, composed elsewhere.
    #[default]
    Auto,
    /// Always the composed candle ops (differentiable on every device; materialises a (pairs, C) gather).
    Composed,
    /// Always the fused op (errors on devices other than the CPU and CUDA).
    Fused,
}

/// `out[o] = Σ_kk Σ_(i→o) x[i] · W[kk]` over the pairs of `map` in direction `dir`.
///
/// `x` is (N_in, Cin), `w` is (K, Cin, Cout) with K = k³ in the kernel-offset order of [`super::kernel_offsets`];
/// the result is (N_out, Cout). Differentiable with respect to `x` and `w` on both paths.
pub fn sparse_conv(
    x: &Tensor,
    w: &Tensor,
    map: &Arc<KernelMap>,
    dir: Direction,
    path: ConvPath,
) -> Result<Tensor> {
    let (n, cin) = x.dims2()?;
    let (k, wcin, _cout) = w.dims3()?;
    if n != map.n_in(dir) {
        return Err(Error::invalid(format!(
            "sparse conv: features have {n} rows, the kernel map expects {}",
            map.n_in(dir)
        )));
    }
    if k != map.offsets.len() || wcin != cin {
        return Err(Error::invalid(format!(
            "sparse conv: weight {:?} does not fit {} offsets and {cin} input channels",
            w.dims(),
            map.offsets.len()
        )));
    }
    if x.dtype() != w.dtype() {
        return Err(Error::invalid(
            "sparse conv: features and weight dtypes differ",
        ));
    }
    let fused_ok = (x.device().is_cpu() || x.device().is_cuda())
        && matches!(x.dtype(), DType::F32 | DType::F64);
    let use_fused = match path {
        ConvPath::Auto => fused_ok,
        ConvPath::Composed => false,
        ConvPath::Fused => {
            if !fused_ok {
                return Err(Error::invalid(
                    "fused sparse conv needs f32/f64 tensors on the CPU or a CUDA device",
                ));
            }
            true
        }
    };
    if use_fused {
        let op = SparseConvOp {
            map: map.clone(),
            dir,
            transposed_w: false,
        };
        Ok(x.contiguous()?.apply_op2(&w.contiguous()?, op)?)
    } else {
        conv_composed(x, w, map, dir)
    }
}

/// The composed path: per offset `index_select` → matmul, then one `cat` and one `index_add`.
///
/// Gathering per offset (rather than one gather of all pairs followed by `narrow`) keeps the backward at
/// O(K·N·C) instead of O(K·pairs·C): candle's `narrow` backward pads every slice back to full size.
fn conv_composed(x: &Tensor, w: &Tensor, map: &KernelMap, dir: Direction) -> Result<Tensor> {
    let (_, _, cout) = w.dims3()?;
    let n_out = map.n_out(dir);
    let dev = x.device();
    let mut out_ids = Vec::with_capacity(map.num_pairs());
    let mut parts = Vec::new();
    for kk in 0..map.offsets.len() {
        let (i, o) = map.pairs(kk, dir);
        if i.is_empty() {
            continue;
        }
        out_ids.extend_from_slice(o);
        // (P_k, Cin) @ (Cin, Cout) -> (P_k, Cout)
        let g = if map.offsets[kk].identity {
            x.clone()
        } else {
            x.index_select(&Tensor::from_slice(i, i.len(), dev)?, 0)?
        };
        parts.push(g.matmul(&w.get(kk)?)?);
    }
    let zeros = Tensor::zeros((n_out, cout), x.dtype(), dev)?;
    if parts.is_empty() {
        // keep the graph connected so that gradients are zeros rather than absent
        return Ok(zeros.broadcast_add(&((x.sum_all()? + w.sum_all()?)? * 0.0)?)?);
    }
    let p = out_ids.len();
    let out_ids = Tensor::from_vec(out_ids, p, dev)?;
    // (P, Cout)
    let r = Tensor::cat(&parts, 0)?;
    Ok(zeros.index_add(&out_ids, &r, 0)?)
}

// 0 = not read yet, 1 = on, 2 = off
static DIRECT: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

fn direct_kernel_enabled() -> bool {
    use std::sync::atomic::Ordering;
    match DIRECT.load(Ordering::Relaxed) {
        1 => true,
        2 => false,
        _ => {
            // GAPTDAR_SPARSE_GEMM=1 starts with gather → GEMM → scatter
            let on = std::env::var_os("GAPTDAR_SPARSE_GEMM").is_none();
            DIRECT.store(if on { 1 } else { 2 }, Ordering::Relaxed);
            on
        }
    }
}

/// Switches the fused CPU path's direct f32 pair kernel on (default) or off (then every offset runs
/// gather → GEMM → scatter). A process-wide benchmarking switch; results agree to f32 rounding.
pub fn set_direct_kernel(enabled: bool) {
    DIRECT.store(
        if enabled { 1 } else { 2 },
        std::sync::atomic::Ordering::Relaxed,
    );
}

/// Element types of the fused kernels.
pub(crate) trait Elem: Copy + Send + Sync + Default + std::ops::AddAssign + 'static {
    const ONE: Self;
    /// `out[o] += x[i] · W` over the pairs with a direct kernel, W row-major (cin × cout); false if none applies.
    #[allow(clippy::too_many_arguments)]
    fn pairs_direct(
        _x: &[Self],
        _cin: usize,
        _w: &[Self],
        _cout: usize,
        _ins: &[u32],
        _outs: &[u32],
        _out: &mut [Self],
    ) -> bool {
        false
    }
}
impl Elem for f32 {
    const ONE: Self = 1.0;
    fn pairs_direct(
        x: &[f32],
        cin: usize,
        w: &[f32],
        cout: usize,
        ins: &[u32],
        outs: &[u32],
        out: &mut [f32],
    ) -> bool {
        if !direct_kernel_enabled() {
            return false;
        }
        super::direct::pairs_f32(x, cin, w, cout, ins, outs, out)
    }
}
impl Elem for f64 {
    const ONE: Self = 1.0;
}

/// A row-major matrix view `(rows, cols)` with element `(i, j)` at `i·rs + j·cs`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<T> {
    pub ptr: *const T,
    pub rs: isize,
    pub cs: isize,
}

/// `dst (m×n, row-major, contiguous) (+)= lhs (m×k) · rhs (k×n)`.
///
/// # Safety
/// The views must cover m×k and k×n elements and `dst` m×n.
pub(crate) unsafe fn gemm_into<T: Elem>(
    dst: &mut [T],
    accumulate: bool,
    m: usize,
    n: usize,
    k: usize,
    lhs: Mat<T>,
    rhs: Mat<T>,
) {
    if m == 0 || n == 0 {
        return;
    }
    debug_assert!(dst.len() >= m * n);
    gemm::gemm(
        m,
        n,
        k,
        dst.as_mut_ptr(),
        1,
        n as isize,
        accumulate,
        lhs.ptr,
        lhs.cs,
        lhs.rs,
        rhs.ptr,
        rhs.cs,
        rhs.rs,
        T::ONE,
        T::ONE,
        false,
        false,
        false,
        gemm::Parallelism::None,
    );
}

fn gather<T: Elem>(src: &[T], c: usize, rows: &[u32], dst: &mut Vec<T>) {
    dst.clear();
    dst.reserve(rows.len() * c);
    for &r in rows {
        let r = r as usize;
        dst.extend_from_slice(&src[r * c..(r + 1) * c]);
    }
}

/// Longest-processing-time assignment of the non-empty offsets to `groups` workers (deterministic).
fn assign_offsets(map: &KernelMap, groups: usize) -> Vec<Vec<usize>> {
    let mut ks: Vec<usize> = (0..map.offsets.len())
        .filter(|&k| !map.offsets[k].fine.is_empty())
        .collect();
    ks.sort_by_key(|&k| std::cmp::Reverse(map.offsets[k].fine.len()));
    let groups = groups.clamp(1, ks.len().max(1));
    let mut out = vec![Vec::new(); groups];
    let mut load = vec![0usize; groups];
    for k in ks {
        let g = (0..groups).min_by_key(|&g| (load[g], g)).unwrap_or(0);
        load[g] += map.offsets[k].fine.len();
        out[g].push(k);
    }
    for g in &mut out {
        g.sort_unstable();
    }
    out
}

/// The fused forward: `w` holds (K, A, B); non-transposed uses W_k (A=Cin × B=Cout), transposed uses W_kᵀ.
#[allow(clippy::too_many_arguments)]
fn fused_forward<T: Elem>(
    x: &[T],
    cin: usize,
    w: &[T],
    (a, b): (usize, usize),
    transposed_w: bool,
    map: &KernelMap,
    dir: Direction,
) -> Vec<T> {
    let cout = if transposed_w { a } else { b };
    let n_out = map.n_out(dir);
    let groups = assign_offsets(map, rayon::current_num_threads());
    // row-major (K, cin, cout) weights for the direct kernel (a transposed copy when transposed_w)
    let w_rm: std::borrow::Cow<[T]> = if transposed_w {
        let k = map.offsets.len();
        let mut t = vec![T::default(); k * a * b];
        for kk in 0..k {
            for i in 0..a {
                for j in 0..b {
                    t[kk * a * b + j * a + i] = w[kk * a * b + i * b + j];
                }
            }
        }
        std::borrow::Cow::Owned(t)
    } else {
        std::borrow::Cow::Borrowed(w)
    };
    let rhs_of = |kk: usize| {
        let ptr = w[kk * a * b..].as_ptr();
        if transposed_w {
            // W_kᵀ: element (i, j) = W_k[j, i]
            Mat {
                ptr,
                rs: 1,
                cs: b as isize,
            }
        } else {
            Mat {
                ptr,
                rs: b as isize,
                cs: 1,
            }
        }
    };
    let buffers: Vec<Vec<T>> = groups
        .par_iter()
        .map(|ks| {
            let mut out = vec![T::default(); n_out * cout];
            let mut g = Vec::new();
            let mut r = Vec::new();
            for &kk in ks {
                let (ins, outs) = map.pairs(kk, dir);
                let rhs = rhs_of(kk);
                if map.offsets[kk].identity {
                    let lhs = Mat {
                        ptr: x.as_ptr(),
                        rs: cin as isize,
                        cs: 1,
                    };
                    // SAFETY: x is n×cin, rhs cin×cout, out n×cout (identity ⇒ n_in = n_out).
                    unsafe { gemm_into(&mut out, true, n_out, cout, cin, lhs, rhs) };
                    continue;
                }
                let wk = &w_rm[kk * cin * cout..(kk + 1) * cin * cout];
                if T::pairs_direct(x, cin, wk, cout, ins, outs, &mut out) {
                    continue;
                }
                let p = ins.len();
                gather(x, cin, ins, &mut g);
                r.clear();
                r.resize(p * cout, T::default());
                let lhs = Mat {
                    ptr: g.as_ptr(),
                    rs: cin as isize,
                    cs: 1,
                };
                // SAFETY: g is p×cin, rhs cin×cout, r p×cout.
                unsafe { gemm_into(&mut r, false, p, cout, cin, lhs, rhs) };
                for (j, &o) in outs.iter().enumerate() {
                    let o = o as usize;
                    let dst = &mut out[o * cout..(o + 1) * cout];
                    for (d, s) in dst.iter_mut().zip(&r[j * cout..(j + 1) * cout]) {
                        *d += *s;
                    }
                }
            }
            out
        })
        .collect();
    let mut it = buffers.into_iter();
    let mut out = it
        .next()
        .unwrap_or_else(|| vec![T::default(); n_out * cout]);
    for buf in it {
        out.par_chunks_mut(4096)
            .zip(buf.par_chunks(4096))
            .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, s)| *d += *s));
    }
    out
}

/// `dW_k = P_kᵀ Q_k` (ca × cb) for every offset, with `P_k = p[p_rows]`, `Q_k = q[q_rows]`.
fn fused_pair_outer<T: Elem>(
    p: &[T],
    ca: usize,
    q: &[T],
    cb: usize,
    map: &KernelMap,
    dir: Direction,
    p_is_input: bool,
) -> Vec<T> {
    let k = map.offsets.len();
    let mut out = vec![T::default(); k * ca * cb];
    out.par_chunks_mut(ca * cb)
        .enumerate()
        .for_each(|(kk, dst)| {
            let (ins, outs) = map.pairs(kk, dir);
            if ins.is_empty() {
                return;
            }
            let (pr, qr) = if p_is_input { (ins, outs) } else { (outs, ins) };
            let n = pr.len();
            let (mut gp, mut gq) = (Vec::new(), Vec::new());
            let (pp, qp) = if map.offsets[kk].identity {
                (p.as_ptr(), q.as_ptr())
            } else {
                gather(p, ca, pr, &mut gp);
                gather(q, cb, qr, &mut gq);
                (gp.as_ptr(), gq.as_ptr())
            };
            // P_kᵀ: element (i, j) = P_k[j, i]
            let lhs = Mat {
                ptr: pp,
                rs: 1,
                cs: ca as isize,
            };
            let rhs = Mat {
                ptr: qp,
                rs: cb as isize,
                cs: 1,
            };
            // SAFETY: P_k is n×ca, Q_k n×cb, dst ca×cb.
            unsafe { gemm_into(dst, false, ca, cb, n, lhs, rhs) };
        });
    out
}

fn contiguous_slice<'a, T>(v: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
    crate::nn::contiguous_slice(v, l, "fused sparse conv")
}

/// Fused CPU sparse conv (forward and backward on the same kernel map).
struct SparseConvOp {
    map: Arc<KernelMap>,
    dir: Direction,
    transposed_w: bool,
}

impl CustomOp2 for SparseConvOp {
    fn name(&self) -> &'static str {
        "sparse-conv3d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_n, cin) = l1.shape().dims2()?;
        let (_k, a, b) = l2.shape().dims3()?;
        let cout = if self.transposed_w { a } else { b };
        let n_out = self.map.n_out(self.dir);
        let st = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(w)) => CpuStorage::F32(fused_forward(
                contiguous_slice(x, l1)?,
                cin,
                contiguous_slice(w, l2)?,
                (a, b),
                self.transposed_w,
                &self.map,
                self.dir,
            )),
            (CpuStorage::F64(x), CpuStorage::F64(w)) => CpuStorage::F64(fused_forward(
                contiguous_slice(x, l1)?,
                cin,
                contiguous_slice(w, l2)?,
                (a, b),
                self.transposed_w,
                &self.map,
                self.dir,
            )),
            _ => candle_core::bail!("fused sparse conv supports f32 and f64 only"),
        };
        Ok((st, Shape::from((n_out, cout))))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        crate::nn::cuda::sparse::conv(&self.map, self.dir, self.transposed_w, s1, l1, s2, l2)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        // dx[i] = Σ g[o] · M_kᵀ: the same map read the other way, with the weight transposed
        let gx = grad.apply_op2(
            w,
            SparseConvOp {
                map: self.map.clone(),
                dir: self.dir.reversed(),
                transposed_w: !self.transposed_w,
            },
        )?;
        let gw = x.apply_op2(
            &grad,
            WeightGradOp {
                map: self.map.clone(),
                dir: self.dir,
                transposed_w: self.transposed_w,
            },
        )?;
        Ok((Some(gx), Some(gw)))
    }
}

/// `dW_k = X_kᵀ G_k` (or its transpose for a transposed-weight op) for every offset.
struct WeightGradOp {
    map: Arc<KernelMap>,
    dir: Direction,
    transposed_w: bool,
}

impl CustomOp2 for WeightGradOp {
    fn name(&self) -> &'static str {
        "sparse-conv3d-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, cin) = l1.shape().dims2()?;
        let (_, cout) = l2.shape().dims2()?;
        let k = self.map.offsets.len();
        // non-transposed: (K, Cin, Cout) = X_kᵀ G_k; transposed: (K, Cout, Cin) = G_kᵀ X_k
        let (ca, cb) = if self.transposed_w {
            (cout, cin)
        } else {
            (cin, cout)
        };
        macro_rules! run {
            ($x:expr, $g:expr) => {{
                let x = contiguous_slice($x, l1)?;
                let g = contiguous_slice($g, l2)?;
                if self.transposed_w {
                    fused_pair_outer(g, cout, x, cin, &self.map, self.dir, false)
                } else {
                    fused_pair_outer(x, cin, g, cout, &self.map, self.dir, true)
                }
            }};
        }
        let st = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(g)) => CpuStorage::F32(run!(x, g)),
            (CpuStorage::F64(x), CpuStorage::F64(g)) => CpuStorage::F64(run!(x, g)),
            _ => candle_core::bail!("fused sparse conv supports f32 and f64 only"),
        };
        Ok((st, Shape::from((k, ca, cb))))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        crate::nn::cuda::sparse::weight_grad(&self.map, self.dir, self.transposed_w, s1, l1, s2, l2)
    }
}
