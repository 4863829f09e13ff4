// CUDA kernels of the `cuda` feature, compiled to PTX by build.rs and launched from src/nn/cuda/*.rs.
//
// Every kernel is a grid-stride loop over a flat element count (u32: the Rust side refuses larger sizes), in f32
// and f64 flavours named `<name>_f32` / `<name>_f64`. The GEMMs of the sparse and dense convolutions run in cuBLAS;
// these kernels only move rows around them.

#include <stdint.h>

#define GRID_STRIDE(i, n) \
    for (uint32_t i = blockIdx.x * blockDim.x + threadIdx.x; i < (n); i += blockDim.x * gridDim.x)

// ---- scatter-max (src/nn/grid.rs): the points of each occupied voxel, in input order, as CSR ----------------------

// out[vox[v]·c + ch] = src[best·c + ch], best = the first point of voxel v holding the maximum (strict >, as the CPU
// kernel), for each (occupied voxel v, channel ch). `out` is zeroed beforehand (empty voxels stay 0).
// The point of voxel v whose channel ch is largest, the first on ties (the CPU op's rule): one place for the
// forward and the backward, so both always pick the same winner.
template <typename T>
__device__ uint32_t voxel_argmax(const T *src, const uint32_t *start, const uint32_t *pts, uint32_t v, uint32_t c,
                                 uint32_t ch) {
    uint32_t best = pts[start[v]];
    for (uint32_t j = start[v] + 1; j < start[v + 1]; ++j) {
        const uint32_t p = pts[j];
        if (src[(size_t)p * c + ch] > src[(size_t)best * c + ch]) best = p;
    }
    return best;
}

template <typename T>
__device__ void scatter_max_fwd(const T *src, const uint32_t *vox, const uint32_t *start, const uint32_t *pts,
                                uint32_t nvox, uint32_t c, T *out) {
    GRID_STRIDE(i, nvox * c) {
        const uint32_t v = i / c, ch = i % c;
        const uint32_t best = voxel_argmax(src, start, pts, v, c, ch);
        out[(size_t)vox[v] * c + ch] = src[(size_t)best * c + ch];
    }
}

// grad_src[best·c + ch] = grad[vox[v]·c + ch]: each (point, channel) wins at most one voxel, so no write collides.
template <typename T>
__device__ void scatter_max_bwd(const T *src, const uint32_t *vox, const uint32_t *start, const uint32_t *pts,
                                uint32_t nvox, uint32_t c, const T *grad, T *grad_src) {
    GRID_STRIDE(i, nvox * c) {
        const uint32_t v = i / c, ch = i % c;
        const uint32_t best = voxel_argmax(src, start, pts, v, c, ch);
        grad_src[(size_t)best * c + ch] = grad[(size_t)vox[v] * c + ch];
    }
}

// ---- sparse conv (src/nn/sparse/ops.rs): gather → cuBLAS GEMM → scatter-add per kernel offset --------------------

// dst[j·c + ch] = src[rows[j]·c + ch]
template <typename T>
__device__ void gather_rows(const T *src, const uint32_t *rows, uint32_t n, uint32_t c, T *dst) {
    GRID_STRIDE(i, n * c) {
        const uint32_t j = i / c, ch = i % c;
        dst[i] = src[(size_t)rows[j] * c + ch];
    }
}

// dst[rows[j]·c + ch] += src[j·c + ch]. Within one kernel offset every row appears once, so the atomics never
// contend and, offsets running one after the other on one stream, the sums are deterministic; they keep the kernel
// correct for any index list.
template <typename T>
__device__ void scatter_add_rows(const T *src, const uint32_t *rows, uint32_t n, uint32_t c, T *dst) {
    GRID_STRIDE(i, n * c) {
        const uint32_t j = i / c, ch = i % c;
        atomicAdd(&dst[(size_t)rows[j] * c + ch], src[i]);
    }
}

// ---- dense conv3d (src/nn/conv3d_cpu.rs layout): per-tap GEMMs over contiguous row blocks ----------------------

// (O, C, k³) → per tap (k³, C, O): taps[(kk·C + ci)·O + oc] = w[(oc·C + ci)·k³ + kk]
template <typename T>
__device__ void conv3d_w_to_taps(const T *w, uint32_t o, uint32_t c, uint32_t k3, T *taps) {
    GRID_STRIDE(i, o * c * k3) {
        const uint32_t kk = i % k3, ci = (i / k3) % c, oc = i / (k3 * c);
        taps[((size_t)kk * c + ci) * o + oc] = w[i];
    }
}

