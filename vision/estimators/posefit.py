"""Joint two-camera pose fit: robust (Huber, IRLS) Levenberg–Marquardt on reprojection error.

Model: a body point ``X_b`` is seen by camera c at the ideal (undistorted) pixel

    u = π(K_c (R_ce (R_eb X_b + c_e) + t_ce)),

with the attitude perturbed on the left in earth axes, ``R_eb ← exp([δ]×) R_eb``, and the centre of rotation
``c_e`` (earth NED metres). The parameters are ``x = (δ (3) rad, Δc (3) m)``, or ``δ`` only when the position
is held. The 1σ of the fit comes from ``Σ = σ̂² (JᵀWJ)⁻¹`` with ``σ̂²`` the weighted residual variance, mapped
to Euler angles by the Jacobian of :func:`fusion.conventions.euler_from_matrix`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import euler_from_matrix, skew
from vision.camera import Camera
from vision.estimators.kernels import KERNELS, lm_fit

__all__ = [
    "OUTLIER_PX",
    "PoseFit",
    "PoseObservations",
    "cluster_sandwich",
    "euler_covariance",
    "fit_pose",
    "pose_jacobian",
    "refit_without_outliers",
    "rotation_exp",
]

FloatArray = NDArray[np.float64]

_EULER_JAC_STEP_RAD = 1e-6
OUTLIER_PX = 3.0
"""Observations with a reprojection residual above this (pixels) after a fit are gross outliers: dropped and
refitted (:func:`refit_without_outliers`)."""


def rotation_exp(rotvec: FloatArray) -> FloatArray:
    """Rotation matrix (3, 3) of a rotation vector (3,) (Rodrigues)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.asarray(np.eye(3) + skew(rotvec), dtype=np.float64)
    k = skew(rotvec / angle)
    return np.asarray(np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k), dtype=np.float64)


@dataclass(frozen=True)
class PoseObservations:
    """What one camera saw: ideal pixels ``uv_px`` (N, 2) of body points ``points_b_m`` (N, 3) FRD metres,
    with prior weights ``weights`` (N,) (1 = nominal pixel noise) and optional ``clusters`` (N,) int: points
    whose errors may be correlated (one surface region) share a cluster id (ids are per camera)."""

    camera: Camera
    uv_px: FloatArray
    points_b_m: FloatArray
    weights: FloatArray
    clusters: NDArray[np.int64] | None = None


@dataclass(frozen=True)
class PoseFit:
    """Result of :func:`fit_pose`.

    Attributes:
        R_eb: (3, 3) body → earth attitude.
        position_e_m: (3,) centre of rotation, earth NED metres.
        cov: (k, k) covariance of (δ rad [, Δc m]), earth axes, k = 6 or 3.
        rms_px: weighted RMS reprojection residual (pixels).
        n_points: number of observations used; n_inliers: those within the Huber threshold.
        iterations: LM iterations; converged: the step fell below tolerance.
        residual_px: (N_total,) per-observation residual norms at the solution (cameras concatenated).
        cov_cluster: (k, k) cluster-robust ("sandwich") covariance ``H⁻¹ (Σ_c s_c s_cᵀ) H⁻¹ · G/(G−1)`` with
            ``s_c`` the summed score ``Jᵀ W r`` of cluster c (G clusters): honest when the errors of points of
            one cluster are correlated (shading, curvature, silhouettes), None if no clusters were given.
        n_clusters: G (0 without clusters).
        jacobian: (2 N_total, k) residual Jacobian at the solution; weights: (2 N_total,) its IRLS × prior weights
            (so that callers can split the information ``Jᵀ W J`` by groups of points).
    """

    R_eb: FloatArray
    position_e_m: FloatArray
    cov: FloatArray
    rms_px: float
    n_points: int
    n_inliers: int
    iterations: int
    converged: bool
    residual_px: FloatArray
    cov_cluster: FloatArray | None = None
    n_clusters: int = 0
    jacobian: FloatArray | None = None
    weights: FloatArray | None = None


def _cluster_covariance(obs: Sequence[PoseObservations], J: FloatArray, w: FloatArray, r: FloatArray,
                        H_inv: FloatArray) -> tuple[FloatArray | None, int]:
    """The sandwich covariance over the observations' clusters (see :class:`PoseFit`)."""
    if not obs or any(o.clusters is None for o in obs):
        return None, 0
    ids: list[NDArray[np.int64]] = []
    for i, o in enumerate(obs):
        assert o.clusters is not None
        ids.append(np.asarray(o.clusters, dtype=np.int64) * len(obs) + i)
    return cluster_sandwich(J, w * r, np.concatenate(ids), H_inv)


