"""Headless OpenGL renderer of the aircraft model as seen by the rig cameras (moderngl, EGL).

Per camera and frame:

1. **Model pass** (multisample FBO, ``settings.samples`` MSAA): the textured, Lambert + ambient lit mesh,
   z-buffered, drawn with a projection that is *exactly* the camera's ``K`` (OpenCV pixel centres at integer
   coordinates: GL window coordinate = pixel + 0.5; image row 0 = GL window row 0, so no flip), into an
   undistorted canvas slightly larger than the image when the lens has distortion. The texture is integrated
   over each pixel (4 × 4 taps, or the lens PSF's n × n: :func:`texture_taps`), not read once at its centre.
   Output: premultiplied grey and coverage. Only the model's projected bounding box is cleared and drawn
   (scissor).
2. **Motion blur** (``exposure_s > 0``): the model pass is repeated for sub-frame poses spread over the exposure
   and averaged in a float accumulation buffer.
3. **Sensor pass** (image size): each output pixel looks up its undistorted canvas position through a map built
   from the camera's distortion model (Newton inverse of OpenCV's model), samples the model bilinearly,
   composites it over the pre-rendered (equally distorted) tunnel background, adds seeded read + shot noise
   from an integer hash (no per-frame numpy RNG), and writes 8-bit grey.

So a body point ``p_b`` at attitude ``q_eb`` and position ``p_e`` is drawn where
``camera.project(R_eb p_b + p_e)`` (``cv2.projectPoints``) puts it; ``tests/test_sim_render.py`` pins this to
< 0.1 px in both views.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.conventions import matrix_from_quaternion
from fusion.errors import RigInputError
from vision.aircraft import AircraftModel
from vision.camera import Camera, distort_normalized, undistort_normalized
from vision.sim.tunnel import tunnel_mesh, tunnel_textures

__all__ = ["BACKGROUNDS", "TEXTURE_FILTERS", "RenderError", "RenderSettings", "Renderer", "frame_seed", "texture_taps"]

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

TEXTURE_FILTERS = ("pixel", "centre")
"""``pixel``: the texture integrated over each pixel (:func:`texture_taps`); ``centre``: one trilinear read at the
pixel centre (16× fewer texture reads; its mip blend follows the foreshortening, so surface patches seem to move
with the attitude by a few hundredths of a pixel — see docs/vision.md, "Accuracy and image size")."""

BACKGROUNDS = ("tunnel", "none")
"""``tunnel``: textured floor and far wall of the test section; ``none``: black (tests, masks)."""

_NEAR_M, _FAR_M = 0.05, 40.0
_BBOX_PAD_PX = 3


class RenderError(RigInputError):
    """The renderer cannot run here (no EGL/OpenGL 3.3 context) or was given an unusable scene.

    A subclass of :class:`RigInputError` so that the command line reports it as one line.
    """


@dataclass(frozen=True)
class RenderSettings:
    """Renderer settings; defaults are the simulator's (rig.toml ``[render]``).

    Attributes:
        samples: MSAA samples per pixel (1 = no anti-aliasing; 2, 4; 8 where the driver has it).
        read_noise_dn: sensor read noise, 1σ in 8-bit digital numbers (0 = off).
        shot_noise_gain: photon-noise variance per DN of signal (σ² = read² + gain·I); 0 = off.
        exposure_s: exposure time for motion blur (0 = instantaneous).
        blur_subframes: sub-frames averaged over the exposure (used when ``exposure_s > 0``).
        background: one of :data:`BACKGROUNDS`.
        ambient: ambient light level (fraction of albedo).
        key_light: gain of the key light (tunnel lights above, forward, starboard).
        fill_light: gain of the fill light (from starboard/east, towards the side camera).
        gain: overall exposure gain (grey = 255 · gain · albedo · shading, clipped).
        psf_sigma_px: optical blur of the painted texture, Gaussian 1σ in image pixels (the lens's PSF; 0 = a
            perfect lens). The texture is integrated over each pixel's square (convolved with this PSF) by
            several taps per pixel (:func:`texture_taps`); the outline is anti-aliased by MSAA.
        texture_filter: one of :data:`TEXTURE_FILTERS` (``centre`` only without optical blur).
    """

    samples: int = 4
    read_noise_dn: float = 1.5
    shot_noise_gain: float = 0.02
    exposure_s: float = 0.0
    blur_subframes: int = 5
    background: str = "tunnel"
    ambient: float = 0.38
    key_light: float = 0.62
    fill_light: float = 0.22
    gain: float = 1.0
    psf_sigma_px: float = 0.0
    texture_filter: str = "pixel"

    def __post_init__(self) -> None:
        if self.samples not in (1, 2, 4, 8):
            raise RigInputError(f"render.samples: expected 1, 2, 4 or 8, got {self.samples!r}")
        for name in ("read_noise_dn", "shot_noise_gain", "exposure_s", "ambient", "key_light", "fill_light",
                     "psf_sigma_px"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise RigInputError(f"render.{name}: expected a finite number >= 0, got {v!r}")
        if not isinstance(self.gain, int | float) or not 0 < self.gain <= 10:
            raise RigInputError(f"render.gain: expected 0 < gain <= 10, got {self.gain!r}")
        if self.psf_sigma_px > 3.0:
            raise RigInputError(f"render.psf_sigma_px: expected <= 3 px, got {self.psf_sigma_px!r}")
        if self.exposure_s > 0.5:
            raise RigInputError(f"render.exposure_s: expected <= 0.5 s, got {self.exposure_s!r}")
        if not isinstance(self.blur_subframes, int) or not 1 <= self.blur_subframes <= 64:
            raise RigInputError(f"render.blur_subframes: expected an integer 1..64, got {self.blur_subframes!r}")
        if self.texture_filter not in TEXTURE_FILTERS:
            raise RigInputError(f"render.texture_filter: expected one of {', '.join(TEXTURE_FILTERS)}, "
                                f"got {self.texture_filter!r}")
        if self.texture_filter == "centre" and self.psf_sigma_px > 0:
            raise RigInputError("render.texture_filter = 'centre' reads the texture once per pixel: it cannot apply "
                                f"psf_sigma_px = {self.psf_sigma_px!r} (use 'pixel')")
        if self.background not in BACKGROUNDS:
            raise RigInputError(f"render.background: expected one of {', '.join(BACKGROUNDS)}, "
                                f"got {self.background!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for rig.toml ``[render]``."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def subframe_offsets_s(self) -> FloatArray:
        """Sub-frame times relative to the frame time (mid-exposure), (S,) s; ``[0]`` without blur."""
        if self.exposure_s <= 0 or self.blur_subframes == 1:
            return np.zeros(1)
        k = np.arange(self.blur_subframes)
        return np.asarray(self.exposure_s * ((k + 0.5) / self.blur_subframes - 0.5), dtype=np.float64)


def frame_seed(seed: int, frame_index: int, camera_index: int) -> int:
    """A 32-bit noise seed for one frame of one camera, derived from the run seed."""
    return int(np.random.SeedSequence([seed & 0xFFFFFFFF, frame_index, camera_index]).generate_state(1)[0])


# --- shaders -------------------------------------------------------------------------------------------------

_MODEL_VS = """
#version 330
uniform mat4 mvp;        // clip from body
uniform mat3 R_eb;       // body -> earth
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in float in_albedo;
out vec3 v_normal_e;
out vec2 v_uv;
out float v_albedo;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_normal_e = R_eb * in_normal;
    v_uv = in_uv;
    v_albedo = in_albedo;
}
"""

_MODEL_FS = """
#version 330
uniform sampler2D albedo_tex;
uniform int use_texture;
uniform vec3 key_dir_e;    // unit, towards the light
uniform vec3 fill_dir_e;
uniform float ambient;
uniform float key_gain;
uniform float fill_gain;
uniform float gain;
in vec3 v_normal_e;
in vec2 v_uv;
in float v_albedo;
out vec2 frag;             // premultiplied grey, coverage
// The texture integrated over the pixel, as a sensor does (taps unrolled by _model_source).
float albedo() {
    vec2 ux = dFdx(v_uv);
    vec2 uy = dFdy(v_uv);
    float s = 0.0;
    ALBEDO_TAPS
    return s;
}
void main() {
    float a = use_texture == 1 ? albedo() : v_albedo;
    vec3 n = normalize(v_normal_e);
    float shade = ambient + key_gain * max(dot(n, key_dir_e), 0.0) + fill_gain * max(dot(n, fill_dir_e), 0.0);
    frag = vec2(clamp(gain * a * shade, 0.0, 1.0), 1.0);
}
"""

_QUAD_VS = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 0.0, 1.0); }
"""

