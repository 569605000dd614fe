"""Headless RGB-D rendering with moderngl (EGL; Mesa llvmpipe on a CPU-only machine).

One pass writes colour, axial depth in metres and an instance-id image (multiple render targets). The
id image gives exact 2D boxes; the visible fraction of an object is its visible pixel count over the
pixels it would cover with nothing in front of it, counted by an occlusion query in a frame twice the
image's size around it (so objects cut by the image border count as partly visible).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from livemap.geometry import Intrinsics, gl_projection_matrix, gl_view_matrix, world_to_camera
from tools.citygen.meshes import VERTEX_FLOATS, Mesh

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


# ---------------------------------------------------------------------------------------------- street style
# The "street" style draws colour in its own 4x multisampled pass with smooth shading, procedural textures,
# sky reflections, planar sun shadows and sensor noise; depth, ids and visible fractions still come from one
# single-sample pass of the true geometry (TRUTH_FRAGMENT_SHADER), so they are exactly what the flat style
# measures of the same scene.

STREET_VERTEX_SHADER = """
#version 330
uniform mat4 u_model;
uniform mat4 u_view;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in float in_material;
out vec3 v_world;
out vec3 v_local;
out vec3 v_normal;
out vec3 v_color;
out float v_eye_depth;
out float v_material;  // interpolated: car bodies grade from paint to glass across it
void main() {
    vec4 world = u_model * vec4(in_pos, 1.0);
    vec4 eye = u_view * world;
    v_world = world.xyz;
    v_local = in_pos;
    v_normal = mat3(u_model) * in_normal;
    v_color = in_color;
    v_eye_depth = -eye.z;
    v_material = in_material;
    gl_Position = u_proj * eye;
}
"""

STREET_FRAGMENT_SHADER = """
#version 330
uniform vec3 u_sun_dir;
uniform vec3 u_sun_color;
uniform vec3 u_ambient;
uniform vec3 u_sky_top;
uniform vec3 u_sky_horizon;
uniform vec3 u_cam_pos;
uniform vec2 u_size;
uniform vec2 u_noise_offset;
uniform sampler2D u_noise;  // r: smooth noise, g: grain, b: cloth folds, a: per-pixel sensor noise
in vec3 v_world;
in vec3 v_local;
in vec3 v_normal;
in vec3 v_color;
in float v_eye_depth;
in float v_material;
layout(location = 0) out vec4 f_color;
#define TEX(p) texture(u_noise, p)

vec3 sky(vec3 r) {
    if (r.z < 0.0) return mix(u_sky_horizon * 0.55, vec3(0.18), min(-r.z * 4.0, 1.0));
    return mix(u_sky_horizon, u_sky_top, sqrt(r.z));
}
float cell_noise(vec2 cell) { return texelFetch(u_noise, ivec2(mod(cell, 256.0)), 0).g; }