def cluster_sandwich(J: FloatArray, e: FloatArray, clusters: NDArray[np.int64],
                     bread: FloatArray) -> tuple[FloatArray | None, int]:
    """Cluster-robust covariance ``bread (G/(G−1) Σ_g s_g s_gᵀ) bread`` of a fit with rows ``J`` (2N, k) — two per
    image point — and (weighted) residuals ``e`` (2N,): each point's score (its rows of Jᵀe) summed within its
    cluster ``clusters`` (N,) into ``s_g``; and the number of clusters G (None if G < 2)."""
    _, cl = np.unique(clusters, return_inverse=True)
    g = int(cl.max()) + 1 if len(cl) else 0
    if g < 2:
        return None, g
    score = (J * e[:, None]).reshape(-1, 2, J.shape[1]).sum(axis=1)  # (N, k) per point
    S = np.zeros((g, score.shape[1]))
    np.add.at(S, cl, score)
    meat = S.T @ S
    return np.asarray(bread @ meat @ bread * (g / (g - 1.0)), dtype=np.float64), g


def _residuals_and_jacobian(
    obs: Sequence[PoseObservations], R_eb: FloatArray, c_e: FloatArray, with_position: bool
) -> tuple[FloatArray, FloatArray]:
    """Residuals (2 N,) ``u − u_obs`` (pixels, x and y per point, cameras concatenated) and their Jacobian
    (2 N, k) with respect to (δ [, Δc]).

    Per point, with ``X_c = R_ce (R X_b + c) + t_ce``, ``(x, y) = X_c[:2] / z``: ``∂u/∂X_c = K₂ [[1, 0, −x],
    [0, 1, −y]] / z`` (K₂ the upper-left 2×2 of K), ``∂u/∂X_e = ∂u/∂X_c R_ce``, and ``∂(R X_b)/∂δ = −[R X_b]×``,
    so each row ``d`` of ``∂u/∂X_e`` gives the rotation row ``−d [X_r]× = X_r × d``. Written out over column
    arrays: this runs for every Levenberg–Marquardt trial, on a few hundred points."""
    res: list[FloatArray] = []
    jac: list[FloatArray] = []
    k = 6 if with_position else 3
    for o in obs:
        cam = o.camera
        X_r = o.points_b_m @ R_eb.T  # R_eb X_b (N, 3)
        X_c = (X_r + c_e) @ cam.R_ce.T + cam.t_ce_m
        iz = 1.0 / X_c[:, 2]
        xn = X_c[:, 0] * iz
        yn = X_c[:, 1] * iz
        fx, sk, cx = cam.K[0, 0], cam.K[0, 1], cam.K[0, 2]
        fy, cy = cam.K[1, 1], cam.K[1, 2]
        n = len(iz)
        r = np.empty((n, 2))
        r[:, 0] = fx * xn + sk * yn + cx - o.uv_px[:, 0]
        r[:, 1] = fy * yn + cy - o.uv_px[:, 1]
        res.append(r.reshape(-1))
        # ∂u/∂X_c (N, 2, 3), then ∂u/∂X_e = ∂u/∂X_c R_ce
        A = np.empty((n, 2, 3))
        A[:, 0, 0] = fx * iz
        A[:, 0, 1] = sk * iz
        A[:, 0, 2] = -(fx * xn + sk * yn) * iz
        A[:, 1, 0] = 0.0
        A[:, 1, 1] = fy * iz
        A[:, 1, 2] = -fy * yn * iz
        D = (A.reshape(-1, 3) @ cam.R_ce).reshape(n, 2, 3)  # one (2N, 3) product, not N tiny ones
        J = np.empty((n, 2, k))
        x0, x1, x2 = X_r[:, 0:1], X_r[:, 1:2], X_r[:, 2:3]
        J[:, :, 0] = x1 * D[:, :, 2] - x2 * D[:, :, 1]
        J[:, :, 1] = x2 * D[:, :, 0] - x0 * D[:, :, 2]
        J[:, :, 2] = x0 * D[:, :, 1] - x1 * D[:, :, 0]
        if with_position:
            J[:, :, 3:] = D
        jac.append(J.reshape(-1, k))
    return np.concatenate(res), np.concatenate(jac, axis=0)


