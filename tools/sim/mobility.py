"""Where the simulator's vehicles are: SUMO traffic precomputed into arrays, a SUMO FCD file, or given arrays.

Every mobility follows one protocol, ``Mobility``: ``n`` vehicles, ``duration_s``, and for a time
``0 <= t_s <= duration_s`` each vehicle's position (``positions_m``, (N, 2) metres in the world frame, x east,
y north) and heading (``heading_rad``, (N,), counter-clockwise from east). All three implementations hold
samples at fixed times and interpolate linearly between them (headings along the shorter arc), so a query
costs the same at any simulator step.

* ``SumoMobility``: N connected vehicles (``cav_0``...) among background traffic on one of the trace
  generator's scenarios (``intersection``, ``highway``, ``grid``) or a user's SUMO network, run once through
  libsumo with ``tools.citygen``'s network and traffic code and sampled every ``step_s`` (100 ms).
* ``FcdMobility``: a SUMO floating-car-data file (``sumo --fcd-output``) replayed.
* ``ArrayMobility``: samples given as arrays (tests, replays; ``save``/``load`` as ``.npz``).

A position is the one SUMO reports (and its FCD output writes): the middle of the vehicle's front bumper,
where its camera is. A vehicle's coverage radius is not mobility: the simulator holds it per vehicle.
"""

from __future__ import annotations

import math
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

TIME_TOLERANCE_S = 1e-6  # a query this far past the last sample is taken at the last sample


class MobilityError(RuntimeError):
    """A mobility could not be built: bad arrays, an unreadable FCD file, SUMO could not place the vehicles."""


@runtime_checkable
class Mobility(Protocol):
    """What the simulator reads of the vehicles' movement."""

    n: int
    duration_s: float

    def positions_m(self, t_s: float) -> np.ndarray:
        """(N, 2) positions at ``t_s``."""

    def heading_rad(self, t_s: float) -> np.ndarray:
        """(N,) headings at ``t_s``."""


def _headings_from_motion(positions_m: np.ndarray) -> np.ndarray:
    """(T, N) heading of each vehicle from its displacement to the next sample; the last sample, and a
    vehicle standing still, keep the heading it had (0, east, before it first moves)."""
    n_t, n = positions_m.shape[:2]
    heading = np.zeros((n_t, n))
    if n_t < 2:
        return heading
    step = np.diff(positions_m, axis=0)  # (T-1, N, 2)
    moving = np.hypot(step[..., 0], step[..., 1]) > 1e-9
    raw = np.arctan2(step[..., 1], step[..., 0])
    # forward-fill over samples where the vehicle stands still: index of the latest moving sample
    index = np.where(moving, np.arange(n_t - 1)[:, None], -1)
    index = np.maximum.accumulate(index, axis=0)
    filled = np.where(index >= 0, np.take_along_axis(raw, np.maximum(index, 0), axis=0), 0.0)
    heading[:-1] = filled
    heading[-1] = filled[-1]
    return heading


