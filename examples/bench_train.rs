//! Times a GarmentTracking training step (data, forward, backward + AdamW) and a tracking step, and prints a
//! table. Data: a Shirt folding video generated with a fixed seed, or `--data ROOT`.
//!
//! ```text
//! cargo run --release --example bench_train
//! cargo run --release --example bench_train -- --points 500 --queries 1000 --batch-size 8
//! ```

mod common;

use anyhow::Result;
use candle_core::DType;
use candle_nn::{Optimizer, VarBuilder, VarMap};
use clap::Parser;
use gaptdar::contracts::{PairBatch, Trainable};
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::models::garmenttracking::{Config, GarmentTracking};
use gaptdar::track::{track_video, TrackOptions};
use gaptdar::train::{pair_batch, Augment};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
#[command(about = "Time GarmentTracking training and tracking steps")]
struct Args {
    /// tiny or paper.
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// Override the preset's points per frame.
    #[arg(long)]
    points: Option<usize>,
    /// Override the preset's mesh queries.
    #[arg(long)]
    queries: Option<usize>,
    #[arg(long, default_value_t = 4)]
    batch_size: usize,
    /// Timed steps (after 2 warm-up steps).
    #[arg(long, default_value_t = 4)]
    steps: usize,
    /// A VR-Folding-layout root; default: one generated folding video.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Run on the CPU even when built with CUDA (default: the GPU when there is one).
    #[arg(long)]
    cpu: bool,
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let mut cfg = match args.preset.as_str() {
        "paper" => Config::paper(),
        _ => Config::tiny(),
    };
    if let Some(n) = args.points {
        cfg.fusion.num_points = n;
    }
    if let Some(m) = args.queries {
        cfg.fusion.num_mesh_queries = m;
    }
    let tmp = std::env::temp_dir().join(format!("gaptdar-bench-train-{}", std::process::id()));
    let ds = match &args.data {
        Some(root) => Dataset::open(root)?,
        None => {
            let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
            g.frames = 12;
            g.seed = 4242;
            let video = gaptdar::synth::generate_video(&g, 0, None)?;
            gaptdar::synth::output::write_root(&tmp, Category::Shirt, &[video])?;
            Dataset::open(&tmp)?
        }
    };
    let dev = common::device(args.cpu)?;
    let varmap = VarMap::new();
    let model = GarmentTracking::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    let mut opt = candle_nn::AdamW::new(varmap.all_vars(), Default::default())?;
    let pairs: Vec<usize> = (0..ds.len().saturating_sub(1)).collect();
    let (mut t_data, mut t_fwd, mut t_bwd) = (0.0, 0.0, 0.0);
    for step in 0..args.steps + 2 {
        let t0 = Instant::now();
        let mut batch = PairBatch::default();
        for i in 0..args.batch_size {
            let k = pairs[(step * args.batch_size + i) % pairs.len()];
            batch.extend(pair_batch(
                &ds,
                k,
                model.pair_sizes(),
                step as u64,
                Augment::RELEASED,
            )?);
        }
        let t1 = Instant::now();
        let (loss, _) = model.loss(&batch)?;
        // GPU kernels run asynchronously: wait for them before reading the clock (a no-op on the CPU)
        dev.synchronize()?;
        let t2 = Instant::now();
        opt.backward_step(&loss)?;
        dev.synchronize()?;
        let t3 = Instant::now();
        if step >= 2 {
            t_data += (t1 - t0).as_secs_f64();
            t_fwd += (t2 - t1).as_secs_f64();
            t_bwd += (t3 - t2).as_secs_f64();
        }
    }
    let n = args.steps.max(1) as f64;
    let opts = TrackOptions {
        num_points: cfg.fusion.num_points,
        num_mesh_queries: cfg.fusion.num_mesh_queries,
        voxel_size: cfg.fusion.voxel_size,
        ..Default::default()
    };
    let mut tracker = model.clone();
    let run = track_video(&ds, &ds.videos()[0], &mut tracker, &opts)?;
    println!(
        "| preset | points / queries | batch | data | forward | backward + AdamW | step | tracking |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    println!(
        "| {} | {} / {} | {} | {:.3} s | {:.3} s | {:.3} s | {:.3} s | {:.1} frames/s |",
        args.preset,
        cfg.fusion.num_points,
        cfg.fusion.num_mesh_queries,
        args.batch_size,
        t_data / n,
        t_fwd / n,
        t_bwd / n,
        (t_data + t_fwd + t_bwd) / n,
        run.fps()
    );
    if args.data.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    Ok(())
}
