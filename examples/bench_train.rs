//! Times a training step (data, forward, backward + AdamW) and tracking for every model of the zoo at the `tiny`
//! and `paper` presets, with the peak resident memory of each, and prints a table (`--json FILE` writes the rows).
//! Each (model, preset, phase) runs in a child process of its own, so that its peak RSS is its own and not the
//! allocator's leftovers of an earlier case. Random weights; data: a Shirt folding video generated with a fixed
//! seed, or `--data ROOT`. `--shards N` times the library's trainer instead (`gaptdar::train::train_data_parallel`,
//! each step's pairs over N threads, one model replica each; steps per second from its progress reports, with its
//! cached plane targets and without a forward / backward split).
//!
//! ```text
//! cargo run --release --example bench_train -- --data data/shirt-folding.zarr/Tshirt
//! cargo run --release --example bench_train -- --models garmenttracking --presets tiny,paper --json out/bench_train.json
//! ```

mod common;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use clap::Parser;
use gaptdar::contracts::{PairBatch, PoseTracker, Trainable};
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::models::{gaptdar as gd, garmentnets as gn, garmenttracking as gt, ModelKind};
use gaptdar::track::{track_video, TrackOptions};
use gaptdar::train::{pair_batch, Augment};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser)]
#[command(about = "Time training steps and tracking of every model, with peak RSS")]
struct Args {
    /// Models (comma-separated): gaptdar, garmenttracking, garmentnets.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "garmenttracking,gaptdar,garmentnets"
    )]
    models: Vec<String>,
    /// Presets (comma-separated): tiny, paper.
    #[arg(long, value_delimiter = ',', default_value = "tiny")]
    presets: Vec<String>,
    /// Pairs per training step; default 4 for tiny, 1 for paper.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Timed steps (after 2 warm-up steps; 1 timed after 1 warm-up for paper unless given).
    #[arg(long)]
    steps: Option<usize>,
    /// Frames tracked (of the first video; tracking is timed over them).
    #[arg(long, default_value_t = 12)]
    frames: usize,
    /// Time the trainer's steps with each step's pairs split over this many threads (1: the trainer at one
    /// thread) instead of the forward / backward breakdown.
    #[arg(long)]
    shards: Option<usize>,
    /// A VR-Folding-layout root; default: one generated 12-frame folding video.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Also write the rows as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Run on the CPU even when built with CUDA (default: the GPU when there is one).
    #[arg(long)]
    cpu: bool,
    /// Run one case in this process (what the parent passes its children): MODEL:PRESET:PHASE.
    #[arg(long, hide = true)]
    child: Option<String>,
}

/// One measured case: a (model, preset, phase) row.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Row {
    model: String,
    preset: String,
    /// `train` (GarmentNets: `train-canonical`, `train-volume`), `track`, or `track-surface` (GarmentNets).
    phase: String,
    points: usize,
    queries: usize,
    batch: usize,
    /// Threads of the trainer's data-parallel step (`--shards`; absent: the breakdown loop).
    #[serde(default)]
    shards: Option<usize>,
    /// Seconds per step (train phases).
    data_s: Option<f64>,
    forward_s: Option<f64>,
    backward_s: Option<f64>,
    step_s: Option<f64>,
    /// Tracker steps per second (track phases).
    frames_per_s: Option<f64>,
    /// Peak resident set of the child process (`VmHWM`), MiB.
    peak_rss_mib: f64,
    /// What it ran on (`common::describe`).
    device: String,
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    if let Some(case) = &args.child {
        let row = child(&args, case)?;
        println!("BENCH_ROW {}", serde_json::to_string(&row)?);
        return Ok(());
    }
    let tmp = std::env::temp_dir().join(format!("gaptdar-bench-train-{}", std::process::id()));
    let root = match &args.data {
        Some(r) => r.clone(),
        None => {
            let mut g = gaptdar::synth::GenConfig::new(Category::Shirt, Task::Folding);
            g.frames = args.frames.max(2);
            g.seed = 4242;
            let video = gaptdar::synth::generate_video(&g, 0, None)?;
            gaptdar::synth::output::write_root(&tmp, Category::Shirt, &[video])?;
            tmp.clone()
        }
    };
    let result = parent(&args, &root);
    if args.data.is_none() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

