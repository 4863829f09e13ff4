//! GarmentNets' per-instance winding-number volumes: `instances/<id>/volume/nocs_winding_number_field/<res>`,
//! a `(res, res, res)` f32 array of the generalised winding number of the instance's canonical mesh at the NOCS
//! grid points `[ix, iy, iz] / (res − 1)`, x slowest (VR-Folding's and GarmentNets' layout).

use std::path::Path;

use super::zarr;
use crate::geom::TriMesh;
use crate::{Error, Result};

/// The group name of the winding-number field inside `instances/<id>/volume/`.
pub const WNF_GROUP: &str = "nocs_winding_number_field";

/// A cubic scalar volume over NOCS \[0,1\]³, sampled at grid points `i / (res − 1)`.
#[derive(Debug, Clone, PartialEq)]
pub struct WindingVolume {
    /// Grid points along each axis.
    pub res: usize,
    /// `res³` values, index `(ix·res + iy)·res + iz`.
    pub values: Vec<f32>,
}

impl WindingVolume {
    /// The winding-number field of a canonical (NOCS) mesh at `res³` grid points.
    pub fn from_mesh(nocs_verts: &[[f32; 3]], faces: &[[u32; 3]], res: usize) -> Result<Self> {
        let mesh = TriMesh {
            verts: nocs_verts.to_vec(),
            faces: faces.to_vec(),
        };
        Ok(WindingVolume {
            res,
            values: crate::geom::winding::winding_number_volume(&mesh, res)?,
        })
    }

    /// Trilinear interpolation at a NOCS point (clamped to the cube, as `grid_sample`'s border padding).
    pub fn sample(&self, p: [f32; 3]) -> f32 {
        let r = self.res;
        let mut i0 = [0usize; 3];
        let mut t = [0f32; 3];
        for a in 0..3 {
            let x = (p[a].clamp(0.0, 1.0) * (r - 1) as f32).min((r - 1) as f32);
            let f = x.floor().min((r - 2) as f32);
            i0[a] = f as usize;
            t[a] = x - f;
        }
        let at = |x: usize, y: usize, z: usize| self.values[(x * r + y) * r + z];
        let mut v = 0.0;
        for (dx, wx) in [(0, 1.0 - t[0]), (1, t[0])] {
            for (dy, wy) in [(0, 1.0 - t[1]), (1, t[1])] {
                for (dz, wz) in [(0, 1.0 - t[2]), (1, t[2])] {
                    v += wx * wy * wz * at(i0[0] + dx, i0[1] + dy, i0[2] + dz);
                }
            }
        }
        v
    }

    /// Reads the highest-resolution field stored under `instance_dir/volume/nocs_winding_number_field/`, if
    /// any. A stored array that is not a cube of f32-convertible values is an error naming the file.
    pub fn read(instance_dir: &Path) -> Result<Option<Self>> {
        let group = instance_dir.join("volume").join(WNF_GROUP);
        let Ok(entries) = std::fs::read_dir(&group) else {
            return Ok(None);
        };
        let best = entries
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().to_str()?.parse::<usize>().ok())
            .filter(|r| group.join(r.to_string()).join(".zarray").is_file())
            .max();
        let Some(res) = best else { return Ok(None) };
        let path = group.join(res.to_string());
        let a = zarr::read_array(&path)?;
        if a.shape() != [res, res, res] || res < 2 {
            return Err(Error::WrongShape {
                path,
                expected: format!("({res}, {res}, {res})"),
                found: a.shape().to_vec(),
            });
        }
        Ok(Some(WindingVolume {
            res,
            values: a.to_f32()?,
        }))
    }

    /// Writes the field as `instance_dir/volume/nocs_winding_number_field/<res>` (creating the groups).
    pub fn write(&self, instance_dir: &Path) -> Result<()> {
        for dir in [
            instance_dir.parent().unwrap_or(instance_dir),
            instance_dir,
            &instance_dir.join("volume"),
            &instance_dir.join("volume").join(WNF_GROUP),
        ] {
            if !dir.join(".zgroup").is_file() {
                zarr::write_group(dir, None)?;
            }
        }
        let r = self.res;
        zarr::write_array(
            &instance_dir
                .join("volume")
                .join(WNF_GROUP)
                .join(r.to_string()),
            &[r, r, r],
            &self.values,
        )
    }
}
