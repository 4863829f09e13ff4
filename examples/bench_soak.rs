//! Soak benchmark: one long generated video — a folding script, then flattening scripts (unfold, then pile up and
//! flatten again), chained on one garment, 1000 frames by default — tracked by every model. Prints, per model and per window of frames, the errors, the tracker's
//! frames per second and the resident memory, then a summary (non-finite frames, error drift, memory growth,
//! peak RSS). `--json` writes the same numbers.
//!
//! ```text
//! cargo run --release --example bench_soak -- --soak
//! cargo run --release --example bench_soak -- --soak --tasks 4 --models nn-propagation --json out/soak.json
//! ```
//!
//! The video is generated into `<out>/data` and reused by later runs with the same settings (`soak.json` beside
//! it records them); generating 1000 frames takes a few minutes on 2 cores.

mod common;

use anyhow::{Context, Result};
use clap::Parser;
use common::CategoryArg;
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::models::load_tracker_with;
use gaptdar::track::track_video_each;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser)]
#[command(
    about = "Track one long chained folding/flattening video with every model",
    allow_negative_numbers = true
)]
struct Args {
    /// Run the soak (without it, the settings are printed and nothing runs: a soak takes tens of minutes).
    #[arg(long)]
    soak: bool,
    /// Garment category.
    #[arg(long, default_value = "shirt", ignore_case = true)]
    category: CategoryArg,
    /// Chained scripts: one folding, then flattenings (each piling the garment up first).
    #[arg(long, default_value_t = 10)]
    tasks: usize,
    /// Frames recorded per script.
    #[arg(long, default_value_t = 100)]
    frames_per_task: usize,
    #[arg(long, default_value_t = 4000)]
    seed: u64,
    /// Checkpoints (or model names) to track with, comma-separated; default: the category's three bundled
    /// checkpoints and nn-propagation.
    #[arg(long, value_delimiter = ',')]
    models: Option<Vec<String>>,
    /// Frames per row of the table.
    #[arg(long, default_value_t = 100)]
    window: usize,
    /// Run GarmentNets' surface reconstruction every frame (≈ 0.1 s a frame on 2 cores at `tiny()`).
    #[arg(long)]
    surface: bool,
    /// Where the generated video is kept.
    #[arg(long, default_value = "out/soak")]
    out: PathBuf,
    /// Also write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Run on the CPU even when built with CUDA.
    #[arg(long)]
    cpu: bool,
}

/// One window of consecutive tracked frames.
#[derive(serde::Serialize)]
struct Window {
    first_frame: usize,
    frames: usize,
    d_corr_cm: f64,
    d_chamf_cm: f64,
    d_nocs_cm: f64,
    fps: f64,
    rss_mib: f64,
}

/// One model's soak.
#[derive(serde::Serialize)]
struct ModelSoak {
    checkpoint: String,
    model: String,
    frames: usize,
    non_finite_frames: usize,
    rss_before_mib: f64,
    rss_end_mib: f64,
    rss_max_mib: f64,
    peak_rss_process_mib: f64,
    wall_s: f64,
    windows: Vec<Window>,
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let category = args.category.0;
    anyhow::ensure!(
        (1..=1000).contains(&args.tasks),
        "--tasks {}: 1 to 1000",
        args.tasks
    );
    anyhow::ensure!(
        (2..=10_000).contains(&args.frames_per_task),
        "--frames-per-task {}: 2 to 10000",
        args.frames_per_task
    );
    anyhow::ensure!(args.window >= 1, "--window must be at least 1");
    let models = args.models.clone().unwrap_or_else(|| {
        ["gaptdar", "garmenttracking", "garmentnets"]
            .iter()
            .map(|m| format!("{m}-{}", category.slug()))
            .chain(["nn-propagation".to_string()])
            .collect()
    });
    anyhow::ensure!(
        !models.is_empty() && models.iter().all(|m| !m.is_empty()),
        "--models names no model"
    );
    let total = args.tasks * args.frames_per_task;
    println!(
        "soak: {total} frames ({} scripts of {} frames: a folding, then flattenings), {category}, seed {}; models: {}",
        args.tasks,
        args.frames_per_task,
        args.seed,
        models.join(", ")
    );
    if !args.soak {
        println!("pass --soak to run it (tens of minutes with every model)");
        return Ok(());
    }
    let dev = common::device(args.cpu)?;
    // Load every model first, so a bad name fails before minutes of generation.
    let mut trackers = Vec::new();
    for name in &models {
        let t = load_tracker_with(name, &dev, &serde_json::Value::Null)
            .with_context(|| format!("loading {name}"))?;
        trackers.push((name.clone(), t));
    }
    let ds = soak_dataset(&args, category, total)?;
    let video = ds
        .videos()
        .first()
        .context("the soak root holds no video")?;

