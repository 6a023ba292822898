"""Settings, the per-frame measurement record and the estimator protocol shared by all vision methods."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import quaternion_from_euler
from fusion.errors import RigInputError
from vision.camera import Camera
from vision.features import FeatureSettings

__all__ = [
    "RATE_METHODS",
    "AttitudeEstimator",
    "ModelLike",
    "VisionMeasurement",
    "VisionSettings",
    "body_rotvec_covariance",
    "check_frame_images",
    "rotvec_sigma_rad",
]

FloatArray = NDArray[np.float64]

RATE_METHODS = ("auto", "backward", "central", "savgol")
"""Euler-rate estimators for :func:`vision.pipeline.estimate_run`: ``backward`` = paper eq. 39; ``central``
difference; ``savgol`` = Savitzky–Golay derivative; ``auto`` = backward for "paper"/"dlt", savgol otherwise."""


class ModelLike(Protocol):
    """What the estimators need of :class:`vision.aircraft.AircraftModel`."""

    @property
    def vertices_b_m(self) -> FloatArray: ...  # (V, 3) body FRD metres about the centre of rotation
    @property
    def faces(self) -> NDArray[np.int32]: ...  # (F, 3) vertex indices
    @property
    def skeleton_b_m(self) -> Mapping[str, FloatArray]: ...  # name → (3,) body FRD metres


@dataclass(frozen=True)
class VisionSettings:
    """Settings of every vision estimator (defaults in one place).

    Attributes:
        reference_euler_deg: attitude [roll, pitch, yaw] (deg) of the model in the *first* frame processed.
            The paper estimates attitude relative to its initial frame P_i; we report absolute attitude
            ``R_eb(t) = R_rel(t) R_eb(ref)``. Default 0, 0, 0: the model at the rig's zero in the first frame.
        reference_position_m: centre of rotation (earth NED, m) in the first frame.
        features: Harris/KLT parameters.
        pixel_sigma_px: assumed 1σ corner noise (pixels) propagated to the 1σ of the skeleton methods.
        huber_px: Huber threshold of the robust pose fits (pixels).
        fit_position: fit the centre of rotation too (needed for heave); False holds the reference position.
        surface_points_per_view: target number of tracked surface points per camera ("surface").
        surface_klt: always move "surface" points by KLT before the patch alignment; False starts the alignment
            at the predicted position and uses KLT only when too few points align (faster, as accurate).
        surface_rewarp: warp the "surface" patches again at the fitted pose, re-align and refit when the fit is
            more than 0.05° from the prediction (the warp's shape at the prediction biases the alignment; such
            frames cost ~1.5× the tracking CPU time). False: one alignment, warped at the prediction.
        surface_refine_points: learn each "surface" point's constant offset over the run (the mean of its
            residuals at the fitted poses, in reference-patch pixels) and take it off its later observations: the
            reference frame's sensor noise frozen into a patch, or any other fixed error of a point, then averages
            away instead of acting as an error of its body point. False: every point as detected.
        template_half_px: half-size of the reference-appearance patches ("surface").
        template_iterations: Gauss–Newton iterations of the patch alignment.
        min_ncc: patches correlating less with their reference appearance are not used.
        max_patch_shift_px: largest accepted correction of the patch alignment over the KLT track.
        facing_min_cos: points whose surface normal is within acos() of edge-on (or facing away) are dropped.
        occlusion_check_every: frames between mesh ray-cast occlusion checks (0 = never).
        redetect_fraction: re-detect features in a view when fewer than this fraction of the target survive.
        min_points: fewer accepted observations than this → measurement withheld (ok False).
        max_rms_px: reprojection RMS above this → ok False.
        max_sigma_deg: any 1σ about a body axis (the rotation-vector covariance) above this → ok False.
        workers: threads for the per-camera work of "surface" (1 = all in the caller's thread).
        rate_method: one of :data:`RATE_METHODS`.
        savgol_window: Savitzky–Golay window (samples, odd); savgol_order: its polynomial order.
    """

    reference_euler_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    reference_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    features: FeatureSettings = field(default_factory=FeatureSettings)
    pixel_sigma_px: float = 1.0
    huber_px: float = 1.0
    fit_position: bool = True
    surface_points_per_view: int = 160
    surface_klt: bool = False
    surface_rewarp: bool = True
    surface_refine_points: bool = True
    template_half_px: int = 7
    template_iterations: int = 4
    min_ncc: float = 0.9
    max_patch_shift_px: float = 2.0
    facing_min_cos: float = 0.3
    occlusion_check_every: int = 20
    redetect_fraction: float = 0.6
    min_points: int = 8
    max_rms_px: float = 2.0
    max_sigma_deg: float = 1.0
    workers: int = 2
    rate_method: str = "auto"
    savgol_window: int = 15
    savgol_order: int = 3

    def __post_init__(self) -> None:
        for label in ("reference_euler_deg", "reference_position_m"):
            v = getattr(self, label)
            try:
                t = tuple(float(x) for x in v)
            except (TypeError, ValueError) as exc:
                raise RigInputError(f"VisionSettings.{label}: expected 3 numbers, got {v!r}") from exc
            if len(t) != 3 or not all(np.isfinite(t)):
                raise RigInputError(f"VisionSettings.{label}: expected 3 finite numbers, got {v!r}")
            object.__setattr__(self, label, t)
        positive = ("pixel_sigma_px", "huber_px", "max_patch_shift_px", "max_rms_px", "max_sigma_deg")
        for label in positive:
            if not float(getattr(self, label)) > 0:
                raise RigInputError(f"VisionSettings.{label}: expected > 0, got {getattr(self, label)!r}")
        if self.surface_points_per_view < 6:
            raise RigInputError(f"VisionSettings.surface_points_per_view: expected >= 6, got "
                                f"{self.surface_points_per_view!r}")
        if not 2 <= self.template_half_px <= 20:
            raise RigInputError(f"VisionSettings.template_half_px: expected 2..20, got {self.template_half_px!r}")
        if not 1 <= self.template_iterations <= 50:
            raise RigInputError(f"VisionSettings.template_iterations: expected 1..50, got "
                                f"{self.template_iterations!r}")
        if not -1.0 <= self.min_ncc < 1.0:
            raise RigInputError(f"VisionSettings.min_ncc: expected in [-1, 1), got {self.min_ncc!r}")
        if not 0.0 <= self.facing_min_cos < 1.0:
            raise RigInputError(f"VisionSettings.facing_min_cos: expected in [0, 1), got {self.facing_min_cos!r}")
        if self.occlusion_check_every < 0:
            raise RigInputError(f"VisionSettings.occlusion_check_every: expected >= 0, got "
                                f"{self.occlusion_check_every!r}")
        if not 0.0 <= self.redetect_fraction <= 1.0:
            raise RigInputError(f"VisionSettings.redetect_fraction: expected in [0, 1], got "
                                f"{self.redetect_fraction!r}")
        if self.min_points < 3:
            raise RigInputError(f"VisionSettings.min_points: expected >= 3, got {self.min_points!r}")
        if not 1 <= self.workers <= 16:
            raise RigInputError(f"VisionSettings.workers: expected 1..16, got {self.workers!r}")
        if self.rate_method not in RATE_METHODS:
            raise RigInputError(f"VisionSettings.rate_method: expected one of {', '.join(RATE_METHODS)}, got "
                                f"{self.rate_method!r}")
        if self.savgol_window < 3 or self.savgol_window % 2 == 0 or not 1 <= self.savgol_order < self.savgol_window:
            raise RigInputError(f"VisionSettings.savgol_window/order: expected an odd window >= 3 and "
                                f"1 <= order < window, got {self.savgol_window!r}/{self.savgol_order!r}")

    @property
    def reference_q_eb(self) -> FloatArray:
        """(4,) reference attitude quaternion."""
        return quaternion_from_euler(np.radians(np.asarray(self.reference_euler_deg, dtype=np.float64)))

    @property
    def reference_position_e_m(self) -> FloatArray:
        """(3,) reference centre of rotation, earth NED metres."""
        return np.asarray(self.reference_position_m, dtype=np.float64)


@dataclass(frozen=True)
class VisionMeasurement:
    """One frame pair's attitude.

    Attributes:
        t_s: capture time (s).
        q_eb: (4,) attitude body → earth [w, x, y, z].
        euler_rad: (3,) roll, pitch, yaw (rad).
        sigma_rad: (3,) 1σ of roll, pitch, yaw (rad); NaN where undefined (pitch within the gimbal-lock threshold
            of ±90°), inf when withheld.
        ok: False = withheld (missing frame, too few points, poor fit): must not be fused.
        quality: 0..1 (fraction of the expected observations that were used, scaled down by fit RMS).
        n_points: observations used in the fit (sum over cameras).
        flags: reasons, e.g. ``("missing_frame",)``, ``("few_points",)``, ``("high_residual",)``.
        euler_rate_rad_s: (3,) streaming Euler rates (backward difference, paper eq. 39), NaN on the first.
        position_e_m: (3,) estimated centre of rotation (earth NED m), NaN if the method has none.
        rms_px: reprojection RMS (pixels), NaN if the method has none.
        cov_rotvec_rad2: (3, 3) covariance (rad²) of the attitude error as a rotation vector in body axes FRD,
            ``q_true = q_eb ⊗ exp(δθ)`` — defined at every attitude (the Euler 1σ is not near ±90° pitch); NaN
            when withheld.
    """

    t_s: float
    q_eb: FloatArray
    euler_rad: FloatArray
    sigma_rad: FloatArray
    ok: bool
    quality: float
    n_points: int
    flags: tuple[str, ...] = ()
    euler_rate_rad_s: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    position_e_m: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    rms_px: float = float("nan")
    cov_rotvec_rad2: FloatArray = field(default_factory=lambda: np.full((3, 3), np.nan))


def body_rotvec_covariance(R_eb: FloatArray, cov_rot_e: FloatArray) -> FloatArray:
    """Body-axes covariance (3, 3) of an attitude error given as a left earth-axes perturbation
    ``R_eb ← exp([δ_e]×) R_eb`` with covariance ``cov_rot_e`` (3, 3, rad²): ``δ_b = R_ebᵀ δ_e`` (the right,
    body-axes perturbation ``R_eb exp([δ_b]×)`` of the fusion filter), so ``Σ_b = R_ebᵀ Σ_e R_eb``."""
    R = np.asarray(R_eb, dtype=np.float64)
    C = R.T @ np.asarray(cov_rot_e, dtype=np.float64) @ R
    return np.asarray(0.5 * (C + C.T), dtype=np.float64)


def rotvec_sigma_rad(cov_rotvec_rad2: FloatArray) -> FloatArray:
    """(3,) 1σ (rad) about each body axis of a rotation-vector covariance (3, 3): what ``max_sigma_deg`` gates
    (defined at every attitude, unlike the Euler 1σ)."""
    return np.asarray(np.sqrt(np.maximum(np.diag(cov_rotvec_rad2), 0.0)), dtype=np.float64)


class AttitudeEstimator(Protocol):
    """Streaming estimator: feed frame pairs in time order."""

    @property
    def method(self) -> str: ...

    def process(self, t_s: float, images: Sequence[NDArray[np.uint8] | None]) -> VisionMeasurement:
        """Attitude of one frame pair; ``images`` in camera order, ``None`` for a missing frame."""
        ...


def check_frame_images(cameras: Sequence[Camera], images: Sequence[NDArray[np.uint8] | None]) -> None:
    """One image per camera, each of the camera's size (``width`` × ``height`` of the rig file): an image of
    another size would be measured against the wrong intrinsics and give garbage, not an error."""
    if len(images) != len(cameras):
        raise RigInputError(f"vision: expected {len(cameras)} images per frame, got {len(images)}")
    for cam, im in zip(cameras, images, strict=True):
        if im is None:
            continue
        w, h = int(cam.width), int(cam.height)
        if np.ndim(im) != 2 or np.shape(im) != (h, w):
            shape = np.shape(im)
            got = f"{shape[1]}×{shape[0]}" if len(shape) >= 2 else str(shape)
            raise RigInputError(f"vision: camera {cam.name!r} image is {got}"
                                f"{' (not grayscale)' if np.ndim(im) != 2 else ''}, but the rig file's camera is "
                                f"{w}×{h} (its [cameras] width/height and K must be those of the images)")
