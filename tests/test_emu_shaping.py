"""``livemap-emu link``: tc rates on a testbed vehicle's link, measured with a ZeroMQ transfer between namespaces."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.emu_support import emu, json_line, make_testbed, ns_python, read_line, stop  # noqa: F401 (a fixture)

RATE_TOLERANCE = 0.15  # the issue's: the transfer's goodput within 15% of the rate set

# A PULL in one namespace and a PUSH in another: the receiver times the transfer from its first message to its
# last (the connection's setup and TCP's slow start are before the first, so the time is the link's).
RECEIVER = """
import json, sys, time, zmq
addr, n = sys.argv[1], int(sys.argv[2])
s = zmq.Context().socket(zmq.PULL); s.bind(addr)
print("ready", flush=True)
size = len(s.recv()); t0 = time.monotonic()
for _ in range(n - 1): s.recv()
print(json.dumps({"bytes": (n - 1) * size, "s": time.monotonic() - t0}), flush=True)
"""
SENDER = """
import sys, zmq
addr, n, size = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
ctx = zmq.Context(); s = ctx.socket(zmq.PUSH); s.setsockopt(zmq.LINGER, 120000); s.connect(addr)
for _ in range(n): s.send(b"x" * size)
s.close(); ctx.term()
"""
MESSAGE_BYTES = 65536


def _transfer_mbit(receiver_ns: str, sender_ns: str, addr: str, rate_mbit: float, seconds: float = 3.0) -> float:
    n = max(8, int(rate_mbit * 1e6 / 8 * seconds / MESSAGE_BYTES))
    receiver = ns_python(receiver_ns, RECEIVER, addr, str(n))
    sender = None
    try:
        assert read_line(receiver, 30.0, "the receiver to bind") == "ready"
        sender = ns_python(sender_ns, SENDER, addr, str(n), str(MESSAGE_BYTES))
        result = json_line(receiver, 30.0 + 3 * seconds, "the transfer")
    finally:
        for proc in (sender, receiver):
            if proc is not None:
                stop(proc)
    return result["bytes"] * 8 / result["s"] / 1e6


@pytest.mark.parametrize("direction, rate_mbit", [("up", 20.0), ("down", 8.0)])
def test_a_vehicles_link_carries_a_zeromq_transfer_at_its_rate(make_testbed, direction, rate_mbit):
    testbed = make_testbed(2, "rt")
    result = emu("link", "set", "--testbed", testbed.prefix, "--vehicle", "2", "--rate-mbit", str(rate_mbit),
                 "--direction", direction)
    assert result.returncode == 0, result.stderr
    shown = emu("link", "show", "--testbed", testbed.prefix, "--vehicle", "2").stdout.splitlines()
    unshaped = "up" if direction == "down" else "down"
    assert f"{testbed.prefix} v2 {direction}: rate {rate_mbit:g} Mbit/s" in shown
    assert any(line.startswith(f"{testbed.prefix} v2 {unshaped}: not shaped by livemap-emu") for line in shown)
    edge, vehicle = testbed.ns("edge"), testbed.ns("v2")
    if direction == "up":
        measured = _transfer_mbit(edge, vehicle, "tcp://10.254.0.1:7100", rate_mbit)
    else:
        measured = _transfer_mbit(vehicle, edge, "tcp://10.254.0.12:7100", rate_mbit)
    assert abs(measured - rate_mbit) <= RATE_TOLERANCE * rate_mbit, f"{measured:.2f} Mbit/s through a {rate_mbit} link"
    # v1's link is not shaped: the same transfer runs far faster than the rate set on v2
    assert _transfer_mbit(edge, testbed.ns("v1"), "tcp://10.254.0.1:7101", rate_mbit, 1.0) > 3 * rate_mbit


def test_clear_restores_the_kernels_qdisc(make_testbed):
    testbed = make_testbed(1, "cl")
    assert emu("link", "set", "--testbed", testbed.prefix, "--vehicle", "1", "--rate-mbit", "3").returncode == 0
    cleared = emu("link", "clear", "--testbed", testbed.prefix, "--vehicle", "1")
    assert cleared.stdout.strip() == f"cleared: {testbed.prefix} v1 up, {testbed.prefix} v1 down"
    qdiscs = json.loads(subprocess.run(["tc", "-n", testbed.ns("v1"), "-j", "qdisc", "show", "dev", "eth0"],
                                       capture_output=True, text=True, check=True).stdout)
    assert [q["kind"] for q in qdiscs] == ["noqueue"]
    again = emu("link", "clear", "--testbed", testbed.prefix, "--vehicle", "1")
    assert again.stdout.strip() == "cleared: nothing was shaped"


def test_a_device_with_a_qdisc_of_someone_else_is_left_alone(make_testbed):
    testbed = make_testbed(1, "fq")
    ns = testbed.ns("v1")
    subprocess.run(["tc", "-n", ns, "qdisc", "add", "dev", "eth0", "root", "handle", "5:", "tbf", "rate", "1mbit",
                    "burst", "10kb", "latency", "50ms"], check=True)
    refused = emu("link", "set", "--dev", "eth0", "--rate-mbit", "5", netns=ns)
    assert refused.returncode == 2
    assert refused.stderr.strip() == ("livemap-emu: error: eth0's root qdisc is tbf 5:, not livemap-emu's: left alone "
                                      "(remove it yourself to shape eth0 here)")
    assert "not shaped by livemap-emu (root qdisc tbf 5:)" in emu("link", "show", "--dev", "eth0", netns=ns).stdout
    subprocess.run(["tc", "-n", ns, "qdisc", "del", "dev", "eth0", "root"], check=True)
    shaped = emu("link", "set", "--dev", "eth0", "--rate-mbit", "5", netns=ns)
    assert shaped.returncode == 0, shaped.stderr
    assert emu("link", "show", "--dev", "eth0", netns=ns).stdout.strip() == "eth0: rate 5 Mbit/s"
    both = emu("link", "set", "--dev", "eth0", "--rate-mbit", "5", "--direction", "both", netns=ns)
    assert both.returncode == 2 and "tc shapes a device's egress only" in both.stderr
    missing = emu("link", "set", "--dev", "nosuch0", "--rate-mbit", "5", netns=ns)
    assert missing.stderr.strip() == "livemap-emu: error: --dev nosuch0: no such network interface in this namespace"


def test_delay_and_loss_use_netem_or_name_the_relay(make_testbed):
    from tools.emu.shaping import netem_available

    testbed = make_testbed(1, "ne")
    present, why = netem_available()
    result = emu("link", "set", "--testbed", testbed.prefix, "--vehicle", "1", "--rate-mbit", "10",
                 "--delay-ms", "15", "--loss-pct", "2")
    if present:
        assert result.returncode == 0, result.stderr
        shown = emu("link", "show", "--testbed", testbed.prefix, "--vehicle", "1").stdout
        assert f"{testbed.prefix} v1 up: rate 10 Mbit/s, delay 15 ms, loss 2%" in shown
    else:
        assert result.returncode == 2
        assert result.stderr.strip() == (
            f"livemap-emu: error: netem is not in this kernel (tc: {why}): delay and loss cannot be set with tc "
            f"here; use the user-space relay: livemap-emu relay --help")
        # refused before anything was changed
        assert "not shaped by livemap-emu" in emu("link", "show", "--testbed", testbed.prefix, "--vehicle", "1").stdout
    netem = emu("netem")
    assert netem.returncode == (0 if present else 1)
    assert netem.stdout.strip() == ("netem: present" if present else
                                    f"netem: absent ({why}); delay and loss go through `livemap-emu relay`")
