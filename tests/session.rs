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

/// A generated depth folder (`generate --depth-png`) reads back as the clouds its cameras saw: millimetre depth
/// within 1 mm of the exact back-projection, first-frame NOCS within 16-bit precision, and a session tracks it.
#[test]
fn a_depth_folder_reads_back_what_its_cameras_saw_and_streams() {
    use gaptdar::data::depth_folder::{image_path, DepthFolder};
    use gaptdar::models::NearestNeighborTracker;
    let dir = tempfile::tempdir().unwrap();
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 4;
    g.seed = 12;
    g.camera.width = 96;
    g.camera.height = 72;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    let root = dir.path().join("000000");
    gaptdar::synth::output::write_depth_folder(&root, &g, &video).unwrap();
    let folder = DepthFolder::open(&root).unwrap();
    assert_eq!(folder.len(), 4);
    assert_eq!(folder.meta().cameras.len(), 4);
    let first = folder.read_frame(0).unwrap();
    let nocs = first.nocs.as_ref().expect("first-frame NOCS");
    assert_eq!(nocs.len(), first.points.len());
    // The exact points: every garment pixel of each camera, back-projected from the unquantised depth.
    let mut exact = Vec::new();
    let mut exact_nocs = Vec::new();
    for (k, cam) in video.cameras.iter().enumerate() {
        let view = gaptdar::synth::render_view(
            &g,
            cam,
            &video.garment,
            &video.frames[0].sim.verts,
            video.colour_jitter,
        )
        .unwrap();
        let mask: Vec<bool> = view.cls.iter().map(|&c| c == 0).collect();
        let c = &folder.meta().cameras[k];
        exact.extend(
            depth_to_points(
                &view.depth,
                view.width,
                view.height,
                &c.intrinsics,
                Some(&mask),
                Some(&c.pose),
            )
            .unwrap(),
        );
        exact_nocs.extend(
            (0..mask.len())
                .filter(|&p| mask[p] && view.depth[p] > 0.0)
                .map(|p| view.nocs[p]),
        );
    }
    assert!(
        first.points.len() > 1000,
        "{} garment pixels",
        first.points.len()
    );
    assert_eq!(first.points.len(), exact.len());
    for (p, q) in first.points.iter().zip(&exact) {
        assert!(gaptdar::geom::dist(*p, *q) < 1e-3, "{p:?} vs {q:?}");
    }
    for (n, m) in nocs.iter().zip(&exact_nocs) {
        assert!((0..3).all(|j| (n[j] - m[j]).abs() < 2e-5));
    }
    assert!(
        folder.read_frame(1).unwrap().nocs.is_none(),
        "NOCS only for the first frame"
    );
    // A session streams it.
    let mut session = TrackingSession::start(
        NearestNeighborTracker,
        first.points.clone(),
        first.rgb.clone(),
        nocs.clone(),
        vec![[0.5; 3]; 10],
    )
    .unwrap();
    for i in 1..folder.len() {
        let f = folder.read_frame(i).unwrap();
        let step = session.update(f.points, f.rgb).unwrap();
        assert!(step
            .prediction
            .mesh_points
            .iter()
            .flatten()
            .all(|x| x.is_finite()));
    }
    // Damaged folders: typed errors naming the file.
    std::fs::write(image_path(&root, "depth", 2, 1), b"not a png").unwrap();
    let e = folder.read_frame(2).unwrap_err().to_string();
    assert!(e.contains("frame_0002_cam1.png"), "{e}");
    image::GrayImage::new(96, 72)
        .save(image_path(&root, "depth", 3, 0))
        .unwrap();
    let e = folder.read_frame(3).unwrap_err().to_string();
    assert!(e.contains("16-bit"), "{e}");
    assert!(folder.read_frame(4).is_err());
    let meta = std::fs::read_to_string(root.join("cameras.json")).unwrap();
    std::fs::write(
        root.join("cameras.json"),
        meta.replace("\"fx\": ", "\"fx\": -"),
    )
    .unwrap();
    assert!(matches!(
        DepthFolder::open(&root),
        Err(gaptdar::Error::InvalidInput(_))
    ));
    std::fs::remove_file(root.join("cameras.json")).unwrap();
    assert!(matches!(
        DepthFolder::open(&root),
        Err(gaptdar::Error::Io { .. })
    ));
}
