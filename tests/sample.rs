//! Sampling, augmentation, noise and frame-keep: properties against direct computation.

// Axis loops index several arrays at once; iterators would hide that.
#![allow(clippy::needless_range_loop)]

use gaptdar::data::sample::*;
use gaptdar::data::Dataset;
use std::path::PathBuf;

fn fixture() -> Dataset {
    Dataset::open(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/fixtures/vrfolding/vr_folding_mini.zarr/Tshirt"),
    )
    .unwrap()
}

#[test]
fn voxel_unique_keeps_first_per_voxel() {
    let pts = [
        [0.0, 0.0, 0.0],
        [0.0024, 0.0024, 0.0],
        [0.0026, 0.0, 0.0],
        [-0.0001, 0.0, 0.0],
        [0.001, 0.001, 0.001],
    ];
    // Voxels: (0,0,0), (0,0,0), (1,0,0), (-1,0,0), (0,0,0)
    assert_eq!(voxel_unique(&pts, 0.0025).unwrap(), vec![0, 2, 3]);
    assert!(voxel_unique(&[], 0.0025).is_err());
    assert!(voxel_unique(&[[f32::NAN, 0.0, 0.0]], 0.0025).is_err());
    assert!(voxel_unique(&pts, 0.0).is_err());
    // On real frames: every kept point owns a distinct voxel, every dropped point's voxel is kept.
    let f = fixture().read_frame(0).unwrap();
    let keep = voxel_unique(&f.points, 0.01).unwrap();
    let key = |p: [f32; 3]| p.map(|x| (x / 0.01).floor() as i64);
    let kept: std::collections::HashSet<_> = keep.iter().map(|&i| key(f.points[i])).collect();
    assert_eq!(kept.len(), keep.len());
    assert!(f.points.iter().all(|&p| kept.contains(&key(p))));
    assert!(keep.len() < f.points.len());
}

#[test]
fn fixed_count_sampling() {
    let a = sample_indices(1000, 400, 3);
    assert_eq!(a.len(), 400);
    let set: std::collections::HashSet<_> = a.iter().collect();
    assert_eq!(set.len(), 400, "no repeats when enough points");
    assert_eq!(a, sample_indices(1000, 400, 3), "same seed, same draw");
    assert_ne!(a, sample_indices(1000, 400, 4));
    let b = sample_indices(10, 25, 1);
    assert_eq!(b.len(), 25);
    assert_eq!(
        &b[..10],
        &(0..10).collect::<Vec<_>>()[..],
        "every point kept once before repeats"
    );
    assert!(b.iter().all(|&i| i < 10));
    assert!(sample_indices(0, 5, 0).is_empty());
}

#[test]
fn surface_samples_lie_on_the_mesh_and_follow_area() {
    let f = fixture().read_frame(2).unwrap();
    let s = SurfaceSamples::new(&f.mesh.nocs_verts, &f.mesh.faces, 6000, 0).unwrap();
    assert_eq!(s.len(), 6000);
    for w in &s.bary {
        assert!(w.iter().all(|&x| (0.0..=1.0).contains(&x)));
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
    // Same samples on the task-space mesh = the barycentric blend of that frame's vertices.
    let task = s.eval(&f.mesh.verts);
    for (j, p) in task.iter().enumerate().step_by(97) {
        let tri = f.mesh.faces[s.face[j] as usize];
        let w = s.bary[j];
        for k in 0..3 {
            let want = (0..3)
                .map(|c| w[c] * f.mesh.verts[tri[c] as usize][k])
                .sum::<f32>();
            assert!((p[k] - want).abs() < 1e-6);
        }
    }
    // Area weighting: the share of samples on the larger half of a split square tracks its area.
    let verts = [
        [0.0, 0.0, 0.0],
        [3.0, 0.0, 0.0],
        [3.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
    ];
    let faces = [[0, 4, 3], [4, 1, 2], [4, 2, 3]]; // areas 0.5, 1.0, 1.5
    let s = SurfaceSamples::new(&verts, &faces, 20000, 5).unwrap();
    let share = s.face.iter().filter(|&&fi| fi == 0).count() as f64 / 20000.0;
    assert!((share - 1.0 / 6.0).abs() < 0.015, "{share}");
    assert_eq!(s, SurfaceSamples::new(&verts, &faces, 20000, 5).unwrap());
    assert!(
        SurfaceSamples::new(&verts, &[[0, 0, 0]], 10, 0).is_err(),
        "zero area"
    );
    assert!(
        SurfaceSamples::new(&verts, &[[0, 1, 9]], 10, 0).is_err(),
        "bad index"
    );
}

#[test]
fn rotation_about_y() {
    let r = rotate_y(&[[1.0, 2.0, 0.0]], std::f32::consts::FRAC_PI_2);
    // +90° about +Y sends +X to −Z.
    assert!((r[0][0]).abs() < 1e-6 && (r[0][1] - 2.0).abs() < 1e-6 && (r[0][2] + 1.0).abs() < 1e-6);
    let pts = [[0.3, -0.2, 0.7], [1.0, 0.0, -1.0]];
    let back = rotate_y(&rotate_y(&pts, 0.7), -0.7);
    for (a, b) in pts.iter().zip(&back) {
        assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-6));
    }
}