fn parent(args: &Args, root: &Path) -> Result<()> {
    let exe = std::env::current_exe()?;
    // the first line names the device the children will use (each child probes it again for itself)
    let _device = common::device(args.cpu)?;
    let mut rows = Vec::new();
    println!("| model | preset | phase | points / queries | batch | shards | data | forward | backward + AdamW | step | tracking | peak RSS |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for preset in &args.presets {
        for model in &args.models {
            let kind: ModelKind = model.parse()?;
            let phases: &[&str] = match kind {
                ModelKind::GarmentNets => {
                    &["train-canonical", "train-volume", "track", "track-surface"]
                }
                ModelKind::NnPropagation => bail!("nn-propagation has no training step"),
                _ => &["train", "track"],
            };
            for phase in phases {
                let mut cmd = std::process::Command::new(&exe);
                cmd.arg("--child")
                    .arg(format!("{model}:{preset}:{phase}"))
                    .arg("--data")
                    .arg(root)
                    .arg("--frames")
                    .arg(args.frames.to_string());
                if let Some(b) = args.batch_size {
                    cmd.arg("--batch-size").arg(b.to_string());
                }
                if let Some(s) = args.steps {
                    cmd.arg("--steps").arg(s.to_string());
                }
                if let Some(s) = args.shards {
                    cmd.arg("--shards").arg(s.to_string());
                }
                if args.cpu {
                    cmd.arg("--cpu");
                }
                let out = cmd.output()?;
                let stdout = String::from_utf8_lossy(&out.stdout);
                let Some(line) = stdout.lines().find_map(|l| l.strip_prefix("BENCH_ROW ")) else {
                    bail!(
                        "{model}:{preset}:{phase} failed: {}",
                        String::from_utf8_lossy(&out.stderr).trim()
                    );
                };
                let row: Row = serde_json::from_str(line)?;
                print_row(&row);
                rows.push(row);
            }
        }
    }
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "candle_num_threads": std::env::var("CANDLE_NUM_THREADS").ok(),
            "rayon_num_threads": std::env::var("RAYON_NUM_THREADS").ok(),
            "rows": rows,
        });
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn print_row(r: &Row) {
    let s = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.3} s"));
    println!(
        "| {} | {} | {} | {} / {} | {} | {} | {} | {} | {} | {} | {} | {:.0} MiB |",
        r.model,
        r.preset,
        r.phase,
        r.points,
        r.queries,
        if r.phase.starts_with("train") {
            r.batch.to_string()
        } else {
            "—".into()
        },
        r.shards.map_or("—".to_string(), |s| s.to_string()),
        s(r.data_s),
        s(r.forward_s),
        s(r.backward_s),
        s(r.step_s),
        r.frames_per_s
            .map_or("—".to_string(), |f| format!("{f:.2} frames/s")),
        r.peak_rss_mib
    );
}

/// The process's peak resident set (`VmHWM` of /proc/self/status), MiB.
fn peak_rss_mib() -> Result<f64> {
    let status = std::fs::read_to_string("/proc/self/status")?;
    let kib: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .context("no VmHWM in /proc/self/status")?;
    Ok(kib / 1024.0)
}

fn child(args: &Args, case: &str) -> Result<Row> {
    let parts: Vec<&str> = case.split(':').collect();
    let [model, preset, phase] = parts[..] else {
        bail!("--child takes MODEL:PRESET:PHASE, got {case:?}");
    };
    let paper = match preset {
        "paper" => true,
        "tiny" => false,
        p => bail!("unknown preset {p:?} (tiny or paper)"),
    };
    let root = args.data.as_ref().context("--child needs --data")?;
    let ds = Dataset::open(root)?;
    let dev = common::device(args.cpu)?;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let case = Case {
        model,
        preset,
        phase,
        paper,
        batch: args.batch_size.unwrap_or(if paper { 1 } else { 4 }),
        steps: args.steps.unwrap_or(if paper { 1 } else { 4 }),
        shards: args.shards,
        frames: args.frames,
        device: dev.clone(),
    };
    match model.parse::<ModelKind>()? {
        ModelKind::GarmentTracking => {
            let cfg = if paper {
                gt::Config::paper()
            } else {
                gt::Config::tiny()
            };
            case.run(gt::GarmentTracking::new(&cfg, vb)?, &varmap, &ds, |vb| {
                gt::GarmentTracking::new(&cfg, vb)
            })
        }
        ModelKind::GaptDar => {
            let cfg = if paper {
                gd::Config::paper()
            } else {
                gd::Config::tiny()
            };
            case.run(gd::GaptDar::new(&cfg, vb)?, &varmap, &ds, |vb| {
                gd::GaptDar::new(&cfg, vb)
            })
        }
        ModelKind::GarmentNets => {
            let cfg = if paper {
                gn::Config::paper()
            } else {
                gn::Config::tiny()
            };
            let stage = match phase {
                "train-volume" => gn::Stage::Volume,
                _ => gn::Stage::Canonical,
            };
            let build = |vb: VarBuilder<'_>| {
                let mut m = gn::GarmentNets::new(&cfg, vb)?;
                if phase.starts_with("train") {
                    m.set_stage(stage);
                }
                Ok(m)
            };
            case.run(build(vb)?, &varmap, &ds, build)
        }
        ModelKind::NnPropagation => bail!("nn-propagation has no training step"),
    }
}

