//! What the examples share: the device choice, command-line values for the library's enums (models, categories,
//! tasks, presets), `--tracing`, and inference overrides. Each example includes it with `mod common;`.

#![allow(dead_code)] // each example uses a part

use anyhow::{Context, Result};
use candle_core::Device;
use clap::builder::PossibleValue;
use clap::ValueEnum;
use gaptdar::data::{Category, Task};
use gaptdar::models::ModelKind;
use std::sync::LazyLock;

/// mimalloc for every example: candle allocates a fresh buffer per op, and glibc's malloc hands large ones back to
/// the kernel, which zeroes new pages on the next (docs/benchmarks.md, "First profile for issue 16").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Runs an example's body. On error: one line `error: <what failed>: <cause>: …` on stderr (the whole cause chain,
/// no backtrace — set `GAPTDAR_BACKTRACE=1` for one) and exit code 1. `RUST_BACKTRACE` alone does not turn user
/// errors into backtraces (anyhow would print one whenever it is set); panics still honour it.
pub fn run(body: impl FnOnce() -> Result<()>) -> std::process::ExitCode {
    keep_freed_memory();
    one_candle_thread();
    match body() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if std::env::var_os("GAPTDAR_BACKTRACE").is_some_and(|v| v != "0") {
                eprintln!("{}", e.backtrace());
            }
            std::process::ExitCode::FAILURE
        }
    }
}

/// `CANDLE_NUM_THREADS=1` unless set: candle's element-wise pool busy-waits between ops, and `.cargo/config.toml`
/// sets it only for what runs through cargo. A binary run directly (a stripped example on another machine) took
/// 16.0 s for a GarmentTracking `tiny` step without it and 3.4 s with it, beside a training run (docs/benchmarks.md,
/// "Second profile for issue 16"). Called first in `main`, before candle creates its pool.
fn one_candle_thread() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// mimalloc's `mi_option_purge_delay` (index 15 of `mi_option_e` in mimalloc v3's `mimalloc.h`; libmimalloc-sys
/// 0.1.49 names no constant for it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Tells mimalloc never to hand freed memory back to the kernel (`purge_delay = -1`) unless `MIMALLOC_PURGE_DELAY`
/// is set: a training step frees and reallocates the same large buffers every step, and purged pages come back as
/// fresh (transparent huge) pages the kernel zeroes — 23 % of a GarmentTracking `tiny` step in `perf`, and the step
/// 30 % faster without it, for 5 % more peak RSS (docs/benchmarks.md, "Second profile for issue 16").
fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: mi_option_set only stores the option's value; it is safe to call at any time.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

#[allow(unused_imports)]
pub use gaptdar::output::OutDir;

/// The checkpoint `--model` and `--checkpoint` name: the given one, or `<model>-<category>` (the bundled
/// checkpoint), or the baseline's name; a checkpoint for the non-learned baseline is refused.
pub fn checkpoint_name(
    model: ModelKind,
    checkpoint: Option<&str>,
    category: Category,
) -> Result<String> {
    Ok(match (checkpoint, model) {
        (Some(_), ModelKind::NnPropagation) => anyhow::bail!(
            "--model nn-propagation has no checkpoint; leave out --checkpoint (or name the model)"
        ),
        (Some(c), _) => c.to_string(),
        (None, ModelKind::NnPropagation) => ModelKind::NnPropagation.name().into(),
        (None, m) => format!("{m}-{}", category.slug()),
    })
}

/// The examples' one progress-bar style (generate, train, eval): what runs, a bar, done / total in `unit`, the
/// elapsed time, the ETA, and a message.
pub fn progress(len: u64, unit: &str, prefix: impl Into<String>) -> Result<indicatif::ProgressBar> {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{elapsed_precise}} eta {{eta}} {{msg}}"
        ))?
        .progress_chars("=> "),
    );
    bar.set_prefix(prefix.into());
    Ok(bar)
}

/// The GPU when the crate is built with CUDA and one is present (unless `cpu`), else the CPU; printed once, as the
/// example's first line (`device: …`, with the reason when a CUDA build falls back to the CPU).
pub fn device(cpu: bool) -> Result<Device> {
    let (dev, note) = if cpu {
        (Device::Cpu, None)
    } else {
        gpu_or_cpu()
    };
    match note {
        Some(why) => eprintln!("device: {} (no CUDA device: {why})", describe(&dev)),
        None => eprintln!("device: {}", describe(&dev)),
    }
    Ok(dev)
}

/// CUDA device 0, or the CPU and why not. candle's `Device::cuda_if_available` fails rather than falling back when
/// the crate is built with CUDA on a machine without a GPU (or without a driver), hence the explicit probe.
#[cfg(feature = "cuda")]
fn gpu_or_cpu() -> (Device, Option<String>) {
    match Device::new_cuda(0) {
        Ok(d) => (d, None),
        Err(e) => (
            Device::Cpu,
            Some(e.to_string().lines().next().unwrap_or("").to_string()),
        ),
    }
}

/// Without the `cuda` feature there is no GPU to probe.
#[cfg(not(feature = "cuda"))]
fn gpu_or_cpu() -> (Device, Option<String>) {
    (Device::Cpu, None)
}

/// A device in words, for the first line of the examples and the model cards' hardware row.
pub fn describe(dev: &Device) -> String {
    match dev {
        Device::Cpu => match rayon::current_num_threads() {
            1 => "CPU, 1 thread".to_string(),
            n => format!("CPU, {n} threads"),
        },
        Device::Cuda(d) => cuda_name(d),
        Device::Metal(_) => "Metal GPU 0".to_string(),
    }
}

