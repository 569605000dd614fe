"""Size and speed of a detector: parameters, FLOPs (torch's own counter) and onnxruntime CPU latency.

FLOPs come from ``torch.utils.flop_counter.FlopCounterMode`` (one multiply-add counts 2, the convention of
fvcore and ultralytics' "GFLOPs"), for one image at the given input size. Latency is onnxruntime's
``InferenceSession.run`` on one image (batch 1) of the graph alone, on the CPU execution provider, the
median (and p90) of ``runs`` timed runs after ``warmup`` untimed ones.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from models.yolo import YoloV3Tiny, count_parameters


def count_flops(model: YoloV3Tiny, input_size_wh: tuple[int, int]) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    was_training = model.training
    model.eval()
    try:
        counter = FlopCounterMode(display=False)
        with counter, torch.no_grad():
            model(torch.zeros(1, 3, input_size_wh[1], input_size_wh[0]))
    finally:
        model.train(was_training)
    return int(counter.get_total_flops())


def onnx_session(path: Path | str, threads: int | None = None):
    import onnxruntime as ort

    from livemap.onnx_model import session_options

    # one model timed back to back: onnxruntime's default busy-waiting between runs, as before
    return ort.InferenceSession(str(path), session_options(threads or 0, allow_spinning=True),
                                providers=["CPUExecutionProvider"])


def session_latency_ms(session, runs: int = 30, warmup: int = 5) -> list[float]:
    """Per-run milliseconds of ``session`` on a random image of its input's shape."""
    inp = session.get_inputs()[0]
    shape = [d if isinstance(d, int) else 1 for d in inp.shape]
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    for _ in range(warmup):
        session.run(None, {inp.name: x})
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        session.run(None, {inp.name: x})
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def summarise_ms(times: Sequence[float]) -> dict[str, float]:
    return {"latency_ms_p50": float(np.median(times)), "latency_ms_p90": float(np.percentile(times, 90))}


def profile(model: YoloV3Tiny, onnx_path: Path | str, input_size_wh: tuple[int, int], runs: int = 30) -> dict:
    """Parameters, FLOPs and CPU latency of ``model`` and its exported ``onnx_path`` (onnxruntime on as many
    threads as torch is set to use: a build limited to one thread, ``--threads 1``, stays on one)."""
    session = onnx_session(onnx_path, torch.get_num_threads())
    return {"parameters": count_parameters(model), "gflops": count_flops(model, input_size_wh) / 1e9,
            "input_size": list(input_size_wh), **summarise_ms(session_latency_ms(session, runs))}
