//! A point cloud's local frame on the table: its centroid and, optionally, a yaw about the vertical (+Y) axis that
//! puts the principal axis of its horizontal spread along +x. Used by the `tiny()` presets of GarmentNets and
//! GarmentTracking so that a network need not learn rotation equivariance about the table normal from scratch
//! (docs/models.md, "canonical yaw").

use candle_core::{Device, Tensor};

use crate::geom::rotate_y;
use crate::Result;

/// Where local coordinates sit in the world: `local = rotate_y(p − centroid, yaw)`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LocalFrame {
    /// The local origin in world coordinates (the cloud's centroid), metres.
    pub centroid: [f32; 3],
    /// Rotation about +Y, radians, applied after the shift (see [`rotate_y`]); 0 for none.
    pub yaw: f32,
}

impl LocalFrame {
    /// The identity frame (world coordinates).
    pub const WORLD: LocalFrame = LocalFrame {
        centroid: [0.0; 3],
        yaw: 0.0,
    };

    /// Fits a frame to `points`: the centroid if `centered` or `canonical_yaw`; the yaw if `canonical_yaw` — the
    /// principal axis of the (x, z) covariance along +x, its sign chosen so that the third moment along it is
    /// positive. Empty input gives the world frame.
    ///
    /// ```
    /// use gaptdar::geom::local_frame::LocalFrame;
    /// let pts = [[1.0, 0.0, 1.0], [2.0, 0.0, 2.0], [4.0, 0.0, 4.0]]; // a line along (1, 0, 1)
    /// let f = LocalFrame::fit(&pts, true, true);
    /// let local = f.to_local(&pts);
    /// assert!(local.iter().all(|p| p[2].abs() < 1e-5)); // on the local x axis
    /// let back = f.to_world(&local);
    /// assert!((back[2][0] - 4.0).abs() < 1e-5);
    /// ```
    pub fn fit(points: &[[f32; 3]], centered: bool, canonical_yaw: bool) -> LocalFrame {
        if points.is_empty() || !(centered || canonical_yaw) {
            return LocalFrame::WORLD;
        }
        let n = points.len() as f64;
        let mut c = [0f64; 3];
        for p in points {
            (0..3).for_each(|k| c[k] += f64::from(p[k]) / n);
        }
        let centroid = c.map(|v| v as f32);
        let mut yaw = 0.0;
        if canonical_yaw {
            let (mut sxx, mut szz, mut sxz) = (0f64, 0f64, 0f64);
            for p in points {
                let (x, z) = (f64::from(p[0]) - c[0], f64::from(p[2]) - c[2]);
                sxx += x * x;
                szz += z * z;
                sxz += x * z;
            }
            // Principal direction (cos φ, sin φ) in (x, z); rotate_y(·, φ) takes it to +x.
            let phi = 0.5 * (2.0 * sxz).atan2(sxx - szz);
            let (s, co) = phi.sin_cos();
            let third: f64 = points
                .iter()
                .map(|p| (co * (f64::from(p[0]) - c[0]) + s * (f64::from(p[2]) - c[2])).powi(3))
                .sum();
            yaw = (if third < 0.0 {
                phi + std::f64::consts::PI
            } else {
                phi
            }) as f32;
        }
        LocalFrame { centroid, yaw }
    }

    /// World → local.
    pub fn to_local(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let c = self.centroid;
        let shifted: Vec<[f32; 3]> = points
            .iter()
            .map(|p| [p[0] - c[0], p[1] - c[1], p[2] - c[2]])
            .collect();
        if self.yaw == 0.0 {
            shifted
        } else {
            rotate_y(&shifted, self.yaw)
        }
    }

    /// Local → world.
    pub fn to_world(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let c = self.centroid;
        let turned = if self.yaw == 0.0 {
            points.to_vec()
        } else {
            rotate_y(points, -self.yaw)
        };
        turned
            .iter()
            .map(|p| [p[0] + c[0], p[1] + c[1], p[2] + c[2]])
            .collect()
    }

    /// The 3×3 matrix `M` with `p · M = rotate_y(p, angle)` for row vectors (for turning tensors).
    pub fn rotation_rows(angle: f32) -> [[f32; 3]; 3] {
        let (s, c) = angle.sin_cos();
        [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]
    }
}

/// One frame per cloud: `pos` holds `b` clouds of equal size, each fitted as [`LocalFrame::fit`]; returns the points
/// in their clouds' frames and the frames.
pub fn fit_clouds(
    pos: &[[f32; 3]],
    b: usize,
    centered: bool,
    canonical_yaw: bool,
) -> (Vec<[f32; 3]>, Vec<LocalFrame>) {
    let n = pos.len() / b.max(1);
    let frames: Vec<LocalFrame> = pos
        .chunks(n.max(1))
        .take(b)
        .map(|c| LocalFrame::fit(c, centered, canonical_yaw))
        .collect();
    (to_local_clouds(pos, &frames), frames)
}

/// Rows of `frames.len()` equal-sized clouds, each taken into its own frame.
pub fn to_local_clouds(rows: &[[f32; 3]], frames: &[LocalFrame]) -> Vec<[f32; 3]> {
    let m = rows.len() / frames.len().max(1);
    rows.chunks(m.max(1))
        .zip(frames)
        .flat_map(|(c, f)| f.to_local(c))
        .collect()
}

/// One frame's yaw turn per batch element as a (B, 3, 3) tensor for row vectors (`v · M`, [`LocalFrame::rotation_rows`]):
/// world → local directions, or local → world with `to_world`. Directions only: the centroid is not applied.
pub fn turn_matrices(frames: &[LocalFrame], to_world: bool, dev: &Device) -> Result<Tensor> {
    let sign = if to_world { -1.0 } else { 1.0 };
    let m: Vec<f32> = frames
        .iter()
        .flat_map(|f| {
            LocalFrame::rotation_rows(sign * f.yaw)
                .into_iter()
                .flatten()
        })
        .collect();
    Ok(Tensor::from_vec(m, (frames.len(), 3, 3), dev)?)
}
