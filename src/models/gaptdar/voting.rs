//! Voting-based projection on tensors (GaPT-DAR §4.2): every point predicts `V_i ∈ R⁷` = a normal (3), its offset
//! to the pivot (3) and a heat logit (1); [`vote_plane`] aggregates them into one plane per batch element and
//! [`vote_losses`] supervises them with the targets of [`crate::geom::gt_plane`].
//!
//! Decisions (`docs/gaptdar.md`, "Voting"): the heat is a logit and its probability `σ(logit)` is thresholded at
//! [`HEAT_THRESHOLD`]; the heat loss is binary cross-entropy on the logits; a plane has no sign, so the normal
//! loss is the sign-invariant `1 − |cos|` and the aggregation aligns the per-point normals' signs before it
//! averages them (the sign convention [`crate::geom::plane::orient_up`] only where the basis needs one); the
//! offset loss is the per-point L1 norm of the offset error, averaged over points.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use gaptdar::models::gaptdar::voting::{vote_plane, VoteHeads};
//! let dev = Device::Cpu;
//! let points = Tensor::new(&[[[0f32, 0.0, 0.0], [1.0, 0.0, 0.0]]], &dev).unwrap();     // (B, N, 3)
//! let raw = Tensor::new(&[[[0f32, 1.0, 0.0, 0.5, 0.0, 0.0, 3.0],                          // (B, N, 7)
//!                          [0.0, 0.0, 1.0, -0.5, 0.0, 0.0, -3.0]]], &dev).unwrap();
//! let (normals, pivots) = vote_plane(&points, &VoteHeads::from_raw(&raw).unwrap()).unwrap();
//! // only point 0 is confident: its normal, and its position + offset as the pivot
//! assert_eq!(normals.to_vec2::<f32>().unwrap(), [[0.0, 1.0, 0.0]]);
//! assert_eq!(pivots.to_vec2::<f32>().unwrap(), [[0.5, 0.0, 0.0]]);
//! ```

use candle_core::{DType, Device, Tensor};

use super::planes::normalize_rows;
use crate::geom::gt_plane::heat_targets;
use crate::geom::plane::{orient_up, Plane};
use crate::nn::bins::rows;
use crate::{Error, Result};

/// Heat probability above which a point's normal enters the plane normal (the paper's 0.5).
pub const HEAT_THRESHOLD: f32 = 0.5;

/// The per-point voting heads, split from the network's (B, N, 7) output.
#[derive(Debug, Clone)]
pub struct VoteHeads {
    /// (B, N, 3) per-point normals, any length.
    pub normals: Tensor,
    /// (B, N, 3) per-point offsets to the pivot.
    pub offsets: Tensor,
    /// (B, N) heat logits; the heat is `sigmoid(logit)`.
    pub heat_logits: Tensor,
}

impl VoteHeads {
    /// Splits `raw` (B, N, 7) into normal (channels 0–2), offset (3–5) and heat logit (6).
    pub fn from_raw(raw: &Tensor) -> Result<Self> {
        let (_, _, c) = raw.dims3()?;
        if c != 7 {
            return Err(Error::invalid(format!(
                "voting heads need (B, N, 7), got {:?}",
                raw.dims()
            )));
        }
        Ok(VoteHeads {
            normals: raw.narrow(2, 0, 3)?,
            offsets: raw.narrow(2, 3, 3)?,
            heat_logits: raw.narrow(2, 6, 1)?.squeeze(2)?,
        })
    }

    fn check(&self, points: Option<&Tensor>) -> Result<(usize, usize)> {
        let (b, n, three) = self.normals.dims3()?;
        let ok = three == 3
            && self.offsets.dims() == [b, n, 3]
            && self.heat_logits.dims() == [b, n]
            && points.is_none_or(|p| p.dims() == [b, n, 3]);
        if !ok || n == 0 {
            return Err(Error::invalid(format!(
                "voting heads: normals {:?}, offsets {:?}, heat {:?}, points {:?} do not agree on (B, N ≥ 1)",
                self.normals.dims(),
                self.offsets.dims(),
                self.heat_logits.dims(),
                points.map(|p| p.dims().to_vec())
            )));
        }
        Ok((b, n))
    }
}

/// `(B, N, 3)` rows divided by their length, zero-safe.
fn unit_points(v: &Tensor) -> Result<Tensor> {
    let (b, n, _) = v.dims3()?;
    // (B, N, 3) -> (B·N, 3) -> (B, N, 3)
    Ok(normalize_rows(&v.reshape((b * n, 3))?)?.reshape((b, n, 3))?)
}

