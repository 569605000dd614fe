#!/bin/bash
# The real-camera detector, models/detector-real.onnx, from the COCO-trained YOLOv3-tiny (issue 20;
# models/MODEL_CARD.md): data, the checked COCO weights cut to ten classes, one epoch of proximal sparsity
# training, one slimming round to 15% of the parameters fine-tuned for 8 epochs, 5 epochs learnt from the COCO
# model alone on street renders, export, its operating threshold. Every training step distils the COCO model
# (models.distill, weight 10) on its renders and on 8 unlabelled real photos a step
# (models/real_distill/manifest.json, none of them in the real-image evaluation set), which keeps what COCO
# taught the model about real images.
# Seeded and resumable: run it again and every step continues where it stopped (last.pt every 25 steps).
# About 2 h on two quiet CPU cores (the measured times: models/CHANGELOG.md).
#
#   make detector-real      (or: nohup setsid bash models/coco_chain.sh >> .cache/runs/coco-chain.log 2>&1 < /dev/null &)
#
# PY (default .venv/bin/python), DATA, COCO, REAL, DISTILL, RUNS (default .cache/...), OUT (default
# models/detector-real.onnx) and THREADS (default 2) may be set in the environment.
# Every epoch and stage also records the real-image set's mAP (also_map50 in metrics.jsonl and slimming.json).
set -euo pipefail
if [ -z "${COCO_CHAIN_ROOT:-}" ]; then
  # bash reads a script as it runs it: run a copy, so that this file may change while a chain is running
  copy=$(mktemp --suffix=-coco-chain.sh)
  cp "$0" "$copy"
  COCO_CHAIN_ROOT="$(cd "$(dirname "$0")/.." && pwd)" exec bash "$copy" "$@"
fi
cd "$COCO_CHAIN_ROOT"
THREADS=${THREADS:-2}
export PYTHONPATH=$PWD OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS OPENBLAS_NUM_THREADS=$THREADS
PY="nice -n 10 ${PY:-.venv/bin/python}"
DATA=${DATA:-.cache/model-data}
COCO=${COCO:-.cache/coco}
RUNS=${RUNS:-.cache/runs}
REAL=${REAL:-.cache/real-eval}
DISTILL=${DISTILL:-.cache/real-distill}
STREET=${STREET:-.cache/street-distill}
PL=${PL:-.cache/real-distill-pl}
OUT=${OUT:-models/detector-real.onnx}
TEACHER=$COCO/yolov3-tiny-coco10.pt
# distillation (weight 10) on the labelled renders and on 8 unlabelled real photos per step
DISTILLATION=(--distill "$TEACHER" --distill-weight 10 --distill-images "$DISTILL/data.yaml" --distill-batch 8)
resume_if() { if [ -e "$1/last.pt" ]; then echo --resume; fi; }
echo "== $(date -u +%FT%TZ) coco chain (re)started"
$PY -m tools.training_data --out "$DATA" --heldout-seeds 4 --mix-seeds 4,4 \
  --mix bus=0.2,motorcycle=0.2,bicycle=0.2 --mix bicycle=0.25,motorcycle=0.25,truck=0.15 --no-progress
$PY -m models.coco_weights --out "$COCO"
$PY -m models.real_eval fetch --out "$REAL"
$PY -m models.real_eval fetch-distill --out "$DISTILL"
# the slimming base: the first (warm-up) epoch of a 6-epoch proximal sparsity run (the batch-norm scales by SGD
# at lr 0.1, shrunk by 0.1 * 0.02 after each step; darknet layers 0-6 frozen), which moves the scales
# (mean |gamma| 2.50 -> 1.98) and keeps the real-image mAP (0.939 -> 0.929)
$PY -m models.train_detector --data "$DATA/data-mix2.yaml" --out "$RUNS/coco-sparse-prox" --weights "$TEACHER" \
  "${DISTILLATION[@]}" --freeze 7 --sparsity-l1 0.02 --sparsity-gamma-lr 0.1 --epochs 6 --stop-after 1 \
  --batch 16 --imgsz 320 --canvas 640x480 --lr 1e-4 --seed 0 --channels-last --threads "$THREADS" \
  --checkpoint-steps 25 --also-eval "$REAL/data.yaml" --no-progress $(resume_if "$RUNS/coco-sparse-prox")
# the fine-tune's epochs: ten of data-mix2's forty training traces (1,438 frames, grid, highway and both mixed
# groups), so that an epoch (and its evaluation) comes every ~10 minutes
$PY - "$DATA" <<'PYTHON'
import sys, yaml
from pathlib import Path
data = Path(sys.argv[1])
keep = {"grid-s100", "grid-s104", "grid-s108", "highway-s101", "highway-s105", "highway-s109", "grid-mix-s116",
        "highway-mix-s118", "grid-mix2-s120", "highway-mix2-s122"}
