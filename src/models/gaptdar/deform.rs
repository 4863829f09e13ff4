//! GaPT-DAR §4.2–4.4 on tensors: the votes and planes of both streams, the eq. (3) pre-alignment, the 2D
//! deformation (2D PointNets, correlation on the TPS control grid, θ, the TPS warp) and the depth reconstruction;
//! the direct3d ablation head.

use candle_core::{DType, Device, Tensor};

use super::blocks::PlainMlp;
use super::coverage::CoveragePairs;
use super::planes::{planes_tensor, BatchPlanes};
use super::voting::{vote_plane, VoteHeads};
use super::{Deformation, Deformed, GaptDar, Projection};
use crate::contracts::PlaneView;
use crate::geom::knn::PlaneNearestNeighbors;
use crate::geom::local_frame::{turn_matrices, LocalFrame};
use crate::geom::plane::Plane;
use crate::geom::prealign::PreAlignment;
use crate::nn::bins::{rows, to_rows, to_rows2};
use crate::nn::grid2d::{bilinear_sample, splat_bilinear, GridBox};
use crate::nn::ops;
use crate::Result;

/// Weight (× N) of the affine start's pull towards the identity (the pre-alignment) when the TPS fit is on:
/// ≈ 5 % of a spread-out set's `Σ x xᵀ` (normalised coordinates, variance ≈ 0.2), decisive only for a collapsed one.
const AFFINE_RIDGE: f64 = 0.01;

/// A warped query this far (metres, in the plane) from every observed point lies outside the observed footprint,
/// and the coverage fit pulls it onto its nearest observed point: about the spacing of a 1000-point sample of a
/// Shirt (docs/gaptdar.md, "Coverage fit"; 1, 2 and 3 cm measured on the val split).
const COVERAGE_OUTSIDE_M: f32 = 0.02;

/// Bound (cm) of the layered-depth residual: about the spread of a hanging Shirt's layers along the plane normal
/// (docs/gaptdar.md, "Layered depth").
const LAYER_DEPTH_CM: f32 = 10.0;

/// The layered depth (`layer_depth`): each query's read-out depth `depth_cm` (B, M, 1) plus a residual bounded by
/// [`LAYER_DEPTH_CM`] from the `head` on its inputs `x` ([`GaptDar::layer_inputs`]): where the query's NOCS and the
/// observed NOCS at its warped position disagree it lies on another layer than the visible one (docs/gaptdar.md,
/// "Layered depth").
fn layer_depth(head: &PlainMlp, x: &Tensor, depth_cm: Tensor) -> Result<Tensor> {
    Ok((depth_cm + bounded(&head.forward(x)?, LAYER_DEPTH_CM)?)?)
}

/// The layered depth's own loss (`loss_weights.layer_depth_l1`): the mean L1 (cm) of `depth_cm` (B, M, 1; the
/// map's read-out plus the residual) against `gt_cm`, the residual recomputed from the head's inputs `x` detached
/// and the read-out detached, so that only the head's parameters learn from it (docs/gaptdar.md, "Layered depth").
pub(super) fn layer_depth_l1(
    head: &PlainMlp,
    x: &Tensor,
    depth_cm: &Tensor,
    gt_cm: &Tensor,
) -> Result<Tensor> {
    let residual = bounded(&head.forward(&x.detach())?, LAYER_DEPTH_CM)?;
    let map = (depth_cm - &residual)?.detach();
    Ok(((map + residual)? - gt_cm)?.abs()?.mean_all()?)
}

/// `β·tanh(x/β)` element-wise: `x` near 0, never beyond ±β; `β = 0`: `x` itself (docs/gaptdar.md, "Bounded
/// residual").
pub(super) fn bounded(x: &Tensor, beta: f32) -> Result<Tensor> {
    if beta <= 0.0 {
        return Ok(x.clone());
    }
    let beta = f64::from(beta);
    Ok(((x / beta)?.tanh()? * beta)?)
}

