"""Staged scenarios: scripted scenes on the intersection's east arm where appearance must decide.

Location-aware matching (livemap.map) joins a detection to the object predicted closest to it; on the
built-in SUMO scenarios that is almost always right, so ``--features none``, ``orb`` and ``vae`` give the
same map. These scenes are built so that location alone cannot tell:

* ``crossing``: pairs of pedestrians meet inside the matching gate (2 m). One pair crosses the road in
  opposite directions and passes 0.6 m apart (the nearer hides the farther); the other meets in the
  middle of the road, stands and both walk back, so a constant-velocity prediction carries each track
  onto the other person.
* ``reentry``: two pedestrians cross the road in opposite directions behind a parked box truck and pass
  each other while hidden from both cameras, each for about 2.5 s: longer than the map keeps an unseen
  object (``map.ttl_s``, 1 s), so when they come out only their looks can tell which is which.
* ``disagreement``: three connected vehicles parked side by side see two parked box trucks and one driving
  away; one of them (``cav_1``) is mislocalised (``POSE_ERRORS``): it believes it is 3 m further along and
  1 m to the side of where it is, its heading 1.5 degrees off, errors of GNSS without RTK corrections in a
  street, so its estimates of what it sees lie 3.3-3.6 m from where the others put them: beyond a truck's
  matching gate (3 m). The two others, well localised, are the majority that can tell which vehicle is wrong.

The connected vehicles are parked (the cameras see the scene for the whole trace); no SUMO is run, so a
scene is exact and fast. The seed shifts every actor's timing by up to ``_JITTER_S`` and, through the
generator, every object's look. World coordinates are the intersection network's (``network.py``): the
east arm runs along +x, its eastbound lanes at y = -1.6 / -4.8 m, the westbound ones at 1.6 / 4.8 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tools.citygen.mobility import CAV_TYPE, PERSON_TYPES, VEHICLE_TYPES, MobileObject

STAGED_SCENARIOS = ("crossing", "reentry", "disagreement")
NETWORK_OF = "intersection"  # the road network (and so the scenery) every staged scene uses
_JITTER_S = 0.3
_SIZES = {t[0]: (t[3], t[4], t[5]) for t in VEHICLE_TYPES + (CAV_TYPE,)} | {
    t[0]: (t[1], t[2], t[3]) for t in PERSON_TYPES}
_CLASS = {t[0]: t[2] for t in VEHICLE_TYPES + (CAV_TYPE,)} | {t[0]: "person" for t in PERSON_TYPES}


@dataclass(frozen=True)
class Actor:
    """One scripted object: piecewise-linear ground positions ``(t_s, x_m, y_m)``, present from the first
    waypoint's time to the last's; ``yaw_rad`` for one that stands still (else it faces where it goes)."""

    sumo_id: str
    type_id: str
    waypoints: tuple[tuple[float, float, float], ...]
    yaw_rad: float = 0.0

    @property
    def cls(self) -> str:
        return _CLASS[self.type_id]

    @property
    def size_m(self) -> tuple[float, float, float]:
        return _SIZES[self.type_id]

    def position(self, t_s: float) -> tuple[float, float] | None:
        """Ground position at ``t_s``, None outside the actor's time span."""
        w = self.waypoints
        if t_s < w[0][0] - 1e-9 or t_s > w[-1][0] + 1e-9:
            return None
        for (t0, x0, y0), (t1, x1, y1) in zip(w, w[1:]):
            if t_s <= t1 + 1e-9:
                f = 0.0 if t1 <= t0 else min(max((t_s - t0) / (t1 - t0), 0.0), 1.0)
                return (x0 + f * (x1 - x0), y0 + f * (y1 - y0))
        return (w[-1][1], w[-1][2])

    def heading(self, t_s: float) -> tuple[float, float]:
        """Yaw and speed at ``t_s``: of the leg it is on (the next one at a corner)."""
        w = self.waypoints
        for (t0, x0, y0), (t1, x1, y1) in zip(w, w[1:]):
            if t_s < t1 - 1e-9 and t1 > t0:
                dx, dy = x1 - x0, y1 - y0
                if math.hypot(dx, dy) > 1e-9:
                    return math.atan2(dy, dx), math.hypot(dx, dy) / (t1 - t0)
        return self.yaw_rad, 0.0


