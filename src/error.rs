//! The crate's error type. Every fallible public function returns [`Result`].

use std::path::PathBuf;

/// Everything that can go wrong in gaptdar, each variant naming its cause (and the path, where there is one).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An I/O error while reading or writing `path`.
    #[error("I/O error at {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// `path` is not a VR-Folding category root (no `.zgroup` with a `samples/` group).
    #[error("not a VR-Folding root: {path} ({reason})")]
    NotVrFoldingRoot { path: PathBuf, reason: String },
    /// A required zarr array or group is absent.
    #[error("missing zarr {kind} at {path}")]
    Missing { kind: &'static str, path: PathBuf },
    /// Zarr metadata (`.zarray`, `.zgroup`, `.zattrs`) that cannot be parsed or is inconsistent.
    #[error("invalid zarr metadata at {path}: {reason}")]
    InvalidMetadata { path: PathBuf, reason: String },
    /// An array whose dtype is not the one the format prescribes.
    #[error("wrong dtype at {path}: expected {expected}, found {found}")]
    WrongDtype {
        path: PathBuf,
        expected: String,
        found: String,
    },
    /// An array whose shape is not the one the format prescribes.
    #[error("wrong shape at {path}: expected {expected}, found {found:?}")]
    WrongShape {
        path: PathBuf,
        expected: String,
        found: Vec<usize>,
    },
    /// A compressor or filter the reader does not implement.
    #[error("unsupported codec at {path}: {codec}")]
    UnsupportedCodec { path: PathBuf, codec: String },
    /// A chunk whose bytes are truncated or do not decode.
    #[error("corrupt chunk {path}: {reason}")]
    CorruptChunk { path: PathBuf, reason: String },
    /// Arrays that disagree with each other (lengths, indices out of range, ...).
    #[error("inconsistent data at {path}: {reason}")]
    Inconsistent { path: PathBuf, reason: String },
    /// A sample key that does not follow `<inst5>_<Cat>_<video6>_<frame6>`.
    #[error("bad sample key {key:?}: {reason}")]
    BadSampleKey { key: String, reason: String },
    /// A category name that is none of Shirt/Tshirt, Pants/Trousers, Top, Skirt.
    #[error("unknown garment category {0:?} (expected one of shirt, pants, top, skirt)")]
    UnknownCategory(String),
    /// Input data that cannot be processed (empty or non-finite point cloud, mismatched lengths, ...).
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// No checkpoint of that name in any searched place.
    #[error("checkpoint {name:?} not found; looked in: {}", searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    CheckpointNotFound {
        name: String,
        searched: Vec<PathBuf>,
    },
    /// A checkpoint folder lacking one of its files.
    #[error("checkpoint {dir} has no {file}")]
    CheckpointFileMissing { dir: PathBuf, file: &'static str },
    /// Weights that do not match the model the config describes.
    #[error("weights {path} do not match the config: missing {missing:?}, unexpected {unexpected:?}, mis-shaped {mis_shaped:?}")]
    WeightsMismatch {
        path: PathBuf,
        missing: Vec<String>,
        unexpected: Vec<String>,
        /// `(name, expected shape, found shape)`.
        mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    },
    /// A safetensors file that cannot be parsed.
    #[error("corrupt safetensors file {path}: {reason}")]
    CorruptWeights { path: PathBuf, reason: String },
    /// A model config that does not match its weights or is malformed.
    /// A checkpoint download (feature `hub-download`) failed; `reason` is the hub client's error.
    #[error("download of {repo} failed: {reason}")]
    Download {
        /// `org/name@revision`.
        repo: String,
        /// The client's error.
        reason: String,
    },

    #[error("config error: {0}")]
    Config(String),
    /// An error from candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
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
}
