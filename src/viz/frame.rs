//! Labelled frame pictures: the video's fixed view, titled panels, the header, the NOCS legend, the scale bar.

use super::text::{draw_label, label_width};
use super::{nocs_color, plane_panel, splat, surface_panel, PANEL_H, PANEL_W};
use crate::metrics::FrameRecord;
use crate::synth::render::{self, Camera, Intrinsics};
use crate::track::TrackedFrame;
use crate::{Error, Result};
use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_rect_mut, draw_line_segment_mut};
use imageproc::rect::Rect;

/// Height (px) of the header band of a [`frame_picture`] (model, frame, key, errors).
pub const HEADER_H: u32 = 44;
/// Height (px) of the title band above each panel of a [`frame_picture`].
pub const TITLE_H: u32 = 20;
/// Height (px) of the legend band below the panels of a [`frame_picture`].
pub const LEGEND_H: u32 = 24;

const INK: [u8; 3] = [20, 20, 20];
const MUTED: [u8; 3] = [90, 90, 90];
const BAND: [u8; 3] = [242, 242, 242];
const RULE: [u8; 3] = [180, 180, 180];

/// The fixed view of one video: a camera shared by every 3D panel of every frame (and of every model tracking the
/// video, so their pictures compare side by side), framed on the video's ground truth, never on a prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VideoView {
    /// The camera: 55° down onto the centre of the ground truth's bounding box, as close as keeps every ground
    /// truth point inside a [`PANEL_W`]×[`PANEL_H`] panel with a 10-pixel margin.
    pub camera: Camera,
    /// Pixels per metre at the box's centre (the scale bar is measured there).
    pub px_per_m: f32,
}

impl VideoView {
    /// Fits the view to `gt_points` (e.g. every GT mesh vertex of every frame of the video; at most 20 000 of
    /// them, evenly strided, are checked to be inside the panel); non-finite points are ignored, and no finite
    /// point is an error.
    pub fn fit(gt_points: &[[f32; 3]]) -> Result<VideoView> {
        let finite = super::finite_points(gt_points);
        let [lo, hi] = crate::geom::aabb(&finite)
            .ok_or_else(|| Error::invalid("no finite ground-truth points to fit a view to"))?;
        let c = [0, 1, 2].map(|k| 0.5 * (lo[k] + hi[k]));
        let stride = finite.len().div_ceil(20_000);
        let checked: Vec<[f32; 3]> = finite.iter().step_by(stride).copied().collect();
        let intr = Intrinsics::from_hfov(PANEL_W as usize, PANEL_H as usize, 55.0);
        let pitch = 55f32.to_radians();
        let cam_at = |d: f32| {
            let eye = [c[0], c[1] + d * pitch.sin(), c[2] + d * pitch.cos()];
            Camera::look_at(intr, eye, c)
        };
        let margin = 10.0;
        let fits = |d: f32| {
            let cam = cam_at(d);
            checked.iter().all(|&p| {
                let q = cam.to_camera(p);
                let uv = cam.project(q);
                q[2] > render::NEAR
                    && uv[0] >= margin
                    && uv[0] <= PANEL_W as f32 - margin
                    && uv[1] >= margin
                    && uv[1] <= PANEL_H as f32 - margin
            })
        };
        // The nearest distance that fits (bisection; the points shrink towards the centre as the camera backs off).
        let (mut near, mut far) = (0.3f32, 0.3f32);
        while !fits(far) && far < 1e4 {
            (near, far) = (far, far * 2.0);
        }
        if near < far {
            for _ in 0..40 {
                let mid = 0.5 * (near + far);
                if fits(mid) {
                    far = mid;
                } else {
                    near = mid;
                }
            }
        }
        Ok(VideoView {
            camera: cam_at(far),
            px_per_m: intr.fx / far,
        })
    }

    /// The scale bar's length: 10 cm where that is 12 to ⅓·[`PANEL_W`] pixels long, else the nearest of 1, 2, 5,
    /// 20, 50, 100 cm that is; `(metres, pixels)`.
    pub fn scale_bar(&self) -> (f32, f32) {
        let max = PANEL_W as f32 / 3.0;
        let px = |m: f32| m * self.px_per_m;
        if (12.0..=max).contains(&px(0.1)) {
            return (0.1, px(0.1));
        }
        let lens = [0.01, 0.02, 0.05, 0.2, 0.5, 1.0];
        let m = if px(0.1) > max {
            lens.iter()
                .rev()
                .copied()
                .find(|&m| px(m) <= max)
                .unwrap_or(0.01)
        } else {
            lens.iter().copied().find(|&m| px(m) >= 12.0).unwrap_or(1.0)
        };
        (m, px(m))
    }
}

