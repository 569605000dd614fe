"""Issue 21, item 2, through the real daemons (``tools.processes``): with CURVE only enrolled keys write to or
read from the edge, a revoked key is refused once its file is removed (no restart), a vehicle's id is its key's;
ten seconds of heartbeats under a connected vehicle's id do not cut it off, with CURVE and without; a missing or
bad key file is one line and exit status 2."""

from __future__ import annotations

import json
import shutil
import signal
import time
from pathlib import Path

import pytest
import zmq

from livemap import wire
from livemap.security import ClientKeys, KeySet
from tests.test_edge_server import (WAIT_S, fixed_plane, make_frame, recv_msg, recv_results, start_edge, stop_edge,
                                    wait_delta)
from tools.processes import EDGE, VEHICLE, LoopbackPorts, Supervisor, edge_stats, trace_source, wait_until

HIJACK_S = 10.0
QUIET_S = 1.0  # how long a refused client is watched for a reply it must not get


class Sockets:
    def __init__(self):
        self.ctx = zmq.Context()
        self.all: list[zmq.Socket] = []

    def open(self, kind: int, endpoint: str, keys: ClientKeys | None, identity: bytes | None = None) -> zmq.Socket:
        sock = self.ctx.socket(kind)
        self.all.append(sock)
        sock.setsockopt(zmq.LINGER, 0)
        if identity is not None:
            sock.setsockopt(zmq.IDENTITY, identity)
        if kind == zmq.SUB:
            sock.setsockopt(zmq.SUBSCRIBE, b"")
        if keys is not None:
            keys.client(sock)
        sock.connect(endpoint)
        return sock

    def close(self) -> None:
        for sock in self.all:
            sock.close(linger=0)
        self.ctx.term()


def send(sock: zmq.Socket, frames: list[bytes]) -> bool:
    """Without blocking: a DEALER whose handshake the edge refused has no connection left to queue on."""
    try:
        sock.send_multipart(frames, zmq.NOBLOCK)
    except zmq.Again:
        return False
    return True


def upload(dealer: zmq.Socket, seq: int, index: int, vehicle: str = "v0", y: int = 3) -> str:
    frame = make_frame(index, vehicle=vehicle)
    send(dealer, wire.encode(wire.Upload(seq, fixed_plane().vehicle_stages(frame, y))))
    return frame.frame_id


def nothing_within(sock: zmq.Socket, seconds: float = QUIET_S) -> bool:
    return sock.poll(int(seconds * 1000)) == 0


def deltas_named(sub: zmq.Socket) -> set[str]:
    """Every frame id in the deltas waiting on ``sub`` now."""
    named: set[str] = set()
    while sub.poll(0):
        named |= set(wire.decode(sub.recv_multipart(), expect=(wire.DeltaMessage,)).delta.frames)
    return named


def caught_up(sub: zmq.Socket, writer: zmq.Socket, seq: list[int], index: list[int]) -> None:
    """Upload until ``sub`` receives a delta (a SUB's subscription takes a moment after it connects)."""
    for _ in range(60):
        seq[0] += 1
        index[0] += 1
        frame_id = upload(writer, seq[0], index[0])
        assert recv_results(writer, 1)[frame_id]["status"] == "applied"
        try:
            wait_delta(sub, frame_id, 0.25)
            return
        except AssertionError:
            continue
    raise AssertionError("the enrolled SUB never received a delta")


# ------------------------------------------------------------------------------------------ enrolment


