//! Projection planes (GaPT-DAR §4.2): a plane given by its normal `u` and pivot `q`, a signed in-plane basis,
//! the 3D → (a, b, d) projection and its inverse and the two ablation planes (SVD, xOz); the differentiable batched
//! version of the projection for training is GaPT-DAR's `models::gaptdar::planes::BatchPlanes`.
//!
//! Coordinates of a point `p`: `a = (p − q)·e1`, `b = (p − q)·e2` in the plane and the signed height
//! `d = (p − q)·u`, where `e1` is the common direction `e = [1, 0, 0]` projected onto the plane and normalised and
//! `e2 = u × e1`; `(e1, e2, u)` is a right-handed orthonormal frame. Why this replaces eq. (1)–(2) as printed:
//! `docs/gaptdar.md`, "Projection plane".
//!
//! ```
//! use gaptdar::geom::plane::Plane;
//! let plane = Plane::new([0.0, 1.0, 0.0], [1.0, 0.0, 0.0]).unwrap();
//! let abd = plane.project(&[[2.0, 0.5, 3.0]]);
//! // e1 = x, e2 = y × x = −z, d = height along y
//! assert_eq!(abd, vec![[1.0, -3.0, 0.5]]);
//! assert_eq!(plane.unproject(&abd), vec![[2.0, 0.5, 3.0]]);
//! ```

use nalgebra::DMatrix;

use super::knn::check_points;
use crate::{Error, Result};

/// The common in-plane reference direction `e` of both streams (the paper's `e = [1, 0, 0]`).
pub const REFERENCE_DIRECTION: [f64; 3] = [1.0, 0.0, 0.0];
/// The reference used instead of [`REFERENCE_DIRECTION`] when the normal is (nearly) parallel to it: world z,
/// which is orthogonal to x, so the fallback is exact at `u = ±x` (see `docs/gaptdar.md`, "Projection plane").
pub const FALLBACK_REFERENCE: [f64; 3] = [0.0, 0.0, 1.0];
/// `‖e − (e·u)u‖` below which `u` counts as parallel to `e` (the normal within 0.06° of ±x).
pub const PARALLEL_TOLERANCE: f64 = 1e-3;

fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn to_f64(p: [f32; 3]) -> [f64; 3] {
    p.map(f64::from)
}

/// `n` normalised in f64 (an f32 unit vector is unit only to ~1e-7, which near the fallback threshold would tilt
/// `e1` off the plane by ~1e-7 / ‖e′‖).
fn unit(n: [f64; 3]) -> [f64; 3] {
    let len = dot3(n, n).sqrt();
    n.map(|c| c / len)
}

/// The reference direction for normal `u` (unit): [`REFERENCE_DIRECTION`], or [`FALLBACK_REFERENCE`] when `u` is
/// within [`PARALLEL_TOLERANCE`] of being parallel to it.
pub fn reference_for(u: [f64; 3]) -> [f64; 3] {
    let e = REFERENCE_DIRECTION;
    let eu = dot3(e, u);
    let residual = (1.0 - eu * eu).max(0.0).sqrt();
    if residual < PARALLEL_TOLERANCE {
        FALLBACK_REFERENCE
    } else {
        e
    }
}

/// The signed in-plane basis `(e1, e2)` of the plane with normal `u` (normalised here, must be non-zero):
/// `e1 = normalise(e − (e·u)u)` for the reference `e` of [`reference_for`], `e2 = u × e1`.
pub fn in_plane_basis(u: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let u = unit(u);
    let e = reference_for(u);
    let eu = dot3(e, u);
    let ep = [e[0] - eu * u[0], e[1] - eu * u[1], e[2] - eu * u[2]];
    let len = dot3(ep, ep).sqrt();
    let e1 = ep.map(|c| c / len);
    (e1, cross3(u, e1))
}

/// A projection plane: unit normal `u` and pivot `q` (the plane passes through `q`; `q` is the origin of the
/// in-plane coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    normal: [f32; 3],
    pivot: [f32; 3],
}

impl Plane {
    /// A plane through `pivot` with normal `normal` (normalised here; its sign is kept). Fails on a zero or
    /// non-finite normal or a non-finite pivot.
    pub fn new(normal: [f32; 3], pivot: [f32; 3]) -> Result<Self> {
        let n = to_f64(normal);
        let len = dot3(n, n).sqrt();
        if !len.is_finite() || len < 1e-12 {
            return Err(Error::invalid(format!(
                "plane normal {normal:?} is zero or not finite"
            )));
        }
        if !pivot.iter().all(|c| c.is_finite()) {
            return Err(Error::invalid(format!(
                "plane pivot {pivot:?} is not finite"
            )));
        }
        Ok(Plane {
            normal: n.map(|c| (c / len) as f32),
            pivot,
        })
    }

