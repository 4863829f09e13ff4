//! The bundled checkpoints on a fixed generated video none of them saw (Shirt folding, 16 frames, seed 1000; the
//! training data used seed 0): each stays under thresholds set from measurement. docs/models.md ("Bundled
//! checkpoints") records the measured values; every threshold is the measured value + 25 %.

use candle_core::Device;
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::metrics::{Report, Summary};
use gaptdar::models::load_tracker;
use gaptdar::track::{track_video, TrackOptions};

/// Tracks the test video with `name` (a bundled checkpoint or `nn-propagation`) at the checkpoint's sizes.
fn track(name: &str) -> Summary {
    let dir = tempfile::tempdir().unwrap();
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 16;
    g.seed = 1000;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    let root = dir.path().join("Tshirt");
    gaptdar::synth::output::write_root(&root, Category::Shirt, &[video]).unwrap();
    let ds = Dataset::open(&root).unwrap();
    let mut tracker = load_tracker(name, &Device::Cpu).unwrap();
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
    let s = Report::new(run.records).summary;
    eprintln!("{name}: {s:?}");
    s
}

fn check(name: &str, d_nocs_cm_max: f64, d_corr_cm_max: f64, d_chamf_cm_max: f64) {
    let s = track(name);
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
    // Measured: D_nocs 26.12 cm, D_corr 17.82 cm, D_chamf 8.09 cm over 11 frames.
    check("garmenttracking-shirt", 32.65, 22.28, 10.12);
}

#[test]
fn gaptdar_shirt_meets_its_thresholds() {
    // Measured: D_nocs 31.65 cm, D_corr 19.57 cm, D_chamf 5.09 cm over 11 frames.
    check("gaptdar-shirt", 39.56, 24.46, 6.36);
}
