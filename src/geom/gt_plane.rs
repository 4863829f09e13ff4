//! Supervision for the voting-based projection (GaPT-DAR §4.2, Table 2): the ground-truth projection plane of a
//! complete garment surface, chosen as the plane that loses least information in projection, and the per-point
//! heat and offset targets.
//!
//! The criterion, the candidate set and the raster resolution are explained in `docs/gaptdar.md`, "Ground-truth
//! plane". In short: every candidate normal on a deterministic Fibonacci hemisphere is scored by the surface area
//! its orthographic projection loses — the rasterised self-overlap (area covered more than once) plus the exact
//! foreshortening (`surface area − projected area`) — and the smallest loss wins. The pivot is the area-weighted
//! surface centroid.
//!
//! ```
//! use gaptdar::geom::gt_plane::{gt_plane, GtPlaneOptions};
//! use gaptdar::geom::TriMesh;
//! // a flat 1 m × 1 m square in the x–z plane: the least lossy projection looks straight down y
//! let mesh = TriMesh {
//!     verts: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
//!     faces: vec![[0, 1, 2], [0, 2, 3]],
//! };
//! let gt = gt_plane(&mesh, &GtPlaneOptions::default()).unwrap();
//! assert!(gt.plane.normal()[1] > 0.998);
//! assert_eq!(gt.coverage.overlap_area, 0.0);
//! ```

use rayon::prelude::*;

use super::plane::{in_plane_basis, Plane};
use super::TriMesh;
use crate::{Error, Result};

/// How the GT plane search is run (`docs/gaptdar.md`, "Ground-truth plane", for the defaults' reasons).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GtPlaneOptions {
    /// Number of candidate normals on the upper hemisphere ([`hemisphere_directions`]).
    pub candidates: usize,
    /// Pixels per side of the square raster the projection is drawn into.
    pub resolution: usize,
}

impl Default for GtPlaneOptions {
    /// 1024 candidates (≈ 4.5° apart, every direction within 3.2° of one) on a 128 × 128 raster (pixel = 1/128 of
    /// the bounding-sphere diameter).
    fn default() -> Self {
        GtPlaneOptions {
            candidates: 1024,
            resolution: 128,
        }
    }
}

/// Areas (m² for a mesh in metres) of one orthographic projection of a surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coverage {
    /// The surface's own area `Σ A_t`.
    pub surface_area: f64,
    /// `Σ |A_t · cos θ_t|`: the triangles' projected areas, each counted once per triangle (exact).
    pub projected_area: f64,
    /// Area of the projected image: the raster pixels whose centre lies in at least one projected triangle.
    pub covered_area: f64,
    /// Projected area covered more than once, with multiplicity: `Σ_pixels (count − 1)⁺ · h²`, where `count` is
    /// the number of triangles whose projection contains the pixel centre. Exactly 0 for a projection without
    /// self-overlap (shared edges and vertices are counted once).
    pub overlap_area: f64,
}

impl Coverage {
    /// Area lost to foreshortening, `surface − projected` (exact).
    pub fn foreshortening_area(&self) -> f64 {
        self.surface_area - self.projected_area
    }

    /// Surface area that does not survive the projection: foreshortening + self-overlap. This is the quantity
    /// the GT plane minimises (`docs/gaptdar.md`, "Ground-truth plane", for why overlap alone is not enough).
    pub fn lost_area(&self) -> f64 {
        self.foreshortening_area() + self.overlap_area
    }
}

/// The GT plane and the coverage of its projection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtPlane {
    /// Normal on the upper hemisphere (`u_y ≥ 0`), pivot = [`surface_centroid`].
    pub plane: Plane,
    /// The chosen normal's coverage.
    pub coverage: Coverage,
}

