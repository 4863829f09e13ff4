#!/usr/bin/env bash
# Builds the CUDA parity tests and the training/tracking benchmark here (no GPU needed) and collects them, stripped,
# with scripts/gpu-check.sh into one folder to copy to a GPU machine that has no Rust toolchain.
#
#   scripts/gpu-bundle.sh [OUT]              # default out/gpu-bundle, packed as OUT.tar.xz (~28 MB)
#   scripts/gpu-bundle.sh --with-libs [OUT]  # also bundle the CUDA 13.0 run-time libraries from PyPI (~0.8 GB), for a
#                                            # GPU machine with neither a CUDA 13 toolkit nor CUDA 13 PyTorch wheels
#
# Then, on the GPU machine: `OUT/gpu-check.sh` (see that script). The binaries need glibc and libstdc++ there, and
# at run time libcuda.so.1 (the driver) plus libcudart, libcublas, libcublasLt (13) and libcurand (10), which
# gpu-check.sh finds in OUT/lib, a CUDA 13 toolkit or PyTorch's nvidia wheels (the binaries record no NVRTC: candle
# compiles nothing at run time).
set -euo pipefail
cd "$(dirname "$0")/.."

with_libs=0
if [ "${1:-}" = "--with-libs" ]; then
    with_libs=1
    shift
fi
out="${1:-out/gpu-bundle}"

# shellcheck source=scripts/cuda-toolchain.sh
source scripts/cuda-toolchain.sh

# Cargo reports each built executable in its JSON messages; keep the ones named here.
build() {
    cargo build --release --features cuda --message-format=json-render-diagnostics "$@" \
        | python3 -c '
import json, sys
for line in sys.stdin:
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if m.get("reason") == "compiler-artifact" and m.get("executable"):
        print(m["target"]["name"], m["executable"])
'
}

rm -rf "$out"
mkdir -p "$out/bin"
echo "gpu-bundle: building (cargo build --release --features cuda)" >&2
build --test cuda_parity --example bench_train --example track >"$out/.artifacts"
while read -r name exe; do
    cp "$exe" "$out/bin/$name"
    strip "$out/bin/$name"
done <"$out/.artifacts"
rm "$out/.artifacts"
for need in cuda_parity bench_train track; do
    [ -x "$out/bin/$need" ] || { echo "gpu-bundle: $need was not built" >&2; exit 1; }
done
cp scripts/gpu-check.sh "$out/"
# the trained checkpoints (8 MB), for tracking a video with each model on the GPU and on the CPU
cp -r checkpoints "$out/checkpoints"
git rev-parse HEAD >"$out/COMMIT" 2>/dev/null || true

if [ "$with_libs" = 1 ]; then
    # The run-time halves of what scripts/cuda-toolchain.sh stubs, at the CUDA 13.0 release's versions.
    tmp="$(mktemp -d)"
    PIP_ROOT_USER_ACTION=ignore python3 -m pip install --quiet --disable-pip-version-check --no-deps --target "$tmp" \
        nvidia-cuda-runtime==13.0.88 nvidia-cublas==13.0.2.14 nvidia-curand==10.4.0.35
    mkdir -p "$out/lib"
    cp -L "$tmp"/nvidia/cu13/lib/lib{cudart.so.13,cublas.so.13,cublasLt.so.13,curand.so.10} "$out/lib/"
    rm -rf "$tmp"
fi

# The three binaries share most of their bytes (candle's kernels: PTX text and the MoE library), which compress
# well: ~165 MB → ~21 MB, plus the checkpoints.
echo "gpu-bundle: $out ($(du -sh "$out" | cut -f1)); packing $out.tar.xz" >&2
tar -cJf "$out.tar.xz" -C "$(dirname "$out")" "$(basename "$out")"
ls -l "$out/bin" "$out.tar.xz" >&2
echo "copy $out.tar.xz to the GPU machine, then: tar -xJf $(basename "$out").tar.xz && $(basename "$out")/gpu-check.sh" >&2
