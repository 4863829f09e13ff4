//! [`SparseTensor`] and voxelisation of point clouds.

use std::sync::Arc;

use candle_core::{DType, Tensor};

use super::coords::{pack, Coord, CoordMap, CoordSet, SparseContext};
use crate::{Error, Result};

/// Features `(N, C)` on a set of active voxels, plus the cache shared with every tensor derived from it.
///
/// Row `i` of [`SparseTensor::features`] belongs to `coord_set().coords()[i]`. Coordinates are in the units of the
/// tensor's own stride (after a stride-2 conv, `floor(c / 2)`), as in the golden fixtures.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use gaptdar::nn::sparse::SparseTensor;
/// let f = Tensor::ones((2, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
/// let t = SparseTensor::from_coords(vec![[0, 0, 0, 0], [0, 1, 0, 0]], f).unwrap();
/// assert_eq!((t.len(), t.channels(), t.stride()), (2, 4, 1));
/// ```
#[derive(Debug, Clone)]
pub struct SparseTensor {
    features: Tensor,
    coords: Arc<CoordSet>,
    ctx: Arc<SparseContext>,
}

impl SparseTensor {
    /// Wraps `features` (N, C) on `coords` with the cache `ctx`.
    pub fn new(coords: Arc<CoordSet>, features: Tensor, ctx: Arc<SparseContext>) -> Result<Self> {
        let (n, _) = features.dims2().map_err(|_| {
            Error::invalid(format!(
                "sparse features must be (N, C), got {:?}",
                features.dims()
            ))
        })?;
        if n != coords.len() {
            return Err(Error::invalid(format!(
                "sparse tensor: {n} feature rows for {} sites",
                coords.len()
            )));
        }
        Ok(Self {
            features,
            coords,
            ctx,
        })
    }

    /// A stride-1 tensor on unique `[batch, x, y, z]` coordinates with a fresh cache.
    pub fn from_coords(coords: Vec<Coord>, features: Tensor) -> Result<Self> {
        Self::new(
            Arc::new(CoordSet::new(coords, 1)?),
            features,
            SparseContext::new(),
        )
    }

    /// The features (N, C).
    pub fn features(&self) -> &Tensor {
        &self.features
    }
    /// The coordinate set.
    pub fn coord_set(&self) -> &Arc<CoordSet> {
        &self.coords
    }
    /// The sites, in row order.
    pub fn coords(&self) -> &[Coord] {
        self.coords.coords()
    }
    /// The shared kernel-map cache.
    pub fn context(&self) -> &Arc<SparseContext> {
        &self.ctx
    }
    /// Tensor stride relative to the input grid.
    pub fn stride(&self) -> u32 {
        self.coords.stride()
    }
    /// Number of active sites.
    pub fn len(&self) -> usize {
        self.coords.len()
    }
    /// Whether there are no active sites.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
    /// Number of channels.
    pub fn channels(&self) -> usize {
        self.features.dims().get(1).copied().unwrap_or(0)
    }

    /// The same sites and cache with new features (N, C').
    pub fn with_features(&self, features: Tensor) -> Result<Self> {
        Self::new(self.coords.clone(), features, self.ctx.clone())
    }

    /// Applies `f` to the features.
    pub fn map_features(
        &self,
        f: impl FnOnce(&Tensor) -> candle_core::Result<Tensor>,
    ) -> Result<Self> {
        self.with_features(f(&self.features)?)
    }

    /// ReLU on the features.
    pub fn relu(&self) -> Result<Self> {
        self.map_features(|f| f.relu())
    }

    /// Channel concatenation of tensors on the same coordinate set (MinkowskiEngine's `ME.cat`).
    pub fn cat(parts: &[&SparseTensor]) -> Result<Self> {
        let first = parts
            .first()
            .ok_or_else(|| Error::invalid("sparse cat of nothing"))?;
        if parts.iter().any(|p| p.coords.id() != first.coords.id()) {
            return Err(Error::invalid(
                "sparse cat needs tensors on the same coordinate set",
            ));
        }
        let fs: Vec<&Tensor> = parts.iter().map(|p| &p.features).collect();
        first.with_features(Tensor::cat(&fs, 1)?)
    }
}

/// How the features of the points in one voxel become the voxel's feature.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VoxelReduce {
    /// Mean over the voxel's points (the anchors' input; differentiable).
    #[default]
    Mean,
    /// The first point in input order (MinkowskiEngine's `sparse_quantize(return_index=True)`).
    First,
}

/// A point cloud quantised to voxels: the [`SparseTensor`] plus the point → voxel map.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use gaptdar::nn::sparse::{Voxelization, VoxelReduce};
/// let pts = [[0.0f32, 0.0, 0.0], [0.004, 0.0, 0.0], [0.03, 0.0, 0.0]];
/// let feats = Tensor::new(&[[1.0f32], [3.0], [5.0]], &Device::Cpu).unwrap();
/// let vox = Voxelization::new(&pts, None, &feats, 0.01, [0.0; 3], VoxelReduce::Mean).unwrap();
/// assert_eq!(vox.tensor().len(), 2);
/// assert_eq!(vox.point_to_voxel(), &[0, 0, 1]);
/// let back = vox.to_points(vox.tensor().features()).unwrap(); // per point, in input order
/// assert_eq!(back.to_vec2::<f32>().unwrap(), vec![vec![2.0], vec![2.0], vec![5.0]]);
/// ```
#[derive(Debug, Clone)]
pub struct Voxelization {
    tensor: SparseTensor,
    point_to_voxel: Vec<u32>,
    ids: Tensor,
}

