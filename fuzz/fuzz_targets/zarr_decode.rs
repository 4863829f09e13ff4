//! Fuzzes the zarr v2 decoding path: `.zarray` parsing, chunk decompression (Blosc, zstd, zlib, gzip, lz4),
//! unshuffling, byte order, Fortran order and chunk assembly. Any input must give `Ok` or an `Err`, never a
//! panic, hang or unbounded allocation.
//!
//! Input layout: byte 0 picks a mode. Mode 0: a little-endian u16 length, that many bytes of `.zarray` JSON, the
//! rest is the content of every chunk. Other modes: a fixed, realistic `.zarray` (as VR-Folding stores them)
//! and the rest of the input is the chunk, so the fuzzer spends its time inside the codecs.
#![no_main]

use gaptdar::data::zarr::{assemble, ArrayMeta};
use libfuzzer_sys::fuzz_target;
use std::path::Path;

const METAS: [&str; 6] = [
    r#"{"chunks":[64,3],"compressor":{"blocksize":0,"clevel":6,"cname":"zstd","id":"blosc","shuffle":2},"dtype":"<f2","fill_value":0.0,"filters":null,"order":"C","shape":[64,3],"zarr_format":2}"#,
    r#"{"chunks":[64,3],"compressor":{"blocksize":0,"clevel":5,"cname":"lz4","id":"blosc","shuffle":1},"dtype":"<f4","fill_value":0.0,"filters":null,"order":"C","shape":[100,3],"zarr_format":2}"#,
    r#"{"chunks":[50],"compressor":{"id":"zstd","level":3},"dtype":"<i8","fill_value":0,"filters":null,"order":"C","shape":[50],"zarr_format":2}"#,
    r#"{"chunks":[7,4],"compressor":{"id":"zlib","level":5},"dtype":">u2","fill_value":0,"filters":null,"order":"F","shape":[9,4],"zarr_format":2}"#,
    r#"{"chunks":[20],"compressor":{"id":"lz4"},"dtype":"|u1","fill_value":0,"filters":null,"order":"C","shape":[20],"zarr_format":2}"#,
    r#"{"chunks":[33],"compressor":{"id":"gzip","level":5},"dtype":"<f8","fill_value":"NaN","filters":null,"order":"C","shape":[33],"zarr_format":2}"#,
];

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let path = Path::new("fuzz/array");
    let (json, chunk): (&[u8], &[u8]) = if mode == 0 {
        if rest.len() < 2 {
            return;
        }
        let n = usize::from(u16::from_le_bytes([rest[0], rest[1]])).min(rest.len() - 2);
        (&rest[2..2 + n], &rest[2 + n..])
    } else {
        (METAS[usize::from(mode) % METAS.len()].as_bytes(), rest)
    };
    let Ok(meta) = ArrayMeta::parse(json, path) else { return };
    // Bound the work a hostile header can ask for; the decoder itself refuses > 2 GiB chunks.
    if meta.len().saturating_mul(meta.dtype.size()) > 1 << 24 {
        return;
    }
    let _ = assemble(&meta, path, |_| Ok(Some(chunk.to_vec())));
});
