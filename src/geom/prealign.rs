//! The self-adaptive pre-alignment of GaPT-DAR eq. (3): a uniform scale and a translation that move the rest-state
//! mesh NOCS points `P′_{k+1}` (the source) onto the refined PC NOCS prediction `P*_{k+1}` (the target) before the
//! projection, so that the TPS only has to model the remaining deformation.
//!
//! `P′_aff = s·P′ − (s·c′ − c*)`, i.e. `p ↦ s·(p − c′) + c*`, with `c′`, `c*` the bounding-box centres of the
//! source and target and `s` the aspect-ratio-preserving fit of the source's two largest bounding-box extents into
//! the target's: `s = min(E*₁ / E′₁, E*₂ / E′₂)` with extents sorted in decreasing order. Why these extents and
//! centres: `docs/gaptdar.md`, "Pre-alignment".
//!
//! ```
//! use gaptdar::geom::prealign::PreAlignment;
//! let source = [[0.0, 0.0, 0.0], [2.0, 1.0, 0.5]];      // extents 2, 1, 0.5
//! let target = [[10.0, 10.0, 10.0], [11.0, 11.0, 10.0]]; // extents 1, 1, 0
//! let fit = PreAlignment::fit(&source, &target).unwrap();
//! assert_eq!(fit.scale, 0.5);                            // min(1/2, 1/1)
//! assert_eq!(fit.apply(&[[1.0, 0.5, 0.25]]), vec![[10.5, 10.5, 10.0]]); // centre → centre
//! ```

use super::aabb;
use super::knn::check_points;
use crate::{Error, Result};

/// A fitted eq. (3) transform `p ↦ s·(p − c′) + c*`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreAlignment {
    /// The uniform scale `s`.
    pub scale: f32,
    /// `c′`: the source's bounding-box centre.
    pub source_centre: [f32; 3],
    /// `c*`: the target's bounding-box centre.
    pub target_centre: [f32; 3],
}

/// Bounding-box centre and the extents sorted in decreasing order.
fn centre_and_extents(points: &[[f32; 3]]) -> Result<([f32; 3], [f32; 3])> {
    let [lo, hi] = aabb(points).ok_or_else(|| Error::invalid("pre-alignment: empty point set"))?;
    let centre = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
    let mut ext = [0, 1, 2].map(|k| hi[k] - lo[k]);
    ext.sort_by(|a, b| b.total_cmp(a));
    Ok((centre, ext))
}

impl PreAlignment {
    /// Fits eq. (3) from the source (`P′_{k+1}`, the complete mesh NOCS) onto the target: any point set; GaPT-DAR
    /// passes the frame's observed task-space points, not the PC NOCS the paper's notation suggests
    /// (docs/gaptdar.md, "Pre-alignment"). Fails on empty or non-finite sets, or a source whose second-largest extent is zero (a line or a
    /// point has no aspect ratio). A target with a zero extent gives `s = 0` only if its footprint is degenerate.
    pub fn fit(source: &[[f32; 3]], target: &[[f32; 3]]) -> Result<Self> {
        check_points(source, "pre-alignment source")?;
        check_points(target, "pre-alignment target")?;
        let (source_centre, es) = centre_and_extents(source)?;
        let (target_centre, et) = centre_and_extents(target)?;
        if es[1] <= 0.0 {
            return Err(Error::invalid(format!(
                "pre-alignment: the source's footprint {es:?} is degenerate"
            )));
        }
        // the two largest extents, paired by size (docs/gaptdar.md, "Pre-alignment")
        let scale = (et[0] / es[0]).min(et[1] / es[1]);
        Ok(PreAlignment {
            scale,
            source_centre,
            target_centre,
        })
    }

    /// `s·(p − c′) + c*` for one point.
    pub fn apply_point(&self, p: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|k| self.scale * (p[k] - self.source_centre[k]) + self.target_centre[k])
    }

    /// `s·(p − c′) + c*` for every point.
    pub fn apply(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        points.iter().map(|&p| self.apply_point(p)).collect()
    }
}