/// `n` unit directions on the upper hemisphere `y > 0`, a Fibonacci (golden-angle) spiral: `y_k = 1 − (k + ½)/n`
/// is uniform, so each direction stands for an equal area `2π/n` sr. Deterministic; `k = 0` is nearest the pole.
pub fn hemisphere_directions(n: usize) -> Vec<[f32; 3]> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|k| {
            let y = 1.0 - (k as f64 + 0.5) / n as f64;
            let r = (1.0 - y * y).max(0.0).sqrt();
            let phi = golden * k as f64;
            [(r * phi.cos()) as f32, y as f32, (r * phi.sin()) as f32]
        })
        .collect()
}

/// A validated mesh in f64 with the raster window shared by every direction.
struct RasterMesh {
    verts: Vec<[f64; 3]>,
    faces: Vec<[u32; 3]>,
    /// Per face `(v1 − v0) × (v2 − v0)`, twice its area along its normal (each direction's projected area).
    cross: Vec<[f64; 3]>,
    /// Area-weighted centroid: the window's centre.
    centre: [f64; 3],
    /// Largest vertex distance from `centre`: the window's half-size, so every projection fits.
    radius: f64,
    surface_area: f64,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

impl RasterMesh {
    fn new(mesh: &TriMesh) -> Result<Self> {
        if mesh.faces.is_empty() {
            return Err(Error::invalid("GT plane: the mesh has no faces"));
        }
        let n = mesh.verts.len();
        let verts: Vec<[f64; 3]> = mesh.verts.iter().map(|v| v.map(f64::from)).collect();
        let mut crosses = Vec::with_capacity(mesh.faces.len());
        let mut used = vec![false; n];
        let (mut area, mut weighted) = (0f64, [0f64; 3]);
        for (fi, f) in mesh.faces.iter().enumerate() {
            if f.iter().any(|&i| i as usize >= n) {
                return Err(Error::invalid(format!(
                    "GT plane: face {fi} {f:?} indexes past the {n} vertices"
                )));
            }
            let t = f.map(|i| verts[i as usize]);
            if !t.iter().flatten().all(|c| c.is_finite()) {
                return Err(Error::invalid(format!(
                    "GT plane: face {fi} has a non-finite vertex"
                )));
            }
            let normal = cross(sub(t[1], t[0]), sub(t[2], t[0]));
            let a = 0.5 * dot(normal, normal).sqrt();
            area += a;
            for k in 0..3 {
                weighted[k] += a * (t[0][k] + t[1][k] + t[2][k]) / 3.0;
            }
            crosses.push(normal);
            f.iter().for_each(|&i| used[i as usize] = true);
        }
        if area <= 0.0 {
            return Err(Error::invalid("GT plane: the mesh has no area"));
        }
        let centre = weighted.map(|c| c / area);
        // the vertices of some face (a vertex no face uses does not widen the window)
        let radius = verts
            .iter()
            .zip(&used)
            .filter(|(_, u)| **u)
            .map(|(v, _)| dot(sub(*v, centre), sub(*v, centre)).sqrt())
            .fold(0f64, f64::max);
        Ok(RasterMesh {
            verts,
            faces: mesh.faces.clone(),
            cross: crosses,
            centre,
            radius,
            surface_area: area,
        })
    }