    /// The unit normal `u`.
    pub fn normal(&self) -> [f32; 3] {
        self.normal
    }

    /// The pivot `q`.
    pub fn pivot(&self) -> [f32; 3] {
        self.pivot
    }

    /// `[e1, e2, u]`: the signed in-plane basis and the normal, a right-handed orthonormal frame.
    pub fn basis(&self) -> [[f32; 3]; 3] {
        let u = unit(to_f64(self.normal));
        let (e1, e2) = in_plane_basis(u);
        [e1, e2, u].map(|v| v.map(|c| c as f32))
    }

    /// `(a, b, d)` per point: in-plane coordinates along `e1`, `e2` and the signed height along `u`, all relative
    /// to the pivot.
    pub fn project(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let u = unit(to_f64(self.normal));
        let (e1, e2) = in_plane_basis(u);
        let q = to_f64(self.pivot);
        points
            .iter()
            .map(|p| {
                let r = [
                    f64::from(p[0]) - q[0],
                    f64::from(p[1]) - q[1],
                    f64::from(p[2]) - q[2],
                ];
                [dot3(r, e1) as f32, dot3(r, e2) as f32, dot3(r, u) as f32]
            })
            .collect()
    }

    /// The inverse of [`Plane::project`]: `q + a·e1 + b·e2 + d·u`.
    pub fn unproject(&self, coords: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let u = unit(to_f64(self.normal));
        let (e1, e2) = in_plane_basis(u);
        let q = to_f64(self.pivot);
        coords
            .iter()
            .map(|c| {
                let (a, b, d) = (f64::from(c[0]), f64::from(c[1]), f64::from(c[2]));
                [0, 1, 2].map(|k| (q[k] + a * e1[k] + b * e2[k] + d * u[k]) as f32)
            })
            .collect()
    }

    /// The SVD ablation plane (Table 2, "SVD-based"): normal = the right singular vector of the centred points
    /// with the smallest singular value (the direction of least spread), pivot = the centroid. The normal is
    /// oriented to world up (`u_y ≥ 0`, see [`orient_up`]). Fails on fewer than three or non-finite points.
    pub fn svd(points: &[[f32; 3]]) -> Result<Self> {
        check_points(points, "SVD plane")?;
        if points.len() < 3 {
            return Err(Error::invalid(format!(
                "SVD plane needs at least 3 points, got {}",
                points.len()
            )));
        }
        let c = centroid(points);
        // (N, 3) centred points
        let m = DMatrix::from_fn(points.len(), 3, |i, k| f64::from(points[i][k]) - c[k]);
        let svd = m.svd(false, true);
        let v_t = svd
            .v_t
            .ok_or_else(|| Error::invalid("SVD plane: no right singular vectors"))?;
        let smallest = svd.singular_values.imin();
        let row = v_t.row(smallest);
        let u = orient_up([row[0], row[1], row[2]]);
        Plane::new(u.map(|x| x as f32), c.map(|x| x as f32))
    }

    /// The xOz ablation plane (Table 2): normal = world Y, pivot = the centroid of `points`.
    pub fn xoz(points: &[[f32; 3]]) -> Result<Self> {
        check_points(points, "xOz plane")?;
        Plane::new([0.0, 1.0, 0.0], centroid(points).map(|x| x as f32))
    }

    /// The xOy plane through the centroid (normal = z): the table plane's equivalent for points in NOCS
    /// orientation (x left→right, y hem→collar, z back→front), where a garment at rest lies in xOy. The mesh
    /// stream of GaPT-DAR's xOz ablation (its pre-aligned queries keep the NOCS orientation).
    pub fn xoy(points: &[[f32; 3]]) -> Result<Self> {
        check_points(points, "xOy plane")?;
        Plane::new([0.0, 0.0, 1.0], centroid(points).map(|x| x as f32))
    }
}

/// The mean of `points` (non-empty) in f64.
pub(crate) fn centroid(points: &[[f32; 3]]) -> [f64; 3] {
    let mut s = [0f64; 3];
    for p in points {
        for k in 0..3 {
            s[k] += f64::from(p[k]);
        }
    }
    s.map(|c| c / points.len() as f64)
}

/// Flips `n` onto the upper hemisphere of the y-up world: `n_y > 0`, ties (`n_y = 0`) broken by `n_z > 0`, then
/// `n_x > 0`. A plane's projection does not depend on the normal's sign except for a mirror, so every normal the
/// crate produces (SVD, GT) is put on this hemisphere to make the supervision sign consistent.
pub fn orient_up(n: [f64; 3]) -> [f64; 3] {
    let key = [n[1], n[2], n[0]];
    let flip = key.iter().find(|c| **c != 0.0).is_some_and(|c| *c < 0.0);
    if flip {
        n.map(|c| -c)
    } else {
        n
    }
}
