//! Point ↔ volume ops: scatter-max of per-point features into a D³ grid and trilinear sampling of a volume.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Shape, Tensor};

use crate::{Error, Result};

/// Voxel index of NOCS points in a `d`³ grid over [0, 1]³ as GarmentNets/GarmentTracking compute it:
/// `clamp(floor(p · (d − 1)), 0, d − 1)` per axis, flat `b·d³ + ix·d² + iy·d + iz`.
pub fn grid_index(points: &[[f32; 3]], batch: Option<&[u32]>, d: usize) -> Result<Vec<u32>> {
    if d == 0 {
        return Err(Error::invalid("grid size must be > 0"));
    }
    if batch.is_some_and(|b| b.len() != points.len()) {
        return Err(Error::invalid("batch ids and points differ in length"));
    }
    let mut out = Vec::with_capacity(points.len());
    for (i, p) in points.iter().enumerate() {
        let mut lin = batch.map_or(0, |b| b[i] as usize);
        for &v in p {
            if !v.is_finite() {
                return Err(Error::invalid(format!("point {i} is not finite: {p:?}")));
            }
            let q = (v * (d - 1) as f32).floor().clamp(0.0, (d - 1) as f32) as usize;
            lin = lin * d + q;
        }
        out.push(u32::try_from(lin).map_err(|_| Error::invalid("grid index overflows u32"))?);
    }
    Ok(out)
}

/// Scatter-max: `out[v, c] = max_{n : index[n] = v} src[n, c]`, 0 for voxels no point falls in
/// (torch_scatter semantics). `src` is (N, C), `index` has N entries < `size`; the result is (size, C).
///
/// The backward sends `grad[v, c]` to the one point holding the maximum (the first in input order on ties).
/// Runs a CPU kernel, or with the `cuda` feature a CUDA kernel on CUDA tensors (same result); tensors on other
/// devices are moved to the CPU and back.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let src = Tensor::new(&[[1.0f32, -5.0], [3.0, -7.0], [2.0, 4.0]], &Device::Cpu).unwrap();
/// let v = gaptdar::nn::grid::scatter_max(&src, &[0, 0, 2], 3).unwrap();
/// assert_eq!(v.to_vec2::<f32>().unwrap(), vec![vec![3.0, -5.0], vec![0.0, 0.0], vec![2.0, 4.0]]);
/// ```
pub fn scatter_max(src: &Tensor, index: &[u32], size: usize) -> Result<Tensor> {
    let (n, _c) = src.dims2()?;
    if index.len() != n {
        return Err(Error::invalid(format!(
            "scatter_max: {} indices for {n} rows",
            index.len()
        )));
    }
    if let Some(&bad) = index.iter().find(|&&i| i as usize >= size) {
        return Err(Error::invalid(format!(
            "scatter_max: index {bad} out of range {size}"
        )));
    }
    if !matches!(src.dtype(), DType::F32 | DType::F64) {
        return Err(Error::invalid("scatter_max supports f32 and f64"));
    }
    let op = ScatterMax {
        index: Arc::new(index.to_vec()),
        size,
    };
    if src.device().is_cpu() || src.device().is_cuda() {
        Ok(src.contiguous()?.apply_op1(op)?)
    } else {
        let dev = src.device().clone();
        let y = src.to_device(&Device::Cpu)?.contiguous()?.apply_op1(op)?;
        Ok(y.to_device(&dev)?)
    }
}

/// Scatter-max of per-point features (N, C) into a (B, C, d, d, d) volume at `grid_index` positions.
pub fn scatter_max_volume(
    src: &Tensor,
    index: &[u32],
    batch_size: usize,
    d: usize,
) -> Result<Tensor> {
    let (_, c) = src.dims2()?;
    let flat = scatter_max(src, index, batch_size * d * d * d)?;
    // (B·d³, C) -> (B, d³, C) -> (B, C, d³) -> (B, C, d, d, d)
    Ok(flat
        .reshape((batch_size, d * d * d, c))?
        .transpose(1, 2)?
        .reshape((batch_size, c, d, d, d))?)
}

struct ScatterMax {
    index: Arc<Vec<u32>>,
    size: usize,
}

