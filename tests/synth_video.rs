//! Whole videos: determinism (also under parallel generation), valid grips, folding shrinks and flattening
//! grows the garment's footprint, and the output reads back through the VR-Folding reader.

use gaptdar::data::vrfolding::Dataset;
use gaptdar::data::{Category, Task};
use gaptdar::geom;
use gaptdar::synth::garment::{canonical_box, MeshOptions};
use gaptdar::synth::script::covered_area;
use gaptdar::synth::{generate_chained_video, generate_video, output, GenConfig, SynthVideo};
use rayon::prelude::*;

fn cfg(cat: Category, task: Task, seed: u64, frames: usize) -> GenConfig {
    let mut c = GenConfig::new(cat, task);
    c.seed = seed;
    c.frames = frames;
    c.mesh = MeshOptions {
        edge_length: Some(0.03),
        ..Default::default()
    };
    c.camera.width = 120;
    c.camera.height = 90;
    c.camera.points_per_view = 200;
    c
}

/// Footprint on the table: the area of the xz bounding box.
fn footprint(v: &[[f32; 3]]) -> f32 {
    let b = geom::aabb(v).unwrap();
    (b[1][0] - b[0][0]) * (b[1][2] - b[0][2])
}

fn check_grips(video: &SynthVideo) -> usize {
    let n = video.garment.num_verts() as i32;
    let mut gripped = 0;
    for f in &video.frames {
        for g in &f.sim.grips {
            assert!(!g.is_empty());
            if g == &vec![-1] {
                continue;
            }
            assert!(g.len() <= 8);
            assert!(
                g.iter().all(|&i| (0..n).contains(&i)),
                "grip ids {g:?} out of 0..{n}"
            );
        }
        if f.sim.grips.iter().any(|g| g[0] != -1) {
            gripped += 1;
        }
    }
    gripped
}

#[test]
fn folding_shrinks_and_flattening_grows_the_covered_area_for_every_category() {
    let mut results = Vec::new();
    for cat in Category::ALL {
        let fold = generate_video(&cfg(cat, Task::Folding, 1, 40), 0, None).unwrap();
        let (a0, a1) = (
            footprint(&fold.frames[0].sim.verts),
            footprint(&fold.frames.last().unwrap().sim.verts),
        );
        eprintln!("{cat:?} folding footprint {a0:.3} → {a1:.3} m²");
        assert!(a1 < 0.75 * a0, "{cat:?} folding: {a0} → {a1}");
        assert!(check_grips(&fold) >= 5, "{cat:?}: folding never grips");
        // Both hands are empty in the last frame (the garment is released and settles).
        assert!(fold
            .frames
            .last()
            .unwrap()
            .sim
            .grips
            .iter()
            .all(|g| g == &vec![-1]));
        let flat = generate_video(&cfg(cat, Task::Flattening, 1, 40), 0, None).unwrap();
        // A crumpled pile can have a wide bounding box (a sleeve sticking out), so flattening is judged by the
        // area it covers seen from above, and by its bounding box not shrinking.
        let faces = &flat.garment.faces;
        let (first, last) = (
            &flat.frames[0].sim.verts,
            &flat.frames.last().unwrap().sim.verts,
        );
        let (b0, b1) = (covered_area(first, faces), covered_area(last, faces));
        eprintln!(
            "{cat:?} flattening covered {b0:.3} → {b1:.3} m² (flat {:.3}), bbox {:.3} → {:.3}",
            flat.garment.flat_area,
            footprint(first),
            footprint(last)
        );
        results.push((cat, b0, b1));
        if cat != Category::Top {
            assert!(
                footprint(last) > 0.95 * footprint(first),
                "{cat:?}: bbox shrank while flattening"
            );
        }
        assert!(check_grips(&flat) >= 5);
        for f in fold.frames.iter().chain(&flat.frames) {
            assert!(f.sim.verts.iter().flatten().all(|c| c.is_finite()));
        }
    }
    for (cat, b0, b1) in results {
        assert!(b1 > 1.1 * b0, "{cat:?} flattening: covered {b0} → {b1}");
    }
}

#[test]
fn same_seed_same_video_even_in_parallel_and_other_seed_differs() {
    let c = cfg(Category::Shirt, Task::Flattening, 42, 8);
    let serial: Vec<SynthVideo> = (0..3)
        .map(|v| generate_video(&c, v, None).unwrap())
        .collect();
    let parallel: Vec<SynthVideo> = (0..3u32)
        .into_par_iter()
        .rev()
        .map(|v| generate_video(&c, v, None).unwrap())
        .collect();
    let parallel: Vec<SynthVideo> = parallel.into_iter().rev().collect();
    for (a, b) in serial.iter().zip(&parallel) {
        assert_eq!(a.garment.canonical, b.garment.canonical);
        for (fa, fb) in a.frames.iter().zip(&b.frames) {
            assert_eq!(fa.sim, fb.sim);
            assert_eq!(fa.cloud, fb.cloud);
        }
    }
    // Different videos and a different seed differ.
    assert_ne!(serial[0].frames[3].sim.verts, serial[1].frames[3].sim.verts);
    let other = generate_video(&cfg(Category::Shirt, Task::Flattening, 43, 8), 0, None).unwrap();
    assert_ne!(
        other.frames[3].cloud.points,
        serial[0].frames[3].cloud.points
    );
}

