"""A user-space delay and loss relay, for kernels without netem: a forwarder between namespaces.

It listens where a client connects (a vehicle's ``127.0.0.1:PORT`` in its own namespace) and forwards to the
real server (the edge's address), delaying and "losing" what passes, per direction (``up``: client to server,
``down``: back).

**TCP** (ZeroMQ's transport). Bytes are cut into segments of ``mss_bytes``; each is delivered ``delay_ms``
after it was read. What loss means for TCP is what TCP makes of it: a lost segment is retransmitted, so it
arrives late, never not at all, and everything behind it on the connection waits (TCP delivers in order).
Each transmission of a segment is lost with probability ``loss_pct``/100, independently; a lost one is sent
again after the retransmission timeout, which doubles each time (Linux's exponential backoff), so a segment
lost k times arrives ``rto_ms * (2**k - 1)`` later than it would have. The default ``rto_ms`` is Linux's
minimum RTO, 200 ms, the recovery time of a loss that fast retransmit cannot repair (a small message with
nothing behind it, the case of most LiveMap messages). The relay's own connections see no loss: the
kernel's TCP between the relay and its peers runs on a clean link.

**UDP**: each datagram is dropped with probability ``loss_pct``/100, else delivered after ``delay_ms``; a
client's datagrams go out from a socket of its own so that replies find their way back.

Counters (segments, those lost at least once, retransmissions, bytes; datagrams, dropped) are written as
JSON to ``--stats FILE`` when the relay stops (SIGTERM or SIGINT).
"""

from __future__ import annotations

import asyncio
import collections
import json
import random
import signal
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

QUEUE_LIMIT_BYTES = 4 << 20  # per direction of a connection: reading pauses past it (the link's backpressure)
READ_BYTES = 65536
UDP_BUFFER_BYTES = 4 << 20
# asyncio's epoll waits whole milliseconds, rounded up: wake half of one early and send what is due within it, so
# that the delay is centred on the one set instead of late by up to 1 ms
TIMER_SLACK_S = 0.0005


@dataclass(frozen=True)
class Impairment:
    delay_ms: float = 0.0
    loss_pct: float = 0.0
    rto_ms: float = 200.0
    mss_bytes: int = 1448  # 1500-byte MTU less IPv4, TCP and timestamp headers

    def __post_init__(self):
        if not 0 <= self.delay_ms <= 60_000:
            raise ValueError(f"delay_ms {self.delay_ms}: expected 0..60000")
        if not 0 <= self.loss_pct < 100:
            raise ValueError(f"loss_pct {self.loss_pct}: expected 0 <= loss < 100")
        if not 0 < self.rto_ms <= 120_000:
            raise ValueError(f"rto_ms {self.rto_ms}: expected > 0")
        if not 64 <= self.mss_bytes <= 65535:
            raise ValueError(f"mss_bytes {self.mss_bytes}: expected 64..65535")


NONE = Impairment()


@dataclass
class DirectionCounters:
    bytes: int = 0
    segments: int = 0
    lost_segments: int = 0  # lost at least once
    retransmissions: int = 0
    datagrams: int = 0
    dropped: int = 0


@dataclass
class Counters:
    connections: int = 0
    up: DirectionCounters = field(default_factory=DirectionCounters)
    down: DirectionCounters = field(default_factory=DirectionCounters)

    def as_dict(self) -> dict:
        return {"connections": self.connections, "up": vars(self.up), "down": vars(self.down)}


class SegmentSchedule:
    """When each segment of one direction of a TCP connection is delivered (in order, delayed, late if lost)."""

    def __init__(self, impairment: Impairment, rng: random.Random, counters: DirectionCounters):
        self.imp, self.rng, self.counters = impairment, rng, counters
        self.last_s = 0.0

    def deliver_at(self, now_s: float, size: int) -> float:
        p = self.imp.loss_pct / 100.0
        losses = 0
        while p > 0 and self.rng.random() < p:
            losses += 1
        t = now_s + self.imp.delay_ms / 1000.0 + self.imp.rto_ms / 1000.0 * (2 ** losses - 1)
        self.counters.segments += 1
        self.counters.bytes += size
        if losses:
            self.counters.lost_segments += 1
            self.counters.retransmissions += losses
        self.last_s = max(self.last_s, t)
        return self.last_s


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, schedule: SegmentSchedule) -> None:
    """Read one direction, write it out on schedule; EOF is passed on after the last byte."""
    loop = asyncio.get_running_loop()
    queue: collections.deque[tuple[float, bytes | None]] = collections.deque()
    queued = [0]
    arrived = asyncio.Event()
    drained = asyncio.Event()
    mss = schedule.imp.mss_bytes

    async def read_side():
        try:
            while True:
                data = await reader.read(READ_BYTES)
                now = loop.time()
                if not data:
                    queue.append((max(schedule.last_s, now + schedule.imp.delay_ms / 1000.0), None))
                    arrived.set()
                    return
                for i in range(0, len(data), mss):
                    segment = data[i:i + mss]
                    queue.append((schedule.deliver_at(now, len(segment)), segment))
                queued[0] += len(data)
                arrived.set()
                while queued[0] > QUEUE_LIMIT_BYTES:
                    drained.clear()
                    await drained.wait()
        except (ConnectionError, OSError):
            queue.append((loop.time(), None))
            arrived.set()

    async def write_side():
        while True:
            while not queue:
                arrived.clear()
                await arrived.wait()
            wait_s = queue[0][0] - loop.time() - TIMER_SLACK_S
            if wait_s > 0:
                await asyncio.sleep(wait_s)
            due = loop.time() + TIMER_SLACK_S
            chunk = []
            end = False
            while queue and queue[0][0] <= due:  # everything due goes out in one write
                _, segment = queue.popleft()
                if segment is None:
                    end = True
                    break
                chunk.append(segment)
            if chunk:
                data = b"".join(chunk)
                writer.write(data)
                queued[0] -= len(data)
                await writer.drain()
                drained.set()
            if end:
                if writer.can_write_eof():
                    writer.write_eof()
                return

    reading = asyncio.ensure_future(read_side())
    try:
        await write_side()
    except (ConnectionError, OSError):
        pass
    finally:
        reading.cancel()


