//! Mesh repair on import (`geom::repair`): a mesh with the defects of real garment meshes — flipped faces,
//! duplicated vertices, a degenerate face, a duplicate face, a face at a non-manifold edge, a bow-tie vertex, a
//! tiny extra component — is repaired into a manifold, consistently oriented mesh that the cloth simulator takes.

use gaptdar::data::Category;
use gaptdar::geom::repair::{repair, RepairOptions};
use gaptdar::geom::{check_manifold, TriMesh};
use gaptdar::synth::garment::Garment;

/// An open tube (a sleeve-like garment body) of `rings` × `segments` vertices, radius `r`, height `h`, y up,
/// faces oriented outward.
fn tube(rings: usize, segments: usize, r: f32, h: f32) -> TriMesh {
    let mut verts = Vec::new();
    for i in 0..rings {
        for j in 0..segments {
            let a = std::f32::consts::TAU * j as f32 / segments as f32;
            verts.push([r * a.cos(), h * i as f32 / (rings - 1) as f32, r * a.sin()]);
        }
    }
    let mut faces = Vec::new();
    for i in 0..rings - 1 {
        for j in 0..segments {
            let (a, b) = (
                (i * segments + j) as u32,
                (i * segments + (j + 1) % segments) as u32,
            );
            let (c, d) = (a + segments as u32, b + segments as u32);
            faces.push([a, c, b]);
            faces.push([b, c, d]);
        }
    }
    TriMesh { verts, faces }
}

/// Signed volume of a closed-ish mesh about its centroid (positive = outward for a tube closed by its axis).
fn outward_score(m: &TriMesh) -> f64 {
    // Sum of (face centre − axis) · face normal: positive when normals point away from the y axis.
    m.faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| m.verts[i as usize]);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            let centre = [(a[0] + b[0] + c[0]) / 3.0, 0.0, (a[2] + b[2] + c[2]) / 3.0];
            (centre[0] * n[0] + centre[2] * n[2]) as f64
        })
        .sum()
}

#[test]
fn a_clean_mesh_is_left_alone() {
    let m = tube(6, 16, 0.2, 0.5);
    let (fixed, report) = repair(&m, &RepairOptions::default()).unwrap();
    assert!(report.is_clean(), "{report}");
    assert_eq!(fixed, m);
    assert_eq!(report.to_string(), "mesh repair: nothing to repair");
}

#[test]
fn a_mesh_from_the_wild_is_repaired_and_simulates() {
    let clean = tube(8, 20, 0.2, 0.6);
    let mut m = clean.clone();
    let n = m.verts.len() as u32;
    // Every third face flipped (what fails the importer's orientation check today).
    for f in m.faces.iter_mut().step_by(3) {
        f.swap(1, 2);
    }
    // Face 1 gets its own copies of its vertices (duplicated vertices, welded back).
    let f1 = m.faces[1];
    for (k, &v) in f1.iter().enumerate() {
        m.verts.push(m.verts[v as usize]);
        m.faces[1][k] = n + k as u32;
    }
    // A degenerate face (repeated vertex), a duplicate face and a zero-area face.
    m.faces.push([0, 0, 1]);
    m.faces.push(m.faces[5]);
    m.verts.push(m.verts[3]);
    m.faces.push([3, (m.verts.len() - 1) as u32, 4]);
    // A third face on an existing edge (non-manifold), to a vertex off the surface.
    m.verts.push([0.0, 0.3, 0.0]);
    let e = m.faces[10];
    m.faces.push([e[0], e[1], (m.verts.len() - 1) as u32]);
    // A tiny extra component: one triangle far away.
    let base = m.verts.len() as u32;
    m.verts
        .extend([[2.0, 0.0, 0.0], [2.01, 0.0, 0.0], [2.0, 0.01, 0.0]]);
    m.faces.push([base, base + 1, base + 2]);
    assert!(check_manifold(&m, 1e-10).is_err());

    let (fixed, report) = repair(&m, &RepairOptions::default()).unwrap();
    check_manifold(&fixed, 1e-10).unwrap();
    assert!(report.welded_vertices >= 3, "{report}");
    assert_eq!(report.degenerate_faces, 2, "{report}");
    assert_eq!(report.duplicate_faces, 1, "{report}");
    assert_eq!(report.non_manifold_faces, 1, "{report}");
    assert_eq!(report.dropped_components, 1, "{report}");
    assert!(report.flipped_faces > 0, "{report}");
    assert_eq!(fixed.faces.len(), clean.faces.len());
    assert_eq!(fixed.verts.len(), clean.verts.len());
    // One orientation everywhere, and the same as the clean mesh's up to a global flip.
    assert!(outward_score(&fixed).abs() > 0.9 * outward_score(&clean).abs());
    let line = report.to_string();
    assert!(
        line.starts_with("mesh repair: ") && !line.contains('\n'),
        "{line}"
    );

    // The repaired mesh imports as a garment and simulates (a few cloth steps stay finite).
    let (g, r2) =
        Garment::from_mesh_with(&m, Category::Shirt, 'y', &RepairOptions::default()).unwrap();
    assert_eq!(r2, report);
    let mut cloth = gaptdar::synth::cloth::Cloth::new(
        &g,
        g.canonical.clone(),
        gaptdar::synth::cloth::ClothParams::default(),
    );
    for _ in 0..20 {
        cloth.step();
    }
    assert!(cloth.x.iter().flatten().all(|x| x.is_finite()));
    // It fell under gravity without exploding (no vertex moved more than a metre).
    let moved = cloth
        .x
        .iter()
        .zip(&g.canonical)
        .map(|(a, b)| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        })
        .fold(0.0f32, f32::max);
    assert!(moved > 0.0 && moved < 1.0, "{moved}");
}

