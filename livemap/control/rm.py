"""RM, the paper's regression baseline (section "Comparison Algorithms"): a multivariate polynomial regression of
an offloaded task's latency on the network state and ``y``; every vehicle offloads, at the ``y`` of the lowest
predicted latency.

``y`` enters as a category (one indicator per partition point, ``y=0`` ... ``y=4``), not as a number: the latency
falls by orders of magnitude from ``y`` = 0 (raw frames) to 2 and by a few per cent between 3 and 4, and a
polynomial in a numeric ``y`` fits the large drop and ranks 3 against 4 by that curve's shape rather than by the
data (the first fit, numeric ``y``, ranked them so for every state). With indicators each ``y`` has its own level
and its own slope in every state entry (the degree-2 products of an indicator with the state).

The regression is fitted with scikit-learn (``tools.sim.rm_fit``: ``StandardScaler``, ``PolynomialFeatures``
and ``Ridge`` in a ``Pipeline``, on tasks the simulator ran with training seeds) and shipped as the numbers that
define it, in a small JSON file (``models/rm.json``): the feature names, the scaler's mean and scale, each
term's powers, the coefficients and the intercept. Here those numbers are evaluated with numpy, so the edge and
the simulator run RM without scikit-learn (or torch), and the file, unlike a pickle, is readable, independent of
the scikit-learn version and runs no code when loaded. ``tests/test_control_rm.py`` checks that this evaluation
equals the pipeline's ``predict``.

The file's fields: ``kind`` = ``latency-regression``, ``version``, ``features`` (``STATE_NAMES`` then ``y=0`` ...),
``target`` (``latency_ms`` or ``log_latency_ms``: the regression's output, its exponential for the latter),
``scaler_mean``, ``scaler_scale``, ``powers`` (terms x features), ``coef``, ``intercept``, ``actions`` (the
partition points chosen among) and ``training`` (how it was made: seeds, command, samples, fit quality).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from livemap.control.head import system_state
from livemap.control.policy import Decision, VehicleReport
from livemap.control.state import STATE_NAMES, queued_vehicles, state_vector
from livemap.onnx_model import ModelError
from livemap.partition import PARTITIONS

RM_KIND = "latency-regression"
FEATURES = (*STATE_NAMES, *(f"y={y}" for y in PARTITIONS))  # the state, then y's indicators
TARGETS = ("latency_ms", "log_latency_ms")


class LatencyRegression:
    """The fitted polynomial: ``predict_ms(states, ys)`` and ``best_y(states)``."""

    def __init__(self, document: dict, source: str = "regression"):
        def fail(what: str) -> ModelError:
            return ModelError(f"{source}: {what}")

        if not isinstance(document, dict):
            raise fail("not a JSON object")
        if document.get("kind") != RM_KIND:
            raise fail(f"not a latency regression (kind is {document.get('kind')!r:.40}, expected {RM_KIND!r})")
        self.version = document.get("version")
        if not isinstance(self.version, str) or not self.version:
            raise fail("'version' is missing or empty")
        if document.get("features") != list(FEATURES):
            raise fail(f"its features {document.get('features')!r:.200} are not this runtime's {list(FEATURES)} "
                       f"(livemap.control.state): refit it (livemap sim fit-rm)")
        self.target = document.get("target")
        if self.target not in TARGETS:
            raise fail(f"'target' must be one of {TARGETS}, got {self.target!r:.40}")
        self.actions = document.get("actions")
        if not isinstance(self.actions, list) or not self.actions \
                or any(type(y) is not int or y not in PARTITIONS for y in self.actions):
            raise fail(f"'actions' must be a non-empty list of partition points {PARTITIONS}, "
                       f"got {self.actions!r:.80}")
        n = len(FEATURES)
        try:
            self.mean = np.asarray(document["scaler_mean"], np.float64).reshape(n)
            self.scale = np.asarray(document["scaler_scale"], np.float64).reshape(n)
            self.powers = np.asarray(document["powers"], np.float64).reshape(-1, n)
            self.coef = np.asarray(document["coef"], np.float64).reshape(len(self.powers))
            self.intercept = float(document["intercept"])
        except (KeyError, TypeError, ValueError) as exc:
            raise fail(f"'scaler_mean', 'scaler_scale' ({n} numbers each), 'powers' (terms x {n}), 'coef' (one "
                       f"per term) and 'intercept' are required and must agree ({type(exc).__name__}: "
                       f"{str(exc):.80})") from None
        numbers = (self.mean, self.scale, self.powers, self.coef, np.array([self.intercept]))
        if not all(np.all(np.isfinite(a)) for a in numbers) or np.any(self.scale <= 0) \
                or np.any(self.powers < 0) or np.any(self.powers != np.round(self.powers)):
            raise fail("non-finite numbers, a scale <= 0 or a power that is not a non-negative integer")
        self.training = document.get("training", {})

    @classmethod
    def load(cls, path: Path | str) -> "LatencyRegression":
        path = Path(path)
        try:
            document = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ModelError(f"{path}: no such file (fit it with: livemap sim fit-rm --out {path})") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ModelError(f"{path}: cannot read it as JSON ({exc})") from None
        return cls(document, str(path))

    def raw(self, features: np.ndarray) -> np.ndarray:
        """The regression's output (its ``target``) for (N, features) rows; NaN inputs read as the training
        mean (an unreported value, as ``LearnedPolicy`` does)."""
        x = np.array(features, np.float64, ndmin=2)
        if x.shape[1:] != (len(FEATURES),):
            raise ValueError(f"a row has {len(FEATURES)} values ({', '.join(FEATURES)}), got shape {x.shape}")
        x = np.where(np.isnan(x), self.mean, x)
        z = (x - self.mean) / self.scale
        terms = np.prod(z[:, None, :] ** self.powers[None, :, :], axis=2)
        return terms @ self.coef + self.intercept

    def predict_ms(self, states, ys) -> np.ndarray:
        """Predicted latency (ms) of an offloading at ``ys`` from ``states``: one ``y`` per state row, one ``y``
        for every row, or one state for every ``y``."""
        s = np.array(states, np.float64, ndmin=2)
        y = np.atleast_1d(np.asarray(ys))
        if len(s) == 1 and len(y) > 1:
            s = np.repeat(s, len(y), axis=0)
        out = self.raw(design(s, np.broadcast_to(y, (len(s),))))
        return np.exp(np.minimum(out, 700.0)) if self.target == "log_latency_ms" else out

    def best_y(self, states) -> list[int]:
        """The action of the lowest predicted latency for each state (ties: the first action)."""
        s = np.array(states, np.float64, ndmin=2)
        predicted = np.column_stack([self.predict_ms(s, y) for y in self.actions])
        return [self.actions[k] for k in np.argmin(predicted, axis=1).tolist()]


def design(states, ys) -> np.ndarray:
    """The regression's rows (``FEATURES``): each state, then the indicators of its ``y``."""
    s = np.array(states, np.float64, ndmin=2)
    y = np.asarray(ys).reshape(-1)
    if len(y) != len(s) or not np.all(np.isin(y, PARTITIONS)):
        raise ValueError(f"one y in {PARTITIONS} per state row: {len(s)} rows, ys {y[:8].tolist()}")
    return np.column_stack([s, (y[:, None] == np.asarray(PARTITIONS)[None, :]).astype(np.float64)])


