//! The VR-Folding reader against ../shared/fixtures/vrfolding (written by zarr-python in the real layout), and the
//! writer → reader round trip.

// Axis loops index several arrays at once; iterators would hide that.
#![allow(clippy::needless_range_loop)]

use gaptdar::data::vrfolding::{interval_ids, parse_sample_key, sample_key, Video};
use gaptdar::data::{Category, Dataset, Split, Writer};
use gaptdar::Error;
use serde_json::Value;
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt")
}

fn expected() -> Value {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/fixtures/vrfolding/expected.json");
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

#[test]
fn reads_every_expected_value() {
    let exp = expected();
    let ds = Dataset::open(root()).unwrap();
    assert_eq!(ds.category(), Some(Category::Shirt));
    assert_eq!(exp["category"], "Tshirt");
    let samples = exp["samples"].as_object().unwrap();
    assert_eq!(
        ds.keys(),
        samples.keys().cloned().collect::<Vec<_>>().as_slice()
    );
    for (key, e) in samples {
        let i = ds.index_of(key).unwrap();
        let f = ds.read_frame(i).unwrap();
        let compressor = std::fs::read_to_string(
            root()
                .join("samples")
                .join(key)
                .join("point_cloud/point/.zarray"),
        )
        .unwrap();
        let cname = e["compressor"].as_str().unwrap();
        assert!(
            compressor.contains(&format!("\"cname\": \"{cname}\"")),
            "{key} compressor"
        );
        assert_eq!(f.attrs.video_id().unwrap(), e["video_id"].as_str().unwrap());
        assert_eq!(
            parse_sample_key(key).unwrap().frame.parse::<u64>().unwrap(),
            e["frame"].as_u64().unwrap()
        );
        assert_eq!(
            f.points.len() as u64,
            e["num_points"].as_u64().unwrap(),
            "{key}"
        );
        assert_eq!(f.mesh.verts.len() as u64, e["num_verts"].as_u64().unwrap());
        assert_eq!(f.mesh.faces.len() as u64, e["num_faces"].as_u64().unwrap());
        let fmax = f.mesh.faces.iter().flatten().max().copied().unwrap();
        assert_eq!(u64::from(fmax), e["faces_max"].as_u64().unwrap());
        let fg = f.foreground();
        assert_eq!(fg.len() as u64, e["num_foreground"].as_u64().unwrap());
        let first: Vec<f64> = e["point_first"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for a in 0..3 {
            // f16 widened to f32 is exact, so the first point matches to the bit.
            assert_eq!(f64::from(f.points[0][a]), first[a], "{key} point_first");
        }
        let psum: f64 = f.points.iter().flatten().map(|&x| f64::from(x)).sum();
        assert!(
            close(psum, e["point_sum"].as_f64().unwrap(), 1e-9),
            "{key} point_sum {psum}"
        );
        let vsum: f64 = f.mesh.verts.iter().flatten().map(|&x| f64::from(x)).sum();
        assert!(
            close(vsum, e["cloth_verts_sum"].as_f64().unwrap(), 1e-9),
            "{key} cloth_verts_sum {vsum}"
        );
        let mean = e["nocs_foreground_mean"].as_array().unwrap();
        for a in 0..3 {
            let m = fg.iter().map(|&i| f64::from(f.nocs[i][a])).sum::<f64>() / fg.len() as f64;
            assert!(
                close(m, mean[a].as_f64().unwrap(), 1e-9),
                "{key} nocs mean axis {a}: {m}"
            );
        }
        let grip = |v: &Value| -> Vec<i32> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_i64().unwrap() as i32)
                .collect()
        };
        assert_eq!(f.left_grip, grip(&e["left_grip"]));
        assert_eq!(f.right_grip, grip(&e["right_grip"]));
        assert_eq!(f.rgb.len(), f.points.len());
        assert!(f
            .hand_pose
            .as_ref()
            .is_some_and(|h| h.left_pos.len() == 25 && h.right_euler.len() == 25));
        assert_eq!(f.sizes.iter().sum::<i64>(), f.points.len() as i64);
    }
    let aabb = exp["cloth_canonical_aabb_union"].as_array().unwrap();
    let got = ds.canonical_aabb();
    for r in 0..2 {
        for a in 0..3 {
            assert_eq!(f64::from(got[r][a]), aabb[r][a].as_f64().unwrap());
        }
    }
    assert!(ds.cloth_aabb().is_some());
}

