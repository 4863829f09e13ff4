//! Bring-your-own garment: OBJ/PLY loading, welding, and typed errors for bad meshes.

use std::io::Write;

use gaptdar::data::{Category, Task};
use gaptdar::geom::{self, io, TriMesh};
use gaptdar::synth::garment::{Garment, MeshOptions, MAX_SIM_VERTICES};
use gaptdar::synth::{generate_video, GenConfig};
use gaptdar::Error;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn template() -> Garment {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    Garment::sample(
        Category::Skirt,
        &mut rng,
        MeshOptions {
            edge_length: Some(0.04),
            ..Default::default()
        },
    )
    .unwrap()
}

fn is_invalid(e: &Error, needle: &str) -> bool {
    matches!(e, Error::InvalidInput(m) if m.contains(needle))
}

#[test]
fn obj_and_ply_round_trip_and_simulate() {
    let dir = tempfile::tempdir().unwrap();
    let g = template();
    let mesh = g.canonical_mesh();
    for name in ["g.obj", "g.ply"] {
        let path = dir.path().join(name);
        if name.ends_with("obj") {
            io::write_obj(&path, &mesh).unwrap();
        } else {
            io::write_ply_ascii(&path, &mesh).unwrap();
        }
        let back = geom::load_mesh(&path).unwrap();
        // Same triangles in the same order (a reader may renumber vertices).
        assert_eq!(back.faces.len(), mesh.faces.len(), "{name}");
        for (fa, fb) in back.faces.iter().zip(&mesh.faces) {
            for k in 0..3 {
                assert!(
                    geom::dist(back.verts[fa[k] as usize], mesh.verts[fb[k] as usize]) < 1e-5,
                    "{name}"
                );
            }
        }
        let user = Garment::from_mesh(&back, Category::Skirt, 'y').unwrap();
        assert_eq!(user.num_verts(), g.num_verts());
        assert!(user.nocs.iter().flatten().all(|c| (0.0..=1.0).contains(c)));
    }
    // A z-up copy gives the same garment.
    let zup = TriMesh {
        verts: mesh.verts.iter().map(|v| [v[0], -v[2], v[1]]).collect(),
        faces: mesh.faces.clone(),
    };
    let a = Garment::from_mesh(&mesh, Category::Skirt, 'y').unwrap();
    let b = Garment::from_mesh(&zup, Category::Skirt, 'z').unwrap();
    for (p, q) in a.canonical.iter().zip(&b.canonical) {
        assert!(geom::dist(*p, *q) < 1e-6);
    }
    // And it runs through the whole pipeline.
    let mut cfg = GenConfig::new(Category::Skirt, Task::Folding);
    cfg.frames = 4;
    cfg.camera.points_per_view = 100;
    cfg.camera.width = 100;
    cfg.camera.height = 75;
    let v = generate_video(&cfg, 0, Some(&a)).unwrap();
    assert_eq!(v.frames.len(), 4);
}

#[test]
fn binary_ply_and_welding() {
    // A quad as two triangles with duplicated corner vertices, binary little-endian, double coordinates.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("quad.ply");
    let verts: [[f64; 3]; 6] = [
        [0.0, 0.0, 0.0],
        [0.3, 0.0, 0.0],
        [0.3, 0.3, 0.0],
        [0.0, 0.0, 0.0],
        [0.3, 0.3, 0.0],
        [0.0, 0.3, 0.0],
    ];
    let mut f = std::fs::File::create(&path).unwrap();
    write!(f, "ply\nformat binary_little_endian 1.0\ncomment test\nelement vertex 6\nproperty double x\nproperty double y\nproperty double z\nelement face 2\nproperty list uchar uint vertex_indices\nend_header\n").unwrap();
    for v in verts {
        for c in v {
            f.write_all(&c.to_le_bytes()).unwrap();
        }
    }
    for tri in [[0u32, 1, 2], [3, 4, 5]] {
        f.write_all(&[3u8]).unwrap();
        for i in tri {
            f.write_all(&i.to_le_bytes()).unwrap();
        }
    }
    drop(f);
    let m = geom::load_mesh(&path).unwrap();
    assert_eq!(m.verts.len(), 6);
    let w = geom::weld(&m, 1e-6);
    assert_eq!(w.verts.len(), 4);
    geom::check_manifold(&w, 1e-9).unwrap();
}

