//! The generalised winding number of `gaptdar::geom::winding`: 1 inside / 0 outside a closed icosphere (exact and
//! tree), the ±½ limits and the unit jump across an open disc and 0 in its plane outside it, the tree against the
//! exact sum around a bent open sheet, sign flip with the faces, the volume's C-order x-slowest layout, and the
//! typed errors.

use std::collections::HashMap;
use std::f64::consts::PI;

use gaptdar::geom::winding::{
    solid_angle, winding_number_exact, winding_number_volume, WindingTree, DEFAULT_BETA,
};
use gaptdar::geom::{edge_faces, TriMesh};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// An icosphere (subdivided icosahedron, `levels` 1:4 splits) of radius `r` around `c`, faces counter-clockwise
/// seen from outside.
fn icosphere(levels: usize, r: f32, c: [f32; 3]) -> TriMesh {
    let t = (1.0 + 5f32.sqrt()) / 2.0;
    let mut verts: Vec<[f32; 3]> = vec![
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ];
    let mut faces: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    let unit = |p: [f32; 3]| {
        let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        p.map(|x| x / n)
    };
    verts = verts.into_iter().map(unit).collect();
    for _ in 0..levels {
        let mut mid: HashMap<(u32, u32), u32> = HashMap::new();
        let mut next = Vec::with_capacity(faces.len() * 4);
        for f in &faces {
            let mut m = |a: u32, b: u32| -> u32 {
                *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                    let (pa, pb) = (verts[a as usize], verts[b as usize]);
                    verts.push(unit([0, 1, 2].map(|k| 0.5 * (pa[k] + pb[k]))));
                    (verts.len() - 1) as u32
                })
            };
            let (ab, bc, ca) = (m(f[0], f[1]), m(f[1], f[2]), m(f[2], f[0]));
            next.extend([[f[0], ab, ca], [f[1], bc, ab], [f[2], ca, bc], [ab, bc, ca]]);
        }
        faces = next;
    }
    TriMesh {
        verts: verts
            .into_iter()
            .map(|p| [0, 1, 2].map(|k| c[k] + r * p[k]))
            .collect(),
        faces,
    }
}

/// A disc of radius `r` in the plane z = 0 centred at the origin: a fan of `n` triangles, counter-clockwise seen
/// from +z (normal +z).
fn disc(n: usize, r: f32) -> TriMesh {
    let mut verts = vec![[0.0f32; 3]];
    for i in 0..n {
        let a = 2.0 * std::f32::consts::PI * i as f32 / n as f32;
        verts.push([r * a.cos(), r * a.sin(), 0.0]);
    }
    let faces = (0..n as u32)
        .map(|i| [0, 1 + i, 1 + (i + 1) % n as u32])
        .collect();
    TriMesh { verts, faces }
}

/// An open sheet of `n × n` vertices over [0.15, 0.85]² bent into z by a random smooth bump field, inside [0, 1]³.
fn bent_sheet(n: usize, seed: u64) -> TriMesh {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let waves: Vec<[f32; 4]> = (0..4)
        .map(|_| {
            [
                rng.random_range(0.05..0.12),
                rng.random_range(2.0..7.0),
                rng.random_range(2.0..7.0),
                rng.random_range(0.0..6.0),
            ]
        })
        .collect();
    let mut verts = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            let (u, v) = (i as f32 / (n - 1) as f32, j as f32 / (n - 1) as f32);
            let z = 0.5
                + waves
                    .iter()
                    .map(|w| w[0] * (w[1] * u + w[3]).sin() * (w[2] * v).cos())
                    .sum::<f32>();
            verts.push([0.15 + 0.7 * u, 0.15 + 0.7 * v, z]);
        }
    }
    let mut faces = Vec::new();
    for i in 0..n as u32 - 1 {
        for j in 0..n as u32 - 1 {
            let a = i * n as u32 + j;
            faces.push([a, a + n as u32, a + 1]);
            faces.push([a + 1, a + n as u32, a + n as u32 + 1]);
        }
    }
    TriMesh { verts, faces }
}