#[test]
fn videos_and_grip_intervals() {
    let exp = expected();
    let ds = Dataset::open(root()).unwrap();
    let videos = exp["videos"].as_object().unwrap();
    assert_eq!(ds.videos().len(), videos.len());
    for v in ds.videos() {
        let keys: Vec<&str> = videos[&v.video_id]
            .as_array()
            .unwrap()
            .iter()
            .map(|k| k.as_str().unwrap())
            .collect();
        let got: Vec<&str> = ds.keys()[v.frames.clone()]
            .iter()
            .map(String::as_str)
            .collect();
        assert_eq!(got, keys);
    }
    // The note: video 000000 frames 5..15 form one interval, frame 0 outside; video 000001 frames 0..5 one interval.
    let ids = ds.grip_interval_ids().unwrap();
    assert_eq!(ids, [-1, 0, 0, 0, 1, 1]);
    let v0 = ds.grip_intervals(&ds.videos()[0]).unwrap();
    assert_eq!(v0, vec![1..4]);
    let v1 = ds.grip_intervals(&ds.videos()[1]).unwrap();
    assert_eq!(v1, vec![4..6]);
}

#[test]
fn training_pairs_stay_in_videos_and_intervals() {
    let ds = Dataset::open(root()).unwrap();
    // ids [-1, 0, 0, 0 | 1, 1]: frame 0 is outside, and no pair crosses the video boundary 3 → 4.
    assert_eq!(
        ds.frame_pairs(Split::Train).unwrap(),
        vec![(1, 2), (2, 3), (4, 5)]
    );
    assert!(ds.frame_pairs(Split::Test).unwrap().is_empty());
    // Strides: stride 1 first (the same list), then the pairs 2 apart inside one video and intervals; none 3 apart.
    assert_eq!(
        ds.frame_pairs_strided(Split::Train, 1).unwrap(),
        ds.frame_pairs(Split::Train).unwrap()
    );
    assert_eq!(
        ds.frame_pairs_strided(Split::Train, 3).unwrap(),
        vec![(1, 2), (2, 3), (4, 5), (1, 3)]
    );
}

#[test]
fn interval_rule_edge_cases() {
    let videos = vec![
        Video {
            video_id: "0".into(),
            frames: 0..7,
        },
        Video {
            video_id: "1".into(),
            frames: 7..9,
        },
    ];
    // grip, release, idle, grip, grip (video end closes) | idle, grip
    let g = [false, true, false, false, true, true, true, false, true];
    assert_eq!(
        interval_ids(&videos, &g),
        vec![-1, 0, 0, -1, 1, 1, 1, -1, 2]
    );
}

#[test]
fn split_matches_numpy() {
    use gaptdar::data::split::{split_instances, NumpyRandomState};
    // np.random.RandomState(0).permutation(10) and (1111)[:12], printed by numpy 2.x.
    assert_eq!(
        NumpyRandomState::new(0).permutation(10),
        vec![2, 8, 4, 9, 1, 6, 7, 3, 0, 5]
    );
    let p = NumpyRandomState::new(0).permutation(1111);
    assert_eq!(
        &p[..12],
        &[900, 546, 186, 847, 418, 956, 1062, 688, 406, 204, 272, 937]
    );
    let inst: Vec<String> = (0..10).map(|i| format!("{i:05}")).collect();
    let [train, val, test] = split_instances(&inst);
    assert_eq!(
        train,
        ["00002", "00008", "00004", "00009", "00001", "00006", "00007", "00003"]
    );
    assert_eq!(val, ["00000"]);
    assert_eq!(test, ["00005"]);
    // Two instances: floor(0.1·2) = 0, so both train.
    let ds = Dataset::open(root()).unwrap();
    assert_eq!(ds.split_frames(Split::Train).unwrap().len(), 6);
    assert!(ds.split_frames(Split::Test).unwrap().is_empty());
}

