"""Estimators on the paper's six-point skeleton: ``paper`` (R = P_f P_i†), ``dlt`` (triangulation + eq. 40),
``kabsch`` (triangulation + orthogonal Wahba rotation) and ``reprojection`` (joint two-camera pose fit).

All four share the paper's front end: Harris corners in ROIs in the first frame (§III.A), identified as the
skeleton points (§III.E), then tracked frame to frame by pyramidal KLT with a forward–backward check (§III.B).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import (
    euler_from_matrix,
    matrix_from_quaternion,
    quaternion_from_euler,
    quaternion_from_matrix,
    wrap_angle_rad,
)
from fusion.errors import RigInputError
from fusion.filter_math import body_from_euler_matrix, euler_sigma_rad
from vision.camera import Camera
from vision.estimators.base import (
    ModelLike,
    VisionMeasurement,
    VisionSettings,
    body_rotvec_covariance,
    check_frame_images,
    rotvec_sigma_rad,
)
from vision.estimators.geometry import (
    kabsch_rotation,
    paper_rotation,
    triangulate_dlt,
    undistort_to_ideal_pixels,
)
from vision.estimators.posefit import PoseObservations, fit_pose
from vision.features import track_lk
from vision.skeleton import SkeletonPixels, assemble_skeleton, initial_skeleton_pixels

__all__ = ["SKELETON_METHODS", "SkeletonEstimator"]

FloatArray = NDArray[np.float64]

SKELETON_METHODS = ("paper", "dlt", "kabsch", "reprojection")

_SKELETON_OUTLIER_PX = 3.0
"""A skeleton corner whose reprojection residual exceeds this is considered lost ("reprojection")."""
_MIN_CHECKABLE_POINTS = 4
"""paper/dlt/kabsch pass a frame on only with at least this many skeleton points (3 fit any motion exactly)."""
_MAX_ORTHO_ERROR = 0.5
"""``‖RᵀR − I‖_F`` of eq. 40's matrix above which the skeleton is not a rigid motion (good frames: < 0.2)."""
_MAX_RIGID_RMS_M = 0.02
"""Kabsch residual of the skeleton (m) above which it is not a rigid motion (good frames: < 0.01)."""
_SIGMA_STEP_PX = 0.05
"""Pixel step of the numerical Jacobian used to propagate corner noise to Euler-angle 1σ."""


