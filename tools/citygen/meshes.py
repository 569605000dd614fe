"""Procedural low-poly meshes for the synthetic city: road users, street furniture, buildings, roads.

A mesh is a float32 array of triangle vertices with ``VERTEX_FLOATS`` columns: position (3), normal (3),
colour (3, linear RGB in [0, 1]), object id (1, 0 = scenery) and material (1, see ``MATERIAL_*``).
Object meshes are built in the object's local frame (x forward along its length, y left, z up, origin at
the centre of its ground-truth box) and stay inside that box, so the box is exactly what a camera sees.
"""

from __future__ import annotations

import math

import numpy as np

VERTEX_FLOATS = 11
MATERIAL_PLAIN, MATERIAL_FACADE, MATERIAL_GLASS, MATERIAL_LAMP = 0.0, 1.0, 2.0, 3.0

CAR_PAINTS = ((0.92, 0.92, 0.90), (0.05, 0.05, 0.06), (0.62, 0.63, 0.65), (0.35, 0.36, 0.38), (0.62, 0.06, 0.05),
              (0.08, 0.18, 0.50), (0.10, 0.30, 0.16), (0.75, 0.68, 0.52), (0.90, 0.70, 0.05), (0.40, 0.10, 0.30),
              (0.20, 0.45, 0.70), (0.85, 0.40, 0.10))
CLOTHES = ((0.10, 0.10, 0.12), (0.20, 0.25, 0.50), (0.60, 0.10, 0.10), (0.85, 0.85, 0.80), (0.30, 0.50, 0.30),
           (0.55, 0.45, 0.30), (0.80, 0.60, 0.10), (0.45, 0.45, 0.48), (0.15, 0.30, 0.35), (0.70, 0.35, 0.55))
SKIN = ((0.95, 0.80, 0.68), (0.85, 0.65, 0.50), (0.65, 0.45, 0.32), (0.45, 0.30, 0.20), (0.30, 0.20, 0.14))
GLASS = (0.10, 0.13, 0.17)
TYRE = (0.05, 0.05, 0.05)


