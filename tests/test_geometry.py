import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from livemap.geometry import (
    Intrinsics,
    box_corners_m,
    camera_pose,
    camera_to_pixel,
    camera_to_world,
    centre_offset_m,
    gl_projection_matrix,
    gl_view_matrix,
    pixel_to_camera,
    point_to_box_distance_m,
    robust_depth,
    surface_angle_rad,
    world_to_camera,
)

INTR = Intrinsics.from_horizontal_fov(741, 540, 54.04)


def test_paper_camera_intrinsics():
    assert INTR.fx == pytest.approx(726.6, abs=0.5)
    assert (INTR.cx, INTR.cy) == (370.0, 269.5)


def test_paper_formula_with_principal_point():
    # The paper: X = -d (v - cy) / f, Y = d (u - cx) / f, Z = d.
    p = pixel_to_camera(400.0, 200.0, 10.0, INTR)
    assert p == pytest.approx([-10.0 * (200.0 - 269.5) / INTR.fy, 10.0 * (400.0 - 370.0) / INTR.fx, 10.0])


def test_camera_pose_is_right_handed_and_looks_along_heading():
    m = camera_pose((5.0, -3.0, 1.5), math.radians(30.0))
    rot = m[:3, :3]
    assert np.allclose(rot.T @ rot, np.eye(3))
    assert np.linalg.det(rot) == pytest.approx(1.0)
    forward = camera_to_world([0.0, 0.0, 1.0], m) - m[:3, 3]
    assert forward == pytest.approx([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    up = camera_to_world([1.0, 0.0, 0.0], m) - m[:3, 3]
    assert up == pytest.approx([0.0, 0.0, 1.0])


@settings(max_examples=200, deadline=None)
@given(u=st.floats(0, 740), v=st.floats(0, 539), d=st.floats(0.2, 80), yaw=st.floats(-math.pi, math.pi),
       pitch=st.floats(-0.3, 0.3), x=st.floats(-500, 500), y=st.floats(-500, 500))
def test_pixel_world_round_trip(u, v, d, yaw, pitch, x, y):
    m = camera_pose((x, y, 1.5), yaw, pitch)
    world = camera_to_world(pixel_to_camera(u, v, d, INTR), m)
    u2, v2, d2 = camera_to_pixel(world_to_camera(world, m), INTR)
    assert (float(u2), float(v2), float(d2)) == pytest.approx((u, v, d), abs=1e-6)


def test_opengl_matrices_agree_with_camera_to_pixel():
    m = camera_pose((1.0, 2.0, 1.5), 0.7, 0.05)
    rng = np.random.default_rng(0)
    p_cam = np.stack([rng.uniform(-3, 3, 50), rng.uniform(-8, 8, 50), rng.uniform(1, 60, 50)], axis=1)
    world = camera_to_world(p_cam, m)
    clip = (gl_projection_matrix(INTR, 0.1, 500.0) @ gl_view_matrix(m) @ np.c_[world, np.ones(50)].T).T
    ndc = clip[:, :3] / clip[:, 3:4]
    u_gl = (ndc[:, 0] + 1.0) / 2.0 * INTR.width - 0.5
    v_gl = INTR.height - (ndc[:, 1] + 1.0) / 2.0 * INTR.height - 0.5
    u, v, _ = camera_to_pixel(p_cam, INTR)
    assert np.allclose(u_gl, u, atol=1e-6) and np.allclose(v_gl, v, atol=1e-6)


def test_robust_depth_uniform_and_seeded():
    depth = np.full((100, 100), 12.5, np.float32)
    assert robust_depth(depth, (20, 20, 60, 60), seed=1) == pytest.approx(12.5)
    noisy = depth + np.random.default_rng(0).normal(0, 0.5, depth.shape).astype(np.float32)
    assert robust_depth(noisy, (20, 20, 60, 60), seed=3) == robust_depth(noisy, (20, 20, 60, 60), seed=3)


def test_robust_depth_ignores_invalid_pixels():
    depth = np.full((100, 100), 8.0, np.float32)
    depth[::2, ::2] = 0.0  # a quarter of the pixels invalid
    assert robust_depth(depth, (30, 30, 70, 70), seed=0) == pytest.approx(8.0)
    # Squares of invalid pixels only are skipped, not averaged in as zeros.
    depth = np.full((100, 100), 8.0, np.float32)
    depth[:, 45:50] = 0.0
    assert robust_depth(depth, (30, 30, 70, 70), seed=0) == pytest.approx(8.0)


def test_robust_depth_all_invalid_is_nan_and_bad_boxes_are_nan():
    assert math.isnan(robust_depth(np.zeros((50, 50), np.float32), (10, 10, 30, 30), seed=0))
    assert math.isnan(robust_depth(np.ones((50, 50), np.float32), (30, 10, 10, 30), seed=0))
    assert math.isnan(robust_depth(np.ones((50, 50), np.float32), (float("nan"), 10, 20, 30), seed=0))


def test_robust_depth_box_at_the_border_stays_inside_the_image():
    depth = np.full((50, 60), 3.0, np.float32)
    assert robust_depth(depth, (55, 45, 59, 49), seed=0) == pytest.approx(3.0)
    assert robust_depth(depth, (-10, -10, 2, 2), seed=0) == pytest.approx(3.0)


def test_point_to_box_distance():
    assert point_to_box_distance_m((0.0, 0.0, 0.5), (0, 0, 0.5), (4, 2, 1), 0.0) == 0.0
    assert point_to_box_distance_m((3.0, 0.0, 0.5), (0, 0, 0.5), (4, 2, 1), 0.0) == pytest.approx(1.0)
    # Rotated 90 degrees: the length now lies along y.
    assert point_to_box_distance_m((0.0, 1.9, 0.5), (0, 0, 0.5), (4, 2, 1), math.pi / 2) == 0.0
    corners = box_corners_m((1, 2, 3), (4, 2, 1), 0.3)
    assert all(point_to_box_distance_m(c, (1, 2, 3), (4, 2, 1), 0.3) < 1e-9 for c in corners)


def test_intrinsics_validation():
    with pytest.raises(ValueError, match="fx"):
        Intrinsics.from_dict({"fy": 1, "cx": 1, "cy": 1, "width": 2, "height": 2})
    with pytest.raises(ValueError, match="positive"):
        Intrinsics.from_dict({"fx": -1, "fy": 1, "cx": 1, "cy": 1, "width": 2, "height": 2})


@settings(max_examples=150, deadline=None)
@given(u0=st.floats(-20, 760), v0=st.floats(-20, 560), w=st.floats(0, 300), h=st.floats(0, 300),
       seed=st.integers(0, 2**31 - 1))
def test_robust_depth_on_its_window_equals_the_whole_image(u0, v0, w, h, seed):
    """Partition point 1 ships only the depth window: the edge must get exactly the same depth."""
    from livemap.geometry import robust_depth_window

    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 60.0, (540, 741)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    box = (u0, v0, u0 + w, v0 + h)
    c0, r0, c1, r1 = robust_depth_window(box, (741, 540))
    whole = robust_depth(depth, box, seed=[seed, 3])
    window = robust_depth(depth[r0:r1, c0:c1], box, seed=[seed, 3], origin_px=(c0, r0), image_size=(741, 540))
    assert (math.isnan(whole) and math.isnan(window)) or whole == window


def _reach_m(length_m, width_m, phi_rad):
    """Where the ray through a box's centre at ``phi`` to its length enters its footprint."""
    return min(width_m / 2 / max(math.sin(phi_rad), 1e-12), length_m / 2 / max(math.cos(phi_rad), 1e-12))


@pytest.mark.parametrize("phi_deg", [0, 5, 45, 70, 90])
def test_centre_offset_of_a_whole_bus_follows_the_ray_through_its_centre(phi_deg):
    length, width, phi = 12.0, 2.55, math.radians(phi_deg)
    shown = length * math.sin(phi) + width * math.cos(phi)
    side = length * math.sin(phi) >= width * math.cos(phi)
    angle = math.pi / 2 - phi if side else phi
    assert centre_offset_m(length, width, shown, angle) == pytest.approx(_reach_m(length, width, phi), rel=0.1)


def test_centre_offset_keeps_half_a_bus_seen_side_on_inside_the_bus():
    # Half a bus side-on (occluded, at the image border, or a detector's box on half of it) shows 6 m, as a
    # whole bus at a slant does; its surface, square to the ray, is what says it is the side: the point must
    # stay within the bus's 2.55 m width (it was moved 6 m, through the bus and beyond, before the angle).
    # Measured: 2.372 m with the angle, within the 2.55 m width; 2.750 m without it. (The geometry alone says
    # 1.275 m for the side seen square-on and 4.29 m for a whole bus at the 17.3 degrees that shows 6 m; the
    # weighing over angles blends the two.)
    assert centre_offset_m(12.0, 2.55, 6.0, surface_angle_rad=0.0) == pytest.approx(2.372, abs=0.01)
    assert centre_offset_m(12.0, 2.55, 6.0) == pytest.approx(2.750, abs=0.01)
    assert centre_offset_m(12.0, 2.55, 2.55, surface_angle_rad=0.0) == pytest.approx(6.0, abs=0.5)  # end-on


def test_centre_offset_of_a_round_object_is_its_radius():
    assert centre_offset_m(0.4, 0.4, 0.4, surface_angle_rad=0.3) == pytest.approx(0.2, abs=0.02)


def _plane_depth_window(cam_to_world, intrinsics, point_m, along_m, box):
    """Axial depth of the pixels of ``box`` (c0, r0, c1, r1) looking at the vertical plane through
    ``point_m`` spanned by the horizontal ``along_m`` and the vertical."""
    c0, r0, c1, r1 = box
    u, v = np.meshgrid(np.arange(c0, c1, dtype=float), np.arange(r0, r1, dtype=float))
    rays = camera_to_world(pixel_to_camera(u, v, 1.0, intrinsics), cam_to_world) - cam_to_world[:3, 3]
    normal = np.cross(np.append(np.asarray(along_m, float), 0.0), [0.0, 0.0, 1.0])
    t = (np.asarray(point_m) - cam_to_world[:3, 3]) @ normal / (rays @ normal)
    return t  # rays have axial depth 1, so the ray parameter is the axial depth


@pytest.mark.parametrize("yaw_deg,plane_deg", [(0, 0), (0, 30), (20, 60), (-35, 80), (90, 15)])
def test_surface_angle_of_a_plane_against_the_square_to_the_ray(yaw_deg, plane_deg):
    pose = camera_pose((1.0, -2.0, 1.5), math.radians(yaw_deg))
    heading = np.array([math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))])
    centre = np.append(pose[:2, 3] + 15.0 * heading, 1.5)  # 15 m ahead, on the optical axis
    square = np.array([-heading[1], heading[0]])  # square to the ray through the image centre
    c, s = math.cos(math.radians(plane_deg)), math.sin(math.radians(plane_deg))
    along = c * square + s * heading
    box = (350, 255, 391, 285)
    window = _plane_depth_window(pose, INTR, centre, along, box)
    angle = surface_angle_rad(window, box[:2], INTR, pose)
    # Measured: within 0.12 degrees (the angle is taken against the ray to the two thirds' midpoint, a little
    # off the optical axis where the plane is placed).
    assert math.degrees(angle) == pytest.approx(plane_deg, abs=0.2)


