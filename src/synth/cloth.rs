//! XPBD cloth (Macklin, Müller, Chentanez 2016) in the "small steps" form (Macklin et al. 2019): many substeps,
//! one Gauss–Seidel pass over the constraints per substep, so the Lagrange multiplier restarts every substep and
//! a constraint's update is `Δx_i = −C / (Σ w_j |∇C_j|² + α/h²) · w_i ∇C_i`.
//!
//! Constraints: one distance (stretch) constraint per mesh edge at the rest length; a cross-edge distance
//! (bending) constraint between the two vertices opposite each interior edge whose faces lie on the same panel
//! (none across seams, so seams are free hinges). Collisions: a table plane with position-based static/kinetic
//! friction, and particle–particle self-collision through a spatial hash rebuilt once per frame (Müller's Ten
//! Minute Physics 15), skipping pairs that are close in the canonical (rest) shape. Grasping pins the ≤ 8
//! vertices nearest a grip point and moves them rigidly along a minimum-jerk trajectory.
//!
//! Stability by construction: velocities are clamped to `0.2 · thickness / h` per substep (no tunnelling, no
//! explosion), constraints are projected with finite weights only, and every update is finite for finite input.

// Index loops over parallel arrays (positions, velocities, weights) read more plainly than zipped iterators.
#![allow(clippy::needless_range_loop)]

use crate::geom;
use crate::synth::garment::Garment;

/// Solver parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct ClothParams {
    /// Frame step (s).
    pub dt: f32,
    /// Substeps per frame.
    pub substeps: usize,
    /// Gravity along y (m/s²).
    pub gravity: f32,
    /// Areal density (kg/m²).
    pub density: f32,
    /// Stretch compliance (m/N); 0 = inextensible as far as one pass per substep allows.
    pub stretch_compliance: f32,
    /// Bending compliance (m/N) of the cross-edge constraints. The solver floors `α/h²` at four times the mean
    /// inverse mass: stiffer cross-edge bending coupled with inextensible stretch limit-cycles under one
    /// Gauss–Seidel pass per substep (measured: a hanging shirt jitters at ≈3 m/s with α = 0.01, h = 1/480 s,
    /// 0.2 kg/m², and is still with α = 0.1).
    pub bend_compliance: f32,
    /// Velocity damping rate (1/s).
    pub damping: f32,
    /// Collision thickness: particles keep this distance apart, and rest `thickness / 2` above the table.
    pub thickness: f32,
    /// Static friction coefficient on the table.
    pub friction_static: f32,
    /// Kinetic friction coefficient on the table.
    pub friction_kinetic: f32,
    /// Table height (y of the plane).
    pub table_y: f32,
    /// Whether particle self-collision is on.
    pub self_collision: bool,
}

impl Default for ClothParams {
    fn default() -> Self {
        Self {
            dt: 1.0 / 60.0,
            substeps: 8,
            gravity: -9.81,
            density: 0.2,
            stretch_compliance: 0.0,
            bend_compliance: 0.2,
            damping: 0.3,
            thickness: 0.012,
            friction_static: 0.7,
            friction_kinetic: 0.5,
            table_y: 0.0,
            self_collision: true,
        }
    }
}

/// A rigid trajectory of a grip point: minimum-jerk blend from `from` to `to` with a vertical arc of height
/// `lift`, over `[t0, t0 + duration]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trajectory {
    /// Start position of the grip point, world metres.
    pub from: [f32; 3],
    /// End position of the grip point, world metres.
    pub to: [f32; 3],
    /// Peak height of the vertical arc above the straight blend, metres (0 for a straight move).
    pub lift: f32,
    /// Simulation time at which the move starts, seconds.
    pub t0: f32,
    /// Length of the move, seconds (≤ 0 jumps straight to `to`).
    pub duration: f32,
}

impl Trajectory {
    /// Position at time `t` (clamped to the ends).
    pub fn at(&self, t: f32) -> [f32; 3] {
        let tau = if self.duration > 0.0 {
            ((t - self.t0) / self.duration).clamp(0.0, 1.0)
        } else {
            1.0
        };
        // Minimum-jerk profile s(τ) = 10τ³ − 15τ⁴ + 6τ⁵.
        let s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau));
        let mut p = [0, 1, 2].map(|k| self.from[k] + s * (self.to[k] - self.from[k]));
        p[1] += self.lift * (std::f32::consts::PI * s).sin();
        p
    }
}

