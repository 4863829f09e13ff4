//! Times the winding-number field of a garment-sized mesh on VR-Folding's grid, exact against the tree at several
//! β and expansion orders, with the error of each against the exact sum on a subsample of the grid; then the rest
//! of GarmentNets' mesh extraction on the field (marching cubes at 0.5, Gaussian gradient magnitude at σ = 0.5,
//! cap removal).
//!
//! ```text
//! cargo run --release --example bench_winding -- [--res 64] [--stride 8] [--full-exact]
//! ```
//! The mesh is synthetic: an open tube (a torso without its caps: two openings) of 64 × 35 vertices, 4352 faces,
//! elliptic, bent and wrinkled, inside [0.1, 0.9]³ — the size of a VR-Folding shirt (≈ 2.2k vertices, ≈ 4.3k faces).

mod common;

use std::time::Instant;

use anyhow::Result;
use clap::Parser;
use gaptdar::geom::marching_cubes::{
    gaussian_gradient_magnitude, marching_cubes, remove_faces_below, sample_floor_at,
};
use gaptdar::geom::winding::{winding_number_exact, WindingTree};
use gaptdar::geom::TriMesh;
use rayon::prelude::*;

#[derive(Parser)]
struct Args {
    /// Grid points per axis.
    #[arg(long, default_value_t = 64)]
    res: usize,
    /// The exact sum is evaluated on every `stride`-th grid point (in flat index order) for the error columns.
    #[arg(long, default_value_t = 8)]
    stride: usize,
    /// Also time the exact sum on the whole grid (≈ 30 s on 2 cores at res 64).
    #[arg(long)]
    full_exact: bool,
}

/// The synthetic garment: `around × rings` vertices, an open tube along y.
fn tube(around: usize, rings: usize) -> TriMesh {
    let mut verts = Vec::with_capacity(around * rings);
    for j in 0..rings {
        let v = j as f32 / (rings - 1) as f32;
        for i in 0..around {
            let a = 2.0 * std::f32::consts::PI * i as f32 / around as f32;
            let wrinkle = 1.0 + 0.06 * (5.0 * a + 7.0 * v).sin();
            let (rx, rz) = (0.28 * wrinkle, 0.14 * wrinkle);
            let bend = 0.12 * (std::f32::consts::PI * v).sin();
            verts.push([
                0.5 + rx * a.cos() + bend,
                0.1 + 0.8 * v,
                0.5 + rz * a.sin() + 0.05 * (3.0 * v).cos(),
            ]);
        }
    }
    let mut faces = Vec::with_capacity(2 * around * (rings - 1));
    for j in 0..rings as u32 - 1 {
        for i in 0..around as u32 {
            let (a, b) = (
                j * around as u32 + i,
                j * around as u32 + (i + 1) % around as u32,
            );
            let (c, d) = (a + around as u32, b + around as u32);
            faces.push([a, c, b]);
            faces.push([b, c, d]);
        }
    }
    TriMesh { verts, faces }
}

fn grid(res: usize) -> Vec<[f32; 3]> {
    let h = 1.0 / (res - 1) as f64;
    (0..res * res * res)
        .map(|i| [i / (res * res), (i / res) % res, i % res].map(|c| (c as f64 * h) as f32))
        .collect()
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let mesh = tube(64, 35);
    let res = args.res;
    let points = grid(res);
    println!(
        "mesh: {} vertices, {} faces; grid {res}³ = {} points; {} rayon threads",
        mesh.verts.len(),
        mesh.faces.len(),
        points.len(),
        rayon::current_num_threads()
    );

    let sub: Vec<[f32; 3]> = points.iter().step_by(args.stride).copied().collect();
    let t = Instant::now();
    let exact_sub: Vec<f32> = sub
        .par_iter()
        .map(|&q| winding_number_exact(&mesh, q))
        .collect();
    let exact_sub_s = t.elapsed().as_secs_f64();
    let exact_full_s = if args.full_exact {
        let t = Instant::now();
        let full: Vec<f32> = points
            .par_iter()
            .map(|&q| winding_number_exact(&mesh, q))
            .collect();
        std::hint::black_box(full);
        Some(t.elapsed().as_secs_f64())
    } else {
        None
    };
    let exact_s = exact_full_s.unwrap_or(exact_sub_s * points.len() as f64 / sub.len() as f64);
    println!(
        "exact: {:.2} s on the {} subsample points; full grid {:.1} s ({})",
        exact_sub_s,
        sub.len(),
        exact_s,
        if exact_full_s.is_some() {
            "measured"
        } else {
            "extrapolated"
        }
    );

    println!();
    println!("| method | β | order | build ms | grid s | max abs err | mean abs err |");
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    println!(
        "| exact | — | — | — | {exact_s:.1}{} | 0 | 0 |",
        if exact_full_s.is_some() {
            ""
        } else {
            " (extrapolated)"
        }
    );
    let mut field = Vec::new();
    for (beta, order) in [(2.0f32, 0usize), (2.0, 1), (2.0, 2), (3.0, 2), (4.0, 2)] {
        let t = Instant::now();
        let tree = WindingTree::new(&mesh)?
            .with_beta(beta)?
            .with_order(order)?;
        let build_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let w = tree.winding_numbers(&points);
        let grid_s = t.elapsed().as_secs_f64();
        let errs: Vec<f32> = w
            .iter()
            .step_by(args.stride)
            .zip(&exact_sub)
            .map(|(a, b)| (a - b).abs())
            .collect();
        let max = errs.iter().copied().fold(0.0f32, f32::max);
        let mean = errs.iter().map(|&e| f64::from(e)).sum::<f64>() / errs.len() as f64;
        println!(
            "| tree | {beta} | {order} | {build_ms:.1} | {grid_s:.2} | {max:.1e} | {mean:.1e} |"
        );
        if beta == 2.0 && order == 2 {
            field = w;
        }
    }

    // GarmentNets' extraction on the default field.
    let dims = [res; 3];
    let h = 1.0 / (res - 1) as f32;
    let t = Instant::now();
    let surf = marching_cubes(&field, dims, 0.5, [0.0; 3], [h; 3])?;
    let mc_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let ggm = gaussian_gradient_magnitude(&field, dims, 0.5)?;
    let ggm_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let at = sample_floor_at(&ggm, dims, &surf.verts, [0.0; 3], [h; 3])?;
    let cloth = remove_faces_below(&surf, &at, 0.13);
    let cut_ms = t.elapsed().as_secs_f64() * 1e3;
    println!();
    println!(
        "marching cubes at 0.5: {} vertices, {} faces in {mc_ms:.1} ms; gradient magnitude σ = 0.5 in {ggm_ms:.1} ms; \
         cap removal (magnitude < 0.13, GarmentNets eval.py default threshold): {} faces left in {cut_ms:.1} ms",
        surf.verts.len(),
        surf.faces.len(),
        cloth.faces.len()
    );
    Ok(())
}
