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
    assert centre_offset_m(12.0, 2.55, 6.0, surface_angle_rad=0.0) < 2.55
    assert centre_offset_m(12.0, 2.55, 6.0) > 2.55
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
    assert math.degrees(angle) == pytest.approx(plane_deg, abs=1.5)


def test_surface_angle_needs_depth_on_both_sides():
    pose = camera_pose((0.0, 0.0, 1.5), 0.0)
    window = np.full((10, 12), 10.0)
    window[:, :4] = 0.0  # no valid depth in the left third
    assert math.isnan(surface_angle_rad(window, (300, 200), INTR, pose))
    assert math.isnan(surface_angle_rad(np.full((10, 2), 10.0), (300, 200), INTR, pose))
    assert surface_angle_rad(np.full((10, 12), 10.0), (364, 200), INTR, pose) == pytest.approx(0.0, abs=0.01)
