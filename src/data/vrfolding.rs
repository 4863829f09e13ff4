//! The VR-Folding dataset layout (GarmentTracking, CVPR 2023): reader and writer.
//!
//! A category root (e.g. `vr_folding_dataset.zarr/Tshirt`) is a zarr v2 group:
//!
//! ```text
//! <root>/samples/<inst5>_<Cat>_<video6>_<frame6>/   .zattrs: video_id, instance_id, scale, sample_id, garment_name
//!     point_cloud/{point <f2 (N,3), nocs <f2 (N,3), rgb |u1 (N,3), cls |u1 (N,), sizes <i8 (views,)}
//!     mesh/{cloth_verts <f4 (V,3), cloth_nocs_verts <f4 (V,3), cloth_faces_tri <i4 (F,3)}
//!     grip_vertex_id/{left,right}_grip_vertex_id <i4 (k,)      [-1] when that hand grips nothing
//!     hand_pose/{left,right}_hand_{pos,euler} <f4 (25,3)       optional
//! <root>/summary/{cloth_canonical_aabb_union, cloth_aabb_union} <f4 (2,3)
//! <root>/instances/...                                          optional, not read here
//! ```
//!
//! [`Dataset::open`] lists the keys and reads each sample's attrs, nothing else; frames are read on demand with
//! [`Dataset::read_frame`]. Videos and grip intervals follow GarmentTracking's `tracking_dataset.py` exactly (see
//! docs/data-format.md). [`Writer`] writes the same layout the way GarmentTracking's own writer does.
//!
//! ```no_run
//! use gaptdar::data::{Dataset, Split};
//! let ds = Dataset::open("vr_folding_dataset.zarr/Tshirt")?;
//! for video in ds.videos() {
//!     println!("video {}: {} frames", video.video_id, video.frames.len());
//! }
//! let test = ds.split_frames(Split::Test)?;
//! let frame = ds.read_frame(test[0])?;
//! println!("{} points, {} mesh vertices", frame.points.len(), frame.mesh.verts.len());
//! # Ok::<(), gaptdar::Error>(())
//! ```

use super::category::Category;
use super::split::{split_instances, Split};
use super::zarr::{self, ArrayData};
use crate::{Error, Result};
use serde_json::{Map, Value};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A garment mesh: task-space vertices of one frame, their canonical (NOCS) positions, and triangles.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mesh {
    /// Task-space (world) positions, metres, Y up.
    pub verts: Vec<[f32; 3]>,
    /// Canonical positions in \[0,1\]³; the same in every frame of an instance.
    pub nocs_verts: Vec<[f32; 3]>,
    /// Triangles as vertex indices; the topology is fixed per instance.
    pub faces: Vec<[u32; 3]>,
}

/// The VR hand poses of a frame (25 joints per hand).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HandPose {
    /// Left-hand joint positions (`left_hand_pos`), one row per joint, as stored.
    pub left_pos: Vec<[f32; 3]>,
    /// Right-hand joint positions (`right_hand_pos`), one row per joint, as stored.
    pub right_pos: Vec<[f32; 3]>,
    /// Left-hand joint orientations as Euler angles (`left_hand_euler`), as stored.
    pub left_euler: Vec<[f32; 3]>,
    /// Right-hand joint orientations as Euler angles (`right_hand_euler`), as stored.
    pub right_euler: Vec<[f32; 3]>,
}

/// A sample's `.zattrs`, kept as the JSON object read so a round trip is exact.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SampleAttrs(pub Map<String, Value>);

impl SampleAttrs {
    /// The attrs VR-Folding stores: `video_id` as a zero-padded 6-character string, the rest as zarr-python
    /// wrote them (`instance_id` an integer, `scale` a float).
    pub fn new(sample_id: &str, video: u32, instance: u32, garment_name: &str, scale: f64) -> Self {
        let mut m = Map::new();
        m.insert("garment_name".into(), garment_name.into());
        m.insert("instance_id".into(), instance.into());
        m.insert("sample_id".into(), sample_id.into());
        m.insert("scale".into(), scale.into());
        m.insert("video_id".into(), format!("{video:06}").into());
        SampleAttrs(m)
    }

    fn str_or_number(&self, key: &str) -> Option<String> {
        match self.0.get(key)? {
            Value::String(s) => Some(s.clone()),
            Value::Number(n) => Some(n.to_string()),
            _ => None,
        }
    }

