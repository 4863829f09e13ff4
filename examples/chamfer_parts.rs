//! Splits D_chamf into its two directions per model and root: accuracy (mean distance of a predicted query to the
//! GT surface samples) and completeness (mean distance of a GT sample to the predictions). A model whose
//! predictions sit on the surface but bunch up has a small first and a large second term; D_chamf is their mean.
//! Completeness is split once more by where the GT sample lies: within 1.5 cm of an observed input point
//! (visible) or not (hidden: under another layer or turned away), pooled over every sample of every frame; and the
//! hidden samples' completeness once more in the plane of the GT garment (its SVD plane, the same for every model):
//! what is left of the hidden term when depth along the normal does not count.
//! Used for the GaPT-DAR Chamfer term (docs/gaptdar.md, "Chamfer term").
//!
//! ```text
//! cargo run --release --example chamfer_parts -- --models gaptdar-shirt,garmenttracking-shirt,nn-propagation \
//!     --data out/G6-2000/data/shirt-folding/Tshirt --data out/G6-2000/data/shirt-flattening/Tshirt
//! ```

mod common;

use anyhow::{Context, Result};
use clap::Parser;
use gaptdar::data::Dataset;
use gaptdar::geom::knn::{NearestNeighbors, PlaneNearestNeighbors};
use gaptdar::geom::plane::Plane;
use gaptdar::metrics::chamfer_directed;
use gaptdar::models::load_tracker_with;
use gaptdar::track::track_video;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    about = "D_chamf's two directions (accuracy, completeness) per model on the videos of data roots"
)]
struct Args {
    /// Data roots (all their videos are tracked), e.g. those an `eval` run leaves under OUT/data/.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Comma-separated checkpoint names or paths, or nn-propagation.
    #[arg(long, value_delimiter = ',', required = true)]
    models: Vec<String>,
    /// The input-sampling seed: `eval` uses its `--seed` (2000 by default), so this matches its rows.
    #[arg(long, default_value_t = 2000)]
    seed: u64,
    /// Inference overrides for every model, as `eval --inference` (e.g. '{"coverage_iters": 0}').
    #[arg(long)]
    inference: Option<String>,
    /// Run on the CPU even when built with CUDA.
    #[arg(long)]
    cpu: bool,
}

/// A GT sample this close (metres) to an observed point counts as visible (docs/gaptdar.md, session 10's split).
const VISIBLE_M: f64 = 0.015;

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let device = common::device(args.cpu)?;
    let overrides = common::inference_overrides(args.inference.as_deref())?;
    println!("| data | model | frames | accuracy (cm) | completeness (cm) | visible | hidden | hidden, in the plane | visible share | D_chamf (cm) | D_corr (cm) |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for root in &args.data {
        let ds = Dataset::open(root).with_context(|| format!("opening {}", root.display()))?;
        for name in &args.models {
            let mut tracker = load_tracker_with(name, &device, &overrides)
                .with_context(|| format!("model {name}"))?;
            let opts = common::track_options(tracker.as_ref(), 0, 1.0, false, args.seed);
            let (mut acc, mut comp, mut corr, mut frames) = (0.0, 0.0, 0.0, 0usize);
            // (sum of distances, samples) of the visible and the hidden GT samples
            let (mut visible, mut hidden) = ((0.0, 0usize), (0.0, 0usize));
            let mut hidden_in_plane = 0.0;
            for v in ds.videos() {
                let run = track_video(&ds, v, tracker.as_mut(), &opts)?;
                for (f, r) in run.frames.iter().zip(&run.records) {
                    acc += chamfer_directed(&f.prediction.mesh_points, &f.gt_mesh_points)?;
                    corr += r.d_corr;
                    frames += 1;
                    let observed = NearestNeighbors::new(&f.input.points)?;
                    let predicted = NearestNeighbors::new(&f.prediction.mesh_points)?;
                    // (a, b) in the GT garment's SVD plane
                    let plane = Plane::svd(&f.gt_mesh_points)?;
                    let flat = |p: &[[f32; 3]]| -> Vec<[f32; 2]> {
                        plane.project(p).iter().map(|q| [q[0], q[1]]).collect()
                    };
                    let gt_flat = flat(&f.gt_mesh_points);
                    let predicted_flat =
                        PlaneNearestNeighbors::new(&flat(&f.prediction.mesh_points))?;
                    // completeness = chamfer_directed(gt → predictions), its terms split by visibility
                    let mut frame_comp = 0.0;
                    for (&g, &g_flat) in f.gt_mesh_points.iter().zip(&gt_flat) {
                        let d = predicted.nearest(g).1;
                        frame_comp += d;
                        let part = if observed.nearest(g).1 <= VISIBLE_M {
                            &mut visible
                        } else {
                            hidden_in_plane += predicted_flat.nearest(g_flat).1;
                            &mut hidden
                        };
                        part.0 += d;
                        part.1 += 1;
                    }
                    comp += frame_comp / f.gt_mesh_points.len() as f64;
                }
            }
            anyhow::ensure!(frames > 0, "{}: no tracked frames", root.display());
            let cm = |s: f64| 100.0 * s / frames as f64;
            let mean_cm = |(sum, n): (f64, usize)| 100.0 * sum / n.max(1) as f64;
            println!(
                "| {} | {name} | {frames} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.0} % | {:.2} | {:.2} |",
                root.display(),
                cm(acc),
                cm(comp),
                mean_cm(visible),
                mean_cm(hidden),
                mean_cm((hidden_in_plane, hidden.1)),
                100.0 * visible.1 as f64 / (visible.1 + hidden.1).max(1) as f64,
                cm(0.5 * (acc + comp)),
                cm(corr)
            );
        }
    }
    Ok(())
}
