"""The partitioned data plane: the same map whatever y, and bad input handled without a crash."""

import heapq
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from livemap.classes import CLASS_INDEX, class_group_ids
from livemap.detection import Detections, OracleDetector
from livemap.features import OrbExtractor, VaeEncoder
from livemap.map import FEATURE_LATENT, LiveMap, LocalMapReplica, unique_by_footprint
from livemap import wire
from livemap.pipeline import PARTITIONS, DataPlane, Extraction, Intermediate, oracle_detect
from livemap.trace import ObjectTruth, open_trace
from tests.onnx_encoder_fixture import build_encoder


def through_wire(inter: Intermediate, seq: int = 1) -> Intermediate:
    """What the edge receives: the daemons' encoder, then the edge's decoder and checks."""
    return wire.decode(wire.encode(wire.Upload(seq, inter)), expect=(wire.Upload,)).intermediate


def run(trace, plane_factory, y, frames):
    plane = plane_factory()
    kind, dim = plane.extraction.kind, plane.extraction.latent_dim
    live = LiveMap(feature_kind=kind, latent_dim=dim)
    replicas = {v: LocalMapReplica(feature_kind=kind, latent_dim=dim) for v in trace.vehicles}
    tracks = []
    for frame in frames:
        inter = plane.vehicle_stages(frame, y, replicas[frame.vehicle_id])
        obs, proposals, version = plane.edge_stages(through_wire(inter))
        delta = live.apply(obs, proposals, version)
        for r in replicas.values():
            assert r.apply(delta)
        tracks.append([(s.id, s.cls, s.position_m, s.velocity_mps, s.vehicles) for s in live.objects()])
    return tracks, plane.counters, live.counters


@pytest.fixture(scope="module")
def trace_frames(small_trace):
    trace = open_trace(small_trace)
    frames = list(heapq.merge(*[trace.frames(v) for v in trace.vehicles], key=lambda f: (f.t_s, f.vehicle_id)))
    return trace, frames


@pytest.fixture(scope="module")
def encoder_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "encoder.onnx"
    build_encoder(path)
    return path


@pytest.mark.parametrize("features", ["none", "orb", "vae"])
def test_partition_invariance(trace_frames, encoder_path, features):
    trace, frames = trace_frames

    def plane():
        extraction = {"none": Extraction.none(), "orb": Extraction.orb(OrbExtractor()),
                      "vae": Extraction.vae(VaeEncoder(encoder_path))}[features]
        return DataPlane(oracle_detect(OracleDetector(), trace), extraction)

    results = {y: run(trace, plane, y, frames) for y in PARTITIONS}
    reference = results[0][0]
    assert sum(len(step) for step in reference) > 20  # a map worth comparing
    for y in PARTITIONS[1:]:
        assert results[y][0] == reference, f"y={y} built a different map"
    assert results[4][2]["proposals_accepted"] == len(frames)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(noise_px=st.floats(0.0, 3.0), miss=st.floats(0.0, 0.4), fp=st.floats(0.0, 2.0), seed=st.integers(0, 99),
       y=st.sampled_from(PARTITIONS[1:]))
def test_partition_invariance_with_noisy_detections(trace_frames, noise_px, miss, fp, seed, y):
    trace, frames = trace_frames

    def plane():
        oracle = OracleDetector(box_noise_px=noise_px, miss_rate=miss, false_positive_rate=fp, seed=seed)
        return DataPlane(oracle_detect(oracle, trace))

    assert run(trace, plane, y, frames)[0] == run(trace, plane, 0, frames)[0]


def _frame_with(frame, objects, depth_value=None):
    depth = frame.depth_m if depth_value is None else np.full_like(frame.depth_m, depth_value)
    return replace(frame, objects=tuple(objects), depth_m=depth)


@pytest.mark.parametrize("y", PARTITIONS)
def test_all_invalid_depth_makes_no_object(trace_frames, y):
    trace, frames = trace_frames
    frame = _frame_with(frames[0], frames[0].objects, depth_value=0.0)
    detections = OracleDetector().detect_frame(frame)  # the edge (y = 0) detects the same
    plane = DataPlane(lambda acq: detections)
    n = len(detections)
    assert n > 0
    live = LiveMap()
    obs, proposals, version = plane.edge_stages(plane.vehicle_stages(frame, y, LocalMapReplica()))
    delta = live.apply(obs, proposals, version)
    assert delta.changed == () and len(live) == 0 and plane.counters["invalid_depth"] == n


