"""``surface``: many natural-texture points on the model surface, anchored to their reference appearance,
fitted jointly in both cameras.

Per camera:

1. **Detection** (first frame, and later whenever too few points survive): Shi–Tomasi corners inside the
   model's silhouette (mesh rasterised at the current pose, eroded away from the outline), sub-pixel refined.
   The rays of a 5 × 5 sub-grid of each corner's patch are cast onto the mesh at the current pose
   (Möller–Trumbore, faces binned in an 8-px grid): the centre hit gives the point's **body coordinates**,
   all 25 hits the surface under the patch. Patches that are not on one smooth surface facing the camera
   (a miss, a hit seen edge-on, hits off the quadratic through them: an outline or a crease) are rejected.
   The patch is stored as the point's **reference appearance** (with its gradients).
2. **Prediction**, every frame: constant angular and linear velocity. Points whose normal faces away, that
   leave the image, or that the mesh occludes (checked every ``occlusion_check_every`` frames) sit out.
3. **Re-anchoring**: each point is found by aligning its *reference* patch to the current image, warped by
   the surface itself — the projections of its 25 body points at the predicted pose, fitted by a quadratic
   warp and carried through the lens (a tangent-plane affine warp biases oblique, curved patches by ~0.1 px)
   — inverse-compositional Gauss–Newton on translation with gain, offset and a linear intensity ramp
   (shading across a curved patch changes with attitude). The track cannot drift from the reference
   appearance; a patch that no longer matches (low NCC, large correction) is not used. KLT (pyramidal, with
   a forward–backward check) moves the points first only when too few align from the prediction.
4. **Pose**: robust joint reprojection fit over both cameras (:func:`vision.estimators.posefit.fit_pose`),
   warm-started at the prediction; gross outliers dropped and refitted.
5. **1σ**: the larger of the fit covariance and its cluster-robust (sandwich) version over 10-cm surface
   regions (neighbouring points share shading/curvature errors), plus the **anchoring covariance**: points
   detected after the first frame inherit the pose error of the moment they were detected (their body
   coordinates came from that pose); each detection batch carries that covariance (in body axes) and passes
   on its share of the fit's information. Poor fits (high residual, high σ, too few points) are ``ok=False``.
6. **Re-acquisition** (loss of lock): a frame after a not-ok frame, a run of missing frames or a jump in time
   is *suspect*; if tracking from the prediction fails there (or needs the KLT fallback), the pose is found from
   that frame pair alone — SIFT descriptors matched (ratio test) to **keyframes** (the reference frame, and
   every well-tracked frame ≥ 30° from all others, each with its features' body points from a mesh ray cast at
   its pose), RANSAC PnP per view, the joint robust fit of every view's matches consistent with the best view's
   PnP pose — and the frame is tracked again from that pose: all points re-anchored to their reference
   appearance, no velocity, no KLT from before the loss. The next ``_SETTLE_FRAMES`` ok measurements carry the
   flag ``reacquired`` and a doubled 1σ; a failed attempt is flagged ``reacquire_failed``.
"""

from __future__ import annotations

import copy
import functools
import weakref
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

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
from vision.camera import Camera, distort_normalized
from vision.estimators.base import ModelLike, VisionMeasurement, VisionSettings, check_frame_images
from vision.estimators.geometry import project_pinhole, undistort_to_ideal_pixels
from vision.estimators.posefit import PoseFit, PoseObservations, euler_covariance, fit_pose, rotation_exp
from vision.features import detect_harris, track_lk

__all__ = ["SurfaceEstimator", "align_templates", "cast_pixels", "mesh_mask"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
_T = TypeVar("_T")
_R = TypeVar("_R")

_MIN_RESIDUAL_PX = 0.03
"""Floor of the fit's residual scale (pixels): the patch alignment's own precision on the rendered frames."""
_CAST_CELL_PX = 8.0
"""Grid cell (pixels) of the face binning of the ray caster."""
_SUBGRID = 5
"""The patch sub-grid ray-cast at detection is _SUBGRID × _SUBGRID pixels."""
_SMOOTH_FRACTION = 0.03
"""A patch whose sub-grid hits leave the quadratic through them by more than this fraction of the patch's extent
on the surface straddles an edge or an occlusion boundary: rejected."""
_SUB_FACING_MIN_COS = 0.1
"""Every sub-grid hit must face the camera at least this much (no patch half on a surface seen edge-on)."""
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
_CLUSTER_CELL_M = 0.10
"""Points within one body-frame cube of this side share a cluster: their errors (shading, curvature, outline)
are taken as correlated by the cluster-robust covariance of the pose fit."""
_KLT_FALLBACK_FRACTION = 0.5
"""If fewer than this fraction of a view's points align from the predicted pose, KLT tracks them first."""
_GAP_FRAMES = 3
"""A run of at least this many missing frame pairs makes the next frame suspect (the prediction is stale)."""
_GAP_DT_FACTOR = 2.5
"""A frame more than this many shortest frame intervals after the previous one is suspect (frames skipped)."""
_SETTLE_FRAMES = 5
"""Measurements of this many ok frames from a re-acquisition on carry the flag ``reacquired``..."""
_REACQ_SIGMA_FACTOR = 2.0
"""...and their 1σ scaled by this factor (the velocity of the prediction and the KLT tracks start afresh)."""
_KEYFRAME_DEG = 30.0
"""A well-tracked frame more than this rotation away from every keyframe becomes a keyframe."""
_MAX_KEYFRAMES = 40
"""At most this many keyframes (the reference frame is the first)."""
_KEYFRAME_FEATURES = 600
"""SIFT features per view of a keyframe (on the model) and of a frame being re-acquired (anywhere: 2×)."""
_FEATURE_MAX_PX = 800
"""SIFT works on the image reduced by an integer factor to at most about this many pixels on its longer side."""
_RATIO = 0.75
"""Lowe's ratio test of the descriptor matches."""
_REACQ_PNP_PX = 3.0
"""RANSAC inlier threshold of the per-view PnP (pixels)."""
_REACQ_GATE_PX = 4.0
"""Matches of every view within this reprojection error of the best view's PnP pose enter the joint fit."""
_REACQ_MIN_INLIERS = 12
"""A re-acquisition needs at least this many matches in the joint fit."""


def _cluster_ids(X_b: FloatArray) -> NDArray[np.int64]:
    """Surface-region ids (N,) of body points (N, 3): the body-frame cube of side ``_CLUSTER_CELL_M`` they lie in."""
    q = np.floor(X_b / _CLUSTER_CELL_M).astype(np.int64) + 512
    return np.asarray((q[:, 0] * 1024 + q[:, 1]) * 1024 + q[:, 2], dtype=np.int64)


def _distortion_jacobian(xy: FloatArray, dist: FloatArray) -> FloatArray:
    """∂(distorted)/∂(ideal) normalised coordinates (N, 2, 2) of OpenCV's (k1, k2, p1, p2, k3) model at xy (N, 2)."""
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    g = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)
    j11 = radial + g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
    j12 = g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    j22 = radial + g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
    return np.stack([np.stack([j11, j12], axis=1), np.stack([j12, j22], axis=1)], axis=1)


