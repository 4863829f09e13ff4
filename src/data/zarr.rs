//! A zarr v2 reader and writer, enough for the VR-Folding layout and anything zarr-python 2 writes like it.
//!
//! Reading is generic: any `.zarray` dtype of fixed size (bool, integers, floats, either byte order), `C` or `F`
//! order, any chunk grid (missing chunks read as the fill value), dimension separator `.` or `/`, and the
//! compressors Blosc (lz4, lz4hc, zstd, zlib; no/byte/bit shuffle), Zstd, Zlib, GZip and numcodecs' LZ4.
//! Writing produces what GarmentTracking's own writer produces: one chunk per array, Blosc zstd clevel 6 with
//! bit-shuffle. Why this is hand-written rather than built on the `zarrs` crate is in docs/data-format.md.
//!
//! Every decoding step checks lengths before it indexes, so no file content can make it panic (fuzzed: see
//! docs/data-format.md and `fuzz/`).

use crate::{Error, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// Most bytes one chunk may decode to (2 GiB); a header that claims more is treated as corrupt.
const MAX_CHUNK_BYTES: usize = 1 << 31;

/// The element type of a zarr array (numpy's fixed-size kinds).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    /// `bool`, one byte (`b1`).
    Bool,
    /// `u8` (`u1`).
    U8,
    /// `i8` (`i1`).
    I8,
    /// `u16` (`u2`).
    U16,
    /// `i16` (`i2`).
    I16,
    /// `u32` (`u4`).
    U32,
    /// `i32` (`i4`).
    I32,
    /// `u64` (`u8`).
    U64,
    /// `i64` (`i8`).
    I64,
    /// IEEE half precision (`f2`).
    F16,
    /// `f32` (`f4`).
    F32,
    /// `f64` (`f8`).
    F64,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 | DType::F16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, DType::F16 | DType::F32 | DType::F64)
    }

    /// The numpy type string in little-endian form (`<f2`, `|u1`, ...), as zarr-python writes it.
    pub fn numpy_str(self) -> &'static str {
        match self {
            DType::Bool => "|b1",
            DType::U8 => "|u1",
            DType::I8 => "|i1",
            DType::U16 => "<u2",
            DType::I16 => "<i2",
            DType::U32 => "<u4",
            DType::I32 => "<i4",
            DType::U64 => "<u8",
            DType::I64 => "<i8",
            DType::F16 => "<f2",
            DType::F32 => "<f4",
            DType::F64 => "<f8",
        }
    }

    /// Parses a numpy type string; returns the type and whether its bytes are big-endian.
    fn parse(s: &str) -> Option<(DType, bool)> {
        // Split after the first character, not the first byte: the string is untrusted (a fuzzer found that).
        let mut chars = s.chars();
        let big = match chars.next()? {
            '<' | '|' | '=' => false,
            '>' => true,
            _ => return None,
        };
        let kind = chars.as_str();
        let dtype = match kind {
            "b1" => DType::Bool,
            "u1" => DType::U8,
            "i1" => DType::I8,
            "u2" => DType::U16,
            "i2" => DType::I16,
            "u4" => DType::U32,
            "i4" => DType::I32,
            "u8" => DType::U64,
            "i8" => DType::I64,
            "f2" => DType::F16,
            "f4" => DType::F32,
            "f8" => DType::F64,
            _ => return None,
        };
        Some((dtype, big && dtype.size() > 1))
    }
}

/// Blosc's pre-compression filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shuffle {
    /// No shuffle (Blosc `shuffle: 0`).
    None,
    /// Byte shuffle (Blosc `shuffle: 1`).
    Byte,
    /// Bit shuffle (Blosc `shuffle: 2`).
    Bit,
}

/// A zarr v2 compressor.
#[derive(Debug, Clone, PartialEq)]
pub enum Compressor {
    /// Blosc 1.x frames (`cname` is only informative when reading: each frame names its own codec).
    Blosc {
        /// The inner codec named in the metadata: `lz4`, `lz4hc`, `zstd` or `zlib`.
        cname: String,
        /// Compression level (0–9).
        clevel: i32,
        /// The shuffle filter applied before compressing.
        shuffle: Shuffle,
    },
    /// numcodecs' Zstd: one Zstandard frame.
    Zstd,
    /// numcodecs' Zlib: one zlib stream.
    Zlib,
    /// numcodecs' GZip: one gzip stream.
    Gzip,
    /// numcodecs' LZ4: a 4-byte little-endian length, then one LZ4 block.
    Lz4,
}

/// The parsed `.zarray` of one array.
#[derive(Debug, Clone)]
pub struct ArrayMeta {
    /// Extent of each dimension, in elements.
    pub shape: Vec<usize>,
    /// Chunk extent along each dimension, in elements (same rank as `shape`).
    pub chunks: Vec<usize>,
    /// The element type.
    pub dtype: DType,
    /// Whether the stored bytes are big-endian.
    pub big_endian: bool,
    /// `true` for `F` (column-major) order inside each chunk.
    pub fortran_order: bool,
    /// The fill value for missing chunks, as stored (`null`, a number, `"NaN"`, ...).
    pub fill_value: Value,
    /// The compressor of every chunk; `None` when chunks are stored raw.
    pub compressor: Option<Compressor>,
    /// The separator between chunk indices in chunk file names (`.` or `/`).
    pub dimension_separator: char,
}

