//! The non-learned baseline every learned tracker is compared against: nearest-neighbour NOCS propagation.

use crate::contracts::{Observation, PoseTracker, Prediction};
use crate::geom::knn::{propagate, NearestNeighbors};
use crate::Result;

/// A non-learned baseline: nearest-neighbour propagation. Each new point takes the NOCS of its nearest previous
/// point (in task space); each mesh query is placed at the new point whose NOCS is nearest to the query's. It
/// tracks small motions, drifts on large ones, and cannot place parts of the garment it does not see — the
/// floor that learned trackers must beat, and a model-free way to exercise the loop.
#[derive(Debug, Clone, Copy, Default)]
pub struct NearestNeighborTracker;

impl PoseTracker for NearestNeighborTracker {
    fn name(&self) -> &str {
        super::NN_PROPAGATION
    }

    fn step(&mut self, obs: &Observation) -> Result<Prediction> {
        let nocs = propagate(obs.prev_points, obs.prev_nocs, obs.points)?;
        let canonical = NearestNeighbors::new(&nocs)?;
        let mesh_points = obs
            .mesh_nocs
            .iter()
            .map(|q| obs.points[canonical.nearest(*q).0])
            .collect();
        Ok(Prediction {
            nocs,
            mesh_points,
            refined_mesh_nocs: None,
            carried_nocs: None,
            plane_view: None,
            surface: None,
        })
    }
}