class ArrayMobility:
    """Samples ``positions_m`` (T, N, 2) at ``times_s`` (T,), strictly increasing from 0; headings (T, N) given
    or taken from the motion between samples. ``vehicle_ids`` names the N vehicles (default ``"0"``...)."""

    def __init__(self, times_s, positions_m, heading_rad=None, vehicle_ids: Sequence[str] | None = None):
        times = np.asarray(times_s, dtype=np.float64)
        pos = np.asarray(positions_m, dtype=np.float64)
        if times.ndim != 1 or len(times) == 0:
            raise MobilityError(f"times_s must be a non-empty 1-D array, not shape {times.shape}")
        if times[0] != 0.0 or not np.all(np.diff(times) > 0.0) or not np.all(np.isfinite(times)):
            raise MobilityError("times_s must start at 0 and increase strictly")
        if pos.ndim != 3 or pos.shape[0] != len(times) or pos.shape[2] != 2:
            raise MobilityError(f"positions_m must have shape ({len(times)}, N, 2), not {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise MobilityError("positions_m must be finite")
        if heading_rad is None:
            heading = _headings_from_motion(pos)
        else:
            heading = np.asarray(heading_rad, dtype=np.float64)
            if heading.shape != pos.shape[:2] or not np.all(np.isfinite(heading)):
                raise MobilityError(f"heading_rad must be finite with shape {pos.shape[:2]}, not {heading.shape}")
        self.times_s, self._positions_m, self._heading_rad = times, pos, heading
        self.n = int(pos.shape[1])
        self.duration_s = float(times[-1])
        self.vehicle_ids = [str(i) for i in range(self.n)] if vehicle_ids is None else [str(v) for v in vehicle_ids]
        if len(self.vehicle_ids) != self.n:
            raise MobilityError(f"{len(self.vehicle_ids)} vehicle ids for {self.n} vehicles")

    def _segment(self, t_s: float) -> tuple[int, float]:
        """The sample before ``t_s`` and how far ``t_s`` is towards the next (0..1)."""
        if not (-TIME_TOLERANCE_S <= t_s <= self.duration_s + TIME_TOLERANCE_S):
            raise ValueError(f"t_s {t_s} outside the mobility's 0..{self.duration_s} s")
        times = self.times_s
        if len(times) == 1:
            return 0, 0.0
        i = min(max(int(np.searchsorted(times, t_s, side="right")) - 1, 0), len(times) - 2)
        frac = (t_s - times[i]) / (times[i + 1] - times[i])
        return i, min(max(frac, 0.0), 1.0)

    def positions_m(self, t_s: float) -> np.ndarray:
        i, frac = self._segment(t_s)
        if frac == 0.0:
            return self._positions_m[i].copy()
        a, b = self._positions_m[i], self._positions_m[i + 1]
        return a + frac * (b - a)

    def heading_rad(self, t_s: float) -> np.ndarray:
        i, frac = self._segment(t_s)
        if frac == 0.0:
            return self._heading_rad[i].copy()
        a, b = self._heading_rad[i], self._heading_rad[i + 1]
        turn = (b - a + math.pi) % (2.0 * math.pi) - math.pi  # the shorter way round
        return (a + frac * turn + math.pi) % (2.0 * math.pi) - math.pi

    def speed_mps(self, t_s: float) -> np.ndarray:
        """(N,) speed over the sampling interval that holds ``t_s`` (0 with a single sample)."""
        i, _ = self._segment(t_s)
        if len(self.times_s) == 1:
            return np.zeros(self.n)
        step = self._positions_m[i + 1] - self._positions_m[i]
        return np.hypot(step[:, 0], step[:, 1]) / (self.times_s[i + 1] - self.times_s[i])

    @property
    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The raw samples: times (T,), positions (T, N, 2), headings (T, N) (read-only views)."""
        views = [self.times_s.view(), self._positions_m.view(), self._heading_rad.view()]
        for view in views:
            view.flags.writeable = False
        return tuple(views)

    def save(self, path: Path) -> None:
        """Write the samples as ``.npz`` (``ArrayMobility.load`` reads them back)."""
        np.savez_compressed(path, times_s=self.times_s, positions_m=self._positions_m,
                            heading_rad=self._heading_rad, vehicle_ids=np.array(self.vehicle_ids))

    @classmethod
    def load(cls, path: Path) -> "ArrayMobility":
        try:
            with np.load(path, allow_pickle=False) as data:
                return cls(data["times_s"], data["positions_m"], data["heading_rad"], list(data["vehicle_ids"]))
        except (OSError, KeyError, ValueError) as exc:
            raise MobilityError(f"{path}: not a saved mobility ({exc})") from None


def _navigation_to_yaw(angle_deg) -> np.ndarray:
    """SUMO's heading (degrees clockwise from north) as radians counter-clockwise from east."""
    return np.arctan2(np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg)))


