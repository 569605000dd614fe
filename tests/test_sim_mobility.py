"""The simulator's mobility: exact interpolation, SUMO traffic on the roads and seeded, FCD replay equal to libsumo."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tools.sim.mobility import ArrayMobility, FcdMobility, Mobility, MobilityError, SumoMobility

libsumo = pytest.importorskip("libsumo")
sumolib = pytest.importorskip("sumolib")


# -- arrays ------------------------------------------------------------------------------------------------


def constructed() -> ArrayMobility:
    # vehicle 0: (0, 0) -> (10, 0) in 1 s -> (10, 20) by 3 s; vehicle 1 stands at (-5, 5), then jumps to (-5, 9)
    times = [0.0, 1.0, 3.0]
    positions = [[[0.0, 0.0], [-5.0, 5.0]], [[10.0, 0.0], [-5.0, 5.0]], [[10.0, 20.0], [-5.0, 9.0]]]
    heading = [[0.0, 3.0], [math.pi / 2, -3.0], [math.pi / 2, -3.0]]
    return ArrayMobility(times, positions, heading, vehicle_ids=["a", "b"])


def test_interpolation_is_exact():
    m = constructed()
    assert isinstance(m, Mobility)
    assert (m.n, m.duration_s, m.vehicle_ids) == (2, 3.0, ["a", "b"])
    np.testing.assert_array_equal(m.positions_m(0.0), [[0.0, 0.0], [-5.0, 5.0]])
    np.testing.assert_array_equal(m.positions_m(0.25), [[2.5, 0.0], [-5.0, 5.0]])
    np.testing.assert_array_equal(m.positions_m(1.0), [[10.0, 0.0], [-5.0, 5.0]])
    np.testing.assert_array_equal(m.positions_m(2.5), [[10.0, 15.0], [-5.0, 8.0]])
    np.testing.assert_array_equal(m.positions_m(3.0), [[10.0, 20.0], [-5.0, 9.0]])
    np.testing.assert_array_equal(m.speed_mps(0.5), [10.0, 0.0])
    np.testing.assert_array_equal(m.speed_mps(2.0), [10.0, 2.0])
    # heading 0 -> pi/2 over the first second; 3.0 -> -3.0 the short way, through pi (0.283185 rad):
    # at 0.25 s: 3.0 + 0.25 * (2 pi - 6) = 3.070796
    np.testing.assert_allclose(m.heading_rad(0.5), [math.pi / 4, 3.0 + 0.5 * (2 * math.pi - 6.0) - 2 * math.pi],
                               atol=1e-12)
    np.testing.assert_allclose(m.heading_rad(0.25), [math.pi / 8, 3.070796], atol=1e-6)
    np.testing.assert_allclose(m.heading_rad(2.0), [math.pi / 2, -3.0], atol=1e-12)


def test_heading_from_motion():
    # east for a second, north for a second, then standing still: it keeps facing north
    times = [0.0, 1.0, 2.0, 3.0]
    positions = np.array([[[0.0, 0.0]], [[5.0, 0.0]], [[5.0, 5.0]], [[5.0, 5.0]]])
    m = ArrayMobility(times, positions)
    np.testing.assert_allclose([m.heading_rad(t)[0] for t in times], [0.0, math.pi / 2, math.pi / 2, math.pi / 2])
    still = ArrayMobility([0.0, 1.0], np.zeros((2, 3, 2)))
    np.testing.assert_array_equal(still.heading_rad(0.5), [0.0, 0.0, 0.0])


def test_single_sample_and_the_time_range():
    one = ArrayMobility([0.0], [[[1.0, 2.0]]])
    assert one.duration_s == 0.0
    np.testing.assert_array_equal(one.positions_m(0.0), [[1.0, 2.0]])
    m = constructed()
    np.testing.assert_array_equal(m.positions_m(3.0 + 1e-9), [[10.0, 20.0], [-5.0, 9.0]])  # float slack
    for t in (-0.01, 3.01):
        with pytest.raises(ValueError, match=r"outside the mobility's 0..3.0 s"):
            m.positions_m(t)


@pytest.mark.parametrize("times, positions, word", [
    ([], np.zeros((0, 1, 2)), "non-empty"),
    ([0.5, 1.0], np.zeros((2, 1, 2)), "start at 0"),
    ([0.0, 1.0, 1.0], np.zeros((3, 1, 2)), "increase"),
    ([0.0, 1.0], np.zeros((3, 1, 2)), "shape"),
    ([0.0, 1.0], np.zeros((2, 1, 3)), "shape"),
    ([0.0, 1.0], np.full((2, 1, 2), np.nan), "finite"),
])
def test_bad_arrays(times, positions, word):
    with pytest.raises(MobilityError, match=word):
        ArrayMobility(times, positions)


def test_save_and_load(tmp_path):
    m = constructed()
    m.save(tmp_path / "m.npz")
    back = ArrayMobility.load(tmp_path / "m.npz")
    for a, b in zip(m.samples, back.samples):
        np.testing.assert_array_equal(a, b)
    assert back.vehicle_ids == ["a", "b"]
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(MobilityError, match="bad.npz"):
        ArrayMobility.load(tmp_path / "bad.npz")


# -- FCD ---------------------------------------------------------------------------------------------------

FCD = """<?xml version="1.0" encoding="UTF-8"?>
<fcd-export>
    <timestep time="10.00">
        <vehicle id="a" x="0.00" y="0.00" angle="90.00" type="car" speed="5.00" pos="1" lane="e_0" slope="0"/>
        <vehicle id="c" x="7.00" y="7.00" angle="0.00" type="car" speed="0.00" pos="1" lane="e_0" slope="0"/>
        <person id="p" x="3.00" y="3.00" angle="0.00" speed="1.0" pos="1" edge="e" slope="0"/>
    </timestep>
    <timestep time="10.50">
        <vehicle id="a" x="2.50" y="0.00" angle="90.00" type="car" speed="5.00" pos="1" lane="e_0" slope="0"/>
        <vehicle id="b" x="-4.00" y="1.00" angle="180.00" type="car" speed="5.00" pos="1" lane="e_0" slope="0"/>
    </timestep>
    <timestep time="11.00">
        <vehicle id="a" x="5.00" y="0.00" angle="0.00" type="car" speed="5.00" pos="1" lane="e_0" slope="0"/>
        <vehicle id="b" x="-4.00" y="-1.50" angle="180.00" type="car" speed="5.00" pos="1" lane="e_0" slope="0"/>
    </timestep>
