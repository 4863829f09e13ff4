//! Marching cubes and the GarmentNets post-processing of `gaptdar::geom::marching_cubes`: the transcribed tables
//! against the cube's geometry, a welded watertight sphere (Euler characteristic 2, consistent orientation down the
//! gradient, vertices on the sphere, enclosed volume), planes along each axis (open sheets over the whole grid),
//! fields that hit the level exactly, random closed fields, the typed errors, and the Gaussian gradient magnitude
//! against a ramp and a brute-force 3-D convolution; then cap removal on a real winding-number field.

use std::collections::{HashMap, HashSet};
use std::f64::consts::PI;

use gaptdar::geom::marching_cubes::{
    case_triangles, gaussian_gradient_magnitude, gaussian_kernel1d, marching_cubes,
    remove_faces_below, sample_floor, sample_floor_at, CORNERS, EDGE_CORNERS, EDGE_TABLE,
    TRI_TABLE,
};
use gaptdar::geom::winding::winding_number_volume;
use gaptdar::geom::{check_manifold, edge_faces, unique_edges, TriMesh};
use gaptdar::Error;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The six faces of the cell as corner sets, in Bourke's numbering.
const CUBE_FACES: [[usize; 4]; 6] = [
    [0, 1, 2, 3],
    [4, 5, 6, 7],
    [0, 1, 5, 4],
    [1, 2, 6, 5],
    [2, 3, 7, 6],
    [3, 0, 4, 7],
];

fn grid_field(dims: [usize; 3], mut f: impl FnMut([usize; 3]) -> f32) -> Vec<f32> {
    let mut v = Vec::with_capacity(dims.iter().product());
    for ix in 0..dims[0] {
        for iy in 0..dims[1] {
            for iz in 0..dims[2] {
                v.push(f([ix, iy, iz]));
            }
        }
    }
    v
}

fn tri_normal(m: &TriMesh, f: [u32; 3]) -> [f64; 3] {
    let [a, b, c] = f.map(|i| m.verts[i as usize].map(f64::from));
    let (u, v) = (
        [0, 1, 2].map(|k| b[k] - a[k]),
        [0, 1, 2].map(|k| c[k] - a[k]),
    );
    [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ]
}

/// Signed enclosed volume by the divergence theorem, `Σ a·(b × c) / 6`.
fn signed_volume(m: &TriMesh) -> f64 {
    m.faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| m.verts[i as usize].map(f64::from));
            (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]))
                / 6.0
        })
        .sum()
}

/// Every edge in exactly two faces, traversed once in each direction.
fn assert_watertight_and_oriented(m: &TriMesh, what: &str) {
    assert!(!m.faces.is_empty(), "{what}: empty");
    for (e, fs) in edge_faces(&m.faces) {
        assert_eq!(fs.len(), 2, "{what}: edge {e:?} in {} faces", fs.len());
    }
    let mut directed = HashSet::new();
    for f in &m.faces {
        for k in 0..3 {
            assert!(
                directed.insert((f[k], f[(k + 1) % 3])),
                "{what}: directed edge {:?} twice (inconsistent orientation)",
                (f[k], f[(k + 1) % 3])
            );
        }
    }
}

fn euler(m: &TriMesh) -> i64 {
    m.verts.len() as i64 - unique_edges(&m.faces).len() as i64 + m.faces.len() as i64
}

/// The segments a case's triangles leave on the boundary of the cell (directed edges not matched by their
/// reverse), restricted to cube face `face`.
fn face_segments(case: usize, face: [usize; 4]) -> HashSet<(usize, usize)> {
    let on_face = |e: usize| EDGE_CORNERS[e].iter().all(|c| face.contains(c));
    let mut directed = HashSet::new();
    for t in case_triangles(case as u8) {
        for k in 0..3 {
            directed.insert((t[k], t[(k + 1) % 3]));
        }
    }
    directed
        .iter()
        .copied()
        .filter(|&(a, b)| !directed.contains(&(b, a)) && on_face(a) && on_face(b))
        .collect()
}

fn ambiguous(case: usize, face: [usize; 4]) -> bool {
    let b = face.map(|c| (case >> c) & 1);
    b == [1, 0, 1, 0] || b == [0, 1, 0, 1]
}

