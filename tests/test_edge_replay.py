"""The edge replay test: a recorded sequence of ``(arrival time, message)`` fed to the map owner's logic
(``edge_server.owner.MapOwner`` around ``edge_server.frames.FrameQueue``), with a fake worker pool that runs
the real edge stages through the real worker protocol but finishes frames in the order the script says. The
results and deltas produced are compared, record by record, with the expected ones worked out by hand below.
"""

from __future__ import annotations

import numpy as np

from edge_server.owner import MapOwner, Reply
from edge_server.stats import Stats
from edge_server.workers import INTERNAL_LIMITS
from livemap import wire
from livemap.config import EdgeConfig
from livemap.map import FrameObservations
from livemap.pipeline import DataPlane, Extraction
from tests.test_edge_server import fixed_plane, make_frame

EPOCH = "e" * 16


class ScriptedWorkers:
    """Two one-frame workers that hold their jobs until the script finishes them, in the script's order; each
    job and result crosses the real owner <-> worker encoding."""

    def __init__(self, plane: DataPlane, owner: MapOwner, slots: int = 2):
        self.plane, self.owner, self.slots = plane, owner, slots
        self.jobs: dict[int, list[bytes]] = {}
        self.submitted: list[int] = []

    def least_loaded(self):
        return "w" if len(self.jobs) < self.slots else None

    def submit(self, worker, seq, received_s, deadline_s, inter) -> bool:
        self.jobs[seq] = wire.encode(wire.WorkerJob(seq, received_s, deadline_s, inter), compress=False)
        self.submitted.append(seq)
        return True

    def finish(self, seq: int) -> None:
        job = wire.decode_worker(self.jobs.pop(seq), INTERNAL_LIMITS, expect=(wire.WorkerJob,))
        obs, proposals, version = self.plane.edge_stages(job.intermediate)
        result = wire.encode(wire.WorkerResult(seq, None, 1.0, obs, proposals, version), compress=False)
        self.owner.worker_done(seq, wire.decode_worker(result, INTERNAL_LIMITS, expect=(wire.WorkerResult,)))


def upload(vehicle: str, index: int, y: int) -> tuple[str, list[bytes]]:
    """A vehicle's upload as it arrives on the wire (the car 10 m ahead of every vehicle's camera)."""
    inter = fixed_plane().vehicle_stages(make_frame(index, vehicle=vehicle), y)
    return ("upload", vehicle, wire.encode(wire.Upload(index, inter)))


# (arrival time on the edge's clock, event). Frame ids are "<vehicle>:<index>"; the workers take one frame each.
# Answers go out in arrival order per vehicle (a frame waits only for its own vehicle's earlier ones).
SCRIPT = [
    (0.00, upload("v0", 1, 1)),  # seq 1 -> a worker
    (0.01, upload("v1", 2, 3)),  # seq 2 -> the owner's own stages at once; v1 has nothing earlier: applied
    (0.02, upload("v0", 3, 1)),  # seq 3 -> the other worker
    (0.03, upload("v1", 4, 1)),  # seq 4 -> v1's lane (both workers busy)
    (0.04, ("done", 3)),  # out of order: 3 waits for 1 (both v0's)
    (0.05, ("done", 1)),  # 1, 3 applied; 4 to a worker
    (0.06, upload("v0", 5, 1)),  # seq 5 -> the free worker
    (0.07, upload("v0", 6, 1)),  # seq 6, 7, 8 -> the lanes (queue_size 3)
    (0.07, upload("v1", 7, 1)),
    (0.07, upload("v0", 8, 1)),
    (0.07, upload("v1", 9, 1)),  # the queue is full: dropped at once
    (0.80, ("done", 5)),  # 5 applied (v0's earlier frames are answered); 6, 7, 8 waited 0.73 s > 0.5 s:
    (0.80, ("done", 4)),  # dropped at their lanes' heads, 6 and 8 at once, 7 after v1's 4, which is applied
    (0.81, upload("v1", 10, 3)),  # seq 9 -> the owner, applied at once
    (0.82, upload("v0", 11, 1)),  # seq 10 -> a worker
    (0.82, upload("v1", 12, 3)),  # seq 11 -> the owner: applied, it does not wait for v0's 10
    (0.83, ("shutdown",)),  # 10 answered shutdown
]

