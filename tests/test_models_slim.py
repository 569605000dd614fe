"""Slimming rounds (models.slim) and the size/speed profile (models.profile) on a tiny detector."""

from __future__ import annotations

import json

import pytest
import torch

from models.profile import count_flops
from models.slim import format_table, slim, threshold_for_budget
from models.slimming import abs_gammas, prune, prune_to_widths
from models.train_detector import data_hash, load_checkpoint, train
from models.yolo import YoloV3Tiny, count_parameters
from test_models_train import IMGSZ, NAMES, SMALL_WIDTHS, one_thread, write_dataset  # noqa: F401 (autouse fixture)


def spread_gammas(model: YoloV3Tiny, seed: int = 0) -> YoloV3Tiny:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, block in model.conv_blocks():
            if block.bn is not None:
                block.bn.weight.copy_(torch.rand(block.bn.weight.shape, generator=generator))
    return model


def test_threshold_for_budget_is_the_least_pruning_within_the_budget():
    model = spread_gammas(YoloV3Tiny(2, SMALL_WIDTHS))
    full = count_parameters(model)
    for fraction in (0.7, 0.3, 0.1):
        budget = int(full * fraction)
        threshold = threshold_for_budget(model, budget)
        assert count_parameters(prune(model, threshold)[0]) <= budget
        ordered = torch.unique(torch.cat(list(abs_gammas(model).values())))
        below = ordered[ordered < threshold]
        if len(below):  # the next smaller threshold keeps more and breaks the budget
            assert count_parameters(prune(model, float(below[-1]))[0]) > budget
    with pytest.raises(ValueError, match="exceeds"):
        threshold_for_budget(model, 10)
    budget = int(full * 0.3)
    rounded = prune(model, threshold_for_budget(model, budget, channel_multiple=8), channel_multiple=8)[0]
    assert count_parameters(rounded) <= budget
    assert all(w % 8 == 0 or w == SMALL_WIDTHS[i] for i, w in enumerate(rounded.widths.values()))


