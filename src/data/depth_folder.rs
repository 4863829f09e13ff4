//! A folder of depth images: what a live RGB-D rig records, and the input of the streaming example
//! (`examples/stream.rs`). The generator writes one (`generate --depth-png DIR`, `synth::output::write_depth_folder`).
//!
//! ```text
//! DIR/cameras.json                      format, category, fps, frames, depth scale, per camera: size, intrinsics, pose
//! DIR/depth/frame_0000_cam0.png         16-bit depth, `depth_scale` metres per unit (0 = no reading)
//! DIR/color/frame_0000_cam0.png         8-bit RGB
//! DIR/mask/frame_0000_cam0.png          8-bit garment mask (> 127: garment), as a segmentation network would give
//! DIR/nocs/frame_0000_cam0.png          16-bit RGB NOCS (× 65535) of garment pixels, first frame only: the start
//!                                       the tracker needs (a canonical-mesh registration in a real rig)
//! DIR/canonical_nocs.ply                the garment's canonical mesh in NOCS: the mesh queries are sampled on it
//! ```
//!
//! Frames are back-projected through [`crate::geom::depth`]; points are in the world frame of the camera poses.

use std::path::{Path, PathBuf};

use crate::geom::depth::{depth_from_u16, depth_to_pixel_points, CameraPose, Pinhole};
use crate::{Error, Result};

/// The `format` of a depth folder this crate reads.
pub const DEPTH_FOLDER_FORMAT: &str = "gaptdar-depth-folder/1";

/// One camera of a depth folder.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthCamera {
    /// Image width (px).
    pub width: usize,
    /// Image height (px).
    pub height: usize,
    /// Pinhole intrinsics (px).
    pub intrinsics: Pinhole,
    /// Where the camera is (camera → world).
    pub pose: CameraPose,
}

/// `cameras.json`: what the folder holds.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthFolderMeta {
    /// [`DEPTH_FOLDER_FORMAT`].
    pub format: String,
    /// Garment category slug (`shirt`, `pants`, `top`, `skirt`).
    pub category: String,
    /// Frames per second.
    pub fps: f32,
    /// Frames in the folder.
    pub frames: usize,
    /// Metres per depth unit (0.001: millimetres).
    pub depth_scale: f32,
    /// The cameras.
    pub cameras: Vec<DepthCamera>,
}

/// One frame of a depth folder, back-projected: the garment points of every camera, in camera order and each
/// camera's pixels row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthFrame {
    /// World points (m).
    pub points: Vec<[f32; 3]>,
    /// Their colours in \[0, 1\].
    pub rgb: Vec<[f32; 3]>,
    /// Their NOCS, where the folder has NOCS images for this frame (the first).
    pub nocs: Option<Vec<[f32; 3]>>,
}

/// An opened depth folder.
#[derive(Debug, Clone)]
pub struct DepthFolder {
    root: PathBuf,
    meta: DepthFolderMeta,
}

/// The image file of `frame` and `camera` in the folder's `kind` sub-folder.
pub fn image_path(root: &Path, kind: &str, frame: usize, camera: usize) -> PathBuf {
    root.join(kind)
        .join(format!("frame_{frame:04}_cam{camera}.png"))
}

