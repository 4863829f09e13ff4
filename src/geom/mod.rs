//! Geometry on the CPU side: nearest neighbours ([`knn`]), triangle meshes, mesh IO (OBJ, PLY), welding, manifold checks, and the
//! point–triangle / ray–triangle queries the synthetic data generator and its tests use; and GaPT-DAR's geometric
//! blocks: projection planes ([`plane`]), their supervision ([`gt_plane`]), the eq. (3) pre-alignment
//! ([`prealign`]) and the TPS warp ([`tps`]); the tensor versions that GaPT-DAR trains (differentiable planes,
//! the voting heads' aggregation and losses) live with the model, in `models::gaptdar`. `docs/gaptdar.md` records
//! the decisions behind them. GarmentNets': [`winding`] numbers and [`marching_cubes`] (docs/garmentnets.md).
//!
//! Positions are `[f32; 3]` in metres; faces are `[u32; 3]` vertex indices.

pub mod depth;
pub mod gt_plane;
pub mod io;
pub mod knn;
pub mod local_frame;
pub mod marching_cubes;
pub mod plane;
pub mod prealign;
pub mod repair;
pub mod tps;
pub mod winding;

use std::collections::HashMap;

use crate::{Error, Result};

pub use io::load_mesh;

/// Rotates points by `angle` radians about the +Y (up) axis through the origin.
pub fn rotate_y(points: &[[f32; 3]], angle: f32) -> Vec<[f32; 3]> {
    let (s, c) = angle.sin_cos();
    points
        .iter()
        .map(|p| [c * p[0] + s * p[2], p[1], -s * p[0] + c * p[2]])
        .collect()
}

/// A triangle mesh: vertex positions and triangles.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TriMesh {
    /// Vertex positions (metres).
    pub verts: Vec<[f32; 3]>,
    /// Triangles as vertex indices.
    pub faces: Vec<[u32; 3]>,
}

/// `a - b`.
#[inline]
pub fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
/// `a + b`.
#[inline]
pub fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
/// `a * s`.
#[inline]
pub fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
/// Dot product.
#[inline]
pub fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
/// Cross product.
#[inline]
pub fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
/// Euclidean length.
#[inline]
pub fn norm(a: [f32; 3]) -> f32 {
    dot(a, a).sqrt()
}
/// Distance between two points.
#[inline]
pub fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    norm(sub(a, b))
}

/// Area of triangle `(a, b, c)`.
pub fn triangle_area(a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> f32 {
    0.5 * norm(cross(sub(b, a), sub(c, a)))
}

/// Axis-aligned bounding box `[min, max]` of `points`; `None` when empty.
pub fn aabb(points: &[[f32; 3]]) -> Option<[[f32; 3]; 2]> {
    let first = *points.first()?;
    let mut bb = [first, first];
    for p in points {
        for k in 0..3 {
            bb[0][k] = bb[0][k].min(p[k]);
            bb[1][k] = bb[1][k].max(p[k]);
        }
    }
    Some(bb)
}

/// The unique undirected edges of `faces`, each `[lo, hi]`, sorted.
pub fn unique_edges(faces: &[[u32; 3]]) -> Vec<[u32; 2]> {
    let mut edges: Vec<[u32; 2]> = faces
        .iter()
        .flat_map(|f| [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])].map(|(a, b)| [a.min(b), a.max(b)]))
        .collect();
    edges.sort_unstable();
    edges.dedup();
    edges
}

/// For every undirected edge (sorted as in [`unique_edges`]), the faces that use it.
pub fn edge_faces(faces: &[[u32; 3]]) -> Vec<([u32; 2], Vec<u32>)> {
    let mut pairs: Vec<([u32; 2], u32)> = Vec::with_capacity(faces.len() * 3);
    for (fi, f) in faces.iter().enumerate() {
        for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
            pairs.push(([a.min(b), a.max(b)], fi as u32));
        }
    }
    pairs.sort_unstable();
    let mut out: Vec<([u32; 2], Vec<u32>)> = Vec::new();
    for (e, f) in pairs {
        match out.last_mut() {
            Some((le, lf)) if *le == e => lf.push(f),
            _ => out.push((e, vec![f])),
        }
    }
    out
}