    let mut results = Vec::new();
    for (name, mut model) in trackers {
        model.set_surface_extraction(args.surface);
        let mut opts = common::track_options(model.as_ref(), 0, 1.0, false, args.seed);
        // Every frame, not only those inside grip intervals: the soak is about the long run.
        opts.grip_intervals_only = false;
        let rss_before = rss_mib();
        let mut seconds = Vec::with_capacity(total);
        let mut rss = Vec::with_capacity(total);
        let t0 = Instant::now();
        let run = track_video_each(&ds, video, model.as_mut(), &opts, |frame, _| {
            seconds.push(frame.seconds);
            rss.push(rss_mib());
            false
        })?;
        let wall_s = t0.elapsed().as_secs_f64();
        let records = &run.records;
        let finite = |r: &gaptdar::metrics::FrameRecord| {
            r.d_corr.is_finite() && r.d_chamf.is_finite() && r.d_nocs.is_finite()
        };
        let windows = (0..records.len())
            .step_by(args.window)
            .map(|a| {
                let b = (a + args.window).min(records.len());
                let ok: Vec<_> = records[a..b].iter().filter(|r| finite(r)).collect();
                let mean = |f: fn(&gaptdar::metrics::FrameRecord) -> f64| {
                    100.0 * ok.iter().map(|r| f(r)).sum::<f64>() / ok.len().max(1) as f64
                };
                Window {
                    first_frame: a,
                    frames: b - a,
                    d_corr_cm: mean(|r| r.d_corr),
                    d_chamf_cm: mean(|r| r.d_chamf),
                    d_nocs_cm: mean(|r| r.d_nocs),
                    fps: (b - a) as f64 / seconds[a..b].iter().sum::<f64>(),
                    rss_mib: rss[b - 1],
                }
            })
            .collect();
        let soak = ModelSoak {
            checkpoint: name,
            model: model.name().to_string(),
            frames: records.len(),
            non_finite_frames: records.iter().filter(|r| !finite(r)).count(),
            rss_before_mib: rss_before,
            rss_end_mib: rss.last().copied().unwrap_or(f64::NAN),
            rss_max_mib: rss.iter().copied().fold(f64::NAN, f64::max),
            peak_rss_process_mib: peak_rss_mib(),
            wall_s,
            windows,
        };
        print_model(&soak);
        results.push(soak);
    }
    print_summary(&results);
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "category": category.slug(),
            "frames": total,
            "tasks": args.tasks,
            "frames_per_task": args.frames_per_task,
            "seed": args.seed,
            "surface": args.surface,
            "models": results,
        });
        std::fs::write(path, serde_json::to_string_pretty(&json)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The chained video, generated into `<out>/data` unless a previous run with the same settings left it there.
fn soak_dataset(args: &Args, category: Category, total: usize) -> Result<Dataset> {
    let root = args.out.join("data").join(category.dataset_name());
    let stamp_path = args.out.join("soak.json");
    let stamp = serde_json::json!({
        "category": category.slug(),
        "tasks": args.tasks,
        "frames_per_task": args.frames_per_task,
        "seed": args.seed,
        "generator": env!("CARGO_PKG_VERSION"),
        "chain": "fold, then flatten",
    });
    let same = std::fs::read_to_string(&stamp_path)
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .is_some_and(|s| s == stamp);
    if same && root.exists() {
        println!("reusing the soak video in {}", root.display());
        return Ok(Dataset::open(&root)?);
    }
    let t0 = Instant::now();
    let mut g = gaptdar::synth::GenConfig::new(category, Task::Folding);
    g.frames = args.frames_per_task;
    g.seed = args.seed;
    // Refolding a garment the flattening left not quite flat tangles it in the cloth solver: fold once
    // (`synth::generate_chained_video`).
    let tasks: Vec<Task> = (0..args.tasks)
        .map(|k| {
            if k == 0 {
                Task::Folding
            } else {
                Task::Flattening
            }
        })
        .collect();
    let video = gaptdar::synth::generate_chained_video(&g, 0, None, &tasks)?;
    anyhow::ensure!(
        video.frames.len() == total,
        "the chained video has {} frames, expected {total}",
        video.frames.len()
    );
    let generate_s = t0.elapsed().as_secs_f64();
    // Written into a sibling and renamed, so an interrupted run leaves no half store to reuse.
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = gaptdar::output::OutDir::create(&args.out.join("data"), true)?;
    gaptdar::synth::output::write_root(
        &out.path().join(category.dataset_name()),
        category,
        &[video],
    )?;
    out.commit()?;
    std::fs::write(&stamp_path, serde_json::to_string_pretty(&stamp)? + "\n")
        .with_context(|| format!("writing {}", stamp_path.display()))?;
    println!(
        "generated the soak video ({total} frames) in {generate_s:.0} s, written in {:.0} s to {}",
        t0.elapsed().as_secs_f64() - generate_s,
        root.display()
    );
    Ok(Dataset::open(&root)?)
}

fn print_model(s: &ModelSoak) {
    println!(
        "\n{} ({}): {} frames in {:.0} s, {} non-finite",
        s.model, s.checkpoint, s.frames, s.wall_s, s.non_finite_frames
    );
    println!(
        "{:>11} {:>10} {:>11} {:>10} {:>9} {:>8}",
        "frames", "D_corr cm", "D_chamf cm", "D_nocs cm", "frames/s", "RSS MiB"
    );
    for w in &s.windows {
        println!(
            "{:>5}–{:<5} {:>10.2} {:>11.2} {:>10.2} {:>9.1} {:>8.0}",
            w.first_frame,
            w.first_frame + w.frames - 1,
            w.d_corr_cm,
            w.d_chamf_cm,
            w.d_nocs_cm,
            w.fps,
            w.rss_mib
        );
    }
}

fn print_summary(results: &[ModelSoak]) {
    println!(
        "\n{:<16} {:>7} {:>10} {:>20} {:>16} {:>22} {:>14}",
        "model",
        "frames",
        "non-finite",
        "D_corr first→last",
        "D_corr max win",
        "RSS MiB win1→end (max)",
        "frames/s min–max"
    );
    for s in results {
        let first = s.windows.first();
        let last = s.windows.last();
        let max = s
            .windows
            .iter()
            .map(|w| w.d_corr_cm)
            .fold(f64::NAN, f64::max);
        let fps = |f: fn(f64, f64) -> f64, init: f64| s.windows.iter().map(|w| w.fps).fold(init, f);
        println!(
            "{:<16} {:>7} {:>10} {:>9.2} → {:<8.2} {:>16.2} {:>9.0} → {:.0} ({:.0}) {:>7.1}–{:.1}",
            s.model,
            s.frames,
            s.non_finite_frames,
            first.map_or(f64::NAN, |w| w.d_corr_cm),
            last.map_or(f64::NAN, |w| w.d_corr_cm),
            max,
            first.map_or(f64::NAN, |w| w.rss_mib),
            s.rss_end_mib,
            s.rss_max_mib,
            fps(f64::min, f64::INFINITY),
            fps(f64::max, 0.0),
        );
    }
    if let Some(s) = results.last() {
        println!(
            "peak RSS of the process (generation included when it generated): {:.0} MiB",
            s.peak_rss_process_mib
        );
    }
}

/// Resident memory now (MiB), from /proc/self/statm; NaN where there is no /proc.
fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<f64>().ok())
        .map_or(f64::NAN, |pages| pages * 4096.0 / 1048576.0)
}

/// Peak resident memory of the process so far (MiB), VmHWM in /proc/self/status; NaN where there is no /proc.
fn peak_rss_mib() -> f64 {
    status_kb("VmHWM:").map_or(f64::NAN, |kb| kb / 1024.0)
}

fn status_kb(field: &str) -> Option<f64> {
    let s = std::fs::read_to_string(Path::new("/proc/self/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with(field))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}
