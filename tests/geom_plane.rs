//! Projection planes (`gaptdar::geom::plane`), their supervision (`geom::gt_plane`) and the eq. (3) pre-alignment
//! (`geom::prealign`): the signed basis is orthonormal and right-handed, projection round-trips, eq. (1)–(2) as
//! printed folds points the signed basis keeps apart, the SVD / xOz ablation planes, the GT plane of a flat sheet is
//! its normal (and of a folded sheet the layers' normal), overlap and centroid against hand-computed values, and the
//! tensor projection against the CPU one with f64 finite-difference gradients.

mod nn_common;

use candle_core::{DType, Device, Tensor};
use gaptdar::geom::gt_plane::{
    gt_plane, heat_targets, hemisphere_directions, offset_targets, projection_coverage,
    surface_centroid, GtPlaneOptions,
};
use gaptdar::geom::plane::{in_plane_basis, orient_up, Plane};
use gaptdar::geom::prealign::PreAlignment;
use gaptdar::geom::TriMesh;
use gaptdar::models::gaptdar::planes::BatchPlanes;
use nn_common::{flat, grad_check, rand_t, rand_vec, rng, var};

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let l = dot(v, v).sqrt();
    v.map(|c| c / l)
}

fn f64s(p: [f32; 3]) -> [f64; 3] {
    p.map(f64::from)
}

fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    dot(unit(a), unit(b)).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Normals to test the basis on: the axes both ways (±x takes the fallback), near-x, and random directions.
fn test_normals() -> Vec<[f64; 3]> {
    let mut out = vec![
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
        [1.0, 1e-4, 0.0],
        [1.0, 0.0, 2e-3],
    ];
    let mut r = rng(11);
    for _ in 0..40 {
        let v = rand_vec(&mut r, 3);
        out.push([v[0], v[1], v[2]]);
    }
    out.into_iter().map(unit).collect()
}

