#!/usr/bin/env bash
# The shipped recipe from scratch (docs/TRAINING.md): simulated pre-training (stage 1), the real-mix fine-tune on
# the first two thirds of the Argoverse 1 log (stage 2), the checkpoint and the reporting threshold chosen on its
# last third (av1-val), then the evaluation tables and the benchmarks of docs/TRAINING.md and docs/BENCHMARKS.md.
# About seven hours of FSD training on the 2-core CPU box at one torch thread, the dense counterpart and the
# Table 5 ablation about two more, then an hour of evaluation and benchmarks. From the repository root, after
# `make venv`:
#
#   FSD_REAL_DATA=/path/to/real bash benchmarks/reproduce.sh [--dry-run]
#
# FSD_REAL_DATA: the real-data folder (docs/ARCHITECTURE.md, "Real data"); the recipe reads its argoverse1/ and
#   the evaluation every set in it.
# --dry-run (or DRY_RUN=1): print every command, run none.
# RUNS (default runs/reproduce): where the training runs go. STUDIES=1: also the side studies of docs/TRAINING.md
#   that were evaluated and not shipped. REPORT (default 0.5): stage 2's reporting threshold, read off tune_real's
#   table; PICK3 and REPORT3 (defaults "product zclamp" and 0.4): stage 3's inference settings and reporting score.
# It writes fsd/weights/cpu.pt, benchmarks/weights/dense_cpu.pt and docs/metrics/*.json.
set -euo pipefail
DRY_RUN=${DRY_RUN:-0}
for arg in "$@"; do
  case $arg in
    --dry-run) DRY_RUN=1 ;;
    *) echo "reproduce.sh: unknown argument $arg (only --dry-run)" >&2; exit 2 ;;
  esac
done
if [ -z "${FSD_REAL_DATA:-}" ]; then
  echo 'reproduce.sh: set FSD_REAL_DATA to the real-data folder (docs/ARCHITECTURE.md, "Real data")' >&2
  exit 2
fi
REAL=$FSD_REAL_DATA
AV1=$REAL/argoverse1
if [ "$DRY_RUN" != 1 ] && [ ! -d "$AV1" ]; then
  echo "reproduce.sh: no Argoverse 1 logs at $AV1 (FSD_REAL_DATA=$REAL)" >&2
  exit 2
fi
BIN=.venv/bin
RUNS=${RUNS:-runs/reproduce}
STUDIES=${STUDIES:-0}
REPORT=${REPORT:-0.5}
PICK3=${PICK3:-product zclamp}
REPORT3=${REPORT3:-0.4}
export OMP_NUM_THREADS=1

# show CMD...: print the command on one line, as a shell would read it back ("+ " first).
show() {
  local line='+' arg safe='^[A-Za-z0-9_./:,=+@%-]+$'
  for arg in "$@"; do
    if [[ $arg =~ $safe ]]; then line+=" $arg"; else line+=" '${arg//\'/\'\\\'\'}'"; fi
  done
  printf '%s\n' "$line"
}

# run CMD...: show the command, then run it unless this is a dry run.
run() {
  show "$@"
  if [ "$DRY_RUN" != 1 ]; then "$@"; fi
}

# pick VAR PLACEHOLDER CMD...: like run; VAR takes the command's output (PLACEHOLDER in a dry run).
pick() {
  local var=$1 placeholder=$2 out
  shift 2
  show "$@"
  if [ "$DRY_RUN" = 1 ]; then
    out=$placeholder
  else
    out=$("$@")
  fi
  printf -v "$var" '%s' "$out"
}

