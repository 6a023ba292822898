"""``surface``: many natural-texture points on the model surface, anchored to their reference appearance,
fitted jointly in both cameras.

Per camera:

1. **Detection** (first frame, and later whenever too few points survive): Shi–Tomasi corners inside the
   model's silhouette (mesh rasterised at the current pose, eroded away from the outline), sub-pixel refined;
   each pixel's ray is cast onto the mesh at the current pose (Möller–Trumbore) to get its **body
   coordinates** and surface normal. Corners whose neighbourhood is not one smooth surface patch (the
   outline of a wing seen over the fuselage, a crease) are rejected by casting four neighbour rays. The
   patch around the corner is stored as the point's **reference appearance** (with its gradients).
2. **Tracking**, every frame: the pose is predicted (constant angular and linear velocity); points whose
   normal faces away (or that the mesh occludes, checked every few frames) are dropped; pyramidal KLT with a
   forward–backward check moves each point from the previous frame, started at its predicted position.
3. **Re-anchoring**: each KLT track is refined by aligning the point's *reference* patch, warped by the
   local affine map the surface plane induces between the reference and the predicted pose, to the current
   image (inverse-compositional Gauss–Newton on translation, with gain/offset). The track therefore cannot
   drift away from the reference appearance; a patch that no longer matches (low NCC, large correction)
   is not used.
4. **Pose**: robust joint reprojection fit over both cameras (:func:`vision.estimators.posefit.fit_pose`),
   warm-started at the prediction; 1σ from the fit covariance; poor fits are flagged ``ok=False``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.conventions import (
    euler_from_matrix,
    quaternion_from_euler,
    quaternion_from_matrix,
    rotvec_from_quaternion,
    wrap_angle_rad,
)
from fusion.errors import RigInputError
from vision.camera import Camera
from vision.estimators.base import ModelLike, VisionMeasurement, VisionSettings
from vision.estimators.geometry import project_pinhole, undistort_to_ideal_pixels
from vision.estimators.posefit import PoseObservations, euler_covariance, fit_pose, rotation_exp
from vision.features import crop_box, detect_harris, track_lk

__all__ = ["SurfaceEstimator", "align_templates", "cast_pixels", "mesh_mask"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_TANGENT_STEP_M = 2e-3
"""Step along the surface tangents for the local affine map (metres)."""
_NEIGHBOUR_PLANARITY = 0.15
"""Neighbour hits may leave the centre's tangent plane by this fraction of their distance from it."""
_OUTLIER_PX = 3.0
"""Observations with a reprojection residual above this after the fit are dropped and refitted."""
_MAX_MISSES = 8
"""A facing point that fails this many frames in a row is retired."""
_POOL_FACTOR = 4
"""Retired points are purged when the pool exceeds this multiple of the per-view target."""
_DETECT_SPACING_PX = 9.0
"""Minimum spacing of surface features (pixels)."""
_REDETECT_MIN_GAP = 10
"""Frames between re-detection attempts in one view (detection costs tens of milliseconds)."""
_KLT_FALLBACK_FRACTION = 0.5
"""If fewer than this fraction of a view's points align from the predicted pose, KLT tracks them first."""


def _unit(v: FloatArray) -> FloatArray:
    return np.asarray(v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-15))


def mesh_mask(camera: Camera, triangles_e_m: FloatArray) -> NDArray[np.uint8]:
    """Silhouette mask (H, W) uint8 (255 on the model) of earth triangles (F, 3, 3) in ``camera``."""
    uv = camera.project(triangles_e_m.reshape(-1, 3)).reshape(-1, 3, 2)
    mask = np.zeros((camera.height, camera.width), dtype=np.uint8)
    good = np.all(np.isfinite(uv), axis=(1, 2)) & np.all(np.abs(uv) < 1e5, axis=(1, 2))
    pts = np.round(uv[good] * 4.0).astype(np.int32)
    # One call per triangle: fillPoly on a list of overlapping polygons fills by the even-odd rule.
    for tri in pts:
        cv2.fillConvexPoly(mask, tri, 255, lineType=cv2.LINE_8, shift=2)
    return mask