def test_only_enrolled_keys_write_and_read_and_a_removed_key_is_refused(tmp_path):
    keys = KeySet(tmp_path / "keys", reload_s=0.1)
    writer_keys, reader_keys, other_keys = keys.client("v0"), keys.client("reader"), keys.client("other")
    stranger_keys = keys.client("stranger", enrol=False)
    edge = start_edge(tmp_path / "edge", workers=1, deadline_s=10.0, security=keys.edge_section())
    s = Sockets()
    try:
        seq, index = [0], [0]
        writer = s.open(zmq.DEALER, edge.upload, writer_keys)
        reader = s.open(zmq.SUB, edge.deltas, reader_keys)
        caught_up(reader, writer, seq, index)
        seq[0] += 1
        index[0] += 1
        through_worker = upload(writer, seq[0], index[0], y=1)  # the edge's workers (ipc, no CURVE) still serve
        assert recv_results(writer, 1)[through_worker]["status"] == "applied"
        start = edge.stats()
        assert start["security"]["curve"] is True and start["security"]["enrolled"] == 3

        # An unenrolled writer (a key the edge does not know, or no key at all) under the writer's own id.
        stranger = s.open(zmq.DEALER, edge.upload, stranger_keys)
        plain = s.open(zmq.DEALER, edge.upload, None, identity=b"v0")
        stranger_frames = {upload(stranger, 1, 900), upload(plain, 1, 901)}
        send(stranger, wire.encode(wire.Heartbeat(1, "v0")))
        assert nothing_within(stranger) and nothing_within(plain, 0.1)
        # An unenrolled reader: no delta, no snapshot.
        stranger_sub = s.open(zmq.SUB, edge.deltas, stranger_keys)
        stranger_snap = s.open(zmq.DEALER, edge.snapshots, stranger_keys)
        send(stranger_snap, wire.encode(wire.SnapshotRequest("stranger", 1)))
        # its writer, SUB and snapshot DEALER each refused at the handshake (a refused SUB never subscribes)
        edge.wait_stats(lambda st: st["security"]["handshakes_refused"] == 3, "3 refused handshakes")
        seq[0] += 1
        index[0] += 1
        honest = upload(writer, seq[0], index[0])
        assert recv_results(writer, 1)[honest]["status"] == "applied"
        assert honest in wait_delta(reader, honest).delta.frames
        assert nothing_within(stranger_sub, 0.2) and nothing_within(stranger_snap, 0.2)
        stats = edge.stats()
        assert stats["frames_received"] == start["frames_received"] + 1  # only the enrolled writer's frame
        assert stranger_frames.isdisjoint(deltas_named(reader))
        assert stats["security"]["handshakes_refused"] == 3  # refused once: ZeroMQ does not retry by itself

        # An enrolled key claiming another vehicle's id: refused and counted, the claimant told.
        other = s.open(zmq.DEALER, edge.upload, other_keys)
        claimed = upload(other, 1, 950, vehicle="v0")
        result = recv_results(other, 1)[claimed]
        assert (result["status"], result["reason"], result["seq"]) == ("rejected", "identity_mismatch", 1)
        other.send_multipart(wire.encode(wire.Heartbeat(2, "v0")))
        assert nothing_within(other, 0.3)
        assert edge.wait_stats(lambda st: st["messages_rejected"].get("identity_mismatch") == 2, "2 mismatches")

        # The enrolled reader's snapshot, then its key removed: refused on the open connections too.
        snap = s.open(zmq.DEALER, edge.snapshots, reader_keys)
        snap.send_multipart(wire.encode(wire.SnapshotRequest("reader", 7)))
        assert recv_msg(snap, wire.SnapshotMessage).seq == 7
        (keys.enrolled / "reader.key").unlink()
        edge.wait_stats(lambda st: st["security"]["enrolled"] == 2 and st["counters"].get("deltas_rebound") == 1,
                        "the revocation to be picked up")
        assert send(snap, wire.encode(wire.SnapshotRequest("reader", 8)))  # its connection is still open
        assert nothing_within(snap)
        edge.wait_stats(lambda st: st["messages_rejected"].get("unenrolled") == 1, "the revoked request counted")
        deltas_named(reader)  # what it received before the delta socket was bound afresh
        fresh = s.open(zmq.SUB, edge.deltas, writer_keys)  # an enrolled reader gets the deltas after it
        caught_up(fresh, writer, seq, index)
        seq[0] += 1
        index[0] += 1
        after = upload(writer, seq[0], index[0])
        assert recv_results(writer, 1)[after]["status"] == "applied" and after in wait_delta(fresh, after).delta.frames
        assert after not in deltas_named(reader) and nothing_within(reader, 0.3)
        assert edge.stats()["security"]["handshakes_refused"] > stats["security"]["handshakes_refused"]
    finally:
        s.close()
        stop_edge(edge)
    for name in ("v0", "reader", "other", "stranger"):
        for path in keys.pairs[name]:
            for line in path.read_text().splitlines():
                if "key =" in line:
                    assert line.split('"')[1] not in edge.daemon.log()  # no key, public or secret, is logged