impl ArrayMeta {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Parses `.zarray` JSON; `path` only names the array in errors.
    pub fn parse(json: &[u8], path: &Path) -> Result<ArrayMeta> {
        let bad = |reason: String| Error::InvalidMetadata {
            path: path.to_path_buf(),
            reason,
        };
        let v: Value = serde_json::from_slice(json).map_err(|e| bad(format!("not JSON: {e}")))?;
        let obj = v
            .as_object()
            .ok_or_else(|| bad("not a JSON object".into()))?;
        match obj.get("zarr_format").and_then(Value::as_u64) {
            Some(2) => {}
            other => return Err(bad(format!("zarr_format {other:?}, expected 2"))),
        }
        let dims = |key: &str| -> Result<Vec<usize>> {
            obj.get(key)
                .and_then(Value::as_array)
                .ok_or_else(|| bad(format!("missing or non-list `{key}`")))?
                .iter()
                .map(|d| {
                    d.as_u64()
                        .and_then(|d| usize::try_from(d).ok())
                        .ok_or_else(|| bad(format!("`{key}` holds a non-integer {d}")))
                })
                .collect()
        };
        let shape = dims("shape")?;
        let chunks = dims("chunks")?;
        if shape.len() != chunks.len() {
            return Err(bad(format!(
                "shape {shape:?} and chunks {chunks:?} differ in rank"
            )));
        }
        if chunks.contains(&0) {
            return Err(bad(format!("zero chunk length in {chunks:?}")));
        }
        let dtype_str = obj.get("dtype").and_then(Value::as_str).ok_or_else(|| {
            bad("missing or non-string `dtype` (structured dtypes are not supported)".into())
        })?;
        let (dtype, big_endian) =
            DType::parse(dtype_str).ok_or_else(|| Error::UnsupportedCodec {
                path: path.to_path_buf(),
                codec: format!("dtype {dtype_str:?}"),
            })?;
        let elements = shape
            .iter()
            .chain(chunks.iter())
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .and_then(|n| n.checked_mul(dtype.size()));
        if elements.is_none() {
            return Err(bad(format!(
                "shape {shape:?} × chunks {chunks:?} overflows"
            )));
        }
        let fortran_order = match obj.get("order").and_then(Value::as_str) {
            Some("C") => false,
            Some("F") => true,
            other => return Err(bad(format!("order {other:?}, expected \"C\" or \"F\""))),
        };
        match obj.get("filters") {
            None | Some(Value::Null) => {}
            Some(Value::Array(f)) if f.is_empty() => {}
            Some(f) => {
                return Err(Error::UnsupportedCodec {
                    path: path.to_path_buf(),
                    codec: format!("filters {f}"),
                })
            }
        }
        let compressor = match obj.get("compressor") {
            None | Some(Value::Null) => None,
            Some(c) => Some(parse_compressor(c, path)?),
        };
        let dimension_separator = match obj.get("dimension_separator").and_then(Value::as_str) {
            None | Some(".") => '.',
            Some("/") => '/',
            Some(other) => return Err(bad(format!("dimension_separator {other:?}"))),
        };
        let fill_value = obj.get("fill_value").cloned().unwrap_or(Value::Null);
        match &fill_value {
            Value::Null | Value::Number(_) | Value::Bool(_) => {}
            Value::String(s) if ["NaN", "Infinity", "-Infinity"].contains(&s.as_str()) => {}
            other => return Err(bad(format!("fill_value {other} is not a number"))),
        }
        // A chunk is allocated whole when it is missing too: bound it before anything is read.
        let chunk_bytes = chunks
            .iter()
            .try_fold(dtype.size(), |acc, &c| acc.checked_mul(c))
            .filter(|&n| n <= MAX_CHUNK_BYTES);
        if chunk_bytes.is_none() {
            return Err(bad(format!("chunks {chunks:?} are too large")));
        }
        Ok(ArrayMeta {
            shape,
            chunks,
            dtype,
            big_endian,
            fortran_order,
            fill_value,
            compressor,
            dimension_separator,
        })
    }

    fn chunk_bytes(&self) -> usize {
        self.chunks.iter().product::<usize>() * self.dtype.size()
    }

    /// One element of the fill value, little-endian.
    fn fill_bytes(&self) -> Vec<u8> {
        let v = &self.fill_value;
        let as_f64 = match v {
            Value::Number(n) => n.as_f64().unwrap_or(0.0),
            Value::String(s) if s == "NaN" => f64::NAN,
            Value::String(s) if s == "Infinity" => f64::INFINITY,
            Value::String(s) if s == "-Infinity" => f64::NEG_INFINITY,
            Value::Bool(b) => f64::from(u8::from(*b)),
            _ => 0.0,
        };
        let as_i64 = match v {
            Value::Number(n) => n.as_i64().unwrap_or(as_f64 as i64),
            _ => as_f64 as i64,
        };
        match self.dtype {
            DType::Bool | DType::U8 | DType::I8 => vec![as_i64 as u8],
            DType::U16 | DType::I16 => (as_i64 as u16).to_le_bytes().to_vec(),
            DType::U32 | DType::I32 => (as_i64 as u32).to_le_bytes().to_vec(),
            DType::U64 => match v {
                Value::Number(n) => n.as_u64().unwrap_or(as_i64 as u64).to_le_bytes().to_vec(),
                _ => (as_i64 as u64).to_le_bytes().to_vec(),
            },
            DType::I64 => as_i64.to_le_bytes().to_vec(),
            DType::F16 => half::f16::from_f64(as_f64).to_le_bytes().to_vec(),
            DType::F32 => (as_f64 as f32).to_le_bytes().to_vec(),
            DType::F64 => as_f64.to_le_bytes().to_vec(),
        }
    }
}

fn parse_compressor(c: &Value, path: &Path) -> Result<Compressor> {
    let unsupported = |codec: String| Error::UnsupportedCodec {
        path: path.to_path_buf(),
        codec,
    };
    let id = c
        .get("id")
        .and_then(Value::as_str)
        .ok_or_else(|| Error::InvalidMetadata {
            path: path.to_path_buf(),
            reason: format!("compressor without an `id`: {c}"),
        })?;
    Ok(match id {
        "blosc" => {
            let cname = c
                .get("cname")
                .and_then(Value::as_str)
                .unwrap_or("lz4")
                .to_string();
            if !matches!(cname.as_str(), "lz4" | "lz4hc" | "zstd" | "zlib") {
                return Err(unsupported(format!("blosc cname {cname:?}")));
            }
            let shuffle = match c.get("shuffle").and_then(Value::as_i64).unwrap_or(1) {
                0 => Shuffle::None,
                1 => Shuffle::Byte,
                2 => Shuffle::Bit,
                // -1 is numcodecs' AUTOSHUFFLE: the frame header says what was applied.
                -1 => Shuffle::Byte,
                s => return Err(unsupported(format!("blosc shuffle {s}"))),
            };
            let clevel = c.get("clevel").and_then(Value::as_i64).unwrap_or(5) as i32;
            Compressor::Blosc {
                cname,
                clevel,
                shuffle,
            }
        }
        "zstd" => Compressor::Zstd,
        "zlib" => Compressor::Zlib,
        "gzip" => Compressor::Gzip,
        "lz4" => Compressor::Lz4,
        other => return Err(unsupported(format!("compressor {other:?}"))),
    })
}

