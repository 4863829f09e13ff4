//! GaPT-DAR's projection planes on tensors (§4.2): the differentiable batched version of
//! [`crate::geom::plane::Plane`] that the model projects with in training and tracking.

use candle_core::{DType, Device, Tensor};

use crate::contracts::PlaneTarget;
use crate::geom::plane::{reference_for, Plane};
use crate::nn::ops;
use crate::{Error, Result};

/// Projection planes for a batch as tensors, differentiable with respect to the normals, the pivots and the
/// projected points: the training-time version of [`Plane`]. Normals need not be unit; they are normalised here.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use gaptdar::models::gaptdar::planes::BatchPlanes;
/// let dev = Device::Cpu;
/// let planes = BatchPlanes::new(
///     &Tensor::new(&[[0f32, 2.0, 0.0]], &dev).unwrap(),   // (B, 3) normals
///     &Tensor::new(&[[1f32, 0.0, 0.0]], &dev).unwrap(),   // (B, 3) pivots
/// ).unwrap();
/// let abd = planes.project(&Tensor::new(&[[[2f32, 0.5, 3.0]]], &dev).unwrap()).unwrap();
/// assert_eq!(abd.to_vec3::<f32>().unwrap(), [[[1.0, -3.0, 0.5]]]);
/// ```
#[derive(Debug, Clone)]
pub struct BatchPlanes {
    /// (B, 3, 3): rows `e1`, `e2`, `u`.
    basis: Tensor,
    /// (B, 3).
    pivots: Tensor,
}

/// `(B, 3)` cross product along the last axis.
fn cross_rows(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let c = |t: &Tensor, k: usize| t.narrow(1, k, 1);
    let (a0, a1, a2) = (c(a, 0)?, c(a, 1)?, c(a, 2)?);
    let (b0, b1, b2) = (c(b, 0)?, c(b, 1)?, c(b, 2)?);
    let x = ((&a1 * &b2)? - (&a2 * &b1)?)?;
    let y = ((&a2 * &b0)? - (&a0 * &b2)?)?;
    let z = ((&a0 * &b1)? - (&a1 * &b0)?)?;
    Ok(Tensor::cat(&[&x, &y, &z], 1)?)
}

/// `(B, 3)` rows divided by their length (`√(‖v‖² + 1e-12)`, so a zero row gives zero, not NaN).
pub(crate) fn normalize_rows(v: &Tensor) -> Result<Tensor> {
    let len = (v.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    Ok(v.broadcast_div(&len)?)
}

impl BatchPlanes {
    /// `normals` (B, 3) and `pivots` (B, 3). The reference direction per plane ([`reference_for`]) is chosen from
    /// the normals' values and is a constant for the gradient.
    pub fn new(normals: &Tensor, pivots: &Tensor) -> Result<Self> {
        let (b, three) = normals.dims2()?;
        if three != 3 || pivots.dims() != [b, 3] {
            return Err(Error::invalid(format!(
                "BatchPlanes: normals {:?} and pivots {:?} must both be (B, 3)",
                normals.dims(),
                pivots.dims()
            )));
        }
        let host: Vec<Vec<f64>> = normals.to_dtype(DType::F64)?.to_vec2()?;
        let mut refs = Vec::with_capacity(b * 3);
        for (i, n) in host.iter().enumerate() {
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if !len.is_finite() || len < 1e-12 {
                return Err(Error::invalid(format!(
                    "BatchPlanes: normal {i} {n:?} is zero or not finite"
                )));
            }
            refs.extend(reference_for([n[0] / len, n[1] / len, n[2] / len]));
        }
        let e = Tensor::from_vec(refs, (b, 3), normals.device())?.to_dtype(normals.dtype())?;
        let u = normalize_rows(normals)?;
        // e′ = e − (e·u) u, e1 = e′ / ‖e′‖, e2 = u × e1
        let eu = (&e * &u)?.sum_keepdim(1)?;
        let e1 = normalize_rows(&(e - u.broadcast_mul(&eu)?)?)?;
        let e2 = cross_rows(&u, &e1)?;
        let basis = Tensor::stack(&[&e1, &e2, &u], 1)?;
        Ok(BatchPlanes {
            basis,
            pivots: pivots.to_dtype(normals.dtype())?,
        })
    }

    /// (B, 3, 3): rows `e1`, `e2`, `u` of each plane.
    pub fn basis(&self) -> &Tensor {
        &self.basis
    }

    /// (B, 3).
    pub fn pivots(&self) -> &Tensor {
        &self.pivots
    }

    fn check(&self, x: &Tensor, what: &str) -> Result<usize> {
        let (b, n, three) = x.dims3()?;
        if three != 3 || b != self.pivots.dim(0)? {
            return Err(Error::invalid(format!(
                "BatchPlanes::{what}: expected (B = {}, N, 3), got {:?}",
                self.pivots.dim(0)?,
                x.dims()
            )));
        }
        Ok(n)
    }

    /// Points (B, N, 3) → `(a, b, d)` (B, N, 3), as [`Plane::project`].
    pub fn project(&self, points: &Tensor) -> Result<Tensor> {
        let n = self.check(points, "project")?;
        let rel = (points - ops::expand_points(&self.pivots, n)?)?;
        // (B, N, 3) · (B, 3, 3)ᵀ: column k of the transpose is basis row k
        Ok(rel.matmul(&self.basis.transpose(1, 2)?.contiguous()?)?)
    }

    /// `(a, b, d)` (B, N, 3) → points (B, N, 3), as [`Plane::unproject`].
    pub fn unproject(&self, coords: &Tensor) -> Result<Tensor> {
        let n = self.check(coords, "unproject")?;
        Ok((coords.matmul(&self.basis)? + ops::expand_points(&self.pivots, n)?)?)
    }
}

/// Tensors of per-element planes (B of them).
pub fn planes_tensor(planes: &[Plane], dev: &Device) -> Result<BatchPlanes> {
    let b = planes.len();
    let normals: Vec<f32> = planes.iter().flat_map(|p| p.normal()).collect();
    let pivots: Vec<f32> = planes.iter().flat_map(|p| p.pivot()).collect();
    BatchPlanes::new(
        &Tensor::from_vec(normals, (b, 3), dev)?,
        &Tensor::from_vec(pivots, (b, 3), dev)?,
    )
}

/// The checked plane of a plain-numbers target.
pub fn plane_of(t: &PlaneTarget) -> Result<Plane> {
    Plane::new(t.normal, t.pivot)
}
