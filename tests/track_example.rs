//! Smoke test of the `track` example's pieces: generate → write → read → track → metrics, pictures, PLY.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::models::garmenttracking::{Config, GarmentTracking};
use gaptdar::track::{track_video, TrackOptions};
use gaptdar::viz;

#[test]
fn generate_track_and_draw() {
    let dir = tempfile::tempdir().unwrap();
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 8;
    g.seed = 1000;
    g.camera.points_per_view = 1500;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    let root = dir.path().join("Tshirt");
    gaptdar::synth::output::write_root(&root, Category::Shirt, &[video]).unwrap();
    let ds = Dataset::open(&root).unwrap();

    let mut cfg = Config::tiny();
    cfg.fusion.num_points = 300;
    cfg.fusion.num_mesh_queries = 300;
    let vm = VarMap::new();
    let mut model =
        GarmentTracking::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let opts = TrackOptions {
        num_points: cfg.fusion.num_points,
        num_mesh_queries: cfg.fusion.num_mesh_queries,
        voxel_size: cfg.fusion.voxel_size,
        grip_intervals_only: false,
        ..TrackOptions::default()
    };
    let run = track_video(&ds, &ds.videos()[0], &mut model, &opts).unwrap();
    assert_eq!(run.records.len(), 7);
    let s = run.report().summary;
    assert!(s.d_nocs_cm.is_finite() && s.d_corr_cm.is_finite() && s.d_chamf_cm.is_finite());

    let cam = viz::overview_camera(&run.frames[0].gt_mesh_points).unwrap();
    let panels: Vec<_> = run
        .frames
        .iter()
        .map(|f| viz::frame_panels(f, &cam))
        .collect();
    // The ground-truth panel shows the garment: a good share of its pixels are not background.
    let gt_pixels = (2 * viz::PANEL_W..3 * viz::PANEL_W)
        .flat_map(|x| (0..viz::PANEL_H).map(move |y| (x, y)))
        .filter(|&(x, y)| panels[0].get_pixel(x, y).0 != [255, 255, 255])
        .count();
    assert!(
        gt_pixels > 500,
        "{gt_pixels} garment pixels in the GT panel"
    );
    // The labelled pictures the example writes: one view fit to the video's GT meshes, a header, titled panels.
    let mut gt = Vec::new();
    for i in ds.videos()[0].frames.clone() {
        gt.extend(ds.read_frame(i).unwrap().mesh.verts);
    }
    let view = viz::VideoView::fit(&gt).unwrap();
    let caption = viz::FrameCaption {
        model: &run.model,
        step: 0,
        steps: run.frames.len(),
    };
    let labelled = viz::frame_picture(&run.frames[0], &run.records[0], &view, caption).unwrap();
    assert_eq!(labelled.width(), 3 * viz::PANEL_W);
    let header_ink = (0..viz::HEADER_H)
        .flat_map(|y| (0..labelled.width()).map(move |x| (x, y)))
        .filter(|&(x, y)| labelled.get_pixel(x, y).0[0] < 128)
        .count();
    assert!(header_ink > 200, "{header_ink} dark pixels in the header");
    let errors = gaptdar::plot::errors_chart("errors", &[(&run.model, &run.records)]).unwrap();
    assert_eq!(
        (errors.width(), errors.height()),
        (gaptdar::plot::ERRORS_W, gaptdar::plot::ERRORS_H)
    );
    let sheet = viz::contact_sheet(&panels, 4).unwrap();
    assert_eq!(
        (sheet.width(), sheet.height()),
        (3 * viz::PANEL_W, 4 * viz::PANEL_H)
    );
    let png = dir.path().join("sheet.png");
    viz::save_png(&sheet, &png).unwrap();
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    let ply = dir.path().join("pred.ply");
    let cols = vec![[1, 2, 3]; run.frames[0].prediction.mesh_points.len()];
    viz::write_ply_points(&ply, &run.frames[0].prediction.mesh_points, &cols).unwrap();
    let text = std::fs::read_to_string(&ply).unwrap();
    assert!(text.starts_with("ply\nformat ascii 1.0\nelement vertex 300\n"));
    assert_eq!(text.lines().count(), 10 + 300);
}