@pytest.mark.parametrize("y", PARTITIONS)
def test_no_detections_and_border_boxes(trace_frames, y):
    trace, frames = trace_frames
    frame = frames[0]
    w, h = frame.intrinsics.width, frame.intrinsics.height
    oracle = OracleDetector(max_range_m=1e9)
    live = LiveMap(feature_kind="orb")
    empty = _frame_with(frame, [])
    plane = DataPlane(lambda acq: oracle.detect_frame(empty), Extraction.orb(OrbExtractor()))
    d = live.apply(*plane.edge_stages(plane.vehicle_stages(empty, y, LocalMapReplica(feature_kind="orb"))))
    assert d.changed == () and d.version == 1
    border = [ObjectTruth(900001, "car", (5.0, 0.0, 0.7), (4.5, 1.8, 1.5), 0.0, (0, 0, 40, 30), 1.0),
              ObjectTruth(900002, "person", (5.0, 0.0, 0.9), (0.3, 0.5, 1.7), 0.0, (w - 20, h - 60, w - 1, h - 1), 1.0)]
    at_border = _frame_with(frame, border)
    plane = DataPlane(lambda acq: oracle.detect_frame(at_border), Extraction.orb(OrbExtractor()))
    d = live.apply(*plane.edge_stages(plane.vehicle_stages(at_border, y, LocalMapReplica(feature_kind="orb"))))
    assert len(d.changed) + plane.counters["invalid_depth"] == 2 and len(d.changed) >= 1


def test_nonfinite_features_make_no_object(trace_frames):
    trace, frames = trace_frames

    def nan_features(crops):
        out = np.ones((len(crops), 4), np.float32)
        out[::2] = np.nan
        out[1::4, 0] = np.inf
        return out

    plane = DataPlane(oracle_detect(OracleDetector(), trace), Extraction(FEATURE_LATENT, nan_features, 4))
    frame = max(frames, key=lambda f: len(OracleDetector().detect_frame(f)))
    for y in (0, 3):
        live = LiveMap(feature_kind=FEATURE_LATENT, latent_dim=4)
        inter = plane.vehicle_stages(frame, y)
        obs, _, _ = plane.edge_stages(through_wire(inter))
        delta = live.apply(obs)
        n = len(OracleDetector().detect_frame(frame)) - plane.counters["invalid_depth"]
        assert len(delta.changed) == n - ((n + 1) // 2 + len(range(1, n, 4)))
    assert plane.counters["nonfinite_features"] > 0


def _mutate(inter, header=None, drop=None, arrays=None):
    h = {**inter.header, **(header or {})}
    a = {k: v for k, v in inter.arrays.items() if k != drop}
    a.update(arrays or {})
    return wire.encode(wire.Upload(1, Intermediate(h, a)))


@pytest.mark.parametrize("y, change, reason", [
    (3, {"header": {"y": 7}}, "bad_partition"),
    (3, {"header": {"frame_id": 5}}, "bad_header"),
    (3, {"header": {"t_s": float("nan")}}, "bad_header"),
    (3, {"drop": "positions"}, "missing_array"),
    (3, {"arrays": {"positions": np.zeros((2, 3), np.float64)}}, "bad_dtype"),
    (3, {"arrays": {"positions": np.zeros((1, 3), np.float32)}}, "bad_shape"),
    (3, {"arrays": {"class_ids": np.full(3, 99, np.int32)}}, "bad_value"),
    (3, {"arrays": {"confidences": np.full(3, 2.0, np.float32)}}, "bad_value"),
    (3, {"arrays": {"boxes": np.full((3, 4), np.nan, np.float32)}}, "bad_shape"),
    (3, {"arrays": {"secret": np.zeros(1, np.uint8)}}, "unexpected_array"),
    (1, {"arrays": {"depth_patches": np.zeros(3, np.uint16)}}, "bad_shape"),
    (1, {"arrays": {"footprint_depth": np.zeros(3, np.uint16)}}, "bad_shape"),
    (1, {"drop": "footprint_depth"}, "missing_array"),
    (1, {"arrays": {"cam_to_world": np.full((4, 4), np.inf)}}, "bad_value"),
    (0, {"arrays": {"depth_mm": np.zeros((10, 10), np.uint16)}}, "bad_shape"),
    (0, {"arrays": {"intrinsics": np.array([0, 1, 1, 1, 741, 540], np.float64)}}, "bad_value"),
])
def test_malformed_intermediates_are_rejected(trace_frames, y, change, reason):
    trace, frames = trace_frames
    frame = max(frames, key=lambda f: len(OracleDetector().detect_frame(f)))
    plane = DataPlane(lambda acq: Detections(np.array([[300, 450, 340, 500]] * 3, np.float32),
                                             np.zeros(3, np.int32), np.full(3, 0.9, np.float32)),
                      duplicate_width_fraction=0.0)  # three rows on the wire, whatever they overlap
    inter = plane.vehicle_stages(frame, y)
    with pytest.raises(wire.WireError) as err:
        wire.decode(_mutate(inter, **change))
    assert err.value.reason == reason


def test_duplicate_detections_of_one_object_are_merged_after_projection():
    person, car, truck = CLASS_INDEX["person"], CLASS_INDEX["car"], CLASS_INDEX["truck"]
    positions = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.0, 0.8, 1.0],  # persons: 0.3 m is one, 0.8 m two
                          [0.1, 0.0, 1.0],  # a car where the first person is: another group, kept
                          [10.0, 0.0, 1.0], [11.5, 0.0, 1.0],  # a car and a truck 1.5 m apart: one vehicle
                          [20.0, 0.0, 1.0], [23.0, 0.0, 1.0]])  # two cars 3 m apart: two
    classes = np.array([person, person, person, car, car, truck, car, car])
    conf = np.array([0.5, 0.9, 0.6, 0.7, 0.4, 0.8, 0.6, 0.6])
    keep = unique_by_footprint(positions, classes, conf, 1.0, class_group_ids([["car", "truck", "bus"]]))
    assert keep.tolist() == [False, True, True, True, False, True, True, True]  # the less confident goes
    assert unique_by_footprint(positions, classes, conf, 1.0).tolist() == [False, True, True, True, True, True,
                                                                           True, True]  # no groups
    assert unique_by_footprint(positions, classes, conf, 0.0).all()


