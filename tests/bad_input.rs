//! Bad input gets a typed error naming the cause before any work — no abort, no silent garbage (docs/bad-input.md):
//! size bombs in configs and zarr metadata, silent-zero data (missing chunks, a non-numeric fill value, a zero
//! canonical box), tracking options out of range, and atomic output folders.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::track::TrackOptions;
use gaptdar::Error;
use std::path::Path;

fn one_video_root(dir: &Path) -> std::path::PathBuf {
    let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
    g.frames = 6;
    g.seed = 3;
    g.camera.points_per_view = 800;
    let video = gaptdar::synth::generate_video(&g, 0, None).unwrap();
    let root = dir.join("Tshirt");
    gaptdar::synth::output::write_root(&root, Category::Shirt, &[video]).unwrap();
    root
}

#[test]
fn size_bombs_in_configs_are_refused_before_allocating() {
    let build_gt = |c: &gaptdar::models::garmenttracking::Config| {
        let vm = VarMap::new();
        gaptdar::models::garmenttracking::GarmentTracking::new(
            c,
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .map(|_| ())
    };
    let mut c = gaptdar::models::garmenttracking::Config::tiny();
    c.fusion.num_points = 1_000_000_000_000;
    assert!(matches!(build_gt(&c), Err(Error::Config(m)) if m.contains("points")));
    let mut c = gaptdar::models::garmenttracking::Config::tiny();
    c.fusion.nocs_bins = 1_000_000_000;
    assert!(matches!(build_gt(&c), Err(Error::Config(m)) if m.contains("nocs_bins")));
    let mut c = gaptdar::models::garmenttracking::Config::tiny();
    c.fusion.voxel_size = 1e30;
    assert!(matches!(build_gt(&c), Err(Error::Config(m)) if m.contains("voxel_size")));
    let mut g = gaptdar::models::garmentnets::Config::tiny();
    g.num_mesh_queries = 1_000_000_000_000;
    let vm = VarMap::new();
    assert!(matches!(
        gaptdar::models::garmentnets::GarmentNets::new(&g, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)),
        Err(Error::Config(m)) if m.contains("mesh queries")
    ));
}

#[test]
fn zarr_metadata_bombs_and_non_numeric_fill_values_are_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, zarray: &str| {
        let p = dir.path().join(name);
        std::fs::create_dir_all(&p).unwrap();
        std::fs::write(p.join(".zarray"), zarray).unwrap();
        p
    };
    // Chunks of 10¹⁰ rows, the chunk file missing: would allocate 120 GB of fill.
    let p = write(
        "huge",
        r#"{"chunks":[10000000000,3],"compressor":null,"dtype":"<f4","fill_value":0.0,"filters":null,"order":"C","shape":[10,3],"zarr_format":2}"#,
    );
    let e = gaptdar::data::zarr::read_array(&p).unwrap_err();
    assert!(
        matches!(&e, Error::InvalidMetadata { reason, .. } if reason.contains("too large")),
        "{e}"
    );
    // Millions of tiny missing chunks: refused at once instead of minutes of fill.
    let p = write(
        "many",
        r#"{"chunks":[1,1],"compressor":null,"dtype":"<f4","fill_value":0.0,"filters":null,"order":"C","shape":[5592405,3],"zarr_format":2}"#,
    );
    let t = std::time::Instant::now();
    assert!(gaptdar::data::zarr::read_array(&p).is_err());
    assert!(t.elapsed().as_secs_f64() < 5.0);
    let p = write(
        "banana",
        r#"{"chunks":[10,3],"compressor":null,"dtype":"<f4","fill_value":"banana","filters":null,"order":"C","shape":[10,3],"zarr_format":2}"#,
    );
    let e = gaptdar::data::zarr::read_array(&p).unwrap_err();
    assert!(e.to_string().contains("fill_value"), "{e}");
}

#[test]
fn a_missing_point_chunk_is_an_error_not_a_cloud_of_zeros() {
    let dir = tempfile::tempdir().unwrap();
    let root = one_video_root(dir.path());
    let ds = Dataset::open(&root).unwrap();
    let key = ds.keys()[2].clone();
    let point = root.join("samples").join(&key).join("point_cloud/point");
    for e in std::fs::read_dir(&point).unwrap() {
        let p = e.unwrap().path();
        if !p.file_name().unwrap().to_string_lossy().starts_with('.') {
            std::fs::remove_file(p).unwrap();
        }
    }
    let e = ds.read_frame(2).unwrap_err();
    assert!(matches!(&e, Error::Missing { kind: "chunk", .. }), "{e}");
    assert!(ds.read_frame(1).is_ok());
}

#[test]
fn a_degenerate_canonical_box_is_refused_at_open() {
    let dir = tempfile::tempdir().unwrap();
    let root = one_video_root(dir.path());
    // Rewrite the summary box as zeros.
    let b = root.join("summary/cloth_canonical_aabb_union");
    gaptdar::data::zarr::write_array(&b, &[2, 3], &[0f32; 6]).unwrap();
    let e = Dataset::open(&root).unwrap_err();
    assert!(e.to_string().contains("canonical box"), "{e}");
}

#[test]
fn tracking_options_out_of_range_are_named() {
    let ok = TrackOptions::default();
    ok.validate().unwrap();
    for (opts, what) in [
        (
            TrackOptions {
                noise_level: 9,
                ..ok.clone()
            },
            "noise level",
        ),
        (
            TrackOptions {
                frame_keep: 0.0,
                ..ok.clone()
            },
            "frame-keep",
        ),
        (
            TrackOptions {
                frame_keep: 1.5,
                ..ok.clone()
            },
            "frame-keep",
        ),
        (
            TrackOptions {
                num_points: 0,
                ..ok.clone()
            },
            "points",
        ),
        (
            TrackOptions {
                num_mesh_queries: 1 << 40,
                ..ok.clone()
            },
            "mesh queries",
        ),
        (
            TrackOptions {
                voxel_size: 1e30,
                ..ok.clone()
            },
            "voxel",
        ),
        (
            TrackOptions {
                voxel_size: f32::NAN,
                ..ok.clone()
            },
            "voxel",
        ),
    ] {
        let e = opts.validate().unwrap_err();
        assert!(e.to_string().contains(what), "{what}: {e}");
    }
}

#[test]
fn output_folders_appear_whole_or_not_at_all() {
    use gaptdar::output::OutDir;
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("out");
    // A failed run (dropped without commit) leaves nothing.
    {
        let out = OutDir::create(&target, false).unwrap();
        std::fs::write(out.path().join("half.json"), "{").unwrap();
    }
    assert!(!target.exists());
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "no partial folder left"
    );
    // A second run replaces the first's folder whole: no stale file survives.
    let out = OutDir::create(&target, false).unwrap();
    std::fs::write(out.path().join("frame_009.png"), "old").unwrap();
    out.commit().unwrap();
    let out = OutDir::create(&target, true).unwrap();
    std::fs::write(out.path().join("frame_000.png"), "new").unwrap();
    out.commit().unwrap();
    assert!(target.join("frame_000.png").exists() && !target.join("frame_009.png").exists());
    // Without replace an existing folder is refused; a file in the way is named.
    assert!(OutDir::create(&target, false)
        .unwrap_err()
        .to_string()
        .contains("--force"));
    let file = dir.path().join("file");
    std::fs::write(&file, "x").unwrap();
    assert!(OutDir::create(&file, true)
        .unwrap_err()
        .to_string()
        .contains("not a folder"));
}
