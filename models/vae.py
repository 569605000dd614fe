"""The feature extractor's variational autoencoder (paper, "Feature Extraction"): model, loss, data,
training with checkpoints and resume, and the ONNX export that ``livemap.features.VaeEncoder`` loads.

Architecture (paper, implementation notes: 50x50 crops, convolutions (3,16,1), (16,64,2), (64,256,2) as
(in, out, stride), a 25-value latent). Kernels are 3x3 with padding 1 (the paper does not say; 3x3 keeps
the first, stride-1 layer size-preserving), each followed by batch norm and ReLU:

    encoder: 3x50x50 -> 16x50x50 -> 64x25x25 -> 256x13x13 -> flatten (43264) -> fc mu (25), fc logvar (25)
    decoder: 25 -> fc 43264, ReLU -> 256x13x13 -> 64x25x25 -> 16x50x50 -> 3x50x50 (transposed convs, the
             encoder's mirror; batch norm and ReLU except on the last), sigmoid

Input normalisation is ``rgb / 255`` (mean 0, std 1): the decoder's Bernoulli likelihood needs targets in
[0, 1], and the network sees exactly what it reconstructs. The feature shipped per object is the
encoder's mean ``mu`` (deterministic; sampling would make the same crop give different features).

Loss (paper, eq. 1): ``-E_q[log p(x|z)] + beta * KL(q(z|x) || N(0, I))`` with a *Bernoulli* decoder, i.e.
binary cross-entropy summed over the 3x50x50 values of each image (Kingma & Welling's choice for [0, 1]
images), one reparameterised sample per image, both terms summed per image and averaged over the batch.
(A unit-variance Gaussian / MSE likelihood on [0, 1] pixels is ~100x weaker than the KL term and collapses
the posterior to the prior, which makes useless features.) BCE against non-binary targets has a floor
above 0 (the targets' own entropy), so the absolute loss values are large; only their decrease matters.

Reproducibility: every epoch's shuffle, augmentation and reparameterisation noise are drawn from RNGs
seeded by ``(seed, epoch)``, so training N epochs in one go or in several resumed runs gives the same
weights on the same device and thread count (checked by the tests on CPU).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import logging
import os
import random
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from livemap.features import resize_crop
from models.reid import CropRecord, read_crop, read_crops_csv

_log = logging.getLogger("livemap.models.vae")

INPUT_PX = 50  # the paper's crop size; width = height
LATENT_DIM = 25  # the paper's latent size (100 bytes per object as float32)
ENCODER_CHANNELS = (16, 64, 256)
ENCODER_STRIDES = (1, 2, 2)
KERNEL_PX = 3
NORMALISATION = {"scale": 1.0 / 255.0, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}
CHECKPOINT_FILE = "last.pt"
LOG_FILE = "train_log.jsonl"
CHECKPOINT_FORMAT = "livemap-vae-checkpoint-1"
ONNX_OPSET = 18
# The dynamo exporter writes IR 10; the graph uses nothing IR 10 added, and IR 9 is what onnxruntime 1.16
# (the vehicle's minimum, see tests/onnx_encoder_fixture.py) reads.
ONNX_IR_VERSION = 9
# Learning-rate factor of the fc_mu / fc_logvar heads. Their 43264 inputs are all >= 0 (after ReLU), so one
# Adam step (every weight moves by ~lr, all in the same direction at first) moves logvar by about
# lr * sum(h) ~ 17 at lr 1e-3: exp(logvar) explodes and the loss spikes to 1e6-1e9 in the first epoch
# (measured on the grid trace's crops). At 0.03 x lr the heads move ~0.5 per step; that run was stable and
# reached a lower loss after 60 steps than a 3x smaller global learning rate.
HEAD_LR_SCALE = 0.03
EXPORT_TOLERANCE = 1e-4  # max |onnxruntime - torch| on the encoder mean accepted by export_encoder


# ------------------------------------------------------------------------------------------------ model


def _conv_out_px(size_px: int, stride: int) -> int:
    return (size_px + 2 * 1 - KERNEL_PX) // stride + 1  # padding 1


class Vae(nn.Module):
    """The paper's VAE over ``3 x input_px x input_px`` crops scaled to [0, 1] (module docstring)."""

    def __init__(self, latent_dim: int = LATENT_DIM, input_px: int = INPUT_PX) -> None:
        super().__init__()
        if latent_dim < 1 or input_px < 8:
            raise ValueError(f"latent_dim must be >= 1 and input_px >= 8, got {latent_dim}, {input_px}")
        self.latent_dim, self.input_px = int(latent_dim), int(input_px)
        sizes_px = [self.input_px]
        layers: list[nn.Module] = []
        c_in = 3
        for c_out, stride in zip(ENCODER_CHANNELS, ENCODER_STRIDES):
            layers += [nn.Conv2d(c_in, c_out, KERNEL_PX, stride, 1, bias=False), nn.BatchNorm2d(c_out),
                       nn.ReLU(inplace=True)]
            sizes_px.append(_conv_out_px(sizes_px[-1], stride))
            c_in = c_out
        self.encoder = nn.Sequential(*layers, nn.Flatten())
        self._bottleneck = (c_in, sizes_px[-1], sizes_px[-1])
        flat = c_in * sizes_px[-1] ** 2
        self.fc_mu = nn.Linear(flat, self.latent_dim)
        self.fc_logvar = nn.Linear(flat, self.latent_dim)

        self.fc_decode = nn.Linear(self.latent_dim, flat)
        channels = (*reversed(ENCODER_CHANNELS), 3)
        decoder: list[nn.Module] = []
        for i, stride in enumerate(reversed(ENCODER_STRIDES)):
            in_px, out_px = sizes_px[-1 - i], sizes_px[-2 - i]
            # A transposed conv gives (in - 1) * stride - 2 + kernel; output_padding restores the odd sizes.
            output_padding = out_px - ((in_px - 1) * stride - 2 + KERNEL_PX)
            last = i == len(ENCODER_STRIDES) - 1
            decoder.append(nn.ConvTranspose2d(channels[i], channels[i + 1], KERNEL_PX, stride, 1,
                                              output_padding=output_padding, bias=last))
            if not last:
                decoder += [nn.BatchNorm2d(channels[i + 1]), nn.ReLU(inplace=True)]
        self.decoder = nn.Sequential(*decoder)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mu, logvar)`` of q(z|x), each ``(N, latent_dim)``."""
        h = self.encoder(x)
        return self.fc_mu(h), self.fc_logvar(h)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Bernoulli means of p(x|z): ``(N, 3, input_px, input_px)`` in (0, 1)."""
        h = F.relu(self.fc_decode(z)).view(-1, *self._bottleneck)
        return torch.sigmoid(self.decoder(h))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(recon, mu, logvar)``; z is sampled (reparameterised) in training mode, ``mu`` in eval mode."""
        mu, logvar = self.encode(x)
        if self.training:
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        else:
            z = mu
        return self.decode(z), mu, logvar


class EncoderMean(nn.Module):
    """The exported graph: crops in, the encoder's mean out (the object's feature)."""

    def __init__(self, vae: Vae) -> None:
        super().__init__()
        self.vae = vae

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        return self.vae.encode(crops)[0]


def vae_loss_terms(recon: torch.Tensor, x: torch.Tensor, mu: torch.Tensor,
                   logvar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(reconstruction, kl)``, each summed per image and averaged over the batch.

    reconstruction = -log p(x|z) under a Bernoulli decoder = BCE(recon, x) summed over pixels and channels;
    kl = KL(N(mu, exp(logvar)) || N(0, I)) = -1/2 sum(1 + logvar - mu^2 - exp(logvar)), closed form.
    """
    n = x.shape[0]
    reconstruction = F.binary_cross_entropy(recon, x, reduction="sum") / n
    kl = -0.5 * torch.sum(1.0 + logvar - mu.pow(2) - logvar.exp()) / n
    return reconstruction, kl


