"""The YOLOv3 loss for ``models.yolo.YoloV3Tiny`` (Redmon & Farhadi 2018), on the raw head maps.

Each ground-truth box is assigned to one prediction: the anchor with the best *shape* IoU (boxes centred
together) among all anchors of all heads, at the cell of that head holding the box centre. That prediction
learns the box (``tx, ty``: BCE on the sigmoid offset in the cell; ``tw, th``: squared error on
``log(size / anchor)``), objectness 1 and its class (per-class BCE, so classes are independent as at
inference). Every other prediction learns objectness 0, except those whose decoded box already overlaps a
ground truth by more than ``ignore_iou``: they are neither rewarded nor punished (the paper's rule).

Decoding is the runtime's (``livemap.detection.OnnxDetector.postprocess``): ``x = (sigmoid(tx) + gx) * s``,
``w = anchor_w * exp(tw)``, boxes in input-pixel edge coordinates. Terms are summed over predictions and
divided by the batch size (darknet's per-image sums), so their balance does not depend on the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from models.yolo import Anchors

MAX_LOG_SIZE = 8.0  # clamp on tw, th when decoding for the ignore rule: exp(8) ~ 3000 anchors is no box anyway


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU of ``(n, 4)`` and ``(m, 4)`` boxes ``x0, y0, x1, y1`` -> ``(n, m)``."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=2)
    area_a = (a[:, 2:] - a[:, :2]).prod(dim=1)
    area_b = (b[:, 2:] - b[:, :2]).prod(dim=1)
    return inter / (area_a[:, None] + area_b[None, :] - inter).clamp(min=1e-9)


def shape_iou(wh: torch.Tensor, anchors_wh: torch.Tensor) -> torch.Tensor:
    """IoU of ``(n, 2)`` box sizes with ``(k, 2)`` anchor sizes, all centred on one point -> ``(n, k)``."""
    inter = torch.minimum(wh[:, None], anchors_wh[None]).prod(dim=2)
    return inter / (wh.prod(dim=1)[:, None] + anchors_wh.prod(dim=1)[None] - inter)


def cxcywh_to_xyxy(boxes: torch.Tensor) -> torch.Tensor:
    return torch.cat([boxes[..., :2] - boxes[..., 2:] / 2, boxes[..., :2] + boxes[..., 2:] / 2], dim=-1)


def split_heads(heads: tuple[torch.Tensor, ...] | list[torch.Tensor], anchors: Anchors,
                num_classes: int) -> list[torch.Tensor]:
    """Each ``(B, A * (5 + C), H, W)`` head as ``(B, A, H, W, 5 + C)`` (darknet's channel order)."""
    out = []
    for head, head_anchors in zip(heads, anchors):
        b, _, h, w = head.shape
        out.append(head.view(b, len(head_anchors), 5 + num_classes, h, w).permute(0, 1, 3, 4, 2))
    return out


def decode_boxes(pred: torch.Tensor, anchors_wh: torch.Tensor, stride: int) -> torch.Tensor:
    """``(B, A, H, W, 4)`` boxes ``cx, cy, w, h`` in input pixels from one split head (runtime decoding)."""
    _, _, h, w, _ = pred.shape
    gy, gx = torch.meshgrid(torch.arange(h, device=pred.device), torch.arange(w, device=pred.device), indexing="ij")
    xy = (pred[..., :2].sigmoid() + torch.stack([gx, gy], dim=-1)) * stride
    wh = anchors_wh.view(1, -1, 1, 1, 2) * pred[..., 2:4].clamp(max=MAX_LOG_SIZE).exp()
    return torch.cat([xy, wh], dim=-1)


@dataclass(frozen=True)
class Assignment:
    """Where each ground truth lands: head, batch index, anchor, cell row and column, and its targets."""

    head: torch.Tensor  # (n,) long
    batch: torch.Tensor
    anchor: torch.Tensor
    row: torch.Tensor
    col: torch.Tensor
    cls: torch.Tensor  # (n,) long
    txy: torch.Tensor  # (n, 2) offset in the cell, [0, 1)
    twh: torch.Tensor  # (n, 2) log(size / anchor)
    size_wh_px: torch.Tensor  # (n, 2)


class YoloLoss:
    """``loss(heads, targets) -> (total, components)``; targets ``(N, 6)``: batch index, class, cx, cy, w, h
    in input pixels. Components (detached): ``xy``, ``wh``, ``obj``, ``cls``, each per image."""

    def __init__(self, anchors: Anchors, strides: tuple[int, ...], num_classes: int, ignore_iou: float = 0.5,
                 gains: dict[str, float] | None = None):
        self.anchors = anchors
        self.strides = tuple(int(s) for s in strides)
        self.num_classes = int(num_classes)
        self.ignore_iou = float(ignore_iou)
        self.gains = {"xy": 1.0, "wh": 1.0, "obj": 1.0, "cls": 1.0, **(gains or {})}
        flat = [(h, a, w, hh) for h, head in enumerate(anchors) for a, (w, hh) in enumerate(head)]
        self._anchor_head = torch.tensor([f[0] for f in flat])
        self._anchor_index = torch.tensor([f[1] for f in flat])
        self._anchor_wh = torch.tensor([[f[2], f[3]] for f in flat], dtype=torch.float32)

    def assign(self, targets: torch.Tensor, grid_hw: list[tuple[int, int]]) -> Assignment:
        """Best-shape-IoU anchor over all heads for each ground truth, at its centre's cell of that head."""
        device = targets.device
        wh = targets[:, 4:6]
        best = shape_iou(wh, self._anchor_wh.to(device)).argmax(dim=1)
        head = self._anchor_head.to(device)[best]
        anchor_wh = self._anchor_wh.to(device)[best]
        strides = torch.tensor(self.strides, device=device, dtype=targets.dtype)[head]
        grid = torch.tensor(grid_hw, device=device)[head]  # (n, 2) rows, cols
        cell_xy = targets[:, 2:4] / strides[:, None]
        col = cell_xy[:, 0].long().clamp(min=0).minimum(grid[:, 1] - 1)
        row = cell_xy[:, 1].long().clamp(min=0).minimum(grid[:, 0] - 1)
        txy = (cell_xy - torch.stack([col, row], dim=1)).clamp(0.0, 1.0)
        return Assignment(head, targets[:, 0].long(), self._anchor_index.to(device)[best], row, col,
                          targets[:, 1].long(), txy, torch.log(wh / anchor_wh), wh)

    def __call__(self, heads: tuple[torch.Tensor, ...] | list[torch.Tensor],
                 targets: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        preds = split_heads(heads, self.anchors, self.num_classes)
        batch = preds[0].shape[0]
        input_area_px = float(preds[0].shape[2] * self.strides[0] * preds[0].shape[3] * self.strides[0])
        targets = targets.to(preds[0].device, preds[0].dtype)
        found = self.assign(targets, [(p.shape[2], p.shape[3]) for p in preds])
        zero = preds[0].sum() * 0.0
        terms = {"xy": zero, "wh": zero, "obj": zero, "cls": zero}
        gt_xyxy = cxcywh_to_xyxy(targets[:, 2:6])

        for h, (pred, stride) in enumerate(zip(preds, self.strides)):
            mine = found.head == h
            b, a, r, c = found.batch[mine], found.anchor[mine], found.row[mine], found.col[mine]
            obj_target = torch.zeros(pred.shape[:4], device=pred.device, dtype=pred.dtype)
            obj_weight = torch.ones_like(obj_target)
            with torch.no_grad():  # the ignore rule: a good unassigned box is not punished
                anchors_wh = torch.tensor(self.anchors[h], device=pred.device, dtype=pred.dtype)
                boxes = cxcywh_to_xyxy(decode_boxes(pred.detach(), anchors_wh, stride))
                for i in range(batch):
                    gt = gt_xyxy[targets[:, 0] == i]
                    if len(gt):
                        best_iou = box_iou(boxes[i].reshape(-1, 4), gt).amax(dim=1).view(boxes.shape[1:4])
                        obj_weight[i][best_iou > self.ignore_iou] = 0.0
            obj_target[b, a, r, c] = 1.0
            obj_weight[b, a, r, c] = 1.0
            terms["obj"] = terms["obj"] + (F.binary_cross_entropy_with_logits(
                pred[..., 4], obj_target, reduction="none") * obj_weight).sum()
            if not len(b):
                continue
            chosen = pred[b, a, r, c]  # (n, 5 + C)
            small_box_weight = 2.0 - found.size_wh_px[mine].prod(dim=1) / input_area_px  # YOLOv3's (2 - w * h)
            terms["xy"] = terms["xy"] + (F.binary_cross_entropy_with_logits(
                chosen[:, :2], found.txy[mine], reduction="none").sum(dim=1) * small_box_weight).sum()
            terms["wh"] = terms["wh"] + (0.5 * (chosen[:, 2:4] - found.twh[mine]).pow(2).sum(dim=1)
                                         * small_box_weight).sum()
            cls_target = F.one_hot(found.cls[mine], self.num_classes).to(chosen.dtype)
            terms["cls"] = terms["cls"] + F.binary_cross_entropy_with_logits(chosen[:, 5:], cls_target,
                                                                             reduction="sum")

        terms = {k: v * self.gains[k] / batch for k, v in terms.items()}
        total = sum(terms.values(), zero)
        return total, {k: v.detach() for k, v in terms.items()}