#[test]
fn round_trip_is_exact() {
    let ds = Dataset::open(root()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("Tshirt");
    let mut w = Writer::create(&out, ds.canonical_aabb()).unwrap();
    assert!(ds.root_attrs().is_empty());
    let mut provenance = serde_json::Map::new();
    provenance.insert("generator".into(), "test".into());
    w.set_root_attrs(&provenance).unwrap();
    let frames: Vec<_> = (0..ds.len()).map(|i| ds.read_frame(i).unwrap()).collect();
    for f in &frames {
        w.write_frame(f).unwrap();
    }
    w.finish().unwrap();
    let back = Dataset::open(&out).unwrap();
    assert_eq!(back.keys(), ds.keys());
    assert_eq!(back.root_attrs(), provenance);
    assert_eq!(back.videos(), ds.videos());
    assert_eq!(back.canonical_aabb(), ds.canonical_aabb());
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(&back.read_frame(i).unwrap(), f, "{}", f.key);
        assert_eq!(back.attrs(i), ds.attrs(i));
    }
    // cloth_aabb_union is the union of the written meshes.
    let b = back.cloth_aabb().unwrap();
    for f in &frames {
        for p in &f.mesh.verts {
            for a in 0..3 {
                assert!(b[0][a] <= p[a] && p[a] <= b[1][a]);
            }
        }
    }
    assert_eq!(
        back.grip_interval_ids().unwrap(),
        ds.grip_interval_ids().unwrap()
    );
    // Writing into an existing root is refused.
    assert!(Writer::create(&out, ds.canonical_aabb()).is_err());
}

#[test]
fn sample_keys() {
    assert_eq!(
        sample_key(68, Category::Shirt, 0, 45),
        "00068_Tshirt_000000_000045"
    );
    let k = parse_sample_key("00068_Tshirt_000000_000045").unwrap();
    assert_eq!(
        (k.instance, k.category, k.video, k.frame),
        ("00068", "Tshirt", "000000", "000045")
    );
    for bad in [
        "",
        "00068_Tshirt_000000",
        "a_Tshirt_000000_000045",
        "00068__000000_000045",
        "1_2_3_4_5",
    ] {
        assert!(
            matches!(parse_sample_key(bad), Err(Error::BadSampleKey { .. })),
            "{bad:?}"
        );
    }
}

#[test]
fn bad_roots_are_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let e = Dataset::open(dir.path().join("nope")).unwrap_err();
    assert!(matches!(e, Error::NotVrFoldingRoot { .. }), "{e}");
    let e = Dataset::open(dir.path()).unwrap_err();
    assert!(e.to_string().contains("no .zgroup"), "{e}");
    // The dataset's top level (category folders) gets a hint.
    let top = root().parent().unwrap().to_path_buf();
    let e = Dataset::open(&top).unwrap_err();
    assert!(e.to_string().contains("pass one category folder"), "{e}");
    let file = dir.path().join("f.txt");
    std::fs::write(&file, "x").unwrap();
    assert!(matches!(
        Dataset::open(&file),
        Err(Error::NotVrFoldingRoot { .. })
    ));
}

/// Copies the fixture and damages one file, returning the copy's root.
fn damaged(f: impl FnOnce(&std::path::Path)) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let dst = dir.path().join("Tshirt");
    copy_dir(&root(), &dst);
    f(&dst);
    (dir, dst)
}

fn copy_dir(src: &std::path::Path, dst: &std::path::Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
            let mut perm = std::fs::metadata(&to).unwrap().permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perm.set_readonly(false);
            std::fs::set_permissions(&to, perm).unwrap();
        }
    }
}

const KEY: &str = "00001_Tshirt_000000_000005";

