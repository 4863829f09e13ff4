//! Trains a model on VR-Folding-layout roots (real or generated) and writes a checkpoint folder with its model
//! card, whose metrics are measured on the roots' test split by this run.
//!
//! ```text
//! cargo run --release --example generate -- --category shirt --task folding --videos 10 --frames 40 --seed 0 --out data/shirt-folding.zarr
//! cargo run --release --example train -- --model garmenttracking --preset tiny \
//!     --data data/shirt-folding.zarr/Tshirt --minutes 30 --out checkpoints/garmenttracking-shirt
//! ```

mod common;

use anyhow::{bail, Context, Result};
use candle_core::DType;
use candle_nn::{VarBuilder, VarMap};
use clap::Parser;
use common::{ModelArg, Preset};
use gaptdar::contracts::{PoseTracker, Trainable};
use gaptdar::data::{Dataset, Split};
use gaptdar::hub::ModelConfig;
use gaptdar::metrics::Summary;
use gaptdar::models::fusion::FusionConfig;
use gaptdar::models::gaptdar::GaptDar;
use gaptdar::models::garmentnets::{GarmentNets, Stage};
use gaptdar::models::garmenttracking::{Config, GarmentTracking};
use gaptdar::models::ModelKind;
use gaptdar::track::{track_video, GtCorrespondence, TrackOptions};
use gaptdar::train::parallel::replicas;
use gaptdar::train::{
    model_card, train_data_parallel, Augment, CardInfo, TrainOptions, TrainReport,
};
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    about = "Train a gaptdar model and write a checkpoint folder (config.json, model.safetensors, README.md)",
    allow_negative_numbers = true
)]
struct Args {
    /// Model to train.
    #[arg(long, default_value = "garmenttracking")]
    model: ModelArg,
    /// Config preset.
    #[arg(long, default_value = "tiny")]
    preset: Preset,
    /// Start from this config.json instead of a preset (e.g. an ablation of one field); the model card then names
    /// the file as the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Category roots to train on (repeat for several, e.g. folding and flattening).
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    #[arg(long, default_value_t = 3000)]
    steps: usize,
    /// Wall-clock budget in minutes (training stops at whichever budget ends first).
    #[arg(long)]
    minutes: Option<f64>,
    #[arg(long, default_value_t = 4)]
    batch_size: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 1e-4)]
    weight_decay: f64,
    #[arg(long, default_value_t = 100)]
    warmup: usize,
    #[arg(long, default_value_t = 250)]
    val_every: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Start from this checkpoint's weights (the optimiser state starts fresh).
    #[arg(long)]
    resume: Option<String>,
    /// Output checkpoint folder (written whole at the end; an existing one needs --force).
    #[arg(long)]
    out: PathBuf,
    /// Replace an existing --out checkpoint.
    #[arg(long)]
    force: bool,
    /// A line for the model card on how the data was made (e.g. the generate commands).
    #[arg(long)]
    data_note: Option<String>,
    /// Train without the rotation and NOCS-perturbation augmentation (conflicts with `--nocs-noise`, which it would
    /// override).
    #[arg(long, conflicts_with = "nocs_noise")]
    no_augment: bool,
    /// Scale of the released code's frame-k NOCS perturbation (1 = released: scale U(0.8, 1.2), offset U(0, 0.1);
    /// 0 = none, the Y rotation kept).
    #[arg(long, default_value_t = 1.0)]
    nocs_noise: f32,
    /// Also train on pairs up to this many frames apart (the same motion at a lower frame rate); 1 = consecutive
    /// pairs only, as released.
    #[arg(long, default_value_t = 1)]
    max_stride: usize,
    /// Override the preset's attention softmax temperature.
    #[arg(long)]
    attention_temperature: Option<f64>,
    /// Override the preset's search-side nearest-previous-NOCS prior (true/false).
    #[arg(long)]
    search_nocs_prior: Option<bool>,
    /// Test videos to measure the model card's metrics on (0 = skip).
    #[arg(long, default_value_t = 8)]
    eval_videos: usize,
    /// Two-stage models (GarmentNets): the share of `--steps` and `--minutes` given to stage 1; stage 2 (stage 1
    /// frozen) gets the rest.
    #[arg(long, default_value_t = 0.4)]
    stage1_share: f64,
    /// Two-stage models: train only this stage (`canonical` or `volume`), with the whole budget — e.g.
    /// `--resume CKPT --only-stage volume` to continue stage 2 of a checkpoint.
    #[arg(long)]
    only_stage: Option<String>,
    /// Split each step's pairs over this many threads, one model replica each (one per core; candle itself runs
    /// at one thread). BatchNorm then normalises each shard by its own statistics, so the count is part of the
    /// recipe: 1 reproduces the bundled checkpoints' commands.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Train on the CPU even when built with CUDA.
    #[arg(long)]
    cpu: bool,
    /// Record the library's spans to trace-*.json (chrome://tracing, Perfetto).
    #[arg(long)]
    tracing: bool,
}

