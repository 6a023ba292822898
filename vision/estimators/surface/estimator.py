"""The ``surface`` estimator: detection, prediction, re-anchoring, pose and 1σ of many tracked surface points
(the method is described in :mod:`vision.estimators.surface`)."""

from __future__ import annotations

import copy
import weakref
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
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
from fusion.filter_math import euler_sigma_rad
from vision.camera import Camera
from vision.estimators.base import (
    ModelLike,
    VisionMeasurement,
    VisionSettings,
    body_rotvec_covariance,
    check_frame_images,
    rotvec_sigma_rad,
)
from vision.estimators.geometry import project_pinhole, undistort_to_ideal_pixels
from vision.estimators.kernels import KERNELS
from vision.estimators.posefit import (
    PoseFit,
    PoseObservations,
    cluster_sandwich,
    fit_pose,
    pose_jacobian,
    refit_without_outliers,
    rotation_exp,
)
from vision.estimators.surface.align import (
    SurfaceWarp,
    align_templates,
    alignment_variance,
    sample_templates,
    template_products,
)
from vision.estimators.surface.raycast import cast_pixels, mesh_mask, unit_vectors
from vision.estimators.surface.reacquire import KeyframeStore
from vision.estimators.surface.selfcheck import SelfCheck, SelfCheckSettings, check_measurement
from vision.features import detect_harris, track_lk

__all__ = ["SurfaceEstimator"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
_T = TypeVar("_T")
_R = TypeVar("_R")

_MIN_RESIDUAL_PX = 0.03
"""Floor of the fit's residual scale (pixels): the patch alignment's own precision on the rendered frames."""
_SMOOTH_FRACTION = 0.03
"""A patch whose sub-grid hits leave the quadratic through them by more than this fraction of the patch's extent
on the surface straddles an edge or an occlusion boundary: rejected."""
_SUB_FACING_MIN_COS = 0.1
"""Every sub-grid hit must face the camera at least this much (no patch half on a surface seen edge-on)."""
_MAX_MISSES = 8
"""A facing point that fails this many frames in a row is retired."""
_POOL_FACTOR = 4
"""Retired points are purged when the pool exceeds this multiple of the per-view target."""
_DETECT_SPACING_PX = 9.0
"""Minimum spacing of surface features (pixels) for a model of ``_REF_MODEL_RADIUS_PX`` in the image."""
_MASK_MARGIN_PX = 3.0
"""Detected patches keep this much more than their half-size inside the silhouette (pixels, at the reference
model size)."""
_REF_MODEL_RADIUS_PX = 210.0
"""RMS image radius of the model (pixels) for which the detection limits above are given (the default rig's top
camera at 1280×1024). A smaller model in the image gets proportionally tighter spacing and margin (down to
``_MIN_PIXEL_SCALE``), so that it still yields enough well-spread points: the pose error is the average of the
points' own errors, which are the same in pixels at every image size."""
_MIN_PIXEL_SCALE = 0.5
_REDETECT_MIN_GAP = 10
"""Frames between re-detection attempts in one view (detection costs tens of milliseconds)."""
_CLUSTER_CELL_M = 0.10
"""Points within one body-frame cube of this side share a cluster: their errors (shading, curvature, outline)
are taken as correlated by the cluster-robust covariance of the pose fit."""
_OFFSET_CLUSTER_CELL_M = 0.20
"""Cells of the learnt offsets' cluster-robust spread (:meth:`SurfaceEstimator._refresh_offsets`): an error of the
reference appearance is coherent along the texture's pattern (a panel line across the span), over more than the
shading and curvature scale of ``_CLUSTER_CELL_M``. Monoplane 640×512 roll 3σ coverage, measured
(docs/vision.md): 0.88 (0.1 m: 0.82 and 0.2 m: 0.85 from the shrunk offsets; 0.3 / 0.4 m: 0.88 / 0.89)."""
_KLT_FALLBACK_FRACTION = 0.5
"""If fewer than this fraction of a view's points align from the predicted pose, KLT tracks them first."""
_GAP_FRAMES = 3
"""A run of at least this many missing frame pairs makes the next frame suspect (the prediction is stale)."""
_GAP_DT_FACTOR = 2.5
"""A frame more than this many shortest frame intervals after the previous one is suspect (frames skipped)."""
_SIGMA_FLOOR_PX = 0.018
"""Error floor of the attitude (pixels at the model's image radius): the patch alignment's errors of one frame
are partly common to all points of a view (shading and blur change with attitude), which no point count averages
away. The rotation covariance gets ``(floor_px / r_px)²`` rad² per axis, ``r_px`` the RMS image radius of the
largest view's observed points (measured: 3σ coverage of pitch 0.91 without it at 1280×1024 on rig-3dof, pitch
errors ~2× the 1σ at 640×512). With the points' constant offsets learnt (``VisionSettings.surface_refine_points``)
less of the error is common to a frame: 0.025 px left the yaw 1σ inflated (rig-3dof 640×512, RMS of error/σ 0.26;
0.35 at 0.018 px)."""
_REWARP_MIN_RAD = float(np.radians(0.05))
"""When the fitted attitude is farther than this from the predicted one, the patches are warped again at the fit
and re-aligned (``VisionSettings.surface_rewarp``). The constant-velocity prediction misses the angular
acceleration (paper-pitch: up to 0.3° at 25 Hz, ∝ −pitch; 0.02° at 100 Hz), and a patch warped at a pose that far
off aligns hundredths of a pixel away: 640×512 paper-pitch without noise, roll-vs-pitch slope 0.00035 °/° warped
at the prediction, 0.00015 warped at the truth and started at the prediction, 0.00012 warped and started at the
truth. The bias grows with the miss, so below this one it is under ~0.00004 °/°, and a frame that close to its
prediction (most frames at 100 Hz) is not paid twice."""
_REWARP_ITERATIONS = 2
"""Gauss–Newton steps of that re-alignment (it starts at the converged positions; the warp's change moves them by
hundredths of a pixel)..."""
_REWARP_FIT_ITERATIONS = 3
"""...and Levenberg–Marquardt steps of the fit after it (from the first fit)."""
_OFFSET_PRIOR_FRAMES = 3.0
"""A point's learnt offset (``VisionSettings.surface_refine_points``) is the sum of its residuals over the frames
seen plus this many frames of zero: shrunk towards 0 while few frames hold it (one frame's residual, ~0.03 px, is
about twice the offset the reference frame's noise leaves, ~0.015 px)."""
_OFFSET_REFRESH_FRAMES = 4
"""The offsets in use are recomputed from their sums every this many frames (they change by ~1/n a frame)."""
_OFFSET_MAX_PX = 0.5
"""A residual beyond this (reference-patch pixels) is not folded into a point's offset (an outlier frame)."""
_SETTLE_FRAMES = 5
"""Measurements of this many ok frames from a re-acquisition on carry the flag ``reacquired``..."""
_REACQ_SIGMA_FACTOR = 2.0
"""...and their 1σ scaled by this factor (the velocity of the prediction and the KLT tracks start afresh)."""

_REACQ_PASSES = 4
"""A re-acquired frame is tracked at most this many times, each from the previous pass's fit..."""
_REACQ_FIXED_SIGMA = 1.0
"""...until a pass moves the attitude by at most this many of its 1σ (its largest, body axes): verified."""


def _angle_rad(R_a: FloatArray, R_b: FloatArray) -> float:
    """Rotation angle (rad) between two attitudes (3, 3)."""
    return float(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1.0) / 2.0, -1.0, 1.0)))


