//! # gaptdar — category-level garment pose tracking in candle
//!
//! The model zoo for tracking a garment's complete surface from partial point clouds: GaPT-DAR (2024), with
//! GarmentTracking (CVPR 2023) and GarmentNets (ICCV 2021) as baselines; a reader and writer of the VR-Folding
//! dataset's zarr layout; sampling and the tracking metrics of GarmentTracking's evaluation.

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
