import numpy as np
import pytest

from livemap import wire
from livemap.map import FEATURE_LATENT, FrameObservations, LiveMap, LocalMapReplica


def live_map_with_features():
    live = LiveMap(feature_kind=FEATURE_LATENT, latent_dim=3)
    deltas = []
    for k in range(4):
        feats = np.array([[k, 0, 1], [0, k, 1]], np.float32)
        deltas.append(live.apply(FrameObservations(f"v:{k}", f"v{k % 2}", 0.1 * k, np.array([0, 2], np.int32),
                                                   np.array([[k * 0.2, 0, 1], [20, k * 0.1, 1]], np.float32),
                                                   np.array([0.9, 0.5], np.float32), feats)))
    return live, deltas


def test_delta_and_snapshot_round_trip_rebuild_the_same_replica():
    live, deltas = live_map_with_features()
    direct, wired = LocalMapReplica(feature_kind=FEATURE_LATENT, latent_dim=3), \
        LocalMapReplica(feature_kind=FEATURE_LATENT, latent_dim=3)
    for d in deltas:
        back = wire.decode_delta(wire.decode(wire.encode_delta(d, 3)))
        assert back.version == d.version and back.frames == d.frames and back.removed == d.removed
        assert [s.position_m for s in back.changed] == [s.position_m for s in d.changed]
        assert [s.observations for s in back.changed] == [s.observations for s in d.changed]
        direct.apply(d)
        wired.apply(back)
    assert direct.states.keys() == wired.states.keys()
    assert all(direct.states[k].position_m == wired.states[k].position_m for k in direct.states)
    assert sorted(s.observations for s in wired.states.values()) == [4, 4]  # two objects, four frames
    assert all(np.array_equal(direct.store.latents(direct.store.slot_of[k]), wired.store.latents(wired.store.slot_of[k]))
               for k in direct.states)
    snap = wire.decode_snapshot(wire.decode(wire.encode_snapshot(live.snapshot(), 3)))
    fresh = LocalMapReplica(feature_kind=FEATURE_LATENT, latent_dim=3)
    fresh.load_snapshot(snap)
    probe = FrameObservations("v:9", "v0", 0.5, np.array([0], np.int32), np.array([[0.7, 0, 1]], np.float32),
                              np.array([0.9], np.float32), np.array([[3, 0, 1]], np.float32))
    assert fresh.match(probe).object_ids == live.match(probe).object_ids
    assert {k: [f.tolist() for f in v] for k, v in snap.features.items()} == \
        {k: [f.tolist() for f in v] for k, v in live.snapshot().features.items()}


def test_orb_descriptors_travel_with_deltas_and_snapshots():
    from livemap.map import FEATURE_ORB

    live = LiveMap(feature_kind=FEATURE_ORB)
    rng = np.random.default_rng(0)
    replica = LocalMapReplica(feature_kind=FEATURE_ORB)
    for k in range(3):
        descs = [rng.integers(0, 256, (5, 32), dtype=np.uint8), np.zeros((0, 32), np.uint8)]
        d = live.apply(FrameObservations(f"v:{k}", "v0", 0.1 * k, np.array([0, 2], np.int32),
                                         np.array([[0, 0, 1], [20, 0, 1]], np.float32), np.array([0.9, 0.5], np.float32),
                                         descs))
        assert replica.apply(wire.decode_delta(wire.decode(wire.encode_delta(d, 0))))
    for obj_id in live.store.slot_of:
        mine = live.store.views(live.store.slot_of[obj_id])
        theirs = replica.store.views(replica.store.slot_of[obj_id])
        assert len(mine) == len(theirs) and all(np.array_equal(a, b) for a, b in zip(mine, theirs))
    fresh = LocalMapReplica(feature_kind=FEATURE_ORB)
    fresh.load_snapshot(wire.decode_snapshot(wire.decode(wire.encode_snapshot(live.snapshot(), 0))))
    assert [len(fresh.store.views(fresh.store.slot_of[i])) for i in sorted(fresh.states)] == \
        [len(live.store.views(live.store.slot_of[i])) for i in sorted(live.store.slot_of)]


@pytest.mark.parametrize("frames, reason", [
    ([b"HTTP/1.1", b"\x01", b"\x80"], "bad_protocol"),
    ([wire.PROTOCOL, b"\x63", b"\x80"], "bad_type"),
    ([wire.PROTOCOL, b"\x01"], "truncated"),
    ([wire.PROTOCOL, b"\x06", b"\xc1"], "bad_header"),
])
def test_bad_envelopes(frames, reason):
    with pytest.raises(wire.WireError) as err:
        wire.decode(frames)
    assert err.value.reason == reason


def test_bad_delta_contents():
    live, deltas = live_map_with_features()
    msg = wire.decode(wire.encode_delta(deltas[-1], 3))
    msg.arrays["pos"] = msg.arrays["pos"][:1]
    with pytest.raises(wire.WireError, match="bad_shape"):
        wire.decode_delta(msg)
    msg = wire.decode(wire.encode_delta(deltas[-1], 3))
    msg.header["vehicles"] = "everyone"
    with pytest.raises(wire.WireError, match="bad_header"):
        wire.decode_delta(msg)
    msg = wire.decode(wire.encode_delta(deltas[-1], 3))
    msg.arrays["feat_rows"] = np.array([99], np.int32)
    msg.arrays["feat"] = np.zeros((1, 3), np.float32)
    with pytest.raises(wire.WireError, match="bad_shape"):
        wire.decode_delta(msg)
    msg = wire.decode(wire.encode_delta(deltas[-1], 3))
    msg.arrays["obs"] = np.zeros_like(msg.arrays["obs"])
    with pytest.raises(wire.WireError, match="bad_value") as err:
        wire.decode_delta(msg)
    assert "obs" in str(err.value)
    msg = wire.decode(wire.encode_delta(deltas[-1], 3))
    del msg.arrays["obs"]  # a delta of protocol 1, which had no observation counts
    with pytest.raises(wire.WireError, match="bad_shape"):
        wire.decode_delta(msg)
