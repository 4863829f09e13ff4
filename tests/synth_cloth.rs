//! XPBD cloth: stability, bounded stretch, grasping, table contact and self-collision.

use gaptdar::data::Category;
use gaptdar::geom;
use gaptdar::synth::cloth::{Cloth, ClothParams};
use gaptdar::synth::garment::{Garment, MeshOptions};
use gaptdar::synth::script;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn garment(cat: Category, edge: f32) -> Garment {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    Garment::sample(
        cat,
        &mut rng,
        MeshOptions {
            edge_length: Some(edge),
            ..Default::default()
        },
    )
    .unwrap()
}

fn params(g: &Garment) -> ClothParams {
    ClothParams {
        thickness: 0.6 * g.edge_length,
        ..Default::default()
    }
}

#[test]
fn garment_pinned_at_two_corners_settles_without_nan_and_with_bounded_stretch() {
    let g = garment(Category::Shirt, 0.035);
    // Hang the canonical shape 1 m above the table from its two shoulder points.
    let x0: Vec<[f32; 3]> = g
        .canonical
        .iter()
        .map(|p| [p[0], p[1] + 1.0, p[2]])
        .collect();
    let mut c = Cloth::new(&g, x0, params(&g));
    for (hand, kp) in g.keypoints.top.iter().enumerate() {
        c.grasp(hand, [kp[0], kp[1] + 1.0, 0.0]);
    }
    let pinned: Vec<Vec<u32>> = c
        .hands
        .iter()
        .map(|h| h.as_ref().unwrap().ids.clone())
        .collect();
    let before: Vec<[f32; 3]> = pinned.iter().flatten().map(|&i| c.x[i as usize]).collect();
    for _ in 0..240 {
        c.step();
        assert!(c.is_finite());
    }
    let (max_strain, mean_strain) = c.strain();
    let vmax = c.v.iter().map(|v| geom::norm(*v)).fold(0.0f32, f32::max);
    eprintln!("hanging: max strain {max_strain:.4}, mean {mean_strain:.4}, max speed {vmax:.4}");
    assert!(max_strain < 0.2, "max strain {max_strain}");
    assert!(mean_strain < 0.02, "mean strain {mean_strain}");
    assert!(vmax < 0.2, "not settled: {vmax} m/s");
    // Pinned vertices did not move; the rest hangs below them.
    let after: Vec<[f32; 3]> = pinned.iter().flatten().map(|&i| c.x[i as usize]).collect();
    assert_eq!(before, after);
    let low = c.x.iter().map(|p| p[1]).fold(f32::MAX, f32::min);
    assert!(low < 1.0 + 0.05 && low > 0.0, "lowest point {low}");
}

#[test]
fn grasped_vertices_follow_the_gripper_exactly() {
    let g = garment(Category::Skirt, 0.04);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let x0 = script::flat_layout(&g, 0.024, 0.0, &mut rng);
    let mut c = Cloth::new(&g, x0, params(&g));
    let p = c.x[10];
    let ids = c.grasp(0, p);
    assert!(!ids.is_empty() && ids.len() <= 8 && ids.contains(&10));
    let offsets: Vec<[f32; 3]> = ids.iter().map(|&i| geom::sub(c.x[i as usize], p)).collect();
    let to = [p[0] + 0.2, p[1] + 0.3, p[2] - 0.1];
    c.move_hand(0, to, 0.5, 0.1);
    for k in 0..45 {
        c.step();
        let hp = c.hand_position(0).unwrap();
        for (&i, o) in ids.iter().zip(&offsets) {
            assert!(
                geom::dist(c.x[i as usize], geom::add(hp, *o)) < 1e-4,
                "step {k}"
            );
        }
    }
    assert!(geom::dist(c.hand_position(0).unwrap(), to) < 1e-5);
    c.release(0);
    for _ in 0..30 {
        c.step();
    }
    assert!(c.is_finite());
}

/// Drops the flat two-layer layout and returns the smallest distance between a front vertex and its back copy
/// among pairs that are far apart in the canonical shape.
fn layer_gap_after_drop(self_collision: bool) -> (f32, f32, Cloth) {
    let g = garment(Category::Top, 0.035);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let p = ClothParams {
        self_collision,
        ..params(&g)
    };
    let t = p.thickness;
    let x0 = script::flat_layout(&g, t, 0.0, &mut rng);
    let mut c = Cloth::new(&g, x0, p);
    for _ in 0..90 {
        c.step();
    }
    // Front/back copies share a pattern point.
    let mut min_gap = f32::MAX;
    for i in 0..g.num_verts() {
        for j in (i + 1)..g.num_verts() {
            if g.pattern[i] == g.pattern[j] && geom::dist(g.canonical[i], g.canonical[j]) > 2.0 * t
            {
                min_gap = min_gap.min(geom::dist(c.x[i], c.x[j]));
            }
        }
    }
    (min_gap, t, c)
}

#[test]
fn self_collision_keeps_the_two_layers_apart_and_the_table_holds() {
    let (gap, t, c) = layer_gap_after_drop(true);
    eprintln!("layer gap with self-collision: {gap:.4} (thickness {t:.4})");
    assert!(gap > 0.5 * t, "layers {gap} apart, thickness {t}");
    let r = 0.5 * t;
    assert!(
        c.x.iter().all(|p| p[1] >= r - 1e-5),
        "a particle is below the table"
    );
    // Settled on the table: slow and flat.
    let vmax = c.v.iter().map(|v| geom::norm(*v)).fold(0.0f32, f32::max);
    assert!(vmax < 0.1, "still moving at {vmax} m/s");
    assert!(c.x.iter().all(|p| p[1] < 0.06));
    // The same drop without self-collision lets the top layer fall onto the bottom one: the test can fail.
    let (gap_off, _, _) = layer_gap_after_drop(false);
    eprintln!("layer gap without self-collision: {gap_off:.4}");
    assert!(
        gap_off < 0.5 * t,
        "without self-collision the layers stayed {gap_off} apart"
    );
}

#[test]
fn table_friction_stops_sliding() {
    let g = garment(Category::Skirt, 0.04);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let x0 = script::flat_layout(&g, 0.024, 0.0, &mut rng);
    let mut c = Cloth::new(&g, x0, params(&g));
    for _ in 0..60 {
        c.step();
    }
    // Give the whole cloth a horizontal push of 0.5 m/s; friction must stop it within 1 s, well short of the
    // 0.5 m it would travel without friction.
    let start = c.x.clone();
    for v in c.v.iter_mut() {
        v[0] += 0.5;
    }
    for _ in 0..60 {
        c.step();
    }
    let mean_dx: f32 =
        c.x.iter()
            .zip(&start)
            .map(|(a, b)| a[0] - b[0])
            .sum::<f32>()
            / start.len() as f32;
    let vmax = c.v.iter().map(|v| geom::norm(*v)).fold(0.0f32, f32::max);
    eprintln!("slide {mean_dx:.4} m, residual speed {vmax:.4}");
    assert!(mean_dx > 0.0 && mean_dx < 0.15, "slid {mean_dx} m");
    assert!(vmax < 0.05);
}