/// What the trainer needs of a learned model of the zoo (`gaptdar::models::ModelKind` names them; the name is
/// its config's `ModelConfig::MODEL`).
trait Zoo: Trainable + PoseTracker + Clone + Sized + Sync {
    type Cfg: ModelConfig + PartialEq;
    const NAME: &'static str = <Self::Cfg as ModelConfig>::MODEL;
    fn preset(preset: Preset) -> Self::Cfg;
    /// The fusion stage's settings, for the models that have one (the `--attention-*`/`--search-*` flags).
    fn fusion(_cfg: &mut Self::Cfg) -> Option<&mut FusionConfig> {
        None
    }
    fn build(cfg: &Self::Cfg, vb: VarBuilder) -> gaptdar::Result<Self>;
    /// Training stages, run in order (one for the tracking models).
    fn stages() -> &'static [&'static str] {
        &["all"]
    }
    fn set_stage(&mut self, _i: usize) {}
}

fn preset_of<C>(preset: Preset, tiny: fn() -> C, paper: fn() -> C) -> C {
    match preset {
        Preset::Tiny => tiny(),
        Preset::Paper => paper(),
    }
}

impl Zoo for GarmentTracking {
    type Cfg = Config;
    fn preset(preset: Preset) -> Config {
        preset_of(preset, Config::tiny, Config::paper)
    }
    fn fusion(cfg: &mut Config) -> Option<&mut FusionConfig> {
        Some(&mut cfg.fusion)
    }
    fn build(cfg: &Config, vb: VarBuilder) -> gaptdar::Result<Self> {
        GarmentTracking::new(cfg, vb)
    }
}

impl Zoo for GaptDar {
    type Cfg = gaptdar::models::gaptdar::Config;
    fn preset(preset: Preset) -> Self::Cfg {
        preset_of(preset, Self::Cfg::tiny, Self::Cfg::paper)
    }
    fn fusion(cfg: &mut Self::Cfg) -> Option<&mut FusionConfig> {
        Some(&mut cfg.fusion)
    }
    fn build(cfg: &Self::Cfg, vb: VarBuilder) -> gaptdar::Result<Self> {
        GaptDar::new(cfg, vb)
    }
}

impl Zoo for GarmentNets {
    type Cfg = gaptdar::models::garmentnets::Config;
    fn preset(preset: Preset) -> Self::Cfg {
        preset_of(preset, Self::Cfg::tiny, Self::Cfg::paper)
    }
    fn build(cfg: &Self::Cfg, vb: VarBuilder) -> gaptdar::Result<Self> {
        GarmentNets::new(cfg, vb)
    }
    /// As the original: stage 1 (PointNet++ NOCS), then stage 2 (volume and decoders) with stage 1 frozen.
    fn stages() -> &'static [&'static str] {
        &["canonical", "volume"]
    }
    fn set_stage(&mut self, i: usize) {
        self.set_stage(if i == 0 {
            Stage::Canonical
        } else {
            Stage::Volume
        });
    }
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let _trace = common::tracing(args.tracing);
    match args.model.0 {
        ModelKind::GarmentTracking => run::<GarmentTracking>(args),
        ModelKind::GaptDar => run::<GaptDar>(args),
        ModelKind::GarmentNets => run::<GarmentNets>(args),
        ModelKind::NnPropagation => bail!("nn-propagation is not trained (it has no weights)"),
    }
}

/// The most pairs per step `--batch-size` takes (a mistyped size would allocate without bound).
const MAX_BATCH: usize = 1024;

