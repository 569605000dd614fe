"""Exact expectations for the vehicle's state machines (vehicle_agent.link, control, sync, ledger) that their own
tests leave open (mutation testing, issue 25): boundaries in time, counters that count every event (not only the
first), the log line of each transition, and what an observing chooser is shown."""

from __future__ import annotations

import collections
import logging

import numpy as np

from livemap import wire
from livemap.control import Decision
from livemap.control.policy import FleetRecord
from livemap.map import LocalMapReplica
from tests.test_vehicle_ledger import MS, edge_record, make_ledger, never, result, upload
from tests.test_vehicle_link import Recorder, make_client
from tests.test_vehicle_sync import dmsg, make_sync, smsg, state, synced
from vehicle_agent.ledger import RecordsFile, summary
from vehicle_agent.link import DOWN, SYNCING, UP, Link
from vehicle_agent.sync import ReplicaSync


def make_link(now_s: float = 100.0) -> tuple[Link, collections.Counter]:
    counters = collections.Counter()
    return Link("cav_0", heartbeat_s=0.25, edge_timeout_s=1.0, counters=counters, now_s=now_s), counters


# ------------------------------------------------------------------------------------------------- link


def test_a_frame_unanswered_for_exactly_edge_timeout_s_keeps_the_link_alive():
    link, _ = make_link()
    link.heard(12.5)
    assert link.expired(12.5, ("cav_0:3", 11.5)) is None  # 1.0 s exactly (binary-exact times)
    assert link.expired(12.5, ("cav_0:3", 11.4375)) == "no result for cav_0:3 within 1 s"


def test_the_link_counts_every_time_it_goes_up_and_down():
    link, counters = make_link()
    for k in range(3):
        assert link.heard(10.0 + k) is True and link.state == SYNCING
        assert link.synchronised() is True and link.state == UP
        link.go_down()
        assert link.state == DOWN
    assert (counters["edge_up"], counters["edge_down"]) == (3, 3)


# ------------------------------------------------------------------------------------------------ ledger


def test_applied_frames_expire_one_nanosecond_past_the_timeout_and_each_is_counted():
    ledger, records, counters = make_ledger()
    for k in range(3):
        upload(ledger, k, start_ms=0.0)
        ledger.on_result(result(k, version=k + 1), 1000 * MS, never, 0)
    ledger.expire(now_ns=3000 * MS, timeout_s=2.0)  # exactly 2 s old: kept
    assert records == [] and counters["delta_missing"] == 0
    ledger.expire(now_ns=3000 * MS + 1, timeout_s=2.0)
    assert records == [edge_record(k, "applied") for k in range(3)] and counters["delta_missing"] == 3


def test_a_snapshot_ends_a_missed_delta_only_for_the_epoch_the_result_named():
    ledger, records, _ = make_ledger()
    upload(ledger, 0, start_ms=0.0)
    upload(ledger, 1, start_ms=0.0)
    ledger.on_result(result(0, version=3, epoch="e1"), 30 * MS, never, 0)
    ledger.on_result(result(1, version=3, epoch="e2"), 30 * MS, never, 0)
    ledger.on_snapshot(arrival_ns=75 * MS, covers=lambda version, epoch: epoch == "e2" and version <= 3)
    assert records == [edge_record(1, "applied", latency_ms=75.0)] and sorted(ledger.pending) == ["cav_0:0"]


def test_records_file_makes_its_missing_folders(tmp_path):
    path = tmp_path / "a" / "b" / "records.jsonl"
    sink = RecordsFile(path)
    sink({"frame_id": "cav_0:1", "status": "applied"})
    sink.close()
    assert path.read_text() == '{"frame_id": "cav_0:1", "status": "applied"}\n'


# ------------------------------------------------------------------------------------------------ control


class Observer(Recorder):
    """A chooser that observes the fleet (like D-HEAD): records what it saw."""

    def __init__(self):
        super().__init__()
        self.observed = []

    def observe(self, records):
        self.observed.append(tuple(records))


