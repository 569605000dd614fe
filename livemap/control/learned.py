"""The learned offloading policy, run without torch: a ``models.dqn.export_policy`` ONNX file opened with
onnxruntime (``livemap.onnx_model``), choosing ``y = argmax q`` for a state (``livemap.control.state``).

The file describes itself: ``livemap.kind`` = ``offloading-policy``, ``state_names`` (which must be this
runtime's ``STATE_NAMES``: a policy trained on another layout would read the wrong inputs), ``state_mean`` and
``state_std`` (the normalisation, inside the network; the mean also fills unreported values), ``actions`` (the
partition point of each output) and ``livemap.version``. Anything else is a ``ModelError`` naming the file.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from livemap.control.state import STATE_NAMES
from livemap.onnx_model import CPU_PROVIDER, ModelError, metadata_json, open_session, session_options
from livemap.partition import PARTITIONS

POLICY_KIND = "offloading-policy"  # models.dqn.POLICY_KIND (that module needs torch)
log = logging.getLogger(__name__)


class LearnedPolicy:
    """``choose(states)``: the partition point per state row. One onnxruntime thread: the network is two
    256-wide layers, and the edge and the vehicles run it beside their data plane."""

    def __init__(self, path: Path | str):
        self.path = path = Path(path)
        self._session, meta = open_session(path, [CPU_PROVIDER], log, session_options(intra_op_threads=1))
        kind = meta.get("livemap.kind")
        if kind != POLICY_KIND:
            raise ModelError(f"{path}: not an offloading policy (metadata livemap.kind is {kind!r}, "
                             f"expected {POLICY_KIND!r})")
        self.version = meta.get("livemap.version") or ""
        if not self.version:
            raise ModelError(f"{path}: metadata livemap.version is missing or empty")
        names = metadata_json(path, meta, "state_names")
        if names != list(STATE_NAMES):
            raise ModelError(f"{path}: the policy's state layout {names} is not this runtime's {list(STATE_NAMES)} "
                             f"(livemap.control.state): retrain or export it for this layout")
        self.actions = metadata_json(path, meta, "actions")
        if not isinstance(self.actions, list) or not self.actions \
                or any(type(y) is not int or y not in PARTITIONS for y in self.actions):
            raise ModelError(f"{path}: metadata 'actions' must be a list of partition points {PARTITIONS}, "
                             f"got {self.actions!r:.80}")
        mean = metadata_json(path, meta, "state_mean")
        try:
            self.state_mean = np.asarray(mean, np.float32).reshape(len(STATE_NAMES))
        except (TypeError, ValueError):
            raise ModelError(f"{path}: metadata 'state_mean' must be {len(STATE_NAMES)} numbers, "
                             f"got {mean!r:.80}") from None
        if not np.all(np.isfinite(self.state_mean)):
            raise ModelError(f"{path}: metadata 'state_mean' has non-finite values")
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        if [i.name for i in inputs] != ["state"] or [o.name for o in outputs] != ["q"] \
                or inputs[0].shape[-1] != len(STATE_NAMES) or outputs[0].shape[-1] != len(self.actions):
            raise ModelError(f"{path}: expected input 'state' (N, {len(STATE_NAMES)}) and output 'q' "
                             f"(N, {len(self.actions)}), got {[(i.name, i.shape) for i in inputs]} -> "
                             f"{[(o.name, o.shape) for o in outputs]}")

    def q_values(self, states) -> np.ndarray:
        """(N, actions) for (N, state) or one state; NaN entries (unreported) read as the training mean."""
        states = np.array(states, np.float32, ndmin=2)
        if states.shape[1:] != (len(STATE_NAMES),):
            raise ValueError(f"a state has {len(STATE_NAMES)} values ({', '.join(STATE_NAMES)}), "
                             f"got shape {states.shape}")
        missing = np.isnan(states)
        if missing.any():
            states = np.where(missing, self.state_mean, states)
        return self._session.run(["q"], {"state": states})[0]

    def choose(self, states) -> list[int]:
        """The partition point with the highest q for each state (ties: the first action)."""
        q = self.q_values(states)
        return [self.actions[k] for k in np.argmax(q, axis=1).tolist()]