#[test]
fn tables_match_the_cube_geometry() {
    // Corner and edge numbering: edges join corners one unit step apart.
    for [a, b] in EDGE_CORNERS {
        let d: usize = (0..3).map(|k| CORNERS[a][k].abs_diff(CORNERS[b][k])).sum();
        assert_eq!(d, 1);
    }
    let mut mismatched_complements = Vec::new();
    for case in 0..256usize {
        let below = |c: usize| (case >> c) & 1 == 1;
        // The edge table is exactly the set of edges with one corner below the level.
        let crossed: u16 = (0..12)
            .filter(|&e| below(EDGE_CORNERS[e][0]) != below(EDGE_CORNERS[e][1]))
            .map(|e| 1u16 << e)
            .sum();
        assert_eq!(EDGE_TABLE[case], crossed, "edge table, case {case}");
        // Triangle rows: triples, ended by −1, padded with −1.
        let row = TRI_TABLE[case];
        let len = row.iter().position(|&x| x < 0).unwrap_or(16);
        assert!(
            len % 3 == 0 && row[len..].iter().all(|&x| x == -1),
            "case {case}: {row:?}"
        );
        let tris: Vec<[usize; 3]> = case_triangles(case as u8).collect();
        assert_eq!(tris.len() * 3, len);
        // The triangles use exactly the crossed edges.
        let used: u16 = tris.iter().flatten().fold(0, |m, &e| m | (1 << e));
        assert_eq!(
            used, crossed,
            "case {case}: triangles use edges {used:#x}, crossed {crossed:#x}"
        );
        // Within a cell the triangles form a consistently oriented surface: no directed edge twice, and every
        // unmatched segment lies on a face of the cube (the surface closes up through the neighbours).
        let mut directed = HashSet::new();
        for t in &tris {
            assert!(
                t[0] != t[1] && t[1] != t[2] && t[0] != t[2],
                "case {case}: {t:?}"
            );
            for k in 0..3 {
                assert!(
                    directed.insert((t[k], t[(k + 1) % 3])),
                    "case {case}: {t:?}"
                );
            }
        }
        for &(a, b) in &directed {
            if !directed.contains(&(b, a)) {
                let corners: HashSet<usize> = EDGE_CORNERS[a]
                    .iter()
                    .chain(&EDGE_CORNERS[b])
                    .copied()
                    .collect();
                assert!(
                    CUBE_FACES
                        .iter()
                        .any(|f| corners.iter().all(|c| f.contains(c))),
                    "case {case}: boundary segment {a}→{b} crosses the cell"
                );
            }
        }
        // Every triangle, placed at the edge midpoints, faces the corners below the level (normals down the
        // gradient, the orientation marching_cubes documents).
        let mid = |e: usize| {
            let [a, b] = EDGE_CORNERS[e];
            [0, 1, 2].map(|k| 0.5 * (CORNERS[a][k] + CORNERS[b][k]) as f64)
        };
        for t in &tris {
            let [p, q, r] = t.map(mid);
            let (u, v) = (
                [0, 1, 2].map(|k| q[k] - p[k]),
                [0, 1, 2].map(|k| r[k] - p[k]),
            );
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            let down: f64 = t
                .iter()
                .map(|&e| {
                    let [a, b] = EDGE_CORNERS[e];
                    let (lo, hi) = if below(a) { (a, b) } else { (b, a) };
                    (0..3)
                        .map(|k| n[k] * (CORNERS[lo][k] as f64 - CORNERS[hi][k] as f64))
                        .sum::<f64>()
                })
                .sum();
            assert!(
                down > 0.0,
                "case {case}: triangle {t:?} faces up the gradient"
            );
        }
        // Cases without an ambiguous face have as many triangles as their complement, and leave the same
        // segments on each face, reversed. (88 of the 256 cases, all with an ambiguous face, do not: Bourke's
        // table has no complementary symmetry there, see below.)
        let has_ambiguous = CUBE_FACES.iter().any(|&f| ambiguous(case, f));
        let comp = case_triangles(255 - case as u8).count();
        if !has_ambiguous {
            assert_eq!(tris.len(), comp, "case {case} vs {}", 255 - case);
            for f in CUBE_FACES {
                let rev: HashSet<(usize, usize)> = face_segments(255 - case, f)
                    .iter()
                    .map(|&(a, b)| (b, a))
                    .collect();
                assert_eq!(face_segments(case, f), rev, "case {case}, face {f:?}");
            }
        } else if tris.len() != comp {
            mismatched_complements.push(case);
        }
    }
    assert_eq!(mismatched_complements.len(), 88);
    // Watertightness across cells: the segments a cell leaves on a face depend only on that face's four corners
    // (so the two cells sharing the face agree), and an ambiguous face always has its below-level corners cut off.
    for f in CUBE_FACES {
        let mut by_face_config: HashMap<[usize; 4], HashSet<(usize, usize)>> = HashMap::new();
        for case in 0..256usize {
            let key = f.map(|c| (case >> c) & 1);
            let segs = face_segments(case, f);
            if let Some(prev) = by_face_config.get(&key) {
                assert_eq!(
                    prev, &segs,
                    "face {f:?} config {key:?}: case {case} differs"
                );
            } else {
                by_face_config.insert(key, segs.clone());
            }
            if ambiguous(case, f) {
                for (a, b) in segs {
                    let shared: Vec<usize> = EDGE_CORNERS[a]
                        .iter()
                        .filter(|c| EDGE_CORNERS[b].contains(c))
                        .copied()
                        .collect();
                    assert_eq!(shared.len(), 1);
                    assert_eq!(
                        (case >> shared[0]) & 1,
                        1,
                        "case {case}: cuts off an above corner"
                    );
                }
            }
        }
    }
}

