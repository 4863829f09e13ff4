//! Pictures and exports of tracking results: point splats coloured by NOCS, per-frame panels (partial input,
//! predicted complete garment, ground truth), labelled frame pictures ([`frame_picture`]: panel titles, the frame
//! key and its errors, a NOCS colour legend, a scale bar, one view per video fit to its ground truth), contact
//! sheets, and PLY point clouds.
//!
//! Text is drawn with [`ab_glyph`] and [`imageproc`] in DejaVu Sans, embedded in the crate ([`FONT_TTF`]), so
//! no system font is read and every picture is the same on every machine.

mod frame;
#[cfg(feature = "rerun")]
pub mod rerun;
mod text;

pub use frame::{
    cloud_panel, draw_nocs_legend, draw_scale_bar, frame_picture, labelled, FrameCaption, Panel,
    VideoView, HEADER_H, LEGEND_H, TITLE_H,
};
pub use text::{draw_label, font, label_width, FONT_TTF};

use crate::synth::render::{self, Camera, Intrinsics};
use crate::track::TrackedFrame;
use crate::{Error, Result};
use image::{Rgb, RgbImage};
use std::io::Write;
use std::path::Path;

/// Panel size in pixels.
pub const PANEL_W: u32 = 320;
/// Panel height in pixels.
pub const PANEL_H: u32 = 240;

/// NOCS in \[0,1\]³ as an RGB colour (clamped).
pub fn nocs_color(n: [f32; 3]) -> [u8; 3] {
    n.map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// The points whose three coordinates are finite.
fn finite_points(points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    points
        .iter()
        .copied()
        .filter(|p| p.iter().all(|x| x.is_finite()))
        .collect()
}

/// A camera 1.1 m from the centre of `points`, 55° down, looking at it (+Z side), for every panel of a video.
pub fn overview_camera(points: &[[f32; 3]]) -> Result<Camera> {
    let finite = finite_points(points);
    if finite.is_empty() {
        return Err(Error::invalid("no finite points to frame"));
    }
    let n = finite.len() as f32;
    let c = [0, 1, 2].map(|k| finite.iter().map(|p| p[k]).sum::<f32>() / n);
    let pitch = 55f32.to_radians();
    let eye = [c[0], c[1] + 1.1 * pitch.sin(), c[2] + 1.1 * pitch.cos()];
    Ok(Camera::look_at(
        Intrinsics::from_hfov(PANEL_W as usize, PANEL_H as usize, 55.0),
        eye,
        c,
    ))
}

/// Splats `points` (2×2 pixels, z-buffered) into the panel of `img` at horizontal offset `ox`.
pub fn splat(img: &mut RgbImage, ox: u32, cam: &Camera, points: &[[f32; 3]], colors: &[[u8; 3]]) {
    render::splat_points(img, (ox, 0), cam, points, colors);
}

/// One frame as three panels: the partial input coloured by its predicted NOCS, the predicted complete garment
/// (mesh query positions coloured by their NOCS), and the ground truth of the same queries.
pub fn frame_panels(frame: &TrackedFrame, cam: &Camera) -> RgbImage {
    let mut img = RgbImage::from_pixel(3 * PANEL_W, PANEL_H, Rgb([255, 255, 255]));
    let pred_cols: Vec<[u8; 3]> = frame
        .prediction
        .nocs
        .iter()
        .map(|&n| nocs_color(n))
        .collect();
    splat(&mut img, 0, cam, &frame.input.points, &pred_cols);
    let q_cols: Vec<[u8; 3]> = frame.mesh_nocs.iter().map(|&n| nocs_color(n)).collect();
    splat(
        &mut img,
        PANEL_W,
        cam,
        &frame.prediction.mesh_points,
        &q_cols,
    );
    splat(&mut img, 2 * PANEL_W, cam, &frame.gt_mesh_points, &q_cols);
    for x in [PANEL_W, 2 * PANEL_W] {
        for y in 0..PANEL_H {
            img.put_pixel(x, y, Rgb([180, 180, 180]));
        }
    }
    img
}

/// GaPT-DAR's plane view as one panel: observed points (grey), mesh queries before the TPS (light blue) and
/// after it (coloured by their NOCS), over [−1.1, 1.1]² of the normalised observed plane; in the top-left corner
/// a side view (world x right, y up) of the plane's normal (black) and, where given, the GT plane's (green).
pub fn plane_panel(
    view: &crate::contracts::PlaneView,
    mesh_nocs: &[[f32; 3]],
    gt_normal: Option<[f32; 3]>,
) -> RgbImage {
    let mut img = RgbImage::from_pixel(PANEL_W, PANEL_H, Rgb([255, 255, 255]));
    let side = PANEL_W.min(PANEL_H) as f32;
    let (cx, cy) = (PANEL_W as f32 / 2.0, PANEL_H as f32 / 2.0);
    let mut dot = |p: [f32; 2], c: [u8; 3]| {
        let x = cx + p[0] / 2.2 * side;
        let y = cy - p[1] / 2.2 * side;
        if x >= 0.0 && y >= 0.0 && (x as u32) < PANEL_W && (y as u32) < PANEL_H {
            img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    };
    for &p in &view.observed {
        dot(p, [150, 150, 150]);
    }
    for &p in &view.mesh_before {
        dot(p, [170, 200, 240]);
    }
    for (i, &p) in view.mesh_after.iter().enumerate() {
        dot(p, mesh_nocs.get(i).map_or([0, 0, 0], |&n| nocs_color(n)));
    }
    // the normals' gauge: a grey circle of radius 24 px centred at (30, 30), a line from its centre per normal
    let (gx, gy, r) = (30.0f32, 30.0f32, 24.0f32);
    for k in 0..96 {
        let a = k as f32 / 96.0 * std::f32::consts::TAU;
        img.put_pixel(
            (gx + r * a.cos()) as u32,
            (gy + r * a.sin()) as u32,
            Rgb([200, 200, 200]),
        );
    }
    let mut ray = |n: [f32; 3], c: [u8; 3]| {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-6);
        for k in 0..=(r as usize) {
            let t = k as f32 / len;
            let (x, y) = (gx + t * n[0], gy - t * n[1]);
            for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)] {
                img.put_pixel((x + dx) as u32, (y + dy) as u32, Rgb(c));
            }
        }
    };
    if let Some(g) = gt_normal {
        ray(g, [40, 170, 60]);
    }
    ray(view.normal, [0, 0, 0]);
    img
}