/// An axis-aligned box `[lo, hi]`, 12 outward (counter-clockwise from outside) triangles.
fn cuboid(lo: [f32; 3], hi: [f32; 3]) -> TriMesh {
    let verts = (0..8)
        .map(|k| {
            [
                if k & 1 == 0 { lo[0] } else { hi[0] },
                if k & 2 == 0 { lo[1] } else { hi[1] },
                if k & 4 == 0 { lo[2] } else { hi[2] },
            ]
        })
        .collect();
    let faces = vec![
        [0, 2, 1],
        [1, 2, 3], // z = lo
        [4, 5, 6],
        [5, 7, 6], // z = hi
        [0, 1, 4],
        [1, 5, 4], // y = lo
        [2, 6, 3],
        [3, 6, 7], // y = hi
        [0, 4, 2],
        [2, 4, 6], // x = lo
        [1, 3, 5],
        [3, 7, 5], // x = hi
    ];
    TriMesh { verts, faces }
}

fn random_dir(rng: &mut ChaCha8Rng) -> [f32; 3] {
    loop {
        let d: [f32; 3] = [0, 1, 2].map(|_| rng.random_range(-1.0f32..1.0));
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if n > 0.1 && n <= 1.0 {
            return d.map(|x| x / n);
        }
    }
}

#[test]
fn test_meshes_are_what_they_claim() {
    // The icosphere is closed and consistently oriented: every edge in two faces, and its divergence-theorem
    // volume is positive (outward normals).
    let s = icosphere(3, 0.5, [0.0; 3]);
    assert_eq!(s.faces.len(), 1280);
    assert!(edge_faces(&s.faces).iter().all(|(_, f)| f.len() == 2));
    gaptdar::geom::check_manifold(&s, 0.0).unwrap();
    let vol: f64 = s
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| s.verts[i as usize].map(f64::from));
            (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]))
                / 6.0
        })
        .sum();
    assert!((vol - 4.0 / 3.0 * PI * 0.125).abs() < 0.01 * vol, "{vol}");
    let b = cuboid([0.0; 3], [1.0; 3]);
    gaptdar::geom::check_manifold(&b, 0.0).unwrap();
    assert!(edge_faces(&b.faces).iter().all(|(_, f)| f.len() == 2));
}

#[test]
fn solid_angle_of_an_octant_and_its_sign() {
    let (a, b, c) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
    let w = solid_angle(a, b, c, [0.0; 3]);
    assert!((w - PI / 2.0).abs() < 1e-12, "{w}");
    // Reversed triangle: opposite sign.
    assert!((solid_angle(a, c, b, [0.0; 3]) + PI / 2.0).abs() < 1e-12);
    // Seen from the normal side, far away: small and negative.
    let far = solid_angle(a, b, c, [10.0, 10.0, 10.0]);
    assert!(far < 0.0 && far > -0.01, "{far}");
}

#[test]
fn closed_icosphere_is_one_inside_zero_outside() {
    let (c, r) = ([0.43f32, 0.52, 0.47], 0.3f32);
    let mesh = icosphere(3, r, c);
    let tree = WindingTree::new(&mesh).unwrap();
    assert_eq!(tree.len(), 1280);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut inside = Vec::new();
    let mut outside = Vec::new();
    for i in 0..400 {
        let d = random_dir(&mut rng);
        // Inside: anywhere up to 0.99 r (the facets are at ≥ 0.9992 r); outside: from 1.01 r (just off the
        // surface) to 30 r (far, where only dipole terms are used).
        let ri = if i % 2 == 0 {
            rng.random_range(0.0..0.95)
        } else {
            rng.random_range(0.98..0.99)
        };
        let ro = if i % 2 == 0 {
            rng.random_range(1.01..1.05)
        } else {
            rng.random_range(1.5..30.0)
        };
        inside.push([0, 1, 2].map(|k| c[k] + r * ri * d[k]));
        outside.push([0, 1, 2].map(|k| c[k] + r * ro * d[k]));
    }
    // libigl's defaults (β = 2, order 2) are within 4e-3 (3.5e-3 measured: inside a closed surface the nodes
    // around a query sit at similar distances and their truncation errors add up); β = 3 within 1e-3.
    let fine = tree.clone().with_beta(3.0).unwrap();
    for (t, tol) in [(&tree, 4e-3f32), (&fine, 1e-3)] {
        let tin = t.winding_numbers(&inside);
        let tout = t.winding_numbers(&outside);
        let worst = tin
            .iter()
            .map(|w| (w - 1.0).abs())
            .chain(tout.iter().map(|w| w.abs()))
            .fold(0.0f32, f32::max);
        eprintln!("β = {}: worst {worst:e}", t.beta());
        for (i, q) in inside.iter().enumerate() {
            assert!(
                (tin[i] - 1.0).abs() < tol,
                "β = {} inside {q:?}: {}",
                t.beta(),
                tin[i]
            );
            assert_eq!(tin[i], t.winding_number(*q), "parallel = serial");
        }
        for (i, q) in outside.iter().enumerate() {
            assert!(
                tout[i].abs() < tol,
                "β = {} outside {q:?}: {}",
                t.beta(),
                tout[i]
            );
        }
    }
    for q in &inside {
        let e = winding_number_exact(&mesh, *q);
        assert!((e - 1.0).abs() < 1e-3, "exact inside {q:?}: {e}");
    }
    for q in &outside {
        let e = winding_number_exact(&mesh, *q);
        assert!(e.abs() < 1e-3, "exact outside {q:?}: {e}");
    }
}

