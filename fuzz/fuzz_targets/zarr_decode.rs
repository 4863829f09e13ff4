//! Fuzzes the zarr v2 decoding path: `.zarray` parsing, chunk decompression (Blosc, zstd, zlib, gzip, lz4),
//! unshuffling, byte order, Fortran order and chunk assembly. Any input must give `Ok` or an `Err`, never a
//! panic, hang or unbounded allocation. The harness is `gaptdar::data::zarr::fuzz_decode`, shared with
//! `tests/fuzz_regressions.rs`, which replays `fuzz/regressions/`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = gaptdar::data::zarr::fuzz_decode(data);
});
