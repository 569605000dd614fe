"""The paper's comparison algorithms (section "Comparison Algorithms") as ``Policy`` implementations: every
vehicle scheduled, and

* EO (edge offloading): ``y = 0``, every computation on the edge;
* LP (local process): ``y = 4``, every computation the partition table allows on the vehicle;
* RO (random offloading): ``y`` drawn at random (seeded) for every vehicle at every decision.

The same objects run in the simulator (``tools.sim``) and in the edge daemon (``control: {policy: {type: eo}}``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from livemap.control.policy import Decision, VehicleReport
from livemap.partition import PARTITIONS


class EdgeOffloadingPolicy:
    """EO: every vehicle offloads its raw frames (``y = 0``)."""

    decision = Decision(1, PARTITIONS[0])

    @classmethod
    def from_config(cls, config) -> "EdgeOffloadingPolicy":
        return cls()

    def decide(self, reports: Mapping[str, VehicleReport], now_s: float) -> dict[str, Decision]:
        return {vehicle_id: self.decision for vehicle_id in reports}


class LocalProcessingPolicy(EdgeOffloadingPolicy):
    """LP: every vehicle runs every stage it can (``y = 4``; the edge only verifies and combines)."""

    decision = Decision(1, PARTITIONS[-1])


class RandomOffloadingPolicy:
    """RO: a random ``y`` from ``choices`` for every vehicle at every decision; ``seed`` makes it repeatable
    (vehicles are drawn for in the order of their ids, whatever the order of ``reports``)."""

    def __init__(self, seed: int | None = None, choices: tuple[int, ...] = PARTITIONS):
        if not choices or any(y not in PARTITIONS for y in choices):
            raise ValueError(f"choices must be a non-empty subset of {PARTITIONS}, got {choices!r}")
        self.choices = tuple(int(y) for y in choices)
        self.rng = np.random.default_rng(seed)

    @classmethod
    def from_config(cls, config) -> "RandomOffloadingPolicy":
        return cls(config.seed, tuple(config.choices))

    def decide(self, reports: Mapping[str, VehicleReport], now_s: float) -> dict[str, Decision]:
        ids = sorted(reports)
        ys = self.rng.choice(self.choices, size=len(ids))
        return {vehicle_id: Decision(1, int(y)) for vehicle_id, y in zip(ids, ys)}
