"""The synthetic city generator: SUMO mobility + moderngl rendering -> a trace folder.

``generate_trace(config, out_dir)`` is what ``livemap trace generate`` runs. Deterministic for a seed:
SUMO gets the seed, every random choice here comes from generators seeded from it, and each object's look
from (seed, object id).
"""

from __future__ import annotations

import logging
import math
import sys
import tempfile
import time
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from livemap.config import DepthNoiseConfig, GeneratorConfig
from livemap.geometry import Intrinsics, camera_pose
from livemap.trace import ObjectTruth, TraceWriter
from tools.citygen.meshes import object_mesh
from tools.citygen.mobility import Mobility
from tools.citygen.network import build_network, check_user_network
from tools.citygen.staged import NETWORK_OF, POSE_ERRORS, STAGED_SCENARIOS, StagedMobility
from tools.citygen.render import Lighting, Renderer, RenderItem
from tools.citygen.street_meshes import gait_pose, person_box, street_object_mesh, street_person_poses

log = logging.getLogger("tools.citygen")
from tools.citygen.scene import build_city


@dataclass
class GenerationStats:
    out_dir: Path
    steps: int
    frames: int
    render_s: float
    wall_s: float
    render_cpu_s: float = 0.0  # CPU time of the render calls, all threads (llvmpipe's too): robust to a busy machine

    @property
    def rendered_fps(self) -> float:
        return self.frames / self.render_s if self.render_s > 0 else 0.0

    @property
    def render_cpu_ms_per_frame(self) -> float:
        return 1000.0 * self.render_cpu_s / self.frames if self.frames else 0.0

    @property
    def overall_fps(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0


def _model_matrix(center_m, yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = center_m
    return m


def apply_depth_noise(depth_m: np.ndarray, noise: DepthNoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """RealSense-like depth error: Gaussian with sigma growing with depth squared, invalid pixels, a range cap."""
    d = depth_m.astype(np.float32, copy=True)
    d[d > noise.max_depth_m] = 0.0  # beyond the sensor's range there is no measurement at all
    valid = d > 0
    sigma = noise.sigma_per_m2 * d * d
    d[valid] += (rng.standard_normal(int(valid.sum())).astype(np.float32) * sigma[valid])
    d[rng.random(d.shape) < noise.invalid_fraction] = 0.0
    d[(d > noise.max_depth_m) | (d < 0)] = 0.0
    return d


def generate_trace(config: GeneratorConfig, out_dir: Path, overwrite: bool = False,
                   progress: bool = True) -> GenerationStats:
    started = time.perf_counter()
    cam = config.camera
    intrinsics = Intrinsics.from_horizontal_fov(cam.width_px, cam.height_px, cam.hfov_deg)
    n_steps = max(1, int(round(config.seconds * config.fps)))
    step_s = 1.0 / config.fps
    if config.sumo_net is not None:
        check_user_network(config.sumo_net, config.sumo_routes)
    with tempfile.TemporaryDirectory(prefix="livemap-sumo-") as work:
        work_dir = Path(work)
        staged = config.scenario in STAGED_SCENARIOS
        net_path = config.sumo_net or build_network(NETWORK_OF if staged else config.scenario, work_dir)
        city = build_city(net_path, np.random.default_rng([config.seed, 1]),
                          urban=config.sumo_net is not None or config.scenario != "highway",
                          style=config.render_style)
        renderer = Renderer(intrinsics, style=config.render_style, antialiasing=config.antialiasing)
        street = config.render_style == "street"
        make_mesh = street_object_mesh if street else object_mesh
        # The street style's people walk: each is built once per gait pose (standing first), and each step
        # draws the pose its distance walked has reached.
        gaits: dict[int, tuple[list, float]] = {}  # id -> (uploaded poses, phase offset)
        walked_m: dict[int, float] = {}
        scenery = renderer.upload(city.scenery)
        lighting = Lighting.random(np.random.default_rng([config.seed, 2]))
        items: dict[int, RenderItem] = {}
        statics = {}
        for s in city.static_objects:
            mesh = make_mesh(s.cls, "", s.size_m, s.id, np.random.default_rng([config.seed, 3, s.id]))
            items[s.id] = RenderItem(s.id, renderer.upload(mesh), _model_matrix(s.center_m, s.yaw_rad), max(s.size_m))
            statics[s.id] = ObjectTruth(s.id, s.cls, s.center_m, s.size_m, s.yaw_rad)
        meta = {
            "scenario": "user" if config.sumo_net else config.scenario,
            "sumo_net": str(config.sumo_net) if config.sumo_net else None,
            "seed": config.seed, "fps": config.fps, "seconds": n_steps * step_s, "n_steps": n_steps,
            "perception_range_m": cam.range_m, "generator": config.model_dump(mode="json"),
            "lighting": lighting.__dict__,
        }
        pose_errors = POSE_ERRORS.get(config.scenario, {}) if staged else {}
        if pose_errors:
            meta["pose_errors"] = {vid: dataclasses.asdict(e) for vid, e in pose_errors.items()}
        writer = TraceWriter(out_dir, meta, overwrite=overwrite)
        render_s = render_cpu_s = 0.0
        frames = 0
        try:
            mobility = StagedMobility(config.scenario, step_s, config.seed, n_steps * step_s) if staged else \
                Mobility(net_path, work_dir, step_s, config.seed, config.vehicles, config.background_vehicles,
                         config.pedestrians, config.sumo_routes, config.traffic_mix)
            with mobility:
                ids: dict[str, int] = {}
                next_id = max(statics, default=0) + 1
                for vid in mobility.connected_ids:
                    ids[vid] = next_id
                    next_id += 1
                    writer.add_vehicle(vid, intrinsics, object_id=ids[vid])
                for _ in range(0 if staged else int(round(config.warmup_s / step_s))):
                    mobility.step()
                bar = tqdm(range(n_steps), desc="trace", unit="step", disable=not progress, file=sys.stderr)
                for step in bar:
                    t_s = step * step_s
                    mobile = mobility.step()
                    present = set()
                    truths = list(statics.values())
                    poses = {}
                    for obj in mobile:
                        if obj.sumo_id not in ids:
                            ids[obj.sumo_id] = next_id
                            next_id += 1
                        oid = ids[obj.sumo_id]
                        present.add(oid)
                        walker = street and obj.cls == "person"
                        size = person_box(obj.size_m) if walker else obj.size_m
                        truths.append(ObjectTruth(oid, obj.cls, obj.center_m, size, obj.yaw_rad))
                        model = _model_matrix(obj.center_m, obj.yaw_rad)
                        if oid not in items:
                            if walker:
                                built = [renderer.upload(v) for v in street_person_poses(
                                    size, oid, np.random.default_rng([config.seed, 4, oid]))]
                                gaits[oid] = (built, float(np.random.default_rng([config.seed, 6, oid]).random()))
                                walked_m[oid] = 0.0
                                vao = built[0]
                            else:
                                vao = renderer.upload(make_mesh(obj.cls, obj.type_id, size, oid,
                                                                np.random.default_rng([config.seed, 4, oid])))
                            items[oid] = RenderItem(oid, vao, model, max(size))
                        else:
                            items[oid].model = model
                        if walker:
                            walked_m[oid] += obj.speed_mps * step_s
                            built, offset = gaits[oid]
                            items[oid].vao = built[gait_pose(obj.speed_mps, walked_m[oid], size[2], offset)]
                        if obj.sumo_id in mobility.connected_ids:
                            poses[obj.sumo_id] = obj
                    for oid in [k for k in items if k not in present and k not in statics]:
                        item = items.pop(oid)  # it left the simulation
                        for vao in gaits.pop(oid, ([item.vao], 0.0))[0]:
                            vao.release()
                        walked_m.pop(oid, None)
                    writer.add_step(step, t_s, truths)
                    for vid in mobility.connected_ids:
                        ego = poses.get(vid)
                        if ego is None:  # it left the network and waits to re-enter: no frame this step
                            log.info("connected vehicle %s is re-entering the network: no frame at step %d",
                                     vid, step)
                            continue
                        heading = np.array([math.cos(ego.yaw_rad), math.sin(ego.yaw_rad), 0.0])
                        position = np.asarray(ego.center_m) + heading * (ego.size_m[0] / 2.0 - 0.2)
                        position[2] = ego.center_m[2] - ego.size_m[2] / 2.0 + cam.height_m
                        cam_to_world = camera_pose(position, ego.yaw_rad, math.radians(cam.pitch_deg))
                        others = [it for oid, it in items.items() if oid != ids[vid]]
                        t0, c0 = time.perf_counter(), time.process_time()
                        result = renderer.render(cam_to_world, scenery, others, lighting,
                                                 noise_seed=step * 7.0 + ids[vid])
                        render_s += time.perf_counter() - t0
                        render_cpu_s += time.process_time() - c0
                        depth = result.depth_m
                        if config.depth_noise.enabled:
                            depth = apply_depth_noise(depth, config.depth_noise,
                                                      np.random.default_rng([config.seed, 5, ids[vid], step]))
                        error = pose_errors.get(vid)  # a mislocalised vehicle records where it believes it is
                        recorded = cam_to_world if error is None else error.believed(cam_to_world, ego.yaw_rad)
                        writer.add_frame(vid, step, t_s, result.color, depth, recorded, result.visible)
                        frames += 1
        except BaseException:
            writer.abort()
            raise
        path = writer.close()
    return GenerationStats(path, n_steps, frames, render_s, time.perf_counter() - started, render_cpu_s)
