//! Procedural garments: 2D sewing panels per category, sewn front-to-back at shared seam vertices, triangulated by
//! a constrained Delaunay triangulation (`spade`) of the outline plus a hexagonal lattice of interior points, and
//! given a canonical ("worn") 3D shape and NOCS.
//!
//! Pattern coordinates `(u, v)` are metres with `u` left→right (centred at 0) and `v` hem→collar (hem at 0). The
//! front and back panels share one outline, so a vertex on a seam is one vertex of both panels; a vertex on an
//! opening (hem, neck, cuffs, armholes, waist, leg hems) exists once per panel.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use spade::{ConstrainedDelaunayTriangulation, Point2, Triangulation};

use crate::data::Category;
use crate::geom::repair::{RepairOptions, RepairReport};
use crate::geom::{self, TriMesh};
use crate::{Error, Result};

/// Largest vertex count the simulator accepts (a user mesh above this is refused: the solver's cost and the
/// rasteriser's are linear in it, and VR-Folding's own simulation meshes have ≈1.7k particles).
pub const MAX_SIM_VERTICES: usize = 12_000;

/// The fewest faces a user mesh may have after repair: fewer cannot bend into a fold (the templates have
/// thousands).
pub const MIN_SIM_FACES: usize = 50;

/// The constant canonical box per category, `[min, max]` in metres, that maps canonical positions to NOCS
/// (GarmentNets convention: `nocs = (p − centre) / longest_edge + 0.5`). It contains every instance the
/// parameter ranges of [`Pattern::sample`] can produce (checked by `tests/synth_garments.rs`), padded by ≈2 cm.
pub fn canonical_box(category: Category) -> [[f32; 3]; 2] {
    match category {
        Category::Shirt => [[-0.72, -0.02, -0.23], [0.72, 0.72, 0.23]],
        Category::Top => [[-0.34, -0.02, -0.20], [0.34, 0.74, 0.20]],
        Category::Pants => [[-0.40, -0.02, -0.20], [0.40, 1.07, 0.20]],
        Category::Skirt => [[-0.56, -0.02, -0.22], [0.56, 0.85, 0.22]],
    }
}

/// Maps a canonical position into NOCS with the category box `bb` (aspect-preserving; the longest box edge spans
/// [0, 1], the other axes are centred at 0.5).
pub fn to_nocs(p: [f32; 3], bb: [[f32; 3]; 2]) -> [f32; 3] {
    let ext = [0, 1, 2].map(|k| bb[1][k] - bb[0][k]);
    let s = ext[0].max(ext[1]).max(ext[2]);
    [0, 1, 2].map(|k| (p[k] - 0.5 * (bb[0][k] + bb[1][k])) / s + 0.5)
}

/// The seeded shape parameters of one garment instance (metres, radians).
#[derive(Debug, Clone, PartialEq)]
pub enum Pattern {
    /// T-shirt with short or long sleeves.
    Shirt {
        /// Half the body width from the armpits up to the shoulders.
        body_half_width: f32,
        /// Half the body width at the hem.
        hem_half_width: f32,
        /// Hem-to-shoulder-line height of the body.
        length: f32,
        /// Length of the sleeve's upper edge, shoulder point to cuff.
        sleeve_length: f32,
        /// Angle of the sleeve below the horizontal.
        sleeve_angle: f32,
        /// Sleeve width where it joins the body (shoulder point to armpit).
        sleeve_width: f32,
        /// Width of the cuff opening.
        cuff_width: f32,
        /// Half the width of the neck opening at the shoulder line.
        neck_half_width: f32,
        /// How far the neckline dips below the shoulder line at the centre.
        neck_depth: f32,
        /// Canonical depth of each panel away from the seams (about half the garment's thickness).
        half_depth: f32,
    },
    /// Sleeveless top.
    Top {
        /// Half the body width at the armpits.
        body_half_width: f32,
        /// Half the body width at the hem.
        hem_half_width: f32,
        /// Hem-to-shoulder-line height.
        length: f32,
        /// Drop from the shoulder line to the armpit.
        armhole_depth: f32,
        /// Distance from the centre line to each shoulder strap's outer edge.
        strap_half_span: f32,
        /// Half the width of the neck opening at the shoulder line.
        neck_half_width: f32,
        /// How far the neckline dips below the shoulder line at the centre.
        neck_depth: f32,
        /// Canonical depth of each panel away from the seams (about half the garment's thickness).
        half_depth: f32,
    },
    /// Trousers (or shorts at the short end of the range).
    Pants {
        /// Half the waist width.
        waist_half_width: f32,
        /// Waist-to-leg-hem length.
        length: f32,
        /// Crotch depth below the waist.
        rise: f32,
        /// How far each leg hem's outer corner reaches beyond the waist's half width.
        leg_spread: f32,
        /// Width of each leg opening at the hem.
        leg_hem_width: f32,
        /// Canonical depth of each panel away from the seams (about half the garment's thickness).
        half_depth: f32,
    },
    /// A-line skirt.
    Skirt {
        /// Half the waist width.
        waist_half_width: f32,
        /// Half the hem width.
        hem_half_width: f32,
        /// Waist-to-hem length.
        length: f32,
        /// Canonical depth of each panel away from the seams (about half the garment's thickness).
        half_depth: f32,
    },
}