def test_data_plane_drops_duplicates_with_their_crops_and_counts_them(trace_frames, encoder_path):
    trace, frames = trace_frames
    frame = max(frames, key=lambda f: len(OracleDetector().detect_frame(f)))
    dets = OracleDetector().detect_frame(frame)
    # the first box again, less confident: the same object detected twice
    twice = Detections(np.concatenate([dets.boxes_px, dets.boxes_px[:1]]),
                       np.concatenate([dets.class_ids, dets.class_ids[:1]]),
                       np.concatenate([dets.confidences, dets.confidences[:1] * 0.5]))

    def observe(detections):
        plane = DataPlane(lambda acq: detections, Extraction.vae(VaeEncoder(encoder_path)))
        obs, _, _ = plane.edge_stages(through_wire(plane.vehicle_stages(frame, 3)))
        return obs, plane.counters["duplicate_detections"]

    (once, dropped_once), (doubled, dropped_doubled) = observe(dets), observe(twice)
    assert dropped_doubled == dropped_once + 1
    assert len(doubled) == len(doubled.features) == len(once)
    np.testing.assert_array_equal(doubled.confidences, once.confidences)
    np.testing.assert_allclose(doubled.features, once.features, atol=1e-6)


def test_wire_limits_reject_truncated_and_random(trace_frames):
    trace, frames = trace_frames
    plane = DataPlane(oracle_detect(OracleDetector()))
    good = wire.encode(wire.Upload(1, plane.vehicle_stages(frames[0], 1)))
    for bad, reason in ((good[:-1], "truncated"), (good[:2] + [b"\x93\x01\x02"], "bad_header"),
                        (good[:2] + [np.random.default_rng(0).bytes(200)] * 3, "bad_header")):
        with pytest.raises(wire.WireError) as err:
            wire.decode(bad)
        assert err.value.reason == reason


def test_nonfinite_positions_from_the_wire_make_no_object(trace_frames):
    trace, frames = trace_frames
    frame = max(frames, key=lambda f: len(OracleDetector().detect_frame(f)))
    plane = DataPlane(oracle_detect(OracleDetector(), trace))
    inter = plane.vehicle_stages(frame, 3)
    n = len(inter.arrays["positions"])
    assert n >= 2
    positions = inter.arrays["positions"].copy()
    positions[0, 1] = np.nan
    positions[1, 2] = np.inf
    inter.arrays["positions"] = positions
    obs, _, _ = plane.edge_stages(through_wire(inter))
    assert len(obs) == n - 2 and plane.counters["nonfinite_positions"] == 2
    assert len(LiveMap().apply(obs).changed) == n - 2


@pytest.mark.parametrize("y", PARTITIONS)
def test_a_frame_without_detections_with_latent_features(trace_frames, encoder_path, y):
    trace, frames = trace_frames
    plane = DataPlane(lambda acq: Detections.empty(), Extraction.vae(VaeEncoder(encoder_path)))
    live = LiveMap(feature_kind=FEATURE_LATENT, latent_dim=plane.extraction.latent_dim)
    inter = plane.vehicle_stages(frames[0], y, LocalMapReplica(feature_kind=FEATURE_LATENT, latent_dim=25))
    delta = live.apply(*plane.edge_stages(through_wire(inter)))
    assert delta.changed == () and delta.version == 1


@pytest.mark.parametrize("y", PARTITIONS)
def test_every_split_places_oracle_detections_on_their_objects(trace_frames, y):
    """An expectation from ground truth, not from another split: a stage bug shared by every y fails here.
    Measured on the small trace (39 detections with valid depth): horizontal distance from each observation to
    the nearest visible object's centre has median 0.056 m, p90 0.500 m, max 0.500 m (a 6.5 m truck seen end-on,
    placed half the truck class's 7.5 m behind its face); the bounds leave a margin over that."""
    trace, frames = trace_frames
    plane = DataPlane(oracle_detect(OracleDetector(), trace))
    replica = LocalMapReplica()
    errors_m = []
    for frame in frames:
        obs, _, _ = plane.edge_stages(through_wire(plane.vehicle_stages(frame, y, replica)))
        centres = np.array([o.center_m[:2] for o in frame.objects if o.bbox is not None]).reshape(-1, 2)
        for p in obs.positions_m:
            errors_m.append(float(np.min(np.linalg.norm(centres - p[:2], axis=1))))
    assert len(errors_m) == 39
    assert np.median(errors_m) < 0.08 and np.percentile(errors_m, 90) < 0.55 and max(errors_m) < 0.55