class Mesh:
    """Accumulates triangles; ``array()`` returns the vertex array."""

    def __init__(self, object_id: int = 0):
        self.object_id = float(object_id)
        self._parts: list[np.ndarray] = []

    def add_triangles(self, positions, normals, color, material: float = MATERIAL_PLAIN) -> None:
        positions = np.asarray(positions, dtype=np.float32).reshape(-1, 3)
        normals = np.broadcast_to(np.asarray(normals, dtype=np.float32), positions.shape)
        n = len(positions)
        part = np.empty((n, VERTEX_FLOATS), dtype=np.float32)
        part[:, 0:3], part[:, 3:6] = positions, normals
        part[:, 6:9] = np.asarray(color, dtype=np.float32).reshape(-1, 3) if np.ndim(color) == 2 else color
        part[:, 9], part[:, 10] = self.object_id, material
        self._parts.append(part)

    def add_mesh(self, other: "Mesh") -> None:
        for part in other._parts:
            copy = part.copy()
            copy[:, 9] = self.object_id
            self._parts.append(copy)

    def box(self, center, size, color, yaw_rad: float = 0.0, material: float = MATERIAL_PLAIN,
            skip_bottom: bool = False) -> None:
        """An axis-aligned (then yawed about z) box."""
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        hx, hy, hz = (float(v) / 2.0 for v in size)
        faces = [  # (normal, four corners counter-clockwise seen from outside)
            ((1, 0, 0), [(hx, -hy, -hz), (hx, hy, -hz), (hx, hy, hz), (hx, -hy, hz)]),
            ((-1, 0, 0), [(-hx, hy, -hz), (-hx, -hy, -hz), (-hx, -hy, hz), (-hx, hy, hz)]),
            ((0, 1, 0), [(hx, hy, -hz), (-hx, hy, -hz), (-hx, hy, hz), (hx, hy, hz)]),
            ((0, -1, 0), [(-hx, -hy, -hz), (hx, -hy, -hz), (hx, -hy, hz), (-hx, -hy, hz)]),
            ((0, 0, 1), [(-hx, -hy, hz), (hx, -hy, hz), (hx, hy, hz), (-hx, hy, hz)]),
            ((0, 0, -1), [(-hx, hy, -hz), (hx, hy, -hz), (hx, -hy, -hz), (-hx, -hy, -hz)]),
        ]
        if skip_bottom:
            faces = faces[:5]
        center = np.asarray(center, dtype=np.float64)
        for normal, quad in faces:
            q = np.asarray(quad) @ rot.T + center
            self.add_triangles(q[[0, 1, 2, 0, 2, 3]], rot @ np.asarray(normal, dtype=np.float64), color, material)

    def cylinder(self, center, radius: float, length: float, axis: str, color, segments: int = 12,
                 material: float = MATERIAL_PLAIN, cap_color=None, smooth: bool = False) -> None:
        """A closed cylinder along a local axis ``x``, ``y`` or ``z``; ``smooth``: per-vertex normals."""
        angles = np.linspace(0.0, 2.0 * math.pi, segments + 1)
        ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) * radius
        perm = {"x": (1, 2, 0), "y": (2, 0, 1), "z": (0, 1, 2)}[axis]

        def place(a, b, h):
            p = np.zeros((len(a), 3))
            p[:, perm[0]], p[:, perm[1]], p[:, perm[2]] = a, b, h
            return p + np.asarray(center, dtype=np.float64)

        half = length / 2.0
        lo, hi = place(ring[:, 0], ring[:, 1], -half), place(ring[:, 0], ring[:, 1], half)
        nrm = place(ring[:, 0] / radius, ring[:, 1] / radius, 0.0) - np.asarray(center, dtype=np.float64)
        tris, norms = [], []
        for i in range(segments):
            tris += [lo[i], lo[i + 1], hi[i + 1], lo[i], hi[i + 1], hi[i]]
            if smooth:
                norms += [nrm[i], nrm[i + 1], nrm[i + 1], nrm[i], nrm[i + 1], nrm[i]]
            else:
                mid = (nrm[i] + nrm[i + 1]) / 2.0
                norms += [mid] * 6
        self.add_triangles(tris, np.asarray(norms), color, material)
        axis_vec = np.zeros(3)
        axis_vec[perm[2]] = 1.0
        for cap, sign in ((hi, 1.0), (lo, -1.0)):
            centre = cap[:-1].mean(axis=0)
            caps = []
            for i in range(segments):
                caps += [centre, cap[i], cap[i + 1]] if sign > 0 else [centre, cap[i + 1], cap[i]]
            self.add_triangles(caps, axis_vec * sign, cap_color if cap_color is not None else color, material)

    def sphere(self, center, radius: float, color, rings: int = 6, segments: int = 10) -> None:
        center = np.asarray(center, dtype=np.float64)
        th = np.linspace(0.0, math.pi, rings + 1)
        ph = np.linspace(0.0, 2.0 * math.pi, segments + 1)
        pts = np.stack([np.outer(np.sin(th), np.cos(ph)), np.outer(np.sin(th), np.sin(ph)),
                        np.outer(np.cos(th), np.ones_like(ph))], axis=-1)
        tris = []
        for i in range(rings):
            for j in range(segments):
                a, b, c, d = pts[i, j], pts[i + 1, j], pts[i + 1, j + 1], pts[i, j + 1]
                tris += [a, b, c, a, c, d]
        unit = np.asarray(tris)
        self.add_triangles(unit * radius + center, unit, color)

    def flat_polygon(self, points_xy, z: float, color, material: float = MATERIAL_PLAIN) -> None:
        """A horizontal polygon facing up (fan triangulation: for convex or star-shaped outlines)."""
        pts = np.asarray(points_xy, dtype=np.float64)[:, :2]
        if len(pts) < 3:
            return
        area2 = np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
        if area2 < 0:
            pts = pts[::-1]
        centre = pts.mean(axis=0)
        tris = []
        for i in range(len(pts)):
            a, b = pts[i], pts[(i + 1) % len(pts)]
            tris += [(*centre, z), (*a, z), (*b, z)]
        self.add_triangles(tris, (0.0, 0.0, 1.0), color, material)

    def strip(self, polyline_xy, width: float, z: float, color, offset: float = 0.0,
              material: float = MATERIAL_PLAIN) -> None:
        """A horizontal band of ``width`` along a polyline, shifted ``offset`` to its left."""
        pts = np.asarray(polyline_xy, dtype=np.float64)[:, :2]
        if len(pts) < 2:
            return
        tris = []
        for a, b in zip(pts[:-1], pts[1:]):
            d = b - a
            n = np.linalg.norm(d)
            if n < 1e-6:
                continue
            left = np.array([-d[1], d[0]]) / n
            lo, hi = left * (offset - width / 2.0), left * (offset + width / 2.0)
            p = [a + lo, b + lo, b + hi, a + hi]
            tris += [(*p[0], z), (*p[1], z), (*p[2], z), (*p[0], z), (*p[2], z), (*p[3], z)]
        if tris:
            self.add_triangles(tris, (0.0, 0.0, 1.0), color, material)

    def array(self) -> np.ndarray:
        if not self._parts:
            return np.zeros((0, VERTEX_FLOATS), dtype=np.float32)
        return np.concatenate(self._parts)


