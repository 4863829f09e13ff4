//! Benchmarks of the sparse conv, the sparse ResUNet and the dense UNet3D on the anchor sheet point clouds.
//!
//! ```text
//! cargo run --release --example bench_sparse -- [--json FILE] [--reps 10] [--quick]
//! ```
//! Uses 2 threads (rayon and candle), medians of ≥ `reps` runs after 3 warm-up calls. Inputs are
//! `../shared/fixtures/bench_sheet/sheet_points.safetensors`, voxelised like the anchors (`notes/anchors.md`).

mod common;

use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use clap::Parser;
use gaptdar::nn::dense3d::{UNet3D, UNet3DConfig};
use gaptdar::nn::resunet::{ResUNetConfig, SparseResUNet};
use gaptdar::nn::sparse::{
    sparse_conv, voxelize_min_corner, ConvPath, Direction, KernelMap, SparseContext,
};
use serde::Serialize;

#[derive(Parser)]
struct Args {
    /// Write the results as JSON to this file.
    #[arg(long)]
    json: Option<String>,
    /// Minimum timed runs per figure.
    #[arg(long, default_value_t = 10)]
    reps: usize,
    /// Skip the slow cases (ResUNet at 2.5 mm, UNet3D fwd+bwd).
    #[arg(long)]
    quick: bool,
    /// Only the single-layer sparse conv cases.
    #[arg(long)]
    conv_only: bool,
    /// Threads of candle's spinning barrier pool for element-wise ops (CANDLE_NUM_THREADS); 1 avoids it
    /// competing with the rayon workers on a 2-core machine (see docs/benchmarks.md).
    #[arg(long, default_value_t = 1)]
    candle_threads: usize,
    /// Path of the sheet points.
    #[arg(
        long,
        default_value = "../shared/fixtures/bench_sheet/sheet_points.safetensors"
    )]
    sheet: String,
}

#[derive(Serialize)]
struct Case {
    name: String,
    active_voxels: usize,
    cin: usize,
    cout: usize,
    fwd_ms: f64,
    fwd_bwd_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    fwd_incl_rulebook_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    rulebook_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pairs: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    fwd_gflops: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gemm_only_gflops: Option<f64>,
    /// Mean on-CPU ms of the forward on ONE thread (contention-free estimate).
    #[serde(skip_serializing_if = "Option::is_none")]
    fwd_cpu_1thread_ms: Option<f64>,
    /// Mean on-CPU ms of forward + backward on ONE thread.
    #[serde(skip_serializing_if = "Option::is_none")]
    fwd_bwd_cpu_1thread_ms: Option<f64>,
}

#[derive(Serialize)]
struct Report {
    machine: String,
    threads: usize,
    candle_threads: usize,
    loadavg_start: String,
    loadavg_end: String,
    matmul_peak_gflops: f64,
    cases: Vec<Case>,
}

/// Median wall time (ms) of `f` over ≥ reps runs (and ≥ 0.3 s, ≤ 300 runs) after 3 warm-ups.
fn time_ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..3 {
        f()?;
    }
    let mut v = Vec::new();
    let start = Instant::now();
    while v.len() < reps || (start.elapsed().as_secs_f64() < 0.3 && v.len() < 300) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Ok(v[v.len() / 2])
}

