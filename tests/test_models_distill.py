"""Knowledge distillation (models.distill) and the trainer's --distill: hand-computed loss values, the
teacher checks, and a distilled run that records its terms."""

from __future__ import annotations

import json
import math

import pytest

torch = pytest.importorskip("torch")

from models.distill import bernoulli_kl, check_teacher, distillation_loss  # noqa: E402
from models.train_detector import load_checkpoint, main as train_main, train  # noqa: E402
from models.yolo import YoloV3Tiny  # noqa: E402
from test_models_train import IMGSZ, NAMES, SMALL_WIDTHS, one_thread, write_dataset  # noqa: F401,E402 (fixture)

ONE_ANCHOR = (((10.0, 10.0),), ((5.0, 5.0),))


def head(tx, ty, tw, th, obj, *classes) -> torch.Tensor:
    """A (1, 5 + C, 1, 1) head map: one anchor, one cell."""
    return torch.tensor([tx, ty, tw, th, obj, *classes], dtype=torch.float32).view(1, -1, 1, 1)


def test_bernoulli_kl_is_zero_at_the_teacher_and_matches_the_formula():
    assert float(bernoulli_kl(torch.tensor(0.0), torch.tensor(0.5))) == pytest.approx(0.0, abs=1e-6)
    # student sigmoid(log 3) = 0.75 against teacher 0.5: 0.5 ln(0.5/0.75) + 0.5 ln(0.5/0.25)
    expected = 0.5 * math.log(0.5 / 0.75) + 0.5 * math.log(0.5 / 0.25)
    assert float(bernoulli_kl(torch.tensor(math.log(3.0)), torch.tensor(0.5))) == pytest.approx(expected, rel=1e-5)


def test_distillation_terms_by_hand():
    teacher = [head(0.0, 0.0, 0.5, -0.5, 0.0, 0.0), head(0.0, 0.0, 0.0, 0.0, -20.0, 0.0)]
    same, parts = distillation_loss(teacher, teacher, ONE_ANCHOR, 1)
    assert float(same) == pytest.approx(0.0, abs=1e-5)

    student = [head(math.log(3.0), 0.0, 0.0, 0.0, math.log(3.0), math.log(3.0)),
               head(0.0, 0.0, 0.0, 0.0, -20.0, 0.0)]
    total, parts = distillation_loss(student, teacher, ONE_ANCHOR, 1)
    kl = 0.5 * math.log(0.5 / 0.75) + 0.5 * math.log(0.5 / 0.25)
    p_obj = 0.5  # the teacher's objectness in the first head; the second head's is ~0 and matches
    assert float(parts["kd_obj"]) == pytest.approx(kl, rel=1e-4)
    assert float(parts["kd_cls"]) == pytest.approx(p_obj * kl, rel=1e-4)
    box = (0.75 - 0.5) ** 2 + 0.5 ** 2 + 0.5 ** 2  # sigmoid(tx) 0.75 vs 0.5; tw 0 vs 0.5; th 0 vs -0.5
    assert float(parts["kd_box"]) == pytest.approx(p_obj * box, rel=1e-4)
    assert float(total) == pytest.approx(kl + p_obj * kl + p_obj * box, rel=1e-4)


def test_distillation_is_per_image_and_pulls_the_student_towards_the_teacher():
    torch.manual_seed(0)
    teacher, student = YoloV3Tiny(2, SMALL_WIDTHS).eval(), YoloV3Tiny(2, SMALL_WIDTHS).eval()  # batch-norm: eval
    x = torch.rand(2, 3, IMGSZ, IMGSZ)
    with torch.no_grad():
        t = teacher(x)
    with torch.no_grad():
        one, _ = distillation_loss(student(x[:1]), [h[:1] for h in t], student.anchors, 2)
        both, _ = distillation_loss(student(x), t, student.anchors, 2)
        second, _ = distillation_loss(student(x[1:]), [h[1:] for h in t], student.anchors, 2)
    assert float(both) == pytest.approx((float(one) + float(second)) / 2, rel=1e-4)  # divided by the batch

    opt = torch.optim.SGD(student.parameters(), lr=1e-3)
    before = float(both)
    for _ in range(5):
        loss, _ = distillation_loss(student(x), t, student.anchors, 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        assert float(distillation_loss(student(x), t, student.anchors, 2)[0]) < before


def test_a_teacher_of_other_classes_or_anchors_is_refused():
    a = YoloV3Tiny(2, SMALL_WIDTHS)
    with pytest.raises(ValueError, match="t.pt: the teacher's classes \\['person', 'car'\\] differ"):
        check_teacher(a, a, ["person", "car"], ["car", "person"], "t.pt")
    other = YoloV3Tiny(2, SMALL_WIDTHS, ONE_ANCHOR)
    with pytest.raises(ValueError, match="t.pt: the teacher's anchors"):
        check_teacher(other, a, NAMES, NAMES, "t.pt")


def test_a_distilled_run_records_its_terms_and_resumes(tmp_path):
    data = write_dataset(tmp_path / "ds")
    train(data, tmp_path / "teacher", 1, 4, IMGSZ, widths=SMALL_WIDTHS, progress=False)
    teacher = tmp_path / "teacher" / "last.pt"
    train(data, tmp_path / "kd", 1, 4, IMGSZ, init_weights=teacher, distill_from=teacher, distill_weight=2.0,
          progress=False)
    record = json.loads((tmp_path / "kd" / "metrics.jsonl").read_text().splitlines()[0])
    assert {"kd_obj", "kd_cls", "kd_box"} <= set(record)
    _, ckpt = load_checkpoint(tmp_path / "kd" / "last.pt")
    assert ckpt["settings"]["distill_from"] == str(teacher) and ckpt["settings"]["distill_weight"] == 2.0
    train(data, tmp_path / "kd", 2, 4, IMGSZ, resume=True, distill_from=teacher, distill_weight=2.0, progress=False)
    assert len((tmp_path / "kd" / "metrics.jsonl").read_text().splitlines()) == 2


def test_the_command_refuses_a_missing_teacher(tmp_path, capsys):
    with pytest.raises(SystemExit):
        train_main(["--data", "d.yaml", "--out", str(tmp_path), "--distill", str(tmp_path / "none.pt")])
    assert f"--distill {tmp_path / 'none.pt'}: file does not exist" in capsys.readouterr().err