#[test]
fn a_bow_tie_vertex_is_split() {
    // Two triangles touching at one vertex only.
    let m = TriMesh {
        verts: vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, -1.0, 0.0],
        ],
        faces: vec![[0, 1, 2], [0, 3, 4]],
    };
    assert!(check_manifold(&m, 1e-10).is_err());
    let opts = RepairOptions {
        min_component_fraction: 0.0,
        ..RepairOptions::default()
    };
    let (fixed, report) = repair(&m, &opts).unwrap();
    assert_eq!(report.split_vertices, 1, "{report}");
    assert_eq!(fixed.verts.len(), 6);
    check_manifold(&fixed, 1e-10).unwrap();
}

#[test]
fn what_cannot_be_mended_is_refused_with_the_reason() {
    // A Möbius strip: no consistent orientation exists.
    let k = 12;
    let mut verts = Vec::new();
    for i in 0..k {
        let t = std::f32::consts::TAU * i as f32 / k as f32;
        let (c, s) = ((t / 2.0).cos(), (t / 2.0).sin());
        for w in [-0.1f32, 0.1] {
            verts.push([(1.0 + w * c) * t.cos(), w * s, (1.0 + w * c) * t.sin()]);
        }
    }
    let mut faces = Vec::new();
    for i in 0..k as u32 {
        let (a, b) = (2 * i, 2 * i + 1);
        let (c, d) = if i + 1 == k as u32 {
            (1, 0)
        } else {
            (2 * i + 2, 2 * i + 3)
        };
        faces.push([a, b, c]);
        faces.push([b, d, c]);
    }
    let e = repair(&TriMesh { verts, faces }, &RepairOptions::default()).unwrap_err();
    assert!(e.to_string().contains("not orientable"), "{e}");
    // NaN coordinates and nothing but degenerate faces are named as such.
    let nan = TriMesh {
        verts: vec![[0.0, 0.0, 0.0], [f32::NAN, 0.0, 0.0], [0.0, 1.0, 0.0]],
        faces: vec![[0, 1, 2]],
    };
    assert!(repair(&nan, &RepairOptions::default())
        .unwrap_err()
        .to_string()
        .contains("not finite"));
    let flat = TriMesh {
        verts: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
        faces: vec![[0, 1, 2]],
    };
    assert!(repair(&flat, &RepairOptions::default())
        .unwrap_err()
        .to_string()
        .contains("no usable faces"));
}

#[test]
fn meshes_in_centimetres_are_recognised() {
    let mut m = tube(6, 16, 0.2, 0.5);
    m.verts.iter_mut().for_each(|v| *v = v.map(|c| 100.0 * c));
    let e = Garment::from_mesh(&m, Category::Shirt, 'y').unwrap_err();
    assert!(
        e.to_string().contains("centimetres") && e.to_string().contains("--scale 0.01"),
        "{e}"
    );
}