def test_surface_angle_needs_depth_on_both_sides():
    pose = camera_pose((0.0, 0.0, 1.5), 0.0)
    window = np.full((10, 12), 10.0)
    window[:, :4] = 0.0  # no valid depth in the left third
    assert math.isnan(surface_angle_rad(window, (300, 200), INTR, pose))
    assert math.isnan(surface_angle_rad(np.full((10, 2), 10.0), (300, 200), INTR, pose))
    assert math.isnan(surface_angle_rad(np.full(12, 10.0), (300, 200), INTR, pose))  # not a 2-D window
    assert math.isnan(surface_angle_rad(np.zeros((0, 12)), (300, 200), INTR, pose))
    assert surface_angle_rad(np.full((10, 12), 10.0), (364, 200), INTR, pose) == pytest.approx(0.0, abs=0.01)


# ------------------------------------------------------------------ exact, hand-computed expectations

# fx = 100, fy = 200 (non-square pixels, so that a swapped fx/fy shows), principal point off the centre.
SIMPLE = Intrinsics(fx=100.0, fy=200.0, cx=50.0, cy=40.0, width=101, height=81)


def test_pixel_to_camera_on_hand_computed_points():
    # (u, v) = (70, 20) at d = 10: X = -10 (20 - 40) / 200 = 1 (up), Y = 10 (70 - 50) / 100 = 2 (right).
    assert pixel_to_camera(70.0, 20.0, 10.0, SIMPLE).tolist() == [1.0, 2.0, 10.0]
    # The principal point is on the optical axis; below and left of it is down and left.
    assert pixel_to_camera(50.0, 40.0, 7.0, SIMPLE).tolist() == [0.0, 0.0, 7.0]
    assert pixel_to_camera(30.0, 80.0, 5.0, SIMPLE).tolist() == [-1.0, -1.0, 5.0]
    u, v, d = camera_to_pixel([1.0, 2.0, 10.0], SIMPLE)
    assert (float(u), float(v), float(d)) == (70.0, 20.0, 10.0)
    assert float(camera_to_pixel([0.0, 1.0, -2.0], SIMPLE)[2]) == -2.0  # behind the camera: depth <= 0


