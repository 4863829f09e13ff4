//! Measures how well a g × g TPS can represent GaPT-DAR's deformation on real pairs, to choose the default grid:
//! for frame pairs of a root, the pre-aligned GT mesh queries are projected on the GT mesh plane and their GT
//! task-space positions on the GT observed plane; the least-squares θ of each grid maps one onto the other, and
//! the table gives the mean remaining in-plane error. No training is involved: it is the floor `L_GD` can reach.
//!
//! ```text
//! cargo run --release --example tps_grid -- --data data/shirt-folding.zarr/Tshirt --data data/shirt-flattening.zarr/Tshirt
//! ```

mod common;

use anyhow::Result;
use candle_core::{Device, Tensor};
use clap::Parser;
use gaptdar::data::sample::sample_frame;
use gaptdar::data::sample::SurfaceSamples;
use gaptdar::data::{Dataset, Split};
use gaptdar::geom::gt_plane::{gt_plane, GtPlaneOptions};
use gaptdar::geom::plane::Plane;
use gaptdar::geom::prealign::PreAlignment;
use gaptdar::geom::tps::Tps;
use gaptdar::geom::TriMesh;
use std::path::PathBuf;

#[derive(Parser)]
struct Args {
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Frames per root (evenly spaced over the train split).
    #[arg(long, default_value_t = 20)]
    frames: usize,
    #[arg(long, value_delimiter = ',', default_value = "2,3,4,5,6,8")]
    grids: Vec<usize>,
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let opts = GtPlaneOptions {
        candidates: 256,
        resolution: 64,
    };
    let mut err = vec![0.0f64; args.grids.len()];
    let mut pairs = 0usize;
    for root in &args.data {
        let ds = Dataset::open(root)?;
        let frames = ds.split_frames(Split::Train)?;
        let step = (frames.len() / args.frames.max(1)).max(1);
        for &i in frames.iter().step_by(step).take(args.frames) {
            let f = ds.read_frame(i)?;
            let s = sample_frame(&f, 8000, 0.005, 1000, i as u64)?;
            let q = SurfaceSamples::new(&f.mesh.nocs_verts, &f.mesh.faces, 2000, i as u64)?;
            let (nocs, gt) = (q.eval(&f.mesh.nocs_verts), q.eval(&f.mesh.verts));
            let fit = PreAlignment::fit(&nocs, &s.points)?;
            let aligned = fit.apply(&nocs);
            let obs = gt_plane(
                &TriMesh {
                    verts: f.mesh.verts.clone(),
                    faces: f.mesh.faces.clone(),
                },
                &opts,
            )?
            .plane;
            let rest = gt_plane(
                &TriMesh {
                    verts: f.mesh.nocs_verts.clone(),
                    faces: f.mesh.faces.clone(),
                },
                &opts,
            )?
            .plane;
            let rest = Plane::new(rest.normal(), fit.apply_point(rest.pivot()))?;
            let r = 1.05
                * obs
                    .project(&s.points)
                    .iter()
                    .map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt())
                    .fold(1e-3f32, f32::max);
            let from: Vec<[f64; 2]> = rest
                .project(&aligned)
                .iter()
                .map(|p| [f64::from(p[0] / r), f64::from(p[1] / r)])
                .collect();
            let to: Vec<[f64; 2]> = obs
                .project(&gt)
                .iter()
                .map(|p| [f64::from(p[0] / r), f64::from(p[1] / r)])
                .collect();
            for (k, &g) in args.grids.iter().enumerate() {
                err[k] += f64::from(r) * tps_floor(g, &from, &to)?;
            }
            pairs += 1;
        }
    }
    println!(
        "| grid g | control points | mean in-plane error of the best θ (cm) |\n| --- | --- | --- |"
    );
    for (k, &g) in args.grids.iter().enumerate() {
        println!("| {g} | {} | {:.2} |", g * g, 100.0 * err[k] / pairs as f64);
    }
    println!("({pairs} frames)");
    Ok(())
}

/// Mean Euclidean error (normalised units) of the least-squares TPS from `from` to `to` on a g × g grid.
fn tps_floor(g: usize, from: &[[f64; 2]], to: &[[f64; 2]]) -> Result<f64> {
    let tps = Tps::new(g)?;
    let m = from.len();
    let n = g * g;
    let dev = Device::Cpu;
    let x = Tensor::from_vec(
        from.iter().flatten().copied().collect::<Vec<f64>>(),
        (1, m, 2),
        &dev,
    )?;
    // warp(x, θ) = x + K θ per coordinate: column j of K is the x-displacement for θ = e_j on the x axis.
    let mut k = nalgebra::DMatrix::<f64>::zeros(m, n);
    for j in 0..n {
        let mut th = vec![0f64; n * 2];
        th[2 * j] = 1.0;
        let w = tps.warp(&x, &Tensor::from_vec(th, (1, n, 2), &dev)?)?;
        let w: Vec<f64> = w.flatten_all()?.to_vec1()?;
        for i in 0..m {
            k[(i, j)] = w[2 * i] - from[i][0];
        }
    }
    let svd = k.clone().svd(true, true);
    let mut total = 0.0;
    let mut resid = vec![[0f64; 2]; m];
    for c in 0..2 {
        let y = nalgebra::DVector::from_iterator(m, (0..m).map(|i| to[i][c] - from[i][c]));
        let theta = svd.solve(&y, 1e-9).map_err(anyhow::Error::msg)?;
        let fit = &k * theta;
        for i in 0..m {
            resid[i][c] = y[i] - fit[i];
        }
    }
    for r in &resid {
        total += (r[0] * r[0] + r[1] * r[1]).sqrt();
    }
    Ok(total / m as f64)
}
