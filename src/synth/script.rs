//! Manipulation scripts in the manner of VR-Folding's recordings: initial layouts (flat with light wrinkles for
//! folding; dropped, lifted and released into a pile for flattening), then category fold plans or a flattening
//! action loop, recorded every output step with the grip vertex ids of both hands.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::data::Category;
use crate::geom;
use crate::synth::cloth::Cloth;
use crate::synth::garment::Garment;

/// One recorded frame of a simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct SimFrame {
    /// Task-space vertex positions.
    pub verts: Vec<[f32; 3]>,
    /// Grip vertex ids of the left and right hand; `[-1]` when the hand holds nothing.
    pub grips: [Vec<i32>; 2],
    /// Grip points of the two hands, when they hold something.
    pub hands: [Option<[f32; 3]>; 2],
}

/// Peak grip-point speed of scripted motions (m/s), well under the solver's anti-tunnelling clamp
/// (0.2 · thickness / h ≈ 2.3 m/s at the defaults).
pub const MAX_HAND_SPEED: f32 = 1.0;

/// A cloth with a recorder: steps the simulation and keeps every `every`-th state, up to `max_frames`.
pub struct Session<'g> {
    /// The simulated cloth.
    pub cloth: Cloth,
    /// The garment being simulated.
    pub garment: &'g Garment,
    /// Recorded frames.
    pub frames: Vec<SimFrame>,
    recording: bool,
    every: usize,
    steps: usize,
    max_frames: usize,
    /// Table point (x, z) that lift-and-lay steers the garment back towards (chained scripts), if any.
    home: Option<[f32; 2]>,
    /// The folds done by [`fold`] and not yet undone: per fold, each hand's (hand, pattern point grasped, world
    /// position it was grasped at). A following [`flatten`] undoes them in reverse order.
    folds: Vec<Vec<FoldGrasp>>,
}

/// One hand's part of a fold: (hand, pattern point grasped, world position it was grasped at).
type FoldGrasp = (usize, [f32; 2], [f32; 3]);

impl<'g> Session<'g> {
    /// A session recording every `every` frame steps, at most `max_frames` frames.
    pub fn new(cloth: Cloth, garment: &'g Garment, every: usize, max_frames: usize) -> Self {
        Self {
            cloth,
            garment,
            frames: Vec::new(),
            recording: false,
            every: every.max(1),
            steps: 0,
            max_frames,
            home: None,
            folds: Vec::new(),
        }
    }

    /// Starts recording (records the current state as the first frame).
    pub fn start_recording(&mut self) {
        self.recording = true;
        self.steps = 0;
        self.record();
    }

    /// Recording time left (s); unbounded before recording starts.
    pub fn remaining_time(&self) -> f32 {
        if !self.recording {
            return f32::INFINITY;
        }
        let frames_left = self.max_frames.saturating_sub(self.frames.len()) as f32;
        let steps_left = frames_left * self.every as f32 - (self.steps % self.every) as f32;
        steps_left * self.cloth.params.dt
    }

    /// From now on, a lift-and-lay moves the garment towards its present centre rather than away from it: a long
    /// chain of scripts would otherwise random-walk it off the table and out of the cameras' view.
    pub fn keep_near_start(&mut self) {
        self.home = geom::aabb(&self.cloth.x)
            .map(|bb| [0.5 * (bb[0][0] + bb[1][0]), 0.5 * (bb[0][2] + bb[1][2])]);
    }

    /// Raises the recording's frame budget by `frames`, so that a further script can run on the same recording
    /// (chained tasks: fold, then flatten, then fold again, …).
    pub fn record_more(&mut self, frames: usize) {
        self.max_frames = self.max_frames.saturating_add(frames);
    }

    /// Whether all frames are recorded.
    pub fn done(&self) -> bool {
        self.recording && self.frames.len() >= self.max_frames
    }

