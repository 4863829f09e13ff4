//! `geom::knn` against brute force.

use gaptdar::geom::knn::{dist, NearestNeighbors, PlaneNearestNeighbors};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `n` points uniform in the cube (or square) [-1, 1)^K.
fn random_points<const K: usize>(r: &mut ChaCha8Rng, n: usize) -> Vec<[f32; K]> {
    (0..n)
        .map(|_| std::array::from_fn(|_| r.random_range(-1.0..1.0)))
        .collect()
}

#[test]
fn nearest_k_matches_brute_force() {
    let mut r = ChaCha8Rng::seed_from_u64(5);
    let pts: Vec<[f32; 3]> = random_points(&mut r, 500);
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

#[test]
fn plane_nearest_matches_brute_force_and_the_3d_index() {
    let mut r = ChaCha8Rng::seed_from_u64(6);
    let pts: Vec<[f32; 2]> = random_points(&mut r, 500);
    let nn = PlaneNearestNeighbors::new(&pts).unwrap();
    let in_3d: Vec<[f32; 3]> = pts.iter().map(|p| [p[0], p[1], 0.0]).collect();
    let nn3 = NearestNeighbors::new(&in_3d).unwrap();
    for _ in 0..200 {
        let q: [f32; 2] = std::array::from_fn(|_| r.random_range(-1.2..1.2));
        let q3 = [q[0], q[1], 0.0];
        let best = (0..pts.len())
            .map(|i| dist(in_3d[i], q3))
            .fold(f64::INFINITY, f64::min);
        let (i, d) = nn.nearest(q);
        assert!((d - best).abs() < 1e-12, "{d} against {best}");
        assert!((dist(in_3d[i], q3) - d).abs() < 1e-12);
        assert!((nn3.nearest(q3).1 - d).abs() < 1e-12);
    }
    // Empty or non-finite sets are refused, not indexed.
    assert!(PlaneNearestNeighbors::new(&[]).is_err());
    assert!(PlaneNearestNeighbors::new(&[[0.0, f32::NAN]]).is_err());
}
