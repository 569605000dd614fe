"""Train ``models.yolo.YoloV3Tiny`` on a YOLO dataset (``livemap trace export-yolo``), with optional network
slimming's sparsity penalty (paper, "Object Detection": ``loss + lambda * sum |gamma|``), in the loss or, with
``--sparsity-gamma-lr``, as a proximal shrink of the batch-norm scales after each step (``train``'s
``sparsity_gamma_lr``: the L1 term barely moves them under AdamW).

``python -m models.train_detector --data DATA.yaml --out DIR [--epochs N --batch 16 --imgsz 416 --lr 1e-3
--seed K --sparsity-l1 X --sparsity-gamma-lr LR --canvas 640x480 --resume --weights W]`` (the shipped
detector's command is in ``models/MODEL_CARD.md``)

``DIR`` receives ``last.pt`` (after every epoch: model, optimizer, epoch; what ``--resume`` continues),
``best.pt`` (the epoch with the best val mAP@0.5) and ``metrics.jsonl`` (one line per epoch: loss terms,
val mAP@0.5 and mAP@0.5:0.95 from ``models.evaluate_detector``, learning rate, seconds). A run is seeded:
model init, batch order (per epoch) and augmentation (per epoch and image) follow from ``seed``, so a
resumed run continues as the uninterrupted one would.

Schedule: linear warmup over ``warmup_epochs`` then cosine decay to ``FINAL_LR_FRACTION`` of ``lr``, set
per step from the global step (nothing to restore on resume). Weight decay applies to conv weights only,
not to batch-norm scales (the L1 penalty's business) or biases.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, RandomSampler, WeightedRandomSampler
from tqdm import tqdm

from livemap.classes import CLASS_INDEX, COCO_IDS
from models.dataset import (Augment, DataConfig, YoloDataset, as_size_wh, collate, label_path_for, list_images,
                            check_repeat_threshold, load_data_yaml, repeat_factors)
from models.evaluate_detector import evaluate
from models.loss import YoloLoss
from models.yolo import HEAD_CONVS, MAX_STRIDE, YoloV3Tiny, resolve_widths

log = logging.getLogger("models.train_detector")

CHECKPOINT_FORMAT = "livemap-yolov3-tiny/1"
LAST, BEST, METRICS = "last.pt", "best.pt", "metrics.jsonl"
FINAL_LR_FRACTION = 0.01
GRAD_CLIP_NORM = 10.0
CALIBRATION_IMAGES = 256  # batch-norm statistics of a model imported from ONNX (models.onnx_import)
LOG_EVERY_STEPS = 50  # without progress bars, a log line this often within an epoch (a CPU epoch takes an hour)
OBJECTS_PER_IMAGE_PRIOR = 8  # objectness bias init: about this many objects per image and head (Ultralytics)


# ---------------------------------------------------------------------------------------------- data hash


def data_hash(data_yaml: Path | str | DataConfig) -> str:
    """SHA-256 (hex) over the class names, and per split (train, then val) each image's name relative to
    its split folder, sorted, with its label file's bytes: the same data gives the same hash wherever it
    lies, and any changed label, added or removed image changes it."""
    config = data_yaml if isinstance(data_yaml, DataConfig) else load_data_yaml(data_yaml)
    digest = hashlib.sha256(json.dumps(list(config.names)).encode())
    for split in ("train", "val"):
        for folder in config.splits[split]:
            for image in list_images(folder):
                label = label_path_for(image)
                digest.update(f"\0{split}\0{image.relative_to(folder).as_posix()}\0".encode())
                digest.update(label.read_bytes() if label.exists() else b"<no label file>")
    return digest.hexdigest()


# ---------------------------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, checkpoint: Mapping[str, Any]) -> None:
    """Write atomically (a reader or a crash never leaves half a checkpoint)."""
    partial = path.with_name(path.name + ".partial")
    torch.save(dict(checkpoint), partial)
    os.replace(partial, path)


def model_checkpoint(model: YoloV3Tiny, names: Sequence[str], input_size_wh: tuple[int, int], data_hash_hex: str,
                     **extra: Any) -> dict[str, Any]:
    """What rebuilds a (possibly pruned) model: its widths, classes, anchors and weights, and its data."""
    return {"format": CHECKPOINT_FORMAT, "num_classes": model.num_classes, "names": list(names),
            "widths": dict(model.widths), "anchors": [[list(p) for p in head] for head in model.anchors],
            "input_size": list(input_size_wh), "data_hash": data_hash_hex,
            "model": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, **extra}


def load_checkpoint(path: Path | str, map_location: str | torch.device = "cpu") -> tuple[YoloV3Tiny, dict[str, Any]]:
    """The model of a ``model_checkpoint`` file (eval mode) and the checkpoint dict."""
    path = Path(path)
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: checkpoint does not exist") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint (written by models.train_detector)")
    anchors = tuple(tuple((float(w), float(h)) for w, h in head) for head in checkpoint["anchors"])
    model = YoloV3Tiny(checkpoint["num_classes"], {int(k): v for k, v in checkpoint["widths"].items()}, anchors)
    model.load_state_dict(checkpoint["model"])
    return model.eval(), checkpoint


def initial_model(names: Sequence[str], widths: Mapping[int, int] | Sequence[int] | None,
                  init_weights: Path | str | None) -> YoloV3Tiny:
    """A fresh model, or one started from ``init_weights``: a checkpoint of this trainer, or a detector ONNX
    file ``models.export`` wrote (``models.onnx_import``; ``train`` then calibrates its batch norms), at its
    widths (a pruned model fine-tunes as it is) with its classes cut to ``names`` by name when they differ;
    or a darknet ``.weights`` file (``names`` classes, or COCO's 80 cut to ``names``, which must be LiveMap
    classes, with the anchors of darknet's COCO yolov3-tiny: ``models.coco_weights.coco_anchors``)."""
    if init_weights is None:
        return YoloV3Tiny(len(names), widths)
    path = Path(init_weights)
    from models.darknet import DarknetError, load_weights, slice_classes

    if path.suffix == ".weights":
        model = YoloV3Tiny(len(names), widths)
        try:
            load_weights(model, path)
            return model
        except DarknetError:
            unknown = [n for n in names if n not in CLASS_INDEX]
            if unknown:
                raise ValueError(f"{path}: does not fit a {len(names)}-class model, and the classes {unknown} "
                                 "are not COCO classes LiveMap knows, so COCO's 80 cannot be cut to them") from None
            from models.coco_weights import coco_anchors

            coco = YoloV3Tiny(80, widths, coco_anchors())  # the anchors COCO's weights were trained with
            load_weights(coco, path)
            return slice_classes(coco, [COCO_IDS[CLASS_INDEX[n]] for n in names])
    if path.suffix == ".onnx":
        from models.onnx_import import load_exported_detector

        model, meta = load_exported_detector(path)
        model_names = list(meta.classes)
    else:
        model, checkpoint = load_checkpoint(path)
        model_names = list(checkpoint["names"])
    if widths is not None and resolve_widths(widths) != model.widths:
        raise ValueError(f"{path}: its widths {list(model.widths.values())} differ from the widths asked for")
    if model_names != list(names):
        missing = [n for n in names if n not in model_names]
        if missing:
            raise ValueError(f"{path}: has classes {model_names}, not the dataset's {missing}")
        model = slice_classes(model, [model_names.index(n) for n in names])
    return model.train()


def init_head_biases(model: YoloV3Tiny, input_size_wh: tuple[int, int]) -> None:
    """Start objectness and class logits at their priors (few objects per image, one class each) rather
    than at 0.5, so the first steps are not spent pushing thousands of empty cells down."""
    w, h = input_size_wh
    with torch.no_grad():
        for layer, anchors, stride in zip(HEAD_CONVS, model.anchors, model.strides):
            p_obj = min(OBJECTS_PER_IMAGE_PRIOR / ((w / stride) * (h / stride) * len(anchors)), 0.5)
            p_cls = 1.0 / max(model.num_classes, 2)
            bias = model.layers[layer].conv.bias.view(len(anchors), 5 + model.num_classes)
            bias[:, 4] = math.log(p_obj / (1.0 - p_obj))
            bias[:, 5:] = math.log(p_cls / (1.0 - p_cls))


# ---------------------------------------------------------------------------------------------- schedule


def lr_at(step: int, total_steps: int, warmup_steps: int, base_lr: float,
          final_fraction: float = FINAL_LR_FRACTION) -> float:
    """Linear warmup to ``base_lr`` over ``warmup_steps``, then cosine decay to ``final_fraction * base_lr``."""
    if step < warmup_steps:
        return base_lr * (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return base_lr * (final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def make_optimizer(model: torch.nn.Module, name: str, lr: float, weight_decay: float,
                   exclude: Sequence[torch.Tensor] = ()) -> torch.optim.Optimizer:
    """The optimizer of every parameter but those in ``exclude`` (which another optimizer updates)."""
    skip = {id(p) for p in exclude}
    named = [(n, p) for n, p in model.named_parameters() if id(p) not in skip]
    decay = [p for n, p in named if n.endswith("conv.weight")]
    rest = [p for n, p in named if not n.endswith("conv.weight")]
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]
    if name == "adamw":
        return torch.optim.AdamW(groups, lr=lr, betas=(0.937, 0.999))
    if name == "sgd":
        return torch.optim.SGD(groups, lr=lr, momentum=0.937, nesterov=True)
    raise ValueError(f"optimizer must be 'adamw' or 'sgd', got {name!r}")


def resolve_device(device: str | torch.device) -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _bn_l1_penalty():
    try:
        from models.slimming import bn_l1_penalty
    except ImportError as exc:
        raise RuntimeError(f"sparsity_l1 > 0 needs models.slimming.bn_l1_penalty, which cannot be imported "
                           f"({exc}); train with sparsity_l1=0 or install the models package") from None
    return bn_l1_penalty


def _sparsity_tools():
    try:
        from models.slimming import bn_scales, soft_threshold_
    except ImportError as exc:
        raise RuntimeError(f"sparsity_gamma_lr needs models.slimming, which cannot be imported ({exc})") from None
    return bn_scales, soft_threshold_


def _epoch_seed(seed: int, epoch: int, stream: int = 0) -> int:
    """The seed of an epoch's draws; ``stream`` 1: the unlabelled distillation images' (their own draws, so
    adding them leaves the labelled batches as they were)."""
    key = (seed, epoch) if stream == 0 else (seed, epoch, stream)
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def freeze_layers(model: YoloV3Tiny, count: int) -> list[str]:
    """Stop training darknet layers ``0 .. count - 1`` (``model.layers``): no gradients for their weights
    and biases, and (``set_train_mode``) their batch norms keep their statistics. Returns the frozen
    parameters' names."""
    if not 0 <= count <= len(model.layers):
        raise ValueError(f"freeze must be in 0..{len(model.layers)} (the model's layers), got {count}")
    frozen = []
    for index in range(count):
        for name, param in model.layers[index].named_parameters():
            param.requires_grad_(False)
            frozen.append(f"layers.{index}.{name}")
    return frozen


def set_train_mode(model: YoloV3Tiny, frozen_layers: int) -> None:
    """Training mode, except the frozen layers, whose batch norms normalise with (and keep) their running
    statistics, so a frozen layer computes exactly what it did."""
    model.train()
    for index in range(frozen_layers):
        model.layers[index].eval()


def step_loss(model: YoloV3Tiny, criterion: YoloLoss, images: torch.Tensor, targets: torch.Tensor, *,
              teacher: YoloV3Tiny | None = None, distill_weight: float = 1.0,
              unlabelled: torch.Tensor | None = None, penalty=None, sparsity_l1: float = 0.0,
              label_weight: float = 1.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One step's loss and its logged terms: ``label_weight`` times the label loss on the labelled ``images``
    (0: they are learnt from the teacher only; the label loss is still logged); with a ``teacher``,
    ``distill_weight`` times the distillation loss on them and, on the ``unlabelled`` images (which have no
    labels and add no label loss), ``distill_weight`` times their own distillation loss (``kd_unlabelled``,
    per image as the other terms are); the L1 penalty times ``sparsity_l1``."""
    heads = model(images)
    label_loss, parts = criterion(heads, targets)
    loss = label_weight * label_loss
    if teacher is not None:
        from models.distill import distillation_loss

        with torch.no_grad():
            teacher_heads = teacher(images)
        kd, kd_parts = distillation_loss(heads, teacher_heads, model.anchors, model.num_classes)
        loss = loss + distill_weight * kd
        parts.update(kd_parts)
        if unlabelled is not None:
            with torch.no_grad():
                teacher_heads = teacher(unlabelled)
            kd_u, _ = distillation_loss(model(unlabelled), teacher_heads, model.anchors, model.num_classes)
            loss = loss + distill_weight * kd_u
            parts["kd_unlabelled"] = kd_u.detach()
    elif unlabelled is not None:
        raise ValueError("unlabelled images are for distillation: they need a teacher")
    elif label_weight != 1.0:
        raise ValueError("label_weight is for distillation: without a teacher the label loss is the loss")
    if penalty is not None:
        l1 = penalty(model)
        loss = loss + sparsity_l1 * l1
        parts["l1"] = l1.detach()
    return loss, parts


# ---------------------------------------------------------------------------------------------- training


def train(data_yaml: Path | str, out_dir: Path | str, epochs: int = 100, batch_size: int = 16,
          input_size: int | Sequence[int] = 416, lr: float = 1e-3, seed: int = 0, device: str = "auto",
          sparsity_l1: float = 0.0, resume: bool = False, init_weights: Path | str | None = None,
          widths: Mapping[int, int] | Sequence[int] | None = None, *, optimizer: str = "adamw",
          weight_decay: float = 5e-4, warmup_epochs: float = 1.0, augment: Augment | None = None,
          workers: int | None = None, progress: bool = True,
          canvas_size: int | Sequence[int] | None = None, channels_last: bool = False,
          cache_images: bool = False, repeat_threshold: float | None = None,
          distill_from: Path | str | None = None, distill_weight: float = 1.0,
          checkpoint_steps: int = 0, also_eval: Path | str | None = None,
          distill_images: Path | str | None = None, distill_batch: int = 8, freeze: int = 0,
          sparsity_gamma_lr: float | None = None, stop_after: int | None = None,
          label_weight: float = 1.0) -> dict[str, Any]:
    """Train (or, with ``resume``, continue ``out_dir/last.pt`` up to ``epochs`` in all); returns a summary.

    ``stop_after``: stop after this epoch of the ``epochs``-epoch schedule (its learning rates unchanged); a
    later resume continues the same schedule. The COCO chain takes its slimming base this way: the first epoch
    of a longer sparsity run (``models/coco_chain.sh``).

    ``init_weights``: see ``initial_model``. ``widths``: the model's channel widths
    (``models.yolo.resolve_widths``). On resume the model, widths included, comes from ``last.pt``.
    ``workers``: data-loader processes (default: 0 on CPU, where the model is the bottleneck; 4 on CUDA).
    ``canvas_size``: train on random ``input_size`` windows of images letterboxed to this larger size, and
    validate (and record as the model's input size) at the canvas: small objects keep the scale they
    have at inference while a step costs only the window (``models.dataset.random_crop``).
    ``channels_last``: train in NHWC memory layout, which oneDNN's CPU convolutions and max-pooling run
    faster (``bench/bench_training.py``); the same model, up to the order of float sums.
    ``cache_images``: keep the letterboxed training images in memory after the first epoch (decoding is
    most of the loading; ``models.dataset.YoloDataset``); needs ``workers`` 0, whose process keeps them.
    ``repeat_threshold``: draw each epoch's images with replacement, images of classes present in fewer than
    this fraction of the images more often (``models.dataset.repeat_factors``); None: a plain shuffle.
    ``distill_from``: a checkpoint of this trainer (same classes and anchors) whose head maps the model also
    learns, ``distill_weight`` times ``models.distill.distillation_loss``, on every training image: how a
    model pruned from the COCO-trained one keeps what COCO taught it while it learns the synthetic city.
    ``checkpoint_steps``: also write ``last.pt`` every this many steps within an epoch (0: at epoch ends only);
    a resume then continues from that step, the epoch's batches and augmentation as an uninterrupted run
    has them (the steps before it are drawn without loading their images), so an hour-long CPU epoch cut
    short by a build session's end loses minutes, not the epoch. Needs ``workers`` 0 to continue mid-epoch
    (loader processes would load the skipped images); with workers the epoch starts again.
    ``distill_images``: a data.yaml whose train split's images (unlabelled; any labels are ignored) are
    mixed into every step, ``distill_batch`` of them drawn with replacement (seeded per epoch, augmented as
    the training images are), with the distillation loss only (``step_loss``): real photos that keep the
    student near the COCO teacher on real images, not only on the renders. Needs ``distill_from``.
    ``freeze``: train only darknet layers from this index on (``freeze_layers``; 0: all).
    ``sparsity_gamma_lr``: the proximal sparsity stage (None: ``sparsity_l1`` times sum |gamma| in the loss,
    as the shipped 1.7 was trained). The prunable, unfrozen batch-norm scales leave the main optimizer for
    plain SGD at this constant lr on the loss without the penalty, and after every step each is shrunk by
    ``sparsity_gamma_lr * sparsity_l1`` towards zero (``models.slimming.soft_threshold_``; ISTA). Why: under
    AdamW the penalty in the loss moves each scale by about the learning rate whatever lambda is (Adam
    normalises the gradient): 4 epochs at lr 1e-4 from the COCO model moved mean |gamma| 2.504 -> 2.497, none
    below 0.05, and a 5% cut by |gamma| then removed channels with scales up to 4.7 (real mAP@0.5 0.94 ->
    0.10). Needs ``sparsity_l1`` > 0.
    ``also_eval``: another data.yaml whose val split is also measured after every epoch and recorded
    (``also_map50``, ``also_map50_95``), never used to choose an epoch: the real-image set
    (``models.real_eval``) while training on the synthetic city.
    """
    size_wh = as_size_wh(input_size)
    canvas_wh = None if canvas_size is None else as_size_wh(canvas_size)
    infer_wh = canvas_wh or size_wh  # what validation, the checkpoint and the export use
    if any(s % MAX_STRIDE or s <= 0 for s in (*size_wh, *infer_wh)):
        raise ValueError(f"input size {list(size_wh)} and canvas {list(infer_wh)} must be positive multiples "
                         f"of {MAX_STRIDE}")
    if checkpoint_steps < 0:
        raise ValueError(f"checkpoint_steps must be >= 0, got {checkpoint_steps}")
    if epochs < 1 or batch_size < 1 or not lr > 0 or sparsity_l1 < 0 or not distill_weight > 0:
        raise ValueError(f"need epochs >= 1, batch_size >= 1, lr > 0, sparsity_l1 >= 0, distill_weight > 0; got "
                         f"{epochs}, {batch_size}, {lr}, {sparsity_l1}, {distill_weight}")
    if not label_weight >= 0 or (label_weight != 1.0 and distill_from is None):
        raise ValueError(f"label_weight must be >= 0 and, other than 1, needs distill_from; got {label_weight}")
    if distill_images is not None and distill_from is None:
        raise ValueError("distill_images needs distill_from: unlabelled images are learnt from the teacher only")
    if distill_batch < 1:
        raise ValueError(f"distill_batch must be >= 1, got {distill_batch}")
    if sparsity_gamma_lr is not None and not (sparsity_gamma_lr > 0 and sparsity_l1 > 0):
        raise ValueError(f"sparsity_gamma_lr needs sparsity_gamma_lr > 0 and sparsity_l1 > 0; got "
                         f"{sparsity_gamma_lr}, {sparsity_l1}")
    proximal = sparsity_gamma_lr is not None
    penalty = _bn_l1_penalty() if sparsity_l1 > 0 and not proximal else None
    out = Path(out_dir)
    if not resume and (out / LAST).exists():
        raise FileExistsError(f"{out / LAST} exists: pass resume=True (--resume) to continue it, or choose "
                              "another output folder")
    dev = resolve_device(device)
    torch.manual_seed(seed)
    config = load_data_yaml(data_yaml)
    digest = data_hash(config)
    train_set = YoloDataset(config, "train", size_wh, augment or Augment(), seed, canvas_size=canvas_wh,
                            cache_images=cache_images)
    YoloDataset(config, "val", infer_wh)  # check the val labels now, not after the first epoch
    unlabelled_set = None
    if distill_images is not None:
        unlabelled_set = YoloDataset(load_data_yaml(distill_images), "train", size_wh, augment or Augment(), seed,
                                     canvas_size=canvas_wh, cache_images=cache_images)
        if not len(unlabelled_set):
            raise ValueError(f"{distill_images}: its train split has no images")
    sample_weights = None
    if repeat_threshold is not None:
        sample_weights = torch.as_tensor(repeat_factors(train_set.samples, config.num_classes, repeat_threshold))
        log.info("repeat-factor sampling (threshold %g): image weights %.2f..%.2f, mean %.2f", repeat_threshold,
                 sample_weights.min(), sample_weights.max(), sample_weights.mean())

    start_epoch, best_map50, best_epoch = 0, None, None
    resume_step, partial = 0, None  # a checkpoint written within an epoch: its step and the epoch's sums so far
    if resume:
        if not (out / LAST).exists():
            raise FileNotFoundError(f"{out / LAST}: nothing to resume")
        model, checkpoint = load_checkpoint(out / LAST)
        if checkpoint["data_hash"] != digest:
            log.warning("%s was trained on other data (hash %s..., now %s...)", out / LAST,
                        checkpoint["data_hash"][:12], digest[:12])
        if checkpoint.get("settings", {}).get("sparsity_gamma_lr") != sparsity_gamma_lr:
            raise ValueError(f"{out / LAST} was trained with sparsity_gamma_lr "
                             f"{checkpoint.get('settings', {}).get('sparsity_gamma_lr')}, not {sparsity_gamma_lr}: its "
                             "optimizer state does not fit; resume it as it was or choose another output folder")
        start_epoch, best_map50, best_epoch = checkpoint["epoch"], checkpoint["best_map50"], checkpoint["best_epoch"]
        resume_step, partial = checkpoint.get("step_in_epoch", 0), checkpoint.get("partial")
        _keep_metrics_up_to(out / METRICS, start_epoch)
    else:
        model = initial_model(config.names, widths, init_weights)
        if init_weights is None:
            init_head_biases(model, size_wh)
        elif Path(init_weights).suffix == ".onnx":
            _calibrate_imported(model, train_set, batch_size, seed)
        out.mkdir(parents=True, exist_ok=True)
        (out / METRICS).write_text("", encoding="utf-8")
    memory_format = torch.channels_last if channels_last else torch.contiguous_format
    model.to(dev, memory_format=memory_format).train()
    if freeze:
        log.info("layers 0..%d frozen (%d parameter tensors)", freeze - 1, len(freeze_layers(model, freeze)))
    scales: list[torch.Tensor] = []
    gamma_opt = None
    if proximal:
        bn_scales, soft_threshold_ = _sparsity_tools()
        scales = [p for p in bn_scales(model) if p.requires_grad]  # frozen layers keep theirs
        gamma_opt = torch.optim.SGD(scales, lr=sparsity_gamma_lr)
        shrink = sparsity_gamma_lr * sparsity_l1
    opt = make_optimizer(model, optimizer, lr, weight_decay, exclude=scales)
    if resume:
        opt.load_state_dict(checkpoint["optimizer"])
        if gamma_opt is not None and "gamma_optimizer" in checkpoint:
            gamma_opt.load_state_dict(checkpoint["gamma_optimizer"])

    def optimizer_states() -> dict[str, Any]:
        return {"optimizer": opt.state_dict(),
                **({"gamma_optimizer": gamma_opt.state_dict()} if gamma_opt is not None else {})}
    criterion = YoloLoss(model.anchors, model.strides, model.num_classes)
    teacher = None
    if distill_from is not None:
        from models.distill import check_teacher

        teacher, teacher_ckpt = load_checkpoint(distill_from)
        check_teacher(teacher, model, teacher_ckpt["names"], config.names, str(distill_from))
        teacher.to(dev, memory_format=memory_format).eval().requires_grad_(False)

    steps_per_epoch = math.ceil(len(train_set) / batch_size)
    total_steps = epochs * steps_per_epoch
    warmup_steps = min(max(1, round(warmup_epochs * steps_per_epoch)), max(1, total_steps // 2))
    workers = (4 if dev.type == "cuda" and not cache_images else 0) if workers is None else workers
    if cache_images and workers:
        raise ValueError(f"cache_images needs workers=0 (got {workers}): loader processes start anew each epoch "
                         "and would keep nothing")
    if resume_step and workers:
        log.warning("%s was written at step %d of epoch %d; with %d loader workers the epoch starts again",
                    out / LAST, resume_step, start_epoch + 1, workers)
        resume_step, partial = 0, None
    settings = {"epochs": epochs, "batch_size": batch_size, "input_size": list(size_wh), "lr": lr, "seed": seed,
                "canvas_size": None if canvas_wh is None else list(canvas_wh),
                "device": str(dev), "sparsity_l1": sparsity_l1, "optimizer": optimizer, "weight_decay": weight_decay,
                "warmup_epochs": warmup_epochs, "init_weights": None if init_weights is None else str(init_weights),
                "channels_last": channels_last, "cache_images": cache_images, "repeat_threshold": repeat_threshold,
                "distill_from": None if distill_from is None else str(distill_from),
                "distill_weight": distill_weight if distill_from is not None else None,
                "distill_images": None if distill_images is None else str(distill_images),
                "distill_batch": distill_batch if distill_images is not None else None, "freeze": freeze,
                "sparsity_gamma_lr": sparsity_gamma_lr, "label_weight": label_weight,
                "data": str(config.yaml_path)}
    log.info("training %d-class YOLOv3-tiny on %s (%d train images, %s), epochs %d..%d%s", model.num_classes,
             config.yaml_path, len(train_set), dev, start_epoch + 1, epochs,
             f", from step {resume_step + 1} of epoch {start_epoch + 1}" if resume_step else "")

    if stop_after is not None and not 1 <= stop_after <= epochs:
        raise ValueError(f"stop_after {stop_after} must be within 1..{epochs} (the schedule's epochs)")
    run_start = time.perf_counter()
    for epoch in range(start_epoch, epochs if stop_after is None else stop_after):
        epoch_start = time.perf_counter()
        train_set.set_epoch(epoch)
        set_train_mode(model, freeze)  # evaluation left it in eval mode
        order = torch.Generator().manual_seed(_epoch_seed(seed, epoch))
        # as many draws as images per epoch either way, so the schedule's steps do not change; the plain
        # shuffle stays the DataLoader's own, whose draws from ``order`` earlier models were trained with
        draw = (dict(shuffle=True) if sample_weights is None else
                dict(sampler=WeightedRandomSampler(sample_weights, len(train_set), replacement=True, generator=order)))
        loader = DataLoader(train_set, batch_size=batch_size, generator=order, collate_fn=collate,
                            num_workers=workers, pin_memory=dev.type == "cuda", **draw)
        sums: dict[str, float] = {}
        images_seen, earlier_s = 0, 0.0
        skip = resume_step if epoch == start_epoch else 0
        if skip and partial is not None:
            sums, images_seen, earlier_s = dict(partial["sums"]), partial["images_seen"], partial["train_s"]
        resumed_images = images_seen
        unlabelled_batches: Any = iter(())
        if unlabelled_set is not None:
            unlabelled_set.set_epoch(epoch)
            draws = torch.Generator().manual_seed(_epoch_seed(seed, epoch, stream=1))
            unlabelled_batches = iter(DataLoader(
                unlabelled_set, batch_size=distill_batch, collate_fn=collate, num_workers=workers,
                sampler=RandomSampler(unlabelled_set, replacement=True, num_samples=steps_per_epoch * distill_batch,
                                      generator=draws)))
            unlabelled_set.skip_loading = skip > 0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{epochs}", unit="batch", disable=not progress)
        train_set.skip_loading = skip > 0  # the same draws from the sampler and generator, no images loaded
        for i, (images, targets, _) in enumerate(bar):
            unlabelled = next(unlabelled_batches)[0] if unlabelled_set is not None else None
            if i < skip:
                train_set.skip_loading = i + 1 < skip
                if unlabelled_set is not None:
                    unlabelled_set.skip_loading = i + 1 < skip
                continue
            step = epoch * steps_per_epoch + i
            for group in opt.param_groups:
                group["lr"] = lr_at(step, total_steps, warmup_steps, lr)
            images = images.to(dev, non_blocking=True, memory_format=memory_format)
            if unlabelled is not None:
                unlabelled = unlabelled.to(dev, non_blocking=True, memory_format=memory_format)
            loss, parts = step_loss(model, criterion, images, targets.to(dev), teacher=teacher,
                                    distill_weight=distill_weight, unlabelled=unlabelled, penalty=penalty,
                                    sparsity_l1=sparsity_l1, label_weight=label_weight)
            opt.zero_grad(set_to_none=True)
            if gamma_opt is not None:
                gamma_opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP_NORM)
            opt.step()
            if gamma_opt is not None:
                gamma_opt.step()
                soft_threshold_(scales, shrink)
                parts["l1"] = torch.stack([p.detach().abs().sum() for p in scales]).sum()
            n = images.shape[0]
            images_seen += n
            for k, v in {"loss": loss.detach(), **parts}.items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            bar.set_postfix(loss=f"{sums['loss'] / images_seen:.3f}")
            if not progress and (i + 1) % LOG_EVERY_STEPS == 0:
                log.info("epoch %d/%d step %d/%d: loss %.4f, %.2f images/s", epoch + 1, epochs, i + 1,
                         steps_per_epoch, sums["loss"] / images_seen,
                         (images_seen - resumed_images) / (time.perf_counter() - epoch_start))
            if checkpoint_steps and (i + 1) % checkpoint_steps == 0 and i + 1 < steps_per_epoch:
                at = {"sums": sums, "images_seen": images_seen,
                      "train_s": earlier_s + time.perf_counter() - epoch_start}
                save_checkpoint(out / LAST, {**model_checkpoint(model, config.names, infer_wh, digest, epoch=epoch,
                                                                best_map50=best_map50, best_epoch=best_epoch,
                                                                settings=settings, step_in_epoch=i + 1, partial=at),
                                             **optimizer_states()})
        train_set.skip_loading = False
        if unlabelled_set is not None:
            unlabelled_set.skip_loading = False
        train_s = earlier_s + time.perf_counter() - epoch_start

        val = evaluate(model, config, "val", infer_wh)
        also = {} if also_eval is None else evaluate(model, also_eval, "val", infer_wh)
        improved = best_map50 is None or (not math.isnan(val["map50"]) and val["map50"] > best_map50)
        if improved:
            best_map50, best_epoch = val["map50"], epoch + 1
        record = {"epoch": epoch + 1, **{k: v / max(images_seen, 1) for k, v in sums.items()},
                  "lr": opt.param_groups[0]["lr"], "val_map50": val["map50"], "val_map50_95": val["map50_95"],
                  "val_detections": val["detections"], "train_images_per_s": images_seen / train_s,
                  "epoch_s": earlier_s + time.perf_counter() - epoch_start, "wall_s": time.perf_counter() - run_start,
                  **({"also_map50": also["map50"], "also_map50_95": also["map50_95"]} if also else {})}
        common = model_checkpoint(model, config.names, infer_wh, digest, epoch=epoch + 1, best_map50=best_map50,
                                  best_epoch=best_epoch, metrics=record, settings=settings)
        save_checkpoint(out / LAST, {**common, **optimizer_states()})
        if improved:
            save_checkpoint(out / BEST, common)
        with open(out / METRICS, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(record) + "\n")
        log.info("epoch %d/%d: loss %.4f, val mAP@0.5 %.4f, mAP@0.5:0.95 %.4f (%.1f s)", epoch + 1, epochs,
                 record.get("loss", float("nan")), val["map50"], val["map50_95"], record["epoch_s"])
    return {"out": str(out), "epochs": epochs, "start_epoch": start_epoch, "best_map50": best_map50,
            "best_epoch": best_epoch, "data_hash": digest, "last": str(out / LAST),
            "best": str(out / BEST) if (out / BEST).exists() else None}


def _calibrate_imported(model: YoloV3Tiny, train_set: YoloDataset, batch_size: int, seed: int) -> None:
    """An ONNX file's folded batch norms get the statistics of the first epoch's first training images
    (augmented as training sees them; ``models.onnx_import.calibrate_batch_norms``)."""
    from models.onnx_import import calibrate_batch_norms

    train_set.set_epoch(0)
    order = torch.Generator().manual_seed(seed)
    picked = torch.randperm(len(train_set), generator=order)[:CALIBRATION_IMAGES].tolist()
    loader = DataLoader(torch.utils.data.Subset(train_set, picked), batch_size=batch_size, collate_fn=collate)
    images = calibrate_batch_norms(model, (batch for batch, _, _ in loader))
    log.info("batch norms of the imported model calibrated on %d training images", images)


def _keep_metrics_up_to(path: Path, epoch: int) -> None:
    """Drop metric lines of epochs after the checkpoint (written before a crash that lost their state)."""
    if not path.exists():
        return
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    path.write_text("".join(ln + "\n" for ln in lines if json.loads(ln)["epoch"] <= epoch), encoding="utf-8")


def parse_size(text: str) -> int | tuple[int, int]:
    """``416`` (square) or ``640x480`` (width x height)."""
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a size (416, or WxH such as 640x480)") from None
    if len(parts) not in (1, 2) or min(parts) <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a size (416, or WxH such as 640x480)")
    return parts[0] if len(parts) == 1 else (parts[0], parts[1])


def repeat_threshold_arg(text: str) -> float:
    """argparse type of ``--repeat-threshold`` (here and in ``models.slim``): a clear error naming the flag."""
    try:
        return check_repeat_threshold(float(text))
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def set_threads(parser: argparse.ArgumentParser, threads: int | None) -> None:
    """``--threads`` (here and in ``models.slim``): torch's intra-op threads, for a build sharing its cores."""
    if threads is None:
        return
    if threads < 1:
        parser.error(f"--threads {threads} must be at least 1")
    torch.set_num_threads(threads)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.train_detector", description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="data.yaml (livemap trace export-yolo)")
    parser.add_argument("--out", required=True, help="output folder (last.pt, best.pt, metrics.jsonl)")
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--imgsz", type=parse_size, default=416, help="input side, or WxH; multiples of 32")
    parser.add_argument("--canvas", type=parse_size, default=None,
                        help="train on random --imgsz windows of images letterboxed to this size (WxH), "
                             "and validate at it")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:N")
    parser.add_argument("--sparsity-l1", type=float, default=0.0, help="lambda of the batch-norm L1 penalty")
    parser.add_argument("--sparsity-gamma-lr", type=float, default=None, metavar="LR",
                        help="proximal sparsity: the batch-norm scales by plain SGD at this lr, shrunk by LR times "
                             "--sparsity-l1 after every step, instead of the L1 term in the AdamW loss (which "
                             "barely moves them)")
    parser.add_argument("--resume", action="store_true", help="continue OUT/last.pt")
    parser.add_argument("--stop-after", type=int, default=None, metavar="EPOCH",
                        help="stop after this epoch of the --epochs schedule (--resume continues it later)")
    parser.add_argument("--weights", default=None,
                        help="initial weights: a .pt checkpoint, a detector .onnx that models.export wrote "
                             "(models/detector.onnx), or darknet .weights")
    parser.add_argument("--widths", default=None, help="comma-separated widths of the 11 batch-norm convs")
    parser.add_argument("--optimizer", choices=("adamw", "sgd"), default="adamw")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--channels-last", action="store_true",
                        help="NHWC memory layout: faster on CPU (bench/bench_training.py); sums in another order")
    parser.add_argument("--cache-images", action="store_true",
                        help="keep the letterboxed training images in memory after the first epoch (--workers 0)")
    parser.add_argument("--repeat-threshold", type=repeat_threshold_arg, default=None,
                        help="repeat-factor sampling: images of classes in fewer than this fraction of the images "
                             "are drawn more often (LVIS; e.g. 0.3)")
    parser.add_argument("--distill", type=Path, default=None, metavar="TEACHER.pt",
                        help="also learn this checkpoint's head maps (knowledge distillation, models.distill)")
    parser.add_argument("--distill-weight", type=float, default=1.0, help="weight of the distillation loss")
    parser.add_argument("--distill-images", type=Path, default=None, metavar="DATA.yaml",
                        help="unlabelled images (this data.yaml's train split; python -m models.real_eval "
                             "fetch-distill) mixed into every step with the distillation loss only (needs --distill)")
    parser.add_argument("--distill-batch", type=int, default=8, metavar="N",
                        help="unlabelled images per step with --distill-images (default 8)")
    parser.add_argument("--label-weight", type=float, default=1.0, metavar="W",
                        help="weight of the label loss (default 1; 0 with --distill: the labelled images too are "
                             "learnt from the teacher only)")
    parser.add_argument("--freeze", type=int, default=0, metavar="N",
                        help="do not train darknet layers 0..N-1 (weights, biases and batch-norm statistics)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--checkpoint-steps", type=int, default=0, metavar="N",
                        help="also write last.pt every N steps within an epoch; --resume continues from there")
    parser.add_argument("--also-eval", type=Path, default=None, metavar="DATA.yaml",
                        help="also measure this data.yaml's val split after every epoch (recorded, never chosen on)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (logs: one line per epoch)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.distill is not None and not args.distill.is_file():
        parser.error(f"--distill {args.distill}: file does not exist")
    if not args.distill_weight > 0:
        parser.error(f"--distill-weight {args.distill_weight} must be positive")
    if args.distill_images is not None:
        if args.distill is None:
            parser.error("--distill-images needs --distill (unlabelled images are learnt from the teacher only)")
        if not args.distill_images.is_file():
            parser.error(f"--distill-images {args.distill_images}: file does not exist")
    if args.distill_batch < 1:
        parser.error(f"--distill-batch {args.distill_batch} must be at least 1")
    if not args.label_weight >= 0 or (args.label_weight != 1.0 and args.distill is None):
        parser.error(f"--label-weight {args.label_weight} must be >= 0 and, other than 1, needs --distill")
    if args.freeze < 0:
        parser.error(f"--freeze {args.freeze} must be >= 0")
    set_threads(parser, args.threads)
    if args.also_eval is not None and not args.also_eval.is_file():
        parser.error(f"--also-eval {args.also_eval}: file does not exist")
    if args.checkpoint_steps < 0:
        parser.error(f"--checkpoint-steps {args.checkpoint_steps} must be >= 0")
    if args.sparsity_gamma_lr is not None and not (args.sparsity_gamma_lr > 0 and args.sparsity_l1 > 0):
        parser.error(f"--sparsity-gamma-lr {args.sparsity_gamma_lr} must be positive and needs --sparsity-l1 > 0 "
                     f"(got {args.sparsity_l1})")
    if args.stop_after is not None and not 1 <= args.stop_after <= args.epochs:
        parser.error(f"--stop-after {args.stop_after} must be within 1..--epochs ({args.epochs})")
    widths = [int(w) for w in args.widths.split(",")] if args.widths else None
    summary = train(args.data, args.out, args.epochs, args.batch, args.imgsz, args.lr, args.seed, args.device,
                    args.sparsity_l1, args.resume, args.weights, widths, optimizer=args.optimizer,
                    workers=args.workers, canvas_size=args.canvas, channels_last=args.channels_last,
                    cache_images=args.cache_images, repeat_threshold=args.repeat_threshold,
                    progress=not args.no_progress, distill_from=args.distill, distill_weight=args.distill_weight,
                    checkpoint_steps=args.checkpoint_steps, also_eval=args.also_eval,
                    distill_images=args.distill_images, distill_batch=args.distill_batch, freeze=args.freeze,
                    sparsity_gamma_lr=args.sparsity_gamma_lr, stop_after=args.stop_after,
                    label_weight=args.label_weight)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