    fn record(&mut self) {
        if self.frames.len() >= self.max_frames {
            return;
        }
        let grips = [0, 1].map(|h| match &self.cloth.hands[h] {
            Some(g) if !g.ids.is_empty() => g.ids.iter().map(|&i| i as i32).collect(),
            _ => vec![-1],
        });
        self.frames.push(SimFrame {
            verts: self.cloth.x.clone(),
            grips,
            hands: [self.cloth.hand_position(0), self.cloth.hand_position(1)],
        });
    }

    /// Simulates `secs` seconds (stops early once all frames are recorded).
    pub fn run(&mut self, secs: f32) {
        let n = (secs / self.cloth.params.dt).round().max(0.0) as usize;
        for _ in 0..n {
            if self.done() {
                return;
            }
            self.cloth.step();
            if self.recording {
                self.steps += 1;
                if self.steps.is_multiple_of(self.every) {
                    self.record();
                }
            }
        }
    }

    /// Runs until all frames are recorded (the cloth keeps settling).
    pub fn finish(&mut self) {
        while self.recording && !self.done() {
            self.run(self.cloth.params.dt * self.every as f32);
        }
    }

    /// Grasps with `hand` at world point `p`.
    pub fn grasp(&mut self, hand: usize, p: [f32; 3]) -> Vec<u32> {
        self.cloth.grasp(hand, p)
    }

    /// Moves the given hands to their targets together over `duration` with arc `lift`, then runs the motion.
    /// The motion is slowed down if needed so that no hand's peak speed exceeds [`MAX_HAND_SPEED`]: free
    /// particles are speed-clamped against tunnelling, so a faster gripper would drag the cloth into a line.
    pub fn move_hands(&mut self, targets: &[(usize, [f32; 3])], duration: f32, lift: f32) {
        let path = targets
            .iter()
            .filter_map(|&(h, to)| {
                self.cloth
                    .hand_position(h)
                    .map(|p| geom::dist(p, to) + 2.0 * lift.abs())
            })
            .fold(0.0f32, f32::max);
        // Minimum-jerk peak speed is 1.875 × path / duration.
        let duration = duration.max(1.875 * path / MAX_HAND_SPEED);
        for &(h, to) in targets {
            self.cloth.move_hand(h, to, duration, lift);
        }
        self.run(duration);
    }

    /// Releases both hands.
    pub fn release_all(&mut self) {
        self.cloth.release(0);
        self.cloth.release(1);
    }
}

/// A 2D similarity-free rigid pose mapping pattern `(u, v)` to world `(x, z)`, possibly mirrored (garment lying
/// back up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose2 {
    /// Rotation (or rotation∘mirror) matrix rows.
    pub m: [[f32; 2]; 2],
    /// Translation.
    pub t: [f32; 2],
}

impl Pose2 {
    /// Maps a pattern point to world `(x, z)`.
    pub fn apply(&self, p: [f32; 2]) -> [f32; 2] {
        [
            self.m[0][0] * p[0] + self.m[0][1] * p[1] + self.t[0],
            self.m[1][0] * p[0] + self.m[1][1] * p[1] + self.t[1],
        ]
    }
}

