#!/bin/bash
# The pruning chain from the COCO-trained YOLOv3-tiny (issue 20; models/MODEL_CARD.md, "Work in progress"):
# data, the checked COCO weights cut to ten classes, sparsity training distilled from them, two slimming
# rounds distilled from them, export. Every training step also distils the teacher on unlabelled real photos
# (models/real_distill/manifest.json, none of them in the real-image evaluation set), which keeps what COCO
# taught the model about real images while the labelled renders teach it the synthetic city (RECIPE below).
# Seeded and resumable: run it again and every step continues where it stopped (last.pt every 25 steps). One
# thread at the lowest priority: the build machine's cores are shared.
#
#   nohup setsid bash models/coco_chain.sh >> .cache/runs/coco-chain.log 2>&1 < /dev/null &
#
# PY (default .venv/bin/python), DATA, COCO, REAL, DISTILL and RUNS (default .cache/...) may be set in the
# environment.
# Every epoch and stage also records the real-image set's mAP (also_map50 in metrics.jsonl and slimming.json).
set -euo pipefail
if [ -z "${COCO_CHAIN_ROOT:-}" ]; then
  # bash reads a script as it runs it: run a copy, so that this file may change while a chain is running
  copy=$(mktemp --suffix=-coco-chain.sh)
  cp "$0" "$copy"
  COCO_CHAIN_ROOT="$(cd "$(dirname "$0")/.." && pwd)" exec bash "$copy" "$@"
fi
cd "$COCO_CHAIN_ROOT"
export PYTHONPATH=$PWD OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
PY="nice -n 19 ${PY:-.venv/bin/python}"
DATA=${DATA:-.cache/model-data}
COCO=${COCO:-.cache/coco}
RUNS=${RUNS:-.cache/runs}
REAL=${REAL:-.cache/real-eval}
DISTILL=${DISTILL:-.cache/real-distill}
TEACHER=$COCO/yolov3-tiny-coco10.pt
# the recipe of short A/B runs from the teacher (models/MODEL_CARD.md, "Work in progress"): distillation (weight
# 10) on the labelled renders and on 8 unlabelled real photos per step, darknet layers 0-6 (1.1% of the
# parameters) frozen; the slimming fine-tunes at the sparsity stage's lr 1e-4, not models.slim's default 1e-3
RECIPE=(--distill "$TEACHER" --distill-weight 10 --distill-images "$DISTILL/data.yaml" --distill-batch 8 --freeze 7)
# the sparsity: lambda * sum |gamma| as a proximal shrink after each step (the scales by SGD at lr 0.1, each
# shrunk by 0.1 * 0.02 = 0.002 a step, 4.3 over the stage's 2,160 steps), not as a term of the AdamW loss, under
# which the scales did not move (mean |gamma| 2.504 -> 2.497 in 4 epochs). lambda 0.02 is about the lower
# quartile of the teacher's |dL/dgamma| (models/CHANGELOG.md, 2026-12-17): a scale whose gradient stays below it ends
# at zero. The *-prox folders keep the runs of the earlier, L1-in-the-loss chain apart (a resume refuses a mix).
SPARSITY=(--sparsity-l1 0.02 --sparsity-gamma-lr 0.1)
resume_if() { if [ -e "$1/last.pt" ]; then echo --resume; fi; }
echo "== $(date -u +%FT%TZ) coco chain (re)started"
# the data's builder moved from models/ to tools/; whichever this checkout has
if [ -f tools/training_data.py ]; then TRAINING_DATA=tools.training_data; else TRAINING_DATA=models.training_data; fi
$PY -m $TRAINING_DATA --out "$DATA" --heldout-seeds 4 --mix-seeds 4,4 \
  --mix bus=0.2,motorcycle=0.2,bicycle=0.2 --mix bicycle=0.25,motorcycle=0.25,truck=0.15 --no-progress
$PY -m models.coco_weights --out "$COCO"
$PY -m models.real_eval fetch --out "$REAL"
$PY -m models.real_eval fetch-distill --out "$DISTILL"
$PY -m models.train_detector --data "$DATA/data-mix2.yaml" --out "$RUNS/coco-sparse-prox" --weights "$TEACHER" \
  "${RECIPE[@]}" "${SPARSITY[@]}" --epochs 6 --batch 16 --imgsz 320 --canvas 640x480 --lr 1e-4 --seed 0 \
  --channels-last --threads 1 --checkpoint-steps 25 --also-eval "$REAL/data.yaml" --no-progress \
  $(resume_if "$RUNS/coco-sparse-prox")
$PY -m models.slim --data "$DATA/data-mix2.yaml" --test "$DATA/test.yaml" --base "$RUNS/coco-sparse-prox/last.pt" \
  --out "$RUNS/coco-slim-prox" --target-fraction 0.05 --rounds 2 --epochs 4 --imgsz 320 --canvas 640x480 \
  --lr 1e-4 "${SPARSITY[@]}" --channel-multiple 8 --min-fraction 0.15 --channels-last "${RECIPE[@]}" \
  --threads 1 --final-epochs 12 --checkpoint-steps 25 --also-eval "$REAL/data.yaml" --no-progress
$PY -m models.export --checkpoint "$RUNS/coco-slim-prox/round2/last.pt" \
  --out "$RUNS/coco-slim-prox/detector-coco.onnx" \
  --pad-channels 16 --version 2.0-coco-wip
echo "== $(date -u +%FT%TZ) coco chain done"