/// Per (voxel, channel): the winning point (u32::MAX where empty).
fn argmax<T: Copy + PartialOrd>(x: &[T], c: usize, index: &[u32], size: usize) -> Vec<u32> {
    let mut arg = vec![u32::MAX; size * c];
    for (n, &v) in index.iter().enumerate() {
        let v = v as usize;
        for ch in 0..c {
            let a = &mut arg[v * c + ch];
            if *a == u32::MAX || x[n * c + ch] > x[*a as usize * c + ch] {
                *a = n as u32;
            }
        }
    }
    arg
}

fn gather_arg<T: Copy + Default>(x: &[T], c: usize, arg: &[u32]) -> Vec<T> {
    arg.iter()
        .enumerate()
        .map(|(j, &a)| {
            if a == u32::MAX {
                T::default()
            } else {
                x[a as usize * c + j % c]
            }
        })
        .collect()
}

impl CustomOp1 for ScatterMax {
    fn name(&self) -> &'static str {
        "scatter-max"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, c) = l.shape().dims2()?;
        let (a, b) = l
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("scatter-max needs contiguous input".into()))?;
        let st = match s {
            CpuStorage::F32(x) => {
                let x = &x[a..b];
                CpuStorage::F32(gather_arg(x, c, &argmax(x, c, &self.index, self.size)))
            }
            CpuStorage::F64(x) => {
                let x = &x[a..b];
                CpuStorage::F64(gather_arg(x, c, &argmax(x, c, &self.index, self.size)))
            }
            _ => candle_core::bail!("scatter-max supports f32 and f64"),
        };
        Ok((st, Shape::from((self.size, c))))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        super::cuda::grid::scatter_max_fwd(&self.index, self.size, s, l)
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        #[cfg(feature = "cuda")]
        if arg.device().is_cuda() {
            return super::cuda::grid::scatter_max_bwd(arg, grad, &self.index, self.size).map(Some);
        }
        let (n, c) = arg.dims2()?;
        let am = match arg.dtype() {
            DType::F32 => argmax(
                &arg.flatten_all()?.to_vec1::<f32>()?,
                c,
                &self.index,
                self.size,
            ),
            DType::F64 => argmax(
                &arg.flatten_all()?.to_vec1::<f64>()?,
                c,
                &self.index,
                self.size,
            ),
            _ => candle_core::bail!("scatter-max supports f32 and f64"),
        };
        // grad_src.flat[arg[j]·C + j%C] = grad.flat[j] for every occupied (voxel, channel) j
        let (mut dst, mut src) = (Vec::new(), Vec::new());
        for (j, &a) in am.iter().enumerate() {
            if a != u32::MAX {
                dst.push(a * c as u32 + (j % c) as u32);
                src.push(j as u32);
            }
        }
        let dev = grad.device();
        let m = dst.len();
        let dst = Tensor::from_vec(dst, m, dev)?;
        let src = Tensor::from_vec(src, m, dev)?;
        let g = grad.flatten_all()?.index_select(&src, 0)?;
        let out = Tensor::zeros(n * c, grad.dtype(), dev)?.index_add(&dst, &g, 0)?;
        Ok(Some(out.reshape((n, c))?))
    }
}