fn run<M: Zoo>(args: Args) -> Result<()> {
    if args.max_stride == 0 {
        bail!("--max-stride must be at least 1");
    }
    if args.steps == 0 {
        bail!("--steps must be at least 1");
    }
    if !(1..=MAX_BATCH).contains(&args.batch_size) {
        bail!(
            "--batch-size must be 1 to {MAX_BATCH}, got {}",
            args.batch_size
        );
    }
    if let Some(m) = args.minutes.filter(|m| !(m.is_finite() && *m > 0.0)) {
        bail!("--minutes must be a finite number > 0, got {m}");
    }
    let rates_ok = args.lr.is_finite()
        && args.lr > 0.0
        && args.weight_decay.is_finite()
        && args.weight_decay >= 0.0;
    if !rates_ok {
        bail!(
            "--lr must be finite and > 0 and --weight-decay finite and ≥ 0, got {} and {}",
            args.lr,
            args.weight_decay
        );
    }
    if args.out.exists() && !args.force {
        bail!(
            "{} exists; pass --force to replace it (a checkpoint is not overwritten silently)",
            args.out.display()
        );
    }
    if !(args.nocs_noise >= 0.0 && args.nocs_noise.is_finite()) {
        bail!(
            "--nocs-noise must be a finite scale ≥ 0, got {}",
            args.nocs_noise
        );
    }
    let (cfg, preset) = config::<M>(&args)?;
    let roots: Vec<Dataset> = args
        .data
        .iter()
        .map(|p| Dataset::open(p).with_context(|| format!("opening {}", p.display())))
        .collect::<Result<_>>()?;
    let category = roots[0]
        .category()
        .context("the first root names no known category")?;
    if let Some(r) = roots.iter().find(|r| r.category() != Some(category)) {
        bail!(
            "{} is not a {category} root; train one category at a time",
            r.root().display()
        );
    }
    let device = common::device(args.cpu)?;
    eprintln!("model: {} (preset {preset})", M::NAME);
    let varmap = VarMap::new();
    // Weights drawn from --seed (candle's CPU init cannot be seeded): the same command trains the same network.
    let vb = gaptdar::nn::init::seeded_var_builder(&varmap, args.seed, DType::F32, &device);
    let mut model = M::build(&cfg, vb)?;
    if let Some(r) = &args.resume {
        let ck = gaptdar::hub::resolve(r)?;
        let stored: M::Cfg = ck.config()?;
        // Only the architecture must agree: inference options and training settings may differ.
        if gaptdar::hub::architecture_json(&stored)? != gaptdar::hub::architecture_json(&cfg)? {
            bail!("--resume {r}: its architecture differs from preset {preset}");
        }
        if serde_json::to_value(&stored)? != serde_json::to_value(&cfg)?
            || stored.training_json()? != cfg.training_json()?
        {
            eprintln!(
                "note: --resume {r}: its inference options or training settings differ from preset {preset}; \
                 this run and the checkpoint it writes use the preset's"
            );
        }
        ck.load_weights(&varmap)?;
        eprintln!("resumed from {}", ck.dir.display());
    }
    let parameters: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    if args.threads == 0 {
        bail!("--threads must be at least 1");
    }
    // Replicas share the parameters and own their BatchNorm statistics (gaptdar::train::parallel).
    let mut replicas = replicas(&varmap, args.threads - 1, DType::F32, &device, |vb| {
        M::build(&cfg, vb)
    })?;
    let reports = train_stages(&args, &mut model, &varmap, &mut replicas, &roots)?;
    let mut report = reports[reports.len() - 1].1.clone();
    report.steps = reports.iter().map(|r| r.1.steps).sum();
    report.wall_seconds = reports.iter().map(|r| r.1.wall_seconds).sum();
    let (summary, protocol) = measure(&args, &model, &roots)?;
    let card = model_card(&CardInfo {
        model: M::NAME,
        preset: &preset,
        category,
        data: data_lines(&args, &roots),
        command: &command_line(),
        report: &report,
        stages: if reports.len() > 1 {
            reports.clone()
        } else {
            Vec::new()
        },
        parameters,
        hardware: match (args.threads, device.is_cpu()) {
            (1, _) => common::describe(&device),
            (n, true) => format!("CPU, {n} threads (one a shard)"),
            (n, false) => format!("{}, {n} shards", common::describe(&device)),
        },
        training: serde_json::to_string(&cfg.training_json()?)?,
        metrics: summary.as_ref(),
        metrics_protocol: protocol,
    });
    // Written whole: into a partial folder, renamed onto --out at the end.
    let out = common::OutDir::create(&args.out, args.force)?;
    gaptdar::hub::save(out.path(), &cfg, &varmap, &card)?;
    out.commit()?;
    println!("{}", card);
    println!("wrote {}", args.out.display());
    Ok(())
}

