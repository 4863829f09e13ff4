//! A fused CPU 3D convolution ("valid", stride 1) on channels-last, pre-padded input, with its own backward.
//!
//! In the flattened padded volume, the input row feeding output site `q` through kernel tap `(a, b, c)` is
//! `q + a·Hp·Wp + b·Wp + c`, so each tap is one GEMM over a *contiguous* block of rows: no im2col buffer and
//! no gather. Outputs are computed on a "virtual" row range (including a few wrap-around rows that are
//! dropped), in parallel over row chunks. With the `cuda` feature the same ops run on CUDA tensors
//! (src/nn/cuda/conv3d.rs: one cuBLAS GEMM per tap).

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::sparse::ops::{gemm_into, Elem, Mat};

/// The geometry of one fused conv3d: padded input (B, Dp, Hp, Wp, C), weight (O, C, k, k, k). Shared with the
/// CUDA ops (src/nn/cuda/conv3d.rs), which add their own row counts and bounds.
#[derive(Clone, Copy)]
pub(crate) struct Geo {
    pub(crate) b: usize,
    pub(crate) dp: usize,
    pub(crate) hp: usize,
    pub(crate) wp: usize,
    pub(crate) c: usize,
    pub(crate) o: usize,
    pub(crate) k: usize,
}

impl Geo {
    /// From the padded input (B, Dp, Hp, Wp, C) and weight (O, C, k, k, k) shapes; fails unless they fit.
    pub(crate) fn new(x: &Shape, w: &Shape) -> candle_core::Result<Self> {
        let (b, dp, hp, wp, c) = x.dims5()?;
        let (o, wc, k, k2, k3) = w.dims5()?;
        if wc != c || k != k2 || k != k3 || k == 0 || dp < k || hp < k || wp < k {
            candle_core::bail!("fused conv3d: bad shapes {x:?} {w:?}");
        }
        Ok(Geo {
            b,
            dp,
            hp,
            wp,
            c,
            o,
            k,
        })
    }
    /// Output spatial size (D, H, W).
    pub(crate) fn out(&self) -> (usize, usize, usize) {
        (
            self.dp + 1 - self.k,
            self.hp + 1 - self.k,
            self.wp + 1 - self.k,
        )
    }
    /// Rows of one padded input volume.
    pub(crate) fn vol(&self) -> usize {
        self.dp * self.hp * self.wp
    }
    /// Taps per (output, input) channel pair, k³.
    pub(crate) fn k3(&self) -> usize {
        self.k * self.k * self.k
    }
    /// Number of virtual output rows of one volume.
    pub(crate) fn l(&self) -> usize {
        let (d, h, w) = self.out();
        ((d - 1) * self.hp + (h - 1)) * self.wp + w
    }
    fn off(&self, a: usize, b: usize, c: usize) -> usize {
        (a * self.hp + b) * self.wp + c
    }
    /// Row offset of tap `kk` (`kk = (a·k + b)·k + c`) in the flattened padded volume.
    pub(crate) fn tap_off(&self, kk: usize) -> usize {
        let k = self.k;
        self.off(kk / (k * k), (kk / k) % k, kk % k)
    }
    fn taps(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.k3()).map(move |kk| (kk, self.tap_off(kk)))
    }
}

fn chunk_rows(l: usize) -> usize {
    l.div_ceil(rayon::current_num_threads() * 4).max(64)
}

fn fwd<T: Elem>(x: &[T], w: &[T], g: Geo) -> Vec<T> {
    let (d, h, wd) = g.out();
    let (l, k3, c, o) = (g.l(), g.k3(), g.c, g.o);
    let cr = chunk_rows(l);
    let mut out = vec![T::default(); g.b * d * h * wd * o];
    for bi in 0..g.b {
        let xb = &x[bi * g.vol() * c..(bi + 1) * g.vol() * c];
        let mut virt = vec![T::default(); l * o];
        virt.par_chunks_mut(cr * o)
            .enumerate()
            .for_each(|(ci, dst)| {
                let r0 = ci * cr;
                let rows = dst.len() / o;
                for (kk, off) in g.taps() {
                    let lhs = Mat {
                        ptr: xb[(off + r0) * c..].as_ptr(),
                        rs: c as isize,
                        cs: 1,
                    };
                    // W_tap (C × O): element (ci, oc) = w[(oc·C + ci)·k³ + kk]
                    let rhs = Mat {
                        ptr: w[kk..].as_ptr(),
                        rs: k3 as isize,
                        cs: (c * k3) as isize,
                    };
                    // SAFETY: rows off + r0 .. off + r0 + rows ≤ vol (see module docs); w holds O·C·k³.
                    unsafe { gemm_into(dst, true, rows, o, c, lhs, rhs) };
                }
            });
        let ob = &mut out[bi * d * h * wd * o..];
        for z in 0..d {
            for y in 0..h {
                let src = ((z * g.hp + y) * g.wp) * o;
                let dst = ((z * h + y) * wd) * o;
                ob[dst..dst + wd * o].copy_from_slice(&virt[src..src + wd * o]);
            }
        }
    }
    out
}

