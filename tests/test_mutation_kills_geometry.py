"""Exact expectations for livemap.geometry that its other tests leave open (mutation testing, issue 25): the
intrinsics' checks at their boundaries, the OpenGL projection entry by entry, a box's corners, the robust depth
window of a box outside the image, a camera's heading away from the origin, robust depth at the image's corner
and on a large square, the surface angle of a near window, and the centre offset against the docstring's sum."""

import math

import numpy as np
import pytest

from livemap.geometry import (Intrinsics, box_corners_m, camera_ground_pose, camera_pose, camera_to_pixel,
                              camera_to_world, centre_offset_m, pixel_to_camera, world_to_camera,
                              gl_projection_matrix, point_to_box_distance_m, robust_depth, robust_depth_window,
                              surface_angle_rad)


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


def test_robust_depth_reads_the_first_row_and_column_and_depths_below_one_metre():
    # Only pixel (0, 0) has a depth, 0.5 m: a box in the image's corner must find it (squares are clipped to
    # the image at 0, and a valid depth is any depth > 0).
    depth = np.zeros((8, 8))
    depth[0, 0] = 0.5
    assert robust_depth(depth, (0, 0, 1, 1), seed=0) == 0.5


def test_robust_depth_takes_ten_squares_by_default():
    depth = np.arange(1.0, 1.0 + 64 * 64).reshape(64, 64)  # every pixel a different depth
    box = (8, 8, 55, 55)
    assert robust_depth(depth, box, seed=4) == robust_depth(depth, box, seed=4, n_squares=10)
    assert robust_depth(depth, box, seed=4) != robust_depth(depth, box, seed=4, n_squares=11)


def test_robust_depth_square_value_is_the_lower_median_of_a_large_square():
    # A 31 x 31 square (961 pixels) around the centre of a 124-pixel box: with spread 0.01 its first column is
    # 61, 62 or 63, so every square holds the 29 x 29 block [63, 92) and 120 pixels of the constant 5 m around
    # it. Its lower median is the block's 481st smallest depth whichever square is drawn.
    rng = np.random.default_rng(11)
    depth = np.full((160, 160), 5.0)
    block = rng.permutation(np.linspace(1.0, 2.0, 29 * 29)).reshape(29, 29)
    depth[63:92, 63:92] = block
    expected = float(np.sort(block.ravel())[480])
    for seed in range(5):
        assert robust_depth(depth, (16, 16, 139, 139), seed, n_squares=1, square_px=31, spread=0.01) == expected


def test_robust_depth_rejects_a_non_image_naming_its_shape():
    with pytest.raises(ValueError) as exc:
        robust_depth(np.zeros(3), (0, 0, 1, 1), seed=0)
    assert str(exc.value) == "depth must be a 2-D image, got shape (3,)"


def test_surface_angle_of_a_window_nearer_than_one_metre():
    # A camera at the origin looking along +x; the window's thirds are single columns u = 10 and 12 on the
    # row of the principal point (cx = 11, fx = 2): world points (d0, d0 / 2) and (d1, -d1 / 2).
    intr = Intrinsics(fx=2.0, fy=2.0, cx=11.0, cy=5.0, width=30, height=11)
    pose = camera_pose([0.0, 0.0, 0.0], 0.0)
    # 0.5 m both: the surface is square to the ray
    assert surface_angle_rad(np.array([[0.5, 7.0, 0.5]]), (10, 5), intr, pose) == pytest.approx(0.0, abs=1e-12)
    # 0.5 m and 0.9 m: along (0.4, -0.7), ray to the midpoint (0.7, -0.1)
    along, ray = np.array([0.4, -0.7]), np.array([0.7, -0.1])
    expected = math.asin(abs(along @ ray) / (np.linalg.norm(along) * np.linalg.norm(ray)))
    assert surface_angle_rad(np.array([[0.5, 7.0, 0.9]]), (10, 5), intr, pose) == pytest.approx(expected, abs=1e-12)


def _centre_offset_by_hand(length_m, width_m, apparent_width_m):
    """The docstring's weighted mean over the angles 0, 1, ..., 90 degrees (no surface angle)."""
    total = weight_sum = 0.0
    shown_all = [length_m * math.sin(math.radians(k)) + width_m * math.cos(math.radians(k)) for k in range(91)]
    apparent = min(max(apparent_width_m, min(shown_all)), max(shown_all))
    for k, shown in enumerate(shown_all):
        phi = math.radians(k)
        reach = width_m / 2 / math.sin(phi) if k else math.inf
        reach = min(reach, length_m / 2 / math.cos(phi)) if k < 90 else reach
        fraction = 0.08 if shown < apparent else 0.3
        weight = math.exp(-0.5 * ((shown - apparent) / (fraction * (max(length_m, width_m) + 1e-6))) ** 2)
        total, weight_sum = total + weight * reach, weight_sum + weight
    return total / weight_sum


@pytest.mark.parametrize("apparent_width_m", [1.8, 3.0, 4.0])
def test_centre_offset_is_the_weighted_mean_over_one_degree_steps(apparent_width_m):
    got = centre_offset_m(4.5, 1.8, apparent_width_m)
    assert got == pytest.approx(_centre_offset_by_hand(4.5, 1.8, apparent_width_m), rel=1e-12)