impl Voxelization {
    /// Voxelises `points` (metres) at `voxel_size` with cell `floor((p − origin) / voxel_size)`; `batch` gives each
    /// point's batch index (all 0 if `None`); `features` (N_points, C) are reduced per voxel by `reduce`. Voxels are
    /// numbered in order of their first point.
    pub fn new(
        points: &[[f32; 3]],
        batch: Option<&[u32]>,
        features: &Tensor,
        voxel_size: f32,
        origin: [f32; 3],
        reduce: VoxelReduce,
    ) -> Result<Self> {
        if !(voxel_size.is_finite() && voxel_size > 0.0) {
            return Err(Error::invalid(format!(
                "voxel size must be > 0, got {voxel_size}"
            )));
        }
        if let Some(b) = batch {
            if b.len() != points.len() {
                return Err(Error::invalid("batch ids and points differ in length"));
            }
        }
        let (np, _c) = features.dims2()?;
        if np != points.len() {
            return Err(Error::invalid(format!(
                "{} points but {np} feature rows",
                points.len()
            )));
        }
        if points.is_empty() {
            return Err(Error::invalid("cannot voxelise an empty point cloud"));
        }
        let mut index = CoordMap::with_capacity_and_hasher(points.len(), Default::default());
        let mut coords: Vec<Coord> = Vec::new();
        let mut first = Vec::new();
        let mut p2v = Vec::with_capacity(points.len());
        for (i, p) in points.iter().enumerate() {
            let mut c = [batch.map_or(0, |b| b[i]) as i32, 0, 0, 0];
            for a in 0..3 {
                let q = ((p[a] - origin[a]) / voxel_size).floor();
                if !q.is_finite() || q.abs() > (i32::MAX / 4) as f32 {
                    return Err(Error::invalid(format!(
                        "point {i} = {p:?} is not finite or out of the voxel grid's range"
                    )));
                }
                c[a + 1] = q as i32;
            }
            let next = coords.len() as u32;
            let v = *index.entry(pack(&c)).or_insert_with(|| {
                coords.push(c);
                first.push(i as u32);
                next
            });
            p2v.push(v);
        }
        let dev = features.device();
        let nv = coords.len();
        let ids = Tensor::from_vec(p2v.clone(), points.len(), dev)?;
        let vf = match reduce {
            VoxelReduce::Mean => {
                let mut count = vec![0f32; nv];
                for &v in &p2v {
                    count[v as usize] += 1.0;
                }
                let inv: Vec<f32> = count.iter().map(|c| 1.0 / c).collect();
                let inv = Tensor::from_vec(inv, (nv, 1), dev)?.to_dtype(features.dtype())?;
                let sum = Tensor::zeros((nv, features.dim(1)?), features.dtype(), dev)?
                    .index_add(&ids, features, 0)?;
                sum.broadcast_mul(&inv)?
            }
            VoxelReduce::First => {
                let first = Tensor::from_vec(first, nv, dev)?;
                features.index_select(&first, 0)?
            }
        };
        let set = CoordSet::new(coords, 1)?;
        let tensor = SparseTensor::new(Arc::new(set), vf, SparseContext::new())?;
        Ok(Self {
            tensor,
            point_to_voxel: p2v,
            ids,
        })
    }

    /// The voxel tensor.
    pub fn tensor(&self) -> &SparseTensor {
        &self.tensor
    }
    /// Voxel row of every input point.
    pub fn point_to_voxel(&self) -> &[u32] {
        &self.point_to_voxel
    }
    /// Per-voxel features (N_voxels, C) → per-point features (N_points, C) in input point order.
    pub fn to_points(&self, voxel_features: &Tensor) -> Result<Tensor> {
        let (n, _) = voxel_features.dims2()?;
        if n != self.tensor.len() {
            return Err(Error::invalid(format!(
                "{n} voxel rows, expected {}",
                self.tensor.len()
            )));
        }
        Ok(voxel_features.index_select(&self.ids, 0)?)
    }
}

/// `floor((p − min(p)) / voxel)` as in the anchor benchmarks, with the mean xyz per cell as a 3-channel feature.
pub fn voxelize_min_corner(
    points: &[[f32; 3]],
    voxel_size: f32,
    dtype: DType,
) -> Result<Voxelization> {
    let mut lo = [f32::INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
        }
    }
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    let feats =
        Tensor::from_vec(flat, (points.len(), 3), &candle_core::Device::Cpu)?.to_dtype(dtype)?;
    Voxelization::new(points, None, &feats, voxel_size, lo, VoxelReduce::Mean)
}