def _cluster_ids(X_b: FloatArray, cell_m: float = _CLUSTER_CELL_M) -> NDArray[np.int64]:
    """Surface-region ids (N,) of body points (N, 3): the body-frame cube of side ``cell_m`` they lie in."""
    q = np.floor(X_b / cell_m).astype(np.int64) + 512
    return np.asarray((q[:, 0] * 1024 + q[:, 1]) * 1024 + q[:, 2], dtype=np.int64)


def _pixel_scale(tri_uv_px: FloatArray) -> float:
    """Detection limits' scale for a model whose triangles project to ``tri_uv_px`` (F, 3, 2) pixels: its RMS image
    radius over ``_REF_MODEL_RADIUS_PX``, clipped to [``_MIN_PIXEL_SCALE``, 1]."""
    uv = tri_uv_px.reshape(-1, 2)
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    if len(uv) == 0:
        return 1.0
    r_px = float(np.sqrt(np.mean(np.sum((uv - uv.mean(axis=0)) ** 2, axis=1))))
    return float(np.clip(r_px / _REF_MODEL_RADIUS_PX, _MIN_PIXEL_SCALE, 1.0))


@dataclass
class _ViewState:
    """Tracked surface points of one camera (arrays grow by detection)."""

    X_b: FloatArray  # (M, 3) body points
    n_b: FloatArray  # (M, 3) outward (camera-side) normals at detection, body
    X_sub_b: FloatArray  # (M, S, 3) body points under the reference patch's sub-grid pixels (mesh ray casts)
    tmpl: NDArray[np.float32]  # (M, P) reference appearance
    tmpl_grad: NDArray[np.float32]  # (M, P, 2)
    tmpl_vecs: NDArray[np.float32]  # (M, 3, P) gradients and appearance off the photometric span (template_products)
    tmpl_gram: FloatArray  # (M, 6) their products (template_products)
    last_px: FloatArray  # (M, 2)
    tracked: BoolArray  # (M,) position in the previous frame was measured
    alive: BoolArray  # (M,)
    occluded: BoolArray  # (M,)
    misses: NDArray[np.int64]  # (M,) consecutive failures while facing
    cluster: NDArray[np.int64]  # (M,) surface-region id (body-frame cell) for the cluster-robust covariance
    batch: NDArray[np.int64]  # (M,) detection batch (body coordinates inherit the pose error of that moment)
    offset_sum_px: FloatArray  # (M, 2) sum of the residuals at the fitted poses, reference-patch pixels
    offset_n: FloatArray  # (M,) how many frames that sum holds
    warp_jac: FloatArray  # (M, 2, 2) reference-patch → image derivative of the last alignment
    pose_jac: FloatArray  # (M, 2, k) sum of the point's reference-patch Jacobians w.r.t. a body-axes pose error,
    # over its detection and jac_n of the frames learnt from (:meth:`_refresh_offsets`)
    jac_n: FloatArray  # (M,)
    offset_mean_px: FloatArray  # (M, 2) the learnt offsets in use (reference-patch pixels, :meth:`_refresh_offsets`)
    align_var_px2: FloatArray  # (M,) expected variance of the last alignment (px², :func:`alignment_variance`)
    prev_image: NDArray[np.uint8] | None = None

    @classmethod
    def empty(cls, p: int, n_sub: int, k: int) -> _ViewState:
        z3 = np.zeros((0, 3))
        return cls(z3, z3.copy(), np.zeros((0, n_sub, 3)), np.zeros((0, p), np.float32),
                   np.zeros((0, p, 2), np.float32), np.zeros((0, 3, p), np.float32), np.zeros((0, 6)),
                   np.zeros((0, 2)), np.zeros(0, dtype=bool), np.zeros(0, dtype=bool),
                   np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
                   np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2, 2)),
                   np.zeros((0, 2, k)), np.zeros(0), np.zeros((0, 2)), np.zeros(0))

    def keep(self, sel: BoolArray) -> None:
        for name in ("X_b", "n_b", "X_sub_b", "tmpl", "tmpl_grad", "tmpl_vecs", "tmpl_gram", "last_px", "tracked",
                     "alive", "occluded", "misses", "cluster", "batch", "offset_sum_px", "offset_n",
                     "warp_jac", "pose_jac", "jac_n", "offset_mean_px", "align_var_px2"):
            setattr(self, name, getattr(self, name)[sel])

    def offset_px(self, idx: NDArray[np.int64]) -> FloatArray:
        """Learnt constant offsets (K, 2) of points ``idx`` in image pixels (through the last alignment's
        derivative)."""
        return np.asarray(np.einsum("kij,kj->ki", self.warp_jac[idx], self.offset_mean_px[idx]), dtype=np.float64)