def _jitter(rng: np.random.Generator, color, amount: float = 0.06):
    return tuple(float(np.clip(c + rng.normal(0.0, amount), 0.0, 1.0)) for c in color)


def _pick(rng: np.random.Generator, palette):
    return palette[int(rng.integers(len(palette)))]


def _wheels(mesh: Mesh, xs, half_track: float, radius: float, width: float, ground_z: float) -> None:
    for x in xs:
        for side in (-1.0, 1.0):
            mesh.cylinder((x, side * half_track, ground_z + radius), radius, width, "y", TYRE, segments=10,
                          cap_color=(0.45, 0.45, 0.47))


def person_mesh(mesh: Mesh, size, rng: np.random.Generator, base_z: float | None = None) -> None:
    """Head, torso, arms and legs inside a (length, width, height) box; ``base_z`` = feet level."""
    length, width, height = size
    z0 = -height / 2.0 if base_z is None else base_z
    skin, shirt, trousers = _pick(rng, SKIN), _jitter(rng, _pick(rng, CLOTHES)), _jitter(rng, _pick(rng, CLOTHES))
    leg_h, torso_h, head_r = 0.47 * height, 0.32 * height, 0.065 * height
    stride = float(rng.uniform(-0.08, 0.08)) * length
    for side, dx in ((-1.0, stride), (1.0, -stride)):
        mesh.box((dx, side * width * 0.14, z0 + leg_h / 2.0), (length * 0.45, width * 0.22, leg_h), trousers)
    mesh.box((0.0, 0.0, z0 + leg_h + torso_h / 2.0), (length * 0.7, width * 0.62, torso_h), shirt)
    for side in (-1.0, 1.0):
        mesh.box((0.0, side * width * 0.41, z0 + leg_h + torso_h * 0.45), (length * 0.4, width * 0.16,
                                                                           torso_h * 0.95), shirt)
    neck_top = z0 + leg_h + torso_h + 0.025 * height
    mesh.box((0.0, 0.0, neck_top - 0.0125 * height), (length * 0.25, width * 0.18, 0.025 * height), skin)
    mesh.sphere((0.0, 0.0, min(neck_top + head_r, z0 + height - head_r)), head_r, skin)
    if rng.random() < 0.3:  # a hat or dark hair
        hair = (0.08, 0.06, 0.05) if rng.random() < 0.6 else _pick(rng, CLOTHES)
        mesh.box((0.0, 0.0, z0 + height - head_r * 0.5), (head_r * 1.8, head_r * 1.8, head_r), hair)