_ACCUM_FS = """
#version 330
uniform sampler2D src;
uniform float weight;
out vec2 frag;
void main() { frag = weight * texelFetch(src, ivec2(gl_FragCoord.xy), 0).rg; }
"""

_SENSOR_FS = """
#version 330
// Packs 4 horizontally adjacent output pixels per fragment (RGBA8 target of width ceil(W/4)): llvmpipe's
// per-fragment and per-fetch overheads dominate, so this is ~3x faster than one pixel per fragment.
// Compiled in variants (#define USE_MAP, USE_BG, USE_NOISE, COMPOSITE): llvmpipe executes both sides of
// a branch under a lane mask, so run-time switches would pay for every path on every pixel. The frame is
// drawn as background(+noise) passes scissored to the strips around the model's box and a COMPOSITE pass
// scissored to the box.
uniform sampler2D model_tex;   // canvas: premultiplied grey, coverage
uniform sampler2D map_tex;     // per output pixel: canvas texture coordinates (RG32F)
uniform sampler2D bg_tex;      // packed background grey, 4 pixels per texel (RGBA8)
uniform vec2 canvas_size;
uniform vec2 margin;           // canvas offset of the image (pixels), no-map case
uniform vec4 canvas_bbox;      // canvas pixels drawn this frame, inset so bilinear taps stay inside
uniform uint seed;
uniform float read_var;        // (read noise / 255)^2
uniform float shot_gain;       // variance per unit signal, normalised units
out vec4 frag;

uint hash(uint x) {
    x ^= x >> 16u; x *= 0x7feb352du; x ^= x >> 15u; x *= 0x846ca68bu; x ^= x >> 16u;
    return x;
}

float unit_deviate(uint h) {
    // Irwin-Hall(4) from the four bytes of a hash: near-Gaussian, unit variance, |g| <= 3.46
    float s = float(h & 255u) + float((h >> 8u) & 255u) + float((h >> 16u) & 255u) + float(h >> 24u);
    return (s * (1.0 / 255.0) - 2.0) * 1.7320508;
}

void main() {
    ivec2 q = ivec2(gl_FragCoord.xy);
#ifdef USE_BG
    vec4 v = texelFetch(bg_tex, q, 0);
#else
    vec4 v = vec4(0.0);
#endif
#ifdef COMPOSITE
    int x0 = 4 * q.x;
    for (int i = 0; i < 4; ++i) {
        ivec2 p = ivec2(x0 + i, q.y);
#ifdef USE_MAP
        vec2 c = texelFetch(map_tex, p, 0).rg;
#else
        vec2 c = (vec2(p) + margin + 0.5) / canvas_size;
#endif
        vec2 cp = c * canvas_size;
        if (cp.x >= canvas_bbox.x && cp.y >= canvas_bbox.y && cp.x <= canvas_bbox.z && cp.y <= canvas_bbox.w) {
            vec2 m = texture(model_tex, c).rg;
            v[i] = m.r + (1.0 - m.g) * v[i];
        }
    }
#endif
#ifdef USE_NOISE
    uint h0 = hash(uint(q.x) ^ hash(uint(q.y) ^ seed));
    vec4 g = vec4(unit_deviate(hash(h0)), unit_deviate(hash(h0 ^ 0x9e3779b9u)),
                  unit_deviate(hash(h0 ^ 0x85ebca6bu)), unit_deviate(hash(h0 ^ 0xc2b2ae35u)));
    v += g * sqrt(read_var + shot_gain * max(v, vec4(0.0)));
#endif
    frag = v;
}
"""


