//! Evaluates trackers over the test split of VR-Folding-layout roots and writes a Table-1-style comparison.
//!
//! ```text
//! cargo run --release --example eval -- --models garmenttracking-shirt,nn-propagation --categories shirt
//! cargo run --release --example eval -- --models garmenttracking-shirt --data vr_folding.zarr/Tshirt --task folding
//! cargo run --release --example eval -- --models garmenttracking-shirt --noise 0,1,2,3 --frame-keep 1,0.5,0.25
//! cargo run --release --example eval -- --models gaptdar,garmenttracking,garmentnets,nn-propagation --categories shirt,pants,top,skirt
//! ```
//!
//! A bare model name (`gaptdar`) stands for its bundled checkpoint of each category (`gaptdar-shirt`, …), and a
//! checkpoint named `<model>-<category>` is scored only on roots of its category; with several categories Table 1
//! gets a mean row per model, as the paper's.
//!
//! Without `--data`, each category × task gets test videos generated on the fly with a fixed seed (instances the
//! bundled checkpoints never saw). Writes `out/eval/results.json` (one row per model × category × task ×
//! setting) and `out/eval/results.md` (the paper's Table 1 layout, and Table 4 when several noise levels or
//! frame-keep ratios are given), with pictures of them: `table1_<category>_<task>.png` (bars of D_corr, D_chamf,
//! D_nocs per model) and, for several noise levels or frame-keep ratios, `robustness_{noise,keep}_<category>_<task>.png`
//! (D_corr solid, D_nocs dashed, per model). Each row of results.json also holds its videos' own means
//! (`per_video`) and the standard error of the per-video D_corr and D_chamf (`D_corr_cm_se`, `D_chamf_cm_se`), which
//! results.md prints with the best and worst video: with a few videos one mirror swap moves a cell by centimetres,
//! so differences inside about two standard errors are not a ranking (docs/results.md, "Sixteen videos").

mod common;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::{Parser, ValueEnum};
use common::{CategoryArg, TaskArg};
use gaptdar::contracts::PoseTracker;
use gaptdar::data::{Category, Dataset, Split, Task};
use gaptdar::metrics::{standard_error, Report};
use gaptdar::models::gaptdar::{Deformation, GaptDar, Projection};
use gaptdar::models::load_tracker_with;
use gaptdar::track::{track_video, TrackOptions};
use serde_json::{json, Value};
use std::collections::BTreeSet;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    about = "Evaluate gaptdar trackers on VR-Folding-layout test splits",
    allow_negative_numbers = true
)]
struct Args {
    /// Skip GarmentNets' surface reconstruction (marching cubes each frame) and its Chamfer column.
    #[arg(long)]
    no_surfaces: bool,
    /// Comma-separated checkpoint names or paths, bare model names (`gaptdar`: its checkpoint of each category), or
    /// `nn-propagation` (the non-learned baseline).
    #[arg(long, value_delimiter = ',', required = true)]
    models: Vec<String>,
    /// Categories to generate test videos for (without --data).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "shirt",
        ignore_case = true
    )]
    categories: Vec<CategoryArg>,
    /// Tasks to generate test videos for (without --data), or the task of every --data root.
    #[arg(
        long = "task",
        value_delimiter = ',',
        default_value = "folding,flattening",
        ignore_case = true
    )]
    tasks: Vec<TaskArg>,
    /// VR-Folding-layout category roots to evaluate instead of generated data (repeatable).
    #[arg(long)]
    data: Vec<PathBuf>,
    /// Generated test videos per category × task.
    #[arg(long, default_value_t = 4)]
    videos: usize,
    /// Frames per generated video.
    #[arg(long, default_value_t = 24)]
    frames: usize,
    /// Seed of the generated test videos (training data used seed 0).
    #[arg(long, default_value_t = 2000)]
    seed: u64,
    /// First-frame noise levels (GaPT-DAR Table 3), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0", value_parser = clap::value_parser!(u32).range(0..=3))]
    noise: Vec<u32>,
    /// Frame-keep ratios, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    frame_keep: Vec<f64>,
    /// GaPT-DAR ablation on each gaptdar checkpoint: `projection` (voting, svd, xoz; paper Table 2) or
    /// `deformation` (tps2d, direct3d; Fig. 4). Other models are evaluated once.
    #[arg(long)]
    ablation: Option<Ablation>,
    /// Score against exact correspondences instead of the nearest-GT-NOCS protocol.
    #[arg(long)]
    exact_gt: bool,
    #[arg(long, default_value = "out/eval")]
    out: PathBuf,
    /// Override every checkpoint's inference options, a JSON object (e.g. '{"soft_decode_window": 63}').
    #[arg(long)]
    inference: Option<String>,
    /// Which videos of each --data root to score: its test split (as the papers), val, train, or all videos (a
    /// root of one's own, or of one instance, has no test split). Generated test videos are always all scored.
    #[arg(long, default_value = "test")]
    split: SplitArg,
    /// Score only the videos of these instances (comma-separated ids, as in the sample keys) of each --data root.
    #[arg(long, value_delimiter = ',')]
    instances: Vec<String>,
    /// Track the videos of each row on this many threads, one tracker each (videos are independent: each is
    /// seeded by its id). Every thread's library work runs at one rayon thread, so the results equal `--threads 1`
    /// under `RAYON_NUM_THREADS=1`.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Evaluate on the CPU even when built with CUDA.
    #[arg(long)]
    cpu: bool,
    /// Record the library's spans to trace-*.json (chrome://tracing, Perfetto).
    #[arg(long)]
    tracing: bool,
}

