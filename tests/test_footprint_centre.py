"""A vehicle's centre from the outline of its visible faces (livemap.geometry.footprint_centre_m), on depth
ray-cast from hand-placed boxes, through the projection stage (livemap.pipeline.project)."""

import math

import numpy as np
import pytest

from livemap.classes import CLASS_INDEX
from livemap.geometry import (Intrinsics, camera_pose, camera_to_pixel, footprint_centre_m, footprint_samples_px,
                              l_shape_yaw_rad, pixel_to_camera, visible_outline_m, world_to_camera)
from livemap.pipeline import depth_patches, depth_windows, footprint_depth, footprint_grids, project

INTR = Intrinsics.from_horizontal_fov(741, 540, 54.04)  # the synthetic city's camera
CAR_M = (4.5, 1.8, 1.45)  # the car class's footprint, and a height


def _render_depth_mm(pose, centre_xy, yaw_rad, size_m=CAR_M):
    """Depth (uint16 mm) of an upright box standing on the ground plane z = 0, and the ground, ray-cast per
    pixel; 0 where a ray meets neither."""
    uu, vv = np.meshgrid(np.arange(INTR.width, dtype=float), np.arange(INTR.height, dtype=float))
    direction = pixel_to_camera(uu, vv, np.ones_like(uu), INTR) @ pose[:3, :3].T  # world, per unit of Z depth
    origin = pose[:3, 3]
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    to_local = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = np.array([centre_xy[0], centre_xy[1], size_m[2] / 2.0])
    o, d = to_local @ (origin - centre), direction @ to_local.T
    half = np.asarray(size_m) / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
        t_near = np.max(np.minimum(t1, t2), axis=-1)
        t_far = np.min(np.maximum(t1, t2), axis=-1)
        t_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
        t_ground = np.where(direction[..., 2] < 0, -origin[2] / direction[..., 2], np.inf)
    depth = np.minimum(t_box, t_ground)
    return np.where(np.isfinite(depth), np.round(depth * 1000.0), 0).astype(np.uint16)


def _box_px(pose, centre_xy, yaw_rad, size_m=CAR_M):
    """The box around an upright box's corners in the image, clipped to it."""
    length, width, height = size_m
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    corners = [(centre_xy[0] + c * x - s * y, centre_xy[1] + s * x + c * y, z)
               for x in (-length / 2, length / 2) for y in (-width / 2, width / 2) for z in (0.0, height)]
    u, v, _ = camera_to_pixel(world_to_camera(np.array(corners), pose), INTR)
    return np.array([max(u.min(), 0.0), max(v.min(), 0.0), min(u.max(), INTR.width - 1.0),
                     min(v.max(), INTR.height - 1.0)], np.float32)


def _projected_centre(pose, depth_mm, box, cls="car", with_footprint=True):
    boxes = box.reshape(1, 4)
    flat, rects = depth_patches(depth_mm, boxes)
    grids = footprint_grids(footprint_depth(depth_mm, boxes), boxes, (INTR.width, INTR.height))
    positions, valid = project("f", boxes, depth_windows(flat, rects), rects, INTR, pose,
                               np.array([CLASS_INDEX[cls]]), grids if with_footprint else None)
    assert valid.tolist() == [True]
    return positions[0, :2].astype(np.float64)


def test_a_car_seen_at_a_slant_is_placed_on_its_centre():
    """A 4.5 m x 1.8 m car 15 m ahead, 2 m to the left, turned 30 degrees: its rear and right side face the camera.
    The fit's 1-degree angle grid holds 30 degrees, and the outline's extremes are the corners to within a pixel
    (15 m / 727 px = 2 cm), so the centre is found within 0.05 m; the offset model alone (no footprint grid) is
    0.64 m off here (measured)."""
    pose = camera_pose((0.0, 0.0, 1.5), 0.0)
    yaw = math.radians(30.0)
    depth = _render_depth_mm(pose, (15.0, 2.0), yaw)
    box = _box_px(pose, (15.0, 2.0), yaw)
    assert np.linalg.norm(_projected_centre(pose, depth, box) - (15.0, 2.0)) < 0.05
    assert np.linalg.norm(_projected_centre(pose, depth, box, with_footprint=False) - (15.0, 2.0)) == \
        pytest.approx(0.64, abs=0.01)


def test_a_car_seen_from_behind_is_half_its_length_behind_its_rear():
    """Straight ahead, its rear face at x = 9.75 m: the centre is the class length's half (2.25 m) behind it."""
    pose = camera_pose((0.0, 0.0, 1.5), 0.0)
    depth = _render_depth_mm(pose, (12.0, 0.0), 0.0)
    centre = _projected_centre(pose, depth, _box_px(pose, (12.0, 0.0), 0.0))
    assert centre == pytest.approx((12.0, 0.0), abs=0.02)


