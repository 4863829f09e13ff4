//! Point ↔ image ops on the projection plane (GaPT-DAR §4.4): bilinear splatting of per-point values onto an
//! (B, C, H, W) grid over a box of the plane, bilinear read-out at query points, the Sobel operator, and the depth
//! losses `L_c` (eq. 5) and `L_g` (eq. 6).
//!
//! Grid convention (both directions): pixel `(row i, column j)` sits at `a = min_a + j·(max_a − min_a)/(W − 1)`,
//! `b = min_b + i·(max_b − min_b)/(H − 1)` — the box corners are pixel centres (`align_corners = true`, as
//! [`crate::nn::grid::trilinear_sample`]); a point's `[..., 0]` indexes W, `[..., 1]` indexes H. Splatting and
//! sampling use the same bilinear weights, so for points inside the box the splat is the adjoint of the
//! read-out. Why bilinear rather than mean splatting, why the valid Sobel, and the |·| in eq. (6):
//! `docs/gaptdar.md`, "Depth reconstruction".
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use gaptdar::nn::grid2d::{bilinear_sample, splat_bilinear, GridBox};
//! let dev = Device::Cpu;
//! let area = GridBox::new([0.0, 0.0], [1.0, 1.0]).unwrap();        // a 2 × 2 grid: pixels at the corners
//! let points = Tensor::new(&[[[0.5f32, 0.0]]], &dev).unwrap();       // half-way along the bottom row
//! let values = Tensor::new(&[[[4f32]]], &dev).unwrap();
//! let splat = splat_bilinear(&points, &values, &area, 2, 2).unwrap();
//! assert_eq!(splat.sum.flatten_all().unwrap().to_vec1::<f32>().unwrap(), [2.0, 2.0, 0.0, 0.0]);
//! let back = bilinear_sample(&splat.sum, &points, &area).unwrap();
//! assert_eq!(back.flatten_all().unwrap().to_vec1::<f32>().unwrap(), [2.0]);
//! ```

use candle_core::{DType, Device, Tensor};

use crate::{Error, Result};

/// The axis-aligned box `[min_a, max_a] × [min_b, max_b]` of the plane a grid covers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridBox {
    /// Lower corner `(a, b)`.
    pub min: [f32; 2],
    /// Upper corner `(a, b)`.
    pub max: [f32; 2],
}

impl GridBox {
    /// Fails unless both corners are finite and `min < max` on both axes.
    pub fn new(min: [f32; 2], max: [f32; 2]) -> Result<Self> {
        let ok =
            min.iter().chain(&max).all(|c| c.is_finite()) && min[0] < max[0] && min[1] < max[1];
        if !ok {
            return Err(Error::invalid(format!(
                "grid box {min:?}..{max:?} must be finite with min < max"
            )));
        }
        Ok(GridBox { min, max })
    }

    /// [−1, 1]², the TPS domain.
    pub fn unit() -> Self {
        GridBox {
            min: [-1.0, -1.0],
            max: [1.0, 1.0],
        }
    }
}

/// The result of [`splat_bilinear`].
#[derive(Debug, Clone)]
pub struct Splat {
    /// (B, C, H, W): `Σ_i w_i(pixel) · v_i`.
    pub sum: Tensor,
    /// (B, 1, H, W): `Σ_i w_i(pixel)`, the splatted bilinear weight (point density).
    pub weight: Tensor,
}

impl Splat {
    /// The weighted mean `sum / weight` where `weight ≥ min_weight`, 0 elsewhere, and that mask (B, 1, H, W) as
    /// 0/1 values. The gradient through `1 / weight` is bounded by `1 / min_weight`; for GT maps (no gradient)
    /// any small `min_weight` works, for trained inputs prefer `sum` and `weight` as two channels.
    pub fn mean(&self, min_weight: f64) -> Result<(Tensor, Tensor)> {
        if !min_weight.is_finite() || min_weight <= 0.0 {
            return Err(Error::invalid(format!(
                "splat mean: min_weight {min_weight} must be finite and positive"
            )));
        }
        let mask = self.weight.ge(min_weight)?.to_dtype(self.weight.dtype())?;
        let denom = self.weight.maximum(min_weight)?;
        let mean = self.sum.broadcast_div(&denom)?.broadcast_mul(&mask)?;
        Ok((mean, mask))
    }
}