/// GaPT-DAR's ablations (each arm is the same checkpoint with other inference switches).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Ablation {
    /// Voting, SVD and xOz planes (paper Table 2).
    Projection,
    /// TPS in 2D vs direct 3D regression (paper Fig. 4).
    Deformation,
}

/// `--split`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SplitArg {
    /// The test split (GarmentTracking's 8:1:1 instance split).
    Test,
    /// The validation split.
    Val,
    /// The training split.
    Train,
    /// Every video of the root.
    All,
}

/// `--models` with each bare model name (`gaptdar`, `garmenttracking`, `garmentnets`) that is not itself a checkpoint
/// expanded to its bundled checkpoint of every evaluated category (`gaptdar-shirt`, `gaptdar-pants`, …).
fn model_names(args: &Args) -> Result<Vec<String>> {
    let families = [
        gaptdar::models::gaptdar::MODEL_NAME,
        gaptdar::models::garmenttracking::MODEL_NAME,
        gaptdar::models::garmentnets::MODEL_NAME,
    ];
    let mut categories: Vec<Category> = Vec::new();
    if args.data.is_empty() {
        categories.extend(args.categories.iter().map(|c| c.0));
    } else {
        for p in &args.data {
            let ds = Dataset::open(p).with_context(|| format!("opening {}", p.display()))?;
            categories.extend(ds.category());
        }
    }
    let mut seen = BTreeSet::new();
    categories.retain(|c| seen.insert(c.slug()));
    let mut names = Vec::new();
    for name in &args.models {
        if families.contains(&name.as_str()) && gaptdar::hub::resolve(name).is_err() {
            names.extend(categories.iter().map(|c| format!("{name}-{}", c.slug())));
        } else {
            names.push(name.clone());
        }
    }
    Ok(names)
}

/// The category a checkpoint is for, read off its name or folder (`gaptdar-pants` → pants); `None` (evaluated on
/// every root) for `nn-propagation` and folders not named `<model>-<category>`.
fn checkpoint_category(name: &str) -> Option<Category> {
    let last = std::path::Path::new(name).file_name()?.to_str()?;
    last.rsplit_once('-')?.1.parse().ok()
}

/// A root to evaluate and what it holds.
struct Root {
    ds: Dataset,
    category: Category,
    task: Task,
}