/// Least-squares rigid fit (2D Kabsch, rotation or mirrored rotation, whichever fits better) of the world
/// `(x, z)` of `x` to the pattern coordinates.
pub fn fit_pose(x: &[[f32; 3]], pattern: &[[f32; 2]]) -> Pose2 {
    let n = x.len() as f64;
    let mut cp = [0.0f64; 2];
    let mut cq = [0.0f64; 2];
    for (p, q) in pattern.iter().zip(x) {
        cp[0] += p[0] as f64 / n;
        cp[1] += p[1] as f64 / n;
        cq[0] += q[0] as f64 / n;
        cq[1] += q[2] as f64 / n;
    }
    let mut best: Option<(f64, Pose2)> = None;
    for mirror in [1.0f64, -1.0] {
        let (mut sd, mut sc) = (0.0, 0.0);
        for (p, q) in pattern.iter().zip(x) {
            let a = [mirror * (p[0] as f64 - cp[0]), p[1] as f64 - cp[1]];
            let b = [q[0] as f64 - cq[0], q[2] as f64 - cq[1]];
            sd += a[0] * b[0] + a[1] * b[1];
            sc += a[0] * b[1] - a[1] * b[0];
        }
        let th = sc.atan2(sd);
        let (c, s) = (th.cos(), th.sin());
        let m = [[c * mirror, -s], [s * mirror, c]];
        let t = [
            cq[0] - (m[0][0] * cp[0] + m[0][1] * cp[1]),
            cq[1] - (m[1][0] * cp[0] + m[1][1] * cp[1]),
        ];
        let pose = Pose2 {
            m: m.map(|r| r.map(|v| v as f32)),
            t: t.map(|v| v as f32),
        };
        let err: f64 = pattern
            .iter()
            .zip(x)
            .map(|(p, q)| {
                let w = pose.apply(*p);
                ((w[0] - q[0]).powi(2) + (w[1] - q[2]).powi(2)) as f64
            })
            .sum();
        if best.as_ref().is_none_or(|(e, _)| err < *e) {
            best = Some((err, pose));
        }
    }
    best.map(|(_, p)| p).unwrap_or(Pose2 {
        m: [[1.0, 0.0], [0.0, 1.0]],
        t: [0.0, 0.0],
    })
}

/// Area of the table covered by the cloth seen from above (m²), on a 1 cm grid.
pub fn covered_area(x: &[[f32; 3]], faces: &[[u32; 3]]) -> f32 {
    let cell = 0.01f32;
    let Some(bb) = geom::aabb(x) else { return 0.0 };
    let (nx, nz) = (
        ((bb[1][0] - bb[0][0]) / cell).ceil() as usize + 1,
        ((bb[1][2] - bb[0][2]) / cell).ceil() as usize + 1,
    );
    let mut occ = vec![false; nx * nz];
    for f in faces {
        let p = f.map(|i| {
            [
                (x[i as usize][0] - bb[0][0]) / cell,
                (x[i as usize][2] - bb[0][2]) / cell,
            ]
        });
        let area =
            (p[1][0] - p[0][0]) * (p[2][1] - p[0][1]) - (p[2][0] - p[0][0]) * (p[1][1] - p[0][1]);
        if area.abs() < 1e-9 {
            continue;
        }
        let (x0, x1) = (
            p.iter()
                .map(|q| q[0])
                .fold(f32::MAX, f32::min)
                .floor()
                .max(0.0) as usize,
            (p.iter().map(|q| q[0]).fold(f32::MIN, f32::max).ceil() as usize).min(nx - 1),
        );
        let (z0, z1) = (
            p.iter()
                .map(|q| q[1])
                .fold(f32::MAX, f32::min)
                .floor()
                .max(0.0) as usize,
            (p.iter().map(|q| q[1]).fold(f32::MIN, f32::max).ceil() as usize).min(nz - 1),
        );
        for iz in z0..=z1 {
            for ix in x0..=x1 {
                let c = [ix as f32 + 0.5, iz as f32 + 0.5];
                let e = |a: [f32; 2], b: [f32; 2]| {
                    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
                };
                let (e0, e1, e2) = (e(p[0], p[1]), e(p[1], p[2]), e(p[2], p[0]));
                if (e0 >= 0.0 && e1 >= 0.0 && e2 >= 0.0) || (e0 <= 0.0 && e1 <= 0.0 && e2 <= 0.0) {
                    occ[iz * nx + ix] = true;
                }
            }
        }
    }
    occ.iter().filter(|&&o| o).count() as f32 * cell * cell
}

