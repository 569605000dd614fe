"""Knowledge distillation for YOLOv3-tiny: a student learns a frozen teacher's head maps on the same images.

Used to prune the COCO-trained model and fine-tune it on the synthetic city without losing what COCO taught
it (``models.train_detector --distill TEACHER.pt``): the ground-truth loss teaches the city, this term keeps
the student's outputs near the unpruned COCO model's on every image it trains on.

The loss is objectness-scaled output distillation (Mehta & Ozturk, "Object detection at 200 Frames Per
Second", 2018): per prediction (head, anchor, cell), with ``p = sigmoid(teacher objectness)``,

* objectness: ``KL(Bernoulli(p) || Bernoulli(sigmoid(student)))``, at every prediction;
* classes: the same per class, weighted by ``p`` (the teacher's classes matter where it sees an object);
* box: ``p * (|sigmoid(s_xy) - sigmoid(t_xy)|^2 + |s_wh - t_wh|^2)`` on the decoded offsets and log sizes.

Terms are summed over predictions and divided by the batch size, as ``models.loss.YoloLoss`` does, so they
weigh against it the same way for any batch. The Bernoulli KL is the soft-target BCE less the teacher's
entropy: 0 when the student matches, so the logged value says how far apart they are.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from models.loss import split_heads
from models.yolo import Anchors, YoloV3Tiny


def bernoulli_kl(student_logits: torch.Tensor, teacher_prob: torch.Tensor) -> torch.Tensor:
    """Elementwise ``KL(Bernoulli(teacher_prob) || Bernoulli(sigmoid(student_logits)))``."""
    p = teacher_prob.clamp(1e-7, 1.0 - 1e-7)
    entropy = -(p * p.log() + (1.0 - p) * (1.0 - p).log())
    return F.binary_cross_entropy_with_logits(student_logits, p, reduction="none") - entropy


def distillation_loss(student_heads: Sequence[torch.Tensor], teacher_heads: Sequence[torch.Tensor],
                      anchors: Anchors, num_classes: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``(total, {"kd_obj", "kd_cls", "kd_box"})`` of a student's raw heads against a teacher's (same shapes)."""
    if len(student_heads) != len(teacher_heads):
        raise ValueError(f"{len(student_heads)} student heads but {len(teacher_heads)} teacher heads")
    students = split_heads(student_heads, anchors, num_classes)
    teachers = split_heads([t.detach() for t in teacher_heads], anchors, num_classes)
    batch = students[0].shape[0]
    zero = students[0].sum() * 0.0
    terms = {"kd_obj": zero, "kd_cls": zero, "kd_box": zero}
    for s, t in zip(students, teachers):
        if s.shape != t.shape:
            raise ValueError(f"student head {tuple(s.shape)} and teacher head {tuple(t.shape)} differ")
        p_obj = t[..., 4].sigmoid()
        terms["kd_obj"] = terms["kd_obj"] + bernoulli_kl(s[..., 4], p_obj).sum()
        terms["kd_cls"] = terms["kd_cls"] + (bernoulli_kl(s[..., 5:], t[..., 5:].sigmoid()).sum(-1) * p_obj).sum()
        box = (s[..., :2].sigmoid() - t[..., :2].sigmoid()).pow(2).sum(-1) + (s[..., 2:4] - t[..., 2:4]).pow(2).sum(-1)
        terms["kd_box"] = terms["kd_box"] + (box * p_obj).sum()
    terms = {k: v / batch for k, v in terms.items()}
    return sum(terms.values(), zero), {k: v.detach() for k, v in terms.items()}


def check_teacher(teacher: YoloV3Tiny, student: YoloV3Tiny, teacher_names: Sequence[str],
                  student_names: Sequence[str], where: str) -> None:
    """A teacher must predict the student's classes in the student's order with the same anchors."""
    if list(teacher_names) != list(student_names):
        raise ValueError(f"{where}: the teacher's classes {list(teacher_names)} differ from the student's "
                         f"{list(student_names)}")
    if teacher.anchors != student.anchors or tuple(teacher.strides) != tuple(student.strides):
        raise ValueError(f"{where}: the teacher's anchors {teacher.anchors} differ from the student's "
                         f"{student.anchors}")