def test_a_car_cut_by_the_image_border_is_completed_past_the_border():
    """A car side-on 8 m away (its near side at y = 7.1 m), from x = -1.5 m to 3.0 m; the camera at x = 0 is turned
    so that the image's right border cuts the side at x = 1.0 m. The visible 2.5 m of the side, square on to the
    camera, would put the centre midway, at x = -0.25 m, 1.0 m off; the open end at the border puts it the class's
    half-length (2.25 m) from the left end instead: x = 0.75 m."""
    border_rad = math.atan((INTR.width - 1 - INTR.cx) / INTR.fx)  # the right border's ray, right of the axis
    pose = camera_pose((0.0, 0.0, 1.5), math.atan2(7.1, 1.0) + border_rad)
    centre_xy = (0.75, 8.0)
    depth = _render_depth_mm(pose, centre_xy, 0.0)
    box = _box_px(pose, centre_xy, 0.0)
    assert box[2] == INTR.width - 1  # cut by the border
    assert np.linalg.norm(_projected_centre(pose, depth, box) - centre_xy) < 0.05
    # the same outline with its border end taken for the car's end
    cols, rows = footprint_samples_px(box, (INTR.width, INTR.height))
    outline, first, last = visible_outline_m(depth[np.ix_(rows, cols)] / 1000.0, cols, rows, INTR, pose, 7.1,
                                             (box[0] + box[2]) / 2.0, math.hypot(4.5, 1.8))
    assert (first, last) == (True, True)
    closed = footprint_centre_m(outline, pose[:2, 3], 4.5, 1.8, open_first=False, open_last=False)
    assert np.linalg.norm(closed - centre_xy) == pytest.approx(1.0, abs=0.05)


def test_the_l_shape_fit_finds_the_angle_of_two_perpendicular_faces():
    yaw = math.radians(20.0)
    along, across = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    side = [t * along for t in np.linspace(0.0, 4.5, 30)]
    end = [t * across for t in np.linspace(0.0, 1.8, 12)]
    assert l_shape_yaw_rad(np.array(side + end)) == pytest.approx(yaw, abs=1e-12)
    # the same shape turned by 90 degrees is the same rectangle
    assert l_shape_yaw_rad(np.array(side + end) @ np.array([[0.0, 1.0], [-1.0, 0.0]])) == pytest.approx(yaw, abs=1e-12)


def test_an_outline_too_short_for_an_end_or_a_side_is_not_trusted():
    """1.0 m of a face square to the ray: under 0.6 of a car's 1.8 m width (an end) and 0.5 of its 4.5 m length (a
    side). 1.8 m is an end: the centre half the car's length behind it."""
    line = np.column_stack([np.full(20, 10.0), np.linspace(-0.5, 0.5, 20)])
    assert footprint_centre_m(line, (0.0, 0.0), 4.5, 1.8) is None
    end = np.column_stack([np.full(20, 10.0), np.linspace(-0.9, 0.9, 20)])
    assert footprint_centre_m(end, (0.0, 0.0), 4.5, 1.8) == pytest.approx((12.25, 0.0), abs=1e-9)


def test_a_bus_side_cut_by_the_border_is_trusted_only_as_cut():
    """4 m of a 12 m x 2.55 m bus's side, square on, 10 m ahead: too long for an end (over 1.3 x 2.55 m = 3.3 m),
    too short for a whole side (under 6 m), so not trusted; cut by the image border at its last point (y = 2 m), it
    is a side going on past the border: the centre is 6 m from its first point (y = -2 m) and 1.275 m behind it."""
    side = np.column_stack([np.full(40, 10.0), np.linspace(-2.0, 2.0, 40)])
    assert footprint_centre_m(side, (0.0, 0.0), 12.0, 2.55) is None
    assert footprint_centre_m(side, (0.0, 0.0), 12.0, 2.55, open_last=True) == \
        pytest.approx((11.275, 4.0), abs=1e-9)


def test_footprint_samples_spread_over_the_widened_box_and_stay_in_the_image():
    # half the box's 2.6 px width past each side: 8.9 .. 14.1
    cols, rows = footprint_samples_px((10.2, 20.0, 12.8, 100.0), (100, 200))
    assert cols.tolist() == [9, 10, 11, 12, 13, 14]
    # 12 rows 80 / 11 px apart from 20 to 100, rounded half to even
    assert rows.tolist() == [20, 27, 35, 42, 49, 56, 64, 71, 78, 85, 93, 100]
    cols, rows = footprint_samples_px((-5.0, 0.0, 3.0, 5.0), (100, 200))  # -9 .. 7, clipped at 0
    assert cols.tolist() == [0, 1, 2, 3, 4, 5, 6, 7] and rows.tolist() == [0, 1, 2, 3, 4, 5]
    cols, _ = footprint_samples_px((90.0, 0.0, 98.0, 5.0), (100, 200))  # 86 .. 102, clipped at 99
    assert cols.tolist() == list(range(86, 100))
    empty = footprint_samples_px((5.0, 5.0, 4.0, 6.0), (100, 200))
    assert empty[0].size == 0 and empty[1].size == 0


@pytest.mark.parametrize("centre_xy, yaw_deg", [((12.0, 0.0), 0.0), ((6.0, 0.0), 0.0), ((15.0, 2.0), 30.0)])
def test_a_box_on_part_of_a_car_still_finds_its_centre(centre_xy, yaw_deg, monkeypatch):
    """A detector's box on 60% of a car's width (the right part; 1.7 boxes close cars so): the footprint grid
    reaches half the box's width past each side, and the outline grows over the rest of the car at the same depth,
    so the centre is found within 0.1 m. Without the margin the same box puts the centre 0.46, 0.58 and 0.88 m off
    (measured), and a box on 75% of the slanted car 1.9 m off."""
    import livemap.geometry

    pose = camera_pose((0.0, 0.0, 1.5), 0.0)
    yaw = math.radians(yaw_deg)
    depth = _render_depth_mm(pose, centre_xy, yaw)
    box = _box_px(pose, centre_xy, yaw)
    part = box.copy()
    part[0] = box[0] + 0.4 * (box[2] - box[0])
    assert np.linalg.norm(_projected_centre(pose, depth, part) - centre_xy) < 0.1
    monkeypatch.setattr(livemap.geometry, "FOOTPRINT_MARGIN_FRACTION", 0.0)
    assert np.linalg.norm(_projected_centre(pose, depth, part) - centre_xy) > 0.4
