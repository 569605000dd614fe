"""models.onnx_import: an exported detector (folded batch norm, zero padding channels) comes back as the torch
model it was, fine-tunes from there, and anything else is refused naming the file."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
for _module in ("onnx", "onnxscript", "onnxruntime", "pycocotools"):
    pytest.importorskip(_module)

import onnx  # noqa: E402

from livemap.onnx_model import ModelError  # noqa: E402
from models.export import export_detector, main as export_main  # noqa: E402
from models.onnx_import import calibrate_batch_norms, load_exported_detector  # noqa: E402
from models.slimming import pad_channels  # noqa: E402
from models.train_detector import load_checkpoint, train  # noqa: E402
from models.yolo import YoloV3Tiny, count_parameters  # noqa: E402
from test_models_train import IMGSZ, NAMES, SMALL_WIDTHS, one_thread, write_dataset  # noqa: F401,E402 (fixture)

ODD_WIDTHS = [5, 8, 12, 16, 20, 24, 40, 12, 24, 9, 28]  # off every multiple of 8, so padding adds channels


def trained_like(widths=ODD_WIDTHS, seed: int = 0) -> YoloV3Tiny:
    """A model whose batch norms are not the identity (scales of both signs, shifts, running statistics)."""
    torch.manual_seed(seed)
    model = YoloV3Tiny(len(NAMES), widths)
    with torch.no_grad():
        for _, block in model.conv_blocks():
            if block.bn is not None:
                n = block.bn.num_features
                block.bn.weight.copy_(torch.randn(n))
                block.bn.bias.copy_(0.3 * torch.randn(n))
                block.bn.running_mean.copy_(0.2 * torch.randn(n))
                block.bn.running_var.copy_(0.5 + torch.rand(n))
    return model.eval()


def export(model: YoloV3Tiny, path, size=(IMGSZ, IMGSZ)):
    return export_detector(model, path, NAMES, size, version="test", training_data_hash="0" * 64)


def onnx_outputs(path, x: torch.Tensor) -> list[np.ndarray]:
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"images": x.numpy()})


def test_a_padded_export_comes_back_at_its_pruned_widths_computing_the_same(tmp_path):
    original = trained_like()
    padded = pad_channels(original, 8)
    assert list(padded.widths.values()) != ODD_WIDTHS
    path = export(padded, tmp_path / "padded.onnx")
    model, meta = load_exported_detector(path)
    assert list(model.widths.values()) == ODD_WIDTHS and count_parameters(model) == count_parameters(original)
    assert list(meta.classes) == NAMES and model.anchors == original.anchors and not model.training
    x = torch.rand(2, 3, IMGSZ, IMGSZ)
    with torch.no_grad():
        for got, want in zip(model(x), original(x)):
            assert torch.allclose(got, want, atol=1e-4, rtol=1e-4)
    for got, want in zip(model(x[:1]), onnx_outputs(path, x[:1])):
        np.testing.assert_allclose(got.detach().numpy(), want, atol=1e-4, rtol=1e-4)


def test_calibration_keeps_the_function_and_makes_training_mode_agree(tmp_path):
    model, _ = load_exported_detector(export(trained_like(seed=1), tmp_path / "m.onnx"))
    x = torch.rand(4, 3, IMGSZ, IMGSZ)
    with torch.no_grad():
        before = model(x)
        assert calibrate_batch_norms(model, [x[:2], x[2:]]) == 4
        after = model(x)
        model.train()
        # on the images it was calibrated on, batch statistics are the running ones: training mode computes
        # what eval mode does (without calibration the identity norms would rescale every layer)
        in_training = model(x)
    for b, a, t in zip(before, after, in_training):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4) and torch.allclose(t, b, atol=1e-3, rtol=1e-3)
    bn = model.layers[0].bn
    assert not torch.allclose(bn.running_mean, torch.zeros_like(bn.running_mean))
    with pytest.raises(ValueError, match="no images"):
        calibrate_batch_norms(model, [])


def test_training_starts_from_an_exported_detector(tmp_path):
    data = write_dataset(tmp_path / "ds", n_train=16, n_val=4, seed=2)
    train(data, tmp_path / "first", epochs=20, batch_size=8, input_size=IMGSZ, lr=3e-3, seed=2, device="cpu",
          widths=SMALL_WIDTHS, progress=False)
    first, first_checkpoint = load_checkpoint(tmp_path / "first" / "best.pt")
    path = tmp_path / "first.onnx"  # as a user would: the export command, padded like the shipped model
    assert export_main(["--checkpoint", str(tmp_path / "first" / "best.pt"), "--out", str(path),
                        "--version", "test", "--pad-channels", "16"]) == 0
    summary = train(data, tmp_path / "again", epochs=1, batch_size=8, input_size=IMGSZ, lr=1e-4, seed=2,
                    device="cpu", init_weights=path, progress=False)
    again, checkpoint = load_checkpoint(tmp_path / "again" / "last.pt")
    assert again.widths == first.widths  # the file has 16 where they have 8: the padding came off
    assert checkpoint["settings"]["init_weights"] == str(path)
    # one epoch at a small rate from the imported model keeps what it had learned (a fresh start scores ~0)
    assert summary["best_map50"] > 0.5 * first_checkpoint["best_map50"] > 0


def test_files_that_are_not_our_detector_are_refused_naming_the_file(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        load_exported_detector(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a protobuf at all")
    with pytest.raises(ModelError, match="junk.onnx"):
        load_exported_detector(tmp_path / "junk.onnx")
    path = export(trained_like(), tmp_path / "m.onnx")
    proto = onnx.load(path)
    del proto.metadata_props[:]
    onnx.save(proto, tmp_path / "bare.onnx")
    with pytest.raises(ModelError, match=r"bare\.onnx.*livemap\.kind"):
        load_exported_detector(tmp_path / "bare.onnx")
    proto = onnx.load(path)
    next(t for t in proto.graph.initializer if t.name == "layers.4.conv.weight").name = "renamed"
    onnx.save(proto, tmp_path / "renamed.onnx")
    with pytest.raises(ModelError, match=r"renamed\.onnx: no initializer 'layers\.4\.conv\.weight'"):
        load_exported_detector(tmp_path / "renamed.onnx")


def test_the_export_command_refuses_a_missing_checkpoint(tmp_path, capsys):
    with pytest.raises(SystemExit):
        export_main(["--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "m.onnx"), "--version", "1"])
    assert "nope.pt: file does not exist" in capsys.readouterr().err and not (tmp_path / "m.onnx").exists()