    /// `video_id`, as stored (GarmentTracking compares it as a string, zero-padded to 6).
    pub fn video_id(&self) -> Option<String> {
        self.str_or_number("video_id")
            .map(|v| match v.parse::<u64>() {
                Ok(n) => format!("{n:06}"),
                Err(_) => v,
            })
    }

    /// `instance_id` as text (an integer in VR-Folding).
    pub fn instance_id(&self) -> Option<String> {
        self.str_or_number("instance_id")
    }

    /// `garment_name`.
    pub fn garment_name(&self) -> Option<&str> {
        self.0.get("garment_name").and_then(Value::as_str)
    }

    /// `scale` (meaning undocumented; no metric uses it).
    pub fn scale(&self) -> Option<f64> {
        self.0.get("scale").and_then(Value::as_f64)
    }
}

/// One frame of a video: the fused partial point cloud with its GT NOCS, the full mesh, and the grips.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// The sample key, `<inst5>_<Cat>_<video6>_<frame6>`.
    pub key: String,
    /// The sample's `.zattrs`.
    pub attrs: SampleAttrs,
    /// World positions of the fused cloud, metres.
    pub points: Vec<[f32; 3]>,
    /// GT canonical coordinates of each point, \[0,1\]³.
    pub nocs: Vec<[f32; 3]>,
    /// Colour of each point, 8-bit RGB.
    pub rgb: Vec<[u8; 3]>,
    /// 0 = garment (foreground), anything else = table/background.
    pub cls: Vec<u8>,
    /// Points per camera view.
    pub sizes: Vec<i64>,
    /// The full garment mesh at this frame.
    pub mesh: Mesh,
    /// Vertex ids held by the left hand, `[-1]` when empty.
    pub left_grip: Vec<i32>,
    /// Vertex ids held by the right hand, `[-1]` when empty.
    pub right_grip: Vec<i32>,
    /// The VR hand poses, when the sample stores `hand_pose/`.
    pub hand_pose: Option<HandPose>,
}

impl Frame {
    /// Whether either hand grips something (`left[0] != -1 || right[0] != -1`, as GarmentTracking tests it).
    pub fn is_gripped(&self) -> bool {
        is_gripped(&self.left_grip, &self.right_grip)
    }

    /// Indices of the garment points (cls 0).
    pub fn foreground(&self) -> Vec<usize> {
        (0..self.points.len())
            .filter(|&i| self.cls[i] == 0)
            .collect()
    }

    /// Checks that the arrays agree with each other; the writer refuses a frame that does not pass.
    pub fn validate(&self) -> Result<()> {
        let bad = |reason: String| Error::Inconsistent {
            path: PathBuf::from(&self.key),
            reason,
        };
        parse_sample_key(&self.key)?;
        let n = self.points.len();
        for (name, len) in [
            ("nocs", self.nocs.len()),
            ("rgb", self.rgb.len()),
            ("cls", self.cls.len()),
        ] {
            if len != n {
                return Err(bad(format!("{name} has {len} rows, point has {n}")));
            }
        }
        let v = self.mesh.verts.len();
        if self.mesh.nocs_verts.len() != v {
            return Err(bad(format!(
                "cloth_nocs_verts has {} rows, cloth_verts {v}",
                self.mesh.nocs_verts.len()
            )));
        }
        if let Some(f) = self.mesh.faces.iter().flatten().find(|&&i| i as usize >= v) {
            return Err(bad(format!("face index {f} out of range for {v} vertices")));
        }
        for (hand, ids) in [("left", &self.left_grip), ("right", &self.right_grip)] {
            if let Some(i) = ids.iter().find(|&&i| i < -1 || (i >= 0 && i as usize >= v)) {
                return Err(bad(format!(
                    "{hand} grip id {i} is neither -1 nor a vertex id (< {v})"
                )));
            }
        }
        Ok(())
    }
}

fn is_gripped(left: &[i32], right: &[i32]) -> bool {
    left.first().is_some_and(|&i| i != -1) || right.first().is_some_and(|&i| i != -1)
}