#[test]
fn output_reads_back_through_the_vrfolding_reader_byte_identically_per_seed() {
    let dir = tempfile::tempdir().unwrap();
    let c = cfg(Category::Pants, Task::Folding, 3, 5);
    let write = |root: &std::path::Path| {
        let videos: Vec<SynthVideo> = (0..2)
            .map(|v| generate_video(&c, v, None).unwrap())
            .collect();
        output::write_root(root, Category::Pants, &videos).unwrap();
        videos
    };
    let (ra, rb) = (dir.path().join("a/Trousers"), dir.path().join("b/Trousers"));
    let videos = write(&ra);
    write(&rb);
    let ds = Dataset::open(&ra).unwrap();
    assert_eq!(ds.len(), 10);
    assert_eq!(ds.videos().len(), 2);
    assert_eq!(ds.canonical_aabb(), canonical_box(Category::Pants));
    let frames = output::to_frames(&videos[1]);
    for (k, expect) in frames.iter().enumerate() {
        let i = ds.index_of(&expect.key).unwrap();
        let got = ds.read_frame(i).unwrap();
        assert_eq!(got.mesh, expect.mesh);
        assert_eq!(
            (got.left_grip.clone(), got.right_grip.clone()),
            (expect.left_grip.clone(), expect.right_grip.clone())
        );
        assert_eq!(got.cls, expect.cls);
        assert_eq!(got.rgb, expect.rgb);
        assert_eq!(got.sizes, expect.sizes);
        for (p, q) in got.points.iter().zip(&expect.points) {
            assert!(
                geom::dist(*p, *q) < 2e-3,
                "frame {k}: f16 point {p:?} vs {q:?}"
            );
        }
        for (p, q) in got.nocs.iter().zip(&expect.nocs) {
            assert!(geom::dist(*p, *q) < 2e-3);
        }
    }
    // Same seed ⇒ byte-identical arrays on disk.
    for key in ds.keys().iter().take(3) {
        for arr in [
            "point_cloud/point/0.0",
            "point_cloud/nocs/0.0",
            "mesh/cloth_verts/0.0",
            "grip_vertex_id/left_grip_vertex_id/0",
        ] {
            let pa = ra.join("samples").join(key).join(arr);
            let pb = rb.join("samples").join(key).join(arr);
            assert_eq!(
                std::fs::read(&pa).unwrap(),
                std::fs::read(&pb).unwrap(),
                "{}",
                pa.display()
            );
        }
    }
}

#[test]
fn chained_scripts_record_every_segment_and_one_segment_is_the_plain_video() {
    let c = cfg(Category::Shirt, Task::Folding, 5, 6);
    // A chain of one task is the plain video of that task, bit for bit.
    for task in [Task::Folding, Task::Flattening] {
        let mut ct = c.clone();
        ct.task = task;
        let plain = generate_video(&ct, 1, None).unwrap();
        let chained = generate_chained_video(&c, 1, None, &[task]).unwrap();
        assert_eq!(plain.frames, chained.frames, "{task:?}");
    }
    let tasks = [Task::Folding, Task::Flattening, Task::Folding];
    let a = generate_chained_video(&c, 0, None, &tasks).unwrap();
    let b = generate_chained_video(&c, 0, None, &tasks).unwrap();
    assert_eq!(a.frames.len(), 18);
    assert_eq!(a.frames, b.frames, "same seed, same chained video");
    // The first segment simulates the folding video (the cameras differ: they frame the whole chain); the
    // chain goes on from where it ended (no jump).
    let fold = generate_video(&c, 0, None).unwrap();
    for (x, y) in a.frames[..6].iter().zip(&fold.frames) {
        assert_eq!(x.sim, y.sim);
    }
    let step = |i: usize| {
        let (p, q) = (&a.frames[i - 1].sim.verts, &a.frames[i].sim.verts);
        p.iter()
            .zip(q)
            .map(|(x, y)| geom::dist(*x, *y))
            .fold(0.0f32, f32::max)
    };
    let max_inside = (1..6).map(step).fold(0.0f32, f32::max);
    assert!(
        step(6) <= 2.0 * max_inside + 0.05,
        "a jump at the segment boundary: {} vs {max_inside} inside",
        step(6)
    );
    for f in &a.frames {
        assert!(f.sim.verts.iter().flatten().all(|x| x.is_finite()));
        assert!(!f.cloud.points.is_empty());
    }
    // Empty or oversized chains are typed errors.
    assert!(generate_chained_video(&c, 0, None, &[]).is_err());
    let mut big = c.clone();
    big.frames = 60_000;
    assert!(generate_chained_video(&big, 0, None, &tasks[..2]).is_err());
}