#[test]
fn noise_levels_follow_table_3() {
    let l1 = NocsNoise::level(1).unwrap();
    assert_eq!(l1.pc_offset_max, 0.1);
    assert!((l1.pc_scale.0 - 0.8).abs() < 1e-6 && (l1.pc_scale.1 - 1.2).abs() < 1e-6);
    let l3 = NocsNoise::level(3).unwrap();
    assert!((l3.pc_scale.0 - 0.4).abs() < 1e-6 && (l3.mesh_scale.1 - 1.6).abs() < 1e-6);
    assert!((l3.pc_sigma - 0.15).abs() < 1e-6 && (l3.pc_offset_max - 0.3).abs() < 1e-6);
    assert!(NocsNoise::level(4).is_err());
    let nocs: Vec<[f32; 3]> = (0..2000)
        .map(|i| [(i % 10) as f32 / 10.0, 0.5, 0.25])
        .collect();
    assert!(
        NocsNoise::level(0).unwrap().apply_points(&nocs, 1) == nocs,
        "level 0 leaves NOCS unchanged"
    );
    let noisy = l1.apply_points(&nocs, 1);
    assert!(noisy == l1.apply_points(&nocs, 1), "same seed, same noise");
    // Residual after the global scale/offset is the Gaussian part: its std is about σ.
    let d: Vec<f32> = noisy.iter().zip(&nocs).map(|(a, b)| a[1] - b[1]).collect();
    let mean = d.iter().sum::<f32>() / d.len() as f32;
    let std = (d.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / d.len() as f32).sqrt();
    assert!((std - 0.05).abs() < 0.005, "{std}");
    // y = 0.5 is unchanged by the scale, so its mean shift is the positive offset in [0, 0.1].
    assert!((0.0..=0.1 + 0.01).contains(&mean), "{mean}");
    // Mesh noise: a pure scale about the centre.
    let m = l1.apply_mesh(&[[0.5, 0.5, 0.5], [1.0, 1.0, 1.0]], 2);
    assert_eq!(m[0], [0.5, 0.5, 0.5]);
    assert!(m[1].iter().all(|&x| (0.9..=1.1).contains(&x)));
}

#[test]
fn frame_keep_keeps_duration() {
    for (ratio, n, k) in [
        (1.0, 40, 40),
        (0.5, 40, 20),
        (0.25, 40, 10),
        (1.0 / 6.0, 40, 7),
        (0.125, 40, 5),
    ] {
        let kept = keep_frames(n, ratio, 9).unwrap();
        assert_eq!(kept.len(), k);
        assert_eq!((kept[0], *kept.last().unwrap()), (0, n - 1));
        assert!(kept.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(kept, keep_frames(n, ratio, 9).unwrap());
    }
    assert_ne!(
        keep_frames(40, 0.25, 1).unwrap(),
        keep_frames(40, 0.25, 2).unwrap()
    );
    assert!(keep_frames(10, 0.0, 0).is_err());
    assert!(keep_frames(10, 1.5, 0).is_err());
}