/// The fields of a sample key `<inst5>_<Cat>_<video6>_<frame6>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampleKey<'a> {
    /// The garment instance, zero-padded to 5 digits in VR-Folding.
    pub instance: &'a str,
    /// The category as the dataset spells it (`Tshirt`, `Trousers`, ...).
    pub category: &'a str,
    /// The video id, zero-padded to 6 digits in VR-Folding.
    pub video: &'a str,
    /// The frame number, zero-padded to 6 digits in VR-Folding.
    pub frame: &'a str,
}

/// Parses a sample key; the category field may itself hold no underscore.
pub fn parse_sample_key(key: &str) -> Result<SampleKey<'_>> {
    let bad = |reason: &str| Error::BadSampleKey {
        key: key.to_string(),
        reason: reason.to_string(),
    };
    let parts: Vec<&str> = key.split('_').collect();
    let [instance, category, video, frame] = parts.as_slice() else {
        return Err(bad(
            "expected four fields <instance>_<Category>_<video>_<frame>",
        ));
    };
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(instance) || !digits(video) || !digits(frame) {
        return Err(bad("instance, video and frame must be decimal numbers"));
    }
    if category.is_empty() {
        return Err(bad("empty category"));
    }
    Ok(SampleKey {
        instance,
        category,
        video,
        frame,
    })
}

/// Builds the sample key VR-Folding uses: `00068_Tshirt_000000_000045`.
pub fn sample_key(instance: u32, category: Category, video: u32, frame: u32) -> String {
    format!(
        "{instance:05}_{}_{video:06}_{frame:06}",
        category.dataset_name()
    )
}

/// A video: a run of consecutive samples (in key order) with the same `video_id`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Video {
    /// The frames' shared `video_id` attr (see [`SampleAttrs::video_id`]).
    pub video_id: String,
    /// Indices into [`Dataset::keys`].
    pub frames: Range<usize>,
}

/// An axis-aligned box `[min, max]`.
pub type Aabb = [[f32; 3]; 2];

/// A VR-Folding category root, opened lazily.
#[derive(Debug)]
pub struct Dataset {
    root: PathBuf,
    category: Option<Category>,
    keys: Vec<String>,
    attrs: Vec<SampleAttrs>,
    videos: Vec<Video>,
    canonical_aabb: Aabb,
    cloth_aabb: Option<Aabb>,
    intervals: OnceLock<Vec<i64>>,
    /// Winding-number volumes by instance, read or computed once ([`Dataset::winding_volume`]).
    volumes:
        std::sync::Mutex<std::collections::HashMap<String, std::sync::Arc<super::WindingVolume>>>,
}

fn read_json(path: &Path) -> Result<Value> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|e| Error::InvalidMetadata {
        path: path.to_path_buf(),
        reason: format!("not JSON: {e}"),
    })
}

fn read_aabb(path: &Path) -> Result<Aabb> {
    let a = zarr::read_array(path)?;
    if a.shape() != [2, 3] {
        return Err(Error::WrongShape {
            path: path.to_path_buf(),
            expected: "(2, 3)".into(),
            found: a.shape().to_vec(),
        });
    }
    let v = a.to_f32()?;
    Ok([[v[0], v[1], v[2]], [v[3], v[4], v[5]]])
}