/// Per-point normal votes (B, K, 3) = residuals + the stream's prior normal `prior` (B, K, 3). `unsigned`: the
/// prior enters with the sign of its dot product with each residual (+ at 0; a constant for the gradient), so that a
/// vote depends on the prior's plane, not on the sign the prior happened to get (docs/gaptdar.md, "Unsigned prior").
pub(super) fn add_prior(residual: &Tensor, prior: &Tensor, unsigned: bool) -> Result<Tensor> {
    if !unsigned {
        return Ok((residual + prior)?);
    }
    // σ = +1 where r·s ≥ 0, −1 elsewhere: (B, K, 1)
    let dot = (residual.detach() * prior)?.sum_keepdim(2)?;
    let sign = ((dot.ge(0.0)?.to_dtype(prior.dtype())? * 2.0)? - 1.0)?;
    Ok((residual + prior.broadcast_mul(&sign)?)?)
}

impl GaptDar {
    // -- §4.2 voting-based projection ---------------------------------------------------------------------------

    /// Raw votes (B, N, 7) of the observed stream and (B, M, 7) of the mesh stream, in task space. `frames` are the
    /// pairs' local frames (the fusion stage's, [`crate::models::fusion::FusionStage::localise`]).
    pub(super) fn votes(
        &self,
        features: &Tensor,
        pos2: &Tensor,
        aligned: &Tensor,
        queries: &Tensor,
        frames: &[LocalFrame],
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let _span = tracing::info_span!("gaptdar.votes").entered();
        let (n, m) = (pos2.dim(1)?, aligned.dim(1)?);
        // docs/gaptdar.md, "Votes in the local frame": the heads see and vote in the canonical-yaw frame
        let turns = if self.cfg.votes_local_frame {
            Some((
                turn_matrices(frames, false, &self.device)?,
                turn_matrices(frames, true, &self.device)?,
            ))
        } else {
            None
        };
        // (B, K, 3) · (B, 3, 3): row vectors turned about +Y
        let turn = |v: Tensor, r: Option<&Tensor>| -> Result<Tensor> {
            Ok(match r {
                Some(r) => v.contiguous()?.matmul(r)?,
                None => v,
            })
        };
        let to_local = turns.as_ref().map(|t| &t.0);
        let to_world = turns.as_ref().map(|t| &t.1);
        let centred = |p: &Tensor, k: usize| -> Result<Tensor> {
            turn(
                (p - ops::expand_points(&ops::mean_points(p)?, k)?)?,
                to_local,
            )
        };
        // Detached: the voting losses train the heads, not the fused features (docs/gaptdar.md, "Voting").
        let obs_in = Tensor::cat(&[&features.detach(), &centred(pos2, n)?], 2)?;
        let mesh_in = Tensor::cat(&[&centred(aligned, m)?, queries], 2)?;
        // The normal residual bounded where it was voted (a per-component bound is not rotation-invariant), then
        // normal (0–2) and offset (3–5) channels back to task space; the heat logit (6) has no direction.
        let beta = if self.cfg.vote_svd_prior {
            self.cfg.vote_residual_bound
        } else {
            0.0
        };
        let in_world = |raw: Tensor| -> Result<Tensor> {
            if to_world.is_none() && beta == 0.0 {
                return Ok(raw);
            }
            Ok(Tensor::cat(
                &[
                    &turn(bounded(&raw.narrow(2, 0, 3)?, beta)?, to_world)?,
                    &turn(raw.narrow(2, 3, 3)?, to_world)?,
                    &raw.narrow(2, 6, 1)?,
                ],
                2,
            )?)
        };
        let (obs, mesh) = (
            in_world(self.vote_observed.forward(&obs_in, train)?)?,
            in_world(self.vote_mesh.forward(&mesh_in, train)?)?,
        );
        if !self.cfg.vote_svd_prior {
            return Ok((obs, mesh));
        }
        // docs/gaptdar.md, "Votes on the SVD normal": normal channels 0–2 += the stream's SVD normal
        let with_prior = |raw: Tensor, points: &Tensor| -> Result<Tensor> {
            let (b, k, _) = raw.dims3()?;
            let all = to_rows(points)?;
            let normals = (0..b)
                .map(|i| Ok(Plane::svd(&all[i * k..(i + 1) * k])?.normal()))
                .collect::<Result<Vec<[f32; 3]>>>()?
                .concat();
            let prior =
                Tensor::from_vec(normals, (b, 1, 3), &self.device)?.broadcast_as((b, k, 3))?;
            let normal = add_prior(&raw.narrow(2, 0, 3)?, &prior, self.cfg.vote_prior_unsigned)?;
            Ok(Tensor::cat(&[&normal, &raw.narrow(2, 3, 4)?], 2)?)
        };
        Ok((with_prior(obs, pos2)?, with_prior(mesh, aligned)?))
    }