/// One hand's grasp: pinned vertices, their offsets from the grip point, and the grip point's trajectory.
#[derive(Debug, Clone)]
pub struct Grasp {
    /// Pinned vertex ids.
    pub ids: Vec<u32>,
    offsets: Vec<[f32; 3]>,
    /// Current trajectory of the grip point.
    pub traj: Trajectory,
}

/// The cloth state and its constraints.
#[derive(Debug, Clone)]
pub struct Cloth {
    /// Parameters.
    pub params: ClothParams,
    /// Positions.
    pub x: Vec<[f32; 3]>,
    /// Velocities.
    pub v: Vec<[f32; 3]>,
    inv_mass: Vec<f32>,
    stretch: Vec<(u32, u32, f32)>,
    bend: Vec<(u32, u32, f32)>,
    /// Canonical positions for the self-collision rest-distance filter.
    canonical: Vec<[f32; 3]>,
    /// Rest positions (flat pattern) for the same filter between vertices of one panel.
    rest: Vec<[f32; 3]>,
    /// Panel bit mask per vertex (1 = front, 2 = back, 3 = on a seam).
    panel_mask: Vec<u8>,
    /// Cached self-collision candidate pairs with their minimum distance.
    pairs: Vec<(u32, u32, f32)>,
    /// Hands (left, right).
    pub hands: [Option<Grasp>; 2],
    /// Simulated time (s).
    pub time: f32,
    prev: Vec<[f32; 3]>,
    hash: SpatialHash,
    mean_inv_mass: f32,
    /// Grasp radius: the mesh's mean rest edge length × 1.25, at least 2.5 cm.
    grasp_radius: f32,
}

impl Cloth {
    /// A cloth of `garment` at positions `x0`, at rest.
    pub fn new(garment: &Garment, x0: Vec<[f32; 3]>, params: ClothParams) -> Cloth {
        let n = garment.num_verts();
        assert_eq!(x0.len(), n, "positions must match the garment's vertices");
        let rest = &garment.rest;
        // Lumped mass: a third of each adjacent triangle's rest area times the density.
        let mut mass = vec![0.0f32; n];
        for f in &garment.faces {
            let a = geom::triangle_area(
                rest[f[0] as usize],
                rest[f[1] as usize],
                rest[f[2] as usize],
            );
            for &i in f {
                mass[i as usize] += a * params.density / 3.0;
            }
        }
        let inv_mass: Vec<f32> = mass
            .iter()
            .map(|&m| if m > 0.0 { 1.0 / m } else { 0.0 })
            .collect();
        let stretch = geom::unique_edges(&garment.faces)
            .into_iter()
            .map(|[a, b]| (a, b, geom::dist(rest[a as usize], rest[b as usize])))
            .collect();
        let mut bend = Vec::new();
        for (e, fs) in geom::edge_faces(&garment.faces) {
            if fs.len() != 2
                || garment.face_panel[fs[0] as usize] != garment.face_panel[fs[1] as usize]
            {
                continue;
            }
            let opp = |fi: u32| -> u32 {
                *garment.faces[fi as usize]
                    .iter()
                    .find(|&&v| v != e[0] && v != e[1])
                    .unwrap_or(&e[0])
            };
            let (a, b) = (opp(fs[0]), opp(fs[1]));
            if a != b {
                bend.push((a, b, geom::dist(rest[a as usize], rest[b as usize])));
            }
        }
        let mut panel_mask = vec![0u8; n];
        for (f, &p) in garment.faces.iter().zip(&garment.face_panel) {
            for &i in f {
                panel_mask[i as usize] |= 1 << p.min(1);
            }
        }
        let mean_inv_mass = inv_mass.iter().sum::<f32>() / n.max(1) as f32;
        Cloth {
            mean_inv_mass,
            grasp_radius: (1.25 * garment.edge_length).max(0.025),
            hash: SpatialHash::new(n),
            v: vec![[0.0; 3]; n],
            prev: x0.clone(),
            x: x0,
            inv_mass,
            stretch,
            bend,
            canonical: garment.canonical.clone(),
            rest: garment.rest.clone(),
            panel_mask,
            pairs: Vec::new(),
            hands: [None, None],
            time: 0.0,
            params,
        }
    }

    /// Stretch constraints `(i, j, rest_length)`.
    pub fn stretch_constraints(&self) -> &[(u32, u32, f32)] {
        &self.stretch
    }

