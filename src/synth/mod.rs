//! A VR-Folding-like synthetic data generator: procedural garments ([`garment`]), XPBD cloth ([`cloth`]),
//! folding and flattening scripts ([`script`]), four depth cameras and a rasteriser ([`render`]) producing fused
//! partial point clouds with per-point NOCS, and PNG previews ([`preview`]).
//!
//! [`generate_video`] makes one video in memory; every random choice comes from a ChaCha8 stream seeded by
//! `(seed, video index)`, so videos can be generated in parallel in any order with identical results.
//!
//! Conventions: metres, Y up, the table plane at `y = 0`; NOCS in \[0,1\]³ with x left→right, y hem→collar,
//! z back→front, through one constant box per category ([`garment::canonical_box`]).

pub mod cloth;
pub mod garment;
pub mod output;
pub mod preview;
pub mod render;
pub mod script;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::data::{Category, Task};
use crate::geom;
use crate::{Error, Result};
use cloth::{Cloth, ClothParams};
use garment::{Garment, MeshOptions};
use render::{Camera, Intrinsics};
use script::{Session, SimFrame};

/// Camera rig and point-cloud options.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// Image width (px).
    pub width: usize,
    /// Image height (px).
    pub height: usize,
    /// Horizontal field of view (degrees), used when `intrinsics` is `None`.
    pub hfov_deg: f32,
    /// Explicit intrinsics `(fx, fy, cx, cy)` overriding `hfov_deg`.
    pub intrinsics: Option<[f32; 4]>,
    /// Distance range from the garment centre (m).
    pub distance: [f32; 2],
    /// Pitch range below the horizontal (degrees).
    pub pitch_deg: [f32; 2],
    /// Points kept per view (sampled with replacement when a view sees fewer pixels).
    pub points_per_view: usize,
    /// Standard deviation of Gaussian depth noise along the viewing ray (m); 0 = noise-free, as VR-Folding.
    pub depth_noise: f32,
    /// Whether table pixels around the garment become `cls = 1` points.
    pub table_points: bool,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 320,
            height: 240,
            hfov_deg: 60.0,
            intrinsics: None,
            distance: [1.4, 1.6],
            pitch_deg: [40.0, 70.0],
            points_per_view: 7500,
            depth_noise: 0.0,
            table_points: true,
        }
    }
}

impl CameraConfig {
    fn intr(&self) -> Intrinsics {
        match self.intrinsics {
            Some([fx, fy, cx, cy]) => Intrinsics {
                width: self.width,
                height: self.height,
                fx,
                fy,
                cx,
                cy,
            },
            None => Intrinsics::from_hfov(self.width, self.height, self.hfov_deg),
        }
    }
}

/// Everything that defines a generated data set.
#[derive(Debug, Clone)]
pub struct GenConfig {
    /// Garment category.
    pub category: Category,
    /// Folding or flattening.
    pub task: Task,
    /// Output frames per video.
    pub frames: usize,
    /// Output frames per second (VR-Folding's samples are ≈5 fps apart).
    pub fps: f32,
    /// Master seed.
    pub seed: u64,
    /// Template meshing options.
    pub mesh: MeshOptions,
    /// Cloth solver parameters (bending compliance is additionally randomised per video).
    pub cloth: ClothParams,
    /// Cameras.
    pub camera: CameraConfig,
}

impl GenConfig {
    /// Defaults for `category` and `task`: 40 frames at 5 fps, 320×240 cameras, 7500 points per view.
    pub fn new(category: Category, task: Task) -> Self {
        Self {
            category,
            task,
            frames: 40,
            fps: 5.0,
            seed: 0,
            mesh: MeshOptions::default(),
            cloth: ClothParams::default(),
            camera: CameraConfig::default(),
        }
    }

    fn validate(&self) -> Result<()> {
        if self.frames == 0 || self.frames > 100_000 {
            return Err(Error::invalid(format!(
                "frames must be in 1..=100000, got {}",
                self.frames
            )));
        }
        let steps = 1.0 / (self.fps * self.cloth.dt);
        if self.fps.is_nan()
            || self.fps <= 0.0
            || (steps - steps.round()).abs() > 1e-3
            || steps.round() < 1.0
        {
            return Err(Error::invalid(format!(
                "fps {} must divide the simulation rate {} Hz",
                self.fps,
                1.0 / self.cloth.dt
            )));
        }
        let c = &self.camera;
        if c.width == 0
            || c.height == 0
            || c.width > 8192
            || c.height > 8192
            || c.points_per_view == 0
        {
            return Err(Error::invalid(
                "camera size and points per view must be positive (≤ 8192 px)",
            ));
        }
        if c.depth_noise.is_nan() || c.depth_noise < 0.0 {
            return Err(Error::invalid("depth noise must be ≥ 0"));
        }
        Ok(())
    }
}

