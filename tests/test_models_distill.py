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


# ---------------------------------------------------------------------------------------------- unlabelled images


def test_unlabelled_images_add_their_distillation_loss_and_no_label_loss():
    from models.loss import YoloLoss
    from models.train_detector import step_loss

    torch.manual_seed(0)
    teacher, student = YoloV3Tiny(2, SMALL_WIDTHS).eval(), YoloV3Tiny(2, SMALL_WIDTHS).eval()
    criterion = YoloLoss(student.anchors, student.strides, 2)
    images, unlabelled = torch.rand(2, 3, IMGSZ, IMGSZ), torch.rand(3, 3, IMGSZ, IMGSZ)
    targets = torch.tensor([[0, 1, 20.0, 30.0, 16.0, 24.0], [1, 0, 40.0, 40.0, 20.0, 20.0]])
    with torch.no_grad():
        label, label_parts = criterion(student(images), targets)
        kd, _ = distillation_loss(student(images), teacher(images), student.anchors, 2)
        kd_u, _ = distillation_loss(student(unlabelled), teacher(unlabelled), student.anchors, 2)
        total, parts = step_loss(student, criterion, images, targets, teacher=teacher, distill_weight=3.0,
                                 unlabelled=unlabelled)
        other, other_parts = step_loss(student, criterion, images, targets, teacher=teacher, distill_weight=3.0,
                                       unlabelled=torch.rand(3, 3, IMGSZ, IMGSZ))
    assert float(total) == pytest.approx(float(label) + 3.0 * (float(kd) + float(kd_u)), rel=1e-5)
    assert float(parts["kd_unlabelled"]) == pytest.approx(float(kd_u), rel=1e-6)
    for term in ("xy", "wh", "obj", "cls"):  # other unlabelled images: the same label terms to the bit
        assert float(parts[term]) == float(label_parts[term]) == float(other_parts[term])
    assert float(other_parts["kd_unlabelled"]) != float(parts["kd_unlabelled"])
    with pytest.raises(ValueError, match="need a teacher"):
        step_loss(student, criterion, images, targets, unlabelled=unlabelled)


def test_label_weight_scales_the_label_loss_and_zero_leaves_the_teacher_only(tmp_path, capsys):
    from models.loss import YoloLoss
    from models.train_detector import step_loss

    torch.manual_seed(2)
    teacher, student = YoloV3Tiny(2, SMALL_WIDTHS).eval(), YoloV3Tiny(2, SMALL_WIDTHS).eval()
    criterion = YoloLoss(student.anchors, student.strides, 2)
    images = torch.rand(2, 3, IMGSZ, IMGSZ)
    targets = torch.tensor([[0, 1, 20.0, 30.0, 16.0, 24.0], [1, 0, 40.0, 40.0, 20.0, 20.0]])
    with torch.no_grad():
        label, _ = criterion(student(images), targets)
        kd, _ = distillation_loss(student(images), teacher(images), student.anchors, 2)
        only_teacher, parts = step_loss(student, criterion, images, targets, teacher=teacher, distill_weight=2.0,
                                        label_weight=0.0)
        quarter, _ = step_loss(student, criterion, images, targets, teacher=teacher, distill_weight=2.0,
                               label_weight=0.25)
    assert float(label) > 0 and float(parts["obj"]) > 0  # the label terms are still logged
    assert float(only_teacher) == pytest.approx(2.0 * float(kd), rel=1e-5)
    assert float(quarter) == pytest.approx(0.25 * float(label) + 2.0 * float(kd), rel=1e-5)
    with pytest.raises(ValueError, match="label_weight is for distillation"):
        step_loss(student, criterion, images, targets, label_weight=0.0)
    with pytest.raises(SystemExit):
        train_main(["--data", "d.yaml", "--out", str(tmp_path), "--label-weight", "0"])
    assert "--label-weight 0.0 must be >= 0 and, other than 1, needs --distill" in capsys.readouterr().err


def test_a_student_equal_to_its_teacher_learns_nothing_from_unlabelled_images():
    from models.loss import YoloLoss
    from models.train_detector import step_loss

    torch.manual_seed(1)
    teacher = YoloV3Tiny(2, SMALL_WIDTHS).eval()
    student = YoloV3Tiny(2, SMALL_WIDTHS).eval()
    student.load_state_dict(teacher.state_dict())
    criterion = YoloLoss(student.anchors, student.strides, 2)
    _, parts = step_loss(student, criterion, torch.rand(1, 3, IMGSZ, IMGSZ), torch.zeros((0, 6)), teacher=teacher,
                         unlabelled=torch.rand(4, 3, IMGSZ, IMGSZ))
    assert float(parts["kd_unlabelled"]) == pytest.approx(0.0, abs=1e-4)


def test_a_run_with_unlabelled_images_records_them_and_resumes_within_an_epoch_to_the_same_weights(tmp_path):
    data = write_dataset(tmp_path / "ds")
    unlabelled = write_dataset(tmp_path / "unl", n_train=5, n_val=1, seed=3)
    for label in (tmp_path / "unl" / "labels" / "train").iterdir():
        label.unlink()  # unlabelled: background images to the dataset, learnt from the teacher only
    train(data, tmp_path / "teacher", 1, 4, IMGSZ, widths=SMALL_WIDTHS, progress=False)
    teacher = tmp_path / "teacher" / "last.pt"
    kwargs = dict(init_weights=teacher, distill_from=teacher, distill_images=unlabelled, distill_batch=3,
                  progress=False, seed=5)
    train(data, tmp_path / "whole", 1, 4, IMGSZ, **kwargs)
    record = json.loads((tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()[0])
    assert record["kd_unlabelled"] > 0
    _, whole = load_checkpoint(tmp_path / "whole" / "last.pt")
    assert whole["settings"]["distill_images"] == str(unlabelled) and whole["settings"]["distill_batch"] == 3

    # cut after step 1 of 2 (checkpoint_steps 1), resumed: the unlabelled draws continue as they were
    from models import train_detector

    real_save, saves = train_detector.save_checkpoint, []

    def save_then_stop(path, checkpoint):
        real_save(path, checkpoint)
        saves.append(checkpoint.get("step_in_epoch"))
        if checkpoint.get("step_in_epoch") == 1:
            raise KeyboardInterrupt

    train_detector.save_checkpoint = save_then_stop
    try:
        with pytest.raises(KeyboardInterrupt):
            train(data, tmp_path / "cut", 1, 4, IMGSZ, checkpoint_steps=1, **kwargs)
    finally:
        train_detector.save_checkpoint = real_save
    train(data, tmp_path / "cut", 1, 4, IMGSZ, resume=True, checkpoint_steps=1, **kwargs)
    _, cut = load_checkpoint(tmp_path / "cut" / "last.pt")
    for key, value in whole["model"].items():
        torch.testing.assert_close(cut["model"][key], value, rtol=0, atol=0, msg=key)


def test_unlabelled_images_without_a_teacher_are_refused(tmp_path, capsys):
    data = write_dataset(tmp_path / "ds")
    with pytest.raises(ValueError, match="needs distill_from"):
        train(data, tmp_path / "run", 1, 4, IMGSZ, widths=SMALL_WIDTHS, distill_images=data, progress=False)
    with pytest.raises(SystemExit):
        train_main(["--data", str(data), "--out", str(tmp_path / "run"), "--distill-images", str(data)])
    assert "--distill-images needs --distill" in capsys.readouterr().err
