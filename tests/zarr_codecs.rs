//! The zarr reader against stores written by zarr-python 2.18.7 / numcodecs 0.15.2
//! (tests/fixtures/make_zarr_codecs.py): every codec, shuffle, dtype, order and chunking it must accept.

use gaptdar::data::zarr::{read_array, DType};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/zarr_codecs.zarr")
        .join(name)
}

/// `values()` of the generator script, as f64.
fn expected_float(n: usize) -> Vec<f64> {
    (0..n as i64)
        .map(|i| (i * 37 % 1001) as f64 / 7.0 - 50.0)
        .collect()
}

fn expected_int(n: usize, min: i64, max: i64) -> Vec<i64> {
    (0..n as i64)
        .map(|i| {
            if min < 0 {
                let span = (max as i128 - min as i128).min(1 << 31) as i64;
                i * 7919 % span + min
            } else {
                let span = max.min(1 << 31);
                i * 7919 % (span + 1)
            }
        })
        .collect()
}

#[test]
fn blosc_every_codec_and_shuffle() {
    let want: Vec<f32> = expected_float(900).into_iter().map(|x| x as f32).collect();
    for cname in ["lz4", "lz4hc", "zstd", "zlib"] {
        for s in 0..3 {
            let a = read_array(&fixture(&format!("blosc_{cname}_s{s}"))).unwrap();
            assert_eq!(a.shape(), [300, 3]);
            assert_eq!(a.to_f32().unwrap(), want, "blosc {cname} shuffle {s}");
        }
    }
}

#[test]
fn many_blosc_blocks_and_splits() {
    let want: Vec<f32> = expected_float(60000)
        .into_iter()
        .map(|x| x as f32)
        .collect();
    for name in ["blosc_large_lz4", "blosc_large_zstd_bit"] {
        assert_eq!(
            read_array(&fixture(name)).unwrap().to_f32().unwrap(),
            want,
            "{name}"
        );
    }
    // 1003 i8 values in 1000-byte blocks: a leftover block whose element count is not a multiple of 8.
    let a = read_array(&fixture("blosc_odd_bit")).unwrap();
    assert_eq!(a.to_i64().unwrap(), expected_int(1003, i64::MIN, i64::MAX));
}

#[test]
fn standalone_compressors_and_dtypes() {
    let a = read_array(&fixture("zstd")).unwrap();
    assert_eq!(a.meta.dtype, DType::I64);
    assert_eq!(a.to_i64().unwrap(), expected_int(200, i64::MIN, i64::MAX));
    let a = read_array(&fixture("zlib")).unwrap();
    assert_eq!(a.to_i64().unwrap(), expected_int(120, 0, u16::MAX as i64));
    let a = read_array(&fixture("gzip")).unwrap();
    assert_eq!(
        a.to_i64().unwrap(),
        expected_int(33, i32::MIN as i64, i32::MAX as i64)
    );
    let a = read_array(&fixture("lz4")).unwrap();
    assert_eq!(a.to_f64().unwrap(), expected_float(40));
    let a = read_array(&fixture("raw")).unwrap();
    let want: Vec<u8> = expected_int(51, 0, 255)
        .into_iter()
        .map(|x| x as u8)
        .collect();
    assert_eq!(a.to_u8().unwrap(), want);
    let a = read_array(&fixture("bool")).unwrap();
    let want: Vec<u8> = (0..29).map(|i| u8::from(i % 3 == 0)).collect();
    assert_eq!(a.to_u8().unwrap(), want);
    let a = read_array(&fixture("i1")).unwrap();
    assert_eq!(a.to_i64().unwrap(), expected_int(64, -128, 127));
}

#[test]
fn chunk_grids_orders_and_fill() {
    // f16 in a 4×2 grid of edge chunks.
    let a = read_array(&fixture("f16_multichunk")).unwrap();
    let want: Vec<f32> = expected_float(3003)
        .into_iter()
        .map(|x| half::f16::from_f64(x).to_f32())
        .collect();
    assert_eq!(a.to_f32().unwrap(), want);
    // F order inside chunks, C order out.
    let a = read_array(&fixture("fortran")).unwrap();
    assert_eq!(
        a.to_i64().unwrap(),
        expected_int(105, i32::MIN as i64, i32::MAX as i64)
    );
    let a = read_array(&fixture("bigendian")).unwrap();
    assert_eq!(a.to_f64().unwrap(), expected_float(36));
    let a = read_array(&fixture("missing")).unwrap();
    let mut want = expected_int(8, i32::MIN as i64, i32::MAX as i64);
    want.extend(std::iter::repeat_n(-7, 12));
    assert_eq!(a.to_i64().unwrap(), want);
    let a = read_array(&fixture("nested")).unwrap();
    let want: Vec<f32> = expected_float(24).into_iter().map(|x| x as f32).collect();
    assert_eq!(a.to_f32().unwrap(), want);
}

#[test]
fn wrong_dtype_is_named() {
    let err = read_array(&fixture("zstd")).unwrap().to_f32().unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("wrong dtype") && msg.contains("<i8") && msg.contains("zstd"),
        "{msg}"
    );
}
