"""The edge link: is the edge serving this vehicle, and the heartbeats that keep asking.

States::

    DOWN --(any answer on the upload connection)--> SYNCING --(snapshot loaded)--> UP
    SYNCING/UP --(nothing heard for edge_timeout_s, or a frame in flight unanswered that long)--> DOWN

Deltas and snapshots count as hearing from the edge (they keep a link alive) but only an answer on the upload
connection (a ``Result``, a ``Heartbeat``, a ``ControlResponse``) brings a DOWN link to SYNCING: it is the
connection this vehicle uploads on. No clock of its own: every method takes ``now_s`` (monotonic seconds).
"""

from __future__ import annotations

import collections
import itertools
import math

from livemap import wire

DOWN, SYNCING, UP = "down", "syncing", "up"
RETRY_S = 0.05  # a heartbeat, control or snapshot request that found no connection is retried this soon


class Link:
    def __init__(self, vehicle_id: str, heartbeat_s: float, edge_timeout_s: float, counters: collections.Counter,
                 now_s: float):
        self.vehicle_id, self.heartbeat_s, self.edge_timeout_s = vehicle_id, heartbeat_s, edge_timeout_s
        self.counters = counters
        self.state = DOWN
        self.last_heard_s = -math.inf
        self.next_heartbeat_s = now_s
        self._seq = itertools.count(1)

    @property
    def up(self) -> bool:
        return self.state == UP

    def heard(self, now_s: float) -> bool:
        """An answer on the upload connection. True when it takes the link DOWN -> SYNCING (the caller asks
        for a snapshot)."""
        self.last_heard_s = now_s
        if self.state == DOWN:
            self.state = SYNCING
            return True
        return False

    def touch(self, now_s: float) -> None:
        """A delta or a snapshot: the edge is alive."""
        self.last_heard_s = now_s

    def synchronised(self) -> bool:
        """The replica is loaded. True when it takes the link SYNCING -> UP."""
        if self.state == SYNCING:
            self.state = UP
            self.counters["edge_up"] += 1
            return True
        return False

    def expired(self, now_s: float, oldest_unanswered: tuple[str, float] | None) -> str | None:
        """Why the link is down now (``oldest_unanswered``: the frame id and send time, monotonic seconds, of the
        oldest frame in flight without a result), or None while it is alive or already down."""
        if self.state == DOWN:
            return None
        if now_s - self.last_heard_s > self.edge_timeout_s:
            return f"nothing heard for {self.edge_timeout_s:g} s"
        if oldest_unanswered is not None and now_s - oldest_unanswered[1] > self.edge_timeout_s:
            return f"no result for {oldest_unanswered[0]} within {self.edge_timeout_s:g} s"
        return None

    def go_down(self) -> None:
        self.state = DOWN
        self.counters["edge_down"] += 1

    def heartbeat_due(self, now_s: float) -> wire.Heartbeat | None:
        """The heartbeat to send now, if one is due; ``heartbeat_sent`` says whether it went."""
        if now_s < self.next_heartbeat_s:
            return None
        return wire.Heartbeat(next(self._seq), self.vehicle_id)

    def heartbeat_sent(self, ok: bool, now_s: float) -> None:
        self.counters["heartbeats_sent"] += int(ok)
        self.next_heartbeat_s = now_s + (self.heartbeat_s if ok else min(self.heartbeat_s, RETRY_S))