def pose_jacobian(obs: Sequence[PoseObservations], R_eb: FloatArray, c_e: FloatArray,
                  with_position: bool) -> FloatArray:
    """Jacobian (2 N, k) of the ideal pixels of ``obs``'s points (x and y per point, cameras concatenated) with
    respect to the pose perturbation (δ earth-axes rotation vector, rad [, Δc m]) at (R_eb, c_e)."""
    return _residuals_and_jacobian(obs, R_eb, c_e, with_position)[1]


def _lm_numpy(obs: Sequence[PoseObservations], R: FloatArray, c: FloatArray, w_prior: FloatArray,
              fit_position: bool, huber_px: float, max_iterations: int,
              tol_step: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int, bool]:
    """The Levenberg–Marquardt loop of :func:`fit_pose` in numpy (the reference of
    :func:`vision.estimators.kernels.lm_fit`): ``(R, c, r, J, iterations, converged)``."""
    lam = 1e-3
    converged = False
    it = 0
    r, J = _residuals_and_jacobian(obs, R, c, fit_position)

    def robust_w(res: FloatArray) -> FloatArray:
        norm = np.sqrt(res[0::2] ** 2 + res[1::2] ** 2)
        wr = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12))
        return np.asarray(np.repeat(wr, 2) * w_prior, dtype=np.float64)

    def cost(res: FloatArray) -> float:
        norm = np.sqrt(res[0::2] ** 2 + res[1::2] ** 2)
        rho = np.where(norm <= huber_px, 0.5 * norm**2, huber_px * (norm - 0.5 * huber_px))
        return float(np.sum(rho * w_prior[0::2]))

    cur = cost(r)
    for it in range(1, max_iterations + 1):  # noqa: B007 - iteration count is reported
        w = robust_w(r)
        JtW = J.T * w
        H = JtW @ J
        g = JtW @ r
        step_ok = False
        for _ in range(8):
            try:
                dx = np.asarray(-np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g), dtype=np.float64)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            R_new = rotation_exp(dx[:3]) @ R
            c_new = c + dx[3:] if fit_position else c
            r_new, J_new = _residuals_and_jacobian(obs, R_new, c_new, fit_position)
            new = cost(r_new)
            if new <= cur:
                R, c, r, J, cur = R_new, c_new, r_new, J_new, new
                lam = max(lam * 0.3, 1e-7)
                step_ok = True
                break
            lam *= 10.0
        if not step_ok or float(np.max(np.abs(dx))) < tol_step:
            converged = True
            break
    return R, c, r, J, it, converged


def fit_pose(
    obs: Sequence[PoseObservations],
    R0_eb: FloatArray,
    c0_e_m: FloatArray,
    *,
    fit_position: bool = True,
    huber_px: float = 1.0,
    max_iterations: int = 15,
    tol_step: float = 1e-8,
    min_residual_px: float = 0.0,
) -> PoseFit:
    """Robust joint fit of attitude (and position) to all cameras' observations, warm-started at
    ``(R0_eb (3, 3), c0_e_m (3,))``.

    Levenberg–Marquardt with Huber IRLS weights on each point's 2D residual norm (``huber_px``).
    ``min_residual_px`` floors the residual scale σ̂ of the covariance (a fit to points measured at the very pose
    they were defined at has no residual, but is not exact).
    """
    R = np.asarray(R0_eb, dtype=np.float64).copy()
    c = np.asarray(c0_e_m, dtype=np.float64).copy()
    w_prior = np.concatenate([np.repeat(o.weights, 2) for o in obs]) if obs else np.zeros(0)
    n_pts = int(sum(len(o.uv_px) for o in obs))
    k = 6 if fit_position else 3
    if n_pts and KERNELS == "numba":
        off = np.zeros(len(obs) + 1, dtype=np.int64)
        off[1:] = np.cumsum([len(o.uv_px) for o in obs])
        R, c, r, J, it, converged = lm_fit(
            np.ascontiguousarray(np.concatenate([o.points_b_m for o in obs]), dtype=np.float64),
            np.ascontiguousarray(np.concatenate([o.uv_px for o in obs]), dtype=np.float64), off,
            np.ascontiguousarray([o.camera.R_ce for o in obs], dtype=np.float64),
            np.ascontiguousarray([o.camera.t_ce_m for o in obs], dtype=np.float64),
            np.ascontiguousarray([o.camera.K for o in obs], dtype=np.float64),
            np.ascontiguousarray(w_prior[0::2]), R, c, fit_position, float(huber_px), int(max_iterations),
            float(tol_step))
    else:
        R, c, r, J, it, converged = _lm_numpy(obs, R, c, w_prior, fit_position, huber_px, max_iterations, tol_step)

    def robust_w(res: FloatArray) -> FloatArray:
        norm = np.sqrt(res[0::2] ** 2 + res[1::2] ** 2)
        wr = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12))
        return np.asarray(np.repeat(wr, 2) * w_prior, dtype=np.float64)

    # Re-orthonormalise: repeated left-multiplication accumulates round-off.
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    w = robust_w(r)
    JtW = J.T * w
    H = JtW @ J
    dof = max(2 * n_pts - k, 1)
    sigma2 = max(float(np.sum(w * r * r) / dof), min_residual_px**2)
    cov_cl: FloatArray | None = None
    n_cl = 0
    try:
        H_inv = np.asarray(np.linalg.inv(H), dtype=np.float64)
        cov = sigma2 * H_inv
        cov_cl, n_cl = _cluster_covariance(obs, J, w, r, H_inv)
    except np.linalg.LinAlgError:
        cov = np.full((k, k), np.inf)
    norms = np.sqrt(r[0::2] ** 2 + r[1::2] ** 2)
    wsum = float(np.sum(w_prior[0::2]))
    rms = float(np.sqrt(np.sum(w_prior[0::2] * norms**2) / wsum)) if wsum > 0 else float("inf")
    return PoseFit(
        R_eb=np.asarray(R, dtype=np.float64),
        position_e_m=np.asarray(c, dtype=np.float64),
        cov=np.asarray(cov, dtype=np.float64),
        rms_px=rms,
        n_points=n_pts,
        n_inliers=int(np.sum(norms <= huber_px)),
        iterations=it,
        converged=converged,
        residual_px=np.asarray(norms, dtype=np.float64),
        cov_cluster=cov_cl,
        n_clusters=n_cl,
        jacobian=np.asarray(J, dtype=np.float64),
        weights=np.asarray(w, dtype=np.float64),
    )