def test_an_observing_chooser_sees_each_fresh_responses_fleet_and_a_plain_one_only_chooses():
    fleet = (FleetRecord("v1", (1.0, 2.0), 50.0, 3.0), FleetRecord("v2", (4.0, 5.0), 25.0, 3.5))
    chooser = Observer()
    client, _ = make_client(chooser=chooser)
    report = lambda: client.report(1, 0, None, None)  # noqa: E731
    client.on_response(wire.ControlResponse(2, Decision(1, 4), fleet=fleet), report)
    client.on_response(wire.ControlResponse(1, Decision(1, 4), fleet=fleet[:1]), report)  # stale: not seen
    client.on_response(wire.ControlResponse(3, Decision(1, 4)), report)  # an edge that sends no fleet
    assert chooser.observed == [fleet, ()]
    assert [asked for asked, _ in chooser.asked] == [report(), report()]
    # a chooser that does not observe is only asked to choose, with the report
    plain = Recorder()
    client, _ = make_client(chooser=plain)
    assert client.on_response(wire.ControlResponse(1, Decision(0, 2), fleet=fleet), report) == Decision(0, 2)
    assert plain.asked == [(client.report(1, 0, None, None), Decision(0, 2))]


def test_a_changed_decision_is_logged_and_every_stale_response_counted(caplog):
    caplog.set_level(logging.INFO, logger="livemap.vehicle")
    client, counters = make_client()
    report = lambda: client.report(1, 0, None, None)  # noqa: E731
    client.on_response(wire.ControlResponse(5, Decision(0, 4)), report)
    assert caplog.messages == ["control plane: x=0 y=4 (was x=1 y=3)"]
    for seq in (1, 2, 4):
        assert client.on_response(wire.ControlResponse(seq, Decision(1, 1)), report) is None
    assert counters["control_stale"] == 3 and (client.x, client.y) == (0, 4)


# ------------------------------------------------------------------------------------------------ sync


def test_each_resynchronisation_is_logged_and_counted(caplog):
    caplog.set_level(logging.INFO, logger="livemap.vehicle")
    sync, counters = synced("e1", version=4)
    assert sync.on_edge_epoch("e2") == wire.SnapshotRequest("cav_0", 2)
    sync.on_snapshot(smsg(1, "e2", state(1, 1.0), seq=2), 10)
    assert sync.on_edge_epoch("e3") == wire.SnapshotRequest("cav_0", 3)
    assert counters["epoch_changes"] == 2
    assert caplog.messages == ["edge epoch e2 (replica has e1): resynchronising",
                               "edge epoch e3 (replica has e2): resynchronising"]


def test_each_heartbeat_gap_is_logged_and_counted(caplog):
    caplog.set_level(logging.INFO, logger="livemap.vehicle")
    sync, counters = synced("e1", version=4)
    hb = lambda v: wire.Heartbeat(1, epoch="e1", version=v)  # noqa: E731
    for k, behind in enumerate((6, 9)):
        assert sync.on_heartbeat(hb(behind), up=True) is None
        assert sync.on_heartbeat(hb(behind), up=True) == wire.SnapshotRequest("cav_0", 2 + k)
        sync.on_snapshot(smsg(3, "e1", state(1, 1.0), seq=2 + k), 10 + k)  # an older map: still behind
    assert counters["gaps"] == 2
    assert caplog.messages == ["replica at 4, the edge was at 6 a heartbeat ago: snapshot requested",
                               "replica at 3, the edge was at 9 a heartbeat ago: snapshot requested"]


def test_no_heartbeat_check_while_a_snapshot_is_awaited():
    sync, counters = synced("e1", version=4)
    sync.request()
    hb = wire.Heartbeat(1, epoch="e1", version=9)
    assert sync.on_heartbeat(hb, up=True) is None and sync.edge_version_heard is None
    assert sync.on_heartbeat(hb, up=True) is None and counters["gaps"] == 0


def test_summary_line_with_every_fate_non_zero_and_no_other_counter():
    counters = {"frames": 9, "mode_edge": 5, "mode_local": 3, "skipped": 1, "applied": 2, "dropped": 2, "lost": 1,
                "local": 3, "uploaded_bytes": 999_500}
    line = summary("livemap-vehicle", "cav_0", counters, {"edge": [10.0, 20.0], "local": [4.0, 6.0, 8.0]})
    assert line == ("livemap-vehicle cav_0: 9 frames (edge 5, local 3, skipped 1); applied 2, dropped 2, lost 1; "
                    "latency edge p50 15.0 ms p95 19.5 ms (n=2), local p50 6.0 ms p95 7.8 ms (n=3); "
                    "uploaded 999.5 kB")