def _quad_design(off: FloatArray, half: int) -> FloatArray:
    """Quadratic design matrix (n, 6) ``[1, x, y, x², xy, y²]`` of offsets (n, 2) scaled by ``half``."""
    x, y = off[:, 0] / half, off[:, 1] / half
    return np.column_stack([np.ones(len(off)), x, y, x * x, x * y, y * y])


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


def _candidate_pairs(uv_px: FloatArray, lo: FloatArray, hi: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(ray, face) index pairs (K,), (K,) whose face bounding box [lo, hi] (F, 2) contains the ray's pixel (N, 2).

    Faces are binned into a grid of ``_CAST_CELL_PX`` cells over the rays' extent; each ray is tested only
    against the faces of its cell (cost ~ rays × faces per cell instead of rays × faces).
    """
    n = len(uv_px)
    empty = np.zeros(0, dtype=np.int64)
    if n == 0 or len(lo) == 0:
        return empty, empty
    u_lo, u_hi = uv_px.min(axis=0), uv_px.max(axis=0)
    near = np.all(hi >= u_lo, axis=1) & np.all(lo <= u_hi, axis=1) & np.all(np.isfinite(lo), axis=1) \
        & np.all(np.isfinite(hi), axis=1)
    fidx = np.nonzero(near)[0]
    if len(fidx) == 0:
        return empty, empty
    cell = _CAST_CELL_PX
    gw = int((u_hi[0] - u_lo[0]) // cell) + 1
    gh = int((u_hi[1] - u_lo[1]) // cell) + 1
    c0 = np.clip(((lo[fidx] - u_lo) // cell).astype(np.int64), 0, [gw - 1, gh - 1])
    c1 = np.clip(((hi[fidx] - u_lo) // cell).astype(np.int64), 0, [gw - 1, gh - 1])
    nx = c1[:, 0] - c0[:, 0] + 1
    ny = c1[:, 1] - c0[:, 1] + 1
    cnt = nx * ny
    f_rep = np.repeat(np.arange(len(fidx)), cnt)
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    key = (c0[f_rep, 1] + k // nx[f_rep]) * gw + c0[f_rep, 0] + k % nx[f_rep]
    order = np.argsort(key, kind="stable")
    key_s, face_s = key[order], fidx[f_rep[order]]
    rc = ((uv_px - u_lo) // cell).astype(np.int64)
    rkey = rc[:, 1] * gw + rc[:, 0]
    a = np.searchsorted(key_s, rkey, side="left")
    b = np.searchsorted(key_s, rkey, side="right")
    m = b - a
    ri = np.repeat(np.arange(n), m)
    j = np.arange(int(m.sum())) - np.repeat(np.cumsum(m) - m, m) + np.repeat(a, m)
    fi = face_s[j]
    u = uv_px[ri]
    inside = (u[:, 0] >= lo[fi, 0]) & (u[:, 0] <= hi[fi, 0]) & (u[:, 1] >= lo[fi, 1]) & (u[:, 1] <= hi[fi, 1])
    return ri[inside].astype(np.int64), fi[inside].astype(np.int64)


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
    ri, fi = _candidate_pairs(uv_px, lo, hi)
    if len(ri) == 0:
        return pts, faces
    v0 = triangles_e_m[fi, 0]
    e1 = triangles_e_m[fi, 1] - v0
    e2 = triangles_e_m[fi, 2] - v0
    d = dirs[ri]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", p, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tv = origin - v0
        bu = np.einsum("ij,ij->i", tv, p) * inv
        q = np.cross(tv, e1)
        bv = np.einsum("ij,ij->i", q, d) * inv
        t = np.einsum("ij,ij->i", q, e2) * inv
    hit = (np.abs(det) > 1e-15) & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 1e-6)
    if not np.any(hit):
        return pts, faces
    ri, fi, t = ri[hit], fi[hit], t[hit]
    order = np.lexsort((t, ri))
    ri, fi, t = ri[order], fi[order], t[order]
    first = np.ones(len(ri), dtype=bool)
    first[1:] = ri[1:] != ri[:-1]
    ri, fi, t = ri[first], fi[first], t[first]
    t_best = np.full(n, np.inf)
    t_best[ri] = t
    faces[ri] = fi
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


def _remap_xy(img: NDArray[Any], x: NDArray[np.floating[Any]], y: NDArray[np.floating[Any]]) -> NDArray[np.float32]:
    """Bilinear samples (N, P) float32 at pixel coordinates x, y (N, P), P <= 32767, of an 8-bit or float32
    image. (8-bit: OpenCV rounds each sample to an integer DN — ±0.5 DN uniform, far below the sensor noise —
    and saves converting the image to float every frame.)"""
    mx = np.ascontiguousarray(x, dtype=np.float32)
    my = np.ascontiguousarray(y, dtype=np.float32)
    if mx.shape[0] >= 32767:
        return _remap(np.asarray(img, dtype=np.float32), np.stack([x, y], axis=-1))
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float32)


@functools.lru_cache(maxsize=8)
def _patch_offsets(half: int) -> FloatArray:
    """Pixel offsets (P, 2) of a (2 half + 1)² patch, row by row (read-only, cached)."""
    r = np.arange(-half, half + 1)
    gx, gy = np.meshgrid(r, r)
    off = np.column_stack([gx.ravel(), gy.ravel()]).astype(np.float64)
    off.flags.writeable = False
    return off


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


@functools.lru_cache(maxsize=8)
def _photometric_basis(half: int) -> NDArray[np.float32]:
    """Orthonormal rows (3, P) spanning constant, x and y ramps over a (2 half + 1)² patch (read-only, cached)."""
    off = _patch_offsets(half)
    b = np.stack([np.ones(len(off)), off[:, 0], off[:, 1]])
    basis = np.asarray(b / np.linalg.norm(b, axis=1, keepdims=True), dtype=np.float32)
    basis.flags.writeable = False
    return basis


def _project_out(x: NDArray[np.float32], basis: NDArray[np.float32]) -> NDArray[np.float32]:
    """Rows of ``x`` (N, P) minus their projection on the orthonormal ``basis`` (3, P)."""
    return np.asarray(x - (x @ basis.T) @ basis, dtype=np.float32)


def align_templates(
    img: NDArray[Any],
    start_px: FloatArray,
    A: FloatArray,
    tmpl: NDArray[np.float32],
    tmpl_grad: NDArray[np.float32],
    half: int,
    iterations: int,
    warp_off: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Align reference patches to an image: find p (N, 2) with ``α (I(p + w(δ)) − Ī) ≈ T(δ) − T̄`` (plus a
    photometric ramp), where ``w(δ) = A δ`` or, if given, the warp field ``warp_off`` (N, P, 2).

    Args:
        img: current image (H, W), uint8 or float32.
        start_px: (N, 2) initial positions; A: (N, 2, 2) reference-patch → image affine maps.
        tmpl: (N, P) reference patches; tmpl_grad: (N, P, 2) their gradients (reference pixels).
        half: patch half-size; iterations: Gauss–Newton iterations.
        warp_off: (N, P, 2) image offsets (pixels) of each reference-patch pixel from the patch centre (the
            surface-induced warp); None = the affine ``A δ``. ``A`` is its derivative at the centre either way.
    Returns: ``(positions (N, 2), ncc (N,))``. Inverse-compositional: the Jacobian is the template gradient
    carried to image axes by ``A⁻¹`` (fixed per frame), so each iteration is a single ``cv2.remap``.
    """
    f32 = np.float32
    off = _patch_offsets(half).astype(f32)
    p = start_px.astype(np.float64).copy()
    n = len(p)
    if n == 0:
        return p, np.zeros(0)
    det_a = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    with np.errstate(all="ignore"):
        ia = 1.0 / det_a
    # G = ∇T · A⁻¹ (N, P, 2), written out: einsum is slow for these tiny inner dimensions. float32 throughout
    # (1e-4 px resolution at 1280 px; cv2.remap interpolates at 1/32 px anyway).
    gx, gy = tmpl_grad[..., 0], tmpl_grad[..., 1]
    a00, a01 = (A[:, 1, 1] * ia)[:, None].astype(f32), (-A[:, 0, 1] * ia)[:, None].astype(f32)
    a10, a11 = (-A[:, 1, 0] * ia)[:, None].astype(f32), (A[:, 0, 0] * ia)[:, None].astype(f32)
    # Photometric model: gain, offset and a linear intensity ramp (shading across a curved patch changes with
    # the attitude; a ramp left in would pull the position). Both patches are projected onto the complement
    # of span{1, x, y}; the Hessian uses the projected gradient images (Gᵀ P r = (PG)ᵀ r for projected r).
    basis = _photometric_basis(half)
    G0 = _project_out(gx * a00 + gy * a10, basis)
    G1 = _project_out(gx * a01 + gy * a11, basis)
    h00 = np.einsum("np,np->n", G0, G0).astype(np.float64)
    h01 = np.einsum("np,np->n", G0, G1).astype(np.float64)
    h11 = np.einsum("np,np->n", G1, G1).astype(np.float64)
    det = h00 * h11 - h01 * h01
    good = np.isfinite(det) & (det > 1e-9)
    safe = np.where(good, det, 1.0)
    i00, i01, i11 = h11 / safe, -h01 / safe, h00 / safe
    st = _project_out(tmpl, basis)
    st_norm = np.sqrt(np.einsum("np,np->n", st, st).astype(np.float64))
    if warp_off is None:
        Af = A.astype(f32)
        wx = Af[:, 0, 0][:, None] * off[None, :, 0] + Af[:, 0, 1][:, None] * off[None, :, 1]
        wy = Af[:, 1, 0][:, None] * off[None, :, 0] + Af[:, 1, 1][:, None] * off[None, :, 1]
    else:
        wx = np.ascontiguousarray(warp_off[..., 0], dtype=f32)
        wy = np.ascontiguousarray(warp_off[..., 1], dtype=f32)
    G0st = np.einsum("np,np->n", G0, st).astype(np.float64)
    G1st = np.einsum("np,np->n", G1, st).astype(np.float64)
    ncc = np.zeros(n)
    active = np.arange(n)
    for _ in range(iterations):
        pa = p[active].astype(f32)
        samp = _remap_xy(img, pa[:, 0:1] + wx[active], pa[:, 1:2] + wy[active])
        sc = _project_out(samp, basis)
        sc_norm2 = np.einsum("np,np->n", sc, sc).astype(np.float64)
        cross = np.einsum("np,np->n", sc, st[active]).astype(np.float64)
        alpha = np.where(sc_norm2 > 1e-9, cross / np.maximum(sc_norm2, 1e-9), 0.0)
        # r = α sc − st; g = Gᵀ r, expanded to avoid forming r.
        g0 = alpha * np.einsum("np,np->n", G0[active], sc) - G0st[active]
        g1 = alpha * np.einsum("np,np->n", G1[active], sc) - G1st[active]
        ga = good[active]
        dp = -np.stack([i00[active] * g0 + i01[active] * g1, i01[active] * g0 + i11[active] * g1], axis=1)
        dp = np.clip(np.where(ga[:, None], dp, 0.0), -2.0, 2.0)
        p[active] += dp
        ncc[active] = cross / np.maximum(np.sqrt(sc_norm2) * st_norm[active], 1e-9)
        # Points that moved less than 1e-3 px are done (their NCC is of the previous position: 1e-3 px apart).
        moving = np.max(np.abs(dp), axis=1) >= 1e-3
        if not np.any(moving):
            break
        if np.mean(moving) < 0.7:
            active = active[moving]
    ncc = np.where(good, ncc, -1.0)
    return p, ncc


@dataclass
class _ViewState:
    """Tracked surface points of one camera (arrays grow by detection)."""

    X_b: FloatArray  # (M, 3) body points
    n_b: FloatArray  # (M, 3) outward (camera-side) normals at detection, body
    X_sub_b: FloatArray  # (M, S, 3) body points under the reference patch's sub-grid pixels (mesh ray casts)
    tmpl: NDArray[np.float32]  # (M, P) reference appearance
    tmpl_grad: NDArray[np.float32]  # (M, P, 2)
    last_px: FloatArray  # (M, 2)
    tracked: BoolArray  # (M,) position in the previous frame was measured
    alive: BoolArray  # (M,)
    occluded: BoolArray  # (M,)
    misses: NDArray[np.int64]  # (M,) consecutive failures while facing
    cluster: NDArray[np.int64]  # (M,) surface-region id (body-frame cell) for the cluster-robust covariance
    batch: NDArray[np.int64]  # (M,) detection batch (body coordinates inherit the pose error of that moment)
    prev_image: NDArray[np.uint8] | None = None

    @classmethod
    def empty(cls, p: int, n_sub: int) -> _ViewState:
        z3 = np.zeros((0, 3))
        return cls(z3, z3.copy(), np.zeros((0, n_sub, 3)), np.zeros((0, p), np.float32),
                   np.zeros((0, p, 2), np.float32), np.zeros((0, 2)), np.zeros(0, dtype=bool), np.zeros(0, dtype=bool),
                   np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
                   np.zeros(0, dtype=np.int64))

    def keep(self, sel: BoolArray) -> None:
        for name in ("X_b", "n_b", "X_sub_b", "tmpl", "tmpl_grad", "last_px", "tracked",
                     "alive", "occluded", "misses", "cluster", "batch"):
            setattr(self, name, getattr(self, name)[sel])


@dataclass
class _Keyframe:
    """A well-tracked frame kept for re-acquisition: pose (R_eb, centre c_e m), the frame's images until they are
    described, then per view (SIFT descriptors (N, 128), body points (N, 3) m)."""

    R: FloatArray
    c: FloatArray
    images: list[NDArray[np.uint8]] | None
    views: list[tuple[NDArray[np.float32], FloatArray]] = field(default_factory=list)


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
        # Sub-grid of the patch whose pixels are ray-cast onto the mesh at detection; the warp of the whole patch
        # into a later image is the quadratic through their projections (the surface under a patch is curved:
        # an affine, tangent-plane warp biases oblique, curved patches by a tenth of a pixel).
        r = np.linspace(-self.half, self.half, _SUBGRID)
        gx, gy = np.meshgrid(r, r)
        self._sub_off = np.column_stack([gx.ravel(), gy.ravel()])
        self._sub_centre = int(np.argmin(np.linalg.norm(self._sub_off, axis=1)))
        q_sub = _quad_design(self._sub_off, self.half)
        self._q_sub_pinv = np.linalg.pinv(q_sub)  # (6, S)
        self._q_full = _quad_design(_patch_offsets(self.half), self.half)  # (P, 6)
        self.views = [_ViewState.empty(P, len(self._sub_off)) for _ in cameras]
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
        self._pool: ThreadPoolExecutor | None = None
        self._k = 6 if settings.fit_position else 3
        self._batch_cov_b: dict[int, FloatArray] = {}
        self._next_batch = 0
        # Re-acquisition (loss of lock): keyframes (pose R, c; the frame's images until their SIFT descriptors and
        # body points per view are computed — lazily, at the first re-acquisition, so that tracking never pays).
        self._keyframes: list[_Keyframe] = []
        self._missing_run = 0
        self._n_bad = 0
        self._settle = 0
        self._dt_min = float("inf")
        self._force_occlusion = False
        self._anchor_scale = 1.0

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

    def _warp(self, cam: Camera, X_sub_b: FloatArray, R: FloatArray,
              c: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Surface-induced warp of K reference patches into ``cam`` at pose (R, c), from their sub-grid body
        points (K, S, 3): centre derivative A (K, 2, 2), offsets of every patch pixel from the centre (K, P, 2),
        and the centre pixels (K, 2).

        The quadratic through the sub-grid is fitted in ideal normalised coordinates and carried to pixels by
        the lens's Jacobian at the centre (the distortion changes by ~1e-4 over a patch); the centre itself is
        projected exactly.
        """
        k, ns = X_sub_b.shape[:2]
        X_c = (X_sub_b.reshape(-1, 3) @ R.T + c) @ cam.R_ce.T + cam.t_ce_m
        xn = (X_c[:, :2] / X_c[:, 2:3]).reshape(k, ns, 2)
        cx = xn[..., 0] @ self._q_sub_pinv.T  # (K, 6) quadratic coefficients of x
        cy = xn[..., 1] @ self._q_sub_pinv.T
        centre = xn[:, self._sub_centre]
        D = cam.K[:2, :2] @ _distortion_jacobian(centre, cam.dist) if cam.has_distortion else \
            np.broadcast_to(cam.K[:2, :2], (k, 2, 2))
        wx = cx[:, 1:] @ self._q_full[:, 1:].T  # (K, P) offsets from the fitted centre, normalised units
        wy = cy[:, 1:] @ self._q_full[:, 1:].T
        warp_off = np.stack([D[:, 0, 0, None] * wx + D[:, 0, 1, None] * wy,
                             D[:, 1, 0, None] * wx + D[:, 1, 1, None] * wy], axis=2)
        A_n = np.stack([np.column_stack([cx[:, 1], cy[:, 1]]), np.column_stack([cx[:, 2], cy[:, 2]])],
                       axis=2) / self.half  # (K, 2, 2) d(normalised)/d(reference pixel)
        A = D @ A_n
        uv_c = (distort_normalized(centre, cam.dist) if cam.has_distortion else centre) @ cam.K[:2, :2].T \
            + cam.K[:2, 2]
        return A, warp_off, np.asarray(uv_c, dtype=np.float64)

    def _detect(self, v: int, image: NDArray[np.uint8], R: FloatArray, c: FloatArray, want: int,
                batch: int) -> int:
        """Add up to ``want`` new surface points (detection ``batch``) in view v at pose (R, c); returns how many
        were added."""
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
        # The patch's sub-grid rays: the patch must lie on one smooth surface facing the camera.
        m = len(px)
        ns = len(self._sub_off)
        sub_px = (px[:, None, :] + self._sub_off[None]).reshape(-1, 2)
        hits_f, fidx_f = cast_pixels(cam, sub_px, tri_e, tri_uv)
        hits, fidx = hits_f.reshape(m, ns, 3), fidx_f.reshape(m, ns)
        ok = np.all(fidx >= 0, axis=1)
        hits = np.where(ok[:, None, None], hits, 0.0)
        X_e, f0 = hits[:, self._sub_centre], fidx[:, self._sub_centre]
        view = _unit(cam.center_e_m - X_e)
        n_all = self.face_n_b[np.maximum(fidx, 0)] @ R.T  # (m, S, 3)
        view_all = _unit(cam.center_e_m - hits)
        cos_all = np.sum(n_all * view_all, axis=2)
        n_e = self.face_n_b[np.maximum(f0, 0)] @ R.T
        flip = np.sum(n_e * view, axis=1) < 0
        n_e[flip] *= -1
        cos_all[flip] *= -1
        ok &= np.sum(n_e * view, axis=1) >= s.facing_min_cos
        ok &= np.all(cos_all >= _SUB_FACING_MIN_COS, axis=1)
        coef = np.einsum("ks,msd->mkd", self._q_sub_pinv, hits)
        resid = np.linalg.norm(hits - np.einsum("sk,mkd->msd", _quad_design(self._sub_off, self.half), coef), axis=2)
        extent = np.max(np.linalg.norm(hits - X_e[:, None, :], axis=2), axis=1)
        ok &= np.max(resid, axis=1) <= _SMOOTH_FRACTION * np.maximum(extent, 1e-9)
        if not np.any(ok):
            return 0
        sel = np.nonzero(ok)[0][:want]
        px, X_e, n_e, hits = px[sel], X_e[sel], n_e[sel], hits[sel]
        X_b = (X_e - c) @ R
        n_b = n_e @ R
        X_sub_b = (hits - c) @ R
        img_f = image.astype(np.float32)
        tmpl, grad = sample_templates(img_f, px, self.half)
        tmpl, grad = tmpl.astype(np.float32), grad.astype(np.float32)
        good = np.all(np.isfinite(tmpl), axis=1) & np.all(np.isfinite(grad), axis=(1, 2))
        cnt = int(np.sum(good))
        st.X_b = np.concatenate([st.X_b, X_b[good]])
        st.n_b = np.concatenate([st.n_b, n_b[good]])
        st.X_sub_b = np.concatenate([st.X_sub_b, X_sub_b[good]])
        st.tmpl = np.concatenate([st.tmpl, tmpl[good]])
        st.tmpl_grad = np.concatenate([st.tmpl_grad, grad[good]])
        st.last_px = np.concatenate([st.last_px, px[good]])
        st.tracked = np.concatenate([st.tracked, np.ones(cnt, dtype=bool)])
        st.alive = np.concatenate([st.alive, np.ones(cnt, dtype=bool)])
        st.occluded = np.concatenate([st.occluded, np.zeros(cnt, dtype=bool)])
        st.misses = np.concatenate([st.misses, np.zeros(cnt, dtype=np.int64)])
        st.cluster = np.concatenate([st.cluster, _cluster_ids(X_b[good])])
        st.batch = np.concatenate([st.batch, np.full(cnt, batch, dtype=np.int64)])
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

    def _align(self, st: _ViewState, image: NDArray[np.uint8], start: FloatArray, A: FloatArray,
               warp_off: FloatArray, idx: NDArray[np.int64]) -> tuple[FloatArray, BoolArray]:
        """Reference-patch alignment of view points ``idx`` from ``start`` (K, 2) with the warp (K, P, 2) and its
        centre derivative A (K, 2, 2): positions and acceptance."""
        st_tmpl = st.tmpl[idx]
        st_grad = st.tmpl_grad[idx]
        s = self.settings
        pos, ncc = align_templates(image, start, A, st_tmpl, st_grad, self.half, s.template_iterations, warp_off)
        shift = np.linalg.norm(pos - start, axis=1)
        good = (ncc >= s.min_ncc) & (shift <= s.max_patch_shift_px) & np.all(np.isfinite(pos), axis=1)
        return pos, good

    def _observe(self, v: int, image: NDArray[np.uint8], R_p: FloatArray, c_p: FloatArray,
                 first: bool) -> tuple[NDArray[np.int64], FloatArray, int]:
        """Measure view v's points in ``image``: (indices, pixels (K, 2), number of candidates)."""
        cam = self.cameras[v]
        st = self.views[v]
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
        uv_pred = cam.project(X_e)
        margin = 2 * self.half + 4
        inside = ((uv_pred[:, 0] >= margin) & (uv_pred[:, 0] <= cam.width - 1 - margin)
                  & (uv_pred[:, 1] >= margin) & (uv_pred[:, 1] <= cam.height - 1 - margin))
        cand = st.alive & facing & inside
        if s.occlusion_check_every and (self.frame % s.occlusion_check_every == 0 or self._force_occlusion):
            self._occlusion(v, R_p, c_p, cand)
        cand &= ~st.occluded
        idx = np.nonzero(cand)[0]
        if len(idx) == 0:
            return idx, np.zeros((0, 2)), 0
        A, warp_off, uv_c = self._warp(cam, st.X_sub_b[idx], R_p, c_p)
        start = uv_c
        pos, good = self._align(st, image, start, A, warp_off, idx)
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
                pos, good = self._align(st, image, start, A, warp_off, idx)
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

    def _map(self, fn: Callable[[_T], _R], items: Iterable[_T]) -> list[_R]:
        """``[fn(x) for x in items]``, the cameras' work on the thread pool when there is more than one item
        (OpenCV and numpy release the GIL in their inner loops; each call touches only its own view state)."""
        seq = list(items)
        if len(seq) < 2 or self.settings.workers < 2:
            return [fn(x) for x in seq]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=min(self.settings.workers, len(self.cameras)),
                                            thread_name_prefix="vision-surface")
            weakref.finalize(self, self._pool.shutdown, wait=False)
        return list(self._pool.map(fn, seq))

    # --- streaming --------------------------------------------------------------------------------------

    def _withheld(self, t_s: float, flags: tuple[str, ...]) -> VisionMeasurement:
        e = euler_from_matrix(self.R)
        return VisionMeasurement(t_s, quaternion_from_euler(e), e, np.full(3, np.inf), False, 0.0, 0, flags,
                                 position_e_m=self.c.copy())

    # --- loss of lock ----------------------------------------------------------------------------------

    def _suspect(self, t_s: float) -> bool:
        """Tracking may have lost lock before this frame: a not-ok frame, a run of missing frames or a time gap."""
        if self._n_bad > 0 or self._missing_run >= _GAP_FRAMES:
            return True
        gap = _GAP_DT_FACTOR * self._dt_min
        return self.t_last is not None and np.isfinite(gap) and t_s - self.t_last > gap

    def _snapshot(self) -> dict[str, Any]:
        """Copy of the state :meth:`_track` changes (to track a frame again from another pose)."""
        views = []
        for st in self.views:
            c = copy.copy(st)
            for name in ("last_px", "tracked", "alive", "occluded", "misses"):
                setattr(c, name, getattr(st, name).copy())
            views.append(c)
        keys = ("frame", "R", "c", "R_prev", "c_prev", "t_last", "t_prev", "_next_batch")
        out: dict[str, Any] = {k: getattr(self, k) for k in keys}
        out["views"] = views
        out["_last_detect"] = list(self._last_detect)
        out["_after_detect"] = list(self._after_detect)
        out["_batch_cov_b"] = dict(self._batch_cov_b)
        return out

    def _restore(self, snap: dict[str, Any]) -> None:
        for k, v in snap.items():
            setattr(self, k, v)

    def _reset_to(self, R: FloatArray, c: FloatArray) -> None:
        """Restart tracking at a re-acquired pose: no velocity, every point a candidate again (re-anchored to
        its reference appearance), no KLT from the images before the loss, an occlusion check now."""
        self.R, self.c = R.copy(), c.copy()
        self.R_prev = self.c_prev = None
        self.t_prev = None
        self.last_euler = self.last_euler_t = None
        self._force_occlusion = True
        for st in self.views:
            st.alive[:] = True
            st.misses[:] = 0
            st.tracked[:] = False
            st.occluded[:] = False
            st.prev_image = None

    def _features(self, v: int, image: NDArray[np.uint8], mask: NDArray[np.uint8] | None,
                  n: int) -> tuple[FloatArray, NDArray[np.float32]]:
        """SIFT keypoints (N, 2) pixels and descriptors (N, 128) of view v's image (inside ``mask``)."""
        f = max(1, round(max(image.shape[:2]) / _FEATURE_MAX_PX))
        if f > 1:  # SIFT costs ~0.9 s CPU on a 1280 × 1024 image: found on a reduced image (the tracking refines)
            size = (image.shape[1] // f, image.shape[0] // f)
            image = np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
            if mask is not None:
                mask = np.asarray(cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST), dtype=np.uint8)
        x0 = y0 = 0
        if mask is not None:  # only the model's bounding box (the scale space is most of the cost)
            ys, xs = np.nonzero(mask)
            if len(xs) == 0:
                return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
            pad = 16
            x0, y0 = max(int(xs.min()) - pad, 0), max(int(ys.min()) - pad, 0)
            x1, y1 = int(xs.max()) + pad + 1, int(ys.max()) + pad + 1
            image, mask = image[y0:y1, x0:x1], mask[y0:y1, x0:x1]
        sift = cv2.SIFT_create(nfeatures=n)  # type: ignore[attr-defined]
        kps, desc = sift.detectAndCompute(np.ascontiguousarray(image), None if mask is None else
                                          np.ascontiguousarray(mask))
        if desc is None or len(kps) == 0:
            return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
        px = (np.array([k.pt for k in kps], dtype=np.float64) + [x0, y0] + 0.5) * f - 0.5
        return px, np.asarray(desc, dtype=np.float32)

    def _keyframe_view(self, v: int, image: NDArray[np.uint8], R: FloatArray,
                       c: FloatArray) -> tuple[NDArray[np.float32], FloatArray]:
        """Descriptors (N, 128) of view v's features on the model at pose (R, c) and their body points (N, 3)
        (mesh ray cast of the keypoint; points seen near edge-on dropped)."""
        cam = self.cameras[v]
        tri_e = self.tri_b @ R.T + c
        mask = mesh_mask(cam, tri_e)
        k = 2 * self.half + 1
        mask = np.asarray(cv2.erode(mask, np.ones((k, k), dtype=np.uint8)), dtype=np.uint8)
        px, desc = self._features(v, image, mask, _KEYFRAME_FEATURES)
        if len(px) == 0:
            return desc, np.zeros((0, 3))
        hits, face = cast_pixels(cam, px, tri_e)
        ok = face >= 0
        n_e = self.face_n_b[np.maximum(face, 0)] @ R.T
        cos = np.abs(np.sum(n_e * _unit(cam.center_e_m - np.where(ok[:, None], hits, 0.0)), axis=1))
        ok &= cos >= self.settings.facing_min_cos
        return desc[ok], (hits[ok] - c) @ R

    def _maybe_keyframe(self, imgs: Sequence[NDArray[np.uint8]]) -> None:
        """Store the current frame (pose ``self.R``, ``self.c``) as a keyframe if it is far from all the others."""
        if len(self._keyframes) >= _MAX_KEYFRAMES:
            return
        R, c = self.R.copy(), self.c.copy()
        for kf in self._keyframes:
            cos = np.clip((np.trace(kf.R.T @ R) - 1.0) / 2.0, -1.0, 1.0)
            if np.degrees(np.arccos(cos)) < _KEYFRAME_DEG:
                return
        self._keyframes.append(_Keyframe(R, c, [np.array(im, dtype=np.uint8) for im in imgs]))

    def _describe_keyframes(self) -> None:
        """SIFT descriptors and body points of every keyframe not described yet (its images are then dropped)."""
        for kf in self._keyframes:
            if kf.images is not None:
                kf.views = self._describe_keyframe(kf, kf.images)
                kf.images = None

    def _describe_keyframe(self, kf: _Keyframe,
                           imgs: list[NDArray[np.uint8]]) -> list[tuple[NDArray[np.float32], FloatArray]]:
        return self._map(lambda v: self._keyframe_view(v, imgs[v], kf.R, kf.c), range(len(self.cameras)))

    def _matches(self, v: int, image: NDArray[np.uint8]) -> tuple[FloatArray, FloatArray]:
        """Pixels (N, 2) of view v's image matched (ratio test, per keyframe) to keyframe body points (N, 3)."""
        px, desc = self._features(v, image, None, 2 * _KEYFRAME_FEATURES)
        uv: list[FloatArray] = []
        X: list[FloatArray] = []
        if len(desc) < 2:
            return np.zeros((0, 2)), np.zeros((0, 3))
        matcher = cv2.BFMatcher(cv2.NORM_L2)
        for kf in self._keyframes:
            d_k, X_k = kf.views[v]
            if len(d_k) < 2:
                continue
            pairs = matcher.knnMatch(desc, d_k, k=2)
            q = [p[0].queryIdx for p in pairs if len(p) == 2 and p[0].distance < _RATIO * p[1].distance]
            t = [p[0].trainIdx for p in pairs if len(p) == 2 and p[0].distance < _RATIO * p[1].distance]
            if q:
                uv.append(px[q])
                X.append(X_k[t])
        if not uv:
            return np.zeros((0, 2)), np.zeros((0, 3))
        return np.concatenate(uv), np.concatenate(X)

    def _reacquire(self, imgs: Sequence[NDArray[np.uint8]]) -> tuple[FloatArray, FloatArray] | None:
        """Absolute pose from this frame pair alone: descriptor matches to the keyframes in each view, RANSAC PnP
        per view, then the joint robust fit of all views' matches consistent with the best view's PnP pose."""
        if not self._keyframes:
            return None
        self._describe_keyframes()
        s = self.settings
        views = range(len(self.cameras))
        matched = self._map(lambda v: self._matches(v, imgs[v]), views)
        best: tuple[int, FloatArray, FloatArray] | None = None
        for v, cam in enumerate(self.cameras):
            uv, X = matched[v]
            if len(uv) < _REACQ_MIN_INLIERS:
                continue
            uv_i = undistort_to_ideal_pixels(cam, uv)
            ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv_i, cam.K, None, iterationsCount=500,
                                                     reprojectionError=_REACQ_PNP_PX, confidence=0.999,
                                                     flags=cv2.SOLVEPNP_EPNP)
            if not ok or inl is None or len(inl) < _REACQ_MIN_INLIERS // 2:
                continue
            if best is None or len(inl) > best[0]:
                R_cb = np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64)
                R_eb = cam.R_ce.T @ R_cb
                c_e = cam.R_ce.T @ (np.asarray(tvec, dtype=np.float64).ravel() - cam.t_ce_m)
                best = (len(inl), R_eb, c_e)
        if best is None:
            return None
        _, R0, c0 = best
        if not s.fit_position:
            c0 = self.c.copy()
        obs: list[PoseObservations] = []
        for v, cam in enumerate(self.cameras):
            uv, X = matched[v]
            if len(uv) == 0:
                continue
            res = np.linalg.norm(cam.project(X @ R0.T + c0) - uv, axis=1)
            sel = np.isfinite(res) & (res <= _REACQ_GATE_PX)
            if np.any(sel):
                obs.append(PoseObservations(cam, undistort_to_ideal_pixels(cam, uv[sel]), X[sel],
                                            np.ones(int(sel.sum()))))
        if sum(len(o.uv_px) for o in obs) < _REACQ_MIN_INLIERS:
            return None
        fit = fit_pose(obs, R0, c0, fit_position=s.fit_position, huber_px=s.huber_px)
        keep = fit.residual_px <= _OUTLIER_PX
        if not np.all(keep):
            new_obs, k0 = [], 0
            for o in obs:
                kk = keep[k0 : k0 + len(o.uv_px)]
                k0 += len(o.uv_px)
                if np.any(kk):
                    new_obs.append(PoseObservations(o.camera, o.uv_px[kk], o.points_b_m[kk], o.weights[kk]))
            obs = new_obs
            if sum(len(o.uv_px) for o in obs) < _REACQ_MIN_INLIERS:
                return None
            fit = fit_pose(obs, fit.R_eb, fit.position_e_m, fit_position=s.fit_position, huber_px=s.huber_px)
        if fit.rms_px > s.max_rms_px:
            return None
        return fit.R_eb, fit.position_e_m

    def process(self, t_s: float, images: Sequence[NDArray[np.uint8] | None]) -> VisionMeasurement:
        """Attitude of one frame pair (see :class:`vision.estimators.base.AttitudeEstimator`).

        Loss of lock (a not-ok frame, a run of missing frames, a jump in time) makes the frame *suspect*: if
        tracking from the prediction fails there (or needs the KLT fallback), the pose is re-acquired from
        descriptor matches against the keyframes (:meth:`_reacquire`) and the frame is tracked again from it."""
        check_frame_images(self.cameras, images)
        if any(im is None for im in images):
            self._missing_run += 1
            return self._withheld(t_s, ("missing_frame",))
        imgs = [np.asarray(im) for im in images if im is not None]
        first = self.frame == 0
        suspect = not first and self._suspect(t_s)
        self._missing_run = 0
        if self.t_last is not None and t_s > self.t_last:
            self._dt_min = min(self._dt_min, t_s - self.t_last)
        snap = self._snapshot() if suspect else None
        meas = self._track(t_s, imgs, first)
        self._force_occlusion = False
        reacquired = False
        if snap is not None and (not meas.ok or "klt_fallback" in meas.flags):
            pose = self._reacquire(imgs)
            if pose is not None:
                self._restore(snap)
                self._reset_to(pose[0], pose[1])
                self._anchor_scale = _REACQ_SIGMA_FACTOR**2
                meas = self._track(t_s, imgs, False, pose)
                self._force_occlusion = False
                reacquired = True
        if meas.ok and not first and self._settle == 0 and not reacquired and "klt_fallback" not in meas.flags:
            self._maybe_keyframe(imgs)
        if first:
            self._maybe_keyframe(imgs)
        self._n_bad = 0 if meas.ok else self._n_bad + 1
        if reacquired and meas.ok:
            self._settle = _SETTLE_FRAMES
        if self._settle > 0 and meas.ok:
            self._settle -= 1
            # Points detected while settling inherit the larger error of the pose then.
            self._anchor_scale = _REACQ_SIGMA_FACTOR**2 if self._settle > 0 else 1.0
            meas = replace(meas, flags=(*meas.flags, "reacquired"), sigma_rad=meas.sigma_rad * _REACQ_SIGMA_FACTOR)
        elif reacquired:
            meas = replace(meas, flags=(*meas.flags, "reacquire_failed"))
        return self._finish(t_s, meas)

    def _track(self, t_s: float, imgs: Sequence[NDArray[np.uint8]], first: bool,
               pose: tuple[FloatArray, FloatArray] | None = None) -> VisionMeasurement:
        """Track one frame pair from the prediction (or from ``pose``), fit, re-detect: the measurement (its
        Euler rate not yet set)."""
        s = self.settings
        self._klt_fallback = False
        views = range(len(self.cameras))
        if first:
            R_p, c_p = self.R.copy(), self.c.copy()
            # The reference pose is given: the first batch has no anchoring error.
            self._batch_cov_b[0] = np.zeros((self._k, self._k))
            n_new = self._map(lambda v: self._detect(v, imgs[v], R_p, c_p, s.surface_points_per_view, 0), views)
            self._after_detect = [max(a, 1) for a in n_new]
        elif pose is not None:
            R_p, c_p = pose[0].copy(), pose[1].copy()
        else:
            R_p, c_p = self._predict(t_s)
        obs: list[PoseObservations] = []
        per_view: list[tuple[NDArray[np.int64], FloatArray]] = []
        n_cand = 0
        observed = self._map(lambda v: self._observe(v, imgs[v], R_p, c_p, first), views)
        for v, cam in enumerate(self.cameras):
            idx, px, nc = observed[v]
            n_cand += nc
            per_view.append((idx, px))
            if len(idx):
                obs.append(PoseObservations(cam, undistort_to_ideal_pixels(cam, px), self.views[v].X_b[idx],
                                            np.ones(len(idx)), self.views[v].cluster[idx]))
        n_obs = sum(len(o.uv_px) for o in obs)
        flags: list[str] = ["klt_fallback"] if self._klt_fallback else []
        fit = None
        if n_obs >= max(s.min_points, 4):
            fit = fit_pose(obs, R_p, c_p, fit_position=s.fit_position, huber_px=s.huber_px,
                           min_residual_px=_MIN_RESIDUAL_PX)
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
                        new_obs.append(PoseObservations(o.camera, o.uv_px[kk], o.points_b_m[kk], o.weights[kk],
                                                        None if o.clusters is None else o.clusters[kk]))
                per_view = new_views
                obs = new_obs
                n_obs = sum(len(o.uv_px) for o in obs)
                if n_obs >= max(s.min_points, 4):
                    fit = fit_pose(obs, fit.R_eb, fit.position_e_m, fit_position=s.fit_position,
                                   huber_px=s.huber_px, min_residual_px=_MIN_RESIDUAL_PX)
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
            return self._withheld(t_s, tuple(flags))
        # Errors of neighbouring points are correlated: the cluster-robust covariance where it is the larger;
        # plus what the points inherited from the pose at their detection.
        cov_meas = fit.cov
        if fit.cov_cluster is not None and np.trace(fit.cov_cluster[:3, :3]) > np.trace(fit.cov[:3, :3]):
            cov_meas = fit.cov_cluster
        cov_pose = cov_meas + self._anchor_covariance(fit, per_view)
        sigma = np.sqrt(np.maximum(np.diag(euler_covariance(fit.R_eb, cov_pose[:3, :3])), 0.0))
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
            due_views: list[tuple[int, int, int]] = []
            for v in views:
                n_here = len(per_view[v][0])
                due = self.frame - self._last_detect[v] >= _REDETECT_MIN_GAP
                floor = s.redetect_fraction * min(s.surface_points_per_view, self._after_detect[v])
                if due and n_here < floor:
                    self._last_detect[v] = self.frame
                    self._next_batch += 1
                    self._batch_cov_b[self._next_batch] = self._to_body(cov_pose * self._anchor_scale, fit.R_eb)
                    due_views.append((v, n_here, self._next_batch))
            R_f, c_f = fit.R_eb, fit.position_e_m
            added_v = self._map(lambda vn: self._detect(vn[0], imgs[vn[0]], R_f, c_f,
                                                        s.surface_points_per_view - vn[1], vn[2]), due_views)
            for (v, n_here, _), added in zip(due_views, added_v, strict=True):
                self._after_detect[v] = max(n_here + added, 1)
                if added:
                    flags.append(f"redetect_{self.cameras[v].name}")
            for st in self.views:
                if len(st.alive) > _POOL_FACTOR * s.surface_points_per_view:
                    st.keep(st.alive)
            live = {int(b) for st in self.views for b in np.unique(st.batch)}
            for b in [b for b in self._batch_cov_b if b not in live]:
                del self._batch_cov_b[b]
        euler = euler_from_matrix(fit.R_eb)
        quality = float((n_obs / max(n_cand, 1)) * np.exp(-0.5 * (fit.rms_px / s.max_rms_px) ** 2))
        return VisionMeasurement(t_s, quaternion_from_euler(euler), euler, sigma, ok, quality, n_obs, tuple(flags),
                                 position_e_m=fit.position_e_m, rms_px=fit.rms_px)

    def _rot_blocks(self, R: FloatArray) -> FloatArray:
        """blockdiag(R, R) (or R when the position is held): the pose-perturbation axes map of an attitude."""
        if self._k == 3:
            return R
        B = np.zeros((6, 6))
        B[:3, :3] = R
        B[3:, 3:] = R
        return B

    def _to_body(self, cov: FloatArray, R: FloatArray) -> FloatArray:
        """Pose covariance (earth-axes perturbations) at attitude R → body axes (a batch's anchoring error)."""
        B = self._rot_blocks(R.T)
        return np.asarray(B @ cov @ B.T, dtype=np.float64)

    def _anchor_covariance(self, fit: PoseFit, per_view: Sequence[tuple[NDArray[np.int64], FloatArray]]) -> FloatArray:
        """Covariance of the pose error that the observed points inherited from the pose estimates at their
        detection: a batch b detected with pose error ε_b (body axes) acts as a rigid error of its points, which
        the fit passes on as ``H⁻¹ H_b ε_b`` (H_b = the batch's share of the information JᵀWJ).

        Batches are taken as independent (they are not quite: later ones inherit earlier ones' errors through
        the pose they were detected at, which this recursion includes, but not their correlation)."""
        k = self._k
        out = np.zeros((k, k))
        J, w = fit.jacobian, fit.weights
        if J is None or w is None or not self._batch_cov_b:
            return out
        ids = np.concatenate([self.views[v].batch[idx] for v, (idx, _) in enumerate(per_view) if len(idx)])
        rows = np.repeat(ids, 2)
        if len(rows) != len(J):
            return out
        Jw = J * w[:, None]
        try:
            H_inv = np.linalg.inv(Jw.T @ J)
        except np.linalg.LinAlgError:
            return out
        B = self._rot_blocks(fit.R_eb)
        for b in np.unique(ids):
            cov_b = self._batch_cov_b.get(int(b))
            if cov_b is None or not np.any(cov_b):
                continue
            sel = rows == b
            M = H_inv @ (Jw[sel].T @ J[sel])
            out += M @ (B @ cov_b @ B.T) @ M.T
        return out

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