impl Dataset {
    /// Opens a category root: checks the layout, lists `samples/` in key order and reads each sample's attrs
    /// and the summary. No array of any sample is read.
    pub fn open(root: impl AsRef<Path>) -> Result<Dataset> {
        let root = root.as_ref().to_path_buf();
        let not_root = |reason: &str| Error::NotVrFoldingRoot {
            path: root.clone(),
            reason: reason.to_string(),
        };
        if !root.is_dir() {
            return Err(not_root(if root.exists() {
                "not a directory"
            } else {
                "no such directory"
            }));
        }
        let samples = root.join("samples");
        if !samples.join(".zgroup").is_file() && has_category_children(&root) {
            return Err(not_root(
                "no samples/ group; this looks like the dataset's top level: pass one category folder, e.g. <root>/Tshirt",
            ));
        }
        if !root.join(".zgroup").is_file() {
            return Err(not_root("no .zgroup: not a zarr v2 group"));
        }
        if !samples.join(".zgroup").is_file() {
            return Err(not_root("no samples/ group"));
        }
        let mut keys = Vec::new();
        for entry in std::fs::read_dir(&samples).map_err(|e| Error::io(&samples, e))? {
            let entry = entry.map_err(|e| Error::io(&samples, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') || !entry.path().is_dir() {
                continue;
            }
            keys.push(name);
        }
        // zarr lists keys lexicographically, and GarmentTracking asserts that order.
        keys.sort();
        let mut attrs = Vec::with_capacity(keys.len());
        for key in &keys {
            parse_sample_key(key)?;
            let p = samples.join(key).join(".zattrs");
            let a = match read_json(&p) {
                Ok(Value::Object(m)) => m,
                Ok(_) => {
                    return Err(Error::InvalidMetadata {
                        path: p,
                        reason: "attrs are not a JSON object".into(),
                    })
                }
                Err(Error::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
                    return Err(Error::Missing {
                        kind: "attrs (.zattrs)",
                        path: p,
                    })
                }
                Err(e) => return Err(e),
            };
            attrs.push(SampleAttrs(a));
        }
        // GarmentTracking drops rows whose attrs are exact duplicates (`drop_duplicates`), keeping the first.
        let mut seen = std::collections::HashSet::new();
        let mut kept_keys = Vec::with_capacity(keys.len());
        let mut kept_attrs = Vec::with_capacity(keys.len());
        for (k, a) in keys.into_iter().zip(attrs) {
            if seen.insert(Value::Object(a.0.clone()).to_string()) {
                kept_keys.push(k);
                kept_attrs.push(a);
            }
        }
        let (keys, attrs) = (kept_keys, kept_attrs);
        let mut videos: Vec<Video> = Vec::new();
        for (i, (key, a)) in keys.iter().zip(&attrs).enumerate() {
            let vid = a.video_id().ok_or_else(|| Error::InvalidMetadata {
                path: samples.join(key).join(".zattrs"),
                reason: "no video_id".into(),
            })?;
            match videos.last_mut() {
                Some(v) if v.video_id == vid => v.frames.end = i + 1,
                _ => videos.push(Video {
                    video_id: vid,
                    frames: i..i + 1,
                }),
            }
        }
        let summary = root.join("summary");
        let canonical_aabb = read_aabb(&summary.join("cloth_canonical_aabb_union"))?;
        // The box maps NOCS to metres: a zero or non-finite one would make every D_nocs 0 or NaN.
        let sound = (0..3).all(|k| {
            let (lo, hi) = (canonical_aabb[0][k], canonical_aabb[1][k]);
            lo.is_finite() && hi.is_finite() && hi > lo
        });
        if !sound {
            return Err(Error::Inconsistent {
                path: summary.join("cloth_canonical_aabb_union"),
                reason: format!(
                    "canonical box {canonical_aabb:?} has a zero, negative or non-finite extent"
                ),
            });
        }
        let cloth_aabb = match read_aabb(&summary.join("cloth_aabb_union")) {
            Ok(a) => Some(a),
            Err(Error::Missing { .. }) => None,
            Err(e) => return Err(e),
        };
        let category = root
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.trim_end_matches(".zarr").parse().ok())
            .or_else(|| {
                keys.first()
                    .and_then(|k| parse_sample_key(k).ok()?.category.parse().ok())
            });
        Ok(Dataset {
            root,
            category,
            keys,
            attrs,
            videos,
            canonical_aabb,
            cloth_aabb,
            intervals: OnceLock::new(),
            volumes: Default::default(),
        })
    }

    /// The root group's `.zattrs` (empty when absent, as in VR-Folding itself).
    pub fn root_attrs(&self) -> Map<String, Value> {
        match read_json(&self.root.join(".zattrs")) {
            Ok(Value::Object(m)) => m,
            _ => Map::new(),
        }
    }

    /// The category root.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The category, from the folder name or else the sample keys (`None` if neither names a known one).
    pub fn category(&self) -> Option<Category> {
        self.category
    }

    /// Number of samples (frames).
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether the root holds no sample.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Sample keys in lexicographic order.
    pub fn keys(&self) -> &[String] {
        &self.keys
    }

    /// The attrs of sample `i`.
    pub fn attrs(&self, i: usize) -> &SampleAttrs {
        &self.attrs[i]
    }

    /// Videos in key order.
    pub fn videos(&self) -> &[Video] {
        &self.videos
    }

    /// `summary/cloth_canonical_aabb_union`: the category's canonical box that maps NOCS to metres.
    pub fn canonical_aabb(&self) -> Aabb {
        self.canonical_aabb
    }