struct Case<'a> {
    model: &'a str,
    preset: &'a str,
    phase: &'a str,
    paper: bool,
    batch: usize,
    steps: usize,
    shards: Option<usize>,
    frames: usize,
    device: Device,
}

impl Case<'_> {
    fn run<M: Trainable + PoseTracker + Sync>(
        &self,
        mut model: M,
        varmap: &VarMap,
        ds: &Dataset,
        replica: impl Fn(VarBuilder) -> gaptdar::Result<M>,
    ) -> Result<Row> {
        let sizes = model.pair_sizes();
        let mut row = Row {
            model: self.model.into(),
            preset: self.preset.into(),
            phase: self.phase.into(),
            points: sizes.num_points,
            queries: sizes.num_mesh_queries,
            batch: self.batch,
            shards: None,
            data_s: None,
            forward_s: None,
            backward_s: None,
            step_s: None,
            frames_per_s: None,
            peak_rss_mib: 0.0,
            device: common::describe(&self.device),
        };
        if self.phase.starts_with("track") {
            model.set_surface_extraction(self.phase == "track-surface");
            // every frame, not only grip intervals: the timing should not depend on the video's script
            let opts = TrackOptions {
                grip_intervals_only: false,
                ..TrackOptions::default()
            }
            .with_sizes(sizes);
            let mut video = ds.videos()[0].clone();
            video.frames.end = video
                .frames
                .end
                .min(video.frames.start + self.frames.max(2));
            let run = track_video(ds, &video, &mut model, &opts)?;
            row.frames_per_s = Some(run.fps());
        } else if let Some(shards) = self.shards {
            row.shards = Some(shards.max(1));
            row.step_s = Some(self.trainer_step(&model, varmap, ds, shards.max(1), replica)?);
        } else {
            let warmup = if self.paper { 1 } else { 2 };
            let mut opt = candle_nn::AdamW::new(varmap.all_vars(), Default::default())?;
            // consecutive frames of one video (a pair across two videos would change the mesh topology)
            let pairs: Vec<usize> = ds
                .videos()
                .iter()
                .flat_map(|v| v.frames.start..v.frames.end.saturating_sub(1))
                .collect();
            if pairs.is_empty() {
                bail!("{} has fewer than two frames", ds.root().display());
            }
            let (mut t_data, mut t_fwd, mut t_bwd) = (0.0, 0.0, 0.0);
            for step in 0..self.steps + warmup {
                let t0 = Instant::now();
                let mut batch = PairBatch::default();
                for i in 0..self.batch {
                    let k = pairs[(step * self.batch + i) % pairs.len()];
                    batch.extend(pair_batch(ds, k, sizes, step as u64, Augment::RELEASED)?);
                }
                let t1 = Instant::now();
                let (loss, _) = model.loss(&batch)?;
                // GPU kernels run asynchronously: wait for them before reading the clock (a no-op on the CPU)
                self.device.synchronize()?;
                let t2 = Instant::now();
                opt.backward_step(&loss)?;
                self.device.synchronize()?;
                let t3 = Instant::now();
                if step >= warmup {
                    t_data += (t1 - t0).as_secs_f64();
                    t_fwd += (t2 - t1).as_secs_f64();
                    t_bwd += (t3 - t2).as_secs_f64();
                }
            }
            let n = self.steps.max(1) as f64;
            row.data_s = Some(t_data / n);
            row.forward_s = Some(t_fwd / n);
            row.backward_s = Some(t_bwd / n);
            row.step_s = Some((t_data + t_fwd + t_bwd) / n);
        }
        row.peak_rss_mib = peak_rss_mib()?;
        Ok(row)
    }

    /// Seconds per step of `gaptdar::train::train_data_parallel` over `shards` threads: the mean of the timed
    /// steps after the warm-ups, from the trainer's progress reports (one step more is run and not counted: the
    /// last step validates).
    fn trainer_step<M: Trainable + Sync>(
        &self,
        model: &M,
        varmap: &VarMap,
        ds: &Dataset,
        shards: usize,
        replica: impl Fn(VarBuilder) -> gaptdar::Result<M>,
    ) -> Result<f64> {
        let warmup = if self.paper { 1 } else { 2 };
        let replicas = gaptdar::train::parallel::replicas(
            varmap,
            shards - 1,
            DType::F32,
            &self.device,
            replica,
        )?;
        let opts = gaptdar::train::TrainOptions {
            steps: warmup + self.steps + 1,
            batch_size: self.batch,
            warmup_steps: 1,
            val_every: usize::MAX,
            val_pairs: 1,
            ..Default::default()
        };
        let mut elapsed = Vec::new();
        gaptdar::train::train_data_parallel(
            model,
            varmap,
            &replicas,
            std::slice::from_ref(ds),
            &opts,
            |p| elapsed.push(p.elapsed_s),
        )?;
        Ok((elapsed[warmup + self.steps - 1] - elapsed[warmup - 1]) / self.steps.max(1) as f64)
    }
}