    /// Coverage of the projection along unit `u` on a `res`² raster (`counts` is scratch space of `res`² cells).
    fn coverage(&self, u: [f64; 3], res: usize, counts: &mut [u32]) -> Coverage {
        counts.iter_mut().for_each(|c| *c = 0);
        let (e1, e2) = in_plane_basis(u);
        // pixel (i, j) has its centre at in-plane (a, b) = (−R + (j + ½)h, −R + (i + ½)h)
        let h = 2.0 * self.radius / res as f64;
        let to_pixel = |v: [f64; 3]| -> [f64; 2] {
            let r = sub(v, self.centre);
            [
                (dot(r, e1) + self.radius) / h - 0.5,
                (dot(r, e2) + self.radius) / h - 0.5,
            ]
        };
        // each vertex projected once per direction (the same numbers for every face that uses it)
        let pixels: Vec<[f64; 2]> = self.verts.iter().map(|&v| to_pixel(v)).collect();
        let mut projected = 0f64;
        for (f, n) in self.faces.iter().zip(&self.cross) {
            projected += 0.5 * dot(*n, u).abs();
            rasterize(f.map(|i| pixels[i as usize]), res, counts);
        }
        let (mut covered, mut overlap) = (0u64, 0u64);
        for &c in counts.iter() {
            covered += u64::from(c > 0);
            overlap += u64::from(c.saturating_sub(1));
        }
        Coverage {
            surface_area: self.surface_area,
            projected_area: projected,
            covered_area: covered as f64 * h * h,
            overlap_area: overlap as f64 * h * h,
        }
    }
}

/// Adds 1 to the count of every pixel centre `(j, i)` (pixel units) inside triangle `p`. A centre on an edge
/// belongs to the triangle on the edge's positive side (the side a point nudged up and infinitesimally left lands
/// on), so a centre on an edge or vertex shared by non-overlapping triangles is counted exactly once. Degenerate
/// (edge-on) triangles cover nothing.
fn rasterize(p: [[f64; 2]; 3], res: usize, counts: &mut [u32]) {
    // floor and ceil of pixel coordinates (|x| ≪ 2⁵²) without a libm call: exact, up to the sign of a zero
    let floor = |x: f64| {
        let t = x as i64 as f64;
        if t > x {
            t - 1.0
        } else {
            t
        }
    };
    let ceil = |x: f64| {
        let t = x as i64 as f64;
        if t < x {
            t + 1.0
        } else {
            t
        }
    };
    let last = (res - 1) as f64;
    let lo = |k: usize| ceil(p[0][k].min(p[1][k]).min(p[2][k])).max(0.0);
    let hi = |k: usize| floor(p[0][k].max(p[1][k]).max(p[2][k])).min(last);
    // most faces of a garment cover few or no pixel centres: the window test first
    let (j0, j1, i0, i1) = (lo(0), hi(0), lo(1), hi(1));
    if !(j0 <= j1 && i0 <= i1) {
        return;
    }
    // each edge's function (q − p) × (x − p) with its endpoints in lexicographic order, so that the two faces
    // sharing an edge evaluate bit-identical values (of opposite meaning); (p, q − p) computed once per face
    let edges = [(1, 2, 0), (2, 0, 1), (0, 1, 2)].map(|(a, b, c)| {
        let (from, to) = if (p[a][0], p[a][1]) <= (p[b][0], p[b][1]) {
            (p[a], p[b])
        } else {
            (p[b], p[a])
        };
        let d = [to[0] - from[0], to[1] - from[1]];
        // side of the edge's line the face lies on (the sign at the opposite vertex)
        let side = d[0] * (p[c][1] - from[1]) - d[1] * (p[c][0] - from[0]);
        (from, d, side)
    });
    if edges.iter().any(|e| e.2 == 0.0 || e.2.is_nan()) {
        return;
    }
    // inside an edge: strictly on the face's side, or on the line when the face lies on its positive side
    let positive = edges.map(|e| e.2 > 0.0);
    for i in i0 as usize..=i1 as usize {
        // the row's term d₀ (y − p₁) of each edge, the same product for every pixel of the row
        let row = edges.map(|(from, d, _)| d[0] * (i as f64 - from[1]));
        for j in j0 as usize..=j1 as usize {
            let inside = (0..3).all(|k| {
                let (from, d, _) = edges[k];
                let e = row[k] - d[1] * (j as f64 - from[0]);
                if positive[k] {
                    e >= 0.0
                } else {
                    e < 0.0
                }
            });
            if inside {
                counts[i * res + j] += 1;
            }
        }
    }
}

fn check_resolution(resolution: usize) -> Result<()> {
    if resolution < 2 {
        return Err(Error::invalid(format!(
            "GT plane: raster resolution {resolution} must be at least 2"
        )));
    }
    Ok(())
}

/// The coverage of the orthographic projection of `mesh` along `normal` (normalised here) on a
/// `resolution`² raster. The raster window is centred on the surface centroid with half-size the largest vertex
/// distance from it, whatever the direction, so scores of different directions are comparable.
pub fn projection_coverage(
    mesh: &TriMesh,
    normal: [f32; 3],
    resolution: usize,
) -> Result<Coverage> {
    check_resolution(resolution)?;
    let u = Plane::new(normal, [0.0; 3])?.normal().map(f64::from);
    let rm = RasterMesh::new(mesh)?;
    let mut counts = vec![0u32; resolution * resolution];
    Ok(rm.coverage(u, resolution, &mut counts))
}

/// The GT projection plane of a complete surface: among [`hemisphere_directions`]`(opts.candidates)`, the normal
/// whose projection loses the least surface area ([`Coverage::lost_area`]; the first candidate on exact ties),
/// through the area-weighted surface centroid. Deterministic (candidates are scored in parallel, the choice is
/// made in candidate order).
pub fn gt_plane(mesh: &TriMesh, opts: &GtPlaneOptions) -> Result<GtPlane> {
    check_resolution(opts.resolution)?;
    if opts.candidates == 0 {
        return Err(Error::invalid("GT plane: no candidate directions"));
    }
    let rm = RasterMesh::new(mesh)?;
    let dirs = hemisphere_directions(opts.candidates);
    let res = opts.resolution;
    let scores: Vec<Coverage> = dirs
        .par_iter()
        .map_init(
            || vec![0u32; res * res],
            |counts, d| rm.coverage(d.map(f64::from), res, counts),
        )
        .collect();
    // least lost area, not least overlap (docs/gaptdar.md, "Ground-truth plane")
    let mut best = 0;
    for (k, s) in scores.iter().enumerate() {
        if s.lost_area() < scores[best].lost_area() {
            best = k;
        }
    }
    Ok(GtPlane {
        plane: Plane::new(dirs[best], rm.centre.map(|c| c as f32))?,
        coverage: scores[best],
    })
}

/// The area-weighted centroid of the surface, `Σ A_t c_t / Σ A_t` with `c_t` the triangle centroids (the GT pivot).
pub fn surface_centroid(mesh: &TriMesh) -> Result<[f32; 3]> {
    Ok(RasterMesh::new(mesh)?.centre.map(|c| c as f32))
}

/// Heat targets `exp(−‖p − q‖² / (2σ²))` of `points` for pivot `q` (1 at the pivot, ½ at ≈ 1.18σ). Fails unless
/// `sigma` is finite and positive.
pub fn heat_targets(points: &[[f32; 3]], pivot: [f32; 3], sigma: f32) -> Result<Vec<f32>> {
    if !sigma.is_finite() || sigma <= 0.0 {
        return Err(Error::invalid(format!(
            "heat targets: sigma {sigma} must be finite and positive"
        )));
    }
    let s2 = 2.0 * f64::from(sigma) * f64::from(sigma);
    Ok(points
        .iter()
        .map(|p| {
            let d2: f64 = (0..3)
                .map(|k| (f64::from(p[k]) - f64::from(pivot[k])).powi(2))
                .sum();
            (-d2 / s2).exp() as f32
        })
        .collect())
}

/// Offset targets `q − p` of `points` for pivot `q` (what each point votes to reach the pivot).
pub fn offset_targets(points: &[[f32; 3]], pivot: [f32; 3]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| [pivot[0] - p[0], pivot[1] - p[1], pivot[2] - p[2]])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::rasterize;

