"""The local fallback: every stage on the vehicle, into its own map, while the edge cannot take a frame.

The vehicle's stages run to ``LOCAL_PARTITION`` (3), then the edge's stages and combination run here into
``local_map`` (a ``LiveMap`` of the vehicle's own). A frame that was meant for the edge keeps the stages it
already ran, unless it stopped at y = 0 (raw images: nothing detected yet).
"""

from __future__ import annotations

import time

from livemap.map import LiveMap, LocalMapReplica
from livemap.partition import LOCAL_PARTITION
from livemap.pipeline import DataPlane, Intermediate
from livemap.trace import Frame


class LocalFallback:
    def __init__(self, plane: DataPlane, local_map: LiveMap, replica: LocalMapReplica):
        self.plane, self.local_map, self.replica = plane, local_map, replica

    def run(self, frame: Frame, inter: Intermediate | None = None) -> tuple[int, dict]:
        """Process ``frame`` into the local map; returns the partition point its vehicle stages ran to and the
        stage times (ms), the edge stages' and combination's included."""
        if inter is None or inter.y == 0:
            inter = self.plane.vehicle_stages(frame, LOCAL_PARTITION, self.replica)
        t0 = time.perf_counter()
        obs, _, _ = self.plane.edge_stages(inter)
        t1 = time.perf_counter()
        self.local_map.apply(obs)
        t2 = time.perf_counter()
        stage_ms = {**inter.header.get("stage_ms", {}), "edge_stages_ms": (t1 - t0) * 1e3,
                    "combine_ms": (t2 - t1) * 1e3}
        return inter.y, stage_ms

    def counters(self) -> dict[str, int]:
        """The data plane's counters (invalid depth, duplicates, non-finite values; vehicle and local stages
        alike) and the local map's, named by where they come from."""
        return {**{f"data_plane.{k}": v for k, v in self.plane.counters.items()},
                **{f"local_map.{k}": v for k, v in self.local_map.counters.items()}}
