//! Training targets beyond the pair's own points, built in one place for every model, by the trainer, never
//! inside a model's forward: GarmentNets' winding-number queries ([`volume_targets`], from the instance's
//! winding-number volume, which `Dataset::winding_volume` reads or computes and caches) and GaPT-DAR's
//! ground-truth planes ([`Targets::planes`], the plane of least lost area, cached per frame and per video) and
//! GarmentNets' grip-point NOCS ([`grip_target`]).
//! What a pair needs is said by the model's [`crate::contracts::PairSizes`].

use std::collections::HashMap;
use std::sync::Mutex;

use crate::contracts::{GripTarget, PairPlanes, PlaneSearch, PlaneTarget, VolumeSampling};
use crate::data::sample::SurfaceSamples;
use crate::geom::gt_plane::{gt_plane, GtPlaneOptions};
use crate::geom::plane::Plane;
use crate::geom::{rotate_y, TriMesh};
use crate::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `s.count` volume queries for one frame (seeded) and their winding numbers from `volume`.
pub fn volume_targets(
    s: &VolumeSampling,
    mesh: &crate::data::Mesh,
    volume: &crate::data::WindingVolume,
    seed: u64,
) -> Result<(Vec<[f32; 3]>, Vec<f32>)> {
    use rand_distr::{Distribution, Normal};
    let near =
        ((s.count as f32 * s.near_surface_fraction.clamp(0.0, 1.0)).round() as usize).min(s.count);
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let mut q: Vec<[f32; 3]> = Vec::with_capacity(s.count);
    if near > 0 {
        let normal = Normal::new(0.0f32, s.near_surface_sigma.max(0.0))
            .map_err(|e| Error::Config(format!("near-surface sigma: {e}")))?;
        let on = SurfaceSamples::new(&mesh.nocs_verts, &mesh.faces, near, seed.wrapping_add(1))?
            .eval(&mesh.nocs_verts);
        q.extend(
            on.into_iter()
                .map(|p| p.map(|x| (x + normal.sample(&mut r)).clamp(0.0, 1.0))),
        );
    }
    while q.len() < s.count {
        q.push([r.random::<f32>(), r.random::<f32>(), r.random::<f32>()]);
    }
    let wnf = q.iter().map(|&p| volume.sample(p)).collect();
    Ok((q, wnf))
}

/// The grip-point NOCS of `frame` by `rule` ([`GripTarget`]); `None` where the rule gives none (no hand grips,
/// [`GripTarget::Held`]). Fails on a grip id outside the mesh or a mesh without vertices.
pub fn grip_target(rule: GripTarget, frame: &crate::data::Frame) -> Result<Option<[f32; 3]>> {
    let nocs = &frame.mesh.nocs_verts;
    let vertex = |i: i32| {
        usize::try_from(i)
            .ok()
            .and_then(|i| nocs.get(i).copied())
            .ok_or_else(|| {
                Error::invalid(format!(
                    "{}: grip vertex {i} is not one of the mesh's {} vertices",
                    frame.key,
                    nocs.len()
                ))
            })
    };
    match rule {
        GripTarget::FirstVertex => vertex(0).map(Some),
        GripTarget::Held => {
            let held = |ids: &[i32]| ids.first().is_some_and(|&i| i != -1);
            let ids = if held(&frame.left_grip) {
                &frame.left_grip
            } else if held(&frame.right_grip) {
                &frame.right_grip
            } else {
                return Ok(None);
            };
            let mut sum = [0f64; 3];
            for &i in ids {
                let p = vertex(i)?;
                for a in 0..3 {
                    sum[a] += p[a] as f64;
                }
            }
            Ok(Some(sum.map(|v| (v / ids.len() as f64) as f32)))
        }
    }
}

/// The trainer's target builder: caches the GT planes across pairs (a plane search costs tens of milliseconds per
/// mesh; frames repeat across steps and the rest mesh is one per video). [`crate::train::pair_batch`] and
/// [`crate::train::pair_batch_between`] make a fresh one per call; [`crate::train::train`] keeps one for the run.
#[derive(Debug, Default)]
pub struct Targets {
    planes: Mutex<HashMap<String, Plane>>,
}

impl Targets {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// The GT planes of frame `key`, whose complete mesh (as stored, task space and NOCS) is `mesh`: the
    /// task-space plane turned by the pair's augmentation `y_rotation` (radians about Y), and the rest plane.
    /// Cached (with the search settings): the observed plane by frame key, the rest plane by video (the key
    /// without its frame number; the rest mesh is fixed per instance, so per video too).
    pub fn planes(
        &self,
        key: &str,
        mesh: &crate::data::Mesh,
        search: &PlaneSearch,
        y_rotation: f32,
    ) -> Result<PairPlanes> {
        let opts = GtPlaneOptions {
            candidates: search.candidates,
            resolution: search.resolution,
        };
        // The search settings are part of the key: one cache may serve models that search differently.
        let tag = format!("{}x{}", search.candidates, search.resolution);
        let video = key.rsplit_once('_').map_or(key, |k| k.0);
        let observed = self.plane(&format!("{tag}:{key}"), &mesh.verts, &mesh.faces, &opts)?;
        let rest = self.plane(
            &format!("{tag}:rest:{video}"),
            &mesh.nocs_verts,
            &mesh.faces,
            &opts,
        )?;
        // Turned, not re-normalised: the model builds the checked plane from these numbers once.
        Ok(PairPlanes {
            observed: PlaneTarget {
                normal: rotate_y(&[observed.normal()], y_rotation)[0],
                pivot: rotate_y(&[observed.pivot()], y_rotation)[0],
            },
            rest: PlaneTarget {
                normal: rest.normal(),
                pivot: rest.pivot(),
            },
        })
    }

    fn plane(
        &self,
        key: &str,
        verts: &[[f32; 3]],
        faces: &[[u32; 3]],
        opts: &GtPlaneOptions,
    ) -> Result<Plane> {
        let poisoned = || Error::invalid("GT plane cache poisoned");
        if let Some(p) = self.planes.lock().map_err(|_| poisoned())?.get(key) {
            return Ok(*p);
        }
        let mesh = TriMesh {
            verts: verts.to_vec(),
            faces: faces.to_vec(),
        };
        let p = gt_plane(&mesh, opts)?.plane;
        self.planes
            .lock()
            .map_err(|_| poisoned())?
            .insert(key.to_string(), p);
        Ok(p)
    }
}
