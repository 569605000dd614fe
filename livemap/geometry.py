"""Axis conventions and the projection maths of the paper ("Object Projection"). The one owner of frames.

Frames
------
* **World**: metres; x east, y north, z up (SUMO's network coordinates, with z up).
* **Camera** (the paper's): X up, Y right, Z forward along the optical axis; right-handed. ``Z`` is the
  RealSense depth convention: the distance along the optical axis, not the range along the ray.
* **Pixel**: u to the right, v down, the centre of pixel column ``i`` at ``u = i`` (OpenCV's convention).
  The principal point ``(cx, cy)`` comes from the intrinsics (the paper uses the image centre).

    X = -d (v - cy) / fy,   Y = d (u - cx) / fx,   Z = d

* **OpenGL eye** (renderer only): x right, y up, z backward, so ``x_gl = Y``, ``y_gl = X``, ``z_gl = -Z``.

A camera-to-world matrix ``M`` maps homogeneous camera points to world points; its columns are the camera's
up, right and forward axes and its position, in world coordinates.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

# Camera axes -> OpenGL eye axes (rows: gl x, y, z; columns: camera X, Y, Z).
GL_FROM_CAMERA = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; distortion-free (the synthetic camera and aligned RealSense colour)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_horizontal_fov(cls, width: int, height: int, hfov_deg: float) -> "Intrinsics":
        """Square pixels and a centred principal point for a horizontal field of view."""
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError(f"horizontal field of view must be in (0, 180) degrees, got {hfov_deg}")
        fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(fx=fx, fy=fx, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=int(width), height=int(height))

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Intrinsics":
        try:
            intr = cls(
                fx=float(data["fx"]), fy=float(data["fy"]), cx=float(data["cx"]), cy=float(data["cy"]),
                width=int(data["width"]), height=int(data["height"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"intrinsics need numeric fx, fy, cx, cy, width, height: {exc}") from None
        if not (intr.fx > 0 and intr.fy > 0 and intr.width > 0 and intr.height > 0):
            raise ValueError(f"intrinsics must have positive focal lengths and size, got {data}")
        return intr


def pixel_to_camera(u, v, depth_m, intrinsics: Intrinsics) -> np.ndarray:
    """Pixel coordinates and axial depth to camera-frame points, shape ``(..., 3)``."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    x_up = -d * (v - intrinsics.cy) / intrinsics.fy
    y_right = d * (u - intrinsics.cx) / intrinsics.fx
    return np.stack(np.broadcast_arrays(x_up, y_right, d), axis=-1)


