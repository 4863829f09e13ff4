//! The crate's error type. Every fallible public function returns [`Result`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Everything that can go wrong in gaptdar, each variant naming its cause (and the path, where there is one).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An I/O error while reading or writing `path`.
    #[error("I/O error at {path}: {source}")]
    Io {
        /// The file or folder being read or written.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// `path` is not a VR-Folding category root (no `.zgroup` with a `samples/` group).
    #[error("not a VR-Folding root: {path} ({reason})")]
    NotVrFoldingRoot {
        /// The folder that was opened as a root.
        path: PathBuf,
        /// Why it was rejected.
        reason: String,
    },
    /// A required zarr array or group is absent.
    #[error("missing zarr {kind} at {path}")]
    Missing {
        /// What is missing (`"array"`, `"attrs (.zattrs)"`).
        kind: &'static str,
        /// Where it was expected.
        path: PathBuf,
    },
    /// Zarr metadata (`.zarray`, `.zgroup`, `.zattrs`) that cannot be parsed or is inconsistent.
    #[error("invalid zarr metadata at {path}: {reason}")]
    InvalidMetadata {
        /// The metadata file, or the array or group folder it belongs to.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// An array whose dtype is not the one the format prescribes.
    #[error("wrong dtype at {path}: expected {expected}, found {found}")]
    WrongDtype {
        /// The array's folder.
        path: PathBuf,
        /// The dtype (or dtypes) the format allows, as a description.
        expected: String,
        /// The array's dtype, as a numpy type string (e.g. `<f4`).
        found: String,
    },
    /// An array whose shape is not the one the format prescribes.
    #[error("wrong shape at {path}: expected {expected}, found {found:?}")]
    WrongShape {
        /// The array's folder.
        path: PathBuf,
        /// The expected shape, as a description such as `(N, 3)`.
        expected: String,
        /// The array's actual shape.
        found: Vec<usize>,
    },
    /// A compressor or filter the reader does not implement.
    #[error("unsupported codec at {path}: {codec}")]
    UnsupportedCodec {
        /// The `.zarray` file or chunk that asks for it.
        path: PathBuf,
        /// What is unsupported (a compressor, Blosc codec or shuffle, filter or dtype), as the metadata names it.
        codec: String,
    },
    /// A chunk whose bytes are truncated or do not decode.
    #[error("corrupt chunk {path}: {reason}")]
    CorruptChunk {
        /// The chunk file (or the array folder).
        path: PathBuf,
        /// Why the chunk is unreadable.
        reason: String,
    },
    /// Arrays that disagree with each other (lengths, indices out of range, ...).
    #[error("inconsistent data at {path}: {reason}")]
    Inconsistent {
        /// The sample, group or array where the disagreement was found.
        path: PathBuf,
        /// What disagrees.
        reason: String,
    },
    /// A sample key that does not follow `<inst5>_<Cat>_<video6>_<frame6>`.
    #[error("bad sample key {key:?}: {reason}")]
    BadSampleKey {
        /// The key as given.
        key: String,
        /// Which part of it is malformed.
        reason: String,
    },
    /// A category name that is none of Shirt/Tshirt, Pants/Trousers, Top, Skirt.
    #[error("unknown garment category {0:?} (expected one of shirt, pants, top, skirt)")]
    UnknownCategory(String),
    /// Input data that cannot be processed (empty or non-finite point cloud, mismatched lengths, ...).
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// No checkpoint of that name in any searched place.
    #[error("checkpoint {name:?} not found; looked in: {}", searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    CheckpointNotFound {
        /// The name (or path) that was asked for.
        name: String,
        /// Every place that was looked in, in search order.
        searched: Vec<PathBuf>,
    },
    /// A checkpoint folder lacking one of its files.
    #[error("checkpoint {dir} has no {file}")]
    CheckpointFileMissing {
        /// The checkpoint folder.
        dir: PathBuf,
        /// The missing file's name (`config.json` or `model.safetensors`).
        file: &'static str,
    },
    /// Weights that do not match the model the config describes.
    #[error("weights {path} do not match the config: missing {missing:?}, unexpected {unexpected:?}, mis-shaped {mis_shaped:?}")]
    WeightsMismatch {
        /// The safetensors file.
        path: PathBuf,
        /// Names of tensors the model needs but the file lacks.
        missing: Vec<String>,
        /// Names of tensors in the file that the model does not have.
        unexpected: Vec<String>,
        /// `(name, expected shape, found shape)`.
        mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    },
    /// A safetensors file that cannot be parsed.
    #[error("corrupt safetensors file {path}: {reason}")]
    CorruptWeights {
        /// The safetensors file.
        path: PathBuf,
        /// Why it cannot be parsed.
        reason: String,
    },
    /// A checkpoint download (feature `hub-download`) failed; `reason` is the hub client's error.
    #[error("download of {repo} failed: {reason}")]
    Download {
        /// `org/name@revision`.
        repo: String,
        /// The client's error.
        reason: String,
    },

    /// A model config that does not match its weights or is malformed.
    #[error("config error: {0}")]
    Config(String),
    /// An error from candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A plot that could not be drawn (`gaptdar::plot`; the drawing library's error).
    #[error("plot error: {0}")]
    Plot(String),
    /// A JSON (de)serialisation error outside zarr metadata.
    #[error("json error: {0}")]
    Json(#[from] serde_json::Error),
}

/// `std::result::Result` with [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn invalid(msg: impl Into<String>) -> Self {
        Error::InvalidInput(msg.into())
    }

    /// `Ok` when the tensors `found` (name → shape) are exactly those `expected` and `unknown` is empty; else an
    /// [`Error::WeightsMismatch`] naming `path` and, sorted by name, every missing tensor, every unexpected one
    /// (`found`'s extras and `unknown`) and every mis-shaped one.
    pub fn check_weight_shapes(
        path: &Path,
        expected: &BTreeMap<String, Vec<usize>>,
        found: &BTreeMap<String, Vec<usize>>,
        unknown: Vec<String>,
    ) -> Result<()> {
        let missing: Vec<String> = expected
            .keys()
            .filter(|k| !found.contains_key(*k))
            .cloned()
            .collect();
        let mut unexpected: Vec<String> = found
            .keys()
            .filter(|k| !expected.contains_key(*k))
            .cloned()
            .chain(unknown)
            .collect();
        unexpected.sort();
        let mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)> = expected
            .iter()
            .filter_map(|(k, e)| {
                found
                    .get(k)
                    .filter(|f| *f != e)
                    .map(|f| (k.clone(), e.clone(), f.clone()))
            })
            .collect();
        if missing.is_empty() && unexpected.is_empty() && mis_shaped.is_empty() {
            return Ok(());
        }
        Err(Error::WeightsMismatch {
            path: path.to_path_buf(),
            missing,
            unexpected,
            mis_shaped,
        })
    }
}