_PIXEL_VARIANCE_PX2 = 1.0 / 12.0
"""Variance of a square pixel's uniform response (100 % fill factor), px²."""


def texture_taps(psf_sigma_px: float) -> tuple[FloatArray, FloatArray, float]:
    """The texture taps of one pixel: offsets (n², 2) from the pixel centre (pixels), weights (n²,) summing to 1
    and the footprint of each tap (pixels; it sets the tap's mip level).

    Without optical blur (``psf_sigma_px`` 0) the pixel's square is integrated by 4 × 4 equal taps, each reading
    the mip level of a quarter-pixel footprint. With blur, the square convolved with the
    lens's Gaussian PSF is taken as a Gaussian of the same variance (σ² = psf² + 1/12 px²), on n × n taps h
    apart (h = max(0.3 px, σ/2), n = min(6, ceil(3σ/h))). A single trilinear read at the pixel centre instead
    filters with the mip level of the whole pixel's footprint, whose blend between two levels follows the
    foreshortening: a patch's appearance, and so where it is found, then changes with the attitude.
    """
    if psf_sigma_px <= 0:
        r0 = (np.arange(4) - 1.5) * 0.25
        gx, gy = np.meshgrid(r0, r0)
        return np.column_stack([gx.ravel(), gy.ravel()]), np.full(16, 1.0 / 16.0), 0.25
    sigma = math.sqrt(psf_sigma_px**2 + _PIXEL_VARIANCE_PX2)
    h = max(0.3, sigma / 2.0)
    n = max(2, min(6, math.ceil(3.0 * sigma / h)))
    r = (np.arange(n) - (n - 1) / 2.0) * h
    ox, oy = np.meshgrid(r, r)
    offsets = np.column_stack([ox.ravel(), oy.ravel()])
    w = np.exp(-0.5 * np.sum(offsets**2, axis=1) / sigma**2)
    return offsets, w / w.sum(), h


def _model_source(psf_sigma_px: float, texture_filter: str = "pixel") -> str:
    """The model fragment shader with the texture taps of ``psf_sigma_px`` (:func:`texture_taps`) unrolled, or
    (``texture_filter`` ``centre``) one read at the pixel centre."""
    if texture_filter == "centre":
        return _MODEL_FS.replace("ALBEDO_TAPS", "s = texture(albedo_tex, v_uv).r;")
    offsets, weights, h = texture_taps(psf_sigma_px)
    # Each tap's mip level is that of the pixel's footprint scaled by h (the bias log2 h): the implicit derivatives
    # of v_uv + const · (ux, uy) are those of v_uv (dFdx is constant over a pixel quad).
    lines = [f"float b = {math.log2(h):.6f};"]
    for (ox, oy), w in zip(offsets, weights, strict=True):
        lines.append(f"    s += {w:.8f} * texture(albedo_tex, v_uv + {ox:.6f} * ux + {oy:.6f} * uy, b).r;")
    return _MODEL_FS.replace("ALBEDO_TAPS", "\n".join(lines))


