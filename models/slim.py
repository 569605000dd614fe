"""Network slimming in rounds (paper, "Object Detection"): prune the sparsity-trained detector, fine-tune,
repeat, and report every step.

``python -m models.slim --data DATA.yaml --base BASE.pt --out DIR [--test TEST.yaml --target-fraction 0.05
--rounds 2 --epochs 4 --imgsz 320 --canvas 640x480 --sparsity-l1 5e-4 --export models/detector.onnx]``

``BASE.pt`` is a ``models.train_detector`` checkpoint trained with ``--sparsity-l1`` (the unpruned model).
Round ``r`` of ``R`` prunes to at most ``target_fraction ** (r / R)`` of the base's parameters: one global
threshold on the batch-norm scales ``|gamma|``, the largest that keeps the model within the budget
(``threshold_for_budget``), then channel surgery (``models.slimming.prune``), then fine-tuning with
``models.train_detector.train`` (with the sparsity penalty in every round but the last, so the next round
finds small scales again). ``--final-epochs N`` then continues the last round's fine-tune to ``N`` epochs in
all (``train_detector``'s resume: the cosine schedule restarts for the longer run, from where it stopped),
which the most heavily pruned model needs most; a continuation may be given another ``--data`` (the same
classes and val split with more training images: ``tools.training_data``'s ``data-mix.yaml``), and each
row of the report names the file its stage used. ``DIR/round<r>/`` holds that round's training run; a rerun
skips finished rounds and resumes an interrupted fine-tune.

Every stage (the base, each round after pruning and after fine-tuning) is measured on the same footing and
written to ``DIR/slimming.json``: parameters (and the fraction of the base's), FLOPs, mAP@0.5 and
mAP@0.5:0.95 (pycocotools, through ``models.evaluate_detector``) on ``DATA.yaml``'s val split (the one
fine-tuning selects epochs on) and, with ``--test``, on ``TEST.yaml``'s (held out from everything), and
onnxruntime CPU latency at batch 1 (``models.profile``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path
from typing import Any, Sequence

import torch

from models.dataset import load_data_yaml
from models.evaluate_detector import evaluate
from models.export import export_checkpoint, export_detector
from models.profile import profile
from models.slimming import abs_gammas, prune, prune_to_widths
from models.train_detector import (BEST, LAST, load_checkpoint, model_checkpoint, parse_size, repeat_threshold_arg,
                                   save_checkpoint, set_threads, train)
from models.yolo import YoloV3Tiny, count_parameters

log = logging.getLogger("models.slim")

REPORT = "slimming.json"
ROUND_DONE = "round.json"


def threshold_for_budget(model: YoloV3Tiny, max_parameters: int, min_channels: int = 4,
                         channel_multiple: int = 1, min_fraction: float = 0.0) -> float:
    """The largest ``|gamma|`` threshold whose pruned model has at most ``max_parameters`` parameters
    (binary search over the sorted scales; more pruning never adds parameters)."""
    ordered = torch.unique(torch.cat(list(abs_gammas(model).values())))  # sorted ascending

    def size(k: int) -> int:
        return count_parameters(prune(model, float(ordered[k]), min_channels, channel_multiple, min_fraction)[0])

    if size(0) <= max_parameters:
        return float(ordered[0])
    lo, hi = 0, len(ordered) - 1  # size(lo) > budget; find the first k with size(k) <= budget
    if size(hi) > max_parameters:
        raise ValueError(f"even keeping {min_channels} channels and {min_fraction:.0%} of each layer exceeds "
                         f"{max_parameters} parameters")
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if size(mid) <= max_parameters else (mid, hi)
    return float(ordered[hi])


def measure(stage: str, model: YoloV3Tiny, names: Sequence[str], infer_wh: tuple[int, int], data: Path,
            test: Path | None, base_parameters: int, data_hash: str, latency_runs: int,
            also_eval: Path | None = None) -> dict[str, Any]:
    model = model.eval()
    row: dict[str, Any] = {"stage": stage}
    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = export_detector(model, Path(tmp) / "model.onnx", names, infer_wh, version="slimming",
                                    training_data_hash=data_hash)
        row.update(profile(model, onnx_path, infer_wh, latency_runs))
    row["parameter_fraction"] = row["parameters"] / base_parameters
    val = evaluate(model, data, "val", infer_wh)
    row.update(val_map50=val["map50"], val_map50_95=val["map50_95"])
    if test is not None:
        held = evaluate(model, test, "val", infer_wh)
        row.update(test_map50=held["map50"], test_map50_95=held["map50_95"])
    if also_eval is not None:
        also = evaluate(model, also_eval, "val", infer_wh)
        row.update(also_map50=also["map50"], also_map50_95=also["map50_95"])
    row["widths"] = list(model.widths.values())
    log.info("%s: %s", stage, json.dumps({k: v for k, v in row.items() if k != "widths"}))
    return row


def slim(data: Path, base: Path, out: Path, *, test: Path | None = None, target_fraction: float = 0.05,
         rounds: int = 2, epochs: int = 4, batch: int = 16, imgsz=320, canvas=None, lr: float = 1e-3,
         sparsity_l1: float = 5e-4, seed: int = 0, min_channels: int = 4, channel_multiple: int = 1,
         min_fraction: float = 0.0, latency_runs: int = 30,
         final_epochs: int | None = None, progress: bool = True, channels_last: bool = False,
         cache_images: bool = False, repeat_threshold: float | None = None,
         distill_from: Path | None = None, distill_weight: float = 1.0,
         checkpoint_steps: int = 0, also_eval: Path | None = None, distill_images: Path | None = None,
         distill_batch: int = 8, freeze: int = 0, sparsity_gamma_lr: float | None = None,
         label_weight: float = 1.0, widths: Sequence[int] | None = None) -> dict[str, Any]:
    """``widths``: one round that cuts to these widths (``prune_to_widths``: each layer's largest |gamma|) in
    place of the budget's global threshold; ``target_fraction`` is then only reported."""
    if not 0.0 < target_fraction < 1.0 or rounds < 1 or epochs < 1:
        raise ValueError(f"need 0 < target_fraction < 1, rounds >= 1, epochs >= 1; got {target_fraction}, "
                         f"{rounds}, {epochs}")
    if widths is not None and rounds != 1:
        raise ValueError(f"widths are one round's cut; got rounds {rounds}")
    out.mkdir(parents=True, exist_ok=True)
    trainer_options = dict(canvas_size=canvas, progress=progress, channels_last=channels_last,
                           cache_images=cache_images, repeat_threshold=repeat_threshold,
                           distill_from=distill_from, distill_weight=distill_weight,
                           checkpoint_steps=checkpoint_steps, also_eval=also_eval, distill_images=distill_images,
                           distill_batch=distill_batch, freeze=freeze, label_weight=label_weight)  # every fine-tune alike
    base_model, base_ckpt = load_checkpoint(base)
    names = list(base_ckpt["names"])
    infer_wh = tuple(base_ckpt["input_size"])
    digest = base_ckpt["data_hash"]
    config = load_data_yaml(data)
    if list(config.names) != names:
        raise ValueError(f"{data}: classes {list(config.names)} differ from {base}'s {names}")
    base_parameters = count_parameters(base_model)
    report_path = out / REPORT
    report = json.loads(report_path.read_text()) if report_path.exists() else {"rows": []}
    report.update(base=str(base), data=str(data), test=None if test is None else str(test),
                  target_fraction=target_fraction, rounds=rounds, epochs_per_round=epochs, sparsity_l1=sparsity_l1,
                  sparsity_gamma_lr=sparsity_gamma_lr,
                  base_parameters=base_parameters, input_size=list(infer_wh))
    done = {row["stage"] for row in report["rows"]}

    def record(row: dict) -> None:
        report["rows"].append(row | {"data": str(data)})  # a continuation may train on more data (--data)
        report_path.write_text(json.dumps(report, indent=2), encoding="utf-8")

    if "unpruned" not in done:
        record(measure("unpruned", base_model, names, infer_wh, data, test, base_parameters, digest, latency_runs,
                       also_eval))
    current = base
    for r in range(1, rounds + 1):
        round_dir = out / f"round{r}"
        if (round_dir / ROUND_DONE).exists():
            current = round_dir / BEST
            continue
        budget = int(base_parameters * target_fraction ** (r / rounds))
        model, _ = load_checkpoint(current)
        pruned_path = round_dir / "pruned.pt"
        last_round = r == rounds
        if not pruned_path.exists():
            # width rules shape the shipped widths, the last round's; the earlier, larger budgets leave every
            # path wide, and rounding their widths would only spend budget on channels pruned later
            multiple, floor = (channel_multiple, min_fraction) if last_round else (1, 0.0)
            if widths is not None:
                threshold = None
                pruned, _ = prune_to_widths(model, widths)
            else:
                threshold = threshold_for_budget(model, budget, min_channels, multiple, floor)
                pruned, _ = prune(model, threshold, min_channels, multiple, floor)
            round_dir.mkdir(parents=True, exist_ok=True)
            save_checkpoint(pruned_path, model_checkpoint(pruned, names, infer_wh, digest, threshold=threshold))
            log.info("round %d: %s keeps %d of %d parameters (budget %d)", r,
                     f"widths {list(widths)}" if widths is not None else f"threshold {threshold:.4g}",
                     count_parameters(pruned), base_parameters, budget)
        pruned, pruned_ckpt = load_checkpoint(pruned_path)
        if f"round {r} pruned" not in done:
            record(measure(f"round {r} pruned", pruned, names, infer_wh, data, test, base_parameters, digest,
                           latency_runs, also_eval) | {"threshold": pruned_ckpt["threshold"]})
        train(data, round_dir, epochs, batch, imgsz, lr, seed, "auto", 0.0 if last_round else sparsity_l1,
              resume=(round_dir / LAST).exists(), init_weights=pruned_path,
              sparsity_gamma_lr=None if last_round else sparsity_gamma_lr, **trainer_options)
        tuned, _ = load_checkpoint(round_dir / BEST)
        record(measure(f"round {r} fine-tuned", tuned, names, infer_wh, data, test, base_parameters, digest,
                       latency_runs, also_eval))
        (round_dir / ROUND_DONE).write_text(json.dumps({"round": r, "budget": budget}), encoding="utf-8")
        current = round_dir / BEST
    if final_epochs is not None and final_epochs > epochs:
        # continue the last round's fine-tune (its cosine schedule restarted for the longer run) and report it
        round_dir = out / f"round{rounds}"
        stage = f"round {rounds} fine-tuned to {final_epochs} epochs"
        if stage not in done:
            train(data, round_dir, final_epochs, batch, imgsz, lr, seed, "auto", 0.0, resume=True,
                  init_weights=round_dir / "pruned.pt", **trainer_options)
            tuned, _ = load_checkpoint(round_dir / BEST)
            record(measure(stage, tuned, names, infer_wh, data, test, base_parameters, digest, latency_runs,
                           also_eval))
    report["final"] = str(current)
    report_path.write_text(json.dumps(report, indent=2), encoding="utf-8")
    return report


def format_table(report: dict[str, Any]) -> str:
    has_test = any("test_map50" in r for r in report["rows"])
    head = ["stage", "params", "fraction", "GFLOPs", "val mAP50", "val mAP50-95"]
    head += ["test mAP50", "test mAP50-95"] if has_test else []
    head += ["ms p50"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in report["rows"]:
        cells = [r["stage"], f"{r['parameters']:,}", f"{r['parameter_fraction']:.2%}", f"{r['gflops']:.2f}",
                 f"{r['val_map50']:.3f}", f"{r['val_map50_95']:.3f}"]
        cells += [f"{r.get('test_map50', float('nan')):.3f}", f"{r.get('test_map50_95', float('nan')):.3f}"] if has_test else []
        cells += [f"{r['latency_ms_p50']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.slim", description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, type=Path, help="data.yaml (fine-tuning and its val split)")
    parser.add_argument("--base", required=True, type=Path, help="sparsity-trained checkpoint (train_detector)")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--test", type=Path, default=None, help="a data.yaml whose val split is only reported")
    parser.add_argument("--target-fraction", type=float, default=0.05, help="parameters kept at the end")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--widths", default=None, metavar="W,W,..",
                        help="one round to these widths of the 11 batch-norm convs (each layer's largest |gamma|) "
                             "instead of --target-fraction's global threshold")
    parser.add_argument("--epochs", type=int, default=4, help="fine-tuning epochs per round")
    parser.add_argument("--final-epochs", type=int, default=None,
                        help="then continue the last round's fine-tune to this many epochs in all")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--imgsz", type=parse_size, default=320)
    parser.add_argument("--canvas", type=parse_size, default=None)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--sparsity-l1", type=float, default=5e-4)
    parser.add_argument("--sparsity-gamma-lr", type=float, default=None, metavar="LR",
                        help="proximal sparsity in the rounds before the last (models.train_detector's option)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-channels", type=int, default=4)
    parser.add_argument("--channel-multiple", type=int, default=1,
                        help="the last round's widths rounded up to a multiple of this (8: onnxruntime's CPU "
                             "blocks)")
    parser.add_argument("--min-fraction", type=float, default=0.0,
                        help="in the last round each layer keeps at least this fraction of its channels")
    parser.add_argument("--export", type=Path, default=None, help="write the final model as this ONNX file")
    parser.add_argument("--pad-channels", type=int, default=1,
                        help="export with widths padded by exact-zero channels to a multiple of this (the same "
                             "outputs, faster on the CPU: onnxruntime's convolution blocks are 16 channels "
                             "with AVX-512, 8 with AVX2)")
    parser.add_argument("--version", default="1.0", help="livemap.version of the exported file")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--channels-last", action="store_true", help="fine-tune in NHWC layout (faster on CPU)")
    parser.add_argument("--repeat-threshold", type=repeat_threshold_arg, default=None,
                        help="fine-tune with repeat-factor sampling (models.train_detector --repeat-threshold)")
    parser.add_argument("--cache-images", action="store_true", help="keep the training images in memory")
    parser.add_argument("--distill", type=Path, default=None, metavar="TEACHER.pt",
                        help="fine-tune with knowledge distillation from this checkpoint (models.distill)")
    parser.add_argument("--distill-weight", type=float, default=1.0, help="weight of the distillation loss")
    parser.add_argument("--distill-images", type=Path, default=None, metavar="DATA.yaml",
                        help="unlabelled images mixed into every fine-tuning step, distillation loss only "
                             "(train_detector --distill-images; needs --distill)")
    parser.add_argument("--distill-batch", type=int, default=8, metavar="N", help="unlabelled images per step")
    parser.add_argument("--label-weight", type=float, default=1.0, metavar="W",
                        help="weight of the label loss in every fine-tune (0 with --distill: the teacher only)")
    parser.add_argument("--freeze", type=int, default=0, metavar="N",
                        help="fine-tunes do not train darknet layers 0..N-1 (train_detector --freeze)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--also-eval", type=Path, default=None, metavar="DATA.yaml",
                        help="also measure this data.yaml's val split at every stage and epoch (the real images)")
    parser.add_argument("--checkpoint-steps", type=int, default=0, metavar="N",
                        help="fine-tunes also write last.pt every N steps within an epoch (train_detector)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not 0.0 <= args.min_fraction <= 1.0:
        parser.error(f"--min-fraction {args.min_fraction}: must be within 0..1")
    if args.channel_multiple < 1 or args.min_channels < 1:
        parser.error(f"--channel-multiple {args.channel_multiple} and --min-channels {args.min_channels} must be "
                     "at least 1")
    set_threads(parser, args.threads)
    widths = None
    if args.widths is not None:
        try:
            widths = [int(w) for w in args.widths.split(",")]
        except ValueError:
            parser.error(f"--widths {args.widths!r}: not comma-separated integers")
        if args.rounds != 1:
            parser.error(f"--widths cuts in one round; got --rounds {args.rounds}")
    if not args.distill_weight > 0:
        parser.error(f"--distill-weight {args.distill_weight} must be positive")
    if args.distill_images is not None and args.distill is None:
        parser.error("--distill-images needs --distill (unlabelled images are learnt from the teacher only)")
    if not args.label_weight >= 0 or (args.label_weight != 1.0 and args.distill is None):
        parser.error(f"--label-weight {args.label_weight} must be >= 0 and, other than 1, needs --distill")
    if args.sparsity_gamma_lr is not None and not (args.sparsity_gamma_lr > 0 and args.sparsity_l1 > 0):
        parser.error(f"--sparsity-gamma-lr {args.sparsity_gamma_lr} must be positive and needs --sparsity-l1 > 0 "
                     f"(got {args.sparsity_l1})")
    for flag, path in (("--data", args.data), ("--base", args.base), ("--test", args.test),
                       ("--distill", args.distill), ("--also-eval", args.also_eval),
                       ("--distill-images", args.distill_images)):
        if path is not None and not path.is_file():
            parser.error(f"{flag} {path}: file does not exist")
    report = slim(args.data, args.base, args.out, test=args.test, target_fraction=args.target_fraction,
                  rounds=args.rounds, epochs=args.epochs, batch=args.batch, imgsz=args.imgsz, canvas=args.canvas,
                  lr=args.lr, sparsity_l1=args.sparsity_l1, seed=args.seed, min_channels=args.min_channels,
                  channel_multiple=args.channel_multiple, min_fraction=args.min_fraction,
                  final_epochs=args.final_epochs, progress=not args.no_progress, channels_last=args.channels_last,
                  cache_images=args.cache_images, repeat_threshold=args.repeat_threshold,
                  distill_from=args.distill, distill_weight=args.distill_weight,
                  checkpoint_steps=args.checkpoint_steps, also_eval=args.also_eval,
                  distill_images=args.distill_images, distill_batch=args.distill_batch, freeze=args.freeze,
                  sparsity_gamma_lr=args.sparsity_gamma_lr, label_weight=args.label_weight, widths=widths)
    print(format_table(report))
    if args.export is not None:
        export_checkpoint(report["final"], args.export, version=args.version, pad_channels=args.pad_channels)
        print(f"wrote {args.export}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
