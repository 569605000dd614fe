"""Exact expectations for the edge's state machines (edge_server.frames, edge_server.owner) that their own tests
leave open (mutation testing, issue 25): the log line of each kind of drop, of a stray outcome and of the
shutdown."""

from __future__ import annotations

import logging

from edge_server.frames import FrameQueue, WorkerOutcome
from edge_server.owner import MapOwner
from edge_server.stats import Stats
from livemap import wire
from livemap.config import EdgeConfig
from tests.test_edge_queue import FakeWorkers, receive
from tests.test_edge_replay import EPOCH, SCRIPT, ScriptedWorkers, fixed_plane, replay, upload


def test_the_replay_logs_each_drop_reason_once_and_the_shutdown(caplog):
    caplog.set_level(logging.INFO, logger="livemap.edge")
    replay(SCRIPT)
    # the log limiter keeps one line per reason per second: the replay takes well under one
    assert [(r.name, r.levelno, r.getMessage()) for r in caplog.records] == [
        ("livemap.edge", logging.WARNING, "queue full (3): frame v1:9 dropped"),
        ("livemap.edge", logging.WARNING, "frame v0:6 from v0 dropped: deadline"),
        ("livemap.edge", logging.INFO, "2 frame(s) still queued or in progress at shutdown"),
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
