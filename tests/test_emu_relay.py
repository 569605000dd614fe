"""The user-space delay/loss relay: the delay it adds and the share it loses, measured through a testbed."""

from __future__ import annotations

import json
import math
import random
import statistics

import pytest

from tests.emu_support import json_line, make_testbed, ns_python, read_line, start_relay, stop  # noqa: F401

DELAY_TOLERANCE_MS = 2.0  # the issue's

TCP_ECHO = """
import socket, sys, threading
def serve(port):
    s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1); s.bind(('0.0.0.0', port)); s.listen()
    while True:
        c, _ = s.accept(); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while (d := c.recv(65536)): c.sendall(d)
        c.close()
for p in sys.argv[1:]: threading.Thread(target=serve, args=(int(p),), daemon=True).start()
print("ready", flush=True)
threading.Event().wait()
"""
# ping-pong of 100-byte messages (one segment each); prints every round trip in ms
TCP_PING = """
import json, socket, sys, time
port, n = int(sys.argv[1]), int(sys.argv[2])
c = socket.create_connection(('127.0.0.1', port), timeout=30); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
rtts = []
for _ in range(n):
    t = time.monotonic(); c.sendall(b"p" * 100); got = b""
    while len(got) < 100: got += c.recv(100 - len(got))
    rtts.append((time.monotonic() - t) * 1000)
print(json.dumps(rtts), flush=True)
"""
UDP_SINK = """
import json, socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
s.bind(('0.0.0.0', int(sys.argv[1]))); print("ready", flush=True)
seen = set(); s.settimeout(30)
s.recv(2048) and None
s.settimeout(1.5)
try:
    while True: seen.add(int(s.recv(2048)[:8]))
except socket.timeout: pass
print(json.dumps(len(seen) + 1), flush=True)
"""
UDP_SOURCE = """
import socket, sys, time
port, n = int(sys.argv[1]), int(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for i in range(n):
    s.sendto(b"%08d" % i + b"u" * 92, ('127.0.0.1', port))
    if i % 10 == 9: time.sleep(0.005)  # paced: no datagram is lost to a full socket buffer, only to the relay
print("sent", flush=True)
"""


def _pings(testbed, port: int, n: int) -> list[float]:
    client = ns_python(testbed.ns("v1"), TCP_PING, str(port), str(n))
    try:
        return json.loads(read_line(client, 120.0, "the pings"))
    finally:
        stop(client)


def _low(rtts: list[float]) -> float:
    return statistics.quantiles(rtts, n=10)[0]


def test_the_relay_adds_the_delay_it_is_set_to(make_testbed):
    testbed = make_testbed(1, "rd")
    delay_ms = 20.0
    echo = ns_python(testbed.ns("edge"), TCP_ECHO, "7201", "7202", "7203")
    relays = []
    try:
        assert read_line(echo, 30.0, "the echo server") == "ready"
        relays.append(start_relay(testbed, 1, [7201], "--delay-ms", "0"))
        relays.append(start_relay(testbed, 1, [7202], "--delay-ms", str(delay_ms)))
        relays.append(start_relay(testbed, 1, [7203], "--delay-ms", str(delay_ms), "--direction", "up"))
        base = _low(_pings(testbed, 7201, 100))
        both = _low(_pings(testbed, 7202, 100))
        up_only = _low(_pings(testbed, 7203, 100))
    finally:
        for proc in [*relays, echo]:
            stop(proc)
    # the relay's own forwarding (both paths have it) cancels out: what remains is the delay it adds. The 10th
    # percentile, not the median: a round trip that sleeps 20-40 ms waits for the CPU when it wakes (the client,
    # the relay and the echo server each), and on a loaded machine that adds milliseconds the relay did not add;
    # a relay that delivered early would show here as much as one that delivered late
    assert abs((both - base) / 2 - delay_ms) <= DELAY_TOLERANCE_MS, (base, both)
    assert abs((up_only - base) - delay_ms) <= DELAY_TOLERANCE_MS, (base, up_only)


