//! `geom::knn` against brute force.

use gaptdar::geom::knn::{dist, NearestNeighbors};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn nearest_k_matches_brute_force() {
    let mut r = ChaCha8Rng::seed_from_u64(5);
    let pts: Vec<[f32; 3]> = (0..500)
        .map(|_| std::array::from_fn(|_| r.random_range(-1.0..1.0)))
        .collect();
    let nn = NearestNeighbors::new(&pts).unwrap();
    for _ in 0..100 {
        let q: [f32; 3] = std::array::from_fn(|_| r.random_range(-1.2..1.2));
        let mut all: Vec<(usize, f64)> = (0..pts.len()).map(|i| (i, dist(pts[i], q))).collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        for k in [1, 3, 8] {
            assert_eq!(nn.nearest_k(q, k), all[..k].to_vec());
        }
        assert_eq!(nn.nearest_k(q, 1)[0].0, nn.nearest(q).0);
    }
    // More than there are: all of them; none asked: none.
    let small = NearestNeighbors::new(&pts[..3]).unwrap();
    assert_eq!(small.nearest_k([0.0; 3], 10).len(), 3);
    assert!(small.nearest_k([0.0; 3], 0).is_empty());
}
