//! From a depth image to the point cloud the models expect: pinhole back-projection with an optional mask and
//! camera pose, and the 16-bit millimetre encoding of depth PNGs.
//!
//! Conventions are OpenCV's, as the generator's cameras (`synth::render`): x right, y down, z forward; pixel
//! `(i, j)` (column, row) has its centre at `(i + ½, j + ½)`; depth is the camera-space z, in metres.
//!
//! ```
//! use gaptdar::geom::depth::{depth_to_points, Pinhole};
//! let k = Pinhole { fx: 100.0, fy: 100.0, cx: 1.0, cy: 1.0 };
//! // A 2×2 image, one pixel without a reading (0).
//! let pts = depth_to_points(&[1.0, 1.0, 0.0, 2.0], 2, 2, &k, None, None).unwrap();
//! assert_eq!(pts.len(), 3);
//! assert_eq!(pts[0], [-0.005, -0.005, 1.0]);
//! ```

use crate::{Error, Result};

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pinhole {
    /// Horizontal focal length.
    pub fx: f32,
    /// Vertical focal length.
    pub fy: f32,
    /// Principal point, x.
    pub cx: f32,
    /// Principal point, y.
    pub cy: f32,
}

/// Where the camera is: the rows of `rot` are its x (right), y (down) and z (forward) axes in world coordinates,
/// `eye` its centre (`p_camera = rot · (p_world − eye)`, as `synth::render::Camera`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraPose {
    /// Camera axes in world coordinates, one per row.
    pub rot: [[f32; 3]; 3],
    /// Camera centre in world coordinates.
    pub eye: [f32; 3],
}

impl CameraPose {
    /// Camera coordinates → world point.
    pub fn to_world(&self, c: [f32; 3]) -> [f32; 3] {
        let r = self.rot;
        [0, 1, 2].map(|k| self.eye[k] + r[0][k] * c[0] + r[1][k] * c[1] + r[2][k] * c[2])
    }
}

/// Depth in metres from a 16-bit depth image of `scale` metres per unit (0.001 for the usual millimetres); 0 (no
/// reading) becomes 0, which [`depth_to_points`] skips.
pub fn depth_from_u16(raw: &[u16], scale: f32) -> Vec<f32> {
    raw.iter().map(|&v| f32::from(v) * scale).collect()
}

/// The 3D point of every pixel with a reading (finite depth > 0) and, with `mask`, `mask[pixel]` true; in camera
/// coordinates, or in the world with `pose`. Row-major, the row order of the image.
pub fn depth_to_points(
    depth: &[f32],
    width: usize,
    height: usize,
    k: &Pinhole,
    mask: Option<&[bool]>,
    pose: Option<&CameraPose>,
) -> Result<Vec<[f32; 3]>> {
    Ok(depth_to_pixel_points(depth, width, height, k, mask, pose)?
        .into_iter()
        .map(|(_, p)| p)
        .collect())
}

/// [`depth_to_points`] with each point's pixel index (row-major), for reading the pixel's colour or labels from
/// images aligned with the depth.
pub fn depth_to_pixel_points(
    depth: &[f32],
    width: usize,
    height: usize,
    k: &Pinhole,
    mask: Option<&[bool]>,
    pose: Option<&CameraPose>,
) -> Result<Vec<(usize, [f32; 3])>> {
    if depth.len() != width * height {
        return Err(Error::invalid(format!(
            "depth image: {} values for {width}×{height} pixels",
            depth.len()
        )));
    }
    if let Some(m) = mask.filter(|m| m.len() != depth.len()) {
        return Err(Error::invalid(format!(
            "depth mask: {} values for {} pixels",
            m.len(),
            depth.len()
        )));
    }
    let sound = |f: f32| f.is_finite() && f > 0.0;
    if !(sound(k.fx) && sound(k.fy) && k.cx.is_finite() && k.cy.is_finite()) {
        return Err(Error::invalid(format!(
            "intrinsics {k:?}: focal lengths must be finite and > 0"
        )));
    }
    let mut out = Vec::new();
    for (p, &z) in depth.iter().enumerate() {
        if !sound(z) || mask.is_some_and(|m| !m[p]) {
            continue;
        }
        let (i, j) = ((p % width) as f32 + 0.5, (p / width) as f32 + 0.5);
        let c = [(i - k.cx) * z / k.fx, (j - k.cy) * z / k.fy, z];
        out.push((p, pose.map_or(c, |pose| pose.to_world(c))));
    }
    Ok(out)
}
