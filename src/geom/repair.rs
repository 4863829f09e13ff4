//! Mesh repair on import: what a mesh tool does to a garment mesh from the wild before it can be simulated.
//!
//! [`repair`] welds duplicate vertices, drops degenerate and duplicate faces, drops the faces beyond two at a
//! non-manifold edge, orients the faces of each connected component consistently (a breadth-first pass over its
//! manifold edges), turns a component outward where it encloses a volume clearly enough to tell, splits
//! non-manifold ("bow-tie") vertices, keeps the components above a size and drops unused vertices. It rejects
//! only what it cannot mend (a non-orientable component, nothing left), with the reason. [`RepairReport`] says
//! in one line what was done.
//!
//! ```
//! use gaptdar::geom::{repair::{repair, RepairOptions}, TriMesh};
//! // Two triangles of a square, the second one flipped and with its own copy of the shared vertices.
//! let mesh = TriMesh {
//!     verts: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
//!     faces: vec![[0, 1, 2], [3, 5, 4]],
//! };
//! let (fixed, report) = repair(&mesh, &RepairOptions::default()).unwrap();
//! assert_eq!(fixed.verts.len(), 4);
//! assert_eq!((report.welded_vertices, report.flipped_faces), (2, 1));
//! gaptdar::geom::check_manifold(&fixed, 1e-10).unwrap();
//! ```

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};

use super::{triangle_area, weld_map, TriMesh};
use crate::{Error, Result};

/// What [`repair`] may do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RepairOptions {
    /// Vertices closer than this (metres) are one vertex.
    pub weld_tolerance: f32,
    /// Faces of smaller area (m²) are degenerate and dropped.
    pub min_face_area: f32,
    /// Connected components with fewer faces than this fraction of the largest one's are dropped (the largest
    /// is always kept); 0 keeps every component.
    pub min_component_fraction: f32,
}

impl Default for RepairOptions {
    /// 1 µm welding (the importer's tolerance before repair existed), 1e-10 m² faces, components of at least 5 %
    /// of the largest kept (a stray triangle or a button goes; a second sleeve would stay).
    fn default() -> Self {
        RepairOptions {
            weld_tolerance: 1e-6,
            min_face_area: 1e-10,
            min_component_fraction: 0.05,
        }
    }
}

/// What [`repair`] did; `Display` is one line.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct RepairReport {
    /// Vertices merged into another by welding.
    pub welded_vertices: usize,
    /// Faces dropped for a repeated vertex, a non-finite corner or a tiny area.
    pub degenerate_faces: usize,
    /// Faces dropped as a repeat of another face on the same three vertices.
    pub duplicate_faces: usize,
    /// Faces dropped because a third (or later) face met an edge that already had two.
    pub non_manifold_faces: usize,
    /// Faces flipped to agree with their component's orientation.
    pub flipped_faces: usize,
    /// Components turned outward as a whole (their enclosed volume was negative).
    pub outward_components: usize,
    /// Vertices duplicated to split a bow-tie (faces meeting only at that vertex).
    pub split_vertices: usize,
    /// Components dropped as too small, and their faces.
    pub dropped_components: usize,
    /// Faces of the dropped components.
    pub dropped_component_faces: usize,
    /// Vertices no face used, removed.
    pub unused_vertices: usize,
}

impl RepairReport {
    /// Whether nothing had to be changed.
    pub fn is_clean(&self) -> bool {
        *self == RepairReport::default()
    }
}

impl std::fmt::Display for RepairReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_clean() {
            return f.write_str("mesh repair: nothing to repair");
        }
        let parts = [
            (self.welded_vertices, "duplicate vertices welded"),
            (self.degenerate_faces, "degenerate faces dropped"),
            (self.duplicate_faces, "duplicate faces dropped"),
            (
                self.non_manifold_faces,
                "faces at non-manifold edges dropped",
            ),
            (self.flipped_faces, "faces re-oriented"),
            (self.outward_components, "components turned outward"),
            (self.split_vertices, "bow-tie vertices split"),
            (self.dropped_components, "small components dropped"),
            (self.dropped_component_faces, "faces in them"),
            (self.unused_vertices, "unused vertices removed"),
        ];
        let said: Vec<String> = parts
            .iter()
            .filter(|(n, _)| *n > 0)
            .map(|(n, what)| format!("{n} {what}"))
            .collect();
        write!(f, "mesh repair: {}", said.join(", "))
    }
}