class SumoMobility(ArrayMobility):
    """``n_vehicles`` connected vehicles among ``background_vehicles`` others, driving for ``seconds`` after
    ``warmup_s`` on a scenario of the trace generator (``tools.citygen.network``) or a user's SUMO network,
    seeded, sampled every ``step_s``.

    The traffic is the trace generator's (``tools.citygen.mobility.Mobility``): the connected vehicles are
    given new destinations before they reach the end of their routes, so they keep driving; background
    vehicles that leave are replaced. Time 0 is the end of the warm-up, by which every connected vehicle must
    be on the road (``MobilityError`` otherwise: the network has no room for them). A connected vehicle that
    nevertheless leaves the network waits, parked at its last position, until SUMO inserts it again
    elsewhere (its next sample then jumps there). ``start_sumo_s`` is time 0 on SUMO's clock, as SUMO's
    outputs stamp it (an FCD file of the same run has time 0's positions at that time).
    ``extra_sumo_args`` go to SUMO as they are (e.g. ``--fcd-output``).

    The built-in scenarios are small: about 150 connected vehicles fit on ``intersection`` and 200 on
    ``grid`` or ``highway`` (measured: all on the road within a minute); larger fleets need a larger
    ``sumo_net``, or positions from elsewhere as an ``ArrayMobility``.
    """

    def __init__(self, n_vehicles: int, seconds: float, seed: int, scenario: str = "intersection",
                 sumo_net: Path | None = None, sumo_routes: Path | None = None, background_vehicles: int = 30,
                 pedestrians: int = 0, step_s: float = 0.1, warmup_s: float = 20.0,
                 traffic_mix: Mapping[str, float] | None = None, extra_sumo_args: Sequence[str] = (),
                 max_insert_s: float = 60.0):
        from tools.citygen.mobility import Mobility as SumoTraffic
        from tools.citygen.network import build_network, check_user_network

        if n_vehicles < 1 or seconds <= 0.0 or step_s <= 0.0 or warmup_s < 0.0:
            raise MobilityError("SumoMobility needs n_vehicles >= 1, seconds > 0, step_s > 0 and warmup_s >= 0")
        if sumo_net is not None:
            check_user_network(Path(sumo_net), Path(sumo_routes) if sumo_routes else None)
        n_samples = int(round(seconds / step_s)) + 1
        with tempfile.TemporaryDirectory(prefix="livemap-sim-sumo-") as work:
            work_dir = Path(work)
            net_path = Path(sumo_net) if sumo_net is not None else build_network(scenario, work_dir)
            with SumoTraffic(net_path, work_dir, step_s, seed, n_vehicles, background_vehicles, pedestrians,
                             Path(sumo_routes) if sumo_routes else None, traffic_mix, extra_sumo_args) as traffic:
                import libsumo

                ids = traffic.connected_ids
                present: set[str] = set()
                warmup_steps = int(round(warmup_s / step_s))
                max_steps = warmup_steps + int(round(max_insert_s / step_s))
                steps = 0
                while steps < warmup_steps or not set(ids) <= present:
                    if steps >= max_steps:
                        missing = len(set(ids) - present)
                        raise MobilityError(f"{missing} of {n_vehicles} connected vehicles are still waiting to "
                                            f"enter the network after {max_insert_s + warmup_s:.0f} s: it has "
                                            "no room for them (fewer vehicles, or a larger network)")
                    present, _ = traffic.advance()
                    steps += 1
                # SUMO stamps a step's output (FCD) with the time the step began; libsumo's clock has moved on
                self.start_sumo_s = float(libsumo.simulation.getTime()) - step_s
                positions = np.empty((n_samples, n_vehicles, 2))
                angles_deg = np.empty((n_samples, n_vehicles))
                for k in range(n_samples):
                    if k:
                        present, _ = traffic.advance()
                    for j, vid in enumerate(ids):
                        if vid in present:
                            positions[k, j] = libsumo.vehicle.getPosition(vid)
                            angles_deg[k, j] = libsumo.vehicle.getAngle(vid)
                        else:  # waiting to re-enter: parked where it was
                            positions[k, j], angles_deg[k, j] = positions[k - 1, j], angles_deg[k - 1, j]
        super().__init__(np.arange(n_samples) * step_s, positions, _navigation_to_yaw(angles_deg), ids)
        self.scenario = "user" if sumo_net is not None else scenario
        self.seed, self.step_s = seed, step_s


