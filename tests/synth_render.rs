//! Cameras and rasteriser: points lie on the task-space mesh, carry the NOCS of that surface point, come only
//! from surfaces visible to their camera, and the G-buffer agrees with brute-force ray casting.

use gaptdar::data::{Category, Task};
use gaptdar::geom;
use gaptdar::synth::garment::MeshOptions;
use gaptdar::synth::render::{self, Camera, Intrinsics};
use gaptdar::synth::{generate_video, GenConfig, SynthVideo};

fn small_video(cat: Category, task: Task, seed: u64) -> SynthVideo {
    let mut cfg = GenConfig::new(cat, task);
    cfg.seed = seed;
    cfg.frames = 6;
    cfg.mesh = MeshOptions {
        edge_length: Some(0.04),
        ..Default::default()
    };
    cfg.camera.width = 160;
    cfg.camera.height = 120;
    cfg.camera.points_per_view = 400;
    generate_video(&cfg, 0, None).unwrap()
}

/// All triangles of a frame: the garment's, then the two table triangles the renderer adds.
fn scene(video: &SynthVideo, frame: usize) -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    let verts = video.frames[frame].sim.verts.clone();
    (verts, video.garment.faces.clone())
}

#[test]
fn points_lie_on_the_mesh_with_the_nocs_of_that_surface_point() {
    for (cat, task) in [
        (Category::Shirt, Task::Folding),
        (Category::Pants, Task::Flattening),
    ] {
        let video = small_video(cat, task, 11);
        for fi in [0, video.frames.len() - 1] {
            let f = &video.frames[fi];
            let (verts, faces) = scene(&video, fi);
            assert_eq!(
                f.cloud.sizes.iter().sum::<i64>() as usize,
                f.cloud.points.len()
            );
            assert_eq!(f.cloud.sizes.len(), 4);
            let mut garment_points = 0;
            for k in (0..f.cloud.points.len()).step_by(7) {
                let p = f.cloud.points[k];
                if f.cloud.cls[k] == 1 {
                    assert!(p[1].abs() < 1e-6, "table point off the table: {p:?}");
                    continue;
                }
                garment_points += 1;
                // Nearest surface point over all garment triangles (brute force, independent of the renderer).
                let mut best = (f32::MAX, 0usize, [0.0f32; 3]);
                for (ti, t) in faces.iter().enumerate() {
                    let [a, b, c] = t.map(|i| verts[i as usize]);
                    let w = geom::closest_point_barycentric(p, a, b, c);
                    let d = geom::dist(p, geom::blend(w, a, b, c));
                    if d < best.0 {
                        best = (d, ti, w);
                    }
                }
                assert!(
                    best.0 < 1e-3,
                    "{cat:?} frame {fi}: point {k} is {} m off the mesh",
                    best.0
                );
                let [na, nb, nc] = faces[best.1].map(|i| video.garment.nocs[i as usize]);
                let expect = geom::blend(best.2, na, nb, nc);
                let err = geom::dist(expect, f.cloud.nocs[k]);
                assert!(
                    err < 2e-3,
                    "{cat:?}: NOCS {:?} vs surface {expect:?}",
                    f.cloud.nocs[k]
                );
                assert!(f.cloud.nocs[k].iter().all(|c| (0.0..=1.0).contains(c)));
            }
            assert!(
                garment_points > 50,
                "{cat:?}: only {garment_points} garment points checked"
            );
        }
    }
}

#[test]
fn no_point_comes_from_a_surface_hidden_from_its_camera() {
    let video = small_video(Category::Skirt, Task::Folding, 5);
    let fi = video.frames.len() - 1; // folded: several layers, much self-occlusion
    let f = &video.frames[fi];
    let (verts, faces) = scene(&video, fi);
    let mut checked = 0;
    for k in (0..f.cloud.points.len()).step_by(2) {
        if f.cloud.cls[k] != 0 {
            continue;
        }
        let cam = &video.cameras[f.cloud.view[k] as usize];
        let p = f.cloud.points[k];
        let dir = geom::sub(p, cam.eye);
        let t_point = 1.0; // p = eye + 1·dir
        for t in &faces {
            let [a, b, c] = t.map(|i| verts[i as usize]);
            if let Some(th) = geom::ray_triangle(cam.eye, dir, a, b, c) {
                // Another surface strictly in front of the point (1 mm tolerance along a ≈1.5 m ray).
                assert!(
                    th > t_point - 1e-3 / geom::norm(dir),
                    "point {k} is behind a surface at t = {th}"
                );
            }
        }
        checked += 1;
    }
    assert!(checked > 100);
}