    /// Bending constraints `(i, j, rest_distance)`.
    pub fn bend_constraints(&self) -> &[(u32, u32, f32)] {
        &self.bend
    }

    /// Largest and mean relative stretch `|x_i − x_j| / L − 1` over the stretch constraints.
    pub fn strain(&self) -> (f32, f32) {
        let mut max = 0.0f32;
        let mut sum = 0.0f32;
        for &(a, b, l) in &self.stretch {
            let s = geom::dist(self.x[a as usize], self.x[b as usize]) / l - 1.0;
            max = max.max(s.abs());
            sum += s.abs();
        }
        (max, sum / self.stretch.len().max(1) as f32)
    }

    /// Pins the up-to-8 vertices nearest `point` within the grasp radius (2.5 cm, or 1.25 mean edge lengths on
    /// coarse meshes; at least the nearest vertex) to `hand` (0 = left,
    /// 1 = right), replacing any grasp that hand had. Returns the pinned ids.
    pub fn grasp(&mut self, hand: usize, point: [f32; 3]) -> Vec<u32> {
        self.release(hand);
        let mut d: Vec<(f32, u32)> = self
            .x
            .iter()
            .enumerate()
            .filter(|(i, _)| !self.is_pinned(*i as u32))
            .map(|(i, &p)| (geom::dist(p, point), i as u32))
            .collect();
        d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        // The pinch takes the nearest vertex and up to 7 more within the grasp radius that are also near it on
        // the garment (in the flat pattern, so both layers at that spot): vertices of other folds that merely
        // lie close in a pile are not pinched, or two hands could pull one edge apart.
        let Some(&(_, seed)) = d.first() else {
            return Vec::new();
        };
        let seed_rest = self.rest[seed as usize];
        let ids: Vec<u32> = d
            .iter()
            .filter(|(dd, i)| {
                *i == seed
                    || (*dd <= self.grasp_radius
                        && geom::dist(self.rest[*i as usize], seed_rest) <= 2.0 * self.grasp_radius)
            })
            .take(8)
            .map(|&(_, i)| i)
            .collect();
        let offsets = ids
            .iter()
            .map(|&i| geom::sub(self.x[i as usize], point))
            .collect();
        self.hands[hand] = Some(Grasp {
            ids: ids.clone(),
            offsets,
            traj: Trajectory {
                from: point,
                to: point,
                lift: 0.0,
                t0: self.time,
                duration: 0.0,
            },
        });
        ids
    }

    fn is_pinned(&self, i: u32) -> bool {
        self.hands.iter().flatten().any(|g| g.ids.contains(&i))
    }

    /// Releases `hand`; its vertices become free again and keep the velocity they had.
    pub fn release(&mut self, hand: usize) {
        self.hands[hand] = None;
    }

    /// Current grip point of `hand`, if it holds something.
    pub fn hand_position(&self, hand: usize) -> Option<[f32; 3]> {
        self.hands[hand].as_ref().map(|g| g.traj.at(self.time))
    }

    /// Starts moving `hand`'s grip point from where it is to `to` over `duration` seconds with an arc of `lift`.
    pub fn move_hand(&mut self, hand: usize, to: [f32; 3], duration: f32, lift: f32) {
        let now = self.time;
        if let Some(g) = self.hands[hand].as_mut() {
            let from = g.traj.at(now);
            g.traj = Trajectory {
                from,
                to,
                lift,
                t0: now,
                duration,
            };
        }
    }

