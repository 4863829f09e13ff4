//! A direct f32 pair kernel for the fused sparse conv: for every (input row, output row) pair of one offset,
//! `out[o] += x[i] · W` with W (Cin × Cout) hot in L1 and the output block in registers — no gather buffer, no
//! GEMM packing, no scatter buffer. AVX2 + FMA (runtime-detected) for Cout a multiple of 8; otherwise the caller
//! falls back to gather → GEMM → scatter.

/// Runs the kernel if it applies; returns false (having done nothing) otherwise.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pairs_f32(
    x: &[f32],
    cin: usize,
    w: &[f32],
    cout: usize,
    ins: &[u32],
    outs: &[u32],
    out: &mut [f32],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if cout.is_multiple_of(8)
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            let mut col = 0;
            while col < cout {
                let left = cout - col;
                // SAFETY: the features were just detected; indices are bounds-checked inside.
                let blk = unsafe {
                    // at most 32 columns: 2 pairs × 4 ymm accumulators leave registers for W
                    if left >= 32 {
                        block::<32>(x, cin, w, cout, col, ins, outs, out);
                        32
                    } else if left >= 16 {
                        block::<16>(x, cin, w, cout, col, ins, outs, out);
                        16
                    } else {
                        block::<8>(x, cin, w, cout, col, ins, outs, out);
                        8
                    }
                };
                col += blk;
            }
            return true;
        }
    }
    let _ = (x, cin, w, cout, ins, outs, out);
    false
}

/// Columns `col .. col + B` of `out[o] += x[i] · W` for all pairs, two pairs at a time (2·B/8 independent
/// FMA chains).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn block<const B: usize>(
    x: &[f32],
    cin: usize,
    w: &[f32],
    cout: usize,
    col: usize,
    ins: &[u32],
    outs: &[u32],
    out: &mut [f32],
) {
    let n = ins.len().min(outs.len());
    let mut p = 0;
    while p + 1 < n {
        let (i0, i1) = (ins[p] as usize, ins[p + 1] as usize);
        let x0 = &x[i0 * cin..i0 * cin + cin];
        let x1 = &x[i1 * cin..i1 * cin + cin];
        let mut a0 = [0f32; B];
        let mut a1 = [0f32; B];
        for c in 0..cin {
            let (v0, v1) = (x0[c], x1[c]);
            let wr: &[f32; B] = (&w[c * cout + col..c * cout + col + B])
                .try_into()
                .unwrap_or(&[0.0; B]);
            for j in 0..B {
                a0[j] = v0.mul_add(wr[j], a0[j]);
                a1[j] = v1.mul_add(wr[j], a1[j]);
            }
        }
        for (o, a) in [(outs[p] as usize, &a0), (outs[p + 1] as usize, &a1)] {
            let dst = &mut out[o * cout + col..o * cout + col + B];
            for j in 0..B {
                dst[j] += a[j];
            }
        }
        p += 2;
    }
    if p < n {
        let i0 = ins[p] as usize;
        let x0 = &x[i0 * cin..i0 * cin + cin];
        let mut a0 = [0f32; B];
        for c in 0..cin {
            let v0 = x0[c];
            let wr = &w[c * cout + col..c * cout + col + B];
            for j in 0..B {
                a0[j] = v0.mul_add(wr[j], a0[j]);
            }
        }
        let o = outs[p] as usize;
        let dst = &mut out[o * cout + col..o * cout + col + B];
        for j in 0..B {
            dst[j] += a0[j];
        }
    }
}