/// The fused partial point cloud of one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointCloud {
    /// World points.
    pub points: Vec<[f32; 3]>,
    /// Per-point NOCS (garment points); `[0, 0, 0]` for table points (cls = 1).
    pub nocs: Vec<[f32; 3]>,
    /// Colours: green-ish outside, orange-ish inside of the cloth, grey table.
    pub rgb: Vec<[u8; 3]>,
    /// 0 = garment, 1 = table.
    pub cls: Vec<u8>,
    /// Points per view.
    pub sizes: Vec<i64>,
    /// Which view each point comes from.
    pub view: Vec<u8>,
    /// Hit triangle per point (garment faces first; table triangles after them).
    pub tri: Vec<u32>,
    /// Barycentric weights of each point in its triangle.
    pub bary: Vec<[f32; 3]>,
}

/// One generated frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthFrame {
    /// Frame index in the video.
    pub index: usize,
    /// Simulation state and grips.
    pub sim: SimFrame,
    /// Fused point cloud of the four views.
    pub cloud: PointCloud,
}

/// Wall-clock cost of one video.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Timings {
    /// Simulated time, including the unrecorded set-up (s).
    pub simulated_s: f64,
    /// Wall time spent simulating (s).
    pub simulate_wall_s: f64,
    /// Wall time spent rendering the four views of every frame (s).
    pub render_wall_s: f64,
}

/// One generated video.
#[derive(Debug, Clone)]
pub struct SynthVideo {
    /// Where the time went.
    pub timings: Timings,
    /// Video index (the `video_id`).
    pub video: u32,
    /// Instance id of its garment.
    pub instance: u32,
    /// The garment.
    pub garment: Garment,
    /// The four cameras.
    pub cameras: Vec<Camera>,
    /// The video's cloth colour offset (added to the outside and inside colours before shading).
    pub colour_jitter: [f32; 3],
    /// Frames.
    pub frames: Vec<SynthFrame>,
}

/// The seeded random stream of video `video` under `seed`.
pub fn video_rng(seed: u64, video: u32) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(video as u64 + 1);
    rng
}

/// Generates video `video`: a new template garment instance (or `garment` when given), simulated through the
/// task's script, rendered by four cameras.
pub fn generate_video(
    cfg: &GenConfig,
    video: u32,
    garment: Option<&Garment>,
) -> Result<SynthVideo> {
    generate_with(cfg, video, garment, &[cfg.task])
}

fn generate_with(
    cfg: &GenConfig,
    video: u32,
    garment: Option<&Garment>,
    tasks: &[Task],
) -> Result<SynthVideo> {
    cfg.validate()?;
    let mut rng = video_rng(cfg.seed, video);
    let owned;
    let garment = match garment {
        Some(g) => {
            if g.category != cfg.category {
                return Err(Error::invalid(
                    "garment category differs from the configured category",
                ));
            }
            g
        }
        None => {
            owned = Garment::sample(cfg.category, &mut rng, cfg.mesh)?;
            &owned
        }
    };
    let t0 = std::time::Instant::now();
    let (frames, simulated_s) = simulate_timed(cfg, garment, &mut rng, tasks);
    let t1 = std::time::Instant::now();
    let mut v = render_framed(cfg, video, garment, frames, &mut rng, tasks.len() > 1)?;
    v.timings = Timings {
        simulated_s,
        simulate_wall_s: (t1 - t0).as_secs_f64(),
        render_wall_s: t1.elapsed().as_secs_f64(),
    };
    Ok(v)
}

/// Runs the task's script on `garment` and returns the recorded frames.
pub fn simulate(cfg: &GenConfig, garment: &Garment, rng: &mut ChaCha8Rng) -> Vec<SimFrame> {
    simulate_timed(cfg, garment, rng, &[cfg.task]).0
}