// the inverse: w[(oc·C + ci)·k³ + kk] = taps[(kk·C + ci)·O + oc]
template <typename T>
__device__ void conv3d_taps_to_w(const T *taps, uint32_t o, uint32_t c, uint32_t k3, T *w) {
    GRID_STRIDE(i, o * c * k3) {
        const uint32_t kk = i % k3, ci = (i / k3) % c, oc = i / (k3 * c);
        w[i] = taps[((size_t)kk * c + ci) * o + oc];
    }
}

// Virtual rows (row r = b·vol + (z·Hp + y)·Wp + x of the padded volume) → dense (B, D, H, W, O) output.
template <typename T>
__device__ void conv3d_rows_to_dense(const T *virt, uint32_t b, uint32_t d, uint32_t h, uint32_t w, uint32_t hp,
                                     uint32_t wp, uint32_t vol, uint32_t o, T *out) {
    GRID_STRIDE(i, b * d * h * w * o) {
        const uint32_t oc = i % o, x = (i / o) % w, y = (i / (o * w)) % h, z = (i / (o * w * h)) % d,
                       bi = i / (o * w * h * d);
        out[i] = virt[((size_t)bi * vol + (z * hp + y) * wp + x) * o + oc];
    }
}

// The inverse into a zeroed buffer with `front` leading rows: rows[(front + r)·O + oc] = grad[...].
template <typename T>
__device__ void conv3d_dense_to_rows(const T *grad, uint32_t b, uint32_t d, uint32_t h, uint32_t w, uint32_t hp,
                                     uint32_t wp, uint32_t vol, uint32_t o, uint32_t front, T *rows) {
    GRID_STRIDE(i, b * d * h * w * o) {
        const uint32_t oc = i % o, x = (i / o) % w, y = (i / (o * w)) % h, z = (i / (o * w * h)) % d,
                       bi = i / (o * w * h * d);
        rows[((size_t)front + (size_t)bi * vol + (z * hp + y) * wp + x) * o + oc] = grad[i];
    }
}

// ---- extern "C" entry points ----------------------------------------------------------------------------------

#define ENTRY_POINTS(T, S)                                                                                        \
    extern "C" __global__ void scatter_max_fwd_##S(const T *src, const uint32_t *vox, const uint32_t *start,     \
                                                   const uint32_t *pts, uint32_t nvox, uint32_t c, T *out) {     \
        scatter_max_fwd(src, vox, start, pts, nvox, c, out);                                                      \
    }                                                                                                             \
    extern "C" __global__ void scatter_max_bwd_##S(const T *src, const uint32_t *vox, const uint32_t *start,     \
                                                   const uint32_t *pts, uint32_t nvox, uint32_t c, const T *grad, \
                                                   T *grad_src) {                                                 \
        scatter_max_bwd(src, vox, start, pts, nvox, c, grad, grad_src);                                           \
    }                                                                                                             \
    extern "C" __global__ void gather_rows_##S(const T *src, const uint32_t *rows, uint32_t n, uint32_t c,       \
                                               T *dst) {                                                          \
        gather_rows(src, rows, n, c, dst);                                                                        \
    }                                                                                                             \
    extern "C" __global__ void scatter_add_rows_##S(const T *src, const uint32_t *rows, uint32_t n, uint32_t c,  \
                                                    T *dst) {                                                     \
        scatter_add_rows(src, rows, n, c, dst);                                                                   \
    }                                                                                                             \
    extern "C" __global__ void conv3d_w_to_taps_##S(const T *w, uint32_t o, uint32_t c, uint32_t k3, T *taps) {  \
        conv3d_w_to_taps(w, o, c, k3, taps);                                                                      \
    }                                                                                                             \
    extern "C" __global__ void conv3d_taps_to_w_##S(const T *taps, uint32_t o, uint32_t c, uint32_t k3, T *w) {  \
        conv3d_taps_to_w(taps, o, c, k3, w);                                                                      \
    }                                                                                                             \
    extern "C" __global__ void conv3d_rows_to_dense_##S(const T *virt, uint32_t b, uint32_t d, uint32_t h,       \
                                                        uint32_t w, uint32_t hp, uint32_t wp, uint32_t vol,       \
                                                        uint32_t o, T *out) {                                     \
        conv3d_rows_to_dense(virt, b, d, h, w, hp, wp, vol, o, out);                                              \
    }                                                                                                             \
    extern "C" __global__ void conv3d_dense_to_rows_##S(const T *grad, uint32_t b, uint32_t d, uint32_t h,       \
                                                        uint32_t w, uint32_t hp, uint32_t wp, uint32_t vol,       \
                                                        uint32_t o, uint32_t front, T *rows) {                    \
        conv3d_dense_to_rows(grad, b, d, h, w, hp, wp, vol, o, front, rows);                                      \
    }

ENTRY_POINTS(float, f32)
ENTRY_POINTS(double, f64)
