#!/usr/bin/env bash
# Same-sitting comparison of our fused submanifold conv with spconv 2.3.8 CPU (issue 16; docs/benchmarks.md,
# "Same sitting with spconv"): `bench_sparse --conv-only` and ../shared/notes/bench/subm_side_by_side.py,
# alternated twice (ours, spconv, ours, spconv) on an otherwise idle machine.
#
# Usage: scripts/spconv-sitting.sh PYTHON [OUT_DIR]
#   PYTHON: a Python with torch, spconv==2.3.8, safetensors and numpy (e.g. a venv's bin/python)
#   OUT_DIR: where the four result files go (default out/spconv-sitting)
# Needs `cargo build --release --example bench_sparse` first. Prints one table (forward, rulebook reused, ms).
set -euo pipefail
py=${1:?usage: scripts/spconv-sitting.sh PYTHON [OUT_DIR]}
out=${2:-out/spconv-sitting}
sheet=../shared/fixtures/bench_sheet/sheet_points.safetensors
bench=./target/release/examples/bench_sparse
[ -x "$bench" ] || { echo "error: $bench missing: cargo build --release --example bench_sparse" >&2; exit 1; }
[ -f "$sheet" ] || { echo "error: $sheet missing (the shared bench sheet)" >&2; exit 1; }
mkdir -p "$out"
for run in 1 2; do
  "$bench" --conv-only --sheet "$sheet" --json "$out/ours-$run.json" > "$out/ours-$run.txt"
  "$py" ../shared/notes/bench/subm_side_by_side.py "$sheet" > "$out/spconv-$run.json"
done
"$py" - "$out" <<'PY'
import json, sys, os
out = sys.argv[1]
ours = [json.load(open(os.path.join(out, f"ours-{r}.json"))) for r in (1, 2)]
spc = [json.load(open(os.path.join(out, f"spconv-{r}.json"))) for r in (1, 2)]
def ours_fwd(doc, voxels):
    for case in doc["cases"]:
        if (case["active_voxels"] == voxels and case["cin"] == 32 and case["cout"] == 32
                and case["name"].endswith(" Fused")):
            return case["fwd_ms"]
    raise KeyError(voxels)
print("| voxels | pairs | ours (Fused) | spconv | spconv / ours |")
print("| --- | --- | --- | --- | --- |")
for v, first in spc[0].items():
    o = [ours_fwd(d, int(v)) for d in ours]
    s = [d[v]["fwd_ms"] for d in spc]
    print(f"| {v} | {first['pairs']} | {o[0]:.3f} / {o[1]:.3f} | {s[0]:.2f} / {s[1]:.2f} | "
          f"{s[0] / o[0]:.1f}× / {s[1] / o[1]:.1f}× |")
PY