fn check_grid(h: usize, w: usize) -> Result<()> {
    if h < 2 || w < 2 {
        return Err(Error::invalid(format!(
            "2-D grid {h} × {w}: need at least 2 × 2 pixels"
        )));
    }
    Ok(())
}

/// Continuous pixel coordinates (B, N, 2) `(column, row)` of plane points (B, N, 2), differentiable.
fn pixel_coords(points: &Tensor, area: &GridBox, h: usize, w: usize) -> Result<Tensor> {
    let sizes = [w, h];
    let axes: Vec<Tensor> = (0..2)
        .map(|k| {
            let s = (sizes[k] - 1) as f64 / f64::from(area.max[k] - area.min[k]);
            points
                .narrow(2, k, 1)?
                .affine(s, -f64::from(area.min[k]) * s)
        })
        .collect::<candle_core::Result<_>>()?;
    Ok(Tensor::cat(&axes, 2)?)
}

/// Per corner `(dx, dy)` in `0..4` (`dx = corner & 1`, `dy = corner >> 1`): its bilinear weight (B·N, 1).
fn corner_weights(frac: &Tensor) -> Result<[Tensor; 4]> {
    let (b, n, _) = frac.dims3()?;
    let one_minus = (1.0 - frac)?;
    let tx = [one_minus.narrow(2, 0, 1)?, frac.narrow(2, 0, 1)?];
    let ty = [one_minus.narrow(2, 1, 1)?, frac.narrow(2, 1, 1)?];
    let w = |c: usize| -> Result<Tensor> { Ok((&tx[c & 1] * &ty[c >> 1])?.reshape((b * n, 1))?) };
    Ok([w(0)?, w(1)?, w(2)?, w(3)?])
}

fn host_coords(pix: &Tensor, what: &str) -> Result<Vec<f64>> {
    let host: Vec<f64> = pix.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    if host.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(format!("{what}: non-finite point")));
    }
    Ok(host)
}

/// Bilinear splat of `values` (B, N, C) at plane `points` (B, N, 2) onto an H × W grid over `area`: every point
/// adds `w·v` to its four neighbouring pixels with the bilinear weights `w` of its position. Corners outside the
/// grid are dropped (a point outside the box contributes only to the pixels it is next to, or nothing).
/// Differentiable with respect to the values and the points.
pub fn splat_bilinear(
    points: &Tensor,
    values: &Tensor,
    area: &GridBox,
    h: usize,
    w: usize,
) -> Result<Splat> {
    check_grid(h, w)?;
    let (b, n, two) = points.dims3()?;
    let (vb, vn, c) = values.dims3()?;
    if two != 2 || vb != b || vn != n {
        return Err(Error::invalid(format!(
            "splat: points {:?} and values {:?} must be (B, N, 2) and (B, N, C)",
            points.dims(),
            values.dims()
        )));
    }
    let (dev, dt) = (values.device(), values.dtype());
    let pix = pixel_coords(&points.to_dtype(dt)?, area, h, w)?;
    let host = host_coords(&pix, "splat")?;
    let lo: Vec<f64> = host.iter().map(|v| v.floor()).collect();
    let weights =
        corner_weights(&(&pix - Tensor::from_vec(lo.clone(), (b, n, 2), dev)?.to_dtype(dt)?)?)?;
    // (B, N, C) -> (B·N, C)
    let rows = values.reshape((b * n, c))?;
    let mut sum = Tensor::zeros((b * h * w, c), dt, dev)?;
    let mut weight = Tensor::zeros((b * h * w, 1), dt, dev)?;
    for (corner, wgt) in weights.iter().enumerate() {
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        for r in 0..b * n {
            let x = lo[2 * r] + (corner & 1) as f64;
            let y = lo[2 * r + 1] + (corner >> 1) as f64;
            if (0.0..w as f64).contains(&x) && (0.0..h as f64).contains(&y) {
                src.push(r as u32);
                dst.push(((r / n * h + y as usize) * w + x as usize) as u32);
            }
        }
        if src.is_empty() {
            continue;
        }
        let k = src.len();
        let src = Tensor::from_vec(src, k, dev)?;
        let dst = Tensor::from_vec(dst, k, dev)?;
        let wsel = wgt.index_select(&src, 0)?;
        let contrib = rows.index_select(&src, 0)?.broadcast_mul(&wsel)?;
        sum = sum.index_add(&dst, &contrib, 0)?;
        weight = weight.index_add(&dst, &wsel, 0)?;
    }
    // (B·H·W, C) -> (B, H, W, C) -> (B, C, H, W)
    let to_image = |t: Tensor, ch: usize| -> Result<Tensor> {
        Ok(t.reshape((b, h, w, ch))?
            .permute((0, 3, 1, 2))?
            .contiguous()?)
    };
    Ok(Splat {
        sum: to_image(sum, c)?,
        weight: to_image(weight, 1)?,
    })
}