/// Flat layout for folding: the canonical shape squashed onto the table (front up or back up, random yaw) with
/// light smooth wrinkles, a few centimetres above the table.
pub fn flat_layout(
    g: &Garment,
    thickness: f32,
    table_y: f32,
    rng: &mut ChaCha8Rng,
) -> Vec<[f32; 3]> {
    let zmax = g
        .canonical
        .iter()
        .map(|p| p[2].abs())
        .fold(1e-3f32, f32::max);
    // Layers 1.2 thickness apart at full depth, so self-collision starts out resolved.
    let squash = 0.6 * thickness / zmax;
    let flip = rng.random_bool(0.5);
    let yaw: f32 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
    let amp: f32 = rng.random_range(0.005..0.02);
    let (k1, k2): (f32, f32) = (rng.random_range(6.0..14.0), rng.random_range(6.0..14.0));
    let (ph1, ph2): (f32, f32) = (
        rng.random_range(0.0..std::f32::consts::TAU),
        rng.random_range(0.0..std::f32::consts::TAU),
    );
    let ymid = 0.5 * g.keypoints.length;
    let base = table_y + 0.5 * thickness + 0.6 * thickness + 0.03;
    let (c, s) = (yaw.cos(), yaw.sin());
    g.canonical
        .iter()
        .map(|p| {
            let (x, z, h) = if flip {
                (-p[0], -(p[1] - ymid), -p[2] * squash)
            } else {
                (p[0], -(p[1] - ymid), p[2] * squash)
            };
            let wr = amp * 0.5 * (1.0 + (k1 * x + ph1).sin() * (k2 * z + ph2).sin());
            [c * x + s * z, base + h + wr, -s * x + c * z]
        })
        .collect()
}

/// The canonical shape under a uniformly random rotation, its lowest point `height` above the table.
pub fn random_drop(g: &Garment, height: f32, table_y: f32, rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
    // Uniform random unit quaternion (Shoemake).
    let (u1, u2, u3): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
    let tau = std::f32::consts::TAU;
    let q = [
        (1.0 - u1).sqrt() * (tau * u2).sin(),
        (1.0 - u1).sqrt() * (tau * u2).cos(),
        u1.sqrt() * (tau * u3).sin(),
        u1.sqrt() * (tau * u3).cos(),
    ];
    let (x, y, z, w) = (q[0], q[1], q[2], q[3]);
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    let ymid = 0.5 * g.keypoints.length;
    let rot: Vec<[f32; 3]> = g
        .canonical
        .iter()
        .map(|p| {
            let p = [p[0], p[1] - ymid, p[2]];
            [geom::dot(r[0], p), geom::dot(r[1], p), geom::dot(r[2], p)]
        })
        .collect();
    let miny = rot.iter().map(|p| p[1]).fold(f32::MAX, f32::min);
    rot.into_iter()
        .map(|p| [p[0], p[1] - miny + table_y + height, p[2]])
        .collect()
}

/// Reflects pattern point `p` across the line through `a` with direction `d` (unit).
fn reflect(p: [f32; 2], a: [f32; 2], d: [f32; 2]) -> [f32; 2] {
    let r = [p[0] - a[0], p[1] - a[1]];
    let along = r[0] * d[0] + r[1] * d[1];
    let foot = [a[0] + along * d[0], a[1] + along * d[1]];
    [2.0 * foot[0] - p[0], 2.0 * foot[1] - p[1]]
}

/// One fold: grasp these pattern points (one per hand) and place them across the fold line.
struct Fold {
    grasp: Vec<(usize, [f32; 2])>,
    line_point: [f32; 2],
    line_dir: [f32; 2],
}

