//! Fuzzes mesh import: OBJ (through tobj) and PLY (ASCII and binary) parsing, then mesh repair (welding,
//! orientation, bow-tie splits, components). The harness is `gaptdar::geom::io::fuzz_import`, shared with
//! `tests/fuzz_regressions.rs`, which replays `fuzz/regressions/mesh_import/`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = gaptdar::geom::io::fuzz_import(data);
});