# choose_pair FSD_VAR DENSE_VAR FSD_STUDY DENSE_STUDY: a study run and its dense counterpart under the same recipe:
# both averaged over their last three kept checkpoints, FSD's table beside the shipped weights, and each one's
# av1-val choice (FSD's with at most 1.5 false positives per frame) into the variables.
choose_pair() {
  local study
  for study in "$3" "$4"; do
    run $BIN/python benchmarks/average_checkpoints.py --run "$RUNS/$study" --last 3 --out "$RUNS/$study/avg_last3.pt"
  done
  run $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/$3" --data "av1-val:$AV1" --every 500 \
    --extra "$RUNS/$3/avg_last3.pt,fsd/weights/cpu.pt" --max-fp 1.5
  pick "$1" "$RUNS/$3/step_CHOSEN.pt" \
    $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/$3" --data "av1-val:$AV1" --every 500 \
    --extra "$RUNS/$3/avg_last3.pt" --max-fp 1.5 --print-path
  pick "$2" "$RUNS/$4/step_CHOSEN.pt" \
    $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/$4" --data "av1-val:$AV1" \
    --every 500 --extra "$RUNS/$4/avg_last3.pt" --print-path
}

run mkdir -p "$RUNS" docs/metrics

# ---- Stage 1: simulated pre-training (docs/TRAINING.md, "The simulated recipe the fine-tune started from") ----
# 1.1 The detector: `cpu` preset (softmax segmentation, metric votes, full heading, NMS'd training proposals) on
#     the simulated training world, seed 0.
run $BIN/fsd train --preset cpu --data sim --steps 5000 --batch-size 2 --num-frames 2000 --ckpt-every 200 --seed 0 \
  --threads 1 --out "$RUNS/sim_detector"
# 1.2 The stage-2 reversed-heading head on the frozen detector. The shipped head took a longer path that today's
#     flags cannot express: trained on an earlier checkpoint of 1.1 and grafted onto the finished detector with a
#     one-off script since removed; this is the plain route, with the same number of head steps.
run env OMP_NUM_THREADS=2 $BIN/fsd train --init "$RUNS/sim_detector/model.pt" --stage2-direction \
  --train-only correction.flip --steps 2500 --lr 2e-3 --ckpt-every 500 --seed 3 --threads 2 --out "$RUNS/sim_heading"
# 1.3 Inference settings (foreground thresholds, links, caps, final score) chosen on 40 simulated validation frames
#     and written into the checkpoint; the fine-tunes below carry them over.
run $BIN/python benchmarks/tune_inference.py --checkpoint "$RUNS/sim_heading/model.pt" --frames 40 \
  --write "$RUNS/sim_tuned.pt" --json "$RUNS/sim_tuned.json"
# 1.4 Every weight fine-tuned jointly, the heading head included, with the encoder's flat attention groups cut per
#     block of 8 x 8 windows.
run $BIN/fsd train --init "$RUNS/sim_tuned.pt" --flat-block 8 --steps 4500 --lr 1e-3 --seed 7 --threads 1 \
  --out "$RUNS/sim_fb8"
#     A tuning run on these weights; its choice is not written (more false positives on real scans: docs/TRAINING.md).
run $BIN/python benchmarks/tune_inference.py --checkpoint "$RUNS/sim_fb8/model.pt" --frames 40 \
  --json docs/metrics/fsd_tuning.json
#     Not expressible with today's flags: the shipped weights also switched on the per-voxel foreground cap here
#     (GroupingConfig.fg_cap = "voxel", an edit of the checkpoint's config); this recipe keeps the preset's cap.
# 1.5 The per-class flip bias of the reversed-heading head, chosen on 40 simulated validation frames.
run $BIN/python benchmarks/tune_flip_bias.py --checkpoint "$RUNS/sim_fb8/model.pt" --frames 40 \
  --write "$RUNS/sim_flip_bias.pt" --json docs/metrics/fsd_flip_bias.json
# 1.6 Pedestrian and cyclist points weighted 3x in the segmentation loss: the end of stage 1.
run $BIN/fsd train --init "$RUNS/sim_flip_bias.pt" --seg-class-weight 1,1,1,3,3 --steps 4000 --lr 5e-4 --seed 23 \
  --threads 1 --out "$RUNS/sim_pedw"