class SkeletonEstimator:
    """Streaming skeleton-based estimator (one of :data:`SKELETON_METHODS`)."""

    def __init__(self, method: str, cameras: Sequence[Camera], model: ModelLike, settings: VisionSettings) -> None:
        if method not in SKELETON_METHODS:
            raise RigInputError(f"unknown skeleton method {method!r}; choose one of {', '.join(SKELETON_METHODS)}")
        if len(cameras) < 2:
            raise RigInputError(f"vision method {method!r} needs two cameras, got {len(cameras)}")
        self._method = method
        self.cameras = tuple(cameras)
        self.model = model
        self.settings = settings
        self.names = tuple(model.skeleton_b_m)
        self.points_b_m = np.array([model.skeleton_b_m[n] for n in self.names], dtype=np.float64)
        self.R_ref = matrix_from_quaternion(settings.reference_q_eb)
        self.c_ref = settings.reference_position_e_m
        self.reference: SkeletonPixels | None = None
        self.pixels: FloatArray | None = None  # (V, N, 2)
        self.valid: NDArray[np.bool_] | None = None  # (V, N)
        self.prev_images: list[NDArray[np.uint8]] | None = None
        self.P_i: FloatArray | None = None  # (N, 3) initial 3D skeleton (earth)
        self.obs_b_m = np.zeros((len(cameras), len(self.names), 3))  # "reprojection": body point per corner
        self.R_last = self.R_ref.copy()
        self.c_last = self.c_ref.copy()
        self.last_euler: FloatArray | None = None
        self.last_t: float | None = None

    @property
    def method(self) -> str:
        """Method name."""
        return self._method

    # --- geometry of one frame ----------------------------------------------------------------------

    def _points_3d(self, pixels: FloatArray, valid: NDArray[np.bool_]) -> tuple[FloatArray, NDArray[np.bool_]]:
        """(N, 3) earth skeleton and (N,) which points are usable, by the method's 2D→3D step."""
        if self._method == "paper":
            P = assemble_skeleton(self.cameras, pixels, valid, self.c_ref)
            return P, np.all(np.isfinite(P), axis=1)
        both = valid[0] & valid[1]
        P = np.full((len(self.names), 3), np.nan)
        if np.any(both):
            P[both] = triangulate_dlt(self.cameras[0], self.cameras[1], pixels[0, both], pixels[1, both])
        return P, both & np.all(np.isfinite(P), axis=1)

    def _rotation(self, pixels: FloatArray, valid: NDArray[np.bool_]) -> tuple[FloatArray, int]:
        """Attitude matrix (3, 3) (not necessarily orthogonal for paper/dlt) and the number of points used."""
        assert self.P_i is not None
        P_f, usable = self._points_3d(pixels, valid)
        use = usable & np.all(np.isfinite(self.P_i), axis=1)
        n = int(np.sum(use))
        if n < 3:
            return np.full((3, 3), np.nan), n
        if self._method == "kabsch":
            R_rel = kabsch_rotation(self.P_i[use], P_f[use], center=True)
        else:
            R_rel = paper_rotation(P_f[use].T, self.P_i[use].T)
        return R_rel @ self.R_ref, n

    def _not_rigid(self, R_eb: FloatArray) -> bool:
        """The measured skeleton is no rigid motion of the initial one: eq. 40's matrix far from a rotation
        (``paper``/``dlt``), or the Kabsch residual of the skeleton too large (``kabsch``) — corners that slid
        off their points."""
        assert self.P_i is not None
        assert self.pixels is not None
        assert self.valid is not None
        R_rel = R_eb @ self.R_ref.T
        if self._method != "kabsch":
            return bool(np.linalg.norm(R_rel.T @ R_rel - np.eye(3)) > _MAX_ORTHO_ERROR)
        P_f, usable = self._points_3d(self.pixels, self.valid)
        use = usable & np.all(np.isfinite(self.P_i), axis=1)
        Pi, Pf = self.P_i[use], P_f[use]
        res = (Pf - Pf.mean(axis=0)) - (Pi - Pi.mean(axis=0)) @ R_rel.T
        return bool(np.sqrt(np.mean(np.sum(res**2, axis=1))) > _MAX_RIGID_RMS_M)

    def _euler(self, pixels: FloatArray, valid: NDArray[np.bool_]) -> FloatArray:
        R, _ = self._rotation(pixels, valid)
        return euler_from_matrix(R) if np.all(np.isfinite(R)) else np.full(3, np.nan)

    def _propagated_sigma(
        self, pixels: FloatArray, valid: NDArray[np.bool_], f: Callable[..., FloatArray]
    ) -> FloatArray:
        """1σ (3,) of ``f(pixels, valid)`` for independent pixel noise ``pixel_sigma_px`` on every valid corner."""
        base = f(pixels, valid)
        cov = np.zeros((3, 3))
        for v, n in zip(*np.nonzero(valid), strict=True):
            for k in range(2):
                p = pixels.copy()
                p[v, n, k] += _SIGMA_STEP_PX
                d = wrap_angle_rad(f(p, valid) - base) / _SIGMA_STEP_PX
                if np.all(np.isfinite(d)):
                    cov += np.outer(d, d)
        return np.asarray(np.sqrt(np.diag(cov)) * self.settings.pixel_sigma_px, dtype=np.float64)

    # --- streaming ----------------------------------------------------------------------------------

    def _withheld(self, t_s: float, flags: tuple[str, ...]) -> VisionMeasurement:
        e = euler_from_matrix(self.R_last)
        return VisionMeasurement(t_s, quaternion_from_euler(e), e, np.full(3, np.inf), False, 0.0, 0, flags)

    def process(self, t_s: float, images: Sequence[NDArray[np.uint8] | None]) -> VisionMeasurement:
        """Attitude of one frame pair (see :class:`vision.estimators.base.AttitudeEstimator`)."""
        check_frame_images(self.cameras, images)
        if any(im is None for im in images):
            return self._withheld(t_s, ("missing_frame",))
        imgs = [np.asarray(im) for im in images if im is not None]
        s = self.settings
        if self.reference is None:
            self.reference = initial_skeleton_pixels(self.cameras, self.model.skeleton_b_m, imgs,
                                                     s.reference_q_eb, self.c_ref, s.features)
            self.pixels = self.reference.pixels.copy()
            self.valid = np.ones(self.pixels.shape[:2], dtype=bool)
            self.P_i, _ = self._points_3d(self.pixels, self.valid)
            if self._method == "reprojection":
                self.P_i = self.points_b_m @ self.R_ref.T + self.c_ref
                self.obs_b_m = self._observed_body_points(self.pixels)
        else:
            assert self.pixels is not None
            assert self.valid is not None
            assert self.prev_images is not None
            for v in range(len(self.cameras)):
                lk = track_lk(self.prev_images[v], imgs[v], self.pixels[v], s.features)
                self.pixels[v] = np.where(lk.ok[:, None], lk.points_px, self.pixels[v])
                self.valid[v] &= lk.ok
        self.prev_images = imgs
        assert self.pixels is not None
        assert self.valid is not None
        flags: list[str] = []
        if self._method == "reprojection":
            meas = self._reprojection(t_s, flags)
        else:
            R, n_used = self._rotation(self.pixels, self.valid)
            if not np.all(np.isfinite(R)):
                return self._withheld(t_s, ("few_points",))
            euler = euler_from_matrix(R)
            sigma = self._propagated_sigma(self.pixels, self.valid, self._euler)
            if self._method == "kabsch":
                self.R_last = R
            else:
                U, _, Vt = np.linalg.svd(R)
                self.R_last = U @ Vt
            ok = bool(np.all(np.isfinite(sigma)))
            if n_used < _MIN_CHECKABLE_POINTS:
                # Three points determine eq. 40 exactly: nothing left to tell a good fit from a bad one.
                flags.append("few_points")
                ok = False
            elif self._not_rigid(R):
                flags.append("not_rigid")
                ok = False
            if np.any(sigma > np.radians(s.max_sigma_deg)):
                flags.append("high_sigma")
                ok = False
            quality = n_used / len(self.names)
            # The paper's methods propagate pixel noise to Euler angles: mapped to body axes (W⁻¹ is defined
            # everywhere; their Euler 1σ itself grows without bound towards ±90° pitch).
            Winv = body_from_euler_matrix(euler)
            cov_b = Winv @ np.diag(sigma**2) @ Winv.T if ok else np.full((3, 3), np.nan)
            meas = VisionMeasurement(t_s, quaternion_from_euler(euler), euler, sigma, ok, quality, n_used,
                                     tuple(flags), cov_rotvec_rad2=cov_b)
        rate = np.full(3, np.nan)
        if self.last_euler is not None and self.last_t is not None and t_s > self.last_t:
            rate = wrap_angle_rad(meas.euler_rad - self.last_euler) / (t_s - self.last_t)
        self.last_euler, self.last_t = meas.euler_rad, t_s
        return VisionMeasurement(meas.t_s, meas.q_eb, meas.euler_rad, meas.sigma_rad, meas.ok, meas.quality,
                                 meas.n_points, meas.flags, rate, meas.position_e_m, meas.rms_px,
                                 meas.cov_rotvec_rad2)

    def _observed_body_points(self, pixels: FloatArray) -> FloatArray:
        """(V, N, 3) body points that the reference corners actually are: on each corner's viewing ray at the
        reference pose, the point nearest the model's skeleton point (a Harris corner is near, not at, it)."""
        out = np.zeros((len(self.cameras), len(self.names), 3))
        P_e = self.points_b_m @ self.R_ref.T + self.c_ref
        for v, cam in enumerate(self.cameras):
            d = cam.rays_e(pixels[v])
            o = cam.center_e_m
            s = np.sum((P_e - o) * d, axis=1)
            X_e = o + d * s[:, None]
            out[v] = (X_e - self.c_ref) @ self.R_ref
        return out

    def _reprojection(self, t_s: float, flags: list[str]) -> VisionMeasurement:
        assert self.pixels is not None
        assert self.valid is not None
        s = self.settings
        fit = None
        n = 0
        for _attempt in range(3):
            obs: list[PoseObservations] = []
            where: list[tuple[int, int]] = []
            for v, cam in enumerate(self.cameras):
                ok = self.valid[v]
                if not np.any(ok):
                    continue
                uv = undistort_to_ideal_pixels(cam, self.pixels[v, ok])
                obs.append(PoseObservations(cam, uv, self.obs_b_m[v, ok], np.ones(int(np.sum(ok)))))
                where.extend((v, int(k)) for k in np.nonzero(ok)[0])
            n = sum(len(o.uv_px) for o in obs)
            if n < 4:
                return self._withheld(t_s, ("few_points",))
            # A corner's position error is not below the assumed corner noise, whatever the residuals say (the
            # first frame fits its own corners exactly).
            fit = fit_pose(obs, self.R_last, self.c_last, fit_position=s.fit_position, huber_px=s.huber_px,
                           min_residual_px=s.pixel_sigma_px)
            # Corners that slid off their point (silhouettes, edges) are lost for good: drop the worst.
            worst = int(np.argmax(fit.residual_px))
            if fit.residual_px[worst] <= _SKELETON_OUTLIER_PX or n <= 6:
                break
            v, k = where[worst]
            self.valid[v, k] = False
            flags.append("dropped_corner")
        assert fit is not None
        euler = euler_from_matrix(fit.R_eb)
        cov_b = body_rotvec_covariance(fit.R_eb, fit.cov[:3, :3])
        sigma = euler_sigma_rad(euler, cov_b)  # NaN within the gimbal-lock threshold; the covariance is gated
        ok = True
        if fit.rms_px > s.max_rms_px:
            flags.append("high_residual")
            ok = False
        if not np.all(np.isfinite(cov_b)) or np.any(rotvec_sigma_rad(cov_b) > np.radians(s.max_sigma_deg)):
            flags.append("high_sigma")
            ok = False
        if ok:
            self.R_last, self.c_last = fit.R_eb, fit.position_e_m
        quality = float(n / (len(self.names) * len(self.cameras)))
        return VisionMeasurement(t_s, quaternion_from_matrix(fit.R_eb), euler, sigma, ok, quality, n, tuple(flags),
                                 position_e_m=fit.position_e_m, rms_px=fit.rms_px, cov_rotvec_rad2=cov_b)
