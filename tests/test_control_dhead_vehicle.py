"""A vehicle running D-HEAD itself (``control.chooser: {type: dhead}``) against the fake edge of
tests/test_vehicle_agent.py: the edge answers x = 0, the vehicle's own schedule (beta 1: no circle can go
unless another covers it wholly) keeps it offloading, at the shipped policy's y."""

from pathlib import Path

from tests.test_vehicle_agent import FakeEdge, assert_one_record_per_frame, read_records, run_vehicle, write_config

POLICY = Path(__file__).parent.parent / "models" / "policy.onnx"


def test_a_dhead_vehicle_decides_for_itself(small_trace, tmp_path):
    with FakeEdge(small_trace, x=0, y=1) as edge:
        config = write_config(tmp_path, small_trace, edge.endpoints(),
                              control={"interval_s": 0.01, "chooser": {"type": "dhead", "policy": str(POLICY),
                                                                        "beta": 1.0}})
        rc, err, _ = run_vehicle(config)
        assert rc == 0, err
        assert not edge.errors
    records = read_records(config)
    assert_one_record_per_frame(records)
    assert all((r["mode"], r["status"]) == ("edge", "applied") for r in records), records  # not the edge's x = 0
    assert edge.uploaded_y and set(edge.uploaded_y) <= {3, 4} and 1 not in edge.uploaded_y
