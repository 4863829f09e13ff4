//! PNG contact sheets of generated videos: per selected frame, the fused partial cloud coloured by NOCS (table
//! points grey) and the full task-space mesh coloured by NOCS with Lambert shading, both seen from above at an
//! angle.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::geom;
use crate::synth::render::{self, Camera, Intrinsics};
use crate::synth::SynthVideo;
use crate::{Error, Result};

const CELL_W: usize = 320;
const CELL_H: usize = 240;

/// A preview camera 1.3 m from the centre of `verts`, 60° down, at camera 0's yaw.
fn preview_camera(video: &SynthVideo, verts: &[[f32; 3]]) -> Camera {
    let bb = geom::aabb(verts).unwrap_or([[0.0; 3]; 2]);
    let c = [0, 1, 2].map(|k| 0.5 * (bb[0][k] + bb[1][k]));
    let dir = video
        .cameras
        .first()
        .map(|cam| geom::sub(cam.eye, c))
        .unwrap_or([0.0, 1.0, 1.0]);
    let h = (dir[0] * dir[0] + dir[2] * dir[2]).sqrt().max(1e-6);
    let (yx, yz) = (dir[0] / h, dir[2] / h);
    let pitch = 60f32.to_radians();
    let d = 1.3;
    let eye = [
        c[0] + d * pitch.cos() * yx,
        c[1] + d * pitch.sin(),
        c[2] + d * pitch.cos() * yz,
    ];
    Camera::look_at(Intrinsics::from_hfov(CELL_W, CELL_H, 55.0), eye, c)
}

fn nocs_rgb(n: [f32; 3], shade: f32) -> Rgb<u8> {
    Rgb(n.map(|c| (c.clamp(0.0, 1.0) * shade * 255.0) as u8))
}

/// `count` (clamped to 1..=n) indices evenly spread over 0..n (n ≥ 1), first and last included: a contact sheet's rows.
pub fn evenly_spaced(n: usize, count: usize) -> Vec<usize> {
    let rows = count.clamp(1, n.max(1));
    (0..rows)
        .map(|r| {
            if rows == 1 {
                0
            } else {
                r * (n - 1) / (rows - 1)
            }
        })
        .collect()
}

/// Writes a contact sheet of up to `max_frames` evenly spaced frames of `video` to `path`: one row per frame,
/// the partial cloud on the left, the mesh on the right.
pub fn contact_sheet(video: &SynthVideo, path: &Path, max_frames: usize) -> Result<()> {
    if video.frames.is_empty() {
        return Err(Error::invalid("video has no frames"));
    }
    let n = video.frames.len();
    let picks = evenly_spaced(n, max_frames);
    let rows = picks.len();
    let mut img = RgbImage::from_pixel(
        (2 * CELL_W) as u32,
        (rows * CELL_H) as u32,
        Rgb([255, 255, 255]),
    );
    for (r, &fi) in picks.iter().enumerate() {
        let f = &video.frames[fi];
        let cam = preview_camera(video, &f.sim.verts);
        let oy = r * CELL_H;
        // Left: the partial cloud, splatted 2×2 with a z-buffer; table points grey.
        let colors: Vec<[u8; 3]> = f
            .cloud
            .nocs
            .iter()
            .zip(&f.cloud.cls)
            .map(|(n, &cls)| {
                if cls == 0 {
                    nocs_rgb(*n, 1.0).0
                } else {
                    [190, 190, 190]
                }
            })
            .collect();
        render::splat_points(&mut img, (0, oy as u32), &cam, &f.cloud.points, &colors);
        // Right: the full mesh.
        let verts = &f.sim.verts;
        let faces = &video.garment.faces;
        let g = render::rasterize(&cam, verts, faces);
        for k in 0..g.tri.len() {
            let t = g.tri[k];
            if t == u32::MAX {
                continue;
            }
            let fc = faces[t as usize];
            let [a, b, c] = fc.map(|i| verts[i as usize]);
            let nrm = geom::cross(geom::sub(b, a), geom::sub(c, a));
            let p = geom::blend(g.bary[k], a, b, c);
            let view = geom::sub(p, cam.eye);
            let cos = geom::dot(nrm, view) / (geom::norm(nrm) * geom::norm(view)).max(1e-12);
            let [na, nb, nc] = fc.map(|i| video.garment.nocs[i as usize]);
            let col = nocs_rgb(geom::blend(g.bary[k], na, nb, nc), 0.4 + 0.6 * cos.abs());
            img.put_pixel((CELL_W + k % CELL_W) as u32, (oy + k / CELL_W) as u32, col);
        }
        // Grip points as red squares on the mesh view.
        for hp in f.sim.hands.iter().flatten() {
            let c = cam.to_camera(*hp);
            if c[2] < render::NEAR {
                continue;
            }
            let uv = cam.project(c);
            for du in -3..=3 {
                for dv in -3..=3 {
                    let (u, v) = (uv[0] as isize + du, uv[1] as isize + dv);
                    if u >= 0 && v >= 0 && (u as usize) < CELL_W && (v as usize) < CELL_H {
                        img.put_pixel(
                            (CELL_W + u as usize) as u32,
                            (oy + v as usize) as u32,
                            Rgb([220, 0, 0]),
                        );
                    }
                }
            }
        }
    }
    img.save(path)
        .map_err(|e| Error::invalid(format!("writing preview {}: {e}", path.display())))
}
