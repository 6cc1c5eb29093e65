#!/usr/bin/env bash
# Trains the ablation rows of docs/RESULTS.md (the paper's Table 1 on NGSIM) with one recipe, then evaluates
# each checkpoint on the val split. Usage: tools/train_ablation.sh [variant ...] (default: all five).
# Outputs: runs/ablation/VARIANT/{model.pt,last.pt,train.log,eval.json,eval.md}
set -euo pipefail
DATA=${DATA:-commonroad:../shared/data/commonroad-ngsim}
EDGE_PRED=${EDGE_PRED:-.venv/bin/edge-pred}
THREADS=${THREADS:-1}
VARIANTS=("$@")
[ ${#VARIANTS[@]} -eq 0 ] && VARIANTS=(full-speed full lstm-posvel lane lstm-vel)
for variant in "${VARIANTS[@]}"; do
  out=runs/ablation/$variant
  mkdir -p "$out"
  "$EDGE_PRED" train --data "$DATA" --variant "$variant" --hidden 64 --epochs 20 --low-lr-epochs 4 \
    --batch-size 1024 --lr 1e-2 --stride 2 --seed 0 --threads "$THREADS" --out "$out" 2> "$out/train.log"
  "$EDGE_PRED" eval --data "$DATA" --split val --predictor "checkpoint:$out/model.pt" --json "$out/eval.json" \
    > "$out/eval.md" 2>> "$out/train.log"
done
