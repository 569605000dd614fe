"""The edge's management endpoint through the real daemon (issue 24): ``/metrics`` against ``/stats``,
``/map.geojson`` against a snapshot from the ZeroMQ snapshot socket, the page's WebSocket (snapshot, then deltas),
the connection limit, and JSON logs. The browser test of the page is ``tests/test_edge_web_browser.py``."""

from __future__ import annotations

import asyncio
import json
import socket
import time
import urllib.error
import urllib.request

import aiohttp
import pytest
import zmq
from geojson_pydantic import FeatureCollection
from prometheus_client.parser import text_string_to_metric_families

from livemap import wire
from tests.test_edge_server import (VEHICLE, WAIT_S, Client, make_frame, recv_msg, recv_results, start_edge,
                                    stop_edge, write_oracle_trace)
from tools.processes import wait_until


@pytest.fixture(scope="module")
def edge(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("edge-web")
    trace = write_oracle_trace(workdir / "trace", frames=4)
    e = start_edge(workdir, workers=1, deadline_s=10.0, web={"max_connections": 4, "idle_timeout_s": 2.0},
                   control={"policy": {"type": "static", "x": 1, "y": 3}},
                   data_plane={"detector": "oracle", "oracle_trace": str(trace)})
    try:
        yield e
    finally:
        stop_edge(e)


@pytest.fixture(scope="module")
def client(edge):
    c = Client()
    c.dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
    try:
        yield c
    finally:
        c.close()


def get(edge, path: str) -> tuple[int, str, bytes]:
    with urllib.request.urlopen(f"http://127.0.0.1:{edge.ports.http}{path}", timeout=WAIT_S) as resp:
        return resp.status, resp.headers.get("Content-Type", ""), resp.read()


def metrics(edge) -> dict[tuple[str, tuple], float]:
    """Every sample of ``/metrics``, parsed by prometheus_client's own parser: (name, sorted labels) -> value."""
    _, content_type, body = get(edge, "/metrics")
    assert content_type.startswith("text/plain; version=0.0.4")
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(body.decode()) for s in family.samples}


def upload_applied(edge, client, n: int, y: int = 3) -> None:
    for _ in range(n):
        client.index += 1
        frame_id, _ = client.upload(client.dealer, make_frame(client.index), y)
        assert recv_results(client.dealer, 1)[frame_id]["status"] == "applied", edge.log()


def test_metrics_agree_with_stats_and_count_each_upload(edge, client):
    before = metrics(edge)
    upload_applied(edge, client, 3, y=3)
    client.dealer.send_multipart([b"LMAP/0", b"nonsense"])  # one rejected message
    edge.wait_stats(lambda s: sum(s["messages_rejected"].values()) >= 1, "the bad message counted")
    stats = edge.stats()
    m = metrics(edge)
    assert m[("livemap_frames_received_total", ())] == stats["frames_received"]
    assert m[("livemap_frames_applied_total", ())] == stats["frames_applied"]
    for reason, n in stats["messages_rejected"].items():
        assert m[("livemap_messages_rejected_total", (("reason", reason),))] == n
    assert m[("livemap_map_objects", ())] == stats["map"]["objects"]
    assert m[("livemap_edge_vehicle_applied_total", (("vehicle_id", VEHICLE),))] == stats["vehicles"][VEHICLE]["applied"]
    # the three y=3 uploads: three more bytes observations and three more residence observations
    key = ("livemap_edge_upload_frame_bytes_count", (("y", "3"),))
    assert m[key] - before.get(key, 0) == 3
    key = ("livemap_edge_residence_seconds_count", (("y", "3"),))
    assert m[key] - before.get(key, 0) == 3
    # a y=3 upload carries the vehicle's stage times: detect, project, extract observed per stage
    assert m[("livemap_edge_upload_stage_seconds_count", (("stage", "detect"), ("y", "3")))] >= 3


def test_map_geojson_is_valid_and_matches_a_snapshot(edge, client):
    upload_applied(edge, client, 1)
    status, content_type, body = get(edge, "/map.geojson")
    assert status == 200 and content_type.split(";")[0] == "application/geo+json"
    doc = json.loads(body)
    FeatureCollection.model_validate(doc)  # RFC 7946 structure, by geojson-pydantic
    snap_sock = client.socket(zmq.DEALER, edge.snapshots, b"geojson-reader")
    snap_sock.send_multipart(wire.encode(wire.SnapshotRequest("geojson-reader", 1)))
    snapshot = recv_msg(snap_sock, wire.SnapshotMessage).snapshot
    assert snapshot.objects, "the uploads made objects"
    by_id = {f["id"]: f for f in doc["features"]}
    assert doc["properties"]["version"] == snapshot.version  # no frame in between: the same map
    assert sorted(by_id) == [o.id for o in snapshot.objects]
    for o in snapshot.objects:
        assert by_id[o.id]["geometry"]["coordinates"] == [round(float(v), 3) for v in o.position_m]
        assert by_id[o.id]["properties"]["vehicles"] == list(o.vehicles)
    assert doc["properties"]["crs"] == "local-enu-m"
    # round trip: the validated model dumps back to the same document
    assert json.loads(FeatureCollection.model_validate(doc).model_dump_json(exclude_none=True))["features"] \
        == [{k: v for k, v in f.items() if v is not None} for f in doc["features"]]


