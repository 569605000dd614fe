"""The static city around a SUMO network: ground, roads with markings, sidewalks, buildings, poles, and the
static road furniture that is ground truth (traffic lights, stop signs, fire hydrants)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tools.citygen.meshes import MATERIAL_FACADE, MATERIAL_PLAIN, Mesh
from tools.citygen.street_meshes import MATERIAL_ASPHALT, MATERIAL_CONCRETE, MATERIAL_GRASS, MATERIAL_MARKING

ASPHALT = (0.22, 0.22, 0.23)
CONCRETE = (0.58, 0.57, 0.55)
MARKING_WHITE = (0.92, 0.92, 0.9)
MARKING_YELLOW = (0.9, 0.72, 0.1)
POLE = (0.35, 0.36, 0.37)
FACADES = ((0.75, 0.68, 0.58), (0.62, 0.35, 0.28), (0.82, 0.82, 0.80), (0.55, 0.55, 0.58), (0.70, 0.60, 0.45),
           (0.40, 0.42, 0.45), (0.85, 0.78, 0.62), (0.50, 0.30, 0.22))


@dataclass(frozen=True)
class StaticObject:
    """Road furniture that is ground truth: its box never moves."""

    id: int
    cls: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float


@dataclass
class City:
    scenery: np.ndarray  # vertex array, object id 0
    static_objects: list[StaticObject]
    bounds_m: tuple[float, float, float, float]  # x0, y0, x1, y1 of the network


def _lane_side_point(shape, at_end: bool, lateral_m: float):
    """A point ``lateral_m`` to the right of a lane's end (or start) and the lane's heading there."""
    pts = np.asarray(shape, dtype=np.float64)[:, :2]
    a, b = (pts[-2], pts[-1]) if at_end else (pts[0], pts[1])
    d = (b - a) / max(np.linalg.norm(b - a), 1e-6)
    right = np.array([d[1], -d[0]])
    base = b if at_end else a
    return base + right * lateral_m, math.atan2(d[1], d[0])


def _resample(shape, step_m: float):
    """Points every ``step_m`` along a polyline with their headings."""
    pts = np.asarray(shape, dtype=np.float64)[:, :2]
    out = []
    carry = 0.0
    for a, b in zip(pts[:-1], pts[1:]):
        seg = np.linalg.norm(b - a)
        if seg < 1e-6:
            continue
        d = (b - a) / seg
        s = carry
        while s < seg:
            out.append((a + d * s, math.atan2(d[1], d[0])))
            s += step_m
        carry = s - seg
    return out


def build_city(net_path: Path, rng: np.random.Generator, first_object_id: int = 1,
               urban: bool = True, style: str = "flat") -> City:
    """The city; ``style`` "street" gives the surfaces the street shader's materials (asphalt, paving,
    grass, worn paint) and round poles, and draws the same geometry from the same random numbers."""
    import sumolib

    street = style == "street"
    m_asphalt, m_concrete, m_grass, m_marking = ((MATERIAL_ASPHALT, MATERIAL_CONCRETE, MATERIAL_GRASS,
                                                  MATERIAL_MARKING) if street else (MATERIAL_PLAIN,) * 4)

    net = sumolib.net.readNet(str(net_path), withInternal=True, withPedestrianConnections=True)
    (x0, y0), (x1, y1) = net.getBBoxXY()
    mesh = Mesh(0)
    asphalt = tuple(float(c) for c in np.clip(np.asarray(ASPHALT) + rng.normal(0, 0.02), 0, 1))
    ground = tuple(float(c) for c in np.clip(np.asarray((0.33, 0.38, 0.24)) + rng.normal(0, 0.04, 3), 0, 1))
    margin = 600.0
    mesh.flat_polygon([(x0 - margin, y0 - margin), (x1 + margin, y0 - margin), (x1 + margin, y1 + margin),
                       (x0 - margin, y1 + margin)], -0.02, ground, m_grass)

    # Road and sidewalk occupancy on a 1 m grid, so buildings and furniture keep off the roads.
    grid_origin = np.array([x0 - 100.0, y0 - 100.0])
    grid_size = (int(y1 - y0 + 201), int(x1 - x0 + 201))
    occupied = np.zeros(grid_size, np.uint8)

    def mark(shape, width):
        pts = np.rint(np.asarray(shape)[:, :2] - grid_origin).astype(np.int32)
        cv2.polylines(occupied, [pts], False, 1, thickness=max(1, int(math.ceil(width))) + 2)

    for node in net.getNodes():
        shape = node.getShape()
        if len(shape) >= 3:
            mesh.flat_polygon(shape, -0.004, asphalt, m_asphalt)
            cv2.fillPoly(occupied, [np.rint(np.asarray(shape)[:, :2] - grid_origin).astype(np.int32)], 1)

    sidewalk_lanes = []
    road_edges = []
    for edge in net.getEdges(withInternal=True):
        function = edge.getFunction()
        for lane in edge.getLanes():
            shape = lane.getShape()
            width = lane.getWidth()
            if function == "walkingarea":
                mesh.flat_polygon(shape, 0.006, CONCRETE, m_concrete)
                continue
            if function == "crossing":
                mesh.strip(shape, width, -0.002, asphalt, material=m_asphalt)
                for point, heading in _resample(shape, 1.0)[1:-1]:
                    d = np.array([math.cos(heading), math.sin(heading)])
                    mesh.strip([point - d * 0.25, point + d * 0.25], width * 0.9, 0.004, MARKING_WHITE,
                               material=m_marking)
                continue
            is_walk = lane.allows("pedestrian") and not lane.allows("passenger")
            mesh.strip(shape, width, 0.006 if is_walk else 0.0, CONCRETE if is_walk else asphalt,
                       material=m_concrete if is_walk else m_asphalt)
            mark(shape, width)
            if is_walk and function != "internal":
                sidewalk_lanes.append(lane)
        if function == "" and edge.allows("passenger"):
            road_edges.append(edge)

    # Markings: dashed lines between lanes of one direction, a centre line, stop lines.
    for edge in road_edges:
        lanes = [ln for ln in edge.getLanes() if ln.allows("passenger")]
        for ln in lanes[:-1]:
            for point, heading in _resample(ln.getShape(), 9.0):
                d = np.array([math.cos(heading), math.sin(heading)])
                mesh.strip([point, point + d * 3.0], 0.15, 0.005, MARKING_WHITE, offset=ln.getWidth() / 2.0,
                           material=m_marking)
        leftmost = lanes[-1]
        mesh.strip(leftmost.getShape(), 0.15, 0.005, MARKING_YELLOW if urban else MARKING_WHITE,
                   offset=leftmost.getWidth() / 2.0 - 0.1, material=m_marking)
        if edge.getToNode().getType() in ("traffic_light", "allway_stop", "priority_stop"):
            for ln in lanes:
                end, heading = _lane_side_point(ln.getShape(), True, 0.0)
                d = np.array([math.cos(heading), math.sin(heading)])
                mesh.strip([end - d * 0.9, end - d * 0.4], ln.getWidth() * 0.95, 0.005, MARKING_WHITE,
                           material=m_marking)

    statics: list[StaticObject] = []
    next_id = [first_object_id]

    def add_static(cls, center, size, yaw):
        statics.append(StaticObject(next_id[0], cls, tuple(float(v) for v in center), size, float(yaw)))
        next_id[0] += 1

    def pole(xy, top_z):
        mesh.cylinder((xy[0], xy[1], top_z / 2.0), 0.06, top_z, "z", POLE, segments=12 if street else 8,
                      smooth=street)

    # Signals and stop signs at each approach, on the right-hand sidewalk, facing oncoming traffic.
    for edge in road_edges:
        kind = edge.getToNode().getType()
        if kind not in ("traffic_light", "allway_stop", "priority_stop"):
            continue
        rightmost = next(ln for ln in edge.getLanes() if ln.allows("passenger"))
        road_half = sum(ln.getWidth() for ln in edge.getLanes() if ln.allows("passenger")) - rightmost.getWidth() / 2
        lateral = rightmost.getWidth() / 2.0 + 1.6
        (px, py), heading = _lane_side_point(rightmost.getShape(), True, lateral)
        facing = heading + math.pi
        if kind == "traffic_light":
            head_z = float(rng.uniform(3.2, 4.2))
            pole((px, py), head_z + 0.5)
            # The head hangs from an arm over the road edge.
            arm_len = min(road_half, 2.5)
            dx, dy = -math.sin(heading), math.cos(heading)  # towards the road
            hx, hy = px + dx * arm_len, py + dy * arm_len
            mesh.box(((px + hx) / 2.0, (py + hy) / 2.0, head_z + 0.55), (0.08, arm_len, 0.08), POLE,
                     yaw_rad=heading)
            add_static("traffic light", (hx, hy, head_z), (0.35, 0.35, 1.0), facing)
        else:
            sign_z = float(rng.uniform(2.0, 2.3))
            pole((px, py), sign_z)
            front = (px + math.cos(facing) * 0.07, py + math.sin(facing) * 0.07)  # the plate is before its pole
            add_static("stop sign", (front[0], front[1], sign_z), (0.08, 0.76, 0.76), facing)

    # Fire hydrants and side-street stop signs along sidewalks, on the kerb side.
    for lane in sidewalk_lanes:
        edge = lane.getEdge()
        road_lanes = [ln for ln in edge.getLanes() if ln.allows("passenger")]
        for point, heading in _resample(lane.getShape(), float(rng.uniform(45.0, 80.0)))[1:]:
            if rng.random() < 0.5:
                continue
            left = np.array([-math.sin(heading), math.cos(heading)])
            spot = point + left * (lane.getWidth() / 2.0 - 0.45)  # next to the kerb
            if urban and road_lanes and rng.random() < 0.25:
                sign_z = float(rng.uniform(2.0, 2.3))
                pole(spot, sign_z)
                facing = heading + math.pi
                add_static("stop sign", (spot[0] + math.cos(facing) * 0.07, spot[1] + math.sin(facing) * 0.07,
                                         sign_z), (0.08, 0.76, 0.76), facing)
            else:
                add_static("fire hydrant", (spot[0], spot[1], 0.375), (0.4, 0.4, 0.75), heading)

    # Buildings beside the roads, wherever the footprint keeps off roads and sidewalks.
    dilated = cv2.dilate(occupied, np.ones((5, 5), np.uint8))
    built = np.zeros_like(occupied)
    setback = (2.0, 6.0) if urban else (12.0, 30.0)
    for edge in road_edges:
        half_road = sum(ln.getWidth() for ln in edge.getLanes()) + 1.0
        for point, heading in _resample(edge.getLanes()[0].getShape(), float(rng.uniform(14.0, 22.0))):
            if not urban and rng.random() < 0.6:
                continue
            length, depth = float(rng.uniform(10.0, 24.0)), float(rng.uniform(10.0, 20.0))
            height = float(rng.uniform(6.0, 38.0 if urban else 14.0))
            right = np.array([math.sin(heading), -math.cos(heading)])
            centre = point + right * (half_road / 2.0 + float(rng.uniform(*setback)) + depth / 2.0)
            corners = cv2.boxPoints(((centre[0] - grid_origin[0], centre[1] - grid_origin[1]), (length, depth),
                                     math.degrees(heading)))
            footprint = np.zeros_like(occupied)
            cv2.fillPoly(footprint, [np.rint(corners).astype(np.int32)], 1)
            if not footprint.any() or (footprint & (dilated | built)).any():
                continue
            built |= cv2.dilate(footprint, np.ones((3, 3), np.uint8))
            facade = tuple(float(c) for c in np.clip(np.asarray(FACADES[int(rng.integers(len(FACADES)))])
                                                     + rng.normal(0, 0.04, 3), 0, 1))
            mesh.box((centre[0], centre[1], height / 2.0), (length, depth, height), facade, yaw_rad=heading,
                     material=MATERIAL_FACADE, skip_bottom=True)
            mesh.box((centre[0], centre[1], height + 0.3), (length * 0.9, depth * 0.9, 0.6),
                     tuple(c * 0.6 for c in facade), yaw_rad=heading)
    return City(mesh.array(), statics, (x0, y0, x1, y1))
