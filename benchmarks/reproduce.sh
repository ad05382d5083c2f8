#!/usr/bin/env bash
# Reproduces the numbers in docs/TRAINING.md and docs/BENCHMARKS.md (2-core CPU: about 2 h of training per
# model, then a few minutes of evaluation and benchmarks). Run from the repository root after `make venv`.
set -euo pipefail
BIN=.venv/bin
STEPS=${STEPS:-2000}
mkdir -p runs docs/metrics

# 1. Training (simulated data, seed 0): FSD `cpu` preset and the dense counterpart with the same budget.
OMP_NUM_THREADS=1 $BIN/fsd train --preset cpu --data sim --steps "$STEPS" --batch-size 2 --num-frames 2000 \
  --ckpt-every 200 --seed 0 --out runs/cpu_full
OMP_NUM_THREADS=1 $BIN/fsd train --preset cpu --variant dense --dense-range 51.2 --data sim --steps "$STEPS" \
  --batch-size 2 --num-frames 2000 --ckpt-every 200 --seed 0 --out runs/cpu_dense

# 2. Evaluation on the simulated test split (100 frames), the inference-time no-correction ablation, real frames.
$BIN/fsd eval --checkpoint runs/cpu_full/model.pt --data sim:test --frames 100 --json docs/metrics/fsd_sim_test.json
$BIN/fsd eval --checkpoint runs/cpu_full/model.pt --variant nogc --data sim:test --frames 100 \
  --json docs/metrics/fsd_nogc_sim_test.json
$BIN/fsd eval --checkpoint runs/cpu_dense/model.pt --data sim:test --frames 100 --json docs/metrics/dense_sim_test.json
$BIN/fsd eval --checkpoint runs/cpu_full/model.pt --data kitti:../shared/data/real/kitti --json docs/metrics/fsd_kitti.json
$BIN/fsd eval --checkpoint runs/cpu_full/model.pt --data av2:../shared/data/real/av2/sensor/val \
  --json docs/metrics/fsd_av2.json

# 3. Latency (whole model and per stage), trained weights and worst case at the caps, and the paper preset.
$BIN/fsd bench latency --checkpoint runs/cpu_full/model.pt --runs 10 --json docs/metrics/latency_cpu.json
$BIN/fsd bench latency --checkpoint runs/cpu_full/model.pt --saturate --runs 5 --json docs/metrics/latency_cpu_caps.json
$BIN/fsd bench latency --preset paper --saturate --runs 3 --json docs/metrics/latency_paper_caps.json

# 4. Range scaling, FSD (trained weights) vs the dense counterpart (cost only), one process.
$BIN/fsd bench range --fsd runs/cpu_full/model.pt --json docs/metrics/range.json --png docs/range_scaling.png