fn roots(args: &Args, out_dir: &std::path::Path) -> Result<Vec<Root>> {
    let mut out = Vec::new();
    if !args.data.is_empty() {
        let task: Task = args.tasks.first().context("--task")?.0;
        for p in &args.data {
            let ds = Dataset::open(p).with_context(|| format!("opening {}", p.display()))?;
            let category = ds
                .category()
                .with_context(|| format!("{}: no known category", p.display()))?;
            let task = match ds.root_attrs().get("task").and_then(Value::as_str) {
                Some(t) => t.parse()?,
                None => task,
            };
            out.push(Root { ds, category, task });
        }
        return Ok(out);
    }
    for c in &args.categories {
        let category: Category = c.0;
        for t in &args.tasks {
            let task: Task = t.0;
            let dir = out_dir
                .join("data")
                .join(format!("{}-{task}", category.slug()))
                .join(category.dataset_name());
            if dir.exists() {
                std::fs::remove_dir_all(&dir)?;
            }
            let mut g = gaptdar::synth::GenConfig::new(category, task);
            g.frames = args.frames;
            g.seed = args.seed;
            eprintln!(
                "generating {} {task} test videos of {category} (seed {})",
                args.videos, args.seed
            );
            let videos = (0..args.videos as u32)
                .map(|v| gaptdar::synth::generate_video(&g, v, None))
                .collect::<gaptdar::Result<Vec<_>>>()?;
            gaptdar::synth::output::write_root(&dir, category, &videos)?;
            out.push(Root {
                ds: Dataset::open(&dir)?,
                category,
                task,
            });
        }
    }
    Ok(out)
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let _trace = common::tracing(args.tracing);
    let device = common::device(args.cpu)?;
    let overrides = common::inference_overrides(args.inference.as_deref())?;
    // Everything the arguments decide is checked before any video is generated or tracked.
    anyhow::ensure!(
        args.models.iter().all(|m| !m.trim().is_empty()),
        "--models names an empty model (comma-separated checkpoint names or paths)"
    );
    anyhow::ensure!(args.videos > 0, "--videos must be at least 1");
    anyhow::ensure!(args.threads > 0, "--threads must be at least 1");
    anyhow::ensure!(args.frames >= 2, "--frames must be at least 2");
    for &noise in &args.noise {
        for &keep in &args.frame_keep {
            TrackOptions {
                noise_level: noise,
                frame_keep: keep,
                ..TrackOptions::default()
            }
            .validate()?;
        }
    }
    anyhow::ensure!(
        !args.data.is_empty() || (args.split == SplitArg::Test && args.instances.is_empty()),
        "--split and --instances select videos of --data roots; generated test videos are all scored"
    );
    let mut variants: Vec<Variant> = Vec::new();
    for name in model_names(&args)? {
        variants.extend(variants_of(&name, args.ablation, &device, &overrides)?);
    }
    let out = common::OutDir::create(&args.out, true)?;
    let roots = roots(&args, out.path())?;
    let mut rows: Vec<Value> = Vec::new();
    for mut variant in variants {
        eprintln!("model: {} ({})", variant.tracker.name(), variant.name);
        // GarmentNets' marching-cubes surface, scored beside the protocol metrics (no-op for the trackers).
        variant.tracker.set_surface_extraction(!args.no_surfaces);
        let own = checkpoint_category(&variant.name);
        for root in roots.iter().filter(|r| own.is_none_or(|c| c == r.category)) {
            for &noise in &args.noise {
                for &keep in &args.frame_keep {
                    rows.push(evaluate(
                        &args,
                        &mut variant,
                        root,
                        noise,
                        keep,
                        &device,
                        &overrides,
                    )?);
                }
            }
        }
    }
    std::fs::write(
        out.path().join("results.json"),
        serde_json::to_string_pretty(&rows)? + "\n",
    )?;
    let md = tables(&rows);
    std::fs::write(out.path().join("results.md"), &md)?;
    let pictures = plots(&rows, out.path())?;
    out.commit()?;
    println!("{md}");
    println!(
        "wrote {}/results.json, results.md{}",
        args.out.display(),
        pictures
            .iter()
            .map(|p| format!(", {p}"))
            .collect::<String>()
    );
    Ok(())
}

