"""Exact expectations for the edge's state machines (edge_server.frames, edge_server.owner) that their own tests
leave open (mutation testing, issue 25): the log line of each kind of drop, of a stray outcome and of the
shutdown; a y = 4 frame on the owner's own stages; a pipeline error there; the stats' queue length and map; the
map's settings and latent size."""

from __future__ import annotations

import logging
import re

from edge_server.frames import FrameQueue, Pending, WorkerOutcome
from edge_server.owner import MapOwner
from edge_server.stats import Stats
from livemap import wire
from livemap.config import EdgeConfig, MapConfig
from livemap.map import FEATURE_LATENT, LocalMapReplica
from livemap.pipeline import DataPlane, Extraction, PipelineError
from tests.test_edge_queue import FakeWorkers, receive
from tests.test_edge_replay import EPOCH, SCRIPT, ScriptedWorkers, fixed_plane, replay, summary, upload
from tests.test_edge_server import make_frame


def test_the_replay_logs_each_drop_reason_once_and_the_shutdown(caplog):
    caplog.set_level(logging.INFO, logger="livemap.edge")
    replay(SCRIPT)
    # the log limiter keeps one line per reason per second: the replay takes well under one
    lines = [(r.name, r.levelno, r.getMessage()) for r in caplog.records]
    # the queue-full line names the queue's frames and bytes at the drop (the bytes: the encoded uploads')
    assert re.fullmatch(r"queue full \(3 frames, \d+ bytes; queue_full\): frame v1:9 dropped", lines[0][2]), lines[0]
    assert lines[0][:2] == ("livemap.edge", logging.WARNING)
    assert lines[1:] == [
        ("livemap.edge", logging.WARNING, "frame v0:6 from v0 dropped: deadline"),
        ("livemap.edge", logging.INFO, "1 frame(s) still queued or in progress at shutdown"),
        ("livemap.edge", logging.WARNING, "frame v0:11 from v0 dropped: shutdown")]


def test_a_failure_in_the_owners_stages_is_logged_with_its_traceback(caplog):
    caplog.set_level(logging.INFO, logger="livemap.edge")
    plane = fixed_plane()

    def broken(inter):
        raise IndexError("boom")

    plane.edge_stages = broken
    owner = MapOwner(EdgeConfig(), plane, EPOCH, Stats(EPOCH, now_s=0.0))
    _, vehicle, frames = upload("v0", 1, 3)
    owner.upload(b"v0", vehicle, wire.decode(frames), 0.0)
    owner.step(0.0, ScriptedWorkers(plane, owner))
    records = [(r.levelno, r.getMessage(), r.exc_info[0] if r.exc_info else None) for r in caplog.records]
    assert records == [(logging.ERROR, "the owner's stages failed on frame v0:1", IndexError),
                       (logging.WARNING, "frame v0:1 from v0 dropped: stage_error", None)]


def test_a_stray_outcome_is_logged_with_its_frame_and_reason(caplog):
    caplog.set_level(logging.INFO, logger="livemap.edge")
    q, w = FrameQueue(queue_size=4, deadline_s=1.0), FakeWorkers(capacity=1)
    receive(q, 1, 0.0)
    q.dispatch(0.0, w)
    assert q.finish(7, WorkerOutcome(7, "stage_error")) is False
    assert q.finish(1, WorkerOutcome(1, None)) is True
    assert q.finish(1, WorkerOutcome(1, "deadline")) is False
    assert q.stray_outcomes == 2
    assert [(r.name, r.levelno, r.getMessage()) for r in caplog.records] == [
        ("livemap.edge.frames", logging.ERROR, "outcome for frame 7, which is not waiting for one; ignored "
                                               "(stage_error)"),
        ("livemap.edge.frames", logging.ERROR, "outcome for frame 1, which is not waiting for one; ignored "
                                               "(deadline)")]


def drive(owner: MapOwner, events, workers) -> list:
    out = []
    for t_s, identity, inter in events:
        out += owner.upload(identity, identity.decode(), wire.decode(wire.encode(wire.Upload(int(t_s * 10), inter))),
                            t_s)
        out += owner.step(t_s, workers)
    return out


def test_a_y4_frame_on_the_owners_stages_applies_its_proposals_and_the_stats_follow():
    stats = Stats(EPOCH, now_s=0.0)
    owner = MapOwner(EdgeConfig(queue_size=3, deadline_s=0.5), fixed_plane(), EPOCH, stats)
    workers = ScriptedWorkers(fixed_plane(), owner)
    drive(owner, [(0.0, b"v0", fixed_plane().vehicle_stages(make_frame(1), 3))], workers)
    replica = LocalMapReplica()
    replica.load_snapshot(owner.live.snapshot())  # the vehicle's replica at version 1
    inter = fixed_plane().vehicle_stages(make_frame(2, vehicle="v1"), 4, replica)
    assert inter.header["proposals_version"] == 1
    out = drive(owner, [(0.1, b"v1", inter)], workers)
    assert [summary(r) for r in out] == [("delta", 2, ("v1:2",)), ("result", "v1", "v1:2", 1, "applied", None, 2)]
    assert out[0].latent_dim == 0 and [s.id for s in out[0].delta.changed] == [1]  # the proposal: object 1
    s = stats.as_dict(now_s=1.0)
    assert s["map"] == {"version": 2, "objects": 1, "epoch": EPOCH,
                        "counters": {"frames_applied": 2, "objects_created": 1, "objects_expired": 0,
                                     "objects_shed": 0, "proposals_accepted": 1, "proposals_rematched": 0,
                                     "proposals_outside_gate": 0, "velocities_clamped": 0, "views_agreeing": 1,
                                     "views_disagreeing": 0, "views_disputed": 0, "matches_beyond_gate": 0,
                                     "offset_updates": 0, "views_not_combined": 0, "objects_reidentified": 0}}
    assert (s["counters"], s["queue_length"]) == ({"deltas_published": 2}, 0)