# What goes out, in order: ("delta", version, frames) and ("result", to, frame, seq, status, reason, version).
EXPECTED = [
    ("delta", 1, ("v1:2",)), ("result", "v1", "v1:2", 2, "applied", None, 1),
    ("delta", 2, ("v0:1",)), ("result", "v0", "v0:1", 1, "applied", None, 2),
    ("delta", 3, ("v0:3",)), ("result", "v0", "v0:3", 3, "applied", None, 3),
    ("result", "v1", "v1:9", 9, "dropped", "queue_full", 3),
    ("delta", 4, ("v0:5",)), ("result", "v0", "v0:5", 5, "applied", None, 4),
    ("result", "v0", "v0:6", 6, "dropped", "deadline", 4),
    ("result", "v0", "v0:8", 8, "dropped", "deadline", 4),
    ("delta", 5, ("v1:4",)), ("result", "v1", "v1:4", 4, "applied", None, 5),
    ("result", "v1", "v1:7", 7, "dropped", "deadline", 5),
    ("delta", 6, ("v1:10",)), ("result", "v1", "v1:10", 10, "applied", None, 6),
    ("delta", 7, ("v1:12",)), ("result", "v1", "v1:12", 12, "applied", None, 7),
    ("result", "v0", "v0:11", 11, "dropped", "shutdown", 7),
]


def replay(script):
    """Drive the owner as the daemon's loop does: each event, then one ``step`` at its time."""
    stats = Stats(EPOCH, now_s=0.0)
    # the whole queue for one vehicle, and the workers' timeout past the script (its workers take 0.75 s)
    config = EdgeConfig(queue_size=3, deadline_s=0.5, limits={"vehicle_queue_share": 1.0, "worker_timeout_s": 10.0})
    owner = MapOwner(config, fixed_plane(), EPOCH, stats)
    workers = ScriptedWorkers(fixed_plane(), owner)
    out: list = []
    for t_s, event in script:
        if event[0] == "upload":
            msg = wire.decode(event[2], expect=(wire.Upload,))
            out += owner.upload(event[1].encode(), event[1], msg, t_s)
        elif event[0] == "done":
            workers.finish(event[1])
        elif event[0] == "shutdown":
            out += owner.shutdown()
            break
        out += owner.step(t_s, workers)
    return out, owner, workers, stats


def summary(record) -> tuple:
    if isinstance(record, Reply):
        r = record.record
        assert r.epoch == EPOCH
        return ("result", record.identity.decode(), r.frame_id, r.seq, r.status, r.reason, r.version)
    assert isinstance(record, wire.DeltaMessage) and record.epoch == EPOCH
    return ("delta", record.delta.version, record.delta.frames)


def test_replay_gives_the_expected_results_and_deltas_in_arrival_order():
    out, owner, workers, stats = replay(SCRIPT)
    assert [summary(r) for r in out] == EXPECTED
    # Frames 6, 7, 8 never reached a worker; 10 was at one when the edge stopped.
    assert workers.submitted == [1, 3, 4, 5, 10]
    # Every delta is about the one car: created by the first frame, matched by each later one.
    deltas = [r.delta for r in out if isinstance(r, wire.DeltaMessage)]
    assert [[o.id for o in d.changed] for d in deltas] == [[1]] * 7 and all(d.removed == () for d in deltas)
    assert [sorted(d.changed[0].vehicles) for d in deltas] == [["v1"]] + [["v0", "v1"]] * 6
    s = stats.as_dict(now_s=1.0)
    assert (s["frames_received"], s["frames_applied"], s["frames_in_progress"]) == (12, 7, 0)
    assert s["frames_dropped"] == {"queue_full": 1, "deadline": 3, "shutdown": 1}
    assert s["map"]["counters"] == {"frames_applied": 7, "objects_created": 1, "objects_expired": 0, "objects_reidentified": 0,
                                    "objects_shed": 0, "proposals_accepted": 0, "proposals_rematched": 0,
                                    "proposals_outside_gate": 0, "velocities_clamped": 0, "views_agreeing": 4,
                                    "views_disagreeing": 0, "views_disputed": 0, "matches_beyond_gate": 0,
                                    "offset_updates": 0, "views_not_combined": 0}
    assert {v: (x["frames"], x["applied"], x["dropped"]) for v, x in s["vehicles"].items()} == \
        {"v0": (6, 3, 3), "v1": (6, 4, 2)}
    assert len(owner.queue) == 0 and owner.queue.stray_outcomes == 0