/// Whether an outline segment is sewn to the other panel or is an opening.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Seg {
    Seam,
    Open,
}

/// Named grasp points in pattern coordinates, used by the manipulation scripts.
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoints {
    /// Bottom corners, left then right (shirt/top/skirt hem corners; trouser leg-hem outer corners).
    pub hem: [[f32; 2]; 2],
    /// Top corners, left then right (shoulder points; waist corners).
    pub top: [[f32; 2]; 2],
    /// Sleeve cuff centres, left then right (shirts only).
    pub cuffs: Option<[[f32; 2]; 2]>,
    /// Half the body width (fold lines for "sides in" are placed relative to it).
    pub body_half_width: f32,
    /// Hem-to-top length of the body.
    pub length: f32,
}

/// A garment instance ready to simulate: topology, rest shape, canonical shape and NOCS.
#[derive(Debug, Clone)]
pub struct Garment {
    /// Its category.
    pub category: Category,
    /// A name stored as the `garment_name` attribute.
    pub name: String,
    /// Rest positions that define stretch and bending rest lengths: the flat pattern `(u, v, 0)` for a template,
    /// the user's rest mesh for `--garment-mesh`.
    pub rest: Vec<[f32; 3]>,
    /// Pattern coordinates `(u, v)` per vertex (the canonical x, y), for fold lines and layout fitting.
    pub pattern: Vec<[f32; 2]>,
    /// Canonical ("worn") positions in metres: x left→right, y hem→collar, z back→front.
    pub canonical: Vec<[f32; 3]>,
    /// NOCS of each vertex: `canonical` through the category box.
    pub nocs: Vec<[f32; 3]>,
    /// Triangles, oriented with outward normals in the canonical shape.
    pub faces: Vec<[u32; 3]>,
    /// Panel of each face (0 = front, 1 = back; user meshes are one panel). Bending never crosses panels.
    pub face_panel: Vec<u8>,
    /// Grasp keypoints.
    pub keypoints: Keypoints,
    /// Area of one layer laid flat (m²): the flattening target.
    pub flat_area: f32,
    /// Mean rest edge length (m).
    pub edge_length: f32,
}

/// Meshing options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshOptions {
    /// Target vertex count; the edge length is chosen from the pattern area and clamped to [1.5, 2.5] cm.
    pub target_vertices: usize,
    /// Fixed edge length in metres (overrides `target_vertices` and the clamp; for small test meshes).
    pub edge_length: Option<f32>,
}

impl Default for MeshOptions {
    fn default() -> Self {
        Self {
            target_vertices: 2200,
            edge_length: None,
        }
    }
}