void main() {
    vec3 n = normalize(v_normal);
    vec3 view = normalize(u_cam_pos - v_world);
    float m = v_material;
    vec3 albedo = v_color;
    float spec = 0.0, gloss = 8.0, refl = 0.0;
    int mat = int(floor(m + 0.5));
    // One filtered sample of noise at a scale for the material, read before the branches: reads inside them
    // would run for every pixel (llvmpipe shades in masked SIMD lanes). Fine grain comes from the sensor noise.
    float k = mat == 9 ? 0.05 : (mat == 4 ? 0.011 : 0.02);
    vec2 uv = mat == 10 ? v_local.xz * 0.6 : v_world.xy * k + (mat == 1 ? v_world.z * 0.03 : 0.0);
    vec4 tex = TEX(uv);
    if (m > 5.05 && m < 5.95) {  // a car body: paint below 5.5, glass above
        if (m > 5.5) { albedo = vec3(0.035, 0.045, 0.055); spec = 0.9; gloss = 90.0; refl = 0.3; }
        else { spec = 0.6; gloss = 50.0; refl = 0.08; }
    } else if (mat == 1) {  // facade: storeys, window bays with frames and sills, shop windows below
        albedo *= 0.85 + 0.3 * tex.r;
        if (abs(n.z) < 0.5) {
            vec2 t = normalize(vec2(-n.y, n.x));
            float s = dot(v_world.xy, t);
            vec2 cell = vec2(floor(s / 3.0), floor(v_world.z / 3.2));
            vec2 f = vec2(fract(s / 3.0), fract(v_world.z / 3.2));
            if (v_world.z < 3.2) {
                if (f.x > 0.08 && f.x < 0.92 && f.y > 0.1 && f.y < 0.85) {
                    albedo = vec3(0.06, 0.07, 0.08); spec = 0.8; gloss = 60.0; refl = 0.25;
                }
            } else if (f.x > 0.22 && f.x < 0.78 && f.y > 0.28 && f.y < 0.82) {
                bool frame = f.x < 0.25 || f.x > 0.75 || f.y < 0.31 || f.y > 0.79 || abs(f.x - 0.5) < 0.015;
                float h = cell_noise(cell + floor(v_world.xy / 50.0) * 17.0);
                albedo = frame ? vec3(0.82) : mix(vec3(0.05, 0.07, 0.1), vec3(0.4, 0.42, 0.45), h * h);
                if (!frame) { spec = 0.8; gloss = 60.0; refl = 0.3; }
            } else if (f.y > 0.2 && f.y < 0.28 && f.x > 0.2 && f.x < 0.8) {
                albedo *= 1.25;  // the sill
            } else if (f.y < 0.04) {
                albedo *= 0.8;  // a storey's ledge
            }
        }
    } else if (mat == 2) {  // glass and chrome
        spec = 0.8; gloss = 60.0; refl = 0.35;
    } else if (mat == 3) {  // lamps glow
        f_color = vec4(albedo * 1.1, 1.0);
        return;
    } else if (mat == 4) {  // asphalt: patches and aggregate
        albedo *= 0.8 + 0.4 * tex.r;
    } else if (mat == 7) {  // paving slabs with joints
        vec2 f = fract(v_world.xy / 1.2);
        float joint = min(f.x, f.y) < 0.025 ? 0.72 : 1.0;
        albedo *= joint * (0.9 + 0.2 * cell_noise(floor(v_world.xy / 1.2)));
    } else if (mat == 8) {  // grass
        albedo *= 0.65 + 0.6 * tex.r;
    } else if (mat == 9) {  // worn paint
        albedo = mix(albedo, vec3(0.25), smoothstep(0.55, 0.8, tex.r) * 0.7);
    } else if (mat == 10) {  // cloth: soft folds
        albedo *= 0.9 + 0.2 * tex.b;
    } else if (mat == 11) {  // skin
        spec = 0.15; gloss = 12.0;
    }
    float diffuse = max(dot(n, u_sun_dir), 0.0);
    vec3 lit = albedo * (u_ambient * (0.72 + 0.28 * n.z) + u_sun_color * diffuse);
    if (spec > 0.0 && diffuse > 0.0) {
        vec3 h = normalize(u_sun_dir + view);
        float x = max(dot(n, h), 0.0);
        lit += spec * (x / (gloss - gloss * x + x)) * u_sun_color;  // Schlick's cheap stand-in for pow(x, gloss)
    }
    if (refl > 0.0) {
        float c = 1.0 - max(dot(n, view), 0.0);
        float fresnel = refl + (1.0 - refl) * 0.5 * c * c * c * c * c;
        lit = mix(lit, sky(reflect(-view, n)), fresnel);
    }
    lit = mix(lit, u_sky_horizon, min(v_eye_depth / 1300.0, 0.7));  // haze
    vec2 q = gl_FragCoord.xy / u_size - 0.5;
    lit *= 1.0 - 0.35 * dot(q, q);  // lens vignetting
    // Sensor noise that grows with the signal (shot noise) over a floor (read noise).
    float noise = texelFetch(u_noise, ivec2(mod(gl_FragCoord.xy + u_noise_offset, 256.0)), 0).a - 0.5;
    lit += (0.02 + 0.05 * sqrt(max(dot(lit, vec3(0.33)), 0.0))) * noise;
    f_color = vec4(clamp(lit, 0.0, 1.0), 1.0);
}
"""

SKY_VERTEX_SHADER = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 1.0, 1.0); }
"""