#[test]
fn open_disc_jumps_by_one_across_and_is_zero_in_its_plane() {
    let r = 1.0f32;
    let mesh = disc(256, r);
    let tree = WindingTree::new(&mesh).unwrap();
    // On the axis at height h the winding number of a circular disc is −sign(h)·½·(1 − |h|/√(h² + R²)) (normal +z,
    // so the +z side sees it counter-clockwise: negative). The 256-gon differs from the circle by < 1e-4 in area.
    for h in [1e-4f32, 1e-3, 0.01, 0.1, 0.5, 2.0] {
        let want = 0.5 * (1.0 - h / (h * h + r * r).sqrt());
        for (s, q) in [(-1.0f32, [0.0, 0.0, h]), (1.0, [0.0, 0.0, -h])] {
            let e = winding_number_exact(&mesh, q);
            let t = tree.winding_number(q);
            assert!(
                (e - s * want).abs() < 1e-3,
                "exact h = {}: {e} vs {}",
                q[2],
                s * want
            );
            assert!(
                (t - s * want).abs() < 1e-3,
                "tree h = {}: {t} vs {}",
                q[2],
                s * want
            );
        }
    }
    // Very close to the disc (off axis too, but inside its rim) the field tends to ∓½: a jump of 1 across it.
    for p in [[0.0f32, 0.0], [0.3, -0.2], [-0.5, 0.6]] {
        let above = winding_number_exact(&mesh, [p[0], p[1], 1e-5]);
        let below = winding_number_exact(&mesh, [p[0], p[1], -1e-5]);
        assert!((above + 0.5).abs() < 1e-3, "{p:?}: {above}");
        assert!((below - 0.5).abs() < 1e-3, "{p:?}: {below}");
        assert!((below - above - 1.0).abs() < 2e-3);
    }
    // In the disc's plane but outside it every solid angle is exactly 0 (det = 0, positive denominator).
    for p in [[1.5f32, 0.0], [0.0, -1.2], [3.0, 4.0], [-1.01, 0.3]] {
        let q = [p[0], p[1], 0.0];
        assert!(winding_number_exact(&mesh, q).abs() < 1e-6, "{q:?}");
        assert!(tree.winding_number(q).abs() < 1e-6, "{q:?}");
    }
}

