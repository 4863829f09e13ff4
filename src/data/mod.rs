//! Data: the VR-Folding on-disk format, the frame/video types, sampling, splits and noise.
//!
//! Data flows one way: a [`vrfolding::Dataset`] (real or generated) yields [`Frame`]s, [`sample`] turns them into
//! model inputs, models predict, and the metrics module scores the predictions.

pub mod category;
pub mod depth_folder;
pub mod sample;
pub mod split;
pub mod volume;
pub mod vrfolding;
pub mod zarr;

pub use category::{Category, Task};
pub use split::Split;
pub use volume::WindingVolume;
pub use vrfolding::{Aabb, Dataset, Frame, HandPose, Mesh, SampleAttrs, Video, Writer};
