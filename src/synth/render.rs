//! Depth cameras and a triangle rasteriser.
//!
//! Cameras follow OpenCV conventions (x right, y down, z forward). The rasteriser loops over triangles with
//! bounding boxes and edge functions, samples pixel centres, and keeps per pixel the nearest depth with the
//! triangle id and perspective-correct barycentrics (screen-space weights divided by depth, renormalised).
//! No acceleration structure is needed and nothing is rebuilt when the mesh deforms.

use crate::geom;

/// Pinhole intrinsics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Image width (px).
    pub width: usize,
    /// Image height (px).
    pub height: usize,
    /// Focal lengths (px).
    pub fx: f32,
    /// Vertical focal length (px).
    pub fy: f32,
    /// Principal point (px).
    pub cx: f32,
    /// Principal point's y (px).
    pub cy: f32,
}

impl Intrinsics {
    /// Square pixels, principal point at the centre, horizontal field of view `hfov_deg`.
    pub fn from_hfov(width: usize, height: usize, hfov_deg: f32) -> Self {
        let fx = width as f32 / (2.0 * (hfov_deg.to_radians() / 2.0).tan());
        Self {
            width,
            height,
            fx,
            fy: fx,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
        }
    }
}

/// A camera: intrinsics and the world→camera rigid transform `p_c = R (p_w − eye)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Intrinsics.
    pub intr: Intrinsics,
    /// Rows of R: the camera's x (right), y (down) and z (forward) axes in world coordinates.
    pub rot: [[f32; 3]; 3],
    /// Camera centre in world coordinates.
    pub eye: [f32; 3],
}

impl Camera {
    /// A camera at `eye` looking at `target`, with world +y up in the image.
    pub fn look_at(intr: Intrinsics, eye: [f32; 3], target: [f32; 3]) -> Self {
        let f = normalize(geom::sub(target, eye));
        let world_up = [0.0, 1.0, 0.0];
        let mut right = geom::cross(f, world_up);
        if geom::norm(right) < 1e-6 {
            right = [1.0, 0.0, 0.0];
        }
        let right = normalize(right);
        let down = geom::cross(f, right);
        Self {
            intr,
            rot: [right, down, f],
            eye,
        }
    }

    /// World point → camera coordinates.
    pub fn to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let d = geom::sub(p, self.eye);
        [
            geom::dot(self.rot[0], d),
            geom::dot(self.rot[1], d),
            geom::dot(self.rot[2], d),
        ]
    }

    /// Camera coordinates → world point.
    pub fn to_world(&self, c: [f32; 3]) -> [f32; 3] {
        let r = self.rot;
        [0, 1, 2].map(|k| self.eye[k] + r[0][k] * c[0] + r[1][k] * c[1] + r[2][k] * c[2])
    }

    /// Projects camera coordinates to pixel coordinates `(u, v)` (pixel centres at `.5`).
    pub fn project(&self, c: [f32; 3]) -> [f32; 2] {
        [
            self.intr.fx * c[0] / c[2] + self.intr.cx,
            self.intr.fy * c[1] / c[2] + self.intr.cy,
        ]
    }
}

fn normalize(a: [f32; 3]) -> [f32; 3] {
    geom::scale(a, 1.0 / geom::norm(a).max(1e-12))
}

/// Per-pixel result of rasterisation.
#[derive(Debug, Clone)]
pub struct GBuffer {
    /// Width (px).
    pub width: usize,
    /// Height (px).
    pub height: usize,
    /// Camera-space depth of the nearest surface (`f32::INFINITY` where empty).
    pub depth: Vec<f32>,
    /// Triangle id of the nearest surface (`u32::MAX` where empty).
    pub tri: Vec<u32>,
    /// Perspective-correct barycentric weights of the hit in its triangle.
    pub bary: Vec<[f32; 3]>,
}

/// Nearest depth allowed in front of a camera (m); triangles with a vertex closer than this are skipped.
pub const NEAR: f32 = 0.05;

