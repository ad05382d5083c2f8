#!/usr/bin/env bash
# Reproduces the numbers in docs/TRAINING.md and docs/BENCHMARKS.md on the 2-core CPU box: about five hours
# of training for the shipped model and about an hour for the ablation (one torch thread each),
# then a few minutes of tuning, evaluation and benchmarks. Run from the repository root after `make venv`.
set -euo pipefail
BIN=.venv/bin
STEPS=${STEPS:-5000}
mkdir -p runs docs/metrics

# 1. The shipped model: FSD `cpu` preset (softmax segmentation, metric votes, full heading, NMS'd training
#    proposals; docs/TRAINING.md) on simulated data, seed 0, one torch thread.
OMP_NUM_THREADS=1 $BIN/fsd train --preset cpu --data sim --steps "$STEPS" --batch-size 2 --num-frames 2000 \
  --ckpt-every 200 --seed 0 --threads 1 --out runs/cpu_v4

# 1b. The stage-2 reversed-heading head on the frozen detector (docs/TRAINING.md: the shipped head took the same
#     number of head steps, started on an earlier checkpoint of this run and grafted; this is the plain route).
OMP_NUM_THREADS=2 $BIN/fsd train --init runs/cpu_v4/model.pt --stage2-direction --train-only correction.flip \
  --steps 2500 --lr 2e-3 --ckpt-every 500 --seed 3 --threads 2 --out runs/cpu_v4_flip

# 1b'. The shipped detector: a fine-tune of the checkpoint shipped until 2026-12-15 (1 + 1b, grafted, with its
#      validation-tuned inference settings; commit a5d23a5) with the encoder's flat groups cut per 8 x 8 windows,
#      every weight trained jointly, the heading head included (docs/TRAINING.md).
git show a5d23a5:fsd/weights/cpu.pt > runs/cpu_v4_shipped.pt
OMP_NUM_THREADS=1 $BIN/fsd train --init runs/cpu_v4_shipped.pt --flat-block 8 --steps 4500 --lr 1e-3 --seed 7 \
  --threads 1 --out runs/cpu_v5_fb8

# 1c. The equal-budget dense counterpart (same steps and seed), committed as benchmarks/weights/dense_cpu.pt.
OMP_NUM_THREADS=2 $BIN/fsd train --preset cpu --variant dense --dense-range 51.2 --steps "$STEPS" --seed 0 \
  --threads 2 --out runs/dense_v4
cp runs/dense_v4/model.pt benchmarks/weights/dense_cpu.pt

# 2. Inference-time settings. The fine-tune keeps the thresholds, links and caps chosen on validation for the
#    checkpoint it started from; the shipped one adds the per-voxel foreground cap. The tuning run below (its
#    candidates in docs/metrics/fsd_tuning.json) prefers 0.6x thresholds, 1.5x longer links and the product score
#    (+0.9 mean AP on validation) but those double the false positives on the real frames (docs/TRAINING.md), so
#    its --write is not used.
$BIN/python benchmarks/tune_inference.py --checkpoint runs/cpu_v5_fb8/model.pt --frames 40 \
  --json docs/metrics/fsd_tuning.json
$BIN/python -c "import torch; c = torch.load('runs/cpu_v5_fb8/model.pt', weights_only=False); \
c['config']['grouping']['fg_cap'] = 'voxel'; torch.save(c, 'fsd/weights/cpu.pt')"
$BIN/python benchmarks/tune_flip_bias.py --checkpoint fsd/weights/cpu.pt --frames 40 --write fsd/weights/cpu.pt \
  --json docs/metrics/fsd_flip_bias.json
# 2b. Those were the weights of commit a6e7127 (the Table 5 ablation's stage 1, step 6). The shipped weights: a
#     class-weighted fine-tune of them (pedestrian and cyclist points 3x in the segmentation loss), keeping their
#     inference settings (docs/TRAINING.md).
cp fsd/weights/cpu.pt runs/stage1.pt
OMP_NUM_THREADS=1 $BIN/fsd train --init runs/stage1.pt --seg-class-weight 1,1,1,3,3 --steps 4000 --lr 5e-4 --seed 23 \
  --threads 1 --out runs/cpu_v10_pedw