fn fold_plan(g: &Garment, rng: &mut ChaCha8Rng) -> Vec<Fold> {
    let kp = &g.keypoints;
    let bw = kp.body_half_width;
    let l = kp.length;
    let vertical = |u: f32| ([u, 0.0], [0.0, 1.0]);
    let horizontal = |v: f32| ([0.0, v], [1.0, 0.0]);
    let hem_up = |rng: &mut ChaCha8Rng, pts: [[f32; 2]; 2]| {
        let (a, d) = horizontal(l * rng.random_range(0.45..0.55));
        Fold {
            grasp: vec![(0, pts[0]), (1, pts[1])],
            line_point: a,
            line_dir: d,
        }
    };
    let mut plan = Vec::new();
    match g.category {
        Category::Shirt | Category::Top => {
            let sides_in = rng.random_bool(if g.category == Category::Shirt {
                0.7
            } else {
                0.6
            });
            if sides_in {
                let left_first = rng.random_bool(0.5);
                let order = if left_first { [0usize, 1] } else { [1, 0] };
                for side in order {
                    let f = rng.random_range(0.2..0.33);
                    let sign = if side == 0 { -1.0 } else { 1.0 };
                    let (a, d) = vertical(sign * bw * (1.0 - 2.0 * f));
                    // Two hands along that side: the cuff (or shoulder) and the hem corner.
                    let upper = kp.cuffs.map_or(kp.top[side], |c| c[side]);
                    let grasp = vec![(0, kp.hem[side]), (1, upper)];
                    plan.push(Fold {
                        grasp,
                        line_point: a,
                        line_dir: d,
                    });
                }
                plan.push(hem_up(rng, kp.hem));
            } else {
                // In half, left onto right, then the hem up on the remaining half.
                let (a, d) = vertical(0.0);
                plan.push(Fold {
                    grasp: vec![(0, kp.hem[0]), (1, kp.top[0])],
                    line_point: a,
                    line_dir: d,
                });
                plan.push(hem_up(rng, [[0.0, 0.0], kp.hem[1]]));
            }
        }
        Category::Pants | Category::Skirt => {
            let (a, d) = vertical(0.0);
            plan.push(Fold {
                grasp: vec![(0, kp.hem[0]), (1, kp.top[0])],
                line_point: a,
                line_dir: d,
            });
            // The remaining (right) half's hem: its outer corner and the point nearest the centre line.
            let inner = g
                .pattern
                .iter()
                .filter(|p| p[1] < 0.03 * l && p[0] >= 0.0)
                .map(|p| [p[0], 0.0])
                .fold(
                    [kp.hem[1][0], 0.0],
                    |acc, p| if p[0] < acc[0] { p } else { acc },
                );
            plan.push(hem_up(rng, [inner, kp.hem[1]]));
        }
    }
    plan
}

/// The folding script: settle the flat layout (unrecorded), then record while executing the fold plan in
/// `duration` seconds of recording; the rest of the recording lets the folded garment settle.
pub fn run_folding(s: &mut Session, rng: &mut ChaCha8Rng, duration: f32) {
    s.run(1.0);
    s.start_recording();
    fold(s, rng, duration);
}

/// The folding actions on the garment as it lies now (recorded): the category's fold plan, fitted to the current
/// layout, in `duration` seconds, then settling until the recording's frames are filled.
pub fn fold(s: &mut Session, rng: &mut ChaCha8Rng, duration: f32) {
    let table = s.cloth.params.table_y;
    let t = s.cloth.params.thickness;
    let pose = fit_pose(&s.cloth.x, &s.garment.pattern);
    let plan = fold_plan(s.garment, rng);
    let per = ((duration - 0.6) / plan.len() as f32).max(0.8);
    s.run(0.4);
    for (k, fold) in plan.iter().enumerate() {
        if s.done() {
            return;
        }
        let mut targets = Vec::new();
        let mut grasped = Vec::new();
        let mut max_dist = 0.0f32;
        // The fold line in world (x, z), from the layout pose fitted at the start.
        let a = pose.apply(fold.line_point);
        let d = [
            pose.m[0][0] * fold.line_dir[0] + pose.m[0][1] * fold.line_dir[1],
            pose.m[1][0] * fold.line_dir[0] + pose.m[1][1] * fold.line_dir[1],
        ];
        for &(hand, p) in &fold.grasp {
            // Small grasp offsets (±1.5 cm), as a person never grasps exactly the corner. The grasped vertex is
            // found by its pattern point, so a keypoint moved by an earlier fold is grasped where it now lies.
            let p = [
                p[0] + rng.random_range(-0.015..0.015),
                p[1] + rng.random_range(-0.015..0.015),
            ];
            let vi = vertex_near_pattern(s, p);
            let w = s.cloth.x[vi];
            s.grasp(hand, w);
            grasped.push((hand, p, w));
            let q = reflect([w[0], w[2]], a, d);
            let layers = (k + 2) as f32;
            let ty = table + layers * t + 0.01;
            max_dist = max_dist.max(((q[0] - w[0]).powi(2) + (q[1] - w[2]).powi(2)).sqrt());
            targets.push((hand, [q[0], ty, q[1]]));
        }
        s.folds.push(grasped);
        carry_and_release(s, rng, &targets, max_dist, per);
    }
    s.finish();
}