/// Checks that `mesh` is a valid 2-manifold (with boundary) triangle mesh: indices in range, no repeated index in a
/// face, no face with area below `min_area` (m²), every edge used by at most two faces, the two faces of an interior
/// edge oriented consistently, and every vertex's faces forming a single fan (no "bow-tie" vertices).
/// Unreferenced vertices are allowed. The error names the first defect found.
pub fn check_manifold(mesh: &TriMesh, min_area: f32) -> Result<()> {
    let n = mesh.verts.len();
    if mesh.faces.is_empty() {
        return Err(Error::invalid("mesh has no faces"));
    }
    for (fi, f) in mesh.faces.iter().enumerate() {
        if f.iter().any(|&i| i as usize >= n) {
            return Err(Error::invalid(format!(
                "face {fi} {f:?} indexes past the {n} vertices"
            )));
        }
        if f[0] == f[1] || f[1] == f[2] || f[0] == f[2] {
            return Err(Error::invalid(format!(
                "degenerate face {fi} {f:?} (repeated vertex)"
            )));
        }
        let area = triangle_area(
            mesh.verts[f[0] as usize],
            mesh.verts[f[1] as usize],
            mesh.verts[f[2] as usize],
        );
        if area.is_nan() || area < min_area {
            return Err(Error::invalid(format!(
                "degenerate face {fi} {f:?}: area {area:e} m² below {min_area:e}"
            )));
        }
    }
    for (e, fs) in edge_faces(&mesh.faces) {
        if fs.len() > 2 {
            return Err(Error::invalid(format!(
                "non-manifold edge {e:?} shared by {} faces",
                fs.len()
            )));
        }
        if fs.len() == 2 {
            // Consistent orientation: the edge is traversed a→b in one face and b→a in the other.
            let dir =
                |f: [u32; 3]| -> bool { (0..3).any(|k| f[k] == e[0] && f[(k + 1) % 3] == e[1]) };
            if dir(mesh.faces[fs[0] as usize]) == dir(mesh.faces[fs[1] as usize]) {
                return Err(Error::invalid(format!(
                    "inconsistently oriented faces {} and {} at edge {e:?}",
                    fs[0], fs[1]
                )));
            }
        }
    }
    // Bow-tie check: the faces around each vertex must be connected through edges at that vertex.
    let mut vert_faces: Vec<Vec<u32>> = vec![Vec::new(); n];
    for (fi, f) in mesh.faces.iter().enumerate() {
        for &v in f {
            vert_faces[v as usize].push(fi as u32);
        }
    }
    for (v, fs) in vert_faces.iter().enumerate() {
        if fs.len() <= 1 {
            continue;
        }
        // Each face at v contributes its two other vertices as a link edge; the link must be connected.
        let links: Vec<[u32; 2]> = fs
            .iter()
            .map(|&fi| {
                let f = mesh.faces[fi as usize];
                let o: Vec<u32> = f.iter().copied().filter(|&u| u as usize != v).collect();
                [o[0], o[1]]
            })
            .collect();
        let mut seen = vec![false; links.len()];
        let mut stack = vec![0usize];
        seen[0] = true;
        while let Some(i) = stack.pop() {
            for j in 0..links.len() {
                if !seen[j] && links[j].iter().any(|u| links[i].contains(u)) {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        if seen.iter().any(|s| !s) {
            return Err(Error::invalid(format!(
                "non-manifold vertex {v}: its faces form more than one fan"
            )));
        }
    }
    Ok(())
}

/// Merges vertices closer than `tol` metres (by snapping to a `tol` grid and comparing neighbours), drops faces
/// that become degenerate by the merge, and drops unreferenced vertices. Returns the welded mesh.
pub fn weld(mesh: &TriMesh, tol: f32) -> TriMesh {
    let remap = weld_map(&mesh.verts, tol);
    let faces: Vec<[u32; 3]> = mesh
        .faces
        .iter()
        .map(|f| f.map(|i| remap[i as usize]))
        .filter(|f| f[0] != f[1] && f[1] != f[2] && f[0] != f[2])
        .collect();
    compact(&TriMesh {
        verts: mesh.verts.clone(),
        faces,
    })
}

/// For each vertex, the index of the first earlier-or-same vertex within `tol` (metres) of it, in the input
/// numbering: the welding of [`weld`] without renumbering (mesh repair keeps the input order).
pub fn weld_map(verts: &[[f32; 3]], tol: f32) -> Vec<u32> {
    let inv = 1.0 / tol.max(1e-9);
    let key = |p: [f32; 3]| -> [i64; 3] { p.map(|c| (c * inv).round() as i64) };
    let mut cells: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
    let mut remap = vec![u32::MAX; verts.len()];
    for (i, &p) in verts.iter().enumerate() {
        let k = key(p);
        let mut found = None;
        'search: for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(list) = cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        for &j in list {
                            if dist(verts[j as usize], p) <= tol {
                                found = Some(j);
                                break 'search;
                            }
                        }
                    }
                }
            }
        }
        remap[i] = found.unwrap_or_else(|| {
            cells.entry(k).or_default().push(i as u32);
            i as u32
        });
    }
    remap
}