    #[test]
    fn counts_match_a_naive_point_in_triangle_test_off_the_grid() {
        use rand::{Rng, SeedableRng};
        // vertices anywhere (some outside the raster, thin and large faces): no centre lies on an edge
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let res = 24;
        let mut tris = Vec::new();
        for _ in 0..400 {
            let c = [r.random_range(-3.0..27.0), r.random_range(-3.0..27.0)];
            let s: f64 = r.random_range(0.2..9.0);
            tris.push(
                [0; 3].map(|_: i32| [c[0] + r.random_range(-s..s), c[1] + r.random_range(-s..s)]),
            );
        }
        let got = counts(&tris, res);
        let cross = |a: [f64; 2], b: [f64; 2], x: [f64; 2]| {
            (b[0] - a[0]) * (x[1] - a[1]) - (b[1] - a[1]) * (x[0] - a[0])
        };
        let mut want = vec![0u32; res * res];
        for t in &tris {
            for i in 0..res {
                for j in 0..res {
                    let x = [j as f64, i as f64];
                    let e = [
                        cross(t[0], t[1], x),
                        cross(t[1], t[2], x),
                        cross(t[2], t[0], x),
                    ];
                    if e.iter().all(|v| *v > 0.0) || e.iter().all(|v| *v < 0.0) {
                        want[i * res + j] += 1;
                    }
                }
            }
        }
        assert!(
            want.iter().filter(|c| **c > 1).count() > 20,
            "overlaps are exercised"
        );
        assert_eq!(got, want);
    }

