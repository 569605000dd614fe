"""The channel against values worked out by hand from TR 38.901 and TS 38.214 (never by calling the code).

Path-loss vectors, UMi street canyon (Table 7.4.1-1), h_E = 1 m, c = 3e8 m/s, d3D = sqrt(d2D^2 + (h_BS - h_UT)^2):

* fc 3.5 GHz, h_BS 10 m, h_UT 1.5 m: d'_BP = 4 * 9 * 0.5 * 3.5e9 / 3e8 = 210 m, 20 log10(3.5) = 10.881361,
  21.3 log10(3.5) = 11.588650, (h_BS - h_UT) = 8.5 m, 9.5 log10(210^2 + 8.5^2) = 44.125468.
  - d2D 50 m: d3D = 50.717354, log10 = 1.705157; LOS PL1 = 32.4 + 35.808297 + 10.881361 = 79.0896;
    NLOS' = 35.3 * 1.705157 + 22.4 + 11.588650 = 94.1807.
  - d2D 150 m: d3D = 150.240640, log10 = 2.176787; PL1 = 88.9939; NLOS' = 110.8292.
  - d2D 209 m (just inside the breakpoint): log10 d3D = 2.320505; PL1 = 92.0120 (PL2 would be 91.9726).
  - d2D 211 m (just beyond): log10 d3D = 2.324635; PL2 = 32.4 + 92.985400 + 10.881361 - 44.125468 = 92.1378
    (PL1 would be 92.0987).
  - d2D 300 m: log10 d3D = 2.477296; PL2 = 98.2443; NLOS' = 121.4372.
  - d2D 1000 m: log10 d3D = 3.000016; PL2 = 119.1531; NLOS' = 139.8892.
  - d2D 10 m: d3D = 13.124405, log10 = 1.118080; PL1 = 66.7610; NLOS' = 73.4569.
* fc 28 GHz, 10 m / 1.5 m: d'_BP = 18 * 28e9 / 3e8 = 1680 m, 20 log10(28) = 28.943161.
  - d2D 100 m: log10 d3D = 2.001563; PL1 = 103.3760; NLOS' = 35.3 * 2.001563 + 22.4 + 30.824279 = 123.8796.
  - d2D 2000 m: log10 d3D = 3.301034; PL2 = 32.4 + 132.041360 + 28.943161 - 61.280821 = 132.1035;
    NLOS' = 169.7510.
* fc 2 GHz, h_UT 2.5 m: d'_BP = 4 * 9 * 1.5 * 2e9 / 3e8 = 360 m, dh = 7.5 m, 20 log10(2) = 6.020600.
  - d2D 200 m: log10 d3D = 2.301335; PL1 = 86.7486; NLOS' = 81.237126 + 22.4 + 6.412039 - 0.3 = 109.7491.
  - d2D 500 m: log10 d3D = 2.699019; PL2 = 97.8098; NLOS' = 123.7873.
* Where the maximum of the NLOS formula binds: fc 0.5 GHz, h_BS = h_UT = 22.5 m, d2D 10 m: d3D = 10 m,
  LOS PL1 = 32.4 + 21 + 20 log10(0.5) = 47.3794; NLOS' = 35.3 + 22.4 - 6.411940 - 6.3 = 44.9881 < 47.3794.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from livemap.channel import (
    Channel,
    ChannelConfig,
    cqi_index,
    noise_power_dbm,
    spectral_efficiency_bps_hz,
    umi_sc_los_probability,
    umi_sc_pathloss_db,
)

# (fc GHz, d2D m, h_BS m, h_UT m, LOS, path loss dB by hand: see the module's docstring)
PATHLOSS_VECTORS = [
    (3.5, 10.0, 10.0, 1.5, True, 66.7610),
    (3.5, 10.0, 10.0, 1.5, False, 73.4569),
    (3.5, 50.0, 10.0, 1.5, True, 79.0896),
    (3.5, 50.0, 10.0, 1.5, False, 94.1807),
    (3.5, 150.0, 10.0, 1.5, True, 88.9939),
    (3.5, 150.0, 10.0, 1.5, False, 110.8292),
    (3.5, 209.0, 10.0, 1.5, True, 92.0120),
    (3.5, 211.0, 10.0, 1.5, True, 92.1378),
    (3.5, 300.0, 10.0, 1.5, True, 98.2443),
    (3.5, 300.0, 10.0, 1.5, False, 121.4372),
    (3.5, 1000.0, 10.0, 1.5, True, 119.1531),
    (3.5, 1000.0, 10.0, 1.5, False, 139.8892),
    (28.0, 100.0, 10.0, 1.5, True, 103.3760),
    (28.0, 100.0, 10.0, 1.5, False, 123.8796),
    (28.0, 2000.0, 10.0, 1.5, True, 132.1035),
    (28.0, 2000.0, 10.0, 1.5, False, 169.7510),
    (2.0, 200.0, 10.0, 2.5, True, 86.7486),
    (2.0, 200.0, 10.0, 2.5, False, 109.7491),
    (2.0, 500.0, 10.0, 2.5, True, 97.8098),
    (2.0, 500.0, 10.0, 2.5, False, 123.7873),
    (0.5, 10.0, 22.5, 22.5, True, 47.3794),
    (0.5, 10.0, 22.5, 22.5, False, 47.3794),
]


@pytest.mark.parametrize("fc, d2d, h_bs, h_ut, los, expected_db", PATHLOSS_VECTORS)
def test_pathloss_by_hand(fc, d2d, h_bs, h_ut, los, expected_db):
    assert umi_sc_pathloss_db(fc, d2d, h_bs, h_ut, los) == pytest.approx(expected_db, abs=1e-4)


def test_pathloss_broadcasts_over_arrays():
    fc, d2d, h_bs, h_ut, los, expected = (np.array(column) for column in zip(*PATHLOSS_VECTORS))
    result = umi_sc_pathloss_db(fc, d2d, h_bs, h_ut, los)
    assert result.shape == (len(PATHLOSS_VECTORS),)
    np.testing.assert_allclose(result, expected, atol=1e-4)
    # one scalar carrier and heights against a (2, 3) grid of distances
    grid = umi_sc_pathloss_db(3.5, np.array([[10.0, 50.0, 150.0], [300.0, 1000.0, 50.0]]), 10.0, 1.5,
                              np.array([[True, True, True], [False, False, False]]))
    np.testing.assert_allclose(grid, [[66.7610, 79.0896, 88.9939], [121.4372, 139.8892, 94.1807]], atol=1e-4)


def test_pathloss_below_ten_metres_is_the_ten_metre_loss():
    assert umi_sc_pathloss_db(3.5, 0.0, 10.0, 1.5, True) == pytest.approx(66.7610, abs=1e-4)
    assert umi_sc_pathloss_db(3.5, 4.0, 10.0, 1.5, False) == pytest.approx(73.4569, abs=1e-4)


@pytest.mark.parametrize("args, word", [
    ((0.4, 100.0, 10.0, 1.5, True), "fc_ghz"),
    ((101.0, 100.0, 10.0, 1.5, True), "fc_ghz"),
    ((3.5, 100.0, 10.0, 1.0, True), "h_ut_m"),
    ((3.5, 100.0, 10.0, 23.0, True), "h_ut_m"),
    ((3.5, 100.0, 1.0, 1.5, True), "h_bs_m"),
    ((3.5, -1.0, 10.0, 1.5, True), "d2d_m"),
    ((3.5, float("nan"), 10.0, 1.5, True), "d2d_m"),
])
def test_pathloss_outside_the_model_is_an_error(args, word):
    with pytest.raises(ValueError, match=word):
        umi_sc_pathloss_db(*args)


def test_los_probability_by_hand():
    # Table 7.4.2-1: 1 up to 18 m; 50 m: 0.36 + exp(-1.388889) * 0.64 = 0.36 + 0.249352 * 0.64 = 0.519585;
    # 200 m: 0.09 + exp(-5.555556) * 0.91 = 0.09 + 0.0038659 * 0.91 = 0.093518
    np.testing.assert_allclose(umi_sc_los_probability(np.array([0.0, 10.0, 18.0, 50.0, 200.0])),
                               [1.0, 1.0, 1.0, 0.519585, 0.093518], atol=1e-6)
    assert umi_sc_los_probability(18.0001) == pytest.approx(1.0, abs=1e-5)  # continuous at 18 m
    with pytest.raises(ValueError, match="d2d_m"):
        umi_sc_los_probability(-3.0)


def test_noise_power_at_a_tenth_of_a_megahertz():
    # -174 dBm/Hz + 10 log10(1e5 Hz) = -124 dBm; plus 7 dB (BS) or 9 dB (UE)
    assert noise_power_dbm(0.1e6, 7.0) == pytest.approx(-117.0, abs=1e-9)
    assert noise_power_dbm(0.1e6, 9.0) == pytest.approx(-115.0, abs=1e-9)
    assert noise_power_dbm(20e6, 0.0) == pytest.approx(-174.0 + 73.0103, abs=1e-4)


def test_cqi_table_one_at_chosen_sinrs():
    # thresholds (dB) -6.7 -4.7 -2.3 0.2 2.4 4.3 5.9 8.1 10.3 11.7 14.1 16.3 18.7 21.0 22.7 for CQI 1..15
    sinr_db = np.array([-20.0, -6.71, -6.7, 0.0, 0.2, 5.0, 10.0, 10.3, 18.0, 22.69, 22.7, 40.0])
    np.testing.assert_array_equal(cqi_index(sinr_db), [0, 0, 1, 3, 4, 6, 8, 9, 12, 14, 15, 15])
    np.testing.assert_allclose(spectral_efficiency_bps_hz(sinr_db, "cqi"),
                               [0.0, 0.0, 0.1523, 0.3770, 0.6016, 1.1758, 1.9141, 2.4063, 3.9023, 5.1152, 5.5547,
                                5.5547])


def test_shannon_capped():
    # 10 dB: log2(11) = 3.459432; 0 dB: log2(2) = 1; 30 dB: log2(1001) = 9.967 capped at 5.5547
    np.testing.assert_allclose(spectral_efficiency_bps_hz(np.array([0.0, 10.0, 30.0]), "shannon", 5.5547),
                               [1.0, 3.459432, 5.5547], atol=1e-6)
    with pytest.raises(ValueError, match="rate_model"):
        spectral_efficiency_bps_hz(0.0, "turbo")


def fixed(**overrides) -> ChannelConfig:
    return ChannelConfig(shadowing=False, **{"los_state": "nlos", **overrides})


def test_link_budget_by_hand():
    # NLOS, no shadowing, one BS at the origin, 0.1 MHz, 3.5 GHz:
    # 1000 m: PL 139.8892; uplink 23 - 139.8892 - (-117) = 0.1108 dB -> CQI 3 (-2.3 <= x < 0.2): 0.3770;
    #         downlink 30 - 139.8892 + 115 = 5.1108 dB -> CQI 6 (4.3 <= x < 5.9): 1.1758
    # 300 m:  PL 121.4372; uplink 18.5628 dB -> CQI 12 (16.3 <= x < 18.7): 3.9023; downlink 23.5628 -> 15: 5.5547
    channel = Channel(fixed(), 2, np.random.default_rng(0))
    channel.update(np.array([[600.0, 800.0], [0.0, -300.0]]), 0.0)
    np.testing.assert_allclose(channel.pathloss_db, [139.8892, 121.4372], atol=1e-4)
    np.testing.assert_allclose(channel.uplink_rssi_dbm(), [23 - 139.8892, 23 - 121.4372], atol=1e-4)
    np.testing.assert_allclose(channel.downlink_rssi_dbm(), [30 - 139.8892, 30 - 121.4372], atol=1e-4)
    np.testing.assert_allclose(channel.uplink_sinr_db(), [0.1108, 18.5628], atol=1e-4)
    np.testing.assert_allclose(channel.downlink_sinr_db(), [5.1108, 23.5628], atol=1e-4)
    np.testing.assert_allclose(channel.uplink_se_bps_hz(), [0.3770, 3.9023])
    np.testing.assert_allclose(channel.downlink_se_bps_hz(), [1.1758, 5.5547])
    np.testing.assert_array_equal(channel.los, [False, False])
    np.testing.assert_allclose(channel.distance_m, [1000.0, 300.0])
    # the 1000 m vehicle's power on a 10 kHz share: noise -174 + 40 + 7 = -127 dBm, SINR 10.1108 -> CQI 8
    np.testing.assert_allclose(channel.uplink_se_bps_hz(bandwidth_hz=np.array([1e4, 1e5])), [1.9141, 3.9023])
    # capped Shannon: log2(1 + 10^0.011080) = 1.018520
    shannon = Channel(fixed(rate_model="shannon"), 1, 0)
    shannon.update(np.array([[1000.0, 0.0]]), 0.0)
    assert shannon.uplink_se_bps_hz()[0] == pytest.approx(1.018520, abs=1e-5)
    assert shannon.downlink_se_bps_hz()[0] == pytest.approx(math.log2(1 + 10 ** 0.51108), abs=1e-4)


def test_nearest_or_strongest_base_station_and_downlink_interference():
    # LOS, no shadowing, BSs at x = 0 and 450 m, the vehicle at 150 m: serving PL1 at 150 m 88.9939 dB,
    # the other BS at 300 m (PL2) 98.2443 dB. Without interference the downlink SNR is
    # 30 - 88.9939 + 115 = 56.0061 dB; with it -58.9939 - 10 log10(10^-6.824430 + 10^-11.5) = 9.2503 dB.
    positions = np.array([[150.0, 0.0], [400.0, 0.0]])
    for association in ("nearest", "strongest"):
        config = fixed(los_state="los", bs_positions_m=[(0.0, 0.0), (450.0, 0.0)], association=association)
        channel = Channel(config, 2, 0)
        channel.update(positions, 0.0)
        np.testing.assert_array_equal(channel.serving_bs, [0, 1])
        assert channel.downlink_sinr_db()[0] == pytest.approx(56.0061, abs=1e-4)
    interfered = Channel(fixed(los_state="los", bs_positions_m=[(0.0, 0.0), (450.0, 0.0)],
                               downlink_interference=True), 2, 0)
    interfered.update(positions, 0.0)
    assert interfered.downlink_sinr_db()[0] == pytest.approx(9.2503, abs=1e-4)
    assert interfered.downlink_se_bps_hz()[0] == pytest.approx(1.9141)  # CQI 8: 8.1 <= 9.25 < 10.3
    assert interfered.uplink_sinr_db()[0] == pytest.approx(23 - 88.9939 + 117, abs=1e-4)  # no uplink term


def _shadowing_correlation(los_state: str, step_m: float, steps: int, n: int = 20000) -> tuple[float, float]:
    """Correlation across n vehicles of their shadowing before and after moving steps * step_m in a straight
    line, and the shadowing's standard deviation."""
    channel = Channel(ChannelConfig(los_state=los_state), n, np.random.default_rng(7))
    rng = np.random.default_rng(8)
    start = rng.uniform(-300.0, 300.0, (n, 2))
    heading = rng.uniform(-math.pi, math.pi, n)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    channel.update(start, 0.0)
    before = channel.shadow_db
    for k in range(1, steps + 1):
        channel.update(start + direction * step_m * k, float(k))
    after = channel.shadow_db
    return float(np.corrcoef(before, after)[0, 1]), float(np.std(before))