# ------------------------------------------------------------------------------------------ the hijack


def _hijack(tmp_path: Path, small_trace: Path, curve: bool) -> None:
    """A vehicle is up; a second connection under its id sends heartbeats for ten seconds (with CURVE: an enrolled
    key of its own, claiming the vehicle's id; without: the vehicle's DEALER identity); then the vehicle replays
    its frames. It must never lose the edge, and the intruder must get no answer."""
    keys = KeySet(tmp_path / "keys", reload_s=0.1) if curve else None
    ports = LoopbackPorts.allocate()
    data_plane = {"detector": "oracle", "features": "none"}
    security = {"security": keys.edge_section()} if keys else {}
    vsecurity = {"security": keys.vehicle_section("cav_0")} if keys else {}
    s = Sockets()
    with Supervisor(tmp_path / "run") as supervisor:
        edge = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1, **security,
                                       "data_plane": {**data_plane, "oracle_trace": str(small_trace)}})
        edge.wait_ready()
        replay_start = time.time() + HIJACK_S + 10.0  # it waits (heartbeats) while the intruder works, then replays
        vehicle = supervisor.start(VEHICLE, {"vehicle_id": "cav_0", "partition": 3, "endpoints": ports.vehicle_endpoints(),
                                             **trace_source(small_trace, replay="realtime",
                                                            replay_start_unix_s=replay_start),
                                             "records": str(tmp_path / "cav_0.jsonl"), "data_plane": data_plane,
                                             **vsecurity}, name="cav_0")
        vehicle.wait_ready()
        vehicle.wait_for(lambda: (st := edge_stats(ports.stats_url)) and st["counters"].get("snapshots_served", 0) >= 1
                         and st["vehicles"].get("cav_0", {}).get("alive"), WAIT_S, "cav_0 to be up at the edge")
        intruder = s.open(zmq.DEALER, ports.vehicle_endpoints()["upload"], keys.client("intruder") if keys else None,
                          identity=b"cav_0")
        sent = answered = 0
        end = time.monotonic() + HIJACK_S
        while time.monotonic() < end:
            sent += send(intruder, wire.encode(wire.Heartbeat(sent + 1, "cav_0")))
            if intruder.poll(20):
                intruder.recv_multipart()
                answered += 1
        assert vehicle.running, "the vehicle ended before the intruder's ten seconds did: the test is invalid"
        assert vehicle.wait(WAIT_S + HIJACK_S) == 0, vehicle.log(3000)
        final = edge_stats(ports.stats_url)
    s.close()
    assert answered == 0 and sent >= 100
    summary = vehicle.log().strip().splitlines()[-1]
    assert "edge_down" not in summary and "edge_up=1" in summary, summary  # never lost the edge
    rows = [json.loads(line) for line in (tmp_path / "cav_0.jsonl").read_text().splitlines()]
    applied = [r for r in rows if (r["mode"], r["status"]) == ("edge", "applied")]
    assert all((r["status"], r["reason"]) == ("skipped", "late") for r in rows if r not in applied), rows
    assert len(applied) >= 2 and final["vehicles"]["cav_0"]["applied"] == len(applied), final
    vehicle_heartbeats = int(summary.split("heartbeats_sent=")[1].split(",")[0].split(";")[0])
    if curve:  # every intruder heartbeat read, refused for its claim, and counted
        assert final["messages_rejected"] == {"identity_mismatch": sent}, final["messages_rejected"]
    else:  # the intruder's connection is never read: the edge's heartbeats are all the vehicle's
        assert final["messages_rejected"] == {} and final["counters"]["heartbeats"] <= vehicle_heartbeats, final
    assert final["counters"]["heartbeats"] <= vehicle_heartbeats


