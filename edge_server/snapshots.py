"""Snapshots for vehicles that (re)synchronise (docs/design.md, "Hardening"), without sockets.

A snapshot goes as ``wire.snapshot_chunks``: messages of at most ``limits.snapshot_chunk_objects`` objects, so no
map is too large to send. The chunks are encoded once per map version and served from that copy; only the small
header frame is made again per request (it echoes the request's ``seq``). One requester (a connection's
identity) gets at most one snapshot per ``limits.snapshot_min_interval_s``; more are refused
(``snapshot_rate_limited``), so a flood of tiny requests costs a dictionary lookup each, not a map's encoding.
"""

from __future__ import annotations

import msgpack

from livemap import wire
from livemap.config import EdgeLimitsConfig
from livemap.map import LiveMap

MAX_REQUESTERS = 4096  # requesters remembered for the rate limit; past it, the ones not due are kept


class SnapshotServer:
    def __init__(self, limits: EdgeLimitsConfig, latent_dim: int, epoch: str):
        self.limits, self.latent_dim, self.epoch = limits, latent_dim, epoch
        self._version: int | None = None
        self._chunks: list[list[bytes]] = []  # encoded once per version: [protocol, type, header, buffers...]
        self._last: dict[bytes, float] = {}  # requester -> when it was last served (monotonic)
        self.builds = 0

    def serve(self, identity: bytes, seq: int | None, live: LiveMap, now: float) -> list[list[bytes]]:
        """The messages answering one request; ``wire.WireError`` (``snapshot_rate_limited``) if it came too soon."""
        last = self._last.get(identity)
        if last is not None and now - last < self.limits.snapshot_min_interval_s:
            raise wire.WireError("snapshot_rate_limited", f"one snapshot per {self.limits.snapshot_min_interval_s} s")
        if len(self._last) >= MAX_REQUESTERS:
            self.prune(now)
        if len(self._last) < MAX_REQUESTERS:
            self._last[identity] = now
        if self._version != live.version:
            self._chunks = [wire.encode(m) for m in wire.snapshot_chunks(live.snapshot(), self.latent_dim, self.epoch,
                                                                          None, self.limits.snapshot_chunk_objects)]
            self._version = live.version
            self.builds += 1
        out = []
        for frames in self._chunks:
            header = msgpack.unpackb(frames[2], raw=False)
            header["seq"] = seq
            out.append([frames[0], frames[1], msgpack.packb(header, use_bin_type=True), *frames[3:]])
        return out

    def prune(self, now: float) -> None:
        """Forget the requesters whose interval has passed (they would be served anyway)."""
        due = [k for k, t in self._last.items() if now - t >= self.limits.snapshot_min_interval_s]
        for k in due:
            del self._last[k]