class TcpRelay:
    def __init__(self, target: tuple[str, int], up: Impairment, down: Impairment, counters: Counters,
                 rng: random.Random):
        self.target, self.up, self.down, self.counters, self.rng = target, up, down, counters, rng

    async def handle(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        try:
            server_r, server_w = await asyncio.open_connection(*self.target)
        except OSError:
            client_w.close()  # the client sees the refusal as a closed connection and retries (ZeroMQ does)
            return
        self.counters.connections += 1
        for w in (client_w, server_w):
            sock = w.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # the relay's delay, not Nagle's
        up = SegmentSchedule(self.up, self.rng, self.counters.up)
        down = SegmentSchedule(self.down, self.rng, self.counters.down)
        try:
            await asyncio.gather(_pump(client_r, server_w, up), _pump(server_r, client_w, down))
        except asyncio.CancelledError:
            pass  # the relay is stopping: its connections close with it
        finally:
            for w in (client_w, server_w):
                w.close()


class _UdpClient(asyncio.DatagramProtocol):
    """The relay's socket toward the server for one client: replies go back to that client."""

    def __init__(self, relay: UdpRelay, client_addr):
        self.relay, self.client_addr = relay, client_addr
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        self.relay.forward(data, self.relay.down, self.relay.counters.down,
                           lambda d: self.relay.transport.sendto(d, self.client_addr))


class UdpRelay(asyncio.DatagramProtocol):
    def __init__(self, target: tuple[str, int], up: Impairment, down: Impairment, counters: Counters,
                 rng: random.Random):
        self.target, self.up, self.down, self.counters, self.rng = target, up, down, counters, rng
        self.clients: dict = {}
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def forward(self, data: bytes, imp: Impairment, counters: DirectionCounters, send) -> None:
        counters.datagrams += 1
        counters.bytes += len(data)
        if imp.loss_pct and self.rng.random() < imp.loss_pct / 100.0:
            counters.dropped += 1
            return
        if imp.delay_ms:
            asyncio.get_running_loop().call_later(imp.delay_ms / 1000.0, send, data)
        else:
            send(data)

    def datagram_received(self, data, addr):
        client = self.clients.get(addr)
        if client is None:
            client = _UdpClient(self, addr)
            self.clients[addr] = client
            asyncio.ensure_future(asyncio.get_running_loop().create_datagram_endpoint(
                lambda: client, remote_addr=self.target))
        if client.transport is None:  # still connecting: the first datagram waits a moment for its socket
            asyncio.get_running_loop().call_later(0.001, self.datagram_received, data, addr)
            return
        self.forward(data, self.up, self.counters.up, client.transport.sendto)


def parse_hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{text!r}: expected HOST:PORT")
    return host, int(port)


async def serve(maps: list[tuple[tuple[str, int], tuple[str, int]]], up: Impairment, down: Impairment,
                udp: bool = False, seed: int | None = None, stats_path: Path | None = None,
                ready=None) -> Counters:
    """Relay each ``(listen, target)`` until SIGTERM/SIGINT; the counters (also written to ``stats_path``)."""
    loop = asyncio.get_running_loop()
    counters = Counters()
    rng = random.Random(seed)
    servers, transports = [], []
    for listen, target in maps:
        if udp:
            transport, _ = await loop.create_datagram_endpoint(
                lambda target=target: UdpRelay(target, up, down, counters, rng), local_addr=listen)
            # room for a burst while the loop is busy: a datagram the kernel drops here is no loss of ours
            transport.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_BUFFER_BYTES)
            transports.append(transport)
        else:
            relay = TcpRelay(target, up, down, counters, rng)
            servers.append(await asyncio.start_server(relay.handle, *listen, reuse_address=True))
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    if ready is not None:
        ready()
    await stop.wait()
    for s in servers:
        s.close()
    for t in transports:
        t.close()
    if stats_path is not None:
        stats_path.write_text(json.dumps(counters.as_dict()))
    return counters


def run_relay(maps, up: Impairment, down: Impairment, udp: bool = False, seed: int | None = None,
              stats_path: Path | None = None) -> int:
    def ready():
        listens = ", ".join(f"{l[0]}:{l[1]} -> {t[0]}:{t[1]}" for l, t in maps)
        print(f"livemap-emu relay: {'udp' if udp else 'tcp'} {listens}; up delay {up.delay_ms:g} ms loss "
              f"{up.loss_pct:g}%, down delay {down.delay_ms:g} ms loss {down.loss_pct:g}%", flush=True)

    counters = asyncio.run(serve(maps, up, down, udp, seed, stats_path, ready))
    print(json.dumps(counters.as_dict()), file=sys.stderr)
    return 0