def car_mesh(mesh: Mesh, size, rng: np.random.Generator, tall_cabin: bool = False) -> None:
    length, width, height = size
    paint = _jitter(rng, _pick(rng, CAR_PAINTS), 0.04)
    z0 = -height / 2.0
    r = min(0.23 * height, 0.36)
    body_lo, body_hi = z0 + 0.55 * r, z0 + 0.60 * height
    mesh.box((0.0, 0.0, (body_lo + body_hi) / 2.0), (length, width * 0.96, body_hi - body_lo), paint)
    cab_len = length * (0.62 if tall_cabin else float(rng.uniform(0.45, 0.55)))
    cab_x = -length * (0.02 if tall_cabin else 0.06)
    roof_t = 0.05 * height
    mesh.box((cab_x, 0.0, (body_hi + height / 2.0 - roof_t) / 2.0), (cab_len, width * 0.86,
                                                                     height / 2.0 - roof_t - body_hi), GLASS,
             material=MATERIAL_GLASS)
    mesh.box((cab_x, 0.0, height / 2.0 - roof_t / 2.0), (cab_len * 0.96, width * 0.84, roof_t), paint)
    for side in (-1.0, 1.0):  # pillars between the windows
        mesh.box((cab_x, side * width * 0.432, (body_hi + height / 2.0) / 2.0),
                 (0.08, 0.01, height / 2.0 - body_hi), paint)
    lamp_z = body_hi - 0.12 * height
    for side in (-1.0, 1.0):
        mesh.box((length / 2.0 - 0.02, side * width * 0.33, lamp_z), (0.04, width * 0.18, 0.08), (1.0, 0.95, 0.8),
                 material=MATERIAL_LAMP)
        mesh.box((-length / 2.0 + 0.02, side * width * 0.36, lamp_z), (0.04, width * 0.14, 0.08), (0.8, 0.05, 0.03),
                 material=MATERIAL_LAMP)
    mesh.box((length / 2.0 - 0.05, 0.0, body_lo + 0.06), (0.1, width * 0.97, 0.14), (0.12, 0.12, 0.13))
    mesh.box((-length / 2.0 + 0.05, 0.0, body_lo + 0.06), (0.1, width * 0.97, 0.14), (0.12, 0.12, 0.13))
    _wheels(mesh, (length * 0.32, -length * 0.32), width / 2.0 - 0.12, r, 0.22, z0)


def bus_mesh(mesh: Mesh, size, rng: np.random.Generator) -> None:
    length, width, height = size
    paint = _jitter(rng, _pick(rng, ((0.85, 0.1, 0.1), (0.95, 0.75, 0.1), (0.9, 0.9, 0.9), (0.1, 0.35, 0.7),
                                     (0.2, 0.55, 0.25))), 0.04)
    z0, r = -height / 2.0, 0.5
    bottom, band_lo, band_hi = z0 + 0.35, z0 + 0.45 * height, z0 + 0.85 * height
    mesh.box((0.0, 0.0, (bottom + band_lo) / 2.0), (length, width, band_lo - bottom), paint)
    mesh.box((0.0, 0.0, (band_lo + band_hi) / 2.0), (length * 0.995, width * 0.995, band_hi - band_lo), GLASS,
             material=MATERIAL_GLASS)
    mesh.box((0.0, 0.0, (band_hi + height / 2.0) / 2.0), (length, width, height / 2.0 - band_hi), paint)
    for k in range(1, 6):  # window pillars
        mesh.box((-length / 2.0 + k * length / 6.0, 0.0, (band_lo + band_hi) / 2.0), (0.12, width, band_hi - band_lo),
                 paint)
    for side in (-1.0, 1.0):
        mesh.box((length / 2.0 - 0.02, side * width * 0.38, bottom + 0.25), (0.04, 0.3, 0.15), (1.0, 0.95, 0.8),
                 material=MATERIAL_LAMP)
    _wheels(mesh, (length * 0.33, -length * 0.28), width / 2.0 - 0.15, r, 0.3, z0)