#[test]
fn sphere_is_watertight_genus_zero_and_accurate() {
    let n = 40;
    let h = 1.0 / (n - 1) as f32;
    let (c, r) = ([0.513f32, 0.478, 0.496], 0.3f32);
    let dist = |p: [f32; 3]| {
        ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt()
    };
    let values = grid_field([n; 3], |i| dist(i.map(|x| x as f32 * h)));
    let mesh = marching_cubes(&values, [n; 3], r, [0.0; 3], [h; 3]).unwrap();
    assert_watertight_and_oriented(&mesh, "sphere");
    check_manifold(&mesh, 0.0).unwrap();
    assert_eq!(euler(&mesh), 2);
    // Vertices on the sphere: the distance field is not linear along an edge, off by ≲ h²/8r.
    let worst = mesh
        .verts
        .iter()
        .map(|&p| (dist(p) - r).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 0.05 * h, "worst radial error {} cells", worst / h);
    // Normals point down the gradient of |p − c|, i.e. into the sphere: every face, and a negative volume.
    for &f in &mesh.faces {
        let nrm = tri_normal(&mesh, f);
        let p = mesh.verts[f[0] as usize];
        let out: f64 = (0..3).map(|k| nrm[k] * f64::from(p[k] - c[k])).sum();
        assert!(
            out < 0.0,
            "face {f:?} points out of a field increasing outwards"
        );
    }
    let want = 4.0 / 3.0 * PI * f64::from(r).powi(3);
    let vol = -signed_volume(&mesh);
    assert!((vol - want).abs() < 0.01 * want, "volume {vol} vs {want}");
    // The same surface of the flipped field (1 − f at level 1 − r) is the same set of points, oriented outwards.
    let flipped: Vec<f32> = values.iter().map(|v| 1.0 - v).collect();
    let out = marching_cubes(&flipped, [n; 3], 1.0 - r, [0.0; 3], [h; 3]).unwrap();
    assert_eq!(out.faces.len(), mesh.faces.len());
    assert!((signed_volume(&out) - vol).abs() < 1e-3 * want);
}

