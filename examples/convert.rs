//! Converts an official PyTorch Lightning checkpoint of the released GarmentTracking or GarmentNets code into a
//! checkpoint folder of this crate (`config.json` with the model's `released()` preset, `model.safetensors`, a
//! model card saying where the weights came from); docs/compatibility.md.
//!
//! ```text
//! cargo run --release --example convert -- --model garmenttracking --from official.ckpt \
//!     --out checkpoints/garmenttracking-official
//! cargo run --release --example convert -- --model garmentnets --from Tshirt_pipeline.ckpt \
//!     --out checkpoints/garmentnets-official-tshirt
//! cargo run --release --example track -- --model garmenttracking --checkpoint checkpoints/garmenttracking-official
//! ```

mod common;

use anyhow::{bail, Context};
use clap::{Parser, ValueEnum};
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum)]
enum Released {
    /// xiaoxiaoxh/GarmentTracking (`GarmentTrackingPipeline`).
    Garmenttracking,
    /// columbia-ai-robotics/garmentnets (the stage-2 `ConvImplicitWNFPipeline`, which holds stage 1).
    Garmentnets,
}

#[derive(Parser)]
#[command(about = "Convert an official GarmentTracking / GarmentNets Lightning checkpoint (.ckpt)")]
struct Args {
    /// Which released model the checkpoint holds.
    #[arg(long, value_enum)]
    model: Released,
    /// The Lightning checkpoint (.ckpt).
    #[arg(long)]
    from: PathBuf,
    /// The checkpoint folder to write.
    #[arg(long)]
    out: PathBuf,
    /// GarmentTracking only: mesh queries per frame of the tracking protocol (6000 released).
    #[arg(long)]
    num_mesh_queries: Option<usize>,
    /// Overwrite an existing `--out`.
    #[arg(long)]
    force: bool,
}

fn main() -> std::process::ExitCode {
    common::run(|| {
        let a = Args::parse();
        if a.out.join("model.safetensors").exists() && !a.force {
            bail!(
                "{} already holds a checkpoint (--force to overwrite)",
                a.out.display()
            );
        }
        let ckpt = match a.model {
            Released::Garmenttracking => {
                gaptdar::models::garmenttracking::released::convert_checkpoint(
                    &a.from,
                    &a.out,
                    a.num_mesh_queries,
                )
            }
            Released::Garmentnets => {
                gaptdar::models::garmentnets::released::convert_checkpoint(&a.from, &a.out)
            }
        }
        .with_context(|| format!("converting {}", a.from.display()))?;
        println!("wrote {}", ckpt.dir.display());
        Ok(())
    })
}