@dataclass(frozen=True)
class PoseError:
    """A connected vehicle's localisation error: where it believes it is against where it is, in its own frame
    (``along_m`` ahead of it, ``across_m`` to its left) and how far its believed heading is turned
    (``yaw_deg``, counter-clockwise). The trace records the believed pose, as a real vehicle's would."""

    along_m: float
    across_m: float
    yaw_deg: float

    def believed(self, cam_to_world: np.ndarray, yaw_rad: float) -> np.ndarray:
        """The camera pose the vehicle reports for its true ``cam_to_world`` when it heads ``yaw_rad``: turned
        by ``yaw_deg`` about the vertical through the camera, moved by the offset."""
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        e = math.radians(self.yaw_deg)
        turn = np.array([[math.cos(e), -math.sin(e), 0.0], [math.sin(e), math.cos(e), 0.0], [0.0, 0.0, 1.0]])
        out = np.array(cam_to_world, np.float64, copy=True)
        out[:3, :3] = turn @ out[:3, :3]
        out[0, 3] += c * self.along_m - s * self.across_m
        out[1, 3] += s * self.along_m + c * self.across_m
        return out


# 3 m along, 1 m across (3.2 m), 1.5 degrees: what GNSS without RTK corrections gives in a street canyon
# (metre-level errors, larger along the street than across it; a heading from a standing vehicle's filter
# off by a degree or two); at the objects 10-40 m ahead 3.3-3.6 m in all.
POSE_ERRORS: dict[str, dict[str, PoseError]] = {"disagreement": {"cav_1": PoseError(3.0, 1.0, 1.5)}}


def _walk(sumo_id: str, type_id: str, start_s: float, points: list[tuple[float, float]], speed_mps: float,
          pause_s: dict[int, float] | None = None) -> Actor:
    """A pedestrian walking through ``points`` at ``speed_mps``, pausing ``pause_s[k]`` at point k."""
    t, waypoints = start_s, [(start_s, *points[0])]
    for k, (a, b) in enumerate(zip(points, points[1:])):
        if pause_s and k in pause_s:
            t += pause_s[k]
            waypoints.append((t, *a))
        t += math.hypot(b[0] - a[0], b[1] - a[1]) / speed_mps
        waypoints.append((t, *b))
    return Actor(sumo_id, type_id, tuple(waypoints))


def _parked(sumo_id: str, type_id: str, x_m: float, y_m: float, yaw_rad: float, seconds: float) -> Actor:
    return Actor(sumo_id, type_id, ((-1.0, x_m, y_m), (seconds + 1.0, x_m, y_m)), yaw_rad)


