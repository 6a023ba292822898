"""Camera poses from board views: one camera relative to another (``cv2.stereoCalibrate`` with the intrinsics
fixed), and one camera in the rig frame from a board at a known pose (``cv2.solvePnP``).

Frames and conventions (as :class:`vision.camera.Camera`): ``x_cam = R_ce · x_earth + t_ce_m``, earth NED at
the rig's centre of rotation; board frame as :mod:`vision.calibration.boards`; a board at a known pose is
given by ``R_eb`` (board → earth) and ``p_e_m`` (board origin in earth, m), so ``x_earth = R_eb x_b + p_e``.

* :func:`relative_pose`: ``x_to = R_tf · x_from + t_tf_m``, from simultaneous views of the board (only the
  corners found in both images of a pair are used). Intrinsics are fixed (``CALIB_FIX_INTRINSIC``) because
  estimating them again from the few shared views, where the board is far and oblique, is much worse than
  from each camera's own views. The 1σ of the rotation and baseline are the spread of the per-pair poses
  (each pair's two ``solvePnP`` poses) divided by √(pairs).
* :func:`place_camera`: the camera pose in earth from one view; 1σ from the Gauss-Newton covariance of the
  6 pose parameters, scaled by the residual variance.
* :func:`chain_pose`: the second camera's ``R_ce``, ``t_ce_m`` from the first's and the relative pose.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError
from vision.calibration.detect import MIN_CORNERS, Detection

__all__ = ["PlaceResult", "RelativeResult", "chain_pose", "place_camera", "relative_pose", "rotation_angle_deg"]

FloatArray = NDArray[np.float64]

_cv: Any = cv2  # OpenCV's stubs reject lists of float32 arrays that it accepts
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
_PAIR_OUTLIER_FACTOR = 3.0
_PAIR_OUTLIER_FLOOR_PX = 0.5


def rotation_angle_deg(R: FloatArray) -> float:
    """Rotation angle (degrees) of a 3×3 rotation matrix."""
    c = (float(np.trace(R)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _rodrigues(R: FloatArray) -> FloatArray:
    r, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return np.asarray(r, dtype=np.float64).reshape(3)


def _matrix(rvec: FloatArray) -> FloatArray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def _pnp(obj_m: FloatArray, img_px: FloatArray, K: FloatArray, dist: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Board pose in the camera (rvec (3,), tvec (3,) m): IPPE for a plane, refined by Levenberg-Marquardt."""
    obj = np.ascontiguousarray(obj_m, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(img_px, dtype=np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise RigInputError("solvePnP found no board pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec, _CRITERIA)
    return np.asarray(rvec, dtype=np.float64).reshape(3), np.asarray(tvec, dtype=np.float64).reshape(3)


@dataclass(frozen=True)
class RelativeResult:
    """Pose of camera ``to`` relative to camera ``from``: ``x_to = R_tf x_from + t_tf_m``.

    Attributes:
        R_tf: (3, 3) rotation.
        t_tf_m: (3,) translation, m (the baseline is its norm).
        rms_px: reprojection RMS over both images of the kept pairs, px.
        sigma_rotation_deg: 1σ of the relative rotation (angle), deg.
        sigma_baseline_m: 1σ of the baseline length, m.
        pairs: labels of the pairs used.
        dropped: (label, RMS px) of pairs dropped as outliers.
    """

    R_tf: FloatArray
    t_tf_m: FloatArray
    rms_px: float
    sigma_rotation_deg: float
    sigma_baseline_m: float
    pairs: tuple[str, ...]
    dropped: tuple[tuple[str, float], ...]

    @property
    def baseline_m(self) -> float:
        """Distance between the two camera centres, m."""
        return float(np.linalg.norm(self.t_tf_m))


def _common(d1: Detection, d2: Detection) -> tuple[FloatArray, FloatArray, FloatArray]:
    ids = np.intersect1d(d1.ids, d2.ids)
    i1 = np.searchsorted(d1.ids, ids, sorter=np.argsort(d1.ids))
    i2 = np.searchsorted(d2.ids, ids, sorter=np.argsort(d2.ids))
    o1 = np.argsort(d1.ids)[i1]
    o2 = np.argsort(d2.ids)[i2]
    return d1.object_points_m[o1], d1.image_points_px[o1], d2.image_points_px[o2]


def relative_pose(K_from: FloatArray, dist_from: FloatArray, K_to: FloatArray, dist_to: FloatArray,
                  pairs: Sequence[tuple[str, Detection, Detection]], image_size_from: tuple[int, int],
                  min_pairs: int = 3) -> RelativeResult:
    """The pose of camera ``to`` relative to camera ``from`` from labelled simultaneous detections.

    Args:
        K_from, dist_from, K_to, dist_to: the two cameras' intrinsics (3, 3) px and distortion (5,).
        pairs: (label, detection in ``from``, detection in ``to``) — both ``ok``.
        image_size_from: (width, height) px (used by OpenCV only for its initial guess).
        min_pairs: fewest usable pairs.
    """
    data: list[tuple[str, FloatArray, FloatArray, FloatArray]] = []
    for label, d1, d2 in pairs:
        obj, p1, p2 = _common(d1, d2)
        if len(obj) >= MIN_CORNERS:
            data.append((label, obj, p1, p2))
    if len(data) < min_pairs:
        raise RigInputError(f"relative: {len(data)} pair(s) with >= {MIN_CORNERS} corners seen by both cameras, "
                            f"need at least {min_pairs}")
    dropped: list[tuple[str, float]] = []
    flags = cv2.CALIB_FIX_INTRINSIC
    while True:
        obj_l = [np.ascontiguousarray(o, dtype=np.float32).reshape(-1, 1, 3) for _, o, _, _ in data]
        p1_l = [np.ascontiguousarray(p, dtype=np.float32).reshape(-1, 1, 2) for _, _, p, _ in data]
        p2_l = [np.ascontiguousarray(p, dtype=np.float32).reshape(-1, 1, 2) for _, _, _, p in data]
        try:
            out = _cv.stereoCalibrateExtended(obj_l, p1_l, p2_l, K_from.copy(), dist_from.copy(), K_to.copy(),
                                              dist_to.copy(), image_size_from, None, None, flags=flags,
                                              criteria=_CRITERIA)
        except cv2.error as exc:
            raise RigInputError(f"stereoCalibrate failed: {str(exc).strip().splitlines()[-1]}") from None
        rms, R, T = float(out[0]), out[5], out[6]
        per_view = np.asarray(out[-1], dtype=np.float64).reshape(len(data), 2)  # last: perViewErrors
        pair_rms = np.sqrt(np.mean(per_view ** 2, axis=1))
        limit = max(_PAIR_OUTLIER_FACTOR * float(np.median(pair_rms)), _PAIR_OUTLIER_FLOOR_PX)
        worst = int(np.argmax(pair_rms))
        if pair_rms[worst] <= limit or len(data) <= min_pairs:
            break
        dropped.append((data[worst][0], float(pair_rms[worst])))
        data.pop(worst)
    R_tf = np.asarray(R, dtype=np.float64)
    t_tf = np.asarray(T, dtype=np.float64).reshape(3)
    # spread of the per-pair poses about the joint estimate
    dev_rot, dev_base = [], []
    for _, obj, p1, p2 in data:
        r1, t1 = _pnp(obj, p1, K_from, dist_from)
        r2, t2 = _pnp(obj, p2, K_to, dist_to)
        R1, R2 = _matrix(r1), _matrix(r2)
        R_i = R2 @ R1.T
        t_i = t2 - R_i @ t1
        dev_rot.append(rotation_angle_deg(R_i @ R_tf.T))
        dev_base.append(float(np.linalg.norm(t_i)) - float(np.linalg.norm(t_tf)))
    n = len(data)
    sig_rot = math.sqrt(float(np.mean(np.square(dev_rot))) / max(1, n - 1))
    sig_base = float(np.std(dev_base, ddof=1)) / math.sqrt(n) if n > 1 else math.inf
    return RelativeResult(R_tf, t_tf, rms, sig_rot, sig_base, tuple(d[0] for d in data), tuple(dropped))


@dataclass(frozen=True)
class PlaceResult:
    """A camera's pose in earth from a board at a known pose.

    Attributes:
        R_ce: (3, 3) earth → camera rotation.
        t_ce_m: (3,) translation, m (``x_cam = R_ce x_earth + t_ce_m``).
        rms_px: reprojection RMS of the view, px.
        sigma_rotation_deg: 1σ of the camera's rotation (root-sum-square over the three axes), deg.
        sigma_position_m: 1σ of the camera centre (root-sum-square over the three axes), m.
        n_corners: corners used.
    """

    R_ce: FloatArray
    t_ce_m: FloatArray
    rms_px: float
    sigma_rotation_deg: float
    sigma_position_m: float
    n_corners: int

    @property
    def center_e_m(self) -> FloatArray:
        """Camera centre (3,) in earth NED, m."""
        return np.asarray(-self.R_ce.T @ self.t_ce_m, dtype=np.float64)


def place_camera(K: FloatArray, dist: FloatArray, detection: Detection, R_eb: FloatArray,
                 p_e_m: FloatArray) -> PlaceResult:
    """The pose of a calibrated camera (K (3, 3) px, dist (5,)) in earth, from one view of a board whose pose
    in earth is ``R_eb`` (3, 3) board → earth and ``p_e_m`` (3,) board origin, m."""
    if not detection.ok:
        raise RigInputError(f"place: the board view is not usable: {detection.reason}")
    obj, img = detection.object_points_m, detection.image_points_px
    rvec, tvec = _pnp(obj, img, K, dist)
    uv, jac = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, dist)
    res = (np.asarray(uv, dtype=np.float64).reshape(-1, 2) - img).reshape(-1)
    n = len(obj)
    rms = float(np.sqrt(np.mean(res ** 2)))
    J = np.asarray(jac, dtype=np.float64)[:, :6]
    s2 = float(res @ res) / max(1, 2 * n - 6)
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        raise RigInputError("place: the board view does not fix the camera pose (degenerate corners)") from None

    def centre_b(x: FloatArray) -> FloatArray:
        return np.asarray(-_matrix(x[:3]).T @ x[3:], dtype=np.float64)

    x0 = np.concatenate([rvec, tvec])
    Jc = np.zeros((3, 6))
    for k in range(6):
        h = 1e-7 * max(1.0, abs(float(x0[k])))
        dx = np.zeros(6)
        dx[k] = h
        Jc[:, k] = (centre_b(x0 + dx) - centre_b(x0 - dx)) / (2 * h)
    cov_c = Jc @ cov @ Jc.T
    R_cb = _matrix(rvec)
    R_ce = R_cb @ np.asarray(R_eb, dtype=np.float64).T
    t_ce = tvec - R_ce @ np.asarray(p_e_m, dtype=np.float64).reshape(3)
    return PlaceResult(R_ce, t_ce, rms, math.degrees(math.sqrt(float(np.trace(cov[:3, :3])))),
                       math.sqrt(float(np.trace(cov_c))), n)


def chain_pose(R_ce_from: FloatArray, t_ce_from_m: FloatArray, R_tf: FloatArray,
               t_tf_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(R_ce, t_ce_m) of camera ``to`` from camera ``from``'s pose and ``x_to = R_tf x_from + t_tf_m``."""
    R = np.asarray(R_tf, dtype=np.float64) @ np.asarray(R_ce_from, dtype=np.float64)
    t = np.asarray(R_tf, dtype=np.float64) @ np.asarray(t_ce_from_m, dtype=np.float64) + np.asarray(t_tf_m)
    return R, np.asarray(t, dtype=np.float64)