/// The config to train: `--config FILE` (with a `training.json` beside a `config.json`) or the preset, with the
/// fusion-stage overrides; and the preset's name for the model card.
fn config<M: Zoo>(args: &Args) -> Result<(M::Cfg, String)> {
    let (mut cfg, preset) = match &args.config {
        Some(p) => (
            config_file::<M>(p, args.preset)?,
            format!("custom ({})", p.display()),
        ),
        None => (M::preset(args.preset), args.preset.to_string()),
    };
    if args.attention_temperature.is_some() || args.search_nocs_prior.is_some() {
        let Some(f) = M::fusion(&mut cfg) else {
            bail!("{} has no fusion stage: --attention-temperature and --search-nocs-prior do not apply", M::NAME);
        };
        if let Some(t) = args.attention_temperature {
            f.attention_temperature = t;
        }
        if let Some(p) = args.search_nocs_prior {
            f.search_nocs_prior = p;
        }
    }
    Ok((cfg, preset))
}

/// A config file in either layout (flat, as older checkpoints, or split; `hub::parse_config`).
fn config_file<M: Zoo>(p: &Path, preset: Preset) -> Result<M::Cfg> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", p.display()))?;
    let beside = p.with_file_name("training.json");
    let training = if p.file_name() == Some(std::ffi::OsStr::new("config.json")) && beside.is_file()
    {
        Some(serde_json::from_str(&std::fs::read_to_string(&beside)?)?)
    } else if value.get("training").is_none()
        && M::Cfg::LEGACY_TRAINING_KEYS
            .iter()
            .all(|k| value.get(*k).is_none())
    {
        // A file with the architecture only: train with the --preset's training settings.
        Some(M::preset(preset).training_json()?)
    } else {
        None
    };
    gaptdar::hub::parse_config(value, training, &serde_json::Value::Null, p)
        .with_context(|| format!("{} is not a {} config", p.display(), M::NAME))
}

/// Runs the model's training stages in order (two for GarmentNets, sharing the budgets by `--stage1-share`).
fn train_stages<M: Zoo>(
    args: &Args,
    model: &mut M,
    varmap: &VarMap,
    replicas: &mut [(M, VarMap)],
    roots: &[Dataset],
) -> Result<Vec<(String, TrainReport)>> {
    let stages = M::stages();
    if !(args.stage1_share > 0.0 && args.stage1_share < 1.0) && stages.len() > 1 {
        bail!(
            "--stage1-share must be in (0, 1), got {}",
            args.stage1_share
        );
    }
    let only = match &args.only_stage {
        None => None,
        Some(name) => Some(stages.iter().position(|s| s == name).with_context(|| {
            format!(
                "--only-stage {name:?}: {} trains in stages {}",
                M::NAME,
                stages.join(", ")
            )
        })?),
    };
    let mut reports = Vec::new();
    for (i, stage) in stages.iter().enumerate() {
        if only.is_some_and(|o| o != i) {
            continue;
        }
        // Two stages: stage 1 gets `stage1_share` of both budgets, stage 2 the rest; one stage alone gets all.
        let share = match (stages.len(), i, only) {
            (1, _, _) | (_, _, Some(_)) => 1.0,
            (_, 0, None) => args.stage1_share,
            _ => 1.0 - args.stage1_share,
        };
        let steps = ((args.steps as f64 * share).round() as usize).max(1);
        let opts = TrainOptions {
            steps,
            minutes: args.minutes.map(|m| m * share),
            batch_size: args.batch_size,
            lr: args.lr,
            weight_decay: args.weight_decay,
            warmup_steps: args.warmup.min(steps / 2),
            val_every: args.val_every,
            val_pairs: 16,
            augment: Augment {
                rotate: !args.no_augment,
                nocs_noise: if args.no_augment {
                    0.0
                } else {
                    args.nocs_noise
                },
            },
            max_stride: args.max_stride,
            seed: args.seed,
        };
        model.set_stage(i);
        for (r, _) in replicas.iter_mut() {
            r.set_stage(i);
        }
        if stages.len() > 1 {
            eprintln!(
                "stage {} of {}: {stage} ({steps} steps)",
                i + 1,
                stages.len()
            );
        }
        let report = train_with_progress(model, varmap, replicas, roots, &opts, stage)?;
        reports.push((stage.to_string(), report));
    }
    Ok(reports)
}

