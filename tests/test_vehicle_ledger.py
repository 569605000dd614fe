"""The frame ledger without sockets or clocks: which record each frame gets, with which status, reason and
latency, under each latency rule of ``vehicle_agent.ledger``; the JSON-lines file; the summary line."""

from __future__ import annotations

import collections
import json

import pytest

from livemap import wire
from vehicle_agent.ledger import FrameLedger, FrameRecord, RecordsFile, summary

MS = 1_000_000  # ns


def make_ledger():
    records: list[dict] = []
    counters = collections.Counter()
    return FrameLedger("cav_0", counters, records.append), records, counters


def upload(ledger: FrameLedger, k: int, start_ms: float, seq: int | None = None) -> FrameRecord:
    record = FrameRecord(f"cav_0:{k}", k, 0.2 * k, 3, "edge", int(start_ms * MS), k if seq is None else seq,
                         {"detect_ms": 2.5}, 1000 + k, int((start_ms + 5) * MS), x=1)
    ledger.track(record)
    return record


def result(k: int, status: str = "applied", reason=None, version: int | None = None, seq: int | None = None,
           epoch: str = "e1") -> wire.Result:
    return wire.Result(f"cav_0:{k}", k if seq is None else seq, status, reason, version, epoch)


def never(version, epoch) -> bool:
    return False


def edge_record(k: int, status: str, reason=None, latency_ms=None) -> dict:
    return {"vehicle_id": "cav_0", "frame_id": f"cav_0:{k}", "index": k, "t_s": 0.2 * k, "x": 1, "y": 3, "mode": "edge",
            "status": status, "reason": reason, "stage_ms": {"detect_ms": 2.5}, "bytes": 1000 + k,
            "latency_ms": latency_ms}


def test_delta_then_result_and_result_then_delta_both_end_at_the_delta():
    ledger, records, counters = make_ledger()
    upload(ledger, 0, start_ms=100.0)
    upload(ledger, 1, start_ms=300.0)
    ledger.on_delta(["cav_0:0", "cav_9:4"], arrival_ns=130 * MS)  # the delta came before the result
    assert records == [] and ledger.pending["cav_0:0"].latency_ms == 30.0
    ledger.on_result(result(0, version=1), 140 * MS, never, 0)
    ledger.on_result(result(1, version=2), 340 * MS, never, 0)  # the result came first: wait for the delta
    assert records == [edge_record(0, "applied", latency_ms=30.0)] and ledger.in_flight() == 0
    ledger.on_delta(["cav_0:1"], arrival_ns=352_250_000)
    assert records[1] == edge_record(1, "applied", latency_ms=52.25)
    assert ledger.latencies_ms == {"edge": [30.0, 52.25], "local": []} and ledger.latency_ms_last == 52.25
    assert (counters["applied"], counters["mode_edge"], ledger.y_last, ledger.pending) == (2, 2, 3, {})


def test_dropped_and_rejected_frames_end_at_their_result_without_latency():
    ledger, records, counters = make_ledger()
    for k in range(3):
        upload(ledger, k, start_ms=10.0 * k)
    ledger.on_result(result(0, "dropped", "deadline"), 50 * MS, never, 0)
    ledger.on_result(result(1, "dropped"), 50 * MS, never, 0)
    ledger.on_result(result(2, "rejected", "bad_shape"), 50 * MS, never, 0)
    assert records == [edge_record(0, "dropped", "deadline"), edge_record(1, "dropped", "dropped"),
                       edge_record(2, "dropped", "rejected:bad_shape")]
    assert counters["dropped"] == 3 and ledger.latencies_ms["edge"] == []


def test_results_not_ours_or_repeated_are_late_and_change_nothing():
    ledger, records, counters = make_ledger()
    upload(ledger, 0, start_ms=0.0, seq=7)
    ledger.on_result(result(0, seq=6), 10 * MS, never, 0)  # the seq of an earlier upload of that frame id
    ledger.on_result(result(5), 10 * MS, never, 0)  # no such frame in flight
    assert counters["results_late"] == 2 and ledger.in_flight() == 1
    ledger.on_result(result(0, seq=7, version=1), 10 * MS, never, 0)
    ledger.on_result(result(0, seq=7, version=1), 11 * MS, never, 0)  # a second answer
    assert counters["results_late"] == 3 and records == [] and ledger.pending["cav_0:0"].result_ns == 10 * MS


def test_a_result_the_replica_already_covers_ends_at_the_snapshot_or_the_result():
    ledger, records, _ = make_ledger()
    covers = lambda version, epoch: epoch == "e1" and version <= 5  # noqa: E731
    upload(ledger, 0, start_ms=100.0)
    upload(ledger, 1, start_ms=100.0)
    # The snapshot that covers frame 0 arrived at 150 ms, after the frame started: latency runs to it.
    ledger.on_result(result(0, version=5), 170 * MS, covers, loaded_ns=150 * MS)
    # Frame 1's snapshot arrived before the frame started: latency runs to the result.
    ledger.on_result(result(1, version=4), 180 * MS, covers, loaded_ns=90 * MS)
    assert records == [edge_record(0, "applied", latency_ms=50.0), edge_record(1, "applied", latency_ms=80.0)]
    upload(ledger, 2, start_ms=200.0)
    ledger.on_result(result(2, version=6), 220 * MS, covers, loaded_ns=150 * MS)  # not covered: waits
    ledger.on_result(result(3, version=1, epoch="e0"), 0, covers, 0)
    assert len(records) == 2 and "cav_0:2" in ledger.pending


