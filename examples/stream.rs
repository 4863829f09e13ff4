//! Tracks a garment from a folder of depth images, frame by frame, as from a live RGB-D rig: each frame's depth,
//! colour and mask images are back-projected into one cloud (`data::depth_folder`), sampled as the models expect,
//! and fed to a `TrackingSession`; the first frame starts it with its NOCS images and the canonical mesh's surface
//! samples as the mesh queries. Writes the predicted complete garment per frame (`pred_NNNN.ply`, coloured by
//! NOCS) and `stream.json` (per-frame timings).
//!
//! ```text
//! cargo run --release --example generate -- --category shirt --videos 1 --frames 20 --seed 1000 --depth-png out/depth
//! cargo run --release --example stream -- --dir out/depth/000000
//! ```

mod common;

use anyhow::{Context, Result};
use clap::Parser;
use common::ModelArg;
use gaptdar::data::depth_folder::DepthFolder;
use gaptdar::data::sample::{sample_points, SurfaceSamples};
use gaptdar::data::Category;
use gaptdar::models::load_tracker_with;
use gaptdar::track::TrackingSession;
use gaptdar::viz;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
#[command(
    about = "Track a garment from a folder of depth images, frame by frame",
    allow_negative_numbers = true
)]
struct Args {
    /// The depth folder (cameras.json, depth/, color/, mask/, nocs/, canonical_nocs.ply).
    #[arg(long)]
    dir: PathBuf,
    /// Model (nn-propagation: the non-learned baseline, no checkpoint).
    #[arg(long, default_value = "garmenttracking")]
    model: ModelArg,
    /// Checkpoint name or folder (default: <model>-<the folder's category>).
    #[arg(long)]
    checkpoint: Option<String>,
    /// Seed of the per-frame point sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value = "out/stream")]
    out: PathBuf,
    /// Run on the CPU even when built with CUDA.
    #[arg(long)]
    cpu: bool,
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let folder = DepthFolder::open(&args.dir)?;
    let meta = folder.meta().clone();
    let category: Category = meta
        .category
        .parse()
        .with_context(|| format!("{}: cameras.json", args.dir.display()))?;
    anyhow::ensure!(
        folder.len() >= 2,
        "{}: {} frame(s); tracking needs at least 2",
        args.dir.display(),
        folder.len()
    );
    let dev = common::device(args.cpu)?;
    let name = common::checkpoint_name(args.model.0, args.checkpoint.as_deref(), category)?;
    let mut model = load_tracker_with(&name, &dev, &serde_json::Value::Null)
        .with_context(|| format!("loading {name}"))?;
    eprintln!("model: {} ({name})", model.name());
    let opts = common::track_options(model.as_ref(), 0, 1.0, false, args.seed);
    let out = common::OutDir::create(&args.out, true)?;

    // The first frame: its points and NOCS (the folder's NOCS images), and the mesh queries.
    let first = folder.read_frame(0)?;
    let nocs = first.nocs.as_ref().with_context(|| {
        format!(
            "{}: the first frame has no NOCS images (nocs/frame_0000_cam*.png); the tracker needs the first frame's NOCS",
            args.dir.display()
        )
    })?;
    let pick = sample_points(
        &first.points,
        opts.num_presample,
        opts.voxel_size,
        opts.num_points,
        args.seed,
    )
    .context("frame 0")?;
    let canonical = gaptdar::geom::load_mesh(&folder.canonical_mesh_path())?;
    let queries = SurfaceSamples::new(
        &canonical.verts,
        &canonical.faces,
        opts.num_mesh_queries,
        args.seed,
    )?
    .eval(&canonical.verts);
    let colours: Vec<[u8; 3]> = queries.iter().map(|&n| viz::nocs_color(n)).collect();
    let mut session = TrackingSession::start(
        model.as_mut(),
        pick.iter().map(|&i| first.points[i]).collect(),
        pick.iter().map(|&i| first.rgb[i]).collect(),
        pick.iter().map(|&i| nocs[i]).collect(),
        queries,
    )?;

    println!(
        "{:>6} {:>9} {:>10} {:>9}",
        "frame", "points", "step ms", "total ms"
    );
    let mut steps = Vec::new();
    let t_all = Instant::now();
    for i in 1..folder.len() {
        let t0 = Instant::now();
        let frame = folder.read_frame(i)?;
        let pick = sample_points(
            &frame.points,
            opts.num_presample,
            opts.voxel_size,
            opts.num_points,
            args.seed.wrapping_add(i as u64),
        )
        .with_context(|| format!("frame {i}: no garment pixels in the mask?"))?;
        let step = session.update(
            pick.iter().map(|&j| frame.points[j]).collect(),
            pick.iter().map(|&j| frame.rgb[j]).collect(),
        )?;
        viz::write_ply_points(
            &out.path().join(format!("pred_{i:04}.ply")),
            &step.prediction.mesh_points,
            &colours,
        )?;
        let total = t0.elapsed().as_secs_f64();
        println!(
            "{i:>6} {:>9} {:>10.1} {:>9.1}",
            frame.points.len(),
            1e3 * step.seconds,
            1e3 * total
        );
        steps.push(serde_json::json!({
            "frame": i,
            "pixels": frame.points.len(),
            "step_s": step.seconds,
            "total_s": total,
        }));
    }
    let wall = t_all.elapsed().as_secs_f64();
    let n = steps.len();
    let json = serde_json::json!({
        "model": session.tracker().name(),
        "checkpoint": name,
        "dir": args.dir,
        "frames": n,
        "frames_per_s": n as f64 / wall,
        "steps": steps,
    });
    std::fs::write(
        out.path().join("stream.json"),
        serde_json::to_string_pretty(&json)? + "\n",
    )?;
    out.commit()?;
    println!(
        "tracked {n} frames in {wall:.1} s ({:.1} frames/s, reading and back-projection included); wrote {}/{{pred_*.ply, stream.json}}",
        n as f64 / wall,
        args.out.display()
    );
    Ok(())
}
