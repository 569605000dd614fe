"""The generator's two render styles: "flat" (the default, unchanged) and "street" (issue 20, item 5)."""

import hashlib
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from livemap.config import GeneratorConfig
from livemap.geometry import Intrinsics, camera_pose, gl_view_matrix
from tools.citygen.generate import _model_matrix
from tools.citygen.meshes import object_mesh
from tools.citygen.network import build_network
from tools.citygen.render import Lighting, Renderer, RenderItem
from tools.citygen.scene import build_city
from tools.citygen.street_meshes import street_object_mesh

# sha256 of colour + depth of _scene()'s flat render, recorded with the renderer before the street style
# existed (commit eac3603), Mesa llvmpipe 22.3.6 / LLVM 15 (Debian 12). Another Mesa may round differently.
FLAT_SCENE_SHA256 = "030d8863c98aff76946866d66e82c566270d789417298e7efa03dd400173ecc2"
FLAT_SCENE_VISIBLE = [{"id": 1, "bbox": [115, 116, 134, 172], "visible_fraction": 1.0, "pixels": 719},
                      {"id": 2, "bbox": [184, 121, 271, 154], "visible_fraction": 0.9713, "pixels": 2266},
                      {"id": 3, "bbox": [88, 98, 137, 137], "visible_fraction": 0.8616, "pixels": 1557}]
ROAD_USERS = [("person", "", (0.32, 0.55, 1.72), 9.0, 1.0, 0.0),
              ("car", "car_sedan", (4.6, 1.8, 1.45), 15.0, -3.0, 0.4),
              ("bus", "bus", (12.0, 2.55, 3.2), 30.0, 4.0, 3.1)]


@pytest.fixture(scope="module")
def network():
    with tempfile.TemporaryDirectory() as tmp:
        yield build_network("intersection", Path(tmp))


def _scene(network, renderer_style="flat", mesh_style="flat", noise_seed=3.0, renderer=None):
    """A small static scene: the intersection city, a person, a car and a bus, seen from one camera."""
    kwargs = {} if mesh_style == "flat" else {"style": mesh_style}
    city = build_city(network, np.random.default_rng([7, 1]), **kwargs)
    renderer = renderer or Renderer(Intrinsics.from_horizontal_fov(320, 240, 54.04), style=renderer_style)
    x0, y0, x1, y1 = city.bounds_m
    cx, cy = (x0 + x1) / 2.0 - 40.0, (y0 + y1) / 2.0 - 1.5
    make = object_mesh if mesh_style == "flat" else street_object_mesh
    items = []
    for k, (cls, type_id, size, dx, dy, yaw) in enumerate(ROAD_USERS):
        mesh = make(cls, type_id, size, k + 1, np.random.default_rng([7, 4, k + 1]))
        items.append(RenderItem(k + 1, renderer.upload(mesh), _model_matrix((cx + dx, cy + dy, size[2] / 2.0), yaw),
                                max(size)))
    return renderer.render(camera_pose(np.array([cx, cy, 1.5]), 0.0, 0.0), renderer.upload(city.scenery), items,
                           Lighting.random(np.random.default_rng([7, 2])), noise_seed=noise_seed)


def test_flat_style_is_unchanged(network):
    result = _scene(network)
    assert result.visible == FLAT_SCENE_VISIBLE
    assert hashlib.sha256(result.color.tobytes() + result.depth_m.tobytes()).hexdigest() == FLAT_SCENE_SHA256


def test_street_renderer_keeps_depth_ids_and_visible_fractions_exact(network):
    """The same geometry through both renderers: the street style's MSAA, shadows, noise and blur touch the
    colour only; depth, boxes and visible fractions are bit for bit the flat renderer's."""
    flat = _scene(network, "flat", "street")
    street = _scene(network, "street", "street")
    np.testing.assert_array_equal(street.depth_m, flat.depth_m)
    assert street.visible == flat.visible and len(street.visible) == 3
    assert np.abs(street.color.astype(int) - flat.color.astype(int)).mean() > 10.0


def test_street_style_is_deterministic_and_its_noise_follows_the_seed(network):
    renderer = Renderer(Intrinsics.from_horizontal_fov(320, 240, 54.04), style="street")
    first = _scene(network, mesh_style="street", renderer=renderer)
    again = _scene(network, "street", "street")  # a fresh renderer
    np.testing.assert_array_equal(first.color, again.color)
    other_seed = _scene(network, mesh_style="street", noise_seed=4.0, renderer=renderer)
    np.testing.assert_array_equal(other_seed.depth_m, first.depth_m)
    changed = (other_seed.color != first.color).any(axis=2).mean()
    assert changed > 0.5  # sensor noise is per pixel and per frame