#[test]
fn tree_matches_exact_around_a_bent_sheet() {
    for seed in [1u64, 2, 3] {
        let mesh = bent_sheet(40, seed); // 3042 faces
        let tree = WindingTree::new(&mesh).unwrap();
        assert_eq!(tree.beta(), DEFAULT_BETA);
        let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
        let mut queries: Vec<[f32; 3]> = (0..1500)
            .map(|_| [0, 1, 2].map(|_| rng.random_range(-0.2f32..1.2)))
            .collect();
        // And points just off the sheet, where the field is steep.
        for _ in 0..500 {
            let v = mesh.verts[rng.random_range(0..mesh.verts.len())];
            queries.push(v.map(|x| x + rng.random_range(-0.01f32..0.01)));
        }
        let approx = tree.winding_numbers(&queries);
        let exact: Vec<f32> = queries
            .iter()
            .map(|q| winding_number_exact(&mesh, *q))
            .collect();
        let mut sum_err = 0.0f64;
        let mut max_err = 0.0f32;
        for (t, x) in approx.iter().zip(&exact) {
            let e = (t - x).abs();
            sum_err += f64::from(e);
            max_err = max_err.max(e);
        }
        eprintln!(
            "seed {seed}: max {max_err:e} mean {:e}",
            sum_err / queries.len() as f64
        );
        // Measured at β = 2, order 2: max error 2.6e-3, 2.7e-3, 3.3e-3 for the three sheets (mean ≈ 4e-4).
        assert!(
            max_err < 4e-3,
            "seed {seed}: max |tree − exact| = {max_err}"
        );
        // A larger β is more accurate, and so is each expansion order over the one below it (a wrong sign or
        // factor in the order-1 or order-2 terms would make them worse than the dipole term alone).
        let mean_err = |t: &WindingTree| -> (f32, f64) {
            let mut max = 0.0f32;
            let mut sum = 0.0f64;
            for (q, e) in queries.iter().zip(&exact) {
                let d = (t.winding_number(*q) - e).abs();
                max = max.max(d);
                sum += f64::from(d);
            }
            (max, sum / queries.len() as f64)
        };
        let (max4, _) = mean_err(&tree.clone().with_beta(4.0).unwrap());
        assert!(max4 < max_err / 4.0, "β = 4: {max4} vs β = 2: {max_err}");
        let by_order: Vec<(f32, f64)> = (0..3)
            .map(|o| mean_err(&tree.clone().with_order(o).unwrap()))
            .collect();
        eprintln!("seed {seed}: β = 4 max {max4:e}; by order {by_order:?}");
        assert!(
            by_order[2].1 < by_order[1].1 && by_order[1].1 < by_order[0].1,
            "{by_order:?}"
        );
        assert!(by_order[2].0 < by_order[0].0 / 4.0, "{by_order:?}");
    }
}

#[test]
fn expansion_error_falls_with_distance_at_the_rate_of_its_order() {
    // A wrinkled patch of 2·12² triangles within radius ≈ 0.1 of the origin; queries at distances ≥ 5 patch radii
    // so the root node takes its expansion. The order-p remainder is O(r^(p+1) / d^(p+3)): doubling d divides the
    // error by ≈ 2^(p+3) (8, 16, 32). A wrong coefficient in an order-1 or order-2 term leaves an O(1/d^(p+2))
    // (or larger) error and fails the rate.
    let n = 13;
    let mut verts = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let (u, v) = (
                i as f32 / (n - 1) as f32 - 0.5,
                j as f32 / (n - 1) as f32 - 0.5,
            );
            verts.push([
                0.14 * u,
                0.14 * v,
                0.03 * (7.0 * u).sin() + 0.04 * u * v + 0.02 * (5.0 * v).cos(),
            ]);
        }
    }
    let mut faces = Vec::new();
    for i in 0..n as u32 - 1 {
        for j in 0..n as u32 - 1 {
            let a = i * n as u32 + j;
            faces.push([a, a + n as u32, a + 1]);
            faces.push([a + 1, a + n as u32, a + n as u32 + 1]);
        }
    }
    let mesh = TriMesh { verts, faces };
    let dirs: [[f32; 3]; 4] = [
        [0.3, 0.2, 0.93],
        [0.8, -0.5, 0.33],
        [-0.6, 0.7, -0.39],
        [0.1, -0.95, -0.3],
    ];
    for order in 0..3usize {
        let tree = WindingTree::new(&mesh).unwrap().with_order(order).unwrap();
        let err = |d: f32| -> f64 {
            dirs.iter()
                .map(|u| {
                    let q = u.map(|c| c * d);
                    f64::from((tree.winding_number(q) - winding_number_exact(&mesh, q)).abs())
                })
                .sum::<f64>()
        };
        let (e1, e2) = (err(0.5), err(1.0));
        let rate = e1 / e2;
        let want = 2f64.powi(order as i32 + 3);
        eprintln!("order {order}: error {e1:e} at d = 0.5, {e2:e} at d = 1, ratio {rate:.1} (ideal {want})");
        assert!(
            rate > 0.7 * want && rate < 1.5 * want,
            "order {order}: ratio {rate}"
        );
    }
}

