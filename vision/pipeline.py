"""Vision attitude: the methods, the streaming estimators and the offline run.

Methods (:data:`METHODS`):

* ``paper`` — the paper's pipeline (Kasula et al. §III): Harris corners in ROIs, KLT, the six-point skeleton
  assembled from both views by eqs. 18–21 (§III.E), ``R = P_f P_i†`` (eq. 40), Euler angles by eqs. 36–38,
  Euler rates by backward difference (eq. 39).
* ``dlt`` — the paper's baseline: the same corners triangulated by DLT (``cv2.triangulatePoints``) with the
  known relative pose (eqs. 29–30), then eq. 40.
* ``kabsch`` — the triangulated skeleton, but the orthogonal (Wahba/Kabsch) rotation of centred points.
* ``reprojection`` — joint robust fit of the model pose to both cameras' skeleton corners.
* ``surface`` — many natural-texture surface points with mesh body coordinates, anchored to their reference
  appearance, occlusion-aware, joint robust fit (:mod:`vision.estimators.surface`). The default.

All methods can report attitude assuming the model is at ``VisionSettings.reference_euler_deg`` (and
``reference_position_m``) in the first frame processed — the paper's "initial frame" P_i. ``surface`` can
instead be anchored to the rig's stored reference (:mod:`vision.reference`) and then re-acquires its first
frame against it: absolute attitude whatever the pose when it starts.

The streaming path (:func:`make_estimator` ``.process(t_s, images)``) is the one :func:`estimate_run` uses.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.signal import savgol_coeffs

from fusion.conventions import wrap_angle_rad
from fusion.errors import RigInputError
from fusion.formats import AttitudeTable
from vision.camera import Camera
from vision.estimators.base import (
    RATE_METHODS,
    AttitudeEstimator,
    ModelLike,
    VisionMeasurement,
    VisionSettings,
)
from vision.estimators.skeleton_methods import SKELETON_METHODS, SkeletonEstimator
from vision.estimators.surface import SurfaceEstimator

__all__ = [
    "DEFAULT_METHOD",
    "METHODS",
    "RATE_METHODS",
    "AttitudeEstimator",
    "VisionMeasurement",
    "VisionSettings",
    "estimate_run",
    "euler_rates",
    "make_estimator",
    "measurements_to_table",
]

FloatArray = NDArray[np.float64]

METHODS: tuple[str, ...] = (*SKELETON_METHODS, "surface")
DEFAULT_METHOD = "surface"
"""The most accurate method measured (bench/paper.py)."""

_PAPER_RATE_METHODS = ("paper", "dlt")


def make_estimator(
    method: str, cameras: Sequence[Camera], model: ModelLike, settings: VisionSettings | None = None
) -> AttitudeEstimator:
    """A streaming estimator for ``method`` (one of :data:`METHODS`) over ``cameras`` (top, side order)."""
    s = settings if settings is not None else VisionSettings()
    if method in SKELETON_METHODS:
        return SkeletonEstimator(method, cameras, model, s)
    if method == "surface":
        return SurfaceEstimator(cameras, model, s)
    raise RigInputError(f"unknown vision method {method!r}; choose one of {', '.join(METHODS)}")


def _unwrap_euler(euler_rad: FloatArray) -> FloatArray:
    return np.asarray(np.unwrap(euler_rad, axis=0), dtype=np.float64)


def euler_rates(t_s: FloatArray, euler_rad: FloatArray, method: str, *, window: int = 15, order: int = 3) -> FloatArray:
    """Euler rates (N, 3) rad/s from angles (N, 3) at times (N,) s.

    ``backward``: paper eq. 39, ``(φ(t) − φ(t−1)) / Δt`` (first sample: forward). ``central``: second-order
    central differences (``numpy.gradient``). ``savgol``: Savitzky–Golay derivative (local polynomial of
    ``order`` over ``window`` samples, uniform sampling assumed from the median step; ends by the same
    polynomial fit on the first/last window).
    """
    t = np.asarray(t_s, dtype=np.float64)
    e = _unwrap_euler(np.asarray(euler_rad, dtype=np.float64))
    n = len(t)
    if n < 2:
        return np.zeros((n, 3))
    if method == "backward":
        d = np.diff(e, axis=0) / np.diff(t)[:, None]
        return np.asarray(np.vstack([d[:1], d]), dtype=np.float64)
    if method == "central":
        return np.asarray(np.gradient(e, t, axis=0), dtype=np.float64)
    if method == "savgol":
        w = min(window, n if n % 2 == 1 else n - 1)
        if w <= order:
            return np.asarray(np.gradient(e, t, axis=0), dtype=np.float64)
        dt = float(np.median(np.diff(t)))
        half = w // 2
        out = np.empty_like(e)
        coeffs = savgol_coeffs(w, order, deriv=1, delta=dt, use="dot")
        for k in range(3):
            x = e[:, k]
            full = np.convolve(x, coeffs[::-1], mode="valid")
            out[half : n - half, k] = full
            # Ends: fit one polynomial to the first/last window and differentiate it.
            for sl, rng in ((slice(0, w), range(half)), (slice(n - w, n), range(n - half, n))):
                tt = t[sl] - t[sl][0]
                pc = np.polyfit(tt, x[sl], order)
                dp = np.polyder(pc)
                for i in rng:
                    out[i, k] = np.polyval(dp, t[i] - t[sl][0])
        return np.asarray(out, dtype=np.float64)
    raise RigInputError(f"unknown Euler-rate method {method!r}; choose one of backward, central, savgol")


def measurements_to_table(
    measurements: Sequence[VisionMeasurement], method: str, settings: VisionSettings, *, only_ok: bool = True
) -> AttitudeTable:
    """Attitude table (the attitude CSV columns of README.md's file formats, incl. sigma, quaternion and the
    rotation-vector covariance ``cov_rotvec_*_rad2``, body axes, when every row has one) of the
    measurements (only the ``ok`` ones by default), with Euler rates by ``settings.rate_method`` (``auto``:
    backward for paper/dlt, else savgol).

    ``extra`` columns: ``quality``, ``n_points``, ``rms_px`` and the backward-difference rates
    ``roll_rate_bwd_deg_s`` etc. (so both rate estimates are on file).
    """
    ms = [m for m in measurements if m.ok] if only_ok else list(measurements)
    if not ms:
        from collections import Counter

        reasons = Counter(f for m in measurements for f in m.flags).most_common(3)
        why = f" (withheld: {', '.join(f'{f} ×{n}' for f, n in reasons)})" if reasons else ""
        hint = ("; few_points: is the model in view and large enough in the images? (at the default cameras "
                "the surface method needs ≥ 480×384: 320×256 leaves its patches no room)"
                if any(f == "few_points" for f, _ in reasons) else "")
        raise RigInputError(
            f"vision method {method!r}: no usable measurement in {len(measurements)} frame(s){why}{hint}")
    t = np.array([m.t_s for m in ms])
    e = np.array([m.euler_rad for m in ms])
    rate_method = settings.rate_method
    if rate_method == "auto":
        rate_method = "backward" if method in _PAPER_RATE_METHODS else "savgol"
    rates = euler_rates(t, e, rate_method, window=settings.savgol_window, order=settings.savgol_order)
    bwd = euler_rates(t, e, "backward")
    cov = np.array([m.cov_rotvec_rad2 for m in ms], dtype=np.float64).reshape(-1, 3, 3)
    have_cov = bool(np.all(np.isfinite(cov)))
    sigma = np.array([m.sigma_rad for m in ms])
    # With the covariance on file an undefined Euler 1σ (gimbal band: NaN) stays undefined (an empty cell);
    # without it (withheld rows in the table) an unknown one is written as 1000 rad.
    sigma = np.where(np.isfinite(sigma) | (have_cov & np.isnan(sigma)), sigma, 1e3)
    extra = {
        "quality": np.array([m.quality for m in ms]),
        "n_points": np.array([float(m.n_points) for m in ms]),
        "rms_px": np.array([m.rms_px for m in ms]),
        "roll_rate_bwd_deg_s": np.degrees(bwd[:, 0]),
        "pitch_rate_bwd_deg_s": np.degrees(bwd[:, 1]),
        "yaw_rate_bwd_deg_s": np.degrees(bwd[:, 2]),
    }
    extra = {k: np.nan_to_num(v, nan=-1.0) for k, v in extra.items()}
    return AttitudeTable(
        t_s=t,
        euler_rad=np.asarray(wrap_angle_rad(e), dtype=np.float64),
        euler_rate_rad_s=rates,
        sigma_rad=sigma,
        q_eb=np.array([m.q_eb for m in ms]),
        cov_rotvec_rad2=cov if have_cov else None,
        extra=extra,
    )


def estimate_run(
    cameras: Sequence[Camera],
    model: ModelLike,
    frames: Iterable[tuple[float, Sequence[NDArray[np.uint8] | None]]],
    method: str = DEFAULT_METHOD,
    settings: VisionSettings | None = None,
    progress: Callable[[VisionMeasurement], None] | None = None,
    *,
    estimator: AttitudeEstimator | None = None,
) -> AttitudeTable:
    """Run ``method`` over frame pairs ``(t_s, images)`` (time order; ``None`` images = missing frame) and
    return the attitude table of the usable measurements (see :func:`measurements_to_table`).

    ``progress`` is called with every measurement (also the withheld ones). ``estimator``: an estimator already
    built (e.g. anchored to a stored reference, :func:`vision.reference.referenced_estimator`) instead of a new
    one from ``method`` and ``settings``.
    """
    s = settings if settings is not None else VisionSettings()
    est = estimator if estimator is not None else make_estimator(method, cameras, model, s)
    ms: list[VisionMeasurement] = []
    for t_s, images in frames:
        m = est.process(float(t_s), images)
        ms.append(m)
        if progress is not None:
            progress(m)
    return measurements_to_table(ms, method, s)