    /// `summary/cloth_aabb_union`, if present.
    pub fn cloth_aabb(&self) -> Option<Aabb> {
        self.cloth_aabb
    }

    /// Index of a key.
    pub fn index_of(&self, key: &str) -> Option<usize> {
        self.keys.binary_search_by(|k| k.as_str().cmp(key)).ok()
    }

    fn sample_dir(&self, i: usize) -> Result<PathBuf> {
        let key = self.keys.get(i).ok_or_else(|| {
            Error::invalid(format!(
                "sample index {i} out of range ({} samples)",
                self.keys.len()
            ))
        })?;
        Ok(self.root.join("samples").join(key))
    }

    /// Reads the grip vertex ids `(left, right)` of sample `i`.
    pub fn read_grips(&self, i: usize) -> Result<(Vec<i32>, Vec<i32>)> {
        let g = self.sample_dir(i)?.join("grip_vertex_id");
        let read = |name: &str| -> Result<Vec<i32>> {
            let a = zarr::read_array(&g.join(name))?;
            a.len_1d()?;
            a.to_i32()
        };
        Ok((read("left_grip_vertex_id")?, read("right_grip_vertex_id")?))
    }

    /// Reads sample `i` whole.
    pub fn read_frame(&self, i: usize) -> Result<Frame> {
        let dir = self.sample_dir(i)?;
        let pc = dir.join("point_cloud");
        let point = zarr::read_array_complete(&pc.join("point"))?;
        let n = point.rows_of(3)?;
        let points = point.to_vec3_f32()?;
        let same_rows = |a: &ArrayData, cols: usize| -> Result<()> {
            let rows = if cols == 0 {
                a.len_1d()?
            } else {
                a.rows_of(cols)?
            };
            if rows != n {
                return Err(Error::Inconsistent {
                    path: a.path.clone(),
                    reason: format!("{rows} rows, point_cloud/point has {n}"),
                });
            }
            Ok(())
        };
        let nocs_a = zarr::read_array_complete(&pc.join("nocs"))?;
        same_rows(&nocs_a, 3)?;
        let nocs = nocs_a.to_vec3_f32()?;
        let rgb_a = zarr::read_array_complete(&pc.join("rgb"))?;
        same_rows(&rgb_a, 3)?;
        let rgb = rgb_a
            .to_u8()?
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        // As tracking_dataset.py: no cls, or a cls whose length differs from rgb's, means all points are garment.
        let cls = match zarr::read_array(&pc.join("cls")) {
            Ok(a) if a.len_1d().is_ok_and(|l| l == n) => a.to_u8()?,
            Ok(a) => {
                a.len_1d()?;
                vec![0; n]
            }
            Err(Error::Missing { .. }) => vec![0; n],
            Err(e) => return Err(e),
        };
        let sizes = match zarr::read_array(&pc.join("sizes")) {
            Ok(a) => {
                a.len_1d()?;
                a.to_i64()?
            }
            Err(Error::Missing { .. }) => vec![n as i64],
            Err(e) => return Err(e),
        };
        let m = dir.join("mesh");
        let verts_a = zarr::read_array_complete(&m.join("cloth_verts"))?;
        let v = verts_a.rows_of(3)?;
        let verts = verts_a.to_vec3_f32()?;
        let nocs_v = zarr::read_array_complete(&m.join("cloth_nocs_verts"))?;
        if nocs_v.rows_of(3)? != v {
            return Err(Error::Inconsistent {
                path: nocs_v.path.clone(),
                reason: format!("{} rows, cloth_verts has {v}", nocs_v.rows_of(3)?),
            });
        }
        let faces_a = zarr::read_array_complete(&m.join("cloth_faces_tri"))?;
        faces_a.rows_of(3)?;
        let mut faces = Vec::new();
        for f in faces_a.to_i64()?.chunks_exact(3) {
            let mut tri = [0u32; 3];
            for (t, &idx) in tri.iter_mut().zip(f) {
                if idx < 0 || idx as usize >= v {
                    return Err(Error::Inconsistent {
                        path: faces_a.path.clone(),
                        reason: format!("face index {idx} out of range for {v} vertices"),
                    });
                }
                *t = idx as u32;
            }
            faces.push(tri);
        }
        let (left_grip, right_grip) = self.read_grips(i)?;
        let hp = dir.join("hand_pose");
        let hand_pose = if hp.join(".zgroup").is_file() {
            let r = |name: &str| -> Result<Vec<[f32; 3]>> {
                zarr::read_array(&hp.join(name))?.to_vec3_f32()
            };
            Some(HandPose {
                left_pos: r("left_hand_pos")?,
                right_pos: r("right_hand_pos")?,
                left_euler: r("left_hand_euler")?,
                right_euler: r("right_hand_euler")?,
            })
        } else {
            None
        };
        Ok(Frame {
            key: self.keys[i].clone(),
            attrs: self.attrs[i].clone(),
            points,
            nocs,
            rgb,
            cls,
            sizes,
            mesh: Mesh {
                verts,
                nocs_verts: nocs_v.to_vec3_f32()?,
                faces,
            },
            left_grip,
            right_grip,
            hand_pose,
        })
    }