</fcd-export>
"""


def test_fcd_by_hand(tmp_path):
    path = tmp_path / "fcd.xml"
    path.write_text(FCD)
    m = FcdMobility(path)
    # vehicles in order of first appearance; the person is not a vehicle; c parks after it leaves; b stands at
    # its first position before it appears; SUMO's 90 degrees (east) is yaw 0, 180 (south) is -pi/2
    assert m.vehicle_ids == ["a", "c", "b"] and m.start_s == 10.0 and m.duration_s == 1.0
    times, positions, heading = m.samples
    np.testing.assert_array_equal(times, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(positions, [[[0.0, 0.0], [7.0, 7.0], [-4.0, 1.0]],
                                              [[2.5, 0.0], [7.0, 7.0], [-4.0, 1.0]],
                                              [[5.0, 0.0], [7.0, 7.0], [-4.0, -1.5]]])
    np.testing.assert_allclose(heading, [[0.0, math.pi / 2, -math.pi / 2]] * 2 + [[math.pi / 2, math.pi / 2,
                                                                                  -math.pi / 2]], atol=1e-12)
    chosen = FcdMobility(path, vehicle_ids=["b", "a"], start_s=10.5)
    assert chosen.vehicle_ids == ["b", "a"] and chosen.duration_s == 0.5
    np.testing.assert_array_equal(chosen.positions_m(0.25), [[-4.0, -0.25], [3.75, 0.0]])
    assert FcdMobility(path, n=1).vehicle_ids == ["a"]


@pytest.mark.parametrize("text, kwargs, word", [
    ("this is not xml", {}, "not an FCD XML file"),
    ("<fcd-export></fcd-export>", {}, "no timestep"),
    (FCD, {"vehicle_ids": ["zz"]}, "no vehicle 'zz'"),
    (FCD, {"n": 4}, "4 vehicles asked for"),
    (FCD, {"start_s": 12.0}, "no timestep at or after 12.0"),
    (FCD.replace('x="2.50"', 'x="east"'), {}, "numeric"),
    (FCD.replace('time="11.00"', 'time="10.20"'), {}, "does not follow"),
])
def test_bad_fcd(tmp_path, text, kwargs, word):
    path = tmp_path / "fcd.xml"
    path.write_text(text)
    with pytest.raises(MobilityError, match=word):
        FcdMobility(path, **kwargs)


def test_missing_fcd(tmp_path):
    with pytest.raises(MobilityError, match="does not exist"):
        FcdMobility(tmp_path / "missing.xml")


# -- SUMO --------------------------------------------------------------------------------------------------


def test_sumo_mobility_is_deterministic_for_a_seed():
    def run(seed):
        m = SumoMobility(4, 6.0, seed=seed, scenario="intersection", background_vehicles=6, warmup_s=4.0)
        return m.samples

    first, again, other = run(5), run(5), run(6)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    assert first[1].shape == (61, 4, 2)
    assert not np.array_equal(first[1], other[1])


@pytest.mark.filterwarnings("ignore:Module 'rtree' not available")  # sumolib's lane lookup, slower without it
def test_sumo_vehicles_drive_on_the_roads(tmp_path):
    from tools.citygen.network import build_network

    net_path = build_network("grid", tmp_path)
    net = sumolib.net.readNet(str(net_path), withInternal=True)
    # the roads' bounding box: every lane, the junctions' internal lanes (a U-turn at a dead end) included
    shapes = np.array([xy for edge in net.getEdges(withInternal=True) for lane in edge.getLanes()
                       for xy in lane.getShape()])
    (xmin, ymin), (xmax, ymax) = shapes.min(axis=0), shapes.max(axis=0)
    m = SumoMobility(8, 20.0, seed=2, sumo_net=net_path, background_vehicles=10, warmup_s=5.0)
    assert m.scenario == "user" and m.n == 8
    times, positions, heading = m.samples
    assert np.all((positions[..., 0] >= xmin) & (positions[..., 0] <= xmax))
    assert np.all((positions[..., 1] >= ymin) & (positions[..., 1] <= ymax))
    # every tenth sample lies on a lane's centre line (SUMO places the front bumper on it)
    for x, y in positions[::10].reshape(-1, 2):
        assert net.getNeighboringLanes(x, y, r=0.05), f"({x:.2f}, {y:.2f}) is on no lane"
    # Speed along the heading never beats the connected vehicles' 15 m/s (their vType's maxSpeed; roads allow
    # 13.9 m/s times a speed factor); the sideways part is SUMO's instantaneous lane change (one 3.2 m lane
    # at most). (In a U-turn at a dead end SUMO's angle is the body's, not the front bumper's path, so the
    # part along it may be slightly negative there.) They drive: 5 m/s on average over the 20 s, and at most a
    # quarter of them wait the whole time (a netconvert signal's red lasts up to about 40 s).
    step = np.diff(positions, axis=0)
    along = step[..., 0] * np.cos(heading[:-1]) + step[..., 1] * np.sin(heading[:-1])
    assert (along / 0.1).max() <= 15.0 + 1e-6
    assert np.hypot(step[..., 0], step[..., 1]).max() <= math.hypot(1.5, 3.2) + 1e-6
    path_m = np.hypot(step[..., 0], step[..., 1]).sum(axis=0)
    assert path_m.mean() >= 100.0, path_m
    assert np.sum(path_m >= 50.0) >= 6, path_m


def test_fcd_of_a_real_run_equals_libsumo(tmp_path):
    fcd = tmp_path / "fcd.xml"
    m = SumoMobility(5, 5.0, seed=9, scenario="intersection", background_vehicles=8, warmup_s=3.0,
                     extra_sumo_args=["--fcd-output", str(fcd), "--precision", "6"])
    replay = FcdMobility(fcd, vehicle_ids=m.vehicle_ids, start_s=m.start_sumo_s)
    assert replay.vehicle_ids == [f"cav_{i}" for i in range(5)]
    times, positions, heading = m.samples
    r_times, r_positions, r_heading = replay.samples
    np.testing.assert_allclose(r_times, times, atol=1e-9)
    np.testing.assert_allclose(r_positions, positions, atol=1e-6)  # FCD written with 6 decimals
    np.testing.assert_allclose(np.angle(np.exp(1j * (r_heading - heading))), 0.0, atol=1e-6)
    for t in (0.0, 1.234, 5.0):
        np.testing.assert_allclose(replay.positions_m(t), m.positions_m(t), atol=1e-6)


def test_a_network_without_room_is_one_clear_error():
    with pytest.raises(MobilityError, match=r"still waiting to enter the network"):
        SumoMobility(700, 1.0, seed=0, scenario="intersection", background_vehicles=0, warmup_s=0.5,
                     max_insert_s=1.0)
