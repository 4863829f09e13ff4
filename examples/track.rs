//! Tracks a garment video with a checkpoint and reports the metrics, pictures and PLY files.
//!
//! With no arguments: generates a short synthetic Shirt folding video (fixed seed, an instance the bundled
//! checkpoint never saw), tracks it with `checkpoints/garmenttracking-shirt`, prints a per-frame table and a
//! summary, and writes `out/track/` (metrics.json, a labelled PNG per frame, a contact sheet, errors.png — the
//! per-frame D_corr / D_chamf / D_nocs, with `--baseline` also the nn-propagation baseline's — PLY predictions).
//!
//! ```text
//! cargo run --release --example track
//! cargo run --release --example track -- --data vr_folding_dataset.zarr/Tshirt --video 000012 --noise 1
//! ```

mod common;

use anyhow::{Context, Result};
use clap::Parser;
use common::{CategoryArg, ModelArg, TaskArg};
use gaptdar::contracts::PoseTracker;
use gaptdar::data::{Category, Dataset, Task};
use gaptdar::models::{load_tracker_with, ModelKind};
use gaptdar::track::{track_video, TrackRun};
use gaptdar::viz;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    about = "Track a garment video with a gaptdar checkpoint",
    allow_negative_numbers = true
)]
struct Args {
    /// Model (nn-propagation: the non-learned baseline, no checkpoint).
    #[arg(long, default_value = "garmenttracking")]
    model: ModelArg,
    /// Checkpoint name or folder (default: <model>-<category>).
    #[arg(long)]
    checkpoint: Option<String>,
    /// Garment category of the generated video and of the default checkpoint.
    #[arg(long, default_value = "shirt", ignore_case = true)]
    category: CategoryArg,
    /// Task of the generated video (default: folding), or the task a --data root holds (VR-Folding roots do not
    /// record it; only the printed label and metrics.json's "task" use it).
    #[arg(long, ignore_case = true)]
    task: Option<TaskArg>,
    /// Read this VR-Folding category root instead of generating a video.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Video id in --data (default: the first test-split video, else the first video).
    #[arg(long)]
    video: Option<String>,
    /// First-frame noise level 0–3 (GaPT-DAR Table 3).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=3))]
    noise: u32,
    /// Fraction of frames kept (1, 1/2, 1/4, …).
    #[arg(long, default_value_t = 1.0)]
    frame_keep: f64,
    /// Frames of the generated video.
    #[arg(long, default_value_t = 24)]
    frames: usize,
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Score against exact correspondences instead of GarmentTracking's nearest-GT-NOCS protocol.
    #[arg(long)]
    exact_gt: bool,
    #[arg(long, default_value = "out/track")]
    out: PathBuf,
    /// Skip GarmentNets' surface reconstruction (64³ decode and marching cubes each frame, ≈ 0.1 s on 2 cores).
    #[arg(long)]
    no_surface: bool,
    /// Run on the CPU even when built with CUDA.
    #[arg(long)]
    cpu: bool,
    /// Override the checkpoint's inference options, a JSON object (e.g. '{"soft_decode_window": 63}' or, for
    /// GaPT-DAR, '{"projection": "svd"}'); config.json's "inference" lists them.
    #[arg(long)]
    inference: Option<String>,
    /// Record the library's spans to trace-*.json (chrome://tracing, Perfetto).
    #[arg(long)]
    tracing: bool,
    /// Also track the video with the nn-propagation baseline and draw its curves (dashed) in errors.png.
    #[arg(long)]
    baseline: bool,
    /// Also write a Rerun recording of the run here (open it with `rerun FILE.rrd`); needs the `rerun` feature
    /// (`cargo run --release --features rerun --example track -- --rerun out/track.rrd`).
    #[arg(long)]
    rerun: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let _trace = common::tracing(args.tracing);
    let t0 = std::time::Instant::now();
    let category = args.category.0;
    let task = args.task.map_or(Task::Folding, |t| t.0);
    if args.rerun.is_some() && !cfg!(feature = "rerun") {
        anyhow::bail!(
            "--rerun needs the rerun feature: cargo run --release --features rerun --example track -- --rerun FILE.rrd"
        );
    }
    if let Some(path) = &args.rerun {
        let parent = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        anyhow::ensure!(
            parent.is_dir(),
            "--rerun {}: the folder {} does not exist",
            path.display(),
            parent.display()
        );
    }
    let dev = common::device(args.cpu)?;
    let name = common::checkpoint_name(args.model.0, args.checkpoint.as_deref(), category)?;
    let overrides = common::inference_overrides(args.inference.as_deref())?;
    let mut model = load_tracker_with(&name, &dev, &overrides).with_context(|| {
        format!(
            "loading {name}; train a checkpoint with `cargo run --release --example train -- --model {} --preset tiny --data ROOT --out my-checkpoint` and pass `--checkpoint my-checkpoint`",
            args.model
        )
    })?;
    eprintln!("model: {} ({name})", model.name());
    // Every option is checked before any data is generated.
    let opts = common::track_options(
        model.as_ref(),
        args.noise,
        args.frame_keep,
        args.exact_gt,
        args.seed,
    );
    opts.validate()?;
    anyhow::ensure!(
        args.frames >= 2,
        "--frames {} : a video needs at least 2 frames",
        args.frames
    );
    let out = common::OutDir::create(&args.out, true)?;
    let ds = dataset(&args, out.path(), category, task)?;
    // What the labels say: a --data root names its own category; its task only where --task gives it.
    let (category, task) = match &args.data {
        Some(_) => (ds.category().unwrap_or(category), args.task.map(|t| t.0)),
        None => (category, Some(task)),
    };
    let scene = Scene {
        category,
        task,
        label: match task {
            Some(task) => format!("{category} {task}"),
            None => format!("{category} ({})", ds.root().display()),
        },
    };
    let video = match &args.video {
        Some(id) => ds
            .videos()
            .iter()
            .find(|v| &v.video_id == id)
            .with_context(|| format!("no video {id}"))?,
        None => ds
            .split_videos(gaptdar::data::Split::Test)
            .first()
            .copied()
            .or(ds.videos().first())
            .context("the root holds no video")?,
    };
    if args.data.is_none() && gaptdar::track::tracked_frames(&ds, video, &opts)?.len() < 2 {
        // The scripts grip the garment a few frames in: say how long a video must be.
        let first = ds.grip_interval_ids()?.iter().position(|&i| i >= 0);
        anyhow::bail!(
            "the generated {}-frame video has fewer than 2 frames inside grip intervals{}",
            args.frames,
            first.map_or(String::new(), |g| format!(
                " (gripping starts at frame {g}): use --frames {} or more",
                g + 2
            ))
        );
    }
    // Models that reconstruct a surface (GarmentNets' marching cubes) draw it in a fourth panel.
    model.set_surface_extraction(!args.no_surface);
    let run = track_video(&ds, video, model.as_mut(), &opts)?;
    // The baseline on the same video and frames, with its own input sizes.
    if args.baseline && args.model.0 == ModelKind::NnPropagation {
        eprintln!("--baseline: the model is the nn-propagation baseline already; tracking it once");
    }
    let baseline = if args.baseline && args.model.0 != ModelKind::NnPropagation {
        let mut nn = gaptdar::models::load_tracker(gaptdar::models::NN_PROPAGATION, &dev)?;
        let nn_opts = common::track_options(
            nn.as_ref(),
            args.noise,
            args.frame_keep,
            args.exact_gt,
            args.seed,
        );
        let b = track_video(&ds, video, nn.as_mut(), &nn_opts)?;
        let s = b.report().summary;
        println!(
            "baseline {}: D_nocs {:.2} cm, D_chamf {:.2} cm, D_corr {:.2} cm",
            nn.name(),
            s.d_nocs_cm,
            s.d_chamf_cm,
            s.d_corr_cm
        );
        Some(b)
    } else {
        None
    };
    report(
        &run,
        baseline.as_ref(),
        model.as_ref(),
        &name,
        &scene,
        out.path(),
    )?;
    draw(&ds, video, &run, out.path())?;
    let mut runs = vec![(run.model.as_str(), run.records.as_slice())];
    if let Some(b) = &baseline {
        runs.push((b.model.as_str(), b.records.as_slice()));
    }
    let title = format!(
        "{} on {}, video {}: per-frame errors{}",
        run.model,
        scene.label,
        run.video_id,
        if baseline.is_some() {
            " (dashed: baseline)"
        } else {
            ""
        }
    );
    viz::save_png(
        &gaptdar::plot::errors_chart(&title, &runs)?,
        &out.path().join("errors.png"),
    )?;
    // Before the commit: the generated video lives in the output folder until then.
    #[cfg(feature = "rerun")]
    if let Some(path) = &args.rerun {
        // Written beside and renamed: a failed run leaves no half recording.
        let partial = path.with_extension("rrd.partial");
        let written = gaptdar::viz::rerun::save_run(&partial, &run, Some(&ds)).and_then(|()| {
            std::fs::rename(&partial, path).map_err(|e| gaptdar::Error::io(path, e))
        });
        if written.is_err() {
            let _ = std::fs::remove_file(&partial);
        }
        written?;
        println!(
            "wrote the Rerun recording {} (open it with `rerun {}`)",
            path.display(),
            path.display()
        );
    }
    out.commit()?;
    println!(
        "wrote {}/{{metrics.json, errors.png, frame_*.png, contact_sheet.png, pred_*.ply}} (panels: input coloured by predicted NOCS | predicted complete garment | ground truth [| GaPT-DAR's plane view] [| GarmentNets' reconstructed surface, also surface_*.ply]) in {:.1} s",
        args.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// What the tracked video shows, for the labels and metrics.json.
struct Scene {
    category: Category,
    /// `None` for a `--data` root without `--task` (VR-Folding roots do not record it).
    task: Option<Task>,
    /// "shirt folding", or the category and the root's path.
    label: String,
}

/// The video's root: `--data`, or one video generated now into `<out>/data` (a seed the training data never used).
fn dataset(args: &Args, out: &Path, category: Category, task: Task) -> Result<Dataset> {
    if let Some(root) = &args.data {
        return Ok(Dataset::open(root)?);
    }
    let mut g = gaptdar::synth::GenConfig::new(category, task);
    g.frames = args.frames;
    g.seed = args.seed;
    let video = gaptdar::synth::generate_video(&g, 0, None)?;
    let generated = out.join("data").join(category.dataset_name());
    if generated.exists() {
        std::fs::remove_dir_all(&generated)?;
    }
    gaptdar::synth::output::write_root(&generated, category, &[video])?;
    println!(
        "generated a {task} video of an unseen {category} ({} frames, seed {})",
        args.frames, args.seed
    );
    Ok(Dataset::open(&generated)?)
}

/// The per-frame table and summary on stdout, and `metrics.json` (with the baseline's summary under
/// `"baseline"` where `--baseline` tracked it).
fn report(
    run: &TrackRun,
    baseline: Option<&TrackRun>,
    model: &dyn PoseTracker,
    checkpoint: &str,
    scene: &Scene,
    out: &Path,
) -> Result<()> {
    let report = run.report();
    println!(
        "{:<28} {:>9} {:>11} {:>10}",
        "frame", "D_nocs cm", "D_chamf cm", "D_corr cm"
    );
    for r in &report.records {
        // GaPT-DAR: the projection plane's angle to the frame's GT plane
        let plane = r
            .plane_angle_deg
            .map(|a| {
                let out = r.queries_outside.unwrap_or(0);
                format!("  plane {a:>5.1}° off GT, {out} queries outside the depth grid")
            })
            .unwrap_or_default();
        println!(
            "{:<28} {:>9.2} {:>11.2} {:>10.2}{plane}",
            r.key,
            100.0 * r.d_nocs,
            100.0 * r.d_chamf,
            100.0 * r.d_corr
        );
    }
    let s = &report.summary;
    let acc = |k: &str| s.accuracy.get(k).copied().unwrap_or(f64::NAN);
    println!(
        "\n{} on {} ({} frames, GT: {:?}): D_nocs {:.2} cm, D_chamf {:.2} cm, D_corr {:.2} cm, A@3cm {:.2}, A@5cm {:.2}, A@10cm {:.2}, {:.1} frames/s",
        model.name(),
        scene.label,
        s.frames,
        run.gt,
        s.d_nocs_cm,
        s.d_chamf_cm,
        s.d_corr_cm,
        acc("A@3cm"),
        acc("A@5cm"),
        acc("A@10cm"),
        run.fps()
    );
    if let Some(c) = s.surface_chamf_cm {
        println!("reconstructed surface (marching cubes, warped): Chamfer distance to the GT mesh {c:.2} cm");
    }
    if let Some(a) = s.plane_angle_deg {
        println!("projection plane: {a:.1}° from the GT plane on average");
    }
    let mut metrics = serde_json::json!({
        "model": model.name(),
        "checkpoint": checkpoint,
        "category": scene.category.slug(),
        "task": scene.task.map(|t| t.to_string()),
        "video": run.video_id,
        "frames": s.frames,
        "gt": run.gt,
        "units": {"D_nocs": "cm", "D_chamf_cm": "cm", "D_corr_cm": "cm", "A_*": "fraction of frames", "fps": "tracker steps per second"},
        "fps": run.fps(),
        "records": report.records,
    });
    if let serde_json::Value::Object(m) = &mut metrics {
        m.extend(s.metric_fields());
        if let Some(b) = baseline {
            let mut fields = serde_json::Map::new();
            fields.insert("model".into(), b.model.clone().into());
            fields.extend(b.report().summary.metric_fields());
            m.insert("baseline".into(), fields.into());
        }
    }
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)? + "\n",
    )?;
    Ok(())
}