def vae_loss(recon: torch.Tensor, x: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             beta: float = 1.0) -> torch.Tensor:
    """The paper's loss per image (batch mean): Bernoulli reconstruction (BCE, summed) + ``beta`` * KL."""
    reconstruction, kl = vae_loss_terms(recon, x, mu, logvar)
    return reconstruction + beta * kl


# ------------------------------------------------------------------------------------------------- data


class CropDataset(torch.utils.data.Dataset):
    """Every crop listed in one or more export-crops folders, resized to ``input_px`` and held in memory.

    Crops are resized with ``livemap.features.resize_crop`` (the encoder's own rule, so training sees
    what inference sees), kept as uint8 RGB (7.5 kB each at 50x50: 100k crops are 750 MB) and returned as
    float ``(3, H, W)`` in [0, 1]. ``data_hash`` is a SHA-256 over each folder's ``crops.csv`` and every
    crop file's bytes, in order: the checkpoint and the ONNX metadata record it, and resume refuses a
    different one. Augmentation is batch-level (:func:`augment_batch`), so that it is seeded per epoch
    and runs on the training device.
    """

    def __init__(self, crops_dirs: str | Path | Sequence[str | Path], input_px: int = INPUT_PX,
                 progress: bool = True) -> None:
        dirs = [Path(crops_dirs)] if isinstance(crops_dirs, (str, os.PathLike)) else [Path(d) for d in crops_dirs]
        if not dirs:
            raise ValueError("no crops folder given")
        self.crops_dirs = dirs
        self.input_px = int(input_px)
        self.records: list[CropRecord] = []
        digest = hashlib.sha256()
        for d in dirs:
            records = read_crops_csv(d)
            digest.update(b"crops.csv\0" + (d / "crops.csv").read_bytes())
            self.records.extend(records)
        images = np.empty((len(self.records), self.input_px, self.input_px, 3), dtype=np.uint8)
        for i, record in enumerate(tqdm(self.records, desc="load crops", unit="crop", disable=not progress)):
            data, rgb = read_crop(record)
            digest.update(len(data).to_bytes(8, "little") + data)
            images[i] = resize_crop(rgb, self.input_px, self.input_px)
        self.data_hash = digest.hexdigest()
        self.images_u8 = torch.from_numpy(images).permute(0, 3, 1, 2).contiguous()  # (N, 3, H, W) uint8

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> torch.Tensor:
        return self.images_u8[index].float() / 255.0