class RmPolicy:
    """Every vehicle scheduled; its ``y`` the regression's argmin on its state (the system's part as HEAD's:
    the configured edge and bandwidths, every vehicle connected, those with a frame in flight queued)."""

    def __init__(self, regression: LatencyRegression, config):
        self.regression, self.config = regression, config

    @classmethod
    def from_config(cls, config) -> "RmPolicy":
        return cls(LatencyRegression.load(config.policy), config)

    def decide(self, reports: Mapping[str, VehicleReport], now_s: float) -> dict[str, Decision]:
        ids = sorted(reports)
        if not ids:
            return {}
        system = system_state(self.config, len(ids), queued_vehicles(reports.values()))
        ys = self.regression.best_y(np.stack([state_vector(reports[v], system) for v in ids]))
        return {v: Decision(1, y) for v, y in zip(ids, ys)}


def regression_document(mean, scale, powers, coef, intercept: float, target: str, version: str,
                        training: dict, actions=PARTITIONS) -> dict:
    """The JSON document of a fitted regression (``tools.sim.rm_fit`` writes it)."""
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    return {"kind": RM_KIND, "version": version, "features": list(FEATURES), "target": target,
            "actions": [int(y) for y in actions],
            "scaler_mean": [float(v) for v in mean], "scaler_scale": [float(v) for v in scale],
            "powers": np.asarray(powers, np.int64).tolist(), "coef": [float(v) for v in coef],
            "intercept": float(intercept), "training": training}


__all__ = ["FEATURES", "LatencyRegression", "RM_KIND", "RmPolicy", "design", "regression_document"]