/// Undoes the folds [`fold`] left, last first, in about half of `duration`: each hand grasps the pattern point it
/// folded (now on top of the stack) and carries it back to where it was grasped. Lifting a garment folded over
/// itself by two corners tangles it in the cloth solver; unfolding is also what a person does.
fn unfold(s: &mut Session, rng: &mut ChaCha8Rng, duration: f32) {
    let folds = std::mem::take(&mut s.folds);
    if folds.is_empty() {
        return;
    }
    let table = s.cloth.params.table_y;
    let t = s.cloth.params.thickness;
    let per = (0.5 * duration / folds.len() as f32).max(0.8);
    for fold in folds.iter().rev() {
        if s.done() {
            return;
        }
        let mut targets = Vec::new();
        let mut max_dist = 0.0f32;
        for &(hand, p, w) in fold {
            let vi = vertex_near_pattern(s, p);
            let from = s.cloth.x[vi];
            s.grasp(hand, from);
            max_dist = max_dist.max(((from[0] - w[0]).powi(2) + (from[2] - w[2]).powi(2)).sqrt());
            targets.push((hand, [w[0], table + t + 0.01, w[2]]));
        }
        carry_and_release(s, rng, &targets, max_dist, per);
    }
}

/// One fold's (or unfold's) motion in `per` seconds: the held hands carry to `targets` along an arc lifted by half
/// the longest travel `max_dist` (5–25 cm, × U(0.8, 1.2)) in 70 % of the time, let go, and the cloth settles.
fn carry_and_release(
    s: &mut Session,
    rng: &mut ChaCha8Rng,
    targets: &[(usize, [f32; 3])],
    max_dist: f32,
    per: f32,
) {
    let lift = (0.5 * max_dist).clamp(0.05, 0.25) * rng.random_range(0.8..1.2);
    s.move_hands(targets, 0.7 * per, lift);
    s.release_all();
    s.run(0.3 * per);
}

/// The flattening script: drop, then crumple by lifting and lowering a random point twice (unrecorded), then
/// record a two-handed lift-and-lay and pick-and-place
/// corrections until the covered area reaches 90 % of the flat area or the recording ends.
pub fn run_flattening(s: &mut Session, rng: &mut ChaCha8Rng, duration: f32) {
    crumple(s, rng);
    s.start_recording();
    flatten(s, rng, duration);
}

/// The flattening script's unrecorded set-up: drop under reduced gravity, then lift a random top-layer point
/// until the garment hangs and lower it into a pile, twice.
pub fn crumple(s: &mut Session, rng: &mut ChaCha8Rng) {
    // Crumple (VR-Garment): fall under reduced gravity, lift a random top-layer vertex, release.
    s.cloth.params.gravity = -3.0;
    s.run(1.2);
    s.cloth.params.gravity = -9.81;
    pile(s, rng);
}