def _sensor_source(*, use_map: bool, use_bg: bool, use_noise: bool, composite: bool) -> str:
    """The sensor fragment shader with its compile-time switches."""
    defines = [name for name, on in (("USE_MAP", use_map), ("USE_BG", use_bg), ("USE_NOISE", use_noise),
                                     ("COMPOSITE", composite)) if on]
    head, body = _SENSOR_FS.split("\n", 2)[1], _SENSOR_FS.split("\n", 2)[2]
    return head + "\n" + "".join(f"#define {d}\n" for d in defines) + body


# light directions in earth NED (towards the light): key above, ahead and to starboard; fill from starboard.
_KEY_DIR_E = np.array([0.35, 0.30, -1.0]) / np.linalg.norm([0.35, 0.30, -1.0])
_FILL_DIR_E = np.array([-0.2, 1.0, -0.25]) / np.linalg.norm([-0.2, 1.0, -0.25])


def _projection(K: FloatArray, width: int, height: int, near: float = _NEAR_M, far: float = _FAR_M) -> FloatArray:
    """4×4 GL clip-from-camera matrix reproducing pixel = K·X/Z with pixel centres at integers.

    NDC x = 2(u + 0.5)/W − 1 and y = 2(v + 0.5)/H − 1 (image row v = GL window row v), depth to [−1, 1].
    """
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0], P[0, 1], P[0, 2] = 2.0 * fx / width, 2.0 * s / width, 2.0 * (cx + 0.5) / width - 1.0
    P[1, 1], P[1, 2] = 2.0 * fy / height, 2.0 * (cy + 0.5) / height - 1.0
    P[2, 2], P[2, 3] = (far + near) / (far - near), -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def _gl_mat(M: FloatArray) -> bytes:
    """Column-major float32 bytes for a GL uniform."""
    return np.asarray(M, dtype=np.float32).T.copy().tobytes()


@dataclass
class _View:
    camera: Camera
    K_canvas: FloatArray
    canvas: tuple[int, int]
    margin: tuple[int, int]
    proj: FloatArray
    msaa: Any
    resolve: Any
    resolve_tex: Any
    accum: Any
    accum_tex: Any
    out: Any
    map_tex: Any
    bg_tex: Any