def test_camera_to_world_on_hand_computed_poses():
    p_cam = [1.0, 2.0, 10.0]  # 1 m up, 2 m right, 10 m ahead
    # Heading east (yaw 0): forward +x, right -y (south), up +z.
    east = camera_pose((5.0, -3.0, 1.5), 0.0)
    assert east[:3, :3].tolist() == [[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]
    assert camera_to_world(p_cam, east) == pytest.approx([15.0, -5.0, 2.5], abs=1e-12)
    # Heading north (yaw 90 degrees): forward +y, right +x (east).
    north = camera_pose((5.0, -3.0, 1.5), math.pi / 2)
    assert camera_to_world(p_cam, north) == pytest.approx([7.0, 7.0, 2.5], abs=1e-12)
    # Heading east tilted up 30 degrees: forward (cos 30, 0, sin 30), up (-sin 30, 0, cos 30).
    tilted = camera_pose((5.0, -3.0, 1.5), 0.0, math.radians(30.0))
    s3 = math.sqrt(3.0)
    expected = [5.0 - 0.5 + 10.0 * s3 / 2, -3.0 - 2.0, 1.5 + s3 / 2 + 10.0 * 0.5]
    assert camera_to_world(p_cam, tilted) == pytest.approx(expected, abs=1e-12)
    assert world_to_camera(expected, tilted) == pytest.approx(p_cam, abs=1e-12)
    # A pixel all the way to the world: (70, 20) at 10 m from the northbound camera.
    assert camera_to_world(pixel_to_camera(70.0, 20.0, 10.0, SIMPLE), north) == pytest.approx([7.0, 7.0, 2.5])


def test_intrinsics_from_a_ninety_degree_field_of_view():
    intr = Intrinsics.from_horizontal_fov(200, 100, 90.0)
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == pytest.approx((100.0, 100.0, 99.5, 49.5))


class _PlacedSquares(np.random.Generator):
    """A generator whose draws are chosen square centres, so that a test decides where ``robust_depth``'s
    squares fall and computes the answer by hand. ``robust_depth`` draws the centres' u and v, each with one
    ``uniform(low, high, n)`` over a range centred on the box's centre; the range's centre says which axis
    is asked for (the box is not square about its centre, so u and v differ). The ranges must be the
    documented ones, ``spread`` times the box's half-size (at least 1 px) either side of its centre, given
    here as ``half_px`` (u, v), and every centre must lie in them."""

    def __init__(self, box, centres, half_px):
        super().__init__(np.random.PCG64(0))
        u0, v0, u1, v1 = box
        self.box_centre = ((u0 + u1) / 2.0, (v0 + v1) / 2.0)
        assert self.box_centre[0] != self.box_centre[1]
        self.centres = np.asarray(centres, np.float64).reshape(-1, 2)
        self.half_px = half_px

    def uniform(self, low=0.0, high=1.0, size=None):
        axis = self.box_centre.index((low + high) / 2.0)
        centre, half = self.box_centre[axis], self.half_px[axis]
        assert (low, high) == (centre - half, centre + half), (axis, low, high)
        values = self.centres[:, axis].copy()
        assert size == len(values) and np.all((values >= low) & (values <= high)), (low, high, values)
        return values


# Box (10, 20)-(50, 60): centre (30, 40), half-size 20 px; with spread 1 the centres may lie anywhere in the
# box, and a 4-pixel square centred on integer (u, v) covers columns u-2..u+1 and rows v-2..v+1.
BOX = (10, 20, 50, 60)


def _paint(depth, centre, values):
    """Set the 4x4 square around ``centre`` to ``values`` (row-major, 16 of them, or one for all)."""
    u, v = centre
    depth[v - 2:v + 2, u - 2:u + 2] = np.asarray(values, np.float32).reshape(-1, 4) if np.size(values) > 1 \
        else values


def _depth_of_squares(depth, centres, **kwargs):
    return robust_depth(depth, BOX, seed=_PlacedSquares(BOX, centres, (20.0, 20.0)), n_squares=len(centres),
                        spread=1.0, **kwargs)


def test_robust_depth_drops_the_largest_and_smallest_square():
    depth = np.full((80, 80), 50.0, np.float32)
    centres = [(14, 24), (22, 24), (30, 24), (38, 24), (46, 24)]
    for centre, d in zip(centres, [3.0, 10.0, 11.0, 12.0, 40.0]):  # a near occluder and a see-through
        _paint(depth, centre, d)
    # Sorted 3, 10, 11, 12, 40: the mean of 10, 11, 12 (all five: 15.2).
    assert _depth_of_squares(depth, centres) == 11.0
    # Two squares are too few to trim: their mean.
    assert _depth_of_squares(depth, centres[:2]) == (3.0 + 10.0) / 2


def test_robust_depth_takes_each_squares_lower_median():
    depth = np.full((80, 80), 50.0, np.float32)
    checker = np.where((np.arange(16) // 4 + np.arange(16)) % 2 == 0, 6.0, 30.0)  # 8 at 6 m, 8 at 30 m
    _paint(depth, (30, 40), checker)
    # The lower median of 8 x 6 m and 8 x 30 m is the nearer surface, 6 m (the mean and the median: 18 m).
    assert _depth_of_squares(depth, [(30, 40)]) == 6.0
    # 7 at 6 m, 9 at 30 m: the 8th smallest of 16 is 30 m (a median, not the minimum).
    _paint(depth, (30, 40), [6.0] * 7 + [30.0] * 9)
    assert _depth_of_squares(depth, [(30, 40)]) == 30.0
    # Invalid pixels (0, NaN, inf) are left out: the lower median of the 10 valid ones, the 5th smallest.
    values = [0.0] * 4 + [math.nan, math.inf] + [100.0, 4.0, 100.0, 5.0, 6.0, 100.0, 7.0, 8.0, 9.0, 100.0]
    _paint(depth, (30, 40), values)
    assert _depth_of_squares(depth, [(30, 40)]) == 8.0  # 4 5 6 7 [8] 9 100 100 100 100


def test_robust_depth_trims_the_lower_medians_of_the_valid_squares():
    depth = np.full((80, 80), 50.0, np.float32)
    centres = [(14, 30), (22, 30), (30, 30), (38, 30)]
    _paint(depth, centres[0], np.where(np.arange(16) % 2 == 0, 6.0, 30.0))  # lower median 6 (mean 18)
    _paint(depth, centres[1], 9.0)
    _paint(depth, centres[2], [7.0] * 9 + [45.0] * 7)  # lower median 7 (mean 23.625)
    _paint(depth, centres[3], 0.0)  # no valid pixel: left out, not a zero
    # Square depths 6, 9, 7 (the fourth left out): sorted 6, 7, 9, trimmed to 7. With means instead of
    # lower medians: 9, 18, 23.625 -> 18; untrimmed: 7.33; the empty square as 0: 0, 6, 7, 9 -> 6.5.
    assert _depth_of_squares(depth, centres) == 7.0


def test_robust_depth_squares_shrink_to_a_quarter_of_a_small_box():
    # A box 7 px wide (8 columns) gets 2-pixel squares: a 4-pixel one would reach the background around
    # the object's 2x2 core.
    box = (30, 30, 37, 36)  # centre (33.5, 33); spread 0.25 of 3.5 and 3 px is under 1 px: 1 px either side
    depth = np.full((60, 60), 40.0, np.float32)
    depth[31:35, 32:36] = 20.0
    depth[32:34, 33:35] = 5.0  # the 2x2 square centred on (34, 33): columns 33, 34 and rows 32, 33
    assert robust_depth(depth, box, seed=_PlacedSquares(box, [(34.0, 33.0)], (1.0, 1.0)), n_squares=1) == 5.0
    # spread 0.5: 1.75 and 1.5 px either side.
    assert robust_depth(depth, box, seed=_PlacedSquares(box, [(34.0, 33.0)], (1.75, 1.5)), n_squares=1,
                        spread=0.5) == 5.0


@settings(max_examples=40, deadline=None)
@given(u0=st.floats(0, 700), v0=st.floats(0, 500), w=st.floats(12, 200), h=st.floats(12, 200),
       seed=st.integers(0, 2**31 - 1))
def test_robust_depth_ignores_see_through_pixels_wherever_the_squares_fall(u0, v0, w, h, seed):
    """A surface at 5 m with a 100 m see-through pixel every 3 px in both directions: every 4x4 square
    holds 1 to 4 of them, fewer than half its 16 pixels, so each square's lower median is the surface (a
    square's mean would be at least 5 + 95/16 m). Boxes at least 12 px a side get the full 4 px squares."""
    depth = np.full((540, 741), 5.0, np.float32)
    depth[::3, ::3] = 100.0
    assert robust_depth(depth, (u0, v0, min(u0 + w, 740), min(v0 + h, 539)), seed=seed) == 5.0


def test_centre_offset_of_a_wall_seen_square_on_is_half_its_thickness():
    # A 12 m x 0.1 m wall, all of it in the box, its surface square to the ray: the ray crosses the
    # thickness square-on, so the centre lies 0.05 m behind the surface. The angle's spread (0.1 rad) lets
    # in angles up to ~0.2 rad off square, where the ray crosses 0.05 / cos(0.2) = 0.051 m.
    assert centre_offset_m(12.0, 0.1, 12.0, surface_angle_rad=0.0) == pytest.approx(0.05, abs=0.0011)
    # A 1 m square pillar face-on: half its side.
    assert centre_offset_m(1.0, 1.0, 1.0, surface_angle_rad=0.0) == pytest.approx(0.5, abs=0.011)


def test_surface_angle_of_a_plane_square_to_the_optical_axis_seen_off_axis():
    """A constant axial depth is a plane square to the optical axis; seen off-axis, the ray to it is
    ``atan(Y / Z)`` off the axis, and that is the angle between the plane and the plane square to the ray.

    Window columns 80..91 (thirds of 4): the left third's centre at u = 81.5, the right's at 89.5; at
    10 m, Y = 10 (u - 50) / 100 = 3.15 and 3.95 m, so the ray to their midpoint has Y / Z = 3.55 / 10."""
    pose = camera_pose((2.0, 1.0, 1.5), math.radians(25.0))
    window = np.full((6, 12), 10.0)
    window[:, 0] = 0.0  # invalid pixels in a third are left out of its median
    window[2, 10] = 30.0  # so is one outlier
    assert surface_angle_rad(window, (80, 37), SIMPLE, pose) == pytest.approx(math.atan(0.355), abs=1e-9)


def test_robust_depth_window_on_hand_computed_boxes():
    from livemap.geometry import robust_depth_window

    # Box (10, 20)-(50, 60), spread 0.25: centres within 5 px of (30, 40); 4 px squares start at
    # round(centre - 2), so columns 23..36 and rows 33..46 (end-exclusive 37, 47).
    assert robust_depth_window(BOX, (80, 80)) == (23, 33, 37, 47)
    # Off the image's top-left corner: a 12 px box gets 3 px squares (13 / 4), clipped to the image.
    assert robust_depth_window((-10, -10, 2, 2), (60, 50)) == (0, 0, 3, 3)
    # A 5 px box gets 1 px squares, centres within 1 px of (57, 47): floor(57 - 1 - 0.5) = 55 to
    # ceil(57 + 1 - 0.5) = 58, end-exclusive 59.
    assert robust_depth_window((55, 45, 59, 49), (60, 50)) == (55, 45, 59, 49)
    # Over the bottom-right corner: centres within 2.5 px of (60, 50), 4 px squares, clipped to the image.
    assert robust_depth_window((50, 40, 70, 60), (60, 50)) == (55, 45, 60, 50)
    assert robust_depth_window((30, 10, 10, 30), (60, 50)) == (0, 0, 0, 0)  # not a box


@pytest.mark.parametrize("box, centre, half_px, squares", [
    # 10 x 20 px: squares of round(11 / 4) = 3 px; centred on (35.5, 40.5) one starts at column
    # round(35.5 - 1.5) = 34 and row 39. (Row, column) of a 2 px square there: (40, 34); of a 4 px: (38, 34).
    ((30, 30, 40, 50), (35.5, 40.5), (1.25, 2.5), {3: (39, 34), 2: (40, 34), 4: (38, 34)}),
    # 20 x 10 px: the same with rows and columns swapped.
    ((30, 30, 50, 40), (40.5, 35.5), (2.5, 1.25), {3: (34, 39), 2: (34, 40), 4: (34, 38)}),
])
def test_robust_depth_square_side_is_a_quarter_of_the_boxs_smaller_side(box, centre, half_px, squares):
    # Every pixel a different depth, so the lower median says which pixels the square covered.
    depth = np.random.default_rng(6).permutation(80 * 80).reshape(80, 80) + 1.0

    def lower_median(side):
        r0, c0 = squares[side]
        return np.sort(depth[r0:r0 + side, c0:c0 + side].ravel())[(side * side - 1) // 2]

    assert lower_median(3) not in (lower_median(2), lower_median(4))  # so the answer tells the sides apart
    assert robust_depth(depth, box, seed=_PlacedSquares(box, [centre], half_px), n_squares=1) == lower_median(3)


def test_robust_depth_at_the_far_edges_and_on_a_one_pixel_box():
    depth = np.full((50, 60), 3.0, np.float32)
    depth[:, 59] = 4.0  # the last column
    # A box hanging over the right edge: its squares are pushed back onto the last columns, not dropped.
    assert robust_depth(depth, (58, 10, 70, 30), seed=0) == 4.0  # 3 px squares clipped to column 59
    assert robust_depth(depth, (10, 48, 30, 60), seed=0) == 3.0  # over the bottom edge
    assert robust_depth(depth, (20, 20, 20, 20), seed=0) == 3.0  # one pixel is a box, u1 = u0


def test_robust_depth_on_a_window_without_an_image_size_ends_the_image_at_the_window():
    rng = np.random.default_rng(4)
    whole = rng.uniform(1.0, 30.0, (50, 60))
    box = (35, 30, 59, 49)  # reaching the bottom-right corner
    expected = robust_depth(whole, box, seed=9)
    assert robust_depth(whole[20:, 10:], box, seed=9, origin_px=(10, 20)) == expected


def test_surface_angle_of_the_narrowest_window_and_from_a_pitched_camera():
    # One row, three columns: thirds of one pixel at u = 80 and 82, their midpoint at Y / Z = 0.31.
    level = camera_pose((0.0, 0.0, 1.5), 0.0)
    assert surface_angle_rad(np.full((1, 3), 10.0), (80, 40), SIMPLE, level) == pytest.approx(math.atan(0.31))
    # Pitched up 0.3 rad, a window centred on the principal row (rows 37..43: v = 40 = cy, so X = 0): the
    # points lie Z cos(0.3) ahead horizontally, the ray to their midpoint atan(3.55 / (10 cos 0.3)) off.
    pitched = camera_pose((0.0, 0.0, 1.5), 0.4, 0.3)
    got = surface_angle_rad(np.full((7, 12), 10.0), (80, 37), SIMPLE, pitched)
    assert got == pytest.approx(math.atan(3.55 / (10.0 * math.cos(0.3))), abs=1e-9)