fn u(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> f32 {
    rng.random_range(lo..=hi)
}

impl Pattern {
    /// Samples an instance of `category`. Ranges follow the CLOTH3D sizes VR-Folding uses (see
    /// docs/synthetic-data.md): T-shirt 0.45–1.37 m wide with sleeves, 0.45–0.68 tall; trousers 0.36–0.69 wide,
    /// 0.42–1.04 tall; skirts 0.6–1.05 wide, 0.45–0.82 tall.
    pub fn sample(category: Category, rng: &mut ChaCha8Rng) -> Pattern {
        match category {
            Category::Shirt => {
                let bw = u(rng, 0.20, 0.30);
                let long = rng.random_bool(0.3);
                let (sl, angle, cuff) = if long {
                    (u(rng, 0.33, 0.45), u(rng, 30.0, 45.0), u(rng, 0.5, 0.7))
                } else {
                    (u(rng, 0.08, 0.22), u(rng, 10.0, 30.0), u(rng, 0.75, 0.95))
                };
                let sw = u(rng, 0.15, 0.21);
                Pattern::Shirt {
                    body_half_width: bw,
                    hem_half_width: bw * u(rng, 0.95, 1.12),
                    length: u(rng, 0.48, 0.68),
                    sleeve_length: sl,
                    sleeve_angle: angle.to_radians(),
                    sleeve_width: sw,
                    cuff_width: sw * cuff,
                    neck_half_width: u(rng, 0.07, 0.10),
                    neck_depth: u(rng, 0.03, 0.10),
                    half_depth: u(rng, 0.115, 0.20),
                }
            }
            Category::Top => {
                let bw = u(rng, 0.18, 0.28);
                let nw = u(rng, 0.07, 0.11);
                Pattern::Top {
                    body_half_width: bw,
                    hem_half_width: bw * u(rng, 0.95, 1.15),
                    length: u(rng, 0.42, 0.72),
                    armhole_depth: u(rng, 0.16, 0.24),
                    strap_half_span: nw + u(rng, 0.04, 0.07),
                    neck_half_width: nw,
                    neck_depth: u(rng, 0.05, 0.15),
                    half_depth: u(rng, 0.10, 0.17),
                }
            }
            Category::Pants => {
                let ww = u(rng, 0.18, 0.30);
                let spread = u(rng, 0.0, 0.05);
                let length = u(rng, 0.42, 1.04);
                Pattern::Pants {
                    waist_half_width: ww,
                    length,
                    rise: u(rng, 0.22, 0.30).min(length * 0.55),
                    leg_spread: spread,
                    leg_hem_width: u(rng, 0.13, (ww + spread - 0.02).min(0.24)),
                    half_depth: u(rng, 0.09, 0.16),
                }
            }
            Category::Skirt => {
                let ww = u(rng, 0.15, 0.25);
                Pattern::Skirt {
                    waist_half_width: ww,
                    hem_half_width: u(rng, (ww + 0.05).max(0.30), 0.52),
                    length: u(rng, 0.45, 0.82),
                    half_depth: u(rng, 0.10, 0.18),
                }
            }
        }
    }

    /// The category this pattern belongs to.
    pub fn category(&self) -> Category {
        match self {
            Pattern::Shirt { .. } => Category::Shirt,
            Pattern::Top { .. } => Category::Top,
            Pattern::Pants { .. } => Category::Pants,
            Pattern::Skirt { .. } => Category::Skirt,
        }
    }

    fn half_depth(&self) -> f32 {
        match *self {
            Pattern::Shirt { half_depth, .. }
            | Pattern::Top { half_depth, .. }
            | Pattern::Pants { half_depth, .. }
            | Pattern::Skirt { half_depth, .. } => half_depth,
        }
    }

    /// Radius over which the canonical depth grows from 0 at a seam to `half_depth` (elliptic profile).
    fn inflation_radius(&self) -> f32 {
        match *self {
            Pattern::Shirt {
                body_half_width, ..
            }
            | Pattern::Top {
                body_half_width, ..
            } => body_half_width,
            Pattern::Pants {
                waist_half_width, ..
            } => waist_half_width * 0.8,
            Pattern::Skirt {
                waist_half_width, ..
            } => waist_half_width,
        }
    }

    /// The closed outline (counter-clockwise) with a tag per segment, and the keypoints.
    fn outline(&self) -> (Vec<[f64; 2]>, Vec<Seg>, Keypoints) {
        use Seg::*;
        // Right half from the bottom centre, then mirrored; each entry is (point, tag of the segment leaving it).
        let mut right: Vec<([f32; 2], Seg)> = Vec::new();
        let kp = match *self {
            Pattern::Shirt {
                body_half_width: bw,
                hem_half_width: hw,
                length: l,
                sleeve_length: sl,
                sleeve_angle: a,
                sleeve_width: sw,
                cuff_width: cw,
                neck_half_width: nw,
                neck_depth: nd,
                ..
            } => {
                let drop = 0.03;
                let s = [bw, l - drop];
                let d = [a.cos(), -a.sin()];
                let n = [-a.sin(), -a.cos()];
                let c1 = [s[0] + sl * d[0], s[1] + sl * d[1]];
                let c2 = [c1[0] + cw * n[0], c1[1] + cw * n[1]];
                let armpit = [bw, l - drop - sw];
                right.push(([0.0, 0.0], Open));
                right.push(([hw, 0.0], Seam));
                right.push((armpit, Seam));
                right.push((c2, Open));
                right.push((c1, Seam));
                right.push((s, Seam));
                push_arc(&mut right, [nw, l], [0.0, l - nd], Open);
                let cuff = [(c1[0] + c2[0]) * 0.5, (c1[1] + c2[1]) * 0.5];
                Keypoints {
                    hem: [[-hw, 0.0], [hw, 0.0]],
                    top: [[-s[0], s[1]], s],
                    cuffs: Some([[-cuff[0], cuff[1]], cuff]),
                    body_half_width: bw,
                    length: l,
                }
            }
            Pattern::Top {
                body_half_width: bw,
                hem_half_width: hw,
                length: l,
                armhole_depth: ad,
                strap_half_span: ss,
                neck_half_width: nw,
                neck_depth: nd,
                ..
            } => {
                let armpit = [bw, l - ad];
                let strap = [ss, l - 0.01];
                right.push(([0.0, 0.0], Open));
                right.push(([hw, 0.0], Seam));
                // Armhole: a concave quadratic curve from the armpit up to the strap.
                let ctrl = [ss as f64, (l - ad) as f64];
                let (p0, p2) = (
                    [armpit[0] as f64, armpit[1] as f64],
                    [strap[0] as f64, strap[1] as f64],
                );
                for k in 0..8 {
                    let t = k as f64 / 8.0;
                    let q = [0, 1].map(|i| {
                        (1.0 - t) * (1.0 - t) * p0[i]
                            + 2.0 * t * (1.0 - t) * ctrl[i]
                            + t * t * p2[i]
                    });
                    right.push(([q[0] as f32, q[1] as f32], Open));
                }
                right.push((strap, Seam));
                push_arc(&mut right, [nw, l], [0.0, l - nd], Open);
                Keypoints {
                    hem: [[-hw, 0.0], [hw, 0.0]],
                    top: [[-strap[0], strap[1]], strap],
                    cuffs: None,
                    body_half_width: bw,
                    length: l,
                }
            }
            Pattern::Pants {
                waist_half_width: ww,
                length: l,
                rise,
                leg_spread: sp,
                leg_hem_width: lw,
                ..
            } => {
                // Right half from the crotch: inseam down, leg hem out, outer seam up, waist to the centre.
                right.push(([0.0, l - rise], Seam));
                right.push(([ww + sp - lw, 0.0], Open));
                right.push(([ww + sp, 0.0], Seam));
                right.push(([ww, l], Open));
                right.push(([0.0, l], Open));
                Keypoints {
                    hem: [[-(ww + sp), 0.0], [ww + sp, 0.0]],
                    top: [[-ww, l], [ww, l]],
                    cuffs: None,
                    body_half_width: ww + sp,
                    length: l,
                }
            }
            Pattern::Skirt {
                waist_half_width: ww,
                hem_half_width: hw,
                length: l,
                ..
            } => {
                right.push(([0.0, 0.0], Open));
                right.push(([hw, 0.0], Seam));
                right.push(([ww, l], Open));
                right.push(([0.0, l], Open));
                Keypoints {
                    hem: [[-hw, 0.0], [hw, 0.0]],
                    top: [[-ww, l], [ww, l]],
                    cuffs: None,
                    body_half_width: (hw + ww) * 0.5,
                    length: l,
                }
            }
        };
        // Mirror: the left half is the right half reversed with u negated. The segment that leaves a mirrored
        // point is the mirror of the segment that arrives at the original one.
        let n = right.len();
        let mut pts: Vec<[f64; 2]> = right
            .iter()
            .map(|(p, _)| [p[0] as f64, p[1] as f64])
            .collect();
        let mut tags: Vec<Seg> = right.iter().map(|(_, t)| *t).collect();
        // `right` ends on the centre line (u = 0) and starts on it; both centre points are shared.
        for k in (1..n - 1).rev() {
            let p = right[k].0;
            pts.push([-(p[0] as f64), p[1] as f64]);
            tags.push(right[k - 1].1);
        }
        // The last right point lies on the centre line; the segment leaving it is the mirror of the one
        // arriving at it.
        tags[n - 1] = right[n - 2].1;
        (pts, tags, kp)
    }
}

fn push_arc(out: &mut Vec<([f32; 2], Seg)>, from: [f32; 2], to_centre: [f32; 2], tag: Seg) {
    // Quarter ellipse from `from` (the neck point on the shoulder line) down to `to_centre` (on u = 0).
    let (a, b) = (from[0], from[1] - to_centre[1]);
    for k in 0..6 {
        let t = k as f32 / 6.0 * std::f32::consts::FRAC_PI_2;
        out.push(([a * t.cos(), from[1] - b * t.sin()], tag));
    }
    out.push((to_centre, tag));
}

/// 2D vertices (outline first), whether each is on a seam, and CCW triangles.
type Triangulated = (Vec<[f64; 2]>, Vec<bool>, Vec<[u32; 3]>);

/// Triangulates the polygon `pts` (CCW) at edge length `h`. Returns 2D vertices (boundary first), whether each
/// is on a seam, and CCW triangles.
fn triangulate(pts: &[[f64; 2]], tags: &[Seg], h: f64) -> Result<Triangulated> {
    let n = pts.len();
    let mut bp: Vec<[f64; 2]> = Vec::new();
    let mut btag: Vec<Seg> = Vec::new();
    for i in 0..n {
        let (a, b) = (pts[i], pts[(i + 1) % n]);
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if len < 1e-9 {
            continue;
        }
        // Openings get at least two pieces so that each keeps a vertex of its own per panel.
        let pieces = pieces_for(tags, i, len, h);
        for k in 0..pieces {
            let t = k as f64 / pieces as f64;
            bp.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]);
            btag.push(tags[i]);
        }
    }
    let nb = bp.len();
    let sewn: Vec<bool> = (0..nb)
        .map(|i| btag[i] == Seg::Seam || btag[(i + nb - 1) % nb] == Seg::Seam)
        .collect();
    // Interior hexagonal lattice, kept ≥ 0.55 h from the outline so no sliver triangles form at the boundary.
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in &bp {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let mut all = bp.clone();
    let dy = h * 3f64.sqrt() / 2.0;
    let rows = ((hi[1] - lo[1]) / dy).ceil() as i64;
    for r in 0..=rows {
        let y = lo[1] + r as f64 * dy;
        let off = if r % 2 == 0 { 0.0 } else { 0.5 * h };
        let cols = ((hi[0] - lo[0]) / h).ceil() as i64 + 1;
        for c in 0..=cols {
            let x = lo[0] + off + c as f64 * h;
            let p = [x, y];
            if point_in_polygon(p, &bp) && dist_to_polyline(p, &bp) >= 0.55 * h {
                all.push(p);
            }
        }
    }
    // A chord between two outline vertices would, after sewing, be an edge of four faces wherever both ends
    // are seam vertices; split every chord at its midpoint (an interior point) and triangulate again.
    let mut tris = Vec::new();
    for _round in 0..6 {
        tris = cdt_inside(&all, nb)?;
        let mut chords: Vec<[u32; 2]> = geom::unique_edges(&tris)
            .into_iter()
            .filter(|e| {
                let (a, b) = (e[0] as usize, e[1] as usize);
                a < nb && b < nb && (b - a) % nb != 1 && (a + nb - b) % nb != 1
            })
            .collect();
        if chords.is_empty() {
            break;
        }
        chords.sort_unstable();
        for e in chords {
            let (a, b) = (all[e[0] as usize], all[e[1] as usize]);
            all.push([0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])]);
        }
    }
    let mut sewn_all = sewn;
    sewn_all.resize(all.len(), false);
    Ok((all, sewn_all, tris))
}