def staged_actors(scenario: str, seed: int, seconds: float) -> list[Actor]:
    """The scene's actors, connected vehicles (``cav_*``) first. Deterministic for (scenario, seed)."""
    rng = np.random.default_rng([seed, 11])
    jitter = lambda: float(rng.uniform(-_JITTER_S, _JITTER_S))  # noqa: E731
    if scenario == "crossing":
        # Cameras parked side by side in the westbound lanes, looking west at the road 10-14 m ahead.
        t1, t2 = 0.5 + jitter(), 3.6 + jitter()
        return [
            _parked("cav_0", "cav", 54.0, 1.6, math.pi, seconds),
            _parked("cav_1", "cav", 54.0, 4.8, math.pi, seconds),
            # Pair 1 crosses the road in opposite directions and passes 0.6 m apart at y = 0.
            _walk("ped_a", "ped_mid", t1, [(42.0, -3.5), (42.0, 5.0)], 1.3),
            _walk("ped_b", "ped_tall", t1, [(42.6, 3.5), (42.6, -5.0)], 1.3),
            # Pair 2 meets 0.5 m apart at y = 0, stands for 0.5 s and both walk back.
            _walk("ped_c", "ped_short", t2, [(40.0, -2.5), (40.0, -0.25), (40.0, -2.5)], 1.2, {1: 0.5}),
            _walk("ped_d", "ped_mid", t2, [(40.0, 2.5), (40.0, 0.25), (40.0, 2.5)], 1.2, {1: 0.5}),
        ]
    if scenario == "reentry":
        # A box truck parked in the left eastbound lane hides a band of the road behind it (y about -2.5 to
        # 0.5 m at x = 40) from both cameras; the two pedestrians cross the road there in opposite directions
        # and pass each other 0.6 m apart in the middle of the band.
        t0 = 0.2 + jitter()
        return [
            _parked("cav_0", "cav", 20.0, -1.6, 0.0, seconds),
            _parked("cav_1", "cav", 14.0, -4.8, 0.0, seconds),
            _parked("bg_truck", "truck_box", 34.0, -1.6, 0.0, seconds),
            _walk("ped_n", "ped_mid", t0, [(40.0, -5.5), (40.0, 3.5)], 1.2),
            _walk("ped_s", "ped_tall", t0, [(40.6, 3.5), (40.6, -5.5)], 1.2),
        ]
    if scenario == "disagreement":
        # Three cameras parked side by side east of the objects, looking west: a box truck 20 m before cav_0,
        # another 23 m before cav_2, a third driving west away from cav_1. cav_1's recorded pose is
        # off (POSE_ERRORS), its images are from where it really is. Only trucks (gate 3 m) are seen by more
        # than one camera: no view of cav_1's lies inside the gate of the others' estimates.
        t0 = 0.0 + jitter()
        return [
            _parked("cav_0", "cav", 56.0, 4.8, math.pi, seconds),
            _parked("cav_1", "cav", 60.0, 1.6, math.pi, seconds),
            _parked("cav_2", "cav", 56.0, -1.6, math.pi, seconds),
            _parked("bg_truck", "truck_box", 36.0, 4.8, math.pi, seconds),
            _parked("bg_truck2", "truck_box", 33.0, -1.6, math.pi, seconds),
            Actor("bg_truck3", "truck_box", ((t0, 50.0, 1.6), (t0 + 45.0 / 5.0, 5.0, 1.6))),
        ]
    raise ValueError(f"unknown staged scenario {scenario!r}; expected one of {', '.join(STAGED_SCENARIOS)}")


class StagedMobility:
    """``Mobility``'s interface (connected ids, ``step()``, a context manager) over a scripted scene."""

    def __init__(self, scenario: str, step_s: float, seed: int, seconds: float):
        self.actors = staged_actors(scenario, seed, seconds)
        self.connected_ids = [a.sumo_id for a in self.actors if a.sumo_id.startswith("cav_")]
        self.pose_errors = POSE_ERRORS.get(scenario, {})  # vehicle -> its localisation error
        self.step_s = step_s
        self._step = 0

    def step(self) -> list[MobileObject]:
        """The objects present at the next step (the first call is t = 0)."""
        t_s = self._step * self.step_s
        self._step += 1
        objects = []
        for a in self.actors:
            xy = a.position(t_s)
            if xy is None:
                continue
            yaw, speed = a.heading(t_s)
            length, width, height = a.size_m
            objects.append(MobileObject(a.sumo_id, a.type_id, a.cls, (xy[0], xy[1], height / 2.0),
                                        (length, width, height), yaw, speed))
        objects.sort(key=lambda o: o.sumo_id)
        return objects

    def close(self) -> None:
        pass

    def __enter__(self) -> "StagedMobility":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