$BIN/python -c "import torch; a = torch.load('runs/stage1.pt', weights_only=False); \
c = torch.load('runs/cpu_v10_pedw/model.pt', weights_only=False); c['inference_tuned'] = a['inference_tuned']; \
torch.save(c, 'fsd/weights/cpu.pt')"

# 2c. The shipped weights: a fine-tune of 2b's (the weights of commit edfe6d9) on simulated frames mixed with the
#     Argoverse 1 log's first two thirds (40% of the frames; real pedestrians pasted into real scans), attention
#     groups cut per window (flat_block 1), random x/y translation of std 3 m; the checkpoint and the reporting
#     threshold chosen on the log's last third (av1-val), never on the fixture frames (docs/TRAINING.md).
AV1=${FSD_REAL_DATA:?set FSD_REAL_DATA to the real-data folder (docs/ARCHITECTURE.md, "Real data")}/argoverse1
git show edfe6d9:fsd/weights/cpu.pt > runs/cpu_edfe6d9.pt
OMP_NUM_THREADS=1 $BIN/fsd train --init runs/cpu_edfe6d9.pt --flat-block 1 --data "sim+av1-train:$AV1" --real-share 0.4 \
  --trans-xy 3 --seg-class-weight 1,1,1,3,3 --steps 3000 --lr 5e-4 --seed 31 --threads 1 --ckpt-every 250 \
  --keep-checkpoints --out runs/cpu_v13_real_win
$BIN/python benchmarks/choose_checkpoint.py --run runs/cpu_v13_real_win --data "av1-val:$AV1"
CHOSEN=$($BIN/python benchmarks/choose_checkpoint.py --run runs/cpu_v13_real_win --data "av1-val:$AV1" --print-path)
REPORT=${REPORT:-0.5}  # the reporting threshold read off tune_real's table: at most 3 false positives per frame
$BIN/python benchmarks/tune_real.py --checkpoint "$CHOSEN" --report 0.3,0.4,0.5,0.6 --json docs/metrics/tune_real.json
$BIN/python benchmarks/tune_real.py --checkpoint "$CHOSEN" --write fsd/weights/cpu.pt --pick shipped --report-thresh "$REPORT"

# 2d. Evaluated, not shipped (docs/TRAINING.md): the simulator at the sensors' native resolution (SimConfig.native:
#     no ray cap, rays to 120 m, objects to 80 m, street clutter, the twin VLP-32C style) mixed with the AV1 training
#     sweeps (30%), fine-tuned from 2c's weights and chosen on av1-val; its best checkpoint (step 2500) stayed below
#     the shipped weights' av1-val objective, so nothing is written to fsd/weights.
cp fsd/weights/cpu.pt runs/cpu_v13.pt
OMP_NUM_THREADS=1 $BIN/fsd train --init runs/cpu_v13.pt --sim native --data "sim+av1-train:$AV1" --real-share 0.3 \
  --trans-xy 3 --steps 3000 --lr 3e-4 --seed 41 --threads 1 --ckpt-every 250 --keep-checkpoints --out runs/cpu_v14_native
$BIN/python benchmarks/choose_checkpoint.py --run runs/cpu_v14_native --data "av1-val:$AV1"
$BIN/python benchmarks/real_frames.py --checkpoint runs/cpu_v14_native/step_002500.pt --score 0.5
$BIN/fsd eval --checkpoint runs/cpu_v14_native/step_002500.pt --precision fp32 --data sim:test --frames 200
# 2e. The dense counterpart on 2c's real mix (`--init` keeps its grid and range; docs/TRAINING.md).
OMP_NUM_THREADS=1 $BIN/fsd train --init benchmarks/weights/dense_cpu.pt --data "sim+av1-train:$AV1" --real-share 0.4 \
  --trans-xy 3 --steps 3000 --lr 5e-4 --seed 31 --threads 1 --ckpt-every 250 --keep-checkpoints --out runs/dense_v13_real