config = yaml.safe_load((data / "data-mix2.yaml").read_text())
config["train"] = [t for t in config["train"] if t.split("/")[0] in keep]
assert len(config["train"]) == len(keep), config["train"]
(data / "data-mix2-tenth.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
PYTHON
# one round to 15% (one global |gamma| threshold, every layer at least 15% of its channels, widths multiples of
# 8), fine-tuned for 8 epochs at lr 1e-3 (a one-shot cut of these scales leaves real-image mAP 0.0; the fine-tune
# rebuilds it from the teacher); a 5% cut did not recover in 4 epochs (models/CHANGELOG.md)
$PY -m models.slim --data "$DATA/data-mix2-tenth.yaml" --test "$DATA/test.yaml" \
  --base "$RUNS/coco-sparse-prox/best.pt" --out "$RUNS/fast-slim15" --target-fraction 0.15 --rounds 1 --epochs 8 \
  --imgsz 320 --canvas 640x480 --lr 1e-3 --channel-multiple 8 --min-fraction 0.15 --channels-last \
  "${DISTILLATION[@]}" --threads "$THREADS" --checkpoint-steps 25 --also-eval "$REAL/data.yaml" --no-progress
# street renders to distil on: the look a COCO model recognises (--render-style street), six fresh traces (seeds
# 300-305, 4 vehicles x 8 s at 10 fps: 1,920 frames, about 6 min); their labels are not used
for spec in intersection:300 grid:301 highway:302 intersection:303 grid:304 highway:305; do
  name=${spec%%:*}-s${spec##*:}
  if [ ! -e "$STREET/yolo/$name/data.yaml" ]; then
    $PY -m tools.cli trace generate --scenario "${spec%%:*}" --seed "${spec##*:}" --vehicles 4 --seconds 8 --fps 10 \
      --render-style street --antialiasing msaa4 --depth-noise --out "$STREET/traces/$name" --force --no-progress
    $PY -m tools.cli trace export-yolo "$STREET/traces/$name" "$STREET/yolo/$name" --val-fraction 0 --force --no-progress
  fi
done
cat > "$STREET/data.yaml" <<YAML
path: $(realpath -m "$STREET")/yolo
train: [intersection-s300/images/train, grid-s301/images/train, highway-s302/images/train, grid-s304/images/train, highway-s305/images/train]
val: [intersection-s303/images/train]
nc: 10
names: [person, bicycle, car, motorcycle, bus, train, truck, traffic light, fire hydrant, stop sign]
YAML
# the teacher alone (--label-weight 0): 5 epochs of distillation on the street renders and the real photos from
# the 15% model; the renders' labels were what pulled it away from the teacher (real mAP@0.5 0.373 -> 0.631)
TEACHER_ONLY=(--label-weight 0 "${DISTILLATION[@]}" --imgsz 320 --canvas 640x480 --lr 1e-3 --channels-last \
  --threads "$THREADS" --checkpoint-steps 25 --also-eval "$REAL/data.yaml" --no-progress)
$PY -m models.train_detector --data "$STREET/data.yaml" --out "$RUNS/kd-street15" \
  --weights "$RUNS/fast-slim15/round1/last.pt" --epochs 5 --batch 16 --seed 0 "${TEACHER_ONLY[@]}" \
  $(resume_if "$RUNS/kd-street15")
$PY -m models.export --checkpoint "$RUNS/kd-street15/last.pt" --out "$OUT" --pad-channels 16 --version 2.1
# its operating point (config/vehicle.yaml's conf_threshold, 0.2): the lowest confidence at which 70% of its
# boxes on the distillation photos are boxes the COCO model finds there (at conf 0.25: 74 boxes); operating_point
# in kd-street15/operating-point.json. Then the real-image set at it.
mkdir -p "$PL/images"
cp -r "$DISTILL/images/train" "$PL/images/"
$PY -m models.real_eval pseudo-label --data "$DISTILL/data.yaml" --model "$COCO/yolov3-tiny-coco10.onnx" --conf 0.25 \
  --out "$PL/labels/train"
cat > "$PL/data.yaml" <<YAML
path: $(realpath -m "$PL")
train: images/train
val: images/train
nc: 10
names: [person, bicycle, car, motorcycle, bus, train, truck, traffic light, fire hydrant, stop sign]
YAML
$PY -m models.evaluate_detector --model "$OUT" --data "$PL/data.yaml" --min-precision 0.7 > "$RUNS/kd-street15/operating-point.json"
$PY -m models.evaluate_detector --model "$OUT" --data "$REAL/data.yaml" --recall-at 0.2 --min-precision 0.7 \
  > "$RUNS/kd-street15/real-eval.json"
echo "== $(date -u +%FT%TZ) coco chain done: $OUT"