def augment_batch(x: torch.Tensor, generator: torch.Generator, *, flip_p: float = 0.5,
                  jitter: float = 0.2) -> torch.Tensor:
    """Light augmentation of a ``(N, 3, H, W)`` batch in [0, 1]: horizontal flip and colour jitter.

    Each image is flipped with probability ``flip_p`` (objects are seen from either side) and its
    brightness, contrast and saturation are scaled by factors drawn uniformly from ``1 +- jitter``
    (lighting and camera differences between vehicles). No geometric warps: the crops already vary in
    scale and aspect, and the feature should encode the object, not the box. Random numbers come from
    ``generator`` (CPU) so the result does not depend on the device.
    """
    n = x.shape[0]
    draws = torch.rand(n, 4, generator=generator).to(x.device)
    flip = draws[:, 0] < flip_p
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    brightness, contrast, saturation = (1.0 + jitter * (2.0 * draws[:, 1:] - 1.0)).unbind(1)
    x = x * brightness[:, None, None, None]
    grey = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2]).unsqueeze(1)  # (N, 1, H, W)
    mean = grey.mean(dim=(2, 3), keepdim=True)
    x = (x - mean) * contrast[:, None, None, None] + mean
    grey = (grey - mean) * contrast[:, None, None, None] + mean
    x = (x - grey) * saturation[:, None, None, None] + grey
    return x.clamp_(0.0, 1.0)


# --------------------------------------------------------------------------------------------- training


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _epoch_seed(seed: int, epoch: int) -> int:
    return (seed * 1_000_003 + epoch) % 2**63