#[test]
fn planes_along_each_axis_cover_the_grid() {
    let dims = [12usize, 9, 10];
    let origin = [-1.0f32, 0.5, 2.0];
    let spacing = [0.1f32, 0.2, 0.05];
    for axis in 0..3 {
        // The level plane sits between grid planes 4 and 5 of `axis`.
        let level = origin[axis] + 4.37 * spacing[axis];
        let values = grid_field(dims, |i| origin[axis] + i[axis] as f32 * spacing[axis]);
        let mesh = marching_cubes(&values, dims, level, origin, spacing).unwrap();
        for p in &mesh.verts {
            assert!((p[axis] - level).abs() < 1e-5, "axis {axis}: {p:?}");
        }
        // The two other axes span the grid: area = product of their extents, vertices = their grid points.
        let others: Vec<usize> = (0..3).filter(|&k| k != axis).collect();
        let extent = |k: usize| (dims[k] - 1) as f64 * f64::from(spacing[k]);
        let area: f64 = mesh
            .faces
            .iter()
            .map(|&f| {
                let nrm = tri_normal(&mesh, f);
                0.5 * (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt()
            })
            .sum();
        let want = extent(others[0]) * extent(others[1]);
        assert!(
            (area - want).abs() < 1e-5 * want,
            "axis {axis}: area {area} vs {want}"
        );
        assert_eq!(mesh.verts.len(), dims[others[0]] * dims[others[1]]);
        // An open sheet: a disc (χ = 1), every edge in one or two faces, the one-face edges on the grid boundary.
        assert_eq!(euler(&mesh), 1, "axis {axis}");
        check_manifold(&mesh, 0.0).unwrap();
        let lo = |k: usize| origin[k];
        let hi = |k: usize| origin[k] + (dims[k] - 1) as f32 * spacing[k];
        let on_rim = |p: [f32; 3]| {
            others
                .iter()
                .any(|&k| (p[k] - lo(k)).abs() < 1e-5 || (p[k] - hi(k)).abs() < 1e-5)
        };
        let mut boundary = 0;
        for (e, fs) in edge_faces(&mesh.faces) {
            assert!(fs.len() == 1 || fs.len() == 2);
            if fs.len() == 1 {
                boundary += 1;
                let (a, b) = (mesh.verts[e[0] as usize], mesh.verts[e[1] as usize]);
                assert!(
                    on_rim(a) && on_rim(b),
                    "axis {axis}: boundary edge {a:?}–{b:?} inside the grid"
                );
            }
        }
        let perimeter_edges = 2 * (dims[others[0]] - 1 + dims[others[1]] - 1);
        assert_eq!(boundary, perimeter_edges);
        // Normals point to decreasing values: −axis.
        for &f in &mesh.faces {
            assert!(tri_normal(&mesh, f)[axis] < 0.0);
        }
    }
}

fn assert_no_nan_or_degenerate(m: &TriMesh, what: &str) {
    assert!(
        m.verts.iter().flatten().all(|c| c.is_finite()),
        "{what}: NaN vertex"
    );
    for &f in &m.faces {
        assert!(
            f[0] != f[1] && f[1] != f[2] && f[0] != f[2],
            "{what}: {f:?}"
        );
        let nrm = tri_normal(m, f);
        let a2 = nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2];
        assert!(a2 > 1e-16, "{what}: zero-area face {f:?}");
    }
    let distinct: HashSet<[u32; 3]> = m.verts.iter().map(|p| p.map(f32::to_bits)).collect();
    assert_eq!(
        distinct.len(),
        m.verts.len(),
        "{what}: two vertices at one position"
    );
}

#[test]
fn level_hitting_grid_values_exactly_gives_clean_faces() {
    // Integer squared distance from a grid point: 9 is hit exactly at (±3, 0, 0), (±2, ±2, ±1) and permutations.
    let n = 11;
    let values = grid_field([n; 3], |i| {
        i.iter().map(|&x| (x as f32 - 5.0).powi(2)).sum::<f32>()
    });
    let hits = values.iter().filter(|&&v| v == 9.0).count();
    assert_eq!(hits, 6 + 24);
    let mesh = marching_cubes(&values, [n; 3], 9.0, [0.0; 3], [1.0; 3]).unwrap();
    assert_no_nan_or_degenerate(&mesh, "r² = 9");
    // The surface still closes up (its vertices on grid points are shared by all their edges).
    assert_watertight_and_oriented(&mesh, "r² = 9");
    assert_eq!(euler(&mesh), 2);
    // A binary field at level 1: every crossing is exactly on a grid point with value 1, so many cell
    // triangles collapse; what remains must still be clean.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let bin: Vec<f32> = (0..8 * 9 * 7)
        .map(|_| if rng.random_bool(0.5) { 1.0 } else { 0.0 })
        .collect();
    let m = marching_cubes(&bin, [8, 9, 7], 1.0, [0.0; 3], [1.0; 3]).unwrap();
    assert_no_nan_or_degenerate(&m, "binary at 1");
    assert!(!m.faces.is_empty());
    // And at level 0.5 the same field gives edge midpoints and no collapsed face at all.
    let half = marching_cubes(&bin, [8, 9, 7], 0.5, [0.0; 3], [1.0; 3]).unwrap();
    assert_no_nan_or_degenerate(&half, "binary at 0.5");
    // A constant field equal to the level has nothing below it: no surface.
    let flat = vec![2.5f32; 27];
    assert!(marching_cubes(&flat, [3; 3], 2.5, [0.0; 3], [1.0; 3])
        .unwrap()
        .faces
        .is_empty());
}