@pytest.mark.parametrize("los_state, decorrelation_m, sigma_db", [("los", 10.0, 4.0), ("nlos", 13.0, 7.82)])
def test_shadowing_correlation_at_the_decorrelation_distance(los_state, decorrelation_m, sigma_db):
    # Table 7.5-6 Part-1: exp(-d / d_corr) is e^-1 = 0.367879 at d = d_corr; over 20000 vehicles the sample
    # correlation's standard error is (1 - 0.1353) / sqrt(20000) = 0.0061, so 0.02 is above 3 sigma. Reaching
    # it in one update or in ten must give the same process (a(d1) a(d2) = a(d1 + d2)).
    for step_m, steps in ((decorrelation_m, 1), (decorrelation_m / 10.0, 10)):
        rho, sigma = _shadowing_correlation(los_state, step_m, steps)
        assert rho == pytest.approx(math.exp(-1.0), abs=0.02)
        assert sigma == pytest.approx(sigma_db, rel=0.02)  # standard error of a std: 1 / sqrt(2 n) = 0.5 %
    rho_far, _ = _shadowing_correlation(los_state, decorrelation_m * 10.0, 1)
    assert rho_far == pytest.approx(0.0, abs=0.025)


def test_los_state_is_spatially_consistent():
    # At d2D = 52.0407 m, Pr_LOS = 0.5 (18/d + exp(-d/36)(1 - 18/d) solved for 0.5), so the LOS state is
    # g < 0 for the state's Gaussian g (clause 7.6.3.3). Moving 5 m, g keeps correlation exp(-5/50) = 0.904837
    # (Table 7.6.3.1-2: 50 m), and Sheppard's formula gives P(the state flips) = arccos(rho) / pi = 0.139992.
    # Moving 500 m, the two states are independent: P(LOS both times) = 0.25. n = 40000: standard errors
    # 0.0017 and 0.0022; the tolerance 0.01 is above 4 of them.
    n, radius_m = 40000, 52.0407
    angle = np.random.default_rng(3).uniform(-math.pi, math.pi, n)

    def on_circle(turn_rad: float) -> np.ndarray:
        return radius_m * np.stack([np.cos(angle + turn_rad), np.sin(angle + turn_rad)], axis=1)

    def chord_turn(chord_m: float) -> float:  # the turn that moves a vehicle chord_m along the circle's chord
        return 2.0 * math.asin(chord_m / (2.0 * radius_m))

    channel = Channel(ChannelConfig(), n, np.random.default_rng(4))
    channel.update(on_circle(0.0), 0.0)
    first = channel.los
    assert first.mean() == pytest.approx(0.5, abs=0.01)
    channel.update(on_circle(chord_turn(5.0)), 1.0)
    assert np.mean(first != channel.los) == pytest.approx(0.139992, abs=0.01)
    channel.update(on_circle(chord_turn(5.0)), 2.0)  # not moved: no change at all
    second = channel.los
    channel.update(on_circle(chord_turn(5.0)), 3.0)
    np.testing.assert_array_equal(channel.los, second)
    # 250 m out along x and back to the same places: 500 m travelled, correlation e^-10
    channel = Channel(ChannelConfig(), n, np.random.default_rng(5))
    channel.update(on_circle(0.0), 0.0)
    first = channel.los
    for k in range(1, 11):
        channel.update(on_circle(0.0) + np.array([50.0 * min(k, 10 - k), 0.0]), float(k))
    assert np.mean(first & channel.los) == pytest.approx(0.25, abs=0.01)