/// Constrained Delaunay triangulation of `all` (the first `nb` points form the closed outline), keeping the
/// triangles inside the outline, counter-clockwise.
fn cdt_inside(all: &[[f64; 2]], nb: usize) -> Result<Vec<[u32; 3]>> {
    let verts: Vec<Point2<f64>> = all.iter().map(|p| Point2::new(p[0], p[1])).collect();
    let edges: Vec<[usize; 2]> = (0..nb).map(|i| [i, (i + 1) % nb]).collect();
    let cdt = ConstrainedDelaunayTriangulation::<Point2<f64>>::bulk_load_cdt(verts, edges)
        .map_err(|e| Error::invalid(format!("garment triangulation failed: {e:?}")))?;
    if cdt.num_vertices() != all.len() {
        return Err(Error::invalid(
            "garment triangulation merged duplicate outline points (outline self-touches)",
        ));
    }
    // Inside/outside by flood fill from the convex hull across non-constraint edges (exact, unlike a centroid
    // test, which misjudges slivers between nearly collinear outline points).
    let nfaces = cdt.all_faces().count() + 1;
    let mut outside = vec![false; nfaces];
    let mut stack = Vec::new();
    for f in cdt.inner_faces() {
        if f.adjacent_edges()
            .iter()
            .any(|e| e.rev().face().is_outer() && !e.is_constraint_edge())
        {
            outside[f.fix().index()] = true;
            stack.push(f);
        }
    }
    while let Some(f) = stack.pop() {
        for e in f.adjacent_edges() {
            if e.is_constraint_edge() {
                continue;
            }
            if let Some(nb) = e.rev().face().as_inner() {
                if !outside[nb.fix().index()] {
                    outside[nb.fix().index()] = true;
                    stack.push(nb);
                }
            }
        }
    }
    let mut tris = Vec::new();
    for f in cdt.inner_faces() {
        if outside[f.fix().index()] {
            continue;
        }
        let v = f.vertices().map(|v| v.fix().index() as u32);
        let p = v.map(|i| all[i as usize]);
        let area2 =
            (p[1][0] - p[0][0]) * (p[2][1] - p[0][1]) - (p[2][0] - p[0][0]) * (p[1][1] - p[0][1]);
        tris.push(if area2 > 0.0 { v } else { [v[0], v[2], v[1]] });
    }
    Ok(tris)
}

