//! Mesh files: OBJ through the `tobj` crate, PLY (ASCII and binary, vertex `x y z` and a face index list) by a
//! small reader here. PLY is hand-written because the reader needs only positions and faces, and the PLY crates on
//! crates.io (`ply-rs` and its forks) are unmaintained; the subset here is ~150 lines and fully tested.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use super::TriMesh;
use crate::{Error, Result};

/// Reads a triangle mesh from an `.obj` or `.ply` file (chosen by extension, case-insensitive). Polygons are
/// fan-triangulated. Errors name the file and the cause.
pub fn load_mesh(path: &Path) -> Result<TriMesh> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = BufReader::new(file);
    let mesh = match ext.as_str() {
        "obj" => load_obj(&mut reader, path)?,
        "ply" => load_ply(&mut reader, path)?,
        _ => {
            return Err(Error::invalid(format!(
                "{}: unsupported mesh format {ext:?} (expected .obj or .ply)",
                path.display()
            )))
        }
    };
    if mesh.faces.is_empty() {
        return Err(Error::invalid(format!(
            "{}: mesh has no faces",
            path.display()
        )));
    }
    if mesh.verts.iter().flatten().any(|c| !c.is_finite()) {
        return Err(Error::invalid(format!(
            "{}: non-finite vertex coordinate",
            path.display()
        )));
    }
    Ok(mesh)
}

/// The fuzzing harness of mesh import (`fuzz/fuzz_targets/mesh_import.rs`, replayed by
/// `tests/fuzz_regressions.rs`): the first byte picks OBJ (even) or PLY (odd), the rest is the file; a parsed mesh
/// then goes through [`crate::geom::repair::repair`]. Any input must give `Ok` or an `Err`, never a panic.
pub fn fuzz_import(data: &[u8]) -> Result<()> {
    let Some((&kind, body)) = data.split_first() else {
        return Err(Error::invalid("empty input"));
    };
    let path = Path::new(if kind % 2 == 0 {
        "fuzz.obj"
    } else {
        "fuzz.ply"
    });
    let mut reader = std::io::Cursor::new(body);
    let mesh = if kind % 2 == 0 {
        load_obj(&mut reader, path)?
    } else {
        load_ply(&mut reader, path)?
    };
    // Bound the work of one input (the fuzzer's time limit is per input).
    if mesh.verts.len() > 100_000 || mesh.faces.len() > 200_000 {
        return Err(Error::invalid("mesh too large for one fuzz input"));
    }
    crate::geom::repair::repair(&mesh, &crate::geom::repair::RepairOptions::default()).map(|_| ())
}

fn load_obj(reader: &mut impl BufRead, path: &Path) -> Result<TriMesh> {
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
    };
    // Materials are irrelevant here; a missing .mtl must not fail the load.
    let (models, _materials) =
        tobj::load_obj_buf(reader, &opts, |_| Ok((Vec::new(), Default::default())))
            .map_err(|e| Error::invalid(format!("{}: OBJ parse error: {e}", path.display())))?;
    let mut mesh = TriMesh::default();
    for m in models {
        let base = mesh.verts.len() as u32;
        let pos = &m.mesh.positions;
        mesh.verts
            .extend(pos.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        let nv = (pos.len() / 3) as u32;
        for t in m.mesh.indices.chunks_exact(3) {
            if t.iter().any(|&i| i >= nv) {
                return Err(Error::invalid(format!(
                    "{}: face index out of range",
                    path.display()
                )));
            }
            mesh.faces.push([base + t[0], base + t[1], base + t[2]]);
        }
    }
    Ok(mesh)
}

#[derive(Clone, Copy, PartialEq)]
enum PlyFormat {
    Ascii,
    BinaryLe,
    BinaryBe,
}

#[derive(Clone, Copy)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
}

enum Prop {
    Scalar(String, Scalar),
    List(String, Scalar, Scalar),
}

struct Element {
    name: String,
    count: usize,
    props: Vec<Prop>,
}

