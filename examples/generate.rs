//! Generates a VR-Folding-like synthetic data set.
//!
//! ```text
//! cargo run --release --example generate -- --category shirt --task folding --videos 4 --frames 40 \
//!     --seed 0 --out data/shirt-folding.zarr [--garment-mesh FILE.obj --up y] [--preview DIR] [--depth-png DIR]
//! ```
//! Videos are simulated in parallel (rayon); frames are written from one thread.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

mod common;

use anyhow::{Context, Result};
use clap::Parser;
use common::{CategoryArg, TaskArg};
use gaptdar::data::{Category, Task};
use gaptdar::geom::repair::RepairOptions;
use gaptdar::synth::{self, garment::Garment, GenConfig};
use rayon::prelude::*;

#[derive(Parser, Debug)]
#[command(
    about = "Generate VR-Folding-like synthetic garment videos",
    allow_negative_numbers = true
)]
struct Args {
    /// Garment category (dataset names Tshirt, Trousers, … also accepted).
    #[arg(long, ignore_case = true)]
    category: CategoryArg,
    /// Manipulation task.
    #[arg(long, default_value = "folding", ignore_case = true)]
    task: TaskArg,
    /// Number of videos.
    #[arg(long, default_value_t = 4)]
    videos: u32,
    /// Frames per video.
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// Output frames per second.
    #[arg(long, default_value_t = 5.0)]
    fps: f32,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output dataset folder; the category root `<out>/<Tshirt|Trousers|Top|Skirt>` is created inside it, as in
    /// `vr_folding_dataset.zarr/Tshirt` (an `--out` already ending in that name is used as the root itself).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Use this rest-pose mesh (metres, .obj or .ply) instead of procedural templates.
    #[arg(long)]
    garment_mesh: Option<PathBuf>,
    /// Up axis of --garment-mesh: y or z.
    #[arg(long, default_value = "y")]
    up: char,
    /// Scale applied to --garment-mesh before import (0.01 for centimetres, 0.001 for millimetres).
    #[arg(long, default_value_t = 1.0)]
    scale: f32,
    /// Write PNG contact sheets of each video here.
    #[arg(long)]
    preview: Option<PathBuf>,
    /// Also write each video as a depth folder (`<DIR>/<video id>/`: 16-bit depth, colour and mask PNGs per frame
    /// and camera, first-frame NOCS, cameras.json), the input of `examples/stream.rs`.
    #[arg(long)]
    depth_png: Option<PathBuf>,
    /// Camera image width and height.
    #[arg(long, default_value_t = 320)]
    width: usize,
    #[arg(long, default_value_t = 240)]
    height: usize,
    /// Horizontal field of view (degrees).
    #[arg(long, default_value_t = 60.0)]
    hfov: f32,
    /// Explicit intrinsics fx,fy,cx,cy (overrides --hfov).
    #[arg(long, value_delimiter = ',', num_args = 4)]
    intrinsics: Option<Vec<f32>>,
    /// Points per view (VR-Folding: 7500).
    #[arg(long, default_value_t = 7500)]
    points_per_view: usize,
    /// Gaussian depth noise σ in metres (0 = off, as VR-Folding).
    #[arg(long, default_value_t = 0.0)]
    depth_noise: f32,
    /// Template target vertex count.
    #[arg(long, default_value_t = 2200)]
    vertices: usize,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

/// The most points per view and worker threads the generator takes (a mistyped value would allocate without bound
/// or oversubscribe the cores).
const MAX_POINTS_PER_VIEW: usize = 1_000_000;
const MAX_THREADS: usize = 256;

/// Every argument checked before any garment is built or file written.
fn validate(args: &Args) -> Result<()> {
    anyhow::ensure!(args.videos > 0, "--videos must be at least 1");
    anyhow::ensure!(args.frames >= 2, "--frames must be at least 2");
    anyhow::ensure!(
        args.fps.is_finite() && args.fps > 0.0 && args.fps <= 1000.0,
        "--fps must be in (0, 1000], got {}",
        args.fps
    );
    anyhow::ensure!(
        args.width >= 8 && args.height >= 8 && args.width <= 8192 && args.height <= 8192,
        "--width and --height must be 8 to 8192 pixels, got {}×{}",
        args.width,
        args.height
    );
    anyhow::ensure!(
        args.hfov > 1.0 && args.hfov < 179.0,
        "--hfov must be between 1 and 179 degrees, got {}",
        args.hfov
    );
    if let Some(k) = &args.intrinsics {
        anyhow::ensure!(
            k.len() == 4 && k[0] > 0.0 && k[1] > 0.0 && k.iter().all(|x| x.is_finite()),
            "--intrinsics fx,fy,cx,cy needs positive finite focal lengths, got {k:?}"
        );
    }
    anyhow::ensure!(
        (1..=MAX_POINTS_PER_VIEW).contains(&args.points_per_view),
        "--points-per-view must be 1 to {MAX_POINTS_PER_VIEW}, got {}",
        args.points_per_view
    );
    anyhow::ensure!(
        args.depth_noise.is_finite() && args.depth_noise >= 0.0,
        "--depth-noise must be finite and ≥ 0, got {}",
        args.depth_noise
    );
    anyhow::ensure!(
        args.threads <= MAX_THREADS,
        "--threads must be at most {MAX_THREADS} (0 = all cores), got {}",
        args.threads
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let (category, task): (Category, Task) = (args.category.0, args.task.0);
    validate(&args)?;
    if args.threads > 0 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(args.threads)
            .build_global()?;
    }
    let mut cfg = GenConfig::new(category, task);
    cfg.frames = args.frames;
    cfg.fps = args.fps;
    cfg.seed = args.seed;
    cfg.mesh.target_vertices = args.vertices;
    cfg.camera.width = args.width;
    cfg.camera.height = args.height;
    cfg.camera.hfov_deg = args.hfov;
    cfg.camera.intrinsics = args.intrinsics.as_ref().map(|v| [v[0], v[1], v[2], v[3]]);
    cfg.camera.points_per_view = args.points_per_view;
    cfg.camera.depth_noise = args.depth_noise;
    anyhow::ensure!(
        args.scale.is_finite() && args.scale > 0.0,
        "--scale must be a finite number > 0, got {}",
        args.scale
    );
    let (custom, repair_note) = match &args.garment_mesh {
        Some(p) => {
            let mut mesh = gaptdar::geom::load_mesh(p)?;
            mesh.verts
                .iter_mut()
                .for_each(|v| *v = v.map(|c| c * args.scale));
            let (g, report) =
                Garment::from_mesh_with(&mesh, category, args.up, &RepairOptions::default())
                    .with_context(|| format!("{}", p.display()))?;
            eprintln!("{}: {report}", p.display());
            (Some(g), Some(report))
        }
        None => (None, None),
    };
    if let Some(dir) = &args.preview {
        std::fs::create_dir_all(dir)?;
    }
    // Written into a hidden sibling and renamed at the end: a failed run leaves no half folder.
    let depth_out = match &args.depth_png {
        Some(dir) => Some(gaptdar::output::OutDir::create(dir, true)?),
        None => None,
    };
    let bar = common::progress(
        args.videos as u64 * args.frames as u64,
        "frames",
        format!("generate {category} {task}"),
    )?;
    let start = Instant::now();
    let done = AtomicUsize::new(0);
    let mut writer = match &args.out {
        Some(out) => {
            let root = if out
                .file_name()
                .is_some_and(|n| n == category.dataset_name())
            {
                out.clone()
            } else {
                out.join(category.dataset_name())
            };
            println!("writing {}", root.display());
            let mut w = synth::output::open_writer(&root, category)?;
            // Provenance, read back by `Dataset::root_attrs` (the train example copies it into model cards).
            let mut attrs = serde_json::Map::new();
            attrs.insert("generator".into(), "gaptdar-synth".into());
            attrs.insert("gaptdar_version".into(), env!("CARGO_PKG_VERSION").into());
            attrs.insert(
                "command".into(),
                std::env::args().collect::<Vec<_>>().join(" ").into(),
            );
            attrs.insert("category".into(), category.slug().into());
            attrs.insert("task".into(), task.to_string().into());
            attrs.insert("seed".into(), args.seed.into());
            attrs.insert("videos".into(), args.videos.into());
            attrs.insert("frames".into(), args.frames.into());
            if let Some(r) = &repair_note {
                attrs.insert("garment_mesh_repair".into(), r.to_string().into());
                attrs.insert(
                    "garment_mesh_repair_counts".into(),
                    serde_json::to_value(r)?,
                );
            }
            w.set_root_attrs(&attrs)?;
            Some(w)
        }
        None => None,
    };
    // Generate in parallel in chunks of the pool size (bounded memory), write each chunk in video order.
    let chunk = rayon::current_num_threads().max(1) as u32;
    let mut sim_frames = 0usize;
    let mut total = synth::Timings::default();
    let mut verts = 0usize;
    for c0 in (0..args.videos).step_by(chunk as usize) {
        let ids: Vec<u32> = (c0..(c0 + chunk).min(args.videos)).collect();
        let videos: Vec<_> = ids
            .par_iter()
            .map(|&v| {
                let r = synth::generate_video(&cfg, v, custom.as_ref());
                done.fetch_add(1, Ordering::Relaxed);
                bar.inc(args.frames as u64);
                r
            })
            .collect::<std::result::Result<_, _>>()?;
        for video in &videos {
            sim_frames += video.frames.len();
            total.simulated_s += video.timings.simulated_s;
            total.simulate_wall_s += video.timings.simulate_wall_s;
            total.render_wall_s += video.timings.render_wall_s;
            verts += video.garment.num_verts();
            if let Some(dir) = &args.preview {
                let path = dir.join(format!(
                    "{}_{}_{:06}.png",
                    category.dataset_name(),
                    format!("{task:?}").to_lowercase(),
                    video.video
                ));
                synth::preview::contact_sheet(video, &path, 5)?;
            }
            if let Some(w) = writer.as_mut() {
                synth::output::write_video(w, video)?;
            }
            if let Some(d) = &depth_out {
                let dir = d.path().join(format!("{:06}", video.video));
                synth::output::write_depth_folder(&dir, &cfg, video)?;
            }
        }
    }
    if let Some(w) = writer {
        w.finish()?;
    }
    if let Some(d) = depth_out {
        let target = d.target().to_path_buf();
        d.commit()?;
        println!(
            "wrote depth folders to {}/<video id>/ (track one: cargo run --release --example stream -- --dir {}/000000)",
            target.display(),
            target.display()
        );
    }
    bar.finish();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{} videos, {} frames in {:.1} s ({:.2} frames/s, {} threads)",
        args.videos,
        sim_frames,
        secs,
        sim_frames as f64 / secs,
        rayon::current_num_threads()
    );
    println!(
        "per core: {:.2} simulated s per wall s ({:.0} vertices mean), {:.1} frames rendered per s (4 views, {}×{}), \
         {:.2} s per video",
        total.simulated_s / total.simulate_wall_s,
        verts as f64 / args.videos.max(1) as f64,
        sim_frames as f64 / total.render_wall_s,
        args.width,
        args.height,
        (total.simulate_wall_s + total.render_wall_s) / args.videos.max(1) as f64
    );
    Ok(())
}