/// Output gradient (B, D, H, W, O) → virtual rows (L × O), zeros on the wrap-around rows, with `front` zero rows
/// before and enough after to cover `total` rows.
fn virtual_grad<T: Elem>(gr: &[T], bi: usize, g: Geo, front: usize, total: usize) -> Vec<T> {
    let (d, h, wd) = g.out();
    let o = g.o;
    let mut v = vec![T::default(); total * o];
    let gb = &gr[bi * d * h * wd * o..];
    for z in 0..d {
        for y in 0..h {
            let dst = (front + (z * g.hp + y) * g.wp) * o;
            let src = ((z * h + y) * wd) * o;
            v[dst..dst + wd * o].copy_from_slice(&gb[src..src + wd * o]);
        }
    }
    v
}

fn bwd_x<T: Elem>(gr: &[T], w: &[T], g: Geo) -> Vec<T> {
    let (k3, c, o, vol) = (g.k3(), g.c, g.o, g.vol());
    let offmax = g.off(g.k - 1, g.k - 1, g.k - 1);
    let cr = chunk_rows(vol);
    let mut gx = vec![T::default(); g.b * vol * c];
    for bi in 0..g.b {
        let gv = virtual_grad(gr, bi, g, offmax, offmax + vol);
        gx[bi * vol * c..(bi + 1) * vol * c]
            .par_chunks_mut(cr * c)
            .enumerate()
            .for_each(|(ci, dst)| {
                let r0 = ci * cr;
                let rows = dst.len() / c;
                for (kk, off) in g.taps() {
                    // dx[q] += gv[q − off] · W_tapᵀ; gv is shifted by offmax rows
                    let lhs = Mat {
                        ptr: gv[(r0 + offmax - off) * o..].as_ptr(),
                        rs: o as isize,
                        cs: 1,
                    };
                    // W_tapᵀ (O × C): element (oc, ci) = w[(oc·C + ci)·k³ + kk]
                    let rhs = Mat {
                        ptr: w[kk..].as_ptr(),
                        rs: (c * k3) as isize,
                        cs: k3 as isize,
                    };
                    // SAFETY: gv has offmax + vol rows; r0 + offmax − off + rows ≤ offmax + vol.
                    unsafe { gemm_into(dst, true, rows, c, o, lhs, rhs) };
                }
            });
    }
    gx
}

fn bwd_w<T: Elem>(x: &[T], gr: &[T], g: Geo) -> Vec<T> {
    let (k3, c, o, l, vol) = (g.k3(), g.c, g.o, g.l(), g.vol());
    let gvs: Vec<Vec<T>> = (0..g.b).map(|bi| virtual_grad(gr, bi, g, 0, l)).collect();
    let taps: Vec<(usize, usize)> = g.taps().collect();
    // per tap (C × O) = Σ_b X_tapᵀ · gv
    let per_tap: Vec<Vec<T>> = taps
        .par_iter()
        .map(|&(_, off)| {
            let mut dw = vec![T::default(); c * o];
            for (bi, gv) in gvs.iter().enumerate() {
                let xb = &x[bi * vol * c..];
                let lhs = Mat {
                    ptr: xb[off * c..].as_ptr(),
                    rs: 1,
                    cs: c as isize,
                };
                let rhs = Mat {
                    ptr: gv.as_ptr(),
                    rs: o as isize,
                    cs: 1,
                };
                // SAFETY: rows off .. off + l ≤ vol of batch bi; gv is l × o; dw is c × o.
                unsafe { gemm_into(&mut dw, true, c, o, l, lhs, rhs) };
            }
            dw
        })
        .collect();
    let mut gw = vec![T::default(); o * c * k3];
    for (kk, dw) in per_tap.iter().enumerate() {
        for ci in 0..c {
            for oc in 0..o {
                gw[(oc * c + ci) * k3 + kk] = dw[ci * o + oc];
            }
        }
    }
    gw
}