/// A reconstructed surface (GarmentNets' marching-cubes mesh, warped to task space) as one panel: rasterised,
/// coloured by each pixel's interpolated NOCS and shaded by the facing of its triangle (|n·v|), so both the shape
/// and the canonical coordinates show.
pub fn surface_panel(surface: &crate::contracts::Surface, cam: &Camera) -> RgbImage {
    let mut img = RgbImage::from_pixel(PANEL_W, PANEL_H, Rgb([255, 255, 255]));
    let m = surface;
    if m.faces.is_empty() || m.nocs.len() != m.verts.len() {
        return img;
    }
    let g = render::rasterize(cam, &m.verts, &m.faces);
    for (k, &t) in g.tri.iter().enumerate() {
        if t == u32::MAX {
            continue;
        }
        let f = m.faces[t as usize].map(|i| i as usize);
        let w = g.bary[k];
        let nocs = [0, 1, 2].map(|a| (0..3).map(|j| w[j] * surface.nocs[f[j]][a]).sum::<f32>());
        let [a, b, c] = f.map(|i| cam.to_camera(m.verts[i]));
        let n = crate::geom::cross(crate::geom::sub(b, a), crate::geom::sub(c, a));
        let hit = [0, 1, 2].map(|x| (0..3).map(|j| w[j] * [a, b, c][j][x]).sum::<f32>());
        let facing = (crate::geom::dot(n, hit).abs()
            / (crate::geom::norm(n) * crate::geom::norm(hit)).max(1e-12))
        .clamp(0.0, 1.0);
        let shade = 0.35 + 0.65 * facing;
        let col = nocs_color(nocs).map(|c| (f32::from(c) * shade) as u8);
        let (x, y) = ((k % g.width) as u32, (k / g.width) as u32);
        if x < PANEL_W && y < PANEL_H {
            img.put_pixel(x, y, Rgb(col));
        }
    }
    img
}

/// Appends `right` to the right of `left` (same height).
pub fn beside(left: &RgbImage, right: &RgbImage) -> RgbImage {
    let mut img = RgbImage::from_pixel(
        left.width() + right.width(),
        left.height().max(right.height()),
        Rgb([255, 255, 255]),
    );
    image::imageops::overlay(&mut img, left, 0, 0);
    image::imageops::overlay(&mut img, right, i64::from(left.width()), 0);
    img
}

/// Stacks images vertically (every image as wide as the first; at most `max_rows`, evenly spaced).
pub fn contact_sheet(images: &[RgbImage], max_rows: usize) -> Result<RgbImage> {
    let first = images
        .first()
        .ok_or_else(|| Error::invalid("contact sheet of no images"))?;
    let n = images.len();
    let picks = crate::synth::preview::evenly_spaced(n, max_rows);
    let rows = picks.len();
    let mut sheet = RgbImage::from_pixel(
        first.width(),
        first.height() * rows as u32,
        Rgb([255, 255, 255]),
    );
    for (r, &i) in picks.iter().enumerate() {
        image::imageops::replace(
            &mut sheet,
            &images[i],
            0,
            i64::from(first.height()) * r as i64,
        );
    }
    Ok(sheet)
}

/// Writes a PNG, naming the path in the error.
pub fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    img.save(path)
        .map_err(|e| Error::invalid(format!("writing {}: {e}", path.display())))
}

/// Writes an ASCII PLY point cloud with per-point colours.
pub fn write_ply_points(path: &Path, points: &[[f32; 3]], colors: &[[u8; 3]]) -> Result<()> {
    if points.len() != colors.len() {
        return Err(Error::invalid("PLY: points and colours differ in length"));
    }
    let io = |e| Error::io(path, e);
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    write!(
        f,
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    )
    .map_err(io)?;
    for (p, c) in points.iter().zip(colors) {
        writeln!(f, "{} {} {} {} {} {}", p[0], p[1], p[2], c[0], c[1], c[2]).map_err(io)?;
    }
    f.flush().map_err(io)
}
