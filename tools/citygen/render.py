"""Headless RGB-D rendering with moderngl (EGL; Mesa llvmpipe on a CPU-only machine).

One pass writes colour, axial depth in metres and an instance-id image (multiple render targets). The
id image gives exact 2D boxes; the visible fraction of an object is its visible pixel count over the
pixels it would cover with nothing in front of it, counted by an occlusion query in a frame twice the
image's size around it (so objects cut by the image border count as partly visible).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from livemap.geometry import Intrinsics, gl_projection_matrix, gl_view_matrix, world_to_camera
from tools.citygen.meshes import VERTEX_FLOATS

VERTEX_SHADER = """
#version 330
uniform mat4 u_model;
uniform mat4 u_view;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in float in_id;
in float in_material;
out vec3 v_world;
out vec3 v_normal;
out vec3 v_color;
out float v_eye_depth;
flat out float v_id;
flat out float v_material;
void main() {
    vec4 world = u_model * vec4(in_pos, 1.0);
    vec4 eye = u_view * world;
    v_world = world.xyz;
    v_normal = mat3(u_model) * in_normal;
    v_color = in_color;
    v_eye_depth = -eye.z;
    v_id = in_id;
    v_material = in_material;
    gl_Position = u_proj * eye;
}
"""

FRAGMENT_SHADER = """
#version 330
uniform vec3 u_sun_dir;
uniform vec3 u_sun_color;
uniform vec3 u_ambient;
uniform float u_noise_seed;
in vec3 v_world;
in vec3 v_normal;
in vec3 v_color;
in float v_eye_depth;
flat in float v_id;
flat in float v_material;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
layout(location = 2) out float f_id;

float hash(vec2 p) { return fract(sin(dot(p, vec2(127.1, 311.7))) * 43758.5453); }

