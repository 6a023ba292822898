"""Records of the fusion filter: its outputs (fused estimate, flags, vision outcome), the vision measurements
inside the history window, and the forward-pass epochs kept for offline outputs and the RTS smoother.

Plain data; the filter (:mod:`fusion.ekf`) fills them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fusion.filter_math import Quat

__all__ = [
    "FLAG_BITS",
    "Epoch",
    "ForwardRecord",
    "FusedEstimate",
    "FusionFlags",
    "UpdateResult",
    "VisionMeasurement",
    "fused_estimate_from_fields",
]

FloatArray = NDArray[np.float64]

FLAG_BITS: dict[str, int] = {
    "initialised": 1,
    "vision_ok": 2,
    "coasting": 4,
    "gravity_used": 8,
    "vision_rejected": 16,
    "reinitialised": 32,
    "imu_gap": 64,
    "yaw_unobserved": 128,
}
"""Bit of each flag in the integer ``flags`` column of fused CSV files."""

@dataclass(frozen=True)
class FusionFlags:
    """Per-output flags (see :data:`FLAG_BITS` for the integer form)."""

    initialised: bool = False
    """Attitude initialised (from vision or accelerometer tilt); outputs before this are not valid."""
    vision_ok: bool = False
    """A vision update was accepted within ``vision_timeout_s``."""
    coasting: bool = False
    """Initialised but without accepted vision for ``vision_timeout_s``: IMU only, covariance growing."""
    gravity_used: bool = False
    """A gravity (accelerometer tilt) update was accepted recently."""
    vision_rejected: bool = False
    """The latest vision measurement(s) failed the NIS gate."""
    reinitialised: bool = False
    """The attitude was re-initialised from vision in this sample interval."""
    imu_gap: bool = False
    """The IMU interval ending at this sample was longer than ``max_imu_gap_s``."""
    yaw_unobserved: bool = False
    """Initialised from accelerometer tilt and no vision since: yaw is the assumed ``initial_yaw_rad``."""

    def to_bits(self) -> int:
        """Integer bit mask (:data:`FLAG_BITS`)."""
        return sum(bit for name, bit in FLAG_BITS.items() if getattr(self, name))

    @classmethod
    def from_bits(cls, bits: int) -> FusionFlags:
        """Flags from an integer bit mask (instances are immutable, so one per mask is shared)."""
        key = int(bits)
        flags = _FLAGS_BY_BITS.get(key) if cls is FusionFlags else None
        if flags is None:
            flags = cls(**{name: bool(key & bit) for name, bit in FLAG_BITS.items()})
            if cls is FusionFlags and 0 <= key < 1 << len(FLAG_BITS):
                _FLAGS_BY_BITS[key] = flags
        return flags


_FLAGS_BY_BITS: dict[int, FusionFlags] = {}


@dataclass(frozen=True)
class FusedEstimate:
    """One fused output, at an IMU sample time. Angles in radians, rates in rad/s."""

    t_s: float
    """Sample time, s (sensor time)."""
    q_eb: FloatArray
    """(4,) attitude quaternion [w, x, y, z], body → earth."""
    euler_rad: FloatArray
    """(3,) roll, pitch, yaw."""
    euler_rate_rad_s: FloatArray
    """(3,) Euler rates from the corrected gyro through the kinematic relation (NaN at gimbal lock)."""
    body_rate_rad_s: FloatArray
    """(3,) bias-, scale- and misalignment-corrected body rates p, q, r."""
    sigma_rad: FloatArray
    """(3,) 1σ of roll, pitch, yaw (filter covariance mapped to Euler angles; NaN within the gimbal-lock threshold
    of ±90° pitch, see ``cov_rotvec_rad2``)."""
    gyro_bias_rad_s: FloatArray
    """(3,) estimated gyro offset at this sample, body axes: ``b + G f + K dT`` (g-sensitivity and
    temperature terms included)."""
    nis: float
    """NIS of the latest vision measurement (NaN before any)."""
    flags: FusionFlags
    """State flags."""
    gyro_correction: FloatArray = field(default_factory=lambda: np.eye(3))
    """(3, 3) estimated gyro correction matrix C (ω = C (ω_meas − b))."""
    cov_rotvec_rad2: FloatArray = field(default_factory=lambda: np.full((3, 3), np.nan))
    """(3, 3) attitude-error covariance, rad², of the rotation vector δθ in body axes (``q_true = q ⊗ exp(δθ)``):
    defined at every attitude, also in the gimbal band where ``sigma_rad`` is NaN."""
    time_offset_s: float = math.nan
    """Camera-to-IMU time offset estimate t̂_d, s (``t_imu = t_cam + t_d``; NaN unless estimated)."""
    time_offset_sigma_s: float = math.nan
    """Its 1σ, s."""


def fused_estimate_from_fields(values: dict[str, object]) -> FusedEstimate:
    """A :class:`FusedEstimate` from ``values``, every field by name, without the frozen dataclass's ``__init__``
    (one ``object.__setattr__`` per field: the live API builds a record per IMU sample and that was ~5 % of it).
    The caller passes every field (tests check the names)."""
    est = object.__new__(FusedEstimate)
    est.__dict__.update(values)
    return est


@dataclass(frozen=True)
class UpdateResult:
    """What happened to one vision measurement."""

    t_s: float
    """Its capture time, s."""
    status: str
    """``accepted``, ``rejected`` (NIS gate), ``initialised``, ``reinitialised``, ``pending`` (stamped after the
    latest IMU sample; applied when the IMU gets there), ``duplicate``, ``too_old``, ``future``."""
    nis: float = math.nan
    """Its NIS (NaN unless gated)."""


class VisionMeasurement:
    """A vision measurement inside the history window: filter time ``t`` (s, IMU clock: the capture time
    ``t_cam`` plus the time-offset estimate when it was taken in), attitude ``q`` (body → earth), body-axis
    attitude-error covariance ``R`` (3, 3, rad²), and its latest outcome (a rewind may change it)."""

    __slots__ = ("R", "counted", "nis", "q", "status", "t", "t_cam")

    def __init__(self, t: float, q: Quat, R: FloatArray, t_cam: float | None = None) -> None:
        self.t = t
        self.t_cam = t if t_cam is None else t_cam
        self.q = q
        self.R = R
        self.counted = False
        self.status = "pending"
        self.nis = math.nan


class Epoch:
    """One epoch of the forward pass (a propagation end: an IMU sample or a measurement time stamp).

    Kept by :class:`ForwardRecord` for offline outputs and the RTS smoother.
    """

    __slots__ = (
        "C", "G", "K", "P", "P_pred", "Phi", "accel", "b", "bits", "brk", "dT", "dx", "gyro", "m", "nis", "q",
        "sample", "t", "td", "vx",
    )

    def __init__(self, t: float) -> None:
        self.t = t
        self.sample = False
        """True at IMU sample times (these are the outputs)."""
        self.brk = False
        """True where the state was (re-)initialised: smoothing does not cross it."""
        self.q: Quat = (math.nan, math.nan, math.nan, math.nan)
        self.b: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        self.C: tuple[float, ...] = ()
        self.G: tuple[float, ...] = ()
        self.K: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """Gyro bias temperature coefficients, (rad/s)/°C (zeros unless estimated)."""
        self.m: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """Gauss–Markov part of the gyro bias, rad/s (zeros unless estimated)."""
        self.dT = 0.0
        """Temperature minus the filter's reference temperature, °C (the bias term is K·dT)."""
        self.P: FloatArray | None = None
        """Posterior covariance (after any update and reset at this epoch)."""
        self.P_pred: FloatArray | None = None
        """Predicted covariance (before updates), when smoothing."""
        self.Phi: FloatArray | None = None
        """Error transition from the previous epoch, when smoothing."""
        self.dx: FloatArray | None = None
        """Sum of the error corrections injected at this epoch (None if none)."""
        self.gyro: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        """Raw gyro sample (sample epochs)."""
        self.accel: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        """Raw accelerometer sample (sample epochs)."""
        self.nis = math.nan
        self.bits = 0
        self.vx: tuple[float, ...] = (0.0,) * 6
        """Attitude variance (rad², body x, y, z) that vision's correlated error adds to the forward estimate's,
        then to the smoothed one's (:mod:`fusion.vision_noise`)."""
        self.td = 0.0
        """Camera-to-IMU time offset estimate, s."""


class ForwardRecord:
    """Epochs of a forward pass, in time order (a rewind truncates and re-records)."""

    def __init__(
        self, *, smoother: bool, n_calibration: int = 9, n_g_sensitivity: int = 0, n_temp: int = 0, n_gm: int = 0
    ) -> None:
        self.smoother = smoother
        self.n_calibration = n_calibration
        """Calibration error states of the filter (9, 3 or 0)."""
        self.n_g_sensitivity = n_g_sensitivity
        """g-sensitivity error states (9 or 0)."""
        self.n_temp = n_temp
        """Temperature-coefficient error states (3 or 0)."""
        self.n_gm = n_gm
        """Gauss–Markov bias error states (3 or 0)."""
        self.epochs: list[Epoch] = []
        self.t_ref_s = 0.0
        """Time the epochs' ``t`` are relative to (s; offline runs subtract the first IMU sample's time)."""

    def truncate_after(self, t_s: float) -> None:
        """Drop epochs later than ``t_s`` (the filter rewound to ``t_s``)."""
        e = self.epochs
        while e and e[-1].t > t_s:
            e.pop()