def cast_pixels(
    camera: Camera, uv_px: FloatArray, triangles_e_m: FloatArray, tri_uv_px: FloatArray | None = None
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Cast the viewing rays of pixels (N, 2) onto earth triangles (F, 3, 3).

    Only (ray, face) pairs whose projected face bounding box contains the pixel are tested (a cheap 2D
    prefilter), then Möller–Trumbore. ``tri_uv_px`` (F, 3, 2) may pass the triangles' *ideal* (pinhole,
    :func:`vision.estimators.geometry.project_pinhole`) pixels if known.

    Returns: ``(points_e_m (N, 3), face (N,))``, NaN / −1 where the ray misses the mesh.
    """
    n = len(uv_px)
    pts = np.full((n, 3), np.nan)
    faces = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return pts, faces
    # The 2D prefilter works on ideal (distortion-free) pixels: a pinhole projection is cheap.
    if tri_uv_px is None:
        tri_uv_px = project_pinhole(camera, triangles_e_m.reshape(-1, 3)).reshape(-1, 3, 2)
    uv_px = undistort_to_ideal_pixels(camera, uv_px)
    lo = tri_uv_px.min(axis=1) - 1.0
    hi = tri_uv_px.max(axis=1) + 1.0
    origin = camera.center_e_m
    xy = (uv_px - camera.K[:2, 2]) @ np.linalg.inv(camera.K[:2, :2]).T
    d_c = np.column_stack([xy, np.ones(n)])
    dirs = _unit(d_c @ camera.R_ce)
    v0 = triangles_e_m[:, 0]
    e1 = triangles_e_m[:, 1] - v0
    e2 = triangles_e_m[:, 2] - v0
    t_best = np.full(n, np.inf)
    chunk = max(1, 4_000_000 // max(len(triangles_e_m), 1))
    for s in range(0, n, chunk):
        u = uv_px[s : s + chunk]
        inside = (
            (u[:, None, 0] >= lo[None, :, 0]) & (u[:, None, 0] <= hi[None, :, 0])
            & (u[:, None, 1] >= lo[None, :, 1]) & (u[:, None, 1] <= hi[None, :, 1])
        )
        ri, fi = np.nonzero(inside)
        if len(ri) == 0:
            continue
        d = dirs[s + ri]
        p = np.cross(d, e2[fi])
        det = np.einsum("ij,ij->i", p, e1[fi])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tv = origin - v0[fi]
            bu = np.einsum("ij,ij->i", tv, p) * inv
            q = np.cross(tv, e1[fi])
            bv = np.einsum("ij,ij->i", q, d) * inv
            t = np.einsum("ij,ij->i", q, e2[fi]) * inv
        hit = (np.abs(det) > 1e-15) & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 1e-6)
        if not np.any(hit):
            continue
        ri, fi, t = ri[hit] + s, fi[hit], t[hit]
        order = np.lexsort((t, ri))
        ri, fi, t = ri[order], fi[order], t[order]
        first = np.ones(len(ri), dtype=bool)
        first[1:] = ri[1:] != ri[:-1]
        ri, fi, t = ri[first], fi[first], t[first]
        better = t < t_best[ri]
        t_best[ri[better]] = t[better]
        faces[ri[better]] = fi[better]
    hit_any = np.isfinite(t_best)
    pts[hit_any] = origin + dirs[hit_any] * t_best[hit_any, None]
    return pts, faces


def _remap(img_f32: NDArray[np.float32], pos: FloatArray) -> NDArray[np.float32]:
    """Bilinear samples of an image at positions (..., 2) (pixels)."""
    shape = pos.shape[:-1]
    flat = pos.reshape(-1, 2)
    n = len(flat)
    cols = 1024
    rows = -(-n // cols)
    buf = np.zeros((rows * cols, 2), dtype=np.float32)  # cv2.remap needs maps under 32767 rows/cols
    buf[:n] = flat
    mx = np.ascontiguousarray(buf[:, 0].reshape(rows, cols))
    my = np.ascontiguousarray(buf[:, 1].reshape(rows, cols))
    out = cv2.remap(img_f32, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float32).reshape(-1)[:n].reshape(shape)


def _remap_xy(img_f32: NDArray[np.float32], x: FloatArray, y: FloatArray) -> NDArray[np.float32]:
    """Bilinear samples (N, P) float32 at pixel coordinates x, y (N, P), P <= 32767."""
    mx = np.ascontiguousarray(x, dtype=np.float32)
    my = np.ascontiguousarray(y, dtype=np.float32)
    if mx.shape[0] >= 32767:
        return _remap(img_f32, np.stack([x, y], axis=-1))
    out = cv2.remap(img_f32, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float32)


def _patch_offsets(half: int) -> FloatArray:
    r = np.arange(-half, half + 1)
    gx, gy = np.meshgrid(r, r)
    return np.column_stack([gx.ravel(), gy.ravel()])


def sample_templates(img_f32: NDArray[np.float32], px: FloatArray, half: int) -> tuple[FloatArray, FloatArray]:
    """Patches (N, P) and their gradients (N, P, 2) (per pixel) around points (N, 2), P = (2 half + 1)²."""
    off = _patch_offsets(half)
    base = px[:, None, :] + off[None]
    steps = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    pos = np.concatenate([base[:, None], base[:, None] + steps[None, :, None, :]], axis=1)  # (N, 5, P, 2)
    s = _remap(img_f32, pos).astype(np.float64)
    tmpl = s[:, 0]
    grad = np.stack([(s[:, 1] - s[:, 2]) * 0.5, (s[:, 3] - s[:, 4]) * 0.5], axis=-1)
    return tmpl, grad


def align_templates(
    img_f32: NDArray[np.float32],
    start_px: FloatArray,
    A: FloatArray,
    tmpl: NDArray[np.float32],
    tmpl_grad: NDArray[np.float32],
    half: int,
    iterations: int,
) -> tuple[FloatArray, FloatArray]:
    """Align reference patches to an image: find p (N, 2) with ``α (I(p + A δ) − Ī) ≈ T(δ) − T̄``.

    Args:
        img_f32: current image (H, W) float32.
        start_px: (N, 2) initial positions; A: (N, 2, 2) reference-patch → image affine maps.
        tmpl: (N, P) reference patches; tmpl_grad: (N, P, 2) their gradients (reference pixels).
        half: patch half-size; iterations: Gauss–Newton iterations.
    Returns: ``(positions (N, 2), ncc (N,))``. Inverse-compositional: the Jacobian is the template gradient
    carried to image axes by ``A⁻¹`` (fixed per frame), so each iteration is a single ``cv2.remap``.
    """
    off = _patch_offsets(half)
    p = start_px.astype(np.float64).copy()
    n = len(p)
    if n == 0:
        return p, np.zeros(0)
    det_a = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    with np.errstate(all="ignore"):
        ia = 1.0 / det_a
    # G = ∇T · A⁻¹ (N, P, 2), written out: einsum is slow for these tiny inner dimensions.
    gx, gy = tmpl_grad[..., 0], tmpl_grad[..., 1]
    a00, a01 = (A[:, 1, 1] * ia)[:, None], (-A[:, 0, 1] * ia)[:, None]
    a10, a11 = (-A[:, 1, 0] * ia)[:, None], (A[:, 0, 0] * ia)[:, None]
    f32 = np.float32
    G0 = (gx * a00 + gy * a10).astype(f32)
    G1 = (gx * a01 + gy * a11).astype(f32)
    h00 = np.einsum("np,np->n", G0, G0)
    h01 = np.einsum("np,np->n", G0, G1)
    h11 = np.einsum("np,np->n", G1, G1)
    det = h00 * h11 - h01 * h01
    good = np.isfinite(det) & (det > 1e-9)
    safe = np.where(good, det, 1.0)
    i00, i01, i11 = h11 / safe, -h01 / safe, h00 / safe
    st = (tmpl - tmpl.mean(axis=1, keepdims=True)).astype(f32)
    st_norm = np.sqrt(np.einsum("np,np->n", st, st))
    wx = A[:, 0, 0][:, None] * off[None, :, 0] + A[:, 0, 1][:, None] * off[None, :, 1]
    wy = A[:, 1, 0][:, None] * off[None, :, 0] + A[:, 1, 1][:, None] * off[None, :, 1]
    ncc = np.zeros(n)
    for _ in range(iterations):
        samp = _remap_xy(img_f32, p[:, 0:1] + wx, p[:, 1:2] + wy)
        sc = samp - samp.mean(axis=1, keepdims=True)
        sc_norm2 = np.einsum("np,np->n", sc, sc)
        cross = np.einsum("np,np->n", sc, st)
        alpha = np.where(sc_norm2 > 1e-9, cross / np.maximum(sc_norm2, 1e-9), 0.0)
        # r = α sc − st; g = Gᵀ r, expanded to avoid forming r.
        g0 = alpha * np.einsum("np,np->n", G0, sc) - np.einsum("np,np->n", G0, st)
        g1 = alpha * np.einsum("np,np->n", G1, sc) - np.einsum("np,np->n", G1, st)
        dp = -np.stack([i00 * g0 + i01 * g1, i01 * g0 + i11 * g1], axis=1)
        dp = np.clip(np.where(good[:, None], dp, 0.0), -2.0, 2.0)
        p += dp
        ncc = cross / np.maximum(np.sqrt(sc_norm2) * st_norm, 1e-9)
        if float(np.max(np.abs(dp), initial=0.0)) < 1e-3:
            break
    ncc = np.where(good, ncc, -1.0)
    return p, ncc


@dataclass
class _ViewState:
    """Tracked surface points of one camera (arrays grow by detection)."""

    X_b: FloatArray  # (M, 3) body points
    n_b: FloatArray  # (M, 3) outward (camera-side) normals at detection, body
    t1_b: FloatArray  # (M, 3) tangents
    t2_b: FloatArray
    tmpl: NDArray[np.float32]  # (M, P) reference appearance
    tmpl_grad: NDArray[np.float32]  # (M, P, 2)
    J_ref_inv: FloatArray  # (M, 2, 2) inverse of the reference tangent → pixel Jacobian
    last_px: FloatArray  # (M, 2)
    tracked: BoolArray  # (M,) position in the previous frame was measured
    alive: BoolArray  # (M,)
    occluded: BoolArray  # (M,)
    misses: NDArray[np.int64]  # (M,) consecutive failures while facing
    prev_image: NDArray[np.uint8] | None = None

    @classmethod
    def empty(cls, p: int) -> _ViewState:
        z3 = np.zeros((0, 3))
        return cls(z3, z3.copy(), z3.copy(), z3.copy(), np.zeros((0, p), np.float32), np.zeros((0, p, 2), np.float32),
                   np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros(0, dtype=bool), np.zeros(0, dtype=bool),
                   np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64))

    def keep(self, sel: BoolArray) -> None:
        for name in ("X_b", "n_b", "t1_b", "t2_b", "tmpl", "tmpl_grad", "J_ref_inv", "last_px", "tracked",
                     "alive", "occluded", "misses"):
            setattr(self, name, getattr(self, name)[sel])


class SurfaceEstimator:
    """Streaming many-point surface estimator (method ``"surface"``); see the module docstring."""

    def __init__(self, cameras: Sequence[Camera], model: ModelLike, settings: VisionSettings,
                 *, method: str = "surface") -> None:
        if len(cameras) < 1:
            raise RigInputError("vision method 'surface' needs at least one camera")
        self._method = method
        self.cameras = tuple(cameras)
        self.settings = settings
        self.use_klt = settings.surface_klt
        self._klt_fallback = False
        verts = np.asarray(model.vertices_b_m)
        faces = np.asarray(model.faces, dtype=np.int64)
        if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise RigInputError("vision method 'surface' needs a triangle mesh (vertices (V,3), faces (F,3))")
        self.tri_b = verts[faces]
        self.face_n_b = _unit(np.cross(self.tri_b[:, 1] - self.tri_b[:, 0], self.tri_b[:, 2] - self.tri_b[:, 0]))
        self.half = settings.template_half_px
        P = (2 * self.half + 1) ** 2
        self.views = [_ViewState.empty(P) for _ in cameras]
        self._cur_view = self.views[0]
        self._last_detect = [0 for _ in cameras]
        self._after_detect = [settings.surface_points_per_view for _ in cameras]
        self.R = np.asarray(np.eye(3))
        from fusion.conventions import matrix_from_quaternion

        self.R = matrix_from_quaternion(settings.reference_q_eb)
        self.c = settings.reference_position_e_m.copy()
        self.R_prev: FloatArray | None = None
        self.c_prev: FloatArray | None = None
        self.t_last: float | None = None
        self.t_prev: float | None = None
        self.frame = 0
        self.last_euler: FloatArray | None = None
        self.last_euler_t: float | None = None

    @property
    def method(self) -> str:
        """Method name."""
        return self._method

    # --- helpers ---------------------------------------------------------------------------------------

    def _predict(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        if self.R_prev is None or self.c_prev is None or self.t_last is None or self.t_prev is None:
            return self.R.copy(), self.c.copy()
        dt_prev = self.t_last - self.t_prev
        dt = t_s - self.t_last
        if dt_prev <= 0 or dt <= 0 or dt > 10 * dt_prev:
            return self.R.copy(), self.c.copy()
        w = rotvec_from_quaternion(quaternion_from_matrix(self.R @ self.R_prev.T)) / dt_prev
        v = (self.c - self.c_prev) / dt_prev
        return rotation_exp(w * dt) @ self.R, self.c + v * dt

    def _jacobians(self, cam: Camera, X_b: FloatArray, t1: FloatArray, t2: FloatArray, R: FloatArray,
                   c: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Pixels (M, 2) and tangent → pixel Jacobians (M, 2, 2) at pose (R, c)."""
        eps = _TANGENT_STEP_M
        pts = np.concatenate([X_b, X_b + eps * t1, X_b + eps * t2]) @ R.T + c
        uv = cam.project(pts).reshape(3, -1, 2)
        J = np.stack([(uv[1] - uv[0]) / eps, (uv[2] - uv[0]) / eps], axis=-1)  # (M, 2, 2)
        return uv[0], J

    def _detect(self, v: int, image: NDArray[np.uint8], R: FloatArray, c: FloatArray, want: int) -> int:
        """Add up to ``want`` new surface points in view v at pose (R, c); returns how many were added."""
        cam = self.cameras[v]
        st = self.views[v]
        s = self.settings
        tri_e = self.tri_b @ R.T + c
        tri_uv = project_pinhole(cam, tri_e.reshape(-1, 3)).reshape(-1, 3, 2)
        mask = mesh_mask(cam, tri_e)
        k = 2 * (self.half + 3) + 1
        mask = np.asarray(cv2.erode(mask, np.ones((k, k), dtype=np.uint8)), dtype=np.uint8)
        live = st.alive & st.tracked
        for u, w in st.last_px[live]:
            cv2.circle(mask, (round(u), round(w)), int(_DETECT_SPACING_PX), 0, -1)
        if not np.any(mask):
            return 0
        fs = s.features
        from dataclasses import replace

        det_settings = replace(fs, max_corners=int(want * 2), min_distance_px=_DETECT_SPACING_PX,
                               quality_level=0.02)
        px = detect_harris(image, mask, det_settings, use_harris=False)
        if len(px) == 0:
            return 0
        # Centre and four neighbour rays: the patch must lie on one smooth surface.
        h = float(self.half)
        nb = np.array([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
        allpx = np.concatenate([px, (px[:, None, :] + nb[None]).reshape(-1, 2)])
        hits, fidx = cast_pixels(cam, allpx, tri_e, tri_uv)
        m = len(px)
        X_e, f0 = hits[:m], fidx[:m]
        X_nb = hits[m:].reshape(m, 4, 3)
        ok = f0 >= 0
        ok &= np.all(np.isfinite(X_nb), axis=(1, 2))
        n_e = self.face_n_b[np.maximum(f0, 0)] @ R.T
        view = _unit(cam.center_e_m - X_e)
        flip = np.sum(n_e * view, axis=1) < 0
        n_e[flip] *= -1
        ok &= np.sum(n_e * view, axis=1) >= s.facing_min_cos
        d = X_nb - X_e[:, None, :]
        off_plane = np.abs(np.einsum("mkj,mj->mk", d, n_e))
        dist = np.linalg.norm(d, axis=2)
        ok &= np.all(off_plane <= _NEIGHBOUR_PLANARITY * np.maximum(dist, 1e-9), axis=1)
        if not np.any(ok):
            return 0
        px, X_e, n_e = px[ok][:want], X_e[ok][:want], n_e[ok][:want]
        X_b = (X_e - c) @ R
        n_b = n_e @ R
        a = np.where(np.abs(n_b[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
        t1 = _unit(np.cross(n_b, a))
        t2 = np.cross(n_b, t1)
        img_f = image.astype(np.float32)
        tmpl, grad = sample_templates(img_f, px, self.half)
        tmpl, grad = tmpl.astype(np.float32), grad.astype(np.float32)
        _, J = self._jacobians(cam, X_b, t1, t2, R, c)
        with np.errstate(all="ignore"):
            J_inv = np.linalg.inv(J)
        good = np.all(np.isfinite(J_inv), axis=(1, 2))
        cnt = int(np.sum(good))
        st.X_b = np.concatenate([st.X_b, X_b[good]])
        st.n_b = np.concatenate([st.n_b, n_b[good]])
        st.t1_b = np.concatenate([st.t1_b, t1[good]])
        st.t2_b = np.concatenate([st.t2_b, t2[good]])
        st.tmpl = np.concatenate([st.tmpl, tmpl[good]])
        st.tmpl_grad = np.concatenate([st.tmpl_grad, grad[good]])
        st.J_ref_inv = np.concatenate([st.J_ref_inv, J_inv[good]])
        st.last_px = np.concatenate([st.last_px, px[good]])
        st.tracked = np.concatenate([st.tracked, np.ones(cnt, dtype=bool)])
        st.alive = np.concatenate([st.alive, np.ones(cnt, dtype=bool)])
        st.occluded = np.concatenate([st.occluded, np.zeros(cnt, dtype=bool)])
        st.misses = np.concatenate([st.misses, np.zeros(cnt, dtype=np.int64)])
        return cnt

    def _occlusion(self, v: int, R: FloatArray, c: FloatArray, sel: BoolArray) -> None:
        """Mark points of view v (where ``sel``) that the mesh hides at pose (R, c)."""
        cam = self.cameras[v]
        st = self.views[v]
        idx = np.nonzero(sel)[0]
        st.occluded[:] = False
        if len(idx) == 0:
            return
        tri_e = self.tri_b @ R.T + c
        # Only faces turned towards the camera can hide a point (the mesh is consistently wound, outwards).
        front = np.einsum("fj,fj->f", self.face_n_b @ R.T, cam.center_e_m - tri_e[:, 0]) > 0
        X_e = st.X_b[idx] @ R.T + c
        uv = cam.project(X_e)
        hits, _ = cast_pixels(cam, uv, tri_e[front])
        d_pt = np.linalg.norm(X_e - cam.center_e_m, axis=1)
        d_hit = np.linalg.norm(hits - cam.center_e_m, axis=1)
        st.occluded[idx] = np.isfinite(d_hit) & (d_hit < d_pt - 2e-3)

    def _align(self, image: NDArray[np.uint8], start: FloatArray, A: FloatArray,
               idx: NDArray[np.int64]) -> tuple[FloatArray, BoolArray]:
        """Reference-patch alignment of view points ``idx`` from ``start`` (K, 2): positions and acceptance."""
        st_tmpl = self._cur_view.tmpl[idx]
        st_grad = self._cur_view.tmpl_grad[idx]
        s = self.settings
        reach = int(np.ceil(np.max(np.abs(A).sum(axis=2)) * self.half)) + 10
        x0, y0, x1, y1 = crop_box(start, image.shape[:2], reach)
        crop = image[y0:y1, x0:x1].astype(np.float32)
        off = np.array([x0, y0])
        pos, ncc = align_templates(crop, start - off, A, st_tmpl, st_grad, self.half, s.template_iterations)
        pos += off
        shift = np.linalg.norm(pos - start, axis=1)
        good = (ncc >= s.min_ncc) & (shift <= s.max_patch_shift_px) & np.all(np.isfinite(pos), axis=1)
        return pos, good

    def _observe(self, v: int, image: NDArray[np.uint8], R_p: FloatArray, c_p: FloatArray,
                 first: bool) -> tuple[NDArray[np.int64], FloatArray, int]:
        """Measure view v's points in ``image``: (indices, pixels (K, 2), number of candidates)."""
        cam = self.cameras[v]
        st = self.views[v]
        self._cur_view = st
        s = self.settings
        m = len(st.X_b)
        if m == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), 0
        if first:
            idx = np.nonzero(st.alive)[0]
            return idx, st.last_px[idx].copy(), len(idx)
        X_e = st.X_b @ R_p.T + c_p
        n_e = st.n_b @ R_p.T
        facing = np.sum(n_e * _unit(cam.center_e_m - X_e), axis=1) >= s.facing_min_cos
        uv_pred, J_cur = self._jacobians(cam, st.X_b, st.t1_b, st.t2_b, R_p, c_p)
        margin = 2 * self.half + 4
        inside = ((uv_pred[:, 0] >= margin) & (uv_pred[:, 0] <= cam.width - 1 - margin)
                  & (uv_pred[:, 1] >= margin) & (uv_pred[:, 1] <= cam.height - 1 - margin))
        cand = st.alive & facing & inside
        if s.occlusion_check_every and self.frame % s.occlusion_check_every == 0:
            self._occlusion(v, R_p, c_p, cand)
        cand &= ~st.occluded
        idx = np.nonzero(cand)[0]
        if len(idx) == 0:
            return idx, np.zeros((0, 2)), 0
        A = np.einsum("nij,njk->nik", J_cur[idx], st.J_ref_inv[idx])
        start = uv_pred[idx].copy()
        pos, good = self._align(image, start, A, idx)
        use_klt = self.use_klt
        if not use_klt and st.prev_image is not None and np.mean(good) < _KLT_FALLBACK_FRACTION:
            use_klt = True
            self._klt_fallback = True
        if use_klt and st.prev_image is not None:
            tr = st.tracked[idx]
            if np.any(tr):
                lk = track_lk(st.prev_image, image, st.last_px[idx[tr]], s.features, initial_px=uv_pred[idx[tr]])
                sub = start[tr]
                sub[lk.ok] = lk.points_px[lk.ok]
                start[tr] = sub
                pos, good = self._align(image, start, A, idx)
        miss = idx[~good]
        st.misses[miss] += 1
        st.tracked[miss] = False
        st.last_px[miss] = uv_pred[miss]
        st.alive[st.misses > _MAX_MISSES] = False
        # Points not candidates this frame have no current position.
        not_cand = np.ones(m, dtype=bool)
        not_cand[idx] = False
        st.tracked[not_cand] = False
        st.last_px[not_cand] = uv_pred[not_cand]
        return idx[good], pos[good], len(idx)

    # --- streaming --------------------------------------------------------------------------------------

    def _withheld(self, t_s: float, flags: tuple[str, ...]) -> VisionMeasurement:
        e = euler_from_matrix(self.R)
        return VisionMeasurement(t_s, quaternion_from_euler(e), e, np.full(3, np.inf), False, 0.0, 0, flags,
                                 position_e_m=self.c.copy())

    def process(self, t_s: float, images: Sequence[NDArray[np.uint8] | None]) -> VisionMeasurement:
        """Attitude of one frame pair (see :class:`vision.estimators.base.AttitudeEstimator`)."""
        if len(images) != len(self.cameras):
            raise RigInputError(f"vision: expected {len(self.cameras)} images per frame, got {len(images)}")
        if any(im is None for im in images):
            return self._withheld(t_s, ("missing_frame",))
        imgs = [np.asarray(im) for im in images if im is not None]
        s = self.settings
        first = self.frame == 0
        self._klt_fallback = False
        if first:
            R_p, c_p = self.R.copy(), self.c.copy()
            for v in range(len(self.cameras)):
                self._after_detect[v] = max(self._detect(v, imgs[v], R_p, c_p, s.surface_points_per_view), 1)
        else:
            R_p, c_p = self._predict(t_s)
        obs: list[PoseObservations] = []
        per_view: list[tuple[NDArray[np.int64], FloatArray]] = []
        n_cand = 0
        for v, cam in enumerate(self.cameras):
            idx, px, nc = self._observe(v, imgs[v], R_p, c_p, first)
            n_cand += nc
            per_view.append((idx, px))
            if len(idx):
                obs.append(PoseObservations(cam, undistort_to_ideal_pixels(cam, px), self.views[v].X_b[idx],
                                            np.ones(len(idx))))
        n_obs = sum(len(o.uv_px) for o in obs)
        flags: list[str] = ["klt_fallback"] if self._klt_fallback else []
        fit = None
        if n_obs >= max(s.min_points, 4):
            fit = fit_pose(obs, R_p, c_p, fit_position=s.fit_position, huber_px=s.huber_px)
            # Drop gross outliers and refit once.
            if np.any(fit.residual_px > _OUTLIER_PX):
                keep_all = fit.residual_px <= _OUTLIER_PX
                new_obs, new_views, k0 = [], [], 0
                vi = 0
                for v in range(len(self.cameras)):
                    idx, px = per_view[v]
                    if len(idx) == 0:
                        new_views.append((idx, px))
                        continue
                    o = obs[vi]
                    vi += 1
                    kk = keep_all[k0 : k0 + len(idx)]
                    k0 += len(idx)
                    bad = idx[~kk]
                    st = self.views[v]
                    st.tracked[bad] = False
                    st.misses[bad] += 1
                    new_views.append((idx[kk], px[kk]))
                    if np.any(kk):
                        new_obs.append(PoseObservations(o.camera, o.uv_px[kk], o.points_b_m[kk], o.weights[kk]))
                per_view = new_views
                obs = new_obs
                n_obs = sum(len(o.uv_px) for o in obs)
                if n_obs >= max(s.min_points, 4):
                    fit = fit_pose(obs, fit.R_eb, fit.position_e_m, fit_position=s.fit_position, huber_px=s.huber_px)
                else:
                    fit = None
        for v, (idx, px) in enumerate(per_view):
            st = self.views[v]
            st.last_px[idx] = px
            st.tracked[idx] = True
            st.misses[idx] = 0
            st.prev_image = imgs[v]
        self.frame += 1
        if fit is None:
            flags.append("few_points")
            self._advance(t_s, R_p, c_p)
            return self._finish(t_s, self._withheld(t_s, tuple(flags)))
        cov_e = euler_covariance(fit.R_eb, fit.cov[:3, :3])
        sigma = np.sqrt(np.maximum(np.diag(cov_e), 0.0))
        ok = True
        if fit.rms_px > s.max_rms_px:
            flags.append("high_residual")
            ok = False
        if not np.all(np.isfinite(sigma)) or np.any(sigma > np.radians(s.max_sigma_deg)):
            flags.append("high_sigma")
            ok = False
        if not fit.converged:
            flags.append("not_converged")
        self._advance(t_s, fit.R_eb if ok else R_p, fit.position_e_m if ok else c_p)
        # Keep enough points: re-detect at the fitted pose where too few survive.
        if ok:
            for v in range(len(self.cameras)):
                n_here = len(per_view[v][0])
                due = self.frame - self._last_detect[v] >= _REDETECT_MIN_GAP
                floor = s.redetect_fraction * min(s.surface_points_per_view, self._after_detect[v])
                if due and n_here < floor:
                    self._last_detect[v] = self.frame
                    added = self._detect(v, imgs[v], fit.R_eb, fit.position_e_m,
                                         s.surface_points_per_view - n_here)
                    self._after_detect[v] = max(n_here + added, 1)
                    if added:
                        flags.append(f"redetect_{self.cameras[v].name}")
                st = self.views[v]
                if len(st.alive) > _POOL_FACTOR * s.surface_points_per_view:
                    st.keep(st.alive)
        euler = euler_from_matrix(fit.R_eb)
        quality = float((n_obs / max(n_cand, 1)) * np.exp(-0.5 * (fit.rms_px / s.max_rms_px) ** 2))
        meas = VisionMeasurement(t_s, quaternion_from_euler(euler), euler, sigma, ok, quality, n_obs, tuple(flags),
                                 position_e_m=fit.position_e_m, rms_px=fit.rms_px)
        return self._finish(t_s, meas)

    def _advance(self, t_s: float, R: FloatArray, c: FloatArray) -> None:
        self.R_prev, self.c_prev, self.t_prev = self.R, self.c, self.t_last
        self.R, self.c, self.t_last = R, c, t_s

    def _finish(self, t_s: float, meas: VisionMeasurement) -> VisionMeasurement:
        rate = np.full(3, np.nan)
        if meas.ok:
            if self.last_euler is not None and self.last_euler_t is not None and t_s > self.last_euler_t:
                rate = wrap_angle_rad(meas.euler_rad - self.last_euler) / (t_s - self.last_euler_t)
            self.last_euler, self.last_euler_t = meas.euler_rad, t_s
        return VisionMeasurement(meas.t_s, meas.q_eb, meas.euler_rad, meas.sigma_rad, meas.ok, meas.quality,
                                 meas.n_points, meas.flags, rate, meas.position_e_m, meas.rms_px)
