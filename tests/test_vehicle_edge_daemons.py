"""The vehicle against the real edge: ``python -m edge_server`` and ``python -m vehicle_agent`` on loopback.

Issue 25: at y = 4 the vehicle matches its frames against its replica and ships the proposals; the real edge
accepts them when they were made against its current map version (``proposals_accepted`` in its map counters).
Every wait is bounded and every process is killed in a finaliser.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import yaml

from livemap.trace import open_trace
from tools.demo import free_ports

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 60.0


def stats(port: int) -> dict | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/stats", timeout=1) as reply:
            return json.loads(reply.read())
    except OSError:
        return None


def daemon(module: str, config: dict, root: Path, name: str) -> subprocess.Popen:
    path = root / f"{name}.yaml"
    path.write_text(yaml.safe_dump(config))
    env = {**{k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")},
           "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", module, "--config", str(path)], cwd=ROOT, env=env,
                            stdout=open(root / f"{name}.log", "w"), stderr=subprocess.STDOUT)


def wait_for(condition, what: str, timeout_s: float = WAIT_S, every_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        assert time.monotonic() < deadline, f"gave up after {timeout_s:g} s waiting for {what}"
        time.sleep(every_s)


def test_y4_proposals_are_accepted_by_the_real_edge(small_trace, tmp_path):
    upload, deltas, snapshots, http = free_ports(4)
    endpoints = {"upload": f"tcp://127.0.0.1:{upload}", "deltas": f"tcp://127.0.0.1:{deltas}",
                 "snapshots": f"tcp://127.0.0.1:{snapshots}"}
    data_plane = {"detector": "oracle", "features": "orb"}
    processes: list[subprocess.Popen] = []
    try:
        edge = daemon("edge_server", {"endpoints": {**endpoints, "stats_http": f"127.0.0.1:{http}"}, "workers": 1,
                                      "data_plane": {**data_plane, "oracle_trace": str(small_trace)}},
                      tmp_path, "edge")
        processes.append(edge)
        wait_for(lambda: edge.poll() is not None or stats(http), "the edge's GET /stats")
        assert edge.poll() is None, (tmp_path / "edge.log").read_text()
        source = {"type": "trace", "path": str(small_trace)}
        vehicle = daemon("vehicle_agent", {"vehicle_id": "cav_0", "source": source, "partition": 4,
                                           "replay": "realtime", "max_in_flight": 1, "endpoints": endpoints,
                                           "records": str(tmp_path / "cav_0.jsonl"), "data_plane": data_plane},
                         tmp_path, "cav_0")
        processes.append(vehicle)
        assert vehicle.wait(timeout=WAIT_S) == 0, (tmp_path / "cav_0.log").read_text()[-3000:]
        final = stats(http)
        edge.send_signal(signal.SIGTERM)
        assert edge.wait(timeout=WAIT_S) == 0, (tmp_path / "edge.log").read_text()[-3000:]
    finally:
        for proc in processes:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    frames = len(open_trace(small_trace).frame_records("cav_0"))
    rows = [json.loads(line) for line in (tmp_path / "cav_0.jsonl").read_text().splitlines()]
    assert sorted(r["index"] for r in rows) == list(range(frames))
    # A loaded machine may start a realtime frame a whole frame late: it is skipped, never sent.
    applied = [r["index"] for r in rows if (r["y"], r["mode"], r["status"]) == (4, "edge", "applied")]
    assert all((r["status"], r["reason"]) == ("skipped", "late") for r in rows if r["index"] not in applied), rows
    assert len(applied) >= 2 and final["frames_applied"] == len(applied), final
    counters = final["map"].get("counters")
    assert counters is not None, f"the edge's GET /stats has no map counters (issue 17, item 7): {final['map']}"
    # Every frame carried proposals. One vehicle at 5 fps has its replica at the edge's version when it matches
    # (the delta of its previous frame arrives within the 200 ms between frames): all accepted (measured: 8 of 8
    # idle; 3 of 3 with two busy processes on the two cores, 5 frames skipped late); one may be re-matched where
    # a delta comes late.
    assert counters["proposals_accepted"] + counters["proposals_rematched"] == len(applied), counters
    assert counters["proposals_accepted"] >= len(applied) - 1, counters
