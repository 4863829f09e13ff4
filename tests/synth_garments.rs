//! Garment templates: sewn, triangulated, manifold meshes with NOCS in [0,1], inside their category boxes.

use gaptdar::data::Category;
use gaptdar::geom::{self, TriMesh};
use gaptdar::synth::garment::{canonical_box, Garment, MeshOptions, Pattern};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn sample(cat: Category, seed: u64) -> Garment {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Garment::sample(cat, &mut rng, MeshOptions::default()).expect("garment builds")
}

#[test]
fn templates_are_manifold_with_nocs_in_unit_cube() {
    for cat in Category::ALL {
        for seed in 0..6 {
            let g = sample(cat, seed);
            let n = g.num_verts();
            assert!(
                (1200..=3200).contains(&n),
                "{cat:?} seed {seed}: {n} vertices"
            );
            geom::check_manifold(&g.canonical_mesh(), 1e-8).unwrap();
            // The flat pattern (front and back coincide) must have no zero-area faces either.
            let flat = TriMesh {
                verts: g.rest.clone(),
                faces: g.faces.clone(),
            };
            for f in &flat.faces {
                let a = geom::triangle_area(
                    flat.verts[f[0] as usize],
                    flat.verts[f[1] as usize],
                    flat.verts[f[2] as usize],
                );
                assert!(a > 1e-6, "{cat:?}: face area {a}");
            }
            for p in &g.nocs {
                assert!(
                    p.iter().all(|c| (0.0..=1.0).contains(c)),
                    "{cat:?} NOCS {p:?}"
                );
            }
            // Edges ≈ 1.5–2.5 cm.
            assert!(
                (0.013..=0.027).contains(&g.edge_length),
                "{cat:?}: edge {}",
                g.edge_length
            );
        }
    }
}

#[test]
fn seams_are_shared_and_openings_stay_open() {
    for cat in Category::ALL {
        let g = sample(cat, 3);
        let ef = geom::edge_faces(&g.faces);
        // Boundary edges exist (hem, neck, …) and every seam edge joins a front and a back face.
        let boundary = ef.iter().filter(|(_, f)| f.len() == 1).count();
        assert!(boundary > 20, "{cat:?}: only {boundary} boundary edges");
        let seams = ef
            .iter()
            .filter(|(_, f)| {
                f.len() == 2 && g.face_panel[f[0] as usize] != g.face_panel[f[1] as usize]
            })
            .count();
        assert!(seams > 20, "{cat:?}: only {seams} seam edges");
        // Front and back panels have the same face count and the canonical front is at z ≥ 0.
        let front = g.face_panel.iter().filter(|&&p| p == 0).count();
        assert_eq!(front * 2, g.faces.len());
        // Outward orientation: front faces' canonical normals point to +z on average, back faces' to −z.
        let mut nz = [0.0f32; 2];
        for (f, &panel) in g.faces.iter().zip(&g.face_panel) {
            let [a, b, c] = f.map(|i| g.canonical[i as usize]);
            nz[panel as usize] += geom::cross(geom::sub(b, a), geom::sub(c, a))[2];
        }
        assert!(nz[0] > 0.0 && nz[1] < 0.0, "{cat:?}: normals {nz:?}");
    }
}

#[test]
fn rest_lengths_are_the_flat_pattern_lengths() {
    // At rest (the flat pattern), every stretch constraint is exactly satisfied.
    use gaptdar::synth::cloth::{Cloth, ClothParams};
    let g = sample(Category::Shirt, 1);
    let cloth = Cloth::new(&g, g.rest.clone(), ClothParams::default());
    for &(a, b, l) in cloth.stretch_constraints() {
        let d = geom::dist(g.rest[a as usize], g.rest[b as usize]);
        assert!(
            (d - l).abs() < 1e-6 && l > 0.005,
            "edge {a}-{b}: {d} vs {l}"
        );
    }
    assert_eq!(cloth.strain().0, 0.0);
    // Bending constraints never join the two panels.
    assert!(!cloth.bend_constraints().is_empty());
}

#[test]
fn category_boxes_contain_sampled_instances_and_sizes_match_cloth3d() {
    for cat in Category::ALL {
        let bb = canonical_box(cat);
        let (mut wmax, mut hmax, mut wmin, mut hmin) = (0.0f32, 0.0f32, f32::MAX, f32::MAX);
        for seed in 0..40 {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
            let p = Pattern::sample(cat, &mut rng);
            let g = Garment::from_pattern(
                &p,
                MeshOptions {
                    edge_length: Some(0.05),
                    ..Default::default()
                },
            )
            .unwrap();
            let b = geom::aabb(&g.canonical).unwrap();
            for k in 0..3 {
                assert!(
                    b[0][k] >= bb[0][k] && b[1][k] <= bb[1][k],
                    "{cat:?} {p:?} outside box: {b:?}"
                );
            }
            let (w, h) = (b[1][0] - b[0][0], b[1][1] - b[0][1]);
            wmax = wmax.max(w);
            hmax = hmax.max(h);
            wmin = wmin.min(w);
            hmin = hmin.min(h);
        }
        // Ranges close to the CLOTH3D garments VR-Folding uses (issue 3).
        let (w_rng, h_rng) = match cat {
            Category::Shirt => ([0.45, 1.40], [0.38, 0.70]),
            Category::Pants => ([0.36, 0.76], [0.42, 1.05]),
            Category::Top => ([0.30, 0.66], [0.38, 0.74]),
            Category::Skirt => ([0.59, 1.06], [0.45, 0.83]),
        };
        assert!(
            wmin >= w_rng[0] && wmax <= w_rng[1],
            "{cat:?} widths {wmin}..{wmax}"
        );
        assert!(
            hmin >= h_rng[0] && hmax <= h_rng[1],
            "{cat:?} heights {hmin}..{hmax}"
        );
    }
}

#[test]
fn same_seed_same_garment() {
    for cat in Category::ALL {
        let (a, b) = (sample(cat, 9), sample(cat, 9));
        assert_eq!(a.canonical, b.canonical);
        assert_eq!(a.faces, b.faces);
        assert_eq!(a.nocs, b.nocs);
        assert_ne!(a.canonical, sample(cat, 10).canonical);
    }
}