$BIN/python benchmarks/choose_checkpoint.py --run runs/dense_v13_real --data "av1-val:$AV1"

# 3. Evaluation on the simulated test split (200 frames), the inference-time no-correction ablation, real frames.
$BIN/fsd eval --checkpoint fsd/weights/cpu.pt --precision fp32 --data sim:test --frames 200 \
  --json docs/metrics/fsd_sim_test.json
$BIN/fsd eval --checkpoint runs/cpu_edfe6d9.pt --precision fp32 --data sim:test --frames 200 \
  --json docs/metrics/fsd_sim_test_edfe6d9_fp32.json
$BIN/fsd eval --checkpoint fsd/weights/cpu.pt --precision fp32 --data sim:test --frames 8 \
  --json docs/metrics/fsd_sim_test_smoke.json
$BIN/fsd eval --checkpoint fsd/weights/cpu.pt --variant nogc --data sim:test --frames 200 \
  --json docs/metrics/fsd_nogc_sim_test.json
$BIN/fsd eval --checkpoint benchmarks/weights/dense_cpu.pt --data sim:test --frames 200 --json docs/metrics/dense_sim_test.json
$BIN/python benchmarks/real_frames.py --checkpoint fsd/weights/cpu.pt,benchmarks/weights/dense_cpu.pt \
  --json docs/metrics/real_frames.json
$BIN/python benchmarks/sim_vs_real.py --checkpoint fsd/weights/cpu.pt --json docs/metrics/sim_vs_real.json
$BIN/python benchmarks/isa_spread.py --frames 40 --json docs/metrics/isa_spread_fp32.json
$BIN/python benchmarks/isa_spread.py --frames 40 --precision bf16 --settings native,avx2 --threads 2 \
  --json docs/metrics/isa_spread_bf16.json
$BIN/python benchmarks/stability.py
$BIN/python benchmarks/diagnose_stages.py --checkpoint fsd/weights/cpu.pt --frames 20

# 4. Latency (whole model and per stage), trained weights and worst case at the caps, and the paper preset.
$BIN/fsd bench latency --checkpoint fsd/weights/cpu.pt --runs 10 --json docs/metrics/latency_cpu.json
$BIN/fsd bench latency --checkpoint fsd/weights/cpu.pt --saturate --runs 5 --json docs/metrics/latency_cpu_caps.json
$BIN/fsd bench latency --preset paper --saturate --runs 3 --json docs/metrics/latency_paper_caps.json

$BIN/fsd bench latency --checkpoint fsd/weights/cpu.pt --precision fp32 --runs 10 --json docs/metrics/latency_cpu_fp32.json
OMP_NUM_THREADS=1 $BIN/python benchmarks/compile_stages.py --threads 1 --stages correction,sir,encoder \
  --json docs/metrics/compile_stages.json
bash benchmarks/paired_latency.sh 9a5db00 3 2 runs/paired_9a5db00
$BIN/python benchmarks/bench_batch.py --threads 2 --rounds 7 --json docs/metrics/batch_cpu.json

# 5. Range scaling, FSD (trained weights) vs the dense counterpart (cost only), one process.
$BIN/fsd bench range --fsd fsd/weights/cpu.pt --json docs/metrics/range.json --png docs/range_scaling.png

# 6. Paper Table 5 ablation, every variant's recognition stage trained 2000 steps on the shared stage 1 of step 2b's
#    starting weights (benchmarks/ablation.sh; STAGE1 unset: the older from-scratch protocol with the dense model).
STAGE1=runs/stage1.pt STEPS=2000 bash benchmarks/ablation.sh