/// One row of results.json: `variant` on the test videos of `root` at one noise level and frame-keep ratio.
fn evaluate(
    args: &Args,
    variant: &mut Variant,
    root: &Root,
    noise: u32,
    keep: f64,
    device: &Device,
    overrides: &Value,
) -> Result<Value> {
    let name = &variant.name.clone();
    let videos = videos_of(args, root)?;
    let opts = common::track_options(
        variant.tracker.as_ref(),
        noise,
        keep,
        args.exact_gt,
        args.seed,
    );
    let bar = common::progress(
        videos.len() as u64,
        "videos",
        format!(
            "{name} {} {} noise {noise} keep {keep}",
            root.category.slug(),
            root.task
        ),
    )?;
    let runs = track_videos(args, variant, root, &videos, &opts, device, overrides, &bar)?;
    let mut records = Vec::new();
    let mut per_video = Vec::new();
    let mut used = 0;
    let mut first_error = None;
    for (v, run) in videos.iter().zip(runs) {
        match run {
            Ok(run) => {
                // Each video's own means: the cell's spread over videos (results.json "per_video").
                let video = Report::new(run.records);
                let s = &video.summary;
                per_video.push(json!({
                    "video": run.video_id,
                    "frames": s.frames,
                    "D_corr_cm": s.d_corr_cm,
                    "D_chamf_cm": s.d_chamf_cm,
                    "D_nocs": s.d_nocs_cm,
                }));
                records.extend(video.records);
                used += 1;
            }
            Err(e) => {
                let line = format!("{name}: skipping video {}: {e}", v.video_id);
                // Through the bar on a terminal; plainly when stderr is a log file (the bar hides itself).
                if bar.is_hidden() {
                    eprintln!("{line}");
                } else {
                    bar.println(&line);
                }
                first_error.get_or_insert(e);
            }
        }
    }
    bar.finish_and_clear();
    if let Some(e) = first_error.filter(|_| records.is_empty()) {
        bail!(
            "{name}: none of the {} video(s) of {} could be tracked; the first: {e}",
            videos.len(),
            root.ds.root().display()
        );
    }
    let s = Report::new(records).summary;
    let mut row = json!({
        "model": name,
        "category": root.category.slug(),
        "task": root.task.to_string(),
        "videos": used,
        "frames": s.frames,
        "projection": variant.projection,
        "deformation": variant.deformation,
        "noise": noise,
        "frame_keep": keep,
        "gt": opts.gt,
    });
    if let Value::Object(m) = &mut row {
        m.extend(s.metric_fields());
        for key in ["D_corr_cm", "D_chamf_cm"] {
            let values: Vec<f64> = per_video.iter().map(|v| num(v, key)).collect();
            m.insert(format!("{key}_se"), standard_error(&values).into());
        }
        m.insert("per_video".into(), per_video.into());
    }
    Ok(row)
}

/// Tracks `videos` in order with the variant's tracker, or, with `--threads N`, on N threads with trackers of
/// their own built from the same checkpoint and arm (`gaptdar::track::track_videos`). The outcomes in video order.
#[allow(clippy::too_many_arguments)]
fn track_videos(
    args: &Args,
    variant: &mut Variant,
    root: &Root,
    videos: &[&gaptdar::data::Video],
    opts: &TrackOptions,
    device: &Device,
    overrides: &Value,
    bar: &indicatif::ProgressBar,
) -> Result<Vec<gaptdar::Result<gaptdar::track::TrackRun>>> {
    if args.threads == 1 {
        return Ok(videos
            .iter()
            .map(|v| {
                let r = track_video(&root.ds, v, variant.tracker.as_mut(), opts);
                bar.inc(1);
                r
            })
            .collect());
    }
    let (name, arm) = (&variant.name, (variant.projection, variant.deformation));
    let make = || {
        tracker_of(name, arm, device, overrides, !args.no_surfaces)
            .map_err(|e| gaptdar::Error::InvalidInput(format!("{e:#}")))
    };
    Ok(gaptdar::track::track_videos(
        &root.ds,
        videos,
        make,
        opts,
        args.threads,
        |_| bar.inc(1),
    )?)
}