SKY_FRAGMENT_SHADER = """
#version 330
uniform vec3 u_sky_top;
uniform vec3 u_sky_horizon;
uniform vec2 u_size;
uniform vec2 u_noise_offset;
uniform float u_horizon_row;  // rows from the top, where the horizon is
uniform sampler2D u_noise;
layout(location = 0) out vec4 f_color;
void main() {
    float row = u_size.y - gl_FragCoord.y;
    float t = clamp(row / max(u_horizon_row, 1.0), 0.0, 1.0);
    vec3 c = mix(u_sky_top, u_sky_horizon, pow(t, 1.6));
    vec2 q = gl_FragCoord.xy / u_size - 0.5;
    c *= 1.0 - 0.35 * dot(q, q);
    c += 0.02 * (texelFetch(u_noise, ivec2(mod(gl_FragCoord.xy + u_noise_offset, 256.0)), 0).a - 0.5);
    f_color = vec4(c, 1.0);
}
"""

SHADOW_FRAGMENT_SHADER = """
#version 330
uniform vec3 u_shadow;
layout(location = 0) out vec4 f_color;
void main() { f_color = vec4(u_shadow, 1.0); }
"""

TRUTH_FRAGMENT_SHADER = """
#version 330
in float v_eye_depth;
flat in float v_id;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;
layout(location = 2) out float f_id;
void main() {
    f_color = vec4(0.0);
    f_depth = v_eye_depth;
    f_id = v_id;
}
"""

RENDER_STYLES = ("flat", "street")
# The street style's anti-aliasing. msaa4 (the default) runs llvmpipe's colour shader once per sample, about a
# quarter of a street frame's render time; none is for bulk generation (the COCO model finds as many road users in it:
# docs/design.md). An FXAA post pass was tried and dropped: no faster than none, and it blurred small people.
ANTIALIASING = ("msaa4", "none")
STREET_SAMPLES = 4
STREET_BLUR_SIGMA_PX = 0.55  # lens and demosaicing softness
SHADOW_PLANE_Z_M = 0.03  # just above the kerbs and markings


NOISE_SIZE_PX = 256
# The corners of the unit cube: an object's bound for the occlusion queries' scissor box.
_CUBE_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)


def noise_texture(seed: int = 20261217) -> np.ndarray:
    """The street shader's procedural texture, tileable, uint8 RGBA: r smooth noise with a 1/f spectrum
    (patches of asphalt, grass, dirt on facades), g white grain, b mid-frequency noise (cloth), a white noise
    for the sensor."""
    rng = np.random.default_rng(seed)
    n = NOISE_SIZE_PX
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n), indexing="ij"))
    f[0, 0] = 1.0

    def filtered(spectrum):
        field = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * spectrum))
        lo, hi = np.percentile(field, (1, 99))
        return np.clip((field - lo) / (hi - lo), 0.0, 1.0)

    smooth = filtered(np.where(f > 0.004, f ** -1.3, 0.0) * (f < 0.25))
    mid = filtered(np.exp(-((f - 0.06) / 0.03) ** 2))
    grain, sensor = rng.random((n, n)), (rng.random((n, n)) + rng.random((n, n))) / 2.0
    return np.rint(np.stack([smooth, grain, mid, sensor], axis=-1) * 255.0).astype(np.uint8)


def _set(prog, name: str, value) -> None:
    """Sets a uniform the program uses (GLSL drops the ones a shader does not read)."""
    if name in prog:
        prog[name].value = value


_ATTRIBUTES = (("in_pos", 3), ("in_normal", 3), ("in_color", 3), ("in_id", 1), ("in_material", 1))


def _layout(prog, vbo) -> tuple:
    """The buffer layout of a mesh array for a program, skipping the attributes it does not read (GLSL
    drops those, and moderngl refuses names a program lacks)."""
    fmt, names = [], []
    for name, floats in _ATTRIBUTES:
        if name in prog:
            fmt.append(f"{floats}f")
            names.append(name)
        else:
            fmt.append(f"{4 * floats}x")
    return (vbo, " ".join(fmt), *names)


class _StreetMesh:
    """One uploaded mesh of the street style: a vertex array per program on one buffer. ``render`` draws the
    true geometry (the id/depth pass and the occlusion queries use it)."""

    def __init__(self, vbo, truth, color, shadow):
        self.vbo, self.truth, self.color, self.shadow = vbo, truth, color, shadow

    def render(self, mode) -> None:
        self.truth.render(mode)

    def release(self) -> None:
        for obj in (self.truth, self.color, self.shadow, *self.vbo):
            obj.release()