/// Decodes one stored chunk into exactly `expected` bytes (still in stored byte order and chunk order).
pub fn decode_chunk(meta: &ArrayMeta, raw: &[u8], path: &Path) -> Result<Vec<u8>> {
    let expected = meta.chunk_bytes();
    let corrupt = |reason: String| Error::CorruptChunk {
        path: path.to_path_buf(),
        reason,
    };
    let out = match &meta.compressor {
        None => raw.to_vec(),
        Some(Compressor::Blosc { .. }) => blosc_decompress(raw, expected).map_err(|e| match e {
            BloscError::Corrupt(r) => corrupt(r),
            BloscError::Unsupported(codec) => Error::UnsupportedCodec {
                path: path.to_path_buf(),
                codec,
            },
        })?,
        Some(Compressor::Zstd) => zstd_decompress(raw, expected).map_err(corrupt)?,
        Some(Compressor::Zlib) => {
            read_bounded(flate2::read::ZlibDecoder::new(raw), expected).map_err(corrupt)?
        }
        Some(Compressor::Gzip) => {
            read_bounded(flate2::read::GzDecoder::new(raw), expected).map_err(corrupt)?
        }
        Some(Compressor::Lz4) => {
            let (len, block) = split_u32(raw)
                .ok_or_else(|| corrupt("LZ4 chunk shorter than its 4-byte header".into()))?;
            if len as usize != expected {
                return Err(corrupt(format!(
                    "LZ4 header says {len} bytes, chunk holds {expected}"
                )));
            }
            let mut out = vec![0u8; expected];
            let n = lz4_flex::block::decompress_into(block, &mut out)
                .map_err(|e| corrupt(format!("lz4: {e}")))?;
            if n != expected {
                return Err(corrupt(format!("lz4 gave {n} bytes, expected {expected}")));
            }
            out
        }
    };
    if out.len() != expected {
        return Err(corrupt(format!(
            "decoded {} bytes, expected {expected}",
            out.len()
        )));
    }
    Ok(out)
}

fn split_u32(raw: &[u8]) -> Option<(u32, &[u8])> {
    let head: [u8; 4] = raw.get(..4)?.try_into().ok()?;
    Some((u32::from_le_bytes(head), &raw[4..]))
}

fn read_bounded(
    reader: impl std::io::Read,
    expected: usize,
) -> std::result::Result<Vec<u8>, String> {
    use std::io::Read;
    let mut out = Vec::with_capacity(expected);
    // One byte more than expected reveals an over-long stream without reading it all.
    let n = reader
        .take(expected as u64 + 1)
        .read_to_end(&mut out)
        .map_err(|e| e.to_string())?;
    if n != expected {
        return Err(format!(
            "stream decodes to {} bytes, expected {expected}",
            n
        ));
    }
    Ok(out)
}

