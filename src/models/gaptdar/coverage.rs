//! The coverage fit's pairing (§4.3 after the regressor; docs/gaptdar.md, "Coverage fit" and "Session 21"): per
//! iteration, every observed point is paired with its nearest warped query, and every query warped farther than the
//! outside distance from all observed points with its nearest observed point. [`CoveragePairs`] keeps what the
//! previous iterations found so that most points need no search: both shortcuts are exact (they change the answer
//! only where two points are equally near), checked against a brute-force pairing in the tests below.

use crate::geom::knn::{self, PlaneNearestNeighbors};
use crate::Result;

/// One observed point's nearest warped query at its last search.
#[derive(Debug, Clone, Copy)]
struct Covering {
    /// The nearest query then.
    query: usize,
    /// The distance to the second-nearest query then (∞ with one query).
    second: f64,
    /// The drift bound (see [`CoveragePairs`]) at that search.
    drift: f64,
}

/// The pairing state of one batch element across the iterations of one frame's coverage fit.
///
/// - Covering pass: for each observed point, the nearest query and the second-nearest distance at its last search,
///   and `drift`, the sum over iterations of the largest displacement of any query. While the remembered query is
///   nearer than `second − (drift now − drift then)`, no other query can have overtaken it (triangle inequality):
///   no search, and no tree over the warped queries when no point needs one.
/// - Outside pass: for each query, an observed point it was last nearest to; while the query is within the outside
///   distance of it, its nearest observed point is too, so it is inside without a search.
#[derive(Debug, Clone)]
pub struct CoveragePairs {
    covering: Vec<Option<Covering>>,
    last_near: Vec<Option<usize>>,
    drift: f64,
    last_warp: Option<Vec<[f32; 2]>>,
}

impl CoveragePairs {
    /// A fresh state for `observed` points and `queries` warped queries (the first call searches everything).
    pub fn new(observed: usize, queries: usize) -> Self {
        CoveragePairs {
            covering: vec![None; observed],
            last_near: vec![None; queries],
            drift: 0.0,
            last_warp: None,
        }
    }

    /// This iteration's pairs for the warped queries `warped` (plane coordinates, the same queries every call) and
    /// the observed points `observed` (indexed by `observed_nn`): `(rows, targets)`, first one pair per observed
    /// point (its nearest query's index, the point itself), then one per query farther than `outside` from every
    /// observed point (the query's index, its nearest observed point).
    pub fn pairs(
        &mut self,
        warped: &[[f32; 2]],
        observed: &[[f32; 2]],
        observed_nn: &PlaneNearestNeighbors,
        outside: f64,
    ) -> Result<(Vec<usize>, Vec<[f32; 2]>)> {
        if warped.len() != self.last_near.len() || observed.len() != self.covering.len() {
            return Err(crate::Error::invalid(format!(
                "coverage pairs: {} warped queries and {} observed points for a state of {} and {}",
                warped.len(),
                observed.len(),
                self.last_near.len(),
                self.covering.len()
            )));
        }
        if let Some(prev) = &self.last_warp {
            self.drift += warped
                .iter()
                .zip(prev)
                .map(|(a, b)| knn::dist(*a, *b))
                .fold(0.0, f64::max);
        }
        let drift = self.drift;
        let mut tree: Option<PlaneNearestNeighbors> = None;
        let mut rows = Vec::with_capacity(observed.len() + warped.len() / 8);
        for (o, cover) in observed.iter().zip(&mut self.covering) {
            let kept =
                cover.filter(|c| knn::dist(*o, warped[c.query]) < c.second - (drift - c.drift));
            let query = match kept {
                Some(c) => c.query,
                None => {
                    let t = match tree.take() {
                        Some(t) => t,
                        None => PlaneNearestNeighbors::new(warped)?,
                    };
                    let near = t.nearest_k(*o, 2);
                    tree = Some(t);
                    let c = Covering {
                        query: near[0].0,
                        second: near.get(1).map_or(f64::INFINITY, |r| r.1),
                        drift,
                    };
                    *cover = Some(c);
                    c.query
                }
            };
            rows.push(query);
        }
        let mut targets = observed.to_vec();
        for (k, (q, near)) in warped.iter().zip(&mut self.last_near).enumerate() {
            if near.is_some_and(|j| knn::dist(*q, observed[j]) <= outside) {
                continue;
            }
            let (j, d) = observed_nn.nearest(*q);
            *near = Some(j);
            if d > outside {
                rows.push(k);
                targets.push(observed[j]);
            }
        }
        self.last_warp = Some(warped.to_vec());
        Ok((rows, targets))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The pairs by brute force: every nearest point found by scanning every point.
    fn brute(
        warped: &[[f32; 2]],
        observed: &[[f32; 2]],
        outside: f64,
    ) -> (Vec<usize>, Vec<[f32; 2]>) {
        let nearest = |q: [f32; 2], set: &[[f32; 2]]| {
            (0..set.len())
                .map(|i| (i, knn::dist(q, set[i])))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap()
        };
        let mut rows: Vec<usize> = observed.iter().map(|o| nearest(*o, warped).0).collect();
        let mut targets = observed.to_vec();
        for (k, q) in warped.iter().enumerate() {
            let (j, d) = nearest(*q, observed);
            if d > outside {
                rows.push(k);
                targets.push(observed[j]);
            }
        }
        (rows, targets)
    }

    #[test]
    fn remembered_pairs_are_the_brute_force_pairs_as_the_warp_moves() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut pt = |s: f32| [rng.random_range(-s..s), rng.random_range(-s..s)];
        let observed: Vec<[f32; 2]> = (0..300).map(|_| pt(0.8)).collect();
        let mut warped: Vec<[f32; 2]> = (0..500).map(|_| pt(1.0)).collect();
        let steps: Vec<[f32; 2]> = (0..500).map(|_| pt(0.02)).collect();
        let observed_nn = PlaneNearestNeighbors::new(&observed).unwrap();
        let mut state = CoveragePairs::new(observed.len(), warped.len());
        let outside = 0.05;
        let mut skipped_searches = false;
        for iteration in 0..30 {
            // each query drifts on its own line, shrinking steps like a converging fit's; a few jump
            let scale = 1.0 / (1.0 + iteration as f32);
            for (k, (w, s)) in warped.iter_mut().zip(&steps).enumerate() {
                let jump = if (k + iteration) % 97 == 0 { 10.0 } else { 1.0 };
                w[0] += s[0] * scale * jump;
                w[1] += s[1] * scale * jump;
            }
            let got = state
                .pairs(&warped, &observed, &observed_nn, outside)
                .unwrap();
            let want = brute(&warped, &observed, outside);
            assert_eq!(got, want, "iteration {iteration}");
            assert!(want.0.len() > observed.len(), "some queries are outside");
            skipped_searches |= state
                .covering
                .iter()
                .any(|c| c.is_some_and(|c| c.drift < state.drift));
        }
        // the shortcut was taken (a point kept a search from an earlier iteration), so the test checks it
        assert!(skipped_searches);
        // a state of the wrong size is a typed error
        assert!(state
            .pairs(&warped[1..], &observed, &observed_nn, outside)
            .is_err());
    }
}
