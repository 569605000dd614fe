"""Small, valid stand-ins for the shipped VAE encoder, built with ``onnx.helper`` (no torch).

``build_encoder`` writes ``(N, 3, H, W) -> AveragePool to 5x5 -> Flatten -> Gemm (seeded weights) ->
(N, latent_dim)`` with LiveMap metadata; its keyword arguments make the broken variants the loader must
refuse (missing or wrong metadata, fixed batch, wrong input or output shape) and one that produces
non-finite features (a ``Log`` before the Gemm: a (near-)black crop gives ``log(0) = -inf``, a crop
whose every pooled cell is brighter than 1% stays finite).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 18
IR_VERSION = 9  # readable by onnxruntime >= 1.16 (the vehicle's minimum)
POOLED_PX = 5

NORMALISATION = {"scale": 1.0 / 255.0, "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}


def default_metadata(latent_dim: int = 25, input_size: tuple[int, int] = (50, 50)) -> dict[str, str]:
    return {
        "livemap.kind": "vae_encoder",
        "livemap.input_size": json.dumps(list(input_size)),
        "livemap.latent_dim": json.dumps(latent_dim),
        "livemap.normalisation": json.dumps(NORMALISATION),
        "livemap.version": "test-fixture-1",
    }


def build_encoder(
    path: Path,
    *,
    latent_dim: int = 25,
    input_size: tuple[int, int] = (50, 50),
    metadata: dict[str, str | None] | None = None,
    model_input_size: tuple[int, int] | None = None,
    model_channels: int = 3,
    model_latent_dim: int | None = None,
    dynamic_batch: bool = True,
    nonfinite_on_black: bool = False,
    seed: int = 0,
) -> Path:
    """Write a test encoder to ``path`` and return it.

    ``metadata`` overrides the defaults key by key (a value of None removes the key). ``model_*`` give the
    graph a shape that differs from what the metadata claims. ``input_size`` must be a multiple of 5.
    """
    in_w, in_h = model_input_size or input_size  # [width, height], as the metadata
    out_dim = model_latent_dim or latent_dim
    if in_h % POOLED_PX or in_w % POOLED_PX:
        raise ValueError(f"input size must be a multiple of {POOLED_PX}, got {in_h}x{in_w}")
    batch: Any = "N" if dynamic_batch else 1
    rng = np.random.default_rng(seed)
    features_in = model_channels * POOLED_PX * POOLED_PX
    weight = rng.normal(0.0, 1.0 / np.sqrt(features_in), size=(features_in, out_dim)).astype(np.float32)
    bias = rng.normal(0.0, 0.1, size=(out_dim,)).astype(np.float32)

    nodes = [
        helper.make_node("AveragePool", ["crops"], ["pooled"],
                         kernel_shape=[in_h // POOLED_PX, in_w // POOLED_PX],
                         strides=[in_h // POOLED_PX, in_w // POOLED_PX]),
        helper.make_node("Flatten", ["pooled"], ["flat"], axis=1),
    ]
    gemm_input = "flat"
    if nonfinite_on_black:
        # The fixture's normalisation maps black to negative values: undo it to x = rgb/255, then log.
        nodes += [
            helper.make_node("Mul", ["flat", "std_flat"], ["unstd"]),
            helper.make_node("Add", ["unstd", "mean_flat"], ["unit"]),
            helper.make_node("Sub", ["unit", "floor"], ["shifted"]),
            helper.make_node("Relu", ["shifted"], ["clamped"]),  # exactly 0 for (near-)black, robust to rounding
            helper.make_node("Log", ["clamped"], ["logged"]),
        ]
        gemm_input = "logged"
    nodes.append(helper.make_node("Gemm", [gemm_input, "weight", "bias"], ["mean"]))

    initializers = [numpy_helper.from_array(weight, "weight"), numpy_helper.from_array(bias, "bias")]
    if nonfinite_on_black:
        per_channel = POOLED_PX * POOLED_PX
        std = np.repeat(np.asarray(NORMALISATION["std"], np.float32), per_channel)[:features_in]
        mean = np.repeat(np.asarray(NORMALISATION["mean"], np.float32), per_channel)[:features_in]
        initializers += [numpy_helper.from_array(std, "std_flat"), numpy_helper.from_array(mean, "mean_flat"),
                         numpy_helper.from_array(np.array([0.01], np.float32), "floor")]

    graph = helper.make_graph(
        nodes, "livemap_test_encoder",
        [helper.make_tensor_value_info("crops", TensorProto.FLOAT, [batch, model_channels, in_h, in_w])],
        [helper.make_tensor_value_info("mean", TensorProto.FLOAT, [batch, out_dim])],
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="livemap-tests")
    model.ir_version = IR_VERSION
    props = default_metadata(latent_dim, input_size)
    for key, value in (metadata or {}).items():
        if value is None:
            props.pop(key, None)
        else:
            props[key] = value
    helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    path = Path(path)
    onnx.save(model, path)
    return path
