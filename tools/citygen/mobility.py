"""Mobility from SUMO through libsumo: connected vehicles, background traffic and pedestrians.

SUMO reports a vehicle's front-bumper position and a navigational heading (degrees clockwise from
north); ``MobileObject`` holds the box centre and a mathematical yaw (radians counter-clockwise from east).
libsumo is one simulation per process, so only one ``Mobility`` may be open at a time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

# (type id, vClass, class name, length, width, height, max speed m/s, share of background traffic)
VEHICLE_TYPES = (
    ("car_sedan", "passenger", "car", 4.6, 1.8, 1.45, 16.0, 0.30),
    ("car_suv", "passenger", "car", 4.9, 1.95, 1.75, 16.0, 0.18),
    ("car_compact", "passenger", "car", 3.9, 1.7, 1.5, 15.0, 0.14),
    ("bus", "bus", "bus", 12.0, 2.55, 3.2, 13.0, 0.07),
    ("truck", "truck", "truck", 8.5, 2.5, 3.5, 13.0, 0.07),
    ("truck_box", "truck", "truck", 6.5, 2.3, 3.0, 14.0, 0.06),
    ("motorcycle", "motorcycle", "motorcycle", 2.1, 0.8, 1.5, 17.0, 0.09),
    ("bicycle", "bicycle", "bicycle", 1.75, 0.65, 1.7, 5.5, 0.09),
)
CAV_TYPE = ("cav", "passenger", "car", 4.6, 1.8, 1.5, 15.0, 0.0)
# (type id, length, width, height, walking speed m/s)
PERSON_TYPES = (
    ("ped_short", 0.3, 0.5, 1.58, 1.1),
    ("ped_mid", 0.32, 0.55, 1.72, 1.3),
    ("ped_tall", 0.34, 0.58, 1.86, 1.4),
)
_TYPE_INFO = {t[0]: t for t in VEHICLE_TYPES + (CAV_TYPE,)}


def background_type_shares(traffic_mix: Mapping[str, float] | None = None) -> np.ndarray:
    """Probability of each of ``VEHICLE_TYPES`` for a background vehicle. ``traffic_mix`` (validated by
    ``GeneratorConfig``) sets a class's share; the types within a class, and the classes not named, keep
    their default proportions (the unnamed share what the named leave)."""
    defaults = np.array([t[7] for t in VEHICLE_TYPES])
    if traffic_mix is None:
        return defaults / defaults.sum()
    classes = np.array([t[2] for t in VEHICLE_TYPES])
    unknown = set(traffic_mix) - set(classes)
    if unknown:
        raise ValueError(f"traffic_mix: {sorted(unknown)} not among the background classes {sorted(set(classes))}")
    shares = np.zeros(len(VEHICLE_TYPES))
    for cls, share in traffic_mix.items():
        in_class = classes == cls
        shares[in_class] = share * defaults[in_class] / defaults[in_class].sum()
    rest = ~np.isin(classes, list(traffic_mix))
    if rest.any():
        shares[rest] = (1.0 - sum(traffic_mix.values())) * defaults[rest] / defaults[rest].sum()
    return shares / shares.sum()
_PERSON_INFO = {t[0]: t for t in PERSON_TYPES}


class MobilityError(RuntimeError):
    """SUMO could not be started or could not place what was asked."""


@dataclass(frozen=True)
class MobileObject:
    sumo_id: str
    type_id: str
    cls: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float
    speed_mps: float


def _vtypes_xml() -> str:
    rows = []
    for tid, vclass, _cls, length, width, height, vmax, _share in VEHICLE_TYPES + (CAV_TYPE,):
        rows.append(f'  <vType id="{tid}" vClass="{vclass}" length="{length}" width="{width}" height="{height}" '
                    f'maxSpeed="{vmax}" speedDev="0.1" minGap="2.0"/>\n')
    for tid, length, width, height, speed in PERSON_TYPES:
        rows.append(f'  <vType id="{tid}" vClass="pedestrian" length="{length}" width="{width}" '
                    f'height="{height}" maxSpeed="{speed}" speedDev="0.15"/>\n')
    return "<routes>\n" + "".join(rows) + "</routes>\n"


def _sumo_binary() -> str:
    try:
        import sumo

        return str(Path(sumo.SUMO_HOME) / "bin" / "sumo")
    except ImportError:
        return "sumo"


def _navigation_to_yaw(angle_deg: float) -> float:
    return math.atan2(math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg)))


class Mobility:
    """Runs SUMO with ``n_connected`` connected vehicles (``cav_0``...) and keeps the traffic level."""

    def __init__(self, net_path: Path, work_dir: Path, step_s: float, seed: int, n_connected: int,
                 n_background: int, n_pedestrians: int, routes_path: Path | None = None,
                 traffic_mix: Mapping[str, float] | None = None, extra_args: Sequence[str] = ()):
        import libsumo

        self._sumo = libsumo
        self.rng = np.random.default_rng(seed)
        self.n_connected, self.n_background, self.n_pedestrians = n_connected, n_background, n_pedestrians
        self._type_shares = background_type_shares(traffic_mix)
        vtypes = work_dir / "vtypes.rou.xml"
        vtypes.write_text(_vtypes_xml())
        route_files = str(vtypes) + (f",{routes_path}" if routes_path else "")
        args = [_sumo_binary(), "-n", str(net_path), "-r", route_files, "--step-length", f"{step_s:.6f}",
                "--seed", str(seed % 2**31), "--time-to-teleport", "-1", "--no-step-log", "true",
                "--no-warnings", "true", "--collision.action", "none", "--pedestrian.model", "striping",
                "--ignore-route-errors", "true", *extra_args]
        try:
            libsumo.start(args)
        except Exception as exc:  # libsumo raises its own error types; report them as ours
            raise MobilityError(f"SUMO could not load {net_path}: {exc}") from None
        self._open = True
        self._serial = 0
        self._vehicle_edges = {}
        edges = [e for e in libsumo.edge.getIDList() if not e.startswith(":")]
        for vclass in {t[1] for t in VEHICLE_TYPES}:
            self._vehicle_edges[vclass] = [e for e in edges if self._edge_allows(e, vclass)]
        self._walk_edges = [e for e in edges if self._edge_allows(e, "pedestrian")]
        if not self._vehicle_edges["passenger"]:
            raise MobilityError(f"{net_path}: no road allows passenger cars")
        if n_pedestrians and not self._walk_edges:
            raise MobilityError(f"{net_path}: pedestrians asked for but no edge has a sidewalk")
        self.connected_ids = [f"cav_{i}" for i in range(n_connected)]
        for vid in self.connected_ids:
            self._add_vehicle(vid, "cav")
        for _ in range(n_background):
            self._add_background(depart_pos="random")
        for _ in range(n_pedestrians):
            self._add_person()

    # -- helpers ------------------------------------------------------------------------------------

    def _edge_allows(self, edge: str, vclass: str) -> bool:
        lanes = self._sumo.edge.getLaneNumber(edge)
        for i in range(lanes):
            allowed = self._sumo.lane.getAllowed(f"{edge}_{i}")
            disallowed = self._sumo.lane.getDisallowed(f"{edge}_{i}")
            if (not allowed or vclass in allowed) and vclass not in disallowed:
                return True
        return False

    def _random_route(self, vclass: str, type_id: str, tries: int = 20) -> list[str]:
        edges = self._vehicle_edges[vclass]
        for _ in range(tries):
            a, b = self.rng.choice(edges, 2)
            if a == b:
                continue
            route = self._sumo.simulation.findRoute(a, b, vType=type_id)
            if route.edges and len(route.edges) >= 2:
                return list(route.edges)
        raise MobilityError(f"no route found for {vclass} after {tries} tries")

    def _add_vehicle(self, vid: str, type_id: str, depart_pos: str = "random") -> None:
        vclass = _TYPE_INFO[type_id][1]
        route_id = f"r_{vid}_{self._serial}"
        self._serial += 1
        self._sumo.route.add(route_id, self._random_route(vclass, type_id))
        self._sumo.vehicle.add(vid, route_id, typeID=type_id, depart="now", departPos=depart_pos,
                               departSpeed="random", departLane="best")

    def _add_background(self, depart_pos: str) -> None:
        type_id = VEHICLE_TYPES[self.rng.choice(len(VEHICLE_TYPES), p=self._type_shares)][0]
        if not self._vehicle_edges[_TYPE_INFO[type_id][1]]:
            type_id = "car_sedan"
        self._add_vehicle(f"bg_{self._serial}", type_id, depart_pos)

    def _add_person(self) -> None:
        type_id = PERSON_TYPES[self.rng.integers(len(PERSON_TYPES))][0]
        for _ in range(20):
            a, b = self.rng.choice(self._walk_edges, 2)
            stages = self._sumo.simulation.findIntermodalRoute(a, b, modes="", pType=type_id)
            if stages and any(s.edges for s in stages):
                break
        else:
            raise MobilityError("no walking route found for a pedestrian")
        pid = f"ped_{self._serial}"
        self._serial += 1
        length = self._sumo.lane.getLength(f"{a}_0")
        self._sumo.person.add(pid, a, float(self.rng.uniform(0.0, length)), depart=-3, typeID=type_id)
        for stage in stages:
            self._sumo.person.appendStage(pid, stage)

    def _keep_connected_driving(self, present: set[str]) -> None:
        for vid in self.connected_ids:
            if vid not in present:
                continue
            route = self._sumo.vehicle.getRoute(vid)
            if self._sumo.vehicle.getRouteIndex(vid) >= len(route) - 2:
                for _ in range(20):
                    target = str(self.rng.choice(self._vehicle_edges["passenger"]))
                    try:
                        self._sumo.vehicle.changeTarget(vid, target)
                        break
                    except self._sumo.TraCIException:
                        continue

    # -- public -------------------------------------------------------------------------------------

    def advance(self) -> tuple[set[str], tuple[str, ...]]:
        """Advance one step and keep the connected vehicles driving and the traffic level; the vehicles and
        the pedestrians in the simulation at this step."""
        sumo = self._sumo
        sumo.simulationStep()
        vehicles = set(sumo.vehicle.getIDList())
        self._keep_connected_driving(vehicles)
        for vid in self.connected_ids:
            if vid not in vehicles and vid not in sumo.simulation.getPendingVehicles():
                self._add_vehicle(vid, "cav")  # it left the network: bring it back elsewhere
        n_background = sum(1 for v in vehicles if v.startswith("bg_"))
        n_background += sum(1 for v in sumo.simulation.getPendingVehicles() if v.startswith("bg_"))
        for _ in range(self.n_background - n_background):
            self._add_background(depart_pos="base")
        persons = sumo.person.getIDList()
        for _ in range(self.n_pedestrians - len(persons)):
            self._add_person()
        return vehicles, tuple(persons)

    def step(self) -> list[MobileObject]:
        """Advance one step and return every vehicle and pedestrian in the simulation."""
        sumo = self._sumo
        vehicles, persons = self.advance()
        objects = []
        for vid in vehicles:
            type_id = sumo.vehicle.getTypeID(vid)
            info = _TYPE_INFO.get(type_id)
            if info is None:  # a user's own vType: map its vClass
                info = _user_type(type_id, sumo)
                if info is None:
                    continue
            _tid, _vc, cls, length, width, height = info[:6]
            x, y, z = sumo.vehicle.getPosition3D(vid)
            yaw = _navigation_to_yaw(sumo.vehicle.getAngle(vid))
            cx, cy = x - math.cos(yaw) * length / 2.0, y - math.sin(yaw) * length / 2.0
            objects.append(MobileObject(vid, type_id, cls, (cx, cy, z + height / 2.0), (length, width, height),
                                        yaw, sumo.vehicle.getSpeed(vid)))
        for pid in persons:
            type_id = sumo.person.getTypeID(pid)
            info = _PERSON_INFO.get(type_id, ("ped", 0.3, 0.55, 1.75, 1.3))
            x, y, z = sumo.person.getPosition3D(pid)
            yaw = _navigation_to_yaw(sumo.person.getAngle(pid))
            objects.append(MobileObject(pid, type_id, "person", (x, y, z + info[3] / 2.0),
                                        (info[1], info[2], info[3]), yaw, sumo.person.getSpeed(pid)))
        objects.sort(key=lambda o: o.sumo_id)
        return objects

    def close(self) -> None:
        if self._open:
            self._sumo.close()
            self._open = False

    def __enter__(self) -> "Mobility":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_USER_CLASSES = {"passenger": "car", "private": "car", "taxi": "car", "evehicle": "car", "bus": "bus",
                 "coach": "bus", "truck": "truck", "trailer": "truck", "delivery": "truck",
                 "motorcycle": "motorcycle", "moped": "motorcycle", "bicycle": "bicycle", "rail": "train",
                 "rail_urban": "train", "tram": "train"}


def _user_type(type_id: str, sumo) -> tuple | None:
    cls = _USER_CLASSES.get(sumo.vehicletype.getVehicleClass(type_id))
    if cls is None:
        return None
    info = (type_id, "", cls, sumo.vehicletype.getLength(type_id), sumo.vehicletype.getWidth(type_id),
            sumo.vehicletype.getHeight(type_id))
    _TYPE_INFO[type_id] = info
    return info
