# shellcheck shell=bash
# CUDA 13.0 build toolchain from PyPI, for `cargo build --features cuda` on a machine with no CUDA toolkit and no GPU.
#
#   source scripts/cuda-toolchain.sh        # installs once (about 105 MB of wheels), then only exports
#   cargo build --release --features cuda --examples --tests
#
# What it installs, into $GAPTDAR_CUDA_DIR (default ~/.cache/gaptdar/cuda-13.0):
# - nvcc 13.0.88 (nvidia-cuda-nvcc) with cicc/libdevice (nvidia-nvvm), the CUDA headers (nvidia-cuda-runtime,
#   nvidia-cuda-crt) and CCCL (nvidia-cuda-cccl): what candle-kernels' build.rs (cudaforge) needs to compile its .cu
#   files to PTX and its MoE kernels to a static library, and what cudarc's build.rs runs (`nvcc --version`) to pick
#   its CUDA API version. 13.0 and not newer: the lent GPUs' driver (580) is CUDA 13.0, and it refuses PTX from a newer
#   nvcc.
# - libcudart.so.13 (real, from nvidia-cuda-runtime) for candle-kernels' `-lcudart`.
# - Link-time stubs for libcuda.so.1, libnvrtc.so.13, libcurand.so.10, libcublas.so.13 and libcublasLt.so.13: candle
#   turns on cudarc's `dynamic-linking`, so the linker wants those libraries, but the real cuBLAS/cuRAND/NVRTC wheels
#   are ~1 GB and libcuda comes only with a driver. Each stub exports every function name cudarc binds (read from the
#   cudarc sources Cargo.lock pins) and returns error 100 (CUDA_ERROR_NO_DEVICE / a failure status in the others), so
#   a binary run here against the stubs reports "no GPU" instead of crashing. At run time on a GPU machine the real
#   libraries are found through LD_LIBRARY_PATH (scripts/gpu-check.sh). Like NVIDIA's own lib64/stubs/libcuda.so.
#
# Exports: PATH (nvcc), CUDA_HOME/CUDA_ROOT/CUDA_PATH (cudarc's link search: $root/lib and $root/lib/stubs),
# NVCC, CUDA_COMPUTE_CAP (default 90: H100/H200 are sm_90; there is no nvidia-smi here to ask).
# Needs: python3 with pip (PyPI), gcc (for the stubs and as nvcc's host compiler), cargo.

_gaptdar_cuda_main() {
    local repo dir root wheels stubs cudarc
    repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
    dir="${GAPTDAR_CUDA_DIR:-$HOME/.cache/gaptdar/cuda-13.0}"
    root="$dir/nvidia/cu13"
    stubs="$root/lib/stubs"

    if [ ! -x "$root/bin/nvcc" ] || [ ! -f "$root/nvvm/bin/cicc" ] || [ ! -f "$root/include/cuda_runtime.h" ] \
        || [ ! -f "$root/include/crt/host_config.h" ] || [ ! -d "$root/include/cccl/cuda" ]; then
        echo "cuda-toolchain: installing CUDA 13.0 wheels into $dir" >&2
        # --no-deps: the metapackages' dependencies would pull the newest 13.x pieces, which must not mix with 13.0.
        PIP_ROOT_USER_ACTION=ignore python3 -m pip install --quiet --disable-pip-version-check --no-deps --target "$dir" --upgrade \
            nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-runtime==13.0.88 \
            nvidia-cuda-crt==13.0.88 nvidia-cuda-cccl==13.0.85 || return 1
    fi

    # The wheels ship only versioned sonames; the linker looks for the unversioned dev names.
    ln -sf libcudart.so.13 "$root/lib/libcudart.so"

    if [ ! -f "$stubs/.done" ]; then
        # cudarc's sources, at the version Cargo.lock pins: `cargo metadata` fetches them if needed.
        cudarc="$(cd "$repo" && cargo metadata --format-version 1 --features cuda 2>/dev/null \
            | python3 -c 'import json,sys; m=json.load(sys.stdin); print(next(p["manifest_path"] for p in m["packages"] if p["name"]=="cudarc"))')" \
            || { echo "cuda-toolchain: cannot locate cudarc's sources (cargo metadata failed)" >&2; return 1; }
        cudarc="$(dirname "$cudarc")/src"
        mkdir -p "$stubs"
        local spec lib soname src
        for spec in driver:cuda:libcuda.so.1 nvrtc:nvrtc:libnvrtc.so.13 curand:curand:libcurand.so.10 \
            cublas:cublas:libcublas.so.13 cublaslt:cublasLt:libcublasLt.so.13; do
            src="${spec%%:*}"; lib="${spec#*:}"; lib="${lib%%:*}"; soname="${spec##*:}"
            # One `int f(void) { return 100; }` per name: the ABI only needs the symbol to link; 100 is
            # CUDA_ERROR_NO_DEVICE for the driver and a failure status for the other libraries.
            # The driver's two error-text functions answer with a text, so that the error a caller prints says
            # what happened.
            grep -ho 'load::<_F>("[A-Za-z0-9_]*")' "$cudarc/$src"/sys/*.rs | sed 's/.*("\(.*\)")/\1/' | sort -u \
                | grep -vxE 'cuGetErrorString|cuGetErrorName' \
                | awk '{ print "int " $1 "(void) { return 100; }" }' >"$stubs/$lib.c"
            if [ "$lib" = cuda ]; then
                printf '%s\n' \
                    'int cuGetErrorString(int e, const char **s) { *s = "no CUDA driver (gaptdar link-time stub libcuda)"; return 0; }' \
                    'int cuGetErrorName(int e, const char **s) { *s = "CUDA_ERROR_NO_DEVICE"; return 0; }' >>"$stubs/$lib.c"
            fi
            [ -s "$stubs/$lib.c" ] || { echo "cuda-toolchain: no symbols found for $lib in $cudarc/$src" >&2; return 1; }
            gcc -shared -fPIC -w -Wl,-soname,"$soname" -o "$stubs/lib$lib.so" "$stubs/$lib.c" || return 1
            ln -sf "lib$lib.so" "$stubs/$soname"
        done
        touch "$stubs/.done"
    fi

    export PATH="$root/bin:$PATH"
    export NVCC="$root/bin/nvcc"
    export CUDA_HOME="$root" CUDA_ROOT="$root" CUDA_PATH="$root"
    export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
    echo "cuda-toolchain: $("$NVCC" --version | grep release), CUDA_HOME=$CUDA_HOME, CUDA_COMPUTE_CAP=$CUDA_COMPUTE_CAP" >&2
    echo "cuda-toolchain: link stubs in $stubs (run-time libraries come from the GPU machine)" >&2
}

_gaptdar_cuda_main || { unset -f _gaptdar_cuda_main; return 1 2>/dev/null || exit 1; }
unset -f _gaptdar_cuda_main
