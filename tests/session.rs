//! The streaming API: a `TrackingSession` fed frame by frame gives exactly what `track_video` gives, and depth
//! images back-project onto the surface the generator's cameras saw (within 1 mm).

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::geom::depth::{depth_from_u16, depth_to_points, CameraPose, Pinhole};
use gaptdar::models::garmenttracking::{Config, GarmentTracking};
use gaptdar::synth::garment::{Garment, MeshOptions};
use gaptdar::synth::render::{rasterize, Camera, Intrinsics};
use gaptdar::track::{initial_frame, track_video, TrackOptions, TrackingSession};
use rand::SeedableRng;

fn video_root(dir: &std::path::Path) -> Dataset {
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 10;
    g.seed = 11;
    g.camera.points_per_view = 1200;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    let root = dir.join("Tshirt");
    gaptdar::synth::output::write_root(&root, Category::Shirt, &[video]).unwrap();
    Dataset::open(&root).unwrap()
}

#[test]
fn a_session_fed_frame_by_frame_matches_track_video() {
    let dir = tempfile::tempdir().unwrap();
    let ds = video_root(dir.path());
    let mut cfg = Config::tiny();
    cfg.fusion.num_points = 300;
    cfg.fusion.num_mesh_queries = 200;
    let vm = VarMap::new();
    let mut model =
        GarmentTracking::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    // Noisy first frame and refined queries carried for 2 steps: every part of the session's state is exercised.
    let opts = TrackOptions {
        noise_level: 1,
        max_refine_mesh_step: 2,
        grip_intervals_only: false,
        ..TrackOptions::default()
    }
    .with_sizes(cfg.fusion.pair_sizes());
    let run = track_video(&ds, &ds.videos()[0], &mut model, &opts).unwrap();
    assert!(run.frames.len() >= 5);

    // The same first frame: its points, and the noised NOCS and queries the loop started from.
    let init = initial_frame(&ds, &ds.videos()[0], &opts).unwrap();
    assert_eq!(init.first, run.first);
    let mut session = TrackingSession::start(
        &mut model,
        init.first.points.clone(),
        init.first.rgb.clone(),
        init.nocs,
        init.mesh_nocs,
    )
    .unwrap()
    .with_mesh_refinement(opts.max_refine_mesh_step);
    for (k, f) in run.frames.iter().enumerate() {
        let step = session
            .update(f.input.points.clone(), f.input.rgb.clone())
            .unwrap();
        assert_eq!(step.prediction, f.prediction, "step {k}");
        assert_eq!(step.mesh_nocs, f.mesh_nocs, "step {k}");
    }
    assert_eq!(session.steps(), run.frames.len());
}

#[test]
fn depth_images_back_project_onto_the_surface_the_camera_saw() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let g = Garment::sample(Category::Shirt, &mut rng, MeshOptions::default()).unwrap();
    let mesh = g.canonical_mesh();
    let intr = Intrinsics::from_hfov(160, 120, 60.0);
    let cam = Camera::look_at(intr, [0.4, 0.9, 1.2], [0.0, 0.35, 0.0]);
    let gb = rasterize(&cam, &mesh.verts, &mesh.faces);
    let k = Pinhole {
        fx: intr.fx,
        fy: intr.fy,
        cx: intr.cx,
        cy: intr.cy,
    };
    let pose = CameraPose {
        rot: cam.rot,
        eye: cam.eye,
    };
    let pts = depth_to_points(&gb.depth, gb.width, gb.height, &k, None, Some(&pose)).unwrap();
    // The pixels with a hit, in the same row-major order: each point is the surface point of its triangle.
    let hits: Vec<usize> = (0..gb.depth.len())
        .filter(|&p| gb.tri[p] != u32::MAX)
        .collect();
    assert_eq!(pts.len(), hits.len());
    assert!(hits.len() > 1000, "{}", hits.len());
    let mut worst = 0f32;
    for (p, &px) in pts.iter().zip(&hits) {
        let f = mesh.faces[gb.tri[px] as usize];
        let w = gb.bary[px];
        let on = [0, 1, 2].map(|a| {
            (0..3)
                .map(|j| w[j] * mesh.verts[f[j] as usize][a])
                .sum::<f32>()
        });
        let d = ((p[0] - on[0]).powi(2) + (p[1] - on[1]).powi(2) + (p[2] - on[2]).powi(2)).sqrt();
        worst = worst.max(d);
    }
    assert!(worst < 1e-3, "worst back-projection error {worst} m");
    // A mask keeps only its pixels; 16-bit millimetres decode to metres; bad sizes are typed errors.
    let mask: Vec<bool> = (0..gb.depth.len()).map(|p| p % 2 == 0).collect();
    let half =
        depth_to_points(&gb.depth, gb.width, gb.height, &k, Some(&mask), Some(&pose)).unwrap();
    assert_eq!(half.len(), hits.iter().filter(|&&p| p % 2 == 0).count());
    let m = depth_from_u16(&[0, 1500], 0.001);
    assert!(m[0] == 0.0 && (m[1] - 1.5).abs() < 1e-6, "{m:?}");
    assert!(depth_to_points(&[1.0; 3], 2, 2, &k, None, None).is_err());
    let bad = Pinhole { fx: 0.0, ..k };
    assert!(depth_to_points(&gb.depth, gb.width, gb.height, &bad, None, None).is_err());
}