/// Lifts a random top-layer point until the garment hangs and lowers it onto the table along a small circle, so
/// the garment piles up under the hand, twice: the crumpling of [`crumple`], and, recorded, what a chained
/// flattening starts with when it follows another flattening.
pub fn pile(s: &mut Session, rng: &mut ChaCha8Rng) {
    let table = s.cloth.params.table_y;
    // Twice: grasp a random top-layer vertex, lift it until the garment hangs, then lower the hand onto the
    // table along a small circle, so the garment piles up under it, and release.
    for _ in 0..2 {
        let top = {
            let x = &s.cloth.x;
            let ymax = x.iter().map(|p| p[1]).fold(f32::MIN, f32::max);
            let cands: Vec<usize> = (0..x.len()).filter(|&i| x[i][1] > ymax - 0.03).collect();
            cands[rng.random_range(0..cands.len())]
        };
        let p = s.cloth.x[top];
        s.grasp(0, p);
        let high = table + s.garment.keypoints.length.max(0.3) + rng.random_range(0.05..0.2);
        let lift_to = [
            p[0] + rng.random_range(-0.1..0.1),
            high,
            p[2] + rng.random_range(-0.1..0.1),
        ];
        s.move_hands(&[(0, lift_to)], 1.0, 0.0);
        s.run(0.3);
        let r = rng.random_range(0.03..0.08);
        let phase: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        for k in 1..=6 {
            let a = phase + k as f32 * std::f32::consts::FRAC_PI_3;
            let y = high + (table + 0.04 - high) * k as f32 / 6.0;
            s.move_hands(
                &[(0, [lift_to[0] + r * a.cos(), y, lift_to[2] + r * a.sin()])],
                0.12,
                0.0,
            );
        }
        s.release_all();
        s.run(0.6);
    }
}

/// The flattening actions on the garment as it lies now (recorded): the folds of a preceding [`fold`] undone (chained
/// scripts), two-handed lift-and-lay while much of it is folded, pick-and-place corrections after, until it covers 90 % of its flat area or the recording's frames are
/// filled; then settling until they are.
pub fn flatten(s: &mut Session, rng: &mut ChaCha8Rng, duration: f32) {
    let scale = (duration / 8.0).clamp(0.6, 1.2);
    s.run(0.4 * scale);
    // After a fold (chained scripts), its folds are undone first; the lift-and-lay is then only for what is
    // still folded.
    let unfolded = !s.folds.is_empty();
    unfold(s, rng, duration);
    // Two-handed lift-and-lay, by the cuffs (shirts) or top corners and then the hem corners in turn, while much
    // is still folded
    // (coverage < 75 %); single-handed pick-and-place corrections once most of it is flat.
    let mut action = usize::from(unfolded);
    while !s.done() {
        let cov = covered_area(&s.cloth.x, &s.garment.faces) / s.garment.flat_area;
        if cov > 0.9 {
            break;
        }
        // Start only actions that end (garment released and settled) before the recording does.
        let left = s.remaining_time();
        if (action == 0 || cov < 0.75) && left >= LIFT_AND_LAY_S * scale {
            let kp = &s.garment.keypoints;
            // A shirt hung by its cuffs spreads into its T shape; by the shoulders its sleeves fold under
            // (measured coverage at the end, seeds 1–5: 0.68–0.98 by the cuffs, 0.33–0.98 by the shoulders).
            let pair = if action % 2 == 0 {
                kp.cuffs.unwrap_or(kp.top)
            } else {
                kp.hem
            };
            lift_and_lay(s, rng, scale, pair);
        } else if left >= PICK_AND_PLACE_S * scale {
            pick_and_place(s, rng, scale);
        } else {
            break;
        }
        action += 1;
    }
    s.finish();
}

/// Duration of [`lift_and_lay`] and [`pick_and_place`] at time scale 1 (s).
const LIFT_AND_LAY_S: f32 = 1.2 + 0.3 + 1.5 + 0.5;
const PICK_AND_PLACE_S: f32 = 0.9 + 0.4;

/// The vertex whose pattern point is nearest `p`, preferring the highest one among near ties (the visible layer).
fn vertex_near_pattern(s: &Session, p: [f32; 2]) -> usize {
    let pat = &s.garment.pattern;
    let d = |i: usize| (pat[i][0] - p[0]).powi(2) + (pat[i][1] - p[1]).powi(2);
    let best = (0..pat.len())
        .min_by(|&a, &b| d(a).total_cmp(&d(b)))
        .unwrap_or(0);
    let dmin = d(best).sqrt() + 0.02;
    (0..pat.len())
        .filter(|&i| d(i).sqrt() <= dmin)
        .max_by(|&a, &b| s.cloth.x[a][1].total_cmp(&s.cloth.x[b][1]).then(b.cmp(&a)))
        .unwrap_or(best)
}

