//! Kernel maps (rulebooks): for every kernel offset, the (input row, output row) pairs it connects.

use std::sync::Arc;

use rayon::prelude::*;

use super::coords::{CoordSet, MapKey, SparseContext};
use crate::{Error, Result};

/// Kernel offsets `d = (a − r, b − r, c − r)` for `kk = (a·k + b)·k + c`, r = k / 2 (the fixture's and torch's
/// order for a `(k, k, k)` weight flattened row-major over x, y, z).
pub fn kernel_offsets(k: usize) -> Vec<[i32; 3]> {
    let r = (k / 2) as i32;
    let k = k as i32;
    let mut v = Vec::with_capacity((k * k * k) as usize);
    for a in 0..k {
        for b in 0..k {
            for c in 0..k {
                v.push([a - r, b - r, c - r]);
            }
        }
    }
    v
}

/// The pairs of one kernel offset: `fine[j]` is connected to `coarse[j]`.
#[derive(Debug, Clone, Default)]
pub struct OffsetPairs {
    /// Rows in the fine (or, for submanifold maps, neighbour) set.
    pub fine: Vec<u32>,
    /// Rows in the coarse (or, for submanifold maps, centre) set.
    pub coarse: Vec<u32>,
    /// Whether the pairs are exactly `(i, i)` for every row in order (the centre of a submanifold map).
    pub identity: bool,
}

/// A kernel map between a fine set F and a coarse set C: for each offset index `kk`, the pairs with
/// `F[fine] = step · C[coarse] + d_kk` (same batch). `step = 1` and F = C is the submanifold map.
///
/// A strided conv reads fine rows and writes coarse rows; a transposed conv reads coarse rows and writes
/// fine rows; both use the same map, so the decoder reuses the encoder's.
#[derive(Debug)]
pub struct KernelMap {
    /// Kernel size k (the map has k³ offsets).
    pub kernel: usize,
    /// `fine = step · coarse + d`.
    pub step: usize,
    /// Number of rows of the fine set.
    pub n_fine: usize,
    /// Number of rows of the coarse set.
    pub n_coarse: usize,
    /// One entry per offset, `kk` order.
    pub offsets: Vec<OffsetPairs>,
}

impl KernelMap {
    /// Builds the map with a hash lookup per (coarse site, offset), in parallel over chunks of coarse sites;
    /// the pair order is deterministic (by coarse row, then chunk order).
    pub fn build(fine: &CoordSet, coarse: &CoordSet, step: usize, kernel: usize) -> Result<Self> {
        if !matches!(kernel, 1 | 3 | 5 | 7) {
            return Err(Error::invalid(format!(
                "sparse kernel size must be 1, 3, 5 or 7, got {kernel}"
            )));
        }
        if !matches!(step, 1 | 2) {
            return Err(Error::invalid(format!(
                "sparse step must be 1 or 2, got {step}"
            )));
        }
        let offs = kernel_offsets(kernel);
        let kvol = offs.len();
        let s = step as i32;
        let cs = coarse.coords();
        let n_chunks = (rayon::current_num_threads() * 4).max(1);
        let chunk = cs.len().div_ceil(n_chunks).max(256);
        let parts: Vec<Vec<(Vec<u32>, Vec<u32>)>> = cs
            .par_chunks(chunk)
            .enumerate()
            .map(|(ci, sites)| {
                let base = (ci * chunk) as u32;
                let mut local: Vec<(Vec<u32>, Vec<u32>)> = (0..kvol)
                    .map(|_| {
                        (
                            Vec::with_capacity(sites.len()),
                            Vec::with_capacity(sites.len()),
                        )
                    })
                    .collect();
                for (j, c) in sites.iter().enumerate() {
                    let o = base + j as u32;
                    for (kk, d) in offs.iter().enumerate() {
                        let q = [c[0], s * c[1] + d[0], s * c[2] + d[1], s * c[3] + d[2]];
                        if let Some(i) = fine.row(&q) {
                            local[kk].0.push(i);
                            local[kk].1.push(o);
                        }
                    }
                }
                local
            })
            .collect();
        let mut offsets: Vec<OffsetPairs> = (0..kvol).map(|_| OffsetPairs::default()).collect();
        for part in parts {
            for (kk, (f, c)) in part.into_iter().enumerate() {
                offsets[kk].fine.extend_from_slice(&f);
                offsets[kk].coarse.extend_from_slice(&c);
            }
        }
        if step == 1 && fine.id() == coarse.id() {
            let centre = kvol / 2;
            let p = &mut offsets[centre];
            p.identity = p.fine.len() == fine.len()
                && p.fine.iter().enumerate().all(|(i, &r)| r == i as u32)
                && p.coarse == p.fine;
        }
        Ok(Self {
            kernel,
            step,
            n_fine: fine.len(),
            n_coarse: coarse.len(),
            offsets,
        })
    }

    /// Total number of (input, output) pairs over all offsets.
    pub fn num_pairs(&self) -> usize {
        self.offsets.iter().map(|p| p.fine.len()).sum()
    }

    /// Fetches the map from `ctx`, building it on first use.
    pub fn cached(
        ctx: &SparseContext,
        fine: &CoordSet,
        coarse: &CoordSet,
        step: usize,
        kernel: usize,
    ) -> Result<Arc<KernelMap>> {
        let key = MapKey {
            fine: fine.id(),
            coarse: coarse.id(),
            step: step as u8,
            kernel: kernel as u8,
        };
        if let Some(m) = ctx.maps.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
            return Ok(m.clone());
        }
        // built outside the lock; a concurrent duplicate build is harmless (same content)
        let m = Arc::new(Self::build(fine, coarse, step, kernel)?);
        ctx.maps
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(key, m.clone());
        Ok(m)
    }
}

/// Which way a conv uses a [`KernelMap`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Read fine rows, write coarse rows (submanifold and strided conv).
    FineToCoarse,
    /// Read coarse rows, write fine rows (transposed conv).
    CoarseToFine,
}

impl Direction {
    /// The other direction (used by the input gradient).
    pub fn reversed(self) -> Self {
        match self {
            Direction::FineToCoarse => Direction::CoarseToFine,
            Direction::CoarseToFine => Direction::FineToCoarse,
        }
    }
}

impl KernelMap {
    /// (input rows, output rows) of offset `kk` in direction `dir`.
    pub fn pairs(&self, kk: usize, dir: Direction) -> (&[u32], &[u32]) {
        let p = &self.offsets[kk];
        match dir {
            Direction::FineToCoarse => (&p.fine, &p.coarse),
            Direction::CoarseToFine => (&p.coarse, &p.fine),
        }
    }
    /// Rows of the input side in direction `dir`.
    pub fn n_in(&self, dir: Direction) -> usize {
        match dir {
            Direction::FineToCoarse => self.n_fine,
            Direction::CoarseToFine => self.n_coarse,
        }
    }
    /// Rows of the output side in direction `dir`.
    pub fn n_out(&self, dir: Direction) -> usize {
        match dir {
            Direction::FineToCoarse => self.n_coarse,
            Direction::CoarseToFine => self.n_fine,
        }
    }
}