#[test]
fn signed_basis_is_orthonormal_and_right_handed() {
    for u in test_normals() {
        let (e1, e2) = in_plane_basis(u);
        for (x, y, want) in [
            (e1, e1, 1.0),
            (e2, e2, 1.0),
            (e1, e2, 0.0),
            (e1, u, 0.0),
            (e2, u, 0.0),
        ] {
            assert!((dot(x, y) - want).abs() < 1e-12, "u = {u:?}");
        }
        let n = cross(e1, e2);
        assert!(
            (0..3).all(|k| (n[k] - u[k]).abs() < 1e-12),
            "e1 × e2 ≠ u for {u:?}"
        );
        // e1 is the reference direction projected onto the plane: x, or z where u ∥ x
        let e = if (1.0 - u[0] * u[0]).max(0.0).sqrt() < 1e-3 {
            [0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let ep = unit([0, 1, 2].map(|k| e[k] - dot(e, u) * u[k]));
        assert!(
            (0..3).all(|k| (e1[k] - ep[k]).abs() < 1e-12),
            "e1 for {u:?}"
        );
    }
    // the f32 Plane::basis agrees
    let plane = Plane::new([0.3, 0.9, 0.2], [0.0; 3]).unwrap();
    let [e1, e2, u] = plane.basis().map(f64s);
    assert!(dot(e1, e2).abs() < 1e-6 && (dot(cross(e1, e2), u) - 1.0).abs() < 1e-6);
}

#[test]
fn projection_round_trips_and_matches_dot_products() {
    let mut r = rng(12);
    for u in test_normals() {
        let q = rand_vec(&mut r, 3);
        let plane =
            Plane::new(u.map(|c| c as f32), [q[0] as f32, q[1] as f32, q[2] as f32]).unwrap();
        let (e1, e2) = in_plane_basis(f64s(plane.normal()));
        let pts: Vec<[f32; 3]> = (0..20)
            .map(|_| {
                let v = rand_vec(&mut r, 3);
                [v[0] as f32, v[1] as f32, v[2] as f32]
            })
            .collect();
        let abd = plane.project(&pts);
        let back = plane.unproject(&abd);
        for ((p, c), b) in pts.iter().zip(&abd).zip(&back) {
            let rel = [0, 1, 2].map(|k| f64::from(p[k]) - f64::from(plane.pivot()[k]));
            let want = [dot(rel, e1), dot(rel, e2), dot(rel, f64s(plane.normal()))];
            for k in 0..3 {
                assert!((f64::from(c[k]) - want[k]).abs() < 1e-6, "{u:?}");
                assert!(
                    (b[k] - p[k]).abs() < 1e-6,
                    "round trip {u:?}: {b:?} vs {p:?}"
                );
            }
        }
    }
    // d is the signed height above the plane: q + 0.7 u → (0, 0, 0.7)
    let plane = Plane::new([0.0, 0.0, -2.0], [1.0, 2.0, 3.0]).unwrap();
    let c = plane.project(&[[1.0, 2.0, 3.0 - 0.7]])[0];
    assert!(c[0].abs() < 1e-6 && c[1].abs() < 1e-6 && (c[2] - 0.7).abs() < 1e-6);
    assert!(Plane::new([0.0; 3], [0.0; 3]).is_err());
    assert!(Plane::new([0.0, 1.0, f32::NAN], [0.0; 3]).is_err());
    assert!(Plane::new([0.0, 1.0, 0.0], [f32::INFINITY, 0.0, 0.0]).is_err());
}

/// Eq. (1)–(2) as printed: d = (p − q) × u, (d·e, ‖d × e‖).
fn eq1_as_printed(p: [f64; 3], q: [f64; 3], u: [f64; 3]) -> [f64; 2] {
    let d = cross([0, 1, 2].map(|k| p[k] - q[k]), unit(u));
    let de = cross(d, [1.0, 0.0, 0.0]);
    [d[0], dot(de, de).sqrt()]
}

#[test]
fn eq1_as_printed_folds_points_the_signed_basis_keeps_apart() {
    let u = [0.0, 1.0, 0.0];
    let plane = Plane::new([0.0, 1.0, 0.0], [0.0; 3]).unwrap();
    let (p, m) = ([1.0, 0.2, 0.5], [-1.0, 0.2, 0.5]); // mirror images across the pivot's x
    assert_eq!(
        eq1_as_printed(p, [0.0; 3], u),
        eq1_as_printed(m, [0.0; 3], u)
    );
    assert_eq!(eq1_as_printed(p, [0.0; 3], u), [-0.5, 1.0]);
    let ours = plane.project(&[[1.0, 0.2, 0.5], [-1.0, 0.2, 0.5]]);
    // u = +y: e1 = x, e2 = y × x = −z
    assert_eq!(ours, vec![[1.0, -0.5, 0.2], [-1.0, -0.5, 0.2]]);
}

/// A flat `w × h` sheet of `n × n` quads through `origin` spanned by the unit vectors `t1`, `t2`.
fn sheet(origin: [f64; 3], t1: [f64; 3], t2: [f64; 3], w: f64, h: f64, n: usize) -> TriMesh {
    let mut verts = Vec::new();
    for i in 0..=n {
        for j in 0..=n {
            let (s, t) = (w * j as f64 / n as f64, h * i as f64 / n as f64);
            verts.push([0, 1, 2].map(|k| (origin[k] + s * t1[k] + t * t2[k]) as f32));
        }
    }
    let mut faces = Vec::new();
    let id = |i: usize, j: usize| (i * (n + 1) + j) as u32;
    for i in 0..n {
        for j in 0..n {
            // alternate the diagonal so both triangle orientations in the raster occur
            if (i + j) % 2 == 0 {
                faces.push([id(i, j), id(i, j + 1), id(i + 1, j + 1)]);
                faces.push([id(i, j), id(i + 1, j + 1), id(i + 1, j)]);
            } else {
                faces.push([id(i, j), id(i, j + 1), id(i + 1, j)]);
                faces.push([id(i, j + 1), id(i + 1, j + 1), id(i + 1, j)]);
            }
        }
    }
    TriMesh { verts, faces }
}

fn tangents(n: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let a = if n[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    let t1 = unit(cross(n, a));
    (t1, cross(n, t1))
}

#[test]
fn gt_normal_of_a_flat_sheet_is_its_normal() {
    let opts = GtPlaneOptions::default();
    let cands = hemisphere_directions(opts.candidates);
    for n in [
        [0.0, 1.0, 0.0],
        [0.3, 0.9, 0.2],
        [1.0, 0.05, 0.1],
        [0.6, 0.2, -0.77],
        [0.0, -1.0, 0.4],
    ] {
        let n = unit(n);
        let (t1, t2) = tangents(n);
        let mesh = sheet([0.2, 0.5, -0.1], t1, t2, 0.8, 0.5, 12);
        let gt = gt_plane(&mesh, &opts).unwrap();
        let got = f64s(gt.plane.normal());
        // no self-overlap, so the least lossy candidate is the one most parallel to the sheet's normal
        assert_eq!(gt.coverage.overlap_area, 0.0, "n = {n:?}");
        let best = cands
            .iter()
            .map(|c| f64s(*c))
            .max_by(|a, b| dot(*a, n).abs().total_cmp(&dot(*b, n).abs()))
            .unwrap();
        assert!(
            angle_deg(got, best) < 1e-3,
            "n = {n:?}: got {got:?}, nearest candidate {best:?}"
        );
        assert!(angle_deg(got, orient_up(n)) < 3.5, "n = {n:?}: got {got:?}");
        assert!(got[1] >= 0.0);
        // the pivot is the sheet's centre
        let origin = [0.2, 0.5, -0.1];
        let centre = [0, 1, 2].map(|k| origin[k] + 0.4 * t1[k] + 0.25 * t2[k]);
        assert!((0..3).all(|k| (f64::from(gt.plane.pivot()[k]) - centre[k]).abs() < 1e-5));
        // foreshortening is exact: surface − projected = A(1 − |cos|)
        let c = gt.coverage;
        assert!((c.surface_area - 0.4).abs() < 1e-6);
        assert!((c.foreshortening_area() - 0.4 * (1.0 - dot(got, n).abs())).abs() < 1e-6);
    }
}

#[test]
fn gt_normal_of_a_folded_sheet_sees_both_layers_from_above() {
    // a 1 × 1 sheet folded in half about z = 0.5: two 1 × 0.5 layers 2 cm apart, tilted by 20° about x
    let tilt = 20f64.to_radians();
    let n = [0.0, tilt.cos(), tilt.sin()];
    let t2 = [0.0, -tilt.sin(), tilt.cos()];
    let lower = sheet([0.0; 3], [1.0, 0.0, 0.0], t2, 1.0, 0.5, 10);
    let upper = sheet(
        [0, 1, 2].map(|k| 0.02 * n[k]),
        [1.0, 0.0, 0.0],
        t2,
        1.0,
        0.5,
        10,
    );
    let base = lower.verts.len() as u32;
    let mesh = TriMesh {
        verts: [lower.verts, upper.verts].concat(),
        faces: [
            lower.faces,
            upper.faces.iter().map(|f| f.map(|i| i + base)).collect(),
        ]
        .concat(),
    };
    let gt = gt_plane(&mesh, &GtPlaneOptions::default()).unwrap();
    assert!(
        angle_deg(f64s(gt.plane.normal()), n) < 6.0,
        "{:?}",
        gt.plane.normal()
    );
    // one layer is hidden: about half the surface overlaps
    let c = gt.coverage;
    assert!((c.overlap_area - 0.5).abs() < 0.03, "{c:?}");
    assert!((c.covered_area - 0.5).abs() < 0.03, "{c:?}");
    // pure overlap would prefer looking edge-on; the lost area does not
    let edge_on =
        projection_coverage(&mesh, [0.0, -tilt.sin() as f32, tilt.cos() as f32], 128).unwrap();
    assert!(edge_on.overlap_area < c.overlap_area);
    assert!(
        edge_on.lost_area() > 1.5 * c.lost_area(),
        "{edge_on:?} vs {c:?}"
    );
}

#[test]
fn coverage_of_two_offset_squares() {
    // unit squares at y = 0 and y = 0.1, shifted by 0.5 in x: seen along y they overlap on a 0.5 × 1 strip
    let a = sheet([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0, 1.0, 4);
    let b = sheet(
        [0.5, 0.1, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
        1.0,
        1.0,
        4,
    );
    let base = a.verts.len() as u32;
    let mesh = TriMesh {
        verts: [a.verts, b.verts].concat(),
        faces: [
            a.faces,
            b.faces.iter().map(|f| f.map(|i| i + base)).collect(),
        ]
        .concat(),
    };
    let c = projection_coverage(&mesh, [0.0, 3.0, 0.0], 256).unwrap();
    assert!((c.surface_area - 2.0).abs() < 1e-9 && (c.projected_area - 2.0).abs() < 1e-9);
    assert!((c.overlap_area - 0.5).abs() < 0.02, "{c:?}");
    assert!((c.covered_area - 1.5).abs() < 0.02, "{c:?}");
    assert!((c.lost_area() - 0.5).abs() < 0.02);
    // seen along x they are two edge-on strips: nothing covered, everything lost to foreshortening
    let side = projection_coverage(&mesh, [1.0, 0.0, 0.0], 256).unwrap();
    assert!(
        side.projected_area < 1e-9
            && side.covered_area == 0.0
            && (side.lost_area() - 2.0).abs() < 1e-9
    );
    assert!(projection_coverage(&mesh, [0.0, 1.0, 0.0], 1).is_err());
    assert!(projection_coverage(&TriMesh::default(), [0.0, 1.0, 0.0], 64).is_err());
}

#[test]
fn hemisphere_directions_are_unit_upper_and_spread() {
    let d = hemisphere_directions(1024);
    assert_eq!(d.len(), 1024);
    assert!(d
        .iter()
        .all(|v| v[1] > 0.0 && (dot(f64s(*v), f64s(*v)) - 1.0).abs() < 1e-6));
    assert_eq!(d, hemisphere_directions(1024));
    // every direction of a probe set is within 3.2° of some candidate
    let mut r = rng(13);
    for _ in 0..200 {
        let v = rand_vec(&mut r, 3);
        let p = orient_up(unit([v[0], v[1], v[2]]));
        let nearest = d
            .iter()
            .map(|c| angle_deg(f64s(*c), p))
            .fold(f64::INFINITY, f64::min);
        assert!(nearest < 3.2, "{p:?}: {nearest}°");
    }
}

#[test]
fn surface_centroid_is_area_weighted() {
    // triangle A: area 0.5, centroid (1/3, 1/3, 0); triangle B: area 2, centroid (10 + 2/3, 2/3, 5)
    let mesh = TriMesh {
        verts: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [10.0, 0.0, 5.0],
            [12.0, 0.0, 5.0],
            [10.0, 2.0, 5.0],
        ],
        faces: vec![[0, 1, 2], [3, 4, 5]],
    };
    let c = surface_centroid(&mesh).unwrap();
    let want = [
        (0.5 / 3.0 + 2.0 * (10.0 + 2.0 / 3.0)) / 2.5,
        (0.5 / 3.0 + 2.0 * 2.0 / 3.0) / 2.5,
        2.0 * 5.0 / 2.5,
    ];
    for k in 0..3 {
        assert!(
            (f64::from(c[k]) - want[k]).abs() < 1e-5,
            "{c:?} vs {want:?}"
        );
    }
    let bad = TriMesh {
        verts: vec![[0.0; 3]],
        faces: vec![[0, 0, 1]],
    };
    assert!(surface_centroid(&bad).is_err());
}

#[test]
fn heat_and_offset_targets() {
    let q = [1.0, 2.0, 3.0];
    let pts = [[1.0, 2.0, 3.0], [1.2, 2.0, 3.0], [1.0, 2.3, 3.4]];
    let h = heat_targets(&pts, q, 0.2).unwrap();
    let want = [1.0, (-0.5f64).exp(), (-0.25 / 0.08f64).exp()];
    for k in 0..3 {
        assert!((f64::from(h[k]) - want[k]).abs() < 1e-6, "{h:?}");
    }
    let o = offset_targets(&pts, q);
    assert_eq!(o[0], [0.0; 3]);
    assert!((o[2][1] + 0.3).abs() < 1e-6 && (o[2][2] + 0.4).abs() < 1e-6);
    assert!(heat_targets(&pts, q, 0.0).is_err());
    assert!(heat_targets(&pts, q, f32::NAN).is_err());
}

#[test]
fn svd_plane_recovers_a_noisy_tilted_sheet() {
    let n = unit([0.2, -0.9, 0.3]);
    let (t1, t2) = tangents(n);
    let mut r = rng(14);
    let pts: Vec<[f32; 3]> = (0..500)
        .map(|_| {
            let v = rand_vec(&mut r, 3);
            [0, 1, 2].map(|k| {
                (0.5 + 0.4 * v[0] * t1[k] + 0.25 * v[1] * t2[k] + 0.003 * v[2] * n[k]) as f32
            })
        })
        .collect();
    let plane = Plane::svd(&pts).unwrap();
    let u = f64s(plane.normal());
    assert!(u[1] > 0.0, "oriented up");
    assert!(angle_deg(u, orient_up(n)) < 0.5, "{u:?}");
    let mean: Vec<f64> = (0..3)
        .map(|k| pts.iter().map(|p| f64::from(p[k])).sum::<f64>() / 500.0)
        .collect();
    assert!((0..3).all(|k| (f64::from(plane.pivot()[k]) - mean[k]).abs() < 1e-5));
    assert!(Plane::svd(&pts[..2]).is_err());
    assert!(Plane::svd(&[]).is_err());
}

#[test]
fn xoz_plane_has_world_up_normal() {
    let pts = [[0.0, 1.0, 2.0], [2.0, 3.0, 0.0]];
    let plane = Plane::xoz(&pts).unwrap();
    assert_eq!(plane.normal(), [0.0, 1.0, 0.0]);
    assert_eq!(plane.pivot(), [1.0, 2.0, 1.0]);
    // (a, b, d) = (Δx, −Δz, Δy)
    assert_eq!(
        plane.project(&pts),
        vec![[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    );
}

#[test]
fn xoy_plane_is_the_rest_garments_plane() {
    // a flat garment in NOCS orientation (x left→right, y hem→collar, z thin) lies in xOy: its xOy projection
    // keeps the in-plane layout, and d is its thickness coordinate
    let pts = [
        [0.0, 0.0, 0.5],
        [1.0, 0.0, 0.5],
        [0.0, 1.0, 0.52],
        [1.0, 1.0, 0.48],
    ];
    let plane = Plane::xoy(&pts).unwrap();
    assert_eq!(plane.normal(), [0.0, 0.0, 1.0]);
    let abd = plane.project(&pts);
    // (a, b) = (Δx, Δy) with e1 = x, e2 = z × x = y
    for (p, q) in pts.iter().zip(&abd) {
        assert!(
            (q[0] - (p[0] - 0.5)).abs() < 1e-6 && (q[1] - (p[1] - 0.5)).abs() < 1e-6,
            "{q:?}"
        );
        assert!((q[2] - (p[2] - 0.5)).abs() < 1e-6);
    }
    assert!(Plane::xoy(&[]).is_err());
}

#[test]
fn pre_alignment_fits_footprints_and_matches_centres() {
    let mut r = rng(15);
    let src: Vec<[f32; 3]> = (0..100)
        .map(|_| {
            let v = rand_vec(&mut r, 3);
            [
                (0.5 * v[0]) as f32,
                (0.3 * v[1]) as f32,
                (0.1 * v[2]) as f32,
            ]
        })
        .collect();
    // a scaled, shifted copy is recovered exactly
    let tgt: Vec<[f32; 3]> = src
        .iter()
        .map(|p| [0.6 * p[0] + 1.0, 0.6 * p[1] - 2.0, 0.6 * p[2] + 0.5])
        .collect();
    let fit = PreAlignment::fit(&src, &tgt).unwrap();
    assert!((fit.scale - 0.6).abs() < 1e-5);
    for (a, b) in fit.apply(&src).iter().zip(&tgt) {
        assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-5));
    }
    // footprint only: the target's third (thickness) extent and axis order do not matter; aspect preserved
    let src_box = [[0.0, 0.0, 0.0], [4.0, 2.0, 1.0]]; // sorted extents 4, 2, 1
    let tgt_box = [[0.0, 0.0, 0.0], [1.5, 0.0, 3.0]]; // sorted extents 3, 1.5, 0
    let fit = PreAlignment::fit(&src_box, &tgt_box).unwrap();
    assert_eq!(fit.scale, 0.75); // min(3/4, 1.5/2)
    assert_eq!(fit.source_centre, [2.0, 1.0, 0.5]);
    assert_eq!(fit.target_centre, [0.75, 0.0, 1.5]);
    assert_eq!(fit.apply_point([4.0, 2.0, 1.0]), [2.25, 0.75, 1.875]);
    // extents are paired by size, not by axis: the target's y (3) pairs with the source's x (4)
    let fit = PreAlignment::fit(&src_box, &[[0.0, 0.0, 0.0], [2.0, 3.0, 0.0]]).unwrap();
    assert_eq!(fit.scale, 0.75); // min(3/4, 2/2)
    assert!(PreAlignment::fit(&[[0.0; 3], [1.0, 0.0, 0.0]], &tgt_box).is_err());
    assert!(PreAlignment::fit(&[], &tgt_box).is_err());
}

#[test]
fn batch_projection_matches_the_plane_projection() {
    let normals = [[0.3f32, 0.9, 0.2], [2.0, 0.0, 0.0], [0.0, -0.5, 0.0]];
    let pivots = [[0.1f32, -0.2, 0.3], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]];
    let mut r = rng(16);
    let pts = rand_t(&mut r, &[3, 7, 3], DType::F32);
    let host: Vec<Vec<Vec<f32>>> = pts.to_vec3().unwrap();
    let nt = Tensor::new(&normals, &Device::Cpu).unwrap();
    let pt = Tensor::new(&pivots, &Device::Cpu).unwrap();
    let planes = BatchPlanes::new(&nt, &pt).unwrap();
    let abd: Vec<Vec<Vec<f32>>> = planes.project(&pts).unwrap().to_vec3().unwrap();
    for b in 0..3 {
        let plane = Plane::new(normals[b], pivots[b]).unwrap();
        let p: Vec<[f32; 3]> = host[b].iter().map(|v| [v[0], v[1], v[2]]).collect();
        let want = plane.project(&p);
        for (got, w) in abd[b].iter().zip(&want) {
            assert!(
                (0..3).all(|k| (got[k] - w[k]).abs() < 1e-5),
                "batch {b}: {got:?} vs {w:?}"
            );
        }
    }
    let back = planes.unproject(&planes.project(&pts).unwrap()).unwrap();
    let (a, b) = (flat(&back), flat(&pts));
    assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-5));
    assert!(BatchPlanes::new(
        &Tensor::zeros((1, 3), DType::F32, &Device::Cpu).unwrap(),
        &pt.narrow(0, 0, 1).unwrap()
    )
    .is_err());
    assert!(planes
        .project(&Tensor::zeros((2, 4, 3), DType::F32, &Device::Cpu).unwrap())
        .is_err());
}

#[test]
fn batch_projection_gradients_match_finite_differences() {
    let mut r = rng(17);
    let normals = var(Tensor::new(
        &[[0.3f64, 0.9, 0.2], [1.0, 0.0, 0.0], [-0.4, 0.3, 0.8]],
        &Device::Cpu,
    )
    .unwrap());
    let pivots = var(rand_t(&mut r, &[3, 3], DType::F64));
    let points = var(rand_t(&mut r, &[3, 5, 3], DType::F64));
    let coords = var(rand_t(&mut r, &[3, 5, 3], DType::F64));
    let project = || {
        BatchPlanes::new(normals.as_tensor(), pivots.as_tensor())
            .unwrap()
            .project(points.as_tensor())
            .unwrap()
    };
    let err = grad_check(
        &[normals.clone(), pivots.clone(), points.clone()],
        &project,
        45,
        18,
    );
    assert!(err < 1e-5, "project: worst relative FD error {err}");
    let unproject = || {
        BatchPlanes::new(normals.as_tensor(), pivots.as_tensor())
            .unwrap()
            .unproject(coords.as_tensor())
            .unwrap()
    };
    let err = grad_check(
        &[normals.clone(), pivots.clone(), coords.clone()],
        &unproject,
        45,
        19,
    );
    assert!(err < 1e-5, "unproject: worst relative FD error {err}");
}