/// Aggregates the votes into one plane per batch element: returns unit normals (B, 3) and pivots (B, 3).
///
/// - normal: the normalised mean of the sign-aligned, normalised per-point normals of the points with heat > 0.5
///   (logit > 0); when no point passes, the heat-weighted mean of all of them. Each normal's sign is aligned with
///   the principal axis of the weighted normals (`Σ w n̂ n̂ᵀ`), so that normals voted with opposite signs (one
///   plane) reinforce instead of cancelling; the result goes on the upper hemisphere
///   ([`crate::geom::plane::orient_up`]);
/// - pivot: `p_k + o_k` of the point `k` with the highest heat (the first on ties).
///
/// Differentiable with respect to the normals, the offsets and the points, and to the heat in the fallback case;
/// the selection itself (mask, arg-max, signs) is a constant for the gradient.
pub fn vote_plane(points: &Tensor, heads: &VoteHeads) -> Result<(Tensor, Tensor)> {
    let (b, n) = heads.check(Some(points))?;
    let dev = points.device();
    let dt = heads.normals.dtype();
    let logits: Vec<Vec<f64>> = heads.heat_logits.to_dtype(DType::F64)?.to_vec2()?;
    let (mut mask, mut fallback, mut best) = (
        Vec::with_capacity(b * n),
        Vec::with_capacity(b * n),
        Vec::with_capacity(b),
    );
    for (bi, row) in logits.iter().enumerate() {
        if let Some(i) = row.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(format!(
                "vote_plane: heat logit ({bi}, {i}) is not finite"
            )));
        }
        // σ(x) > 0.5 ⇔ x > 0
        let confident: Vec<f64> = row.iter().map(|&x| f64::from(u8::from(x > 0.0))).collect();
        let none = confident.iter().all(|&m| m == 0.0);
        fallback.extend(std::iter::repeat_n(f64::from(u8::from(none)), n));
        mask.extend(confident);
        let mut k = 0;
        for (i, &x) in row.iter().enumerate() {
            if x > row[k] {
                k = i;
            }
        }
        best.push((bi * n + k) as u32);
    }
    let mask = Tensor::from_vec(mask, (b, n), dev)?.to_dtype(dt)?;
    let fallback = Tensor::from_vec(fallback, (b, n), dev)?.to_dtype(dt)?;
    // w = mask, or σ(logit) where no point passes
    let weights = (mask + (fallback * candle_nn::ops::sigmoid(&heads.heat_logits)?)?)?;
    let unit = unit_points(&heads.normals)?.contiguous()?;
    let signs = Tensor::from_vec(
        aligned_signs(
            &weights.to_dtype(DType::F64)?.to_vec2()?,
            &unit.to_dtype(DType::F64)?.to_vec3()?,
        ),
        (b, n),
        dev,
    )?
    .to_dtype(dt)?;
    // (B, 1, N) · (B, N, 3) -> (B, 1, 3) -> (B, 3)
    let summed = (weights * signs)?.unsqueeze(1)?.matmul(&unit)?.squeeze(1)?;
    let normals = normalize_rows(&summed)?;
    let up: Vec<f64> = normals
        .to_dtype(DType::F64)?
        .to_vec2::<f64>()?
        .iter()
        .map(|v| {
            let v = [v[0], v[1], v[2]];
            if orient_up(v) == v {
                1.0
            } else {
                -1.0
            }
        })
        .collect();
    let normals = normals.broadcast_mul(&Tensor::from_vec(up, (b, 1), dev)?.to_dtype(dt)?)?;
    // (B, N, 3) -> (B·N, 3), one row per batch element
    let best = Tensor::from_vec(best, b, dev)?;
    let votes = (points.to_dtype(dt)? + &heads.offsets)?.reshape((b * n, 3))?;
    let pivots = votes.index_select(&best, 0)?;
    Ok((normals, pivots))
}