def test_within_eighteen_metres_always_los():
    channel = Channel(ChannelConfig(), 1000, 0)
    rng = np.random.default_rng(1)
    channel.update(rng.uniform(-12.0, 12.0, (1000, 2)), 0.0)
    assert channel.los.all()


def test_deterministic_for_a_seed():
    positions = np.random.default_rng(0).uniform(-400.0, 400.0, (3, 50, 2))

    def run(seed):
        channel = Channel(ChannelConfig(bs_positions_m=[(0.0, 0.0), (300.0, 100.0)]), 50, np.random.default_rng(seed))
        out = []
        for k, pos in enumerate(positions):
            channel.update(pos, 0.1 * k)
            out.append(np.concatenate([channel.uplink_se_bps_hz(), channel.downlink_se_bps_hz(),
                                       channel.uplink_rssi_dbm(), channel.serving_bs, channel.los]))
        return np.array(out)

    np.testing.assert_array_equal(run(11), run(11))
    assert not np.array_equal(run(11), run(12))


def test_bad_input_is_one_clear_error():
    channel = Channel(ChannelConfig(), 2, 0)
    with pytest.raises(RuntimeError, match="update"):
        channel.uplink_se_bps_hz()
    with pytest.raises(ValueError, match=r"shape \(3, 2\), expected \(2, 2\)"):
        channel.update(np.zeros((3, 2)), 0.0)
    with pytest.raises(ValueError, match="finite"):
        channel.update(np.array([[0.0, np.nan], [1.0, 1.0]]), 0.0)
    channel.update(np.zeros((2, 2)), 1.0)
    with pytest.raises(ValueError, match="before"):
        channel.update(np.zeros((2, 2)), 0.5)
    with pytest.raises(ValueError, match="bandwidth_hz"):
        channel.uplink_se_bps_hz(bandwidth_hz=0.0)
    with pytest.raises(ValueError, match="n_vehicles"):
        Channel(ChannelConfig(), -1, 0)


def test_config_is_strict():
    assert ChannelConfig().bs_positions_m == [(0.0, 0.0)]
    assert ChannelConfig(bs_positions_m=[[10, 20], [30.5, -4]]).bs_positions_m == [(10.0, 20.0), (30.5, -4.0)]
    for bad in ({"carrier_ghz": 0.3}, {"ut_height_m": 1.0}, {"rate_model": "turbo"}, {"bs_positions_m": []},
                {"bs_positions_m": [[0.0, float("inf")]]}, {"bandwidth_mhz": 0.0}, {"carrier_hz": 3.5e9}):
        with pytest.raises(ValidationError):
            ChannelConfig(**bad)
