//! NOCS as classification (GarmentNets, GarmentTracking, GaPT-DAR): bins per axis, argmax decoding, the
//! per-axis cross-entropy, and the `B·N` rows ⇄ (B, N, 3) tensor conversions the models share.

use crate::Result;
use candle_core::{DType, Device, Tensor, D};

/// Bin of a NOCS coordinate: `clamp(trunc(p·(bins−1)), 0, bins−1)` (VirtualGrid with grid points on \[0,1\]).
pub fn nocs_bin(p: f32, bins: usize) -> usize {
    let b = (p * (bins - 1) as f32).trunc();
    if b.is_nan() {
        return 0;
    }
    (b.max(0.0) as usize).min(bins - 1)
}

/// Centre of bin `j` under [`nocs_bin`]'s encoding: bin `j` holds `[j, j+1)/(bins−1)`, so `(j + ½)/(bins−1)`.
pub fn bin_centre(j: usize, bins: usize) -> f64 {
    (j as f64 + 0.5) / (bins - 1) as f64
}

/// Decodes logits (B, N, bins, 3) by argmax to NOCS `idx / (bins − 1)`, (B, N, 3).
pub fn decode_bins(logits: &Tensor) -> Result<Tensor> {
    let bins = logits.dim(2)?;
    let idx = logits.argmax(2)?.to_dtype(DType::F32)?;
    Ok((idx / (bins - 1) as f64)?)
}

/// Decodes logits (B, N, bins, 3) to sub-bin NOCS rows: the softmax-weighted mean of the bin centres
/// ([`bin_centre`]) within `window` bins of the argmax (0 = the argmax bin's centre), clamped to \[0, 1\].
pub fn decode_bins_soft(logits: &Tensor, window: usize) -> Result<Vec<[f32; 3]>> {
    let (b, n, bins, _) = logits.dims4()?;
    // (B, N, bins, 3) -> (B·N, 3, bins) rows of one axis each.
    let v = logits
        .transpose(2, 3)?
        .contiguous()?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let mut out = Vec::with_capacity(b * n);
    for point in v.chunks_exact(3 * bins) {
        let mut p = [0f32; 3];
        for (a, row) in point.chunks_exact(bins).enumerate() {
            let (arg, &top) =
                row.iter()
                    .enumerate()
                    .fold((0, &f32::NEG_INFINITY), |best, (j, x)| {
                        if *x > *best.1 {
                            (j, x)
                        } else {
                            best
                        }
                    });
            let (lo, hi) = (arg.saturating_sub(window), (arg + window).min(bins - 1));
            let (mut acc, mut wsum) = (0f64, 0f64);
            for (j, &x) in row.iter().enumerate().take(hi + 1).skip(lo) {
                let w = ((x - top) as f64).exp();
                acc += w * bin_centre(j, bins);
                wsum += w;
            }
            p[a] = ((acc / wsum).clamp(0.0, 1.0)) as f32;
        }
        out.push(p);
    }
    Ok(out)
}

/// Mean cross-entropy over points × axes of logits (B, N, bins, 3) against NOCS targets (B·N rows).
pub fn bin_cross_entropy(logits: &Tensor, target: &[[f32; 3]]) -> Result<Tensor> {
    let (b, n, bins, _) = logits.dims4()?;
    let mut onehot = vec![0f32; b * n * 3 * bins];
    for (i, t) in target.iter().enumerate() {
        for (a, &v) in t.iter().enumerate() {
            onehot[(i * 3 + a) * bins + nocs_bin(v, bins)] = 1.0;
        }
    }
    let onehot = Tensor::from_vec(onehot, (b, n, 3, bins), logits.device())?;
    // (B, N, bins, 3) -> (B, N, 3, bins): the softmax axis last, where candle reduces fast.
    let logits = logits.transpose(2, 3)?.contiguous()?;
    let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
    Ok((logp.mul(&onehot)?.sum_all()?.neg()? / (b * n * 3) as f64)?)
}

/// `B·N` rows as a (B, N, 3) tensor.
pub fn rows(t: &[[f32; 3]], b: usize, dev: &Device) -> Result<Tensor> {
    let n = t.len() / b.max(1);
    Ok(Tensor::from_vec(
        t.iter().flatten().copied().collect::<Vec<f32>>(),
        (b, n, 3),
        dev,
    )?)
}

/// A (…, 3) tensor as rows.
pub fn to_rows(t: &Tensor) -> Result<Vec<[f32; 3]>> {
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// A (B, N, 2) tensor as rows.
pub fn to_rows2(t: &Tensor) -> Result<Vec<[f32; 2]>> {
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(v.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
}