#[test]
fn random_closed_fields_are_watertight() {
    // Random values inside, a border above the level: every component of the iso-surface is closed, including
    // every ambiguous configuration random values produce.
    for seed in 0..20u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dims = [7 + (seed % 3) as usize, 6, 8];
        let values = grid_field(dims, |i| {
            let border = (0..3).any(|k| i[k] == 0 || i[k] == dims[k] - 1);
            if border {
                1.0
            } else {
                rng.random_range(-1.0f32..1.0)
            }
        });
        let mesh = marching_cubes(&values, dims, 0.0, [0.3, -0.2, 0.1], [0.5, 0.25, 1.0]).unwrap();
        assert_watertight_and_oriented(&mesh, &format!("seed {seed}"));
        assert_no_nan_or_degenerate(&mesh, &format!("seed {seed}"));
        // The enclosed region is where the field is below 0 (normals point to it, so the volume is negative).
        assert!(signed_volume(&mesh) < 0.0, "seed {seed}");
    }
}

#[test]
fn one_vertex_per_crossed_edge() {
    let dims = [9usize, 8, 7];
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let values: Vec<f32> = (0..9 * 8 * 7)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let mesh = marching_cubes(&values, dims, 0.1, [0.0; 3], [1.0; 3]).unwrap();
    let idx = |i: [usize; 3]| (i[0] * dims[1] + i[1]) * dims[2] + i[2];
    let mut crossed = 0;
    for ix in 0..dims[0] {
        for iy in 0..dims[1] {
            for iz in 0..dims[2] {
                for k in 0..3 {
                    let mut j = [ix, iy, iz];
                    j[k] += 1;
                    if j[k] < dims[k]
                        && ((values[idx([ix, iy, iz])] < 0.1) != (values[idx(j)] < 0.1))
                    {
                        crossed += 1;
                    }
                }
            }
        }
    }
    assert_eq!(mesh.verts.len(), crossed);
    // Each vertex lies on its grid edge where linear interpolation of the two values gives the level.
    for p in &mesh.verts {
        let on: Vec<usize> = (0..3).filter(|&k| p[k].fract() != 0.0).collect();
        assert_eq!(on.len(), 1, "{p:?} not on a grid edge");
        let k = on[0];
        let mut a = p.map(|c| c.floor() as usize);
        let t = p[k] - a[k] as f32;
        let va = values[idx(a)];
        a[k] += 1;
        let vb = values[idx(a)];
        assert!((va + t * (vb - va) - 0.1).abs() < 1e-5);
    }
}