/// Reads values of one PLY body, either whitespace-separated text (one element instance per line, as the format
/// prescribes, so a header whose counts lie shows up at the first line of the wrong length) or packed binary.
struct PlyBody<'a, R: BufRead> {
    reader: &'a mut R,
    format: PlyFormat,
    tokens: std::vec::IntoIter<String>,
}

impl<R: BufRead> PlyBody<'_, R> {
    /// Starts the next element instance: for text, reads its line (blank lines skipped).
    fn start_record(&mut self) -> std::result::Result<(), String> {
        if self.format != PlyFormat::Ascii {
            return Ok(());
        }
        loop {
            let mut line = String::new();
            let n = self
                .reader
                .read_line(&mut line)
                .map_err(|e| format!("unreadable: {e}"))?;
            if n == 0 {
                return Err("missing: the body ends early".into());
            }
            let tokens: Vec<String> = line.split_whitespace().map(str::to_owned).collect();
            if !tokens.is_empty() {
                self.tokens = tokens.into_iter();
                return Ok(());
            }
        }
    }

    /// Ends an element instance: for text, its line must hold nothing more.
    fn end_record(&mut self) -> std::result::Result<(), String> {
        let left = self.tokens.len();
        if left > 0 {
            return Err(format!("has {left} value(s) more than its properties"));
        }
        Ok(())
    }

    fn read(&mut self, t: Scalar) -> std::result::Result<f64, String> {
        if self.format == PlyFormat::Ascii {
            let tok = self
                .tokens
                .next()
                .ok_or_else(|| "has fewer values than its properties".to_string())?;
            let v = if t.is_integer() {
                tok.parse::<i64>().map(|v| v as f64).ok()
            } else {
                tok.parse::<f64>().ok()
            };
            return v.ok_or_else(|| format!("has a bad number '{tok}'"));
        }
        let mut buf = [0u8; 8];
        let b = &mut buf[..t.size()];
        self.reader
            .read_exact(b)
            .map_err(|_| "missing: the body ends early".to_string())?;
        if self.format == PlyFormat::BinaryBe {
            b.reverse();
        }
        Ok(match t {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes(buf),
        })
    }

    /// Whether anything but blank text follows the last element.
    fn has_trailing_data(&mut self) -> bool {
        let mut rest = Vec::new();
        // Bounded: a few bytes tell.
        let _ = self.reader.by_ref().take(4096).read_to_end(&mut rest);
        match self.format {
            PlyFormat::Ascii => rest.iter().any(|c| !c.is_ascii_whitespace()),
            _ => !rest.is_empty(),
        }
    }
}