def test_websocket_sends_a_snapshot_then_each_delta_in_order(edge, client):
    async def scenario():
        async with aiohttp.ClientSession() as session:
            async with session.ws_connect(f"http://127.0.0.1:{edge.ports.http}/ws") as ws:
                hello = await ws.receive_json(timeout=WAIT_S)
                snapshot = await ws.receive_json(timeout=WAIT_S)
                assert hello["type"] == "hello" and snapshot["type"] == "snapshot"
                await asyncio.get_running_loop().run_in_executor(None, upload_applied, edge, client, 2)
                deltas = []
                while len(deltas) < 2:
                    msg = await ws.receive_json(timeout=WAIT_S)
                    if msg["type"] == "delta":
                        deltas.append(msg)
                return snapshot, deltas

    snapshot, deltas = asyncio.run(scenario())
    assert [d["version"] for d in deltas] == [snapshot["version"] + 1, snapshot["version"] + 2]
    ids = {o["id"] for o in snapshot["objects"]}
    for d in deltas:
        ids = (ids - set(d["removed"])) | {o["id"] for o in d["changed"]}
    final = json.loads(get(edge, "/map.geojson")[2])
    assert ids == {f["id"] for f in final["features"]}


def test_connections_beyond_the_limit_get_503_and_idle_ones_are_closed(edge):
    async def scenario():
        async with aiohttp.ClientSession() as session:
            url = f"http://127.0.0.1:{edge.ports.http}"
            sockets = [await session.ws_connect(f"{url}/ws") for _ in range(4)]  # max_connections: 4
            async with session.get(f"{url}/stats") as resp:
                refused = resp.status
            for ws in sockets:
                await ws.close()
            async with session.get(f"{url}/stats") as resp:
                after = resp.status
            return refused, after

    assert asyncio.run(scenario()) == (503, 200)
    # an idle connection (no request at all) does not stay open past the idle timeout (2 s here)
    with socket.create_connection(("127.0.0.1", edge.ports.http), timeout=WAIT_S) as raw:
        started = time.monotonic()
        raw.settimeout(WAIT_S)
        assert raw.recv(1) == b""  # the server closed it
        assert time.monotonic() - started < WAIT_S


def test_unknown_paths_and_methods_are_refused(edge):
    with pytest.raises(urllib.error.HTTPError) as err:
        get(edge, "/nothing-here")
    assert err.value.code == 404
    request = urllib.request.Request(f"http://127.0.0.1:{edge.ports.http}/stats", data=b"x", method="POST")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(request, timeout=WAIT_S)
    assert err.value.code == 405


def test_json_logs_one_object_per_line_with_the_event_fields(tmp_path):
    trace = write_oracle_trace(tmp_path / "trace", frames=2)
    from tools.processes import EDGE, LoopbackPorts, Supervisor

    ports = LoopbackPorts.allocate()
    with Supervisor(tmp_path) as supervisor:
        daemon = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1,
                                         "data_plane": {"detector": "oracle", "oracle_trace": str(trace)}},
                                  extra_args=["--log-format", "json"])
        daemon.wait_ready(60.0)
        c = Client()
        try:
            bad = c.socket(zmq.DEALER, ports.vehicle_endpoints()["upload"], b"v9")
            bad.send_multipart([b"LMAP/0", b"x"])
            wait_until(lambda: "message_rejected" in daemon.log(), WAIT_S, "the rejection logged")
        finally:
            c.close()
    lines = [json.loads(line) for line in daemon.log().splitlines() if line.strip()]
    keys = {"time", "level", "daemon", "logger", "message", "vehicle_id", "frame_id", "event", "reason"}
    assert all(keys <= set(line) for line in lines), lines[:3]
    ready = [line for line in lines if line["event"] == "ready"]
    assert len(ready) == 1 and ready[0]["daemon"] == "livemap-edge"
    rejected = [line for line in lines if line["event"] == "message_rejected"]
    assert rejected and rejected[0]["vehicle_id"] == "v9" and rejected[0]["reason"]
