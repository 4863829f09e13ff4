//! The model zoo: one file (or folder) per model, reading in its paper's (or released code's) order; the fusion
//! stage that GarmentTracking and GaPT-DAR share in [`fusion`]; the non-learned baseline in [`nn_propagation`].
//!
//! [`load_tracker`] builds any of them from a checkpoint, by the `"model"` field of its `config.json`.

pub mod fusion;
pub mod gaptdar;
pub mod garmentnets;
pub mod garmenttracking;
pub mod nn_propagation;
pub mod warp_field;

pub use nn_propagation::NearestNeighborTracker;

use crate::contracts::PoseTracker;
use crate::{Error, Result};
use candle_core::Device;

/// The trackers of the zoo: the three learned models and the non-learned baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ModelKind {
    /// GaPT-DAR (2024), [`gaptdar`].
    GaptDar,
    /// GarmentTracking (CVPR 2023), [`garmenttracking`].
    GarmentTracking,
    /// GarmentNets (ICCV 2021), [`garmentnets`].
    GarmentNets,
    /// Nearest-neighbour NOCS propagation, [`nn_propagation`] (no checkpoint).
    NnPropagation,
}

impl ModelKind {
    /// Every kind, in the order of the papers' tables.
    pub const ALL: [ModelKind; 4] = [
        ModelKind::GaptDar,
        ModelKind::GarmentTracking,
        ModelKind::GarmentNets,
        ModelKind::NnPropagation,
    ];

    /// The name in `config.json`'s `"model"` field, checkpoint names (`<name>-<category>`) and reports.
    pub const fn name(self) -> &'static str {
        match self {
            ModelKind::GaptDar => gaptdar::MODEL_NAME,
            ModelKind::GarmentTracking => garmenttracking::MODEL_NAME,
            ModelKind::GarmentNets => garmentnets::MODEL_NAME,
            ModelKind::NnPropagation => NN_PROPAGATION,
        }
    }

    /// Whether it is trained (has checkpoints).
    pub fn is_learned(self) -> bool {
        self != ModelKind::NnPropagation
    }
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ModelKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        ModelKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                Error::Config(format!(
                    "unknown model {s:?} (known: {})",
                    MODELS.join(", ")
                ))
            })
    }
}

/// The most NOCS bins per axis a config may ask for (the papers use 64).
pub const MAX_NOCS_BINS: usize = 1024;

/// Bounds every per-frame size a config sets before anything is allocated (a mistyped `1e12` is an error, not an
/// out-of-memory abort); shared by the three models' config checks.
pub fn check_sizes(
    model: &str,
    points: usize,
    queries: usize,
    bins: usize,
    voxel: f32,
) -> Result<()> {
    let max = crate::contracts::MAX_PER_FRAME;
    let bad = |m: String| Err(Error::Config(format!("{model} config: {m}")));
    if points > max || queries > max {
        return bad(format!(
            "{points} points and {queries} mesh queries per frame: at most {max} each"
        ));
    }
    if bins > MAX_NOCS_BINS {
        return bad(format!("nocs_bins {bins}: at most {MAX_NOCS_BINS}"));
    }
    if !(voxel > 0.0 && voxel <= 1.0) {
        return bad(format!("voxel_size {voxel} m must be in (0, 1]"));
    }
    Ok(())
}

/// The name of the non-learned baseline.
pub const NN_PROPAGATION: &str = "nn-propagation";

/// The names of [`ModelKind::ALL`]: the models [`load_tracker`] knows, plus the non-learned baseline.
pub const MODELS: &[&str] = &[
    ModelKind::ALL[0].name(),
    ModelKind::ALL[1].name(),
    ModelKind::ALL[2].name(),
    ModelKind::ALL[3].name(),
];

/// A tracker from a checkpoint name or path (`hub::resolve`), or the non-learned `nn-propagation` baseline.
///
/// ```
/// let t = gaptdar::models::load_tracker("nn-propagation", &candle_core::Device::Cpu)?;
/// assert_eq!(t.name(), "nn-propagation");
/// assert!(gaptdar::models::load_tracker("no-such-model", &candle_core::Device::Cpu).is_err());
/// # Ok::<(), gaptdar::Error>(())
/// ```
pub fn load_tracker(name: &str, device: &Device) -> Result<Box<dyn PoseTracker>> {
    load_tracker_with(name, device, &serde_json::Value::Null)
}