    /// The planes the configured projection gives from the votes (or from the points, for svd / xoz).
    pub(super) fn predicted_planes(
        &self,
        pos2: &Tensor,
        aligned: &Tensor,
        votes: &(Tensor, Tensor),
    ) -> Result<(BatchPlanes, BatchPlanes)> {
        match self.cfg.inference.projection {
            Projection::Voting => {
                let (no, qo) = vote_plane(pos2, &VoteHeads::from_raw(&votes.0)?)?;
                let (nm, qm) = vote_plane(aligned, &VoteHeads::from_raw(&votes.1)?)?;
                Ok((
                    BatchPlanes::new(&no.detach(), &qo.detach())?,
                    BatchPlanes::new(&nm.detach(), &qm.detach())?,
                ))
            }
            p => {
                // xOz: the table plane for the observed (task-space) stream, its NOCS-orientation equivalent xOy
                // for the pre-aligned mesh stream (docs/gaptdar.md, "Ablation planes").
                let fit = |t: &Tensor, mesh: bool| -> Result<BatchPlanes> {
                    let b = t.dim(0)?;
                    let all = to_rows(t)?;
                    let k = all.len() / b;
                    let planes = (0..b)
                        .map(|i| {
                            let pts = &all[i * k..(i + 1) * k];
                            match (p, mesh) {
                                (Projection::Svd, _) => Plane::svd(pts),
                                (_, false) => Plane::xoz(pts),
                                (_, true) => Plane::xoy(pts),
                            }
                        })
                        .collect::<Result<Vec<_>>>()?;
                    planes_tensor(&planes, &self.device)
                };
                Ok((fit(pos2, false)?, fit(aligned, true)?))
            }
        }
    }

    // -- §4.3 deformation and §4.4 depth -------------------------------------------------------------------------