PRETRAINED=$RUNS/sim_pedw/model.pt

# ---- Stage 2: the real-mix fine-tune (docs/TRAINING.md, "Real validation and the real-mix fine-tune") ----
# 2.1 Simulated frames mixed with av1-train (40% of the frames; real pedestrians pasted into real scans),
#     attention groups cut per window, random x/y translation of std 3 m; every 250 steps kept.
run $BIN/fsd train --init "$PRETRAINED" --flat-block 1 --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 \
  --seg-class-weight 1,1,1,3,3 --steps 3000 --lr 5e-4 --seed 31 --threads 1 --ckpt-every 250 --keep-checkpoints \
  --out "$RUNS/real_mix"
# 2.2 The checkpoint: the best mean of vehicle and pedestrian AP on av1-val (never the fixtures or the test split).
run $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/real_mix" --data "av1-val:$AV1"
pick CHOSEN "$RUNS/real_mix/step_CHOSEN.pt" \
  $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/real_mix" --data "av1-val:$AV1" --print-path
# 2.3 The grouping and the reporting threshold on av1-val: REPORT is the lowest score of the table whose false
#     positives per frame stay under half the budget of 3; the shipped file is written with it.
run $BIN/python benchmarks/tune_real.py --checkpoint "$CHOSEN" --data "av1-val:$AV1" --only "shipped,local k8" \
  --report 0.3,0.4,0.5,0.6 --json docs/metrics/tune_real_stage2.json
run $BIN/python benchmarks/tune_real.py --checkpoint "$CHOSEN" --data "av1-val:$AV1" --write fsd/weights/cpu.pt \
  --pick shipped --report-thresh "$REPORT"

# ---- Stage 3: the mixed-world fine-tune (docs/TRAINING.md, "The mixed-world fine-tune") ----
# 3.1 Capped and native-resolution simulated worlds (one of each per batch) mixed with av1-train (40%), from
#     stage 2's weights. The shipped run was stopped at step 2500 of its 3000-step schedule: --max-step.
run $BIN/fsd train --init fsd/weights/cpu.pt --sim mixed --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 \
  --steps 3000 --lr 3e-4 --seed 51 --threads 1 --ckpt-every 250 --keep-checkpoints --out "$RUNS/mixed"
# 3.2 The checkpoint: the kept ones and the mean of the last five, at most 1.5 false positives per frame on av1-val,
#     the best mean of vehicle and pedestrian AP. (The shipped choice also weighed a shift-consistency run's
#     checkpoints, which lost; docs/TRAINING.md.)
run $BIN/python benchmarks/average_checkpoints.py --run "$RUNS/mixed" --last 5 --max-step 2500 \
  --out "$RUNS/mixed/avg_last5.pt"
pick CHOSEN3 "$RUNS/mixed/step_CHOSEN.pt" \
  $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/mixed" --data "av1-val:$AV1" --max-step 2500 \
  --extra "$RUNS/mixed/avg_last5.pt" --max-fp 1.5 --print-path
# 3.3 The inference settings (PICK3, default "product zclamp") and the reporting score (REPORT3, default 0.4) on
#     av1-val, read off tune_real's table as in 2.3; the shipped file is written with them.
run $BIN/python benchmarks/tune_real.py --checkpoint "$CHOSEN3" --data "av1-val:$AV1" \
  --only "shipped,product,zclamp,product zclamp,product local k8" --report 0.4,0.3,0.5,0.6 \
  --json docs/metrics/tune_real.json
run $BIN/python benchmarks/tune_real.py --checkpoint "$CHOSEN3" --data "av1-val:$AV1" --write fsd/weights/cpu.pt \
  --pick "$PICK3" --report-thresh "$REPORT3"

# ---- The dense counterpart, the comparison in the tables below (same budget and seed as 1.1) ----
run env OMP_NUM_THREADS=2 $BIN/fsd train --preset cpu --variant dense --dense-range 51.2 --steps 5000 \
  --batch-size 2 --num-frames 2000 --seed 0 --threads 2 --out "$RUNS/dense"