def truck_mesh(mesh: Mesh, size, rng: np.random.Generator) -> None:
    length, width, height = size
    cab_paint = _jitter(rng, _pick(rng, CAR_PAINTS), 0.04)
    cargo = _jitter(rng, _pick(rng, ((0.9, 0.9, 0.88), (0.7, 0.7, 0.72), (0.2, 0.3, 0.6), (0.6, 0.15, 0.1),
                                     (0.85, 0.55, 0.15))), 0.04)
    z0, r = -height / 2.0, 0.5
    cab_len = min(2.2, length * 0.3)
    cab_h = height * 0.78
    mesh.box((length / 2.0 - cab_len / 2.0, 0.0, z0 + 0.6 + (cab_h - 0.6) / 2.0), (cab_len, width * 0.97,
                                                                                 cab_h - 0.6), cab_paint)
    mesh.box((length / 2.0 - 0.03, 0.0, z0 + cab_h * 0.72), (0.06, width * 0.85, cab_h * 0.3), GLASS,
             material=MATERIAL_GLASS)
    cargo_len = length - cab_len - 0.25
    mesh.box((-length / 2.0 + cargo_len / 2.0, 0.0, z0 + 1.0 + (height - 1.0) / 2.0), (cargo_len, width,
                                                                                      height - 1.0), cargo)
    mesh.box((0.0, 0.0, z0 + 0.8), (length * 0.98, width * 0.6, 0.3), (0.12, 0.12, 0.12))
    _wheels(mesh, (length / 2.0 - cab_len * 0.55, -length * 0.22, -length * 0.36), width / 2.0 - 0.2, r, 0.35, z0)


def two_wheeler_mesh(mesh: Mesh, size, rng: np.random.Generator, motor: bool) -> None:
    length, width, height = size
    z0 = -height / 2.0
    r = 0.3 if motor else 0.33
    wheel_x = length / 2.0 - r
    for x in (wheel_x, -wheel_x):
        mesh.cylinder((x, 0.0, z0 + r), r, 0.12 if motor else 0.05, "y", TYRE, segments=12,
                      cap_color=(0.5, 0.5, 0.5) if motor else TYRE)
    paint = _jitter(rng, _pick(rng, CAR_PAINTS), 0.05)
    if motor:
        mesh.box((0.0, 0.0, z0 + r + 0.2), (length * 0.55, width * 0.45, 0.35), paint)
        mesh.box((-0.15, 0.0, z0 + r + 0.42), (0.6, width * 0.35, 0.1), (0.08, 0.08, 0.08))
    else:
        for a, b in (((wheel_x, z0 + r), (0.0, z0 + r + 0.45)), ((-wheel_x, z0 + r), (0.0, z0 + r + 0.45)),
                     ((-0.1, z0 + r), (-0.1, z0 + r + 0.5))):
            mid = ((a[0] + b[0]) / 2.0, 0.0, (a[1] + b[1]) / 2.0)
            mesh.box(mid, (abs(a[0] - b[0]) + 0.04, 0.04, abs(a[1] - b[1]) + 0.04), paint)
    rider_base = z0 + r + (0.35 if motor else 0.5)
    rider = Mesh()
    person_mesh(rider, (length * 0.3, width * 0.95, height - (rider_base - z0) + 0.45), rng, base_z=rider_base - 0.45)
    mesh.add_mesh(rider)


def traffic_light_mesh(mesh: Mesh, size, rng: np.random.Generator) -> None:
    length, width, height = size
    housing = (0.12, 0.12, 0.12) if rng.random() < 0.7 else (0.75, 0.6, 0.1)
    mesh.box((-0.04, 0.0, 0.0), (length - 0.08, width, height), housing)
    lit = int(rng.integers(3))
    for k, color in enumerate(((1.0, 0.1, 0.05), (1.0, 0.7, 0.05), (0.1, 1.0, 0.3))):
        bright = color if k == lit else tuple(c * 0.25 for c in color)
        mesh.cylinder((length / 2.0 - 0.04, 0.0, height / 3.0 * (1 - k)), width * 0.32, 0.08, "x", bright,
                      segments=12, material=MATERIAL_LAMP if k == lit else MATERIAL_PLAIN)