    /// Maps the pre-aligned queries to task space. `point_nocs` (B, N, 3) are the observed points' NOCS,
    /// `queries` (B, M, 3) the queries' NOCS; `planes` (observed, mesh).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn deform(
        &self,
        features: &Tensor,
        pos2: &Tensor,
        point_nocs: &Tensor,
        point_aligned: &Tensor,
        aligned: &Tensor,
        queries: &Tensor,
        planes: (BatchPlanes, BatchPlanes),
        train: bool,
    ) -> Result<Deformed> {
        let _span = tracing::info_span!("gaptdar.deform").entered();
        let (b, n, _) = pos2.dims3()?;
        let m = aligned.dim(1)?;
        if self.cfg.inference.deformation == Deformation::Direct3d {
            let points = self.direct_positions(features, aligned, queries)?;
            return Ok(Deformed {
                points,
                warped: None,
                depth: None,
                depth_map: None,
                layer_inputs: None,
                radius: vec![1.0; b],
                planes,
                aligned: aligned.clone(),
                view: None,
            });
        }
        let (obs_plane, mesh_plane) = &planes;
        let sw = obs_plane.project(pos2)?; // (B, N, 3): a, b, d
        let sm = mesh_plane.project(aligned)?; // (B, M, 3)
                                               // Radius of the observed footprint (constant for the gradient): both planes share it (same metric scale).
        let radius: Vec<f32> = {
            let ab = to_rows(&sw)?;
            (0..b)
                .map(|i| {
                    let r = ab[i * n..(i + 1) * n]
                        .iter()
                        .map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt())
                        .fold(0.0f32, f32::max);
                    1.05 * r.max(1e-3)
                })
                .collect()
        };
        let inv_r = Tensor::from_vec(
            radius.iter().map(|r| 1.0 / r).collect::<Vec<_>>(),
            (b, 1, 1),
            &self.device,
        )?;
        let norm2 = |s: &Tensor, k: usize| -> Result<Tensor> {
            Ok(s.narrow(2, 0, 2)?
                .broadcast_mul(&inv_r.broadcast_as((b, k, 1))?.contiguous()?)?)
        };
        let (sw2, sm2) = (norm2(&sw, n)?, norm2(&sm, m)?);
        let spn = if self.cfg.tps_affine_init {
            Some(norm2(&mesh_plane.project(point_aligned)?, n)?)
        } else {
            None
        };
        let (theta, fm) = self.tps_theta(
            &sw2,
            &sm2,
            point_nocs,
            queries,
            features,
            spn.as_ref(),
            train,
        )?;
        let iters = self.cfg.inference.coverage_iters;
        let theta = if train || iters == 0 {
            theta
        } else {
            self.coverage_fit(&sw2, &sm2, theta, iters, &radius)?
        };
        // (B, M, 2), normalised observed-plane coordinates
        let warped = self.tps.warp(&sm2, &theta)?;
        let (depth_map, depth_cm) = self.depth_map(&sw, &sw2, &warped, &fm)?;
        let (depth_cm, layer_inputs) = match &self.layer_head {
            Some(head) => {
                let x = self.layer_inputs(&sw2, point_nocs, queries, &warped, &fm, &depth_cm)?;
                (layer_depth(head, &x, depth_cm)?, Some(x))
            }
            None => (depth_cm, None),
        };
        let (warped, depth_cm) = self.query_offsets(&fm, warped, depth_cm)?;
        let dn = 100.0;
        let r = Tensor::from_vec(radius.clone(), (b, 1, 1), &self.device)?;
        let ab = warped.broadcast_mul(&r.broadcast_as((b, m, 1))?.contiguous()?)?;
        let depth = (&depth_cm / dn)?;
        let points = planes.0.unproject(&Tensor::cat(&[&ab, &depth], 2)?)?;
        let view = (!train)
            .then(|| -> Result<PlaneView> {
                let mesh_after = to_rows2(&warped)?;
                Ok(PlaneView {
                    queries_outside: mesh_after
                        .iter()
                        .filter(|p| p[0].abs() > 1.0 || p[1].abs() > 1.0)
                        .count(),
                    observed: to_rows2(&sw2)?,
                    mesh_before: to_rows2(&sm2)?,
                    mesh_after,
                    // row 2 of the first element's basis: u (tracking runs one element)
                    normal: {
                        let u: Vec<f32> = planes.0.basis().get(0)?.get(2)?.to_vec1()?;
                        [u[0], u[1], u[2]]
                    },
                })
            })
            .transpose()?;
        Ok(Deformed {
            view,
            points,
            warped: Some(ab),
            depth: Some(depth),
            depth_map: Some(depth_map),
            layer_inputs,
            radius,
            planes,
            aligned: aligned.clone(),
        })
    }

    /// The layered-depth head's input per query (B, M, C + 5): `[fm, query NOCS − observed NOCS at its warped
    /// position, ln(1 + observed density there), depth / 10 cm]`, the observed NOCS (`point_nocs` at `sw2`) a
    /// bilinear splat on the depth grid read back bilinearly at `warped`. The NOCS and positions enter detached:
    /// the head trains itself, not the fusion stage or the warp.
    fn layer_inputs(
        &self,
        sw2: &Tensor,
        point_nocs: &Tensor,
        queries: &Tensor,
        warped: &Tensor,
        fm: &Tensor,
        depth_cm: &Tensor,
    ) -> Result<Tensor> {
        let (hw, unit) = (self.cfg.depth_grid, GridBox::unit());
        let wd = warped.detach();
        let splat = splat_bilinear(&sw2.detach(), &point_nocs.detach(), &unit, hw, hw)?;
        let (nocs_map, _) = splat.mean(1e-3)?; // (B, 3, H, W)
        let there = bilinear_sample(&nocs_map, &wd, &unit)?; // (B, M, 3)
        let density = bilinear_sample(&splat.weight, &wd, &unit)?; // (B, M, 1)
        Ok(Tensor::cat(
            &[
                fm,
                &(queries.detach() - there)?,
                &(density + 1.0)?.log()?,
                &(depth_cm / 10.0)?,
            ],
            2,
        )?)
    }

    /// With `query_residual`, each query's bounded offsets added to its warped position (B, M, 2; normalised,
    /// ≤ 0.1 of the footprint radius) and read-out depth (B, M, 1; cm, ≤ 2 cm) from its mesh-stream feature `fm`,
    /// its position and depth (docs/gaptdar.md, "Per-query residual"); else both unchanged.
    fn query_offsets(
        &self,
        fm: &Tensor,
        warped: Tensor,
        depth_cm: Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let Some(head) = &self.query_head else {
            return Ok((warped, depth_cm));
        };
        let x = Tensor::cat(&[fm, &warped, &(&depth_cm / 10.0)?], 2)?;
        let d = head.forward(&x)?.tanh()?;
        Ok((
            (&warped + (d.narrow(2, 0, 2)? * 0.1)?)?,
            (&depth_cm + (d.narrow(2, 2, 1)? * 2.0)?)?,
        ))
    }

    /// §4.3: the 2D PointNet features of both projections (`sw2`, `sm2`: normalised plane coordinates), their
    /// correlation on the TPS control grid and the regressed θ (B, g², 2), started at the fit from the observed
    /// points' mesh-plane positions `spn` to their observed-plane ones where given ([`GaptDar::theta_start`]); and
    /// the mesh stream's features (B, M, C). With `deform_on_features` the observed stream also sees the fused
    /// `features` (B, N, f).
    #[allow(clippy::too_many_arguments)]
    fn tps_theta(
        &self,
        sw2: &Tensor,
        sm2: &Tensor,
        point_nocs: &Tensor,
        queries: &Tensor,
        features: &Tensor,
        spn: Option<&Tensor>,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let b = sw2.dim(0)?;
        let g = self.cfg.tps_grid;
        let observed = if self.cfg.deform_on_features {
            Tensor::cat(&[sw2, point_nocs, features], 2)?
        } else {
            Tensor::cat(&[sw2, point_nocs], 2)?
        };
        let fw = self.pointnet_observed.forward_t(&observed, train)?;
        let fm = self
            .pointnet_mesh
            .forward_t(&Tensor::cat(&[sm2, queries], 2)?, train)?;
        let start = spn.map(|spn| self.theta_start(spn, sw2)).transpose()?;
        // Correlate where the start puts the queries, so that one grid cell holds the same garment part in both
        // streams (docs/gaptdar.md, "Correlation after alignment"); as printed: the mesh plane's own coordinates.
        let mesh_at = match &start {
            Some(t0) if self.cfg.correlate_aligned => self.tps.warp(sm2, t0)?.detach(),
            _ => sm2.clone(),
        };
        let unit = GridBox::unit();
        let (pw, _) = splat_bilinear(sw2, &fw, &unit, g, g)?.mean(1e-3)?;
        let (pm, _) = splat_bilinear(&mesh_at, &fm, &unit, g, g)?.mean(1e-3)?;
        let c = fw.dim(2)?;
        // (B, C, g, g) ⊙ (B, C, g, g) -> (B, C·g²) -> θ (B, g², 2)
        let corr = (pw * pm)?.reshape((b, c * g * g))?;
        let mut theta = self.regressor.forward(&corr)?.reshape((b, g * g, 2))?;
        if let Some(t0) = start {
            theta = (theta + t0)?;
        }
        Ok((theta, fm))
    }

    /// The coverage fit (inference only; docs/gaptdar.md, "Coverage fit"): `iters` times, every observed point
    /// (`sw2`, normalised observed-plane coordinates) is paired with the query whose warp is nearest to it, and
    /// every query warped farther than [`COVERAGE_OUTSIDE_M`] from all observed points with its nearest observed
    /// point; θ is refitted per element to map those queries' mesh-plane positions (`sm2`) onto their partners,
    /// pulled towards the current θ by the start's ridge (or `coverage_ridge`). The regressed warp leaves parts of
    /// the observed footprint without a query and puts others outside it (D_chamf's two directions); the smooth TPS
    /// carries the occluded queries along. `radius` converts metres to each element's normalised coordinates. The warp is
    /// linear in θ at fixed points (`Tps::design`, once per frame) and the pairing remembers its searches
    /// ([`CoveragePairs`]; docs/gaptdar.md, "Session 21").
    fn coverage_fit(
        &self,
        sw2: &Tensor,
        sm2: &Tensor,
        theta: Tensor,
        iters: u32,
        radius: &[f32],
    ) -> Result<Tensor> {
        let (b, n, _) = sw2.dims3()?;
        let m = sm2.dim(1)?;
        let g2 = self.cfg.tps_grid * self.cfg.tps_grid;
        let ridge = match self.cfg.inference.coverage_ridge {
            Some(r) => f64::from(r),
            None => f64::from(self.cfg.tps_fit_ridge).max(1e-3),
        };
        let (observed, mesh) = (to_rows2(sw2)?, to_rows2(sm2)?);
        if observed.iter().flatten().any(|v| !v.is_finite()) {
            return Ok(theta);
        }
        // The observed points do not move: one index per element for every round.
        let observed_nn = (0..b)
            .map(|i| PlaneNearestNeighbors::new(&observed[i * n..(i + 1) * n]))
            .collect::<Result<Vec<_>>>()?;
        // The mesh-plane positions do not move either: θ enters their warp linearly through one design per element.
        let designs = (0..b)
            .map(|i| self.tps.design(&mesh[i * m..(i + 1) * m]))
            .collect::<Result<Vec<_>>>()?;
        // What earlier iterations found, so that most points need no search (exact: `coverage`).
        let mut pairing: Vec<CoveragePairs> = (0..b).map(|_| CoveragePairs::new(n, m)).collect();
        let mut theta = theta.detach().flatten_all()?.to_vec1::<f32>()?;
        'rounds: for _ in 0..iters {
            let mut next = Vec::with_capacity(theta.len());
            for (i, design) in designs.iter().enumerate() {
                let prior = &theta[i * g2 * 2..(i + 1) * g2 * 2];
                let w = design.warp(prior)?;
                // A non-finite warp (non-finite input) is left as it is: the frame's prediction reports it.
                if w.iter().flatten().any(|v| !v.is_finite()) {
                    break 'rounds;
                }
                let outside = f64::from(COVERAGE_OUTSIDE_M / radius[i]);
                let (rows, to) = pairing[i].pairs(
                    &w,
                    &observed[i * n..(i + 1) * n],
                    &observed_nn[i],
                    outside,
                )?;
                next.extend(design.fit(&rows, &to, prior, ridge)?);
            }
            theta = next;
        }
        Ok(Tensor::from_vec(theta, (b, g2, 2), &self.device)?)
    }

    /// θ's start (B, g², 2): the observed points' NOCS, pre-aligned and projected on the mesh plane (`spn`), pair
    /// each point's mesh-plane position with its observed-plane one (`sw2`); their least-squares affine map, and with
    /// `tps_fit_ridge > 0` the regularised TPS fit on top of it, with the affine part pulled towards the
    /// pre-alignment so that collapsed NOCS cannot flatten it (docs/gaptdar.md, "TPS initialisation").
    fn theta_start(&self, spn: &Tensor, sw2: &Tensor) -> Result<Tensor> {
        let b = sw2.dim(0)?;
        let g2 = self.cfg.tps_grid * self.cfg.tps_grid;
        let (from, to) = (to_rows2(spn)?, to_rows2(sw2)?);
        let ridge = f64::from(self.cfg.tps_fit_ridge);
        let init = if ridge > 0.0 {
            let affine = self.tps.affine_theta_ridge(&from, &to, b, AFFINE_RIDGE)?;
            self.tps.fit_theta(&from, &to, b, &affine, ridge)?
        } else {
            self.tps.affine_theta(&from, &to, b)?
        };
        Ok(Tensor::from_vec(init, (b, g2, 2), &self.device)?)
    }

    /// §4.4: the observed depths (cm; `sw` holds (a, b, d) in metres, `sw2` the normalised (a, b)) and the
    /// warped queries' features `fm` splatted on the observed plane, the regressed depth map (B, 1, H, W) in cm,
    /// and its bilinear read-out at each warped query (B, M, 1), cm.
    fn depth_map(
        &self,
        sw: &Tensor,
        sw2: &Tensor,
        warped: &Tensor,
        fm: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let (b, n, _) = sw.dims3()?;
        let (hw, dn) = (self.cfg.depth_grid, 100.0);
        let unit = GridBox::unit();
        let obs_vals = Tensor::cat(
            &[
                (sw.narrow(2, 2, 1)? * dn)?,
                Tensor::ones((b, n, 1), DType::F32, &self.device)?,
            ],
            2,
        )?;
        let so = splat_bilinear(sw2, &obs_vals, &unit, hw, hw)?;
        // channel 0 of the weighted mean: the observed depth
        let obs_depth = so.mean(1e-3)?.0.narrow(1, 0, 1)?;
        let wd = warped.detach();
        let sq = splat_bilinear(&wd, fm, &unit, hw, hw)?;
        let grid = Tensor::cat(&[&obs_depth, &so.weight, &sq.sum, &sq.weight], 1)?;
        let mut depth_map = self.depth.forward(&grid)?; // (B, 1, H, W), cm
        if self.cfg.depth_residual {
            // docs/gaptdar.md, "Depth on the observed depth"
            depth_map = (depth_map + &obs_depth)?;
        }
        let depth_cm = bilinear_sample(&depth_map, &wd, &unit)?; // (B, M, 1)
        Ok((depth_map, depth_cm))
    }

    /// The direct3d ablation head: `[aligned − centroid, NOCS, global fused feature]` → displacement of each
    /// pre-aligned query, (B, M, 3) task-space positions.
    pub(super) fn direct_positions(
        &self,
        features: &Tensor,
        aligned: &Tensor,
        queries: &Tensor,
    ) -> Result<Tensor> {
        let m = aligned.dim(1)?;
        let centre = ops::expand_points(&ops::mean_points(aligned)?, m)?;
        let global = ops::expand_points(&ops::max_points(features)?, m)?;
        let x = Tensor::cat(&[&(aligned - &centre)?, queries, &global], 2)?;
        Ok((aligned + self.direct.forward(&x)?)?)
    }

    /// Pre-aligns each batch element's queries (B·M NOCS rows) onto its observed points (eq. 3), (B, M, 3).
    pub(super) fn prealign(
        &self,
        queries: &[[f32; 3]],
        pos2: &[[f32; 3]],
        b: usize,
    ) -> Result<(Tensor, Vec<PreAlignment>)> {
        let (m, n) = (queries.len() / b, pos2.len() / b);
        let mut out = Vec::with_capacity(queries.len());
        let mut fits = Vec::with_capacity(b);
        for i in 0..b {
            // Target = the observed task-space points (docs/gaptdar.md, "Pre-alignment").
            let fit = PreAlignment::fit(&queries[i * m..(i + 1) * m], &pos2[i * n..(i + 1) * n])?;
            out.extend(fit.apply(&queries[i * m..(i + 1) * m]));
            fits.push(fit);
        }
        Ok((rows(&out, b, &self.device)?, fits))
    }
}

/// `points` (B·N rows) moved by each element's pre-alignment, (B, N, 3).
pub(super) fn apply_fits(
    fits: &[PreAlignment],
    points: &[[f32; 3]],
    b: usize,
    dev: &Device,
) -> Result<Tensor> {
    let n = points.len() / b;
    let moved: Vec<[f32; 3]> = (0..b)
        .flat_map(|i| fits[i].apply(&points[i * n..(i + 1) * n]))
        .collect();
    rows(&moved, b, dev)
}

#[cfg(test)]
#[path = "deform_tests.rs"]
mod tests;
