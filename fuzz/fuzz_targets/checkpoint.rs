//! Fuzzes checkpoint loading: `config.json` parsing for the three models (legacy flat and split layouts, with
//! inference overrides and training.json) and the safetensors header. The harness is
//! `gaptdar::models::fuzz_checkpoint`, shared with `tests/fuzz_regressions.rs` (`fuzz/regressions/checkpoint/`).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = gaptdar::models::fuzz_checkpoint(data);
});
