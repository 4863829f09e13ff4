//! Data-path benchmark: the per-frame costs in front of and behind a model, at VR-Folding's real sizes
//! (30 000 points, ~4 400 vertices, 4 000 sampled points, 6 000 mesh queries). Prints a table; median of 15 runs.
//!
//! `cargo bench --bench data`

use gaptdar::data::sample::{voxel_unique, SurfaceSamples};
use gaptdar::data::zarr::{blosc_compress_zstd_bitshuffle, read_array, write_array};
use gaptdar::data::{Category, Dataset, Frame, Mesh, SampleAttrs, Writer};
use gaptdar::metrics::d_chamfer;
use std::time::Instant;

fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[runs / 2]
}

/// A frame of realistic size: a 60×74 grid sheet (4 440 vertices) with a 30 000-point cloud on it.
fn frame() -> Frame {
    let (nx, ny) = (60usize, 74usize);
    let verts: Vec<[f32; 3]> = (0..nx * ny)
        .map(|i| {
            let (x, y) = ((i % nx) as f32 / nx as f32, (i / nx) as f32 / ny as f32);
            [x * 0.6 - 0.3, 0.6 + 0.05 * (6.0 * x).sin(), y * 0.7 - 0.35]
        })
        .collect();
    let nocs: Vec<[f32; 3]> = (0..nx * ny)
        .map(|i| {
            [
                (i % nx) as f32 / nx as f32,
                0.5,
                (i / nx) as f32 / ny as f32,
            ]
        })
        .collect();
    let mut faces = Vec::new();
    for y in 0..ny - 1 {
        for x in 0..nx - 1 {
            let i = (y * nx + x) as u32;
            faces.push([i, i + 1, i + nx as u32]);
            faces.push([i + 1, i + nx as u32 + 1, i + nx as u32]);
        }
    }
    let s = SurfaceSamples::new(&verts, &faces, 30_000, 1).unwrap();
    let key = gaptdar::data::vrfolding::sample_key(1, Category::Shirt, 0, 0);
    Frame {
        attrs: SampleAttrs::new(&key, 0, 1, "00001_Tshirt", 1.0),
        key,
        points: s.eval(&verts),
        nocs: s.eval(&nocs),
        rgb: vec![[200, 80, 40]; 30_000],
        cls: vec![0; 30_000],
        sizes: vec![7500; 4],
        mesh: Mesh {
            verts,
            nocs_verts: nocs,
            faces,
        },
        left_grip: vec![-1],
        right_grip: vec![-1],
        hand_pose: None,
    }
}

fn main() {
    let f = frame();
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("Tshirt");
    let mut w = Writer::create(&root, [[-0.5; 3], [0.5; 3]]).unwrap();
    w.write_frame(&f).unwrap();
    w.finish().unwrap();
    let ds = Dataset::open(&root).unwrap();
    let raw: Vec<u8> = f
        .points
        .iter()
        .flatten()
        .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
        .collect();
    let pts16: Vec<half::f16> = f
        .points
        .iter()
        .flatten()
        .map(|&x| half::f16::from_f32(x))
        .collect();
    let arr = dir.path().join("points");
    write_array(&arr, &[30_000, 3], &pts16).unwrap();
    let s6000 = SurfaceSamples::new(&f.mesh.nocs_verts, &f.mesh.faces, 6000, 0).unwrap();
    let a = s6000.eval(&f.mesh.verts);
    let b = SurfaceSamples::new(&f.mesh.nocs_verts, &f.mesh.faces, 6000, 1)
        .unwrap()
        .eval(&f.mesh.verts);

    let rows: Vec<(&str, f64)> = vec![
        (
            "blosc zstd-6 bitshuffle encode, 30000×3 f16",
            median_ms(15, || drop(blosc_compress_zstd_bitshuffle(&raw, 2, 6))),
        ),
        (
            "read_array 30000×3 f16 (decode + widen)",
            median_ms(15, || drop(read_array(&arr).unwrap().to_f32().unwrap())),
        ),
        (
            "Dataset::read_frame (30000 points, 4440 verts)",
            median_ms(15, || drop(ds.read_frame(0).unwrap())),
        ),
        ("Writer::write_frame (same frame)", {
            let mut i = 0u32;
            median_ms(15, || {
                i += 1;
                let mut g = f.clone();
                g.key = gaptdar::data::vrfolding::sample_key(1, Category::Shirt, 0, i);
                let mut w2 =
                    Writer::create(dir.path().join(format!("w{i}")), [[-0.5; 3], [0.5; 3]])
                        .unwrap();
                w2.write_frame(&g).unwrap();
            })
        }),
        (
            "voxel_unique 30000 points @ 2.5 mm",
            median_ms(15, || drop(voxel_unique(&f.points, 0.0025).unwrap())),
        ),
        (
            "SurfaceSamples 6000 on 8586 faces",
            median_ms(15, || {
                drop(SurfaceSamples::new(&f.mesh.nocs_verts, &f.mesh.faces, 6000, 0).unwrap())
            }),
        ),
        (
            "D_chamf 6000 × 6000 (two k-d trees)",
            median_ms(15, || {
                std::hint::black_box(d_chamfer(&a, &b).unwrap());
            }),
        ),
    ];
    println!("| operation | median ms |");
    println!("| --- | ---: |");
    for (name, ms) in rows {
        println!("| {name} | {ms:.2} |");
    }
}