class Renderer:
    """Renders an :class:`AircraftModel` through a set of :class:`Camera` s (one image per camera).

    Use as a context manager or call :meth:`close`. Creating it opens a headless EGL OpenGL 3.3 context
    (Mesa llvmpipe works); :class:`RenderError` if that is not possible.
    """

    def __init__(self, model: AircraftModel, cameras: Sequence[Camera], settings: RenderSettings | None = None,
                 *, ctx: Any = None) -> None:
        self.model = model
        self.cameras = tuple(cameras)
        self.settings = settings if settings is not None else RenderSettings()
        if not self.cameras:
            raise RenderError("renderer: no cameras given")
        self._own_ctx = ctx is None
        self.ctx = ctx if ctx is not None else _create_context()
        try:
            self._setup()
        except Exception:
            self.close()
            raise

    # --- setup ----------------------------------------------------------------------------------------------

    def _setup(self) -> None:
        import moderngl

        ctx = self.ctx
        self._model_prog = ctx.program(vertex_shader=_MODEL_VS,
                                       fragment_shader=_model_source(self.settings.psf_sigma_px,
                                                                     self.settings.texture_filter))
        self._accum_prog = ctx.program(vertex_shader=_QUAD_VS, fragment_shader=_ACCUM_FS)
        self._sensor_progs: dict[tuple[bool, bool, bool, bool], tuple[Any, Any]] = {}
        quad = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], dtype=np.float32).tobytes())
        self._quad_accum = ctx.vertex_array(self._accum_prog, [(quad, "2f", "in_xy")])
        self._quad = quad
        self._model_vao, self._model_tex = self._upload_mesh(
            self.model.vertices_b_m, self.model.faces, self.model.normals_b, self.model.uv, self.model.texture,
            self.model.vertex_albedo)
        self._bbox_b = _hull_points(self.model.vertices_b_m)
        self._views = [self._make_view(cam) for cam in self.cameras]
        # image row v = GL window row v mirrors the usual orientation, so outward (counter-clockwise seen
        # from outside) faces appear clockwise in window coordinates
        ctx.front_face = "cw"
        if self.settings.background == "tunnel":
            self._render_backgrounds()
        del moderngl

    def _upload_mesh(self, v: FloatArray, f: NDArray[np.int32], n: FloatArray | None, uv: ArrayLike | None,
                     tex: U8Array | None, albedo: ArrayLike | None) -> tuple[Any, Any]:
        import moderngl

        from vision.sim.mesh_build import smooth_normals

        ctx = self.ctx
        normals = n if n is not None else smooth_normals(v, f)
        uv_a = np.zeros((len(v), 2), np.float32) if uv is None else np.asarray(uv, np.float32)
        alb = np.full(len(v), 0.7, np.float32) if albedo is None else np.asarray(albedo, np.float32)
        data = np.column_stack([v, normals, uv_a, alb]).astype(np.float32)
        vbo = ctx.buffer(data.tobytes())
        ibo = ctx.buffer(np.asarray(f, dtype=np.int32).tobytes())
        vao = ctx.vertex_array(self._model_prog, [(vbo, "3f 3f 2f 1f", "in_pos", "in_normal", "in_uv", "in_albedo")],
                               ibo)
        texture = None
        if tex is not None:
            t = np.ascontiguousarray(tex, dtype=np.uint8)
            texture = ctx.texture((t.shape[1], t.shape[0]), 1, t.tobytes(), alignment=1)
            texture.build_mipmaps()
            texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            texture.repeat_x = texture.repeat_y = False
        return vao, texture

    def _make_view(self, cam: Camera) -> _View:
        import moderngl

        ctx = self.ctx
        W, H = cam.width, cam.height
        map_tex = None
        mx = my = 0
        K_canvas = cam.K.copy()
        canvas = (W, H)
        if cam.has_distortion:
            uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            pix = np.column_stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
            xd = pix @ np.linalg.inv(cam.K).T
            xu = undistort_normalized(xd[:, :2], cam.dist)
            pu = np.column_stack([xu, np.ones(len(xu))]) @ cam.K.T
            lo, hi = pu[:, :2].min(axis=0), pu[:, :2].max(axis=0)
            mx = max(0, math.ceil(-lo[0])) + 2
            my = max(0, math.ceil(-lo[1])) + 2
            canvas = (W + mx + max(0, math.ceil(hi[0] - (W - 1))) + 2, H + my + max(0, math.ceil(hi[1] - (H - 1))) + 2)
            if canvas[0] > 3 * W or canvas[1] > 3 * H:
                raise RenderError(f"camera {cam.name}: distortion {cam.dist.tolist()} is too strong to render")
            coords = np.column_stack([(pu[:, 0] + mx + 0.5) / canvas[0], (pu[:, 1] + my + 0.5) / canvas[1]])
            map_tex = ctx.texture((W, H), 2, coords.astype(np.float32).tobytes(), dtype="f4")
            map_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            K_canvas[0, 2] += mx
            K_canvas[1, 2] += my
        s = self.settings.samples
        if s > ctx.max_samples:
            raise RenderError(f"render.samples = {s}: this OpenGL driver supports at most {ctx.max_samples}")
        msaa = ctx.framebuffer([ctx.renderbuffer(canvas, 2, samples=s if s > 1 else 0)],
                               ctx.depth_renderbuffer(canvas, samples=s if s > 1 else 0))
        resolve_tex = ctx.texture(canvas, 2)
        resolve_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        resolve_tex.repeat_x = resolve_tex.repeat_y = False
        resolve = ctx.framebuffer([resolve_tex])
        accum_tex = accum = None
        if len(self.settings.subframe_offsets_s()) > 1:
            accum_tex = ctx.texture(canvas, 2, dtype="f4")
            accum_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            accum_tex.repeat_x = accum_tex.repeat_y = False
            accum = ctx.framebuffer([accum_tex])
        out = ctx.framebuffer([ctx.renderbuffer(((W + 3) // 4, H), 4)])
        return _View(cam, K_canvas, canvas, (mx, my), _projection(K_canvas, *canvas), msaa, resolve, resolve_tex,
                     accum, accum_tex, out, map_tex, None)

    def _render_backgrounds(self) -> None:
        """Render the static tunnel once per camera, through the lens, into a float texture."""
        ctx = self.ctx
        v, f, n, uv, counts = tunnel_mesh()
        floor_tex, wall_tex = tunnel_textures()
        parts = []
        start = 0
        for tex, cnt in zip((floor_tex, wall_tex), counts, strict=True):
            faces = f[start:start + cnt]
            used = np.unique(faces)
            remap = np.full(len(v), -1, np.int32)
            remap[used] = np.arange(len(used), dtype=np.int32)
            vao, gltex = self._upload_mesh(v[used], remap[faces], n[used], uv[used], tex, None)
            parts.append((vao, gltex))
            start += cnt
        for view in self._views:
            W, H = view.camera.width, view.camera.height
            full = (0, 0, *view.canvas)
            view.msaa.use()
            view.msaa.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            ctx.enable(_depth_flag())
            for vao, gltex in parts:
                self._draw(view, vao, gltex, np.eye(3), np.zeros(3), use_texture=True)
            ctx.copy_framebuffer(view.resolve, view.msaa)
            bg_tex = ctx.texture(((W + 3) // 4, H), 4)
            fbo = ctx.framebuffer([bg_tex])
            self._sensor(view, fbo, view.resolve_tex, full, use_bg=False, seed=None)
            bg_tex.filter = (_nearest(), _nearest())
            view.bg_tex = bg_tex
            fbo.release()
        for vao, gltex in parts:
            vao.release()
            if gltex is not None:
                gltex.release()

    # --- drawing ----------------------------------------------------------------------------------------------

    def _draw(self, view: _View, vao: Any, tex: Any, R_eb: FloatArray, p_e: FloatArray, *, use_texture: bool) -> None:
        cam = view.camera
        MV = np.eye(4)
        MV[:3, :3] = cam.R_ce @ R_eb
        MV[:3, 3] = cam.R_ce @ p_e + cam.t_ce_m
        prog = self._model_prog
        prog["mvp"].write(_gl_mat(view.proj @ MV))
        prog["R_eb"].write(_gl_mat(R_eb))
        prog["use_texture"].value = 1 if (use_texture and tex is not None) else 0
        prog["key_dir_e"].value = tuple(_KEY_DIR_E)
        prog["fill_dir_e"].value = tuple(_FILL_DIR_E)
        st = self.settings
        prog["ambient"].value = st.ambient
        prog["key_gain"].value = st.key_light
        prog["fill_gain"].value = st.fill_light
        prog["gain"].value = st.gain
        if tex is not None:
            tex.use(0)
            prog["albedo_tex"].value = 0
        vao.render()

    def _bbox(self, view: _View, R_eb: FloatArray, p_e: FloatArray) -> tuple[int, int, int, int]:
        """Canvas pixel box (x0, y0, x1, y1), exclusive end, covering the model's projection (hull points)."""
        W, H = view.canvas
        cam = view.camera
        pc = (self._bbox_b @ R_eb.T + p_e) @ cam.R_ce.T + cam.t_ce_m
        if np.any(pc[:, 2] <= _NEAR_M):
            return 0, 0, W, H
        uv = pc[:, :2] / pc[:, 2:] @ view.K_canvas[:2, :2].T + view.K_canvas[:2, 2]
        x0 = max(0, math.floor(uv[:, 0].min()) - _BBOX_PAD_PX)
        y0 = max(0, math.floor(uv[:, 1].min()) - _BBOX_PAD_PX)
        x1 = min(W, math.ceil(uv[:, 0].max()) + 1 + _BBOX_PAD_PX)
        y1 = min(H, math.ceil(uv[:, 1].max()) + 1 + _BBOX_PAD_PX)
        if x1 <= x0 or y1 <= y0:
            return 0, 0, 0, 0
        return x0, y0, x1, y1

    def _out_bbox(self, view: _View, bbox: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        """Output-image pixel box (exclusive end) covering the canvas box ``bbox`` through the lens."""
        x0, y0, x1, y1 = bbox
        if x1 <= x0 or y1 <= y0:
            return 0, 0, 0, 0
        if view.map_tex is None:
            mx, my = view.margin
            return x0 - mx, y0 - my, x1 - mx, y1 - my
        t = np.linspace(0.0, 1.0, 17)
        xs = np.concatenate([x0 + (x1 - x0) * t, np.full(17, x1), x0 + (x1 - x0) * t, np.full(17, x0)])
        ys = np.concatenate([np.full(17, y0), y0 + (y1 - y0) * t, np.full(17, y1), y0 + (y1 - y0) * t])
        pts = np.column_stack([xs - 0.5, ys - 0.5, np.ones(len(xs))]) @ np.linalg.inv(view.K_canvas).T
        cam = view.camera
        d = distort_normalized(pts[:, :2], cam.dist)
        uv = np.column_stack([d, np.ones(len(d))]) @ cam.K.T
        W, H = cam.width, cam.height
        return (max(0, math.floor(uv[:, 0].min()) - 2), max(0, math.floor(uv[:, 1].min()) - 2),
                min(W, math.ceil(uv[:, 0].max()) + 3), min(H, math.ceil(uv[:, 1].max()) + 3))

    def _sensor_prog(self, key: tuple[bool, bool, bool, bool]) -> tuple[Any, Any]:
        """(program, quad vertex array) of one sensor-shader variant (use_map, use_bg, use_noise, composite)."""
        if key not in self._sensor_progs:
            src = _sensor_source(use_map=key[0], use_bg=key[1], use_noise=key[2], composite=key[3])
            prog = self.ctx.program(vertex_shader=_QUAD_VS, fragment_shader=src)
            self._sensor_progs[key] = (prog, self.ctx.vertex_array(prog, [(self._quad, "2f", "in_xy")]))
        return self._sensor_progs[key]

    def _sensor(self, view: _View, fbo: Any, model_tex: Any, bbox: tuple[int, int, int, int], *, use_bg: bool,
                seed: int | None) -> None:
        """Sensor pass into ``fbo``: background (+ noise) everywhere, model composited inside its output box."""
        st = self.settings
        ctx = self.ctx
        fbo.use()
        ctx.disable(_depth_flag())
        model_tex.use(0)
        if view.map_tex is not None:
            view.map_tex.use(1)
        if view.bg_tex is not None:
            view.bg_tex.use(2)
        use_map = view.map_tex is not None
        use_bg = use_bg and view.bg_tex is not None
        noise = seed is not None and (st.read_noise_dn > 0 or st.shot_noise_gain > 0)
        values: dict[str, Any] = {
            "model_tex": 0, "map_tex": 1, "bg_tex": 2,
            "canvas_size": (float(view.canvas[0]), float(view.canvas[1])),
            "margin": (float(view.margin[0]), float(view.margin[1])),
            "canvas_bbox": (bbox[0] + 1.5, bbox[1] + 1.5, bbox[2] - 1.5, bbox[3] - 1.5),
            "seed": int(np.random.SeedSequence(int(seed or 0) & 0xFFFFFFFF).generate_state(1)[0]),
            "read_var": (st.read_noise_dn / 255.0) ** 2,
            "shot_gain": st.shot_noise_gain / 255.0,
        }
        ox0, oy0, ox1, oy1 = self._out_bbox(view, bbox)
        W, H = view.camera.width, view.camera.height
        qx0, qx1 = max(0, ox0 // 4), min((W + 3) // 4, (ox1 + 3) // 4)
        oy0, oy1 = max(0, oy0), min(H, oy1)
        boxed = qx1 > qx0 and oy1 > oy0
        whole = boxed and qx0 == 0 and oy0 == 0 and qx1 == (W + 3) // 4 and oy1 == H
        passes: list[tuple[tuple[bool, bool, bool, bool], tuple[int, int, int, int] | None]] = []
        if boxed and not whole:
            # Background (+ noise) on the strips around the model's box, the composite inside it: every packed
            # pixel is computed once, by the same formula as a whole-image background pass under a composite
            # pass (the frame is identical), without paying twice for the box.
            qw = (W + 3) // 4
            strips = [(0, 0, qw, oy0), (0, oy1, qw, H - oy1), (0, oy0, qx0, oy1 - oy0), (qx1, oy0, qw - qx1, oy1 - oy0)]
            passes += [((use_map, use_bg, noise, False), sc) for sc in strips if sc[2] > 0 and sc[3] > 0]
            passes.append(((use_map, use_bg, noise, True), (qx0, oy0, qx1 - qx0, oy1 - oy0)))
        else:
            passes.append(((use_map, use_bg, noise, whole), None))
        for key, scissor in passes:
            prog, vao = self._sensor_prog(key)
            for name, value in values.items():
                if name in prog:
                    prog[name].value = value
            ctx.scissor = scissor
            vao.render(mode=_triangles())
        ctx.scissor = None

    def render(self, q_eb: ArrayLike, position_e_m: ArrayLike = (0.0, 0.0, 0.0), *, seed: int,
               stage_done: Callable[[str], None] | None = None) -> list[U8Array]:
        """One image per camera (same order), each (H, W) uint8 grey.

        Args:
            q_eb: (4,) attitude quaternion body → earth, or (S, 4) sub-frame attitudes to average (motion blur).
            position_e_m: (3,) centre of rotation in earth NED metres, or (S, 3) per sub-frame.
            seed: noise seed of this frame (see :func:`frame_seed`); the same seed gives the same image.
            stage_done: profiling only (bench/render.py ``--stages``): called with ``"model"``, ``"resolve"``,
                ``"blur"`` (sub-frame accumulation), ``"sensor"`` and ``"readback"`` as each stage of a view
                ends, the GL work finished first (which serialises the driver's threads; the images are the same).
        """
        q = np.asarray(q_eb, dtype=np.float64).reshape(-1, 4)
        p = np.asarray(position_e_m, dtype=np.float64).reshape(-1, 3)
        if len(p) == 1 and len(q) > 1:
            p = np.repeat(p, len(q), axis=0)
        if len(p) != len(q) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(p))):
            raise RenderError(f"render: need matching finite poses, got q {q.shape}, position {p.shape}")
        R = matrix_from_quaternion(q).reshape(-1, 3, 3)
        images = []
        # This renderer's context made current: another renderer opened since leaves its own current, and drawing
        # here would go into it. Entered only, never exited: moderngl's exit restores the context current before
        # (none, for a standalone context), and a renderer built later on this shared context would then have none.
        self.ctx.__enter__()
        for ci, view in enumerate(self._views):
            images.append(self._render_view(view, R, p, frame_seed(seed, 0, ci), stage_done))
        return images

    def _render_view(self, view: _View, R: FloatArray, p: FloatArray, seed: int,
                     stage_done: Callable[[str], None] | None = None) -> U8Array:
        ctx = self.ctx

        def done(stage: str) -> None:
            if stage_done is not None:
                ctx.finish()
                stage_done(stage)

        boxes = [self._bbox(view, R[k], p[k]) for k in range(len(R))]
        bb = (min(b[0] for b in boxes), min(b[1] for b in boxes), max(b[2] for b in boxes), max(b[3] for b in boxes))
        model_tex = view.resolve_tex
        if bb[2] > bb[0] and bb[3] > bb[1]:
            vp = (bb[0], bb[1], bb[2] - bb[0], bb[3] - bb[1])
            blur = len(R) > 1 and view.accum is not None
            if blur:
                view.accum.use()
                view.accum.clear(0.0, 0.0, 0.0, 0.0, viewport=vp)
            for k in range(len(R)):
                view.msaa.use()
                view.msaa.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=vp)
                ctx.scissor = vp
                ctx.enable(_depth_flag())
                if self.model.closed_outward:
                    ctx.enable(_cull_flag())
                self._draw(view, self._model_vao, self._model_tex, R[k], p[k], use_texture=True)
                ctx.disable(_cull_flag())
                done("model")
                # the blit honours the scissor: resolve only the model's box
                view.resolve.use()
                ctx.scissor = vp
                ctx.copy_framebuffer(view.resolve, view.msaa)
                ctx.scissor = None
                done("resolve")
                if len(R) > 1:
                    if view.accum is None:
                        raise RenderError("render: sub-frame poses given but settings.exposure_s is 0")
                    view.accum.use()
                    ctx.disable(_depth_flag())
                    ctx.enable(_blend_flag())
                    ctx.blend_func = (1, 1)  # ONE, ONE
                    ctx.scissor = vp
                    view.resolve_tex.use(0)
                    self._accum_prog["src"].value = 0
                    self._accum_prog["weight"].value = 1.0 / len(R)
                    self._quad_accum.render(mode=_triangles())
                    ctx.scissor = None
                    ctx.disable(_blend_flag())
                    done("blur")
            if blur:
                model_tex = view.accum_tex
        self._sensor(view, view.out, model_tex, bb, use_bg=True, seed=seed)
        done("sensor")
        W, H = view.camera.width, view.camera.height
        # read into a fresh writable buffer: the packed rows are the image's when W is a multiple of 4 (no copy)
        buf = bytearray(4 * ((W + 3) // 4) * H)
        view.out.read_into(buf, components=4, alignment=1)
        packed = np.frombuffer(buf, dtype=np.uint8).reshape(H, -1)
        image = packed if packed.shape[1] == W else packed[:, :W].copy()
        done("readback")
        return image

    # --- lifetime ---------------------------------------------------------------------------------------------

    def close(self) -> None:
        """Release the GL context (if this renderer created it)."""
        ctx = getattr(self, "ctx", None)
        if ctx is not None and self._own_ctx:
            with contextlib.suppress(Exception):
                ctx.release()
        self.ctx = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _hull_points(vertices_b_m: FloatArray) -> FloatArray:
    """Vertices of the convex hull (K, 3) of the mesh, slightly inflated: their projection bounds the model's."""
    from scipy.spatial import ConvexHull

    v = np.asarray(vertices_b_m, dtype=np.float64)
    try:
        hull = v[ConvexHull(v).vertices]
    except Exception:  # degenerate (flat) mesh: fall back to the bounding box
        lo, hi = v.min(axis=0), v.max(axis=0)
        hull = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = hull.mean(axis=0)
    return np.asarray(c + (hull - c) * 1.01 + 0.002 * np.sign(hull - c), dtype=np.float64)


def _depth_flag() -> int:
    import moderngl

    return int(moderngl.DEPTH_TEST)


def _cull_flag() -> int:
    import moderngl

    return int(moderngl.CULL_FACE)


def _blend_flag() -> int:
    import moderngl

    return int(moderngl.BLEND)


def _triangles() -> int:
    import moderngl

    return int(moderngl.TRIANGLES)


def _nearest() -> int:
    import moderngl

    return int(moderngl.NEAREST)


def _create_context() -> Any:
    """A headless OpenGL 3.3 context through EGL, or :class:`RenderError` naming what is missing."""
    try:
        import moderngl
    except ImportError as exc:  # pragma: no cover - moderngl is a dependency
        raise RenderError(f"renderer: moderngl is not installed ({exc})") from exc
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=330)  # type: ignore[arg-type]
    except Exception as exc:
        raise RenderError(
            "renderer: cannot create a headless OpenGL 3.3 context through EGL "
            f"({type(exc).__name__}: {exc}). Install Mesa's EGL/GL drivers (Debian: libegl1 libgl1-mesa-dri) "
            "or use a GPU driver that provides EGL."
        ) from exc
    return ctx