void main() {
    vec3 n = normalize(v_normal);
    vec3 albedo = v_color;
    float shininess = 0.0;
    if (v_material > 0.5 && v_material < 1.5 && abs(n.z) < 0.5 && v_world.z > 2.5) {
        // Facade: a window grid, floors 3.2 m apart, bays 3 m apart, some windows lit or curtained.
        vec2 t = normalize(vec2(-n.y, n.x));
        float s = dot(v_world.xy, t);
        vec2 cell = vec2(floor(s / 3.0), floor(v_world.z / 3.2));
        vec2 f = vec2(fract(s / 3.0), fract(v_world.z / 3.2));
        if (f.x > 0.22 && f.x < 0.78 && f.y > 0.28 && f.y < 0.82) {
            float h = hash(cell + floor(v_world.xy / 50.0));
            albedo = mix(vec3(0.08, 0.11, 0.15), vec3(0.45, 0.5, 0.55), h * 0.6);
            shininess = 0.3;
        }
    } else if (v_material > 1.5 && v_material < 2.5) {
        shininess = 0.4;
    }
    float diffuse = max(dot(n, u_sun_dir), 0.0);
    vec3 lit = albedo * (u_ambient + u_sun_color * diffuse) + shininess * 0.08 * u_sun_color;
    if (v_material > 2.5) {
        lit = albedo;  // lamps glow
    }
    // Surface grain and sensor noise, so flat colours are not perfectly flat.
    float grain = hash(floor(v_world.xy * 8.0) + v_world.z) - 0.5;
    float noise = hash(gl_FragCoord.xy + u_noise_seed) - 0.5;
    lit *= 1.0 + 0.06 * grain;
    lit += 0.025 * noise;
    f_color = vec4(clamp(lit, 0.0, 1.0), 1.0);
    f_depth = v_eye_depth;
    f_id = v_id;
}
"""


@dataclass(frozen=True)
class Lighting:
    sun_dir: tuple[float, float, float]
    sun_color: tuple[float, float, float]
    ambient: tuple[float, float, float]
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Lighting":
        elevation = rng.uniform(np.radians(15), np.radians(70))
        azimuth = rng.uniform(0, 2 * np.pi)
        sun = (np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation))
        warmth = rng.uniform(0.0, 0.25)
        intensity = rng.uniform(0.55, 0.9)
        sun_color = tuple(float(c) for c in intensity * np.array([1.0, 1.0 - 0.3 * warmth, 1.0 - 0.6 * warmth]))
        ambient = tuple(float(c) for c in rng.uniform(0.3, 0.45) * np.array([0.9, 0.95, 1.05]))
        overcast = rng.uniform(0, 1)
        sky_top = tuple(float(c) for c in (1 - overcast) * np.array([0.3, 0.5, 0.85]) + overcast * 0.65)
        sky_horizon = tuple(float(c) for c in (1 - overcast) * np.array([0.7, 0.8, 0.92]) + overcast * 0.8)
        return cls(tuple(float(v) for v in sun), sun_color, ambient, sky_top, sky_horizon)


@dataclass
class RenderItem:
    """One drawable: a vertex array object for an object id, placed by ``model`` (4x4)."""

    object_id: int
    vao: object
    model: np.ndarray
    radius_m: float


@dataclass
class RenderResult:
    color: np.ndarray  # H x W x 3 uint8
    depth_m: np.ndarray  # H x W float32, 0 where nothing was drawn
    visible: list[dict]  # {"id", "bbox": [u0, v0, u1, v1], "visible_fraction", "pixels"}


def _gl_mat(m: np.ndarray) -> bytes:
    return np.asarray(m, dtype=np.float32).T.tobytes()  # column-major for GLSL


class Renderer:
    """Renders a scene from one camera model; create one per intrinsics."""

    def __init__(self, intrinsics: Intrinsics, near_m: float = 0.1, far_m: float = 1500.0):
        import moderngl

        os.environ.setdefault("LP_NUM_THREADS", str(os.cpu_count() or 2))
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as exc:  # moderngl raises plain Exceptions for missing EGL/GL libraries
            raise RuntimeError(
                f"could not create a headless OpenGL context ({exc}); install Debian's "
                "libegl1 libgl1 libgl1-mesa-dri (make setup does this as root)") from None
        self.moderngl = moderngl
        self.intrinsics = intrinsics
        w, h = intrinsics.width, intrinsics.height
        self.prog = self.ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        self._color = self.ctx.texture((w, h), 4)
        self._depth = self.ctx.texture((w, h), 1, dtype="f4")
        self._ids = self.ctx.texture((w, h), 1, dtype="f4")
        self.fbo = self.ctx.framebuffer([self._color, self._depth, self._ids], self.ctx.depth_renderbuffer((w, h)))
        # The occlusion-query frame: the image with a border of half its size all round.
        self.query_intrinsics = Intrinsics(intrinsics.fx, intrinsics.fy, intrinsics.cx + w / 2.0,
                                           intrinsics.cy + h / 2.0, 2 * w, 2 * h)
        self.query_fbo = self.ctx.framebuffer(depth_attachment=self.ctx.depth_renderbuffer((2 * w, 2 * h)))
        self.query = self.ctx.query(samples=True)
        self.proj = gl_projection_matrix(intrinsics, near_m, far_m)
        self.query_proj = gl_projection_matrix(self.query_intrinsics, near_m, far_m)
        self.near_m, self.far_m = near_m, far_m
        rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
        self._sky_cache: dict = {}
        self._rows = rows

    def upload(self, vertices: np.ndarray):
        """A vertex array object for a mesh vertex array."""
        if vertices.shape[1] != VERTEX_FLOATS:
            raise ValueError(f"vertex arrays need {VERTEX_FLOATS} floats per vertex")
        vbo = self.ctx.buffer(np.ascontiguousarray(vertices, dtype=np.float32).tobytes())
        return self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f 1f 1f", "in_pos", "in_normal", "in_color",
                                                  "in_id", "in_material")])

    def _sky(self, lighting: Lighting) -> np.ndarray:
        key = (lighting.sky_top, lighting.sky_horizon)
        if key not in self._sky_cache:
            top, horizon = np.asarray(lighting.sky_top, np.float32), np.asarray(lighting.sky_horizon, np.float32)
            sky = top + (horizon - top) * self._rows ** 0.7
            sky = np.broadcast_to(sky, (self.intrinsics.height, self.intrinsics.width, 3))
            self._sky_cache[key] = np.clip(sky * 255.0, 0, 255).astype(np.uint8)
        return self._sky_cache[key]

    def _in_view(self, item: RenderItem, cam_to_world: np.ndarray, max_range_m: float) -> bool:
        p = world_to_camera(item.model[:3, 3], cam_to_world)
        z = p[2]
        if z < -item.radius_m or np.linalg.norm(p) > max_range_m + item.radius_m:
            return False
        if z <= item.radius_m:
            return True
        slack = item.radius_m / z
        i = self.intrinsics
        return (abs(p[1] / z) <= (i.width / 2.0) / i.fx + slack) and (abs(p[0] / z) <= (i.height / 2.0) / i.fy + slack)

    def render(self, cam_to_world: np.ndarray, scenery, items: list[RenderItem], lighting: Lighting,
               noise_seed: float = 0.0, max_range_m: float = 250.0) -> RenderResult:
        mgl = self.moderngl
        ctx = self.ctx
        i = self.intrinsics
        view = gl_view_matrix(cam_to_world)
        prog = self.prog
        prog["u_view"].write(_gl_mat(view))
        prog["u_proj"].write(_gl_mat(self.proj))
        prog["u_sun_dir"].value = lighting.sun_dir
        prog["u_sun_color"].value = lighting.sun_color
        prog["u_ambient"].value = lighting.ambient
        prog["u_noise_seed"].value = float(noise_seed % 1000.0)
        self.fbo.use()
        ctx.enable(mgl.DEPTH_TEST | mgl.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        identity = np.eye(4)
        prog["u_model"].write(_gl_mat(identity))
        scenery.render(mgl.TRIANGLES)
        drawn = [item for item in items if self._in_view(item, cam_to_world, max_range_m)]
        for item in drawn:
            prog["u_model"].write(_gl_mat(item.model))
            item.vao.render(mgl.TRIANGLES)

        w, h = i.width, i.height
        color = np.frombuffer(self.fbo.read(components=3, attachment=0), np.uint8).reshape(h, w, 3)[::-1]
        depth = np.frombuffer(self.fbo.read(components=1, attachment=1, dtype="f4"), np.float32).reshape(h, w)[::-1]
        ids = np.frombuffer(self.fbo.read(components=1, attachment=2, dtype="f4"), np.float32).reshape(h, w)[::-1]
        depth = np.array(depth)  # writable copy
        empty = depth <= 0.0
        color = np.where(empty[:, :, None], self._sky(lighting), color)

        visible = self._visible_objects(ids, drawn, view)
        return RenderResult(color=np.ascontiguousarray(color), depth_m=depth, visible=visible)

    def _visible_objects(self, ids: np.ndarray, drawn: list[RenderItem], view: np.ndarray) -> list[dict]:
        width = ids.shape[1]
        flat = ids.ravel().astype(np.int64)
        nonzero = np.flatnonzero(flat > 0)
        if nonzero.size == 0:
            return []
        values = flat[nonzero]
        order = np.argsort(values, kind="stable")
        values, nonzero = values[order], nonzero[order]
        unique, start, counts = np.unique(values, return_index=True, return_counts=True)
        rows, cols = nonzero // width, nonzero % width
        umin, umax = np.minimum.reduceat(cols, start), np.maximum.reduceat(cols, start)
        vmin, vmax = np.minimum.reduceat(rows, start), np.maximum.reduceat(rows, start)
        full_pixels = self._unoccluded_pixels({int(u) for u in unique}, drawn, view)
        out = []
        for k, obj_id in enumerate(unique.tolist()):
            full = max(full_pixels.get(obj_id, 0), int(counts[k]))
            out.append({"id": int(obj_id), "bbox": [int(umin[k]), int(vmin[k]), int(umax[k]), int(vmax[k])],
                        "visible_fraction": round(float(counts[k]) / full, 4), "pixels": int(counts[k])})
        return out

    def _unoccluded_pixels(self, wanted: set[int], drawn: list[RenderItem], view: np.ndarray) -> dict[int, int]:
        """Pixels each object covers with nothing in front, in the enlarged query frame."""
        mgl = self.moderngl
        ctx = self.ctx
        prog = self.prog
        prog["u_proj"].write(_gl_mat(self.query_proj))
        self.query_fbo.use()
        result = {}
        for item in drawn:
            if item.object_id not in wanted:
                continue
            self.query_fbo.clear(depth=1.0)
            prog["u_model"].write(_gl_mat(item.model))
            ctx.depth_func = "<="
            item.vao.render(mgl.TRIANGLES)  # lay down the object's own nearest surface
            ctx.depth_func = "=="
            with self.query:
                item.vao.render(mgl.TRIANGLES)  # each covered pixel passes exactly once
            result[item.object_id] = int(self.query.samples)
        ctx.depth_func = "<"
        prog["u_proj"].write(_gl_mat(self.proj))
        return result
