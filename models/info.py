"""What a LiveMap ONNX model file says about itself (for ``livemap model info PATH [--json]``).

Reads the file with ``onnx`` (no inference session): the ``livemap.*`` metadata, structured values decoded,
the inputs and outputs, and the parameter count of the stored initializers. That count is of the graph as
exported (batch norm folded into the conv weights and biases), so it differs slightly from the torch count
the exporter records in ``livemap.parameters`` (reported as ``trainable_parameters``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from livemap.onnx_model import ModelError, ModelNotFoundError

META_PREFIX = "livemap."


def _decode(value: str) -> Any:
    """A structured value (JSON list or object) decoded; anything else, a version "1.0" say, stays a string."""
    try:
        decoded = json.loads(value)
    except json.JSONDecodeError:
        return value
    return decoded if isinstance(decoded, (list, dict)) else value


def _value_info(value: Any) -> dict[str, Any]:
    import onnx

    tensor = value.type.tensor_type
    shape = [d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in tensor.shape.dim]
    return {"name": value.name, "dtype": onnx.helper.tensor_dtype_to_np_dtype(tensor.elem_type).name, "shape": shape}


def load_model_file(path: Path) -> tuple[Any, dict[str, str]]:
    """The ``onnx.ModelProto`` of ``path`` and its ``metadata_props``; a ``ModelError`` naming the file if it is
    missing or not ONNX."""
    if not path.is_file():
        raise ModelNotFoundError(f"{path}: model file does not exist")
    import onnx  # train/dev extras only: a vehicle never calls this

    try:
        proto = onnx.load(path, load_external_data=False)
    except Exception as exc:  # protobuf raises its own DecodeError types
        raise ModelError(f"{path}: not an ONNX model ({type(exc).__name__}: {exc})") from None
    return proto, {p.key: p.value for p in proto.metadata_props}


def model_info(path: Path | str) -> dict[str, Any]:
    """The model's metadata, interface and size; a ``ModelError`` naming the file if it is not a LiveMap model."""
    path = Path(path)
    proto, props = load_model_file(path)
    if META_PREFIX + "kind" not in props:
        raise ModelError(f"{path}: no LiveMap metadata ('{META_PREFIX}kind' missing); not a LiveMap model")

    metadata = {key[len(META_PREFIX):]: _decode(value) for key, value in props.items() if key.startswith(META_PREFIX)}
    recorded = metadata.get("parameters")
    initializers = {t.name for t in proto.graph.initializer}
    return {
        "path": str(path),
        "file_bytes": path.stat().st_size,
        "kind": props[META_PREFIX + "kind"],
        "metadata": metadata,
        "parameters": sum(math.prod(t.dims) for t in proto.graph.initializer),
        "trainable_parameters": int(recorded) if isinstance(recorded, str) and recorded.isdigit() else None,
        "opset": max((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), default=None),
        "producer": f"{proto.producer_name} {proto.producer_version}".strip(),
        "inputs": [_value_info(v) for v in proto.graph.input if v.name not in initializers],
        "outputs": [_value_info(v) for v in proto.graph.output],
    }