    /// The grip-interval id of every sample (`-1` outside intervals), as GarmentTracking's
    /// `find_valid_grip_intervals`: within a video, an interval opens at the first gripped frame, includes the
    /// frame where both hands release and closes there; a video's last frame also closes it. Ids count up from
    /// 0 over the whole root. Reads every sample's grip arrays once, then caches.
    pub fn grip_interval_ids(&self) -> Result<&[i64]> {
        if let Some(ids) = self.intervals.get() {
            return Ok(ids);
        }
        let mut gripped = Vec::with_capacity(self.len());
        for i in 0..self.len() {
            let (l, r) = self.read_grips(i)?;
            gripped.push(is_gripped(&l, &r));
        }
        let ids = interval_ids(&self.videos, &gripped);
        Ok(self.intervals.get_or_init(|| ids))
    }

    /// The grip intervals of a video as ranges of sample indices.
    pub fn grip_intervals(&self, video: &Video) -> Result<Vec<Range<usize>>> {
        let ids = self.grip_interval_ids()?;
        let mut out: Vec<Range<usize>> = Vec::new();
        for i in video.frames.clone() {
            if ids[i] < 0 {
                continue;
            }
            match out.last_mut() {
                Some(r) if r.end == i && ids[r.start] == ids[i] => r.end = i + 1,
                _ => out.push(i..i + 1),
            }
        }
        Ok(out)
    }

    /// Training pairs `(k, k+1)` of one split: consecutive samples of the same video, both inside grip
    /// intervals (GarmentTracking pairs `idx` with `idx + 1` and drops frames outside intervals in training).
    pub fn frame_pairs(&self, split: Split) -> Result<Vec<(usize, usize)>> {
        self.frame_pairs_strided(split, 1)
    }

    /// Training pairs `(k, k+s)` for every stride `s` in `1..=max_stride`: samples of the same video `s` apart
    /// with every sample from `k` to `k+s` inside grip intervals (stride 1 = [`Dataset::frame_pairs`], in the same
    /// order, the longer strides after it). Longer strides stand for the same motion filmed at a lower frame rate.
    pub fn frame_pairs_strided(
        &self,
        split: Split,
        max_stride: usize,
    ) -> Result<Vec<(usize, usize)>> {
        let ids = self.grip_interval_ids()?;
        let videos = self.split_videos(split);
        let mut pairs = Vec::new();
        for s in 1..=max_stride {
            for video in &videos {
                for i in video.frames.start..video.frames.end.saturating_sub(s) {
                    if ids[i..=i + s].iter().all(|&id| id >= 0) {
                        pairs.push((i, i + s));
                    }
                }
            }
        }
        Ok(pairs)
    }

    /// The garment instances (first key field), sorted and distinct.
    pub fn instances(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .keys
            .iter()
            .filter_map(|k| parse_sample_key(k).ok().map(|s| s.instance.to_string()))
            .collect();
        v.sort();
        v.dedup();
        v
    }

    /// The winding-number volume of `instance` (GarmentNets' target): the one stored under
    /// `instances/<id>/volume/nocs_winding_number_field/<res>` if the root has it (the highest resolution), else
    /// computed from `mesh`'s canonical vertices at `res_if_missing`³ (seconds) — either way once per instance,
    /// then shared.
    pub fn winding_volume(
        &self,
        instance: &str,
        mesh: &Mesh,
        res_if_missing: usize,
    ) -> Result<std::sync::Arc<super::WindingVolume>> {
        let cached = self
            .volumes
            .lock()
            .map_err(|_| Error::invalid("winding-volume cache poisoned"))?
            .get(instance)
            .cloned();
        if let Some(v) = cached {
            return Ok(v);
        }
        let dir = self.root.join("instances").join(instance);
        let v = match super::WindingVolume::read(&dir)? {
            Some(v) => v,
            None => super::WindingVolume::from_mesh(&mesh.nocs_verts, &mesh.faces, res_if_missing)?,
        };
        let v = std::sync::Arc::new(v);
        self.volumes
            .lock()
            .map_err(|_| Error::invalid("winding-volume cache poisoned"))?
            .insert(instance.to_string(), v.clone());
        Ok(v)
    }