fn load_ply(reader: &mut impl BufRead, path: &Path) -> Result<TriMesh> {
    let bad = |what: String| Error::invalid(format!("{}: PLY {what}", path.display()));
    let mut line = String::new();
    let next_line = |reader: &mut dyn BufRead, line: &mut String| -> Result<()> {
        line.clear();
        let n = reader.read_line(line).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            return Err(Error::invalid(format!(
                "{}: PLY header ends early",
                path.display()
            )));
        }
        Ok(())
    };
    next_line(reader, &mut line)?;
    if line.trim() != "ply" {
        return Err(bad("magic 'ply' missing".into()));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        next_line(reader, &mut line)?;
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", f, _] => {
                format = Some(match *f {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::BinaryLe,
                    "binary_big_endian" => PlyFormat::BinaryBe,
                    other => return Err(bad(format!("unknown format {other}"))),
                })
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| bad(format!("bad element count {count}")))?,
                props: Vec::new(),
            }),
            ["property", "list", ct, it, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before element".into()))?;
                let (c, i) = (Scalar::parse(ct), Scalar::parse(it));
                match (c, i) {
                    (Some(c), Some(i)) => el.props.push(Prop::List(name.to_string(), c, i)),
                    _ => return Err(bad(format!("bad list type {ct} {it}"))),
                }
            }
            ["property", t, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before element".into()))?;
                let t = Scalar::parse(t).ok_or_else(|| bad(format!("bad type {t}")))?;
                el.props.push(Prop::Scalar(name.to_string(), t));
            }
            ["end_header"] => break,
            _ => {} // comment, obj_info, blank
        }
    }
    let format = format.ok_or_else(|| bad("no format line".into()))?;
    let mut body = PlyBody {
        reader,
        format,
        tokens: Vec::new().into_iter(),
    };
    let mut mesh = TriMesh::default();
    let ascii = format == PlyFormat::Ascii;
    for el in &elements {
        // An element without properties reads nothing, whatever its count says (a lying count of 10¹⁸ would
        // otherwise loop for ever: found by the mesh_import fuzzer, fuzz/regressions/mesh_import/).
        if el.props.is_empty() {
            continue;
        }
        for i in 0..el.count {
            // Every problem names the element instance, and says when the header's count is the likely liar.
            let at = |what: String| {
                let hint = if what.starts_with("missing") {
                    format!(" (the header's {} count is {})", el.name, el.count)
                } else if ascii {
                    " (is a count in the header wrong?)".to_string()
                } else {
                    String::new()
                };
                bad(format!("{} {i} {what}{hint}", el.name))
            };
            body.start_record().map_err(at)?;
            let mut xyz = [f64::NAN; 3];
            for p in &el.props {
                match p {
                    Prop::Scalar(name, t) => {
                        let v = body.read(*t).map_err(at)?;
                        match name.as_str() {
                            "x" => xyz[0] = v,
                            "y" => xyz[1] = v,
                            "z" => xyz[2] = v,
                            _ => {}
                        }
                    }
                    Prop::List(name, ct, it) => {
                        let n = body.read(*ct).map_err(at)?;
                        if !(0.0..=1024.0).contains(&n) {
                            return Err(at(format!("has a list of {n} values (at most 1024)")));
                        }
                        let n = n as usize;
                        let mut idx = Vec::with_capacity(n);
                        for _ in 0..n {
                            let v = body.read(*it).map_err(at)?;
                            if v < 0.0 {
                                return Err(at("has a negative vertex index".into()));
                            }
                            idx.push(v as u32);
                        }
                        if el.name == "face" && (name == "vertex_indices" || name == "vertex_index")
                        {
                            if n < 3 {
                                return Err(at(format!(
                                    "has {n} corner(s); a face needs 3 or more"
                                )));
                            }
                            for k in 1..n - 1 {
                                mesh.faces.push([idx[0], idx[k], idx[k + 1]]);
                            }
                        }
                    }
                }
            }
            body.end_record().map_err(at)?;
            if el.name == "vertex" {
                if xyz.iter().any(|c| c.is_nan()) {
                    return Err(bad("vertex without x, y, z".into()));
                }
                mesh.verts.push(xyz.map(|c| c as f32));
            }
        }
    }
    if body.has_trailing_data() {
        return Err(bad(
            "body has data after its last element (a count in the header is too small?)".into(),
        ));
    }
    let nv = mesh.verts.len() as u32;
    if let Some(&i) = mesh.faces.iter().flatten().find(|&&i| i >= nv) {
        return Err(bad(format!(
            "face index {i} out of range: the file has {nv} vertices"
        )));
    }
    Ok(mesh)
}

/// Writes `mesh` as ASCII PLY (used by tests and for exporting generated garments).
pub fn write_ply_ascii(path: &Path, mesh: &TriMesh) -> Result<()> {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = write!(
        s,
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.verts.len(),
        mesh.faces.len()
    );
    for v in &mesh.verts {
        let _ = writeln!(s, "{} {} {}", v[0], v[1], v[2]);
    }
    for f in &mesh.faces {
        let _ = writeln!(s, "3 {} {} {}", f[0], f[1], f[2]);
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}

/// Writes `mesh` as OBJ.
pub fn write_obj(path: &Path, mesh: &TriMesh) -> Result<()> {
    use std::fmt::Write as _;
    let mut s = String::new();
    for v in &mesh.verts {
        let _ = writeln!(s, "v {} {} {}", v[0], v[1], v[2]);
    }
    for f in &mesh.faces {
        let _ = writeln!(s, "f {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1);
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}
