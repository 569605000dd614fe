"""Exact expectations for livemap.geometry that its other tests leave open (mutation testing, issue 25): the
intrinsics' checks at their boundaries, the OpenGL projection entry by entry, a box's corners, the robust depth
window of a box outside the image, and the heading of a camera away from the origin."""

import math

import numpy as np
import pytest

from livemap.geometry import (Intrinsics, box_corners_m, camera_ground_pose, camera_pose, gl_projection_matrix,
                              point_to_box_distance_m, robust_depth_window)


def test_intrinsics_round_trip_through_a_dict_field_by_field():
    intr = Intrinsics(fx=500.5, fy=480.25, cx=319.5, cy=239.75, width=640, height=480)
    assert intr.as_dict() == {"fx": 500.5, "fy": 480.25, "cx": 319.5, "cy": 239.75, "width": 640, "height": 480}
    back = Intrinsics.from_dict({"fx": "500.5", "fy": 480.25, "cx": 319.5, "cy": "239.75", "width": "640",
                                 "height": 480.0})
    assert back == intr and (type(back.width), type(back.height), type(back.cx)) == (int, int, float)


@pytest.mark.parametrize("key", ["fx", "fy", "width", "height"])
def test_intrinsics_from_dict_rejects_zero_and_takes_the_smallest_positive_value(key):
    base = {"fx": 500.0, "fy": 500.0, "cx": 0.0, "cy": 0.0, "width": 4, "height": 3}
    with pytest.raises(ValueError, match="positive focal lengths and size"):
        Intrinsics.from_dict({**base, key: 0})
    smallest = 0.5 if key in ("fx", "fy") else 1
    assert getattr(Intrinsics.from_dict({**base, key: smallest}), key) == smallest


def test_intrinsics_from_horizontal_fov_exact_values_and_its_open_interval():
    intr = Intrinsics.from_horizontal_fov(640, 480, 60.0)
    fx = 320.0 / math.tan(math.radians(30.0))  # 554.256...
    assert intr == Intrinsics(fx=fx, fy=fx, cx=319.5, cy=239.5, width=640, height=480)
    assert (type(intr.width), type(intr.height)) == (int, int)
    assert Intrinsics.from_horizontal_fov(640, 480, 0.5).fx == pytest.approx(320.0 / math.tan(math.radians(0.25)))
    for bad in (0.0, 180.0):
        with pytest.raises(ValueError) as exc:
            Intrinsics.from_horizontal_fov(640, 480, bad)
        assert str(exc.value) == f"horizontal field of view must be in (0, 180) degrees, got {bad}"


def test_gl_projection_matrix_entry_by_entry():
    # off-centre principal point, non-square pixels: every entry differs from its neighbours
    intr = Intrinsics(fx=100.0, fy=80.0, cx=30.0, cy=20.0, width=100, height=60)
    expected = np.array([
        [2.0 * 100.0 / 100.0, 0.0, 1.0 - 2.0 * 30.5 / 100.0, 0.0],
        [0.0, 2.0 * 80.0 / 60.0, 2.0 * 20.5 / 60.0 - 1.0, 0.0],
        [0.0, 0.0, -102.0 / 100.0, -2.0 * 101.0 * 1.0 / 100.0],
        [0.0, 0.0, -1.0, 0.0]])
    np.testing.assert_allclose(gl_projection_matrix(intr, 1.0, 101.0), expected, rtol=1e-12, atol=0)


def test_gl_projection_puts_near_and_far_at_the_depth_range_ends():
    intr = Intrinsics(fx=100.0, fy=80.0, cx=30.0, cy=20.0, width=100, height=60)
    p = gl_projection_matrix(intr, 0.5, 40.0)
    for z_m, ndc_z in ((0.5, -1.0), (40.0, 1.0)):
        clip = p @ np.array([0.0, 0.0, -z_m, 1.0])  # OpenGL eye: the camera looks along -z
        assert clip[2] / clip[3] == pytest.approx(ndc_z, abs=1e-12)


def test_box_corners_are_each_sign_combination_of_the_half_sizes_rotated_and_moved():
    corners = box_corners_m([10.0, 20.0, 1.0], (4.0, 2.0, 1.5), 0.0)
    expected = [[10 + sx * 2.0, 20 + sy * 1.0, 1 + sz * 0.75] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    np.testing.assert_allclose(corners, expected, rtol=0, atol=1e-12)
    # a quarter turn: the length lies along y
    turned = box_corners_m([0.0, 0.0, 0.0], (4.0, 2.0, 1.5), math.pi / 2)
    expected = [[-sy * 1.0, sx * 2.0, sz * 0.75] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    np.testing.assert_allclose(turned, expected, rtol=0, atol=1e-12)


def test_point_to_box_distance_subtracts_as_floats_unsigned_inputs_do_not_wrap():
    point = np.array([1, 0, 0], dtype=np.uint8)
    centre = np.array([7, 0, 0], dtype=np.uint8)
    size = np.array([2, 2, 2], dtype=np.uint8)
    # 6 m from the centre along x, the face 1 m from it: 5 m (uint8 arithmetic would give 1 - 7 = 250)
    assert point_to_box_distance_m(point, centre, size, 0.0) == pytest.approx(5.0, abs=1e-12)
    assert point_to_box_distance_m(centre, point, size, 0.0) == pytest.approx(5.0, abs=1e-12)


@pytest.mark.parametrize("box, expected", [
    # right of a 100 x 50 image: the window is the last column, rows 15..24
    ((150, 10, 170, 30), (99, 15, 100, 25)),
    # below it: the last row, columns 15..24
    ((10, 150, 30, 170), (15, 49, 25, 50)),
    # a 1-pixel square (box 2 px wide) past the right and bottom edges: ends at the image's last pixel
    ((120, 60, 121, 61), (99, 49, 100, 50)),
])
def test_robust_depth_window_of_a_box_outside_the_image_is_clipped_to_its_last_pixel(box, expected):
    assert robust_depth_window(box, (100, 50)) == expected


def test_camera_ground_pose_heading_is_the_optical_axis_wherever_the_camera_is():
    pose = camera_pose([30.0, -12.0, 1.5], 0.7, pitch_rad=-0.1)
    (x_m, y_m), heading_rad = camera_ground_pose(pose)
    assert (x_m, y_m) == (30.0, -12.0)
    assert heading_rad == pytest.approx(0.7, abs=1e-12)
