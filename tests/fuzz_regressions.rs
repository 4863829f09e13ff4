//! Replays every input the fuzz targets ever flagged (fuzz/regressions/: the zarr decoder's at the top level, the
//! others in a folder per target): each must now give `Ok` or an error, without panicking.

fn replay(folder: &str, harness: impl Fn(&[u8])) -> usize {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/regressions")
        .join(folder);
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_file() {
            harness(&std::fs::read(&path).unwrap());
            n += 1;
        }
    }
    n
}

#[test]
fn fuzz_regressions_do_not_panic() {
    let n = replay("", |d| {
        let _ = gaptdar::data::zarr::fuzz_decode(d);
    });
    assert!(n >= 1, "the regression folder holds the fuzzer's finds");
}

#[test]
fn the_other_harnesses_take_anything() {
    // Hand-made edge cases (the fuzz runs' finds go into the folders too, docs/bad-input.md).
    let cases: [&[u8]; 6] = [
        b"",
        b"\x00v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        b"\x01ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
        b"{\"model\": \"gaptdar\", \"num_points\": 1e30}\xff\x00\x08\x00\x00\x00\x00\x00\x00\x00{}      ",
        b"{\"model\": \"garmenttracking\", \"inference\": 3, \"training\": []}",
        &[3, 3, 3, 3, 3, 3, 0, 0, 128, 127, 0, 0, 0, 0],
    ];
    for c in cases {
        let _ = gaptdar::geom::io::fuzz_import(c);
        let _ = gaptdar::models::fuzz_checkpoint(c);
        let _ = gaptdar::contracts::fuzz_observation(c);
    }
    for folder in ["mesh_import", "checkpoint", "observation"] {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("fuzz/regressions")
            .join(folder);
        if dir.is_dir() {
            replay(folder, |d| {
                let _ = gaptdar::geom::io::fuzz_import(d);
                let _ = gaptdar::models::fuzz_checkpoint(d);
                let _ = gaptdar::contracts::fuzz_observation(d);
            });
        }
    }
    // The mesh_import fuzzer's find (a PLY element with no properties and a huge count looped for ever) now
    // returns at once.
    let t = std::time::Instant::now();
    assert!(
        replay("mesh_import", |d| {
            let _ = gaptdar::geom::io::fuzz_import(d);
        }) >= 1
    );
    assert!(t.elapsed().as_secs_f64() < 2.0);
    // A valid observation comes back whole.
    let mut ok = vec![1u8, 1, 1, 1, 1, 1];
    for _ in 0..6 {
        for v in [0.1f32, 0.2, 0.3] {
            ok.extend(v.to_le_bytes());
        }
    }
    assert!(gaptdar::contracts::fuzz_observation(&ok).is_ok());
}
