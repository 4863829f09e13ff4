//! Integer voxel coordinate sets with a hash index, and the per-network cache of coordinate sets and kernel maps.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crate::{Error, Result};

/// One active site: `[batch, x, y, z]` in the grid units of its tensor stride.
pub type Coord = [i32; 4];

/// A small multiplicative hasher (FxHash-like) for packed coordinates; std's SipHash is ~4× slower here.
#[derive(Default, Clone, Copy)]
pub(crate) struct CoordHasher(u64);

impl CoordHasher {
    #[inline]
    fn add(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

impl Hasher for CoordHasher {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut b = [0u8; 8];
            b[..chunk.len()].copy_from_slice(chunk);
            self.add(u64::from_le_bytes(b));
        }
    }
    #[inline]
    fn write_u128(&mut self, v: u128) {
        self.add(v as u64);
        self.add((v >> 64) as u64);
    }
    #[inline]
    fn finish(&self) -> u64 {
        // final avalanche so that the low bits hashbrown uses depend on every coordinate
        let mut h = self.0;
        h ^= h >> 33;
        h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
        h ^= h >> 33;
        h
    }
}

pub(crate) type CoordMap = HashMap<u128, u32, BuildHasherDefault<CoordHasher>>;

#[inline]
pub(crate) fn pack(c: &Coord) -> u128 {
    ((c[0] as u32 as u128) << 96)
        | ((c[1] as u32 as u128) << 64)
        | ((c[2] as u32 as u128) << 32)
        | (c[3] as u32 as u128)
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// A set of unique active sites with a hash index `coordinate → row`.
///
/// Rows of a [`super::SparseTensor`]'s features follow [`CoordSet::coords`]. Every set gets a process-unique id,
/// which keys the kernel-map cache.
///
/// ```
/// use gaptdar::nn::sparse::CoordSet;
/// let set = CoordSet::new(vec![[0, 0, 0, 0], [0, 1, 0, 0], [0, 3, 2, 1]], 1).unwrap();
/// assert_eq!(set.row(&[0, 1, 0, 0]), Some(1));
/// let coarse = set.downsample();
/// assert_eq!(coarse.coords(), &[[0, 0, 0, 0], [0, 1, 1, 0]]);
/// assert_eq!(coarse.stride(), 2);
/// ```
#[derive(Debug)]
pub struct CoordSet {
    id: u64,
    coords: Vec<Coord>,
    index: CoordMap,
    stride: u32,
}

impl CoordSet {
    /// Builds a set from unique coordinates; `stride` is the tensor stride (1 for the input grid). Duplicate
    /// coordinates are an [`Error::InvalidInput`].
    pub fn new(coords: Vec<Coord>, stride: u32) -> Result<Self> {
        if stride == 0 {
            return Err(Error::invalid("coordinate set stride must be ≥ 1"));
        }
        let mut index = CoordMap::with_capacity_and_hasher(coords.len() * 2, Default::default());
        for (i, c) in coords.iter().enumerate() {
            if index.insert(pack(c), i as u32).is_some() {
                return Err(Error::invalid(format!("duplicate sparse coordinate {c:?}")));
            }
        }
        if coords.len() > u32::MAX as usize {
            return Err(Error::invalid("too many sparse sites"));
        }
        Ok(Self::from_parts(coords, index, stride))
    }

    fn from_parts(coords: Vec<Coord>, index: CoordMap, stride: u32) -> Self {
        Self {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            coords,
            index,
            stride,
        }
    }

    /// Number of active sites.
    pub fn len(&self) -> usize {
        self.coords.len()
    }
    /// Whether the set has no sites.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
    /// The sites, in row order.
    pub fn coords(&self) -> &[Coord] {
        &self.coords
    }
    /// The tensor stride (1, 2, 4, ...) relative to the input voxel grid.
    pub fn stride(&self) -> u32 {
        self.stride
    }
    /// The process-unique id of this set (keys the kernel-map cache).
    pub fn id(&self) -> u64 {
        self.id
    }
    /// Row of `c`, if active.
    #[inline]
    pub fn row(&self, c: &Coord) -> Option<u32> {
        self.index.get(&pack(c)).copied()
    }

    /// MinkowskiEngine's stride-2 output sites: `unique(floor(c / 2))` per batch, in order of first appearance.
    pub fn downsample(&self) -> CoordSet {
        let mut index = CoordMap::with_capacity_and_hasher(self.len(), Default::default());
        let mut coords = Vec::with_capacity(self.len() / 2 + 1);
        for c in &self.coords {
            let d = [
                c[0],
                c[1].div_euclid(2),
                c[2].div_euclid(2),
                c[3].div_euclid(2),
            ];
            let next = coords.len() as u32;
            index.entry(pack(&d)).or_insert_with(|| {
                coords.push(d);
                next
            });
        }
        Self::from_parts(coords, index, self.stride * 2)
    }
}

/// Relation between the sites of a kernel map: `fine = step · coarse + d` for the kernel offsets `d`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) struct MapKey {
    pub fine: u64,
    pub coarse: u64,
    pub step: u8,
    pub kernel: u8,
}

/// Caches shared by all tensors derived from one input: downsampled coordinate sets and kernel maps (rulebooks).
///
/// A [`super::SparseTensor`] carries an `Arc<SparseContext>`; every layer applied to it and its descendants looks
/// maps up here, so a network builds each map once per input and reuses it across layers and in the backward pass.
#[derive(Debug, Default)]
pub struct SparseContext {
    pub(crate) downsampled: Mutex<HashMap<u64, Arc<CoordSet>>>,
    pub(crate) maps: Mutex<HashMap<MapKey, Arc<super::kmap::KernelMap>>>,
}

impl SparseContext {
    /// A fresh, empty cache.
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }

    /// The cached stride-2 downsampling of `set`.
    pub fn downsample(&self, set: &Arc<CoordSet>) -> Arc<CoordSet> {
        let mut g = self.downsampled.lock().unwrap_or_else(|e| e.into_inner());
        g.entry(set.id())
            .or_insert_with(|| Arc::new(set.downsample()))
            .clone()
    }

    /// Number of kernel maps built so far (for tests and benchmarks).
    pub fn num_kernel_maps(&self) -> usize {
        self.maps.lock().map(|m| m.len()).unwrap_or(0)
    }
}
