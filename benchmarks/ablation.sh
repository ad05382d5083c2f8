#!/usr/bin/env bash
# Paper Table 5 ablation (FSD_plain / FSD_agg / FSD_nogc / FSD) plus the dense counterpart on simulated data:
# every model gets the same budget (STEPS x 2 frames, seed 0, 1 torch thread), its inference-time settings
# are chosen on the validation split (benchmarks/tune_inference.py), and it is evaluated on the same 100
# test frames. Prints the accuracy table. Run from the repository root after `make venv`.
# TRAIN=0 skips training (reuses runs/abl_*).
set -euo pipefail
BIN=.venv/bin
STEPS=${STEPS:-800}
TRAIN=${TRAIN:-1}
mkdir -p runs docs/metrics
export OMP_NUM_THREADS=1
for v in plain agg nogc full dense; do
  if [ "$TRAIN" = 1 ]; then
    extra=()
    [ "$v" = dense ] && extra=(--dense-range 51.2)
    $BIN/fsd train --preset cpu --variant "$v" "${extra[@]}" --data sim --steps "$STEPS" --batch-size 2 \
      --num-frames 2000 --ckpt-every 200 --seed 0 --threads 1 --out "runs/abl_$v"
  fi
  ckpt="runs/abl_$v/model.pt"
  if [ "$v" = agg ] || [ "$v" = nogc ] || [ "$v" = full ]; then
    $BIN/python benchmarks/tune_inference.py --checkpoint "$ckpt" --frames 30 --write "runs/abl_$v/tuned.pt" \
      --json "docs/metrics/abl_${v}_tuning.json"
    ckpt="runs/abl_$v/tuned.pt"
  fi
  $BIN/fsd eval --checkpoint "$ckpt" --data sim:test --frames 100 --json "docs/metrics/abl_${v}_sim_test.json"
done
$BIN/python benchmarks/accuracy_table.py FSD_plain=docs/metrics/abl_plain_sim_test.json \
  FSD_agg=docs/metrics/abl_agg_sim_test.json FSD_nogc=docs/metrics/abl_nogc_sim_test.json \
  FSD=docs/metrics/abl_full_sim_test.json dense=docs/metrics/abl_dense_sim_test.json
