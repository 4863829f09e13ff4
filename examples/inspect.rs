//! Prints what a VR-Folding root holds: categories, videos, frames, grip intervals, points and vertices per frame.
//!
//! ```text
//! cargo run --release --example inspect -- ../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt
//! cargo run --release --example inspect -- vr_folding_dataset.zarr        # every category folder inside
//! ```

use clap::Parser;
use gaptdar::data::{Dataset, Split};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    about = "Summarise a VR-Folding zarr root (a category folder, or the folder holding several)"
)]
struct Args {
    /// A category root (…/Tshirt) or the dataset folder holding category roots.
    path: PathBuf,
    /// Print at most this many frames per video (all grip intervals are always printed).
    #[arg(long, default_value_t = 10)]
    max_frames: usize,
}

fn category_roots(path: &Path) -> Vec<PathBuf> {
    if path.join("samples").is_dir() {
        return vec![path.to_path_buf()];
    }
    let mut roots: Vec<PathBuf> = std::fs::read_dir(path)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("samples").is_dir())
        .collect();
    roots.sort();
    if roots.is_empty() {
        roots.push(path.to_path_buf());
    }
    roots
}

fn inspect(root: &Path, max_frames: usize) -> gaptdar::Result<()> {
    let ds = Dataset::open(root)?;
    let cat = ds
        .category()
        .map_or("unknown".to_string(), |c| format!("{c} ({})", c.slug()));
    let ids = ds.grip_interval_ids()?;
    say!("{}", root.display());
    say!(
        "  category {cat}: {} videos, {} frames, {} instances ({} in interval)",
        ds.videos().len(),
        ds.len(),
        ds.instances().len(),
        ids.iter().filter(|&&i| i >= 0).count()
    );
    let [lo, hi] = ds.canonical_aabb();
    say!("  canonical AABB  min {lo:?}  max {hi:?}");
    for split in [Split::Train, Split::Val, Split::Test] {
        say!(
            "  split {split:?}: {} instances, {} frames",
            ds.split_instances(split).len(),
            ds.split_frames(split)?.len()
        );
    }
    for video in ds.videos() {
        let intervals = ds.grip_intervals(video)?;
        let shown: Vec<String> = intervals
            .iter()
            .map(|r| format!("{}..={}", &ds.keys()[r.start], &ds.keys()[r.end - 1]))
            .collect();
        say!(
            "  video {}: {} frames, grip intervals [{}]",
            video.video_id,
            video.frames.len(),
            shown.join(", ")
        );
        for i in video.frames.clone().take(max_frames) {
            let f = ds.read_frame(i)?;
            say!(
                "    {}  points {:>6} (garment {:>6})  verts {:>5}  faces {:>5}  grips L{:?} R{:?}  interval {}",
                f.key,
                f.points.len(),
                f.foreground().len(),
                f.mesh.verts.len(),
                f.mesh.faces.len(),
                f.left_grip,
                f.right_grip,
                ids[i]
            );
        }
        if video.frames.len() > max_frames {
            say!("    … {} more", video.frames.len() - max_frames);
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    for root in category_roots(&args.path) {
        if let Err(e) = inspect(&root, args.max_frames) {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    }
    ExitCode::SUCCESS
}

/// `println!` that ends the program quietly when stdout is closed (`inspect … | head`).
macro_rules! say {
    ($($t:tt)*) => {{
        use std::io::Write;
        if writeln!(std::io::stdout().lock(), $($t)*).is_err() {
            std::process::exit(0);
        }
    }};
}
use say;