def camera_to_pixel(p_cam, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points to ``(u, v, depth_m)``; points behind the camera get a depth <= 0."""
    p = np.asarray(p_cam, dtype=np.float64)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.cx + intrinsics.fx * p[..., 1] / z
        v = intrinsics.cy - intrinsics.fy * p[..., 0] / z
    return u, v, z


def camera_to_world(p, cam_to_world) -> np.ndarray:
    """Camera-frame points ``(..., 3)`` to world points with a 4x4 camera-to-world matrix (paper eq. 4)."""
    m = np.asarray(cam_to_world, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def world_to_camera(p_world, cam_to_world) -> np.ndarray:
    m = np.asarray(cam_to_world, dtype=np.float64)
    p = np.asarray(p_world, dtype=np.float64)
    return (p - m[:3, 3]) @ m[:3, :3]  # the rotation is orthonormal: its inverse is its transpose


def camera_pose(position_m, yaw_rad: float, pitch_rad: float = 0.0) -> np.ndarray:
    """Camera-to-world matrix of a camera at ``position_m`` looking along heading ``yaw_rad``.

    ``yaw_rad`` is measured from world +x (east) counter-clockwise; ``pitch_rad`` tilts the view up.
    """
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    forward = np.array([cy * cp, sy * cp, sp])
    right = np.array([sy, -cy, 0.0])
    up = np.cross(right, forward)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = up, right, forward
    m[:3, 3] = np.asarray(position_m, dtype=np.float64)
    return m


def gl_view_matrix(cam_to_world) -> np.ndarray:
    """World -> OpenGL eye matrix for a camera-to-world matrix (row-major, for column vectors)."""
    m = np.asarray(cam_to_world, dtype=np.float64)
    view = np.eye(4)
    rot_world_to_cam = m[:3, :3].T
    view[:3, :3] = GL_FROM_CAMERA @ rot_world_to_cam
    view[:3, 3] = -view[:3, :3] @ m[:3, 3]
    return view


def gl_projection_matrix(intrinsics: Intrinsics, near_m: float, far_m: float) -> np.ndarray:
    """OpenGL projection that puts a camera point exactly on the pixel ``camera_to_pixel`` gives.

    Window coordinates have pixel centres at ``i + 0.5`` and y up; the pixel convention above has centres
    at ``i`` and v down, hence the half-pixel terms. Read-back rows must be flipped to get image rows.
    """
    w, h = intrinsics.width, intrinsics.height
    p = np.zeros((4, 4))
    p[0, 0] = 2.0 * intrinsics.fx / w
    p[0, 2] = 1.0 - 2.0 * (intrinsics.cx + 0.5) / w
    p[1, 1] = 2.0 * intrinsics.fy / h
    p[1, 2] = 2.0 * (intrinsics.cy + 0.5) / h - 1.0
    p[2, 2] = -(far_m + near_m) / (far_m - near_m)
    p[2, 3] = -2.0 * far_m * near_m / (far_m - near_m)
    p[3, 2] = -1.0
    return p


def _robust_depth_layout(box, square_px: int, spread: float):
    """Centre, sampling half-sizes and the (box-limited) square size of the robust depth sampler."""
    u0, v0, u1, v1 = (float(x) for x in box)
    cu, cv = (u0 + u1) / 2.0, (v0 + v1) / 2.0
    half_u = max(spread * (u1 - u0) / 2.0, 1.0)
    half_v = max(spread * (v1 - v0) / 2.0, 1.0)
    # A square no wider than a quarter of the box, so small (far) objects are not averaged with what is
    # behind them.
    side = int(np.clip(round(min(u1 - u0 + 1, v1 - v0 + 1) / 4.0), 1, square_px))
    return cu, cv, half_u, half_v, side


def robust_depth_window(box, image_size: tuple[int, int], square_px: int = 4,
                        spread: float = 0.25) -> tuple[int, int, int, int]:
    """The pixels ``robust_depth`` can read for a box, whatever the seed: ``(c0, r0, c1, r1)``, end-exclusive.

    A vehicle that ships only this depth patch (partition point 1) lets the edge compute exactly the depth
    it would have computed from the whole image.
    """
    width, height = image_size
    if not _valid_box(box):
        return 0, 0, 0, 0
    cu, cv, half_u, half_v, side = _robust_depth_layout(box, square_px, spread)
    half_sq = side / 2.0
    c_lo = int(np.clip(math.floor(cu - half_u - half_sq), 0, width - 1))
    r_lo = int(np.clip(math.floor(cv - half_v - half_sq), 0, height - 1))
    c_hi = min(int(np.clip(math.ceil(cu + half_u - half_sq), 0, width - 1)) + side, width)
    r_hi = min(int(np.clip(math.ceil(cv + half_v - half_sq), 0, height - 1)) + side, height)
    return c_lo, r_lo, c_hi, r_hi


def _valid_box(box) -> bool:
    try:
        u0, v0, u1, v1 = (float(x) for x in box)
    except (TypeError, ValueError):
        return False
    return all(math.isfinite(x) for x in (u0, v0, u1, v1)) and u1 >= u0 and v1 >= v0


def robust_depth(
    depth_m: np.ndarray,
    box,
    seed,
    n_squares: int = 10,
    square_px: int = 4,
    spread: float = 0.25,
    origin_px: tuple[int, int] = (0, 0),
    image_size: tuple[int, int] | None = None,
) -> float:
    """The paper's robust object depth: random small squares around the box centre, trimmed mean.

    ``n_squares`` squares of ``square_px`` pixels (at most a quarter of the box's smaller side) are drawn
    with centres uniform within ``spread`` of the box's half-size around its centre. Each square's depth is
    the lower median of its valid (> 0) pixels (the paper averages; a median keeps single-pixel
    see-through gaps out); squares without valid pixels are ignored. The square depths are sorted, the
    largest and the smallest dropped (when at least three remain) and the rest averaged. Returns NaN when
    no pixel is valid. ``seed`` (an int, a sequence of ints or a ``numpy.random.Generator``) makes the draw
    reproducible.

    ``depth_m`` may be a window of a larger image: ``origin_px`` is its top-left pixel (column, row) in
    that image and ``image_size`` the image's (width, height); the result is the same as on the whole image
    as long as the window covers ``robust_depth_window``.
    """
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {depth.shape}")
    oc, orow = origin_px
    width, height = image_size if image_size is not None else (depth.shape[1] + oc, depth.shape[0] + orow)
    if not _valid_box(box):
        return math.nan
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    cu, cv, half_u, half_v, side = _robust_depth_layout(box, square_px, spread)
    centres_u = rng.uniform(cu - half_u, cu + half_u, n_squares)
    centres_v = rng.uniform(cv - half_v, cv + half_v, n_squares)
    half_sq = side / 2.0
    square_depths = []
    for su, sv in zip(centres_u, centres_v):
        c0 = int(np.clip(round(su - half_sq), 0, width - 1)) - oc
        r0 = int(np.clip(round(sv - half_sq), 0, height - 1)) - orow
        c1 = min(c0 + oc + side, width) - oc
        r1 = min(r0 + orow + side, height) - orow
        patch = depth[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)]
        valid = patch[np.isfinite(patch) & (patch > 0)]
        if valid.size:
            # The lower median rather than the mean: a one-pixel gap (between a walker's legs, through a
            # bicycle) shows the background far behind, and the object is the nearer surface.
            square_depths.append(float(np.partition(valid, (valid.size - 1) // 2)[(valid.size - 1) // 2]))
    if not square_depths:
        return math.nan
    square_depths.sort()
    if len(square_depths) >= 3:
        square_depths = square_depths[1:-1]
    return float(np.mean(square_depths))


def point_to_box_distance_m(point_m, center_m, size_m, yaw_rad: float) -> float:
    """Distance from a world point to an upright box (0 inside); ``size_m`` is (length, width, height)."""
    d = np.asarray(point_m, dtype=np.float64) - np.asarray(center_m, dtype=np.float64)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
    excess = np.maximum(np.abs(local) - np.asarray(size_m, dtype=np.float64) / 2.0, 0.0)
    return float(np.linalg.norm(excess))


def box_corners_m(center_m, size_m, yaw_rad: float) -> np.ndarray:
    """The eight world corners of an upright box, shape (8, 3)."""
    length, width, height = size_m
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    local = signs * np.array([length, width, height]) / 2.0
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return local @ rot.T + np.asarray(center_m, dtype=np.float64)


# Spread of a box's apparent width below what an angle shows as a fraction of the object's length (a box a
# little too narrow), and above it (a part hidden: occlusion, the image border, a detector's box on part of a
# long vehicle; hidden parts are common, a box wider than its object is not).
_APPARENT_BELOW_FRACTION = 0.08
_APPARENT_HIDDEN_FRACTION = 0.3
# Spread of a measured surface angle, and the weight every angle keeps when the measurement is wrong (a depth
# strip on the background behind a loose box).
_SURFACE_ANGLE_SIGMA_RAD = 0.1
_SURFACE_ANGLE_FLOOR = 0.02


def centre_offset_m(length_m: float, width_m: float, apparent_width_m: float,
                    surface_angle_rad: float = math.nan) -> float:
    """How far behind its visible surface an upright box's centre lies, along the viewing ray.

    The detection's point is the surface seen at the box's centre, and a box around an object's silhouette
    is centred near the object's centre: the ray through it, at angle ``phi`` to the object's length, enters
    the footprint (length, width) ``min(W / 2 / sin(phi), L / 2 / cos(phi))`` before the centre (through
    the side, or the end). ``phi`` is weighed by the box's apparent width, ``L sin(phi) + W cos(phi)`` for
    the whole object, which a partly hidden object under-reports (narrower than an angle shows is likely,
    wider is not), and, when known, by ``surface_angle_rad``: the surface at the box centre against the
    plane square to the ray (the side is at ``pi/2 - phi``, the end at ``phi``). The angle is what tells
    half a bus seen side-on (flat: 1.3 m to its centre) from a whole bus seen end-on at a slant (the same
    apparent width, receding: about 6 m). The offsets are averaged over the angles, weighed by how well each
    fits (on tuning traces a weighted median placed objects further from their centres).
    """
    phi = np.linspace(0.0, math.pi / 2.0, 91)
    shown = length_m * np.sin(phi) + width_m * np.cos(phi)
    with np.errstate(divide="ignore"):
        reach = np.minimum(width_m / 2.0 / np.sin(phi), length_m / 2.0 / np.cos(phi))
    scale = max(length_m, width_m) + 1e-6
    apparent = float(np.clip(apparent_width_m, shown.min(), shown.max()))
    excess = shown - apparent
    sigma = np.where(excess < 0.0, _APPARENT_BELOW_FRACTION, _APPARENT_HIDDEN_FRACTION) * scale
    weights = np.exp(-0.5 * (excess / sigma) ** 2)
    if math.isfinite(surface_angle_rad):
        side_seen = length_m * np.sin(phi) >= width_m * np.cos(phi)  # the face the box centre falls on
        predicted = np.where(side_seen, math.pi / 2.0 - phi, phi)
        weights = weights * (_SURFACE_ANGLE_FLOOR + np.exp(
            -0.5 * ((predicted - surface_angle_rad) / _SURFACE_ANGLE_SIGMA_RAD) ** 2))
    return float(np.sum(weights * reach) / np.sum(weights))


def surface_angle_rad(depth_window_m: np.ndarray, origin_px: tuple[int, int], intrinsics: Intrinsics,
                      cam_to_world: np.ndarray) -> float:
    """The angle (0..pi/2) between the surface seen in a depth window and the vertical plane square to the
    viewing ray, from the median depths of the window's left and right thirds, horizontally in the world;
    NaN when the window is under 3 pixels wide or a third has no valid depth.

    ``depth_window_m``: the pixels ``robust_depth_window`` gives for a box (so a vehicle that ships only them
    lets the edge compute the same), its top-left pixel at ``origin_px`` (column, row)."""
    window = np.asarray(depth_window_m, dtype=np.float64)
    if window.ndim != 2 or window.shape[1] < 3 or window.shape[0] < 1:
        return math.nan
    third = window.shape[1] // 3
    points = []
    for first in (0, window.shape[1] - third):
        strip = window[:, first:first + third]
        valid = strip[np.isfinite(strip) & (strip > 0)]
        if not valid.size:
            return math.nan
        u = origin_px[0] + first + (third - 1) / 2.0
        v = origin_px[1] + (window.shape[0] - 1) / 2.0
        points.append(camera_to_world(pixel_to_camera(u, v, float(np.median(valid)), intrinsics), cam_to_world))
    along = points[1][:2] - points[0][:2]
    ray = (points[0][:2] + points[1][:2]) / 2.0 - np.asarray(cam_to_world, dtype=np.float64)[:2, 3]
    norm_along, norm_ray = float(np.linalg.norm(along)), float(np.linalg.norm(ray))
    if norm_along < 1e-9 or norm_ray < 1e-9:
        return math.nan
    cos_to_ray = abs(float(np.dot(along, ray))) / (norm_along * norm_ray)
    return float(math.asin(min(cos_to_ray, 1.0)))


def camera_ground_pose(cam_to_world) -> tuple[tuple[float, float], float]:
    """Where a camera is on the ground plane and where it looks: world ``(x, y)`` of its centre and the heading of
    its forward (optical) axis, in radians from world +x towards +y (the control plane's vehicle position)."""
    m = np.asarray(cam_to_world, dtype=np.float64)
    return (float(m[0, 3]), float(m[1, 3])), math.atan2(float(m[1, 2]), float(m[0, 2]))


# ------------------------------------------------------------------------------ the footprint fit (vehicles)

# The depth grid a footprint fit reads per box: this many columns across it and rows down it at most, so what
# y = 1 ships stays small (at most 1152 raw bytes a box). On tuning traces this grid placed vehicles as well as every
# pixel of the box did, and a 32 x 8 one placed buses worse (on one trace 36% beyond 1 m against 18%).
FOOTPRINT_SAMPLE_COLS = 48
FOOTPRINT_SAMPLE_ROWS = 12
# The grid reaches this fraction of the box's width past each side (clipped to the image): a detector's box on a
# near vehicle often covers only part of it (1.7 boxed 60% of a close car's rear), and the outline then grows over
# the rest at the same depth (stopping at a gap, _OUTLINE_GAP_M). On tuning traces 21 and 300 (1.7) MOTA by the
# centre was 0.609 / 0.639 at 0, 0.650 / 0.684 at 0.25, 0.671 / 0.662 at 0.5; 0.5 is kept because it covers a car
# boxed on 60% of its width (0.25 reaches 75% of it, where a slanted car's fit can go 1.9 m wrong:
# tests/test_footprint_centre.py).
FOOTPRINT_MARGIN_FRACTION = 0.5
# Points lower than this above the world's ground plane (z = 0) are the road, a kerb or a marking: a car's body
# starts about 0.18 m up.
_GROUND_CLEARANCE_M = 0.25
# Consecutive outline points further apart than this belong to different objects (a car behind another in a
# queue, 2 m or more apart), or a gap shows between them (1.0 and 1.5 m measured on tuning traces; 1.5 kept).
_OUTLINE_GAP_M = 1.5
# The closeness criterion's floor on a point's distance to the rectangle's nearest edge (Zhang et al., "Efficient
# L-shape fitting for vehicle detection using laser scanners", 2017): points nearer than this count the same.
_CLOSENESS_FLOOR_M = 0.05
_FIT_ANGLES_RAD = np.radians(np.arange(0.0, 90.0, 1.0))
# A face seen: outline points within this of the rectangle's near edge, at least this share of the outline.
_FACE_TOLERANCE_M = 0.15
_FACE_MIN_SHARE = 0.15
# An outline with fewer of its points on the faces seen is not a box's (depth noise, a mixed surface): not trusted.
_MIN_ON_FACES = 0.85
# A span over its dimension is penalised this many times harder than one under it (hidden parts are common, a
# face longer than its object is not), and one over _MAX_SPAN_FRACTION of it rules the dimension out.
_OVERSIZE_PENALTY = 4.0
_MAX_SPAN_FRACTION = 1.3
# The fit is trusted when a face's span fits its dimension: an end within these fractions of the width, a side
# of the length (or a side cut by the image border and longer than any end); otherwise the offset model is used.
_END_SPAN_FRACTIONS = (0.6, _MAX_SPAN_FRACTION)
_SIDE_SPAN_FRACTIONS = (0.5, _MAX_SPAN_FRACTION)


def footprint_samples_px(box, image_size: tuple[int, int], n_cols: int = FOOTPRINT_SAMPLE_COLS,
                         n_rows: int = FOOTPRINT_SAMPLE_ROWS) -> tuple[np.ndarray, np.ndarray]:
    """The pixel columns and rows (int64, ascending, no repeats) of the depth grid ``footprint_centre_m`` reads for
    a box: up to ``n_cols`` x ``n_rows`` spread evenly from edge to edge of the box widened by
    ``FOOTPRINT_MARGIN_FRACTION`` of its width on each side, clipped to the image; empty for an invalid box. A
    vehicle that ships this grid's depth lets the edge fit the same footprint."""
    if not _valid_box(box):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    width, height = image_size
    u0, v0, u1, v1 = (float(x) for x in box)
    margin = FOOTPRINT_MARGIN_FRACTION * (u1 - u0)
    u0, u1 = max(u0 - margin, 0.0), min(u1 + margin, width - 1.0)
    cols = np.unique(np.clip(np.round(np.linspace(u0, u1, n_cols)), 0, width - 1).astype(np.int64))
    rows = np.unique(np.clip(np.round(np.linspace(v0, v1, n_rows)), 0, height - 1).astype(np.int64))
    return cols, rows


def visible_outline_m(depth_grid_m: np.ndarray, cols, rows, intrinsics: Intrinsics, cam_to_world,
                      seed_range_m: float, seed_col_px: float,
                      max_range_gap_m: float) -> tuple[np.ndarray, bool, bool]:
    """The ground-plane outline of the one surface a box shows, as a horizontal laser scan would see it.

    ``depth_grid_m[i, j]`` is the depth at pixel (``cols[j]``, ``rows[i]``). In each column the nearest point above
    the road is kept (an upright camera's column is a vertical plane, so a vertical face gives one ground point
    and what lies behind it, a roof or a bonnet, is dropped) if its horizontal range is within
    ``max_range_gap_m`` of ``seed_range_m`` (the robust depth's). From the column nearest ``seed_col_px`` the
    outline grows to both sides while consecutive points are within ``_OUTLINE_GAP_M`` of each other.
    Returns the outline's points (K, 2) in column order and whether it reaches the first and the last column
    with a usable point (where the box touches the image border, the object may go on past it); (0, 2) points
    when there are none."""
    grid = np.asarray(depth_grid_m, dtype=np.float64)
    cols = np.asarray(cols, dtype=np.float64)
    rows = np.asarray(rows, dtype=np.float64)
    empty = np.zeros((0, 2)), False, False
    if grid.shape != (len(rows), len(cols)) or not grid.size:
        return empty
    uu, vv = np.meshgrid(cols, rows)
    points = camera_to_world(pixel_to_camera(uu, vv, grid, intrinsics), cam_to_world)  # (R, C, 3)
    camera_xy = np.asarray(cam_to_world, dtype=np.float64)[:2, 3]
    ranges = np.linalg.norm(points[..., :2] - camera_xy, axis=-1)
    usable = (np.isfinite(grid) & (grid > 0) & (points[..., 2] > _GROUND_CLEARANCE_M)
              & (np.abs(ranges - seed_range_m) < max_range_gap_m))
    ranges = np.where(usable, ranges, np.inf)
    nearest_row = np.argmin(ranges, axis=0)
    column_ranges = ranges[nearest_row, np.arange(len(cols))]
    columns = np.flatnonzero(np.isfinite(column_ranges))
    if not columns.size:
        return empty
    outline = points[nearest_row[columns], columns, :2]
    # The seed: the column nearest the box centre whose point is near the robust depth (else the nearest column).
    far = np.abs(column_ranges[columns] - seed_range_m) > _OUTLINE_GAP_M
    seed = int(np.argmin(np.abs(cols[columns] - seed_col_px) + np.where(far, 1e6, 0.0)))
    breaks = np.flatnonzero(np.linalg.norm(np.diff(outline, axis=0), axis=1) > _OUTLINE_GAP_M)
    first = int(breaks[breaks < seed].max() + 1) if np.any(breaks < seed) else 0
    last = int(breaks[breaks >= seed].min()) if np.any(breaks >= seed) else len(columns) - 1
    return outline[first:last + 1], first == 0, last == len(columns) - 1


def l_shape_yaw_rad(points_xy) -> float:
    """The orientation (0 .. pi/2, from world +x) of the rectangle whose edges the points hug best, by the
    closeness criterion of L-shape fitting (Zhang et al. 2017): a 1-degree search of the angle maximising the sum
    of 1 / (distance to the nearest edge of the points' bounding rectangle at that angle). A minimum-area rectangle
    (OpenCV's ``minAreaRect``) tilts when one face is seen only in part: on a tuning trace a bus's long side with a
    2 m piece of its end came out 10 degrees off."""
    xy = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    c, s = np.cos(_FIT_ANGLES_RAD), np.sin(_FIT_ANGLES_RAD)
    along = xy[:, :1] * c + xy[:, 1:] * s  # (N, angles)
    across = -xy[:, :1] * s + xy[:, 1:] * c
    to_along = np.minimum(along - along.min(axis=0), along.max(axis=0) - along)
    to_across = np.minimum(across - across.min(axis=0), across.max(axis=0) - across)
    closeness = np.sum(1.0 / np.maximum(np.minimum(to_along, to_across), _CLOSENESS_FLOOR_M), axis=0)
    return float(_FIT_ANGLES_RAD[int(np.argmax(closeness))])


def _span_cost(span_m: float, dimension_m: float) -> float:
    """How badly a face's span fits a dimension: the squared log-ratio, harder above it, infinite far above."""
    ratio = max(span_m, 0.05) / dimension_m
    if ratio > _MAX_SPAN_FRACTION:
        return math.inf
    return math.log(ratio) ** 2 * (_OVERSIZE_PENALTY if ratio > 1.15 else 1.0)


def footprint_centre_m(outline_xy, camera_xy, length_m: float, width_m: float, open_first: bool = False,
                       open_last: bool = False) -> np.ndarray | None:
    """An upright vehicle's ground-plane centre (x, y) from the outline of its visible faces
    (``visible_outline_m``), or None when the outline does not show its footprint.

    The outline's orientation comes from an L-shape fit (``l_shape_yaw_rad``). A face is seen along an axis
    where the camera lies beyond the outline's extent; each seen face's span says whether it is an end (about
    ``width_m``) or a side (about ``length_m``): the axis assignment with the smaller log-ratio cost wins. Along
    each axis the centre lies half the dimension (or half the outline's extent, where that is longer: an 8.5 m
    truck of a 7.5 m class) beyond the near face, or midway between the extremes where the camera faces the
    side square on. ``open_first`` / ``open_last``: the outline's first / last point is cut by the image border,
    so the object goes on past it and the centre lies half the dimension from the other end. None (use the
    offset model) unless an end's span is 0.6..1.3 of the width, a side's 0.5..1.3 of the length, or a side cut
    by the border is longer than any end."""
    xy = np.asarray(outline_xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) < 3:
        return None
    camera = np.asarray(camera_xy, dtype=np.float64)
    yaw = l_shape_yaw_rad(xy)
    axes = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]])
    q = xy @ axes.T  # (N, 2) coordinates along the two axes
    lo, hi, cam = q.min(axis=0), q.max(axis=0), axes @ camera
    spans: list[float | None] = [None, None]  # the span of the face square to each axis, where one is seen
    on_face = np.zeros((2, len(xy)), bool)  # on_face[k]: on the face seen square to axis k
    for k in (0, 1):
        if lo[k] < cam[k] < hi[k]:
            continue
        near = lo[k] if cam[k] <= lo[k] else hi[k]
        members = np.abs(q[:, k] - near) < _FACE_TOLERANCE_M
        if members.sum() >= max(3, _FACE_MIN_SHARE * len(xy)):
            spans[k] = float(np.ptp(q[members, 1 - k]))
            on_face[k] = members
    if (spans[0] is None and spans[1] is None) or on_face.any(axis=0).mean() < _MIN_ON_FACES:
        return None
    # length along axis j: the face square to j is an end, the one square to the other axis a side
    costs = [sum(_span_cost(s, d) for s, d in ((spans[j], width_m), (spans[1 - j], length_m)) if s is not None)
             for j in (0, 1)]
    length_axis = 0 if costs[0] <= costs[1] else 1
    end_span, side_span = spans[length_axis], spans[1 - length_axis]
    end_ok = end_span is not None and \
        _END_SPAN_FRACTIONS[0] * width_m <= end_span <= _END_SPAN_FRACTIONS[1] * width_m
    side_ok = side_span is not None and \
        _SIDE_SPAN_FRACTIONS[0] * length_m <= side_span <= _SIDE_SPAN_FRACTIONS[1] * length_m
    cut_side = (open_first or open_last) and side_span is not None and side_span > _END_SPAN_FRACTIONS[1] * width_m
    if not (end_ok or side_ok or cut_side):
        return None
    dims = (length_m, width_m) if length_axis == 0 else (width_m, length_m)
    centre = np.zeros(2)
    for k in (0, 1):
        a, b = float(lo[k]), float(hi[k])
        size = max(dims[k], b - a)
        open_lo = open_hi = False
        # A cut outline end opens this axis when it lies on a face running along it (square to the other axis)
        # and not on the corner: at its low or its high end.
        for is_open, i in ((open_first, 0), (open_last, -1)):
            if is_open and b - a > 0.3 and on_face[1 - k, i] and not on_face[k, i]:
                t = (q[i, k] - a) / (b - a)
                open_lo |= t < 0.2
                open_hi |= t > 0.8
        if open_lo and not open_hi:
            centre[k] = b - size / 2.0
        elif open_hi and not open_lo:
            centre[k] = a + size / 2.0
        elif not (open_lo or open_hi) and cam[k] <= a:
            centre[k] = a + size / 2.0
        elif not (open_lo or open_hi) and cam[k] >= b:
            centre[k] = b - size / 2.0
        else:
            centre[k] = (a + b) / 2.0
    return centre @ axes