def test_tcp_loss_is_a_retransmission_late_by_the_rto(make_testbed, tmp_path):
    """Each lost segment arrives one RTO late (or 3, 7, ... RTOs when lost again): the round trips that took at
    least an RTO are the relay's losses, one for one, and their share is the loss set."""
    testbed = make_testbed(1, "rl")
    n, loss, rto_ms = 1000, 0.10, 50.0
    echo = ns_python(testbed.ns("edge"), TCP_ECHO, "7211")
    relay = None
    stats = tmp_path / "relay.json"
    try:
        assert read_line(echo, 30.0, "the echo server") == "ready"
        relay = start_relay(testbed, 1, [7211], "--loss-pct", str(100 * loss), "--rto-ms", str(rto_ms),
                            "--direction", "up", stats=stats)
        rtts = _pings(testbed, 7211, n)
    finally:
        for proc in (relay, echo):
            if proc is not None:
                stop(proc)
    counters = json.loads(stats.read_text())
    late = [r for r in rtts if r >= rto_ms]
    assert len(late) == counters["up"]["lost_segments"]
    assert counters["up"]["segments"] == n and counters["down"]["lost_segments"] == 0
    # binomial: within 4 standard deviations of n * loss (a false failure about once in 16,000 runs)
    assert abs(len(late) - n * loss) <= 4 * math.sqrt(n * loss * (1 - loss)), len(late)
    # the others are not slowed: they pass at the speed of a clean link (a loaded CPU stalls a few of them)
    assert statistics.median(r for r in rtts if r < rto_ms) < rto_ms / 10


def test_udp_loss_drops_the_share_it_is_set_to(make_testbed, tmp_path):
    testbed = make_testbed(1, "ru")
    n, loss = 4000, 0.10
    sink = ns_python(testbed.ns("edge"), UDP_SINK, "7221")
    relay = source = None
    stats = tmp_path / "relay.json"
    try:
        assert read_line(sink, 30.0, "the UDP sink") == "ready"
        relay = start_relay(testbed, 1, [7221], "--udp", "--loss-pct", str(100 * loss), "--delay-ms", "5",
                            stats=stats)
        source = ns_python(testbed.ns("v1"), UDP_SOURCE, "7221", str(n))
        assert read_line(source, 60.0, "the UDP source") == "sent"
        received = json_line(sink, 60.0, "the sink's count")
    finally:
        for proc in (source, relay, sink):
            if proc is not None:
                stop(proc)
    counters = json.loads(stats.read_text())
    assert counters["up"]["datagrams"] == n
    assert received == n - counters["up"]["dropped"]  # every datagram the relay passed arrived
    assert abs(counters["up"]["dropped"] - n * loss) <= 4 * math.sqrt(n * loss * (1 - loss))


class _Scripted(random.Random):
    def __init__(self, draws):
        super().__init__(0)
        self.draws = list(draws)

    def random(self):
        return self.draws.pop(0)


def test_segment_schedule_is_in_order_and_late_by_the_backoff():
    from tools.emu.relay import DirectionCounters, Impairment, SegmentSchedule

    counters = DirectionCounters()
    schedule = SegmentSchedule(Impairment(delay_ms=10.0, loss_pct=20.0, rto_ms=100.0),
                               _Scripted([0.5, 0.1, 0.1, 0.9, 0.3]), counters)
    assert schedule.deliver_at(1.0, 1448) == pytest.approx(1.010)  # 0.5: not lost
    assert schedule.deliver_at(1.001, 1448) == pytest.approx(1.011 + 0.3)  # lost twice: 100 + 200 ms late
    assert schedule.deliver_at(1.002, 100) == pytest.approx(1.311)  # not lost, but behind the one before
    assert (counters.segments, counters.lost_segments, counters.retransmissions, counters.bytes) == (3, 1, 2, 2996)


@pytest.mark.parametrize("kwargs, message", [({"loss_pct": 100.0}, "expected 0 <= loss < 100"),
                                             ({"delay_ms": -1.0}, "expected 0..60000"),
                                             ({"mss_bytes": 10}, "expected 64..65535")])
def test_bad_impairments(kwargs, message):
    from tools.emu.relay import Impairment

    with pytest.raises(ValueError, match=message):
        Impairment(**kwargs)