/// A fresh tracker of checkpoint `name` (GaPT-DAR: with the ablation arm `(projection, deformation)`), as
/// [`variants_of`] builds it.
fn tracker_of(
    name: &str,
    arm: (Option<Projection>, Option<Deformation>),
    device: &Device,
    overrides: &Value,
    surfaces: bool,
) -> Result<Box<dyn PoseTracker>> {
    let mut tracker: Box<dyn PoseTracker> = match arm {
        (Some(p), Some(d)) => {
            let ckpt = gaptdar::hub::resolve(name)?;
            let base: GaptDar =
                gaptdar::hub::load_checkpoint(&ckpt, device, overrides, GaptDar::new)?;
            Box::new(base.with_ablation(p, d))
        }
        _ => load_tracker_with(name, device, overrides).with_context(|| format!("model {name}"))?,
    };
    tracker.set_surface_extraction(surfaces);
    Ok(tracker)
}

/// The videos of `root` to score: all of a generated root; the `--split` of a `--data` root, restricted to
/// `--instances`.
fn videos_of<'a>(args: &Args, root: &'a Root) -> Result<Vec<&'a gaptdar::data::Video>> {
    if args.data.is_empty() {
        return Ok(root.ds.videos().iter().collect());
    }
    let mut videos = match args.split {
        SplitArg::Test => root.ds.split_videos(Split::Test),
        SplitArg::Val => root.ds.split_videos(Split::Val),
        SplitArg::Train => root.ds.split_videos(Split::Train),
        SplitArg::All => root.ds.videos().iter().collect(),
    };
    if !args.instances.is_empty() {
        let keys = root.ds.keys();
        let mut kept = Vec::new();
        for v in videos {
            let key = gaptdar::data::vrfolding::parse_sample_key(&keys[v.frames.start])?;
            if args.instances.iter().any(|i| i == key.instance) {
                kept.push(v);
            }
        }
        videos = kept;
    }
    if videos.is_empty() {
        let counts =
            [Split::Train, Split::Val, Split::Test].map(|s| root.ds.split_instances(s).len());
        bail!(
            "{}: no {} videos{} (its instances split {} train / {} val / {} test; --split all scores every \
             video)",
            root.ds.root().display(),
            format!("{:?}", args.split).to_lowercase(),
            if args.instances.is_empty() {
                String::new()
            } else {
                format!(" of instances {}", args.instances.join(", "))
            },
            counts[0],
            counts[1],
            counts[2]
        );
    }
    Ok(videos)
}

/// One tracker to evaluate, with its ablation switches (GaPT-DAR only).
struct Variant {
    name: String,
    projection: Option<Projection>,
    deformation: Option<Deformation>,
    tracker: Box<dyn PoseTracker>,
}

fn variants_of(
    name: &str,
    ablation: Option<Ablation>,
    device: &Device,
    overrides: &Value,
) -> Result<Vec<Variant>> {
    let gaptdar_ckpt = (name != gaptdar::models::NN_PROPAGATION)
        .then(|| gaptdar::hub::resolve(name))
        .transpose()
        .ok()
        .flatten()
        .filter(|c| {
            c.model_name()
                .is_ok_and(|m| m == gaptdar::models::gaptdar::MODEL_NAME)
        });
    let Some(ckpt) = gaptdar_ckpt else {
        return Ok(vec![Variant {
            name: name.into(),
            projection: None,
            deformation: None,
            tracker: load_tracker_with(name, device, overrides)
                .with_context(|| format!("model {name}"))?,
        }]);
    };
    let base: GaptDar = gaptdar::hub::load_checkpoint(&ckpt, device, overrides, GaptDar::new)?;
    let (p0, d0) = (
        base.config().inference.projection,
        base.config().inference.deformation,
    );
    let arms: Vec<(Projection, Deformation)> = match ablation {
        None => vec![(p0, d0)],
        Some(Ablation::Projection) => [Projection::Voting, Projection::Svd, Projection::Xoz]
            .into_iter()
            .map(|p| (p, d0))
            .collect(),
        Some(Ablation::Deformation) => [Deformation::Tps2d, Deformation::Direct3d]
            .into_iter()
            .map(|d| (p0, d))
            .collect(),
    };
    Ok(arms
        .into_iter()
        .map(|(p, d)| Variant {
            name: name.into(),
            projection: Some(p),
            deformation: Some(d),
            tracker: Box::new(base.clone().with_ablation(p, d)),
        })
        .collect())
}