/// Two hands grasp the pattern points `pair`, lift the garment until it hangs, and lay it down while moving
/// one garment length, so it drapes flat behind the hands.
fn lift_and_lay(s: &mut Session, rng: &mut ChaCha8Rng, scale: f32, pair: [[f32; 2]; 2]) {
    let table = s.cloth.params.table_y;
    let kp = s.garment.keypoints.clone();
    let ids = [
        vertex_near_pattern(s, pair[0]),
        vertex_near_pattern(s, pair[1]),
    ];
    let sep = ((pair[1][0] - pair[0][0]).powi(2) + (pair[1][1] - pair[0][1]).powi(2)).sqrt();
    let bb = geom::aabb(&s.cloth.x).unwrap_or([[0.0; 3]; 2]);
    let c = [0.5 * (bb[0][0] + bb[1][0]), 0.5 * (bb[0][2] + bb[1][2])];
    let ang: f32 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
    let mut d = [ang.cos(), ang.sin()];
    if let Some(h) = s.home {
        if d[0] * (h[0] - c[0]) + d[1] * (h[1] - c[1]) < 0.0 {
            d = [-d[0], -d[1]];
        }
    }
    let e = [-d[1], d[0]];
    for (hand, &i) in ids.iter().enumerate() {
        let p = s.cloth.x[i];
        s.grasp(hand, p);
    }
    let height = table + kp.length + rng.random_range(0.06..0.12);
    // The hands travel one garment length while lowering, so the hanging garment is laid out behind them.
    let half = 0.5 * kp.length;
    let at = |along: f32, side: f32, y: f32| {
        [
            c[0] + d[0] * along + e[0] * side,
            y,
            c[1] + d[1] * along + e[1] * side,
        ]
    };
    let up = [
        (0, at(-0.5 * half, -0.5 * sep, height)),
        (1, at(-0.5 * half, 0.5 * sep, height)),
    ];
    s.move_hands(&up, 1.2 * scale, 0.0);
    s.run(0.3 * scale);
    let down = [
        (0, at(half, -0.5 * sep, table + 0.03)),
        (1, at(half, 0.5 * sep, table + 0.03)),
    ];
    s.move_hands(&down, 1.5 * scale, 0.0);
    s.release_all();
    s.run(0.5 * scale);
}

fn pick_and_place(s: &mut Session, rng: &mut ChaCha8Rng, scale: f32) {
    let table = s.cloth.params.table_y;
    let x = s.cloth.x.clone();
    let pose = fit_pose(&x, &s.garment.pattern);
    // Top-layer vertices: highest in their 2 cm column.
    let cell = 0.02f32;
    let key = |p: &[f32; 3]| ((p[0] / cell).floor() as i64, (p[2] / cell).floor() as i64);
    let mut top: std::collections::BTreeMap<(i64, i64), usize> = Default::default();
    for (i, p) in x.iter().enumerate() {
        let e = top.entry(key(p)).or_insert(i);
        if x[*e][1] < p[1] {
            *e = i;
        }
    }
    let err = |i: usize| {
        let w = pose.apply(s.garment.pattern[i]);
        ((w[0] - x[i][0]).powi(2) + (w[1] - x[i][2]).powi(2)).sqrt()
    };
    let Some(&i) = top
        .values()
        .max_by(|&&a, &&b| err(a).total_cmp(&err(b)).then(b.cmp(&a)))
    else {
        s.run(0.5);
        return;
    };
    let target = pose.apply(s.garment.pattern[i]);
    s.grasp(0, x[i]);
    let lift = rng.random_range(0.1..0.2);
    s.move_hands(
        &[(0, [target[0], table + 0.03, target[1]])],
        0.9 * scale,
        lift,
    );
    s.release_all();
    s.run(0.4 * scale);
}
