//! The released GarmentNets' PyTorch Geometric 1.7.2 / torch_cluster 1.5.9 behaviour of a set abstraction
//! ([`PygOptions`]), for [`super::PointNet2Config::pyg`]: FPS from a given start row, the ball query's strict
//! `dist < r`, and `PointConv`'s self loop; [`PointNet2::forward_with_starts_t`] takes the FPS start rows.

use candle_core::Tensor;

use super::{d2, farthest_point_sampling, group_and_pool, offsets, PointNet2, SetAbstraction};
use crate::{Error, Result};

/// How the set abstractions sample and group, where the released code's libraries differ from the defaults
/// (all off: FPS from row 0, `dist ≤ r`, no self loop; docs/compatibility.md).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct PygOptions {
    /// torch_cluster's `fps` starts at a random row of each cloud (`random_start=True`). The start rows are
    /// then drawn from the seed [`super::PointNet2::forward_with_starts_t`] is given, or passed explicitly.
    pub fps_random_start: bool,
    /// torch_cluster's `radius` keeps neighbours with `dist² < r²` (strict) rather than `≤`.
    pub strict_radius: bool,
    /// PyG 1.7.2 `PointConv(add_self_loops=True)`: for centre `i` (counted over the whole batch) the edges
    /// from point `i` are removed and one edge from point `i` is added — row `i` of the whole batched cloud, not
    /// the centre's own point, so each centre gets one spurious neighbour (with batch > 1, possibly from another
    /// cloud).
    pub self_loop: bool,
}

/// Up to `k` rows of `cloud` within `radius` of `c` in index order (strict or not), offset by `base`.
fn ball(
    cloud: &[[f32; 3]],
    c: &[f32; 3],
    radius: f32,
    k: usize,
    strict: bool,
    base: u32,
) -> Vec<u32> {
    let r2 = radius * radius;
    let mut row = Vec::with_capacity(k + 1);
    for (i, p) in cloud.iter().enumerate() {
        let d = d2(p, c);
        if d < r2 || (!strict && d == r2) {
            row.push(base + i as u32);
            if row.len() == k {
                break;
            }
        }
    }
    row
}

impl SetAbstraction {
    /// [`SetAbstraction::forward_batch_t`] with the released libraries' behaviour `pyg`, FPS starting at
    /// `starts[b]` in cloud `b` (a row of that cloud).
    pub fn forward_batch_pyg_t(
        &self,
        x: &Tensor,
        pos: &[[f32; 3]],
        sizes: &[usize],
        starts: &[usize],
        pyg: PygOptions,
        train: bool,
    ) -> Result<(Vec<[f32; 3]>, Vec<usize>, Tensor)> {
        let off = offsets(sizes);
        if off[sizes.len()] != pos.len() || sizes.contains(&0) || starts.len() != sizes.len() {
            return Err(Error::invalid(format!(
                "set abstraction: cloud sizes {sizes:?} / FPS starts {starts:?} do not cover {} points",
                pos.len()
            )));
        }
        let mut centres = Vec::new();
        let mut counts_out = Vec::with_capacity(sizes.len());
        let mut rows: Vec<Vec<u32>> = Vec::new();
        for (b, &n) in sizes.iter().enumerate() {
            let cloud = &pos[off[b]..off[b + 1]];
            let m = ((n as f32 * self.ratio).ceil() as usize).clamp(1, n);
            let idx = farthest_point_sampling(cloud, m, starts[b])?;
            for &i in &idx {
                let c = cloud[i as usize];
                let mut row = ball(
                    cloud,
                    &c,
                    self.radius,
                    self.k,
                    pyg.strict_radius,
                    off[b] as u32,
                );
                if row.is_empty() && !pyg.self_loop {
                    // no point in range (a strict radius of 0 distance): the cloud's nearest point
                    let near = (0..n)
                        .min_by(|&a, &b| d2(&cloud[a], &c).total_cmp(&d2(&cloud[b], &c)))
                        .unwrap_or(0);
                    row.push((off[b] + near) as u32);
                }
                rows.push(row);
                centres.push(c);
            }
            counts_out.push(m);
        }
        if pyg.self_loop {
            // centre g (over the batch) loses its edges from point g and gains one from point g
            for (g, row) in rows.iter_mut().enumerate() {
                row.retain(|&j| j as usize != g);
                row.push(g as u32);
            }
        }
        // rows padded with their first neighbour (masked out of the max)
        let width = self.k + usize::from(pyg.self_loop);
        let counts: Vec<usize> = rows.iter().map(Vec::len).collect();
        let table: Vec<u32> = rows
            .iter()
            .flat_map(|r| (0..width).map(move |j| r.get(j).copied().unwrap_or(r[0])))
            .collect();
        let y = group_and_pool(x, pos, &centres, &table, &counts, width, |g| {
            self.mlp.forward_t(g, train)
        })?;
        Ok((centres, counts_out, y))
    }
}

impl PointNet2 {
    /// [`PointNet2::forward_t`] with the FPS start rows of SA1 (one per cloud) then SA2 given (`starts`, 2·B
    /// rows, e.g. those the released code drew); without them FPS starts at row 0, or, with
    /// [`PygOptions::fps_random_start`], at rows drawn from a generator seeded by the clouds' sizes (the same
    /// input gives the same output).
    pub fn forward_with_starts_t(
        &self,
        x: &Tensor,
        pos: &[[f32; 3]],
        sizes: &[usize],
        starts: Option<&[usize]>,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let b = sizes.len();
        let starts: Vec<usize> = match starts {
            Some(s) if s.len() == 2 * b => s.to_vec(),
            Some(s) => {
                return Err(Error::invalid(format!(
                    "PointNet++: {} FPS starts for {b} clouds (expected 2·{b})",
                    s.len()
                )))
            }
            None if self.pyg.fps_random_start => {
                use rand::{Rng, SeedableRng};
                let mut rng =
                    rand_chacha::ChaCha8Rng::seed_from_u64(sizes.iter().sum::<usize>() as u64);
                let m1: Vec<usize> = sizes
                    .iter()
                    .map(|&n| ((n as f32 * self.sa1.ratio).ceil() as usize).clamp(1, n))
                    .collect();
                let s1: Vec<usize> = sizes.iter().map(|&n| rng.random_range(0..n)).collect();
                let s2: Vec<usize> = m1.iter().map(|&m| rng.random_range(0..m)).collect();
                s1.into_iter().chain(s2).collect()
            }
            None => vec![0; 2 * b],
        };
        if self.pyg == PygOptions::default() && starts.iter().all(|&s| s == 0) {
            return self.forward_default_t(x, pos, sizes, train);
        }
        let (p1, s1, x1) =
            self.sa1
                .forward_batch_pyg_t(x, pos, sizes, &starts[..b], self.pyg, train)?;
        let (p2, s2, x2) =
            self.sa2
                .forward_batch_pyg_t(&x1, &p1, &s1, &starts[b..], self.pyg, train)?;
        self.propagate_t(x, pos, sizes, (p1, s1, x1), (p2, s2, x2), train)
    }

    /// The default sampling and grouping (FPS from row 0, `dist ≤ r`, no self loop).
    fn forward_default_t(
        &self,
        x: &Tensor,
        pos: &[[f32; 3]],
        sizes: &[usize],
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let l1 = self.sa1.forward_batch_t(x, pos, sizes, train)?;
        let l2 = self.sa2.forward_batch_t(&l1.2, &l1.0, &l1.1, train)?;
        self.propagate_t(x, pos, sizes, l1, l2, train)
    }
}