/// Bilinear read-out of `map` (B, C, H, W) over `area` at plane `points` (B, M, 2) → (B, M, C), with points
/// outside the box clamped to its border (zero gradient with respect to a clamped coordinate, as torch's
/// `padding_mode = border`). Differentiable with respect to the map and the points.
pub fn bilinear_sample(map: &Tensor, points: &Tensor, area: &GridBox) -> Result<Tensor> {
    let (b, c, h, w) = map.dims4()?;
    check_grid(h, w)?;
    let (pb, m, two) = points.dims3()?;
    if pb != b || two != 2 {
        return Err(Error::invalid(format!(
            "bilinear_sample: points {:?} do not fit map {:?}",
            points.dims(),
            map.dims()
        )));
    }
    let (dev, dt) = (map.device(), map.dtype());
    let maxes =
        Tensor::from_vec(vec![(w - 1) as f64, (h - 1) as f64], (1, 1, 2), dev)?.to_dtype(dt)?;
    let pix = pixel_coords(&points.to_dtype(dt)?, area, h, w)?
        .maximum(0.0)?
        .broadcast_minimum(&maxes)?;
    let host = host_coords(&pix, "bilinear_sample")?;
    // lower corner kept ≤ size − 2 so that corner + 1 is in range
    let lo: Vec<f64> = host
        .iter()
        .enumerate()
        .map(|(i, v)| v.floor().min(if i % 2 == 0 { w - 2 } else { h - 2 } as f64))
        .collect();
    let weights =
        corner_weights(&(&pix - Tensor::from_vec(lo.clone(), (b, m, 2), dev)?.to_dtype(dt)?)?)?;
    // (B, C, H, W) -> (B·H·W, C)
    let rows = map.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
    let mut out: Option<Tensor> = None;
    for (corner, wgt) in weights.iter().enumerate() {
        let ids: Vec<u32> = (0..b * m)
            .map(|r| {
                let x = lo[2 * r] as usize + (corner & 1);
                let y = lo[2 * r + 1] as usize + (corner >> 1);
                ((r / m * h + y) * w + x) as u32
            })
            .collect();
        let ids = Tensor::from_vec(ids, b * m, dev)?;
        let term = rows.index_select(&ids, 0)?.broadcast_mul(wgt)?;
        out = Some(match out {
            None => term,
            Some(o) => (o + term)?,
        });
    }
    let out = out.ok_or_else(|| Error::invalid("bilinear_sample: no corners"))?;
    // (B·M, C) -> (B, M, C)
    Ok(out.reshape((b, m, c))?)
}

/// The Sobel kernels as a (2, 1, 3, 3) conv weight: channel 0 = `∂/∂column` (x), channel 1 = `∂/∂row` (y).
fn sobel_kernels(dt: DType, dev: &Device) -> Result<Tensor> {
    let kx = [-1.0, 0.0, 1.0, -2.0, 0.0, 2.0, -1.0, 0.0, 1.0];
    let ky = [-1.0, -2.0, -1.0, 0.0, 0.0, 0.0, 1.0, 2.0, 1.0];
    let k: Vec<f64> = kx.iter().chain(&ky).copied().collect();
    Ok(Tensor::from_vec(k, (2, 1, 3, 3), dev)?.to_dtype(dt)?)
}

fn check_map(map: &Tensor, what: &str) -> Result<(usize, usize, usize)> {
    let (b, c, h, w) = map.dims4()?;
    if c != 1 || h < 3 || w < 3 {
        return Err(Error::invalid(format!(
            "{what}: expected a (B, 1, H ≥ 3, W ≥ 3) map, got {:?}",
            map.dims()
        )));
    }
    Ok((b, h, w))
}

