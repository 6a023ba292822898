"""Two-camera geometry shared by the estimators: back-projection (paper eqs. 18–21), DLT triangulation
(paper §III.D, eqs. 29–30), the paper's ``R = P_f P_i†`` (eq. 40), Kabsch/Wahba, and ray casting of the mesh.

Frames: earth NED (metres), camera OpenCV (``X_c = R_ce X_e + t_ce_m``), body FRD. Pixels are (u, v) with
(0, 0) the centre of the top-left pixel, as :class:`vision.camera.Camera`.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vision.camera import Camera
from vision.estimators.kernels import KERNELS, undistort_newton

__all__ = [
    "back_project_at_depth",
    "combine_view_points",
    "kabsch_rotation",
    "paper_rotation",
    "project_pinhole",
    "ray_mesh_intersect",
    "relative_pose",
    "triangulate_dlt",
    "undistort_to_ideal_pixels",
]

FloatArray = NDArray[np.float64]

_RAY_CHUNK_ELEMENTS = 2_000_000
"""Rays × faces evaluated at once in :func:`ray_mesh_intersect` (bounds the temporary memory)."""
_MT_EPS = 1e-12


def _f64(x: ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)


def undistort_to_ideal_pixels(camera: Camera, uv_px: ArrayLike) -> FloatArray:
    """Pixels (N, 2) with the lens distortion removed, still in pixels (``K @ [x/z, y/z, 1]``)."""
    uv = _f64(uv_px).reshape(-1, 2)
    if not camera.has_distortion or len(uv) == 0:
        return uv.copy()
    if KERNELS == "numba":  # camera.normalized_from_pixels, its Newton loop compiled (equal bit for bit)
        xy_d = (uv - camera.K[:2, 2]) @ np.linalg.inv(camera.K[:2, :2]).T
        xy = undistort_newton(np.ascontiguousarray(xy_d), np.asarray(camera.dist, dtype=np.float64), 30)
    else:
        xy = camera.normalized_from_pixels(uv)
    return np.asarray(xy @ camera.K[:2, :2].T + camera.K[:2, 2], dtype=np.float64)


def project_pinhole(camera: Camera, points_e_m: ArrayLike) -> FloatArray:
    """Ideal (undistorted) pixels (N, 2) of earth points (N, 3) metres: pure pinhole, eqs. 22–24."""
    X_c = camera.points_camera(points_e_m)
    xy = X_c[:, :2] / X_c[:, 2:3]
    return np.asarray(xy @ camera.K[:2, :2].T + camera.K[:2, 2], dtype=np.float64)


def back_project_at_depth(camera: Camera, uv_px: ArrayLike, depth_point_e_m: ArrayLike) -> FloatArray:
    """Paper eqs. 18–21: pixels (N, 2) → earth points (N, 3) metres on the plane through ``depth_point_e_m``
    (3,) perpendicular to the optical axis.

    Eqs. 18–20 put the point on the image plane with a metres/pixel scale ``d_px``; the paper does not say at
    which depth. We read it as the scale at the depth ``Z_c`` of the rig's centre of rotation (a scaled
    orthographic view): ``X_c = ((u − c_x) Z_c / f_x, (v − c_y) Z_c / f_y, Z_c)`` (distortion removed first),
    then ``X_e = R_ceᵀ (X_c − t_ce)`` (eq. 21).
    """
    xy = camera.normalized_from_pixels(uv_px)
    z_c = float(camera.points_camera(_f64(depth_point_e_m).reshape(1, 3))[0, 2])
    X_c = np.column_stack([xy * z_c, np.full(len(xy), z_c)])
    return np.asarray((X_c - camera.t_ce_m) @ camera.R_ce, dtype=np.float64)


def combine_view_points(
    cameras: Sequence[Camera], points_per_view_e_m: Sequence[FloatArray], valid: NDArray[np.bool_]
) -> FloatArray:
    """Merge per-view back-projected points into one 3D point each (paper §III.E).

    Each view fixes a point's coordinates across its optical axis and knows nothing along it; the merge is
    the least-squares point ``argmin_X Σ_c |(I − a_c a_cᵀ)(X − X_c)|²`` (``a_c`` optical axis in earth). For the
    default orthogonal top/side rig this is exactly "x, y from the top view, z from the side view, x averaged".

    Args:
        cameras: the V cameras.
        points_per_view_e_m: V arrays (N, 3) of earth points from :func:`back_project_at_depth`.
        valid: (V, N) which view saw which point.
    Returns: (N, 3) earth points; NaN where the views do not fix all three coordinates.
    """
    n = len(points_per_view_e_m[0])
    A = np.zeros((n, 3, 3))
    b = np.zeros((n, 3))
    for cam, pts, ok in zip(cameras, points_per_view_e_m, valid, strict=True):
        axis = cam.R_ce[2]
        P = np.eye(3) - np.outer(axis, axis)
        okf = ok.astype(np.float64)
        A += okf[:, None, None] * P
        b += okf[:, None] * (np.nan_to_num(pts) @ P.T)
    out = np.full((n, 3), np.nan)
    good = np.linalg.det(A) > 1e-9
    if np.any(good):
        out[good] = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    return out


def relative_pose(cam_a: Camera, cam_b: Camera) -> tuple[FloatArray, FloatArray]:
    """Pose of camera b relative to camera a, ``X_b = R_R X_a + t_R`` (paper eqs. 29–30).

    The paper writes ``R_R = R_Tᵀ R_S`` and ``t_R = t_S − t_T`` for its body→camera matrices; with our
    earth→camera extrinsics the exact forms are ``R_R = R_b R_aᵀ`` and ``t_R = t_b − R_R t_a`` (they reduce to
    the paper's when ``R_R`` is the identity). Returns ``(R_R (3, 3), t_R (3,) m)``.
    """
    R_R = cam_b.R_ce @ cam_a.R_ce.T
    t_R = cam_b.t_ce_m - R_R @ cam_a.t_ce_m
    return np.asarray(R_R, dtype=np.float64), np.asarray(t_R, dtype=np.float64)


def triangulate_dlt(cam_a: Camera, cam_b: Camera, uv_a_px: ArrayLike, uv_b_px: ArrayLike) -> FloatArray:
    """DLT triangulation (``cv2.triangulatePoints``) of matched pixels (N, 2) in two views → earth (N, 3) m.

    The projection matrices are ``K_a [I | 0]`` and ``K_b [R_R | t_R]`` from the known relative pose
    (:func:`relative_pose`, eqs. 29–30), on distortion-free pixels; the result (in camera a's frame) is taken
    to earth by camera a's extrinsics.
    """
    ua = undistort_to_ideal_pixels(cam_a, uv_a_px)
    ub = undistort_to_ideal_pixels(cam_b, uv_b_px)
    if len(ua) == 0:
        return np.zeros((0, 3))
    R_R, t_R = relative_pose(cam_a, cam_b)
    P_a = cam_a.K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P_b = cam_b.K @ np.hstack([R_R, t_R[:, None]])
    X_h = cv2.triangulatePoints(P_a, P_b, np.ascontiguousarray(ua.T), np.ascontiguousarray(ub.T))
    X_a = (X_h[:3] / X_h[3]).T
    return np.asarray((X_a - cam_a.t_ce_m) @ cam_a.R_ce, dtype=np.float64)


def paper_rotation(P_f: ArrayLike, P_i: ArrayLike) -> FloatArray:
    """Paper eq. 40, ``R = P_f P_i†``: the (3, 3) least-squares linear map taking the initial skeleton
    P_i (3, N) to the final one P_f (3, N) (earth coordinates as columns). Not constrained to a rotation."""
    return np.asarray(_f64(P_f) @ np.linalg.pinv(_f64(P_i)), dtype=np.float64)


def kabsch_rotation(
    points_i: ArrayLike, points_f: ArrayLike, weights: ArrayLike | None = None, *, center: bool = True
) -> FloatArray:
    """Wahba/Kabsch: the proper rotation (3, 3) ``R`` minimising ``Σ w |(p_f − c_f) − R (p_i − c_i)|²``.

    Args:
        points_i, points_f: (N, 3) corresponding points, initial and final.
        weights: (N,) non-negative weights, default 1.
        center: subtract the weighted centroids (translation-free); False keeps the origin fixed.
    """
    pi, pf = _f64(points_i), _f64(points_f)
    w = np.ones(len(pi)) if weights is None else _f64(weights)
    if center:
        pi = pi - np.average(pi, axis=0, weights=w)
        pf = pf - np.average(pf, axis=0, weights=w)
    H = (pi * w[:, None]).T @ pf
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    return np.asarray(Vt.T @ D @ U.T, dtype=np.float64)


def ray_mesh_intersect(
    origins_m: ArrayLike, dirs: ArrayLike, triangles_m: ArrayLike
) -> tuple[FloatArray, NDArray[np.int64]]:
    """First hits of rays on triangles (vectorised Möller–Trumbore), any common frame.

    Args:
        origins_m: (N, 3) or (3,) ray origins.
        dirs: (N, 3) ray directions (need not be unit; ``t`` is in units of ``|dir|``).
        triangles_m: (F, 3, 3) triangle vertices.
    Returns: ``(t (N,), face (N,))`` — distance along each ray to the nearest hit (inf if none) and the
    face index (−1 if none).
    """
    D = _f64(dirs).reshape(-1, 3)
    O = np.broadcast_to(_f64(origins_m), D.shape)
    tri = _f64(triangles_m)
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    n_rays, n_faces = len(D), len(tri)
    t_best = np.full(n_rays, np.inf)
    f_best = np.full(n_rays, -1, dtype=np.int64)
    if n_rays == 0 or n_faces == 0:
        return t_best, f_best
    chunk = max(1, _RAY_CHUNK_ELEMENTS // n_faces)
    for s in range(0, n_rays, chunk):
        d = D[s : s + chunk, None, :]
        o = O[s : s + chunk, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("rfk,fk->rf", p, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tv = o - v0[None]
            u = np.einsum("rfk,rfk->rf", tv, p) * inv
            q = np.cross(tv, e1[None])
            v = np.einsum("rfk,rk->rf", q, d[:, 0, :]) * inv
            t = np.einsum("rfk,fk->rf", q, e2) * inv
        hit = (np.abs(det) > _MT_EPS) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
        t = np.where(hit, t, np.inf)
        idx = np.argmin(t, axis=1)
        tb = t[np.arange(len(t)), idx]
        t_best[s : s + chunk] = tb
        f_best[s : s + chunk] = np.where(np.isfinite(tb), idx, -1)
    return t_best, f_best
