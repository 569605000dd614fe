"""Opening our self-describing ONNX models with onnxruntime: one place for the provider preference, the
CPU fallback, its one log line, and the errors that name the file.

A LiveMap model carries its own description in ``metadata_props`` (``livemap.kind``, ``livemap.version`` and
kind-specific keys); the loaders in ``livemap.detection`` and ``livemap.features`` check them.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Sequence

CPU_PROVIDER = "CPUExecutionProvider"
GPU_PROVIDERS: tuple[str, ...] = ("TensorrtExecutionProvider", "CUDAExecutionProvider", CPU_PROVIDER)


class ModelError(ValueError):
    """A model file is missing, not ONNX, or not the LiveMap model expected; the message names the file."""


class ModelNotFoundError(ModelError, FileNotFoundError):
    """The model file does not exist (catchable as either ``ModelError`` or ``FileNotFoundError``)."""


PROVIDER_NAMES = {"tensorrt": "TensorrtExecutionProvider", "cuda": "CUDAExecutionProvider", "cpu": CPU_PROVIDER}


def _name(entry: Any) -> str:
    return entry[0] if isinstance(entry, (tuple, list)) else entry


def providers_from_config(execution) -> list[Any]:
    """A ``livemap.config.ExecutionConfig`` as onnxruntime's providers with their options, in its order:
    TensorRT with its device, FP16 and engine (and timing) cache folder, which it then reuses across starts
    instead of building its engines again; CUDA with its device; the CPU."""
    out: list[Any] = []
    for kind in execution.providers:
        if kind == "tensorrt":
            options: dict[str, Any] = {"device_id": execution.device_id, "trt_fp16_enable": execution.tensorrt_fp16}
            if execution.tensorrt_engine_cache is not None:
                cache = str(execution.tensorrt_engine_cache)
                options.update(trt_engine_cache_enable=True, trt_engine_cache_path=cache,
                               trt_timing_cache_enable=True, trt_timing_cache_path=cache)
            out.append((PROVIDER_NAMES[kind], options))
        elif kind == "cuda":
            out.append((PROVIDER_NAMES[kind], {"device_id": execution.device_id}))
        else:
            out.append(PROVIDER_NAMES[kind])
    return out


def describe_providers(entries: Sequence[Any]) -> str:
    """``[TensorrtExecutionProvider {device_id: 0, ...}, CPUExecutionProvider]`` for the log."""
    def one(entry: Any) -> str:
        if isinstance(entry, (tuple, list)) and len(entry) > 1 and entry[1]:
            return f"{entry[0]} {{{', '.join(f'{k}: {v}' for k, v in entry[1].items())}}}"
        return _name(entry)

    return "[" + ", ".join(one(e) for e in entries) + "]"


def select_providers(wanted: Sequence[Any], available: Sequence[str]) -> list[Any]:
    """The wanted providers (names, or ``(name, options)``) this onnxruntime build has, CPU always last."""
    chosen = [tuple(e) if isinstance(e, list) else e for e in wanted if _name(e) in available]
    if not any(_name(e) == CPU_PROVIDER for e in chosen):
        chosen.append(CPU_PROVIDER)
    return chosen


def session_options(intra_op_threads: int = 0, allow_spinning: bool = False) -> Any:
    """onnxruntime session options; ``intra_op_threads`` > 0 caps the threads one model uses (several
    processes sharing one machine's cores), 0 leaves onnxruntime's default (all cores).

    ``allow_spinning`` False: after a run the session's threads sleep instead of busy-waiting for the next.
    The data plane runs the detector and the VAE in turn in one process, and each session's spinning threads
    then take the cores from the other: measured on the 2-core CPU, the detector's median went from 16-18 ms
    to 24-29 ms with both spinning (``models/MODEL_CARD.md``). A single model run back to back gains a
    little from spinning."""
    import onnxruntime as ort

    if intra_op_threads < 0:
        raise ValueError(f"intra_op_threads must be >= 0, got {intra_op_threads}")
    options = ort.SessionOptions()
    if intra_op_threads:
        options.intra_op_num_threads = int(intra_op_threads)
    if not allow_spinning:
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def open_session(path, wanted: Sequence[Any], log: logging.Logger, session_options: Any = None):
    """An ``InferenceSession`` on the first available of ``wanted``; returns ``(session, metadata)``.

    Logs one line: info when every wanted provider is used, or when ``wanted`` is the default preference
    (``GPU_PROVIDERS``: a CPU-only machine lacks the GPU ones, which is no fault); a warning naming the missing
    ones when the caller asked for its own providers.
    """
    path = Path(path)
    if not path.exists():
        raise ModelNotFoundError(f"{path}: model file does not exist")
    if not path.is_file():
        raise ModelError(f"{path}: not a model file")
    import onnxruntime as ort  # the vehicle and edge extras; nothing else in livemap needs it

    options = session_options or ort.SessionOptions()
    options.log_severity_level = 3  # errors only: our own line reports the providers
    chosen = select_providers(wanted, ort.get_available_providers())
    for entry in chosen:  # TensorRT writes its engines there: a folder it cannot create is named here
        cache = entry[1].get("trt_engine_cache_path") if isinstance(entry, tuple) and len(entry) > 1 else None
        if cache:
            try:
                Path(cache).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ModelError(f"{path}: TensorRT engine cache {cache}: cannot create it ({exc.strerror})") from None
    try:
        session = ort.InferenceSession(str(path), sess_options=options, providers=[
            (e[0], e[1]) if isinstance(e, tuple) else e for e in chosen])
    except Exception as exc:  # onnxruntime raises its own pybind types (InvalidProtobuf, Fail, ...)
        raise ModelError(f"{path}: not a loadable ONNX model ({type(exc).__name__}: {exc})") from None
    used = session.get_providers()
    missing = [_name(p) for p in wanted if _name(p) not in used]
    with_options = [e for e in chosen if _name(e) in used]
    if missing and tuple(_name(p) for p in wanted) != GPU_PROVIDERS:
        log.warning("%s: wanted providers %s; %s unavailable; using %s", path.name, [_name(p) for p in wanted],
                    missing, describe_providers(with_options))
    elif missing:
        log.info("%s: using providers %s (%s not in this onnxruntime build)", path.name,
                 describe_providers(with_options), ", ".join(missing))
    else:
        log.info("%s: using providers %s", path.name, describe_providers(with_options))
    return session, dict(session.get_modelmeta().custom_metadata_map)


def metadata_json(path, props: dict[str, str], key: str) -> Any:
    """A required JSON metadata value, or a ``ModelError`` naming the file and the key."""
    if key not in props:
        raise ModelError(f"{path}: model metadata {key!r} is missing (not a LiveMap model, or a stale one)")
    try:
        return json.loads(props[key])
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path}: model metadata {key!r} is not valid JSON ({exc.msg}): {props[key]!r:.80}") from None


def metadata_normalisation(path, props: dict[str, str], key: str = "livemap.normalisation"):
    """``{"scale": s, "mean": [r, g, b], "std": [r, g, b]}``: the network sees ``(rgb * scale - mean) / std``.
    Returns ``(scale, mean, std)`` or raises a ``ModelError`` naming the file and the key."""
    norm = metadata_json(path, props, key)
    try:
        scale = float(norm["scale"])
        mean = tuple(float(x) for x in norm["mean"])
        std = tuple(float(x) for x in norm["std"])
    except (KeyError, TypeError, ValueError):
        raise ModelError(f'{path}: model metadata {key!r} must be JSON {{"scale": s, "mean": [r, g, b], '
                         f'"std": [r, g, b]}}, got {props[key]!r:.80}') from None
    import math

    if len(mean) != 3 or len(std) != 3 or not all(math.isfinite(x) for x in (scale, *mean, *std)) \
            or scale <= 0 or min(std) <= 0:
        raise ModelError(f"{path}: model metadata {key!r} needs a positive scale, three finite means and three "
                         f"positive stds, got {props[key]!r:.80}")
    return scale, mean, std