/// Generates one long video of chained scripts: `tasks[0]`'s set-up (a flat layout, or a drop and crumple), then
/// each task's actions on the garment as the previous one left it, `cfg.frames` recorded frames each (e.g.
/// fold, flatten, flatten, … for a soak test; a flattening after a folding first undoes its folds, one after a
/// flattening first piles the garment up again). `cfg.task` is not used. Refolding a garment that a flattening
/// left not quite flat tangles it in the cloth solver (measured: a ball of 12 cm after the third script), so a
/// soak folds once and then alternates piling and flattening. The garment is steered back towards where
/// it started whenever a lift-and-lay would carry it further away, so a long chain stays in the cameras' view.
pub fn generate_chained_video(
    cfg: &GenConfig,
    video: u32,
    garment: Option<&Garment>,
    tasks: &[Task],
) -> Result<SynthVideo> {
    if tasks.is_empty() || cfg.frames.saturating_mul(tasks.len()) > 100_000 {
        return Err(Error::invalid(format!(
            "a chained video needs 1 to 100000 frames in all, got {} tasks of {} frames",
            tasks.len(),
            cfg.frames
        )));
    }
    generate_with(cfg, video, garment, tasks)
}

fn simulate_timed(
    cfg: &GenConfig,
    garment: &Garment,
    rng: &mut ChaCha8Rng,
    tasks: &[Task],
) -> (Vec<SimFrame>, f64) {
    let mut params = cfg.cloth.clone();
    // Stiffness varies per video, standing in for VR-Garment's randomised `maxBending`.
    params.bend_compliance *= 10f32.powf(rng.random_range(-0.3..0.7));
    // Collision thickness ≈ 0.5–0.8 edge lengths: thinner lets particles slip between layers, thicker fights
    // the stretch constraints.
    let e = garment.edge_length.max(1e-3);
    params.thickness = params.thickness.clamp(0.5 * e, 0.8 * e);
    let first = tasks.first().copied().unwrap_or(cfg.task);
    let x0 = match first {
        Task::Folding => script::flat_layout(garment, params.thickness, params.table_y, rng),
        Task::Flattening => {
            let h = rng.random_range(0.3..0.5);
            script::random_drop(garment, h, params.table_y, rng)
        }
    };
    let cloth = Cloth::new(garment, x0, params);
    let every = (1.0 / (cfg.fps * cfg.cloth.dt)).round() as usize;
    let mut s = Session::new(cloth, garment, every, cfg.frames);
    let duration = cfg.frames as f32 / cfg.fps;
    match first {
        Task::Folding => s.run(1.0),
        Task::Flattening => script::crumple(&mut s, rng),
    }
    if tasks.len() > 1 {
        s.keep_near_start();
    }
    s.start_recording();
    for (k, task) in tasks.iter().enumerate() {
        if k > 0 {
            // A script cut short by its frame budget may end holding the garment: the person lets go.
            s.release_all();
            s.record_more(cfg.frames);
        }
        match task {
            Task::Folding => script::fold(&mut s, rng, duration),
            Task::Flattening => {
                // After a flattening the garment lies flat: pile it up again first (recorded).
                if k > 0 && tasks[k - 1] == Task::Flattening {
                    script::pile(&mut s, rng);
                }
                script::flatten(&mut s, rng, duration)
            }
        }
    }
    let simulated = s.cloth.time as f64;
    (s.frames, simulated)
}

/// The four cameras of a video: looking at `centre`, 90° apart in yaw from a random start.
pub fn camera_rig(cfg: &CameraConfig, centre: [f32; 3], rng: &mut ChaCha8Rng) -> Vec<Camera> {
    let intr = cfg.intr();
    let yaw0: f32 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
    (0..4)
        .map(|k| {
            let d = rng.random_range(cfg.distance[0]..=cfg.distance[1]);
            let pitch = rng
                .random_range(cfg.pitch_deg[0]..=cfg.pitch_deg[1])
                .to_radians();
            let yaw = yaw0 + k as f32 * std::f32::consts::FRAC_PI_2;
            let eye = [
                centre[0] + d * pitch.cos() * yaw.sin(),
                centre[1] + d * pitch.sin(),
                centre[2] + d * pitch.cos() * yaw.cos(),
            ];
            Camera::look_at(intr, eye, centre)
        })
        .collect()
}

/// Renders recorded frames into a video.
pub fn render_video(
    cfg: &GenConfig,
    video: u32,
    garment: &Garment,
    frames: Vec<SimFrame>,
    rng: &mut ChaCha8Rng,
) -> Result<SynthVideo> {
    render_framed(cfg, video, garment, frames, rng, false)
}

