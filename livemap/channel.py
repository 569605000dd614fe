"""The radio channel of the paper's simulator: 3GPP TR 38.901 UMi street canyon, vectorised over vehicles.

The paper's simulator takes its radio part from a 5G system-level simulator (pysim5g, Oughton et al. 2019)
with the TR 38.901 UMi street-canyon model. This module is that model and the link budget around it:

* path loss: TR 38.901 Table 7.4.1-1, UMi street canyon, LOS (two slopes around the breakpoint d'_BP, with
  effective heights h' = h - h_E, h_E = 1 m) and NLOS (the larger of the LOS loss and PL'_UMi-NLOS);
* LOS probability: Table 7.4.2-1 (UMi street canyon, outdoor users);
* shadow fading: log-normal, sigma 4 dB LOS, 7.82 dB NLOS (Table 7.4.1-1), spatially correlated along each
  vehicle's path with the decorrelation distances of Table 7.5-6 Part-1 (10 m LOS, 13 m NLOS);
* the LOS state: spatially consistent as in clause 7.6.3.3 (a correlated uniform variable compared with the
  LOS probability), with the LOS/NLOS-state correlation distance of Table 7.6.3.1-2 (UMi: 50 m);
* link budget: transmit power, antenna gains, thermal noise -174 dBm/Hz over the bandwidth plus the
  receiver's noise figure; the SINR has no interference term unless ``downlink_interference`` is on;
* rate: TS 38.214 CQI table 1 (Table 5.2.2.1-2) with 10 % BLER SINR thresholds, or capped Shannon.

Spectral efficiency is per Hz, so a vehicle given a share of the band gets ``se * share_hz`` bits per second.
The signal's power spectral density is taken as fixed: the transmit power spread over the whole carrier
bandwidth (``bandwidth_mhz``), so the SINR, and the spectral efficiency, do not depend on the share. A
caller who models a UE concentrating its power on its share passes that share as ``bandwidth_hz``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator
from scipy.special import ndtr

from livemap.config import StrictModel

SPEED_OF_LIGHT_M_S = 3.0e8  # TR 38.901 Table 7.4.1-1 Note 1: c = 3.0e8 m/s
UMI_EFFECTIVE_ENV_HEIGHT_M = 1.0  # Table 7.4.1-1 Note 1: h_E = 1 m for UMi
UMI_MIN_D2D_M = 10.0  # Table 7.4.1-1: the UMi formulas hold for 10 m <= d2D <= 5 km (beyond: extrapolated)
UMI_FC_RANGE_GHZ = (0.5, 100.0)  # TR 38.901 clause 7.4.1: 0.5 GHz to 100 GHz
UMI_UT_HEIGHT_RANGE_M = (1.5, 22.5)  # Table 7.4.1-1: 1.5 m <= h_UT <= 22.5 m
UMI_SF_SIGMA_LOS_DB = 4.0  # Table 7.4.1-1, UMi street canyon LOS
UMI_SF_SIGMA_NLOS_DB = 7.82  # Table 7.4.1-1, UMi street canyon NLOS
UMI_SF_DECORRELATION_LOS_M = 10.0  # Table 7.5-6 Part-1, UMi street canyon, SF correlation distance LOS
UMI_SF_DECORRELATION_NLOS_M = 13.0  # Table 7.5-6 Part-1, NLOS
UMI_LOS_STATE_DECORRELATION_M = 50.0  # Table 7.6.3.1-2, LOS/NLOS state, UMi
THERMAL_NOISE_DBM_PER_HZ = -174.0  # kT at 290 K

# TS 38.214 Table 5.2.2.1-2 (CQI table 1: QPSK, 16QAM, 64QAM): spectral efficiency of CQI 1..15 in bit/s/Hz,
# and the lowest SINR at which each CQI keeps its block error rate at 10 %: the switching points commonly used
# with this table (from LTE link-level curves; pysim5g, the simulator the paper builds on, uses these). Below
# CQI 1's threshold nothing is sent.
CQI_SPECTRAL_EFFICIENCY_BPS_HZ = np.array([
    0.1523, 0.2344, 0.3770, 0.6016, 0.8770, 1.1758, 1.4766, 1.9141, 2.4063, 2.7305, 3.3223, 3.9023, 4.5234,
    5.1152, 5.5547])
CQI_SINR_THRESHOLD_DB = np.array([
    -6.7, -4.7, -2.3, 0.2, 2.4, 4.3, 5.9, 8.1, 10.3, 11.7, 14.1, 16.3, 18.7, 21.0, 22.7])
_SE_BY_CQI_BPS_HZ = np.concatenate(([0.0], CQI_SPECTRAL_EFFICIENCY_BPS_HZ))  # index: CQI 0..15


def _check_range(name: str, values: np.ndarray, low: float, high: float) -> None:
    if not np.all((values >= low) & (values <= high)):
        bad = values[~((values >= low) & (values <= high))].flat[0]
        raise ValueError(f"{name} = {bad} outside the UMi street-canyon model's range [{low}, {high}]")


def umi_sc_pathloss_db(fc_ghz, d2d_m, h_bs_m, h_ut_m, los):
    """TR 38.901 Table 7.4.1-1, UMi street canyon path loss in dB (arguments broadcast; ``los`` boolean).

    LOS: PL1 = 32.4 + 21 log10(d3D) + 20 log10(fc) for d2D <= d'_BP, PL2 = 32.4 + 40 log10(d3D) + 20 log10(fc)
    - 9.5 log10(d'_BP^2 + (h_BS - h_UT)^2) beyond, d'_BP = 4 h'_BS h'_UT fc / c (fc in Hz there).
    NLOS: max(PL_LOS, PL'_NLOS), PL'_NLOS = 35.3 log10(d3D) + 22.4 + 21.3 log10(fc) - 0.3 (h_UT - 1.5).

    Outside the spec's ranges: fc must lie in 0.5..100 GHz and h_UT in 1.5..22.5 m (a ValueError otherwise);
    h_BS is the spec's 10 m by default, and any height above h_E = 1 m is accepted (the formulas extrapolate);
    d2D below 10 m is taken as 10 m (a vehicle under the mast has the loss of one 10 m away: the formulas
    are not fitted closer), beyond 5 km the formulas are extrapolated.
    """
    fc, d2d, h_bs, h_ut = (np.asarray(v, dtype=np.float64) for v in (fc_ghz, d2d_m, h_bs_m, h_ut_m))
    _check_range("fc_ghz", fc, *UMI_FC_RANGE_GHZ)
    _check_range("h_ut_m", h_ut, *UMI_UT_HEIGHT_RANGE_M)
    if not np.all(h_bs > UMI_EFFECTIVE_ENV_HEIGHT_M):
        raise ValueError(f"h_bs_m must be above the effective environment height {UMI_EFFECTIVE_ENV_HEIGHT_M} m")
    if not np.all(d2d >= 0.0):  # also rejects NaN
        raise ValueError("d2d_m must be a non-negative distance")
    result = _umi_sc_pathloss_db(fc, d2d, h_bs, h_ut, np.asarray(los, dtype=bool))
    return result[()] if result.ndim == 0 else result


def _umi_sc_pathloss_db(fc, d2d, h_bs, h_ut, los):
    """``umi_sc_pathloss_db`` on checked arrays (the channel calls it every update)."""
    d2d = np.maximum(d2d, UMI_MIN_D2D_M)
    dh = h_bs - h_ut
    log_d3d = 0.5 * np.log10(d2d * d2d + dh * dh)
    log_fc = np.log10(fc)
    d_bp = (4.0 * (h_bs - UMI_EFFECTIVE_ENV_HEIGHT_M) * (h_ut - UMI_EFFECTIVE_ENV_HEIGHT_M) * fc * 1e9
            / SPEED_OF_LIGHT_M_S)
    pl1 = 32.4 + 20.0 * log_fc + 21.0 * log_d3d
    pl2 = 32.4 + 20.0 * log_fc - 9.5 * np.log10(d_bp * d_bp + dh * dh) + 40.0 * log_d3d
    pl_los = np.where(d2d <= d_bp, pl1, pl2)
    pl_nlos = 22.4 + 21.3 * log_fc - 0.3 * (h_ut - 1.5) + 35.3 * log_d3d
    return np.where(los, pl_los, np.maximum(pl_los, pl_nlos))


def umi_sc_los_probability(d2d_m):
    """TR 38.901 Table 7.4.2-1, UMi street canyon: 1 for d2D <= 18 m, else 18/d2D + exp(-d2D/36) (1 - 18/d2D)."""
    d = np.asarray(d2d_m, dtype=np.float64)
    if not np.all(d >= 0.0):
        raise ValueError("d2d_m must be a non-negative distance")
    result = _umi_sc_los_probability(d)
    return result[()] if result.ndim == 0 else result


def _umi_sc_los_probability(d):
    far = np.maximum(d, 18.0)  # no division by zero where the first branch applies anyway
    ratio = 18.0 / far
    return np.where(d <= 18.0, 1.0, ratio + np.exp(far * (-1.0 / 36.0)) * (1.0 - ratio))


def noise_power_dbm(bandwidth_hz, noise_figure_db):
    """Thermal noise over the bandwidth plus the receiver's noise figure: -174 + 10 log10(B) + NF dBm."""
    return THERMAL_NOISE_DBM_PER_HZ + 10.0 * np.log10(np.asarray(bandwidth_hz, dtype=np.float64)) + noise_figure_db


def cqi_index(sinr_db):
    """TS 38.214 CQI table 1 index (0 = out of range, 1..15) for an SINR: the highest CQI whose 10 % BLER
    threshold the SINR reaches."""
    return np.searchsorted(CQI_SINR_THRESHOLD_DB, np.asarray(sinr_db, dtype=np.float64), side="right")


def spectral_efficiency_bps_hz(sinr_db, rate_model: str = "cqi",
                               shannon_cap_bps_hz: float = float(CQI_SPECTRAL_EFFICIENCY_BPS_HZ[-1])):
    """Bit/s/Hz at an SINR: the CQI table's efficiency (0 below CQI 1), or min(log2(1 + SINR), cap)."""
    sinr_db = np.asarray(sinr_db, dtype=np.float64)
    if rate_model == "cqi":
        return _SE_BY_CQI_BPS_HZ[np.searchsorted(CQI_SINR_THRESHOLD_DB, sinr_db, side="right")]
    if rate_model == "shannon":
        return np.minimum(np.log2(1.0 + 10.0 ** (sinr_db / 10.0)), shannon_cap_bps_hz)
    raise ValueError(f"rate_model {rate_model!r}: expected 'cqi' or 'shannon'")


class ChannelConfig(StrictModel):
    """The radio link between the vehicles and the base stations (``livemap.channel.Channel``)."""

    carrier_ghz: float = Field(3.5, ge=UMI_FC_RANGE_GHZ[0], le=UMI_FC_RANGE_GHZ[1])
    bandwidth_mhz: float = Field(0.1, gt=0.0, le=400.0, description="the carrier's bandwidth: the noise is "
                                 "taken over it and each transmitter's power is spread over it")
    bs_height_m: float = Field(10.0, gt=UMI_EFFECTIVE_ENV_HEIGHT_M, le=150.0, description="TR 38.901 UMi: 10 m")
    ut_height_m: float = Field(1.5, ge=UMI_UT_HEIGHT_RANGE_M[0], le=UMI_UT_HEIGHT_RANGE_M[1],
                               description="the vehicle's antenna")
    bs_positions_m: list[tuple[float, float]] = Field(
        default_factory=lambda: [(0.0, 0.0)], min_length=1, max_length=1000,
        description="[x, y] of each base station in the world frame")
    ue_tx_power_dbm: float = Field(23.0, ge=-40.0, le=40.0, description="uplink: 23 dBm, power class 3")
    bs_tx_power_dbm: float = Field(30.0, ge=-40.0, le=60.0, description="downlink, over the whole carrier "
                                   "(an assumption, 1 W, a small cell's: the paper gives none)")
    ue_antenna_gain_dbi: float = Field(0.0, ge=-30.0, le=30.0)
    bs_antenna_gain_dbi: float = Field(0.0, ge=-30.0, le=40.0)
    ue_noise_figure_db: float = Field(9.0, ge=0.0, le=30.0, description="the vehicle's receiver (downlink)")
    bs_noise_figure_db: float = Field(7.0, ge=0.0, le=30.0, description="the base station's receiver (uplink)")
    rate_model: Literal["cqi", "shannon"] = "cqi"
    shannon_cap_bps_hz: float = Field(float(CQI_SPECTRAL_EFFICIENCY_BPS_HZ[-1]), gt=0.0, le=100.0,
                                      description="the CQI table's top (64QAM, 948/1024) by default")
    shadowing: bool = True
    los_state: Literal["random", "los", "nlos"] = Field(
        "random", description="random: drawn from the LOS probability, spatially consistent; or fixed")
    association: Literal["strongest", "nearest"] = Field(
        "strongest", description="each vehicle is served by the base station with the least loss "
        "(path loss and shadowing), or by the nearest")
    downlink_interference: bool = Field(
        False, description="the other base stations transmit on the same band at full power and interfere")

    @field_validator("bs_positions_m")
    @classmethod
    def _finite(cls, value: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
            raise ValueError("base station positions must be finite")
        return value


class Channel:
    """The channel of ``n_vehicles`` vehicles to the base stations, updated as the vehicles move.

    ``update(positions_m, t_s)`` moves the vehicles; the getters then give each vehicle's link to its serving
    base station. The random state evolves with the distance each vehicle moved since the last update, not
    with time: shadowing and the LOS state's Gaussian follow a first-order process per (vehicle, base
    station) link, s <- a s + sqrt(1 - a^2) n with a = exp(-moved / d_corr) (Gudmundson's exponential
    correlation, the spec's exp(-d/d_corr) along a path). Since a(d1) a(d2) = a(d1 + d2), the statistics do
    not depend on how often ``update`` is called: every 1 ms step, every mobility sample (100 ms) or every
    decision period give the same process, and only the path's resolution differs.

    LOS and NLOS shadowing are two independent processes (clause 7.6.3.4: no spatial consistency across link
    types), each with its own decorrelation distance; a link uses the one of its current state. The LOS state
    is ``Phi(g) < Pr_LOS(d2D)`` with g a standard normal process of correlation distance 50 m (clause
    7.6.3.3 with Table 7.6.3.1-2), so it keeps its state for tens of metres and changes as the LOS
    probability does along the path. Links to different base stations are independent; shadowing between
    vehicles is not correlated (each vehicle's process is its own).
    """

    def __init__(self, config: ChannelConfig, n_vehicles: int, rng: np.random.Generator | int):
        if not isinstance(n_vehicles, (int, np.integer)) or isinstance(n_vehicles, bool) or n_vehicles < 0:
            raise ValueError(f"n_vehicles must be a non-negative integer, not {n_vehicles!r}")
        self.config = config
        self.n = int(n_vehicles)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._bs_m = np.asarray(config.bs_positions_m, dtype=np.float64).reshape(-1, 2)
        self._carrier_hz = config.bandwidth_mhz * 1e6
        gains_db = config.ue_antenna_gain_dbi + config.bs_antenna_gain_dbi
        self._uplink_eirp_dbm = config.ue_tx_power_dbm + gains_db  # with the receiver's gain
        self._downlink_eirp_dbm = config.bs_tx_power_dbm + gains_db
        self._uplink_noise_dbm = float(noise_power_dbm(self._carrier_hz, config.bs_noise_figure_db))
        self._downlink_noise_dbm = float(noise_power_dbm(self._carrier_hz, config.ue_noise_figure_db))
        self._decorrelation_m = np.array([UMI_LOS_STATE_DECORRELATION_M, UMI_SF_DECORRELATION_LOS_M,
                                          UMI_SF_DECORRELATION_NLOS_M])
        self._z = None  # (3, N, B) standard normals: the LOS state's, LOS shadowing's, NLOS shadowing's
        self._positions_m = None
        self.t_s = None

    # -- state ------------------------------------------------------------------------------------------

    def update(self, positions_m, t_s: float) -> None:
        """Move the vehicles to ``positions_m`` ((N, 2) metres, world frame) at time ``t_s``.

        The state evolves with the distance moved, so ``t_s`` only orders the updates (it may not go back).
        Calls cost tens to hundreds of microseconds (numpy over all vehicles): call it when the positions
        change, at the mobility's sample rate or the decision period, not at every 1 ms simulator step."""
        pos = np.asarray(positions_m, dtype=np.float64)
        if pos.shape != (self.n, 2):
            raise ValueError(f"positions_m has shape {pos.shape}, expected ({self.n}, 2)")
        if not np.all(np.isfinite(pos)):
            raise ValueError("positions_m must be finite")
        if self.t_s is not None and t_s < self.t_s:
            raise ValueError(f"t_s {t_s} is before the last update's {self.t_s}")
        n_bs = len(self._bs_m)
        if self._z is None:
            self._z = self.rng.standard_normal((3, self.n, n_bs))
        else:
            moved_m = np.hypot(pos[:, 0] - self._positions_m[:, 0], pos[:, 1] - self._positions_m[:, 1])
            a = np.exp(-moved_m[None, :, None] / self._decorrelation_m[:, None, None])  # (3, N, 1)
            self._z = a * self._z + np.sqrt(1.0 - a * a) * self.rng.standard_normal((3, self.n, n_bs))
        self._positions_m, self.t_s = pos.copy(), t_s

        cfg = self.config
        d2d = np.hypot(pos[:, 0:1] - self._bs_m[:, 0], pos[:, 1:2] - self._bs_m[:, 1])  # (N, B)
        if cfg.los_state == "random":
            los = ndtr(self._z[0]) < _umi_sc_los_probability(d2d)
            los |= d2d <= 18.0  # Pr_LOS = 1 there, whatever the draw
        else:
            los = np.full(d2d.shape, cfg.los_state == "los")
        loss_db = _umi_sc_pathloss_db(cfg.carrier_ghz, d2d, cfg.bs_height_m, cfg.ut_height_m, los)
        if cfg.shadowing:
            shadow_db = np.where(los, UMI_SF_SIGMA_LOS_DB * self._z[1], UMI_SF_SIGMA_NLOS_DB * self._z[2])
            total_db = loss_db + shadow_db
        else:
            shadow_db = np.zeros_like(loss_db)
            total_db = loss_db
        if total_db.shape[1] == 1:
            serving = np.zeros(self.n, dtype=np.intp)
            self._distance_m, self._los = d2d[:, 0], los[:, 0]
            self._pathloss_db, self._shadow_db, link_db = loss_db[:, 0], shadow_db[:, 0], total_db[:, 0]
        else:
            serving = np.argmin(d2d if cfg.association == "nearest" else total_db, axis=1)
            rows = np.arange(self.n)
            self._distance_m, self._los = d2d[rows, serving], los[rows, serving]
            self._pathloss_db, self._shadow_db = loss_db[rows, serving], shadow_db[rows, serving]
            link_db = total_db[rows, serving]
        self._serving = serving
        self._uplink_rx_dbm = self._uplink_eirp_dbm - link_db
        self._downlink_rx_dbm = self._downlink_eirp_dbm - link_db
        self._downlink_interference_mw = None
        if cfg.downlink_interference and n_bs > 1:
            rx_mw = 10.0 ** ((self._downlink_eirp_dbm - total_db) / 10.0)
            self._downlink_interference_mw = rx_mw.sum(axis=1) - 10.0 ** (self._downlink_rx_dbm / 10.0)
        self._uplink_se = self._se(self._uplink_sinr(None))
        self._downlink_se = self._se(self._downlink_sinr())

    def _require_update(self) -> None:
        if self._z is None:
            raise RuntimeError("Channel.update() has not been called yet")

    def _uplink_sinr(self, bandwidth_hz) -> np.ndarray:
        # Spread over the carrier, a share of the band carries that fraction of the signal and of the noise:
        # the SINR is the whole band's. Concentrated on the share, the whole signal meets the share's noise.
        if bandwidth_hz is None:
            return self._uplink_rx_dbm - self._uplink_noise_dbm
        bw = np.asarray(bandwidth_hz, dtype=np.float64)
        if not np.all(bw > 0.0):
            raise ValueError("bandwidth_hz must be positive")
        return self._uplink_rx_dbm - noise_power_dbm(bw, self.config.bs_noise_figure_db)

    def _downlink_sinr(self) -> np.ndarray:
        # The base station's power is spread over the whole carrier, so a share of it carries the same
        # fraction of the power as of the noise: the downlink SINR is that of the whole band.
        if self._downlink_interference_mw is None:
            return self._downlink_rx_dbm - self._downlink_noise_dbm
        noise_mw = 10.0 ** (self._downlink_noise_dbm / 10.0)
        return self._downlink_rx_dbm - 10.0 * np.log10(noise_mw + self._downlink_interference_mw)

    def _se(self, sinr_db: np.ndarray) -> np.ndarray:
        return spectral_efficiency_bps_hz(sinr_db, self.config.rate_model, self.config.shannon_cap_bps_hz)

    # -- what the simulator reads ---------------------------------------------------------------------

    def uplink_se_bps_hz(self, bandwidth_hz=None) -> np.ndarray:
        """(N,) uplink spectral efficiency; ``bandwidth_hz`` (scalar or (N,)): the band each vehicle's
        power is concentrated on (default: spread over the whole carrier)."""
        self._require_update()
        if bandwidth_hz is None:
            return self._uplink_se.copy()
        return self._se(self._uplink_sinr(bandwidth_hz))

    def downlink_se_bps_hz(self) -> np.ndarray:
        """(N,) downlink spectral efficiency (bit/s per Hz of the vehicle's share)."""
        self._require_update()
        return self._downlink_se.copy()

    def uplink_rssi_dbm(self) -> np.ndarray:
        """(N,) each vehicle's signal as received by its serving base station (the control state's RSSI)."""
        self._require_update()
        return self._uplink_rx_dbm.copy()

    def downlink_rssi_dbm(self) -> np.ndarray:
        """(N,) the serving base station's signal as received by each vehicle."""
        self._require_update()
        return self._downlink_rx_dbm.copy()

    def uplink_sinr_db(self, bandwidth_hz=None) -> np.ndarray:
        self._require_update()
        return self._uplink_sinr(bandwidth_hz)

    def downlink_sinr_db(self) -> np.ndarray:
        self._require_update()
        return self._downlink_sinr()

    @property
    def serving_bs(self) -> np.ndarray:
        """(N,) index into ``config.bs_positions_m`` of each vehicle's serving base station."""
        self._require_update()
        return self._serving.copy()

    @property
    def los(self) -> np.ndarray:
        """(N,) whether each vehicle's link to its serving base station is line of sight."""
        self._require_update()
        return self._los.copy()

    @property
    def distance_m(self) -> np.ndarray:
        """(N,) horizontal distance to the serving base station."""
        self._require_update()
        return self._distance_m.copy()

    @property
    def pathloss_db(self) -> np.ndarray:
        """(N,) path loss to the serving base station, without shadowing."""
        self._require_update()
        return self._pathloss_db.copy()

    @property
    def shadow_db(self) -> np.ndarray:
        """(N,) shadow fading of the serving link (0 with shadowing off)."""
        self._require_update()
        return self._shadow_db.copy()