fn zstd_decompress(src: &[u8], expected: usize) -> std::result::Result<Vec<u8>, String> {
    let mut out = vec![0u8; expected];
    let mut dec = zstd::bulk::Decompressor::new().map_err(|e| e.to_string())?;
    let n = dec
        .decompress_to_buffer(src, &mut out[..])
        .map_err(|e| format!("zstd: {e}"))?;
    if n != expected {
        return Err(format!("zstd gave {n} bytes, expected {expected}"));
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------------------------
// Blosc 1.x frames
// ---------------------------------------------------------------------------------------------------------------

const BLOSC_HEADER: usize = 16;
const BLOSC_DOSHUFFLE: u8 = 0x01;
const BLOSC_MEMCPYED: u8 = 0x02;
const BLOSC_DOBITSHUFFLE: u8 = 0x04;
const BLOSC_NOSPLIT: u8 = 0x10;
const BLOSC_FORMAT_LZ4: u8 = 1;
const BLOSC_FORMAT_ZLIB: u8 = 3;
const BLOSC_FORMAT_ZSTD: u8 = 4;

enum BloscError {
    Corrupt(String),
    Unsupported(String),
}

fn le_u32(src: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(src.get(at..at + 4)?.try_into().ok()?))
}

/// Decompresses one Blosc 1.x frame (c-blosc's format version 2), which must hold exactly `expected` bytes.
fn blosc_decompress(src: &[u8], expected: usize) -> std::result::Result<Vec<u8>, BloscError> {
    use BloscError::Corrupt;
    if src.len() < BLOSC_HEADER {
        return Err(Corrupt(format!(
            "blosc frame of {} bytes is shorter than its header",
            src.len()
        )));
    }
    let version = src[0];
    let flags = src[2];
    let typesize = usize::from(src[3]).max(1);
    let nbytes = le_u32(src, 4).unwrap_or(0) as usize;
    let blocksize = le_u32(src, 8).unwrap_or(0) as usize;
    let cbytes = le_u32(src, 12).unwrap_or(0) as usize;
    if nbytes != expected {
        return Err(Corrupt(format!(
            "blosc header says {nbytes} bytes, chunk holds {expected}"
        )));
    }
    if nbytes > MAX_CHUNK_BYTES {
        return Err(Corrupt(format!("blosc frame claims {nbytes} bytes")));
    }
    if cbytes > src.len() {
        return Err(Corrupt(format!(
            "truncated: blosc header says {cbytes} bytes, file has {}",
            src.len()
        )));
    }
    if cbytes < BLOSC_HEADER {
        return Err(Corrupt(format!(
            "blosc compressed size {cbytes} is below the header size"
        )));
    }
    let src = &src[..cbytes];
    if nbytes == 0 {
        return Ok(Vec::new());
    }
    if flags & BLOSC_MEMCPYED != 0 {
        return src
            .get(BLOSC_HEADER..BLOSC_HEADER + nbytes)
            .map(<[u8]>::to_vec)
            .ok_or_else(|| Corrupt("truncated memcpy'd blosc frame".into()));
    }
    if blocksize == 0 || blocksize > nbytes {
        // c-blosc clamps the block to the buffer; 0 would never advance.
        return Err(Corrupt(format!(
            "blosc blocksize {blocksize} for {nbytes} bytes"
        )));
    }
    let codec = flags >> 5;
    if !matches!(
        codec,
        BLOSC_FORMAT_LZ4 | BLOSC_FORMAT_ZLIB | BLOSC_FORMAT_ZSTD
    ) {
        let name = match codec {
            0 => "blosclz".to_string(),
            2 => "snappy".to_string(),
            c => format!("format code {c}"),
        };
        return Err(BloscError::Unsupported(format!("blosc compressor {name}")));
    }
    let nblocks = nbytes.div_ceil(blocksize);
    let leftover = nbytes % blocksize;
    let mut out = vec![0u8; nbytes];
    let mut tmp = vec![0u8; blocksize];
    for (j, dest) in out.chunks_mut(blocksize).enumerate() {
        let bstart = le_u32(src, BLOSC_HEADER + 4 * j)
            .ok_or_else(|| Corrupt(format!("truncated block table ({nblocks} blocks)")))?
            as usize;
        let is_leftover = j == nblocks - 1 && leftover > 0;
        let bsize = dest.len();
        let shuffled = (flags & BLOSC_DOSHUFFLE != 0 && typesize > 1)
            || (flags & BLOSC_DOBITSHUFFLE != 0 && bsize >= typesize);
        let nsplits = if flags & BLOSC_NOSPLIT == 0 && !is_leftover && bsize % typesize == 0 {
            typesize
        } else {
            1
        };
        let neblock = bsize / nsplits;
        let target: &mut [u8] = if shuffled { &mut tmp[..bsize] } else { dest };
        let mut pos = bstart;
        for split in target.chunks_mut(neblock.max(1)) {
            let csize =
                le_u32(src, pos).ok_or_else(|| Corrupt(format!("truncated block {j}")))? as usize;
            pos += 4;
            let data = src
                .get(pos..pos.saturating_add(csize))
                .ok_or_else(|| Corrupt(format!("block {j} runs past the frame end")))?;
            pos += csize;
            if csize == split.len() {
                split.copy_from_slice(data);
                continue;
            }
            let n = match codec {
                BLOSC_FORMAT_LZ4 => lz4_flex::block::decompress_into(data, split)
                    .map_err(|e| Corrupt(format!("lz4 block {j}: {e}")))?,
                BLOSC_FORMAT_ZSTD => zstd::bulk::Decompressor::new()
                    .and_then(|mut d| d.decompress_to_buffer(data, &mut *split))
                    .map_err(|e| Corrupt(format!("zstd block {j}: {e}")))?,
                _ => {
                    let v = read_bounded(flate2::read::ZlibDecoder::new(data), split.len())
                        .map_err(|e| Corrupt(format!("zlib block {j}: {e}")))?;
                    split.copy_from_slice(&v);
                    v.len()
                }
            };
            if n != split.len() {
                return Err(Corrupt(format!(
                    "block {j} decoded to {n} bytes, expected {}",
                    split.len()
                )));
            }
        }
        if shuffled {
            if flags & BLOSC_DOSHUFFLE != 0 {
                byte_unshuffle(&tmp[..bsize], dest, typesize);
            } else {
                bit_unshuffle(&tmp[..bsize], dest, typesize, version);
            }
        }
    }
    Ok(out)
}

/// Blosc byte shuffle: byte `k` of element `i` is stored at `k·n + i`; trailing bytes are stored as they are.
fn byte_shuffle(src: &[u8], dest: &mut [u8], typesize: usize) {
    let n = src.len() / typesize;
    for i in 0..n {
        for k in 0..typesize {
            dest[k * n + i] = src[i * typesize + k];
        }
    }
    dest[n * typesize..].copy_from_slice(&src[n * typesize..]);
}

fn byte_unshuffle(src: &[u8], dest: &mut [u8], typesize: usize) {
    let n = src.len() / typesize;
    for i in 0..n {
        for k in 0..typesize {
            dest[i * typesize + k] = src[k * n + i];
        }
    }
    dest[n * typesize..].copy_from_slice(&src[n * typesize..]);
}

/// How many leading elements of a block of `bsize` bytes the bit shuffle covers. c-blosc's format version 2
/// (every 1.x release) shuffles a block only when its element count is a multiple of 8 and stores it as it is
/// otherwise; version 3 shuffles the largest multiple of 8 and stores the rest as it is.
fn bitshuffled_elements(bsize: usize, typesize: usize, version: u8) -> usize {
    let n = bsize / typesize;
    if version <= 2 {
        if n.is_multiple_of(8) {
            n
        } else {
            0
        }
    } else {
        n - n % 8
    }
}

/// Transposes an 8×8 bit matrix held as 8 bytes (byte r = row r, bit c = column c), Hacker's Delight §7-3.
fn transpose8(mut x: u64) -> u64 {
    let mut t = (x ^ (x >> 7)) & 0x00AA_00AA_00AA_00AA;
    x ^= t ^ (t << 7);
    t = (x ^ (x >> 14)) & 0x0000_CCCC_0000_CCCC;
    x ^= t ^ (t << 14);
    t = (x ^ (x >> 28)) & 0x0000_0000_F0F0_F0F0;
    x ^ t ^ (t << 28)
}

/// Bitshuffle (Masui et al.): bit row `8k + b` holds bit `b` of byte `k` of every element, LSB first. Eight
/// elements × eight bit rows at a time are one 8×8 bit transpose.
fn bit_shuffle(src: &[u8], dest: &mut [u8], typesize: usize, version: u8) {
    let n = bitshuffled_elements(src.len(), typesize, version);
    let row = n / 8;
    for k in 0..typesize {
        for i8 in 0..row {
            let x = (0..8).fold(0u64, |x, m| {
                x | u64::from(src[(8 * i8 + m) * typesize + k]) << (8 * m)
            });
            let y = transpose8(x);
            for b in 0..8 {
                dest[(8 * k + b) * row + i8] = (y >> (8 * b)) as u8;
            }
        }
    }
    dest[n * typesize..].copy_from_slice(&src[n * typesize..]);
}

fn bit_unshuffle(src: &[u8], dest: &mut [u8], typesize: usize, version: u8) {
    let n = bitshuffled_elements(src.len(), typesize, version);
    let row = n / 8;
    for k in 0..typesize {
        for i8 in 0..row {
            let x = (0..8).fold(0u64, |x, b| {
                x | u64::from(src[(8 * k + b) * row + i8]) << (8 * b)
            });
            let y = transpose8(x);
            for m in 0..8 {
                dest[(8 * i8 + m) * typesize + k] = (y >> (8 * m)) as u8;
            }
        }
    }
    dest[n * typesize..].copy_from_slice(&src[n * typesize..]);
}

/// Compresses `data` into one Blosc 1.x frame: zstd at `clevel`, bit-shuffled with `typesize`, blocks of at most
/// 256 KiB, no splits — what `numcodecs.Blosc(cname='zstd', clevel, shuffle=BITSHUFFLE)` writes.
pub fn blosc_compress_zstd_bitshuffle(data: &[u8], typesize: usize, clevel: i32) -> Vec<u8> {
    const VERSION: u8 = 2;
    const ZSTD_VERSION_FORMAT: u8 = 1;
    let typesize = typesize.clamp(1, 255);
    let nbytes = data.len();
    // A multiple of 8 elements, so every full block is shuffled.
    let unit = 8 * typesize;
    let blocksize = if nbytes <= 256 * 1024 {
        nbytes
    } else {
        (256 * 1024 / unit).max(1) * unit
    };
    let flags = BLOSC_DOBITSHUFFLE | BLOSC_NOSPLIT | (BLOSC_FORMAT_ZSTD << 5);
    let header = |flags: u8, cbytes: usize| {
        let mut h = vec![VERSION, ZSTD_VERSION_FORMAT, flags, typesize as u8];
        h.extend_from_slice(&(nbytes as u32).to_le_bytes());
        h.extend_from_slice(&(blocksize as u32).to_le_bytes());
        h.extend_from_slice(&(cbytes as u32).to_le_bytes());
        h
    };
    let memcpy_frame = || {
        let mut f = header(flags | BLOSC_MEMCPYED, BLOSC_HEADER + nbytes);
        f.extend_from_slice(data);
        f
    };
    if nbytes == 0 {
        return header(flags, BLOSC_HEADER);
    }
    let nblocks = nbytes.div_ceil(blocksize);
    let mut body = Vec::new();
    let mut starts = Vec::with_capacity(nblocks);
    let table_end = BLOSC_HEADER + 4 * nblocks;
    let mut shuffled = vec![0u8; blocksize];
    for block in data.chunks(blocksize) {
        starts.push(table_end + body.len());
        let bsize = block.len();
        let src: &[u8] = if bsize >= typesize {
            bit_shuffle(block, &mut shuffled[..bsize], typesize, VERSION);
            &shuffled[..bsize]
        } else {
            block
        };
        let compressed = zstd::bulk::compress(src, clevel).unwrap_or_default();
        if compressed.is_empty() || compressed.len() >= bsize {
            body.extend_from_slice(&(bsize as u32).to_le_bytes());
            body.extend_from_slice(src);
        } else {
            body.extend_from_slice(&(compressed.len() as u32).to_le_bytes());
            body.extend_from_slice(&compressed);
        }
    }
    let cbytes = table_end + body.len();
    if cbytes >= BLOSC_HEADER + nbytes {
        return memcpy_frame();
    }
    let mut frame = header(flags, cbytes);
    for s in starts {
        frame.extend_from_slice(&(s as u32).to_le_bytes());
    }
    frame.extend_from_slice(&body);
    frame
}

/// Blosc byte-shuffle frames with lz4, as zarr-python's default compressor writes them (used in tests of the
/// reader's split-block path; the crate's writer uses zstd + bit shuffle).
pub fn blosc_compress_lz4_byteshuffle(data: &[u8], typesize: usize) -> Vec<u8> {
    let typesize = typesize.clamp(1, 255);
    let nbytes = data.len();
    let blocksize = if nbytes <= 64 * 1024 {
        nbytes
    } else {
        64 * 1024 / typesize * typesize
    };
    let flags = BLOSC_DOSHUFFLE | (BLOSC_FORMAT_LZ4 << 5);
    let mut h = vec![2u8, 1, flags, typesize as u8];
    h.extend_from_slice(&(nbytes as u32).to_le_bytes());
    h.extend_from_slice(&(blocksize.max(1) as u32).to_le_bytes());
    if nbytes == 0 {
        h.extend_from_slice(&(BLOSC_HEADER as u32).to_le_bytes());
        return h;
    }
    let nblocks = nbytes.div_ceil(blocksize);
    let table_end = BLOSC_HEADER + 4 * nblocks;
    let leftover = nbytes % blocksize;
    let mut body = Vec::new();
    let mut starts = Vec::new();
    let mut tmp = vec![0u8; blocksize];
    for (j, block) in data.chunks(blocksize).enumerate() {
        starts.push(table_end + body.len());
        let is_leftover = j == nblocks - 1 && leftover > 0;
        let src: &[u8] = if typesize > 1 {
            byte_shuffle(block, &mut tmp[..block.len()], typesize);
            &tmp[..block.len()]
        } else {
            block
        };
        let nsplits = if !is_leftover && block.len() % typesize == 0 {
            typesize
        } else {
            1
        };
        for split in src.chunks(block.len() / nsplits) {
            let c = lz4_flex::block::compress(split);
            if c.len() >= split.len() {
                body.extend_from_slice(&(split.len() as u32).to_le_bytes());
                body.extend_from_slice(split);
            } else {
                body.extend_from_slice(&(c.len() as u32).to_le_bytes());
                body.extend_from_slice(&c);
            }
        }
    }
    h.extend_from_slice(&((table_end + body.len()) as u32).to_le_bytes());
    for s in starts {
        h.extend_from_slice(&(s as u32).to_le_bytes());
    }
    h.extend_from_slice(&body);
    h
}

// ---------------------------------------------------------------------------------------------------------------
// Arrays on disk
// ---------------------------------------------------------------------------------------------------------------

/// An array's decoded contents: little-endian bytes of the whole array in C order.
#[derive(Debug, Clone)]
pub struct ArrayData {
    /// The array's parsed `.zarray` (`big_endian` and `fortran_order` describe the stored chunks, not `bytes`).
    pub meta: ArrayMeta,
    /// The whole array's elements, little-endian, in C order.
    pub bytes: Vec<u8>,
    /// The array's folder (used in error messages).
    pub path: PathBuf,
}

/// Reads a whole zarr v2 array from the directory `path` (missing chunks read as the fill value, as zarr does).
pub fn read_array(path: &Path) -> Result<ArrayData> {
    read_array_with(path, false)
}

/// [`read_array`], but a missing chunk is an error ([`Error::Missing`], kind `"chunk"`) instead of the fill
/// value: for data that must be there (a frame's points, NOCS, mesh), where a fill of zeros would be a silent
/// cloud of zeros.
pub fn read_array_complete(path: &Path) -> Result<ArrayData> {
    read_array_with(path, true)
}

fn read_array_with(path: &Path, complete: bool) -> Result<ArrayData> {
    let zarray = path.join(".zarray");
    let json = std::fs::read(&zarray).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Error::Missing {
            kind: "array",
            path: path.to_path_buf(),
        },
        _ => Error::io(&zarray, e),
    })?;
    let meta = ArrayMeta::parse(&json, &zarray)?;
    let bytes = assemble(&meta, path, |chunk_path| match std::fs::read(chunk_path) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && complete => Err(Error::Missing {
            kind: "chunk",
            path: chunk_path.to_path_buf(),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(chunk_path, e)),
    })?;
    Ok(ArrayData {
        meta,
        bytes,
        path: path.to_path_buf(),
    })
}