#[test]
fn errors_are_typed() {
    let invalid = |r: gaptdar::Result<TriMesh>| matches!(r, Err(Error::InvalidInput(_)));
    let v = vec![0.0f32; 24];
    assert!(invalid(marching_cubes(
        &v,
        [2, 3, 3],
        0.5,
        [0.0; 3],
        [1.0; 3]
    )));
    assert!(invalid(marching_cubes(
        &v,
        [1, 4, 6],
        0.5,
        [0.0; 3],
        [1.0; 3]
    )));
    assert!(invalid(marching_cubes(
        &v,
        [2, 3, 4],
        f32::NAN,
        [0.0; 3],
        [1.0; 3]
    )));
    assert!(invalid(marching_cubes(
        &v,
        [2, 3, 4],
        0.5,
        [f32::INFINITY, 0.0, 0.0],
        [1.0; 3]
    )));
    let mut nan = v.clone();
    nan[7] = f32::NAN;
    assert!(invalid(marching_cubes(
        &nan,
        [2, 3, 4],
        0.5,
        [0.0; 3],
        [1.0; 3]
    )));
    assert!(marching_cubes(&v, [2, 3, 4], 0.5, [0.0; 3], [1.0; 3]).is_ok());
    let ggm_invalid = |r: gaptdar::Result<Vec<f32>>| matches!(r, Err(Error::InvalidInput(_)));
    assert!(ggm_invalid(gaussian_gradient_magnitude(&v, [2, 3, 3], 0.5)));
    assert!(ggm_invalid(gaussian_gradient_magnitude(&v, [2, 3, 4], 0.0)));
    assert!(ggm_invalid(gaussian_gradient_magnitude(
        &v,
        [2, 3, 4],
        f32::NAN
    )));
    assert!(ggm_invalid(gaussian_gradient_magnitude(
        &nan,
        [2, 3, 4],
        0.5
    )));
    assert!(ggm_invalid(sample_floor_at(
        &v,
        [2, 3, 4],
        &[[0.0; 3]],
        [0.0; 3],
        [0.0, 1.0, 1.0]
    )));
}