def test_heartbeats_under_a_vehicles_id_do_not_cut_it_off_with_curve(small_trace, tmp_path):
    _hijack(tmp_path, small_trace, curve=True)


@pytest.mark.slow  # the same hijack as with CURVE (27 s); the default suite keeps that one
def test_heartbeats_under_a_vehicles_id_do_not_cut_it_off_without_curve(small_trace, tmp_path):
    _hijack(tmp_path, small_trace, curve=False)


# ------------------------------------------------------------------------------------------ bad keys


@pytest.mark.parametrize("what", ["missing", "garbage"])
def test_missing_or_bad_keys_are_one_line_and_exit_2(tmp_path, small_trace, what):
    keys = KeySet(tmp_path / "keys", reload_s=0.1)
    edge_cfg = {"security": keys.edge_section()}
    vehicle_cfg = {"vehicle_id": "cav_0", **trace_source(small_trace), "security": keys.vehicle_section("cav_0")}
    if what == "missing":
        bad = tmp_path / "keys" / "nowhere.key_secret"
        edge_cfg["security"]["server_secret_key"] = vehicle_cfg["security"]["secret_key"] = str(bad)
        expected = f"{bad}: not found"
    else:
        bad = tmp_path / "keys" / "garbage.key_secret"
        bad.write_text("-----BEGIN NOT A KEY-----\n")
        bad.chmod(0o600)
        edge_cfg["security"]["server_secret_key"] = vehicle_cfg["security"]["secret_key"] = str(bad)
        expected = f"{bad}: not a key file (ValueError)"
    with Supervisor(tmp_path / "run") as supervisor:
        edge = supervisor.start(EDGE, edge_cfg)
        vehicle = supervisor.start(VEHICLE, vehicle_cfg, name="cav_0")
        assert edge.wait(WAIT_S) == 2 and vehicle.wait(WAIT_S) == 2
    assert edge.log().splitlines() == [
        f"livemap-edge: error: {edge.config_path}: security.server_secret_key: {expected}"]
    assert vehicle.log().splitlines() == [
        f"livemap-vehicle: error: {vehicle.config_path}: security.secret_key: {expected}"]


def test_a_missing_enrolment_folder_is_one_line_and_exit_2(tmp_path):
    keys = KeySet(tmp_path / "keys", reload_s=0.1)
    section = {**keys.edge_section(), "authorized_keys_dir": str(tmp_path / "nowhere")}
    with Supervisor(tmp_path / "run") as supervisor:
        edge = supervisor.start(EDGE, {"security": section})
        assert edge.wait(WAIT_S) == 2
    assert edge.log().splitlines() == [f"livemap-edge: error: {edge.config_path}: security.authorized_keys_dir: "
                                       f"{tmp_path / 'nowhere'}: not found"]


