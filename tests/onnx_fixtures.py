"""Small, valid (and deliberately broken) ONNX detector files built with ``onnx.helper``; no torch.

Each head is ``AveragePool(stride) -> 1x1 Conv(weight, bias) -> Add(planted map)``: the Conv makes the
output depend on the image (through ``conv_weights``), the constant map lets a test plant a prediction
with a known box, class and objectness at one cell and anchor of one head.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from livemap.classes import CLASS_NAMES

OPSET = 18
IR_VERSION = 10  # onnxruntime 1.32 reads it; opset 18 needs IR >= 8
TINY_STRIDES = (32, 16)
TINY_ANCHORS = (((81, 82), (135, 169), (344, 319)), ((10, 14), (23, 27), (37, 58)))  # darknet yolov3-tiny
UNIT_NORM = {"scale": 1 / 255, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0]}
BACKGROUND_LOGIT = -12.0
DROP = object()  # a metadata override value that removes the key


@dataclass(frozen=True)
class Plant:
    """One prediction to plant: box centre and size in network-input pixels (edge coordinates)."""

    head: int
    anchor: int
    cx_px: float
    cy_px: float
    w_px: float
    h_px: float
    cls: int  # index into the model's own class list
    obj_logit: float = 8.0
    cls_logit: float = 8.0


def _logit(p: float) -> float:
    p = min(max(p, 1e-4), 1 - 1e-4)
    return math.log(p / (1 - p))


def metadata(classes: Sequence[str] = CLASS_NAMES, input_size_wh: tuple[int, int] = (416, 416),
             strides: Sequence[int] = TINY_STRIDES, anchors=TINY_ANCHORS, normalisation: Mapping = UNIT_NORM,
             version: str = "test-1") -> dict[str, str]:
    """The metadata_props a valid detector carries (string values, JSON where structured)."""
    return {
        "livemap.kind": "detector",
        "livemap.classes": json.dumps(list(classes)),
        "livemap.input_size": json.dumps(list(input_size_wh)),
        "livemap.normalisation": json.dumps(dict(normalisation)),
        "livemap.anchors": json.dumps([[list(p) for p in head] for head in anchors]),
        "livemap.strides": json.dumps(list(strides)),
        "livemap.version": version,
    }


def head_maps(classes: Sequence[str], input_size_wh: tuple[int, int], strides: Sequence[int], anchors,
              plants: Sequence[Plant] = ()) -> list[np.ndarray]:
    """Per head the constant (1, A*(5+C), H/s, W/s) map: background everywhere, the plants where asked."""
    w, h = input_size_wh
    n_out = 5 + len(classes)
    maps = []
    for stride, head_anchors in zip(strides, anchors):
        m = np.zeros((len(head_anchors), n_out, h // stride, w // stride), np.float32)
        m[:, 4:] = BACKGROUND_LOGIT
        maps.append(m)
    for p in plants:
        stride, (aw, ah) = strides[p.head], anchors[p.head][p.anchor]
        gx, gy = int(p.cx_px // stride), int(p.cy_px // stride)
        m = maps[p.head]
        m[p.anchor, 0, gy, gx] = _logit(p.cx_px / stride - gx)
        m[p.anchor, 1, gy, gx] = _logit(p.cy_px / stride - gy)
        m[p.anchor, 2, gy, gx] = math.log(p.w_px / aw)
        m[p.anchor, 3, gy, gx] = math.log(p.h_px / ah)
        m[p.anchor, 4, gy, gx] = p.obj_logit
        m[p.anchor, 5 + p.cls, gy, gx] = p.cls_logit
    return [m.reshape(1, -1, m.shape[2], m.shape[3]) for m in maps]


def detector_model(classes: Sequence[str] = CLASS_NAMES, input_size_wh: tuple[int, int] = (416, 416),
                   strides: Sequence[int] = TINY_STRIDES, anchors=TINY_ANCHORS, plants: Sequence[Plant] = (),
                   conv_weights: Sequence[np.ndarray] | None = None, conv_biases: Sequence[np.ndarray] | None = None,
                   maps: Sequence[np.ndarray] | None = None, normalisation: Mapping = UNIT_NORM,
                   metadata_overrides: Mapping[str, object] | None = None,
                   graph_input_wh: tuple[int, int] | None = None, extra_channels: int = 0,
                   n_outputs: int | None = None) -> onnx.ModelProto:
    """A detector model; the last four arguments break it on purpose (metadata, input size, head shapes)."""
    gw, gh = graph_input_wh or input_size_wh
    maps = list(maps) if maps is not None else head_maps(classes, (gw, gh), strides, anchors, plants)
    nodes, inits, outputs = [], [], []
    for i, (stride, m) in enumerate(zip(strides, maps)):
        c_out = m.shape[1] + extra_channels
        if extra_channels:
            m = np.concatenate([m, np.zeros((1, extra_channels) + m.shape[2:], np.float32)], axis=1)
        weight = np.zeros((c_out, 3, 1, 1), np.float32)
        if conv_weights is not None:
            weight[: conv_weights[i].shape[0], :, 0, 0] = conv_weights[i]
        bias = np.zeros(c_out, np.float32) if conv_biases is None else np.asarray(conv_biases[i], np.float32)
        inits += [numpy_helper.from_array(weight, f"w{i}"), numpy_helper.from_array(bias, f"b{i}"),
                  numpy_helper.from_array(np.ascontiguousarray(m, np.float32), f"map{i}")]
        nodes += [
            helper.make_node("AveragePool", ["images"], [f"pool{i}"], kernel_shape=[stride, stride],
                             strides=[stride, stride]),
            helper.make_node("Conv", [f"pool{i}", f"w{i}", f"b{i}"], [f"conv{i}"], kernel_shape=[1, 1]),
            helper.make_node("Add", [f"conv{i}", f"map{i}"], [f"head{i}"]),
        ]
        outputs.append(helper.make_tensor_value_info(f"head{i}", TensorProto.FLOAT,
                                                     [1, c_out, gh // stride, gw // stride]))
    if n_outputs is not None:
        outputs = outputs[:n_outputs]
    graph = helper.make_graph(nodes, "livemap_test_detector",
                              [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, gh, gw])],
                              outputs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="livemap-tests")
    model.ir_version = IR_VERSION
    props = metadata(classes, input_size_wh, strides, anchors, normalisation)
    for key, value in (metadata_overrides or {}).items():
        if value is DROP:
            props.pop(key, None)
        else:
            props[key] = value if isinstance(value, str) else json.dumps(value)
    helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    return model


def write_model(path: Path, model: onnx.ModelProto) -> Path:
    path = Path(path)
    onnx.save(model, str(path))
    return path