/// [`render_video`], with the cameras framed on every frame (`all_frames`, for long chained videos whose garment
/// moves about) or on the first and last.
fn render_framed(
    cfg: &GenConfig,
    video: u32,
    garment: &Garment,
    frames: Vec<SimFrame>,
    rng: &mut ChaCha8Rng,
    all_frames: bool,
) -> Result<SynthVideo> {
    let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
        return Err(Error::invalid("simulation recorded no frames"));
    };
    // Look at the centre of the AABB over the first and last frames (VR-Garment's replay does the same), or over
    // every frame.
    let framed: Vec<[f32; 3]> = if all_frames {
        frames
            .iter()
            .flat_map(|f| f.verts.iter().copied())
            .collect()
    } else {
        [&first.verts, &last.verts]
            .into_iter()
            .flatten()
            .copied()
            .collect()
    };
    let bb = geom::aabb(&framed).ok_or_else(|| Error::invalid("empty garment"))?;
    let centre = [0, 1, 2].map(|k| 0.5 * (bb[0][k] + bb[1][k]));
    let cameras = camera_rig(&cfg.camera, centre, rng);
    let jitter: [f32; 3] = [
        rng.random_range(-0.08..0.08),
        rng.random_range(-0.08..0.08),
        rng.random_range(-0.08..0.08),
    ];
    let mut out = Vec::with_capacity(frames.len());
    for (index, sim) in frames.into_iter().enumerate() {
        let cloud = render_cloud(
            &cfg.camera,
            &cameras,
            garment,
            &sim.verts,
            jitter,
            cfg.cloth.table_y,
            rng,
        )?;
        out.push(SynthFrame { index, sim, cloud });
    }
    Ok(SynthVideo {
        timings: Timings::default(),
        video,
        instance: video,
        garment: garment.clone(),
        cameras,
        colour_jitter: jitter,
        frames: out,
    })
}

/// Cloth colours (VR-Folding renders the outside green and the inside orange).
const OUTSIDE: [f32; 3] = [0.25, 0.65, 0.30];
const INSIDE: [f32; 3] = [0.90, 0.50, 0.15];
const TABLE: [f32; 3] = [0.55, 0.52, 0.48];

/// Renders the four views of the garment at `verts` and fuses them into one cloud.
pub fn render_cloud(
    cfg: &CameraConfig,
    cameras: &[Camera],
    garment: &Garment,
    verts: &[[f32; 3]],
    jitter: [f32; 3],
    table_y: f32,
    rng: &mut ChaCha8Rng,
) -> Result<PointCloud> {
    let nf = garment.faces.len() as u32;
    let geom::TriMesh {
        verts: all_verts,
        faces,
    } = scene(cfg, garment, verts, table_y)?;
    let noise = (cfg.depth_noise > 0.0)
        .then(|| Normal::new(0.0f32, cfg.depth_noise))
        .transpose()
        .map_err(|e| Error::invalid(format!("depth noise: {e}")))?;
    let mut pc = PointCloud::default();
    for (vi, cam) in cameras.iter().enumerate() {
        let g = render::rasterize(cam, &all_verts, &faces);
        let hits: Vec<usize> = (0..g.tri.len()).filter(|&k| g.tri[k] != u32::MAX).collect();
        let n = if hits.is_empty() {
            0
        } else {
            cfg.points_per_view
        };
        let picks: Vec<usize> = if hits.len() >= n {
            rand::seq::index::sample(rng, hits.len(), n).into_vec()
        } else {
            (0..n).map(|_| rng.random_range(0..hits.len())).collect()
        };
        for &h in &picks {
            let k = hits[h];
            let (t, b) = (g.tri[k], g.bary[k]);
            let f = faces[t as usize];
            let [pa, pb, pc_] = f.map(|i| all_verts[i as usize]);
            let mut p = geom::blend(b, pa, pb, pc_);
            if let Some(nd) = &noise {
                // Displace along the viewing ray; labels stay those of the noise-free hit.
                let ray = geom::sub(p, cam.eye);
                let l = geom::norm(ray);
                p = geom::add(p, geom::scale(ray, nd.sample(rng) / l));
            }
            let (rgb, cls, nocs) = shade(garment, &all_verts, f, t < nf, b, p, cam.eye, jitter);
            pc.points.push(p);
            pc.nocs.push(nocs);
            pc.rgb.push(rgb);
            pc.cls.push(cls);
            pc.view.push(vi as u8);
            pc.tri.push(t);
            pc.bary.push(b);
        }
        pc.sizes.push(picks.len() as i64);
    }
    Ok(pc)
}

