"""Re-acquisition after a loss of lock: the absolute pose of one frame pair from keyframes alone.

Keyframes are the reference frame and every well-tracked frame ≥ ``_KEYFRAME_DEG`` from all others. Their SIFT
descriptors and their features' body points (a mesh ray cast at the keyframe's pose) are computed lazily, at
the first re-acquisition, so that tracking never pays for them. A frame pair is re-acquired by matching its
descriptors to the keyframes' (ratio test), a RANSAC PnP per view, then the joint robust fit of every view's
matches consistent with the best view's PnP pose — and a second candidate from its tilt-mirrored pose (the top
view of a near-level model is a near-planar point set seen from afar: both poses fit its matches; the estimator
tracks from each in turn until one is verified).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from vision.camera import Camera
from vision.estimators.base import VisionSettings
from vision.estimators.geometry import undistort_to_ideal_pixels
from vision.estimators.posefit import PoseObservations, fit_pose, refit_without_outliers
from vision.estimators.surface.raycast import cast_pixels, mesh_mask, unit_vectors

__all__ = ["Keyframe", "KeyframeStore", "ViewMap", "sift_features"]

FloatArray = NDArray[np.float64]
_T = TypeVar("_T")
_R = TypeVar("_R")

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


class ViewMap(Protocol):
    """``[fn(x) for x in items]``, possibly on a thread pool (one item per camera)."""

    def __call__(self, fn: Callable[[_T], _R], items: Iterable[_T], /) -> list[_R]: ...


@dataclass
class Keyframe:
    """A well-tracked frame kept for re-acquisition: pose (R_eb, centre c_e m), the frame's images until they are
    described, then per view (SIFT descriptors (N, 128), body points (N, 3) m)."""

    R: FloatArray
    c: FloatArray
    images: list[NDArray[np.uint8]] | None
    views: list[tuple[NDArray[np.float32], FloatArray]] = field(default_factory=list)


def sift_features(image: NDArray[np.uint8], mask: NDArray[np.uint8] | None,
                  n: int) -> tuple[FloatArray, NDArray[np.float32]]:
    """SIFT keypoints (N, 2) pixels and descriptors (N, 128) of an image (H, W) (inside ``mask`` (H, W))."""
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


class KeyframeStore:
    """The keyframes of one surface estimator and the re-acquisition from them.

    Args:
        cameras: the rig's cameras, in view order.
        tri_b: (F, 3, 3) the model's triangles, body FRD m; face_n_b: (F, 3) their unit normals.
        half: patch half-size (pixels) of the tracker (keyframe features keep this far inside the silhouette).
        settings: the estimator's settings (``facing_min_cos``, ``fit_position``, ``huber_px``, ``max_rms_px``).
    """

    def __init__(self, cameras: Sequence[Camera], tri_b: FloatArray, face_n_b: FloatArray, half: int,
                 settings: VisionSettings) -> None:
        self.cameras = tuple(cameras)
        self.tri_b = tri_b
        self.face_n_b = face_n_b
        self.half = half
        self.settings = settings
        self.keyframes: list[Keyframe] = []

    def _keyframe_view(self, v: int, image: NDArray[np.uint8], R: FloatArray,
                       c: FloatArray) -> tuple[NDArray[np.float32], FloatArray]:
        """Descriptors (N, 128) of view v's features on the model at pose (R, c) and their body points (N, 3)
        (mesh ray cast of the keypoint; points seen near edge-on dropped)."""
        cam = self.cameras[v]
        tri_e = self.tri_b @ R.T + c
        mask = mesh_mask(cam, tri_e)
        k = 2 * self.half + 1
        mask = np.asarray(cv2.erode(mask, np.ones((k, k), dtype=np.uint8)), dtype=np.uint8)
        px, desc = sift_features(image, mask, _KEYFRAME_FEATURES)
        if len(px) == 0:
            return desc, np.zeros((0, 3))
        hits, face = cast_pixels(cam, px, tri_e)
        ok = face >= 0
        n_e = self.face_n_b[np.maximum(face, 0)] @ R.T
        cos = np.abs(np.sum(n_e * unit_vectors(cam.center_e_m - np.where(ok[:, None], hits, 0.0)), axis=1))
        ok &= cos >= self.settings.facing_min_cos
        return desc[ok], (hits[ok] - c) @ R

    def maybe_add(self, imgs: Sequence[NDArray[np.uint8]], R: FloatArray, c: FloatArray) -> None:
        """Store the frame pair ``imgs`` at pose (R (3, 3), c (3,) m) as a keyframe if it is far from all the
        others."""
        if len(self.keyframes) >= _MAX_KEYFRAMES:
            return
        R, c = R.copy(), c.copy()
        for kf in self.keyframes:
            cos = np.clip((np.trace(kf.R.T @ R) - 1.0) / 2.0, -1.0, 1.0)
            if np.degrees(np.arccos(cos)) < _KEYFRAME_DEG:
                return
        self.keyframes.append(Keyframe(R, c, [np.array(im, dtype=np.uint8) for im in imgs]))

    def describe(self, view_map: ViewMap) -> None:
        """SIFT descriptors and body points of every keyframe not described yet (its images are then dropped)."""
        for kf in self.keyframes:
            if kf.images is not None:
                kf.views = self._describe_keyframe(kf, kf.images, view_map)
                kf.images = None

    def _describe_keyframe(self, kf: Keyframe, imgs: list[NDArray[np.uint8]],
                           view_map: ViewMap) -> list[tuple[NDArray[np.float32], FloatArray]]:
        return view_map(lambda v: self._keyframe_view(v, imgs[v], kf.R, kf.c), range(len(self.cameras)))

    def _matches(self, v: int, image: NDArray[np.uint8]) -> tuple[FloatArray, FloatArray]:
        """Pixels (N, 2) of view v's image matched (ratio test, per keyframe) to keyframe body points (N, 3)."""
        px, desc = sift_features(image, None, 2 * _KEYFRAME_FEATURES)
        uv: list[FloatArray] = []
        X: list[FloatArray] = []
        if len(desc) < 2:
            return np.zeros((0, 2)), np.zeros((0, 3))
        matcher = cv2.BFMatcher(cv2.NORM_L2)
        for kf in self.keyframes:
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

    def reacquire(self, imgs: Sequence[NDArray[np.uint8]], c_held_e_m: FloatArray,
                  view_map: ViewMap) -> list[tuple[FloatArray, FloatArray]]:
        """Candidate absolute poses (R_eb (3, 3), centre c_e (3,) m) of the frame pair ``imgs`` alone, best first
        (empty if none): descriptor matches to the keyframes in each view, RANSAC PnP per view, then the joint
        robust fit of all views' matches consistent with the best view's PnP pose — and of those consistent with
        its tilt-mirrored pose (:func:`_mirrored`): a near-planar set of points seen from afar fits both about
        equally well, and only the tracking can tell them apart. ``c_held_e_m`` is the centre when the position
        is held (``settings.fit_position`` False)."""
        if not self.keyframes:
            return []
        self.describe(view_map)
        s = self.settings
        views = range(len(self.cameras))
        matched = view_map(lambda v: self._matches(v, imgs[v]), views)
        best: tuple[int, FloatArray, FloatArray, list[tuple[FloatArray, FloatArray]]] | None = None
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
                sel = inl.ravel()
                starts = [(np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64),
                           np.asarray(tvec, dtype=np.float64).ravel())]
                mirror = _mirrored(X[sel], uv_i[sel], cam.K, starts[0][0], starts[0][1])
                if mirror is not None:
                    starts.append(mirror)
                poses = [(cam.R_ce.T @ R_cb, cam.R_ce.T @ (t_cb - cam.t_ce_m)) for R_cb, t_cb in starts]
                best = (len(inl), poses[0][0], poses[0][1], poses)
        if best is None:
            return []
        out: list[tuple[FloatArray, FloatArray]] = []
        for R0, c0 in best[3]:
            pose = self._joint_fit(matched, R0, c_held_e_m if not s.fit_position else c0)
            if pose is not None:
                out.append(pose)
        return out

    def _joint_fit(self, matched: Sequence[tuple[FloatArray, FloatArray]], R0: FloatArray,
                   c0: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """The joint robust fit of every view's matches within ``_REACQ_GATE_PX`` of the pose (R0, c0), or None."""
        s = self.settings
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
        refit, _, _ = refit_without_outliers(obs, fit, min_points=_REACQ_MIN_INLIERS, fit_position=s.fit_position,
                                             huber_px=s.huber_px)
        if refit is None or refit.rms_px > s.max_rms_px:
            return None
        return refit.R_eb, refit.position_e_m


_MIRROR_MIN_DEG = 2.0
"""A PnP pose whose point set's plane is seen within this of face-on has no distinct mirrored pose."""


def _mirrored(X_b: FloatArray, uv_px: FloatArray, K: FloatArray, R_cb: FloatArray,
              t_cb: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """The tilt-mirrored pose (R_cb (3, 3), t_cb (3,) m) of a PnP pose of body points X_b (N, 3) seen at ideal
    pixels uv_px (N, 2): the points' best-fit plane's normal reflected about the line of sight to their centroid
    (the rotation by twice their angle about the axis normal to both), then refined (Levenberg–Marquardt) — the
    second solution of a near-planar, weak-perspective view. None if the plane is seen nearly face-on."""
    if len(X_b) < 6:
        return None
    Xm = X_b.mean(axis=0)
    n_b = np.linalg.svd(X_b - Xm, full_matrices=False)[2][2]
    Xc0 = R_cb @ Xm + t_cb
    v = Xc0 / np.linalg.norm(Xc0)
    n_c = R_cb @ n_b
    if n_c @ v < 0:
        n_c = -n_c
    axis = np.cross(n_c, v)
    sin = float(np.linalg.norm(axis))
    theta = float(np.arctan2(sin, float(n_c @ v)))
    if np.degrees(theta) < _MIRROR_MIN_DEG:
        return None
    Q = np.asarray(cv2.Rodrigues((axis / sin * 2.0 * theta).reshape(3, 1))[0], dtype=np.float64)
    R_m = Q @ R_cb
    t_m = Xc0 - R_m @ Xm
    rvec = np.asarray(cv2.Rodrigues(R_m)[0], dtype=np.float64)
    r_lm, t_lm = cv2.solvePnPRefineLM(np.ascontiguousarray(X_b), np.ascontiguousarray(uv_px), K, None, rvec,
                                      t_m.reshape(3, 1).copy())
    return np.asarray(cv2.Rodrigues(r_lm)[0], dtype=np.float64), np.asarray(t_lm, dtype=np.float64).ravel()