def test_a_vehicle_enrolled_after_it_started_gets_through_without_a_restart(small_trace, tmp_path):
    """ZeroMQ does not retry a refused CURVE handshake: the vehicle makes its connections afresh while its link is
    down, and the edge lists its folder again at an unknown key, so copying the key in is enough."""
    keys = KeySet(tmp_path / "keys", reload_s=0.1)
    section = keys.vehicle_section("cav_0")
    (keys.enrolled / "cav_0.key").unlink()  # made, not yet enrolled
    ports = LoopbackPorts.allocate()
    data_plane = {"detector": "oracle", "features": "none"}
    with Supervisor(tmp_path / "run") as supervisor:
        edge = supervisor.start(EDGE, {"endpoints": ports.edge_endpoints(), "workers": 1,
                                       "security": keys.edge_section(),
                                       "data_plane": {**data_plane, "oracle_trace": str(small_trace)}})
        edge.wait_ready()
        vehicle = supervisor.start(VEHICLE, {"vehicle_id": "cav_0", "partition": 3, "endpoints": ports.vehicle_endpoints(),
                                             "edge_timeout_s": 1.0, "heartbeat_s": 0.2,
                                             **trace_source(small_trace, replay="realtime",
                                                            replay_start_unix_s=time.time() + 30.0),
                                             "records": str(tmp_path / "cav_0.jsonl"), "data_plane": data_plane,
                                             "security": section}, name="cav_0")
        vehicle.wait_ready()
        edge.wait_for(lambda: (edge_stats(ports.stats_url) or {}).get("security", {}).get("handshakes_refused", 0) >= 3,
                      WAIT_S, "the vehicle's three connections to be refused")
        assert "cav_0" not in edge_stats(ports.stats_url)["vehicles"]
        shutil.copy(keys.pairs["cav_0"][0], keys.enrolled / "cav_0.key")
        stats = vehicle.wait_for(lambda: (st := edge_stats(ports.stats_url)) and st["counters"].get("snapshots_served")
                                 and st["vehicles"].get("cav_0", {}).get("alive") and st, WAIT_S,
                                 "the vehicle to be served once its key is enrolled")
        assert stats["security"]["enrolled"] == 1
        vehicle.send_signal(signal.SIGTERM)
        assert vehicle.wait(WAIT_S) == 0
    summary = vehicle.log().strip().splitlines()[-1]
    assert "edge_up=1" in summary and "edge_reconnects=" in summary, summary


# ------------------------------------------------------------------------------------------ attribution


def test_under_curve_a_rejected_message_counts_against_its_key_s_vehicle_not_its_routing_identity(tmp_path):
    """A message rejected before its sender is known was counted under the ROUTER's routing identity, which the
    client chooses: an enrolled v0 connecting as b"v1" had its garbage counted against v1. Now against the id
    its key is enrolled under, and a revoked key's messages in one bucket (``messages_rejected_unattributed``)."""
    keys = KeySet(tmp_path / "keys", reload_s=0.1)
    v0_keys, v1_keys = keys.client("v0"), keys.client("v1")
    edge = start_edge(tmp_path / "edge", workers=1, security=keys.edge_section())
    s = Sockets()
    try:
        v1 = s.open(zmq.DEALER, edge.upload, v1_keys)  # its own routing identity: one libzmq makes up
        v1.send_multipart(wire.encode(wire.Heartbeat(1, "v1")))
        recv_msg(v1, wire.Heartbeat)
        posing = s.open(zmq.DEALER, edge.upload, v0_keys, identity=b"v1")
        for _ in range(3):
            posing.send_multipart([b"junk"])
        st = edge.wait_stats(lambda st: st["messages_rejected"].get("truncated") == 3, "3 truncated messages")
        assert st["vehicles"]["v0"]["rejected"] == {"truncated": 3}  # tracked from its first message, bad as it was
        assert st["vehicles"]["v1"]["rejected"] == {} and st["messages_rejected_unattributed"] == {}
        # v0's key removed: its open connection's messages belong to no vehicle, one bucket
        (keys.enrolled / "v0.key").unlink()
        edge.wait_stats(lambda st: st["security"]["enrolled"] == 1, "the revocation to be picked up")
        posing.send_multipart([b"junk"])
        st = edge.wait_stats(lambda st: st["messages_rejected"].get("unenrolled") == 1, "the revoked message counted")
        assert st["messages_rejected_unattributed"] == {"unenrolled": 1}
        assert st["vehicles"]["v0"]["rejected"] == {"truncated": 3} and st["vehicles"]["v1"]["rejected"] == {}
    finally:
        s.close()
        stop_edge(edge)
