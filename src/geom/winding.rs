//! The generalised winding number of a triangle mesh (Jacobson et al. 2013), the inside/outside field GarmentNets
//! (Chi & Song, ICCV 2021) predicts in NOCS: `w(q) = Σ_t Ω_t(q) / 4π`, with `Ω_t` the signed solid angle of triangle
//! `t` seen from `q`. For a closed, outward-oriented mesh it is 1 inside and 0 outside; for an open garment it is a
//! smooth field that jumps by 1 across the cloth and fades towards ½ over the openings.
//!
//! [`winding_number_exact`] is the brute-force sum, kept as the reference. [`WindingTree`] is the fast winding number
//! of Barill et al. 2018 (what libigl's `fast_winding_number_for_meshes` computes): a bounding-volume tree whose far
//! nodes contribute a truncated Taylor expansion (the dipole term and, by default, two more orders) instead of
//! their triangles. [`winding_number_volume`] samples the field
//! on the grid of VR-Folding's `nocs_winding_number_field`. Accuracy, speed and the choice of β:
//! `docs/garmentnets.md`, "Geometry blocks".
//!
//! Sign convention: with faces counter-clockwise seen from outside (normals out), `w = +1` inside.
//!
//! ```
//! use gaptdar::geom::TriMesh;
//! use gaptdar::geom::winding::{winding_number_exact, WindingTree};
//! // A tetrahedron with outward (counter-clockwise from outside) faces.
//! let mesh = TriMesh {
//!     verts: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
//!     faces: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
//! };
//! let inside = [0.2, 0.2, 0.2];
//! assert!((winding_number_exact(&mesh, inside) - 1.0).abs() < 1e-6);
//! let tree = WindingTree::new(&mesh).unwrap();
//! assert!((tree.winding_number(inside) - 1.0).abs() < 1e-6);
//! assert!(tree.winding_number([2.0, 2.0, 2.0]).abs() < 1e-6);
//! ```

use rayon::prelude::*;

use super::TriMesh;
use crate::{Error, Result};

/// The default accuracy parameter β of [`WindingTree`] (Barill et al. 2018 and libigl use 2): a node is replaced by
/// its dipole term when the query is farther than β × its radius from its centre.
pub const DEFAULT_BETA: f32 = 2.0;

/// The default Taylor expansion order of [`WindingTree`]'s far nodes (libigl's default).
pub const DEFAULT_ORDER: usize = 2;

/// Most triangles in a leaf of [`WindingTree`]; leaves are summed exactly.
pub const LEAF_SIZE: usize = 8;

const FOUR_PI: f64 = 4.0 * std::f64::consts::PI;