run cp "$RUNS/dense/model.pt" benchmarks/weights/dense_cpu.pt
# The dense counterpart under stage 3's recipe from its own weights, chosen on av1-val among its checkpoints up to
# step 1750 (FSD's shipped step of that schedule), and both on every real set and the simulated test split.
run $BIN/fsd train --init benchmarks/weights/dense_cpu.pt --sim mixed --data "sim+av1-train:$AV1" --real-share 0.4 \
  --trans-xy 3 --steps 3000 --lr 3e-4 --seed 51 --threads 1 --ckpt-every 250 --keep-checkpoints \
  --out "$RUNS/dense_mixed"
pick DENSE_MIXED "$RUNS/dense_mixed/step_CHOSEN.pt" \
  $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/dense_mixed" --data "av1-val:$AV1" --max-step 1750 \
  --print-path
run cp "$DENSE_MIXED" benchmarks/weights/dense_cpu_mixed.pt

# ---- Evaluation (docs/TRAINING.md) ----
# The simulated test split (200 frames, fp32), stage 1 beside it (the file of the weights of edfe6d9, the shipped
# history's stage 1), the 8-frame smoke file tests/test_shipped_metrics.py pins, the inference-time no-correction
# ablation and the dense counterpart.
run $BIN/fsd eval --checkpoint fsd/weights/cpu.pt --precision fp32 --data sim:test --frames 200 \
  --json docs/metrics/fsd_sim_test.json
run $BIN/fsd eval --checkpoint "$PRETRAINED" --precision fp32 --data sim:test --frames 200 \
  --json docs/metrics/fsd_sim_test_edfe6d9_fp32.json
run $BIN/fsd eval --checkpoint fsd/weights/cpu.pt --precision fp32 --data sim:test --frames 8 \
  --json docs/metrics/fsd_sim_test_smoke.json
run $BIN/fsd eval --checkpoint fsd/weights/cpu.pt --variant nogc --data sim:test --frames 200 \
  --json docs/metrics/fsd_nogc_sim_test.json
run $BIN/fsd eval --checkpoint benchmarks/weights/dense_cpu.pt --data sim:test --frames 200 \
  --json docs/metrics/dense_sim_test.json
run $BIN/fsd eval --checkpoint benchmarks/weights/dense_cpu_mixed.pt --data sim:test --frames 200 \
  --json docs/metrics/dense_mixed_sim_test.json
# Every real set, side by side; simulated against real statistics; steadiness under small input changes.
run $BIN/python benchmarks/real_frames.py --checkpoint "fsd/weights/cpu.pt,$PRETRAINED,benchmarks/weights/dense_cpu.pt" \
  --real-data "$REAL" --json docs/metrics/real_frames.json
run $BIN/python benchmarks/real_frames.py --checkpoint fsd/weights/cpu.pt,benchmarks/weights/dense_cpu_mixed.pt \
  --real-data "$REAL" --json docs/metrics/real_frames_dense_mixed_vs_fsd.json
run $BIN/python benchmarks/sim_vs_real.py --checkpoint fsd/weights/cpu.pt --real-data "$REAL" \
  --json docs/metrics/sim_vs_real.json
run $BIN/python benchmarks/stability.py --checkpoint fsd/weights/cpu.pt --rigid --threads 1 --real-data "$REAL"
run $BIN/python benchmarks/diagnose_stages.py --checkpoint fsd/weights/cpu.pt --frames 20
run $BIN/python benchmarks/real_misses.py --checkpoint fsd/weights/cpu.pt --data "av1-val:$AV1" --threads 1
# The same metrics across CPU kernels and thread counts (docs/BENCHMARKS.md).
run $BIN/python benchmarks/isa_spread.py --frames 40 --json docs/metrics/isa_spread_fp32.json
run $BIN/python benchmarks/isa_spread.py --frames 40 --precision bf16 --settings native,avx2 --threads 2 \
  --json docs/metrics/isa_spread_bf16.json

