"""Benchmark: the detector's training loop on this CPU, the memory layouts and data-loader settings side by
side in one run (interleaved rounds, so machine noise falls on all alike).

Each measurement is the second of two real ``models.train_detector.train`` epochs (augmentation, loss,
the L1 penalty, AdamW; the second, so that an image cache is full) over the same images with the same
seed, on a subset of a YOLO dataset's training split (what ``models.training_data`` writes), at the
shipped recipe's sizes (320x320 windows of a 640x480 canvas, batch 16); the number is the trainer's own
``train_images_per_s`` (the loop, not its validation). The recipe the shipped detector was built with is
the first configuration; the ratio is its time over each.

    .venv/bin/python bench/bench_training.py --data .cache/model-data/data.yaml [--images 96 --rounds 2
        --widths W,W,... --json PATH]
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
from pathlib import Path

from models.dataset import label_path_for, load_data_yaml, split_images

CONFIGS = (  # (name, channels_last, data-loader workers, cache_images)
    ("contiguous, loader in the loop (the 1.2 recipe)", False, 0, False),
    ("channels_last", True, 0, False),
    ("channels_last, one loader process", True, 1, False),
    ("channels_last, images cached", True, 0, True),
)


def subset_yaml(data_yaml: Path, images: int, out: Path) -> Path:
    """A data.yaml over the first ``images`` training images (and a few for validation), by symlinks."""
    config = load_data_yaml(data_yaml)
    chosen = split_images(config, "train")[:images]
    if len(chosen) < images:
        raise SystemExit(f"{data_yaml}: the train split has {len(chosen)} images, fewer than --images {images}")
    for split, paths in (("train", chosen), ("val", chosen[:8])):
        for k, image in enumerate(paths):
            target = out / split / "images" / f"{k:05d}{image.suffix}"
            target.parent.mkdir(parents=True, exist_ok=True)
            target.symlink_to(image.resolve())
            label = label_path_for(target)
            label.parent.mkdir(parents=True, exist_ok=True)
            label.symlink_to(label_path_for(image).resolve())
    yaml_path = out / "data.yaml"
    yaml_path.write_text(json.dumps({"path": str(out), "train": "train/images", "val": "val/images",
                                     "names": list(config.names)}), encoding="utf-8")
    return yaml_path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, type=Path, help="a YOLO data.yaml (models.training_data)")
    parser.add_argument("--images", type=int, default=96, help="training images per measurement")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--widths", default=None, help="comma-separated widths (default: unpruned)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.images < 16 or args.rounds < 1:
        parser.error("--images must be at least 16 (one batch) and --rounds at least 1")
    if not args.data.is_file():
        parser.error(f"--data {args.data}: file does not exist")
    from models.train_detector import train

    logging.basicConfig(level=logging.WARNING)
    widths = [int(w) for w in args.widths.split(",")] if args.widths else None
    rates: dict[str, list[float]] = {name: [] for name, *_ in CONFIGS}
    with tempfile.TemporaryDirectory() as tmp:
        data = subset_yaml(args.data, args.images, Path(tmp) / "data")
        for r in range(args.rounds):
            for k, (name, channels_last, workers, cache) in enumerate(CONFIGS):
                run = Path(tmp) / f"run{r}-{k}"
                train(data, run, epochs=2, batch_size=16, input_size=320, canvas_size=(640, 480), seed=0,
                      sparsity_l1=5e-4, widths=widths, workers=workers, channels_last=channels_last,
                      cache_images=cache, progress=False)
                record = json.loads((run / "metrics.jsonl").read_text(encoding="utf-8").splitlines()[-1])
                rates[name].append(record["train_images_per_s"])
                print(f"round {r + 1} {name}: {record['train_images_per_s']:.1f} images/s", flush=True)
    best = {name: max(v) for name, v in rates.items()}
    recipe = CONFIGS[0][0]
    print(f"\n{'configuration':<50} {'images/s (best)':>16} {'time vs recipe':>15}")
    for name in rates:
        print(f"{name:<50} {best[name]:>16.1f} {best[recipe] / best[name]:>15.2f}")
    if args.json:
        args.json.write_text(json.dumps({"images": args.images, "widths": widths, "images_per_s": rates,
                                         "time_vs_recipe": {n: best[recipe] / best[n] for n in rates}}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