/// Decodes an array from its `.zarray` JSON and a chunk source (`None` = missing chunk). The core of
/// [`read_array`], separated so the fuzz target can drive it from memory.
pub fn assemble(
    meta: &ArrayMeta,
    base: &Path,
    mut chunk: impl FnMut(&Path) -> Result<Option<Vec<u8>>>,
) -> Result<Vec<u8>> {
    let esize = meta.dtype.size();
    let total = meta
        .len()
        .checked_mul(esize)
        .filter(|&n| n <= MAX_CHUNK_BYTES);
    let total = total.ok_or_else(|| Error::InvalidMetadata {
        path: base.to_path_buf(),
        reason: format!("array of shape {:?} is too large", meta.shape),
    })?;
    let rank = meta.shape.len();
    let mut out = vec![0u8; total];
    if total == 0 {
        return Ok(out);
    }
    let grid: Vec<usize> = meta
        .shape
        .iter()
        .zip(&meta.chunks)
        .map(|(s, c)| s.div_ceil(*c))
        .collect();
    let nchunks: usize = grid.iter().product();
    // Real VR-Folding arrays have a few thousand chunks at most; millions of tiny missing chunks would take minutes.
    if nchunks > (1 << 20) {
        return Err(Error::InvalidMetadata {
            path: base.to_path_buf(),
            reason: format!("{nchunks} chunks"),
        });
    }
    let fill = meta.fill_bytes();
    let chunk_len: usize = meta.chunks.iter().product();
    let mut idx = vec![0usize; rank];
    for _ in 0..nchunks {
        let key = if rank == 0 {
            "0".to_string()
        } else {
            idx.iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(&meta.dimension_separator.to_string())
        };
        let chunk_path = base.join(&key);
        let decoded = match chunk(&chunk_path)? {
            Some(raw) => {
                let mut d = decode_chunk(meta, &raw, &chunk_path)?;
                if meta.big_endian {
                    d.chunks_mut(esize).for_each(<[u8]>::reverse);
                }
                if meta.fortran_order {
                    d = fortran_to_c(&d, &meta.chunks, esize);
                }
                d
            }
            None => fill.repeat(chunk_len),
        };
        copy_chunk(&decoded, &mut out, meta, &idx, esize);
        // Next chunk index, last axis fastest.
        for ax in (0..rank).rev() {
            idx[ax] += 1;
            if idx[ax] < grid[ax] {
                break;
            }
            idx[ax] = 0;
        }
    }
    Ok(out)
}