/// Drops vertices no face references, renumbering faces.
pub fn compact(mesh: &TriMesh) -> TriMesh {
    let mut used = vec![u32::MAX; mesh.verts.len()];
    let mut verts = Vec::new();
    let mut faces = Vec::with_capacity(mesh.faces.len());
    for f in &mesh.faces {
        faces.push(f.map(|i| {
            if used[i as usize] == u32::MAX {
                used[i as usize] = verts.len() as u32;
                verts.push(mesh.verts[i as usize]);
            }
            used[i as usize]
        }));
    }
    TriMesh { verts, faces }
}

/// The closest point of triangle `(a, b, c)` to `p`, as barycentric weights `[wa, wb, wc]` (Ericson, Real-Time
/// Collision Detection §5.1.5).
pub fn closest_point_barycentric(p: [f32; 3], a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> [f32; 3] {
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return [1.0, 0.0, 0.0];
    }
    let bp = sub(p, b);
    let d3 = dot(ab, bp);
    let d4 = dot(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return [0.0, 1.0, 0.0];
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return [1.0 - v, v, 0.0];
    }
    let cp = sub(p, c);
    let d5 = dot(ab, cp);
    let d6 = dot(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return [0.0, 0.0, 1.0];
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return [1.0 - w, 0.0, w];
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return [0.0, 1.0 - w, w];
    }
    let denom = 1.0 / (va + vb + vc);
    let v = vb * denom;
    let w = vc * denom;
    [1.0 - v - w, v, w]
}

/// `Σ w_k · x_k`.
#[inline]
pub fn blend(w: [f32; 3], a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|k| w[0] * a[k] + w[1] * b[k] + w[2] * c[k])
}

/// Ray–triangle intersection (Möller–Trumbore): the ray parameter `t > 0` at which `origin + t·dir` hits the
/// triangle, or `None`.
pub fn ray_triangle(
    origin: [f32; 3],
    dir: [f32; 3],
    a: [f32; 3],
    b: [f32; 3],
    c: [f32; 3],
) -> Option<f32> {
    let e1 = sub(b, a);
    let e2 = sub(c, a);
    let pv = cross(dir, e2);
    let det = dot(e1, pv);
    if det.abs() < 1e-12 {
        return None;
    }
    let inv = 1.0 / det;
    let tv = sub(origin, a);
    let u = dot(tv, pv) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let qv = cross(tv, e1);
    let v = dot(dir, qv) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = dot(e2, qv) * inv;
    (t > 0.0).then_some(t)
}
