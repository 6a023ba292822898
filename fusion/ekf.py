"""Multiplicative (error-state) extended Kalman filter: gyro-propagated attitude, vision and gravity updates.

State
    Nominal: attitude ``q_eb`` (unit quaternion, body → earth), gyro bias ``b`` (rad/s, body) and the gyro
    correction matrix ``C`` (3×3, ``ω = C (ω_meas − b)``; ``C ≈ (I + S + M)⁻¹`` undoes scale-factor errors
    S (diagonal) and misalignment M (off-diagonal)); optionally the g-sensitivity matrix ``G`` (rad/s per
    m/s²) and the bias temperature coefficients ``K`` (rad/s/°C): ``ω = C (ω_meas − b − G f − K dT)``,
    ``dT`` the sample temperature (``temp_c``) minus the first one seen (held where a sample has none).
    Error state (filterpy ``KalmanFilter.x``, always zero between updates): ``δθ`` (3, rad, body axes of
    the estimate, ``q_true = q ⊗ exp(δθ)``), ``δb`` (3) and ``δc`` (9 for ``calibration="full"``, row-major
    ``δC``; 3 for ``"scale"`` — the diagonal; 0 for ``"none"``), then ``δG`` (9, row-major) and ``δK`` (3) when
    enabled.

Propagation (every gyro sample, its own dt, trapezoidal rate between samples; sub-sample to a measurement's
time stamp with a linearly interpolated rate)::

    u = (g_a + g_b)/2 − b ;  ω = C u ;  q ← q ⊗ exp(ω dt)
    δθ⁺ = R(ω dt)ᵀ δθ − C dt δb + U(u) dt δc − C F(f) dt δG − C dT dt δK + noise   (closed-form Φ)
    P⁺  = Φ P Φᵀ + diag(σ_g², σ_bw², σ_c²) dt

The nominal attitude follows every sample; the covariance is propagated in blocks of IMU intervals (up to
``covariance_interval_s`` and always up to each measurement, one step with the block's mean u, f and its
rotation — what a 100 Hz IMU would give; exact per interval when recording for the smoother or across an
IMU gap). Φ only differs from I in its attitude rows, so Φ P Φᵀ is one 3×n product.

Updates (Joseph form — filterpy's ``KalmanFilter.update`` evaluated for ``H = [H3 0]``, see
:func:`_joseph_update_att`; NIS ``zᵀ S⁻¹ z``; chi-square gate):

- vision: ``z = log(q⁻¹ ⊗ q_vision) ≈ δθ + v``, ``H = [I 0]``, ``R`` from the measurement's Euler sigma
  mapped to body axes (or ``settings.vision_sigma_rad``);
- gravity: ``z = f − f̂``, ``f̂ = R(q)ᵀ(−g_e)``, ``H = [[f̂]× 0]``, with the accelerometer compensated for the
  lever arm (``f − ω̇ × r − ω × (ω × r)``) and used only when ``| |f| − g |`` and ``|ω|`` are small.

After each update the error is injected (``q ← q ⊗ exp(δθ)``, ``b ← b + δb``, ``C ← C + δC``) and reset
to zero with the reset Jacobian ``G = blockdiag(I − [δθ/2]×, I)``: ``P ← G P Gᵀ``. filterpy has no hook
for this multiplicative reset, so it is done explicitly here after every ``update`` call.

Initialisation and recovery: from the first vision attitude (confirmed: 3 rejections before 5 accepted
updates restart from the latest one) or, without vision, from accelerometer tilt; vision rejected for
``reinit_after_s`` re-initialises from vision with the bias/calibration covariance re-opened.

Delays: every IMU sample leaves a record (state, covariance, raw sample) in a ring of ``history_s``; a
measurement stamped in the past rewinds to the record before its stamp and re-propagates the stored IMU
samples, re-applying every measurement of that window in time order (so late, out-of-order and
duplicated measurements give the same result as in-order ones). Measurements stamped after the latest
IMU sample wait until the IMU reaches them; older than the history → rejected and counted.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import ArrayLike, NDArray

from fusion.conventions import (
    GRAVITY_M_S2,
    body_rates_from_euler_rates,
    euler_from_quaternion,
    euler_rates_from_body_rates,
    quaternion_from_euler,
)
from fusion.errors import RigInputError
from fusion.filter_math import (
    Quat,
    euler_from_quat,
    euler_rate_rows,
    quat_exp,
    quat_log,
    quat_mul,
    quat_normalize,
    rot_matrix_rows,
)
from fusion.filter_settings import CALIBRATION_MODES, FilterSettings

__all__ = [
    "CALIBRATION_MODES",
    "FLAG_BITS",
    "AttitudeFilter",
    "Epoch",
    "FilterSettings",
    "ForwardRecord",
    "FusedEstimate",
    "FusionFlags",
    "UpdateResult",
    "euler_rate_matrix",
    "euler_sigma_rad",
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

_INIT, _VIS_OK, _COAST, _GRAV, _VIS_REJ, _REINIT, _GAP, _YAW_UNOBS = (
    FLAG_BITS[k]
    for k in (
        "initialised",
        "vision_ok",
        "coasting",
        "gravity_used",
        "vision_rejected",
        "reinitialised",
        "imu_gap",
        "yaw_unobserved",
    )
)

_DUPLICATE_TOL_S = 1e-9
_EMPTY_BLOCK: tuple[float, float, float, float, float, float, float, Quat] = (
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    0.0,
    (1.0, 0.0, 0.0, 0.0),
)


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
        """Flags from an integer bit mask."""
        return cls(**{name: bool(int(bits) & bit) for name, bit in FLAG_BITS.items()})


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
    """(3,) 1σ of roll, pitch, yaw (filter covariance mapped to Euler angles)."""
    gyro_bias_rad_s: FloatArray
    """(3,) estimated gyro offset at this sample, body axes: ``b + G f + K dT`` (g-sensitivity and
    temperature terms included)."""
    nis: float
    """NIS of the latest vision measurement (NaN before any)."""
    flags: FusionFlags
    """State flags."""
    gyro_correction: FloatArray = field(default_factory=lambda: np.eye(3))
    """(3, 3) estimated gyro correction matrix C (ω = C (ω_meas − b))."""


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


class _Meas:
    """A vision measurement inside the history window."""

    __slots__ = ("R", "counted", "nis", "q", "status", "t")

    def __init__(self, t: float, q: Quat, R: FloatArray) -> None:
        self.t = t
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
        "sample", "t",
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

    def truncate_after(self, t_s: float) -> None:
        """Drop epochs later than ``t_s`` (the filter rewound to ``t_s``)."""
        e = self.epochs
        while e and e[-1].t > t_s:
            e.pop()


def euler_sigma_rad(euler_rad: ArrayLike, P_att: ArrayLike) -> FloatArray:
    """1σ of roll, pitch, yaw (..., 3) from the body-axis attitude-error covariance ``P_att`` (..., 3, 3).

    ``δe = W(e) δθ`` with ``W`` the Euler-rate matrix (:func:`fusion.conventions.euler_rates_from_body_rates`
    applied to the unit vectors); NaN at gimbal lock.
    """
    e = np.asarray(euler_rad, dtype=np.float64)
    P = np.asarray(P_att, dtype=np.float64)
    W = euler_rate_matrix(e)
    var = np.einsum("...ij,...jk,...ik->...i", W, P, W)
    return np.asarray(np.sqrt(np.maximum(var, 0.0)), dtype=np.float64)


def euler_rate_matrix(e: FloatArray) -> FloatArray:
    """``W`` (..., 3, 3) with ``ė = W ω``; NaN rows at gimbal lock."""
    flat = e.reshape(-1, 3)
    out = np.full((flat.shape[0], 3, 3), np.nan)
    ok = np.abs(np.cos(flat[:, 1])) >= 1e-6
    if np.any(ok):
        ee = flat[ok]
        for j in range(3):
            unit = np.zeros_like(ee)
            unit[:, j] = 1.0
            out[ok, :, j] = euler_rates_from_body_rates(ee, unit)
    return out.reshape((*e.shape[:-1], 3, 3))


def _body_from_euler_matrix(e: FloatArray) -> FloatArray:
    """``W⁻¹`` (3, 3) with ``ω = W⁻¹ ė`` at Euler angles ``e`` (3,) (defined everywhere)."""
    out = np.empty((3, 3))
    for j in range(3):
        unit = np.zeros(3)
        unit[j] = 1.0
        out[:, j] = body_rates_from_euler_rates(e, unit)
    return out


def _inv3(S: FloatArray) -> FloatArray:
    """Inverse of a 3×3 matrix by cofactors (NaN for a singular one, which then fails every gate)."""
    a, b, c, d, e, f, g, h, i = S.ravel().tolist()
    A, B, Cc = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * Cc
    if det == 0.0 or not math.isfinite(det):
        return np.full((3, 3), math.nan)
    k = 1.0 / det
    return np.array(
        [
            [A * k, (c * h - b * i) * k, (b * f - c * e) * k],
            [B * k, (a * i - c * g) * k, (c * d - a * f) * k],
            [Cc * k, (b * g - a * h) * k, (a * e - b * d) * k],
        ]
    )


def _joseph_update_att(
    P: FloatArray, z: FloatArray, R: FloatArray, H3: FloatArray | None
) -> tuple[FloatArray, FloatArray | None, float]:
    """Kalman update of a zero error state with covariance ``P`` (n, n) by ``z`` (3,) = ``H x + v``,
    ``H = [H3 0]`` (3, n) — only the attitude-error columns; ``H3`` (3, 3), None for the identity — and
    ``v ~ N(0, R)``. Returns ``(δx (n,), P⁺ (n, n), NIS)``; ``P⁺`` None when ``S`` is singular.

    The Joseph form of filterpy's ``KalmanFilter.update``, ``P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ`` (kept
    positive semi-definite for any gain), evaluated without n×n×n products: with ``HP = H P`` (3, n),
    ``S = HP[:, :3] H3ᵀ + R``, ``K = HPᵀ S⁻¹``, ``A = P − K HP`` (= (I − K H) P) and
    ``A (I − K H)ᵀ = A − (A[:, :3] H3ᵀ) Kᵀ``; NIS = ``zᵀ S⁻¹ z``.
    """
    P3 = P[:3]
    if H3 is None:
        HP = P3
        S = P3[:, :3] + R
    else:
        HP = H3 @ P3
        S = HP[:, :3] @ H3.T + R
    SI = _inv3(S)
    y = SI @ z
    nis = float(z @ y)
    if not math.isfinite(nis):
        return np.zeros(P.shape[0]), None, math.nan
    K = HP.T @ SI
    A = P - K @ HP
    AH = A[:, :3] if H3 is None else A[:, :3] @ H3.T
    P_post = A + (K @ R - AH) @ K.T  # = A − A Hᵀ Kᵀ + K R Kᵀ in one product
    return HP.T @ y, P_post, nis


def _as3(v: Any, what: str) -> tuple[float, float, float]:
    """Three finite floats from a (3,) array or sequence (fast path for the per-sample inner loop)."""
    try:
        a, b, c = v
        x, y, z = float(a), float(b), float(c)
    except (TypeError, ValueError):
        raise RigInputError(f"{what} must be 3 finite numbers, got {v!r}") from None
    if not math.isfinite(x + y + z):
        raise RigInputError(f"{what} must be 3 finite numbers, got {v!r}")
    return (x, y, z)


class AttitudeFilter:
    """The fusion filter; feed it IMU samples and vision attitudes (any order, late is fine).

    ``add_imu`` returns the fused estimate at each IMU sample (``None`` until initialised); ``add_vision``
    takes a capture-time-stamped attitude. Counters and state: :meth:`snapshot`.
    """

    def __init__(self, settings: FilterSettings | None = None) -> None:
        self.settings = settings if settings is not None else FilterSettings()
        s = self.settings
        self._n = s.n_states
        self._nc = s.n_calibration_states
        self._ng = s.n_g_sensitivity_states
        self._nk = s.n_temp_states
        self._nm = s.n_gm_states
        self._om = 6 + self._nc + self._ng + self._nk  # first Gauss–Markov bias state
        self._gm_tau_s = s.gyro_bias_gm_time_s
        self._eye = np.eye(self._n)
        q_diag = [s.gyro_noise_density_rad_s_rthz**2] * 3 + [s.gyro_bias_rw_rad_s2_rthz**2] * 3
        q_diag += [s.calibration_rw_rthz**2] * self._nc
        q_diag += [(0.1 * s.calibration_rw_rthz * s.g_sensitivity_sigma_rad_s_per_m_s2) ** 2] * self._ng
        q_diag += [(0.1 * s.calibration_rw_rthz * s.gyro_temp_coeff_sigma_rad_s_per_c) ** 2] * self._nk
        # Gauss–Markov: ṁ = −m/τ + w, E[w²] = 2σ²/τ (stationary variance σ²; added as (1 − φ²)σ² per step).
        q_diag += [0.0] * self._nm
        self._q_diag_rate = np.array(q_diag)
        """Process noise density per error state when the temperature is modelled for the interval."""
        self._q_diag_rate_hold = self._q_diag_rate.copy()
        """... and where it is not (no temperature states, or a sample without temp_c): the bias random walk
        includes the temperature drift's random-walk equivalent."""
        self._q_diag_rate_hold[3:6] += s.gyro_temp_drift_rw_rad_s2_rthz**2
        if not self._nk:
            self._q_diag_rate = self._q_diag_rate_hold
        self._eye3 = np.eye(3)
        self._cov_interval_s = s.covariance_interval_s
        self._T = np.zeros((3, self._n))  # scratch: the attitude rows of the error transition
        self._x0 = np.zeros((self._n, 1))  # the (always zero) error state handed to filterpy
        self._gate_vision = s.vision_gate_nis
        self._gate_gravity = s.gravity_gate_nis
        self._R_grav = np.eye(3) * s.gravity_sigma_m_s2**2
        self._R_vision_default = np.eye(3) * (s.vision_sigma_rad * s.vision_sigma_scale) ** 2
        self._arm = s.lever_arm_b_m
        self._use_arm = any(v != 0.0 for v in self._arm)
        self._imu_delay_s = s.imu_delay_s
        self._horizon_s = s.delay_horizon_s
        # Settings read at every IMU sample, as plain attributes (a frozen dataclass's are slower to reach).
        self._history_s = s.history_s
        self._max_gap_s = s.max_imu_gap_s
        self._grav_on = s.gravity_enabled
        self._grav_ivl_s = s.gravity_interval_s
        self._grav_with_vision = s.gravity_with_vision
        self._vision_timeout_s = s.vision_timeout_s
        # filterpy's KalmanFilter holds x and P; its update is replaced by the equivalent structured Joseph
        # update (_joseph_update_att: every measurement here sees only the attitude error, so no n×n×n
        # products are needed — at 30 states filterpy's update was the largest cost per vision update).
        self._kf = KalmanFilter(dim_x=self._n, dim_z=3)
        self._recorder: ForwardRecord | None = None
        self.nis_log: dict[float, float] | None = None
        """Set to a dict to collect {capture time: NIS} of every gated vision measurement (evaluation)."""
        self.reset()

    # --- public API -----------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget everything (state, history, pending measurements, counters)."""
        s = self.settings
        self._initialised = False
        self._t: float | None = None
        self._t_first: float | None = None
        self._g: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._a: tuple[float, float, float] = (0.0, 0.0, -GRAVITY_M_S2)
        self._q: Quat = (1.0, 0.0, 0.0, 0.0)
        self._b: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._C: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
        self._G: tuple[float, ...] = (0.0,) * 9
        self._K: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._m: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._temp_ref_c: float | None = None  # T_ref: the first sample temperature seen (temperature states)
        self._dT = 0.0  # sample temperature − T_ref, °C (held over samples without a temperature)
        self._temp_hold = True  # the current interval has no temperature: bias noise includes the drift
        self._temp_in: float | None = None  # temperature of the latest processed sample as given (history)
        self._kf.x = np.zeros((self._n, 1))
        self._kf.P = self._prior_cov(np.eye(3) * s.vision_sigma_rad**2)
        self._last_vision_t: float | None = None
        self._rej_since_t: float | None = None
        self._rej_count = 0
        self._accepted_since_init = 0
        self._nis = math.nan
        self._last_gravity_t: float | None = None
        self._yaw_unobserved = False
        self._bits = 0  # event bits of the current sample interval
        self._gap_var_rate = 0.0
        self._acc: tuple[float, float, float, float, float, float, float, Quat] = _EMPTY_BLOCK
        self._history: deque[tuple[Any, ...]] = deque()
        # output predictor: IMU samples not yet in the state, and the product of their increments
        self._queue: deque[
            tuple[float, tuple[float, float, float], tuple[float, float, float], Quat, float | None]
        ] = deque()
        self._dq_window: Quat = (1.0, 0.0, 0.0, 0.0)
        self._newest_t: float | None = None
        self._newest_g: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._newest_a: tuple[float, float, float] = (0.0, 0.0, -GRAVITY_M_S2)
        self._applied: list[_Meas] = []
        self._pending: list[_Meas] = []
        self._keys: set[int] = set()  # time keys of applied + pending measurements (duplicate detection)
        self._replaying = False
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "imu_samples",
                "imu_out_of_order",
                "imu_gaps",
                "vision_received",
                "vision_accepted",
                "vision_rejected",
                "vision_too_old",
                "vision_future",
                "vision_duplicate",
                "vision_late",
                "gravity_accepted",
                "gravity_rejected",
                "gravity_skipped",
                "initialisations",
                "reinitialisations",
                "rewinds",
            ),
            0,
        )
        if self._recorder is not None:
            self._recorder.epochs.clear()

    def record(self, *, smoother: bool = False) -> ForwardRecord:
        """Start keeping every epoch (for batch outputs; with ``smoother`` also Φ and predicted P)."""
        self._recorder = ForwardRecord(
            smoother=smoother, n_calibration=self._nc, n_g_sensitivity=self._ng, n_temp=self._nk, n_gm=self._nm
        )
        return self._recorder

    @property
    def initialised(self) -> bool:
        """True once the attitude has been initialised."""
        return self._initialised

    @property
    def delay_horizon_s(self) -> float:
        """How far the filter state runs behind the newest IMU sample (s): ``FilterSettings.delay_horizon_s``,
        or what a live caller set to follow the measured vision latency."""
        return self._horizon_s

    @delay_horizon_s.setter
    def delay_horizon_s(self, value: float) -> None:
        # Safe at any time: a longer horizon lets the queue grow, a shorter one integrates the samples now
        # older than it at the next IMU sample. Clamped below the history (a rewind must still find its start).
        if self.settings.delay_horizon_s == 0.0:
            raise RigInputError("delay_horizon_s: this filter runs without an output predictor (0 in settings)")
        v = float(value)
        if not math.isfinite(v):
            raise RigInputError(f"delay_horizon_s must be finite, got {value!r}")
        self._horizon_s = min(max(v, 1e-3), 0.9 * self._history_s)

    @property
    def pending_vision(self) -> int:
        """Vision measurements received but stamped after the filter state's time (applied when it gets there)."""
        return len(self._pending)

    @property
    def last_vision_t_s(self) -> float | None:
        """Time (s, filter clock) of the latest vision measurement applied and accepted (or initialising)."""
        return self._last_vision_t

    def add_imu(
        self, t_s: float, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, temp_c: float | None = None
    ) -> FusedEstimate | None:
        """Add an IMU sample and return the fused estimate at it (None until initialised).

        ``gyro_rad_s`` (3,) body rates as measured (rad/s, FRD); ``accel_m_s2`` (3,) specific force (m/s²);
        ``temp_c`` the sensor temperature (°C; None or NaN: unknown, the last one is held), used by the
        temperature states (``settings.gyro_temp_states``). A sample not later than the previous one is
        counted (``imu_out_of_order``) and ignored (None). The estimate is stamped ``t_s − settings.imu_delay_s``.
        """
        newest = self._newest_t
        if not self.advance_imu(t_s, gyro_rad_s, accel_m_s2, temp_c) or self._newest_t == newest:
            return None
        return self.estimate()

    def advance_imu(
        self, t_s: float, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, temp_c: float | None = None
    ) -> bool:
        """As :meth:`add_imu` without building the output (batch fast path); returns ``initialised``.

        The sample joins the queue of the output predictor; queued samples older than the newest by more
        than ``delay_horizon_s`` are integrated into the filter state.
        """
        t1 = float(t_s) - self._imu_delay_s
        g1 = _as3(gyro_rad_s, "gyro_rad_s")
        a1 = _as3(accel_m_s2, "accel_m_s2")
        if not math.isfinite(t1):
            raise RigInputError(f"IMU sample time must be finite, got {t_s!r}")
        newest = self._newest_t
        if newest is not None and t1 <= newest:
            self.counters["imu_out_of_order"] += 1
            return self._initialised
        if self._horizon_s == 0.0:  # no output predictor: the state is at the newest sample
            self._newest_t, self._newest_g, self._newest_a = t1, g1, a1
            self._process_imu(t1, g1, a1, temp_c)
            return self._initialised
        # Output predictor: q_newest = q_state ⊗ Δq, Δq the product of the queued samples' increments.
        if newest is None:
            dq: Quat = (1.0, 0.0, 0.0, 0.0)
        else:
            pg, pa = self._newest_g, self._newest_a
            fm = (0.5 * (pa[0] + a1[0]), 0.5 * (pa[1] + a1[1]), 0.5 * (pa[2] + a1[2]))
            _, _, _, wx, wy, wz = self._rate_terms(pg, g1, fm)
            dt = t1 - newest
            dq = quat_exp(wx * dt, wy * dt, wz * dt)
            self._dq_window = quat_mul(self._dq_window, dq)
        self._queue.append((t1, g1, a1, dq, temp_c))
        self._newest_t, self._newest_g, self._newest_a = t1, g1, a1
        limit = t1 - self._horizon_s
        queue = self._queue
        while queue and queue[0][0] <= limit:
            tq, gq, aq, dq0, temp = queue.popleft()
            self._dq_window = quat_normalize(quat_mul((dq0[0], -dq0[1], -dq0[2], -dq0[3]), self._dq_window))
            self._process_imu(tq, gq, aq, temp)
        return self._initialised

    def flush(self) -> None:
        """Integrate every queued IMU sample into the filter state (end of a batch run)."""
        while self._queue:
            tq, gq, aq, _, temp = self._queue.popleft()
            self._process_imu(tq, gq, aq, temp)
        self._dq_window = (1.0, 0.0, 0.0, 0.0)
        if self._initialised:
            self._flush_cov()

    def _process_imu(
        self, t1: float, g1: tuple[float, float, float], a1: tuple[float, float, float], temp_c: float | None
    ) -> None:
        """Advance the filter state to one IMU sample (with the measurements stamped up to it)."""
        if self._t is None:
            self._t = self._t_first = t1
            self._g, self._a = g1, a1
            self._temp_in = temp_c
            self._set_temperature(temp_c)
            self.counters["imu_samples"] += 1
            self._drop_too_old_pending()
            self._push_record()
            return
        self.counters["imu_samples"] += 1
        meas: list[_Meas] = []
        pend = self._pending
        while pend and pend[0].t <= t1:
            m = pend.pop(0)
            meas.append(m)
            self._applied.append(m)
        self._advance(t1, g1, a1, meas, temp_c)

    def _set_temperature(self, temp_c: float | None) -> None:
        """Sample temperature → ``_dT`` (T − T_ref; T_ref = the first one) or hold the last (None / NaN)."""
        if not self._nk:
            return
        if temp_c is None or not math.isfinite(temp_c):
            self._temp_hold = True
            return
        if self._temp_ref_c is None:
            self._temp_ref_c = float(temp_c)
        self._dT = float(temp_c) - self._temp_ref_c
        self._temp_hold = False

    def add_vision(self, t_s: float, q_eb: ArrayLike, sigma_rad: ArrayLike | None = None) -> UpdateResult:
        """Fuse a vision attitude stamped at its capture time ``t_s`` (s).

        ``q_eb`` (4,) body → earth; ``sigma_rad`` (3,) 1σ of roll, pitch, yaw (None: the settings' default).
        Late (t_s before the latest IMU sample), out-of-order and duplicated measurements are handled; see
        :class:`UpdateResult` for the outcomes.
        """
        t = float(t_s)
        try:
            qw, qx, qy, qz = (float(c) for c in q_eb)  # type: ignore[union-attr,arg-type]
        except (TypeError, ValueError):
            raise RigInputError(f"vision q_eb must be 4 finite numbers, got {q_eb!r}") from None
        if not math.isfinite(t + qw + qx + qy + qz):
            raise RigInputError(f"vision measurement needs a finite time and quaternion, got t={t_s!r}, q={q_eb!r}")
        if qw * qw + qx * qx + qy * qy + qz * qz < 1e-18:
            raise RigInputError("vision quaternion has zero norm")
        q: Quat = quat_normalize((qw, qx, qy, qz))
        self.counters["vision_received"] += 1
        if sigma_rad is None:
            R = self._R_vision_default
        else:
            sig = np.asarray(sigma_rad, dtype=np.float64).reshape(-1)
            if sig.shape != (3,) or not np.all(np.isfinite(sig)) or np.any(sig < 0.0):
                raise RigInputError(f"vision sigma_rad must be 3 finite numbers >= 0, got {sigma_rad!r}")
            sig = np.maximum(sig * self.settings.vision_sigma_scale, self.settings.vision_sigma_floor_rad)
            Winv = _body_from_euler_matrix(euler_from_quaternion(np.array(q)))
            R = Winv @ np.diag(sig**2) @ Winv.T
        key = round(t / _DUPLICATE_TOL_S)
        if key in self._keys:
            self.counters["vision_duplicate"] += 1
            return UpdateResult(t, "duplicate")
        m = _Meas(t, q, R)
        if self._t is None or t > self._t:
            if self._newest_t is not None and t > self._newest_t + self.settings.max_future_s:
                self.counters["vision_future"] += 1
                return UpdateResult(t, "future")
            self._insert_sorted(self._pending, m)
            self._keys.add(key)
            return UpdateResult(t, "pending")
        # Late: rewind to the last record strictly before t and re-propagate.
        hist = self._history
        k = len(hist) - 1
        while k >= 0 and hist[k][0] >= t:
            k -= 1
        if k < 0:
            self.counters["vision_too_old"] += 1
            return UpdateResult(t, "too_old")
        self.counters["vision_late"] += 1
        self._insert_sorted(self._applied, m)
        self._keys.add(key)
        self._rewind_and_replay(k)
        return UpdateResult(t, m.status, m.nis)

    def _predicted(self) -> tuple[float, Quat, tuple[float, float, float], FloatArray]:
        """Newest-sample time, attitude, corrected body rate and attitude covariance (output predictor)."""
        assert self._newest_t is not None
        assert self._t is not None
        q = quat_normalize(quat_mul(self._q, self._dq_window))
        rate = self._body_rate(self._newest_g, self._newest_a)
        P = self._kf.P[:3, :3]
        lag = self._newest_t - (self._t - self._acc[0])  # P is at the start of the pending block
        if lag > 0.0:
            P = P + self._eye3 * (self.settings.gyro_noise_density_rad_s_rthz**2 * lag)
        return self._newest_t, q, rate, P

    def estimate(self) -> FusedEstimate | None:
        """The fused estimate at the newest IMU sample (None until initialised)."""
        if not self._initialised or self._t is None:
            return None
        t, qt, wt, P = self._predicted()
        # Scalar forms of fusion.conventions' Euler angles / rates (pinned by tests): numpy's per-call
        # overhead on one sample would cost more than the filter step.
        e = euler_from_quat(qt)
        W = euler_rate_rows(e)
        rates: tuple[float, ...]
        sigma: tuple[float, ...]
        if W is None:
            rates = (math.nan, math.nan, math.nan)
            sigma = (math.nan, math.nan, math.nan)
        else:
            wx, wy, wz = wt
            rates = (
                W[0] * wx + W[1] * wy + W[2] * wz,
                W[3] * wx + W[4] * wy + W[5] * wz,
                W[6] * wx + W[7] * wy + W[8] * wz,
            )
            p = P.ravel().tolist()
            var = []
            for i in (0, 3, 6):
                a, b, c = W[i], W[i + 1], W[i + 2]
                var.append(
                    a * (a * p[0] + b * p[1] + c * p[2])
                    + b * (a * p[3] + b * p[4] + c * p[5])
                    + c * (a * p[6] + b * p[7] + c * p[8])
                )
            sigma = tuple(math.sqrt(max(v, 0.0)) for v in var)
        return FusedEstimate(
            t_s=t,
            q_eb=np.array(qt),
            euler_rad=np.array(e),
            euler_rate_rad_s=np.array(rates),
            body_rate_rad_s=np.array(wt),
            sigma_rad=np.array(sigma),
            gyro_bias_rad_s=np.array(self._effective_bias(self._newest_a)),
            nis=self._nis,
            flags=FusionFlags.from_bits(self._output_bits()),
            gyro_correction=self._c_matrix(),
        )

    def raw_state(
        self,
    ) -> tuple[float | None, Quat, tuple[float, float, float], FloatArray, tuple[float, float, float], int]:
        """Cheap accessor for batch evaluation, at the newest sample: ``(t_s, q_eb, body_rate_rad_s,
        P_att (3, 3), effective gyro bias, flag bits)``; ``t_s`` is None until initialised."""
        if not self._initialised or self._t is None:
            return None, self._q, (math.nan,) * 3, np.full((3, 3), math.nan), self._b, self._output_bits()
        t, q, rate, P = self._predicted()
        return t, q, rate, P, self._effective_bias(self._newest_a), self._output_bits()

    def _effective_bias(self, f: tuple[float, float, float]) -> tuple[float, float, float]:
        """Gyro offset at specific force ``f``: ``b + G f`` (the g-sensitivity is not separable from the bias
        at a constant attitude, so this is the meaningful "bias" output)."""
        b, G, K, d, m = self._b, self._G, self._K, self._dT, self._m
        return (
            b[0] + m[0] + G[0] * f[0] + G[1] * f[1] + G[2] * f[2] + K[0] * d,
            b[1] + m[1] + G[3] * f[0] + G[4] * f[1] + G[5] * f[2] + K[1] * d,
            b[2] + m[2] + G[6] * f[0] + G[7] * f[1] + G[8] * f[2] + K[2] * d,
        )

    def snapshot(self) -> dict[str, Any]:
        """State, settings and counters as plain data (for a queryable / health message)."""
        est = self.estimate()
        P = self._kf.P
        return {
            "t_s": self._newest_t,
            "state_t_s": self._t,
            "initialised": self._initialised,
            "q_eb": list(self._q),
            "euler_deg": None if est is None else np.rad2deg(est.euler_rad).tolist(),
            "sigma_deg": None if est is None else np.rad2deg(est.sigma_rad).tolist(),
            "gyro_bias_rad_s": list(self._b),
            "gyro_bias_sigma_rad_s": np.sqrt(np.diag(P)[3:6]).tolist(),
            "gyro_correction": self._c_matrix().tolist(),
            "gyro_temp_coeff_rad_s_per_c": list(self._K) if self._nk else None,
            "temp_ref_c": self._temp_ref_c,
            "nis": None if math.isnan(self._nis) else self._nis,
            "flags": None if est is None else {f.name: getattr(est.flags, f.name) for f in fields(est.flags)},
            "pending_vision": self.pending_vision,
            "history_samples": len(self._history),
            "queued_imu_samples": len(self._queue),
            "counters": dict(self.counters),
            "settings": self.settings.to_dict(),
        }

    # --- internals: state records ---------------------------------------------------------------------------

    def _state_tuple(self) -> tuple[Any, ...]:
        return (
            self._initialised,
            self._q,
            self._b,
            self._C,
            self._G,
            self._K,
            self._m,
            self._dT,
            self._temp_hold,
            self._kf.P,
            self._last_vision_t,
            self._rej_since_t,
            self._rej_count,
            self._accepted_since_init,
            self._nis,
            self._last_gravity_t,
            self._yaw_unobserved,
            self._acc,
        )

    def _push_record(self) -> None:
        assert self._t is not None
        hist = self._history
        hist.append((self._t, self._g, self._a, self._state_tuple(), self._temp_in))
        limit = self._t - self._history_s
        while len(hist) > 2 and hist[0][0] < limit:
            hist.popleft()
        applied = self._applied
        if applied and applied[0].t <= hist[0][0]:
            oldest = hist[0][0]
            i = 0
            while i < len(applied) and applied[i].t <= oldest:
                self._keys.discard(round(applied[i].t / _DUPLICATE_TOL_S))
                i += 1
            del applied[:i]

    def _restore(self, rec: tuple[Any, ...]) -> None:
        self._t, self._g, self._a, st, _ = rec
        (
            self._initialised,
            self._q,
            self._b,
            self._C,
            self._G,
            self._K,
            self._m,
            self._dT,
            self._temp_hold,
            P,
            self._last_vision_t,
            self._rej_since_t,
            self._rej_count,
            self._accepted_since_init,
            self._nis,
            self._last_gravity_t,
            self._yaw_unobserved,
            self._acc,
        ) = st
        self._kf.P = P
        self._kf.x = np.zeros((self._n, 1))

    def _rewind_and_replay(self, k: int) -> None:
        """Restore record ``k`` and re-propagate the later stored IMU samples with every measurement."""
        self.counters["rewinds"] += 1
        hist = self._history
        later = [hist.pop() for _ in range(len(hist) - 1 - k)]
        later.reverse()
        self._restore(hist[k])
        if self._recorder is not None:
            self._recorder.truncate_after(hist[k][0])
        self._replaying = True
        try:
            applied = self._applied
            i = 0
            while i < len(applied) and applied[i].t <= hist[k][0]:
                i += 1
            for t1, g1, a1, _, temp in later:
                meas: list[_Meas] = []
                while i < len(applied) and applied[i].t <= t1:
                    meas.append(applied[i])
                    i += 1
                self._advance(t1, g1, a1, meas, temp)
        finally:
            self._replaying = False

    @staticmethod
    def _insert_sorted(lst: list[_Meas], m: _Meas) -> None:
        i = len(lst)
        while i > 0 and lst[i - 1].t > m.t:
            i -= 1
        lst.insert(i, m)

    def _drop_too_old_pending(self) -> None:
        assert self._t is not None
        keep = []
        for m in self._pending:
            if m.t < self._t:
                self.counters["vision_too_old"] += 1
                self._keys.discard(round(m.t / _DUPLICATE_TOL_S))
            else:
                keep.append(m)
        self._pending = keep

    # --- internals: one IMU interval -------------------------------------------------------------------------

    def _advance(
        self,
        t1: float,
        g1: tuple[float, float, float],
        a1: tuple[float, float, float],
        meas: list[_Meas],
        temp_c: float | None,
    ) -> None:
        """Integrate the interval (t0, t1] with the measurements stamped inside it, then record sample t1.

        The interval uses the temperature of its end sample ``temp_c`` (°C; None: the last one held).
        """
        assert self._t is not None
        self._temp_in = temp_c
        if self._nk:
            self._set_temperature(temp_c)
        t0, g0, a0 = self._t, self._g, self._a
        span = t1 - t0
        # Mean specific force over the interval, for the g-sensitivity term G f.
        fm = (0.5 * (a0[0] + a1[0]), 0.5 * (a0[1] + a1[1]), 0.5 * (a0[2] + a1[2]))
        self._bits = 0
        gap = span > self._max_gap_s
        exact = gap or (self._recorder is not None and self._recorder.smoother)
        if exact and self._acc[0] > 0.0:
            self._flush_cov()
        self._gap_var_rate = 0.0
        if gap:
            self._bits |= _GAP
            if not self._replaying:
                self.counters["imu_gaps"] += 1
            # Attitude variance per second of the hole from integrating an interpolated rate.
            self._gap_var_rate = (self.settings.gap_angular_accel_rad_s2 * span * span / 4.0) ** 2 / span
        # Exact mode (smoother recording, IMU gaps): nominal *and* covariance propagated to each measurement
        # stamp, every IMU interval. Fast mode: the nominal state (which the residual is formed from) goes
        # to the stamp exactly; the covariance is propagated in blocks of IMU intervals (up to
        # covariance_interval_s, and always up to the start of the interval holding a measurement), so a
        # measurement inside an interval uses P of the interval start (its growth over < 1 sample is
        # negligible against R; the error frame rotates by |ω|·Δt < 0.2° there — second order).
        tc, gc = t0, g0
        tcov, gcov = t0, g0
        if not meas and not exact and self._initialised:
            # The common case (no measurement inside the interval): one rate and one increment serve the
            # nominal attitude and the covariance block.
            ux, uy, uz, wx, wy, wz = self._rate_terms(g0, g1, fm)
            dq = quat_exp(wx * span, wy * span, wz * span)
            self._q = quat_normalize(quat_mul(self._q, dq))
            self._accumulate(span, ux, uy, uz, fm, dq)
            tc = tcov = t1
        for m in meas:
            f = (m.t - t0) / span
            gm = (g0[0] + f * (g1[0] - g0[0]), g0[1] + f * (g1[1] - g0[1]), g0[2] + f * (g1[2] - g0[2]))
            if self._initialised and m.t > tc:
                if exact:
                    self._propagate_cov(tc, gc, m.t, gm, fm)
                self._propagate_nominal(tc, gc, m.t, gm, fm)
            was_init = self._initialised
            tc, gc = m.t, gm
            if was_init and not exact:
                self._flush_cov()
            self._vision(m)
            if exact or not was_init:
                tcov, gcov = tc, gc
        grav_due = False
        if self._initialised:
            if t1 > tc:
                self._propagate_nominal(tc, gc, t1, g1, fm)
            if t1 > tcov:
                if exact:
                    self._propagate_cov(tcov, gcov, t1, g1, fm)
                else:
                    self._accumulate_cov(tcov, gcov, t1, g1, fm)
            ivl = self._grav_ivl_s
            grav_due = self._grav_on and math.floor(t1 / ivl) != math.floor(t0 / ivl)
            if grav_due and not self._grav_with_vision and self._last_vision_t is not None:
                grav_due = t1 - self._last_vision_t > self._vision_timeout_s
        self._t, self._g, self._a = t1, g1, a1
        if self._initialised:
            if grav_due:
                self._flush_cov()
                self._gravity(t0, g0, t1, g1, a1)
        else:
            self._maybe_accel_init(t1)
        self._push_record()
        rec = self._recorder
        if rec is not None:
            ep = rec.epochs[-1] if rec.epochs and rec.epochs[-1].t == t1 else None
            if ep is None:
                ep = Epoch(t1)
                rec.epochs.append(ep)
            self._fill_epoch(ep)
            ep.sample = True
            ep.gyro = g1
            ep.accel = a1
            ep.dT = self._dT
            ep.nis = self._nis
            ep.bits = self._output_bits()

    def _output_bits(self) -> int:
        bits = self._bits
        if not self._initialised or self._t is None:
            return bits & ~_INIT
        t = self._t
        bits |= _INIT
        s = self.settings
        if self._last_vision_t is not None and t - self._last_vision_t <= s.vision_timeout_s:
            bits |= _VIS_OK
        else:
            bits |= _COAST
        if self._last_gravity_t is not None and t - self._last_gravity_t <= 2.0 * s.gravity_interval_s:
            bits |= _GRAV
        if self._rej_count > 0:
            bits |= _VIS_REJ
        if self._yaw_unobserved:
            bits |= _YAW_UNOBS
        return bits

    def _body_rate(self, g: tuple[float, float, float], f: tuple[float, float, float]) -> tuple[float, float, float]:
        """Corrected body rate ``C (g − b − G f)`` of a raw gyro ``g`` and accelerometer ``f`` sample."""
        C = self._C
        b = self._effective_bias(f)
        ux, uy, uz = g[0] - b[0], g[1] - b[1], g[2] - b[2]
        return (
            C[0] * ux + C[1] * uy + C[2] * uz,
            C[3] * ux + C[4] * uy + C[5] * uz,
            C[6] * ux + C[7] * uy + C[8] * uz,
        )

    def _c_matrix(self) -> FloatArray:
        return np.array(self._C, dtype=np.float64).reshape(3, 3)

    def _rate_terms(
        self, ga: tuple[float, float, float], gb: tuple[float, float, float], fm: tuple[float, float, float]
    ) -> tuple[float, float, float, float, float, float]:
        """``u = (g_a + g_b)/2 − b − m − G f − K dT`` and ``ω = C u`` for one propagation step."""
        b, C = self._b, self._C
        ux = 0.5 * (ga[0] + gb[0]) - b[0]
        uy = 0.5 * (ga[1] + gb[1]) - b[1]
        uz = 0.5 * (ga[2] + gb[2]) - b[2]
        if self._ng:
            G = self._G
            ux -= G[0] * fm[0] + G[1] * fm[1] + G[2] * fm[2]
            uy -= G[3] * fm[0] + G[4] * fm[1] + G[5] * fm[2]
            uz -= G[6] * fm[0] + G[7] * fm[1] + G[8] * fm[2]
        if self._nk:
            K, d = self._K, self._dT
            ux -= K[0] * d
            uy -= K[1] * d
            uz -= K[2] * d
        if self._nm:
            m = self._m
            ux -= m[0]
            uy -= m[1]
            uz -= m[2]
        wx = C[0] * ux + C[1] * uy + C[2] * uz
        wy = C[3] * ux + C[4] * uy + C[5] * uz
        wz = C[6] * ux + C[7] * uy + C[8] * uz
        return ux, uy, uz, wx, wy, wz

    def _propagate_nominal(
        self,
        ta: float,
        ga: tuple[float, float, float],
        tb: float,
        gb: tuple[float, float, float],
        fm: tuple[float, float, float],
    ) -> None:
        """Nominal attitude from ``ta`` to ``tb`` with the trapezoidal corrected rate: q ← q ⊗ exp(ω dt)."""
        dt = tb - ta
        _, _, _, wx, wy, wz = self._rate_terms(ga, gb, fm)
        self._q = quat_normalize(quat_mul(self._q, quat_exp(wx * dt, wy * dt, wz * dt)))

    def _propagate_cov(
        self,
        ta: float,
        ga: tuple[float, float, float],
        tb: float,
        gb: tuple[float, float, float],
        fm: tuple[float, float, float],
    ) -> None:
        """Covariance from ``ta`` to ``tb`` (one IMU interval or part of it), recorded for the smoother."""
        dt = tb - ta
        ux, uy, uz, wx, wy, wz = self._rate_terms(ga, gb, fm)
        self._cov_step(dt, (ux, uy, uz), quat_exp(wx * dt, wy * dt, wz * dt), fm, self._gap_var_rate)
        rec = self._recorder
        if rec is not None and rec.smoother:
            Phi = self._eye.copy()
            Phi[:3] = self._T
            if self._nm:
                o = self._om
                Phi[o:, o:] *= math.exp(-dt / self._gm_tau_s)
            ep = Epoch(tb)
            ep.Phi = Phi
            ep.P_pred = self._kf.P
            rec.epochs.append(ep)
            self._fill_epoch(ep)

    def _accumulate_cov(
        self,
        ta: float,
        ga: tuple[float, float, float],
        tb: float,
        gb: tuple[float, float, float],
        fm: tuple[float, float, float],
    ) -> None:
        """Add the interval (ta, tb] to the pending covariance block; propagate when the block is long enough.

        The block keeps Σdt, Σu·dt, Σf·dt and the product of the rotation increments, and is propagated as
        one step with its mean u and f (the transition a 1/Σdt-rate IMU would give: the error frame's
        rotation inside the block is neglected in the bias/calibration columns, ≤ |ω|·Σdt/2 relative).
        """
        dt = tb - ta
        ux, uy, uz, wx, wy, wz = self._rate_terms(ga, gb, fm)
        self._accumulate(dt, ux, uy, uz, fm, quat_exp(wx * dt, wy * dt, wz * dt))

    def _accumulate(
        self, dt: float, ux: float, uy: float, uz: float, fm: tuple[float, float, float], dq_step: Quat
    ) -> None:
        n, sux, suy, suz, sfx, sfy, sfz, dq = self._acc
        n += dt
        self._acc = (
            n,
            sux + ux * dt,
            suy + uy * dt,
            suz + uz * dt,
            sfx + fm[0] * dt,
            sfy + fm[1] * dt,
            sfz + fm[2] * dt,
            quat_mul(dq, dq_step),
        )
        if n >= self._cov_interval_s:
            self._flush_cov()

    def _flush_cov(self) -> None:
        """Propagate the covariance over the pending block (no-op when empty)."""
        n, sux, suy, suz, sfx, sfy, sfz, dq = self._acc
        if n <= 0.0:
            return
        k = 1.0 / n
        self._acc = _EMPTY_BLOCK
        self._cov_step(n, (sux * k, suy * k, suz * k), quat_normalize(dq), (sfx * k, sfy * k, sfz * k), 0.0)

    def _cov_step(
        self,
        dt: float,
        u: tuple[float, float, float],
        q_rot: Quat,
        fm: tuple[float, float, float],
        gap_var_rate: float,
    ) -> None:
        """P ← Φ P Φᵀ + Q dt over ``dt`` with the closed-form error transition.

        ``u`` = mean bias-corrected raw rate ``ω_meas − b − G f``, ``q_rot`` the nominal rotation over dt
        (exp(ω dt)), ``fm`` the mean specific force, ``gap_var_rate`` extra attitude variance per second.
        """
        ux, uy, uz = u
        C = self._C
        # δθ⁺ = R(ω dt)ᵀ δθ − C dt δb + C U(u) dt δc − C F(f) dt δg  (Φ's top rows; the other states are
        # random walks). C U ≈ U and is used as U: C − I is a fraction of a percent, a second-order term.
        r = rot_matrix_rows(q_rot)
        c0, c1, c2, c3, c4, c5, c6, c7, c8 = [-c * dt for c in C]
        nc = self._nc
        # Rows of T, concatenated (row-major 3 × n): attitude, bias, calibration, g-sensitivity columns.
        if nc == 9:
            vx, vy, vz = ux * dt, uy * dt, uz * dt
            row0 = [r[0], r[3], r[6], c0, c1, c2, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            row1 = [r[1], r[4], r[7], c3, c4, c5, 0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0]
            row2 = [r[2], r[5], r[8], c6, c7, c8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, vx, vy, vz]
        elif nc == 3:
            # Diagonal δC: ω error = diag(u) δs (the off-diagonal C terms held at their estimate).
            row0 = [r[0], r[3], r[6], c0, c1, c2, ux * dt, 0.0, 0.0]
            row1 = [r[1], r[4], r[7], c3, c4, c5, 0.0, uy * dt, 0.0]
            row2 = [r[2], r[5], r[8], c6, c7, c8, 0.0, 0.0, uz * dt]
        else:
            row0 = [r[0], r[3], r[6], c0, c1, c2]
            row1 = [r[1], r[4], r[7], c3, c4, c5]
            row2 = [r[2], r[5], r[8], c6, c7, c8]
        if self._ng:
            # ∂ω/∂δG_kj = −C[:, k] f_j  →  row i: −dt C_ik f_j for (k, j) row-major.
            fx, fy, fz = fm
            row0 += [c0 * fx, c0 * fy, c0 * fz, c1 * fx, c1 * fy, c1 * fz, c2 * fx, c2 * fy, c2 * fz]
            row1 += [c3 * fx, c3 * fy, c3 * fz, c4 * fx, c4 * fy, c4 * fz, c5 * fx, c5 * fy, c5 * fz]
            row2 += [c6 * fx, c6 * fy, c6 * fz, c7 * fx, c7 * fy, c7 * fz, c8 * fx, c8 * fy, c8 * fz]
        if self._nk:
            # ∂ω/∂δk_k = −C[:, k] dT  →  row i: −dt C_ik dT.
            d = self._dT
            row0 += [c0 * d, c1 * d, c2 * d]
            row1 += [c3 * d, c4 * d, c5 * d]
            row2 += [c6 * d, c7 * d, c8 * d]
        if self._nm:
            # ∂ω/∂δm = −C (as the bias).
            row0 += [c0, c1, c2]
            row1 += [c3, c4, c5]
            row2 += [c6, c7, c8]
        T = self._T
        T.flat[:] = row0 + row1 + row2
        # Φ = [[T], [0 I]] (only the attitude rows differ from I), so Φ P Φᵀ needs one 3×n product:
        # M = T P;  P⁺[:3, :3] = M Tᵀ,  P⁺[:3, 3:] = M[:, 3:] (and its transpose),  P⁺[3:, 3:] = P[3:, 3:].
        # A fresh array every step: the history keeps references to earlier covariances.
        P0 = self._kf.P
        M = T @ P0
        P = P0.copy()
        P[:3, :3] = M @ T.T
        Mb = M[:, 3:]
        P[:3, 3:] = Mb
        P[3:, :3] = Mb.T
        diag = P.reshape(-1)[:: self._n + 1]  # a view of P's diagonal
        diag += (self._q_diag_rate_hold if self._temp_hold else self._q_diag_rate) * dt
        if gap_var_rate:
            diag[:3] += gap_var_rate * dt
        if self._nm:
            # Gauss–Markov block of Φ: φ = exp(−dt/τ) on the diagonal (rows and columns scaled; the attitude
            # rows already hold T's −C dt columns for it), noise (1 − φ²)σ²; the estimate decays alike.
            o = self._om
            phi = math.exp(-dt / self._gm_tau_s)
            P[o:, :] *= phi
            P[:, o:] *= phi
            diag[o:] += (1.0 - phi * phi) * self.settings.gyro_bias_gm_sigma_rad_s**2
            m = self._m
            self._m = (m[0] * phi, m[1] * phi, m[2] * phi)
        self._kf.P = P

    def _fill_epoch(self, ep: Epoch) -> None:
        ep.q, ep.b, ep.C, ep.G, ep.K, ep.m, ep.P = self._q, self._b, self._C, self._G, self._K, self._m, self._kf.P

    # --- internals: updates ----------------------------------------------------------------------------------

    def _kalman_update(
        self, z: FloatArray, R: FloatArray, H3: FloatArray | None, gate: float
    ) -> tuple[bool, float]:
        """Joseph-form update of the (zero) error state with ``H = [H3 0]`` (``H3`` None: identity).

        :func:`_joseph_update_att` — filterpy's ``KalmanFilter.update`` restricted to measurements of the
        attitude error only (tests pin the two to round-off). Rejected (NIS > gate) → the prior covariance
        is kept. Accepted → the error is injected into the nominal state and reset (explicitly: filterpy
        has no hook for the multiplicative reset).
        """
        kf = self._kf
        dx, P_post, nis = _joseph_update_att(kf.P, z, R, H3)
        if not nis <= gate or P_post is None:  # also rejects NaN
            return False, nis
        kf.P = P_post
        self._inject(dx)
        return True, nis

    def _inject(self, dx: FloatArray) -> None:
        """Multiplicative injection ``q ← q ⊗ exp(δθ)``, additive for bias and C; then the reset."""
        d = dx.tolist()
        dth = (d[0], d[1], d[2])
        self._q = quat_normalize(quat_mul(self._q, quat_exp(*dth)))
        b = self._b
        self._b = (b[0] + d[3], b[1] + d[4], b[2] + d[5])
        nc = self._nc
        if nc == 9:
            self._C = tuple(map(operator.add, self._C, d[6:15]))
        elif nc == 3:
            Cl = list(self._C)
            Cl[0] += d[6]
            Cl[4] += d[7]
            Cl[8] += d[8]
            self._C = tuple(Cl)
        if self._ng:
            o = 6 + nc
            self._G = tuple(map(operator.add, self._G, d[o : o + 9]))
        if self._nk:
            o = 6 + nc + self._ng
            K = self._K
            self._K = (K[0] + d[o], K[1] + d[o + 1], K[2] + d[o + 2])
        if self._nm:
            o = self._om
            m = self._m
            self._m = (m[0] + d[o], m[1] + d[o + 1], m[2] + d[o + 2])
        # Reset: the error is now expressed about the corrected attitude; G = I − [δθ/2]× on the attitude
        # block (first order), P ← G P Gᵀ (two 3×n products: G = blockdiag(G3, I)).
        # Only the attitude rows/columns change; kf.P is the fresh array filterpy's update just made (the
        # history holds earlier ones), so it is modified in place.
        hx, hy, hz = 0.5 * dth[0], 0.5 * dth[1], 0.5 * dth[2]
        G3 = np.array([[1.0, hz, -hy], [-hz, 1.0, hx], [hy, -hx, 1.0]])
        P = self._kf.P
        top = G3 @ P[:3, :]  # G P Gᵀ with G = blockdiag(G3, I): rows G3 P[:3], then the columns by symmetry
        Pb = top[:, 3:]
        P[:3, 3:] = Pb
        P[3:, :3] = Pb.T
        P[:3, :3] = top[:, :3] @ G3.T
        self._kf.x = self._x0
        rec = self._recorder
        if rec is not None and rec.smoother and rec.epochs:
            ep = rec.epochs[-1]
            ep.dx = dx if ep.dx is None else ep.dx + dx
            self._fill_epoch(ep)

    _STATUS_COUNTER: dict[str, str] = {  # noqa: RUF012 (constant lookup table)
        "accepted": "vision_accepted",
        "rejected": "vision_rejected",
        "initialised": "initialisations",
        "reinitialised": "reinitialisations",
    }

    def _set_status(self, m: _Meas, status: str) -> None:
        """Record a measurement's outcome; counters follow its latest outcome (a rewind may change it)."""
        c = self.counters
        if m.counted:
            c[self._STATUS_COUNTER[m.status]] -= 1
        c[self._STATUS_COUNTER[status]] += 1
        m.counted = True
        m.status = status

    def _vision(self, m: _Meas) -> None:
        """Apply vision measurement ``m`` at the current nominal time (== m.t)."""
        s = self.settings
        if not self._initialised:
            self._init_attitude(m.t, m.q, m.R, keep_calibration=False)
            self._set_status(m, "initialised")
            self._last_vision_t = m.t
            return
        if self._yaw_unobserved:
            # Initialised from accelerometer tilt with an assumed yaw: take the first vision attitude whole.
            self._init_attitude(m.t, m.q, m.R, keep_calibration=True)
            self._yaw_unobserved = False
            self._set_status(m, "reinitialised")
            self._last_vision_t = m.t
            self._bits |= _REINIT
            return
        qe = quat_mul((self._q[0], -self._q[1], -self._q[2], -self._q[3]), m.q)
        z = np.array(quat_log(qe))
        ok, nis = self._kalman_update(z, m.R, None, self._gate_vision)
        m.nis = nis
        self._nis = nis
        if self.nis_log is not None:
            self.nis_log[m.t] = nis
        if ok:
            self._accepted_since_init += 1
            self._set_status(m, "accepted")
            self._last_vision_t = m.t
            self._rej_since_t = None
            self._rej_count = 0
            return
        self._bits |= _VIS_REJ
        if self._rej_since_t is None:
            self._rej_since_t = m.t
        self._rej_count += 1
        if self._accepted_since_init < s.init_confirm_updates and self._rej_count >= s.init_confirm_rejections:
            # The attitude came from one measurement that the next ones contradict (an outlier, most
            # likely): start again from the latest one instead of waiting reinit_after_s.
            self._init_attitude(m.t, m.q, m.R, keep_calibration=True)
            self._set_status(m, "reinitialised")
            self._last_vision_t = m.t
            self._rej_since_t = None
            self._rej_count = 0
            self._bits |= _REINIT
            return
        if self._rej_count >= s.reinit_min_rejections and m.t - self._rej_since_t >= s.reinit_after_s:
            # Vision has disagreed for too long: trust it again (the IMU-propagated attitude has diverged).
            self._init_attitude(m.t, m.q, m.R, keep_calibration=True, reopen=True)
            self._set_status(m, "reinitialised")
            self._last_vision_t = m.t
            self._rej_since_t = None
            self._rej_count = 0
            self._bits |= _REINIT
            return
        self._set_status(m, "rejected")

    def _gravity(
        self,
        t0: float,
        g0: tuple[float, float, float],
        t1: float,
        g1: tuple[float, float, float],
        a1: tuple[float, float, float],
    ) -> None:
        """Gravity (roll/pitch) update from the accelerometer sample at t1, lever-arm compensated."""
        s = self.settings
        w1 = self._body_rate(g1, a1)
        fx, fy, fz = a1
        if self._use_arm:
            w0 = self._body_rate(g0, a1)
            inv = 1.0 / (t1 - t0)
            al = ((w1[0] - w0[0]) * inv, (w1[1] - w0[1]) * inv, (w1[2] - w0[2]) * inv)
            r = self._arm
            # f_imu = f_centre + ω̇ × r + ω × (ω × r): remove the rotational terms.
            wr = (w1[1] * r[2] - w1[2] * r[1], w1[2] * r[0] - w1[0] * r[2], w1[0] * r[1] - w1[1] * r[0])
            cx = al[1] * r[2] - al[2] * r[1] + w1[1] * wr[2] - w1[2] * wr[1]
            cy = al[2] * r[0] - al[0] * r[2] + w1[2] * wr[0] - w1[0] * wr[2]
            cz = al[0] * r[1] - al[1] * r[0] + w1[0] * wr[1] - w1[1] * wr[0]
            fx, fy, fz = fx - cx, fy - cy, fz - cz
        fnorm = math.sqrt(fx * fx + fy * fy + fz * fz)
        wnorm = math.sqrt(w1[0] ** 2 + w1[1] ** 2 + w1[2] ** 2)
        if abs(fnorm - GRAVITY_M_S2) > s.gravity_gate_m_s2 or wnorm > s.gravity_max_rate_rad_s:
            if not self._replaying:
                self.counters["gravity_skipped"] += 1
            return
        r9 = rot_matrix_rows(self._q)
        # f̂ = R(q)ᵀ (−g_e): minus g times the third row of R.
        px, py, pz = -GRAVITY_M_S2 * r9[6], -GRAVITY_M_S2 * r9[7], -GRAVITY_M_S2 * r9[8]
        z = np.array([fx - px, fy - py, fz - pz])
        H3 = np.array([[0.0, -pz, py], [pz, 0.0, -px], [-py, px, 0.0]])
        ok, _nis = self._kalman_update(z, self._R_grav, H3, self._gate_gravity)
        if ok:
            self._last_gravity_t = t1
        if not self._replaying:
            self.counters["gravity_accepted" if ok else "gravity_rejected"] += 1

    # --- internals: initialisation ---------------------------------------------------------------------------

    def _prior_cov(self, P_att: FloatArray) -> FloatArray:
        s = self.settings
        d = [0.0] * 3 + [s.gyro_bias_sigma_rad_s**2] * 3
        if self._nc == 9:
            for i in range(3):
                for j in range(3):
                    d.append(s.scale_sigma**2 if i == j else s.misalignment_sigma_rad**2)
        elif self._nc == 3:
            d += [s.scale_sigma**2] * 3
        d += [s.g_sensitivity_sigma_rad_s_per_m_s2**2] * self._ng
        d += [s.gyro_temp_coeff_sigma_rad_s_per_c**2] * self._nk
        d += [s.gyro_bias_gm_sigma_rad_s**2] * self._nm
        P = np.diag(d)
        P[:3, :3] = P_att
        return P

    def _init_attitude(
        self, t: float, q: Quat, P_att: FloatArray, *, keep_calibration: bool, reopen: bool = False
    ) -> None:
        """Attitude from a measurement; calibration estimates kept (``keep_calibration``) or reset to the prior.

        ``reopen`` (re-initialisation after persistent rejection, whose usual cause is a gyro error far
        outside the prior — e.g. a raw MEMS part's ±20 °/s turn-on bias with default settings): the
        estimates are kept as the starting point but their covariance is re-opened to the prior, the bias's
        inflated by ``settings.reinit_bias_inflation``, so that the filter can re-learn them.
        """
        self._flush_cov()
        self._q = q
        if keep_calibration and reopen:
            P = self._prior_cov(P_att)
            k = self.settings.reinit_bias_inflation**2
            P[3:6, 3:6] *= k
        elif keep_calibration:
            P = self._kf.P.copy()
            P[:3, :] = 0.0
            P[:, :3] = 0.0
            P[:3, :3] = P_att
        else:
            self._b = (0.0, 0.0, 0.0)
            self._C = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
            self._G = (0.0,) * 9
            self._K = (0.0, 0.0, 0.0)
            self._m = (0.0, 0.0, 0.0)
            P = self._prior_cov(P_att)
        self._kf.P = P
        self._kf.x = np.zeros((self._n, 1))
        self._initialised = True
        self._yaw_unobserved = False
        self._accepted_since_init = 0
        rec = self._recorder
        if rec is not None:
            if rec.epochs and rec.epochs[-1].t == t:
                ep = rec.epochs[-1]
            else:
                ep = Epoch(t)
                rec.epochs.append(ep)
            ep.brk = True
            ep.Phi = ep.P_pred = ep.dx = None
            self._fill_epoch(ep)

    def _maybe_accel_init(self, t1: float) -> None:
        """Initialise roll and pitch from the mean specific force when static enough (yaw assumed)."""
        s = self.settings
        assert self._t_first is not None
        if t1 - self._t_first < s.accel_init_wait_s:
            return
        lo = t1 - s.accel_init_window_s
        acc = [self._a]
        gyr = [self._g]
        for rec in reversed(self._history):
            if rec[0] < lo:
                break
            acc.append(rec[2])
            gyr.append(rec[1])
        f = np.mean(np.array(acc), axis=0)
        w = np.mean(np.array(gyr), axis=0)
        if abs(float(np.linalg.norm(f)) - GRAVITY_M_S2) > s.gravity_gate_m_s2:
            return
        if float(np.linalg.norm(w)) > s.gravity_max_rate_rad_s:
            return
        roll = math.atan2(-float(f[1]), -float(f[2]))
        pitch = math.atan2(float(f[0]), math.hypot(float(f[1]), float(f[2])))
        e = np.array([roll, pitch, s.initial_yaw_rad])
        qa = quaternion_from_euler(e)
        Winv = _body_from_euler_matrix(e)
        sig = np.array([s.initial_tilt_sigma_rad, s.initial_tilt_sigma_rad, s.initial_yaw_sigma_rad])
        P_att = Winv @ np.diag(sig**2) @ Winv.T
        self._init_attitude(t1, (float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3])), P_att, keep_calibration=False)
        self._yaw_unobserved = True
        if not self._replaying:
            self.counters["initialisations"] += 1
