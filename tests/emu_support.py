"""What the testbed tests share: the skip when namespaces cannot be made, testbeds that are always removed,
and Python run inside a namespace."""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@functools.cache
def netns_unavailable() -> str | None:
    """Why these tests cannot run here, or None: they need root and a kernel and iproute2 with ``ip netns``."""
    if os.geteuid() != 0:
        return "the testbed needs root (network namespaces, veth, tc)"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "iproute2 (ip, tc) is not installed"
    probe = f"lmprobe{uuid.uuid4().hex[:8]}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` does not work here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def skip_without_netns():
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)


def unique_prefix(tag: str) -> str:
    return f"t{tag}{uuid.uuid4().hex[:6]}"


@pytest.fixture
def make_testbed():
    """``make_testbed(vehicles)`` -> a Testbed that is up; every one made is taken down afterwards, whatever
    the test did."""
    skip_without_netns()
    from tools.emu.testbed import Testbed, down

    made = []

    def make(vehicles: int = 1, tag: str = "b") -> Testbed:
        testbed = Testbed(unique_prefix(tag), vehicles)
        made.append(testbed.prefix)
        testbed.up()
        return testbed

    try:
        yield make
    finally:
        for prefix in made:
            down(prefix, quiet=True)


def emu(*args: str, netns: str | None = None, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    """``livemap-emu ARGS`` as a user runs it (in namespace ``netns`` through ``ip netns exec``)."""
    cmd = [sys.executable, "-m", "tools.emu.cli", *args]
    if netns:
        cmd = ["ip", "netns", "exec", netns, *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=_env(), cwd=ROOT)


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}


def ns_python(netns: str, code: str, *args: str) -> subprocess.Popen:
    """Start ``python -c CODE ARGS`` in a namespace; its stdout is a pipe of text lines."""
    return subprocess.Popen(["ip", "netns", "exec", netns, sys.executable, "-c", code, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)


def read_line(proc: subprocess.Popen, timeout_s: float, what: str) -> str:
    """The next line of ``proc``'s stdout, waiting at most ``timeout_s`` (a TimeoutError naming ``what``)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(left):
                raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}; stderr so far: "
                                   f"{_stderr_if_done(proc)}")
            line = proc.stdout.readline()
            if line:
                return line.rstrip("\n")
            if proc.poll() is not None:
                raise RuntimeError(f"{what}: the process exited ({proc.returncode}): {proc.stderr.read()}")
    finally:
        sel.close()


def _stderr_if_done(proc: subprocess.Popen) -> str:
    return proc.stderr.read() if proc.poll() is not None else "(still running)"


def stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)


def start_relay(testbed, vehicle: int, ports: list[int], *args: str, stats: Path | None = None) -> subprocess.Popen:
    """``livemap-emu relay --testbed P --vehicle K --ports ...`` as a process, once it listens."""
    cmd = [sys.executable, "-m", "tools.emu.cli", "relay", "--testbed", testbed.prefix, "--vehicle", str(vehicle),
           "--ports", ",".join(map(str, ports)), *args, *(["--stats", str(stats)] if stats else [])]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    line = read_line(proc, 60.0, "the relay to listen")
    assert line.startswith("livemap-emu relay: tcp") or line.startswith("livemap-emu relay: udp"), line
    return proc


def json_line(proc: subprocess.Popen, timeout_s: float, what: str) -> dict:
    return json.loads(read_line(proc, timeout_s, what))