    /// The instances of one split (8:1:1 by instance, identical to GarmentTracking's seed-0 split).
    pub fn split_instances(&self, split: Split) -> Vec<String> {
        let [train, val, test] = split_instances(&self.instances());
        match split {
            Split::Train => train,
            Split::Val => val,
            Split::Test => test,
        }
    }

    /// The sample indices of one split, in key order.
    pub fn split_frames(&self, split: Split) -> Result<Vec<usize>> {
        let chosen: std::collections::HashSet<String> =
            self.split_instances(split).into_iter().collect();
        Ok((0..self.len())
            .filter(|&i| parse_sample_key(&self.keys[i]).is_ok_and(|k| chosen.contains(k.instance)))
            .collect())
    }

    /// The videos of one split (a video belongs to the instance of its frames).
    pub fn split_videos(&self, split: Split) -> Vec<&Video> {
        let chosen: std::collections::HashSet<String> =
            self.split_instances(split).into_iter().collect();
        self.videos
            .iter()
            .filter(|v| {
                parse_sample_key(&self.keys[v.frames.start])
                    .is_ok_and(|k| chosen.contains(k.instance))
            })
            .collect()
    }
}

fn has_category_children(root: &Path) -> bool {
    std::fs::read_dir(root).is_ok_and(|rd| {
        rd.flatten()
            .any(|e| e.path().join("samples").join(".zgroup").is_file())
    })
}

/// The interval-id rule, separated from I/O so it can be tested on its own.
pub fn interval_ids(videos: &[Video], gripped: &[bool]) -> Vec<i64> {
    let mut ids = vec![-1i64; gripped.len()];
    let mut next = 0i64;
    for video in videos {
        let mut open: Option<i64> = None;
        for i in video.frames.clone() {
            match open {
                None if gripped[i] => {
                    open = Some(next);
                    next += 1;
                    ids[i] = open.unwrap_or(-1);
                }
                None => {}
                Some(id) => {
                    ids[i] = id;
                    if !gripped[i] {
                        open = None;
                    }
                }
            }
        }
    }
    ids
}

/// Writes a VR-Folding category root: GarmentTracking's writer settings (Blosc zstd clevel 6, bit shuffle, one
/// chunk per array), `point`/`nocs` as f16 like the dataset.
///
/// ```no_run
/// use gaptdar::data::{vrfolding::{Writer, Frame}, Category};
/// # let frames: Vec<Frame> = vec![];
/// let mut w = Writer::create("out.zarr/Tshirt", [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]])?;
/// for f in &frames {
///     w.write_frame(f)?;
/// }
/// w.finish()?;
/// # Ok::<(), gaptdar::Error>(())
/// ```
#[derive(Debug)]
pub struct Writer {
    root: PathBuf,
    canonical_aabb: Aabb,
    cloth_aabb: Option<Aabb>,
}

fn flat3<T: Copy>(rows: &[[T; 3]]) -> Vec<T> {
    rows.iter().flatten().copied().collect()
}

fn f16s(rows: &[[f32; 3]]) -> Vec<half::f16> {
    rows.iter()
        .flatten()
        .map(|&x| half::f16::from_f32(x))
        .collect()
}

impl Writer {
    /// Creates the root group and `samples/`. Refuses a folder that already holds a zarr group.
    pub fn create(root: impl AsRef<Path>, canonical_aabb: Aabb) -> Result<Writer> {
        let root = root.as_ref().to_path_buf();
        if root.join(".zgroup").exists() {
            return Err(Error::invalid(format!(
                "{} already holds a zarr group; remove it or choose another output",
                root.display()
            )));
        }
        zarr::write_group(&root, None)?;
        zarr::write_group(&root.join("samples"), None)?;
        Ok(Writer {
            root,
            canonical_aabb,
            cloth_aabb: None,
        })
    }