#[test]
fn gbuffer_matches_brute_force_ray_casting() {
    let video = small_video(Category::Top, Task::Flattening, 2);
    let (verts, faces) = scene(&video, 3);
    let cam = video.cameras[1];
    let g = render::rasterize(&cam, &verts, &faces);
    let (mut agree, mut hit_px) = (0usize, 0usize);
    for py in 0..g.height {
        for px in 0..g.width {
            let ray_c = [
                (px as f32 + 0.5 - cam.intr.cx) / cam.intr.fx,
                (py as f32 + 0.5 - cam.intr.cy) / cam.intr.fy,
                1.0,
            ];
            let dir = geom::sub(cam.to_world(ray_c), cam.eye);
            let mut best: Option<(f32, usize)> = None;
            for (ti, t) in faces.iter().enumerate() {
                let [a, b, c] = t.map(|i| verts[i as usize]);
                if let Some(th) = geom::ray_triangle(cam.eye, dir, a, b, c) {
                    if best.is_none_or(|(bt, _)| th < bt) {
                        best = Some((th, ti));
                    }
                }
            }
            let k = py * g.width + px;
            match best {
                Some((th, ti)) => {
                    hit_px += 1;
                    // dir has unit camera-z, so the ray parameter is the depth.
                    if g.tri[k] == ti as u32 {
                        agree += 1;
                        assert!(
                            (g.depth[k] - th).abs() < 1e-4,
                            "depth {} vs {th}",
                            g.depth[k]
                        );
                        // Perspective-correct barycentrics reproduce the hit point.
                        let [a, b, c] = faces[ti].map(|i| verts[i as usize]);
                        let p = geom::blend(g.bary[k], a, b, c);
                        let q = geom::add(cam.eye, geom::scale(dir, th));
                        assert!(geom::dist(p, q) < 1e-4);
                    } else if g.tri[k] != u32::MAX {
                        // A different triangle only on a shared edge / at equal depth.
                        assert!(
                            (g.depth[k] - th).abs() < 2e-3,
                            "pixel {px},{py}: depth {} vs {th}",
                            g.depth[k]
                        );
                        agree += 1;
                    }
                }
                None => assert_eq!(
                    g.tri[k],
                    u32::MAX,
                    "pixel {px},{py} hit nothing by ray casting"
                ),
            }
        }
    }
    assert!(hit_px > 200, "garment covers only {hit_px} pixels");
    assert!(
        agree as f32 >= 0.99 * hit_px as f32,
        "{agree}/{hit_px} pixels agree"
    );
}

#[test]
fn cloth_is_two_sided_green_outside_orange_inside() {
    // A flat garment seen from above shows the outside of its top panel.
    let video = small_video(Category::Skirt, Task::Folding, 8);
    let f = &video.frames[0];
    let garment: Vec<usize> = (0..f.cloud.cls.len())
        .filter(|&k| f.cloud.cls[k] == 0)
        .collect();
    let green = |rgb: [u8; 3]| rgb[1] > rgb[0];
    let n_green = garment.iter().filter(|&&k| green(f.cloud.rgb[k])).count();
    assert!(
        n_green as f32 > 0.9 * garment.len() as f32,
        "{n_green}/{} outside-coloured",
        garment.len()
    );
    // The top panel alone, seen from under the table (no table drawn), shows its inside: orange.
    let verts = &f.sim.verts;
    let top_panel = (0..verts.len())
        .filter(|&i| verts[i][1] > 0.5 * verts.iter().map(|p| p[1]).fold(0.0, f32::max));
    let top: std::collections::HashSet<usize> = top_panel.collect();
    let mut g = video.garment.clone();
    let keep: Vec<usize> = (0..g.faces.len())
        .filter(|&t| g.faces[t].iter().all(|&i| top.contains(&(i as usize))))
        .collect();
    g.faces = keep.iter().map(|&t| g.faces[t]).collect();
    g.face_panel = keep.iter().map(|&t| g.face_panel[t]).collect();
    assert!(g.faces.len() > 50);
    let bb = geom::aabb(verts).unwrap();
    let c = [
        0.5 * (bb[0][0] + bb[1][0]),
        0.0,
        0.5 * (bb[0][2] + bb[1][2]),
    ];
    let below = Camera::look_at(
        Intrinsics::from_hfov(160, 120, 60.0),
        [c[0] + 0.01, -1.5, c[2]],
        c,
    );
    let above = Camera::look_at(
        Intrinsics::from_hfov(160, 120, 60.0),
        [c[0] + 0.01, 1.5, c[2]],
        c,
    );
    let mut cfg = gaptdar::synth::CameraConfig {
        table_points: false,
        points_per_view: 500,
        ..Default::default()
    };
    cfg.width = 160;
    cfg.height = 120;
    let mut rng = gaptdar::synth::video_rng(0, 0);
    let pc =
        gaptdar::synth::render_cloud(&cfg, &[below, above], &g, verts, [0.0; 3], 0.0, &mut rng)
            .unwrap();
    let (from_below, from_above) = pc.rgb.split_at(pc.sizes[0] as usize);
    assert!(
        from_below.iter().filter(|&&c| !green(c)).count() as f32 > 0.9 * from_below.len() as f32
    );
    assert!(
        from_above.iter().filter(|&&c| green(c)).count() as f32 > 0.9 * from_above.len() as f32
    );
    assert!(!from_below.is_empty() && !from_above.is_empty());
}