# ---- Benchmarks (docs/BENCHMARKS.md) ----
# Latency, whole model and per stage: the AV2 sweep of the real-data folder, the worst case at the caps, the paper
# preset; torch.compile per stage; this checkout's detector against that of commit edfe6d9, in alternating processes.
run $BIN/fsd bench latency --checkpoint fsd/weights/cpu.pt --runs 10 --json docs/metrics/latency_cpu.json
run $BIN/fsd bench latency --checkpoint fsd/weights/cpu.pt --saturate --runs 5 --json docs/metrics/latency_cpu_caps.json
run $BIN/fsd bench latency --preset paper --saturate --runs 3 --json docs/metrics/latency_paper_caps.json
run $BIN/fsd bench latency --checkpoint fsd/weights/cpu.pt --precision fp32 --runs 10 \
  --json docs/metrics/latency_cpu_fp32.json
run $BIN/python benchmarks/compile_stages.py --threads 1 --stages correction,sir,encoder \
  --json docs/metrics/compile_stages.json
run bash benchmarks/paired_latency.sh edfe6d9 3 2 "$RUNS/paired_edfe6d9"
# A batch of 4 clouds against 4 calls; FSD against the dense counterpart across ranges (cost only).
run $BIN/python benchmarks/bench_batch.py --threads 2 --rounds 7 --json docs/metrics/batch_cpu.json
run $BIN/fsd bench range --fsd fsd/weights/cpu.pt --json docs/metrics/range.json --png docs/range_scaling.png
# Paper Table 5: each variant's recognition stage trained 2000 steps on the shared stage 1 of 1.5's weights.
run env STAGE1="$RUNS/sim_flip_bias.pt" STEPS=2000 bash benchmarks/ablation.sh