#[test]
fn bad_meshes_get_typed_errors_naming_the_cause() {
    let dir = tempfile::tempdir().unwrap();
    // Missing file → Io with the path.
    let missing = dir.path().join("nope.obj");
    assert!(matches!(geom::load_mesh(&missing), Err(Error::Io { path, .. }) if path == missing));
    // Garbage → parse error; unknown extension.
    let junk = dir.path().join("junk.ply");
    std::fs::write(&junk, "not a mesh").unwrap();
    assert!(is_invalid(&geom::load_mesh(&junk).unwrap_err(), "PLY"));
    let stl = dir.path().join("x.stl");
    std::fs::write(&stl, "solid").unwrap();
    assert!(is_invalid(
        &geom::load_mesh(&stl).unwrap_err(),
        "unsupported"
    ));
    let bad_index = dir.path().join("bad.obj");
    std::fs::write(&bad_index, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n").unwrap();
    assert!(geom::load_mesh(&bad_index).is_err());

    let g = template();
    let good = g.canonical_mesh();
    // What mesh tools mend is repaired on import, and said (docs/bad-input.md): a third face on an existing edge
    // is dropped, and so is a degenerate face of three collinear vertices.
    let opts = gaptdar::geom::repair::RepairOptions::default();
    let mut nm = good.clone();
    let f0 = nm.faces[0];
    nm.verts.push([0.0, 0.3, 0.3]);
    nm.faces.push([f0[0], f0[1], (nm.verts.len() - 1) as u32]);
    let (g_nm, r) = Garment::from_mesh_with(&nm, Category::Skirt, 'y', &opts).unwrap();
    assert_eq!(
        (r.non_manifold_faces, g_nm.faces.len()),
        (1, good.faces.len()),
        "{r}"
    );
    let mut dg = good.clone();
    let b = dg.verts.len() as u32;
    dg.verts
        .extend([[0.0, 0.2, 0.3], [0.05, 0.2, 0.3], [0.1, 0.2, 0.3]]);
    dg.faces.push([b, b + 1, b + 2]);
    let (g_dg, r) = Garment::from_mesh_with(&dg, Category::Skirt, 'y', &opts).unwrap();
    assert_eq!(
        (r.degenerate_faces, g_dg.faces.len()),
        (1, good.faces.len()),
        "{r}"
    );
    // Too big for the category box (a skirt in centimetres).
    let cm = TriMesh {
        verts: good.verts.iter().map(|v| geom::scale(*v, 100.0)).collect(),
        faces: good.faces.clone(),
    };
    assert!(is_invalid(
        &Garment::from_mesh(&cm, Category::Skirt, 'y').unwrap_err(),
        "does not fit"
    ));
    // Too many vertices: a fine grid sheet.
    let n = (MAX_SIM_VERTICES as f32).sqrt() as u32 + 2;
    let mut grid = TriMesh::default();
    for j in 0..n {
        for i in 0..n {
            grid.verts
                .push([i as f32 * 0.5 / n as f32, j as f32 * 0.5 / n as f32, 0.0]);
        }
    }
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let a = j * n + i;
            grid.faces.push([a, a + 1, a + n + 1]);
            grid.faces.push([a, a + n + 1, a + n]);
        }
    }
    assert!(is_invalid(
        &Garment::from_mesh(&grid, Category::Skirt, 'y').unwrap_err(),
        "at most"
    ));
    // Bad up axis.
    assert!(is_invalid(
        &Garment::from_mesh(&good, Category::Skirt, 'x').unwrap_err(),
        "up axis"
    ));
}

/// PLY files whose header lies about the body: each is refused with the element instance where the lie shows,
/// never read as a shifted mesh. ASCII PLY has one element instance per line, so a wrong count shows at the
/// first line of the wrong length.
#[test]
fn lying_ply_headers_are_refused_where_the_lie_shows() {
    let dir = tempfile::tempdir().unwrap();
    let head = |nv: u64, nf: u64| {
        format!(
            "ply\nformat ascii 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n\
             element face {nf}\nproperty list uchar int vertex_indices\nend_header\n"
        )
    };
    let body = "0 0 0\n1 0 0\n0 1 0\n1 1 0\n3 0 1 2\n3 1 3 2\n";
    let cases = [
        // (header vertex count, face count, body, what the error must say)
        (5, 2, body.to_string(), "vertex 4 has 1 value(s) more"),
        (3, 2, body.to_string(), "face 0 has 1 corner(s)"),
        (4, 3, body.to_string(), "face 2 missing"),
        (4, 1, body.to_string(), "data after its last element"),
        (
            10u64.pow(12),
            2,
            body.to_string(),
            "vertex 4 has 1 value(s) more",
        ),
        (
            4,
            2,
            body.replace("3 1 3 2", "3 1 3.5 2"),
            "face 1 has a bad number '3.5'",
        ),
        (
            4,
            2,
            body.replace("3 1 3 2", "3 1 3"),
            "face 1 has fewer values",
        ),
        (
            4,
            2,
            body.replace("3 1 3 2", "3 1 9 2"),
            "face index 9 out of range: the file has 4 vertices",
        ),
    ];
    for (k, (nv, nf, body, needle)) in cases.into_iter().enumerate() {
        let path = dir.path().join(format!("lie{k}.ply"));
        std::fs::write(&path, head(nv, nf) + &body).unwrap();
        let e = geom::load_mesh(&path).unwrap_err();
        assert!(
            is_invalid(&e, needle) && e.to_string().contains(&format!("lie{k}.ply")),
            "case {k}: {e}"
        );
    }
    // The honest header reads.
    let ok = dir.path().join("ok.ply");
    std::fs::write(&ok, head(4, 2) + body).unwrap();
    let m = geom::load_mesh(&ok).unwrap();
    assert_eq!((m.verts.len(), m.faces.len()), (4, 2));
    // Binary: a count larger than the body.
    let bin = dir.path().join("short.ply");
    let mut f = std::fs::File::create(&bin).unwrap();
    write!(f, "ply\nformat binary_little_endian 1.0\nelement vertex 1000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n").unwrap();
    f.write_all(&[0u8; 36]).unwrap();
    drop(f);
    let e = geom::load_mesh(&bin).unwrap_err();
    assert!(is_invalid(&e, "vertex 3 missing"), "{e}");
    // A NaN vertex names the file.
    let nan = dir.path().join("nan.obj");
    std::fs::write(&nan, "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
    let e = geom::load_mesh(&nan).unwrap_err();
    assert!(e.to_string().contains("nan.obj"), "{e}");
}
