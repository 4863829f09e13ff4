//! The model zoo: one file (or folder) per model, reading in its paper's (or released code's) order; the fusion
//! stage that GarmentTracking and GaPT-DAR share in [`fusion`]; the non-learned baseline in [`nn_propagation`].
//!
//! [`load_tracker`] builds any of them from a checkpoint, by the `"model"` field of its `config.json`.

pub mod fusion;
pub mod gaptdar;
pub mod garmentnets;
pub mod garmenttracking;
pub mod nn_propagation;

pub use nn_propagation::NearestNeighborTracker;

use crate::contracts::PoseTracker;
use crate::{Error, Result};
use candle_core::Device;

/// The models [`load_tracker`] knows, plus the non-learned baseline `nn-propagation`.
pub const MODELS: &[&str] = &[
    "gaptdar",
    "garmenttracking",
    "garmentnets",
    "nn-propagation",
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
    if name == "nn-propagation" {
        return Ok(Box::new(NearestNeighborTracker));
    }
    let ckpt = crate::hub::resolve(name)?;
    match ckpt.model_name()?.as_str() {
        gaptdar::MODEL_NAME => Ok(Box::new(gaptdar::GaptDar::from_pretrained(
            &ckpt.dir.to_string_lossy(),
            device,
        )?)),
        garmentnets::MODEL_NAME => Ok(Box::new(garmentnets::GarmentNets::from_pretrained(
            &ckpt.dir.to_string_lossy(),
            device,
        )?)),
        garmenttracking::MODEL_NAME => Ok(Box::new(
            garmenttracking::GarmentTracking::from_pretrained(&ckpt.dir.to_string_lossy(), device)?,
        )),
        other => Err(Error::Config(format!(
            "{}: unknown model {other:?} (known: {})",
            ckpt.config_path().display(),
            MODELS.join(", ")
        ))),
    }
}