class FcdMobility(ArrayMobility):
    """A SUMO FCD file (``--fcd-output``) replayed: the ``<vehicle>`` entries of its ``<timestep>``s.

    ``vehicle_ids``: the vehicles to follow (default every vehicle in the file, in order of first
    appearance; ``n`` keeps the first n). Time 0 is the file's time ``start_s`` (default its first timestep);
    the timesteps before it are skipped. Before a vehicle's first entry it stands at its first position,
    after its last at its last (parked).
    """

    def __init__(self, path: Path, vehicle_ids: Sequence[str] | None = None, n: int | None = None,
                 start_s: float | None = None):
        path = Path(path)
        times: list[float] = []
        tracks: dict[str, list[tuple[int, float, float, float]]] = {}
        wanted = None if vehicle_ids is None else set(vehicle_ids)
        try:
            for _event, elem in ET.iterparse(path, events=("end",)):
                if elem.tag != "timestep":
                    continue
                t = float(elem.get("time"))
                if start_s is not None and t < start_s - TIME_TOLERANCE_S:
                    elem.clear()
                    continue
                if times and t <= times[-1]:
                    raise MobilityError(f"{path}: timestep {t} does not follow {times[-1]}")
                k = len(times)
                times.append(t)
                for vehicle in elem.iter("vehicle"):
                    vid = vehicle.get("id")
                    if wanted is not None and vid not in wanted:
                        continue
                    tracks.setdefault(vid, []).append(
                        (k, float(vehicle.get("x")), float(vehicle.get("y")), float(vehicle.get("angle"))))
                elem.clear()
        except FileNotFoundError:
            raise MobilityError(f"{path}: FCD file does not exist") from None
        except ET.ParseError as exc:
            raise MobilityError(f"{path}: not an FCD XML file ({exc})") from None
        except (TypeError, ValueError) as exc:  # a missing or non-numeric time, x, y or angle
            raise MobilityError(f"{path}: a timestep or vehicle lacks a numeric time, x, y or angle ({exc})") from None
        if not times:
            raise MobilityError(f"{path}: no timestep" + (f" at or after {start_s} s" if start_s is not None else ""))
        if vehicle_ids is None:
            ids = list(tracks)  # dicts keep insertion order: first appearance
        else:
            ids = [str(v) for v in vehicle_ids]
            missing = [v for v in ids if v not in tracks]
            if missing:
                raise MobilityError(f"{path}: no vehicle {missing[0]!r} in the file")
        if n is not None:
            if n > len(ids):
                raise MobilityError(f"{path}: {n} vehicles asked for, the file has {len(ids)}")
            ids = ids[:n]
        if not ids:
            raise MobilityError(f"{path}: no vehicle in the file")
        n_t = len(times)
        positions = np.empty((n_t, len(ids), 2))
        angles_deg = np.empty((n_t, len(ids)))
        for j, vid in enumerate(ids):
            track = np.array(tracks[vid])
            steps = track[:, 0].astype(int)
            # each sample takes the latest entry at or before it (the first entry before the vehicle appears)
            latest = np.clip(np.searchsorted(steps, np.arange(n_t), side="right") - 1, 0, len(steps) - 1)
            positions[:, j] = track[latest, 1:3]
            angles_deg[:, j] = track[latest, 3]
        self.start_s = times[0]
        super().__init__(np.array(times) - times[0], positions, _navigation_to_yaw(angles_deg), ids)