/// Trilinear sampling of `volume` (B, C, D, H, W) at `grid` (B, M, 3) with torch's `grid_sample` conventions
/// for 5-D input: `mode = bilinear`, `align_corners = true`, `padding_mode = border`, and `grid[..., 0]` (x)
/// indexing W, `[..., 1]` indexing H, `[..., 2]` indexing D, each in [−1, 1]. Returns (B, M, C) (torch gives
/// (B, C, 1, 1, M)). Differentiable with respect to both `volume` and `grid` (zero grid gradient where the
/// border clamp is active, as torch).
///
/// ```
/// use candle_core::{Device, Tensor};
/// // a 1-channel 2×2×2 volume holding its x index (the W axis)
/// let v = Tensor::new(&[0.0f32, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0], &Device::Cpu).unwrap().reshape((1, 1, 2, 2, 2)).unwrap();
/// let q = Tensor::new(&[[[0.5f32, 0.0, 0.0]]], &Device::Cpu).unwrap();   // x = 0.5 → 0.75 of the way
/// let s = gaptdar::nn::grid::trilinear_sample(&v, &q).unwrap();
/// assert!((s.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0] - 0.75).abs() < 1e-6);
/// ```
pub fn trilinear_sample(volume: &Tensor, grid: &Tensor) -> Result<Tensor> {
    let (b, c, d, h, w) = volume.dims5()?;
    let (gb, m, three) = grid.dims3()?;
    if gb != b || three != 3 {
        return Err(Error::invalid(format!(
            "trilinear_sample: grid {:?} does not fit volume {:?}",
            grid.dims(),
            volume.dims()
        )));
    }
    let dev = volume.device();
    let dt = volume.dtype();
    let grid = grid.to_dtype(dt)?;
    let sizes = [w, h, d];
    let maxes = Tensor::from_vec(
        sizes.iter().map(|&s| (s - 1) as f64).collect::<Vec<_>>(),
        (1, 1, 3),
        dev,
    )?
    .to_dtype(dt)?;
    // align_corners: pix = (g + 1)/2 · (size − 1); border: clamp to [0, size − 1]
    let pix = ((&grid + 1.0)? * 0.5)?
        .broadcast_mul(&maxes)?
        .maximum(0.0)?
        .broadcast_minimum(&maxes)?;
    let host: Vec<f64> = pix.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    if host.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid("trilinear_sample: non-finite query"));
    }
    // lower corner per axis, kept ≤ size − 2 so that corner + 1 is in range (size 1: both corners 0)
    let mut lo = vec![0f64; b * m * 3];
    let mut idx: Vec<Vec<u32>> = (0..8).map(|_| Vec::with_capacity(b * m)).collect();
    for bi in 0..b {
        for q in 0..m {
            let base = (bi * m + q) * 3;
            let mut i0 = [0usize; 3];
            for a in 0..3 {
                let top = sizes[a].saturating_sub(2);
                i0[a] = (host[base + a].floor() as usize).min(top);
                lo[base + a] = i0[a] as f64;
            }
            for (corner, ids) in idx.iter_mut().enumerate() {
                let (dx, dy, dz) = (corner & 1, (corner >> 1) & 1, (corner >> 2) & 1);
                let x = (i0[0] + dx).min(w - 1);
                let y = (i0[1] + dy).min(h - 1);
                let z = (i0[2] + dz).min(d - 1);
                ids.push((((bi * d + z) * h + y) * w + x) as u32);
            }
        }
    }
    let lo = Tensor::from_vec(lo, (b, m, 3), dev)?.to_dtype(dt)?;
    // (B, M, 3) fractional offsets, differentiable in grid
    let t = (pix - lo)?;
    let one_minus = (1.0 - &t)?;
    let tx = [one_minus.narrow(2, 0, 1)?, t.narrow(2, 0, 1)?];
    let ty = [one_minus.narrow(2, 1, 1)?, t.narrow(2, 1, 1)?];
    let tz = [one_minus.narrow(2, 2, 1)?, t.narrow(2, 2, 1)?];
    // (B, C, D, H, W) -> (B·D·H·W, C)
    let rows = volume
        .permute((0, 2, 3, 4, 1))?
        .reshape((b * d * h * w, c))?;
    let mut out: Option<Tensor> = None;
    for (corner, ids) in idx.into_iter().enumerate() {
        let (dx, dy, dz) = (corner & 1, (corner >> 1) & 1, (corner >> 2) & 1);
        let ids = Tensor::from_vec(ids, b * m, dev)?;
        // (B·M, C) -> (B, M, C)
        let vals = rows.index_select(&ids, 0)?.reshape((b, m, c))?;
        let wgt = ((&tx[dx] * &ty[dy])? * &tz[dz])?;
        let term = vals.broadcast_mul(&wgt)?;
        out = Some(match out {
            None => term,
            Some(o) => (o + term)?,
        });
    }
    out.ok_or_else(|| Error::invalid("trilinear_sample: no corners"))
}