fn slice<'a, T>(v: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
    super::contiguous_slice(v, l, "fused conv3d")
}

fn geo(xl: &Layout, wl: &Layout) -> candle_core::Result<Geo> {
    Geo::new(xl.shape(), wl.shape())
}

/// (B, Dp, Hp, Wp, C) ⊛ (O, C, k, k, k) → (B, Dp−k+1, Hp−k+1, Wp−k+1, O).
pub(crate) struct Conv3dValid;

impl CustomOp2 for Conv3dValid {
    fn name(&self) -> &'static str {
        "conv3d-valid-cl"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = geo(l1, l2)?;
        let (d, h, w) = g.out();
        let st = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(wt)) => {
                CpuStorage::F32(fwd(slice(x, l1)?, slice(wt, l2)?, g))
            }
            (CpuStorage::F64(x), CpuStorage::F64(wt)) => {
                CpuStorage::F64(fwd(slice(x, l1)?, slice(wt, l2)?, g))
            }
            _ => candle_core::bail!("fused conv3d supports f32 and f64"),
        };
        Ok((st, Shape::from(vec![g.b, d, h, w, g.o])))
    }
    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use super::cuda::conv3d::{conv3d, Conv3dPass};
        conv3d(Conv3dPass::Forward, &[], s1, l1, s2, l2)
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let gx = grad.apply_op2(
            w,
            Conv3dBwdX {
                x_shape: x.dims().to_vec(),
            },
        )?;
        let gw = x.apply_op2(
            &grad,
            Conv3dBwdW {
                w_shape: w.dims().to_vec(),
            },
        )?;
        Ok((Some(gx), Some(gw)))
    }
}

struct Conv3dBwdX {
    x_shape: Vec<usize>,
}

impl CustomOp2 for Conv3dBwdX {
    fn name(&self) -> &'static str {
        "conv3d-valid-cl-grad-x"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let xl = Layout::contiguous(self.x_shape.as_slice());
        let g = geo(&xl, l2)?;
        let st = match (s1, s2) {
            (CpuStorage::F32(gr), CpuStorage::F32(w)) => {
                CpuStorage::F32(bwd_x(slice(gr, l1)?, slice(w, l2)?, g))
            }
            (CpuStorage::F64(gr), CpuStorage::F64(w)) => {
                CpuStorage::F64(bwd_x(slice(gr, l1)?, slice(w, l2)?, g))
            }
            _ => candle_core::bail!("fused conv3d supports f32 and f64"),
        };
        Ok((st, Shape::from(self.x_shape.clone())))
    }
    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use super::cuda::conv3d::{conv3d, Conv3dPass};
        conv3d(Conv3dPass::GradX, &self.x_shape, s1, l1, s2, l2)
    }
}

struct Conv3dBwdW {
    w_shape: Vec<usize>,
}

impl CustomOp2 for Conv3dBwdW {
    fn name(&self) -> &'static str {
        "conv3d-valid-cl-grad-w"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let wl = Layout::contiguous(self.w_shape.as_slice());
        let g = geo(l1, &wl)?;
        let st = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(gr)) => {
                CpuStorage::F32(bwd_w(slice(x, l1)?, slice(gr, l2)?, g))
            }
            (CpuStorage::F64(x), CpuStorage::F64(gr)) => {
                CpuStorage::F64(bwd_w(slice(x, l1)?, slice(gr, l2)?, g))
            }
            _ => candle_core::bail!("fused conv3d supports f32 and f64"),
        };
        Ok((st, Shape::from(self.w_shape.clone())))
    }
    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use super::cuda::conv3d::{conv3d, Conv3dPass};
        conv3d(Conv3dPass::GradW, &self.w_shape, s1, l1, s2, l2)
    }
}