/// Sobel responses of `map` (B, 1, H, W) without padding: `(G_x, G_y)`, each (B, 1, H − 2, W − 2), where
/// `G_x[i, j] = Σ K_x[di, dj] · map[i + di, j + dj]` with `K_x = [[−1, 0, 1], [−2, 0, 2], [−1, 0, 1]]` (positive
/// where the map grows with the column) and `K_y = K_xᵀ` (grows with the row). One candle `conv2d`.
pub fn sobel(map: &Tensor) -> Result<(Tensor, Tensor)> {
    check_map(map, "sobel")?;
    // no padding: zero padding would add fake edges at the border (docs/gaptdar.md, "Depth reconstruction")
    let g = map.conv2d(&sobel_kernels(map.dtype(), map.device())?, 0, 1, 1, 1)?;
    Ok((g.narrow(1, 0, 1)?, g.narrow(1, 1, 1)?))
}

/// `Σ mask·x / Σ mask` (mean over all entries without a mask; 0 when the mask is empty).
fn masked_mean(x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    match mask {
        None => Ok(x.mean_all()?),
        Some(m) => {
            let m = m.to_dtype(x.dtype())?;
            let count: f64 = m.to_dtype(DType::F64)?.sum_all()?.to_scalar()?;
            Ok(((x * m)?.sum_all()? / count.max(1.0))?)
        }
    }
}

fn check_same(pred: &Tensor, gt: &Tensor, mask: Option<&Tensor>, what: &str) -> Result<()> {
    if pred.dims() != gt.dims()
        || mask.is_some_and(|m| m.dims() != pred.dims())
        || pred.elem_count() == 0
    {
        return Err(Error::invalid(format!(
            "{what}: prediction {:?}, target {:?} and mask {:?} must share one non-empty shape",
            pred.dims(),
            gt.dims(),
            mask.map(|m| m.dims().to_vec())
        )));
    }
    Ok(())
}

/// `L_c` (eq. 5): `(1/N) Σ ln(|d̂_i − d̃_i| + 1)` over the valid entries (`mask` = 1; all without a mask). Any
/// shape: per-point depths after read-out, or depth maps.
pub fn depth_log_l1(pred: &Tensor, gt: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    check_same(pred, gt, mask, "depth_log_l1")?;
    let term = ((pred - gt.to_dtype(pred.dtype())?)?.abs()? + 1.0)?.log()?;
    masked_mean(&term, mask)
}

/// `L_g` (eq. 6): with the absolute depth-error map `ξ = |d̂ − d̃|` (B, 1, H, W),
/// `(1/N) Σ_i [ln(|Sobel_x ξ|_i + 1) + ln(|Sobel_y ξ|_i + 1)]` over the pixels `i` of the valid Sobel output
/// (H − 2, W − 2) whose whole 3 × 3 neighbourhood is valid in `mask` (B, 1, H, W) (all pixels without a mask).
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use gaptdar::nn::grid2d::sobel_gradient_loss;
/// let dev = Device::Cpu;
/// // the error grows by 1 per column: Sobel_x = 8 everywhere, Sobel_y = 0
/// let pred = Tensor::arange(0f32, 4.0, &dev).unwrap().reshape((1, 1, 1, 4)).unwrap().repeat((1, 1, 4, 1)).unwrap();
/// let gt = Tensor::zeros((1, 1, 4, 4), DType::F32, &dev).unwrap();
/// let loss = sobel_gradient_loss(&pred, &gt, None).unwrap().to_scalar::<f32>().unwrap();
/// assert!((loss - 9f32.ln()).abs() < 1e-6);
/// ```
pub fn sobel_gradient_loss(pred: &Tensor, gt: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    check_same(pred, gt, mask, "sobel_gradient_loss")?;
    check_map(pred, "sobel_gradient_loss")?;
    let err = (pred - gt.to_dtype(pred.dtype())?)?.abs()?;
    let (gx, gy) = sobel(&err)?;
    // |Sobel|: eq. (6)'s ln(◇ξ + 1) is undefined for responses below −1 (docs/gaptdar.md, "Depth reconstruction")
    let term = ((gx.abs()? + 1.0)?.log()? + (gy.abs()? + 1.0)?.log()?)?;
    let valid = match mask {
        None => None,
        Some(m) => {
            let m = m.to_dtype(pred.dtype())?;
            let ones = Tensor::ones((1, 1, 3, 3), pred.dtype(), pred.device())?;
            // a 3 × 3 window sum of 9 ⇔ every neighbour valid
            Some(
                m.conv2d(&ones, 0, 1, 1, 1)?
                    .ge(8.5)?
                    .to_dtype(pred.dtype())?,
            )
        }
    };
    masked_mean(&term, valid.as_ref())
}
