"""Road users for the "street" render style: smooth lofted car and bus bodies with windows, lights and round
wheels, and people with a human silhouette (head, hair, torso, arms, legs and shoes in a walking pose).

Same conventions as ``tools.citygen.meshes`` (local frame x forward, y left, z up, origin at the centre of the
ground-truth box; every vertex inside the box). The normals are per vertex (smooth shading). Car bodies carry
a fractional material ``MATERIAL_BODY_LO..HI``: the street shader draws glass where it is above the middle,
so window edges are where the interpolated value crosses it, not where the triangles happen to end.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from tools.citygen import meshes
from tools.citygen.meshes import CAR_PAINTS, CLOTHES, SKIN, TYRE, Mesh, _jitter, _pick

# Materials the street shader knows beyond meshes.MATERIAL_* (the flat shader never sees them).
MATERIAL_ASPHALT, MATERIAL_CONCRETE, MATERIAL_GRASS, MATERIAL_MARKING = 4.0, 7.0, 8.0, 9.0
MATERIAL_CLOTH, MATERIAL_SKIN, MATERIAL_RUBBER = 10.0, 11.0, 12.0
MATERIAL_BODY = 5.5  # 5.1 .. 5.9: paint below 5.5, glass above
# People's clothes as streets show them: tops of any colour, mostly dark or blue trousers, dark shoes.
TOPS = CLOTHES + ((0.9, 0.9, 0.88), (0.75, 0.15, 0.12), (0.2, 0.35, 0.65), (0.95, 0.75, 0.2), (0.35, 0.2, 0.45),
                  (0.12, 0.12, 0.13), (0.55, 0.7, 0.85), (0.9, 0.55, 0.6))
BOTTOMS = ((0.12, 0.17, 0.3), (0.18, 0.25, 0.42), (0.08, 0.08, 0.09), (0.25, 0.25, 0.27), (0.55, 0.48, 0.35),
           (0.3, 0.22, 0.15), (0.15, 0.2, 0.35), (0.1, 0.1, 0.12))
SHOES = ((0.06, 0.05, 0.05), (0.9, 0.9, 0.9), (0.3, 0.18, 0.1), (0.15, 0.15, 0.18))
HAIR = ((0.06, 0.045, 0.035), (0.15, 0.09, 0.05), (0.35, 0.22, 0.10), (0.55, 0.45, 0.30), (0.5, 0.5, 0.5))


def _grid_normals(p: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Per-vertex normals of a surface sampled on a grid (rows: stations, columns: around, closed), pointing
    away from each row's ``centre``."""
    di = np.gradient(p, axis=0)
    dj = (np.roll(p, -1, axis=1) - np.roll(p, 1, axis=1)) / 2.0
    n = np.cross(di, dj)
    outward = p - centre[:, None, :]
    n *= np.where(np.sum(n * outward, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    fallback = outward / np.maximum(np.linalg.norm(outward, axis=-1, keepdims=True), 1e-9)
    return np.where(length > 1e-12, n / np.maximum(length, 1e-12), fallback)


def _grid_surface(mesh: Mesh, p: np.ndarray, normals: np.ndarray, color, material) -> None:
    """Triangles of a grid surface; ``color`` and ``material`` are one value or one per grid vertex."""
    ni, nj = p.shape[:2]
    i, j = np.meshgrid(np.arange(ni - 1), np.arange(nj), indexing="ij")
    i, j = i.ravel(), j.ravel()
    j1 = (j + 1) % nj
    corners = [(i, j), (i + 1, j), (i + 1, j1), (i, j), (i + 1, j1), (i, j1)]
    idx = np.stack([a * nj + b for a, b in corners], axis=1).ravel()
    # Wind every triangle counter-clockwise seen from where its normals point (back faces are culled).
    tri = idx.reshape(-1, 3)
    pos3, nrm3 = p.reshape(-1, 3)[tri], normals.reshape(-1, 3)[tri]
    geo = np.cross(pos3[:, 1] - pos3[:, 0], pos3[:, 2] - pos3[:, 0])
    flip = np.sum(geo * nrm3.sum(axis=1), axis=1) < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    idx = tri.ravel()
    pos = p.reshape(-1, 3)[idx]
    nrm = normals.reshape(-1, 3)[idx]
    start = len(mesh._parts)
    col = np.asarray(color, dtype=np.float64)
    col = col.reshape(-1, 3)[idx] if col.ndim == 3 else col
    mesh.add_triangles(pos, nrm, col)
    mat = np.asarray(material, dtype=np.float32)
    mesh._parts[start][:, 10] = mat.reshape(-1)[idx] if mat.ndim == 2 else mat
    mesh._parts[start][:, 3:6] = nrm  # add_triangles broadcasts one normal; these are per vertex


def _facing(triangles, normal) -> np.ndarray:
    """Triangles rewound where needed to be counter-clockwise seen from the side ``normal`` points to."""
    t = np.asarray(triangles, np.float64).reshape(-1, 3, 3).copy()
    geo = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    flip = geo @ np.asarray(normal, np.float64) < 0
    t[flip] = t[flip][:, [0, 2, 1]]
    return t.reshape(-1, 3)


def tube(mesh: Mesh, a, b, r_a: float, r_b: float, color, material: float = meshes.MATERIAL_PLAIN,
         segments: int = 8, caps: bool = True) -> None:
    """A tapered, smooth round limb from ``a`` to ``b`` with ball ends."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    axis = b - a
    length = np.linalg.norm(axis)
    if length < 1e-6:
        return
    axis /= length
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    ang = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v
    t = np.linspace(0.0, 1.0, 3)
    radii = r_a + (r_b - r_a) * t
    centres = a + np.outer(t, axis) * length
    p = centres[:, None, :] + radii[:, None, None] * ring[None]
    slope = (r_a - r_b) / length
    n = ring[None] + slope * axis
    n = np.broadcast_to(n / np.linalg.norm(n, axis=-1, keepdims=True), p.shape)
    _grid_surface(mesh, p, n, color, material)
    if caps:
        ball(mesh, a, (r_a, r_a, r_a), color, material, rings=3, segments=segments)
        ball(mesh, b, (r_b, r_b, r_b), color, material, rings=3, segments=segments)


def ball(mesh: Mesh, centre, radii, color, material: float = meshes.MATERIAL_PLAIN, rings: int = 6,
         segments: int = 12) -> None:
    """An ellipsoid with smooth normals."""
    th = np.linspace(0.0, math.pi, rings + 1)[:, None]
    ph = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)[None, :]
    unit = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th) * np.ones_like(ph)], axis=-1)
    r = np.asarray(radii, np.float64)
    p = unit * r + np.asarray(centre, np.float64)
    n = unit / r
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    _grid_surface(mesh, p, n, color, material)


def wheel(mesh: Mesh, centre, radius: float, width: float, segments: int = 14) -> None:
    """A tyre with a rounded tread, a dark sidewall and a bright rim, axle along y."""
    cx, cy, cz = centre
    ang = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    # The tyre's cross-section, from the inner rim round the tread to the outer rim (radius, y offset).
    prof = np.array([[0.62, -0.5], [0.9, -0.5], [1.0, -0.3], [1.0, 0.3], [0.9, 0.5], [0.62, 0.5]])
    r = prof[:, 0] * radius
    y = prof[:, 1] * width
    p = np.stack([cx + r[:, None] * np.cos(ang)[None], cy + y[:, None] * np.ones_like(ang)[None],
                  cz + r[:, None] * np.sin(ang)[None]], axis=-1)
    # Normals of a torus-like profile: radial on the tread, axial on the walls.
    dr = np.gradient(r)
    dy = np.gradient(y)
    radial = np.stack([np.cos(ang), np.zeros_like(ang), np.sin(ang)], axis=-1)
    n = (dy[:, None, None] * radial[None] - dr[:, None, None] * np.array([0.0, 1.0, 0.0]))
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    _grid_surface(mesh, p, n, TYRE, MATERIAL_RUBBER)
    for side in (-1.0, 1.0):  # the rims: a slightly recessed bright disc with a dark hub
        yy = cy + side * width * 0.42
        disc = []
        for k in range(segments):
            a0, a1 = ang[k], ang[(k + 1) % segments]
            p0 = (cx + 0.62 * radius * math.cos(a0), yy, cz + 0.62 * radius * math.sin(a0))
            p1 = (cx + 0.62 * radius * math.cos(a1), yy, cz + 0.62 * radius * math.sin(a1))
            disc += [(cx, yy, cz), p1, p0] if side > 0 else [(cx, yy, cz), p0, p1]
        mesh.add_triangles(_facing(disc, (0.0, side, 0.0)), (0.0, side, 0.0), (0.62, 0.63, 0.65),
                           meshes.MATERIAL_GLASS)
        spokes = []
        for k in range(5):
            a0 = 2.0 * math.pi * k / 5.0
            a1 = a0 + 0.35
            p0 = (cx + 0.58 * radius * math.cos(a0), yy + side * 0.002, cz + 0.58 * radius * math.sin(a0))
            p1 = (cx + 0.58 * radius * math.cos(a1), yy + side * 0.002, cz + 0.58 * radius * math.sin(a1))
            p2 = (cx + 0.2 * radius * math.cos(a1 + 0.4), yy + side * 0.002, cz + 0.2 * radius * math.sin(a1 + 0.4))
            spokes += [p0, p2, p1] if side > 0 else [p0, p1, p2]
        mesh.add_triangles(_facing(spokes, (0.0, side, 0.0)), (0.0, side, 0.0), (0.12, 0.12, 0.13))


def _lofted_body(mesh: Mesh, length: float, half_width: float, stations, bottom, top, glass_fn,
                 paint, body_exp: float = 4.0, taper: float = 0.2, belt: float = 0.0, roof: float = 1.0,
                 n_around: int = 20, n_along: int = 22) -> None:
    """A rounded body along x: at each station a superellipse cross-section from ``bottom(x)`` to
    ``top(x)``, narrowing by ``taper`` above ``belt``; the ends round off. ``glass_fn(x, y, z)`` is a signed
    glassiness (> 0: window) per vertex."""
    t = np.linspace(-math.pi / 2.0, math.pi / 2.0, n_along)
    s = np.sin(t)  # dense near the ends, where the body rounds off
    x = s * length / 2.0
    end = (1.0 - np.abs(s) ** 6) ** (1.0 / 6.0)
    lo, hi = np.interp(x, stations, bottom), np.interp(x, stations, top)
    zc = (lo + hi) / 2.0
    hh = (hi - lo) / 2.0 * (0.35 + 0.65 * end)
    ang = np.linspace(0.0, 2.0 * math.pi, n_around, endpoint=False)
    ca, sa = np.cos(ang), np.sin(ang)
    e = 2.0 / body_exp
    yy = np.sign(ca) * np.abs(ca) ** e
    zz = np.sign(sa) * np.abs(sa) ** e
    z = zc[:, None] + hh[:, None] * zz[None]
    narrowing = 1.0 - taper * np.clip((z - belt) / max(roof - belt, 1e-6), 0.0, 1.0)
    y = half_width * (0.45 + 0.55 * end)[:, None] * yy[None] * narrowing
    p = np.stack([np.broadcast_to(x[:, None], y.shape), y, z], axis=-1)
    centre = np.stack([x, np.zeros_like(x), zc], axis=1)
    n = _grid_normals(p, centre)
    g = glass_fn(p[..., 0], p[..., 1], p[..., 2])
    material = MATERIAL_BODY + np.clip(g * 4.0, -0.4, 0.4)
    _grid_surface(mesh, p, n, paint, material.astype(np.float32))


def street_car_mesh(mesh: Mesh, size, rng: np.random.Generator, tall_cabin: bool = False) -> None:
    length, width, height = size
    paint = _jitter(rng, _pick(rng, CAR_PAINTS), 0.04)
    z0 = -height / 2.0
    r = min(0.23 * height, 0.34)
    hl = length / 2.0
    bonnet = 0.60 if not tall_cabin else 0.66
    belt = z0 + (bonnet + 0.02) * height
    roof = z0 + height
    screen = float(rng.uniform(0.18, 0.24)) if not tall_cabin else 0.3
    rear = -0.36 if not tall_cabin else -0.46
    stations = np.array([-1.0, rear - 0.06, rear, -0.28, 0.02, screen, 0.42, 1.0]) * hl
    top = z0 + height * np.array([0.55, bonnet, bonnet + 0.01 if tall_cabin else 0.86, 1.0, 1.0, bonnet + 0.02,
                                  bonnet, 0.50])
    if tall_cabin:  # an SUV or estate: the roof runs to the back
        top[1:4] = z0 + height * np.array([0.97, 1.0, 1.0])
    bottom = np.full(len(stations), z0 + 0.45 * r)
    bottom[[0, -1]] = z0 + 0.9 * r
    pillar_x = -0.12 * hl
    window_top = roof - 0.07 * height

    def glass(x, y, z):
        g = np.minimum(z - belt, window_top - z)
        g = np.minimum(g, np.abs(x - pillar_x) - 0.05)
        return np.minimum(g, (screen + 0.02) * hl - x + 0.5 * (z - belt))

    _lofted_body(mesh, length, width / 2.0 * 0.96, stations, bottom, top, glass, paint, body_exp=4.5,
                 taper=0.22, belt=belt, roof=roof)
    lamp_z = z0 + height * (bonnet - 0.1)
    for side in (-1.0, 1.0):
        ball(mesh, (hl - 0.09, side * width * 0.33, lamp_z), (0.06, width * 0.1, 0.05), (1.0, 0.97, 0.88),
             meshes.MATERIAL_LAMP, rings=4, segments=10)
        ball(mesh, (-hl + 0.08, side * width * 0.36, lamp_z + 0.04), (0.06, width * 0.09, 0.05),
             (0.85, 0.06, 0.03), meshes.MATERIAL_LAMP, rings=4, segments=10)
    # Dark bumpers and a grille.
    for sx in (1.0, -1.0):
        ball(mesh, (sx * (hl - 0.2), 0.0, z0 + 0.9 * r), (0.18, width * 0.47, 0.1), (0.1, 0.1, 0.11),
             rings=4, segments=14)
    ball(mesh, (hl - 0.1, 0.0, lamp_z - 0.06), (0.06, width * 0.2, 0.06), (0.05, 0.05, 0.06), rings=4, segments=10)
    for side in (-1.0, 1.0):  # mirrors
        ball(mesh, (screen * hl - 0.1, side * (width / 2.0 - 0.07), belt + 0.05), (0.07, 0.06, 0.05), paint,
             rings=3, segments=8)
    half_track = width / 2.0 - 0.12
    for x in (length * 0.32, -length * 0.31):
        for side in (-1.0, 1.0):
            wheel(mesh, (x, side * half_track, z0 + r), r, 0.22)


def street_bus_mesh(mesh: Mesh, size, rng: np.random.Generator) -> None:
    length, width, height = size
    paint = _jitter(rng, _pick(rng, ((0.85, 0.1, 0.1), (0.95, 0.75, 0.1), (0.9, 0.9, 0.9), (0.1, 0.35, 0.7),
                                     (0.2, 0.55, 0.25))), 0.04)
    z0, r = -height / 2.0, 0.5
    hl = length / 2.0
    belt, window_top = z0 + 0.42 * height, z0 + 0.86 * height
    stations = np.array([-1.0, 1.0]) * hl
    top = np.full(2, z0 + height)
    bottom = np.full(2, z0 + 0.3)
    bays = length / 6.0

    def glass(x, y, z):
        g = np.minimum(z - belt, window_top - z)
        bay = np.abs(((x + hl) / bays) % 1.0 - 0.5) * bays  # distance from a window's middle
        side = np.abs(y) > width * 0.3
        g = np.where(side, np.minimum(g, bays * 0.44 - bay), g)
        return np.where(x > hl - 0.3, np.minimum(z - (z0 + 0.35 * height), window_top - z), g)

    _lofted_body(mesh, length, width / 2.0 * 0.99, stations, bottom, top, glass, paint, body_exp=8.0,
                 taper=0.03, belt=belt, roof=z0 + height, n_along=34, n_around=32)
    for side in (-1.0, 1.0):
        ball(mesh, (hl - 0.06, side * width * 0.36, z0 + 0.6), (0.05, 0.16, 0.09), (1.0, 0.97, 0.88),
             meshes.MATERIAL_LAMP, rings=3, segments=8)
    for x in (length * 0.33, -length * 0.28):
        for side in (-1.0, 1.0):
            wheel(mesh, (x, side * (width / 2.0 - 0.16), z0 + r), r, 0.3)


def street_truck_mesh(mesh: Mesh, size, rng: np.random.Generator) -> None:
    length, width, height = size
    cab_paint = _jitter(rng, _pick(rng, CAR_PAINTS), 0.04)
    cargo = _jitter(rng, _pick(rng, ((0.9, 0.9, 0.88), (0.7, 0.7, 0.72), (0.2, 0.3, 0.6), (0.6, 0.15, 0.1),
                                     (0.85, 0.55, 0.15))), 0.04)
    z0, r = -height / 2.0, 0.5
    cab_len = min(2.2, length * 0.3)
    cab_h = height * 0.78
    cab = Mesh()
    belt, window_top = z0 + cab_h * 0.55, z0 + cab_h * 0.9

    def glass(x, y, z):
        g = np.minimum(z - belt, window_top - z)
        return np.minimum(g, np.maximum(x - cab_len * 0.2, np.abs(y) - width * 0.3))

    _lofted_body(cab, cab_len, width / 2.0 * 0.97, np.array([-1.0, 1.0]) * cab_len / 2.0,
                 np.full(2, z0 + 0.55), np.full(2, z0 + cab_h), glass, cab_paint, body_exp=6.0, taper=0.05,
                 belt=belt, roof=z0 + cab_h, n_along=18, n_around=28)
    for part in cab._parts:
        part[:, 0] += length / 2.0 - cab_len / 2.0
    mesh.add_mesh(cab)
    cargo_len = length - cab_len - 0.25
    mesh.box((-length / 2.0 + cargo_len / 2.0, 0.0, z0 + 1.0 + (height - 1.0) / 2.0),
             (cargo_len, width, height - 1.0), cargo)
    mesh.box((0.0, 0.0, z0 + 0.8), (length * 0.98, width * 0.6, 0.3), (0.12, 0.12, 0.12))
    for side in (-1.0, 1.0):
        ball(mesh, (length / 2.0 - 0.06, side * width * 0.36, z0 + 0.75), (0.05, 0.14, 0.08), (1.0, 0.97, 0.88),
             meshes.MATERIAL_LAMP, rings=3, segments=8)
    for x in (length / 2.0 - cab_len * 0.55, -length * 0.22, -length * 0.36):
        for side in (-1.0, 1.0):
            wheel(mesh, (x, side * (width / 2.0 - 0.2), z0 + r), r, 0.35)


# A walking figure's box: SUMO's pedestrians are 0.3 m long, a stride is not; the street style's person box is
# this share of the height long (0.86 m for 1.72 m), so that a step fits in it (``person_box``).
STRIDE_BOX_PER_HEIGHT = 0.5
ARMS_BOX_PER_HEIGHT = 0.36  # and wide enough for arms hanging clear of a broad torso (0.62 m for 1.72 m)
GAIT_POSES = 8  # phases of the gait cycle the generator builds each person in (plus one standing pose)
GAIT_CYCLE_PER_HEIGHT = 0.8  # metres walked per gait cycle (two steps) per metre of height


def person_box(size) -> tuple[float, float, float]:
    """The street style's box of a pedestrian of SUMO size ``size``: long enough for a stride."""
    length, width, height = (float(v) for v in size)
    return (max(length, STRIDE_BOX_PER_HEIGHT * height), max(width, ARMS_BOX_PER_HEIGHT * height), height)


def gait_pose(speed_mps: float, walked_m: float, height_m: float, offset: float) -> int:
    """Which of a person's poses to draw: 0 standing (slower than 0.2 m/s), else 1 + the gait phase
    (``walked_m`` into the cycle, plus the person's own ``offset`` in [0, 1)) in ``GAIT_POSES`` steps."""
    if speed_mps < 0.2:
        return 0
    phase = (walked_m / (GAIT_CYCLE_PER_HEIGHT * height_m) + offset) % 1.0
    return 1 + int(phase * GAIT_POSES) % GAIT_POSES


def _pick_apart(rng: np.random.Generator, options, other, min_distance: float = 0.35):
    """A colour from ``options`` that stands apart from ``other`` (a shirt from its trousers), drawn once."""
    order = rng.permutation(len(options))
    for i in order:
        if np.linalg.norm(np.subtract(options[i], other)) >= min_distance:
            return options[i]
    return options[order[0]]


class _Figure:
    """A person's proportions inside a (length, width, height) box, ``build`` wide; ``joints(phase)`` places
    the limbs' segments for a pose."""

    def __init__(self, size, z0: float, build: float, riding: bool):
        self.length, self.width, self.height = (float(v) for v in size)
        height = self.height
        self.z0, self.build, self.riding = z0, build, riding
        self.k = k = height / 1.72  # lengths below are an adult's of 1.72 m
        self.head_h = height / 7.5
        self.ankle_h = 0.045 * height
        self.thigh, self.shin = 0.245 * height, 0.235 * height
        self.upper, self.fore = 0.185 * height, 0.16 * height
        self.shoulder_y = 0.2 * k * build
        self.hip_y = 0.085 * k * build
        self.foot_len = 0.26 * k
        # The torso's profile from the crotch (0) to the shoulders (1): half-widths and half-depths. Broad
        # builds widen the limbs more than the torso, so the arms still hang clear of it inside the box.
        self.rows = np.array([0.0, 0.2, 0.45, 0.7, 0.86, 0.95, 1.0])
        self.widths = np.array([0.9, 0.88, 0.76, 0.84, 0.92, 0.8, 0.42]) * 0.19 * k * min(build, 1.1)
        self.depths = np.array([0.95, 0.92, 0.85, 1.0, 0.95, 0.8, 0.5]) * min(0.115 * k * build,
                                                                             self.length / 2.0 - 0.01)
        self.crotch_z, self.top_z = z0 + 0.46 * height, z0 + 0.815 * height + 0.02 * k
        self.r_elbow = 0.04 * k * build
        elbow_z = z0 + 0.815 * height - 0.035 * k - self.upper
        torso_y = np.interp((elbow_z - self.crotch_z) / (self.top_z - self.crotch_z), self.rows, self.widths)
        self.elbow_y = torso_y + self.r_elbow + 0.03 * k  # a 3 cm gap between arm and waist
        self.hand_y = min(self.elbow_y + 0.025 * k, self.width / 2.0 - 0.045 * k)
        # The stride's amplitude: as wide as the box lets the feet reach (at most 24 degrees at the hip).
        reach = self.length / 2.0 - self.foot_len * 0.62
        self.amp = min(math.radians(24.0), math.asin(max(0.0, min(1.0, reach / (self.thigh + self.shin)))))

    def joints(self, phase: float | None) -> dict:
        """Each limb's segment (start, end) by bone name, and ``lift``: how far the hips are above standing.
        Segment lengths are the same in every pose, so a pose is the rest pose's limbs turned rigidly."""
        k, z0, height = self.k, self.z0, self.height
        out = {}
        hips, legs = [], []
        for side, shift in ((1.0, 0.0), (-1.0, 0.5)):  # the left leg (y > 0) is forward at phase 0.25
            if phase is None:
                a, bend = 0.0, 0.0
            else:
                w = 2.0 * math.pi * ((phase + shift) % 1.0)
                a = self.amp * math.sin(w)
                bend = 0.12 + 0.75 * max(0.0, math.sin(w + 2.2)) ** 2  # most as the leg swings through
            knee = np.array([self.thigh * math.sin(a), side * 0.012 * k, -self.thigh * math.cos(a)])
            ankle = knee + np.array([self.shin * math.sin(a - bend), side * 0.013 * k, -self.shin * math.cos(a - bend)])
            legs.append((side, a, knee, ankle))
            hips.append(-ankle[2])
        rest_hip = z0 + 0.52 * height
        hip_z = rest_hip if self.riding else z0 + self.ankle_h + max(hips)  # the lower foot is on the ground
        lift = hip_z - rest_hip
        out["lift"] = lift
        shoulder_z = z0 + 0.815 * height + lift
        for side, a, knee, ankle in legs:
            hip = np.array([0.0, side * self.hip_y, hip_z])
            if self.riding:  # seated: thighs forward, shins down to the pegs
                knee_p = np.array([self.length / 2.0 - 0.07 * k, side * (self.hip_y + 0.03 * k), hip_z + 0.02])
                ankle_p = np.array([self.length / 2.0 - self.foot_len * 0.6, side * (self.hip_y + 0.025 * k),
                                    z0 + self.ankle_h])
            else:
                knee_p, ankle_p = hip + knee, hip + ankle
            out[f"thigh{side:+.0f}"] = (hip, knee_p)
            out[f"shin{side:+.0f}"] = (knee_p, ankle_p)
            # Arms hang clear of the torso and swing against the legs; forearms bend forward a little.
            sh = np.array([0.0, side * (self.shoulder_y - 0.035 * k), shoulder_z - 0.035 * k])
            if self.riding:
                elbow = np.array([self.length * 0.2, side * (self.shoulder_y - 0.01 * k), shoulder_z - 0.25 * k])
                hand = np.array([self.length / 2.0 - 0.04 * k, side * (self.shoulder_y - 0.03 * k),
                                 shoulder_z - 0.3 * k])
            else:
                swing = -1.3 * a  # the arms swing further than the legs, as people's do
                elbow = np.array([self.upper * math.sin(swing), side * self.elbow_y,
                                  sh[2] - self.upper * math.cos(swing)])
                fore = swing + 0.2 + (0.25 if swing > 0 else 0.0)
                hand = np.array([elbow[0] + self.fore * math.sin(fore), side * self.hand_y,
                                 elbow[2] - self.fore * math.cos(fore)])
            out[f"upper{side:+.0f}"] = (sh, elbow)
            out[f"fore{side:+.0f}"] = (elbow, hand)
        return out


def _rotation_between(u, v) -> np.ndarray:
    """The smallest rotation taking direction ``u`` to direction ``v`` (Rodrigues)."""
    u = u / np.linalg.norm(u)
    v = v / np.linalg.norm(v)
    axis = np.cross(u, v)
    s, c = np.linalg.norm(axis), float(np.dot(u, v))
    if s < 1e-9:
        return np.eye(3)
    x = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + x + x @ x * ((1.0 - c) / (s * s))


class PersonRig:
    """One person's look, built once in the standing pose with each part bound to a bone; ``pose(phase)``
    turns the limbs rigidly to a walking pose (a few matrix products instead of rebuilding the mesh).

    Proportions are an adult's (head 1/7.5 of the height; shoulders 0.4 m wide at 1.72 m and ``build`` 1,
    wider than the hips); the arms hang clear of the torso and the legs apart, so the silhouette has the gaps
    a person's has. Appearance comes from ``rng`` alone."""

    def __init__(self, size, rng: np.random.Generator, base_z: float | None = None, riding: bool = False,
                 object_id: int = 0):
        length, width, height = (float(v) for v in size)
        z0 = -height / 2.0 if base_z is None else base_z
        skin = _pick(rng, SKIN)
        bottom = _jitter(rng, _pick(rng, BOTTOMS), 0.03)
        top = _jitter(rng, _pick_apart(rng, TOPS, bottom))
        shoes = _jitter(rng, _pick(rng, SHOES), 0.03)
        hair = _jitter(rng, _pick(rng, HAIR), 0.02)
        lower = float(rng.random())  # < 0.12: shorts, < 0.24: a skirt, else trousers
        sleeves = rng.random() < 0.65
        long_hair = rng.random() < 0.3
        bag = float(rng.random())  # < 0.15: a backpack, < 0.3: a bag at the hip, < 0.45: a bag in the hand
        bag_color = _jitter(rng, _pick(rng, BOTTOMS + TOPS[:4]))
        # Slimmer or broader, mostly in clothes that add bulk: the COCO detector finds broad figures at smaller
        # sizes than thin ones (people 42 px tall: 3 of 12 found at 0.92..1.1, 6 of 12 at 1.25).
        build = float(rng.uniform(0.98, 1.26))
        f = self.figure = _Figure((length, width, height), z0, build, riding)
        k = f.k
        self.rest = f.joints(None)
        mesh = Mesh(object_id)
        bones: list[tuple[str, int, int]] = []  # (bone, first part, end part): what each bone moves

        @contextlib.contextmanager
        def bone(name):
            first = len(mesh._parts)
            yield
            bones.append((name, first, len(mesh._parts)))

        shin_color, shin_mat = (skin, MATERIAL_SKIN) if lower < 0.12 else (bottom, MATERIAL_CLOTH)
        for side in (1.0, -1.0):
            hip, knee = self.rest[f"thigh{side:+.0f}"]
            ankle = self.rest[f"shin{side:+.0f}"][1]
            with bone(f"thigh{side:+.0f}"):
                tube(mesh, hip, knee, 0.075 * k * build, 0.056 * k * build, bottom, MATERIAL_CLOTH, segments=10)
            with bone(f"shin{side:+.0f}"):
                tube(mesh, knee, ankle, 0.054 * k * build, 0.043 * k, shin_color, shin_mat, segments=10)
                # The shoe, heel under the ankle and toes forward: it turns with the shin (toes up as the heel
                # strikes, down as the foot pushes off).
                toe = ankle + np.array([f.foot_len * 0.62, 0.0, -f.ankle_h * 0.55])
                heel = ankle + np.array([-f.foot_len * 0.3, 0.0, -f.ankle_h * 0.55])
                ball(mesh, (heel + toe) / 2.0, (f.foot_len / 2.0, 0.048 * k, 0.042 * k), shoes, rings=4, segments=10)
            sh, elbow = self.rest[f"upper{side:+.0f}"]
            hand = self.rest[f"fore{side:+.0f}"][1]
            with bone(f"upper{side:+.0f}"):
                tube(mesh, sh, elbow, 0.047 * k * build, f.r_elbow, top, MATERIAL_CLOTH, segments=10)
            with bone(f"fore{side:+.0f}"):
                tube(mesh, elbow, hand, 0.038 * k, 0.03 * k, top if sleeves else skin,
                     MATERIAL_CLOTH if sleeves else MATERIAL_SKIN, segments=10)
                ball(mesh, hand + np.array([0.0, 0.0, -0.035 * k]), (0.03 * k, 0.022 * k, 0.045 * k), skin,
                     MATERIAL_SKIN, rings=3, segments=8)
                if side > 0 and 0.3 <= bag < 0.45:  # a bag carried in the hand swings with the arm
                    ball(mesh, hand + np.array([0.0, 0.0, -0.2 * k]), (0.13 * k, 0.035 * k, 0.15 * k), bag_color,
                         MATERIAL_CLOTH, rings=4, segments=10)
        body_first = len(mesh._parts)  # the torso, head and bags: they only bob
        # Torso: lofted from the crotch to the shoulders; shoulders wider than the waist and hips.
        hip_z = z0 + 0.52 * height
        shoulder_z = z0 + 0.815 * height
        crotch, top_z, rows, widths, depths = f.crotch_z, f.top_z, f.rows, f.widths, f.depths
        ang = np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False)
        ca, sa = np.cos(ang), np.sin(ang)
        band = 0.3  # two surfaces meet at the waistband: trousers and shirt part along a line, not a gradient
        for part, color in ((np.array([0.0, 0.12, band]), bottom), (np.array([band, 0.45, 0.7, 0.86, 0.95, 1.0]), top)):
            z = crotch + part * (top_z - crotch)
            wy, dx = np.interp(part, rows, widths), np.interp(part, rows, depths)
            ring = np.stack([dx[:, None] * ca[None] + 0.012 * k, wy[:, None] * sa[None],
                             np.broadcast_to(z[:, None], (len(part), 16))], axis=-1)
            centre = np.stack([np.zeros(len(part)), np.zeros(len(part)), z], axis=1)
            _grid_surface(mesh, ring, _grid_normals(ring, centre), color, MATERIAL_CLOTH)
        ball(mesh, (0.012 * k, 0.0, top_z), (depths[-1], widths[-1], 0.025 * k), top, MATERIAL_CLOTH, rings=3,
             segments=12)
        ball(mesh, (0.012 * k, 0.0, crotch + 0.01 * k), (depths[0] * 0.9, widths[0] * 0.95, 0.06 * k), bottom,
             MATERIAL_CLOTH, rings=4, segments=12)
        if 0.12 <= lower < 0.24 and not riding:  # a skirt: a cone from the hips to above the knees
            tube(mesh, (0.0, 0.0, crotch + 0.05 * k), (0.0, 0.0, hip_z - 0.55 * f.thigh), widths[0] * 1.02,
                 widths[0] * 1.25, bottom, MATERIAL_CLOTH, segments=14, caps=False)
        # Neck, head and hair: the head 1/7.5 of the height, a little deeper than wide.
        chin = z0 + height - f.head_h
        head_r = f.head_h / 2.0
        head_c = chin + head_r
        tube(mesh, (0.005 * k, 0.0, shoulder_z - 0.01 * k), (0.01 * k, 0.0, chin + 0.02 * k), 0.052 * k,
             0.047 * k, skin, MATERIAL_SKIN, segments=10, caps=False)
        ball(mesh, (0.015 * k, 0.0, head_c), (head_r * 0.86, head_r * 0.7, head_r), skin, MATERIAL_SKIN, rings=7,
             segments=14)
        ball(mesh, (-0.005 * k, 0.0, head_c + head_r * 0.2), (head_r * 0.88, head_r * 0.74, head_r * 0.8), hair,
             MATERIAL_CLOTH, rings=5, segments=14)
        if long_hair:  # down the back of the head to the shoulders
            ball(mesh, (-0.05 * k, 0.0, chin), (head_r * 0.55, head_r * 0.72, head_r * 1.1), hair, MATERIAL_CLOTH,
                 rings=4, segments=10)
        if bag < 0.15:  # a backpack
            ball(mesh, (-depths[3] - 0.05 * k, 0.0, shoulder_z - 0.17 * k), (0.07 * k, 0.14 * k, 0.19 * k),
                 bag_color, MATERIAL_CLOTH, rings=4, segments=10)
        elif bag < 0.3:  # a bag at the back of one hip
            ball(mesh, (-depths[1] - 0.02 * k, 0.12 * k, hip_z + 0.02 * k), (0.05 * k, 0.09 * k, 0.1 * k),
                 bag_color, MATERIAL_CLOTH, rings=4, segments=10)
        bones.append(("body", body_first, len(mesh._parts)))
        self._rest_vertices = mesh.array()
        offsets = np.cumsum([0] + [len(p) for p in mesh._parts])
        self._ranges = [(name, int(offsets[a]), int(offsets[b])) for name, a, b in bones]

    def pose(self, phase: float | None) -> np.ndarray:
        """The vertex array at gait ``phase`` in [0, 1) (left leg forward at 0.25; None: standing)."""
        v = self._rest_vertices.copy()
        if phase is None or self.figure.riding:
            return v
        joints = self.figure.joints(phase)
        for name, lo, hi in self._ranges:
            block = v[lo:hi]
            if name == "body":
                block[:, 2] += joints["lift"] - self.rest["lift"]
                continue
            (a0, b0), (a1, b1) = self.rest[name], joints[name]
            rot = _rotation_between(b0 - a0, b1 - a1).astype(np.float32)
            block[:, 0:3] = (block[:, 0:3] - a0.astype(np.float32)) @ rot.T + a1.astype(np.float32)
            block[:, 3:6] = block[:, 3:6] @ rot.T
        return v


def street_person_mesh(mesh: Mesh, size, rng: np.random.Generator, base_z: float | None = None,
                       riding: bool = False, phase: float | None = None) -> None:
    """A person (``PersonRig``) inside a (length, width, height) box: standing (``phase`` None), walking at
    gait ``phase`` or seated (``riding``)."""
    part = PersonRig(size, rng, base_z, riding).pose(phase)
    part[:, 9] = mesh.object_id
    mesh._parts.append(part)


def street_two_wheeler_mesh(mesh: Mesh, size, rng: np.random.Generator, motor: bool) -> None:
    length, width, height = size
    z0 = -height / 2.0
    r = 0.3 if motor else 0.33
    wheel_x = length / 2.0 - r
    for x in (wheel_x, -wheel_x):
        wheel(mesh, (x, 0.0, z0 + r), r, 0.12 if motor else 0.05, segments=16)
    paint = _jitter(rng, _pick(rng, CAR_PAINTS), 0.05)
    if motor:  # engine, tank, seat, tail, fork, handlebar and headlight
        dark, metal = (0.1, 0.1, 0.11), (0.6, 0.6, 0.62)
        ball(mesh, (0.0, 0.0, z0 + r + 0.02), (0.28, 0.14, 0.16), dark, meshes.MATERIAL_GLASS, rings=4, segments=10)
        ball(mesh, (0.12, 0.0, z0 + r + 0.3), (0.24, 0.13, 0.1), paint, rings=5, segments=12)
        ball(mesh, (-0.28, 0.0, z0 + r + 0.3), (0.28, 0.12, 0.05), dark, rings=4, segments=10)
        ball(mesh, (-wheel_x + 0.1, 0.0, z0 + r + 0.22), (0.22, 0.08, 0.05), paint, rings=4, segments=10)
        for side in (-1.0, 1.0):
            tube(mesh, (wheel_x, side * 0.08, z0 + r), (wheel_x - 0.22, side * 0.08, z0 + r + 0.58), 0.025,
                 0.025, metal, meshes.MATERIAL_GLASS, caps=False)
        tube(mesh, (wheel_x - 0.25, -width * 0.48, z0 + r + 0.62), (wheel_x - 0.25, width * 0.48, z0 + r + 0.62),
             0.018, 0.018, dark, caps=False)
        ball(mesh, (wheel_x - 0.12, 0.0, z0 + r + 0.5), (0.06, 0.08, 0.07), (1.0, 0.97, 0.88), meshes.MATERIAL_LAMP,
             rings=3, segments=8)
    else:
        frame = [((wheel_x, z0 + r), (0.0, z0 + r + 0.45)), ((-wheel_x, z0 + r), (0.0, z0 + r + 0.45)),
                 ((-0.1, z0 + r), (-0.1, z0 + r + 0.5)), ((wheel_x, z0 + r), (wheel_x - 0.12, z0 + r + 0.6))]
        for a, b in frame:
            tube(mesh, (a[0], 0.0, a[1]), (b[0], 0.0, b[1]), 0.018, 0.018, paint, segments=6, caps=False)
        tube(mesh, (wheel_x - 0.12, -width * 0.48, z0 + r + 0.6), (wheel_x - 0.12, width * 0.48, z0 + r + 0.6),
             0.014, 0.014, (0.1, 0.1, 0.11), segments=6, caps=False)
    rider_base = z0 + r + (0.35 if motor else 0.5)
    rider = Mesh()
    street_person_mesh(rider, (length * 0.3, width * 0.95, height - (rider_base - z0) + 0.45), rng,
                       base_z=rider_base - 0.45, riding=True)
    mesh.add_mesh(rider)


def street_object_mesh(cls: str, type_id: str, size, object_id: int, rng: np.random.Generator,
                       phase: float | None = None) -> np.ndarray:
    """Like ``meshes.object_mesh``, for the street style (furniture keeps its flat-style mesh); a person
    walks at gait ``phase`` (None: stands)."""
    mesh = Mesh(object_id)
    if cls == "car":
        street_car_mesh(mesh, size, rng, tall_cabin=type_id == "car_suv")
    elif cls == "bus":
        street_bus_mesh(mesh, size, rng)
    elif cls in ("truck", "train"):
        street_truck_mesh(mesh, size, rng)
    elif cls == "motorcycle":
        street_two_wheeler_mesh(mesh, size, rng, motor=True)
    elif cls == "bicycle":
        street_two_wheeler_mesh(mesh, size, rng, motor=False)
    elif cls == "person":
        street_person_mesh(mesh, size, rng, phase=phase)
    else:
        return meshes.object_mesh(cls, type_id, size, object_id, rng)
    return _clipped(mesh.array(), size)


def _clipped(vertices: np.ndarray, size) -> np.ndarray:
    """Rounded parts may poke a few millimetres out: the box must stay exactly what a camera can see."""
    half = np.asarray(size, np.float32) / 2.0
    vertices[:, :3] = np.clip(vertices[:, :3], -half, half)
    return vertices


def street_person_poses(size, object_id: int, rng: np.random.Generator) -> list[np.ndarray]:
    """One person's vertex arrays, standing and then at each of ``GAIT_POSES`` gait phases (what
    ``gait_pose`` indexes); the same as ``street_object_mesh`` would build pose by pose, built once."""
    rig = PersonRig(size, rng, object_id=object_id)
    return [_clipped(rig.pose(None if k == 0 else (k - 1) / GAIT_POSES), size) for k in range(GAIT_POSES + 1)]