/// Reorders a Fortran-order chunk into C order.
fn fortran_to_c(src: &[u8], dims: &[usize], esize: usize) -> Vec<u8> {
    let n: usize = dims.iter().product();
    let mut out = vec![0u8; src.len()];
    let rank = dims.len();
    let mut c_idx = vec![0usize; rank];
    for c_lin in 0..n {
        // Fortran linear index of the same multi-index: first axis fastest.
        let mut f_lin = 0;
        for ax in (0..rank).rev() {
            f_lin = f_lin * dims[ax] + c_idx[ax];
        }
        out[c_lin * esize..(c_lin + 1) * esize]
            .copy_from_slice(&src[f_lin * esize..(f_lin + 1) * esize]);
        for ax in (0..rank).rev() {
            c_idx[ax] += 1;
            if c_idx[ax] < dims[ax] {
                break;
            }
            c_idx[ax] = 0;
        }
    }
    out
}

/// Copies the in-bounds part of a decoded C-order chunk at grid index `idx` into the C-order array `out`.
fn copy_chunk(chunk: &[u8], out: &mut [u8], meta: &ArrayMeta, idx: &[usize], esize: usize) {
    let rank = meta.shape.len();
    if rank == 0 {
        out.copy_from_slice(&chunk[..esize]);
        return;
    }
    let origin: Vec<usize> = idx.iter().zip(&meta.chunks).map(|(i, c)| i * c).collect();
    let extent: Vec<usize> = (0..rank)
        .map(|a| meta.chunks[a].min(meta.shape[a] - origin[a]))
        .collect();
    let row = extent[rank - 1] * esize;
    let rows: usize = extent[..rank - 1].iter().product();
    let mut r_idx = vec![0usize; rank - 1];
    for _ in 0..rows {
        let (mut src_off, mut dst_off) = (0usize, 0usize);
        for ax in 0..rank - 1 {
            src_off = src_off * meta.chunks[ax] + r_idx[ax];
            dst_off = dst_off * meta.shape[ax] + origin[ax] + r_idx[ax];
        }
        src_off = src_off * meta.chunks[rank - 1] * esize;
        dst_off = (dst_off * meta.shape[rank - 1] + origin[rank - 1]) * esize;
        out[dst_off..dst_off + row].copy_from_slice(&chunk[src_off..src_off + row]);
        for ax in (0..rank - 1).rev() {
            r_idx[ax] += 1;
            if r_idx[ax] < extent[ax] {
                break;
            }
            r_idx[ax] = 0;
        }
    }
}

impl ArrayData {
    fn wrong_dtype(&self, expected: &str) -> Error {
        Error::WrongDtype {
            path: self.path.clone(),
            expected: expected.to_string(),
            found: self.meta.dtype.numpy_str().to_string(),
        }
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.meta.shape
    }

    /// Values of a float array (f16 and f64 are converted) as f32.
    pub fn to_f32(&self) -> Result<Vec<f32>> {
        let b = &self.bytes;
        Ok(match self.meta.dtype {
            DType::F16 => b
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            DType::F32 => b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            DType::F64 => b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            _ => return Err(self.wrong_dtype("a float dtype (<f2, <f4, <f8)")),
        })
    }