def test_a_snapshot_ends_the_applied_frames_whose_delta_was_missed():
    ledger, records, _ = make_ledger()
    upload(ledger, 0, start_ms=0.0)
    upload(ledger, 1, start_ms=10.0)
    upload(ledger, 2, start_ms=20.0)
    ledger.on_result(result(0, version=3), 30 * MS, never, 0)
    ledger.on_result(result(1, version=4), 31 * MS, never, 0)  # frame 2: no result yet
    ledger.on_snapshot(arrival_ns=75 * MS, covers=lambda version, epoch: version <= 3)
    assert records == [edge_record(0, "applied", latency_ms=75.0)]
    assert sorted(ledger.pending) == ["cav_0:1", "cav_0:2"]


def test_applied_frames_without_a_delta_expire_and_abandon_loses_the_unanswered():
    ledger, records, counters = make_ledger()
    for k in range(3):
        upload(ledger, k, start_ms=0.0)
    ledger.on_result(result(0, version=1), 100 * MS, never, 0)
    ledger.on_result(result(1, version=2), 400 * MS, never, 0)
    ledger.expire(now_ns=600 * MS, timeout_s=0.5)  # frame 0's result is 500 ms old: not yet (strictly older)
    assert records == []
    ledger.expire(now_ns=600 * MS + 1, timeout_s=0.5)
    assert records == [edge_record(0, "applied")] and counters["delta_missing"] == 1
    assert ledger.oldest_unanswered().frame_id == "cav_0:2"
    ledger.abandon("edge_down")
    assert records[1:] == [edge_record(1, "applied"), edge_record(2, "lost", "edge_down")]
    assert ledger.pending == {} and ledger.oldest_unanswered() is None and counters["lost"] == 1


def test_local_and_skipped_records():
    ledger, records, counters = make_ledger()
    ledger.local("cav_0:4", 4, 0.8, 3, {"detect_ms": 1.23456, "combine_ms": 0.5}, 1000 * MS, 1012_345_678,
                 "send_failed", 1)
    ledger.skipped("cav_0:5", 5, 1.0, "late")
    assert records == [
        {"vehicle_id": "cav_0", "frame_id": "cav_0:4", "index": 4, "t_s": 0.8, "x": 1, "y": 3, "mode": "local",
         "status": "local", "reason": "send_failed", "stage_ms": {"detect_ms": 1.235, "combine_ms": 0.5},
         "bytes": 0, "latency_ms": 12.346},
        {"vehicle_id": "cav_0", "frame_id": "cav_0:5", "index": 5, "t_s": 1.0, "x": None, "y": None, "mode": None,
         "status": "skipped", "reason": "late", "stage_ms": {}, "bytes": 0, "latency_ms": None}]
    assert ledger.latencies_ms["local"] == [12.345678] and ledger.latency_ms_last is None
    assert (counters["local"], counters["mode_local"], counters["skipped"]) == (1, 1, 1)


def test_records_file_appends_one_json_line_per_record(tmp_path):
    path = tmp_path / "sub" / "records.jsonl"
    path.parent.mkdir()
    path.write_text('{"old": 1}\n')
    sink = RecordsFile(path)
    ledger = FrameLedger("cav_0", collections.Counter(), sink)
    ledger.skipped("cav_0:0", 0, 0.0, "shutdown")
    assert json.loads(path.read_text().splitlines()[1])["reason"] == "shutdown"  # flushed at once
    sink.close()
    assert [json.loads(line) for line in path.read_text().splitlines()][0] == {"old": 1}


def test_summary_line_lists_the_frames_latencies_and_every_other_non_zero_counter():
    counters = {"frames": 3, "mode_edge": 2, "mode_local": 1, "skipped": 1, "applied": 2, "dropped": 0, "lost": 0,
                "local": 1, "uploaded_bytes": 12_345, "gaps": 1, "heartbeats_sent": 0,
                "data_plane.invalid_depth": 4, "local_map.objects_created": 6}
    line = summary("livemap-vehicle", "cav_0", counters, {"edge": [10.0, 20.0, 30.0], "local": []})
    assert line == ("livemap-vehicle cav_0: 4 frames (edge 2, local 1, skipped 1); applied 2, dropped 0, lost 0; "
                    "latency edge p50 20.0 ms p95 29.0 ms (n=3), local n=0; uploaded 12.3 kB; "
                    "data_plane.invalid_depth=4, gaps=1, local_map.objects_created=6")


@pytest.mark.parametrize("start_ms, arrival_ms, expected", [(0.0, 0.0, 0.0), (1.5, 2.0, 0.5)])
def test_latency_is_on_the_vehicle_clock_in_ms(start_ms, arrival_ms, expected):
    ledger, records, _ = make_ledger()
    upload(ledger, 0, start_ms)
    ledger.on_result(result(0, version=1), 0, never, 0)
    ledger.on_delta(["cav_0:0"], int(arrival_ms * MS))
    assert records[0]["latency_ms"] == expected
