"""Road users for the "street" render style: smooth lofted car and bus bodies with windows, lights and round
wheels, and people with a human silhouette (head, hair, torso, arms, legs and shoes in a walking pose).

Same conventions as ``tools.citygen.meshes`` (local frame x forward, y left, z up, origin at the centre of the
ground-truth box; every vertex inside the box). The normals are per vertex (smooth shading). Car bodies carry
a fractional material ``MATERIAL_BODY_LO..HI``: the street shader draws glass where it is above the middle,
so window edges are where the interpolated value crosses it, not where the triangles happen to end.
"""

from __future__ import annotations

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
# this share of the height long (0.72 m for 1.72 m), so that a step fits in it (``person_box``).
STRIDE_BOX_PER_HEIGHT = 0.42
GAIT_POSES = 8  # phases of the gait cycle the generator builds each person in (plus one standing pose)
GAIT_CYCLE_PER_HEIGHT = 0.8  # metres walked per gait cycle (two steps) per metre of height


def person_box(size) -> tuple[float, float, float]:
    """The street style's box of a pedestrian of SUMO size ``size``: long enough for a stride."""
    length, width, height = (float(v) for v in size)
    return (max(length, STRIDE_BOX_PER_HEIGHT * height), width, height)


def gait_pose(speed_mps: float, walked_m: float, height_m: float, offset: float) -> int:
    """Which of a person's poses to draw: 0 standing (slower than 0.2 m/s), else 1 + the gait phase
    (``walked_m`` into the cycle, plus the person's own ``offset`` in [0, 1)) in ``GAIT_POSES`` steps."""
    if speed_mps < 0.2:
        return 0
    phase = (walked_m / (GAIT_CYCLE_PER_HEIGHT * height_m) + offset) % 1.0
    return 1 + int(phase * GAIT_POSES) % GAIT_POSES


def _pick_apart(rng: np.random.Generator, options, other, min_distance: float = 0.25):
    """A colour from ``options`` that stands apart from ``other`` (a shirt from its trousers), drawn once."""
    order = rng.permutation(len(options))
    for i in order:
        if np.linalg.norm(np.subtract(options[i], other)) >= min_distance:
            return options[i]
    return options[order[0]]