def test_centre_offset_clips_the_apparent_width_to_what_the_box_can_show():
    # below the narrowest view (end-on, 1.8 m) and above the widest: the same as at the ends
    assert centre_offset_m(4.5, 1.8, -5.0) == centre_offset_m(4.5, 1.8, 0.0) == centre_offset_m(4.5, 1.8, 1.8)
    widest = centre_offset_m(4.5, 1.8, 100.0)
    assert math.isfinite(widest) and widest == centre_offset_m(4.5, 1.8, 1e6)


def test_centre_offset_raises_no_division_warning_at_the_end_on_and_side_on_angles():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert math.isfinite(centre_offset_m(4.5, 1.8, 3.0))


@pytest.mark.parametrize("box, expected", [
    # 10 px wide (u1 - u0 + 1), 21 tall: square side round(10 / 4) = 2 (an 11-px box would give 3)
    ((10, 10, 19, 30), (12, 16, 17, 24)),
    ((10, 10, 30, 19), (16, 12, 24, 17)),  # the same across
    ((0, 0, 1, 1), (0, 0, 2, 2)),  # a 2-px box: side 1, the smallest
])
def test_robust_depth_window_square_side_from_the_box_smaller_side(box, expected):
    assert robust_depth_window(box, (100, 100)) == expected


@pytest.mark.parametrize("box", [None, ("a", 0, 1, 1), (0, 0, 1)])
def test_a_box_that_is_not_four_numbers_has_no_depth_and_an_empty_window(box):
    assert robust_depth_window(box, (100, 100)) == (0, 0, 0, 0)
    assert math.isnan(robust_depth(np.ones((10, 10)), box, seed=0))


def test_camera_pose_is_a_4x4_matrix_with_the_position_as_given():
    m = camera_pose(np.array([1, 2, 3], dtype=np.int32), 0.0)
    expected = np.array([[0.0, 0.0, 1.0, 1.0], [0.0, -1.0, 0.0, 2.0], [1.0, 0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(m, expected, rtol=0, atol=1e-15)
    assert m.dtype == np.float64


def test_float32_inputs_give_float64_results():
    u, v, d = (np.array(x, dtype=np.float32) for x in ([12.3, 7.1], [4.7, 9.9], [3.3, 17.7]))
    intr = Intrinsics(fx=101.0, fy=99.0, cx=10.1, cy=5.3, width=20, height=12)
    wide = pixel_to_camera(u.astype(np.float64), v.astype(np.float64), d.astype(np.float64), intr)
    got = pixel_to_camera(u, v, d, intr)
    assert got.dtype == np.float64 and np.array_equal(got, wide)
    pose32 = camera_pose([5.0, -3.0, 1.2], 0.4, 0.05).astype(np.float32)
    world = camera_to_world(got.astype(np.float32), pose32)
    assert world.dtype == np.float64
    assert np.array_equal(world, camera_to_world(got.astype(np.float32).astype(np.float64), pose32.astype(np.float64)))
    back = world_to_camera(world.astype(np.float32), pose32)
    assert back.dtype == np.float64
    assert np.array_equal(back, world_to_camera(world.astype(np.float32).astype(np.float64),
                                                pose32.astype(np.float64)))
    pixel = camera_to_pixel(got.astype(np.float32), intr)
    assert all(x.dtype == np.float64 for x in pixel)
    assert all(np.array_equal(a, b) for a, b in zip(pixel, camera_to_pixel(got.astype(np.float32).astype(np.float64),
                                                                          intr)))


def test_camera_to_pixel_of_points_at_depth_zero_warns_nothing():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        u, v, z = camera_to_pixel([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]], Intrinsics(2.0, 2.0, 1.0, 1.0, 3, 3))
    assert (u[0], z.tolist()) == (math.inf, [0.0, 0.0]) and math.isnan(u[1]) and math.isnan(v[1])


def test_surface_angle_takes_the_medians_of_a_float32_window_in_float64():
    # the left third's median of 1.0 and 1.5 + 2**-23 is 1.25 in float32 arithmetic, 1.25 + 2**-24 in float64
    intr = Intrinsics(fx=2.0, fy=2.0, cx=11.0, cy=5.0, width=30, height=11)
    pose = camera_pose([0.0, 0.0, 0.0], 0.0)
    window = np.array([[1.0, 7.0, 0.9], [1.5 + 2.0 ** -23, 7.0, 0.7]], dtype=np.float32)
    assert surface_angle_rad(window, (10, 5), intr, pose) == surface_angle_rad(window.astype(np.float64), (10, 5),
                                                                                intr, pose)


def test_robust_depth_of_a_fixed_large_square_is_its_exact_lower_median():
    # A 125-pixel box reaching past the image's top-left corner: its 31 x 31 squares all clip to the image's first
    # 31 rows and columns, so every draw reads the same 961 random depths; the value is their 481st smallest.
    depth = np.random.default_rng(7).uniform(1.0, 2.0, (40, 40))
    expected = float(np.sort(depth[:31, :31].ravel())[480])
    for seed in range(3):
        assert robust_depth(depth, (-100, -100, 24, 24), seed, n_squares=1, square_px=31) == expected


def test_robust_depth_reads_the_last_row_of_the_image():
    depth = np.zeros((8, 8))
    depth[7, :] = 0.5  # only the last row has a depth: a 2-pixel box on rows 6..7 must reach it
    assert robust_depth(depth, (3, 6, 4, 7), seed=0) == 0.5