def test_pruning_to_widths_keeps_each_layers_largest_scales_and_computes_what_they_computed():
    model = spread_gammas(YoloV3Tiny(2, SMALL_WIDTHS)).eval()
    widths = [max(1, w // 2) for w in SMALL_WIDTHS]
    pruned, kept = prune_to_widths(model, widths)
    assert list(pruned.widths.values()) == widths
    for (i, gamma), width in zip(abs_gammas(model).items(), widths):
        assert kept[i].tolist() == sorted(torch.topk(gamma, width).indices.tolist())
    full, _ = prune_to_widths(model, SMALL_WIDTHS)
    x = torch.rand(1, 3, IMGSZ, IMGSZ)
    with torch.no_grad():
        for a, b in zip(full.eval()(x), model(x)):
            assert torch.allclose(a, b)  # keeping every channel changes nothing
    with pytest.raises(ValueError, match="need 11 widths"):
        prune_to_widths(model, widths[:-1])
    with pytest.raises(ValueError, match=f"width {SMALL_WIDTHS[0] + 1} of layer 0: must be within"):
        prune_to_widths(model, [SMALL_WIDTHS[0] + 1] + widths[1:])


def test_the_command_cuts_one_round_to_the_widths_given(tmp_path, capsys):
    from models.slim import main

    data = write_dataset(tmp_path / "ds", n_train=8, n_val=4, seed=3)
    train(data, tmp_path / "base", epochs=1, batch_size=4, input_size=IMGSZ, seed=0, device="cpu",
          widths=SMALL_WIDTHS, progress=False)
    widths = [max(1, w // 2) for w in SMALL_WIDTHS]
    args = ["--data", str(data), "--base", str(tmp_path / "base" / "last.pt"), "--out", str(tmp_path / "slim"),
            "--epochs", "1", "--batch", "4", "--imgsz", str(IMGSZ), "--threads", "1", "--no-progress"]
    assert main(args + ["--rounds", "1", "--widths", ",".join(map(str, widths))]) == 0
    model, _ = load_checkpoint(tmp_path / "slim" / "round1" / "last.pt")
    assert list(model.widths.values()) == widths
    for bad, message in ((["--rounds", "2", "--widths", "8,8"], "--widths cuts in one round; got --rounds 2"),
                         (["--rounds", "1", "--widths", "8,x"], "--widths '8,x': not comma-separated integers")):
        with pytest.raises(SystemExit):
            main(args + bad)
        assert message in capsys.readouterr().err


def test_flops_follow_the_widths_and_the_input_size():
    wide, narrow = YoloV3Tiny(2, SMALL_WIDTHS), YoloV3Tiny(2, [w // 2 for w in SMALL_WIDTHS])
    assert count_flops(narrow, (64, 64)) < count_flops(wide, (64, 64))
    assert count_flops(wide, (128, 64)) == pytest.approx(2 * count_flops(wide, (64, 64)), rel=0.02)
    # the full 10-class model: 2.73 G multiply-adds at 416 x 416 (counted in test_models_yolo), 2 FLOPs each
    assert count_flops(YoloV3Tiny(10), (416, 416)) == pytest.approx(2 * 2.73e9, rel=0.01)


def test_rounds_prune_to_the_target_report_every_stage_and_resume(tmp_path):
    data = write_dataset(tmp_path / "ds", n_train=8, n_val=4, seed=3)
    train(data, tmp_path / "base", epochs=2, batch_size=4, input_size=IMGSZ, seed=0, device="cpu",
          sparsity_l1=1e-3, widths=SMALL_WIDTHS, progress=False)
    base = tmp_path / "base" / "best.pt"
    report = slim(data, base, tmp_path / "slim", test=data, target_fraction=0.25, rounds=2, epochs=1, batch=4,
                  imgsz=IMGSZ, latency_runs=3, final_epochs=2, progress=False)
    stages = [r["stage"] for r in report["rows"]]
    assert stages == ["unpruned", "round 1 pruned", "round 1 fine-tuned", "round 2 pruned", "round 2 fine-tuned",
                      "round 2 fine-tuned to 2 epochs"]
    assert load_checkpoint(tmp_path / "slim" / "round2" / "last.pt")[1]["epoch"] == 2
    fractions = [r["parameter_fraction"] for r in report["rows"]]
    assert fractions[0] == 1.0 and fractions[1] <= 0.25 ** 0.5 and fractions[-1] <= 0.25
    assert fractions[-1] == fractions[-2]  # fine-tuning keeps the pruned widths
    for row in report["rows"]:
        assert row["gflops"] > 0 and row["latency_ms_p50"] > 0
        assert 0.0 <= row["val_map50"] <= 1.0 and 0.0 <= row["test_map50"] <= 1.0
    final, checkpoint = load_checkpoint(report["final"])
    assert count_parameters(final) == report["rows"][-1]["parameters"] and checkpoint["names"] == NAMES
    assert "round 2 fine-tuned" in format_table(report)

    again = slim(data, base, tmp_path / "slim", target_fraction=0.25, rounds=2, epochs=1, batch=4, imgsz=IMGSZ,
                 latency_runs=3, final_epochs=2, progress=False)  # every round is done: nothing is redone
    assert [r["stage"] for r in again["rows"]] == stages
    assert json.loads((tmp_path / "slim" / "slimming.json").read_text())["final"] == report["final"]

    # a continuation on more data: its row names that data, and the checkpoint carries its hash
    more = write_dataset(tmp_path / "more", n_train=12, n_val=4, seed=4)
    longer = slim(more, base, tmp_path / "slim", target_fraction=0.25, rounds=2, epochs=1, batch=4, imgsz=IMGSZ,
                  latency_runs=3, final_epochs=3, progress=False)
    assert [r["stage"] for r in longer["rows"]] == stages + ["round 2 fine-tuned to 3 epochs"]
    assert {r["data"] for r in longer["rows"][:-1]} == {str(data)} and longer["rows"][-1]["data"] == str(more)
    assert load_checkpoint(tmp_path / "slim" / "round2" / "last.pt")[1]["data_hash"] == data_hash(more)


@pytest.mark.slow  # two rounds of training (18 s); the width rules' arithmetic is tested above in the default suite
def test_width_rules_shape_only_the_last_round(tmp_path):
    data = write_dataset(tmp_path / "ds", n_train=8, n_val=4, seed=3)
    train(data, tmp_path / "base", epochs=1, batch_size=4, input_size=IMGSZ, seed=0, device="cpu",
          sparsity_l1=1e-3, widths=SMALL_WIDTHS, progress=False)
    report = slim(data, tmp_path / "base" / "best.pt", tmp_path / "slim", target_fraction=0.25, rounds=2, epochs=1,
                  batch=4, imgsz=IMGSZ, latency_runs=3, channel_multiple=8, min_fraction=0.3, progress=False)
    rows = {r["stage"]: r for r in report["rows"]}
    first, last = rows["round 1 pruned"]["widths"], rows["round 2 pruned"]["widths"]
    plain = prune(load_checkpoint(tmp_path / "base" / "best.pt")[0],
                  load_checkpoint(tmp_path / "slim" / "round1" / "pruned.pt")[1]["threshold"])[0]
    assert first == list(plain.widths.values())  # round 1: the threshold alone
    assert last != first
    for before, after in zip(first, last):
        assert after == before or (after % 8 == 0 and after >= 0.3 * before)


@pytest.mark.parametrize("flags,named", [(["--min-fraction", "1.5"], "--min-fraction"),
                                         (["--channel-multiple", "0"], "--channel-multiple"),
                                         (["--repeat-threshold", "0"], "--repeat-threshold"),
                                         (["--distill-images", "d.yaml"], "--distill-images needs --distill"),
                                         (["--sparsity-gamma-lr", "0"], "--sparsity-gamma-lr 0.0 must be positive"),
                                         (["--sparsity-gamma-lr", "1e-2", "--sparsity-l1", "0"],
                                          "needs --sparsity-l1 > 0")])
def test_cli_refuses_bad_values(tmp_path, capsys, flags, named):
    from models.slim import main
    with pytest.raises(SystemExit) as exc:
        main(["--data", str(tmp_path / "d.yaml"), "--base", str(tmp_path / "b.pt"), "--out", str(tmp_path), *flags])
    assert exc.value.code == 2 and named in capsys.readouterr().err


def test_the_command_slims_with_distillation_and_the_label_weight_in_every_fine_tune(tmp_path):
    from models.slim import main

    data = write_dataset(tmp_path / "ds", n_train=8, n_val=4, seed=3)
    train(data, tmp_path / "base", epochs=1, batch_size=4, input_size=IMGSZ, seed=0, device="cpu",
          sparsity_l1=1e-3, widths=SMALL_WIDTHS, progress=False)
    teacher = tmp_path / "base" / "last.pt"
    assert main(["--data", str(data), "--base", str(teacher), "--out", str(tmp_path / "slim"), "--target-fraction",
                 "0.25", "--rounds", "2", "--epochs", "1", "--batch", "4", "--imgsz", str(IMGSZ), "--distill",
                 str(teacher), "--distill-weight", "0.5", "--threads", "1", "--checkpoint-steps", "1",
                 "--also-eval", str(data), "--distill-images", str(data), "--distill-batch", "2", "--freeze", "3",
                 "--sparsity-l1", "0.5", "--sparsity-gamma-lr", "0.01", "--label-weight", "0.5", "--no-progress"]) == 0
    rows = json.loads((tmp_path / "slim" / "slimming.json").read_text())["rows"]
    assert [r["also_map50"] for r in rows] == [r["val_map50"] for r in rows]  # the same split, measured twice
    for r in (1, 2):
        _, ckpt = load_checkpoint(tmp_path / "slim" / f"round{r}" / "last.pt")
        assert ckpt["settings"]["distill_from"] == str(teacher) and ckpt["settings"]["distill_weight"] == 0.5
        assert ckpt["settings"]["label_weight"] == 0.5
        assert ckpt["settings"]["distill_images"] == str(data) and ckpt["settings"]["freeze"] == 3
        assert ckpt["settings"]["sparsity_gamma_lr"] == (0.01 if r == 1 else None)  # proximal in round 1 only
        pruned = load_checkpoint(tmp_path / "slim" / f"round{r}" / "pruned.pt")[1]["model"]
        assert torch.equal(ckpt["model"]["layers.0.conv.weight"], pruned["layers.0.conv.weight"])  # frozen
        record = json.loads((tmp_path / "slim" / f"round{r}" / "metrics.jsonl").read_text().splitlines()[-1])
        assert record["kd_obj"] > 0 and record["kd_unlabelled"] > 0 and ("l1" in record) == (r == 1)  # the penalty in every round but the last
        assert record["also_map50"] == record["val_map50"]
