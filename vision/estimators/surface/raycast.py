"""Ray casting onto the model's mesh: which surface point a pixel sees, and the model's silhouette.

Triangles are in earth NED metres at the pose in question ((F, 3, 3)); pixels are the camera's real (distorted)
pixels unless said otherwise.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from vision.camera import Camera
from vision.estimators.geometry import project_pinhole, undistort_to_ideal_pixels

__all__ = ["cast_pixels", "mesh_mask", "unit_vectors"]

FloatArray = NDArray[np.float64]

_CAST_CELL_PX = 8.0
"""Grid cell (pixels) of the face binning of the ray caster."""


def unit_vectors(v: FloatArray) -> FloatArray:
    """Rows of ``v`` (..., 3) scaled to unit length (a zero row stays zero)."""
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
    dirs = unit_vectors(d_c @ camera.R_ce)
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