    /// Values of a float array as f64.
    pub fn to_f64(&self) -> Result<Vec<f64>> {
        if self.meta.dtype == DType::F64 {
            return Ok(self
                .bytes
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                .collect());
        }
        Ok(self.to_f32()?.into_iter().map(f64::from).collect())
    }

    /// Values of an integer array (any width, signed or unsigned) as i64; u64 above `i64::MAX` is an error.
    pub fn to_i64(&self) -> Result<Vec<i64>> {
        let b = &self.bytes;
        let v: Vec<i64> = match self.meta.dtype {
            DType::U8 | DType::Bool => b.iter().map(|&x| i64::from(x)).collect(),
            DType::I8 => b.iter().map(|&x| i64::from(x as i8)).collect(),
            DType::U16 => b
                .chunks_exact(2)
                .map(|c| i64::from(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            DType::I16 => b
                .chunks_exact(2)
                .map(|c| i64::from(i16::from_le_bytes([c[0], c[1]])))
                .collect(),
            DType::U32 => b
                .chunks_exact(4)
                .map(|c| i64::from(u32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                .collect(),
            DType::I32 => b
                .chunks_exact(4)
                .map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                .collect(),
            DType::I64 => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                .collect(),
            DType::U64 => {
                let mut v = Vec::with_capacity(b.len() / 8);
                for c in b.chunks_exact(8) {
                    let x = u64::from_le_bytes(c.try_into().unwrap_or([0; 8]));
                    v.push(
                        i64::try_from(x).map_err(|_| self.wrong_dtype("integers that fit i64"))?,
                    );
                }
                v
            }
            _ => return Err(self.wrong_dtype("an integer dtype")),
        };
        Ok(v)
    }

    /// Values of an integer array as i32, failing if one does not fit.
    pub fn to_i32(&self) -> Result<Vec<i32>> {
        self.to_i64()?
            .into_iter()
            .map(|x| i32::try_from(x).map_err(|_| self.wrong_dtype("integers that fit i32")))
            .collect()
    }

    /// Values of a `|u1` or `|b1` array.
    pub fn to_u8(&self) -> Result<Vec<u8>> {
        match self.meta.dtype {
            DType::U8 | DType::Bool => Ok(self.bytes.clone()),
            _ => Err(self.wrong_dtype("|u1")),
        }
    }

    /// Checks that the array is `(n, cols)` and returns `n`.
    pub fn rows_of(&self, cols: usize) -> Result<usize> {
        match self.meta.shape.as_slice() {
            [n, c] if *c == cols => Ok(*n),
            [0] if cols > 0 => Ok(0),
            _ => Err(Error::WrongShape {
                path: self.path.clone(),
                expected: format!("(N, {cols})"),
                found: self.meta.shape.clone(),
            }),
        }
    }

    /// Checks that the array is one-dimensional and returns its length.
    pub fn len_1d(&self) -> Result<usize> {
        match self.meta.shape.as_slice() {
            [n] => Ok(*n),
            _ => Err(Error::WrongShape {
                path: self.path.clone(),
                expected: "(N,)".into(),
                found: self.meta.shape.clone(),
            }),
        }
    }

    /// `(n, 3)` float rows.
    pub fn to_vec3_f32(&self) -> Result<Vec<[f32; 3]>> {
        self.rows_of(3)?;
        Ok(self
            .to_f32()?
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect())
    }
}

// ---------------------------------------------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------------------------------------------

/// Elements that can be written as a zarr array.
pub trait Element: Copy {
    /// The zarr dtype this Rust type is written as.
    const DTYPE: DType;
    /// Appends the value's little-endian bytes to `out`.
    fn put_le(self, out: &mut Vec<u8>);
}

macro_rules! element {
    ($t:ty, $d:expr) => {
        impl Element for $t {
            const DTYPE: DType = $d;
            fn put_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        }
    };
}
element!(u8, DType::U8);
element!(i32, DType::I32);
element!(i64, DType::I64);
element!(f32, DType::F32);
element!(f64, DType::F64);
element!(half::f16, DType::F16);

fn write_json(path: &Path, value: &Value) -> Result<()> {
    let mut buf = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut buf, fmt);
    serde::Serialize::serialize(value, &mut ser)?;
    std::fs::write(path, buf).map_err(|e| Error::io(path, e))
}

/// Creates a zarr v2 group (`.zgroup`, and `.zattrs` when `attrs` is given) at `path`.
pub fn write_group(path: &Path, attrs: Option<&serde_json::Map<String, Value>>) -> Result<()> {
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))?;
    write_json(
        &path.join(".zgroup"),
        &serde_json::json!({ "zarr_format": 2 }),
    )?;
    if let Some(attrs) = attrs {
        write_json(&path.join(".zattrs"), &Value::Object(attrs.clone()))?;
    }
    Ok(())
}

/// Writes `values` as a one-chunk array of `shape` at `path`, Blosc zstd clevel 6 with bit shuffle.
pub fn write_array<T: Element>(path: &Path, shape: &[usize], values: &[T]) -> Result<()> {
    let n: usize = shape.iter().product();
    if n != values.len() {
        return Err(Error::invalid(format!(
            "writing {}: shape {shape:?} holds {n} values, got {}",
            path.display(),
            values.len()
        )));
    }
    std::fs::create_dir_all(path).map_err(|e| Error::io(path, e))?;
    let fill = if T::DTYPE.is_float() {
        serde_json::json!(0.0)
    } else {
        serde_json::json!(0)
    };
    // A zero-length axis still needs a positive chunk length.
    let chunks: Vec<usize> = shape.iter().map(|&d| d.max(1)).collect();
    let meta = serde_json::json!({
        "chunks": chunks,
        "compressor": {"blocksize": 0, "clevel": 6, "cname": "zstd", "id": "blosc", "shuffle": 2},
        "dtype": T::DTYPE.numpy_str(),
        "fill_value": fill,
        "filters": null,
        "order": "C",
        "shape": shape,
        "zarr_format": 2,
    });
    write_json(&path.join(".zarray"), &meta)?;
    if n == 0 {
        return Ok(());
    }
    let mut raw = Vec::with_capacity(n * T::DTYPE.size());
    values.iter().for_each(|v| v.put_le(&mut raw));
    let key = if shape.is_empty() {
        "0".to_string()
    } else {
        vec!["0"; shape.len()].join(".")
    };
    let frame = blosc_compress_zstd_bitshuffle(&raw, T::DTYPE.size(), 6);
    let chunk = path.join(key);
    std::fs::write(&chunk, frame).map_err(|e| Error::io(&chunk, e))
}

/// The fuzz target's body (`fuzz/fuzz_targets/zarr_decode.rs`), here so `tests/fuzz_regressions.rs` replays
/// every input the fuzzer ever flagged. Byte 0 picks a mode. Mode 0: a little-endian u16 length, that many bytes
/// of `.zarray` JSON, the rest is every chunk's content. Other modes: a fixed, realistic `.zarray` (as
/// VR-Folding stores them) with the rest of the input as its one chunk, so the fuzzer spends its time in the
/// codecs. Returns whether the input decoded.
#[doc(hidden)]
pub fn fuzz_decode(data: &[u8]) -> bool {
    const METAS: [&str; 6] = [
        r#"{"chunks":[64,3],"compressor":{"blocksize":0,"clevel":6,"cname":"zstd","id":"blosc","shuffle":2},"dtype":"<f2","fill_value":0.0,"filters":null,"order":"C","shape":[64,3],"zarr_format":2}"#,
        r#"{"chunks":[64,3],"compressor":{"blocksize":0,"clevel":5,"cname":"lz4","id":"blosc","shuffle":1},"dtype":"<f4","fill_value":0.0,"filters":null,"order":"C","shape":[100,3],"zarr_format":2}"#,
        r#"{"chunks":[50],"compressor":{"id":"zstd","level":3},"dtype":"<i8","fill_value":0,"filters":null,"order":"C","shape":[50],"zarr_format":2}"#,
        r#"{"chunks":[7,4],"compressor":{"id":"zlib","level":5},"dtype":">u2","fill_value":0,"filters":null,"order":"F","shape":[9,4],"zarr_format":2}"#,
        r#"{"chunks":[20],"compressor":{"id":"lz4"},"dtype":"|u1","fill_value":0,"filters":null,"order":"C","shape":[20],"zarr_format":2}"#,
        r#"{"chunks":[33],"compressor":{"id":"gzip","level":5},"dtype":"<f8","fill_value":"NaN","filters":null,"order":"C","shape":[33],"zarr_format":2}"#,
    ];
    let Some((&mode, rest)) = data.split_first() else {
        return false;
    };
    let path = Path::new("fuzz/array");
    let (json, chunk): (&[u8], &[u8]) = if mode == 0 {
        if rest.len() < 2 {
            return false;
        }
        let n = usize::from(u16::from_le_bytes([rest[0], rest[1]])).min(rest.len() - 2);
        (&rest[2..2 + n], &rest[2 + n..])
    } else {
        (METAS[usize::from(mode) % METAS.len()].as_bytes(), rest)
    };
    let Ok(meta) = ArrayMeta::parse(json, path) else {
        return false;
    };
    // Bound the work a hostile header can ask for (the decoder itself refuses chunks over 2 GiB).
    if meta.len().saturating_mul(meta.dtype.size()) > 1 << 24 || meta.chunk_bytes() > 1 << 24 {
        return false;
    }
    assemble(&meta, path, |_| Ok(Some(chunk.to_vec()))).is_ok()
}

#[cfg(test)]
mod tests {
    #[test]
    fn dtype_strings_are_untrusted() {
        // The fuzzer's first find: a multi-byte first character.
        assert!(super::DType::parse("\u{8a}8").is_none());
        assert!(super::DType::parse("8\u{8a}").is_none());
        assert!(super::DType::parse("").is_none());
        assert_eq!(super::DType::parse(">f8"), Some((super::DType::F64, true)));
        assert_eq!(super::DType::parse("|u1"), Some((super::DType::U8, false)));
    }

