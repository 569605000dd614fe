"""Properties of the map's combination and replication that hold for any input (hypothesis)."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from livemap.classes import CLASS_INDEX
from livemap.config import MapConfig, MatchingConfig
from livemap.map import FEATURE_LATENT, FEATURE_NONE, FrameObservations, LiveMap, LocalMapReplica

CAR = CLASS_INDEX["car"]


def frame(t, positions, vehicle, conf=None, classes=None, features=None, frame_id=None):
    positions = np.asarray(positions, np.float32).reshape(-1, 3)
    n = len(positions)
    classes = np.full(n, CAR, np.int32) if classes is None else np.asarray(classes, np.int32)
    conf = np.full(n, 0.9, np.float32) if conf is None else np.asarray(conf, np.float32)
    return FrameObservations(frame_id or f"{vehicle}:{t}", vehicle, t, classes, positions, conf, features)


@settings(max_examples=60, deadline=None)
@given(speed=st.floats(2.0, 25.0), heading=st.floats(-math.pi, math.pi), climb_mps=st.floats(-1.0, 1.0),
       views=st.lists(st.tuples(st.sampled_from("abcd"), st.floats(0.01, 0.1), st.floats(0.1, 1.0)),
                      min_size=1, max_size=8))
def test_views_on_a_constant_motion_combine_to_the_true_position(speed, heading, climb_mps, views):
    """Every vehicle's view lies on the object's true trajectory, at its own time, with any confidence:
    moved to the frame's time along the velocity, they all agree, so the combined position is the true
    one at that time whatever the weights (left where they were taken, older views would pull it back)."""
    velocity = np.array([speed * math.cos(heading), speed * math.sin(heading), climb_mps])  # a ramp, too
    start = np.array([3.0, -4.0, 0.8])
    live = LiveMap()
    for k in range(4):  # vehicle a establishes the track (steps of at most 1.25 m) and its velocity
        live.apply(frame(0.05 * k, [start + velocity * 0.05 * k], "a"))
    t = 0.15
    for vehicle, step_s, conf in views:
        t += step_s
        (state,) = live.apply(frame(t, [start + velocity * t], vehicle, conf=[conf])).changed
        assert state.position_m == pytest.approx(tuple(start + velocity * t), abs=2e-4)
        assert state.velocity_mps == pytest.approx(tuple(velocity), abs=2e-3)
    assert len(live) == 1


@settings(max_examples=60, deadline=None)
@given(views=st.lists(st.tuples(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4), st.floats(0.05, 1.0)),
                      min_size=2, max_size=6),
       data=st.data())
def test_combination_of_simultaneous_views_does_not_depend_on_their_order(views, data):
    """Views of one object by several vehicles at one time combine to their confidence-weighted mean (eq. 6),
    in whatever order the frames arrive."""
    order = data.draw(st.permutations(range(len(views))))
    positions = np.array([[10.0 + dx, 5.0 + dy, 1.0] for dx, dy, _ in views], np.float32)
    conf = np.array([c for _, _, c in views], np.float32)
    live = LiveMap()
    for i in order:
        live.apply(frame(1.0, [positions[i]], f"v{i}", conf=[conf[i]]))
    (state,) = live.objects()
    w = conf.astype(np.float64)
    expected = (w[:, None] * positions.astype(np.float64)).sum(0) / w.sum()
    assert state.position_m == pytest.approx(tuple(expected), abs=1e-6)
    assert state.confidence == pytest.approx(float(conf.max()))
    assert state.vehicles == tuple(sorted(f"v{i}" for i in range(len(views))))
    assert state.observations == len(views) and state.velocity_mps == (0.0, 0.0, 0.0)


def _random_frames(rng, n_frames, latent_dim):
    """A few moving objects seen by three vehicles with noise, some missed, some false detections."""
    n_objects = int(rng.integers(1, 8))
    start = np.c_[rng.uniform(-30, 30, (n_objects, 2)), np.ones(n_objects)]
    velocity = np.c_[rng.normal(0, 5, (n_objects, 2)), np.zeros(n_objects)]
    classes = rng.integers(0, 4, n_objects)
    looks = rng.normal(0, 1, (n_objects, max(latent_dim, 1))).astype(np.float32)
    frames = []
    for k in range(n_frames):
        t = 0.05 * k
        seen = np.flatnonzero(rng.random(n_objects) < 0.7)
        pos = start[seen] + velocity[seen] * t + rng.normal(0, 0.2, (len(seen), 3)) * [1, 1, 0]
        cls = classes[seen]
        feats = looks[seen] + rng.normal(0, 0.1, (len(seen), looks.shape[1])).astype(np.float32)
        if rng.random() < 0.3:  # a false detection somewhere
            pos = np.vstack([pos, [rng.uniform(-40, 40), rng.uniform(-40, 40), 1.0]])
            cls = np.append(cls, rng.integers(0, 4))
            feats = np.vstack([feats, rng.normal(0, 1, (1, looks.shape[1])).astype(np.float32)])
        features = feats[:, :latent_dim] if latent_dim else None
        frames.append(frame(t, pos, f"v{k % 3}", conf=rng.uniform(0.3, 1.0, len(pos)), classes=cls,
                            features=features, frame_id=f"f{k}"))
    return frames


def _without_features(states):
    return {s.id: replace(s, new_feature=None) for s in states}


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_frames=st.integers(1, 40), ttl_s=st.sampled_from([0.2, 0.5, 1.0]),
       latent=st.booleans(), data=st.data())
def test_replicas_built_from_the_deltas_equal_the_map(seed, n_frames, ttl_s, latent, data):
    """A replica that applies every delta in order, one that loads a snapshot part-way and applies the deltas
    after it, and one that sees duplicates and a gap (refused, then resynchronised from a snapshot) all hold
    the map: the same objects, stored features and matching."""
    rng = np.random.default_rng(seed)
    kind, dim = (FEATURE_LATENT, 3) if latent else (FEATURE_NONE, 0)
    config = MapConfig(ttl_s=ttl_s, report_coast_s=0.1, matching=MatchingConfig(vae_weight=0.5))
    live = LiveMap(config, kind, dim)
    in_order, from_snapshot, lossy = (LocalMapReplica(config, kind, dim) for _ in range(3))
    snapshot_at = data.draw(st.integers(0, n_frames - 1))
    # the delta lost on the way (not the last: a gap shows only when the next delta comes)
    gap_at = data.draw(st.integers(0, n_frames - 2)) if n_frames > 1 else None
    for k, f in enumerate(_random_frames(rng, n_frames, dim)):
        delta = live.apply(f)
        assert in_order.apply(delta)
        if k == snapshot_at:
            from_snapshot.load_snapshot(live.snapshot())
        elif k > snapshot_at:
            assert from_snapshot.apply(delta)
        if k == gap_at:
            continue
        if not lossy.apply(delta):
            assert lossy.version < delta.version - 1
            lossy.load_snapshot(live.snapshot())
        assert lossy.apply(delta)  # a duplicate (or one the snapshot holds): accepted, no change
    expected = _without_features(live.objects())
    probe = frame(0.05 * n_frames, [s.position_m for s in expected.values()] + [[0.0, 0.0, 1.0]], "v0",
                  classes=[s.cls for s in expected.values()] + [CAR],
                  features=rng.normal(0, 1, (len(expected) + 1, dim)).astype(np.float32) if dim else None)
    for replica in (in_order, from_snapshot, lossy):
        assert replica.version == live.version == n_frames
        assert _without_features(replica.states.values()) == expected
        assert set(replica.store.slot_of) == set(expected)
        for obj_id in expected:
            assert np.array_equal(replica.store.latents(replica.store.slot_of[obj_id]),
                                  live.store.latents(live.store.slot_of[obj_id]))
        assert replica.match(probe).object_ids == live.match(probe).object_ids