    /// Triangles whose vertices sit on pixel centres, so many centres lie exactly on shared edges and vertices.
    fn counts(tris: &[[[f64; 2]; 3]], res: usize) -> Vec<u32> {
        let mut c = vec![0u32; res * res];
        for t in tris {
            rasterize(*t, res, &mut c);
        }
        c
    }

    #[test]
    fn shared_edges_and_vertices_are_counted_once() {
        // a 4 × 4 block of unit squares on pixel centres 1..=5, diagonals alternating, orientations mixed
        let mut tris = Vec::new();
        for i in 1..5 {
            for j in 1..5 {
                let (x, y) = (j as f64, i as f64);
                let (a, b, c, d) = ([x, y], [x + 1.0, y], [x + 1.0, y + 1.0], [x, y + 1.0]);
                if (i + j) % 2 == 0 {
                    tris.push([a, b, c]);
                    tris.push([a, d, c]); // clockwise
                } else {
                    tris.push([a, b, d]);
                    tris.push([b, d, c]); // clockwise
                }
            }
        }
        let c = counts(&tris, 8);
        for i in 0..8 {
            for j in 0..8 {
                let v = c[i * 8 + j];
                let interior = (2..=4).contains(&i) && (2..=4).contains(&j);
                let outside = !(1..=5).contains(&i) || !(1..=5).contains(&j);
                assert!(v <= 1, "pixel ({i}, {j}) counted {v} times");
                if interior {
                    assert_eq!(v, 1, "interior pixel ({i}, {j})");
                }
                if outside {
                    assert_eq!(v, 0, "outside pixel ({i}, {j})");
                }
            }
        }
        // a fan of six triangles around the pixel centre (5, 5): the centre is counted exactly once
        let ring = [
            [7.0, 5.0],
            [6.0, 7.0],
            [4.0, 7.0],
            [3.0, 5.0],
            [4.0, 3.0],
            [6.0, 3.0],
        ];
        let fan: Vec<[[f64; 2]; 3]> = (0..6)
            .map(|k| [[5.0, 5.0], ring[k], ring[(k + 1) % 6]])
            .collect();
        let c = counts(&fan, 10);
        assert_eq!(c[5 * 10 + 5], 1);
        assert!(c.iter().all(|&v| v <= 1));
        // two coincident triangles overlap everywhere they cover
        let t = [[1.0, 1.0], [6.0, 1.0], [1.0, 6.0]];
        let c = counts(&[t, t], 8);
        assert!(c.iter().all(|&v| v == 0 || v == 2) && c.contains(&2));
    }
}