/// What the cameras see at one instant: the garment at `verts` and, with `table_points`, a table patch under its
/// bounding box padded 3 cm (the table seen around the cloth, small enough that most points stay on the
/// garment). The garment's faces come first.
fn scene(
    cfg: &CameraConfig,
    garment: &Garment,
    verts: &[[f32; 3]],
    table_y: f32,
) -> Result<geom::TriMesh> {
    let mut all_verts = verts.to_vec();
    let mut faces = garment.faces.clone();
    if cfg.table_points {
        let bb = geom::aabb(verts).ok_or_else(|| Error::invalid("empty garment"))?;
        let (x0, x1, z0, z1) = (
            bb[0][0] - 0.03,
            bb[1][0] + 0.03,
            bb[0][2] - 0.03,
            bb[1][2] + 0.03,
        );
        let b = all_verts.len() as u32;
        all_verts.extend_from_slice(&[
            [x0, table_y, z0],
            [x1, table_y, z0],
            [x1, table_y, z1],
            [x0, table_y, z1],
        ]);
        faces.push([b, b + 2, b + 1]);
        faces.push([b, b + 3, b + 2]);
    }
    Ok(geom::TriMesh {
        verts: all_verts,
        faces,
    })
}

/// Colour, class and NOCS of a hit at `p` (barycentric `bary` in face `f`) seen from `eye`: the cloth's outside or
/// inside colour (by the face's orientation to the ray) plus the video's jitter, or the table's, Lambert-like shaded.
#[allow(clippy::too_many_arguments)]
fn shade(
    garment: &Garment,
    verts: &[[f32; 3]],
    f: [u32; 3],
    on_garment: bool,
    bary: [f32; 3],
    p: [f32; 3],
    eye: [f32; 3],
    jitter: [f32; 3],
) -> ([u8; 3], u8, [f32; 3]) {
    let [a, b, c] = f.map(|i| verts[i as usize]);
    let nrm = geom::cross(geom::sub(b, a), geom::sub(c, a));
    let view = geom::sub(p, eye);
    let cos = geom::dot(nrm, view) / (geom::norm(nrm) * geom::norm(view)).max(1e-12);
    let shade = 0.35 + 0.65 * cos.abs();
    let (base, cls, nocs) = if on_garment {
        let [na, nb, nc] = f.map(|i| garment.nocs[i as usize]);
        let col = if cos < 0.0 { OUTSIDE } else { INSIDE };
        (
            [0, 1, 2].map(|c| (col[c] + jitter[c]).clamp(0.0, 1.0)),
            0u8,
            geom::blend(bary, na, nb, nc),
        )
    } else {
        (TABLE, 1u8, [0.0; 3])
    };
    let rgb = base.map(|c| (c * shade * 255.0).round().clamp(0.0, 255.0) as u8);
    (rgb, cls, nocs)
}

/// Every pixel of one camera's view of the garment at `verts`: camera-space depth (0 where nothing is hit), colour,
/// class (0 garment, 1 table, 255 nothing) and NOCS (garment pixels; 0 elsewhere), row-major. What a depth
/// camera with a colour sensor and a garment mask records; the generator's clouds are random picks of these
/// pixels (without depth noise).
pub fn render_view(
    cfg: &GenConfig,
    cam: &Camera,
    garment: &Garment,
    verts: &[[f32; 3]],
    jitter: [f32; 3],
) -> Result<ViewImage> {
    let nf = garment.faces.len() as u32;
    let geom::TriMesh {
        verts: all_verts,
        faces,
    } = scene(&cfg.camera, garment, verts, cfg.cloth.table_y)?;
    let g = render::rasterize(cam, &all_verts, &faces);
    let n = g.width * g.height;
    let mut img = ViewImage {
        width: g.width,
        height: g.height,
        depth: vec![0.0; n],
        rgb: vec![[0; 3]; n],
        cls: vec![255; n],
        nocs: vec![[0.0; 3]; n],
    };
    for k in 0..n {
        let t = g.tri[k];
        if t == u32::MAX {
            continue;
        }
        let f = faces[t as usize];
        let [pa, pb, pc] = f.map(|i| all_verts[i as usize]);
        let p = geom::blend(g.bary[k], pa, pb, pc);
        let (rgb, cls, nocs) = shade(
            garment,
            &all_verts,
            f,
            t < nf,
            g.bary[k],
            p,
            cam.eye,
            jitter,
        );
        img.depth[k] = g.depth[k];
        img.rgb[k] = rgb;
        img.cls[k] = cls;
        img.nocs[k] = nocs;
    }
    Ok(img)
}

/// One camera's full images of a frame ([`render_view`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ViewImage {
    /// Width (px).
    pub width: usize,
    /// Height (px).
    pub height: usize,
    /// Camera-space depth (m); 0 where nothing is hit.
    pub depth: Vec<f32>,
    /// Colour.
    pub rgb: Vec<[u8; 3]>,
    /// 0 garment, 1 table, 255 nothing.
    pub cls: Vec<u8>,
    /// NOCS of garment pixels; 0 elsewhere.
    pub nocs: Vec<[f32; 3]>,
}