@pytest.mark.parametrize("cls, type_id, size", [
    ("car", "car_sedan", (4.6, 1.8, 1.45)), ("car", "car_suv", (4.9, 1.95, 1.75)), ("bus", "bus", (12.0, 2.55, 3.2)),
    ("truck", "truck", (8.5, 2.5, 3.5)), ("motorcycle", "motorcycle", (2.1, 0.8, 1.5)),
    ("bicycle", "bicycle", (1.75, 0.65, 1.7)), ("person", "ped_short", (0.3, 0.5, 1.58)),
    ("traffic light", "", (0.35, 0.35, 1.0))])
def test_street_meshes_fill_their_boxes(cls, type_id, size):
    """A mesh stays inside its ground-truth box and reaches each of its faces (within 3% of the size, 6 cm for
    the rounded, swinging people), so the box is what a camera sees."""
    half = np.asarray(size) / 2.0
    slack = np.maximum(0.03 * np.asarray(size), 0.06 if cls == "person" else 0.0)
    for seed in range(5):
        v = street_object_mesh(cls, type_id, size, 9, np.random.default_rng(seed))
        assert (v[:, 9] == 9).all()
        assert (np.abs(v[:, :3]) <= half + 1e-6).all()
        assert (v[:, :3].max(axis=0) >= half - slack).all() and (v[:, :3].min(axis=0) <= -half + slack).all()
        if cls != "traffic light":  # furniture keeps its flat-style mesh
            np.testing.assert_allclose(np.linalg.norm(v[:, 3:6], axis=1), 1.0, atol=1e-4)


def test_street_scenery_is_the_flat_geometry(network):
    """The street city draws the same triangles from the same random numbers; only materials (and the poles'
    normals and segments) differ, so both styles of one seed are the same city."""
    flat = build_city(network, np.random.default_rng([7, 1]))
    street = build_city(network, np.random.default_rng([7, 1]), style="street")
    assert [s.__dict__ for s in street.static_objects] == [s.__dict__ for s in flat.static_objects]

    def ground(scenery):  # roads, markings, pavements and grass: the upward faces below kerb height
        return scenery[(scenery[:, 2] < 0.01) & (scenery[:, 5] == 1.0)][:, :9]

    np.testing.assert_array_equal(ground(street.scenery), ground(flat.scenery))
    assert set(np.unique(street.scenery[:, 10])) == {0.0, 1.0, 4.0, 7.0, 8.0, 9.0}


def test_render_style_option():
    assert GeneratorConfig().render_style == "flat"
    assert GeneratorConfig(render_style="street").render_style == "street"
    with pytest.raises(ValueError, match="render_style"):
        GeneratorConfig(render_style="cartoon")
    with pytest.raises(ValueError, match="render style must be one of"):
        Renderer(Intrinsics.from_horizontal_fov(64, 48, 54.04), style="cartoon")