def street_person_mesh(mesh: Mesh, size, rng: np.random.Generator, base_z: float | None = None,
                       riding: bool = False, phase: float | None = None) -> None:
    """A person inside a (length, width, height) box: standing (``phase`` None), walking at gait ``phase`` in
    [0, 1) (the left leg forward at 0.25, the right at 0.75), or seated (``riding``). Appearance comes from
    ``rng`` alone, so the poses of one person built from equal generators wear the same clothes.

    Proportions are an adult's (head 1/7.5 of the height, shoulders 0.24 of it, wider than the hips); the
    arms hang clear of the torso and the legs apart, so the silhouette has the gaps a person's has."""
    length, width, height = size
    z0 = -height / 2.0 if base_z is None else base_z
    k = height / 1.72  # lengths below are an adult's of 1.72 m
    # Appearance, drawn in one order whatever the pose.
    skin = _pick(rng, SKIN)
    bottom = _jitter(rng, _pick(rng, BOTTOMS), 0.03)
    top = _jitter(rng, _pick_apart(rng, TOPS, bottom))
    shoes = _jitter(rng, _pick(rng, SHOES), 0.03)
    hair = _jitter(rng, _pick(rng, HAIR), 0.02)
    lower = float(rng.random())  # < 0.12: shorts, < 0.24: a skirt, else trousers
    sleeves = rng.random() < 0.65
    long_hair = rng.random() < 0.3
    bag = rng.random() < 0.3
    bag_side = 1.0 if rng.random() < 0.5 else -1.0
    bag_color = _jitter(rng, _pick(rng, BOTTOMS + TOPS[:4]))
    build = float(rng.uniform(0.92, 1.1))  # slimmer or broader
    # Heights, from an adult's proportions.
    head_h = height / 7.5
    head_c = z0 + height - head_h * 0.5
    chin = z0 + height - head_h
    shoulder_z = z0 + 0.815 * height
    hip_joint = z0 + 0.52 * height
    ankle_h = 0.045 * height
    thigh, shin = 0.245 * height, 0.235 * height
    half_w = min(width / 2.0, 0.275 * k)
    shoulder_y = 0.19 * k * build
    hip_y = 0.085 * k * build
    foot_len = 0.26 * k
    r_thigh, r_knee, r_ankle = 0.075 * k * build, 0.056 * k * build, 0.043 * k
    if lower < 0.12:  # shorts: bare shins
        shin_color = skin
    else:
        shin_color = bottom
    # The legs' angles: hip flexion swings the legs against each other, the swinging leg's knee bends.
    legs = []
    for side, shift in ((1.0, 0.0), (-1.0, 0.5)):  # left (y > 0) leads at phase 0.25
        if phase is None:
            hip_a, knee_a = 0.0, 0.05
        else:
            w = 2.0 * math.pi * ((phase + shift) % 1.0)
            hip_a = math.sin(w)  # scaled below to fit the box
            knee_a = 0.12 + 0.75 * max(0.0, math.sin(w + 2.2)) ** 2  # bent most as the leg swings through
        legs.append((side, hip_a, knee_a))
    # The stride's amplitude: as wide as the box lets the feet reach (at most 24 degrees at the hip).
    reach = length / 2.0 - foot_len * 0.62
    amp = min(math.radians(24.0), math.asin(max(0.0, min(1.0, reach / (thigh + shin)))))
    drops, chains = [], []
    for side, hip_a, knee_a in legs:
        a = amp * hip_a
        kx, kz = thigh * math.sin(a), -thigh * math.cos(a)
        b = a - knee_a * (1.0 if phase is not None else 0.0)
        ax, az = kx + shin * math.sin(b), kz - shin * math.cos(b)
        chains.append((side, (kx, kz), (ax, az), b))
        drops.append(-az)
    # The body bobs: the lower ankle is on the ground.
    hip_joint = z0 + ankle_h + max(drops) if not riding else hip_joint
    lift = hip_joint - (z0 + 0.52 * height)
    shoulder_z += lift
    head_c += lift
    chin += lift
    if riding:  # seated: thighs forward, shins down to the pegs
        chains = [(side, None, None, None) for side in (1.0, -1.0)]
    for side, knee_rel, ankle_rel, shin_angle in chains:
        hip = np.array([0.0, side * hip_y, hip_joint])
        foot_y = side * (hip_y + 0.025 * k)
        if riding:
            knee = np.array([length / 2.0 - 0.07 * k, side * (hip_y + 0.03 * k), hip_joint + 0.02])
            ankle = np.array([length / 2.0 - foot_len * 0.6, foot_y, z0 + ankle_h])
        else:
            knee = np.array([knee_rel[0], side * (hip_y + 0.012 * k), hip_joint + knee_rel[1]])
            ankle = np.array([ankle_rel[0], foot_y, hip_joint + ankle_rel[1]])
        tube(mesh, hip, knee, r_thigh, r_knee, bottom, MATERIAL_CLOTH, segments=10)
        tube(mesh, knee, ankle, r_knee * 0.97, r_ankle, shin_color,
             MATERIAL_SKIN if shin_color is skin else MATERIAL_CLOTH, segments=10)
        # The shoe: heel under the ankle, toes forward; lifted feet tip with the shin.
        tip = 0.0 if riding or phase is None else max(0.0, -(shin_angle or 0.0)) * 0.5
        toe = ankle + np.array([foot_len * 0.62 * math.cos(tip), 0.0, -ankle_h * 0.55 - foot_len * 0.6 * math.sin(tip)])
        heel = ankle + np.array([-foot_len * 0.3, 0.0, -ankle_h * 0.55])
        ball(mesh, (heel + toe) / 2.0, (foot_len / 2.0, 0.048 * k, 0.042 * k), shoes, rings=4, segments=10)
    # Torso: lofted from the crotch to the shoulders; shoulders wider than the waist and hips.
    crotch = hip_joint - 0.06 * height
    rows = np.array([0.0, 0.2, 0.45, 0.7, 0.86, 0.95, 1.0])
    zs = crotch + rows * (shoulder_z + 0.02 * k - crotch)
    widths = np.array([0.9, 0.88, 0.76, 0.84, 0.92, 0.8, 0.42]) * 0.19 * k * build
    depths = np.array([0.95, 0.92, 0.85, 1.0, 0.95, 0.8, 0.5]) * min(0.115 * k * build, length / 2.0 - 0.01)
    ang = np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False)
    ca, sa = np.cos(ang), np.sin(ang)
    # Two surfaces meeting at the waistband, so trousers and shirt part along a line, not a gradient.
    band = 0.3
    for part, color in ((np.array([0.0, 0.12, band]), bottom), (np.array([band, 0.45, 0.7, 0.86, 0.95, 1.0]), top)):
        z = crotch + part * (shoulder_z + 0.02 * k - crotch)
        wy, dx = np.interp(part, rows, widths), np.interp(part, rows, depths)
        ring = np.stack([dx[:, None] * ca[None] + 0.012 * k, wy[:, None] * sa[None],
                         np.broadcast_to(z[:, None], (len(part), 16))], axis=-1)
        centre = np.stack([np.zeros(len(part)), np.zeros(len(part)), z], axis=1)
        _grid_surface(mesh, ring, _grid_normals(ring, centre), color, MATERIAL_CLOTH)
    ball(mesh, (0.012 * k, 0.0, zs[-1]), (depths[-1], widths[-1], 0.025 * k), top, MATERIAL_CLOTH, rings=3,
         segments=12)
    ball(mesh, (0.012 * k, 0.0, crotch + 0.01 * k), (depths[0] * 0.9, widths[0] * 0.95, 0.06 * k), bottom,
         MATERIAL_CLOTH, rings=4, segments=12)
    if lower >= 0.12 and lower < 0.24 and not riding:  # a skirt: a cone from the hips to above the knees
        hem = hip_joint - 0.55 * thigh
        tube(mesh, (0.0, 0.0, crotch + 0.05 * k), (0.0, 0.0, hem), widths[0] * 1.02, widths[0] * 1.25, bottom,
             MATERIAL_CLOTH, segments=14, caps=False)
    # Arms hang from the shoulders clear of the torso, swing against the legs, forearms bent forward a little.
    upper, fore = 0.185 * height, 0.16 * height
    r_upper, r_fore = 0.047 * k * build, 0.038 * k
    hand_y = min(half_w - 0.04 * k, shoulder_y + 0.045 * k)
    for side, _hip_a, _knee_a in legs:
        swing = 0.0 if phase is None else -0.7 * amp * _hip_a
        sh = np.array([0.0, side * (shoulder_y - 0.035 * k), shoulder_z - 0.035 * k])
        if riding:
            elbow = np.array([length * 0.2, side * (shoulder_y - 0.01 * k), shoulder_z - 0.25 * k])
            hand = np.array([length / 2.0 - 0.04 * k, side * (shoulder_y - 0.03 * k), shoulder_z - 0.3 * k])
        else:
            elbow_y = side * (0.5 * (abs(sh[1]) + hand_y) + 0.005 * k)
            elbow = sh + np.array([upper * math.sin(swing), 0.0, -upper * math.cos(swing)])
            elbow[1] = elbow_y
            bend = swing + 0.2 + (0.25 if swing > 0 else 0.0)
            hand = elbow + np.array([fore * math.sin(bend), 0.0, -fore * math.cos(bend)])
            hand[1] = side * hand_y
        tube(mesh, sh, elbow, r_upper, r_upper * 0.85, top, MATERIAL_CLOTH, segments=10)
        tube(mesh, elbow, hand, r_fore, r_fore * 0.8, top if sleeves else skin,
             MATERIAL_CLOTH if sleeves else MATERIAL_SKIN, segments=10)
        ball(mesh, hand + np.array([0.0, 0.0, -0.035 * k]), (0.03 * k, 0.022 * k, 0.045 * k), skin, MATERIAL_SKIN,
             rings=3, segments=8)
    # Neck, head and hair: the head 1/7.5 of the height, a little deeper than wide.
    tube(mesh, (0.005 * k, 0.0, shoulder_z - 0.01 * k), (0.01 * k, 0.0, chin + 0.02 * k), 0.052 * k, 0.047 * k,
         skin, MATERIAL_SKIN, segments=10, caps=False)
    head_r = head_h / 2.0
    ball(mesh, (0.015 * k, 0.0, head_c), (head_r * 0.86, head_r * 0.7, head_r), skin, MATERIAL_SKIN, rings=7,
         segments=14)
    ball(mesh, (-0.005 * k, 0.0, head_c + head_r * 0.2), (head_r * 0.88, head_r * 0.74, head_r * 0.86), hair,
         MATERIAL_CLOTH, rings=5, segments=14)
    if long_hair:  # down the back of the head to the shoulders
        ball(mesh, (-0.05 * k, 0.0, chin), (head_r * 0.55, head_r * 0.72, head_r * 1.1), hair, MATERIAL_CLOTH,
             rings=4, segments=10)
    if bag:  # a backpack, or a bag at the back of one hip
        if bag_side > 0:
            ball(mesh, (-depths[3] - 0.05 * k, 0.0, shoulder_z - 0.17 * k), (0.07 * k, 0.14 * k, 0.19 * k), bag_color,
                 MATERIAL_CLOTH, rings=4, segments=10)
        else:
            ball(mesh, (-depths[1] - 0.02 * k, 0.12 * k, hip_joint + 0.02 * k), (0.05 * k, 0.09 * k, 0.1 * k),
                 bag_color, MATERIAL_CLOTH, rings=4, segments=10)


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
    vertices = mesh.array()
    # Rounded parts may poke a few millimetres out: the box must stay exactly what a camera can see.
    half = np.asarray(size, np.float32) / 2.0
    vertices[:, :3] = np.clip(vertices[:, :3], -half, half)
    return vertices
