//! Training pairs: two sampled frames of one video, their targets, GarmentTracking's augmentation.

use super::targets::{grip_target, volume_targets, Targets};
use crate::contracts::{PairBatch, PairSizes};
use crate::data::sample::{sample_frame, NocsNoise, SurfaceSamples};
use crate::data::vrfolding::parse_sample_key;
use crate::data::Dataset;
use crate::geom::rotate_y;
use crate::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The training augmentation of a pair: GarmentTracking's Y rotation and frame-k NOCS perturbation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    /// Turn both frames and the targets by one random angle about Y.
    pub rotate: bool,
    /// Scale of the released code's NOCS perturbation ranges (1: scale U(0.8, 1.2), offset U(0, 0.1), on both the
    /// frame-k NOCS and the mesh queries; 0.25: U(0.95, 1.05), U(0, 0.025); 0: none).
    pub nocs_noise: f32,
}

impl Augment {
    /// No augmentation.
    pub const NONE: Augment = Augment {
        rotate: false,
        nocs_noise: 0.0,
    };
    /// The released code's augmentation.
    pub const RELEASED: Augment = Augment {
        rotate: true,
        nocs_noise: 1.0,
    };

    fn is_none(&self) -> bool {
        !self.rotate && self.nocs_noise == 0.0
    }
}

impl std::fmt::Display for Augment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (r, n) = (self.rotate, self.nocs_noise);
        if self.is_none() {
            write!(f, "none")
        } else if *self == Augment::RELEASED {
            write!(f, "released (Y turn, NOCS noise ×1)")
        } else {
            write!(f, "{}NOCS noise ×{n}", if r { "Y turn, " } else { "" })
        }
    }
}

/// One pair `(k, k+1)` of `ds` as a batch of one, with `augment` applied.
pub fn pair_batch(
    ds: &Dataset,
    k: usize,
    sizes: PairSizes,
    seed: u64,
    augment: Augment,
) -> Result<PairBatch> {
    pair_batch_between(ds, k, k + 1, sizes, seed, augment)
}

/// The pair `(k, k2)` of `ds` (frame k2 plays frame k+1) as a batch of one, with `augment` applied.
pub fn pair_batch_between(
    ds: &Dataset,
    k: usize,
    k2: usize,
    sizes: PairSizes,
    seed: u64,
    augment: Augment,
) -> Result<PairBatch> {
    pair_batch_with(&Targets::new(), ds, k, k2, sizes, seed, augment)
}

/// [`pair_batch_between`] with the trainer's target builder (its caches live across pairs).
pub fn pair_batch_with(
    targets: &Targets,
    ds: &Dataset,
    k: usize,
    k2: usize,
    sizes: PairSizes,
    seed: u64,
    augment: Augment,
) -> Result<PairBatch> {
    let (f1, f2) = (ds.read_frame(k)?, ds.read_frame(k2)?);
    let s1 = sample_frame(
        &f1,
        sizes.num_presample,
        sizes.voxel_size,
        sizes.num_points,
        seed,
    )?;
    let s2 = sample_frame(
        &f2,
        sizes.num_presample,
        sizes.voxel_size,
        sizes.num_points,
        seed ^ 0x9e37_79b9,
    )?;
    if f2.mesh.nocs_verts.len() != f1.mesh.nocs_verts.len() {
        return Err(Error::invalid(format!(
            "{} and {}: mesh topology changes within a video",
            f1.key, f2.key
        )));
    }
    let q = SurfaceSamples::new(
        &f2.mesh.nocs_verts,
        &f2.mesh.faces,
        sizes.num_mesh_queries,
        seed.wrapping_add(7),
    )?;
    let gt_mesh_nocs = q.eval(&f2.mesh.nocs_verts);
    let mut gt_mesh_points = q.eval(&f2.mesh.verts);
    let mut y_rotation = 0.0;
    let (mut pos1, mut pos2) = (s1.points, s2.points);
    let (mut nocs1, mut mesh_nocs) = (s1.gt_nocs, gt_mesh_nocs.clone());
    if !augment.is_none() {
        let mut r = ChaCha8Rng::seed_from_u64(seed.wrapping_add(11));
        let angle = r.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        if augment.rotate {
            pos1 = rotate_y(&pos1, angle);
            pos2 = rotate_y(&pos2, angle);
            gt_mesh_points = rotate_y(&gt_mesh_points, angle);
            y_rotation = angle;
        }
        // Training perturbs scale and offset only (no per-point σ), as the released dataset code.
        let noise = NocsNoise {
            pc_sigma: 0.0,
            ..NocsNoise::scaled(augment.nocs_noise)
        };
        nocs1 = noise.apply_points(&nocs1, seed.wrapping_add(13));
        mesh_nocs = noise.apply_mesh(&mesh_nocs, seed.wrapping_add(17));
    }
    let (volume_queries, volume_wnf) = match &sizes.volume {
        Some(vs) => {
            let instance = parse_sample_key(&f2.key)?.instance.to_string();
            let volume = ds.winding_volume(&instance, &f2.mesh, vs.resolution)?;
            volume_targets(vs, &f2.mesh, &volume, seed.wrapping_add(19))?
        }
        None => (Vec::new(), Vec::new()),
    };
    let gt_planes = match &sizes.planes {
        Some(search) => vec![targets.planes(&f2.key, &f2.mesh, search, y_rotation)?],
        None => Vec::new(),
    };
    let gt_grip_nocs = match sizes.grip {
        Some(rule) => vec![grip_target(rule, &f2)?],
        None => Vec::new(),
    };
    Ok(PairBatch {
        batch_size: 1,
        gt_grip_nocs,
        volume_queries,
        volume_wnf,
        pos1,
        rgb1: s1.rgb,
        nocs1,
        pos2,
        rgb2: s2.rgb,
        mesh_nocs,
        gt_nocs2: s2.gt_nocs,
        gt_mesh_nocs,
        gt_mesh_points,
        gt_planes,
    })
}