def test_antialiasing_option_changes_edges_only(network):
    """``antialiasing: none`` renders the street style at one sample a pixel: the same depth, boxes and
    visible fractions, colours that differ at edges (a few per cent of the pixels), not elsewhere."""
    assert GeneratorConfig().antialiasing == "msaa4"
    with pytest.raises(ValueError, match="antialiasing"):
        GeneratorConfig(antialiasing="fxaa")
    with pytest.raises(ValueError, match="antialiasing must be one of"):
        Renderer(Intrinsics.from_horizontal_fov(64, 48, 54.04), style="street", antialiasing="ssaa")
    msaa = _scene(network, "street", "street")
    jagged = _scene(network, "street", "street",
                    renderer=Renderer(Intrinsics.from_horizontal_fov(320, 240, 54.04), style="street",
                                      antialiasing="none"))
    np.testing.assert_array_equal(jagged.depth_m, msaa.depth_m)
    assert jagged.visible == msaa.visible
    changed = np.abs(jagged.color.astype(int) - msaa.color.astype(int)).max(axis=2) > 12
    assert 0.002 < changed.mean() < 0.08
    depth_edges = np.abs(np.diff(np.log(np.maximum(msaa.depth_m, 0.1)), axis=1)) > 0.05
    near_edge = np.zeros_like(changed)
    near_edge[:, :-1] |= depth_edges
    near_edge[:, 1:] |= depth_edges
    near_edge = cv2.dilate(near_edge.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert changed[near_edge].mean() > 4 * changed[~near_edge].mean()  # 0.135 against 0.021 here


@pytest.fixture(scope="module")
def small_street_trace(tmp_path_factory):
    from tests.conftest import SMALL_TRACE
    from tools.citygen.generate import generate_trace

    out = tmp_path_factory.mktemp("traces") / "street"
    generate_trace(GeneratorConfig(**{**SMALL_TRACE, "seconds": 0.8, "render_style": "street"}), out, progress=False)
    return out


def test_street_trace_boxes_and_projection(small_street_trace):
    """The generator's checks of the flat style hold in the street style: every visible box lies within its
    object's projected box, and box centres lifted with the depth image land on their objects."""
    from livemap.geometry import box_corners_m, camera_to_pixel, world_to_camera
    from livemap.trace import open_trace
    from tools.geometry_check import check_projection

    from tools.citygen.mobility import PERSON_TYPES
    from tools.citygen.street_meshes import person_box

    trace = open_trace(small_street_trace)
    assert trace.meta["generator"]["render_style"] == "street"
    walker_boxes = {tuple(np.float32(person_box(t[1:4]))) for t in PERSON_TYPES}
    checked = people = 0
    for vid in trace.vehicles:
        for frame in trace.frames(vid, load_images=False):
            for obj in frame.objects:
                if obj.cls == "person":  # a street-style person's box holds its stride
                    assert tuple(np.float32(obj.size_m)) in walker_boxes
                    people += 1
                if obj.bbox is None:
                    continue
                p = world_to_camera(box_corners_m(obj.center_m, obj.size_m, obj.yaw_rad), frame.cam_to_world)
                if (p[:, 2] < 0.2).any():
                    continue
                u, v, _ = camera_to_pixel(p, frame.intrinsics)
                u0, v0, u1, v1 = obj.bbox
                assert u0 >= u.min() - 1.0 and u1 <= u.max() + 1.0 and v0 >= v.min() - 1.0 and v1 <= v.max() + 1.0
                assert 0.0 < obj.visible_fraction <= 1.0
                checked += 1
    assert checked > 20 and people > 20
    result = check_projection(small_street_trace)
    assert result["objects_checked"] > 10
    assert result["within_tolerance_fraction"] >= 0.95, result


# ---------------------------------------------------------------------------------------------- street people

PERSON = (0.32, 0.55, 1.72)  # SUMO's ped_mid


def _slice(vertices, z):
    """The pieces a horizontal plane at height ``z`` cuts from a mesh, as sorted, disjoint y intervals: each
    triangle the plane crosses gives a segment, and overlapping segments' y ranges are merged."""
    tri = vertices[:, :3].reshape(-1, 3, 3).astype(np.float64)
    below = tri[:, :, 2] < z
    crossed = tri[below.any(axis=1) & ~below.all(axis=1)]
    intervals = []
    for t in crossed:
        ys = []
        for i, j in ((0, 1), (1, 2), (2, 0)):
            a, b = t[i], t[j]
            if (a[2] < z) != (b[2] < z):
                ys.append(a[1] + (z - a[2]) / (b[2] - a[2]) * (b[1] - a[1]))
        intervals.append((min(ys), max(ys)))
    pieces = []
    for lo, hi in sorted(intervals):
        if pieces and lo <= pieces[-1][1]:
            pieces[-1][1] = max(pieces[-1][1], hi)
        else:
            pieces.append([lo, hi])
    return pieces


def test_person_box_holds_a_stride_and_arms():
    from tools.citygen.street_meshes import person_box

    assert person_box(PERSON) == pytest.approx((0.5 * 1.72, 0.36 * 1.72, 1.72))
    assert person_box((0.9, 0.7, 1.72)) == (0.9, 0.7, 1.72)  # never smaller than SUMO's


def test_gait_pose_follows_the_distance_walked():
    from tools.citygen.street_meshes import GAIT_POSES, gait_pose

    cycle_m = 0.8 * 1.72  # GAIT_CYCLE_PER_HEIGHT * height
    assert GAIT_POSES == 8
    assert gait_pose(0.1, 5.0, 1.72, 0.3) == 0  # standing still
    assert gait_pose(1.3, 0.0, 1.72, 0.0) == 1
    assert gait_pose(1.3, cycle_m * 0.5, 1.72, 0.0) == 5
    assert gait_pose(1.3, cycle_m * 3.0, 1.72, 0.9) == 8  # three whole cycles on from its offset
    assert gait_pose(1.3, cycle_m * 0.26, 1.72, 0.9) == 2  # (0.26 + 0.9) mod 1 = 0.16


@pytest.mark.parametrize("seed", range(4))
def test_street_person_has_two_legs_and_arms_clear_of_the_torso(seed):
    """Slices through the standing figure: at knee height two legs at least 4 cm apart (the inner surfaces
    are at hip_y + 1.2 cm - knee radius = 0.029 * build + 0.012 m >= 0.04 m from the middle); at elbow height
    three pieces, arm, torso, arm, with the 3 cm gaps the figure is built with between them."""
    from tools.citygen.street_meshes import PersonRig, person_box

    size = person_box(PERSON)
    rig = PersonRig(size, np.random.default_rng(seed))
    standing = rig.pose(None)
    legs = _slice(standing, rig.rest["thigh+1"][1][2])
    assert len(legs) == 2
    assert legs[0][1] <= -0.04 and legs[1][0] >= 0.04
    arms_and_torso = _slice(standing, rig.rest["upper+1"][1][2])
    assert len(arms_and_torso) == 3
    # 3 cm between the waist and the arm's inner side at the elbow, less what the torso widens over the 1 cm the
    # standing hips are lifted (the figure's polygons lie inside the round shapes they stand for)
    assert min(b[0] - a[1] for a, b in zip(arms_and_torso, arms_and_torso[1:])) > 0.025
    assert standing[:, 2].max() == pytest.approx(size[2] / 2.0, abs=1e-3)  # the head reaches the box top


def test_street_person_walks():
    """The poses differ with the gait phase: at 0.25 the left foot (y > 0) is ahead and the right behind, at
    0.75 the other way round; standing, both are level; the legs stay apart in every pose."""
    from tools.citygen.street_meshes import GAIT_POSES, PersonRig, person_box, street_person_poses

    size = person_box(PERSON)
    rig = PersonRig(size, np.random.default_rng(3))

    def feet_x(v):  # the mean x of each foot's shoe (the lowest 6 cm)
        low = v[v[:, 2] < -size[2] / 2.0 + 0.06]
        return low[low[:, 1] > 0, 0].mean(), low[low[:, 1] < 0, 0].mean()

    left, right = feet_x(rig.pose(0.25))
    assert left - right > 0.25
    left, right = feet_x(rig.pose(0.75))
    assert right - left > 0.25
    left, right = feet_x(rig.pose(None))
    assert abs(left - right) < 1e-3
    poses = street_person_poses(size, 9, np.random.default_rng(3))
    assert len(poses) == GAIT_POSES + 1 and all(len(p) == len(poses[0]) for p in poses)
    np.testing.assert_array_equal(poses[3], street_object_mesh("person", "", size, 9, np.random.default_rng(3),
                                                               phase=2 / GAIT_POSES))
    half = np.asarray(size) / 2.0
    for p in poses:
        assert (p[:, 9] == 9).all() and (np.abs(p[:, :3]) <= half + 1e-6).all()
        assert len(_slice(p, rig.rest["thigh+1"][1][2] + 0.1)) == 2  # through both thighs, apart


@pytest.mark.parametrize("style", ["flat", "street"])
def test_scissored_occlusion_queries_count_what_the_whole_frame_counts(network, style):
    """Each object's unoccluded pixels are counted in a scissor box round its projected bound: the counts
    must be those of the whole query frame, also for an object cut by the image border and one whose bound
    reaches behind the camera's near plane."""
    intrinsics = Intrinsics.from_horizontal_fov(320, 240, 54.04)
    renderer = Renderer(intrinsics, style=style)
    cam = camera_pose(np.array([0.0, 0.0, 1.5]), 0.0, 0.0)
    placed = [("person", "", (0.32, 0.55, 1.72), 1.2, 0.3, 0.0),  # its cube reaches behind the near plane
              ("car", "car_sedan", (4.6, 1.8, 1.45), 12.0, 6.0, 0.4),  # cut by the left border
              ("bus", "bus", (12.0, 2.55, 3.2), 40.0, -2.0, 3.1),
              ("car", "car_sedan", (4.6, 1.8, 1.45), 25.0, -1.0, 1.2)]
    make = object_mesh if style == "flat" else street_object_mesh
    items = [RenderItem(k + 1, renderer.upload(make(cls, type_id, size, k + 1, np.random.default_rng([7, 4, k]))),
                        _model_matrix((x, y, size[2] / 2.0), yaw), max(size))
             for k, (cls, type_id, size, x, y, yaw) in enumerate(placed)]
    city = build_city(network, np.random.default_rng([7, 1]), style=style)
    visible = {v["id"]: v for v in renderer.render(cam, renderer.upload(city.scenery), items,
                                                   Lighting.random(np.random.default_rng(1))).visible}
    assert visible.keys() == {1, 2, 3, 4}
    assert visible[2]["bbox"][0] == 0 and visible[2]["visible_fraction"] < 0.95  # the border cuts the car
    view = gl_view_matrix(cam)
    frame = renderer.query_intrinsics.width * renderer.query_intrinsics.height
    boxes = [renderer._query_window_box(item, renderer.query_proj @ view) for item in items]
    assert boxes[0][2] * boxes[0][3] == frame and all(0 < b[2] * b[3] < frame / 4 for b in boxes[2:])
    scissored = renderer._unoccluded_pixels({1, 2, 3, 4}, items, view)
    renderer._query_window_box = lambda item, to_window: (0, 0, renderer.query_intrinsics.width,
                                                           renderer.query_intrinsics.height)
    whole = renderer._unoccluded_pixels({1, 2, 3, 4}, items, view)
    assert scissored == whole and all(count > 0 for count in whole.values())