/// Per point, the sign (±1) that aligns its unit normal with its batch element's principal axis of the weighted
/// normals (the eigenvector of `Σ w n̂ n̂ᵀ` with the largest eigenvalue); +1 where the dot product is zero.
fn aligned_signs(weights: &[Vec<f64>], unit: &[Vec<Vec<f64>>]) -> Vec<f64> {
    let mut out = Vec::new();
    for (w, rows) in weights.iter().zip(unit) {
        let mut m = nalgebra::Matrix3::<f64>::zeros();
        for (wi, r) in w.iter().zip(rows) {
            let v = nalgebra::Vector3::new(r[0], r[1], r[2]);
            m += v * v.transpose() * *wi;
        }
        let eig = nalgebra::SymmetricEigen::new(m);
        let k = eig.eigenvalues.imax();
        let axis = eig.eigenvectors.column(k);
        out.extend(rows.iter().map(|r| {
            let d = r[0] * axis[0] + r[1] * axis[1] + r[2] * axis[2];
            if d < 0.0 {
                -1.0
            } else {
                1.0
            }
        }));
    }
    out
}

/// Targets of the voting heads for one batch (from [`crate::geom::gt_plane`]).
#[derive(Debug, Clone)]
pub struct VoteTargets {
    /// (B, 3) unit GT normals.
    pub normals: Tensor,
    /// (B, N, 3) GT offsets `q − p_i`.
    pub offsets: Tensor,
    /// (B, N) GT heat in [0, 1].
    pub heat: Tensor,
}

/// The three voting loss terms (scalars), to be weighted by the caller.
#[derive(Debug, Clone)]
pub struct VoteLosses {
    /// `mean_i (1 − |cos(n_i, u)|)` over all points: a plane's normal has no sign.
    pub normal: Tensor,
    /// `mean_i ‖o_i − o*_i‖₁` over all points.
    pub offset: Tensor,
    /// `mean_i BCE(σ(logit_i), h*_i)`, computed stably from the logits.
    pub heat: Tensor,
}

/// The voting losses of `heads` against `targets` (see [`VoteLosses`]). Every point regresses the plane normal
/// (dense regression, as the paper's MLP), not only the confident ones.
pub fn vote_losses(heads: &VoteHeads, targets: &VoteTargets) -> Result<VoteLosses> {
    let (b, n) = heads.check(None)?;
    if targets.normals.dims() != [b, 3]
        || targets.offsets.dims() != [b, n, 3]
        || targets.heat.dims() != [b, n]
    {
        return Err(Error::invalid(format!(
            "voting targets: normals {:?}, offsets {:?}, heat {:?} do not fit heads (B = {b}, N = {n})",
            targets.normals.dims(),
            targets.offsets.dims(),
            targets.heat.dims()
        )));
    }
    let dt = heads.normals.dtype();
    let count = (b * n) as f64;
    // cos = n̂_i · u per point: (B, N, 3) · (B, 3, 1) -> (B, N, 1)
    let u = normalize_rows(&targets.normals.to_dtype(dt)?)?;
    let cos = unit_points(&heads.normals)?
        .contiguous()?
        .matmul(&u.unsqueeze(2)?)?;
    let normal = ((1.0 - cos.abs()?)?.sum_all()? / count)?;
    let offset = ((&heads.offsets - targets.offsets.to_dtype(dt)?)?
        .abs()?
        .sum_all()?
        / count)?;
    // BCE(σ(x), t) = max(x, 0) − x·t + ln(1 + e^(−|x|)); BCE rather than MSE: docs/gaptdar.md, "Voting"
    let x = &heads.heat_logits;
    let t = targets.heat.to_dtype(dt)?;
    let bce = ((x.relu()? - (x * t)?)? + ((x.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
    let heat = (bce.sum_all()? / count)?;
    Ok(VoteLosses {
        normal,
        offset,
        heat,
    })
}

/// Voting targets of `points` (B·k rows) for the per-element planes.
pub fn vote_targets(
    planes: &[Plane],
    points: &[[f32; 3]],
    k: usize,
    sigma: f32,
    dev: &Device,
) -> Result<VoteTargets> {
    let b = planes.len();
    let mut offsets = Vec::with_capacity(b * k);
    let mut heat = Vec::with_capacity(b * k);
    for (i, p) in planes.iter().enumerate() {
        let pts = &points[i * k..(i + 1) * k];
        let q = p.pivot();
        offsets.extend(pts.iter().map(|x| [q[0] - x[0], q[1] - x[1], q[2] - x[2]]));
        heat.extend(heat_targets(pts, q, sigma)?);
    }
    let normals: Vec<f32> = planes.iter().flat_map(|p| p.normal()).collect();
    Ok(VoteTargets {
        normals: Tensor::from_vec(normals, (b, 3), dev)?,
        offsets: rows(&offsets, b, dev)?,
        heat: Tensor::from_vec(heat, (b, k), dev)?,
    })
}
