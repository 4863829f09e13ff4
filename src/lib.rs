//! # gaptdar — category-level garment pose tracking in candle
//!
//! The model zoo for tracking a garment's complete surface from partial point clouds: GaPT-DAR (2024), with
//! GarmentTracking (CVPR 2023) and GarmentNets (ICCV 2021) as baselines; a reader and writer of the VR-Folding
//! dataset's zarr layout; sampling and the tracking metrics of GarmentTracking's evaluation.
//!
//! Load the bundled checkpoint, build a tracker and step it over a video (any model of the zoo works the same
//! way through [`contracts::PoseTracker`]). Here the video is generated; `Dataset::open` reads real VR-Folding too.
//!
//! ```
//! use candle_core::{DType, Device};
//! use candle_nn::{VarBuilder, VarMap};
//! use gaptdar::data::{Category, Dataset, Task};
//! use gaptdar::models::garmenttracking::{Config, GarmentTracking};
//! use gaptdar::track::{track_video, TrackOptions};
//!
//! let ckpt = gaptdar::hub::resolve("garmenttracking-shirt")?; // a path, checkpoints/, or the HF cache
//! let cfg: Config = ckpt.config()?;
//! let varmap = VarMap::new();
//! let mut tracker = GarmentTracking::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
//! ckpt.load_weights(&varmap)?;
//!
//! // A short synthetic Shirt folding video, written as a VR-Folding root.
//! let mut gen = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
//! gen.frames = 12;
//! gen.seed = 7;
//! let video = gaptdar::synth::generate_video(&gen, 0, None)?;
//! let root = std::env::temp_dir().join(format!("gaptdar-doc-{}", std::process::id()));
//! gaptdar::synth::output::write_root(&root, Category::Shirt, &[video])?;
//! let ds = Dataset::open(&root)?;
//!
//! let opts = TrackOptions::default().with_sizes(cfg.fusion.pair_sizes());
//! let run = track_video(&ds, &ds.videos()[0], &mut tracker, &opts)?;
//! for (frame, record) in run.frames.iter().zip(&run.records) {
//!     // frame.prediction.nocs: NOCS of the observed points; frame.prediction.mesh_points: the whole garment.
//!     println!("{}: {} garment points, D_corr {:.1} cm", record.key, frame.prediction.mesh_points.len(), 100.0 * record.d_corr);
//! }
//! # std::fs::remove_dir_all(&root).map_err(|e| gaptdar::Error::io(&root, e))?;
//! # Ok::<(), gaptdar::Error>(())
//! ```

#![warn(missing_docs)]

pub mod contracts;
pub mod data;
pub mod error;
pub mod geom;
pub mod hub;
pub mod metrics;
pub mod models;
pub mod nn;
pub mod output;
pub mod plot;
pub mod synth;
pub mod threads;
pub mod track;
pub mod train;
pub mod viz;

pub use error::{Error, Result};