/// The repaired mesh and what was done; an error names what could not be mended.
pub fn repair(mesh: &TriMesh, opts: &RepairOptions) -> Result<(TriMesh, RepairReport)> {
    if let Some(i) = mesh
        .verts
        .iter()
        .position(|v| !v.iter().all(|c| c.is_finite()))
    {
        return Err(Error::invalid(format!(
            "mesh vertex {i} is not finite ({:?})",
            mesh.verts[i]
        )));
    }
    let n = mesh.verts.len();
    if let Some((fi, f)) = mesh
        .faces
        .iter()
        .enumerate()
        .find(|(_, f)| f.iter().any(|&i| i as usize >= n))
    {
        return Err(Error::invalid(format!(
            "face {fi} {f:?} indexes past the {n} vertices"
        )));
    }
    let mut report = RepairReport::default();
    // Welding keeps the input numbering (a clean mesh comes back unchanged); unused vertices go at the end.
    let remap = weld_map(&mesh.verts, opts.weld_tolerance);
    report.welded_vertices = remap
        .iter()
        .enumerate()
        .filter(|&(i, &j)| i != j as usize)
        .count();
    let verts = mesh.verts.clone();

    // Degenerate and duplicate faces.
    let mut seen = HashSet::new();
    let mut faces = Vec::with_capacity(mesh.faces.len());
    for f in mesh.faces.iter().map(|f| f.map(|i| remap[i as usize])) {
        let area = triangle_area(
            verts[f[0] as usize],
            verts[f[1] as usize],
            verts[f[2] as usize],
        );
        if f[0] == f[1]
            || f[1] == f[2]
            || f[0] == f[2]
            || area.is_nan()
            || area < opts.min_face_area
        {
            report.degenerate_faces += 1;
            continue;
        }
        let mut key = f;
        key.sort_unstable();
        if !seen.insert(key) {
            report.duplicate_faces += 1;
            continue;
        }
        faces.push(f);
    }

    // At most two faces per edge: later faces at a full edge go (in input order).
    let mut count: HashMap<[u32; 2], u8> = HashMap::new();
    faces.retain(|f| {
        let edges = face_edges(*f);
        if edges
            .iter()
            .any(|e| count.get(e).copied().unwrap_or(0) >= 2)
        {
            report.non_manifold_faces += 1;
            return false;
        }
        for e in edges {
            *count.entry(e).or_insert(0) += 1;
        }
        true
    });
    if faces.is_empty() {
        return Err(Error::invalid(
            "mesh has no usable faces (all degenerate or duplicate)",
        ));
    }

    // Components over shared edges, oriented consistently by a breadth-first pass.
    let adjacency = edge_adjacency(&faces);
    let mut component = vec![usize::MAX; faces.len()];
    let mut components: Vec<Vec<usize>> = Vec::new();
    for start in 0..faces.len() {
        if component[start] != usize::MAX {
            continue;
        }
        let id = components.len();
        let mut members = vec![start];
        component[start] = id;
        let mut flipped = vec![false];
        let mut queue = VecDeque::from([start]);
        while let Some(fi) = queue.pop_front() {
            for &(gi, e) in &adjacency[fi] {
                let same_direction = traverses(faces[fi], e) == traverses(faces[gi], e);
                if component[gi] == usize::MAX {
                    if same_direction {
                        faces[gi].swap(1, 2);
                    }
                    component[gi] = id;
                    members.push(gi);
                    flipped.push(same_direction);
                    queue.push_back(gi);
                } else if same_direction {
                    return Err(Error::invalid(format!(
                        "mesh component of face {start} is not orientable (faces {fi} and {gi} cannot agree at \
                         edge {e:?}: a Möbius-like strip)"
                    )));
                }
            }
        }
        // The majority's orientation wins (the start face may be one of the flipped ones).
        let n_flipped = flipped.iter().filter(|&&f| f).count();
        if 2 * n_flipped > members.len() {
            for &fi in &members {
                faces[fi].swap(1, 2);
            }
            report.flipped_faces += members.len() - n_flipped;
        } else {
            report.flipped_faces += n_flipped;
        }
        components.push(members);
    }

    // Small components go; the rest are turned outward where they enclose a volume.
    let largest = components.iter().map(Vec::len).max().unwrap_or(0);
    let min_faces = (opts.min_component_fraction.max(0.0) * largest as f32).ceil() as usize;
    let mut keep = vec![false; faces.len()];
    for members in &components {
        if members.len() < min_faces && members.len() < largest {
            report.dropped_components += 1;
            report.dropped_component_faces += members.len();
            continue;
        }
        if encloses_negative_volume(&verts, &faces, members) {
            for &fi in members {
                faces[fi].swap(1, 2);
            }
            report.outward_components += 1;
        }
        for &fi in members {
            keep[fi] = true;
        }
    }
    let mut faces: Vec<[u32; 3]> = faces
        .into_iter()
        .zip(keep)
        .filter_map(|(f, k)| k.then_some(f))
        .collect();

    // Bow-ties: each edge-connected fan of faces around a vertex beyond the first gets its own copy.
    let mut verts = verts;
    report.split_vertices = split_bow_ties(&mut verts, &mut faces);

    // Unused vertices (welded-away ones included) go; the others keep their order.
    let mut used = vec![false; verts.len()];
    faces
        .iter()
        .flatten()
        .for_each(|&i| used[i as usize] = true);
    let mut index = vec![u32::MAX; verts.len()];
    let mut kept_verts = Vec::new();
    for (i, v) in verts.iter().enumerate() {
        if used[i] {
            index[i] = kept_verts.len() as u32;
            kept_verts.push(*v);
        }
    }
    faces
        .iter_mut()
        .flatten()
        .for_each(|i| *i = index[*i as usize]);
    report.unused_vertices =
        (verts.len() - kept_verts.len()).saturating_sub(report.welded_vertices);
    let out = TriMesh {
        verts: kept_verts,
        faces,
    };
    super::check_manifold(&out, opts.min_face_area)
        .map_err(|e| Error::invalid(format!("mesh could not be repaired: {e}")))?;
    Ok((out, report))
}