class SurfaceEstimator:
    """Streaming many-point surface estimator (method ``"surface"``); see the module docstring."""

    def __init__(self, cameras: Sequence[Camera], model: ModelLike, settings: VisionSettings,
                 *, method: str = "surface", self_check: SelfCheckSettings | None = None) -> None:
        if len(cameras) < 1:
            raise RigInputError("vision method 'surface' needs at least one camera")
        self._method = method
        self.self_check = self_check if self_check is not None else SelfCheckSettings()
        self.last_check: SelfCheck | None = None
        """The self-checks of the last fitted frame (None before the first fit, or when none was fitted)."""
        self.cameras = tuple(cameras)
        self.settings = settings
        self.use_klt = settings.surface_klt
        self._klt_fallback = False
        verts = np.asarray(model.vertices_b_m)
        faces = np.asarray(model.faces, dtype=np.int64)
        if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise RigInputError("vision method 'surface' needs a triangle mesh (vertices (V,3), faces (F,3))")
        self.tri_b = verts[faces]
        self.face_n_b = unit_vectors(np.cross(self.tri_b[:, 1] - self.tri_b[:, 0], self.tri_b[:, 2] - self.tri_b[:, 0]))
        self.half = settings.template_half_px
        P = (2 * self.half + 1) ** 2
        self._surface_warp = SurfaceWarp(self.half)
        self._k = 6 if settings.fit_position else 3
        self.views = [_ViewState.empty(P, len(self._surface_warp.sub_offsets_px), self._k) for _ in cameras]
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
        self._batch_cov_b: dict[int, FloatArray] = {}
        # Per batch, the covariance (body axes) of the rigid part its learnt offsets leave unknown (_refresh_offsets).
        self._batch_offset_cov_b: dict[int, FloatArray] = {}
        self._next_batch = 0
        # Re-acquisition (loss of lock): keyframes (pose R, c; the frame's images until their SIFT descriptors and
        # body points per view are computed — lazily, at the first re-acquisition, so that tracking never pays).
        self._keyframes = KeyframeStore(self.cameras, self.tri_b, self.face_n_b, self.half, settings)
        self._missing_run = 0
        self._n_bad = 0
        self._settle = 0
        self._dt_min = float("inf")
        self._force_occlusion = False
        self._anchor_scale = 1.0
        self._force_reacquire = False
        # The outcome of the last self-check that compared both cameras (None: none yet). A measurement that only
        # one camera could check is withheld while it is False.
        self._views_verified: bool | None = None
        self._warm_up()

    def _warm_up(self) -> None:
        """Run the compiled kernels once on a few synthetic points of each camera, so that loading (or compiling)
        them happens here, before the stream starts, not on its first frames (~1 s)."""
        if KERNELS != "numba":
            return
        R = np.asarray(self.R, dtype=np.float64)
        c = np.asarray(self.c, dtype=np.float64)
        X_b = self.tri_b[:8, 0]
        X_sub = np.repeat(X_b[:, None, :], len(self._surface_warp.sub_offsets_px), axis=1)
        obs = []
        for cam in self.cameras:
            _, warp_xy, uv_c = self._surface_warp.warp_xy(cam, X_sub, R, c)
            obs.append(PoseObservations(cam, undistort_to_ideal_pixels(cam, uv_c), X_b, np.ones(len(X_b)),
                                        np.arange(len(X_b))))
            img = np.full((4 * self.half, 4 * self.half), 128, dtype=np.uint8)
            ctr = np.full((1, 2), 2.0 * self.half)
            P = (2 * self.half + 1) ** 2
            tmpl = np.full((1, P), 128.0, dtype=np.float32)
            grad = np.zeros((1, P, 2), dtype=np.float32)
            align_templates(img, ctr, np.eye(2)[None], tmpl, grad, self.half, 2, (warp_xy[0][:1], warp_xy[1][:1]),
                            template_products(tmpl, grad, self.half))
        fit_pose(obs, R, c, fit_position=self.settings.fit_position, max_iterations=1)
        fit_pose(obs[:1], R, c, fit_position=False, max_iterations=1)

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
        scale = _pixel_scale(tri_uv)
        spacing_px = _DETECT_SPACING_PX * scale
        k = 2 * (self.half + round(_MASK_MARGIN_PX * scale)) + 1
        mask = np.asarray(cv2.erode(mask, np.ones((k, k), dtype=np.uint8)), dtype=np.uint8)
        live = st.alive & st.tracked
        for u, w in st.last_px[live]:
            cv2.circle(mask, (round(u), round(w)), round(spacing_px), 0, -1)
        if not np.any(mask):
            return 0
        fs = s.features
        from dataclasses import replace

        det_settings = replace(fs, max_corners=int(want * 2), min_distance_px=spacing_px,
                               quality_level=0.02)
        px = detect_harris(image, mask, det_settings, use_harris=False)
        if len(px) == 0:
            return 0
        # The patch's sub-grid rays: the patch must lie on one smooth surface facing the camera.
        m = len(px)
        sw = self._surface_warp
        ns = len(sw.sub_offsets_px)
        sub_px = (px[:, None, :] + sw.sub_offsets_px[None]).reshape(-1, 2)
        hits_f, fidx_f = cast_pixels(cam, sub_px, tri_e, tri_uv)
        hits, fidx = hits_f.reshape(m, ns, 3), fidx_f.reshape(m, ns)
        ok = np.all(fidx >= 0, axis=1)
        hits = np.where(ok[:, None, None], hits, 0.0)
        X_e, f0 = hits[:, sw.centre_index], fidx[:, sw.centre_index]
        view = unit_vectors(cam.center_e_m - X_e)
        n_all = self.face_n_b[np.maximum(fidx, 0)] @ R.T  # (m, S, 3)
        view_all = unit_vectors(cam.center_e_m - hits)
        cos_all = np.sum(n_all * view_all, axis=2)
        n_e = self.face_n_b[np.maximum(f0, 0)] @ R.T
        flip = np.sum(n_e * view, axis=1) < 0
        n_e[flip] *= -1
        cos_all[flip] *= -1
        ok &= np.sum(n_e * view, axis=1) >= s.facing_min_cos
        ok &= np.all(cos_all >= _SUB_FACING_MIN_COS, axis=1)
        coef = np.einsum("ks,msd->mkd", sw.q_sub_pinv, hits)
        resid = np.linalg.norm(hits - np.einsum("sk,mkd->msd", sw.q_sub, coef), axis=2)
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
        V, gram = template_products(tmpl[good], grad[good], self.half)
        st.tmpl_vecs = np.concatenate([st.tmpl_vecs, V])
        st.tmpl_gram = np.concatenate([st.tmpl_gram, gram])
        st.last_px = np.concatenate([st.last_px, px[good]])
        st.tracked = np.concatenate([st.tracked, np.ones(cnt, dtype=bool)])
        st.alive = np.concatenate([st.alive, np.ones(cnt, dtype=bool)])
        st.occluded = np.concatenate([st.occluded, np.zeros(cnt, dtype=bool)])
        st.misses = np.concatenate([st.misses, np.zeros(cnt, dtype=np.int64)])
        st.cluster = np.concatenate([st.cluster, _cluster_ids(X_b[good])])
        st.batch = np.concatenate([st.batch, np.full(cnt, batch, dtype=np.int64)])
        st.offset_sum_px = np.concatenate([st.offset_sum_px, np.zeros((cnt, 2))])
        st.offset_n = np.concatenate([st.offset_n, np.zeros(cnt)])
        st.warp_jac = np.concatenate([st.warp_jac, np.broadcast_to(np.eye(2), (cnt, 2, 2))])
        J = pose_jacobian([PoseObservations(cam, undistort_to_ideal_pixels(cam, px[good]), X_b[good],
                                                         np.ones(cnt))], R, c, self._k == 6)
        J = J.reshape(cnt, 2, self._k) @ self._rot_blocks(R)  # body-axes perturbations
        st.pose_jac = np.concatenate([st.pose_jac, J])
        st.jac_n = np.concatenate([st.jac_n, np.zeros(cnt)])
        st.offset_mean_px = np.concatenate([st.offset_mean_px, np.zeros((cnt, 2))])
        st.align_var_px2 = np.concatenate([st.align_var_px2, np.full(cnt, np.nan)])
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
               warp_off: tuple[NDArray[np.float32], NDArray[np.float32]], idx: NDArray[np.int64],
               iterations: int | None = None) -> tuple[FloatArray, BoolArray]:
        """Reference-patch alignment of view points ``idx`` from ``start`` (K, 2) with the warp (x and y offsets
        (K, P)) and its centre derivative A (K, 2, 2), ``iterations`` Gauss–Newton steps (default the settings'):
        positions and acceptance."""
        s = self.settings
        n_iter = s.template_iterations if iterations is None else iterations
        # the kept products stand for the patches and their gradients (not read when products are given)
        pos, ncc = align_templates(image, start, A, st.tmpl[:0], st.tmpl_grad[:0], self.half, n_iter,
                                   warp_off, (st.tmpl_vecs[idx], st.tmpl_gram[idx]))
        st.align_var_px2[idx] = alignment_variance(A, st.tmpl_gram[idx], ncc, self.half)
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
        facing = np.sum(n_e * unit_vectors(cam.center_e_m - X_e), axis=1) >= s.facing_min_cos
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
        A, warp_off, uv_c = self._surface_warp.warp_xy(cam, st.X_sub_b[idx], R_p, c_p)
        st.warp_jac[idx] = A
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

    def _fit(self, obs: list[PoseObservations], per_view: list[tuple[NDArray[np.int64], FloatArray]], R0: FloatArray,
             c0: FloatArray) -> tuple[PoseFit | None, list[PoseObservations]]:
        """Robust pose fit of ``obs`` from (R0, c0), gross outliers dropped and refitted once: the fit (None: too
        few points left) and the kept observations; ``per_view`` (the views' point indices and pixels, one entry
        per camera) loses the outliers, which count as misses."""
        s = self.settings
        fit = fit_pose(obs, R0, c0, fit_position=s.fit_position, huber_px=s.huber_px, min_residual_px=_MIN_RESIDUAL_PX)
        fit_out, kept, keeps = refit_without_outliers(obs, fit, min_points=max(s.min_points, 4),
                                                      fit_position=s.fit_position, huber_px=s.huber_px,
                                                      min_residual_px=_MIN_RESIDUAL_PX)
        kept_views = iter(keeps)  # obs (and keeps) have one entry per view with points, in view order
        for v, (idx, px) in enumerate(per_view):
            if len(idx) == 0:
                continue
            kk = next(kept_views)
            bad = idx[~kk]
            self.views[v].tracked[bad] = False
            self.views[v].misses[bad] += 1
            per_view[v] = (idx[kk], px[kk])
        return fit_out, kept

    def _observations(self, v: int, idx: NDArray[np.int64], px: FloatArray) -> PoseObservations:
        """The pose fit's observations of view v's points ``idx`` aligned at pixels ``px`` (K, 2): less their learnt
        constant offsets (``VisionSettings.surface_refine_points``), undistorted."""
        st = self.views[v]
        cam = self.cameras[v]
        if self.settings.surface_refine_points:
            px = px - st.offset_px(idx)
        return PoseObservations(cam, undistort_to_ideal_pixels(cam, px), st.X_b[idx], np.ones(len(idx)),
                                st.cluster[idx])

    def _learn_offsets(self, v: int, idx: NDArray[np.int64], px: FloatArray, R: FloatArray, c: FloatArray) -> None:
        """Fold one verified frame into the constant offsets of view v's points ``idx``, aligned at pixels ``px``
        (K, 2), the pose fitted at (R, c): each point's residual (aligned − projected) carried back to its
        reference patch by the alignment's derivative; every ``_OFFSET_REFRESH_FRAMES`` frames also the points'
        reference-patch Jacobians w.r.t. a body-axes pose error (their rigid part, :meth:`_refresh_offsets`)."""
        if len(idx) == 0:
            return
        st = self.views[v]
        resid = px - self.cameras[v].project(st.X_b[idx] @ R.T + c)
        A = st.warp_jac[idx]
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
        good = np.isfinite(det) & (np.abs(det) > 1e-6)
        safe = np.where(good, det, 1.0)
        ref = np.stack([A[:, 1, 1] * resid[:, 0] - A[:, 0, 1] * resid[:, 1],
                        A[:, 0, 0] * resid[:, 1] - A[:, 1, 0] * resid[:, 0]], axis=1) / safe[:, None]
        good &= np.all(np.isfinite(ref), axis=1) & (np.hypot(ref[:, 0], ref[:, 1]) <= _OFFSET_MAX_PX)
        st.offset_sum_px[idx[good]] += ref[good]
        if np.any(good) and self.frame % _OFFSET_REFRESH_FRAMES == 0:
            cam = self.cameras[v]
            J = pose_jacobian([PoseObservations(cam, px[good], st.X_b[idx[good]], np.ones(int(good.sum())))], R, c,
                              self._k == 6).reshape(-1, 2, self._k) @ self._rot_blocks(R)
            Ag = A[good]
            inv = np.stack([np.stack([Ag[:, 1, 1], -Ag[:, 0, 1]], 1), np.stack([-Ag[:, 1, 0], Ag[:, 0, 0]], 1)],
                           1) / det[good][:, None, None]
            st.pose_jac[idx[good]] += inv @ J
            st.jac_n[idx[good]] += 1.0
        st.offset_n[idx[good]] += 1.0

    def _refresh_offsets(self) -> None:
        """The learnt offsets in use: each point's mean residual (reference-patch pixels), shrunk towards 0 by
        ``_OFFSET_PRIOR_FRAMES``, less its batch's rigid part: a body-axes pose error of the batch through each
        point's Jacobian averaged over its detection and the frames learnt from, by least squares over the batch's
        points in every view. That part is the batch's anchoring, which no residual observes (each fit takes the
        rigid part out of its residuals); left in, what the residuals' changing geometry leaks into it drifts the
        attitude (measured 1280×1024 paper-pitch at 25 Hz: roll RMS 0.0037 → 0.0031° with it taken out). Through
        the detection's Jacobian alone it costs rig-3dof, whose large attitudes do observe part of it (roll
        0.0085° against 0.0062° averaged).

        Setting the rigid part to zero does not make it zero: a batch whose points carry a common error of their
        reference appearance (one sub-pixel phase shared by every point of a thin line that lies along the pixel
        rows at the reference: pixel locking) is anchored off by it, and no later frame shows it. Its size is
        unknown, but the errors it comes from are not: the offsets left after the rigid part is taken out are the
        same kind of error. Their cluster-robust sandwich through the batch's Jacobian (cells of
        ``_OFFSET_CLUSTER_CELL_M``; the offsets as measured, not shrunk) — the covariance the rigid part would
        have if it were drawn like them — is the batch's offset anchoring covariance
        (``_batch_offset_cov_b``), carried into every measurement like the detection's (:meth:`_anchor_covariance`)."""
        means = [st.offset_sum_px / (st.offset_n + _OFFSET_PRIOR_FRAMES)[:, None] for st in self.views]
        seen = [st.offset_n > 0 for st in self.views]
        batches = np.unique(np.concatenate([st.batch[m] for st, m in zip(self.views, seen, strict=True)]))
        for b in batches:
            sel = [(st.batch == b) & m for st, m in zip(self.views, seen, strict=True)]
            J = np.concatenate([(st.pose_jac[m] / (st.jac_n[m] + 1.0)[:, None, None]).reshape(-1, self._k)
                                for st, m in zip(self.views, sel, strict=True)])
            if len(J) == 0:
                continue
            y = np.concatenate([mean[m].reshape(-1) for mean, m in zip(means, sel, strict=True)])
            if len(J) >= 2 * self._k:
                coef, *_ = np.linalg.lstsq(J, y, rcond=1e-6)
                y = y - J @ coef
                # the spread of the offsets as measured (not shrunk: early on, their noise is what is known)
                raw = np.concatenate([(st.offset_sum_px[m] / st.offset_n[m][:, None]).reshape(-1)
                                      for st, m in zip(self.views, sel, strict=True)])
                coef_raw, *_ = np.linalg.lstsq(J, raw, rcond=1e-6)
                X = np.concatenate([st.X_b[m] for st, m in zip(self.views, sel, strict=True)])
                try:
                    cov_o, _ = cluster_sandwich(J, raw - J @ coef_raw, _cluster_ids(X, _OFFSET_CLUSTER_CELL_M),
                                                np.linalg.inv(J.T @ J))
                except np.linalg.LinAlgError:
                    cov_o = None
                self._batch_offset_cov_b[int(b)] = cov_o if cov_o is not None else np.zeros((self._k, self._k))
            at = 0
            for mean, m in zip(means, sel, strict=True):
                n = 2 * int(np.sum(m))
                mean[m] = y[at:at + n].reshape(-1, 2)
                at += n
        for st, mean in zip(self.views, means, strict=True):
            st.offset_mean_px = mean

    def _realign(self, v: int, image: NDArray[np.uint8], R: FloatArray, c: FloatArray,
                 found: tuple[NDArray[np.int64], FloatArray]) -> tuple[NDArray[np.int64], FloatArray]:
        """View v's points ``found`` (indices (K,), pixels (K, 2)) aligned again from there with the surface warp at
        pose (R, c): the indices and pixels of those still accepted (the others count as misses)."""
        idx, px = found
        if len(idx) == 0:
            return found
        st = self.views[v]
        A, warp_off, _ = self._surface_warp.warp_xy(self.cameras[v], st.X_sub_b[idx], R, c)
        st.warp_jac[idx] = A
        pos, good = self._align(st, image, px, A, warp_off, idx, _REWARP_ITERATIONS)
        bad = idx[~good]
        st.tracked[bad] = False
        st.misses[bad] += 1
        return idx[good], pos[good]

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
            for name in ("last_px", "tracked", "alive", "occluded", "misses", "offset_sum_px", "offset_n", "warp_jac",
                         "pose_jac", "jac_n", "align_var_px2"):
                setattr(c, name, getattr(st, name).copy())
            views.append(c)
        keys = ("frame", "R", "c", "R_prev", "c_prev", "t_last", "t_prev", "_next_batch")
        out: dict[str, Any] = {k: getattr(self, k) for k in keys}
        out["views"] = views
        out["_last_detect"] = list(self._last_detect)
        out["_after_detect"] = list(self._after_detect)
        out["_batch_cov_b"] = dict(self._batch_cov_b)
        out["_batch_offset_cov_b"] = dict(self._batch_offset_cov_b)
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

    def start_from_reference(self, images: Sequence[NDArray[np.uint8]],
                             keyframe_views: Sequence[tuple[NDArray[np.float32], FloatArray]] | None = None,
                             reference_cov_b: FloatArray | None = None) -> None:
        """Anchor the estimator to a stored reference: the reference frame pair ``images`` (camera order), taken
        with the model at the settings' reference pose, gives the surface points (body coordinates, reference
        appearance) and the first keyframe (its SIFT descriptors and body points per view: ``keyframe_views``
        if stored, else computed at the first re-acquisition). Every later frame is then measured absolutely:
        the first (and any frame until one succeeds) is re-acquired against the keyframes, not assumed to be
        at the reference pose. ``reference_cov_b`` is the covariance of the reference pose itself (6, 6): rotation
        (rad², body axes) then position (m², body axes), e.g. from the model registration; the surface points
        inherit it as their anchoring error, so every measurement's 1σ carries it (default: exact). Call once,
        before the first :meth:`process`."""
        if self.frame != 0:
            raise RigInputError("vision: start_from_reference must come before the first frame")
        check_frame_images(self.cameras, images)
        imgs = [np.asarray(im, dtype=np.uint8) for im in images]
        meas = self._track(0.0, imgs, True)
        if not meas.ok:
            raise RigInputError(f"vision: the reference frame pair does not fit the model at the reference pose "
                                f"({', '.join(meas.flags) or 'not ok'}): recapture the reference")
        if reference_cov_b is not None:
            cov = np.asarray(reference_cov_b, dtype=np.float64)
            if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
                raise RigInputError(f"vision: the reference pose covariance must be 6 × 6 finite, got shape "
                                    f"{cov.shape}")
            self._batch_cov_b[0] = cov[: self._k, : self._k].copy()
        self._keyframes.maybe_add(imgs, self.R, self.c)
        if keyframe_views is not None and len(keyframe_views) == len(self.cameras):
            kf = self._keyframes.keyframes[0]
            kf.views = [(np.asarray(d, dtype=np.float32), np.asarray(X, dtype=np.float64)) for d, X in keyframe_views]
            kf.images = None
        self.R_prev = self.c_prev = None
        self.t_last = self.t_prev = None
        self.last_euler = self.last_euler_t = None
        self._force_reacquire = True

    def reference_state(self) -> tuple[list[tuple[FloatArray, FloatArray]],
                                       list[tuple[NDArray[np.float32], FloatArray]]]:
        """After :meth:`start_from_reference`: per view the surface points (body FRD m (N, 3), reference pixels
        (N, 2)) and the reference keyframe's (SIFT descriptors (K, 128), body points (K, 3) m)."""
        points = [(st.X_b.copy(), st.last_px.copy()) for st in self.views]
        self._keyframes.describe(self._map)
        kf = self._keyframes.keyframes[0]
        return points, [(d.copy(), X.copy()) for d, X in kf.views]

    def process(self, t_s: float, images: Sequence[NDArray[np.uint8] | None]) -> VisionMeasurement:
        """Attitude of one frame pair (see :class:`vision.estimators.base.AttitudeEstimator`).

        Loss of lock (a not-ok frame, a run of missing frames, a jump in time) makes the frame *suspect*: if
        tracking from the prediction fails there (or needs the KLT fallback), the pose is re-acquired from
        descriptor matches against the keyframes (:meth:`KeyframeStore.reacquire`) and the frame is tracked
        again from it."""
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
        reacquired = False
        if self._force_reacquire and not first:
            # anchored to a stored reference, not yet acquired: the pose comes from the keyframes alone
            poses = self._keyframes.reacquire(imgs, self.c, self._map)
            if not poses:
                return self._finish(t_s, self._withheld(t_s, ("not_acquired",)))
            meas = self._track_candidates(t_s, imgs, poses)
            reacquired = True
            self._force_reacquire = not meas.ok
            suspect = False
        snap = self._snapshot() if suspect else None
        if not reacquired:
            meas = self._track(t_s, imgs, first)
            self._force_occlusion = False
        if snap is not None and (not meas.ok or "klt_fallback" in meas.flags):
            poses = self._keyframes.reacquire(imgs, self.c, self._map)
            if poses:
                self._restore(snap)
                meas = self._track_candidates(t_s, imgs, poses)
                reacquired = True
        if meas.ok and not first and self._settle == 0 and not reacquired and "klt_fallback" not in meas.flags:
            self._keyframes.maybe_add(imgs, self.R, self.c)
        if first:
            self._keyframes.maybe_add(imgs, self.R, self.c)
        self._n_bad = 0 if meas.ok else self._n_bad + 1
        if reacquired and meas.ok:
            self._settle = _SETTLE_FRAMES
        if self._settle > 0 and meas.ok:
            self._settle -= 1
            # Points detected while settling inherit the larger error of the pose then.
            self._anchor_scale = _REACQ_SIGMA_FACTOR**2 if self._settle > 0 else 1.0
            meas = replace(meas, flags=(*meas.flags, "reacquired"), sigma_rad=meas.sigma_rad * _REACQ_SIGMA_FACTOR,
                           cov_rotvec_rad2=meas.cov_rotvec_rad2 * _REACQ_SIGMA_FACTOR**2)
        elif reacquired:
            meas = replace(meas, flags=(*meas.flags, "reacquire_failed"))
        return self._finish(t_s, self._verify_views(meas, first))

    def _verify_views(self, meas: VisionMeasurement, first: bool) -> VisionMeasurement:
        """Withhold (``one_view_unverified``) a measurement whose self-check could not compare the two cameras
        (one has fewer than ``min_view_points``) when the last check that did compare them failed.

        One camera does not see its own extrinsic error, nor a model a few per cent too large (it reads as the
        right one nearer), so its residuals pass; the faults it cannot see persist, and the two-camera check
        before it shows them. Until this process has compared the cameras once (a fresh start where one camera
        sees too little of the model) a one-camera measurement stands on its own checks: withholding it would
        leave a restart without output for as long as the model stays turned away from one camera."""
        chk = self.last_check
        if chk is not None and np.isfinite(chk.disagreement_deg):
            self._views_verified = chk.ok
        elif meas.ok and not first and self._views_verified is False:
            return replace(meas, ok=False, flags=(*meas.flags, "one_view_unverified"))
        return meas

    def _track_candidates(self, t_s: float, imgs: Sequence[NDArray[np.uint8]],
                          poses: Sequence[tuple[FloatArray, FloatArray]]) -> VisionMeasurement:
        """Track the frame pair from each candidate re-acquired pose in turn (best first, see
        :meth:`KeyframeStore.reacquire`) until one is verified (:meth:`_track_reacquired`): its measurement, or
        the last candidate's."""
        meas: VisionMeasurement | None = None
        for i, pose in enumerate(poses):
            snap = self._snapshot() if i < len(poses) - 1 else None
            meas = self._track_reacquired(t_s, imgs, pose)
            if meas.ok or snap is None:
                return meas
            self._restore(snap)
        assert meas is not None
        return meas

    def _track_reacquired(self, t_s: float, imgs: Sequence[NDArray[np.uint8]],
                          pose: tuple[FloatArray, FloatArray]) -> VisionMeasurement:
        """Track the frame pair from a re-acquired pose (R_eb (3, 3), centre (3,) m), then again from each fitted
        pose until one reproduces itself: the measurement, ok only if verified so.

        A descriptor pose can be far off (a near-planar view's PnP has a second, tilt-mirrored solution: 13–20°
        off), and the patch alignment started there may settle ~1.4° off with most patches still accepted; tracked
        again from that fit it moves to the true pose. A pose is *verified* when tracking from it moves it by at
        most ``_REACQ_FIXED_SIGMA`` of its 1σ; none within ``_REACQ_PASSES`` passes → withheld
        (``reacquire_unverified``)."""
        meas: VisionMeasurement | None = None
        for k in range(_REACQ_PASSES):
            snap = self._snapshot()
            self._reset_to(pose[0], pose[1])
            self._anchor_scale = _REACQ_SIGMA_FACTOR**2
            meas = self._track(t_s, imgs, False, pose)
            self._force_occlusion = False
            if not meas.ok:
                return meas
            step_rad = _angle_rad(self.R, pose[0])
            sigma_rad = float(np.sqrt(np.max(np.linalg.eigvalsh(meas.cov_rotvec_rad2))))
            if k > 0 and step_rad <= _REACQ_FIXED_SIGMA * sigma_rad:
                return meas
            if k < _REACQ_PASSES - 1:
                pose = (self.R.copy(), self.c.copy())
                self._restore(snap)
        assert meas is not None
        return replace(meas, ok=False, flags=(*meas.flags, "reacquire_unverified"))

    def _track(self, t_s: float, imgs: Sequence[NDArray[np.uint8]], first: bool,
               pose: tuple[FloatArray, FloatArray] | None = None) -> VisionMeasurement:
        """Track one frame pair from the prediction (or from ``pose``), fit, re-detect: the measurement (its
        Euler rate not yet set)."""
        s = self.settings
        self._klt_fallback = False
        self.last_check = None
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
        if s.surface_refine_points and not first and self.frame % _OFFSET_REFRESH_FRAMES == 0:
            self._refresh_offsets()
        obs: list[PoseObservations] = []
        per_view: list[tuple[NDArray[np.int64], FloatArray]] = []
        n_cand = 0
        observed = self._map(lambda v: self._observe(v, imgs[v], R_p, c_p, first), views)
        for v in views:
            idx, px, nc = observed[v]
            n_cand += nc
            per_view.append((idx, px))
            if len(idx):
                obs.append(self._observations(v, idx, px))
        n_obs = sum(len(o.uv_px) for o in obs)
        flags: list[str] = ["klt_fallback"] if self._klt_fallback else []
        fit: PoseFit | None = None
        if n_obs >= max(s.min_points, 4):
            fit, obs = self._fit(obs, per_view, R_p, c_p)
            if fit is not None and s.surface_rewarp and not first and _angle_rad(fit.R_eb, R_p) > _REWARP_MIN_RAD:
                # The patches were warped by the surface at the predicted pose; its error (the prediction misses
                # the angular acceleration: ∝ −attitude on a sinusoid) biases where they align. Warp them again
                # at the fitted pose, re-align from where they were found and fit again.
                fit_1 = fit
                R_f, c_f = fit.R_eb, fit.position_e_m
                realigned = self._map(lambda v: self._realign(v, imgs[v], R_f, c_f, per_view[v]), views)
                obs = []
                for v in views:
                    per_view[v] = realigned[v]
                    idx, px = realigned[v]
                    if len(idx):
                        obs.append(self._observations(v, idx, px))
                if sum(len(o.uv_px) for o in obs) >= max(s.min_points, 4):
                    # the gross outliers are gone and the points moved by hundredths of a pixel: a few steps
                    fit = fit_pose(obs, fit_1.R_eb, fit_1.position_e_m, fit_position=s.fit_position,
                                   huber_px=s.huber_px, min_residual_px=_MIN_RESIDUAL_PX,
                                   max_iterations=_REWARP_FIT_ITERATIONS)
                else:
                    fit = None
            n_obs = sum(len(o.uv_px) for o in obs)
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
        r_px = max(float(np.sqrt(np.mean(np.sum((o.uv_px - o.uv_px.mean(axis=0)) ** 2, axis=1)))) for o in obs)
        cov_pose[:3, :3] += (_SIGMA_FLOOR_PX / max(r_px, 1.0)) ** 2 * np.eye(3)
        # The rotation-vector covariance (body axes) carries the uncertainty at every attitude and is what is
        # gated; the Euler 1σ is derived from it (NaN within the gimbal-lock threshold).
        euler = euler_from_matrix(fit.R_eb)
        cov_b = body_rotvec_covariance(fit.R_eb, cov_pose[:3, :3])
        sigma = euler_sigma_rad(euler, cov_b)
        sig_b = rotvec_sigma_rad(cov_b)
        ok = True
        if fit.rms_px > s.max_rms_px:
            flags.append("high_residual")
            ok = False
        if not np.all(np.isfinite(cov_b)) or np.any(sig_b > np.radians(s.max_sigma_deg)):
            flags.append("high_sigma")
            ok = False
        if not fit.converged:
            flags.append("not_converged")
        if ok and not first:
            # Each measurement checks itself against the model (appearance, each camera, the two cameras'
            # agreement); one that fails is withheld, never published as ok.
            expected = [self.views[v].align_var_px2[idx] for v, (idx, _) in enumerate(per_view) if len(idx)]
            self.last_check = check_measurement(obs, fit, n_cand, settings=self.self_check, huber_px=s.huber_px,
                                                min_residual_px=_MIN_RESIDUAL_PX, view_map=self._map,
                                                expected_var_px2=expected)
            if not self.last_check.ok:
                flags.extend(self.last_check.flags)
                ok = False
        self._advance(t_s, fit.R_eb if ok else R_p, fit.position_e_m if ok else c_p)
        if ok and not first and s.surface_refine_points:
            for v, (idx, px) in enumerate(per_view):
                self._learn_offsets(v, idx, px, fit.R_eb, fit.position_e_m)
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
            for b in [b for b in self._batch_offset_cov_b if b not in live]:
                del self._batch_offset_cov_b[b]
        quality = float((n_obs / max(n_cand, 1)) * np.exp(-0.5 * (fit.rms_px / s.max_rms_px) ** 2))
        return VisionMeasurement(t_s, quaternion_from_matrix(fit.R_eb), euler, sigma, ok, quality, n_obs,
                                 tuple(flags), position_e_m=fit.position_e_m, rms_px=fit.rms_px,
                                 cov_rotvec_rad2=cov_b)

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
        if J is None or w is None or not (self._batch_cov_b or self._batch_offset_cov_b):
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
            cov_o = self._batch_offset_cov_b.get(int(b))
            if cov_o is not None:
                cov_b = cov_o if cov_b is None else cov_b + cov_o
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
                                 meas.n_points, meas.flags, rate, meas.position_e_m, meas.rms_px,
                                 meas.cov_rotvec_rad2)


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the estimator's kernels on the default rig, so that the first vision
    process after installing does not spend ~16 s of CPU compiling (``make`` runs this once)."""
    from vision.aircraft import default_aircraft
    from vision.camera import default_cameras

    SurfaceEstimator(default_cameras(), default_aircraft(), VisionSettings())