def refit_without_outliers(
    obs: Sequence[PoseObservations],
    fit: PoseFit,
    *,
    min_points: int,
    fit_position: bool = True,
    huber_px: float = 1.0,
    min_residual_px: float = 0.0,
    outlier_px: float = OUTLIER_PX,
) -> tuple[PoseFit | None, list[PoseObservations], list[NDArray[np.bool_]]]:
    """Drop the gross outliers of ``fit`` (residual above ``outlier_px``, or not finite) and refit once from it.

    Args:
        obs: the observations ``fit`` was fitted to (cameras in order; ``fit.residual_px`` concatenates them).
        fit: the fit of ``obs``; the refit starts at its pose and uses the same settings (:func:`fit_pose`).
        min_points: fewest observations the refit needs.
    Returns: ``(fit, kept observations, keep masks (N_i,) per observation of obs)``: ``fit`` unchanged when
    nothing is dropped; None when fewer than ``min_points`` remain. Cameras left with no observation are left
    out of the kept observations (their masks stay, all False).
    """
    keep_all = fit.residual_px <= outlier_px
    keeps: list[NDArray[np.bool_]] = []
    k0 = 0
    for o in obs:
        keeps.append(np.asarray(keep_all[k0 : k0 + len(o.uv_px)], dtype=np.bool_))
        k0 += len(o.uv_px)
    if np.all(keep_all):
        return fit, list(obs), keeps
    kept = [PoseObservations(o.camera, o.uv_px[kk], o.points_b_m[kk], o.weights[kk],
                             None if o.clusters is None else o.clusters[kk])
            for o, kk in zip(obs, keeps, strict=True) if np.any(kk)]
    if sum(len(o.uv_px) for o in kept) < min_points:
        return None, kept, keeps
    refit = fit_pose(kept, fit.R_eb, fit.position_e_m, fit_position=fit_position, huber_px=huber_px,
                     min_residual_px=min_residual_px)
    return refit, kept, keeps


def euler_covariance(R_eb: FloatArray, cov_rot: FloatArray) -> FloatArray:
    """Covariance (3, 3) of Euler angles [φ, θ, ψ] (rad²) given the covariance (3, 3) of a left earth-axes
    rotation perturbation ``δ`` about ``R_eb``: ``J Σ Jᵀ`` with J = ∂euler/∂δ by central differences."""
    J = np.zeros((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = _EULER_JAC_STEP_RAD
        ep = euler_from_matrix(rotation_exp(d) @ R_eb)
        em = euler_from_matrix(rotation_exp(-d) @ R_eb)
        diff = np.mod(ep - em + np.pi, 2 * np.pi) - np.pi
        J[:, i] = diff / (2 * _EULER_JAC_STEP_RAD)
    return np.asarray(J @ cov_rot @ J.T, dtype=np.float64)