fn num(r: &Value, k: &str) -> f64 {
    r.get(k).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

fn text<'a>(r: &'a Value, k: &str) -> &'a str {
    r.get(k).and_then(Value::as_str).unwrap_or("")
}

/// A row's model, with its ablation arm where it has one.
fn label(r: &Value) -> String {
    with_arm(r, text(r, "model"))
}

/// [`label`] without the row's category suffix (`gaptdar-pants` on pants → `gaptdar`): one name per model across
/// categories, for the mean row.
fn family_label(r: &Value) -> String {
    let m = text(r, "model");
    let suffix = format!("-{}", text(r, "category"));
    with_arm(r, m.strip_suffix(suffix.as_str()).unwrap_or(m))
}

/// `model` with the row's ablation arm, where it has one: `gaptdar-shirt (voting, tps2d)`.
fn with_arm(r: &Value, model: &str) -> String {
    match (r["projection"].as_str(), r["deformation"].as_str()) {
        (Some(p), Some(d)) => format!("{model} ({p}, {d})"),
        _ => model.to_string(),
    }
}

/// Writes the pictures of the tables into `out` and returns their file names: per category × task a bar chart of
/// Table 1's errors (noise 0, keep 1) and, where rows hold several noise levels or frame-keep ratios, line charts
/// of D_corr (solid) and D_nocs (dashed) per model over them (the noise curve at the largest keep ratio, the
/// keep curve at the lowest noise level).
fn plots(rows: &[Value], out: &std::path::Path) -> Result<Vec<String>> {
    use gaptdar::plot::{bar_chart, line_chart, BarChart, LineChart, Series, PALETTE};
    let mut cells: Vec<(&str, &str)> = Vec::new();
    for r in rows {
        let cell = (text(r, "category"), text(r, "task"));
        if !cells.contains(&cell) {
            cells.push(cell);
        }
    }
    let mut written = Vec::new();
    for (c, t) in cells {
        let cell: Vec<&Value> = rows
            .iter()
            .filter(|r| text(r, "category") == c && text(r, "task") == t)
            .collect();
        let base: Vec<&&Value> = cell
            .iter()
            .filter(|r| num(r, "noise") == 0.0 && num(r, "frame_keep") == 1.0)
            .collect();
        if !base.is_empty() {
            let chart = BarChart {
                title: format!("{c} {t}: Table 1 errors (cm, lower is better)"),
                y_label: "cm".into(),
                groups: vec!["D_corr".into(), "D_chamf".into(), "D_nocs".into()],
                series: base
                    .iter()
                    .map(|r| {
                        let v = vec![num(r, "D_corr_cm"), num(r, "D_chamf_cm"), num(r, "D_nocs")];
                        (label(r), v)
                    })
                    .collect(),
                width: 960,
                height: 420,
            };
            let name = format!("table1_{c}_{t}.png");
            gaptdar::viz::save_png(&bar_chart(&chart)?, &out.join(&name))?;
            written.push(name);
        }
        // (key of the varied setting, key held fixed, its value, its name, axis title, file tag)
        let max_keep = cell
            .iter()
            .map(|r| num(r, "frame_keep"))
            .fold(f64::NAN, f64::max);
        let min_noise = cell
            .iter()
            .map(|r| num(r, "noise"))
            .fold(f64::NAN, f64::min);
        for (varied, fixed, at, fixed_name, axis, tag) in [
            (
                "noise",
                "frame_keep",
                max_keep,
                "frame keep",
                "first-frame NOCS noise level",
                "noise",
            ),
            (
                "frame_keep",
                "noise",
                min_noise,
                "noise level",
                "fraction of frames kept",
                "keep",
            ),
        ] {
            let at_fixed: Vec<&&Value> = cell.iter().filter(|r| num(r, fixed) == at).collect();
            let mut levels: Vec<f64> = at_fixed.iter().map(|r| num(r, varied)).collect();
            levels.sort_by(f64::total_cmp);
            levels.dedup();
            if levels.len() < 2 {
                continue;
            }
            let mut models: Vec<String> = Vec::new();
            for r in &at_fixed {
                if !models.contains(&label(r)) {
                    models.push(label(r));
                }
            }
            let mut series = Vec::new();
            for (i, m) in models.iter().enumerate() {
                for (metric, key, dashed) in
                    [("D_corr", "D_corr_cm", false), ("D_nocs", "D_nocs", true)]
                {
                    let mut points: Vec<(f64, f64)> = at_fixed
                        .iter()
                        .filter(|r| label(r) == *m)
                        .map(|r| (num(r, varied), num(r, key)))
                        .collect();
                    points.sort_by(|a, b| a.0.total_cmp(&b.0));
                    series.push(Series {
                        label: format!("{m} {metric}"),
                        points,
                        color: PALETTE[i % PALETTE.len()],
                        dashed,
                        markers: true,
                    });
                }
            }
            let chart = LineChart {
                title: format!("{c} {t}: robustness (at {fixed_name} {at})"),
                x_label: axis.into(),
                y_label: "cm".into(),
                series,
                width: 800,
                height: 420,
            };
            let name = format!("robustness_{tag}_{c}_{t}.png");
            gaptdar::viz::save_png(&line_chart(&chart)?, &out.join(&name))?;
            written.push(name);
        }
    }
    Ok(written)
}

