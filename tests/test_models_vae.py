"""Tests of models/vae.py (training, resume, ONNX export) and models/reid.py on a tiny synthetic crops folder.

The folder mimics ``livemap trace export-crops`` output: six objects (three cars, three people), each a
distinct coloured stripe pattern with noise, seen by two vehicles in three frames each, at varying crop
sizes (so the resize rule is exercised). Training is one short run shared by the module (~seconds).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from livemap.features import VaeEncoder
from models.reid import CropsCsvError, evaluate_reid, read_crops_csv
from models.reid import main as reid_main
from models.vae import (
    CHECKPOINT_FILE,
    LOG_FILE,
    CropDataset,
    EncoderMean,
    Vae,
    export_encoder,
    load_checkpoint,
    train_vae,
    vae_loss,
)
from models.vae import main as vae_main
from models.crops import CROPS_CSV_COLUMNS

# object id -> (class, base RGB, stripe RGB, stripe period in px, vertical stripes)
OBJECTS = {
    1: ("car", (220, 30, 30), (250, 250, 250), 6, True),
    2: ("car", (30, 60, 220), (20, 20, 20), 10, False),
    3: ("car", (240, 220, 40), (40, 120, 40), 4, True),
    4: ("person", (40, 200, 90), (200, 40, 200), 8, False),
    5: ("person", (120, 70, 30), (240, 160, 200), 5, True),
    6: ("person", (90, 90, 90), (10, 200, 230), 12, False),
}
VEHICLES = ("veh_a", "veh_b")
FRAMES = (0, 1, 2)


def pattern(obj_id: int, h_px: int, w_px: int, rng: np.random.Generator) -> np.ndarray:
    """Object ``obj_id``'s stripes at ``h_px x w_px`` with a random phase and pixel noise."""
    _, base, stripe, period, vertical = OBJECTS[obj_id]
    coord = np.arange(w_px if vertical else h_px) + rng.integers(0, period)
    on = (coord // (period // 2 or 1)) % 2 == 1
    mask = np.broadcast_to(on[None, :] if vertical else on[:, None], (h_px, w_px))
    image = np.where(mask[..., None], np.array(stripe, float), np.array(base, float))
    image += rng.normal(0.0, 12.0, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def write_crops(root: Path, seed: int = 0) -> Path:
    """An export-crops-like folder: crops/<id>/<vehicle>_<index>.png and crops.csv (36 crops)."""
    rng = np.random.default_rng(seed)
    rows = []
    for vehicle in VEHICLES:
        for index in FRAMES:
            for obj_id, (cls, *_rest) in OBJECTS.items():
                h_px, w_px = (int(rng.integers(40, 80)), int(rng.integers(20, 40))) if cls == "person" \
                    else (int(rng.integers(25, 60)), int(rng.integers(40, 90)))
                rel = Path("crops") / str(obj_id) / f"{vehicle}_{index:06d}.png"
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(root / rel), cv2.cvtColor(pattern(obj_id, h_px, w_px, rng), cv2.COLOR_RGB2BGR))
                rows.append([rel.as_posix(), obj_id, cls, vehicle, index, 0.1 * index, 10.0, 20.0,
                             10.0 + w_px, 20.0 + h_px, 0.9, 12.5])
    with open(root / "crops.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(CROPS_CSV_COLUMNS)
        writer.writerows(rows)
    return root


@pytest.fixture(scope="module")
def crops_dir(tmp_path_factory) -> Path:
    return write_crops(tmp_path_factory.mktemp("crops"))


@pytest.fixture(scope="module")
def trained(crops_dir, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("vae_run")
    result = train_vae(crops_dir, out, epochs=2, batch_size=8, seed=3, device="cpu", progress=False)
    return out, result


@pytest.fixture(scope="module")
def exported(trained, tmp_path_factory) -> tuple[Path, dict]:
    out, result = trained
    model, _ = load_checkpoint(out / CHECKPOINT_FILE)
    path = tmp_path_factory.mktemp("onnx") / "vae_encoder.onnx"
    info = export_encoder(model, path, "test-vae-1", result["training_data_hash"])
    return path, info


# ------------------------------------------------------------------------------------------ model, loss


def test_shapes_and_loss():
    model = Vae()
    x = torch.rand(4, 3, 50, 50)
    with torch.no_grad():
        recon, mu, logvar = model(x)
    assert recon.shape == x.shape and mu.shape == logvar.shape == (4, 25)
    assert float(recon.min()) > 0.0 and float(recon.max()) < 1.0  # sigmoid
    loss = vae_loss(recon, x, mu, logvar)
    assert loss.ndim == 0 and torch.isfinite(loss)
    # KL vanishes at the prior; the loss is then the per-image BCE sum.
    zeros = torch.zeros(4, 25)
    bce = torch.nn.functional.binary_cross_entropy(recon, x, reduction="sum") / 4
    assert torch.allclose(vae_loss(recon, x, zeros, zeros), bce)
    assert float(vae_loss(recon, x, mu + 3.0, logvar, beta=1.0)) > float(vae_loss(recon, x, mu + 3.0, logvar, beta=0.0))


# ---------------------------------------------------------------------------------------------- training


def test_training_runs_and_loss_decreases(trained):
    out, result = trained
    history = result["history"]
    assert [h["epoch"] for h in history] == [1, 2]
    assert history[1]["loss"] < history[0]["loss"]
    assert all(np.isfinite(h["reconstruction"]) and h["kl"] >= 0 for h in history)
    assert (out / CHECKPOINT_FILE).is_file()
    assert [json.loads(line)["epoch"] for line in (out / LOG_FILE).read_text().splitlines()] == [1, 2]
    assert result["crops"] == len(VEHICLES) * len(FRAMES) * len(OBJECTS)


def test_resume_continues_from_checkpoint_and_matches_one_run(crops_dir, trained, tmp_path):
    out, _ = trained
    resumed_dir = tmp_path / "resumed"
    resumed_dir.mkdir()
    (resumed_dir / CHECKPOINT_FILE).write_bytes((out / CHECKPOINT_FILE).read_bytes())
    result = train_vae(crops_dir, resumed_dir, epochs=3, batch_size=8, seed=3, device="cpu", progress=False)
    assert result["start_epoch"] == 2 and result["epoch"] == 3
    assert [h["epoch"] for h in result["history"]] == [1, 2, 3]
    _, ckpt = load_checkpoint(resumed_dir / CHECKPOINT_FILE)
    assert ckpt["epoch"] == 3
    # Already at the target: nothing runs.
    again = train_vae(crops_dir, resumed_dir, epochs=3, batch_size=8, seed=3, device="cpu", progress=False)
    assert again["start_epoch"] == 3 and len(again["history"]) == 3

    # 2 + 1 resumed epochs give the weights of 3 epochs in one run (per-epoch seeded RNGs).
    straight = train_vae(crops_dir, tmp_path / "straight", epochs=3, batch_size=8, seed=3, device="cpu",
                         progress=False)
    assert straight["history"][-1]["loss"] == pytest.approx(result["history"][-1]["loss"], rel=1e-5)
    a, _ = load_checkpoint(resumed_dir / CHECKPOINT_FILE)
    b, _ = load_checkpoint(tmp_path / "straight" / CHECKPOINT_FILE)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.allclose(pa.float(), pb.float(), atol=1e-5), name


def test_resume_refuses_other_settings(crops_dir, trained, tmp_path):
    out, _ = trained
    (tmp_path / CHECKPOINT_FILE).write_bytes((out / CHECKPOINT_FILE).read_bytes())
    with pytest.raises(ValueError, match="other settings"):
        train_vae(crops_dir, tmp_path, epochs=3, batch_size=4, seed=3, device="cpu", progress=False)


# ------------------------------------------------------------------------------------------------ export


def test_export_loads_in_vae_encoder_and_matches_torch(trained, exported, crops_dir):
    out, result = trained
    path, info = exported
    assert info["max_abs_diff"] <= 1e-4
    encoder = VaeEncoder(path, providers=["CPUExecutionProvider"])
    assert (encoder.input_width_px, encoder.input_height_px, encoder.latent_dim) == (50, 50, 25)
    assert encoder.version == "test-vae-1" and encoder.feature_nbytes == 100
    assert encoder.normalisation == {"scale": 1.0 / 255.0, "mean": [0.0] * 3, "std": [1.0] * 3}

    import onnx

    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["livemap.training_data_hash"] == result["training_data_hash"]

    model, _ = load_checkpoint(out / CHECKPOINT_FILE)
    wrapper = EncoderMean(model).eval()
    dataset = CropDataset(crops_dir, progress=False)
    crops = [cv2.cvtColor(cv2.imread(str(r.path)), cv2.COLOR_BGR2RGB) for r in dataset.records[:5]]
    for batch in (crops[:1], crops):  # dynamic N
        features = encoder.extract(batch)
        with torch.no_grad():
            expected = wrapper(torch.from_numpy(encoder.preprocess(batch))).numpy()
            # The training dataset's preprocessing is the encoder's.
            from_dataset = wrapper(torch.stack([dataset[i] for i in range(len(batch))])).numpy()
        assert features.shape == (len(batch), 25)
        np.testing.assert_allclose(features, expected, atol=1e-4, rtol=0)
        np.testing.assert_allclose(features, from_dataset, atol=1e-4, rtol=0)


def test_export_cli(trained, tmp_path, capsys):
    out, _ = trained
    target = tmp_path / "cli.onnx"
    assert vae_main(["export", "--checkpoint", str(out / CHECKPOINT_FILE), "--out", str(target)]) == 0
    assert VaeEncoder(target, providers=["CPUExecutionProvider"]).version.startswith("vae-")
    assert vae_main(["export", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(target)]) == 2
    assert "missing.pt" in capsys.readouterr().err


# -------------------------------------------------------------------------------------------------- reid


def test_reid_vae_beats_chance(crops_dir, exported, tmp_path, capsys):
    path, _ = exported
    report = evaluate_reid(crops_dir, path, max_queries=100, progress=False)
    n = len(VEHICLES) * len(FRAMES) * len(OBJECTS)
    assert report["crops"] == n and report["objects"] == len(OBJECTS) and report["queries"] == n
    for block in (report, report["cross_vehicle"]):
        for feature in ("vae", "orb", "chance"):
            assert 0.0 <= block[feature]["rank1"] <= 1.0 and 0.0 <= block[feature]["mAP"] <= 1.0
    # Per query: 15 same-class candidates outside its frame, 5 of them the same object.
    assert report["chance"]["rank1"] == pytest.approx(1 / 3)
    assert report["mean_candidates_per_query"] == 15
    assert report["vae"]["rank1"] > report["chance"]["rank1"] + 0.2
    assert report["vae"]["mAP"] > report["chance"]["mAP"]
    assert report["cross_vehicle"]["queries"] == n
    assert report["bytes_per_object"]["vae"] == 100 and report["bytes_per_object"]["orb"] >= 0

    # With a time gap wider than the clip, any_view keeps only the other vehicle's views of the object.
    gapped = evaluate_reid(crops_dir, path, max_queries=100, min_gap_s=10.0, progress=False)
    assert gapped["mean_candidates_per_query"] == 13 and gapped["queries"] == n
    assert gapped["chance"]["rank1"] == pytest.approx(3 / 13)

    json_path = tmp_path / "reid.json"
    assert reid_main(["--crops", str(crops_dir), "--vae", str(path), "--json", str(json_path), "--no-progress",
                      "--max-queries", "5"]) == 0
    assert json.loads(json_path.read_text())["queries"] == 5
    assert "rank-1" in capsys.readouterr().out


# ----------------------------------------------------------------------------------------- malformed CSV


def _rewrite_csv(crops_dir: Path, target: Path, edit) -> Path:
    with open(crops_dir / "crops.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    target.mkdir()
    with open(target / "crops.csv", "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh).writerows(edit(rows))
    return target / "crops.csv"


def test_missing_column_names_file_and_line(crops_dir, tmp_path):
    drop = CROPS_CSV_COLUMNS.index("distance_m")
    csv_path = _rewrite_csv(crops_dir, tmp_path / "bad", lambda rows: [r[:drop] + r[drop + 1:] for r in rows])
    with pytest.raises(CropsCsvError) as info:
        read_crops_csv(csv_path.parent)
    assert str(csv_path) in str(info.value) and "line 1" in str(info.value) and "distance_m" in str(info.value)
    with pytest.raises(CropsCsvError, match="distance_m"):  # training reads through the same checks
        train_vae(csv_path.parent, tmp_path / "run", epochs=1, device="cpu", progress=False)


@pytest.mark.parametrize("column, value", [("t_s", "0.1s"), ("object_id", "7.5"), ("u0", "nan")])
def test_bad_number_names_file_line_and_column(crops_dir, tmp_path, column, value):
    bad_line = 5  # the header is line 1

    def edit(rows):
        rows[bad_line - 1][CROPS_CSV_COLUMNS.index(column)] = value
        return rows

    csv_path = _rewrite_csv(crops_dir, tmp_path / "bad", edit)
    with pytest.raises(CropsCsvError) as info:
        read_crops_csv(csv_path.parent)
    message = str(info.value)
    assert str(csv_path) in message and f"line {bad_line}:" in message and column in message and value in message


def test_missing_crop_file_names_csv_line(crops_dir, tmp_path):
    csv_path = _rewrite_csv(crops_dir, tmp_path / "bad", lambda rows: rows)  # the PNGs are not copied
    with pytest.raises(CropsCsvError, match=r"crops\.csv, line 2: crop .* cannot be read"):
        CropDataset(csv_path.parent, progress=False)


def test_train_cli(crops_dir, tmp_path, capsys):
    out = tmp_path / "cli_run"
    assert vae_main(["train", "--crops", str(crops_dir), "--out", str(out), "--epochs", "1", "--batch-size", "16",
                     "--seed", "1", "--device", "cpu", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["epoch"] == 1 and (out / CHECKPOINT_FILE).is_file()
