#!/usr/bin/env bash
# Paired latency (issue 15): the shipped detector of a base commit against this checkout's, on the real AV2
# sweep, `fsd bench latency` in alternating processes (so load on a shared box hits both alike).
#   bash benchmarks/paired_latency.sh [BASE=9a5db00] [ROUNDS=3] [THREADS=2] [OUT=runs/paired_latency] [SWEEP]
# SWEEP: a point file; default: the first AV2 sweep of the real-data folder ($FSD_REAL_DATA, docs/ARCHITECTURE.md).
# Prints each run's median and stages, then the ratio of the medians of the per-round medians.
set -euo pipefail
BASE=${1:-9a5db00}
ROUNDS=${2:-3}
THREADS=${3:-2}
OUT=${4:-runs/paired_latency}
ROOT=$(pwd)
PY=$ROOT/.venv/bin/python
SWEEP=${5:-$("$PY" -c "from fsd.data.real_data import first_av2_sweep as f; print(f() or '')")}
[ -n "$SWEEP" ] || { echo "no AV2 sweep: pass SWEEP (the 5th argument) or set FSD_REAL_DATA"; exit 1; }
[ -f "$SWEEP" ] || { echo "no such point file: $SWEEP"; exit 1; }
SWEEP=$(cd "$(dirname "$SWEEP")" && pwd)/$(basename "$SWEEP")
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
tmp=$(mktemp -d)
git worktree add --detach "$tmp/base" "$BASE" >/dev/null 2>&1
trap 'git worktree remove --force "$tmp/base" >/dev/null 2>&1; rm -rf "$tmp"' EXIT
for r in $(seq 1 "$ROUNDS"); do
  for side in base head; do
    tree=$ROOT
    [ "$side" = base ] && tree=$tmp/base
    (cd "$tree" && PYTHONPATH="$tree" OMP_NUM_THREADS=$THREADS "$PY" -c \
      "import sys; from fsd.cli import main; sys.exit(main())" bench latency --checkpoint fsd/weights/cpu.pt \
      --input "$SWEEP" --threads "$THREADS" --runs 10 --json "$OUT/${side}_$r.json" >/dev/null)
    "$PY" -c "import json,sys; d=json.load(open(sys.argv[1])); print(sys.argv[2], sys.argv[3], d['median_ms'])" \
      "$OUT/${side}_$r.json" "$side" "$r"
  done
done
"$PY" - "$OUT" "$ROUNDS" "$BASE" <<'PY'
import json, statistics, sys
out, rounds, base = sys.argv[1], int(sys.argv[2]), sys.argv[3]
med = {s: [json.load(open(f"{out}/{s}_{r}.json"))["median_ms"] for r in range(1, rounds + 1)] for s in ("base", "head")}
b = statistics.median(m["total"] for m in med["base"])
h = statistics.median(m["total"] for m in med["head"])
stages = [k for k in med["head"][0] if k != "total"]
print("| detector | " + " | ".join(stages) + " | total |")
print("|---" * (len(stages) + 2) + "|")
for side, name in (("base", f"shipped at {base}"), ("head", "this checkout")):
    cells = [f"{statistics.median(m[k] for m in med[side]):.1f}" for k in stages]
    print(f"| {name} | " + " | ".join(cells) + f" | {statistics.median(m['total'] for m in med[side]):.1f} |")
print(f"speed-up (median of per-round medians): {b / h:.2f}x ({b:.1f} -> {h:.1f} ms)")
PY