impl DepthFolder {
    /// Opens `root`, checking `cameras.json` (format, sizes, finite positive intrinsics and depth scale).
    pub fn open(root: &Path) -> Result<DepthFolder> {
        let path = root.join("cameras.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let meta: DepthFolderMeta = serde_json::from_str(&text)
            .map_err(|e| Error::invalid(format!("{}: {e}", path.display())))?;
        let bad = |what: String| Error::invalid(format!("{}: {what}", path.display()));
        if meta.format != DEPTH_FOLDER_FORMAT {
            return Err(bad(format!(
                "format {:?}, expected {DEPTH_FOLDER_FORMAT:?}",
                meta.format
            )));
        }
        if meta.cameras.is_empty() || meta.cameras.len() > 64 {
            return Err(bad(format!("{} cameras (1 to 64)", meta.cameras.len())));
        }
        if meta.frames == 0 || meta.frames > 1_000_000 {
            return Err(bad(format!("{} frames (1 to 10⁶)", meta.frames)));
        }
        if !(meta.depth_scale.is_finite() && meta.depth_scale > 0.0) {
            return Err(bad(format!("depth_scale {} must be > 0", meta.depth_scale)));
        }
        for (k, c) in meta.cameras.iter().enumerate() {
            let k_ok = [c.intrinsics.fx, c.intrinsics.fy]
                .iter()
                .all(|f| f.is_finite() && *f > 0.0)
                && c.intrinsics.cx.is_finite()
                && c.intrinsics.cy.is_finite();
            let pose_ok = c
                .pose
                .rot
                .iter()
                .flatten()
                .chain(&c.pose.eye)
                .all(|x| x.is_finite());
            if c.width == 0
                || c.height == 0
                || c.width > 8192
                || c.height > 8192
                || !k_ok
                || !pose_ok
            {
                return Err(bad(format!(
                    "camera {k}: size {}×{} (1 to 8192), intrinsics and pose must be finite with focal lengths > 0",
                    c.width, c.height
                )));
            }
        }
        Ok(DepthFolder {
            root: root.to_path_buf(),
            meta,
        })
    }

    /// What `cameras.json` says.
    pub fn meta(&self) -> &DepthFolderMeta {
        &self.meta
    }

    /// Frames in the folder.
    pub fn len(&self) -> usize {
        self.meta.frames
    }

    /// Whether the folder holds no frame (never, once opened).
    pub fn is_empty(&self) -> bool {
        self.meta.frames == 0
    }

    /// The canonical NOCS mesh file.
    pub fn canonical_mesh_path(&self) -> PathBuf {
        self.root.join("canonical_nocs.ply")
    }

    /// Reads and back-projects frame `i`: per camera its depth, colour and mask images (and NOCS images where
    /// present), every image checked against the camera's size and bit depth.
    pub fn read_frame(&self, i: usize) -> Result<DepthFrame> {
        if i >= self.meta.frames {
            return Err(Error::invalid(format!(
                "frame {i} of a {}-frame depth folder",
                self.meta.frames
            )));
        }
        let mut out = DepthFrame {
            points: Vec::new(),
            rgb: Vec::new(),
            nocs: None,
        };
        let mut nocs_all = Vec::new();
        let mut has_nocs = true;
        for (k, cam) in self.meta.cameras.iter().enumerate() {
            let size = (cam.width as u32, cam.height as u32);
            let depth_path = image_path(&self.root, "depth", i, k);
            let depth = open_image(&depth_path, size)?;
            let image::DynamicImage::ImageLuma16(depth) = depth else {
                return Err(Error::invalid(format!(
                    "{}: a depth image must be 16-bit grey",
                    depth_path.display()
                )));
            };
            let depth = depth_from_u16(depth.as_raw(), self.meta.depth_scale);
            let color = open_image(&image_path(&self.root, "color", i, k), size)?.into_rgb8();
            let mask: Vec<bool> = open_image(&image_path(&self.root, "mask", i, k), size)?
                .into_luma8()
                .as_raw()
                .iter()
                .map(|&m| m > 127)
                .collect();
            let nocs_path = image_path(&self.root, "nocs", i, k);
            let nocs = if has_nocs && nocs_path.exists() {
                Some(open_image(&nocs_path, size)?.into_rgb16())
            } else {
                has_nocs = false;
                None
            };
            let pts = depth_to_pixel_points(
                &depth,
                cam.width,
                cam.height,
                &cam.intrinsics,
                Some(&mask),
                Some(&cam.pose),
            )?;
            let (c, n) = (color.as_raw(), nocs.as_ref().map(|n| n.as_raw()));
            for (p, point) in pts {
                out.points.push(point);
                out.rgb
                    .push([0, 1, 2].map(|j| f32::from(c[3 * p + j]) / 255.0));
                if let Some(n) = n {
                    nocs_all.push([0, 1, 2].map(|j| f32::from(n[3 * p + j]) / 65535.0));
                }
            }
        }
        if has_nocs {
            out.nocs = Some(nocs_all);
        }
        Ok(out)
    }
}

fn open_image(path: &Path, size: (u32, u32)) -> Result<image::DynamicImage> {
    let img = image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .decode()
        .map_err(|e| Error::invalid(format!("{}: {e}", path.display())))?;
    if (img.width(), img.height()) != size {
        return Err(Error::invalid(format!(
            "{}: {}×{} image, the camera is {}×{}",
            path.display(),
            img.width(),
            img.height(),
            size.0,
            size.1
        )));
    }
    Ok(img)
}