/// One stage of training with a progress bar (plain lines with the loss terms when stderr is no terminal).
fn train_with_progress<M: Zoo>(
    model: &M,
    varmap: &VarMap,
    replicas: &[(M, VarMap)],
    roots: &[Dataset],
    opts: &TrainOptions,
    stage: &str,
) -> Result<TrainReport> {
    let bar = common::progress(opts.steps as u64, "steps", format!("train {stage}"))?;
    let mut last_val = f32::NAN;
    let report = train_data_parallel(model, varmap, replicas, roots, opts, |p| {
        if let Some(v) = p.val_loss {
            last_val = v;
        }
        if bar.is_hidden() && (p.step % 25 == 0 || p.val_loss.is_some()) {
            // No terminal (a log file): one plain line now and then, with the loss terms.
            let terms: Vec<String> = p.terms.iter().map(|(n, v)| format!("{n} {v:.4}")).collect();
            eprintln!(
                "{stage} step {}/{} {:.0}s loss {:.4} ({}) val {:.4} lr {:.1e}",
                p.step,
                p.steps,
                p.elapsed_s,
                p.loss,
                terms.join(", "),
                last_val,
                p.lr
            );
        }
        bar.set_position(p.step as u64);
        bar.set_message(format!(
            "loss {:.4} val {:.4} lr {:.1e}",
            p.loss, last_val, p.lr
        ));
    })?;
    bar.finish();
    Ok(report)
}

/// The model card's metrics: tracking on the roots' test split (the val split where a root has none), and how.
fn measure<M: Zoo>(args: &Args, model: &M, roots: &[Dataset]) -> Result<(Option<Summary>, String)> {
    let mut tracker = model.clone();
    tracker.set_surface_extraction(true);
    let sizes = tracker
        .sizes()
        .context("a trained model has fixed per-frame sizes")?;
    let topts = TrackOptions {
        gt: GtCorrespondence::NearestNocs,
        ..TrackOptions::default()
    }
    .with_sizes(sizes);
    let mut records = Vec::new();
    let mut split_used = "test";
    let mut videos_used = 0;
    if args.eval_videos > 0 {
        for ds in roots {
            let mut vids = ds.split_videos(Split::Test);
            if vids.is_empty() {
                split_used = "val";
                vids = ds.split_videos(Split::Val);
            }
            for v in vids.into_iter().take(args.eval_videos) {
                match track_video(ds, v, &mut tracker, &topts) {
                    Ok(run) => {
                        records.extend(run.records);
                        videos_used += 1;
                    }
                    Err(e) => eprintln!("skipping video {}: {e}", v.video_id),
                }
            }
        }
    }
    let summary = (!records.is_empty()).then(|| gaptdar::metrics::Report::new(records).summary);
    let protocol = format!(
        "Tracked {videos_used} {split_used}-split video(s) from GT first-frame NOCS (noise 0), GarmentTracking's protocol (nearest GT NOCS sample), {} points, {} queries.",
        sizes.num_points, sizes.num_mesh_queries
    );
    Ok((summary, protocol))
}

/// One model-card line per training root: path, provenance attrs, videos, frames, instances.
fn data_lines(args: &Args, roots: &[Dataset]) -> Vec<String> {
    let mut data: Vec<String> = roots
        .iter()
        .map(|r| {
            let attrs = serde_json::Value::Object(r.root_attrs());
            format!(
                "`{}`: {} videos, {} frames, {} instances; provenance {}",
                r.root().display(),
                r.videos().len(),
                r.len(),
                r.instances().len(),
                attrs
            )
        })
        .collect();
    if let Some(note) = &args.data_note {
        data.push(note.clone());
    }
    data
}

/// This run's command line, as the model card records it.
fn command_line() -> String {
    let command = std::env::args()
        .map(|a| if a.contains(' ') { format!("'{a}'") } else { a })
        .collect::<Vec<_>>()
        .join(" ");
    format!(
        "cargo run --release --example train -- {}",
        command.split_once(' ').map_or("", |c| c.1)
    )
}
