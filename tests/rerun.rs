//! The Rerun recording of a tracked video (feature `rerun`): written, read back with Rerun's own decoder, and
//! holding every entity of `viz::rerun` for every frame.
#![cfg(feature = "rerun")]

use gaptdar::data::{Category, Dataset, Task};
use gaptdar::models::NearestNeighborTracker;
use gaptdar::track::{track_video, TrackOptions};
use std::collections::BTreeMap;

#[test]
fn a_recording_reads_back_with_every_entity_per_frame() {
    let dir = tempfile::tempdir().unwrap();
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 8;
    g.seed = 3;
    g.camera.points_per_view = 800;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    let root = dir.path().join("Tshirt");
    gaptdar::synth::output::write_root(&root, Category::Shirt, &[video]).unwrap();
    let ds = Dataset::open(&root).unwrap();
    let opts = TrackOptions {
        num_points: 300,
        num_mesh_queries: 200,
        grip_intervals_only: false,
        ..TrackOptions::default()
    };
    let run = track_video(&ds, &ds.videos()[0], &mut NearestNeighborTracker, &opts).unwrap();
    let path = dir.path().join("run.rrd");
    gaptdar::viz::rerun::save_run(&path, &run, Some(&ds)).unwrap();

    // Decode it: count the chunks' rows per entity.
    let file = std::io::BufReader::new(std::fs::File::open(&path).unwrap());
    let mut rows: BTreeMap<String, usize> = BTreeMap::new();
    for msg in re_log_encoding::DecoderApp::decode_eager(file).unwrap() {
        if let rerun::log::LogMsg::ArrowMsg(_, arrow) = msg.unwrap() {
            let chunk = rerun::log::Chunk::from_arrow_msg(&arrow).unwrap();
            *rows.entry(chunk.entity_path().to_string()).or_default() += chunk.num_rows();
        }
    }
    let n = run.frames.len();
    assert!(n >= 6);
    for entity in [
        "/world/observed",
        "/world/predicted",
        "/world/ground_truth/queries",
        "/world/ground_truth/mesh",
        "/metrics/D_corr_cm",
        "/metrics/D_chamf_cm",
        "/metrics/D_nocs_cm",
        "/key",
    ] {
        assert_eq!(rows.get(entity), Some(&n), "{entity}: {rows:?}");
    }
    // A path that cannot be written is a typed error naming it.
    let bad = dir.path().join("no/such/dir/run.rrd");
    let e = gaptdar::viz::rerun::save_run(&bad, &run, None);
    assert!(e.is_err());
}