/// [`load_tracker`] with the checkpoint's inference options overridden by the keys of `inference` (a JSON
/// object such as `{"soft_decode_window": 63}`, or `Null`); the weights do not depend on them.
///
/// ```
/// use serde_json::json;
/// let t = gaptdar::models::load_tracker_with("gaptdar-shirt", &candle_core::Device::Cpu, &json!({"projection": "svd"}))?;
/// assert_eq!(t.name(), "gaptdar");
/// // nn-propagation has no options; a mistyped one is an error, not ignored.
/// assert!(gaptdar::models::load_tracker_with("nn-propagation", &candle_core::Device::Cpu, &json!({"x": 1})).is_err());
/// assert!(gaptdar::models::load_tracker_with("gaptdar-shirt", &candle_core::Device::Cpu, &json!({"projection": "plane"})).is_err());
/// assert!(gaptdar::models::load_tracker_with("gaptdar-shirt", &candle_core::Device::Cpu, &json!({"soft_decode_windw": 2})).is_err());
/// # Ok::<(), gaptdar::Error>(())
/// ```
pub fn load_tracker_with(
    name: &str,
    device: &Device,
    inference: &serde_json::Value,
) -> Result<Box<dyn PoseTracker>> {
    let no_overrides = match inference {
        serde_json::Value::Null => true,
        serde_json::Value::Object(o) => o.is_empty(),
        _ => false,
    };
    if name == NN_PROPAGATION {
        if !no_overrides {
            return Err(Error::Config(format!(
                "{NN_PROPAGATION} has no inference options (got {inference})"
            )));
        }
        return Ok(Box::new(NearestNeighborTracker));
    }
    let ckpt = crate::hub::resolve(name)?;
    let model = ckpt.model_name()?;
    let kind: ModelKind = model.parse().map_err(|_| {
        Error::Config(format!(
            "{}: unknown model {model:?} (known: {})",
            ckpt.config_path().display(),
            MODELS.join(", ")
        ))
    })?;
    use crate::hub::load_checkpoint as load;
    Ok(match kind {
        ModelKind::GaptDar => Box::new(load(&ckpt, device, inference, gaptdar::GaptDar::new)?),
        ModelKind::GarmentNets => Box::new(load(
            &ckpt,
            device,
            inference,
            garmentnets::GarmentNets::new,
        )?),
        ModelKind::GarmentTracking => Box::new(load(
            &ckpt,
            device,
            inference,
            garmenttracking::GarmentTracking::new,
        )?),
        ModelKind::NnPropagation => {
            return Err(Error::Config(format!(
                "{}: {NN_PROPAGATION} has no checkpoint",
                ckpt.config_path().display()
            )))
        }
    })
}

/// The fuzzing harness of checkpoint loading (`fuzz/fuzz_targets/checkpoint.rs`, replayed by
/// `tests/fuzz_regressions.rs`): the input up to the first `0xff` byte is a `config.json`, parsed as each of the
/// three models' configs (legacy and split layouts, [`crate::hub::parse_config`]); the rest is a safetensors file whose
/// header is parsed. Any input must give `Ok` or an `Err`, never a panic or an unbounded allocation.
pub fn fuzz_checkpoint(data: &[u8]) -> Result<()> {
    let cut = data.iter().position(|&b| b == 0xff).unwrap_or(data.len());
    let (json, rest) = data.split_at(cut);
    let path = std::path::Path::new("fuzz/config.json");
    if let Ok(value) = serde_json::from_slice::<serde_json::Value>(json) {
        let _ = crate::hub::parse_config::<garmenttracking::Config>(
            value.clone(),
            None,
            &serde_json::Value::Null,
            path,
        );
        let _ = crate::hub::parse_config::<gaptdar::Config>(
            value.clone(),
            Some(value.clone()),
            &serde_json::Value::Null,
            path,
        );
        let _ = crate::hub::parse_config::<garmentnets::Config>(value.clone(), None, &value, path);
    }
    if let Some(st) = rest.get(1..) {
        safetensors::SafeTensors::deserialize(st).map_err(|e| Error::CorruptWeights {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
    }
    Ok(())
}