#[inline]
fn sub64(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn dot64(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
fn cross64(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
fn norm64(a: [f64; 3]) -> f64 {
    dot64(a, a).sqrt()
}

#[inline]
fn to64(p: [f32; 3]) -> [f64; 3] {
    p.map(f64::from)
}

/// The signed solid angle (steradians, in (−2π, 2π]) of triangle `abc` seen from `q`, by Van Oosterom & Strackee
/// (1983): `Ω = 2·atan2(det[a′, b′, c′], |a′||b′||c′| + (a′·b′)|c′| + (b′·c′)|a′| + (c′·a′)|b′|)` with
/// `x′ = x − q`, in f64 (the f32 determinant loses the sign for queries a few µm off a large triangle).
/// Positive when `q` sees the triangle clockwise, i.e. from the side its counter-clockwise normal points away from.
///
/// ```
/// use gaptdar::geom::winding::solid_angle;
/// // The octant triangle seen from the origin covers 1/8 of the sphere; its normal (1, 1, 1) points away.
/// let w = solid_angle([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]);
/// assert!((w - std::f64::consts::PI / 2.0).abs() < 1e-12);
/// ```
pub fn solid_angle(a: [f32; 3], b: [f32; 3], c: [f32; 3], q: [f32; 3]) -> f64 {
    let q = to64(q);
    solid_angle64(sub64(to64(a), q), sub64(to64(b), q), sub64(to64(c), q))
}

/// [`solid_angle`] on corners already relative to the query.
#[inline]
fn solid_angle64(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    let (la, lb, lc) = (norm64(a), norm64(b), norm64(c));
    let det = dot64(a, cross64(b, c));
    let den = la * lb * lc + dot64(a, b) * lc + dot64(b, c) * la + dot64(c, a) * lb;
    2.0 * det.atan2(den)
}

/// The generalised winding number of `mesh` at `q` by brute force, `Σ_t Ω_t(q) / 4π` over every triangle: the
/// reference for [`WindingTree`], O(faces) per query. Panics if a face indexes past the vertices
/// ([`WindingTree::new`] checks that instead).
pub fn winding_number_exact(mesh: &TriMesh, q: [f32; 3]) -> f32 {
    let q = to64(q);
    let v = |i: u32| sub64(to64(mesh.verts[i as usize]), q);
    let sum: f64 = mesh
        .faces
        .iter()
        .map(|f| solid_angle64(v(f[0]), v(f[1]), v(f[2])))
        .sum();
    (sum / FOUR_PI) as f32
}

/// A node of [`WindingTree`]: its triangles are `tris[start..end]`; `children` is `None` for a leaf.
#[derive(Debug, Clone)]
struct Node {
    /// Area-weighted normal sum `N = Σ_t A_t`, `A_t = ½ (b − a) × (c − a)` (the area vector).
    normal: [f64; 3],
    /// Area-weighted centroid `p̃` of the node's triangles (the plain mean of centroids when they have no area).
    center: [f64; 3],
    /// Largest distance from `center` to a vertex of the node's triangles.
    radius: f64,
    /// First moment `M_ij = ∫ n_i (x − p̃)_j dA = Σ_t A_t,i (c_t − p̃)_j` (expansion order ≥ 1).
    first: [[f64; 3]; 3],
    /// Second moment `H_ijk = ∫ n_i (x − p̃)_j (x − p̃)_k dA` (expansion order 2), and its traces
    /// `Σ_i H_iik` (over k) and `Σ_j H_ijj` (over i).
    second: [[[f64; 3]; 3]; 3],
    second_tr_ik: [f64; 3],
    second_tr_jk: [f64; 3],
    start: u32,
    end: u32,
    children: Option<[u32; 2]>,
}

/// The fast winding number of Barill et al. 2018, as libigl's `fast_winding_number_for_meshes` computes it: a
/// bounding-volume tree over the triangles (median split of the triangle centroids on the longest axis, leaves of
/// at most [`LEAF_SIZE`] triangles). Each node keeps its area-weighted normal sum `N`, area-weighted centroid `p̃`,
/// radius `r` and the first and second moments of its normals about `p̃`. A query `q` farther than `β·r` from `p̃`
/// takes the node's Taylor expansion of `(1/4π) ∫ n·(x − q)/|x − q|³ dA` about `p̃`, nearer nodes are opened, and
/// leaves are summed exactly with [`solid_angle`].
///
/// The expansion order is 0, 1 or 2 ([`WindingTree::with_order`]); order 0 is the dipole term alone,
/// `(p̃ − q)·N / (4π |p̃ − q|³)`. The defaults are libigl's: order [`DEFAULT_ORDER`] = 2 and β = [`DEFAULT_BETA`] = 2.
/// On a garment-sized mesh at 64³ the dipole term alone is off by up to 0.06 at β = 2 (a closed sphere reads 1.02
/// at its centre); order 2 is off by up to 4.5e-3 (mean 7e-4) at 1.3× the time. The measured errors and timings
/// per order and β are in `docs/benchmarks.md`.
#[derive(Debug, Clone)]
pub struct WindingTree {
    nodes: Vec<Node>,
    /// Triangle corners in tree order (leaves are contiguous ranges).
    tris: Vec<[[f64; 3]; 3]>,
    beta: f64,
    order: usize,
}

impl WindingTree {
    /// Builds the tree over `mesh`'s faces (β = [`DEFAULT_BETA`], order [`DEFAULT_ORDER`]). Fails on a mesh
    /// without faces, on non-finite vertices and on faces that index past the vertices. Degenerate (zero-area)
    /// faces are allowed: they add nothing.
    pub fn new(mesh: &TriMesh) -> Result<Self> {
        let n = mesh.verts.len();
        if mesh.faces.is_empty() {
            return Err(Error::invalid("winding number of a mesh with no faces"));
        }
        if let Some(i) = mesh
            .verts
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(Error::invalid(format!(
                "vertex {i} {:?} is not finite",
                mesh.verts[i]
            )));
        }
        if let Some(fi) = mesh
            .faces
            .iter()
            .position(|f| f.iter().any(|&i| i as usize >= n))
        {
            return Err(Error::invalid(format!(
                "face {fi} {:?} indexes past the {n} vertices",
                mesh.faces[fi]
            )));
        }
        let mut tris: Vec<[[f64; 3]; 3]> = mesh
            .faces
            .iter()
            .map(|f| f.map(|i| to64(mesh.verts[i as usize])))
            .collect();
        let mut nodes = Vec::with_capacity(2 * tris.len() / LEAF_SIZE + 1);
        build(&mut nodes, &mut tris, 0);
        Ok(WindingTree {
            nodes,
            tris,
            beta: f64::from(DEFAULT_BETA),
            order: DEFAULT_ORDER,
        })
    }

    /// The same tree with accuracy parameter `beta` (finite, ≥ 1: below 1 the expansion would be used at points
    /// inside a node's bounding sphere, where it does not converge). Larger is slower and more accurate.
    pub fn with_beta(mut self, beta: f32) -> Result<Self> {
        if !beta.is_finite() || beta < 1.0 {
            return Err(Error::invalid(format!(
                "winding tree β = {beta}: need a finite β ≥ 1"
            )));
        }
        self.beta = f64::from(beta);
        Ok(self)
    }

    /// The same tree with Taylor expansion order `order` for far nodes: 0 (the dipole term `N` alone), 1 (plus
    /// the first moment) or 2 (plus the second moment, libigl's default).
    pub fn with_order(mut self, order: usize) -> Result<Self> {
        if order > 2 {
            return Err(Error::invalid(format!(
                "winding tree expansion order {order}: 0, 1 or 2"
            )));
        }
        self.order = order;
        Ok(self)
    }

    /// The accuracy parameter β.
    pub fn beta(&self) -> f32 {
        self.beta as f32
    }

    /// The expansion order of far nodes (0, 1 or 2).
    pub fn order(&self) -> usize {
        self.order
    }

    /// Number of triangles in the tree.
    pub fn len(&self) -> usize {
        self.tris.len()
    }

    /// Whether the tree has no triangles (never true: [`WindingTree::new`] refuses an empty mesh).
    pub fn is_empty(&self) -> bool {
        self.tris.is_empty()
    }

    /// The (approximate) winding number at `q`.
    pub fn winding_number(&self, q: [f32; 3]) -> f32 {
        let q = to64(q);
        let beta2 = self.beta * self.beta;
        let mut sum = 0.0f64;
        // The tree is balanced (median splits), so its depth is ≈ log2(faces / LEAF_SIZE) + 1 and the stack holds
        // at most depth + 1 nodes: 64 slots cover any mesh that fits in memory.
        let mut stack = [0u32; 64];
        let mut top = 1usize;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            let r = sub64(node.center, q);
            let r2 = dot64(r, r);
            match node.children {
                Some([a, b]) if r2 <= beta2 * node.radius * node.radius => {
                    stack[top] = a;
                    stack[top + 1] = b;
                    top += 2;
                }
                Some(_) => sum += self.far_term(node, r, r2),
                None => {
                    for t in &self.tris[node.start as usize..node.end as usize] {
                        sum += solid_angle64(sub64(t[0], q), sub64(t[1], q), sub64(t[2], q));
                    }
                }
            }
        }
        (sum / FOUR_PI) as f32
    }

    /// `4π ×` the expansion of a far node's winding number, with `r = p̃ − q`: the Taylor series of
    /// `Σ_t ∫_t n·f(x − q) dA`, `f(r) = r/|r|³`, about `p̃` (Barill et al. 2018 §3.2), to [`WindingTree::order`].
    #[inline]
    fn far_term(&self, node: &Node, r: [f64; 3], r2: f64) -> f64 {
        let inv = 1.0 / r2.sqrt();
        let inv3 = inv * inv * inv;
        // Order 0: N·f(r).
        let mut t = dot64(node.normal, r) * inv3;
        if self.order >= 1 {
            // Σ_ij M_ij ∂_j f_i, ∂_j f_i = δ_ij/|r|³ − 3 r_i r_j/|r|⁵.
            let m = &node.first;
            let trace = m[0][0] + m[1][1] + m[2][2];
            let rmr: f64 = (0..3)
                .map(|i| r[i] * (0..3).map(|j| m[i][j] * r[j]).sum::<f64>())
                .sum();
            let inv5 = inv3 / r2;
            t += trace * inv3 - 3.0 * rmr * inv5;
            if self.order >= 2 {
                // ½ Σ_ijk H_ijk ∂_j∂_k f_i, ∂_j∂_k f_i = −3(δ_ij r_k + δ_ik r_j + δ_jk r_i)/|r|⁵ + 15 r_i r_j r_k/|r|⁷;
                // H is symmetric in j, k, so the first two δ terms are equal.
                let h = &node.second;
                let mut cubic = 0.0;
                for (i, hi) in h.iter().enumerate() {
                    for (j, hij) in hi.iter().enumerate() {
                        cubic += r[i] * r[j] * dot64(*hij, r);
                    }
                }
                let traces = 2.0 * dot64(node.second_tr_ik, r) + dot64(node.second_tr_jk, r);
                t += 0.5 * (-3.0 * traces * inv5 + 15.0 * cubic * inv5 / r2);
            }
        }
        t
    }

    /// [`WindingTree::winding_number`] at each query, in parallel (rayon).
    pub fn winding_numbers(&self, queries: &[[f32; 3]]) -> Vec<f32> {
        queries
            .par_iter()
            .with_min_len(256)
            .map(|&q| self.winding_number(q))
            .collect()
    }
}

/// Builds the subtree over `tris` (the slice starting at global index `offset`), pushes its nodes and returns the
/// index of its root.
fn build(nodes: &mut Vec<Node>, tris: &mut [[[f64; 3]; 3]], offset: usize) -> u32 {
    let me = nodes.len();
    nodes.push(moments(tris, offset));
    if tris.len() > LEAF_SIZE {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for t in tris.iter() {
            let c = centroid(t);
            for k in 0..3 {
                lo[k] = lo[k].min(c[k]);
                hi[k] = hi[k].max(c[k]);
            }
        }
        let axis = (0..3)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
            .unwrap_or(0);
        let mid = tris.len() / 2;
        tris.select_nth_unstable_by(mid, |a, b| centroid(a)[axis].total_cmp(&centroid(b)[axis]));
        let (left, right) = tris.split_at_mut(mid);
        let l = build(nodes, left, offset);
        let r = build(nodes, right, offset + mid);
        nodes[me].children = Some([l, r]);
    }
    me as u32
}

#[inline]
fn centroid(t: &[[f64; 3]; 3]) -> [f64; 3] {
    [0, 1, 2].map(|k| (t[0][k] + t[1][k] + t[2][k]) / 3.0)
}

/// The leaf node (no children yet) over `tris`, which start at index `offset` of the tree's triangle list.
fn moments(tris: &[[[f64; 3]; 3]], offset: usize) -> Node {
    let areas: Vec<([f64; 3], f64)> = tris
        .iter()
        .map(|t| {
            let n = cross64(sub64(t[1], t[0]), sub64(t[2], t[0])).map(|c| 0.5 * c);
            (n, norm64(n))
        })
        .collect();
    let mut normal = [0.0; 3];
    let mut weighted = [0.0; 3];
    let mut mean = [0.0; 3];
    let mut area = 0.0;
    for (t, &(n, a)) in tris.iter().zip(&areas) {
        let c = centroid(t);
        for k in 0..3 {
            normal[k] += n[k];
            weighted[k] += a * c[k];
            mean[k] += c[k];
        }
        area += a;
    }
    // Zero total area (all faces degenerate): every moment is 0 anyway, any centre inside the hull will do.
    let center = if area > 0.0 {
        weighted.map(|c| c / area)
    } else {
        mean.map(|c| c / tris.len() as f64)
    };
    let radius = tris
        .iter()
        .flat_map(|t| t.iter())
        .map(|&p| norm64(sub64(p, center)))
        .fold(0.0, f64::max);
    let mut first = [[0.0; 3]; 3];
    let mut second = [[[0.0; 3]; 3]; 3];
    for (t, &(n, _)) in tris.iter().zip(&areas) {
        let c = centroid(t);
        let d = sub64(c, center);
        // ∫_t (x − p̃)(x − p̃)ᵀ dA / area = d dᵀ + (1/12) Σ_m e_m e_mᵀ, e_m = corner m − centroid (the triangle's
        // own second moment).
        let e = t.map(|v| sub64(v, c));
        for i in 0..3 {
            for j in 0..3 {
                first[i][j] += n[i] * d[j];
                for k in 0..3 {
                    let own: f64 = e.iter().map(|em| em[j] * em[k]).sum::<f64>() / 12.0;
                    second[i][j][k] += n[i] * (d[j] * d[k] + own);
                }
            }
        }
    }
    let second_tr_ik = [0, 1, 2].map(|k| (0..3).map(|i| second[i][i][k]).sum());
    let second_tr_jk = [0, 1, 2].map(|i| (0..3).map(|j| second[i][j][j]).sum());
    Node {
        normal,
        center,
        radius,
        first,
        second,
        second_tr_ik,
        second_tr_jk,
        start: offset as u32,
        end: (offset + tris.len()) as u32,
        children: None,
    }
}

/// The winding-number field of `mesh` (in NOCS) sampled at the grid points `[ix, iy, iz] / (res − 1)` over [0, 1]³,
/// in C order with x slowest: entry `(ix·res + iy)·res + iz` — the layout of VR-Folding's
/// `instances/<id>/volume/nocs_winding_number_field/<res>` (axes D = x, H = y, W = z). Uses [`WindingTree`] with
/// the default β, in parallel. Fails for `res < 2` and where [`WindingTree::new`] fails.
pub fn winding_number_volume(mesh: &TriMesh, res: usize) -> Result<Vec<f32>> {
    if res < 2 {
        return Err(Error::invalid(format!(
            "winding-number volume resolution {res}: need at least 2 grid points per axis"
        )));
    }
    let tree = WindingTree::new(mesh)?;
    let step = 1.0 / (res - 1) as f64;
    let total = res
        .checked_mul(res)
        .and_then(|r2| r2.checked_mul(res))
        .ok_or_else(|| Error::invalid(format!("winding-number volume {res}³ overflows")))?;
    Ok((0..total)
        .into_par_iter()
        .with_min_len(256)
        .map(|i| {
            let (ix, iy, iz) = (i / (res * res), (i / res) % res, i % res);
            let p = [ix, iy, iz].map(|c| (c as f64 * step) as f32);
            tree.winding_number(p)
        })
        .collect())
}