def test_the_queue_length_in_the_stats_after_each_upload_step_and_shutdown():
    stats = Stats(EPOCH, now_s=0.0)
    # one vehicle may hold the whole queue here (by default a quarter of it)
    owner = MapOwner(EdgeConfig(queue_size=4, deadline_s=5.0, limits={"vehicle_queue_share": 1.0}), fixed_plane(),
                     EPOCH, stats)
    workers = FakeWorkers(capacity=0)  # every worker busy: y = 1 frames wait in the FIFO
    for k in range(3):
        inter = fixed_plane().vehicle_stages(make_frame(k), 1)
        owner.upload(b"v0", "v0", wire.decode(wire.encode(wire.Upload(k, inter))), 0.0)
        assert stats.queue_length == k + 1
        owner.step(0.0, workers)
        assert stats.queue_length == k + 1
    owner.shutdown()
    assert stats.queue_length == 0


def test_a_pipeline_error_in_the_owners_stages_drops_the_frame_with_its_reason():
    plane = fixed_plane()

    def malformed(inter):
        raise PipelineError("bad_positions", "positions are not (N, 3)")

    plane.edge_stages = malformed
    owner = MapOwner(EdgeConfig(), plane, EPOCH, Stats(EPOCH, now_s=0.0))
    out = drive(owner, [(0.0, b"v0", fixed_plane().vehicle_stages(make_frame(1), 3))], ScriptedWorkers(plane, owner))
    assert [summary(r) for r in out] == [("result", "v0", "v0:1", 0, "dropped", "bad_positions", 0)]


def test_the_owners_map_uses_the_configured_map_settings_and_the_planes_latent_size():
    config = EdgeConfig(map=MapConfig(ttl_s=2.5, report_coast_s=0.5))
    owner = MapOwner(config, fixed_plane(), EPOCH, Stats(EPOCH, now_s=0.0))
    assert owner.live.config == config.map and owner.live.config.ttl_s == 2.5
    encoder = type("Encoder", (), {"latent_dim": 2, "extract": lambda self, crops: None})()
    latent = MapOwner(EdgeConfig(), DataPlane(lambda acq: None, Extraction.vae(encoder)), EPOCH,
                      Stats(EPOCH, now_s=0.0))
    assert (latent.live.store.feature_kind, latent.live.store.latent_dim) == (FEATURE_LATENT, 2)


def test_after_shutdown_the_queue_answers_a_new_frame_in_its_turn():
    q, w = FrameQueue(queue_size=4, deadline_s=1.0), FakeWorkers(capacity=3)
    receive(q, 1, 0.0)
    receive(q, 1, 0.0)
    q.dispatch(0.0, w)
    assert [a.reason for a in q.shutdown()] == ["shutdown", "shutdown"]
    receive(q, 1, 0.1)  # arrival number 3: the numbers go on
    q.dispatch(0.1, w)
    w.done(q, 3)
    assert [(a.frame.seq, a.reason) for a in q.ready()] == [(3, None)]
    assert (q.received, q.answered, len(q)) == (3, 3, 0)


def test_a_refused_frame_and_a_deadline_drop_keep_their_fields_and_release_the_intermediate():
    q, w = FrameQueue(queue_size=1, deadline_s=0.5), FakeWorkers(capacity=0)
    assert receive(q, 2, 0.0) is None
    refused = receive(q, 4, 0.25)
    assert refused.reason == "queue_full"
    assert refused.frame == Pending(0, b"v0", "v0", "f2", 2, 4, 0.25, None)
    q.dispatch(1.0, w)
    [dropped] = q.ready()
    assert dropped.reason == "deadline" and dropped.frame == Pending(1, b"v0", "v0", "f1", 1, 2, 0.0, None)


def test_a_queue_full_drop_is_logged_once_where_it_happens(caplog):
    caplog.set_level(logging.INFO, logger="livemap.edge")
    stats = Stats(EPOCH, now_s=0.0)
    owner = MapOwner(EdgeConfig(queue_size=1), fixed_plane(), EPOCH, stats)
    owner.limiter.every_s = 0.0  # every line logged: a second line for the same drop would show
    for k in (1, 2):
        inter = fixed_plane().vehicle_stages(make_frame(k), 1)
        owner.upload(b"v0", "v0", wire.decode(wire.encode(wire.Upload(k, inter))), 0.0)
    assert len(caplog.messages) == 1, caplog.messages
    assert re.fullmatch(r"queue full \(1 frames, \d+ bytes; queue_full\): frame v0:2 dropped", caplog.messages[0])