#[test]
fn flipping_the_faces_negates_the_winding_number() {
    let mesh = bent_sheet(20, 9);
    let flipped = TriMesh {
        verts: mesh.verts.clone(),
        faces: mesh.faces.iter().map(|f| [f[0], f[2], f[1]]).collect(),
    };
    let (tree, tree_f) = (
        WindingTree::new(&mesh).unwrap(),
        WindingTree::new(&flipped).unwrap(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut nonzero = 0;
    for _ in 0..300 {
        let q = [0, 1, 2].map(|_| rng.random_range(-0.5f32..1.5));
        let (e, ef) = (
            winding_number_exact(&mesh, q),
            winding_number_exact(&flipped, q),
        );
        // Each solid angle is atan2(−det, den) = −atan2(det, den) exactly, so the sums negate bit for bit.
        assert_eq!(ef, -e, "{q:?}");
        assert_eq!(tree_f.winding_number(q), -tree.winding_number(q), "{q:?}");
        if e.abs() > 0.05 {
            nonzero += 1;
        }
    }
    assert!(
        nonzero > 30,
        "the test must see a non-trivial field ({nonzero})"
    );
}

#[test]
fn volume_is_c_order_with_x_slowest() {
    // An asymmetric box: any axis swap moves the inside region.
    let boxed = cuboid([0.12, 0.25, 0.55], [0.35, 0.78, 0.88]);
    let res = 11;
    let vol = winding_number_volume(&boxed, res).unwrap();
    assert_eq!(vol.len(), res * res * res);
    let at = |ix: usize, iy: usize, iz: usize| vol[(ix * res + iy) * res + iz];
    let h = 1.0 / (res - 1) as f32;
    // (x, y, z) = (0.2, 0.5, 0.7) is inside; the permuted points are not.
    assert!((at(2, 5, 7) - 1.0).abs() < 1e-3, "{}", at(2, 5, 7));
    assert!(at(7, 5, 2).abs() < 1e-3 && at(5, 2, 7).abs() < 1e-3 && at(2, 7, 5).abs() < 1e-3);
    let inside = vol.iter().filter(|&&w| w > 0.5).count();
    // Grid points strictly inside: x ∈ {0.2, 0.3}, y ∈ {0.3..0.7} (5), z ∈ {0.6..0.8} (3).
    assert_eq!(inside, 2 * 5 * 3);
    // Every grid point against the exact sum, on an open bent sheet too (fractional values).
    let sheet = bent_sheet(16, 4);
    let vs = winding_number_volume(&sheet, res).unwrap();
    for (mesh, v) in [(&boxed, &vol), (&sheet, &vs)] {
        for ix in 0..res {
            for iy in 0..res {
                for iz in 0..res {
                    let q = [ix as f32 * h, iy as f32 * h, iz as f32 * h];
                    let e = winding_number_exact(mesh, q);
                    let got = v[(ix * res + iy) * res + iz];
                    assert!((got - e).abs() < 5e-3, "({ix}, {iy}, {iz}): {got} vs {e}");
                }
            }
        }
    }
    assert!(vs
        .iter()
        .any(|w| w.abs() > 0.2 && (w.abs() - 1.0).abs() > 0.2));
}

#[test]
fn errors_are_typed() {
    use gaptdar::Error;
    let is_invalid = |r: Result<WindingTree, Error>| matches!(r, Err(Error::InvalidInput(_)));
    assert!(is_invalid(WindingTree::new(&TriMesh::default())));
    let mut m = cuboid([0.0; 3], [1.0; 3]);
    assert!(is_invalid(WindingTree::new(&TriMesh {
        verts: m.verts.clone(),
        faces: vec![]
    })));
    m.verts[3][1] = f32::NAN;
    assert!(is_invalid(WindingTree::new(&m)));
    m.verts[3][1] = f32::INFINITY;
    assert!(is_invalid(WindingTree::new(&m)));
    let mut m = cuboid([0.0; 3], [1.0; 3]);
    m.faces.push([0, 1, 8]);
    assert!(is_invalid(WindingTree::new(&m)));
    let ok = cuboid([0.0; 3], [1.0; 3]);
    for res in [0, 1] {
        assert!(matches!(
            winding_number_volume(&ok, res),
            Err(Error::InvalidInput(_))
        ));
    }
    assert!(matches!(
        winding_number_volume(&TriMesh::default(), 4),
        Err(Error::InvalidInput(_))
    ));
    let tree = WindingTree::new(&ok).unwrap();
    for beta in [0.5f32, f32::NAN, f32::INFINITY, -2.0] {
        assert!(is_invalid(tree.clone().with_beta(beta)));
    }
    assert_eq!(tree.with_beta(3.0).unwrap().beta(), 3.0);
}
