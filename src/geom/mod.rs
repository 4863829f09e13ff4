//! Geometry on the CPU side: nearest neighbours, and (with the generator) mesh IO and surface utilities.

pub mod knn;