def shadow_matrix(sun_dir, plane_z_m: float) -> np.ndarray:
    """Projects points along the sun's direction onto the horizontal plane z = ``plane_z_m``."""
    lx, ly, lz = sun_dir
    lz = max(lz, 0.05)
    return np.array([[1.0, 0.0, -lx / lz, lx * plane_z_m / lz],
                     [0.0, 1.0, -ly / lz, ly * plane_z_m / lz],
                     [0.0, 0.0, 0.0, plane_z_m],
                     [0.0, 0.0, 0.0, 1.0]])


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

    def __init__(self, intrinsics: Intrinsics, near_m: float = 0.1, far_m: float = 1500.0, style: str = "flat",
                 antialiasing: str = "msaa4"):
        import moderngl

        if style not in RENDER_STYLES:
            raise ValueError(f"render style must be one of {RENDER_STYLES}, got {style!r}")
        if antialiasing not in ANTIALIASING:
            raise ValueError(f"antialiasing must be one of {ANTIALIASING}, got {antialiasing!r}")
        self.style, self.antialiasing = style, antialiasing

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
        if style == "flat":
            self.prog = self.ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        else:
            self._init_street(w, h)
        self._color = self.ctx.texture((w, h), 4)
        self._depth = self.ctx.texture((w, h), 1, dtype="f4")
        self._ids = self.ctx.texture((w, h), 1, dtype="f4")
        self.fbo = self.ctx.framebuffer([self._color, self._depth, self._ids], self.ctx.depth_renderbuffer((w, h)))
        # The occlusion-query frame: the image with a border of half its size all round.
        self.query_intrinsics = Intrinsics(intrinsics.fx, intrinsics.fy, intrinsics.cx + w / 2.0,
                                           intrinsics.cy + h / 2.0, 2 * w, 2 * h)
        self.query_fbo = self.ctx.framebuffer(depth_attachment=self.ctx.depth_renderbuffer((2 * w, 2 * h)))
        self._queries: list = []  # one occlusion query per object of a frame, reused
        self.proj = gl_projection_matrix(intrinsics, near_m, far_m)
        self.query_proj = gl_projection_matrix(self.query_intrinsics, near_m, far_m)
        self.near_m, self.far_m = near_m, far_m
        rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None, None]
        self._sky_cache: dict = {}
        self._rows = rows

    def _init_street(self, w: int, h: int) -> None:
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=TRUTH_FRAGMENT_SHADER)
        self.street_prog = ctx.program(vertex_shader=STREET_VERTEX_SHADER, fragment_shader=STREET_FRAGMENT_SHADER)
        self.shadow_prog = ctx.program(vertex_shader=STREET_VERTEX_SHADER, fragment_shader=SHADOW_FRAGMENT_SHADER)
        self.sky_prog = ctx.program(vertex_shader=SKY_VERTEX_SHADER, fragment_shader=SKY_FRAGMENT_SHADER)
        samples = min(STREET_SAMPLES, ctx.max_samples) if self.antialiasing == "msaa4" else 0
        self.scene_fbo = ctx.framebuffer([ctx.renderbuffer((w, h), 4, samples=samples)],
                                         ctx.depth_renderbuffer((w, h), samples=samples))
        self.resolved_fbo = ctx.framebuffer([ctx.renderbuffer((w, h), 4)]) if samples else self.scene_fbo
        tri = np.array([-1.0, -1.0, 3.0, -1.0, -1.0, 3.0], np.float32)
        self._sky_vao = ctx.vertex_array(self.sky_prog, [(ctx.buffer(tri.tobytes()), "2f", "in_xy")])
        self._noise = ctx.texture((NOISE_SIZE_PX, NOISE_SIZE_PX), 4, noise_texture().tobytes())
        self._noise.repeat_x = self._noise.repeat_y = True
        self._noise.build_mipmaps()
        self._noise.filter = self.moderngl.LINEAR_MIPMAP_LINEAR, self.moderngl.LINEAR
        for prog in (self.street_prog, self.sky_prog):
            _set(prog, "u_size", (float(w), float(h)))
            _set(prog, "u_noise", 0)

    def upload(self, vertices: np.ndarray):
        """A vertex array object for a mesh vertex array."""
        if vertices.shape[1] != VERTEX_FLOATS:
            raise ValueError(f"vertex arrays need {VERTEX_FLOATS} floats per vertex")
        vbo = self.ctx.buffer(np.ascontiguousarray(vertices, dtype=np.float32).tobytes())
        if self.style == "flat":
            return self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f 1f 1f", "in_pos", "in_normal", "in_color",
                                                      "in_id", "in_material")])
        truth, color = (self.ctx.vertex_array(prog, [_layout(prog, vbo)]) for prog in (self.prog, self.street_prog))
        # Shadows are cast by the mesh's bounding box: a dozen triangles instead of thousands.
        lo, hi = vertices[:, :3].min(axis=0), vertices[:, :3].max(axis=0)
        proxy = Mesh()
        proxy.box((lo + hi) / 2.0, (hi - lo) * np.array([0.92, 0.92, 1.0]), (0.0, 0.0, 0.0))
        proxy_vbo = self.ctx.buffer(proxy.array().tobytes())
        shadow = self.ctx.vertex_array(self.shadow_prog, [_layout(self.shadow_prog, proxy_vbo)])
        return _StreetMesh((vbo, proxy_vbo), truth, color, shadow)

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
        if self.style == "flat":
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
        depth = np.frombuffer(self.fbo.read(components=1, attachment=1, dtype="f4"), np.float32).reshape(h, w)[::-1]
        ids = np.frombuffer(self.fbo.read(components=1, attachment=2, dtype="f4"), np.float32).reshape(h, w)[::-1]
        depth = np.array(depth)  # writable copy
        if self.style == "flat":
            color = np.frombuffer(self.fbo.read(components=3, attachment=0), np.uint8).reshape(h, w, 3)[::-1]
            empty = depth <= 0.0
            color = np.where(empty[:, :, None], self._sky(lighting), color)
        else:
            color = self._street_color(cam_to_world, view, scenery, drawn, lighting, noise_seed)
        visible = self._visible_objects(ids, drawn, view)
        return RenderResult(color=np.ascontiguousarray(color), depth_m=depth, visible=visible)

    def _street_color(self, cam_to_world: np.ndarray, view: np.ndarray, scenery, drawn: list[RenderItem],
                      lighting: Lighting, noise_seed: float) -> np.ndarray:
        import cv2

        mgl = self.moderngl
        ctx = self.ctx
        w, h = self.intrinsics.width, self.intrinsics.height
        # Where in the noise texture this frame's sensor noise starts: a different place for each seed.
        offset = (float(int(noise_seed * 37.0) % NOISE_SIZE_PX), float(int(noise_seed * 101.0 + 17.0) % NOISE_SIZE_PX))
        self._noise.use(location=0)
        self.scene_fbo.use()
        self.scene_fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        ctx.enable(mgl.DEPTH_TEST | mgl.CULL_FACE)
        prog = self.street_prog
        prog["u_view"].write(_gl_mat(view))
        prog["u_proj"].write(_gl_mat(self.proj))
        for name in ("sun_dir", "sun_color", "ambient", "sky_top", "sky_horizon"):
            _set(prog, f"u_{name}", getattr(lighting, name))
        _set(prog, "u_cam_pos", tuple(float(v) for v in cam_to_world[:3, 3]))
        _set(prog, "u_noise_offset", offset)
        prog["u_model"].write(_gl_mat(np.eye(4)))
        scenery.color.render(mgl.TRIANGLES)
        for item in drawn:
            prog["u_model"].write(_gl_mat(item.model))
            item.vao.color.render(mgl.TRIANGLES)
        # Planar sun shadows on the ground, cast by each object's box: multiply what is there by the shadowed
        # share of the light. Depth writes keep overlapping faces from darkening a pixel twice.
        shadow = self.shadow_prog
        shadow["u_view"].write(_gl_mat(view))
        shadow["u_proj"].write(_gl_mat(self.proj))
        sun_z = max(lighting.sun_dir[2], 0.0)
        _set(shadow, "u_shadow", tuple(
            float(a * 0.86 / (a * 0.86 + c * sun_z)) for a, c in zip(lighting.ambient, lighting.sun_color)))
        project = shadow_matrix(lighting.sun_dir, SHADOW_PLANE_Z_M)
        ctx.disable(mgl.CULL_FACE)
        ctx.enable(mgl.BLEND)
        ctx.blend_func = mgl.ZERO, mgl.SRC_COLOR
        for item in drawn:
            shadow["u_model"].write(_gl_mat(project @ item.model))
            item.vao.shadow.render(mgl.TRIANGLES)
        ctx.disable(mgl.BLEND)
        ctx.blend_func = mgl.DEFAULT_BLENDING
        # The sky last, only on the samples nothing covers: a gradient down to the horizon's row.
        forward = cam_to_world[:3, 2]
        pitch = math.asin(max(-1.0, min(1.0, forward[2])))
        sky = self.sky_prog
        _set(sky, "u_sky_top", lighting.sky_top)
        _set(sky, "u_sky_horizon", lighting.sky_horizon)
        _set(sky, "u_noise_offset", offset)
        _set(sky, "u_horizon_row", float(self.intrinsics.cy - self.intrinsics.fy * math.tan(pitch)))
        ctx.depth_func = "<="
        self._sky_vao.render(mgl.TRIANGLES)
        ctx.depth_func = "<"
        ctx.enable(mgl.CULL_FACE)
        if self.resolved_fbo is not self.scene_fbo:
            ctx.copy_framebuffer(self.resolved_fbo, self.scene_fbo)
        color = np.frombuffer(self.resolved_fbo.read(components=3), np.uint8).reshape(h, w, 3)[::-1]
        return cv2.GaussianBlur(color, (0, 0), STREET_BLUR_SIGMA_PX)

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
        """Pixels each object covers with nothing in front, in the enlarged query frame.

        Each object's clear and draws are cut (scissored) to where its bounding cube projects, and every
        query is read only after all are issued: one flush of the pipeline per frame instead of one per object
        (llvmpipe runs the whole deferred scene, every tile of the frame, at each read). The counts are exact
        either way: nothing of an object falls outside its bound.
        """
        mgl = self.moderngl
        ctx = self.ctx
        prog = self.prog
        prog["u_proj"].write(_gl_mat(self.query_proj))
        self.query_fbo.use()
        items = [item for item in drawn if item.object_id in wanted]
        while len(self._queries) < len(items):
            self._queries.append(ctx.query(samples=True))
        to_window = self.query_proj @ view
        for item, query in zip(items, self._queries):
            box = self._query_window_box(item, to_window)
            self.query_fbo.scissor = box
            self.query_fbo.clear(depth=1.0, viewport=box)
            prog["u_model"].write(_gl_mat(item.model))
            ctx.depth_func = "<="
            item.vao.render(mgl.TRIANGLES)  # lay down the object's own nearest surface
            ctx.depth_func = "=="
            with query:
                item.vao.render(mgl.TRIANGLES)  # each covered pixel passes exactly once
        self.query_fbo.scissor = None
        ctx.depth_func = "<"
        prog["u_proj"].write(_gl_mat(self.proj))
        return {item.object_id: int(query.samples) for item, query in zip(items, self._queries)}

    def _query_window_box(self, item: RenderItem, to_window: np.ndarray) -> tuple[int, int, int, int]:
        """(x, y, width, height) in the query frame's window pixels that hold all of ``item``: the projection
        of the cube of half-side ``radius_m`` round its centre (the bound ``_in_view`` assumes too), a pixel
        of margin; the whole frame when the cube reaches behind the near plane."""
        w, h = self.query_intrinsics.width, self.query_intrinsics.height
        corners = np.ones((8, 4))
        corners[:, :3] = item.model[:3, 3] + item.radius_m * _CUBE_CORNERS
        clip = corners @ to_window.T
        if np.any(clip[:, 3] <= self.near_m):
            return 0, 0, w, h
        x = (clip[:, 0] / clip[:, 3] + 1.0) * (w / 2.0)
        y = (clip[:, 1] / clip[:, 3] + 1.0) * (h / 2.0)
        x0, y0 = max(int(math.floor(x.min())) - 1, 0), max(int(math.floor(y.min())) - 1, 0)
        x1, y1 = min(int(math.ceil(x.max())) + 1, w), min(int(math.ceil(y.max())) + 1, h)
        if x1 <= x0 or y1 <= y0:
            return 0, 0, 0, 0
        return x0, y0, x1 - x0, y1 - y0
