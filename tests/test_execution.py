"""Execution providers from the configuration (``livemap.onnx_model.providers_from_config``), the engine cache
folder, and the GPU check (``bench/bench_gpu.py``): its skip without a GPU, its comparison, and the check itself
where a GPU is."""

from __future__ import annotations

import importlib.util
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from livemap.config import SHIPPED_MODELS_DIR, ExecutionConfig
from livemap.onnx_model import ModelError, describe_providers, open_session, providers_from_config

ROOT = Path(__file__).resolve().parent.parent


def bench_gpu():
    spec = importlib.util.spec_from_file_location("bench_gpu", ROOT / "bench" / "bench_gpu.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def cuda_session_works() -> bool:
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        return False
    session, _ = open_session(SHIPPED_MODELS_DIR / "detector.onnx", ["CUDAExecutionProvider"], logging.getLogger())
    return session.get_providers()[0] == "CUDAExecutionProvider"


def test_providers_with_their_options():
    execution = ExecutionConfig(providers=["tensorrt", "cuda", "cpu"], device_id=1, tensorrt_fp16=True,
                                tensorrt_engine_cache=Path("/var/cache/livemap/tensorrt"))
    assert providers_from_config(execution) == [
        ("TensorrtExecutionProvider", {"device_id": 1, "trt_fp16_enable": True, "trt_engine_cache_enable": True,
                                       "trt_engine_cache_path": "/var/cache/livemap/tensorrt",
                                       "trt_timing_cache_enable": True,
                                       "trt_timing_cache_path": "/var/cache/livemap/tensorrt"}),
        ("CUDAExecutionProvider", {"device_id": 1}),
        "CPUExecutionProvider",
    ]
    no_cache = providers_from_config(ExecutionConfig(providers=["tensorrt"], tensorrt_fp16=False))
    assert no_cache == [("TensorrtExecutionProvider", {"device_id": 0, "trt_fp16_enable": False})]
    assert providers_from_config(ExecutionConfig(providers=["cpu"])) == ["CPUExecutionProvider"]
    assert describe_providers(providers_from_config(ExecutionConfig(providers=["cuda", "cpu"]))) == \
        "[CUDAExecutionProvider {device_id: 0}, CPUExecutionProvider]"


def test_an_engine_cache_that_cannot_be_made_is_named(tmp_path, monkeypatch):
    import onnxruntime as ort

    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["TensorrtExecutionProvider", "CPUExecutionProvider"])
    providers = providers_from_config(ExecutionConfig(providers=["tensorrt", "cpu"],
                                                      tensorrt_engine_cache=blocker / "trt"))
    model = SHIPPED_MODELS_DIR / "detector.onnx"
    with pytest.raises(ModelError, match=rf"{model}: TensorRT engine cache {blocker / 'trt'}: cannot create it"):
        open_session(model, providers, logging.getLogger())


def test_the_providers_in_use_are_logged_with_their_options(caplog):
    from livemap.config import DataPlaneConfig
    from livemap.pipeline import data_plane_from_config

    with caplog.at_level(logging.INFO):
        data_plane_from_config(DataPlaneConfig(detector="shipped:detector.onnx",
                                               execution={"providers": ["cpu"]}))
    assert "detector.onnx: using providers [CPUExecutionProvider]" in caplog.text


@pytest.mark.skipif(cuda_session_works(), reason="a GPU is here: the check runs instead (below)")
def test_the_gpu_check_skips_with_its_reason_without_a_gpu(tmp_path):
    out = tmp_path / "gpu.json"
    result = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_gpu.py"), "--json", str(out)],
                            capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("bench_gpu: skipped: CUDAExecutionProvider is not in this onnxruntime build") \
        or "falls back" in result.stdout, result.stdout
    assert "skipped" in out.read_text()


def test_the_gpu_checks_comparison_on_two_cpu_runs(small_trace):
    """The comparison itself, on the CPU against itself: outputs bit-identical, so every difference is 0."""
    from livemap.trace import open_trace

    frames = list(open_trace(small_trace).frames("cav_0"))[:2]
    cpu = ExecutionConfig(providers=["cpu"])
    result = bench_gpu().run(frames, {"cpu": cpu, "cuda": cpu}, runs=1)
    agreement = result["backends"]["cuda"]["agreement"]
    assert agreement["within_tolerance"] and agreement["frames_same_detections"] == "2/2"
    assert (agreement["raw_max_abs"], agreement["box_max_px"], agreement["position_max_m"],
            agreement["boxes_matched_share"]) == (0.0, 0.0, 0.0, 1.0)


@pytest.mark.skipif(not cuda_session_works(), reason="no GPU: onnxruntime has no working CUDA execution provider here")
def test_the_gpu_agrees_with_the_cpu(small_trace, tmp_path):
    out = tmp_path / "gpu.json"
    assert bench_gpu().main(["--trace", str(small_trace), "--frames", "8", "--json", str(out)]) == 0, out.read_text()