/// On-CPU nanoseconds of the calling thread (`/proc/thread-self/schedstat`, field 1).
fn thread_cpu_ns() -> Option<u64> {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Mean on-CPU time (ms) of `f` run `n` times on one thread (a 1-thread rayon pool, candle's barrier pool off):
/// time the thread was descheduled by other processes does not count, so this estimates an idle machine.
fn cpu1_ms(
    pool: &rayon::ThreadPool,
    n: usize,
    f: impl Fn() -> Result<()> + Send + Sync,
) -> Result<f64> {
    pool.install(|| {
        f()?;
        let t0 = thread_cpu_ns().context("no schedstat")?;
        for _ in 0..n {
            f()?;
        }
        let t1 = thread_cpu_ns().context("no schedstat")?;
        Ok((t1 - t0) as f64 / n as f64 / 1e6)
    })
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// GFLOP/s of the bare per-offset GEMMs of a fused conv (operands pre-gathered), same work split as the op.
fn gemm_only(map: &KernelMap, cin: usize, cout: usize, reps: usize) -> Result<f64> {
    use rayon::prelude::*;
    let sizes: Vec<usize> = map
        .offsets
        .iter()
        .map(|p| p.fine.len())
        .filter(|&p| p > 0)
        .collect();
    let lhs: Vec<Vec<f32>> = sizes.iter().map(|&p| vec![0.5f32; p * cin]).collect();
    let rhs = vec![0.25f32; cin * cout];
    let mut outs: Vec<Vec<f32>> = sizes.iter().map(|&p| vec![0f32; p * cout]).collect();
    let flops: f64 = sizes.iter().map(|&p| 2.0 * (p * cin * cout) as f64).sum();
    let ms = time_ms(reps, || {
        outs.par_iter_mut().zip(lhs.par_iter()).for_each(|(o, l)| {
            let p = l.len() / cin;
            // SAFETY: l is p×cin, rhs cin×cout, o p×cout, all row-major and contiguous.
            unsafe {
                gemm::gemm(
                    p,
                    cout,
                    cin,
                    o.as_mut_ptr(),
                    1,
                    cout as isize,
                    false,
                    l.as_ptr(),
                    1,
                    cin as isize,
                    rhs.as_ptr(),
                    1,
                    cout as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                )
            }
        });
        Ok(())
    })?;
    Ok(flops / (ms * 1e-3) / 1e9)
}

/// The submanifold 3³ conv cases of the anchor sheet (32→32 and 64→64, fused / fused-GEMM / composed paths):
/// rulebook, forward, forward with a fresh rulebook, forward + backward, one-thread CPU times.
fn submanifold_cases(
    args: &Args,
    cloud: &dyn Fn(&str) -> Result<Vec<[f32; 3]>>,
    dev: &Device,
) -> Result<Vec<Case>> {
    let mut cases = Vec::new();
    println!(
        "\n{:<44} {:>7} {:>8} {:>9} {:>9} {:>11} {:>11} {:>8} {:>8} {:>9} {:>9}",
        "submanifold conv k3",
        "voxels",
        "pairs",
        "rb ms",
        "fwd ms",
        "fwd+rb ms",
        "fwd+bwd ms",
        "GFLOP/s",
        "GEMM GF/s",
        "cpu1 fwd",
        "cpu1 f+b"
    );
    for (key, voxel) in [
        ("points_4000", 0.025f32),
        ("points_4000", 0.0125),
        ("points_16000", 0.025),
        ("points_16000", 0.0125),
    ] {
        let pts = cloud(key)?;
        let vox = voxelize_min_corner(&pts, voxel, DType::F32)?;
        let set = vox.tensor().coord_set().clone();
        let n = set.len();
        let rb = time_ms(args.reps, || {
            KernelMap::build(&set, &set, 1, 3)?;
            Ok(())
        })?;
        let map = Arc::new(KernelMap::build(&set, &set, 1, 3)?);
        for c in [32usize, 64] {
            let x = Var::from_tensor(&Tensor::ones((n, c), DType::F32, dev)?.affine(0.01, 0.0)?)?;
            let w =
                Var::from_tensor(&Tensor::ones((27, c, c), DType::F32, dev)?.affine(0.01, 0.0)?)?;
            let r = Tensor::ones((n, c), DType::F32, dev)?;
            for (label, path, direct) in [
                ("Fused", ConvPath::Fused, true),
                ("Fused-GEMM", ConvPath::Fused, false),
                ("Composed", ConvPath::Composed, true),
            ] {
                gaptdar::nn::sparse::set_direct_kernel(direct);
                let fwd = time_ms(args.reps, || {
                    sparse_conv(
                        x.as_tensor(),
                        w.as_tensor(),
                        &map,
                        Direction::FineToCoarse,
                        path,
                    )?;
                    Ok(())
                })?;
                let fwd_rb = time_ms(args.reps, || {
                    let m = KernelMap::cached(&SparseContext::new(), &set, &set, 1, 3)?;
                    sparse_conv(
                        x.as_tensor(),
                        w.as_tensor(),
                        &m,
                        Direction::FineToCoarse,
                        path,
                    )?;
                    Ok(())
                })?;
                let fb = time_ms(args.reps, || {
                    let y = sparse_conv(
                        x.as_tensor(),
                        w.as_tensor(),
                        &map,
                        Direction::FineToCoarse,
                        path,
                    )?;
                    (y * &r)?.sum_all()?.backward()?;
                    Ok(())
                })?;
                let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
                let c1 = cpu1_ms(&one, 30, || {
                    sparse_conv(
                        x.as_tensor(),
                        w.as_tensor(),
                        &map,
                        Direction::FineToCoarse,
                        path,
                    )?;
                    Ok(())
                })?;
                let cb1 = cpu1_ms(&one, 15, || {
                    let y = sparse_conv(
                        x.as_tensor(),
                        w.as_tensor(),
                        &map,
                        Direction::FineToCoarse,
                        path,
                    )?;
                    (y * &r)?.sum_all()?.backward()?;
                    Ok(())
                })?;
                let pairs = map.num_pairs();
                let gf = 2.0 * (pairs * c * c) as f64 / (fwd * 1e-3) / 1e9;
                let gemm_gf = if label == "Fused-GEMM" {
                    Some(gemm_only(&map, c, c, args.reps)?)
                } else {
                    None
                };
                let name = format!("subm3 {c}->{c} {key} {voxel} {label}");
                println!(
                    "{name:<44} {n:>7} {pairs:>8} {rb:>9.3} {fwd:>9.3} {fwd_rb:>11.3} {fb:>11.3} {gf:>8.1} {:>8} {c1:>9.3} {cb1:>9.3}",
                    gemm_gf.map_or("-".into(), |g| format!("{g:.1}"))
                );
                cases.push(Case {
                    name,
                    active_voxels: n,
                    cin: c,
                    cout: c,
                    fwd_ms: fwd,
                    fwd_bwd_ms: Some(fb),
                    fwd_incl_rulebook_ms: Some(fwd_rb),
                    rulebook_ms: Some(rb),
                    pairs: Some(pairs),
                    fwd_gflops: Some(gf),
                    gemm_only_gflops: gemm_gf,
                    fwd_cpu_1thread_ms: Some(c1),
                    fwd_bwd_cpu_1thread_ms: Some(cb1),
                });
            }
        }
    }

    Ok(cases)
}

fn main() -> std::process::ExitCode {
    common::run(try_main)
}

fn try_main() -> Result<()> {
    let args = Args::parse();
    let threads = 2;
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    std::env::set_var("CANDLE_NUM_THREADS", args.candle_threads.to_string());
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .ok();
    let dev = Device::Cpu;
    let load0 = loadavg();
    let mut cases = Vec::new();

    // matmul peak, candle (gemm crate), 1024² f32
    let a = Tensor::ones((1024, 1024), DType::F32, &dev)?;
    let mm = time_ms(args.reps, || {
        a.matmul(&a)?;
        Ok(())
    })?;
    let peak = 2.0 * 1024f64.powi(3) / (mm * 1e-3) / 1e9;
    println!("candle matmul 1024² f32: {mm:.2} ms = {peak:.0} GFLOP/s  (load {load0})");

    let sheet = candle_core::safetensors::load(&args.sheet, &dev)
        .with_context(|| format!("reading {}", args.sheet))?;
    let cloud = |key: &str| -> Result<Vec<[f32; 3]>> {
        Ok(sheet[key]
            .to_vec2::<f32>()?
            .into_iter()
            .map(|r| [r[0], r[1], r[2]])
            .collect())
    };

    cases.extend(submanifold_cases(&args, &cloud, &dev)?);

    if args.conv_only {
        return finish(args.json, cases, threads, args.candle_threads, load0, peak);
    }
    println!(
        "\n{:<44} {:>7} {:>9} {:>11}",
        "network (fresh rulebooks each call)", "voxels", "fwd ms", "fwd+bwd ms"
    );
    gaptdar::nn::sparse::set_direct_kernel(true);
    let vm = VarMap::new();
    let net = SparseResUNet::new(
        &ResUNetConfig::paper(),
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
    )?;
    let pts = cloud("points_4000")?;
    let voxels: &[f32] = if args.quick {
        &[0.025, 0.0125]
    } else {
        &[0.025, 0.0125, 0.0025]
    };
    for &voxel in voxels {
        let n = voxelize_min_corner(&pts, voxel, DType::F32)?.tensor().len();
        let fwd = time_ms(args.reps, || {
            let vox = voxelize_min_corner(&pts, voxel, DType::F32)?;
            net.forward_t(vox.tensor(), false)?;
            Ok(())
        })?;
        let fb = time_ms(args.reps, || {
            let vox = voxelize_min_corner(&pts, voxel, DType::F32)?;
            let y = net.forward_t(vox.tensor(), true)?;
            y.features().sqr()?.mean_all()?.backward()?;
            Ok(())
        })?;
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
        let c1 = cpu1_ms(&one, 3, || {
            let vox = voxelize_min_corner(&pts, voxel, DType::F32)?;
            net.forward_t(vox.tensor(), false)?;
            Ok(())
        })?;
        let name = format!("ResUNet paper() points_4000 {voxel}");
        println!("{name:<44} {n:>7} {fwd:>9.2} {fb:>11.2} {c1:>10.2}");
        cases.push(Case {
            name,
            active_voxels: n,
            cin: 3,
            cout: 64,
            fwd_ms: fwd,
            fwd_bwd_ms: Some(fb),
            fwd_incl_rulebook_ms: None,
            rulebook_ms: None,
            pairs: None,
            fwd_gflops: None,
            gemm_only_gflops: None,
            fwd_cpu_1thread_ms: Some(c1),
            fwd_bwd_cpu_1thread_ms: None,
        });
    }

    let vm = VarMap::new();
    let unet = UNet3D::new(
        &UNet3DConfig::paper(),
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
    )?;
    let x = Tensor::ones((1, 128, 32, 32, 32), DType::F32, &dev)?.affine(0.1, 0.0)?;
    let ureps = args.reps.min(10);
    let fwd = time_ms(ureps, || {
        unet.forward(&x)?;
        Ok(())
    })?;
    let fb = if args.quick {
        None
    } else {
        Some(time_ms(ureps, || {
            unet.forward(&x)?.sqr()?.mean_all()?.backward()?;
            Ok(())
        })?)
    };
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let c1 = cpu1_ms(&one, 1, || {
        unet.forward(&x)?;
        Ok(())
    })?;
    let name = "UNet3D paper() 128ch 32^3".to_string();
    println!(
        "{name:<44} {:>7} {fwd:>9.2} {:>11} {c1:>10.2}",
        32 * 32 * 32,
        fb.map_or("-".into(), |v| format!("{v:.2}"))
    );
    cases.push(Case {
        name,
        active_voxels: 32 * 32 * 32,
        cin: 128,
        cout: 128,
        fwd_ms: fwd,
        fwd_bwd_ms: fb,
        fwd_incl_rulebook_ms: None,
        rulebook_ms: None,
        pairs: None,
        fwd_gflops: None,
        gemm_only_gflops: None,
        fwd_cpu_1thread_ms: Some(c1),
        fwd_bwd_cpu_1thread_ms: None,
    });

    finish(args.json, cases, threads, args.candle_threads, load0, peak)
}

fn finish(
    json: Option<String>,
    cases: Vec<Case>,
    threads: usize,
    candle_threads: usize,
    load0: String,
    peak: f64,
) -> Result<()> {
    let load1 = loadavg();
    println!("\nload average: start {load0} / end {load1}");
    if let Some(path) = json {
        let rep = Report {
            machine: format!(
                "{} ({} logical CPUs)",
                cpu_name(),
                std::thread::available_parallelism().map_or(0, |n| n.get())
            ),
            threads,
            candle_threads,
            loadavg_start: load0,
            loadavg_end: load1,
            matmul_peak_gflops: peak,
            cases,
        };
        std::fs::write(&path, serde_json::to_string_pretty(&rep)?)
            .with_context(|| format!("writing {path}"))?;
        println!("wrote {path}");
    }
    Ok(())
}
