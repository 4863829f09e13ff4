#!/usr/bin/env bash
# The GPU check, run on a GPU machine (x86-64, NVIDIA driver ≥ 580 / CUDA 13.0) that has no Rust toolchain, from
# the folder scripts/gpu-bundle.sh made:
#
#   ./gpu-check.sh                 # parity tests, then the timing table (tiny and paper, every model)
#   ./gpu-check.sh --parity-only   # just the tests
#   PRESETS=tiny ./gpu-check.sh    # a shorter timing run
#
# 1. Finds the CUDA 13 run-time libraries (./lib from `gpu-bundle.sh --with-libs`, a CUDA 13 toolkit, or PyTorch's
#    nvidia wheels) and prints the GPU.
# 2. Runs the CPU-vs-GPU parity tests (bin/cuda_parity): every custom op forward and backward, each model's loss,
#    ≤ 1e-4 relative. A test that finds no GPU prints SKIP, which this script treats as a failure.
# 3. Tracks a generated video with each bundled checkpoint on the GPU and on the CPU (bin/track): the metrics
#    should agree and the frame rates compare.
# 4. Times a training step and tracking for every model at each preset on the GPU, and the tiny preset on the CPU
#    for comparison (bin/bench_train), and prints the table; everything is also written to gpu-check.log.
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here"
log="$here/gpu-check.log"
: >"$log"
say() { echo "$@" | tee -a "$log"; }

# ---- run-time libraries -----------------------------------------------------------------------------------
# what the binaries record (readelf -d: libcuda.so.1 from the driver, these four) plus cuBLAS's own libcublasLt
need=(libcudart.so.13 libcublas.so.13 libcublasLt.so.13 libcurand.so.10)
dirs=("$here/lib")
for d in /usr/local/cuda/lib64 /usr/local/cuda-13*/lib64 /usr/local/cuda/targets/x86_64-linux/lib; do
    [ -d "$d" ] && dirs+=("$d")
done
for py in python3 python; do
    command -v "$py" >/dev/null || continue
    while read -r d; do [ -n "$d" ] && dirs+=("$d"); done < <("$py" - 2>/dev/null <<'EOF'
import glob, os, site
roots = site.getsitepackages() + [site.getusersitepackages()]
for r in roots:
    for d in sorted(glob.glob(os.path.join(r, "nvidia", "*", "lib")) + glob.glob(os.path.join(r, "nvidia", "*", "*", "lib"))):
        print(d)
EOF
    )
    break
done
ld=""
missing=()
for so in "${need[@]}"; do
    found=""
    for d in "${dirs[@]}"; do
        if [ -e "$d/$so" ]; then found="$d"; break; fi
    done
    if [ -z "$found" ] && ldconfig -p 2>/dev/null | grep -q "$so"; then found="(system)"; fi
    if [ -z "$found" ]; then missing+=("$so"); continue; fi
    [ "$found" != "(system)" ] && case ":$ld:" in *":$found:"*) ;; *) ld="$ld:$found" ;; esac
done
if [ "${#missing[@]}" -gt 0 ]; then
    say "gpu-check: missing CUDA 13 run-time libraries: ${missing[*]}"
    say "  searched: ${dirs[*]} and ldconfig; rebuild the bundle with 'scripts/gpu-bundle.sh --with-libs'"
    exit 2
fi
export LD_LIBRARY_PATH="${ld#:}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
say "gpu-check: bundle $(cat COMMIT 2>/dev/null || echo '?'), LD_LIBRARY_PATH=$LD_LIBRARY_PATH"
if command -v nvidia-smi >/dev/null; then
    nvidia-smi --query-gpu=name,driver_version,compute_cap,memory.total --format=csv 2>&1 | tee -a "$log"
fi
# One candle CPU thread as in the repo's .cargo/config.toml (its CPU pool busy-waits); rayon gets the cores.
export CANDLE_NUM_THREADS="${CANDLE_NUM_THREADS:-1}"

# ---- parity -----------------------------------------------------------------------------------------------
say "== parity tests (bin/cuda_parity)"
bin/cuda_parity --test-threads=1 --nocapture 2>&1 | tee -a "$log"
rc=${PIPESTATUS[0]}
if grep -q 'SKIP .*no CUDA device' "$log"; then
    say "gpu-check: FAILED: the parity tests found no CUDA device"
    exit 1
fi
if [ "$rc" -ne 0 ]; then
    say "gpu-check: FAILED: parity tests (exit $rc)"
    exit 1
fi
[ "${1:-}" = "--parity-only" ] && { say "gpu-check: parity passed"; exit 0; }

# ---- tracking with the trained checkpoints, GPU and CPU ------------------------------------------------------
say "== tracking a generated 24-frame video with checkpoints/*-shirt (bin/track), GPU then CPU"
rc=0
for m in garmenttracking gaptdar garmentnets; do
    for dev in gpu cpu; do
        flag=""
        [ "$dev" = cpu ] && flag="--cpu"
        # shellcheck disable=SC2086
        bin/track --model "$m" --checkpoint "$here/checkpoints/$m-shirt" --no-surface $flag \
            --out "$here/track-$m-$dev" >"$here/track-$m-$dev.txt" 2>&1
        r=$?
        [ "$r" -eq 0 ] || rc=1
        say "-- $m on $dev (exit $r): $(grep -m1 '^device:' "$here/track-$m-$dev.txt")"
        grep -vE '^(device:|wrote )' "$here/track-$m-$dev.txt" | tail -n 4 | tee -a "$log"
    done
done
if [ "$rc" -ne 0 ]; then
    say "gpu-check: FAILED: a tracking run failed (see track-*.txt)"
    exit 1
fi

# ---- timing -----------------------------------------------------------------------------------------------
presets="${PRESETS:-tiny,paper}"
models="garmenttracking,gaptdar,garmentnets"
say "== timing (bin/bench_train), GPU: presets $presets"
if bin/bench_train --help | grep -q -- '--models'; then
    # one run per device, every model and preset in it
    bin/bench_train --models "$models" --presets "$presets" --json "$here/bench-gpu.json" 2>&1 | tee -a "$log"
    rc=${PIPESTATUS[0]}
    say "== timing, CPU ($(nproc) cores): tiny"
    bin/bench_train --cpu --models "$models" --presets tiny --json "$here/bench-cpu.json" 2>&1 | tee -a "$log"
else
    # the older benchmark times GarmentTracking only
    rc=0
    for p in ${presets//,/ }; do
        bin/bench_train --preset "$p" 2>&1 | tee -a "$log"
        [ "${PIPESTATUS[0]}" -eq 0 ] || rc=1
    done
    say "== timing, CPU ($(nproc) cores): tiny"
    bin/bench_train --cpu --preset tiny 2>&1 | tee -a "$log"
fi
if [ "$rc" -ne 0 ]; then
    say "gpu-check: FAILED: a GPU benchmark run failed (exit $rc)"
    exit 1
fi
say "gpu-check: parity passed, timings above (and in $log)"