    /// Writes `.zattrs` on the root group: provenance such as the generator's version and seed, which
    /// [`Dataset::root_attrs`] reads back (VR-Folding's own roots have none).
    pub fn set_root_attrs(&mut self, attrs: &Map<String, Value>) -> Result<()> {
        zarr::write_group(&self.root, Some(attrs))
    }

    /// Writes one sample group (after [`Frame::validate`]).
    pub fn write_frame(&mut self, f: &Frame) -> Result<()> {
        f.validate()?;
        let dir = self.root.join("samples").join(&f.key);
        zarr::write_group(&dir, Some(&f.attrs.0))?;
        let pc = dir.join("point_cloud");
        zarr::write_group(&pc, None)?;
        let n = f.points.len();
        zarr::write_array(&pc.join("point"), &[n, 3], &f16s(&f.points))?;
        zarr::write_array(&pc.join("nocs"), &[n, 3], &f16s(&f.nocs))?;
        zarr::write_array(&pc.join("rgb"), &[n, 3], &flat3(&f.rgb))?;
        zarr::write_array(&pc.join("cls"), &[n], &f.cls)?;
        zarr::write_array(&pc.join("sizes"), &[f.sizes.len()], &f.sizes)?;
        let m = dir.join("mesh");
        zarr::write_group(&m, None)?;
        let v = f.mesh.verts.len();
        zarr::write_array(&m.join("cloth_verts"), &[v, 3], &flat3(&f.mesh.verts))?;
        zarr::write_array(
            &m.join("cloth_nocs_verts"),
            &[v, 3],
            &flat3(&f.mesh.nocs_verts),
        )?;
        let faces: Vec<i32> = f.mesh.faces.iter().flatten().map(|&i| i as i32).collect();
        zarr::write_array(&m.join("cloth_faces_tri"), &[f.mesh.faces.len(), 3], &faces)?;
        let g = dir.join("grip_vertex_id");
        zarr::write_group(&g, None)?;
        zarr::write_array(
            &g.join("left_grip_vertex_id"),
            &[f.left_grip.len()],
            &f.left_grip,
        )?;
        zarr::write_array(
            &g.join("right_grip_vertex_id"),
            &[f.right_grip.len()],
            &f.right_grip,
        )?;
        if let Some(hp) = &f.hand_pose {
            let h = dir.join("hand_pose");
            zarr::write_group(&h, None)?;
            for (name, rows) in [
                ("left_hand_pos", &hp.left_pos),
                ("right_hand_pos", &hp.right_pos),
                ("left_hand_euler", &hp.left_euler),
                ("right_hand_euler", &hp.right_euler),
            ] {
                zarr::write_array(&h.join(name), &[rows.len(), 3], &flat3(rows))?;
            }
        }
        for p in &f.mesh.verts {
            let b = self.cloth_aabb.get_or_insert([*p, *p]);
            for a in 0..3 {
                b[0][a] = b[0][a].min(p[a]);
                b[1][a] = b[1][a].max(p[a]);
            }
        }
        Ok(())
    }

    /// Whether `instances/<instance>/volume/nocs_winding_number_field/` already holds a volume.
    pub fn has_winding_volume(&self, instance: &str) -> bool {
        self.root
            .join("instances")
            .join(instance)
            .join("volume")
            .join(super::volume::WNF_GROUP)
            .is_dir()
    }

    /// Writes an instance's winding-number volume under `instances/<instance>/volume/` (GarmentNets' target).
    pub fn write_winding_volume(&mut self, instance: &str, v: &super::WindingVolume) -> Result<()> {
        v.write(&self.root.join("instances").join(instance))
    }

    /// Writes `summary/` (the canonical box given at creation and the union of all frames' mesh boxes).
    pub fn finish(self) -> Result<PathBuf> {
        let s = self.root.join("summary");
        zarr::write_group(&s, None)?;
        zarr::write_array(
            &s.join("cloth_canonical_aabb_union"),
            &[2, 3],
            &flat3(&self.canonical_aabb),
        )?;
        let aabb = self.cloth_aabb.unwrap_or(self.canonical_aabb);
        zarr::write_array(&s.join("cloth_aabb_union"), &[2, 3], &flat3(&aabb))?;
        Ok(self.root)
    }
}