    use super::*;

    #[test]
    fn shuffles_invert() {
        let data: Vec<u8> = (0..1003u32).map(|i| (i * 37 % 251) as u8).collect();
        for ts in [1, 2, 4, 8] {
            for version in [2, 3] {
                let mut s = vec![0; data.len()];
                let mut back = vec![0; data.len()];
                bit_shuffle(&data, &mut s, ts, version);
                bit_unshuffle(&s, &mut back, ts, version);
                assert_eq!(back, data, "bitshuffle typesize {ts} version {version}");
            }
            let mut s = vec![0; data.len()];
            let mut back = vec![0; data.len()];
            byte_shuffle(&data, &mut s, ts);
            byte_unshuffle(&s, &mut back, ts);
            assert_eq!(back, data);
        }
    }

    #[test]
    fn bitshuffle_layout() {
        // Eight u16 elements: element 3 = 0x0100 sets bit 0 of byte 1 → bit row 8, bit 3.
        let mut data = [0u8; 16];
        data[3 * 2 + 1] = 1;
        let mut s = [0u8; 16];
        bit_shuffle(&data, &mut s, 2, 2);
        let mut expect = [0u8; 16];
        expect[8] = 1 << 3;
        assert_eq!(s, expect);
    }

    #[test]
    fn blosc_round_trips() {
        for n in [0usize, 1, 7, 64, 1000, 300_001] {
            let data: Vec<u8> = (0..n).map(|i| ((i * 7) % 13) as u8).collect();
            for ts in [1, 2, 4, 8] {
                let z = blosc_compress_zstd_bitshuffle(&data, ts, 6);
                assert_eq!(
                    blosc_decompress(&z, n).ok().unwrap(),
                    data,
                    "zstd n={n} ts={ts}"
                );
                let l = blosc_compress_lz4_byteshuffle(&data, ts);
                assert_eq!(
                    blosc_decompress(&l, n).ok().unwrap(),
                    data,
                    "lz4 n={n} ts={ts}"
                );
            }
        }
    }

    #[test]
    fn corrupt_frames_are_errors() {
        let data: Vec<u8> = (0..4096u32).map(|i| (i % 100) as u8).collect();
        let z = blosc_compress_zstd_bitshuffle(&data, 4, 6);
        for cut in [0, 5, 16, 20, z.len() - 1] {
            assert!(
                blosc_decompress(&z[..cut], data.len()).is_err(),
                "cut at {cut}"
            );
        }
        assert!(blosc_decompress(&z, data.len() + 1).is_err());
        let mut bad = z.clone();
        let last = bad.len() - 10;
        bad[last] ^= 0xff;
        // Flipped payload bytes either fail to decode or decode to different bytes; never panic.
        if let Ok(v) = blosc_decompress(&bad, data.len()) {
            assert_ne!(v, data);
        }
    }
}
