//! The symmetric, unsquared Chamfer distance of two batched point sets as a differentiable loss.
//!
//! The nearest neighbours are found without gradient (brute force, [`crate::nn::point::knn`]) and the distances
//! to them are recomputed with gradient through `index_select`, whose backward is an `index_add`: the gradient of
//! a Chamfer distance is that of the matched pairs, and a (B, M, K) distance matrix through candle's broadcasts and
//! non-trailing reductions would cost more than the rest of a training step.

use candle_core::{DType, Tensor};

use super::point::knn;
use crate::{Error, Result};

/// `½ (mean_i min_j ‖p_i − g_j‖ + mean_j min_i ‖p_i − g_j‖)` per batch element, averaged over the batch — the
/// same quantity as `metrics::d_chamfer`, in the inputs' units. `pred` (B, M, 3), `gt` (B, K, 3); gradients
/// reach both (a GT without gradient is the common case).
pub fn chamfer_distance(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    let (b, m, c) = pred.dims3()?;
    let (bg, k, cg) = gt.dims3()?;
    if b != bg || c != 3 || cg != 3 || m == 0 || k == 0 {
        return Err(Error::invalid(format!(
            "chamfer_distance: pred {:?} and gt {:?} must be (B, M, 3) and (B, K, 3) with M, K > 0",
            pred.dims(),
            gt.dims()
        )));
    }
    let rows = |t: &Tensor| -> Result<Vec<Vec<[f32; 3]>>> {
        let v = t.detach().to_dtype(DType::F32)?.to_vec3::<f32>()?;
        Ok(v.into_iter()
            .map(|s| s.into_iter().map(|p| [p[0], p[1], p[2]]).collect())
            .collect())
    };
    let (pr, gr) = (rows(pred)?, rows(gt)?);
    // Flat indices into (B·K) and (B·M): the nearest GT point of every prediction and vice versa.
    let mut to_gt = Vec::with_capacity(b * m);
    let mut to_pred = Vec::with_capacity(b * k);
    for (s, (p, g)) in pr.iter().zip(&gr).enumerate() {
        to_gt.extend(knn(g, p, 1)?.0.into_iter().map(|i| (s * k) as u32 + i));
        to_pred.extend(knn(p, g, 1)?.0.into_iter().map(|i| (s * m) as u32 + i));
    }
    let dev = pred.device();
    let pf = pred.reshape((b * m, 3))?;
    let gf = gt.reshape((b * k, 3))?;
    let near_gt = gf.index_select(&Tensor::from_vec(to_gt, b * m, dev)?, 0)?;
    let near_pred = pf.index_select(&Tensor::from_vec(to_pred, b * k, dev)?, 0)?;
    // √(‖·‖² + ε): finite gradient where a pair coincides.
    let dist = |x: &Tensor, y: &Tensor, n: usize| -> Result<Tensor> {
        Ok(((x - y)?.sqr()?.sum_keepdim(1)? + 1e-12)?
            .sqrt()?
            .reshape((b, n))?
            .mean(1)?)
    };
    let forward = dist(&pf, &near_gt, m)?;
    let backward = dist(&gf, &near_pred, k)?;
    Ok(((forward + backward)? * 0.5)?.mean_all()?)
}
