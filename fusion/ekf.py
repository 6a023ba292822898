"""Multiplicative (error-state) extended Kalman filter: gyro-propagated attitude, vision and gravity updates.

State
    Nominal: attitude ``q_eb`` (unit quaternion, body → earth), gyro bias ``b`` (rad/s, body) and the gyro
    correction matrix ``C`` (3×3, ``ω = C (ω_meas − b)``; ``C ≈ (I + S + M)⁻¹`` undoes scale-factor errors
    S (diagonal) and misalignment M (off-diagonal)); optionally the g-sensitivity matrix ``G`` (rad/s per
    m/s²) and the bias temperature coefficients ``K`` (rad/s/°C): ``ω = C (ω_meas − b − G f − K dT)``,
    ``dT`` the sample temperature (``temp_c``) minus the first one seen (held where a sample has none).
    Error state (always zero between updates): ``δθ`` (3, rad, body axes of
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
:func:`fusion.filter_math.joseph_update_att`; NIS ``zᵀ S⁻¹ z``; chi-square gate):

- vision: ``z = log(q⁻¹ ⊗ q_vision) ≈ δθ + v``, ``H = [I 0]``, ``R`` the measurement's rotation-vector
  covariance (body axes; defined through ±90° pitch), else its Euler sigma mapped to body axes, else
  ``settings.vision_sigma_rad`` (× ``vision_sigma_scale``²). Vision's frame-to-frame correlated error (a
  Gauss–Markov part, ``vision_correlated_fraction``) is a consider term: the output covariance adds what of
  it the averaging leaves in the estimate (:mod:`fusion.vision_noise`);
- gravity: ``z = f − f̂``, ``f̂ = R(q)ᵀ(−g_e)``, ``H = [[f̂]× 0]``, with the accelerometer compensated for the
  lever arm (``f − ω̇ × r − ω × (ω × r)``) and used only when ``| |f| − g |`` and ``|ω|`` are small.

After each update the error is injected (``q ← q ⊗ exp(δθ)``, ``b ← b + δb``, ``C ← C + δC``) and reset
to zero with the reset Jacobian ``G = blockdiag(I − [δθ/2]×, I)``: ``P ← G P Gᵀ``
(:func:`fusion.filter_math.reset_attitude_cov`).

Initialisation and recovery: from the first vision attitude (confirmed: 3 rejections before 5 accepted
updates restart from the latest one) or, without vision, from accelerometer tilt; vision rejected for
``reinit_after_s`` re-initialises from vision with the bias/calibration covariance re-opened.

Delays: every IMU sample leaves a record (state, covariance, raw sample) in a ring of ``history_s``; a
measurement stamped in the past rewinds to the record before its stamp and re-propagates the stored IMU
samples, re-applying every measurement of that window in time order (so late, out-of-order and
duplicated measurements give the same result as in-order ones). Measurements stamped after the latest
IMU sample wait until the IMU reaches them; older than the history → rejected and counted.

Modules: this one is the public façade (:class:`AttitudeFilter`, with the output predictor);
:mod:`fusion.filter_core` the error-state core on the typed state of :mod:`fusion.filter_state`;
:mod:`fusion.delay_buffer` the history and rewind/replay around it; :mod:`fusion.filter_records` the output and
forward-pass records; :mod:`fusion.filter_math` the numeric kernels.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import fields
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from fusion.conventions import GRAVITY_M_S2
from fusion.delay_buffer import DelayBuffer
from fusion.errors import RigInputError
from fusion.filter_core import ErrorStateCore
from fusion.filter_math import (
    FloatArray,
    Quat,
    euler_from_quat,
    euler_rate_matrix,
    euler_rate_rows,
    euler_sigma_rad,
    quat_mul,
    quat_normalize,
)
from fusion.filter_records import (
    FLAG_BITS,
    Epoch,
    ForwardRecord,
    FusedEstimate,
    FusionFlags,
    UpdateResult,
    VisionMeasurement,
    fused_estimate_from_fields,
)
from fusion.filter_settings import CALIBRATION_MODES, FilterSettings
from fusion.filter_state import FilterState, HistoryRecord, Vec3

if TYPE_CHECKING:
    from fusion.live_fast import LiveFast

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

_COUNTERS = (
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
)


def _as3(v: Any, what: str) -> Vec3:
    """Three finite floats from a (3,) array or sequence (fast path for the per-sample inner loop)."""
    try:
        a, b, c = v
        x, y, z = float(a), float(b), float(c)
    except (TypeError, ValueError):
        raise RigInputError(f"{what} must be 3 finite numbers, got {v!r}") from None
    if not math.isfinite(x + y + z):
        raise RigInputError(f"{what} must be 3 finite numbers, got {v!r}")
    return (x, y, z)


def _vision_clock_cov(w_b: Vec3, p_att: list[float], c: Vec3, v: float) -> list[float]:
    """Attitude covariance (row-major 9) of an output stamped in the vision clock (``t_imu − t̂_d``): its error is
    ``δθ + ω δt_d``, so ``P_att + ω P_td,θ + P_θ,td ωᵀ + σ_td² ω ωᵀ`` (``c`` = P_θ,td (3,), ``v`` = σ_td², s²;
    ``w_b`` rad/s)."""
    # Scalar form, unrolled (per output sample: numpy's per-call overhead on 3-vectors would dominate).
    c0, c1, c2 = c
    w0, w1, w2 = w_b
    vw0, vw1, vw2 = v * w0, v * w1, v * w2
    return [
        p_att[0] + (c0 * w0 + w0 * c0 + vw0 * w0),
        p_att[1] + (c0 * w1 + w0 * c1 + vw0 * w1),
        p_att[2] + (c0 * w2 + w0 * c2 + vw0 * w2),
        p_att[3] + (c1 * w0 + w1 * c0 + vw1 * w0),
        p_att[4] + (c1 * w1 + w1 * c1 + vw1 * w1),
        p_att[5] + (c1 * w2 + w1 * c2 + vw1 * w2),
        p_att[6] + (c2 * w0 + w2 * c0 + vw2 * w0),
        p_att[7] + (c2 * w1 + w2 * c1 + vw2 * w1),
        p_att[8] + (c2 * w2 + w2 * c2 + vw2 * w2),
    ]


def _estimate_from_vector(
    t: float, v: FloatArray, nis: float, bits: int, td: float, td_sigma: float
) -> FusedEstimate:
    """The fused estimate record whose arrays are views of ``v``, the (37+,) estimate vector laid out as
    :mod:`fusion.live_kernels` writes it: q (4), Euler (3), Euler rates (3), body rate (3), 1σ (3), bias (3),
    rotation-vector covariance (9), gyro correction (9)."""
    return fused_estimate_from_fields(
        {
            "t_s": t,
            "q_eb": v[0:4],
            "euler_rad": v[4:7],
            "euler_rate_rad_s": v[7:10],
            "body_rate_rad_s": v[10:13],
            "sigma_rad": v[13:16],
            "gyro_bias_rad_s": v[16:19],
            "nis": nis,
            "flags": FusionFlags.from_bits(bits),
            "gyro_correction": v[28:37].reshape(3, 3),
            "cov_rotvec_rad2": v[19:28].reshape(3, 3),
            "time_offset_s": td,
            "time_offset_sigma_s": td_sigma,
        }
    )


class AttitudeFilter:
    """The fusion filter; feed it IMU samples and vision attitudes (any order, late is fine).

    ``add_imu`` returns the fused estimate at each IMU sample (``None`` until initialised); ``add_vision``
    takes a capture-time-stamped attitude. Counters and state: :meth:`snapshot`.

    The output predictor lives here: IMU samples newer than ``delay_horizon_s`` wait in a queue (their
    rotation increments multiplied into ``Δq``) and the output is ``q_state ⊗ Δq``; older ones go through
    the delay buffer (:mod:`fusion.delay_buffer`) into the error-state core (:mod:`fusion.filter_core`).
    """

    def __init__(self, settings: FilterSettings | None = None, *, kernels: str | None = None) -> None:
        self.settings = settings if settings is not None else FilterSettings()
        s = self.settings
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._core = ErrorStateCore(s, self.counters, kernels)
        self._buffer = DelayBuffer(self._core, s.history_s)
        self._eye3 = np.eye(3)
        self._R_vision_default = np.eye(3) * (s.vision_sigma_rad * s.vision_sigma_scale) ** 2
        self._gyro_var_rate = s.gyro_noise_density_rad_s_rthz**2  # attitude variance growth of the output, rad²/s
        self._imu_delay_s = s.imu_delay_s
        self._horizon_s = s.delay_horizon_s
        self._history_s = s.history_s
        self._vision_clock = s.time_offset_state and s.time_offset_output_clock == "vision"
        self._td_out = s.time_offset_state
        self._est_compiled = self._core.kernels == "numba"
        """The estimate's numbers from the compiled kernel (:mod:`fusion.live_kernels`), else from the Python."""
        self._est_k: Any = None  # that kernel, bound at the first estimate (a batch run builds none: no numba import)
        self._fast_ok = self._est_compiled and s.delay_horizon_s > 0.0
        """IMU samples through the steady-sample fast path (:mod:`fusion.live_fast`: one compiled call per sample)."""
        self._fast: LiveFast | None = None  # its arrays (fusion.live_fast.LiveFast), made at the first sample
        self.reset()

    # --- public API -----------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget everything (state, history, pending measurements, counters)."""
        core = self._core
        core.reset()
        self._buffer.clear()
        self._fast = None
        # output predictor: IMU samples not yet in the state, and the product of their increments
        self._queue: deque[tuple[float, Vec3, Vec3, Quat, float | None]] = deque()
        self._dq_window: Quat = (1.0, 0.0, 0.0, 0.0)
        self._newest_t: float | None = None
        self._newest_g: Vec3 = (0.0, 0.0, 0.0)
        self._last_out_t: float | None = None  # vision clock: the latest output stamp ...
        self._last_out_key: float | None = None  # ... and the sample it belongs to
        self._newest_a: Vec3 = (0.0, 0.0, -GRAVITY_M_S2)
        self._p_cache: tuple[Any, ...] | None = None  # _p_att's, keyed by the covariance array
        self._cal_cache: tuple[Any, ...] | None = None  # the compiled estimate's calibration vector, by its tuples
        self.counters = dict.fromkeys(_COUNTERS, 0)
        core.counters = self.counters
        if core.recorder is not None:
            core.recorder.epochs.clear()

    def record(self, *, smoother: bool = False) -> ForwardRecord:
        """Start keeping every epoch (for batch outputs; with ``smoother`` also Φ and predicted P)."""
        self._sync()
        s = self.settings
        self._core.recorder = ForwardRecord(
            smoother=smoother,
            n_calibration=s.n_calibration_states,
            n_g_sensitivity=s.n_g_sensitivity_states,
            n_temp=s.n_temp_states,
            n_gm=s.n_gm_states,
        )
        return self._core.recorder

    @property
    def nis_log(self) -> dict[float, float] | None:
        """Set to a dict to collect {capture time: NIS} of every gated vision measurement (evaluation)."""
        return self._core.nis_log

    @nis_log.setter
    def nis_log(self, value: dict[float, float] | None) -> None:
        self._core.nis_log = value

    @property
    def kernels(self) -> str:
        """Numeric kernels in use: ``numpy`` (the reference, :mod:`fusion.filter_math`) or ``numba`` (compiled,
        :mod:`fusion.filter_kernels`; per IMU sample then one call of the steady-sample fast path,
        :mod:`fusion.live_fast`), chosen by ``kernels=`` or ``$RIG_FUSION_KERNELS``. The per-sample filter defaults
        to numpy (compiled ≈ 3× faster per sample, see docs/fusion.md "Speed"): a live service must not stall
        compiling where no kernel cache exists; the offline forward pass (:func:`fusion.offline.fuse_offline`)
        defaults to the compiled one."""
        return self._core.kernels

    @property
    def initialised(self) -> bool:
        """True once the attitude has been initialised."""
        return self._core.st.initialised

    @property
    def state(self) -> FilterState:
        """The filter state at its state time :attr:`state_t_s` (read-only: a live view)."""
        self._sync()
        return self._core.st

    @property
    def state_t_s(self) -> float | None:
        """Time of the filter state, s (behind the newest sample by up to ``delay_horizon_s``)."""
        self._sync()
        return self._core.t

    @property
    def history(self) -> Sequence[HistoryRecord]:
        """The retained history, oldest first, one record per integrated IMU sample (read-only)."""
        self._sync()
        return self._buffer.history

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
    def time_offset_s(self) -> float:
        """Camera-to-IMU time offset estimate t̂_d (s, ``t_imu = t_cam + t_d``; 0 unless estimated)."""
        return self._core.st.td

    @property
    def pending_vision(self) -> int:
        """Vision measurements received but stamped after the filter state's time (applied when it gets there)."""
        return self._buffer.pending

    @property
    def last_vision_t_s(self) -> float | None:
        """Time of the latest vision measurement applied and accepted (or initialising), s, in the outputs'
        clock (vision clock: its capture time; else the filter clock, t_cam + t̂_d)."""
        st = self._core.st
        if st.last_vision_t is None or not self._vision_clock:
            return st.last_vision_t
        return st.last_vision_t - st.td

    def add_imu(
        self, t_s: float, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, temp_c: float | None = None
    ) -> FusedEstimate | None:
        """Add an IMU sample and return the fused estimate at it (None until initialised).

        ``gyro_rad_s`` (3,) body rates as measured (rad/s, FRD); ``accel_m_s2`` (3,) specific force (m/s²);
        ``temp_c`` the sensor temperature (°C; None or NaN: unknown, the last one is held), used by the
        temperature states (``settings.gyro_temp_states``). A sample not later than the previous one is
        counted (``imu_out_of_order``) and ignored (None). The estimate is stamped ``t_s − settings.imu_delay_s``.
        """
        if self._fast_ok:
            return self._add_imu_fast(t_s, gyro_rad_s, accel_m_s2, temp_c, True)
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
        if self._fast_ok:
            self._add_imu_fast(t_s, gyro_rad_s, accel_m_s2, temp_c, False)
            return self._core.st.initialised
        t1 = float(t_s) - self._imu_delay_s
        g1 = _as3(gyro_rad_s, "gyro_rad_s")
        a1 = _as3(accel_m_s2, "accel_m_s2")
        if not math.isfinite(t1):
            raise RigInputError(f"IMU sample time must be finite, got {t_s!r}")
        core = self._core
        newest = self._newest_t
        if newest is not None and t1 <= newest:
            self.counters["imu_out_of_order"] += 1
            return core.st.initialised
        process = self._buffer.process_imu
        if self._horizon_s == 0.0:  # no output predictor: the state is at the newest sample
            self._newest_t, self._newest_g, self._newest_a = t1, g1, a1
            process(t1, g1, a1, temp_c)
            return core.st.initialised
        # Output predictor: q_newest = q_state ⊗ Δq, Δq the product of the queued samples' increments.
        if newest is None:
            dq: Quat = (1.0, 0.0, 0.0, 0.0)
        else:
            pg, pa = self._newest_g, self._newest_a
            fm = (0.5 * (pa[0] + a1[0]), 0.5 * (pa[1] + a1[1]), 0.5 * (pa[2] + a1[2]))
            _, _, _, wx, wy, wz = core.rate_terms(pg, g1, fm)
            dt = t1 - newest
            # dq = quat_exp(ω dt); Δq ← Δq ⊗ dq (written out: every sample)
            vx, vy, vz = wx * dt, wy * dt, wz * dt
            a2 = vx * vx + vy * vy + vz * vz
            if a2 < 1e-12:
                c = 1.0 - a2 / 8.0
                h = 0.5 - a2 / 48.0
            else:
                ang = math.sqrt(a2)
                c = math.cos(0.5 * ang)
                h = math.sin(0.5 * ang) / ang
            dx, dy, dz = h * vx, h * vy, h * vz
            dq = (c, dx, dy, dz)
            w1, x1, y1, z1 = self._dq_window
            self._dq_window = (
                w1 * c - x1 * dx - y1 * dy - z1 * dz,
                w1 * dx + x1 * c + y1 * dz - z1 * dy,
                w1 * dy - x1 * dz + y1 * c + z1 * dx,
                w1 * dz + x1 * dy - y1 * dx + z1 * c,
            )
        self._queue.append((t1, g1, a1, dq, temp_c))
        self._newest_t, self._newest_g, self._newest_a = t1, g1, a1
        limit = t1 - self._horizon_s
        queue = self._queue
        while queue and queue[0][0] <= limit:
            tq, gq, aq, (w1, x1, y1, z1), temp = queue.popleft()
            x1, y1, z1 = -x1, -y1, -z1
            w2, x2, y2, z2 = self._dq_window
            # quat_normalize(quat_mul(conj(dq0), Δq)), written out (every sample)
            qw = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
            qx = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
            qy = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
            qz = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
            nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            if qw < 0.0:
                nq = -nq
            self._dq_window = (qw / nq, qx / nq, qy / nq, qz / nq)
            process(tq, gq, aq, temp)
        return core.st.initialised

    def flush(self) -> None:
        """Integrate every queued IMU sample into the filter state (end of a batch run)."""
        lf = self._fast
        if lf is not None:
            self._sync()
            while lf.queued():
                self._buffer.process_imu(*lf.pop())
            lf.F[lf.pr + 7 : lf.pr + 11] = (1.0, 0.0, 0.0, 0.0)  # (live_kernels.F_DQW)
        while self._queue:
            tq, gq, aq, _, temp = self._queue.popleft()
            self._buffer.process_imu(tq, gq, aq, temp)
        self._dq_window = (1.0, 0.0, 0.0, 0.0)
        if self._core.st.initialised:
            self._core.flush_cov()

    def add_vision(
        self,
        t_s: float,
        q_eb: ArrayLike,
        sigma_rad: ArrayLike | None = None,
        cov_rotvec_rad2: ArrayLike | None = None,
    ) -> UpdateResult:
        """Fuse a vision attitude stamped at its capture time ``t_s`` (s).

        ``q_eb`` (4,) body → earth. Its noise: ``cov_rotvec_rad2`` (3, 3), rad², the covariance of the attitude
        error as a rotation vector in body axes (``q_true = q_eb ⊗ exp(δθ)``; defined at every attitude), else
        ``sigma_rad`` (3,) 1σ of roll, pitch, yaw (mapped to body axes; singular at ±90° pitch), else the
        settings' default. Late (t_s before the latest IMU sample), out-of-order and duplicated measurements are
        handled; see :class:`UpdateResult` for the outcomes.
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
        if cov_rotvec_rad2 is not None:
            C = np.asarray(cov_rotvec_rad2, dtype=np.float64)
            c = C.tolist() if C.shape == (3, 3) else None  # (scalar checks: numpy's per-call cost on 9 values)
            if (
                c is None
                or not all(map(math.isfinite, (*c[0], *c[1], *c[2])))
                or not min(c[0][0], c[1][1], c[2][2]) >= 0.0
            ):
                raise RigInputError(
                    "vision cov_rotvec_rad2 must be a finite (3, 3) covariance (diagonal >= 0), "
                    f"got {cov_rotvec_rad2!r}"
                )
            k = self.settings.vision_sigma_scale**2
            R = 0.5 * k * (C + C.T) + self._eye3 * self.settings.vision_sigma_floor_rad**2
        elif sigma_rad is None:
            R = self._R_vision_default
        else:
            sig = np.asarray(sigma_rad, dtype=np.float64).reshape(-1)
            if sig.shape != (3,):
                raise RigInputError(f"vision sigma_rad must be 3 finite numbers >= 0, got {sigma_rad!r}")
            s0, s1, s2 = sig.tolist()  # (scalar checks and floor: numpy's per-call cost on 3 values)
            if not (math.isfinite(s0) and math.isfinite(s1) and math.isfinite(s2) and min(s0, s1, s2) >= 0.0):
                raise RigInputError(f"vision sigma_rad must be 3 finite numbers >= 0, got {sigma_rad!r}")
            k, lo = self.settings.vision_sigma_scale, self.settings.vision_sigma_floor_rad
            s0, s1, s2 = max(s0 * k, lo), max(s1 * k, lo), max(s2 * k, lo)
            # W⁻¹ (ω = W⁻¹ ė, fusion.filter_math.body_from_euler_matrix) in scalar form: per measurement, the
            # array conversions of fusion.conventions cost more than the filter update
            roll, pitch, _ = euler_from_quat(q)
            sf, cf, st, ct = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
            Winv = np.array([[1.0, 0.0, -st], [0.0, cf, sf * ct], [0.0, -sf, cf * ct]])
            R = (Winv * np.array((s0 * s0, s1 * s1, s2 * s2))) @ Winv.T
        # t_imu = t_cam + t_d: the measurement is applied at IMU time t_cam + t̂_d (the estimate now).
        m = VisionMeasurement(t + self._core.st.td, q, R, t)
        lf = self._fast
        if lf is not None and lf.on:
            # (t̂_d and the outcome's inputs are the fast path's own: t̂_d does not change there)
            res = lf.add_pending(m, self._newest_t, self.settings.max_future_s)
            if res is not None:
                return res
            self._sync()
        return self._buffer.add_vision(m, self._newest_t, self.settings.max_future_s)

    # --- outputs --------------------------------------------------------------------------------------------

    def _p_att(self) -> tuple[list[float], float, float, float, float]:
        """The attitude covariance (row-major 9) plus vision's correlated excess, ``P_θ,td`` (3) and ``σ_td²``:
        derived once per covariance array (the core replaces ``st.P`` by a fresh array whenever it changes, so
        the array's identity keys the cache; likewise the excess tuple's)."""
        st = self._core.st
        P, vx = st.P, self._core.vis_excess
        c = self._p_cache
        if c is None or c[0] is not P or c[1] is not vx:
            # + the variance vision's frame-to-frame correlated error leaves in the estimate (fusion.vision_noise)
            # (nested tolist of the 3×3 view: ravel() of the strided block would copy first)
            r0, r1, r2 = P[:3, :3].tolist()
            p = [r0[0] + vx[0], r0[1], r0[2], r1[0], r1[1] + vx[1], r1[2], r2[0], r2[1], r2[2] + vx[2]]
            c0, c1, c2 = P[:3, -1].tolist() if self._vision_clock else (0.0, 0.0, 0.0)
            c = self._p_cache = (P, vx, p, c0, c1, c2, float(P[-1, -1]))
        return c[2], c[3], c[4], c[5], c[6]

    def _predicted(self) -> tuple[float, Quat, Vec3, list[float], Vec3]:
        """Newest-sample time, attitude, corrected body rate, attitude covariance (row-major 9) and effective gyro
        bias (output predictor)."""
        core = self._core
        st = core.st
        assert self._newest_t is not None
        assert core.t is not None
        q = quat_normalize(quat_mul(st.q, self._dq_window))
        bias = core.effective_bias(self._newest_a)
        rate = core.corrected_rate(self._newest_g, bias)
        p_base, c0, c1, c2, v_td = self._p_att()
        p = p_base.copy()
        lag = self._newest_t - (core.t - st.acc[0])  # P is at the start of the pending block
        if lag > 0.0:
            grow = self._gyro_var_rate * lag
            p[0] += grow
            p[4] += grow
            p[8] += grow
        t = self._output_t()
        if self._vision_clock:
            p = _vision_clock_cov(rate, p, (c0, c1, c2), v_td)
        return t, q, rate, p, bias

    def _output_t(self) -> float:
        """The output's time stamp at the newest sample (s): its IMU time, or in the vision clock ``t − t̂_d`` (exact:
        a relabelling, as imu_delay_s), kept strictly increasing while t̂_d converges."""
        t = self._newest_t
        assert t is not None
        if not self._vision_clock:
            return t
        if self._last_out_key != t:
            key, t = t, t - self._core.st.td
            last = self._last_out_t
            if last is not None and t <= last:
                t = last + 1e-6
            self._last_out_t, self._last_out_key = t, key
            return t
        assert self._last_out_t is not None
        return self._last_out_t

    def estimate(self) -> FusedEstimate | None:
        """The fused estimate at the newest IMU sample (None until initialised)."""
        self._sync()
        core = self._core
        st = core.st
        if not st.initialised or core.t is None:
            return None
        if self._est_compiled:
            return self._estimate_compiled()
        t, qt, wt, p, bias = self._predicted()
        # Scalar forms of fusion.conventions' Euler angles / rates (pinned by tests): numpy's per-call
        # overhead on one sample would cost more than the filter step.
        e = euler_from_quat(qt)
        W = euler_rate_rows(e)
        if W is None:
            r0 = r1 = r2 = s0 = s1 = s2 = math.nan
        else:
            wx, wy, wz = wt
            W0, W1, W2, W3, W4, W5, W6, W7, W8 = W
            r0 = W0 * wx + W1 * wy + W2 * wz
            r1 = W3 * wx + W4 * wy + W5 * wz
            r2 = W6 * wx + W7 * wy + W8 * wz
            p0, p1, p2, p3, p4, p5, p6, p7, p8 = p
            s0 = math.sqrt(
                max(
                    W0 * (W0 * p0 + W1 * p1 + W2 * p2)
                    + W1 * (W0 * p3 + W1 * p4 + W2 * p5)
                    + W2 * (W0 * p6 + W1 * p7 + W2 * p8),
                    0.0,
                )
            )
            s1 = math.sqrt(
                max(
                    W3 * (W3 * p0 + W4 * p1 + W5 * p2)
                    + W4 * (W3 * p3 + W4 * p4 + W5 * p5)
                    + W5 * (W3 * p6 + W4 * p7 + W5 * p8),
                    0.0,
                )
            )
            s2 = math.sqrt(
                max(
                    W6 * (W6 * p0 + W7 * p1 + W8 * p2)
                    + W7 * (W6 * p3 + W7 * p4 + W8 * p5)
                    + W8 * (W6 * p6 + W7 * p7 + W8 * p8),
                    0.0,
                )
            )
        # one array for the vectors and matrices (views into it): one numpy call instead of eight per sample
        v = np.array((*qt, *e, r0, r1, r2, *wt, s0, s1, s2, *bias, *p, *st.C), dtype=np.float64)
        if self._td_out:
            td, td_sigma = st.td, math.sqrt(max(self._p_att()[4], 0.0))
        else:
            td = td_sigma = math.nan
        return _estimate_from_vector(t, v, st.nis, core.output_bits(), td, td_sigma)

    def _estimate_compiled(self) -> FusedEstimate:
        """:meth:`estimate` with its numbers from one compiled call (:mod:`fusion.live_kernels`; equal to the
        Python above to round-off, tests pin them)."""
        core = self._core
        st = core.st
        assert self._newest_t is not None
        assert core.t is not None
        b, m, G, K, C = st.b, st.m, st.G, st.K, st.C
        cal = self._cal_cache
        if cal is None or cal[0] is not b or cal[1] is not m or cal[2] is not G or cal[3] is not K or cal[4] is not C:
            cal = self._cal_cache = (b, m, G, K, C, np.array((*b, *m, *G, *K, *C), dtype=np.float64))
        vx = core.vis_excess
        x = np.array(
            (
                *st.q, *self._dq_window, *self._newest_g, *self._newest_a, st.temp_offset_c, vx[0], vx[1], vx[2],
                self._newest_t - (core.t - st.acc[0]), self._gyro_var_rate, self._vision_clock,
            ),
            dtype=np.float64,
        )  # fmt: skip
        k = self._est_k
        if k is None:
            from fusion import live_kernels

            k = self._est_k = live_kernels.estimator()
        v = np.empty(38)  # (live_kernels.EST_OUT)
        k(x, cal[5], st.P, v)
        if self._td_out:
            td, td_sigma = st.td, math.sqrt(max(float(v[37]), 0.0))
        else:
            td = td_sigma = math.nan
        return _estimate_from_vector(self._output_t(), v, st.nis, core.output_bits(), td, td_sigma)

    # --- the steady-sample fast path (fusion.live_fast) -------------------------------------------------------

    def _sync(self) -> None:
        """Hand the state back from the fast path to the Python objects (no-op without it)."""
        lf = self._fast
        if lf is not None and lf.on:
            lf.exit()
            self._dq_window = lf.dq_window()

    def _add_imu_fast(
        self, t_s: float, gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, temp_c: float | None, want: bool
    ) -> FusedEstimate | None:
        """:meth:`add_imu` (``want``: build the estimate; else :meth:`advance_imu`) through the fast path: the same
        input checks, then one compiled call (more only where the Python takes a sample or a block ends)."""
        t1 = float(t_s) - self._imu_delay_s
        g1 = _as3(gyro_rad_s, "gyro_rad_s")
        a1 = _as3(accel_m_s2, "accel_m_s2")
        if not math.isfinite(t1):
            raise RigInputError(f"IMU sample time must be finite, got {t_s!r}")
        newest = self._newest_t
        if newest is not None and t1 <= newest:
            self.counters["imu_out_of_order"] += 1
            return None
        if temp_c is None:
            tv, tflag = math.nan, 0.0
        else:
            # (queued as a float: what the temperature states read of it, float(temp_c), checked here)
            try:
                if isinstance(temp_c, (str, bytes)):
                    raise TypeError
                tv, tflag = float(temp_c), 1.0
            except (TypeError, ValueError):
                raise RigInputError(f"IMU temp_c must be a number or None, got {temp_c!r}") from None
        lf = self._fast
        if lf is None:
            from fusion.live_fast import LiveFast

            lf = self._fast = LiveFast(self)
        self._newest_t, self._newest_g, self._newest_a = t1, g1, a1
        push = newest is not None
        if not push:
            lf.first(t1, g1, a1, tv, tflag)
        elif lf.I[1] >= lf.Q.shape[0] - 1:  # (live_kernels.I_LEN)
            lf.grow()
        limit = t1 - self._horizon_s
        step = lf.step
        i = lf.out_i
        if i == 256:  # (live_fast._OUT_ROWS)
            lf.new_out_block()
            i = 0
        out = lf.out_rows[i]
        while True:
            if not lf.on:
                lf.enter()
            r = step(lf.x, lf.P, lf.Pn, lf.Q, lf.H, lf.F, lf.I, lf.ci, out, t1, g1[0], g1[1], g1[2], a1[0],
                     a1[1], a1[2], tv, tflag, push, lf.steady, limit)  # fmt: skip
            push = False
            if r >= 8:
                self.counters["imu_samples"] += r >> 3
                lf.dirty = True
            code = r & 7
            if code == 0:  # (live_kernels.R_DONE)
                break
            if code == 2:  # R_SWAP: a covariance block ended
                lf.swap()
            elif code == 3:  # R_FULL: the history rows
                lf.flush_records()
            elif code == 4:  # R_VISION: a sample with a vision update (the state handed back)
                lf.vision_done()
            else:  # R_PYTHON: the queue's head is for the Python filter
                lf.exit()
                self._buffer.process_imu(*lf.pop())
        if not want:
            return None
        if not lf.steady:
            return self.estimate()
        lf.out_i = i + 1  # (the estimate's arrays are views of its row)
        vq, ve, vr, vw, vs, vb, vP, vC = lf.out_views
        st = self._core.st
        if self._td_out:
            td, td_sigma = st.td, math.sqrt(max(float(out[37]), 0.0))
        else:
            td = td_sigma = math.nan
        return fused_estimate_from_fields(
            {
                "t_s": self._output_t(),
                "q_eb": vq[i],
                "euler_rad": ve[i],
                "euler_rate_rad_s": vr[i],
                "body_rate_rad_s": vw[i],
                "sigma_rad": vs[i],
                "gyro_bias_rad_s": vb[i],
                "nis": st.nis,
                "flags": FusionFlags.from_bits(int(out[38])),
                "gyro_correction": vC[i],
                "cov_rotvec_rad2": vP[i],
                "time_offset_s": td,
                "time_offset_sigma_s": td_sigma,
            }
        )

    def _time_offset(self) -> dict[str, float]:
        st = self._core.st
        if not self.settings.time_offset_state:
            return {}
        return {"time_offset_s": st.td, "time_offset_sigma_s": math.sqrt(max(float(st.P[-1, -1]), 0.0))}

    def raw_state(self) -> tuple[float | None, Quat, Vec3, FloatArray, Vec3, int]:
        """Cheap accessor for batch evaluation, at the newest sample: ``(t_s, q_eb, body_rate_rad_s,
        P_att (3, 3), effective gyro bias, flag bits)``; ``t_s`` is None until initialised."""
        self._sync()
        core = self._core
        st = core.st
        if not st.initialised or core.t is None:
            return None, st.q, (math.nan,) * 3, np.full((3, 3), math.nan), st.b, core.output_bits()
        t, q, rate, p, bias = self._predicted()
        return t, q, rate, np.array(p, dtype=np.float64).reshape(3, 3), bias, core.output_bits()

    def snapshot(self) -> dict[str, Any]:
        """State, settings and counters as plain data (for a queryable / health message)."""
        est = self.estimate()
        core = self._core
        st = core.st
        return {
            "t_s": self._newest_t,
            "state_t_s": core.t,
            "initialised": st.initialised,
            "q_eb": list(st.q),
            "euler_deg": None if est is None else np.rad2deg(est.euler_rad).tolist(),
            "sigma_deg": (
                None
                if est is None or not np.all(np.isfinite(est.sigma_rad))
                else np.rad2deg(est.sigma_rad).tolist()
            ),
            "cov_rotvec_rad2": None if est is None else est.cov_rotvec_rad2.tolist(),
            "gyro_bias_rad_s": list(st.b),
            "gyro_bias_sigma_rad_s": np.sqrt(np.diag(st.P)[3:6]).tolist(),
            "gyro_correction": core.c_matrix().tolist(),
            "gyro_temp_coeff_rad_s_per_c": list(st.K) if self.settings.n_temp_states else None,
            "temp_ref_c": core.temp_ref_c,
            "time_offset_s": self._time_offset().get("time_offset_s"),
            "time_offset_sigma_s": self._time_offset().get("time_offset_sigma_s"),
            "nis": None if math.isnan(st.nis) else st.nis,
            "flags": None if est is None else {f.name: getattr(est.flags, f.name) for f in fields(est.flags)},
            "pending_vision": self.pending_vision,
            "history_samples": len(self._buffer.history),
            "queued_imu_samples": len(self._queue) if self._fast is None else self._fast.queued(),
            "counters": dict(self.counters),
            "settings": self.settings.to_dict(),
        }
