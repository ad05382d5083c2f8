#!/usr/bin/env bash
# Paper Table 5 ablation (FSD_plain / FSD_agg / FSD_nogc / FSD) on simulated data, every model with the same
# budget (STEPS x 2 frames, seed 0, 1 torch thread), evaluated on the same test frames; prints the accuracy table.
# Run from the repository root after `make venv`. TRAIN=0 skips training (reuses the run directories).
#
# Two protocols:
# - STAGE1=<checkpoint> (the one documented in docs/BENCHMARKS.md: STEPS=2000 and the weights of commit a6e7127):
#   every variant takes the same stage 1 from that checkpoint, frozen (voxel encoder and backbone; for the
#   grouping variants also the segmentation and vote head), and trains its own recognition stage from a fresh
#   start: plain its voxel box head, agg its pooling layer and box head, nogc SIR and the box head, full SIR,
#   the box head and group correction. The inference settings are the checkpoint's. 200 test frames.
# - unset: every variant, and the dense counterpart, trained from scratch; the grouping variants' inference
#   settings chosen on 30 validation frames (benchmarks/tune_inference.py). 100 test frames.
set -euo pipefail
BIN=.venv/bin
STEPS=${STEPS:-800}
TRAIN=${TRAIN:-1}
STAGE1=${STAGE1:-}
mkdir -p runs docs/metrics
export OMP_NUM_THREADS=1
if [ -n "$STAGE1" ]; then
  variants=(plain agg nogc full)
  prefix=abl2
  frames=200
else
  variants=(plain agg nogc full dense)
  prefix=abl
  frames=100
fi
for v in "${variants[@]}"; do
  out="runs/${prefix}_$v"
  if [ "$TRAIN" = 1 ]; then
    extra=()
    if [ -n "$STAGE1" ]; then
      case $v in
        plain) extra=(--init-modules vfe,encoder --train-only voxel_head) ;;
        agg) extra=(--init-modules vfe,encoder,seg_head --train-only agg,box_head) ;;
        nogc) extra=(--init-modules vfe,encoder,seg_head --train-only sir,box_head) ;;
        full) extra=(--init-modules vfe,encoder,seg_head --train-only sir,box_head,correction) ;;
      esac
      extra+=(--init "$STAGE1")
    else
      extra=(--preset cpu --num-frames 2000)
      [ "$v" = dense ] && extra+=(--dense-range 51.2)
    fi
    $BIN/fsd train --variant "$v" "${extra[@]}" --data sim --steps "$STEPS" --batch-size 2 --ckpt-every 200 \
      --seed 0 --threads 1 --out "$out"
  fi
  ckpt="$out/model.pt"
  if [ -z "$STAGE1" ] && { [ "$v" = agg ] || [ "$v" = nogc ] || [ "$v" = full ]; }; then
    $BIN/python benchmarks/tune_inference.py --checkpoint "$ckpt" --frames 30 --write "$out/tuned.pt" \
      --json "docs/metrics/${prefix}_${v}_tuning.json"
    ckpt="$out/tuned.pt"
  fi
  $BIN/fsd eval --checkpoint "$ckpt" --data sim:test --frames "$frames" --json "docs/metrics/${prefix}_${v}_sim_test.json"
done
tables=(FSD_plain="docs/metrics/${prefix}_plain_sim_test.json" FSD_agg="docs/metrics/${prefix}_agg_sim_test.json"
  FSD_nogc="docs/metrics/${prefix}_nogc_sim_test.json" FSD="docs/metrics/${prefix}_full_sim_test.json")
[ -z "$STAGE1" ] && tables+=(dense="docs/metrics/${prefix}_dense_sim_test.json")
$BIN/python benchmarks/accuracy_table.py "${tables[@]}"