fn point_in_polygon(p: [f64; 2], poly: &[[f64; 2]]) -> bool {
    let mut inside = false;
    let n = poly.len();
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
            if p[0] < x {
                inside = !inside;
            }
        }
    }
    inside
}

fn seg_dist(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    ((p[0] - a[0] - t * dx).powi(2) + (p[1] - a[1] - t * dy).powi(2)).sqrt()
}

fn dist_to_polyline(p: [f64; 2], poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| seg_dist(p, poly[i], poly[(i + 1) % n]))
        .fold(f64::MAX, f64::min)
}

fn area2d(p: &[[f64; 2]], t: [u32; 3]) -> f64 {
    let [a, b, c] = t.map(|i| p[i as usize]);
    0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])).abs()
}

impl Garment {
    /// Builds a seeded template garment of `category`.
    pub fn sample(category: Category, rng: &mut ChaCha8Rng, opts: MeshOptions) -> Result<Garment> {
        Garment::from_pattern(&Pattern::sample(category, rng), opts)
    }

    /// Builds the sewn, triangulated garment of `pattern`.
    pub fn from_pattern(pattern: &Pattern, opts: MeshOptions) -> Result<Garment> {
        let category = pattern.category();
        let (pts, tags, keypoints) = pattern.outline();
        // Edge length from the one-layer area: a hexagonal lattice has 2/(√3 h²) vertices per m², two layers.
        let poly_area = {
            let n = pts.len();
            0.5 * (0..n)
                .map(|i| pts[i][0] * pts[(i + 1) % n][1] - pts[(i + 1) % n][0] * pts[i][1])
                .sum::<f64>()
        };
        if poly_area <= 0.0 {
            return Err(Error::invalid("garment outline is not counter-clockwise"));
        }
        let h = match opts.edge_length {
            Some(h) if h > 0.0 => h as f64,
            Some(h) => return Err(Error::invalid(format!("edge length {h} must be > 0"))),
            None => ((2.0 * poly_area * 2.0 / 3f64.sqrt()) / opts.target_vertices.max(100) as f64)
                .sqrt()
                .clamp(0.015, 0.025),
        };
        let (p2, sewn, tris) = triangulate(&pts, &tags, h)?;
        // Back panel: copies of every vertex not on a seam.
        let nf = p2.len();
        let mut back_id = vec![0u32; nf];
        let mut pattern2: Vec<[f64; 2]> = p2.clone();
        let mut is_back = vec![false; nf];
        for i in 0..nf {
            if sewn[i] {
                back_id[i] = i as u32;
            } else {
                back_id[i] = pattern2.len() as u32;
                pattern2.push(p2[i]);
                is_back.push(true);
            }
        }
        let mut faces: Vec<[u32; 3]> = tris.clone();
        let mut face_panel = vec![0u8; tris.len()];
        for t in &tris {
            // Reversed winding so the back panel's normals point to −z (outward) in the canonical shape.
            faces.push([
                back_id[t[0] as usize],
                back_id[t[2] as usize],
                back_id[t[1] as usize],
            ]);
            face_panel.push(1);
        }
        // Canonical inflation: depth grows elliptically with the distance to the nearest seam.
        let piece_tags = boundary_piece_tags(&pts, &tags, h);
        let nbp = piece_tags.len();
        let seam_segs: Vec<([f64; 2], [f64; 2])> = (0..nbp)
            .filter(|&i| piece_tags[i] == Seg::Seam)
            .map(|i| (p2[i], p2[(i + 1) % nbp]))
            .collect();
        let hd = pattern.half_depth() as f64;
        let r = pattern.inflation_radius() as f64;
        let canonical: Vec<[f32; 3]> = pattern2
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let on_seam = i < nf && sewn[i];
                let z = if on_seam {
                    0.0
                } else {
                    let s = seam_segs
                        .iter()
                        .map(|(a, b)| seg_dist(*p, *a, *b))
                        .fold(f64::MAX, f64::min)
                        .min(r);
                    let q = 1.0 - s / r;
                    hd * (1.0 - q * q).max(0.0).sqrt()
                };
                let sign = if is_back[i] { -1.0 } else { 1.0 };
                [p[0] as f32, p[1] as f32, (sign * z) as f32]
            })
            .collect();
        let flat_area = tris.iter().map(|&t| area2d(&p2, t)).sum::<f64>() as f32;
        let bb = canonical_box(category);
        let nocs = canonical.iter().map(|&p| to_nocs(p, bb)).collect();
        let rest: Vec<[f32; 3]> = pattern2
            .iter()
            .map(|p| [p[0] as f32, p[1] as f32, 0.0])
            .collect();
        let edges = geom::unique_edges(&faces);
        let edge_length = edges
            .iter()
            .map(|e| geom::dist(rest[e[0] as usize], rest[e[1] as usize]))
            .sum::<f32>()
            / edges.len() as f32;
        let g = Garment {
            category,
            name: format!("synthetic_{}", category.dataset_name()),
            pattern: pattern2
                .iter()
                .map(|p| [p[0] as f32, p[1] as f32])
                .collect(),
            rest,
            canonical,
            nocs,
            faces,
            face_panel,
            keypoints,
            flat_area,
            edge_length,
        };
        geom::check_manifold(&g.canonical_mesh(), 1e-10)?;
        Ok(g)
    }

    /// Uses a user's rest-pose mesh (metres) as the garment: repaired with the default options
    /// ([`geom::repair::repair`]), checked (at most [`MAX_SIM_VERTICES`] vertices, inside the category box after
    /// centring), with `up` the mesh's up axis (`'y'` or `'z'`). NOCS come from the category box, so they are
    /// comparable with the templates'.
    pub fn from_mesh(mesh: &TriMesh, category: Category, up: char) -> Result<Garment> {
        Self::from_mesh_with(mesh, category, up, &RepairOptions::default()).map(|(g, _)| g)
    }

    /// [`Garment::from_mesh`] with explicit repair options, and what the repair did.
    pub fn from_mesh_with(
        mesh: &TriMesh,
        category: Category,
        up: char,
        repair: &RepairOptions,
    ) -> Result<(Garment, RepairReport)> {
        let (mut m, report) = geom::repair::repair(mesh, repair)?;
        if m.faces.len() < MIN_SIM_FACES {
            return Err(Error::invalid(format!(
                "garment mesh has {} faces after repair; a garment needs at least {MIN_SIM_FACES} to fold",
                m.faces.len()
            )));
        }
        if m.verts.len() > MAX_SIM_VERTICES {
            return Err(Error::invalid(format!(
                "garment mesh has {} vertices after welding; the simulator takes at most {MAX_SIM_VERTICES}",
                m.verts.len()
            )));
        }
        match up {
            'y' | 'Y' => {}
            // z-up (Blender) → y-up: (x, y, z) ↦ (x, z, −y), keeping the frame right-handed.
            'z' | 'Z' => m.verts.iter_mut().for_each(|v| *v = [v[0], v[2], -v[1]]),
            other => {
                return Err(Error::invalid(format!(
                    "up axis must be 'y' or 'z', got {other:?}"
                )))
            }
        }
        let bb = geom::aabb(&m.verts).ok_or_else(|| Error::invalid("empty garment mesh"))?;
        let shift = [
            -0.5 * (bb[0][0] + bb[1][0]),
            -bb[0][1],
            -0.5 * (bb[0][2] + bb[1][2]),
        ];
        let canonical: Vec<[f32; 3]> = m.verts.iter().map(|&v| geom::add(v, shift)).collect();
        let cbox = canonical_box(category);
        let size = [0, 1, 2].map(|k| bb[1][k] - bb[0][k]);
        let room = [0, 1, 2].map(|k| cbox[1][k] - cbox[0][k]);
        let fits = |scale: f32| {
            !((0..3).any(|k| scale * size[k] > room[k] - 0.04 + 1e-6)
                || cbox[1][1] < scale * size[1])
        };
        if !fits(1.0) {
            // The obvious unit mistakes: centimetres or millimetres read as metres.
            let hint = match [(0.01, "centimetres"), (0.001, "millimetres")]
                .into_iter()
                .find(|&(s, _)| fits(s) && (0..3).all(|k| s * size[k] > 0.05 * room[k]))
            {
                Some((s, unit)) => {
                    format!("it looks like {unit}: scale it by {s} (generate --scale {s})")
                }
                None => "is it in metres, with the right --up axis?".to_string(),
            };
            return Err(Error::invalid(format!(
                "garment mesh extent {:.3}×{:.3}×{:.3} m does not fit the {} box {:.2}×{:.2}×{:.2} m ({hint})",
                size[0],
                size[1],
                size[2],
                category.dataset_name(),
                room[0],
                room[1],
                room[2]
            )));
        }
        let nocs = canonical.iter().map(|&p| to_nocs(p, cbox)).collect();
        let pattern: Vec<[f32; 2]> = canonical.iter().map(|p| [p[0], p[1]]).collect();
        // Keypoints from extremes: the lowest / highest 10 % of vertices give hem / top corners.
        let h = size[1];
        let pick = |pred: &dyn Fn(&[f32; 3]) -> bool, left: bool| -> [f32; 2] {
            let best = canonical
                .iter()
                .filter(|p| pred(p))
                .min_by(|a, b| {
                    let (ka, kb) = if left { (a[0], b[0]) } else { (-a[0], -b[0]) };
                    ka.total_cmp(&kb)
                })
                .copied()
                .unwrap_or([0.0; 3]);
            [best[0], best[1]]
        };
        let low = |p: &[f32; 3]| p[1] < 0.1 * h;
        let high = |p: &[f32; 3]| p[1] > 0.9 * h;
        let any = |_: &[f32; 3]| true;
        let hem = [pick(&low, true), pick(&low, false)];
        let top = [pick(&high, true), pick(&high, false)];
        let cuffs = (category == Category::Shirt).then(|| [pick(&any, true), pick(&any, false)]);
        let area: f32 = m
            .faces
            .iter()
            .map(|f| {
                geom::triangle_area(
                    m.verts[f[0] as usize],
                    m.verts[f[1] as usize],
                    m.verts[f[2] as usize],
                )
            })
            .sum();
        let edges = geom::unique_edges(&m.faces);
        let edge_length = edges
            .iter()
            .map(|e| geom::dist(canonical[e[0] as usize], canonical[e[1] as usize]))
            .sum::<f32>()
            / edges.len() as f32;
        Ok((
            Garment {
                category,
                name: "user_mesh".into(),
                rest: canonical.clone(),
                pattern,
                nocs,
                face_panel: vec![0; m.faces.len()],
                faces: m.faces,
                keypoints: Keypoints {
                    body_half_width: 0.5 * (hem[1][0] - hem[0][0]).abs().max(0.05),
                    length: h,
                    hem,
                    top,
                    cuffs,
                },
                // A worn garment has two layers over most of its surface; half its area is the flat footprint.
                flat_area: 0.5 * area,
                edge_length,
                canonical,
            },
            report,
        ))
    }

    /// Vertex count.
    pub fn num_verts(&self) -> usize {
        self.canonical.len()
    }

    /// The canonical mesh.
    pub fn canonical_mesh(&self) -> TriMesh {
        TriMesh {
            verts: self.canonical.clone(),
            faces: self.faces.clone(),
        }
    }
}

/// Pieces an outline segment is cut into. An opening that is a single segment between two seams gets at least
/// two, so that it keeps a vertex of its own per panel and stays open after sewing.
fn pieces_for(tags: &[Seg], i: usize, len: f64, h: f64) -> usize {
    let n = tags.len();
    let lone_opening = tags[i] == Seg::Open
        && tags[(i + n - 1) % n] != Seg::Open
        && tags[(i + 1) % n] != Seg::Open;
    ((len / h).round() as usize).max(if lone_opening { 2 } else { 1 })
}

fn boundary_piece_tags(pts: &[[f64; 2]], tags: &[Seg], h: f64) -> Vec<Seg> {
    let n = pts.len();
    let mut out = Vec::new();
    for i in 0..n {
        let (a, b) = (pts[i], pts[(i + 1) % n]);
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if len < 1e-9 {
            continue;
        }
        let pieces = pieces_for(tags, i, len, h);
        out.extend(std::iter::repeat_n(tags[i], pieces));
    }
    out
}