    /// Advances one frame of `params.dt`.
    pub fn step(&mut self) {
        let p = self.params.clone();
        let h = p.dt / p.substeps as f32;
        let vmax = 0.2 * p.thickness / h;
        if p.self_collision {
            // Pairs that can meet within this frame: relative travel ≤ twice the fastest particle's travel
            // (its current speed plus one frame of gravity), at most the clamp speed's. In a slow pile this
            // keeps the query radius near the thickness instead of 2.6 thicknesses (≈17× fewer candidates).
            let vcur = self.v.iter().map(|v| geom::norm(*v)).fold(0.0f32, f32::max);
            let travel = (2.0 * (vcur + p.gravity.abs() * p.dt) * p.dt).min(vmax * p.dt);
            self.collect_pairs(travel);
        }
        let n = self.x.len();
        let pinned: Vec<bool> = {
            let mut m = vec![false; n];
            for g in self.hands.iter().flatten() {
                for &i in &g.ids {
                    m[i as usize] = true;
                }
            }
            m
        };
        let w = |i: usize, inv_mass: &[f32]| if pinned[i] { 0.0 } else { inv_mass[i] };
        let w_all: Vec<f32> = (0..n).map(|i| w(i, &self.inv_mass)).collect();
        let damp = (-p.damping * h).exp();
        let radius = 0.5 * p.thickness;
        for _ in 0..p.substeps {
            let t_end = self.time + h;
            for i in 0..n {
                self.prev[i] = self.x[i];
                if pinned[i] {
                    continue;
                }
                let v = &mut self.v[i];
                v[1] += h * p.gravity;
                for c in v.iter_mut() {
                    *c *= damp;
                }
                let speed = geom::norm(*v);
                if speed > vmax {
                    *v = geom::scale(*v, vmax / speed);
                }
                for k in 0..3 {
                    self.x[i][k] += h * v[k];
                }
            }
            for g in self.hands.iter().flatten() {
                let c = g.traj.at(t_end);
                for (&i, o) in g.ids.iter().zip(&g.offsets) {
                    self.x[i as usize] = geom::add(c, *o);
                }
            }
            self.table(radius, &w_all, true);
            let alpha_s = p.stretch_compliance / (h * h);
            for &(a, b, l) in &self.stretch {
                project_distance(&mut self.x, &w_all, a as usize, b as usize, l, alpha_s);
            }
            let alpha_b = (p.bend_compliance / (h * h)).max(4.0 * self.mean_inv_mass);
            for &(a, b, l) in &self.bend {
                project_distance(&mut self.x, &w_all, a as usize, b as usize, l, alpha_b);
            }
            if p.self_collision {
                self.self_collide(&w_all);
            }
            self.table(radius, &w_all, false);
            for i in 0..n {
                self.v[i] = geom::scale(geom::sub(self.x[i], self.prev[i]), 1.0 / h);
            }
            self.time = t_end;
        }
    }

    /// Keeps particles `radius` above the table; with `friction`, cancels (static) or reduces (kinetic) the
    /// tangential motion of the substep in proportion to the penetration depth that was corrected.
    fn table(&mut self, radius: f32, w: &[f32], friction: bool) {
        let (ty, ms, mk) = (
            self.params.table_y + radius,
            self.params.friction_static,
            self.params.friction_kinetic,
        );
        for i in 0..self.x.len() {
            if w[i] == 0.0 || self.x[i][1] >= ty {
                continue;
            }
            let depth = ty - self.x[i][1];
            self.x[i][1] = ty;
            if friction {
                let dx = self.x[i][0] - self.prev[i][0];
                let dz = self.x[i][2] - self.prev[i][2];
                let t = (dx * dx + dz * dz).sqrt();
                let keep = if t < ms * depth {
                    0.0
                } else {
                    (1.0 - mk * depth / t).max(0.0)
                };
                self.x[i][0] = self.prev[i][0] + dx * keep;
                self.x[i][2] = self.prev[i][2] + dz * keep;
            }
        }
    }

    /// Gathers particle pairs that may come within `thickness` during this frame (within `thickness + travel`
    /// now), with their minimum distance `min(thickness, canonical distance)`: pairs that are close in the
    /// canonical shape (mesh neighbours, the two sides at a seam) or, within a panel, in the flat pattern are not
    /// pushed apart further than there.
    fn collect_pairs(&mut self, travel: f32) {
        let t = self.params.thickness;
        let r = t + travel;
        self.hash.build(&self.x, r);
        self.pairs.clear();
        let mut buf = Vec::new();
        for i in 0..self.x.len() {
            buf.clear();
            self.hash.query(&self.x, self.x[i], r, &mut buf);
            for &j in &buf {
                if j as usize <= i {
                    continue;
                }
                let j_ = j as usize;
                let mut rest = geom::dist(self.canonical[i], self.canonical[j_]);
                // Within one panel (or with a seam vertex) the flat pattern is the true rest distance; across
                // the two layers it is not (the copies coincide there), so only the canonical one counts.
                if self.panel_mask[i] & self.panel_mask[j_] != 0 {
                    rest = rest.min(geom::dist(self.rest[i], self.rest[j_]));
                }
                let min_d = t.min(rest);
                if min_d > 1e-4 {
                    self.pairs.push((i as u32, j, min_d));
                }
            }
        }
    }