def stop_sign_mesh(mesh: Mesh, size, rng: np.random.Generator) -> None:
    thickness, width, height = size
    angles = np.deg2rad(22.5 + 45.0 * np.arange(8))
    for radius, color, x in ((width / 2.0, (0.95, 0.95, 0.95), 0.0), (width / 2.0 * 0.9, (0.75, 0.03, 0.03),
                                                                      thickness / 2.0 + 0.001)):
        octagon = np.stack([np.cos(angles) * radius, np.sin(angles) * radius], axis=1)
        tris = []
        for i in range(8):
            a, b = octagon[i], octagon[(i + 1) % 8]
            tris += [(x, 0.0, 0.0), (x, a[0], a[1]), (x, b[0], b[1])]
        if x == 0.0:  # the plate: bare metal at the back and edge, the white rim in front
            mesh.box((0.0, 0.0, 0.0), (thickness, width * 0.83, height * 0.83), (0.62, 0.63, 0.65))
        mesh.add_triangles([(p[0] + thickness / 2.0 * (x == 0.0), p[1], p[2]) for p in tris], (1.0, 0.0, 0.0), color)
    for k in range(4):  # the letters, as white bars
        mesh.box((thickness / 2.0 + 0.003, (k - 1.5) * width * 0.17, 0.0), (0.004, width * 0.11, height * 0.22),
                 (0.97, 0.97, 0.97))


def fire_hydrant_mesh(mesh: Mesh, size, rng: np.random.Generator) -> None:
    length, width, height = size
    paint = _pick(rng, ((0.8, 0.08, 0.05), (0.9, 0.75, 0.1), (0.15, 0.45, 0.2), (0.85, 0.85, 0.85)))
    z0 = -height / 2.0
    mesh.cylinder((0.0, 0.0, z0 + 0.03), width * 0.45, 0.06, "z", (0.3, 0.3, 0.3))
    body_h = height * 0.72
    mesh.cylinder((0.0, 0.0, z0 + 0.06 + body_h / 2.0), width * 0.3, body_h, "z", paint)
    mesh.sphere((0.0, 0.0, z0 + 0.06 + body_h), width * 0.3, paint)
    mesh.cylinder((0.0, 0.0, height / 2.0 - 0.04), width * 0.1, 0.08, "z", paint)
    mesh.cylinder((0.0, 0.0, z0 + body_h * 0.65), width * 0.12, width * 0.98, "y", paint)
    mesh.cylinder((length * 0.3, 0.0, z0 + body_h * 0.6), width * 0.14, length * 0.38, "x", paint)


def object_mesh(cls: str, type_id: str, size, object_id: int, rng: np.random.Generator) -> np.ndarray:
    """The mesh of one object of a class, with random colours and proportions from ``rng``."""
    mesh = Mesh(object_id)
    if cls == "car":
        car_mesh(mesh, size, rng, tall_cabin=type_id == "car_suv")
    elif cls == "bus":
        bus_mesh(mesh, size, rng)
    elif cls in ("truck", "train"):
        truck_mesh(mesh, size, rng)
    elif cls == "motorcycle":
        two_wheeler_mesh(mesh, size, rng, motor=True)
    elif cls == "bicycle":
        two_wheeler_mesh(mesh, size, rng, motor=False)
    elif cls == "person":
        person_mesh(mesh, size, rng)
    elif cls == "traffic light":
        traffic_light_mesh(mesh, size, rng)
    elif cls == "stop sign":
        stop_sign_mesh(mesh, size, rng)
    elif cls == "fire hydrant":
        fire_hydrant_mesh(mesh, size, rng)
    else:
        raise ValueError(f"no mesh for class {cls!r}")
    return mesh.array()
