"""The delta receiver thread: owns the SUB socket only to stamp each delta with its arrival time."""

from __future__ import annotations

import threading
import time

import zmq

from vehicle_agent.sync import MAX_BUFFERED_DELTAS

POLL_MAX_S = 0.05  # longest one poll waits: the stop flag is looked at at least this often
RECV_BATCH = 256  # messages taken from one socket per poll, so no socket starves the others


class DeltaReceiver(threading.Thread):
    """Owns the SUB socket and stamps each delta with ``time.monotonic_ns()`` the moment it arrives (the end
    of the paper's L), then hands it to the loop over inproc: a frame being processed does not delay the
    stamp. ``dropped`` counts deltas the loop had no room for (the replica then sees a gap)."""

    def __init__(self, ctx: zmq.Context, sub: zmq.Socket, endpoint: str | None = None):
        super().__init__(name="deltas", daemon=True)
        self.sub = sub
        self.endpoint = endpoint  # what ``reconnect`` connects the SUB to afresh
        self._reconnect = threading.Event()
        self.address = f"inproc://livemap-deltas-{id(self)}"
        self.loop_end = ctx.socket(zmq.PAIR)  # used by the loop's thread only
        self.loop_end.setsockopt(zmq.LINGER, 0)
        self.loop_end.bind(self.address)
        self.own_end = ctx.socket(zmq.PAIR)
        self.own_end.setsockopt(zmq.LINGER, 0)
        self.own_end.setsockopt(zmq.SNDHWM, MAX_BUFFERED_DELTAS)
        self.own_end.connect(self.address)
        self.stop_event = threading.Event()
        self.dropped = 0

    def run(self) -> None:
        poller = zmq.Poller()
        poller.register(self.sub, zmq.POLLIN)
        try:
            while not self.stop_event.is_set():
                if self._reconnect.is_set() and self.endpoint is not None:
                    self._reconnect.clear()
                    try:
                        self.sub.disconnect(self.endpoint)
                    except zmq.ZMQError:  # already gone (a refused CURVE handshake ends its connection)
                        pass
                    self.sub.connect(self.endpoint)
                if not poller.poll(int(POLL_MAX_S * 1000)):
                    continue
                for _ in range(RECV_BATCH):
                    try:
                        frames = self.sub.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    stamp = time.monotonic_ns().to_bytes(8, "little")
                    try:
                        self.own_end.send_multipart([stamp, *frames], zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        self.dropped += 1
        finally:
            self.sub.close(linger=0)
            self.own_end.close(linger=0)

    def reconnect(self) -> None:
        """From the loop's thread: the SUB's connection is made afresh at the receiver's next turn."""
        self._reconnect.set()

    @staticmethod
    def unstamp(frames: list) -> tuple[int, list]:
        """(arrival time in monotonic ns, the delta's own frames) of a message from ``loop_end``."""
        return int.from_bytes(frames[0], "little"), frames[1:]

    def close(self) -> None:
        self.stop_event.set()
        if self.is_alive():
            self.join(timeout=5 * POLL_MAX_S + 1.0)
        else:  # never started: its sockets are still open
            self.sub.close(linger=0)
            self.own_end.close(linger=0)
        self.loop_end.close(linger=0)