/// A labelled PNG per frame (and the model-specific panels), the contact sheet, PLY predictions and surfaces.
fn draw(ds: &Dataset, video: &gaptdar::data::Video, run: &TrackRun, out: &Path) -> Result<()> {
    // One view for the whole video, fit to the GT mesh of all its frames (the same for every model).
    let mut gt = Vec::new();
    for i in video.frames.clone() {
        gt.extend(ds.read_frame(i)?.mesh.verts);
    }
    let view = viz::VideoView::fit(&gt)?;
    let mut panels = Vec::new();
    for (i, (f, r)) in run.frames.iter().zip(&run.records).enumerate() {
        let caption = viz::FrameCaption {
            model: &run.model,
            step: i,
            steps: run.frames.len(),
        };
        let img = viz::frame_picture(f, r, &view, caption)?;
        if let Some(surface) = &f.prediction.surface {
            gaptdar::geom::io::write_ply_ascii(
                &out.join(format!("surface_{i:03}.ply")),
                &gaptdar::geom::TriMesh {
                    verts: surface.verts.clone(),
                    faces: surface.faces.clone(),
                },
            )?;
        }
        viz::save_png(&img, &out.join(format!("frame_{i:03}.png")))?;
        let cols: Vec<[u8; 3]> = f.mesh_nocs.iter().map(|&n| viz::nocs_color(n)).collect();
        viz::write_ply_points(
            &out.join(format!("pred_{i:03}.ply")),
            &f.prediction.mesh_points,
            &cols,
        )?;
        panels.push(img);
    }
    viz::save_png(
        &viz::contact_sheet(&panels, 6)?,
        &out.join("contact_sheet.png"),
    )?;
    Ok(())
}