/// A [`PANEL_W`]×[`PANEL_H`] panel of `points` splatted with `colors` through `view`'s camera, with its scale bar
/// in the bottom-left corner.
pub fn cloud_panel(view: &VideoView, points: &[[f32; 3]], colors: &[[u8; 3]]) -> Result<RgbImage> {
    let mut img = RgbImage::from_pixel(PANEL_W, PANEL_H, Rgb([255, 255, 255]));
    splat(&mut img, 0, &view.camera, points, colors);
    draw_scale_bar(&mut img, view)?;
    Ok(img)
}

/// Draws `view`'s scale bar (a bar with end ticks and its length, e.g. "10 cm") in the bottom-left corner.
pub fn draw_scale_bar(img: &mut RgbImage, view: &VideoView) -> Result<()> {
    let (m, px) = view.scale_bar();
    let (x0, y) = (10.0f32, img.height() as f32 - 10.0);
    let x1 = x0 + px.round();
    for dy in [0.0, 1.0] {
        draw_line_segment_mut(img, (x0, y + dy), (x1, y + dy), Rgb(INK));
    }
    for x in [x0, x1] {
        draw_line_segment_mut(img, (x, y - 4.0), (x, y + 3.0), Rgb(INK));
    }
    let label = if m < 1.0 {
        format!("{:.0} cm", m * 100.0)
    } else {
        format!("{m:.0} m")
    };
    draw_label(
        img,
        (x0 as i32, y as i32 - 18),
        12.0,
        INK,
        &label,
        PANEL_W / 2,
    )
}

/// A panel of a [`frame_picture`] or of [`labelled`]: its title and its picture.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Drawn in the title band above the picture.
    pub title: String,
    /// The picture (usually [`PANEL_W`]×[`PANEL_H`]).
    pub image: RgbImage,
}

/// Panels side by side, each under its title, below a header of up to two lines and above the NOCS colour legend
/// (`legend`: whether to draw it). Every panel is as tall as the tallest; no panel is an error.
pub fn labelled(header: &[String], panels: &[Panel], legend: bool) -> Result<RgbImage> {
    if panels.is_empty() {
        return Err(Error::invalid("a labelled picture of no panels"));
    }
    let w: u32 = panels.iter().map(|p| p.image.width()).sum();
    let ph = panels.iter().map(|p| p.image.height()).max().unwrap_or(0);
    let legend_h = if legend { LEGEND_H } else { 0 };
    let mut img = RgbImage::from_pixel(w, HEADER_H + TITLE_H + ph + legend_h, Rgb([255, 255, 255]));
    draw_filled_rect_mut(&mut img, Rect::at(0, 0).of_size(w, HEADER_H), Rgb(BAND));
    for (i, line) in header.iter().take(2).enumerate() {
        let (px, col) = if i == 0 { (16.0, INK) } else { (14.0, MUTED) };
        draw_label(
            &mut img,
            (8, 4 + 20 * i as i32),
            px,
            col,
            line,
            w.saturating_sub(16),
        )?;
    }
    let mut x = 0u32;
    for (i, p) in panels.iter().enumerate() {
        let pw = p.image.width();
        draw_label(
            &mut img,
            (x as i32 + 6, HEADER_H as i32 + 3),
            13.0,
            INK,
            &p.title,
            pw.saturating_sub(12),
        )?;
        image::imageops::replace(
            &mut img,
            &p.image,
            i64::from(x),
            i64::from(HEADER_H + TITLE_H),
        );
        if i > 0 {
            let y1 = (HEADER_H + TITLE_H + ph) as f32 - 1.0;
            draw_line_segment_mut(
                &mut img,
                (x as f32, HEADER_H as f32),
                (x as f32, y1),
                Rgb(RULE),
            );
        }
        x += pw;
    }
    let y = HEADER_H + TITLE_H - 1;
    draw_line_segment_mut(&mut img, (0.0, y as f32), (w as f32, y as f32), Rgb(RULE));
    if legend {
        draw_nocs_legend(&mut img, HEADER_H + TITLE_H + ph)?;
    }
    Ok(img)
}