    fn self_collide(&mut self, w: &[f32]) {
        for &(a, b, min_d) in &self.pairs {
            let (a, b) = (a as usize, b as usize);
            let d = geom::sub(self.x[a], self.x[b]);
            let l2 = geom::dot(d, d);
            if l2 >= min_d * min_d || l2 < 1e-14 {
                continue;
            }
            let ws = w[a] + w[b];
            if ws == 0.0 {
                continue;
            }
            let l = l2.sqrt();
            let corr = geom::scale(d, (min_d - l) / (l * ws));
            for k in 0..3 {
                self.x[a][k] += w[a] * corr[k];
                self.x[b][k] -= w[b] * corr[k];
            }
            // Friction between the layers: average the substep displacements of the pair (demo 15).
            let va = geom::sub(self.x[a], self.prev[a]);
            let vb = geom::sub(self.x[b], self.prev[b]);
            let avg = geom::scale(geom::add(va, vb), 0.5);
            if w[a] > 0.0 {
                self.x[a] = geom::add(
                    self.prev[a],
                    geom::add(geom::scale(va, 0.5), geom::scale(avg, 0.5)),
                );
            }
            if w[b] > 0.0 {
                self.x[b] = geom::add(
                    self.prev[b],
                    geom::add(geom::scale(vb, 0.5), geom::scale(avg, 0.5)),
                );
            }
        }
    }

    /// Whether every position and velocity is finite.
    pub fn is_finite(&self) -> bool {
        self.x
            .iter()
            .chain(&self.v)
            .flatten()
            .all(|c| c.is_finite())
    }
}

#[inline]
fn project_distance(x: &mut [[f32; 3]], w: &[f32], a: usize, b: usize, rest: f32, alpha: f32) {
    let ws = w[a] + w[b];
    if ws == 0.0 {
        return;
    }
    let d = geom::sub(x[a], x[b]);
    let l = geom::norm(d);
    if l < 1e-9 {
        return;
    }
    let lambda = -(l - rest) / (ws + alpha);
    let g = geom::scale(d, lambda / l);
    for k in 0..3 {
        x[a][k] += w[a] * g[k];
        x[b][k] -= w[b] * g[k];
    }
}

/// A dense spatial hash over particles (cells of edge `spacing`, counting-sort layout), rebuilt per frame.
#[derive(Debug, Clone)]
struct SpatialHash {
    spacing: f32,
    start: Vec<u32>,
    entries: Vec<u32>,
}

impl SpatialHash {
    fn new(n: usize) -> Self {
        Self {
            spacing: 1.0,
            start: vec![0; 2 * n + 1],
            entries: vec![0; n],
        }
    }

    fn cell(&self, p: [f32; 3]) -> [i32; 3] {
        p.map(|c| (c / self.spacing).floor() as i32)
    }

    fn slot(&self, c: [i32; 3]) -> usize {
        let h = (c[0].wrapping_mul(92_837_111))
            ^ (c[1].wrapping_mul(689_287_499))
            ^ (c[2].wrapping_mul(283_923_481));
        (h.unsigned_abs() as usize) % (self.start.len() - 1)
    }

    fn build(&mut self, x: &[[f32; 3]], spacing: f32) {
        self.spacing = spacing;
        self.start.iter_mut().for_each(|s| *s = 0);
        for &p in x {
            let s = self.slot(self.cell(p));
            self.start[s] += 1;
        }
        let mut acc = 0;
        for s in self.start.iter_mut() {
            acc += *s;
            *s = acc;
        }
        for (i, &p) in x.iter().enumerate() {
            let s = self.slot(self.cell(p));
            self.start[s] -= 1;
            self.entries[self.start[s] as usize] = i as u32;
        }
    }

    /// Indices of particles within `r` of `p` (r ≤ spacing), sorted, without duplicates (two of the 27 cells
    /// can share a hash slot).
    fn query(&self, x: &[[f32; 3]], p: [f32; 3], r: f32, out: &mut Vec<u32>) {
        let c = self.cell(p);
        let r2 = r * r;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let s = self.slot([c[0] + dx, c[1] + dy, c[2] + dz]);
                    for &j in &self.entries[self.start[s] as usize..self.start[s + 1] as usize] {
                        let d = geom::sub(x[j as usize], p);
                        if geom::dot(d, d) <= r2 {
                            out.push(j);
                        }
                    }
                }
            }
        }
        out.sort_unstable();
        out.dedup();
    }
}
