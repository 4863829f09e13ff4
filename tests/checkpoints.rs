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
    // Measured: D_nocs 23.22 cm, D_corr 6.64 cm, D_chamf 1.40 cm over 11 frames (run T1; nearest-neighbour
    // propagation: 22.35 / 8.33 / 1.59, so the D_corr threshold also sits below the baseline).
    check("garmenttracking-shirt", 29.02, 8.29, 1.75);
}

#[test]
fn garmenttracking_shirt_is_the_tiny_preset() {
    // The bundled weights were trained with `Config::tiny()`: changing the preset means retraining (docs/models.md).
    // Its config.json predates the architecture / inference / training split (flat keys, no training.json), so
    // this also checks that older checkpoints load into the same config.
    let bundled: gaptdar::models::garmenttracking::Config =
        gaptdar::hub::resolve("garmenttracking-shirt")
            .unwrap()
            .config()
            .unwrap();
    assert_eq!(bundled, gaptdar::models::garmenttracking::Config::tiny());
}

#[test]
fn gaptdar_shirt_meets_its_thresholds() {
    // Measured: D_nocs 31.65 cm, D_corr 19.57 cm, D_chamf 5.09 cm over 11 frames.
    check("gaptdar-shirt", 39.56, 24.46, 6.36);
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
    // Both were trained with `Config::tiny()` and stored in the flat (pre-split) config.json layout.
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