# ---- Optional side studies (STUDIES=1; docs/TRAINING.md, "The native-resolution fine-tune"): evaluated, not shipped
if [ "$STUDIES" = 1 ]; then
  # S.1 The simulator at the sensors' native resolution mixed with av1-train (30%), from the shipped weights.
  run $BIN/fsd train --init fsd/weights/cpu.pt --sim native --data "sim+av1-train:$AV1" --real-share 0.3 --trans-xy 3 \
    --steps 3000 --lr 3e-4 --seed 41 --threads 1 --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_native"
  run $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/study_native" --data "av1-val:$AV1"
  pick NATIVE "$RUNS/study_native/step_CHOSEN.pt" \
    $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/study_native" --data "av1-val:$AV1" --print-path
  run $BIN/python benchmarks/real_frames.py --checkpoint "$NATIVE" --score 0.5 --real-data "$REAL"
  run $BIN/fsd eval --checkpoint "$NATIVE" --precision fp32 --data sim:test --frames 200
  # S.2 The dense counterpart on stage 2's real mix (`--init` keeps its grid and range), and both models on every
  #     real set at the same step of the same recipe.
  run $BIN/fsd train --init benchmarks/weights/dense_cpu.pt --data "sim+av1-train:$AV1" --real-share 0.4 \
    --trans-xy 3 --steps 3000 --lr 5e-4 --seed 31 --threads 1 --ckpt-every 250 --keep-checkpoints \
    --out "$RUNS/study_dense_real"
  run $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/study_dense_real" --data "av1-val:$AV1"
  run $BIN/python benchmarks/real_frames.py \
    --checkpoint "$RUNS/study_dense_real/step_002000.pt,$RUNS/real_mix/step_002000.pt" --real-data "$REAL" \
    --json docs/metrics/real_frames_dense_vs_fsd_step2000.json
  # S.3 Stage 2 alone on a larger sample (256 proposals, four jittered copies of each ground truth), from the shipped
  #     weights (docs/TRAINING.md, "The stage-2 fine-tune"); S.4 the whole model on the structure-detail world;
  #     S.5 S.3's recipe on S.4's step 2000. Candidates: every 500 steps, chosen on av1-val with at most 1.5 false
  #     positives per frame, then checked on the 4 cm row and the simulated test split.
  run $BIN/fsd train --init fsd/weights/cpu.pt --train-only correction --train-proposals 256 --gt-jitter-copies 4 \
    --sim mixed --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 3000 --lr 3e-4 --seed 61 --threads 1 \
    --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_stage2"
  run $BIN/fsd train --init fsd/weights/cpu.pt --sim mixed --structure-detail 1 --data "sim+av1-train:$AV1" \
    --real-share 0.4 --trans-xy 3 --steps 2500 --lr 3e-4 --seed 62 --threads 1 --ckpt-every 250 --keep-checkpoints \
    --out "$RUNS/study_detail"
  run $BIN/fsd train --init "$RUNS/study_detail/step_002000.pt" --train-only correction --train-proposals 256 \
    --gt-jitter-copies 4 --sim mixed --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 1000 --lr 3e-4 \
    --seed 63 --threads 1 --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_detail_stage2"
  for study in study_stage2 study_detail study_detail_stage2; do
    run $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/$study" --data "av1-val:$AV1" --every 500 --max-fp 1.5
  done
  pick DETAIL "$RUNS/study_detail/step_CHOSEN.pt" \
    $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/study_detail" --data "av1-val:$AV1" --every 500 \
    --max-fp 1.5 --print-path
  run $BIN/python benchmarks/tune_real.py --checkpoint "$DETAIL" --data "av1-val:$AV1" --only shipped --report 0.4
  run $BIN/fsd eval --checkpoint "$DETAIL" --precision fp32 --data sim:test --frames 200
  run $BIN/python benchmarks/sim_vs_real.py --presets training,training+detail,native,native+detail --sim-frames 20 \
    --sets av1-val,av2 --real-data "$REAL" --json docs/metrics/sim_vs_real_detail.json
  # S.6 The structure detail on the native half only, with S.3's stage-2 sample, and the dense counterpart under
  #     the same recipe from its stage-3 weights (docs/TRAINING.md, "The native-half structure-detail fine-tune");
  #     S.7 the same with the native half's twin lidar inverted and street trees along its sidewalks (evidence).
  run $BIN/fsd train --init fsd/weights/cpu.pt --sim mixed --structure-detail 0,1 --train-proposals 256 \
    --gt-jitter-copies 4 --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 2500 --lr 3e-4 --seed 65 \
    --threads 1 --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_native_detail"
  run $BIN/fsd train --init benchmarks/weights/dense_cpu_mixed.pt --sim mixed --structure-detail 0,1 \
    --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 2500 --lr 3e-4 --seed 65 --threads 1 \
    --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_dense_native_detail"
  run $BIN/fsd train --init fsd/weights/cpu.pt --sim mixed --structure-detail 0,1 --street-trees 0,1 \
    --twin-lidar inverted --train-proposals 256 --gt-jitter-copies 4 --data "sim+av1-train:$AV1" --real-share 0.4 \
    --trans-xy 3 --steps 2500 --lr 3e-4 --seed 65 --threads 1 --ckpt-every 250 --keep-checkpoints \
    --out "$RUNS/study_twin_trees"
  choose_pair NATIVE_DETAIL DENSE_DETAIL study_native_detail study_dense_native_detail
  for ck in "$NATIVE_DETAIL" fsd/weights/cpu.pt; do
    run $BIN/python benchmarks/tune_real.py --checkpoint "$ck" --data "av1-val:$AV1" \
      --only "shipped,local k8,local k8 rois300" --report 0.4
  done
  run $BIN/fsd eval --checkpoint "$NATIVE_DETAIL" --precision fp32 --data sim:test --frames 200
  run $BIN/fsd eval --checkpoint "$DENSE_DETAIL" --data sim:test --frames 200
  run $BIN/python benchmarks/real_frames.py --checkpoint "$NATIVE_DETAIL,$DENSE_DETAIL" --threads 1 --real-data "$REAL"
  run $BIN/python benchmarks/average_checkpoints.py --run "$RUNS/study_twin_trees" --last 3 \
    --out "$RUNS/study_twin_trees/avg_last3.pt"
  run $BIN/python benchmarks/choose_checkpoint.py --run "$RUNS/study_twin_trees" --data "av1-val:$AV1" --every 500 \
    --extra "$RUNS/study_twin_trees/avg_last3.pt" --max-fp 1.5
  run $BIN/python benchmarks/real_frames.py --checkpoint "$RUNS/study_twin_trees/step_002500.pt,$RUNS/study_native_detail/step_002500.pt" \
    --sets kitti,nuscenes,av2 --threads 1 --real-data "$REAL"
  run $BIN/fsd eval --checkpoint "$RUNS/study_twin_trees/step_002500.pt" --precision fp32 --data sim:test --frames 200
  run $BIN/python benchmarks/sim_vs_real.py --presets native+detail,native+detail+inverted,native+detail+inverted+trees,native+detail+inverted+trees+city \
    --sim-frames 20 --sensor vlp32x2 --sets av1-val,av2,kitti,nuscenes --real-data "$REAL" \
    --json docs/metrics/sim_vs_real_twin.json
  # S.8 Three worlds (plain capped, capped with the structure detail, native with it) and the dense counterpart
  #     under the same recipe (docs/TRAINING.md, "The three-world fine-tune"); the 4 cm row in eight directions;
  #     the pedestrian variety's statistics.
  run $BIN/fsd train --init fsd/weights/cpu.pt --sim training,training,native --structure-detail 0,1,1 \
    --train-proposals 256 --gt-jitter-copies 4 --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 2500 \
    --lr 3e-4 --seed 66 --threads 1 --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_three_worlds"
  run $BIN/fsd train --init benchmarks/weights/dense_cpu_mixed.pt --sim training,training,native \
    --structure-detail 0,1,1 --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 2500 --lr 3e-4 \
    --seed 66 --threads 1 --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_dense_three_worlds"
  choose_pair THREE DENSE_THREE study_three_worlds study_dense_three_worlds
  run $BIN/python benchmarks/tune_real.py --checkpoint "$THREE" --data "av1-val:$AV1" --only shipped --report 0.4
  run $BIN/fsd eval --checkpoint "$THREE" --precision fp32 --data sim:test --frames 200
  run $BIN/fsd eval --checkpoint "$DENSE_THREE" --data sim:test --frames 200
  run $BIN/python benchmarks/real_frames.py --checkpoint "$THREE,$DENSE_THREE" --threads 1 --real-data "$REAL"
  run $BIN/python benchmarks/shift_noise.py --checkpoint "fsd/weights/cpu.pt,$THREE,$RUNS/study_native_detail/step_002500.pt,$RUNS/study_native_detail/step_000500.pt,$RUNS/study_twin_trees/step_002500.pt" \
    --data "av1-val:$AV1" --threads 1
  run $BIN/python benchmarks/sim_vs_real.py --presets native+detail,native+detail+peds --sim-frames 20 --sensor vlp32x2 \
    --sets av1-val --real-data "$REAL" --json docs/metrics/sim_vs_real_peds.json
  # S.9 The three worlds with the native world's twin rig inverted, street trees and the pedestrian variety on both
  #     detail worlds, and the dense counterpart in the same worlds, judged by the noise-aware rule
  #     (docs/TRAINING.md, "The third session of 2026-12-25"); a paired bootstrap over the
  #     simulated test frames says how much of each class's difference is the draw of those frames.
  run $BIN/fsd train --init fsd/weights/cpu.pt --sim training,training,native --structure-detail 0,1,1 \
    --street-trees 0,0,1 --twin-lidar inverted --pedestrian-variety 0,1,1 --train-proposals 256 --gt-jitter-copies 4 \
    --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 2500 --lr 3e-4 --seed 67 --threads 1 \
    --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_three_worlds_peds"
  run $BIN/fsd train --init benchmarks/weights/dense_cpu_mixed.pt --sim training,training,native \
    --structure-detail 0,1,1 --street-trees 0,0,1 --twin-lidar inverted --pedestrian-variety 0,1,1 \
    --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 2500 --lr 3e-4 --seed 67 --threads 1 \
    --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_dense_three_worlds_peds"
  choose_pair PEDS DENSE_PEDS study_three_worlds_peds study_dense_three_worlds_peds
  run $BIN/python benchmarks/shift_noise.py --checkpoint "fsd/weights/cpu.pt,$PEDS" --data "av1-val:$AV1" --threads 1
  run $BIN/python benchmarks/tune_real.py --checkpoint "$PEDS" --data "av1-val:$AV1" --only shipped --report 0.4
  run $BIN/fsd eval --checkpoint "$PEDS" --precision fp32 --data sim:test --frames 200
  run $BIN/fsd eval --checkpoint "$DENSE_PEDS" --data sim:test --frames 200
  run $BIN/python benchmarks/real_frames.py --checkpoint "$PEDS,$DENSE_PEDS" --threads 1 --real-data "$REAL"
  run $BIN/python benchmarks/sim_bootstrap.py --checkpoint "fsd/weights/cpu.pt,$THREE,$PEDS" --frames 200 \
    --threads 1 --json docs/metrics/sim_bootstrap.json
  # S.10 S.9's world plus the vehicle variety (medium trucks, vans, queues and parked rows) on both detail worlds,
  #     from the weights shipped at d659625, and its dense counterpart; judged like S.9, bound (3) paired.
  run $BIN/python benchmarks/sim_vs_real.py --presets native+detail,native+detail+vehicles --sim-frames 20 \
    --sensor vlp32x2 --sets av1-val --real-data "$REAL" --json docs/metrics/sim_vs_real_vehicles.json
  run $BIN/fsd train --init fsd/weights/cpu.pt --sim training,training,native --structure-detail 0,1,1 \
    --street-trees 0,0,1 --twin-lidar inverted --pedestrian-variety 0,1,1 --vehicle-variety 0,1,1 --train-proposals 256 \
    --gt-jitter-copies 4 --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 2500 --lr 3e-4 --seed 68 \
    --threads 1 --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_vehicles"
  run $BIN/fsd train --init benchmarks/weights/dense_cpu_mixed.pt --sim training,training,native \
    --structure-detail 0,1,1 --street-trees 0,0,1 --twin-lidar inverted --pedestrian-variety 0,1,1 \
    --vehicle-variety 0,1,1 --data "sim+av1-train:$AV1" --real-share 0.4 --trans-xy 3 --steps 2500 --lr 3e-4 \
    --seed 68 --threads 1 --ckpt-every 250 --keep-checkpoints --out "$RUNS/study_dense_vehicles"
  choose_pair VEHICLES DENSE_VEHICLES study_vehicles study_dense_vehicles
  run $BIN/python benchmarks/shift_noise.py --checkpoint "fsd/weights/cpu.pt,$VEHICLES" --data "av1-val:$AV1" --threads 1
  run $BIN/python benchmarks/tune_real.py --checkpoint "$VEHICLES" --data "av1-val:$AV1" --only shipped --report 0.4
  run $BIN/python benchmarks/sim_bootstrap.py --checkpoint "fsd/weights/cpu.pt,$VEHICLES" --frames 200 --threads 1
  run $BIN/python benchmarks/real_misses.py --checkpoint "$VEHICLES" --data "av1-val:$AV1" --threads 1
  run $BIN/fsd eval --checkpoint "$DENSE_VEHICLES" --data sim:test --frames 200
  run $BIN/python benchmarks/real_frames.py --checkpoint "$VEHICLES,$DENSE_VEHICLES" --threads 1 --real-data "$REAL"
fi