/// [`trilinear_sample`] of a volume indexed `[b, c, ix, iy, iz]` (as [`scatter_max_volume`] fills it) at NOCS
/// `queries` (B·M rows in [0, 1]³) → (B, M, C). grid_sample's x reads the last axis (iz), so each query is passed as
/// (z, y, x) and every query axis reads its own axis; `released_axes` passes (x, y, z) as the released
/// GarmentTracking and GarmentNets code do (query x then reads NOCS z; docs/compatibility.md).
pub fn sample_at_nocs(
    volume: &Tensor,
    queries: &[[f32; 3]],
    released_axes: bool,
) -> Result<Tensor> {
    let b = volume.dim(0)?;
    let m = queries.len() / b.max(1);
    let grid: Vec<f32> = nocs_grid(queries, released_axes)
        .into_iter()
        .flatten()
        .collect();
    trilinear_sample(volume, &Tensor::from_vec(grid, (b, m, 3), volume.device())?)
}

/// [`trilinear_sample`] on host memory, for inference over many queries (no autograd, rayon over the queries):
/// `rows` is the volume channels-last, (B·D·H·W, C) for `dims = [B, D, H, W, C]`, and `grid` holds B·M points in
/// [−1, 1]³ (x reads W, batch-major). Returns the (B·M, C) samples row-major; the same weights, corners and border
/// rule as [`trilinear_sample`] (equal to rounding).
pub fn trilinear_sample_rows(
    rows: &[f32],
    dims: [usize; 5],
    grid: &[[f32; 3]],
) -> Result<Vec<f32>> {
    use rayon::prelude::*;
    let [b, d, h, w, c] = dims;
    if rows.len() != b * d * h * w * c || b == 0 || c == 0 || !grid.len().is_multiple_of(b) {
        return Err(Error::invalid(format!(
            "trilinear_sample_rows: {} values and {} queries do not fit a volume {dims:?}",
            rows.len(),
            grid.len()
        )));
    }
    if let Some(i) = grid.iter().position(|g| g.iter().any(|v| !v.is_finite())) {
        return Err(Error::invalid(format!(
            "trilinear_sample_rows: non-finite query {i}"
        )));
    }
    let m = grid.len() / b;
    let sizes = [w, h, d];
    let mut out = vec![0f32; grid.len() * c];
    out.par_chunks_mut(c * 256)
        .enumerate()
        .for_each(|(chunk, block)| {
            for (k, dst) in block.chunks_mut(c).enumerate() {
                let q = chunk * 256 + k;
                let bi = q / m;
                let mut i0 = [0usize; 3];
                let mut t = [0f32; 3];
                for a in 0..3 {
                    let max = (sizes[a] - 1) as f32;
                    let pix = ((grid[q][a] + 1.0) * 0.5 * max).max(0.0).min(max);
                    i0[a] = (pix.floor() as usize).min(sizes[a].saturating_sub(2));
                    t[a] = pix - i0[a] as f32;
                }
                for corner in 0..8 {
                    let (dx, dy, dz) = (corner & 1, (corner >> 1) & 1, (corner >> 2) & 1);
                    let pick = |s: usize, t: f32| if s == 1 { t } else { 1.0 - t };
                    let wgt = pick(dx, t[0]) * pick(dy, t[1]) * pick(dz, t[2]);
                    let x = (i0[0] + dx).min(w - 1);
                    let y = (i0[1] + dy).min(h - 1);
                    let z = (i0[2] + dz).min(d - 1);
                    let at = (((bi * d + z) * h + y) * w + x) * c;
                    for (o, v) in dst.iter_mut().zip(&rows[at..at + c]) {
                        *o += v * wgt;
                    }
                }
            }
        });
    Ok(out)
}

/// The NOCS queries' grid coordinates for a volume indexed `[b, c, ix, iy, iz]`, as [`sample_at_nocs`] passes them.
pub fn nocs_grid(queries: &[[f32; 3]], released_axes: bool) -> Vec<[f32; 3]> {
    queries
        .iter()
        .map(|q| {
            let g = q.map(|v| v * 2.0 - 1.0);
            if released_axes {
                g
            } else {
                [g[2], g[1], g[0]]
            }
        })
        .collect()
}