/// The NOCS colour legend in the band starting at row `y0`: "colour = NOCS (x→R, y→G, z→B)" and one swatch per
/// axis running that coordinate from 0 to 1 (the other two at ½).
pub fn draw_nocs_legend(img: &mut RgbImage, y0: u32) -> Result<()> {
    let w = img.width();
    let y = y0 as i32 + 5;
    let text = "colour = NOCS (x→R, y→G, z→B):";
    draw_label(img, (8, y), 13.0, INK, text, w.saturating_sub(16))?;
    let mut x = 16 + label_width(13.0, text)? as i32;
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        if x + 90 > w as i32 {
            break;
        }
        let aw = label_width(13.0, &format!("{axis} 0"))? as i32;
        draw_label(img, (x, y), 13.0, INK, &format!("{axis} 0"), w)?;
        x += aw + 4;
        for s in 0..48u32 {
            let mut n = [0.5f32; 3];
            n[k] = s as f32 / 47.0;
            let col = Rgb(nocs_color(n));
            draw_filled_rect_mut(img, Rect::at(x + s as i32, y + 2).of_size(1, 11), col);
        }
        x += 52;
        draw_label(img, (x, y), 13.0, INK, "1", w)?;
        x += 22;
    }
    let note = "one view per video, fit to its ground truth; scale bar at the garment's centre";
    if x + 40 < w as i32 {
        draw_label(
            img,
            (x + 8, y + 1),
            11.0,
            MUTED,
            note,
            (w as i32 - x - 16).max(0) as u32,
        )?;
    }
    Ok(())
}

/// What a [`frame_picture`]'s header names besides the frame's record.
#[derive(Debug, Clone, Copy)]
pub struct FrameCaption<'a> {
    /// The tracker's name (`PoseTracker::name`).
    pub model: &'a str,
    /// This step's index (0 for the first tracked frame).
    pub step: usize,
    /// How many steps the run has.
    pub steps: usize,
}

/// One frame as a picture a person reads at a glance: a header with the model, the step, the frame key and the
/// frame's D_corr / D_nocs / D_chamf (cm), titled panels — the input coloured by its predicted NOCS, the predicted
/// complete garment, the ground truth, and where the prediction carries one GaPT-DAR's plane view or GarmentNets'
/// reconstructed surface — with a scale bar in each 3D panel and the NOCS colour legend below. All 3D panels use
/// `view` (fit once per video with [`VideoView::fit`]).
pub fn frame_picture(
    frame: &TrackedFrame,
    record: &FrameRecord,
    view: &VideoView,
    caption: FrameCaption<'_>,
) -> Result<RgbImage> {
    let header = [
        format!(
            "{}  ·  step {} of {}  ·  frame {}",
            caption.model,
            caption.step + 1,
            caption.steps,
            record.key
        ),
        format!(
            "D_corr {:.2} cm    D_nocs {:.2} cm    D_chamf {:.2} cm",
            100.0 * record.d_corr,
            100.0 * record.d_nocs,
            100.0 * record.d_chamf
        ),
    ];
    let pred_cols: Vec<[u8; 3]> = frame
        .prediction
        .nocs
        .iter()
        .map(|&n| nocs_color(n))
        .collect();
    let q_cols: Vec<[u8; 3]> = frame.mesh_nocs.iter().map(|&n| nocs_color(n)).collect();
    let mut panels = vec![
        Panel {
            title: "input, coloured by predicted NOCS".into(),
            image: cloud_panel(view, &frame.input.points, &pred_cols)?,
        },
        Panel {
            title: "predicted complete garment".into(),
            image: cloud_panel(view, &frame.prediction.mesh_points, &q_cols)?,
        },
        Panel {
            title: "ground truth".into(),
            image: cloud_panel(view, &frame.gt_mesh_points, &q_cols)?,
        },
    ];
    if let Some(v) = &frame.prediction.plane_view {
        let mut image = plane_panel(v, &frame.mesh_nocs, frame.gt_plane_normal);
        let y = PANEL_H as i32 - 16;
        draw_label(
            &mut image,
            (6, y),
            11.0,
            MUTED,
            "grey: observed · blue: before TPS · NOCS: after",
            PANEL_W - 12,
        )?;
        draw_label(
            &mut image,
            (58, 8),
            11.0,
            MUTED,
            "normal (black), GT (green), side view",
            PANEL_W - 64,
        )?;
        let title = match record.plane_angle_deg {
            Some(a) => format!("GaPT-DAR plane view, {a:.1}° off GT"),
            None => "GaPT-DAR plane view".into(),
        };
        panels.push(Panel { title, image });
    }
    if let Some(s) = &frame.prediction.surface {
        let mut image = surface_panel(s, &view.camera);
        draw_scale_bar(&mut image, view)?;
        let title = match record.surface_chamf {
            Some(c) => format!("GarmentNets surface, Chamfer {:.2} cm", 100.0 * c),
            None => "GarmentNets surface".into(),
        };
        panels.push(Panel { title, image });
    }
    labelled(&header, &panels, true)
}
