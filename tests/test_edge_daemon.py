"""The real ``livemap-edge`` (``tests.test_edge_server``'s helpers) on what its queue logic promises and what
``GET /stats`` shows: the stage and map counters of the owner and of each worker, deltas in arrival order when
workers finish out of order, the deadline drop at the queue head, and every frame answered at shutdown."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import zmq

from livemap import wire
from livemap.pipeline import Intermediate
from tests.test_edge_server import (VEHICLE, Client, fixed_plane, make_frame, recv_msg, recv_results, start_edge,
                                    stop_edge, wait_delta)

DETECTOR = Path(__file__).resolve().parents[1] / "models" / "detector.onnx"
HEAVY_BOXES = 50  # a y = 1 frame with this many boxes keeps a worker busy for 20 ms or more (unloaded)


def zero_depth_frame(index: int):
    """The standard frame with no depth inside the fixed box: its one detection is ``invalid_depth``."""
    frame = make_frame(index)
    frame.depth_m[15:31, 20:41] = 0.0
    return frame


def nan_position_upload(seq: int, index: int) -> list[bytes]:
    """A y = 3 upload whose one detection has a NaN position (the wire lets it through; the owner drops it)."""
    inter = fixed_plane().vehicle_stages(make_frame(index), 3)
    positions = np.full_like(inter.arrays["positions"], np.nan)
    return wire.encode(wire.Upload(seq, Intermediate(inter.header, {**inter.arrays, "positions": positions})))


def subscribe(client: Client, edge) -> zmq.Socket:
    """A SUB that has caught a delta (no slow joiner), using y = 3 frames far back in time (indices 0..)."""
    sub = client.socket(zmq.SUB, edge.deltas)
    for k in range(40):
        frame_id, _ = client.upload(client.dealer, make_frame(k), 3)
        assert recv_results(client.dealer, 1)[frame_id]["status"] == "applied", edge.log()
        try:
            wait_delta(sub, frame_id, 0.25)
            return sub
        except AssertionError:
            continue
    raise AssertionError("the SUB never received a delta")


def test_stage_detector_and_map_counters_of_the_owner_and_each_worker_reach_stats(tmp_path):
    edge = start_edge(tmp_path, workers=2, deadline_s=30.0,
                      data_plane={"detector": str(DETECTOR), "onnx_threads": 1})
    c = Client()
    try:
        zeros = lambda *names: dict.fromkeys(names, 0)
        plane_names = ("invalid_depth", "duplicate_detections", "nonfinite_features", "nonfinite_positions")
        detector_names = ("frames", "detections", "nonfinite_predictions", "bad_images")
        start = edge.stats()
        assert start["data_plane"] == {"owner": zeros(*plane_names), "workers": zeros(*plane_names)}
        assert start["detector"] == {"owner": zeros(*detector_names), "workers": zeros(*detector_names)}
        assert "features" not in start  # no feature extractor configured
        assert start["map"]["counters"] == {}  # nothing applied yet

        c.dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        sent = []
        for k in range(2):  # a worker projects them: 1 invalid depth each
            sent.append(c.upload(c.dealer, zero_depth_frame(10 + k), 1)[0])
        for k in range(3):  # a worker merges the two boxes of one car: 1 duplicate each
            sent.append(c.upload(c.dealer, make_frame(12 + k), 1, plane=fixed_plane(n_boxes=2))[0])
        for k in range(2):  # the owner's own stages drop the NaN position: 1 each
            c.seq += 1
            c.dealer.send_multipart(nan_position_upload(c.seq, 15 + k))
            sent.append(make_frame(15 + k).frame_id)
        for k in range(2):  # a worker runs the ONNX detector: 1 frame each
            sent.append(c.upload(c.dealer, make_frame(17 + k), 0)[0])
        results = recv_results(c.dealer, len(sent))
        assert {f: r["status"] for f, r in results.items()} == dict.fromkeys(sent, "applied"), edge.log()

        stats = edge.wait_stats(lambda s: s["frames_in_progress"] == 0, "every frame answered")
        assert stats["data_plane"] == {
            "owner": {**zeros(*plane_names), "nonfinite_positions": 2},
            "workers": {**zeros(*plane_names), "invalid_depth": 2, "duplicate_detections": 3}}
        # The model finds nothing in the synthetic frame (a flat red box on grey; measured), so y = 0 adds no object.
        assert stats["detector"] == {"owner": zeros(*detector_names),
                                     "workers": {**zeros(*detector_names), "frames": 2}}
        per_worker = [w["counters"] for w in stats["workers"].values()]
        for section in ("data_plane", "detector"):
            summed = {k: sum(w.get(section, {}).get(k, 0) for w in per_worker) for k in stats[section]["workers"]}
            assert summed == stats[section]["workers"], per_worker
        assert sum(w["processed"] for w in stats["workers"].values()) == 7  # all but the two y = 3 frames
        # Only the duplicate-box frames see the car: the first creates it, the next two match it.
        assert stats["map"]["counters"] == {"frames_applied": 9, "objects_created": 1, "objects_expired": 0, "objects_reidentified": 0,
                                            "objects_shed": 0, "proposals_accepted": 0, "proposals_rematched": 0,
                                            "proposals_outside_gate": 0, "velocities_clamped": 0,
                                            "views_agreeing": 0, "views_disagreeing": 0, "views_disputed": 0, "matches_beyond_gate": 0,
                                            "offset_updates": 0, "views_not_combined": 0}
        snap_sock = c.socket(zmq.DEALER, edge.snapshots, b"snap-v0")
        snap_sock.send_multipart(wire.encode(wire.SnapshotRequest(VEHICLE, 1)))
        snapshot = recv_msg(snap_sock, wire.SnapshotMessage).snapshot
        assert len(snapshot.objects) == 1 and snapshot.version == 9
    finally:
        c.close()
        stop_edge(edge)


def test_deltas_and_results_go_out_in_arrival_order_when_workers_finish_out_of_order(tmp_path):
    edge = start_edge(tmp_path, workers=2, deadline_s=30.0)
    c = Client()
    try:
        c.dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        sub = subscribe(c, edge)
        heavy = fixed_plane(n_boxes=HEAVY_BOXES)
        # Each heavy y = 1 frame keeps a worker busy; each y = 3 frame right behind it is done by the owner at once.
        uploads = [(make_frame(100), 1, heavy), (make_frame(101), 3, None), (make_frame(102), 1, heavy),
                   (make_frame(103), 3, None)]
        inters = [(plane or fixed_plane()).vehicle_stages(f, y) for f, y, plane in uploads]
        for inter in inters:
            c.seq += 1
            c.dealer.send_multipart(wire.encode(wire.Upload(c.seq, inter)))
        order = [recv_msg(c.dealer, wire.Result) for _ in uploads]
        ids = [f.frame_id for f, _, _ in uploads]
        assert [(r.frame_id, r.status) for r in order] == [(i, "applied") for i in ids], edge.log()
        deltas = [recv_msg(sub, wire.DeltaMessage).delta for _ in uploads]
        assert [d.frames for d in deltas] == [(i,) for i in ids]
        assert [d.version for d in deltas] == [r.version for r in order] == \
            list(range(order[0].version, order[0].version + 4))
    finally:
        c.close()
        stop_edge(edge)


def test_frames_waiting_past_the_deadline_are_dropped_at_the_queue_head(tmp_path):
    edge = start_edge(tmp_path, workers=1, queue_size=100, deadline_s=0.2,
                      limits={"vehicle_queue_share": 1.0, "worker_timeout_s": 10.0})
    c = Client()
    try:
        dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        heavy = fixed_plane(n_boxes=HEAVY_BOXES)
        inters = [heavy.vehicle_stages(make_frame(k), 1) for k in range(30)]
        messages = [wire.encode(wire.Upload(k, inter)) for k, inter in enumerate(inters)]  # stamped as sent
        for frames in messages:  # all at once: the one worker holds two, the rest wait far longer than 0.2 s
            dealer.send_multipart(frames)
        results = recv_results(dealer, len(messages))
        stats = edge.wait_stats(lambda s: s["frames_in_progress"] == 0, "every frame answered")
        # stale: older than the deadline on arrival already (a loaded machine), never queued
        applied, deadline = stats["frames_applied"], stats["frames_dropped"].get("deadline", 0)
        stale = stats["frames_dropped"].get("stale", 0)
        assert applied + deadline + stale == 30 and set(stats["frames_dropped"]) <= {"deadline", "stale"}, stats
        assert applied == sum(r["status"] == "applied" for r in results.values())
        reached_worker = stats["workers"]["0"]["processed"]  # applied, or dropped by the worker's own check
        at_head = deadline - (reached_worker - applied)
        assert at_head >= 1 and reached_worker < 30, (at_head, reached_worker, stats)
    finally:
        c.close()
        stop_edge(edge)


def test_shutdown_answers_every_frame_still_queued_or_in_progress(tmp_path):
    edge = start_edge(tmp_path, workers=1, queue_size=100, deadline_s=30.0)
    c = Client()
    try:
        dealer = c.socket(zmq.DEALER, edge.upload, VEHICLE.encode())
        heavy = fixed_plane(n_boxes=HEAVY_BOXES)
        messages = [wire.encode(wire.Upload(k, heavy.vehicle_stages(make_frame(k), 1))) for k in range(20)]
        for frames in messages:
            dealer.send_multipart(frames)
        first = recv_msg(dealer, wire.Result)  # the edge is busy with the rest
        edge.proc.send_signal(signal.SIGTERM)
        rest = [recv_msg(dealer, wire.Result) for _ in range(19)]
        fates = [(r.seq, r.status, r.reason) for r in [first, *rest]]
        # In arrival order: a prefix applied, then every frame left (at the worker or queued) dropped: shutdown.
        k = sum(status == "applied" for _, status, _ in fates)
        assert fates == [(s, "applied", None) for s in range(k)] + [(s, "dropped", "shutdown") for s in range(k, 20)]
        assert 1 <= k < 20
        assert edge.proc.wait(10) == 0, edge.log()
    finally:
        c.close()
        stop_edge(edge)