/// Table 1 (per category: folding A_3cm, A_5cm, D_corr, D_chamf, D_nocs; flattening A_5cm, A_10cm, D_corr,
/// D_chamf, D_nocs) at noise 0 / keep 1, and Table 4 (D_nocs per noise level and frame-keep ratio).
fn tables(rows: &[Value]) -> String {
    let mut md = String::from(
        "D_* in cm (D_nocs through the category's canonical box); A_* = fraction of frames with D_corr ≤ the threshold.\n\n",
    );
    md += "| category | model | fold A_3cm | fold A_5cm | fold D_corr | fold D_chamf | fold D_nocs | flat A_5cm | flat A_10cm | flat D_corr | flat D_chamf | flat D_nocs |\n";
    md += "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    let base = |r: &&Value| num(r, "noise") == 0.0 && num(r, "frame_keep") == 1.0;
    let mut keys: Vec<(String, String)> = rows
        .iter()
        .filter(base)
        .map(|r| (r["category"].as_str().unwrap_or("").to_string(), label(r)))
        .collect();
    let mut seen = BTreeSet::new();
    keys.retain(|k| seen.insert(k.clone()));
    let n_categories = keys.iter().map(|(c, _)| c).collect::<BTreeSet<_>>().len();
    // The paper's mean row: per model, the mean of each cell over the categories (only where every one has it).
    let mut families: Vec<String> = Vec::new();
    for r in rows.iter().filter(base) {
        let f = family_label(r);
        if !families.contains(&f) {
            families.push(f);
        }
    }
    let mut lines = keys;
    if n_categories > 1 {
        lines.extend(families.into_iter().map(|m| ("mean".to_string(), m)));
    }
    const CELLS: [(&str, &str, bool); 10] = [
        ("folding", "A_3cm", true),
        ("folding", "A_5cm", true),
        ("folding", "D_corr_cm", false),
        ("folding", "D_chamf_cm", false),
        ("folding", "D_nocs", false),
        ("flattening", "A_5cm", true),
        ("flattening", "A_10cm", true),
        ("flattening", "D_corr_cm", false),
        ("flattening", "D_chamf_cm", false),
        ("flattening", "D_nocs", false),
    ];
    for (c, m) in &lines {
        let cells: Vec<String> = CELLS
            .iter()
            .map(|&(t, k, pct)| {
                let values: Vec<f64> = rows
                    .iter()
                    .filter(base)
                    .filter(|r| r["task"] == t)
                    .filter(|r| {
                        if c == "mean" {
                            family_label(r) == *m
                        } else {
                            r["category"] == c.as_str() && label(r) == *m
                        }
                    })
                    .map(|r| num(r, k))
                    .collect();
                let wanted = if c == "mean" { n_categories } else { 1 };
                match values.len() {
                    n if n == 0 || n != wanted => "—".into(),
                    n => {
                        let v = values.iter().sum::<f64>() / n as f64;
                        if pct {
                            format!("{:.1} %", 100.0 * v)
                        } else {
                            format!("{v:.2}")
                        }
                    }
                }
            })
            .collect();
        md += &format!("| {c} | {m} | {} |\n", cells.join(" | "));
    }
    // One small table per model-specific column, at noise 0 / keep 1: (key, title, column, unit, decimals).
    for (key, title, column, unit, decimals) in [
        (
            "surface_chamf_cm",
            "Reconstructed surface (GarmentNets: marching cubes of the decoded winding number, warped to task space): Chamfer distance (cm) to the GT mesh, 10 000 samples each.",
            "surface Chamfer",
            "",
            2,
        ),
        (
            "D_nocs_mirror",
            "D_nocs up to the garments' mirror symmetries (cm): the least D_nocs over the prediction and its left/right, front/back and double mirror images (docs/results.md, \"Symmetric garments\").",
            "D_nocs mirror",
            "",
            2,
        ),
        (
            "plane_angle_deg",
            "Projection plane (GaPT-DAR): mean angle (°) between the observed stream's plane and the frame's GT plane (the least-lost-area plane, 256 candidates on a 64² raster).",
            "plane angle",
            "°",
            1,
        ),
    ] {
        let with: Vec<&Value> = rows
            .iter()
            .filter(base)
            .filter(|r| r.get(key).is_some())
            .collect();
        if with.is_empty() {
            continue;
        }
        md += &format!("\n{title}\n\n| category | model | task | {column} |\n| --- | --- | --- | --- |\n");
        for r in with {
            md += &format!(
                "| {} | {} | {} | {:.decimals$}{unit} |\n",
                r["category"].as_str().unwrap_or(""),
                label(r),
                r["task"].as_str().unwrap_or(""),
                num(r, key)
            );
        }
    }
    let spread: Vec<&Value> = rows
        .iter()
        .filter(base)
        .filter(|r| r["D_corr_cm_se"].is_number())
        .collect();
    if !spread.is_empty() {
        md += "\nSpread over videos (cm): the standard error of the per-video means (sample s.d. / √videos), and the best and worst video's D_corr; results.json's \"per_video\" has every video.\n\n";
        md += "| category | model | task | videos | D_corr s.e. | D_chamf s.e. | best video D_corr | worst video D_corr |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n";
        for r in spread {
            let per_video: Vec<f64> = r["per_video"]
                .as_array()
                .map(|v| v.iter().map(|v| num(v, "D_corr_cm")).collect())
                .unwrap_or_default();
            let best = per_video.iter().copied().fold(f64::INFINITY, f64::min);
            let worst = per_video.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            md += &format!(
                "| {} | {} | {} | {} | {:.2} | {:.2} | {best:.2} | {worst:.2} |\n",
                r["category"].as_str().unwrap_or(""),
                label(r),
                r["task"].as_str().unwrap_or(""),
                num(r, "videos"),
                num(r, "D_corr_cm_se"),
                num(r, "D_chamf_cm_se"),
            );
        }
    }
    let settings: Vec<(f64, f64)> = {
        let mut s: Vec<(f64, f64)> = rows
            .iter()
            .map(|r| (num(r, "noise"), num(r, "frame_keep")))
            .collect();
        s.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
        s.dedup();
        s
    };
    if settings.len() > 1 {
        md += "\nRobustness (Table 4): D_nocs (cm) per first-frame noise level and frame-keep ratio.\n\n";
        md += "| model | category | task | noise | frame keep | D_nocs | D_corr |\n| --- | --- | --- | --- | --- | --- | --- |\n";
        for r in rows {
            md += &format!(
                "| {} | {} | {} | {} | {} | {:.2} | {:.2} |\n",
                label(r),
                r["category"].as_str().unwrap_or(""),
                r["task"].as_str().unwrap_or(""),
                num(r, "noise"),
                num(r, "frame_keep"),
                num(r, "D_nocs"),
                num(r, "D_corr_cm")
            );
        }
    }
    md
}