/// The three undirected edges of a face, each as (low, high).
fn face_edges(f: [u32; 3]) -> [[u32; 2]; 3] {
    [0, 1, 2].map(|k| {
        let (a, b) = (f[k], f[(k + 1) % 3]);
        [a.min(b), a.max(b)]
    })
}

/// Whether face `f` runs along edge `e` from `e[0]` to `e[1]`.
fn traverses(f: [u32; 3], e: [u32; 2]) -> bool {
    (0..3).any(|k| f[k] == e[0] && f[(k + 1) % 3] == e[1])
}

/// For each face, its neighbours across manifold (two-face) edges, with the shared edge.
fn edge_adjacency(faces: &[[u32; 3]]) -> Vec<Vec<(usize, [u32; 2])>> {
    let mut by_edge: HashMap<[u32; 2], Vec<usize>> = HashMap::new();
    for (fi, &f) in faces.iter().enumerate() {
        for e in face_edges(f) {
            by_edge.entry(e).or_default().push(fi);
        }
    }
    let mut adjacency = vec![Vec::new(); faces.len()];
    for (e, fs) in by_edge {
        if let [a, b] = fs[..] {
            adjacency[a].push((b, e));
            adjacency[b].push((a, e));
        }
    }
    // Deterministic traversal whatever the hash order.
    for list in &mut adjacency {
        list.sort_unstable();
    }
    adjacency
}

/// Whether the component's signed volume about its centroid is negative and clearly non-zero (more than 1 % of
/// its bounding box): the component encloses space and its faces point inward. Flat or open sheets (no volume
/// to speak of) are left as they are.
fn encloses_negative_volume(verts: &[[f32; 3]], faces: &[[u32; 3]], members: &[usize]) -> bool {
    let mut c = [0f64; 3];
    let mut k = 0.0;
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for &fi in members {
        for &v in &faces[fi] {
            let p = verts[v as usize];
            for a in 0..3 {
                c[a] += p[a] as f64;
                lo[a] = lo[a].min(p[a] as f64);
                hi[a] = hi[a].max(p[a] as f64);
            }
            k += 1.0;
        }
    }
    let c = c.map(|x| x / k);
    let rel = |v: u32| {
        let p = verts[v as usize];
        [0, 1, 2].map(|a| p[a] as f64 - c[a])
    };
    let volume: f64 = members
        .iter()
        .map(|&fi| {
            let [a, b, d] = faces[fi].map(rel);
            let cross = [
                b[1] * d[2] - b[2] * d[1],
                b[2] * d[0] - b[0] * d[2],
                b[0] * d[1] - b[1] * d[0],
            ];
            (a[0] * cross[0] + a[1] * cross[1] + a[2] * cross[2]) / 6.0
        })
        .sum();
    let bbox: f64 = (0..3).map(|a| (hi[a] - lo[a]).max(0.0)).product();
    volume < -0.01 * bbox
}

/// Splits every vertex whose incident faces fall into several edge-connected fans; returns how many copies were
/// made.
fn split_bow_ties(verts: &mut Vec<[f32; 3]>, faces: &mut [[u32; 3]]) -> usize {
    let mut around: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for (fi, f) in faces.iter().enumerate() {
        for &v in f {
            around.entry(v).or_default().push(fi);
        }
    }
    let mut copies = 0;
    for (v, fs) in around {
        // Union the faces at v that share an edge through v.
        let mut fan: Vec<usize> = (0..fs.len()).collect();
        fn root(fan: &mut [usize], i: usize) -> usize {
            let mut r = i;
            while fan[r] != r {
                r = fan[r];
            }
            fan[i] = r;
            r
        }
        for i in 0..fs.len() {
            for j in i + 1..fs.len() {
                let shared = faces[fs[i]]
                    .iter()
                    .filter(|&&x| x != v && faces[fs[j]].contains(&x))
                    .count();
                if shared > 0 {
                    let (ri, rj) = (root(&mut fan, i), root(&mut fan, j));
                    fan[ri.max(rj)] = ri.min(rj);
                }
            }
        }
        let mut roots: Vec<usize> = (0..fs.len()).map(|i| root(&mut fan, i)).collect();
        let first = roots[0];
        let mut new_index: HashMap<usize, u32> = HashMap::new();
        for (i, r) in roots.iter_mut().enumerate() {
            if *r == first {
                continue;
            }
            let idx = *new_index.entry(*r).or_insert_with(|| {
                verts.push(verts[v as usize]);
                copies += 1;
                (verts.len() - 1) as u32
            });
            for c in faces[fs[i]].iter_mut() {
                if *c == v {
                    *c = idx;
                }
            }
        }
    }
    copies
}
