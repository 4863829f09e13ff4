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
/// FMA chains), with explicit AVX2 intrinsics. B is 8, 16 or 32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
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
    use std::arch::x86_64::*;
    const MAXV: usize = 4;
    let nv = B / 8;
    debug_assert!((1..=MAXV).contains(&nv));
    let n = ins.len().min(outs.len());
    // bounds: every row index is checked once per pair; W needs cin rows of cout
    assert!(w.len() >= cin * cout && col + B <= cout);
    let wp = w.as_ptr().add(col);
    let mut p = 0;
    while p < n {
        let two = p + 1 < n;
        let (i0, o0) = (ins[p] as usize, outs[p] as usize);
        let (i1, o1) = if two {
            (ins[p + 1] as usize, outs[p + 1] as usize)
        } else {
            (i0, o0)
        };
        assert!((i0.max(i1) + 1) * cin <= x.len() && (o0.max(o1) + 1) * cout <= out.len());
        let x0 = x.as_ptr().add(i0 * cin);
        let x1 = x.as_ptr().add(i1 * cin);
        let mut a0 = [_mm256_setzero_ps(); MAXV];
        let mut a1 = [_mm256_setzero_ps(); MAXV];
        for c in 0..cin {
            let v0 = _mm256_broadcast_ss(&*x0.add(c));
            let v1 = _mm256_broadcast_ss(&*x1.add(c));
            let wr = wp.add(c * cout);
            for v in 0..nv {
                let wv = _mm256_loadu_ps(wr.add(8 * v));
                a0[v] = _mm256_fmadd_ps(v0, wv, a0[v]);
                a1[v] = _mm256_fmadd_ps(v1, wv, a1[v]);
            }
        }
        let d0 = out.as_mut_ptr().add(o0 * cout + col);
        for v in 0..nv {
            _mm256_storeu_ps(
                d0.add(8 * v),
                _mm256_add_ps(_mm256_loadu_ps(d0.add(8 * v)), a0[v]),
            );
        }
        if two {
            let d1 = out.as_mut_ptr().add(o1 * cout + col);
            for v in 0..nv {
                _mm256_storeu_ps(
                    d1.add(8 * v),
                    _mm256_add_ps(_mm256_loadu_ps(d1.add(8 * v)), a1[v]),
                );
            }
        }
        p += 2;
    }
}