/// "CUDA GPU 0 (NVIDIA H100 80GB HBM3)": the name the driver reports.
#[cfg(feature = "cuda")]
fn cuda_name(d: &candle_core::CudaDevice) -> String {
    let ctx = d.cuda_stream().context().clone();
    match ctx.name() {
        Ok(name) => format!("CUDA GPU {} ({name})", ctx.ordinal()),
        Err(_) => format!("CUDA GPU {}", ctx.ordinal()),
    }
}

/// Without the `cuda` feature no CUDA device exists (candle's placeholder type).
#[cfg(not(feature = "cuda"))]
fn cuda_name<T>(_: &T) -> String {
    "CUDA GPU 0".to_string()
}

/// A library enum as a clap value: its variants from the library's own list, its names from the library.
macro_rules! value_enum {
    ($(#[$doc:meta])* $arg:ident($inner:ty), $all:expr, $name:expr) => {
        value_enum!($(#[$doc])* $arg($inner), $all, $name, |_| Vec::new());
    };
    ($(#[$doc:meta])* $arg:ident($inner:ty), $all:expr, $name:expr, $aliases:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub struct $arg(pub $inner);

        impl ValueEnum for $arg {
            fn value_variants<'a>() -> &'a [Self] {
                static ALL: LazyLock<Vec<$arg>> = LazyLock::new(|| $all.into_iter().map($arg).collect());
                &ALL
            }
            fn to_possible_value(&self) -> Option<PossibleValue> {
                let name: fn($inner) -> &'static str = $name;
                let aliases: fn($inner) -> Vec<&'static str> = $aliases;
                Some(PossibleValue::new(name(self.0)).aliases(aliases(self.0)))
            }
        }

        impl std::fmt::Display for $arg {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                let name: fn($inner) -> &'static str = $name;
                f.write_str(name(self.0))
            }
        }
    };
}

value_enum!(
    /// `--model`: gaptdar, garmenttracking, garmentnets, nn-propagation.
    ModelArg(ModelKind),
    ModelKind::ALL,
    ModelKind::name
);
value_enum!(
    /// `--category`: shirt, pants, top, skirt (or VR-Folding's names tshirt, trousers; give the argument
    /// `ignore_case = true` so that `Tshirt` matches too).
    CategoryArg(Category),
    Category::ALL,
    Category::slug,
    |c| c.names()[1..].to_vec()
);
value_enum!(
    /// `--task`: folding, flattening (or fold, flatten).
    TaskArg(Task),
    Task::ALL,
    Task::name,
    |t| t.names()[1..].to_vec()
);

/// `--preset`: the model's `Config::tiny()` (CPU) or `Config::paper()` (the released sizes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Preset {
    /// The CPU preset.
    Tiny,
    /// The released code's sizes.
    Paper,
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Preset::Tiny => "tiny",
            Preset::Paper => "paper",
        })
    }
}

/// Keeps the Chrome trace being written while alive (`--tracing`); the file is complete when it drops.
pub struct Tracing(Option<tracing_chrome::FlushGuard>);

/// With `on`, records the library's spans (model stages, loop steps) to `trace-<timestamp>.json` in the working
/// directory, for chrome://tracing or Perfetto.
pub fn tracing(on: bool) -> Tracing {
    if !on {
        return Tracing(None);
    }
    use tracing_subscriber::prelude::*;
    let (layer, guard) = tracing_chrome::ChromeLayerBuilder::new().build();
    // The crate's own spans only (its dependencies' events would drown them).
    let ours = tracing_subscriber::filter::filter_fn(|m| m.target().starts_with("gaptdar"));
    tracing_subscriber::registry()
        .with(layer.with_filter(ours))
        .init();
    eprintln!("tracing: spans go to trace-*.json in the working directory");
    Tracing(Some(guard))
}

/// The tracking options of a run — first-frame noise level, frame-keep ratio, GT protocol (`exact_gt`), seed —
/// at the tracker's own per-frame sizes, or the tiny presets' (1000 points, 2000 queries, 5 mm voxels) for the
/// non-learned baseline, which has none. Refined mesh NOCS are carried on the first step when the first frame is
/// noisy (GarmentTracking's protocol). Shared by `track` and `eval`; checked by the caller.
pub fn track_options(
    tracker: &dyn gaptdar::contracts::PoseTracker,
    noise: u32,
    frame_keep: f64,
    exact_gt: bool,
    seed: u64,
) -> gaptdar::track::TrackOptions {
    use gaptdar::track::{GtCorrespondence, TrackOptions};
    let opts = TrackOptions {
        noise_level: noise,
        frame_keep,
        max_refine_mesh_step: usize::from(noise > 0),
        gt: if exact_gt {
            GtCorrespondence::Exact
        } else {
            GtCorrespondence::NearestNocs
        },
        seed,
        ..TrackOptions::default()
    };
    match tracker.sizes() {
        Some(s) => opts.with_sizes(s),
        None => TrackOptions {
            num_points: 1000,
            num_mesh_queries: 2000,
            voxel_size: 0.005,
            ..opts
        },
    }
}

/// `--inference '{"key": value, ...}'`: the JSON object of inference overrides (`Null` when not given).
pub fn inference_overrides(arg: Option<&str>) -> Result<serde_json::Value> {
    let Some(text) = arg else {
        return Ok(serde_json::Value::Null);
    };
    let v: serde_json::Value =
        serde_json::from_str(text).with_context(|| format!("--inference {text:?} is not JSON"))?;
    anyhow::ensure!(
        v.is_object(),
        "--inference must be a JSON object such as '{{\"soft_decode_window\": 63}}', got {text}"
    );
    Ok(v)
}