#[test]
fn damaged_files_are_typed_errors() {
    let point = |r: &std::path::Path| r.join("samples").join(KEY).join("point_cloud/point");
    // Truncated chunk.
    let (_d, r) = damaged(|r| {
        let c = point(r).join("0.0");
        let b = std::fs::read(&c).unwrap();
        std::fs::write(&c, &b[..b.len() / 2]).unwrap();
    });
    let ds = Dataset::open(&r).unwrap();
    let e = ds.read_frame(ds.index_of(KEY).unwrap()).unwrap_err();
    assert!(
        matches!(e, Error::CorruptChunk { .. }) && e.to_string().contains("point/0.0"),
        "{e}"
    );
    // Missing array.
    let (_d, r) = damaged(|r| {
        std::fs::remove_dir_all(r.join("samples").join(KEY).join("mesh/cloth_verts")).unwrap()
    });
    let ds = Dataset::open(&r).unwrap();
    let e = ds.read_frame(ds.index_of(KEY).unwrap()).unwrap_err();
    assert!(
        matches!(e, Error::Missing { .. }) && e.to_string().contains("cloth_verts"),
        "{e}"
    );
    // Unsupported compressor.
    let (_d, r) = damaged(|r| {
        let z = point(r).join(".zarray");
        let s = std::fs::read_to_string(&z)
            .unwrap()
            .replace("\"blosc\"", "\"bz2\"");
        std::fs::write(&z, s).unwrap();
    });
    let ds = Dataset::open(&r).unwrap();
    let e = ds.read_frame(ds.index_of(KEY).unwrap()).unwrap_err();
    assert!(
        matches!(e, Error::UnsupportedCodec { .. }) && e.to_string().contains("bz2"),
        "{e}"
    );
    // Wrong dtype: faces stored as floats.
    let (_d, r) = damaged(|r| {
        let z = r
            .join("samples")
            .join(KEY)
            .join("mesh/cloth_faces_tri/.zarray");
        let s = std::fs::read_to_string(&z).unwrap().replace("<i4", "<f4");
        std::fs::write(&z, s).unwrap();
    });
    let ds = Dataset::open(&r).unwrap();
    let e = ds.read_frame(ds.index_of(KEY).unwrap()).unwrap_err();
    assert!(matches!(e, Error::WrongDtype { .. }), "{e}");
    // Wrong shape: point as (N, 2) metadata no longer matches its chunk.
    let (_d, r) = damaged(|r| {
        let z = point(r).join(".zarray");
        let s = std::fs::read_to_string(&z)
            .unwrap()
            .replace("        3\n", "        2\n");
        std::fs::write(&z, s).unwrap();
    });
    let ds = Dataset::open(&r).unwrap();
    let e = ds.read_frame(ds.index_of(KEY).unwrap()).unwrap_err();
    assert!(
        matches!(e, Error::CorruptChunk { .. } | Error::WrongShape { .. }),
        "{e}"
    );
    // Broken metadata JSON.
    let (_d, r) =
        damaged(|r| std::fs::write(point(r).join(".zarray"), "{\"zarr_format\": 2, ").unwrap());
    let ds = Dataset::open(&r).unwrap();
    let e = ds.read_frame(ds.index_of(KEY).unwrap()).unwrap_err();
    assert!(matches!(e, Error::InvalidMetadata { .. }), "{e}");
    // A sample folder with a bad name fails at open, naming it.
    let (_d, r) = damaged(|r| std::fs::create_dir(r.join("samples/garbage")).unwrap());
    let e = Dataset::open(&r).unwrap_err();
    assert!(
        matches!(e, Error::BadSampleKey { .. }) && e.to_string().contains("garbage"),
        "{e}"
    );
    // Missing summary.
    let (_d, r) =
        damaged(|r| std::fs::remove_dir_all(r.join("summary/cloth_canonical_aabb_union")).unwrap());
    assert!(matches!(Dataset::open(&r), Err(Error::Missing { .. })));
}

#[test]
fn instance_volume_reads() {
    let a = gaptdar::data::zarr::read_array(
        &root().join("instances/00001/volume/nocs_winding_number_field/128"),
    )
    .unwrap();
    assert_eq!(a.shape(), [128, 128, 128]);
    assert!(a.to_f32().unwrap().iter().all(|x| x.is_finite()));
}

#[test]
fn open_is_lazy_on_a_large_root() {
    // 10 000 samples (100 000 in docs/benchmarks.md) with attrs but no arrays: open lists keys and attrs only, so it succeeds, and a frame's
    // arrays are read on demand (here: absent, so reading one is a typed error).
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("Tshirt");
    let w = Writer::create(&root, [[0.0; 3], [1.0; 3]]).unwrap();
    let n = 10_000u32;
    for i in 0..n {
        let key = sample_key(i / 100, Category::Shirt, i / 50, i % 50);
        let attrs = gaptdar::data::SampleAttrs::new(&key, i / 50, i / 100, "g", 1.0);
        gaptdar::data::zarr::write_group(&root.join("samples").join(&key), Some(&attrs.0)).unwrap();
    }
    w.finish().unwrap();
    let t = std::time::Instant::now();
    let ds = Dataset::open(&root).unwrap();
    eprintln!("opened {} samples in {:?}", ds.len(), t.elapsed());
    assert_eq!(ds.len(), n as usize);
    assert_eq!(ds.videos().len(), (n / 50) as usize);
    assert_eq!(ds.instances().len(), (n / 100) as usize);
    let [train, val, test] =
        [Split::Train, Split::Val, Split::Test].map(|s| ds.split_instances(s).len());
    assert_eq!((train, val, test), (80, 10, 10));
    let e = ds.read_frame(0).unwrap_err();
    assert!(matches!(e, Error::Missing { .. }), "{e}");
}