/// Splats `points` as 2×2-pixel dots with a z-buffer into the camera-sized cell of `img` whose top-left corner
/// is `(ox, oy)`; used by the generator's previews and by the crate's picture module (`viz`).
pub fn splat_points(
    img: &mut image::RgbImage,
    (ox, oy): (u32, u32),
    cam: &Camera,
    points: &[[f32; 3]],
    colors: &[[u8; 3]],
) {
    let (w, h) = (cam.intr.width, cam.intr.height);
    let mut zbuf = vec![f32::INFINITY; w * h];
    for (p, col) in points.iter().zip(colors) {
        if !p.iter().all(|x| x.is_finite()) {
            continue;
        }
        let c = cam.to_camera(*p);
        if c[2] < NEAR {
            continue;
        }
        let uv = cam.project(c);
        let (u0, v0) = (uv[0].floor() as i64, uv[1].floor() as i64);
        for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (u, v) = (u0 + du, v0 + dv);
            if u < 0 || v < 0 || u >= w as i64 || v >= h as i64 {
                continue;
            }
            let k = v as usize * w + u as usize;
            let (x, y) = (ox + u as u32, oy + v as u32);
            if c[2] < zbuf[k] && x < img.width() && y < img.height() {
                zbuf[k] = c[2];
                img.put_pixel(x, y, image::Rgb(*col));
            }
        }
    }
}

/// Rasterises `faces` over `verts` into a G-buffer for `cam`.
pub fn rasterize(cam: &Camera, verts: &[[f32; 3]], faces: &[[u32; 3]]) -> GBuffer {
    let (w, h) = (cam.intr.width, cam.intr.height);
    let mut g = GBuffer {
        width: w,
        height: h,
        depth: vec![f32::INFINITY; w * h],
        tri: vec![u32::MAX; w * h],
        bary: vec![[0.0; 3]; w * h],
    };
    let cv: Vec<[f32; 3]> = verts.iter().map(|&p| cam.to_camera(p)).collect();
    for (ti, f) in faces.iter().enumerate() {
        let c = f.map(|i| cv[i as usize]);
        if c.iter().any(|p| p[2] < NEAR) {
            continue;
        }
        let s = c.map(|p| cam.project(p));
        let area = edge(s[0], s[1], s[2]);
        if area.abs() < 1e-12 {
            continue;
        }
        let minx = s
            .iter()
            .map(|p| p[0])
            .fold(f32::MAX, f32::min)
            .floor()
            .max(0.0) as usize;
        let maxx =
            (s.iter().map(|p| p[0]).fold(f32::MIN, f32::max).ceil() as isize).min(w as isize - 1);
        let miny = s
            .iter()
            .map(|p| p[1])
            .fold(f32::MAX, f32::min)
            .floor()
            .max(0.0) as usize;
        let maxy =
            (s.iter().map(|p| p[1]).fold(f32::MIN, f32::max).ceil() as isize).min(h as isize - 1);
        if maxx < 0 || maxy < 0 {
            continue;
        }
        let inv_z = c.map(|p| 1.0 / p[2]);
        for py in miny..=maxy as usize {
            for px in minx..=maxx as usize {
                let q = [px as f32 + 0.5, py as f32 + 0.5];
                let l0 = edge(s[1], s[2], q) / area;
                let l1 = edge(s[2], s[0], q) / area;
                let l2 = 1.0 - l0 - l1;
                if l0 < 0.0 || l1 < 0.0 || l2 < 0.0 {
                    continue;
                }
                // Perspective-correct: 1/z is affine in screen space.
                let iz = l0 * inv_z[0] + l1 * inv_z[1] + l2 * inv_z[2];
                let z = 1.0 / iz;
                let k = py * w + px;
                if z < g.depth[k] {
                    g.depth[k] = z;
                    g.tri[k] = ti as u32;
                    g.bary[k] = [l0 * inv_z[0] * z, l1 * inv_z[1] * z, l2 * inv_z[2] * z];
                }
            }
        }
    }
    g
}

#[inline]
fn edge(a: [f32; 2], b: [f32; 2], p: [f32; 2]) -> f32 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}