def test_replay_is_the_same_whichever_worker_finishes_first():
    """Swapping the order in which the workers finish one vehicle's frames 1 and 3 changes nothing that goes out;
    swapping two vehicles' (4 and 5) changes only which of the two is applied first."""
    swapped = list(SCRIPT)
    swapped[4], swapped[5] = (0.04, ("done", 1)), (0.05, ("done", 3))
    out, *_ = replay(swapped)
    assert [summary(r) for r in out] == EXPECTED
    swapped[11], swapped[12] = (0.80, ("done", 4)), (0.80, ("done", 5))
    out, *_ = replay(swapped)
    assert [summary(r)[:6] for r in out] == [e[:6] for e in EXPECTED[:7]] + [
        ("delta", 4, ("v1:4",)), ("result", "v1", "v1:4", 4, "applied", None),
        ("result", "v1", "v1:7", 7, "dropped", "deadline"),
        ("delta", 5, ("v0:5",)), ("result", "v0", "v0:5", 5, "applied", None),
        ("result", "v0", "v0:6", 6, "dropped", "deadline"),
        ("result", "v0", "v0:8", 8, "dropped", "deadline")] + [e[:6] for e in EXPECTED[14:]]


def test_a_failure_in_the_owners_own_stages_drops_that_frame_only():
    script = [(0.0, upload("v0", 1, 3)), (0.1, upload("v0", 2, 3)), (0.2, upload("v0", 3, 3))]
    plane = fixed_plane()
    real = plane.edge_stages

    def flaky(inter):  # a bug that one frame's contents trigger
        if inter.header["index"] == 2:
            raise IndexError("boom")
        return real(inter)

    plane.edge_stages = flaky
    owner = MapOwner(EdgeConfig(), plane, EPOCH, Stats(EPOCH, now_s=0.0))
    out = []
    for t_s, (_, vehicle, frames) in script:
        out += owner.upload(vehicle.encode(), vehicle, wire.decode(frames), t_s)
        out += owner.step(t_s, ScriptedWorkers(plane, owner))
    assert [summary(r) for r in out] == [
        ("delta", 1, ("v0:1",)), ("result", "v0", "v0:1", 1, "applied", None, 1),
        ("result", "v0", "v0:2", 2, "dropped", "stage_error", 1),
        ("delta", 2, ("v0:3",)), ("result", "v0", "v0:3", 3, "applied", None, 2)]


def test_a_worker_outcome_with_the_wrong_latent_size_is_dropped_not_applied():
    encoder = type("Encoder", (), {"latent_dim": 2, "extract": lambda self, crops: None})()
    plane = DataPlane(lambda acq: None, Extraction.vae(encoder))
    owner = MapOwner(EdgeConfig(), plane, EPOCH, Stats(EPOCH, now_s=0.0))
    workers = ScriptedWorkers(plane, owner)
    for t_s, (_, vehicle, frames) in [(0.0, upload("v0", 1, 1)), (0.0, upload("v0", 2, 1))]:
        owner.upload(vehicle.encode(), vehicle, wire.decode(frames), t_s)
    assert owner.step(0.0, workers) == [] and workers.submitted == [1, 2]
    obs = lambda n, d: FrameObservations(f"v0:{n}", "v0", 0.1, np.array([2], np.int32), np.ones((1, 3), np.float32),
                                         np.array([0.9], np.float32), np.zeros((1, d), np.float32))
    owner.worker_done(1, wire.WorkerResult(1, None, 1.0, obs(1, 3)))
    owner.worker_done(2, wire.WorkerResult(2, None, 1.0, obs(2, 2)))
    assert [summary(r) for r in owner.step(0.0, workers)] == [
        ("result", "v0", "v0:1", 1, "dropped", "bad_feature_dim", 0),
        ("delta", 1, ("v0:2",)), ("result", "v0", "v0:2", 2, "applied", None, 1)]
