//! # gaptdar — category-level garment pose tracking in candle
//!
//! The model zoo for tracking a garment's complete surface from partial point clouds: GaPT-DAR (2024), with
//! GarmentTracking (CVPR 2023) and GarmentNets (ICCV 2021) as baselines; a reader and writer of the VR-Folding
//! dataset's zarr layout; sampling and the tracking metrics of GarmentTracking's evaluation.
//!
//! Load the bundled checkpoint, build a tracker and step it over a video (any model of the zoo works the same
//! way through [`track::PoseTracker`]; `no_run` until a checkpoint is bundled — see `checkpoints/README.md`):
//!
//! ```no_run
//! use candle_core::{DType, Device};
//! use candle_nn::{VarBuilder, VarMap};
//! use gaptdar::data::Dataset;
//! use gaptdar::models::garmenttracking::{Config, GarmentTracking};
//! use gaptdar::track::{track_video, TrackOptions};
//!
//! let ckpt = gaptdar::hub::resolve("garmenttracking-shirt")?; // a path, checkpoints/, or the HF cache
//! let cfg: Config = ckpt.config("garmenttracking")?;
//! let varmap = VarMap::new();
//! let mut tracker = GarmentTracking::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
//! ckpt.load_weights(&varmap)?;
//!
//! let ds = Dataset::open(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt"))?;
//! let opts = TrackOptions {
//!     num_points: cfg.num_points,
//!     num_mesh_queries: cfg.num_mesh_queries,
//!     voxel_size: cfg.voxel_size,
//!     ..TrackOptions::default()
//! };
//! let run = track_video(&ds, &ds.videos()[0], &mut tracker, &opts)?;
//! for (frame, record) in run.frames.iter().zip(&run.records) {
//!     // frame.prediction.nocs: NOCS of the observed points; frame.prediction.mesh_points: the whole garment.
//!     println!("{}: {} garment points, D_corr {:.1} cm", record.key, frame.prediction.mesh_points.len(), 100.0 * record.d_corr);
//! }
//! # Ok::<(), gaptdar::Error>(())
//! ```

pub mod data;
pub mod error;
pub mod geom;
pub mod hub;
pub mod metrics;
pub mod models;
pub mod nn;
pub mod synth;
pub mod track;
pub mod train;
pub mod viz;

pub use error::{Error, Result};
