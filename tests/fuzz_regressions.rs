//! Replays every input the zarr fuzz target ever flagged (fuzz/regressions/): each must now decode or fail
//! with an error, without panicking.

#[test]
fn fuzz_regressions_do_not_panic() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let data = std::fs::read(entry.unwrap().path()).unwrap();
        let _ = gaptdar::data::zarr::fuzz_decode(&data);
        n += 1;
    }
    assert!(n >= 1, "the regression folder holds the fuzzer's finds");
}