/// scipy's 1-D kernel, written out again from its definition (not from the crate) for the reference below.
fn reference_kernel(sigma: f64, order: usize) -> Vec<f64> {
    let radius = (4.0 * sigma + 0.5).floor() as i64;
    let xs: Vec<f64> = (-radius..=radius).map(|x| x as f64).collect();
    let phi: Vec<f64> = xs
        .iter()
        .map(|x| (-x * x / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f64 = phi.iter().sum();
    xs.iter()
        .zip(&phi)
        .map(|(x, p)| {
            if order == 0 {
                p / s
            } else {
                -x / (sigma * sigma) * p / s
            }
        })
        .collect()
}

#[test]
fn gradient_magnitude_of_a_ramp() {
    let dims = [24usize, 20, 22];
    let a = -1.7f32;
    for (axis, sigma) in [(0usize, 2.0f32), (1, 2.0), (2, 2.0), (0, 0.5), (2, 1.0)] {
        let values = grid_field(dims, |i| a * i[axis] as f32 + 3.0);
        let g = gaussian_gradient_magnitude(&values, dims, sigma).unwrap();
        // Away from the reflecting boundary the smoothing weights sum to 1 and the derivative kernel gives
        // a · Σ j² φ(j) / σ²: the slope times the sampled kernel's variance over σ². That is 1 − 3e-6 at σ = 2 and
        // 1.0 to 1e-9 at σ = 1, but 0.86 at σ = 0.5 (scipy gives the same; GarmentNets' σ).
        let k = reference_kernel(f64::from(sigma), 0);
        let radius = (k.len() / 2) as i64;
        let var: f64 = k
            .iter()
            .enumerate()
            .map(|(j, w)| w * ((j as i64 - radius) as f64).powi(2))
            .sum();
        let want = f64::from(a.abs()) * var / f64::from(sigma * sigma);
        if sigma >= 1.0 {
            assert!((want - f64::from(a.abs())).abs() < 1e-3 * f64::from(a.abs()));
        } else {
            assert!((want / f64::from(a.abs()) - 0.86).abs() < 0.01);
        }
        let r = radius as usize;
        for ix in 0..dims[0] {
            for iy in 0..dims[1] {
                for iz in 0..dims[2] {
                    let i = [ix, iy, iz];
                    if i[axis] < r || i[axis] + r >= dims[axis] {
                        continue;
                    }
                    let got = g[(ix * dims[1] + iy) * dims[2] + iz];
                    assert!(
                        (f64::from(got) - want).abs() < 1e-4,
                        "axis {axis} σ {sigma} at {i:?}: {got} vs {want}"
                    );
                }
            }
        }
    }
}

#[test]
fn gradient_magnitude_matches_a_brute_force_convolution() {
    // Half-sample symmetric reflection, written out: …, 1, 0 | 0, 1, …, n−1 | n−1, n−2, …, repeated.
    fn reflect(mut i: i64, n: i64) -> usize {
        loop {
            if i < 0 {
                i = -i - 1;
            } else if i >= n {
                i = 2 * n - 1 - i;
            } else {
                return i as usize;
            }
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    // σ = 1.3 has radius 5, longer than the 4-point axis: the reflection repeats.
    for (dims, sigma) in [([6usize, 7, 5], 0.5f32), ([4, 9, 6], 1.3), ([5, 5, 5], 0.8)] {
        let values: Vec<f32> = (0..dims.iter().product::<usize>())
            .map(|_| rng.random_range(0.0f32..1.0))
            .collect();
        let got = gaussian_gradient_magnitude(&values, dims, sigma).unwrap();
        let g0 = reference_kernel(f64::from(sigma), 0);
        let g1 = reference_kernel(f64::from(sigma), 1);
        for (a, b) in gaussian_kernel1d(f64::from(sigma), true).iter().zip(&g1) {
            assert!((a - b).abs() < 1e-15);
        }
        let rad = (g0.len() / 2) as i64;
        let n = dims.map(|d| d as i64);
        for ix in 0..n[0] {
            for iy in 0..n[1] {
                for iz in 0..n[2] {
                    let mut sq = 0.0f64;
                    for d in 0..3 {
                        let w = |axis: usize, j: i64| {
                            let k = if axis == d { &g1 } else { &g0 };
                            k[(j + rad) as usize]
                        };
                        // out(p) = Σ_j K(j) in(p − j) over the full 3-D kernel K = w_x ⊗ w_y ⊗ w_z.
                        let mut s = 0.0f64;
                        for jx in -rad..=rad {
                            for jy in -rad..=rad {
                                for jz in -rad..=rad {
                                    let src = [
                                        reflect(ix - jx, n[0]),
                                        reflect(iy - jy, n[1]),
                                        reflect(iz - jz, n[2]),
                                    ];
                                    let v = values[(src[0] * dims[1] + src[1]) * dims[2] + src[2]];
                                    s += w(0, jx) * w(1, jy) * w(2, jz) * f64::from(v);
                                }
                            }
                        }
                        sq += s * s;
                    }
                    let i = ((ix * n[1] + iy) * n[2] + iz) as usize;
                    let want = sq.sqrt();
                    assert!(
                        (f64::from(got[i]) - want).abs() < 1e-5,
                        "dims {dims:?} σ {sigma} at ({ix}, {iy}, {iz}): {} vs {want}",
                        got[i]
                    );
                }
            }
        }
    }
}

#[test]
fn sampling_and_face_removal() {
    let dims = [3usize, 4, 5];
    let values: Vec<f32> = (0..60).map(|i| i as f32).collect();
    let idx = |i: [usize; 3]| ((i[0] * dims[1] + i[1]) * dims[2] + i[2]) as f32;
    // floor per axis, clamped.
    assert_eq!(
        sample_floor(&values, dims, [1.9, 2.2, 3.99]),
        idx([1, 2, 3])
    );
    assert_eq!(sample_floor(&values, dims, [-0.5, 0.0, 0.0]), 0.0);
    assert_eq!(sample_floor(&values, dims, [7.0, 9.0, 9.0]), 59.0);
    let at = sample_floor_at(
        &values,
        dims,
        &[[1.0, 1.5, 2.5]],
        [0.5, 0.5, 0.5],
        [0.5, 0.5, 0.5],
    )
    .unwrap();
    assert_eq!(at, vec![idx([1, 2, 4])]);

    let mesh = TriMesh {
        verts: vec![
            [0.0; 3],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0],
            [2.0, 2.0, 0.0],
        ],
        faces: vec![[0, 1, 2], [1, 3, 2], [3, 4, 2]],
    };
    let kept = remove_faces_below(&mesh, &[1.0, 1.0, 1.0, 1.0, 0.2], 0.5);
    assert_eq!(kept.faces.len(), 2);
    assert_eq!(kept.verts.len(), 4, "vertex 4 is unused and dropped");
    assert!(!kept.verts.contains(&[2.0, 2.0, 0.0]));
    let none = remove_faces_below(&mesh, &[1.0, 0.0, 1.0, 1.0, 1.0], 0.5);
    // Vertex 1 is below: only face [3, 4, 2] stays, renumbered in first-use order.
    assert_eq!(none.faces, vec![[0, 1, 2]]);
    assert_eq!(
        none.verts,
        vec![[1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [0.0, 1.0, 0.0]]
    );
}

#[test]
fn cap_removal_opens_a_tube_at_its_ends() {
    // GarmentNets on a known garment: an open tube (two openings), its winding-number field, the 0.5 iso-surface
    // (which closes the openings with caps where w ≈ ½ varies slowly), the gradient magnitude at σ = 0.5, and the
    // removal of low-gradient faces: the caps go, the wall stays.
    let (around, rings) = (48usize, 24usize);
    let (cx, cz, radius, y0, y1) = (0.5f32, 0.5f32, 0.25f32, 0.2f32, 0.8f32);
    let mut verts = Vec::new();
    for j in 0..rings {
        for i in 0..around {
            let a = 2.0 * std::f32::consts::PI * i as f32 / around as f32;
            let y = y0 + (y1 - y0) * j as f32 / (rings - 1) as f32;
            verts.push([cx + radius * a.cos(), y, cz + radius * a.sin()]);
        }
    }
    let mut faces = Vec::new();
    for j in 0..rings as u32 - 1 {
        for i in 0..around as u32 {
            let (a, b) = (
                j * around as u32 + i,
                j * around as u32 + (i + 1) % around as u32,
            );
            faces.push([a, a + around as u32, b]);
            faces.push([b, a + around as u32, b + around as u32]);
        }
    }
    let tube = TriMesh { verts, faces };
    let res = 48;
    let h = 1.0 / (res - 1) as f32;
    let wnf = winding_number_volume(&tube, res).unwrap();
    let surf = marching_cubes(&wnf, [res; 3], 0.5, [0.0; 3], [h; 3]).unwrap();
    let ggm = gaussian_gradient_magnitude(&wnf, [res; 3], 0.5).unwrap();
    let vals = sample_floor_at(&ggm, [res; 3], &surf.verts, [0.0; 3], [h; 3]).unwrap();
    let is_cap = |p: &[f32; 3]| {
        let rr = ((p[0] - cx).powi(2) + (p[2] - cz).powi(2)).sqrt();
        rr < 0.6 * radius
    };
    let is_wall = |p: &[f32; 3]| {
        let rr = ((p[0] - cx).powi(2) + (p[2] - cz).powi(2)).sqrt();
        (rr - radius).abs() < 2.0 * h && p[1] > y0 + 2.0 * h && p[1] < y1 - 2.0 * h
    };
    let cap_max = surf
        .verts
        .iter()
        .zip(&vals)
        .filter(|(p, _)| is_cap(p))
        .map(|(_, v)| *v)
        .fold(0.0f32, f32::max);
    let wall_min = surf
        .verts
        .iter()
        .zip(&vals)
        .filter(|(p, _)| is_wall(p))
        .map(|(_, v)| *v)
        .fold(f32::INFINITY, f32::min);
    assert!(surf.verts.iter().any(is_cap) && surf.verts.iter().any(is_wall));
    eprintln!("gradient magnitude: caps ≤ {cap_max}, wall ≥ {wall_min}");
    assert!(
        cap_max < wall_min,
        "cap gradient up to {cap_max}, wall from {wall_min}"
    );
    let threshold = 0.5 * (cap_max + wall_min);
    let cloth = remove_faces_below(&surf, &vals, threshold);
    assert!(cloth.verts.iter().all(|p| !is_cap(p)));
    let wall_faces = |m: &TriMesh| {
        m.faces
            .iter()
            .filter(|f| f.iter().all(|&i| is_wall(&m.verts[i as usize])))
            .count()
    };
    assert_eq!(wall_faces(&cloth), wall_faces(&surf));
    // The result is open: it has boundary edges (the rims of the removed caps).
    assert!(edge_faces(&cloth.faces).iter().any(|(_, f)| f.len() == 1));
}
