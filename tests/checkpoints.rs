//! The bundled checkpoints on a fixed generated video none of them saw (Shirt folding, 16 frames, seed 1000; the
//! training data used seed 0): each stays under thresholds set from measurement. docs/models.md ("Bundled
//! checkpoints") records the measured values; every threshold is the measured value + 25 %. GarmentNets is also
//! held to its reconstructed surface's Chamfer distance, and its surface must draw.

use candle_core::Device;
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::metrics::{Report, Summary};
use gaptdar::models::load_tracker;
use gaptdar::track::{track_video, TrackOptions};

/// Tracks the test video with `name` (a bundled checkpoint or `nn-propagation`) at the checkpoint's sizes.
fn track(name: &str) -> Summary {
    track_run(name, false).0
}

/// The same, optionally with surface extraction; also returns the last frame's prediction.
fn track_run(name: &str, surfaces: bool) -> (Summary, gaptdar::contracts::Prediction) {
    let dir = tempfile::tempdir().unwrap();
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 16;
    g.seed = 1000;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    let root = dir.path().join("Tshirt");
    gaptdar::synth::output::write_root(&root, Category::Shirt, &[video]).unwrap();
    let ds = Dataset::open(&root).unwrap();
    let mut tracker = load_tracker(name, &Device::Cpu).unwrap();
    tracker.set_surface_extraction(surfaces);
    let sizes = load_tracker("garmenttracking-shirt", &Device::Cpu)
        .unwrap()
        .sizes()
        .unwrap();
    let opts = TrackOptions {
        seed: 1000,
        ..TrackOptions::default()
    }
    .with_sizes(tracker.sizes().unwrap_or(sizes));
    let run = track_video(&ds, &ds.videos()[0], tracker.as_mut(), &opts).unwrap();
    let last = run.frames.last().unwrap().prediction.clone();
    let s = Report::new(run.records).summary;
    eprintln!("{name}: {s:?}");
    (s, last)
}

fn check(name: &str, d_nocs_cm_max: f64, d_corr_cm_max: f64, d_chamf_cm_max: f64) {
    check_summary(
        name,
        &track(name),
        d_nocs_cm_max,
        d_corr_cm_max,
        d_chamf_cm_max,
    );
}

fn check_summary(
    name: &str,
    s: &Summary,
    d_nocs_cm_max: f64,
    d_corr_cm_max: f64,
    d_chamf_cm_max: f64,
) {
    assert_eq!(s.nan_frames, 0, "{name}: NaN frames");
    assert!(
        s.d_nocs_cm < d_nocs_cm_max,
        "{name}: D_nocs {} cm ≥ {d_nocs_cm_max}",
        s.d_nocs_cm
    );
    assert!(
        s.d_corr_cm < d_corr_cm_max,
        "{name}: D_corr {} cm ≥ {d_corr_cm_max}",
        s.d_corr_cm
    );
    assert!(
        s.d_chamf_cm < d_chamf_cm_max,
        "{name}: D_chamf {} cm ≥ {d_chamf_cm_max}",
        s.d_chamf_cm
    );
}

#[test]
fn garmenttracking_shirt_meets_its_thresholds() {
    // Measured: D_nocs 22.95 cm, D_corr 7.49 cm, D_chamf 1.42 cm over 11 frames (run T5, 2026-12-16; nearest-
    // neighbour propagation: 22.35 / 8.33 / 1.59). D_corr's threshold is kept below the baseline's (8.29 rather
    // than +25 %), the others are +25 %.
    check("garmenttracking-shirt", 28.68, 8.29, 1.78);
}

#[test]
fn garmenttracking_shirt_is_the_tiny_preset() {
    // The bundled weights were trained with `Config::tiny()`: changing the preset means retraining (docs/models.md).
    // Its config.json (run T5) has the split layout with training.json; the flat layout of older checkpoints is
    // covered by garmentnets-shirt below and by tests/hub.rs.
    let bundled: gaptdar::models::garmenttracking::Config =
        gaptdar::hub::resolve("garmenttracking-shirt")
            .unwrap()
            .config()
            .unwrap();
    assert_eq!(bundled, gaptdar::models::garmenttracking::Config::tiny());
}

#[test]
fn gaptdar_shirt_meets_its_thresholds() {
    // Measured: D_nocs 22.81 cm, D_corr 5.97 cm, D_chamf 1.24 cm over 11 frames, voted planes 7.3° from the GT
    // planes on average (session 10, run G6 with the coverage fit; run G2: 22.15 / 8.49 / 2.18, 9.2°; the
    // checkpoint before session 8: 31.65 / 19.57 / 5.09). +25 %.
    let s = track("gaptdar-shirt");
    check_summary("gaptdar-shirt", &s, 28.51, 7.47, 1.55);
    let angle = s.plane_angle_deg.expect("gaptdar reports its plane angle");
    assert!(
        angle < 9.1,
        "voted planes {angle}° from the GT planes ≥ 9.1°"
    );
}

#[test]
fn garmentnets_shirt_meets_its_thresholds_and_draws_its_surface() {
    // Measured: D_nocs 28.39 cm, D_corr 11.70 cm, D_chamf 3.51 cm, surface Chamfer 3.09 cm over 11 frames.
    let (s, last) = track_run("garmentnets-shirt", true);
    check_summary("garmentnets-shirt", &s, 35.48, 14.62, 4.39);
    let c = s.surface_chamf_cm.expect("surface extraction was on");
    assert!(c < 3.86, "surface Chamfer {c} cm ≥ 3.86");
    // The last frame's marching-cubes surface exists and draws (the `track` example's fourth panel).
    let surface = last.surface.expect("a surface per frame");
    assert!(surface.faces.len() > 100, "{} faces", surface.faces.len());
    let cam = gaptdar::viz::overview_camera(&surface.verts).unwrap();
    let img = gaptdar::viz::surface_panel(&surface, &cam);
    let drawn = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    assert!(drawn > 200, "{drawn} pixels drawn");
}

#[test]
fn gaptdar_and_garmentnets_shirt_are_their_tiny_presets() {
    // Both were trained with `Config::tiny()`: GarmentNets' config.json is in the flat (pre-split) layout, GaPT-DAR's
    // (retrained 2026-12-16) in the split one, its training settings in training.json.
    let gd: gaptdar::models::gaptdar::Config = gaptdar::hub::resolve("gaptdar-shirt")
        .unwrap()
        .config()
        .unwrap();
    assert_eq!(gd, gaptdar::models::gaptdar::Config::tiny());
    let gn: gaptdar::models::garmentnets::Config = gaptdar::hub::resolve("garmentnets-shirt")
        .unwrap()
        .config()
        .unwrap();
    assert_eq!(gn, gaptdar::models::garmentnets::Config::tiny());
}