def resolve_device(device: str | None) -> torch.device:
    """``None`` or ``"auto"``: CUDA when available, else CPU; otherwise the named device."""
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _save_atomic(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[Vae, dict[str, Any]]:
    """The model (eval mode) and the checkpoint dict written by :func:`train_vae`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a LiveMap VAE checkpoint (format {CHECKPOINT_FORMAT})")
    config = ckpt["config"]
    model = Vae(latent_dim=config["latent_dim"], input_px=config["input_px"])
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


def _param_groups(model: Vae, lr: float, head_lr_scale: float) -> list[dict[str, Any]]:
    heads = [*model.fc_mu.parameters(), *model.fc_logvar.parameters()]
    head_ids = {id(p) for p in heads}
    rest = [p for p in model.parameters() if id(p) not in head_ids]
    return [{"params": rest, "lr": lr}, {"params": heads, "lr": lr * head_lr_scale}]


def train_vae(
    crops_dir: str | Path | Sequence[str | Path],
    out_dir: str | Path,
    epochs: int = 30,
    batch_size: int = 64,
    seed: int = 0,
    device: str | None = None,
    *,
    lr: float = 1e-3,
    head_lr_scale: float = HEAD_LR_SCALE,
    beta: float = 1.0,
    latent_dim: int = LATENT_DIM,
    augment: bool = True,
    resume: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Train the VAE on one or more export-crops folders up to ``epochs`` epochs in total.

    After every epoch, ``out_dir/last.pt`` (model, optimizer, epoch counter, config, data hash, loss
    history) is written atomically and a line ``{"epoch", "loss", "reconstruction", "kl", "seconds"}``
    (per-image batch means, nats) is appended to ``out_dir/train_log.jsonl`` and logged. With ``resume``
    and an existing ``last.pt`` training continues from its epoch counter (nothing runs when it already
    reached ``epochs``); a checkpoint from different data or a different configuration is refused
    rather than silently mixed. Adam at ``lr``, the encoder's fc heads at ``lr * head_lr_scale``
    (see ``HEAD_LR_SCALE``). ``device``: ``"cpu"``, ``"cuda"``, or ``None`` / ``"auto"``.

    Returns ``{"checkpoint", "start_epoch", "epoch", "history", "device", "crops", "training_data_hash",
    "wall_s"}``; ``history`` covers every epoch so far, resumed ones included.
    """
    if epochs < 0 or batch_size < 1:
        raise ValueError(f"epochs must be >= 0 and batch_size >= 1, got {epochs}, {batch_size}")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dev = resolve_device(device)
    seed_everything(seed)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True

    dataset = CropDataset(crops_dir, progress=progress)
    config = {"latent_dim": latent_dim, "input_px": INPUT_PX, "batch_size": batch_size, "lr": lr,
              "head_lr_scale": head_lr_scale, "beta": beta, "seed": seed, "augment": augment,
              "normalisation": NORMALISATION}
    model = Vae(latent_dim=latent_dim).to(dev)
    optimizer = torch.optim.Adam(_param_groups(model, lr, head_lr_scale), lr=lr)
    ckpt_path = out / CHECKPOINT_FILE
    start_epoch, history = 0, []
    if resume and ckpt_path.exists():
        _, ckpt = load_checkpoint(ckpt_path, map_location=dev)
        if ckpt["training_data_hash"] != dataset.data_hash:
            raise ValueError(f"{ckpt_path}: was trained on other data (hash {ckpt['training_data_hash'][:12]}, "
                             f"these crops {dataset.data_hash[:12]}); use another --out or resume=False")
        changed = {k: (ckpt["config"].get(k), v) for k, v in config.items() if ckpt["config"].get(k) != v}
        if changed:
            raise ValueError(f"{ckpt_path}: was trained with other settings {changed} (checkpoint, now)")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start_epoch, history = int(ckpt["epoch"]), list(ckpt["history"])
        _log.info("resuming %s at epoch %d", ckpt_path, start_epoch)

    # The log mirrors the checkpoint's history: a fresh start or a resume rewrites it, then each epoch appends.
    (out / LOG_FILE).write_text("".join(json.dumps(entry) + "\n" for entry in history), encoding="utf-8")
    images = dataset.images_u8.to(dev)
    n = len(dataset)
    for epoch in range(start_epoch, epochs):
        t_epoch = time.perf_counter()
        generator = torch.Generator().manual_seed(_epoch_seed(seed, epoch))
        torch.manual_seed(_epoch_seed(seed, epoch))  # the reparameterisation noise
        order = torch.randperm(n, generator=generator)
        model.train()
        sums = {"loss": 0.0, "reconstruction": 0.0, "kl": 0.0}
        batches = range(0, n, batch_size)
        bar = tqdm(batches, desc=f"epoch {epoch + 1}/{epochs}", unit="batch", disable=not progress, leave=False)
        for start in bar:
            idx = order[start:start + batch_size].to(dev)
            x = images[idx].float() / 255.0
            if augment:
                x = augment_batch(x, generator)
            recon, mu, logvar = model(x)
            reconstruction, kl = vae_loss_terms(recon, x, mu, logvar)
            loss = reconstruction + beta * kl
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            size = len(idx)
            for key, value in (("loss", loss), ("reconstruction", reconstruction), ("kl", kl)):
                sums[key] += float(value.detach()) * size
            bar.set_postfix(loss=f"{float(loss.detach()):.1f}")
        entry = {"epoch": epoch + 1, **{k: v / n for k, v in sums.items()},
                 "seconds": round(time.perf_counter() - t_epoch, 3)}
        history.append(entry)
        _save_atomic({"format": CHECKPOINT_FORMAT, "epoch": epoch + 1, "model": model.state_dict(),
                      "optimizer": optimizer.state_dict(), "config": config,
                      "training_data_hash": dataset.data_hash,
                      "crops_dirs": [str(d.resolve()) for d in dataset.crops_dirs], "crops": n,
                      "history": history, "torch_version": str(torch.__version__)}, ckpt_path)
        with open(out / LOG_FILE, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(entry) + "\n")
        _log.info("epoch %d/%d: loss %.2f (reconstruction %.2f, kl %.2f) in %.1f s", entry["epoch"], epochs,
                  entry["loss"], entry["reconstruction"], entry["kl"], entry["seconds"])
    return {"checkpoint": str(ckpt_path), "start_epoch": start_epoch, "epoch": max(start_epoch, epochs),
            "history": history, "device": str(dev), "crops": n, "training_data_hash": dataset.data_hash,
            "wall_s": round(time.perf_counter() - t0, 3)}


# ----------------------------------------------------------------------------------------------- export


def encoder_metadata(model: Vae, version: str, training_data_hash: str) -> dict[str, str]:
    """The ``metadata_props`` that ``livemap.features.VaeEncoder`` requires, plus provenance."""
    if not version.strip():
        raise ValueError("version must be a non-empty string")
    return {
        "livemap.kind": "vae_encoder",
        "livemap.input_size": json.dumps([model.input_px, model.input_px]),  # [width, height]
        "livemap.latent_dim": json.dumps(model.latent_dim),
        "livemap.normalisation": json.dumps(NORMALISATION),
        "livemap.version": version,
        "livemap.training_data_hash": training_data_hash,
        "livemap.architecture": (f"VAE encoder mean: conv{KERNEL_PX}x{KERNEL_PX} "
                                 f"{list(zip(ENCODER_CHANNELS, ENCODER_STRIDES))} (out, stride) + BN + ReLU, "
                                 f"fc -> mu[{model.latent_dim}]"),
    }


def export_encoder(model: Vae, path: str | Path, version: str, training_data_hash: str, *,
                   check: bool = True) -> dict[str, Any]:
    """Write the encoder's mean as ONNX (opset 18, dynamic batch) that ``VaeEncoder`` loads; atomic.

    The graph is ``crops (N, 3, 50, 50) float -> mu (N, latent_dim)``, batch norm in inference form.
    With ``check`` the file is loaded back with ``VaeEncoder`` (CPU) and its features on random crops of
    several sizes (through the encoder's own resize and normalisation) are compared with torch on the same
    preprocessed input; a difference above 1e-4 raises ``RuntimeError`` and leaves no file. Returns
    ``{"path", "metadata", "max_abs_diff"}``.
    """
    import onnx

    path = Path(path)
    metadata = encoder_metadata(model, version, training_data_hash)
    wrapper = EncoderMean(copy.deepcopy(model).cpu().eval()).eval()
    example = torch.rand(2, 3, model.input_px, model.input_px, generator=torch.Generator().manual_seed(0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # torch.export's own deprecation notices
        program = torch.onnx.export(wrapper, (example,), None, dynamo=True, opset_version=ONNX_OPSET,
                                    input_names=["crops"], output_names=["mu"],
                                    dynamic_shapes=({0: torch.export.Dim("N")},), verbose=False)
    proto = program.model_proto
    proto.ir_version = min(proto.ir_version, ONNX_IR_VERSION)
    proto.producer_name, proto.producer_version = "livemap.models.vae", version
    del proto.metadata_props[:]
    for key, value in metadata.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(proto)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    onnx.save_model(proto, str(tmp))
    max_diff = float("nan")
    try:
        if check:
            max_diff = _check_export(wrapper, tmp)
            if not max_diff <= EXPORT_TOLERANCE:
                raise RuntimeError(f"{path}: ONNX encoder differs from torch by {max_diff:.3g} "
                                   f"(> {EXPORT_TOLERANCE}); not written")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _log.info("exported %s (version %s, max |onnx - torch| %.2g)", path, version, max_diff)
    return {"path": str(path), "metadata": metadata, "max_abs_diff": max_diff}


def _check_export(wrapper: EncoderMean, onnx_path: Path) -> float:
    """Max |VaeEncoder.extract - torch| on random crops of several sizes (batches of 1 and 7)."""
    from livemap.features import VaeEncoder

    encoder = VaeEncoder(onnx_path, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    crops = [rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
             for h, w in ((50, 50), (20, 70), (120, 33), (8, 8), (64, 64), (50, 51), (200, 90))]
    worst = 0.0
    for batch in (crops[:1], crops):
        onnx_mu = encoder.extract(batch)
        with torch.no_grad():
            torch_mu = wrapper(torch.from_numpy(encoder.preprocess(batch))).numpy()
        worst = max(worst, float(np.max(np.abs(onnx_mu - torch_mu))))
    return worst


def export_checkpoint(checkpoint: str | Path, out_path: str | Path, version: str | None = None) -> dict[str, Any]:
    """:func:`export_encoder` of a ``train_vae`` checkpoint; ``version`` defaults to ``vae-<hash>-e<epoch>``."""
    model, ckpt = load_checkpoint(checkpoint)
    data_hash = ckpt["training_data_hash"]
    return export_encoder(model, out_path, version or f"vae-{data_hash[:12]}-e{ckpt['epoch']}", data_hash)


# -------------------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m models.vae", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train (or resume) on export-crops folders")
    train.add_argument("--crops", required=True, nargs="+", action="extend", type=Path,
                       help="one or more folders written by `livemap trace export-crops`")
    train.add_argument("--out", required=True, type=Path, help="checkpoint folder (last.pt, train_log.jsonl)")
    train.add_argument("--epochs", type=int, default=30, help="total epochs (a resumed run continues to this)")
    train.add_argument("--batch-size", type=int, default=64)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--lr", type=float, default=1e-3)
    train.add_argument("--head-lr-scale", type=float, default=HEAD_LR_SCALE,
                       help="learning-rate factor of the encoder's fc heads")
    train.add_argument("--beta", type=float, default=1.0, help="weight of the KL term")
    train.add_argument("--device", default="auto", help="cpu, cuda or auto")
    train.add_argument("--no-augment", action="store_true")
    train.add_argument("--no-resume", action="store_true", help="start over even if OUT/last.pt exists")
    train.add_argument("--no-progress", action="store_true")
    export = sub.add_parser("export", help="export a checkpoint's encoder mean to ONNX")
    export.add_argument("--checkpoint", required=True, type=Path)
    export.add_argument("--out", required=True, type=Path, help="ONNX file to write")
    export.add_argument("--version", help="livemap.version (default vae-<data hash>-e<epoch>)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "train":
            result = train_vae(args.crops, args.out, epochs=args.epochs, batch_size=args.batch_size, seed=args.seed,
                               device=args.device, lr=args.lr, head_lr_scale=args.head_lr_scale,
                               beta=args.beta, augment=not args.no_augment,
                               resume=not args.no_resume, progress=not args.no_progress)
            summary = {k: v for k, v in result.items() if k != "history"}
            summary["last"] = result["history"][-1] if result["history"] else None
        else:
            summary = export_checkpoint(args.checkpoint, args.out, args.version)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:  # messages name the file (and line)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
