//! Exact nearest-neighbour queries over 3D and 2D point sets (a thin layer over `kiddo`'s k-d tree).

use crate::{Error, Result};
use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A k-d tree over a fixed point set of `K`-dimensional points (3 by default; [`PlaneNearestNeighbors`] is `K = 2`),
/// answering exact nearest-neighbour queries.
///
/// ```
/// use gaptdar::geom::knn::NearestNeighbors;
/// let nn = NearestNeighbors::new(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]).unwrap();
/// let (i, d) = nn.nearest([0.9, 0.1, 0.0]);
/// assert_eq!(i, 1);
/// assert!((d - 0.02f64.sqrt()).abs() < 1e-6);
/// ```
pub struct NearestNeighbors<const K: usize = 3> {
    tree: ImmutableKdTree<f32, K>,
    points: Vec<[f32; K]>,
}

pub use crate::contracts::check_points;

/// [`NearestNeighbors`] for plane coordinates: a 3D tree over points with z = 0 spends a third of its levels on an
/// axis that separates nothing, and GaPT-DAR's coverage fit queries one twice per iteration (docs/gaptdar.md,
/// "Session 20").
///
/// ```
/// use gaptdar::geom::knn::PlaneNearestNeighbors;
/// let nn = PlaneNearestNeighbors::new(&[[0.0, 0.0], [1.0, 0.0]]).unwrap();
/// let (i, d) = nn.nearest([0.9, 0.1]);
/// assert_eq!(i, 1);
/// assert!((d - 0.02f64.sqrt()).abs() < 1e-6);
/// ```
pub type PlaneNearestNeighbors = NearestNeighbors<2>;

impl<const K: usize> NearestNeighbors<K> {
    /// Builds the tree; the points must be non-empty and finite.
    pub fn new(points: &[[f32; K]]) -> Result<Self> {
        check_points(points, "nearest-neighbour index")?;
        let tree = ImmutableKdTree::new_from_slice(points)
            .map_err(|e| Error::invalid(format!("cannot build k-d tree: {e:?}")))?;
        Ok(NearestNeighbors {
            tree,
            points: points.to_vec(),
        })
    }

    /// Index of the nearest point to `q` and the (unsquared, Euclidean) distance to it, computed in f64 from the
    /// coordinates so ties and rounding do not depend on the tree.
    pub fn nearest(&self, q: [f32; K]) -> (usize, f64) {
        let r = self
            .tree
            .query(&q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        let i = r.item as usize;
        (i, dist(self.points[i], q))
    }

    /// The `k` nearest points to `q` (fewer when the set is smaller), nearest first, as (index, Euclidean distance
    /// in f64); ties are broken by index so the order does not depend on the tree.
    ///
    /// ```
    /// use gaptdar::geom::knn::NearestNeighbors;
    /// let nn = NearestNeighbors::new(&[[0.0; 3], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]]).unwrap();
    /// let near: Vec<usize> = nn.nearest_k([0.9, 0.0, 0.0], 2).iter().map(|r| r.0).collect();
    /// assert_eq!(near, vec![1, 0]);
    /// ```
    pub fn nearest_k(&self, q: [f32; K], k: usize) -> Vec<(usize, f64)> {
        let Some(k) = std::num::NonZeroUsize::new(k.min(self.points.len())) else {
            return Vec::new();
        };
        let mut out: Vec<(usize, f64)> = self
            .tree
            .query(&q)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| {
                let i = r.item as usize;
                (i, dist(self.points[i], q))
            })
            .collect();
        out.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        out
    }

    /// The indexed points.
    pub fn points(&self) -> &[[f32; K]] {
        &self.points
    }
}

/// For every query, the value carried by its nearest source point (nearest-neighbour propagation).
///
/// ```
/// let v = gaptdar::geom::knn::propagate(&[[0.0; 3], [1.0, 0.0, 0.0]], &[[0.1; 3], [0.9; 3]], &[[0.8, 0.0, 0.0]]).unwrap();
/// assert_eq!(v, vec![[0.9; 3]]);
/// ```
pub fn propagate(
    source: &[[f32; 3]],
    values: &[[f32; 3]],
    queries: &[[f32; 3]],
) -> Result<Vec<[f32; 3]>> {
    if values.len() != source.len() {
        return Err(Error::invalid(format!(
            "propagate: {} values for {} source points",
            values.len(),
            source.len()
        )));
    }
    let nn = NearestNeighbors::new(source)?;
    Ok(queries.iter().map(|&q| values[nn.nearest(q).0]).collect())
}

/// Euclidean distance in f64 (3D points, or plane points).
pub fn dist<const K: usize>(a: [f32; K], b: [f32; K]) -> f64 {
    (0..K)
        .map(|k| {
            let d = f64::from(a[k]) - f64::from(b[k]);
            d * d
        })
        .sum::<f64>()
        .sqrt()
}