def test_the_first_control_response_applies_even_with_seq_0():
    client, counters = make_client()
    report = lambda: client.report(0, 0, None, None)  # noqa: E731
    assert client.on_response(wire.ControlResponse(0, Decision(1, 4)), report) == Decision(1, 4)
    assert (client.seq_applied, counters["control_stale"]) == (0, 0)


def test_a_snapshot_loaded_at_the_very_start_of_a_frame_does_not_end_its_latency():
    ledger, records, _ = make_ledger()
    upload(ledger, 0, start_ms=100.0)
    ledger.on_result(result(0, version=2), 130 * MS, lambda version, epoch: True, loaded_ns=100 * MS)
    assert records == [edge_record(0, "applied", latency_ms=30.0)]  # to the result, not 0 ms to the snapshot


def test_a_new_ledger_has_no_last_partition():
    ledger, _, _ = make_ledger()
    assert ledger.y_last is None and ledger.latency_ms_last is None


def test_each_delta_of_a_new_epoch_and_each_gap_is_logged_and_counted(caplog):
    caplog.set_level(logging.INFO, logger="livemap.vehicle")
    sync, counters = synced("e1", version=4)
    assert sync.on_delta(dmsg(7, "e1")) == wire.SnapshotRequest("cav_0", 2)  # 5 and 6 missing
    sync.on_snapshot(smsg(7, "e1", state(1, 1.0), seq=2), 10)
    assert sync.on_delta(dmsg(9, "e1")) == wire.SnapshotRequest("cav_0", 3)  # 8 missing
    sync.on_snapshot(smsg(9, "e1", state(1, 1.0), seq=3), 11)
    assert sync.on_delta(dmsg(1, "e2")) == wire.SnapshotRequest("cav_0", 4)
    sync.on_snapshot(smsg(1, "e2", state(1, 1.0), seq=4), 12)
    assert sync.on_delta(dmsg(1, "e3")) == wire.SnapshotRequest("cav_0", 5)
    assert (counters["gaps"], counters["epoch_changes"]) == (2, 2)
    assert caplog.messages == ["gap in the deltas (replica at 4, delta 7): snapshot requested",
                               "gap in the deltas (replica at 7, delta 9): snapshot requested",
                               "delta of edge epoch e2 (replica has e1): resynchronising",
                               "delta of edge epoch e3 (replica has e2): resynchronising"]


def test_every_unrequested_snapshot_is_counted():
    sync, counters = synced("e1", version=4)
    for version in (5, 6, 7):
        assert sync.on_snapshot(smsg(version, "e1", state(9, 9.0)), version) == (False, None)
    assert counters["snapshots_unrequested"] == 3 and sync.replica.version == 4


def test_a_fresh_sync_awaits_nothing_and_a_first_delta_asks_for_a_snapshot():
    sync, counters = make_sync()
    assert (sync.pending, sync.loaded_ns, sync.epoch) == (False, 0, None)
    assert sync.on_delta(dmsg(1, "e1")) == wire.SnapshotRequest("cav_0", 1) and counters["epoch_changes"] == 1


def test_a_request_not_yet_sent_is_due_again_at_once():
    sync, _ = make_sync()
    sync.request()
    assert sync.retry_due(0.5) == wire.SnapshotRequest("cav_0", 2)


def test_the_buffer_keeps_only_the_newest_max_buffered_deltas():
    sync = ReplicaSync(LocalMapReplica(), "cav_0", edge_timeout_s=1.0, counters=collections.Counter(),
                       max_buffered=3)
    sync.request()
    for version in range(1, 6):
        assert sync.on_delta(dmsg(version, "e1")) is None
    assert [d.version for _, d in sync.buffered] == [3, 4, 5]
    # the snapshot at 1: 2 fell out of the buffer, so the deltas after it have a gap
    assert sync.on_snapshot(smsg(1, "e1", state(1, 1.0)), 5) == (True, wire.SnapshotRequest("cav_0", 2))
