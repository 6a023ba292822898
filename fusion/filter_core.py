"""The error-state core of the fusion filter: propagation, updates, injection and initialisation on a
:class:`~fusion.filter_state.FilterState`.

This is the one place that edits the state and its covariance (the delay buffer around it only saves and
restores whole states); the numeric kernels are in :mod:`fusion.filter_math`. The model and the equations are
described in :mod:`fusion.ekf`.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Reversible

import numpy as np

from fusion.conventions import GRAVITY_M_S2, quaternion_from_euler
from fusion.filter_math import (
    FloatArray,
    Quat,
    body_from_euler_matrix,
    joseph_update_att,
    propagate_cov,
    quat_exp,
    quat_log,
    quat_mul,
    quat_normalize,
    reset_attitude_cov,
    rot_matrix_rows,
    transition_rows,
)
from fusion.filter_records import FLAG_BITS, Epoch, ForwardRecord, VisionMeasurement
from fusion.filter_settings import FilterSettings, resolve_kernels
from fusion.filter_state import EMPTY_BLOCK, IDENTITY_C, FilterState, HistoryRecord, Vec3
from fusion.vision_noise import correlated_excess_variance, frame_correlation

__all__ = ["COV_BLOCK_TOL_S", "ErrorStateCore"]

COV_BLOCK_TOL_S = 1e-9
"""A covariance block within this of ``covariance_interval_s`` (s) is complete (float sums of whole intervals)."""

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

_STATUS_COUNTER: dict[str, str] = {
    "accepted": "vision_accepted",
    "rejected": "vision_rejected",
    "initialised": "initialisations",
    "reinitialised": "reinitialisations",
}


class ErrorStateCore:
    """State and covariance of the filter at its state time ``t`` (the latest integrated IMU sample).

    ``counters`` is the filter's counter dict (shared, updated here). ``replaying`` is set by the delay
    buffer while it re-propagates after a rewind (events then are not counted twice).
    """

    def __init__(self, settings: FilterSettings, counters: dict[str, int], kernels: str | None = None) -> None:
        self.settings = s = settings
        self.kernels = resolve_kernels(kernels, default="numpy")
        """``numba`` (compiled kernels, :mod:`fusion.filter_kernels`) or ``numpy`` (the reference; the default of
        the per-sample filter: see :class:`fusion.ekf.AttitudeFilter`)."""
        if self.kernels == "numba":
            from fusion import filter_kernels as k

            self._k_propagate, self._k_joseph, self._k_reset = (
                k.propagate_cov,
                k.joseph_update_att,
                k.reset_attitude_cov,
            )
        else:
            self._k_propagate, self._k_joseph, self._k_reset = propagate_cov, joseph_update_att, reset_attitude_cov
        self.counters = counters
        self._n = s.n_states
        self._nc = s.n_calibration_states
        self._ng = s.n_g_sensitivity_states
        self._nk = s.n_temp_states
        self._nm = s.n_gm_states
        self._om = 6 + self._nc + self._ng + self._nk  # first Gauss–Markov bias state
        self._ntd = s.n_time_offset_states  # 1: the time offset t_d is the last error state
        self._td_max_s = s.time_offset_max_s
        self._td_min_rate2 = s.time_offset_min_rate_rad_s**2
        self._gm_tau_s = s.gyro_bias_gm_time_s
        self._gm_var = s.gyro_bias_gm_sigma_rad_s**2
        self._eye = np.eye(self._n)
        q_diag = [s.gyro_noise_density_rad_s_rthz**2] * 3 + [s.gyro_bias_rw_rad_s2_rthz**2] * 3
        q_diag += [s.calibration_rw_rthz**2] * self._nc
        q_diag += [(0.1 * s.calibration_rw_rthz * s.g_sensitivity_sigma_rad_s_per_m_s2) ** 2] * self._ng
        q_diag += [(0.1 * s.calibration_rw_rthz * s.gyro_temp_coeff_sigma_rad_s_per_c) ** 2] * self._nk
        # Gauss–Markov: ṁ = −m/τ + w, E[w²] = 2σ²/τ (stationary variance σ²; added as (1 − φ²)σ² per step).
        q_diag += [0.0] * self._nm
        q_diag += [s.time_offset_rw_s_rthz**2] * self._ntd
        self._q_diag_rate = np.array(q_diag)
        """Process noise density per error state when the temperature is modelled for the interval."""
        self._q_diag_rate_hold = self._q_diag_rate.copy()
        """... and where it is not (no temperature states, or a sample without temp_c): the bias random walk
        includes the temperature drift's random-walk equivalent."""
        self._q_diag_rate_hold[3:6] += s.gyro_temp_drift_rw_rad_s2_rthz**2
        if not self._nk:
            self._q_diag_rate = self._q_diag_rate_hold
        # A block is complete once Σdt reaches the interval less 1 ns: Σdt of whole IMU intervals equals the
        # interval exactly in real arithmetic (10 × 1 ms), and the float sum's last bit would otherwise decide
        # whether the block ends at this sample or the next (a one-ulp change of imu_delay_s moved every later
        # block and the start-up covariance by ~0.1 %).
        self._cov_interval_s = s.covariance_interval_s - COV_BLOCK_TOL_S
        self._T = np.zeros((3, self._n))  # scratch: the attitude rows of the error transition
        self._gate_vision = s.vision_gate_nis
        self._gate_gravity = s.gravity_gate_nis
        self._R_grav = np.eye(3) * s.gravity_sigma_m_s2**2
        self._arm = s.lever_arm_b_m
        self._use_arm = any(v != 0.0 for v in self._arm)
        # Settings read at every IMU sample, as plain attributes (a frozen dataclass's are slower to reach).
        self._max_gap_s = s.max_imu_gap_s
        self._grav_on = s.gravity_enabled
        self._grav_ivl_s = s.gravity_interval_s
        self._grav_with_vision = s.gravity_with_vision
        self._vision_timeout_s = s.vision_timeout_s
        self.recorder: ForwardRecord | None = None
        """Forward record being kept (offline outputs, smoother), or None."""
        self.nis_log: dict[float, float] | None = None
        """A dict collecting {capture time: NIS} of every gated vision measurement, or None."""
        self.replaying = False
        self.reset()

    def reset(self) -> None:
        """Back to the uninitialised state before any sample."""
        s = self.settings
        self.st = FilterState(P=self.prior_cov(np.eye(3) * s.vision_sigma_rad**2))
        """The live state (at time :attr:`t`)."""
        self.t: float | None = None
        """State time, s (None before the first IMU sample)."""
        self.g: Vec3 = (0.0, 0.0, 0.0)
        """Raw gyro sample at :attr:`t`."""
        self.a: Vec3 = (0.0, 0.0, -GRAVITY_M_S2)
        """Raw accelerometer sample at :attr:`t`."""
        self.t_first: float | None = None
        self.temp_ref_c: float | None = None  # T_ref: the first sample temperature seen (temperature states)
        self.temp_in: float | None = None  # temperature of the latest processed sample as given (history)
        self.bits = 0  # event bits of the current sample interval
        self._gap_var_rate = 0.0
        self.vis_excess: tuple[float, ...] = (0.0,) * 6
        """Attitude variance (rad², body x, y, z: forward, then smoothed) that vision's correlated error adds to
        the filter's own (:mod:`fusion.vision_noise`), as of the latest accepted vision update."""

    # --- samples and records ------------------------------------------------------------------------------

    def first_sample(self, t1: float, g1: Vec3, a1: Vec3, temp_c: float | None) -> None:
        """Take the first IMU sample (the state starts there)."""
        self.t = self.t_first = t1
        self.g, self.a = g1, a1
        self.temp_in = temp_c
        self.set_temperature(temp_c)

    def restore(self, rec: HistoryRecord) -> None:
        """Back to a history entry (the entry itself stays valid)."""
        self.t, self.g, self.a = rec.t_s, rec.gyro_rad_s, rec.accel_m_s2
        self.st = rec.state.copy()

    def set_temperature(self, temp_c: float | None) -> None:
        """Sample temperature → ``dT`` (T − T_ref; T_ref = the first one) or hold the last (None / NaN)."""
        if not self._nk:
            return
        st = self.st
        if temp_c is None or not math.isfinite(temp_c):
            st.temp_hold = True
            return
        if self.temp_ref_c is None:
            self.temp_ref_c = float(temp_c)
        st.temp_offset_c = float(temp_c) - self.temp_ref_c
        st.temp_hold = False

    # --- one IMU interval -----------------------------------------------------------------------------------

    def advance(
        self,
        t1: float,
        g1: Vec3,
        a1: Vec3,
        meas: list[VisionMeasurement],
        temp_c: float | None,
        history: Reversible[HistoryRecord],
    ) -> None:
        """Integrate the interval (t, t1] with the measurements stamped inside it, up to sample t1.

        The interval uses the temperature of its end sample ``temp_c`` (°C; None: the last one held);
        ``history`` (newest last) serves the accelerometer initialisation's window.
        """
        assert self.t is not None
        st = self.st
        self.temp_in = temp_c
        if self._nk:
            self.set_temperature(temp_c)
        t0, g0, a0 = self.t, self.g, self.a
        span = t1 - t0
        # Mean specific force over the interval, for the g-sensitivity term G f.
        fm = (0.5 * (a0[0] + a1[0]), 0.5 * (a0[1] + a1[1]), 0.5 * (a0[2] + a1[2]))
        self.bits = 0
        gap = span > self._max_gap_s
        rec = self.recorder
        exact = gap or (rec is not None and rec.smoother)
        if exact and st.acc[0] > 0.0:
            self.flush_cov()
        self._gap_var_rate = 0.0
        if gap:
            self.bits |= _GAP
            if not self.replaying:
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
        if not meas and not exact and st.initialised:
            # The common case (no measurement inside the interval): one rate and one increment serve the
            # nominal attitude and the covariance block.
            # (quat_exp, quat_mul, quat_normalize and _accumulate written out: this runs at every IMU sample)
            ux, uy, uz, wx, wy, wz = self.rate_terms(g0, g1, fm)
            vx, vy, vz = wx * span, wy * span, wz * span
            a2 = vx * vx + vy * vy + vz * vz
            if a2 < 1e-12:
                c = 1.0 - a2 / 8.0
                h = 0.5 - a2 / 48.0
            else:
                ang = math.sqrt(a2)
                c = math.cos(0.5 * ang)
                h = math.sin(0.5 * ang) / ang
            dx, dy, dz = h * vx, h * vy, h * vz
            w1, x1, y1, z1 = st.q
            qw = w1 * c - x1 * dx - y1 * dy - z1 * dz
            qx = w1 * dx + x1 * c + y1 * dz - z1 * dy
            qy = w1 * dy - x1 * dz + y1 * c + z1 * dx
            qz = w1 * dz + x1 * dy - y1 * dx + z1 * c
            nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            if qw < 0.0:
                nq = -nq
            st.q = (qw / nq, qx / nq, qy / nq, qz / nq)
            n, sux, suy, suz, sfx, sfy, sfz, (w1, x1, y1, z1) = st.acc
            n += span
            st.acc = (
                n,
                sux + ux * span,
                suy + uy * span,
                suz + uz * span,
                sfx + fm[0] * span,
                sfy + fm[1] * span,
                sfz + fm[2] * span,
                (
                    w1 * c - x1 * dx - y1 * dy - z1 * dz,
                    w1 * dx + x1 * c + y1 * dz - z1 * dy,
                    w1 * dy - x1 * dz + y1 * c + z1 * dx,
                    w1 * dz + x1 * dy - y1 * dx + z1 * c,
                ),
            )
            if n >= self._cov_interval_s:
                self.flush_cov()
            tc = tcov = t1
        for m in meas:
            f = (m.t - t0) / span
            gm = (g0[0] + f * (g1[0] - g0[0]), g0[1] + f * (g1[1] - g0[1]), g0[2] + f * (g1[2] - g0[2]))
            if st.initialised and m.t > tc:
                if exact:
                    self._propagate_cov(tc, gc, m.t, gm, fm)
                self._propagate_nominal(tc, gc, m.t, gm, fm)
            was_init = st.initialised
            tc, gc = m.t, gm
            if was_init and not exact:
                self.flush_cov()
            if self._ntd:
                _, _, _, wx, wy, wz = self.rate_terms(gm, gm, fm)
                self._vision(m, (wx, wy, wz))
            else:
                self._vision(m)
            if exact or not was_init:
                tcov, gcov = tc, gc
        grav_due = False
        if st.initialised:
            if t1 > tc:
                self._propagate_nominal(tc, gc, t1, g1, fm)
            if t1 > tcov:
                if exact:
                    self._propagate_cov(tcov, gcov, t1, g1, fm)
                else:
                    self._accumulate_cov(tcov, gcov, t1, g1, fm)
            ivl = self._grav_ivl_s
            grav_due = self._grav_on and math.floor(t1 / ivl) != math.floor(t0 / ivl)
            if grav_due and not self._grav_with_vision and st.last_vision_t is not None:
                grav_due = t1 - st.last_vision_t > self._vision_timeout_s
        self.t, self.g, self.a = t1, g1, a1
        if st.initialised:
            if grav_due:
                self.flush_cov()
                self._gravity(t0, g0, t1, g1, a1)
        else:
            self._maybe_accel_init(t1, history)
        if rec is not None:
            ep = rec.epochs[-1] if rec.epochs and rec.epochs[-1].t == t1 else None
            if ep is None:
                ep = Epoch(t1)
                rec.epochs.append(ep)
            self._fill_epoch(ep)
            ep.sample = True
            ep.gyro = g1
            ep.accel = a1
            ep.dT = st.temp_offset_c
            ep.nis = st.nis
            ep.bits = self.output_bits()

    # --- outputs --------------------------------------------------------------------------------------------

    def output_bits(self) -> int:
        """Flag bits (:data:`~fusion.filter_records.FLAG_BITS`) of the state at :attr:`t`."""
        bits = self.bits
        st = self.st
        if not st.initialised or self.t is None:
            return bits & ~_INIT
        t = self.t
        bits |= _INIT
        s = self.settings
        if st.last_vision_t is not None and t - st.last_vision_t <= s.vision_timeout_s:
            bits |= _VIS_OK
        else:
            bits |= _COAST
        if st.last_gravity_t is not None and t - st.last_gravity_t <= 2.0 * s.gravity_interval_s:
            bits |= _GRAV
        if st.rej_count > 0:
            bits |= _VIS_REJ
        if st.yaw_unobserved:
            bits |= _YAW_UNOBS
        return bits

    def effective_bias(self, f: Vec3) -> Vec3:
        """Gyro offset at specific force ``f``: ``b + m + G f + K dT`` (the g-sensitivity is not separable from
        the bias at a constant attitude, so this is the meaningful "bias" output)."""
        st = self.st
        b, G, K, d, m = st.b, st.G, st.K, st.temp_offset_c, st.m
        return (
            b[0] + m[0] + G[0] * f[0] + G[1] * f[1] + G[2] * f[2] + K[0] * d,
            b[1] + m[1] + G[3] * f[0] + G[4] * f[1] + G[5] * f[2] + K[1] * d,
            b[2] + m[2] + G[6] * f[0] + G[7] * f[1] + G[8] * f[2] + K[2] * d,
        )

    def body_rate(self, g: Vec3, f: Vec3) -> Vec3:
        """Corrected body rate ``C (g − b − G f)`` of a raw gyro ``g`` and accelerometer ``f`` sample."""
        return self.corrected_rate(g, self.effective_bias(f))

    def corrected_rate(self, g: Vec3, b: Vec3) -> Vec3:
        """Corrected body rate ``C (g − b)`` of a raw gyro sample ``g`` and an effective bias ``b``
        (:meth:`effective_bias`)."""
        C = self.st.C
        ux, uy, uz = g[0] - b[0], g[1] - b[1], g[2] - b[2]
        return (
            C[0] * ux + C[1] * uy + C[2] * uz,
            C[3] * ux + C[4] * uy + C[5] * uz,
            C[6] * ux + C[7] * uy + C[8] * uz,
        )

    def c_matrix(self) -> FloatArray:
        """The gyro correction matrix C (3, 3)."""
        return np.array(self.st.C, dtype=np.float64).reshape(3, 3)

    # --- propagation ----------------------------------------------------------------------------------------

    def rate_terms(self, ga: Vec3, gb: Vec3, fm: Vec3) -> tuple[float, float, float, float, float, float]:
        """``u = (g_a + g_b)/2 − b − m − G f − K dT`` and ``ω = C u`` for one propagation step."""
        st = self.st
        b, C = st.b, st.C
        ux = 0.5 * (ga[0] + gb[0]) - b[0]
        uy = 0.5 * (ga[1] + gb[1]) - b[1]
        uz = 0.5 * (ga[2] + gb[2]) - b[2]
        if self._ng:
            G = st.G
            ux -= G[0] * fm[0] + G[1] * fm[1] + G[2] * fm[2]
            uy -= G[3] * fm[0] + G[4] * fm[1] + G[5] * fm[2]
            uz -= G[6] * fm[0] + G[7] * fm[1] + G[8] * fm[2]
        if self._nk:
            K, d = st.K, st.temp_offset_c
            ux -= K[0] * d
            uy -= K[1] * d
            uz -= K[2] * d
        if self._nm:
            m = st.m
            ux -= m[0]
            uy -= m[1]
            uz -= m[2]
        wx = C[0] * ux + C[1] * uy + C[2] * uz
        wy = C[3] * ux + C[4] * uy + C[5] * uz
        wz = C[6] * ux + C[7] * uy + C[8] * uz
        return ux, uy, uz, wx, wy, wz

    def _propagate_nominal(self, ta: float, ga: Vec3, tb: float, gb: Vec3, fm: Vec3) -> None:
        """Nominal attitude from ``ta`` to ``tb`` with the trapezoidal corrected rate: q ← q ⊗ exp(ω dt)."""
        dt = tb - ta
        _, _, _, wx, wy, wz = self.rate_terms(ga, gb, fm)
        st = self.st
        st.q = quat_normalize(quat_mul(st.q, quat_exp(wx * dt, wy * dt, wz * dt)))

    def _propagate_cov(self, ta: float, ga: Vec3, tb: float, gb: Vec3, fm: Vec3) -> None:
        """Covariance from ``ta`` to ``tb`` (one IMU interval or part of it), recorded for the smoother."""
        dt = tb - ta
        ux, uy, uz, wx, wy, wz = self.rate_terms(ga, gb, fm)
        self._cov_step(dt, (ux, uy, uz), quat_exp(wx * dt, wy * dt, wz * dt), fm, self._gap_var_rate)
        rec = self.recorder
        if rec is not None and rec.smoother:
            Phi = self._eye.copy()
            Phi[:3] = self._T
            if self._nm:
                o = self._om
                Phi[o : o + 3, o : o + 3] *= math.exp(-dt / self._gm_tau_s)  # the 3 GM states only, not t_d
            ep = Epoch(tb)
            ep.Phi = Phi
            ep.P_pred = self.st.P
            rec.epochs.append(ep)
            self._fill_epoch(ep)

    def _accumulate_cov(self, ta: float, ga: Vec3, tb: float, gb: Vec3, fm: Vec3) -> None:
        """Add the interval (ta, tb] to the pending covariance block; propagate when the block is long enough.

        The block keeps Σdt, Σu·dt, Σf·dt and the product of the rotation increments, and is propagated as
        one step with its mean u and f (the transition a 1/Σdt-rate IMU would give: the error frame's
        rotation inside the block is neglected in the bias/calibration columns, ≤ |ω|·Σdt/2 relative).
        """
        dt = tb - ta
        ux, uy, uz, wx, wy, wz = self.rate_terms(ga, gb, fm)
        self._accumulate(dt, ux, uy, uz, fm, quat_exp(wx * dt, wy * dt, wz * dt))

    def _accumulate(self, dt: float, ux: float, uy: float, uz: float, fm: Vec3, dq_step: Quat) -> None:
        st = self.st
        n, sux, suy, suz, sfx, sfy, sfz, dq = st.acc
        n += dt
        st.acc = (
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
            self.flush_cov()

    def flush_cov(self) -> None:
        """Propagate the covariance over the pending block (no-op when empty)."""
        st = self.st
        n, sux, suy, suz, sfx, sfy, sfz, dq = st.acc
        if n <= 0.0:
            return
        k = 1.0 / n
        st.acc = EMPTY_BLOCK
        self._cov_step(n, (sux * k, suy * k, suz * k), quat_normalize(dq), (sfx * k, sfy * k, sfz * k), 0.0)

    def _cov_step(self, dt: float, u: Vec3, q_rot: Quat, fm: Vec3, gap_var_rate: float) -> None:
        """P ← Φ P Φᵀ + Q dt over ``dt`` with the closed-form error transition.

        ``u`` = mean bias-corrected raw rate ``ω_meas − b − G f``, ``q_rot`` the nominal rotation over dt
        (exp(ω dt)), ``fm`` the mean specific force, ``gap_var_rate`` extra attitude variance per second.
        """
        st = self.st
        T = self._T
        r = rot_matrix_rows(q_rot)
        transition_rows(T, r, st.C, u, fm, st.temp_offset_c, dt, self._nc, self._ng, self._nk, self._nm, self._ntd)
        q_diag = self._q_diag_rate_hold if st.temp_hold else self._q_diag_rate
        if self._nm:
            phi = math.exp(-dt / self._gm_tau_s)
            st.P = self._k_propagate(st.P, T, q_diag, dt, gap_var_rate, self._om, phi, self._gm_var)
            m = st.m
            st.m = (m[0] * phi, m[1] * phi, m[2] * phi)  # the Gauss–Markov estimate decays as its covariance
        else:
            st.P = self._k_propagate(st.P, T, q_diag, dt, gap_var_rate, 0, 1.0, 0.0)

    def _fill_epoch(self, ep: Epoch) -> None:
        st = self.st
        ep.q, ep.b, ep.C, ep.G, ep.K, ep.m, ep.P = st.q, st.b, st.C, st.G, st.K, st.m, st.P
        ep.vx = self.vis_excess
        ep.td = st.td

    # --- updates --------------------------------------------------------------------------------------------

    def _kalman_update(
        self,
        z: FloatArray,
        R: FloatArray,
        H3: FloatArray | None,
        gate: float,
        h_td: FloatArray | None = None,
        update_td: bool = True,
    ) -> tuple[bool, float]:
        """Joseph-form update of the (zero) error state with ``H = [H3 0 h_td]`` (``H3`` None: identity;
        ``h_td`` the time-offset column, None: zero).

        :func:`~fusion.filter_math.joseph_update_att` — filterpy's ``KalmanFilter.update`` restricted to
        measurements of the attitude error (and the time offset) only (tests pin the two to round-off).
        Rejected (NIS > gate) → the prior covariance is kept. Accepted → the error is injected into the
        nominal state and reset; P is symmetrised (round-off of the update's products).
        """
        st = self.st
        dx, P_post, nis = self._k_joseph(st.P, z, R, H3, h_td, update_last=update_td or h_td is None)
        if not nis <= gate or P_post is None:  # also rejects NaN
            return False, nis
        P_post += P_post.T
        P_post *= 0.5
        st.P = P_post
        self._inject(dx)
        return True, nis

    def _inject(self, dx: FloatArray) -> None:
        """Multiplicative injection ``q ← q ⊗ exp(δθ)``, additive for the other states; then the reset."""
        st = self.st
        d = dx.tolist()
        dth = (d[0], d[1], d[2])
        st.q = quat_normalize(quat_mul(st.q, quat_exp(*dth)))
        b = st.b
        st.b = (b[0] + d[3], b[1] + d[4], b[2] + d[5])
        nc = self._nc
        if nc == 9:
            st.C = tuple(map(operator.add, st.C, d[6:15]))
        elif nc == 3:
            Cl = list(st.C)
            Cl[0] += d[6]
            Cl[4] += d[7]
            Cl[8] += d[8]
            st.C = tuple(Cl)
        if self._ng:
            o = 6 + nc
            st.G = tuple(map(operator.add, st.G, d[o : o + 9]))
        if self._nk:
            o = 6 + nc + self._ng
            K = st.K
            st.K = (K[0] + d[o], K[1] + d[o + 1], K[2] + d[o + 2])
        if self._nm:
            o = self._om
            m = st.m
            st.m = (m[0] + d[o], m[1] + d[o + 1], m[2] + d[o + 2])
        if self._ntd:
            lim = self._td_max_s
            st.td = min(max(st.td + d[-1], -lim), lim)
        # st.P is the fresh array the update just made (the history holds earlier ones): reset in place.
        self._k_reset(st.P, dth)
        rec = self.recorder
        if rec is not None and rec.smoother and rec.epochs:
            ep = rec.epochs[-1]
            ep.dx = dx if ep.dx is None else ep.dx + dx
            self._fill_epoch(ep)

    def _set_status(self, m: VisionMeasurement, status: str) -> None:
        """Record a measurement's outcome; counters follow its latest outcome (a rewind may change it)."""
        c = self.counters
        if m.counted:
            c[_STATUS_COUNTER[m.status]] -= 1
        c[_STATUS_COUNTER[status]] += 1
        m.counted = True
        m.status = status

    def _vision(self, m: VisionMeasurement, w_b: Vec3 = (0.0, 0.0, 0.0)) -> None:
        """Apply vision measurement ``m`` at the current nominal time (== m.t = t_cam + t̂_d); ``w_b`` the
        corrected body rate there (rad/s: the time-offset column of H)."""
        s = self.settings
        st = self.st
        if not st.initialised:
            self._init_attitude(m.t, m.q, m.R, keep_calibration=False)
            self._couple_time_offset(w_b)
            self._set_status(m, "initialised")
            st.last_vision_t = m.t
            return
        if st.yaw_unobserved:
            # Initialised from accelerometer tilt with an assumed yaw: take the first vision attitude whole.
            self._init_attitude(m.t, m.q, m.R, keep_calibration=True)
            self._couple_time_offset(w_b)
            st.yaw_unobserved = False
            self._set_status(m, "reinitialised")
            st.last_vision_t = m.t
            self.bits |= _REINIT
            return
        q = st.q
        qe = quat_mul((q[0], -q[1], -q[2], -q[3]), m.q)
        z = np.array(quat_log(qe))
        p_prior = (float(st.P[0, 0]), float(st.P[1, 1]), float(st.P[2, 2]))
        last_t = st.last_vision_t
        if self._ntd:
            # z ≈ δθ + ω̂ δt_d (q_vis = q(t_cam + t_d) ≈ q(t_cam + t̂_d) ⊗ exp(ω δt_d)); while still, t_d is
            # unobservable and left alone.
            h_td = np.array(w_b)
            moving = w_b[0] * w_b[0] + w_b[1] * w_b[1] + w_b[2] * w_b[2] >= self._td_min_rate2
            ok, nis = self._kalman_update(z, m.R, None, self._gate_vision, h_td, moving)
        else:
            ok, nis = self._kalman_update(z, m.R, None, self._gate_vision)
        if ok:
            self._note_correlated_error(m, p_prior, last_t)
        m.nis = nis
        st.nis = nis
        if self.nis_log is not None:
            self.nis_log[m.t_cam] = nis
        if ok:
            st.accepted_since_init += 1
            self._set_status(m, "accepted")
            st.last_vision_t = m.t
            st.rej_since_t = None
            st.rej_count = 0
            return
        self.bits |= _VIS_REJ
        if st.rej_since_t is None:
            st.rej_since_t = m.t
        st.rej_count += 1
        if st.accepted_since_init < s.init_confirm_updates and st.rej_count >= s.init_confirm_rejections:
            # The attitude came from one measurement that the next ones contradict (an outlier, most
            # likely): start again from the latest one instead of waiting reinit_after_s.
            self._reinitialise(m, w_b, reopen=False)
            return
        if st.rej_count >= s.reinit_min_rejections and m.t - st.rej_since_t >= s.reinit_after_s:
            # Vision has disagreed for too long: trust it again (the IMU-propagated attitude has diverged).
            self._reinitialise(m, w_b, reopen=True)
            return
        self._set_status(m, "rejected")

    def _reinitialise(self, m: VisionMeasurement, w_b: Vec3, *, reopen: bool) -> None:
        """Attitude again from ``m`` (calibration kept; ``reopen``: its covariance re-opened to the prior)."""
        st = self.st
        self._init_attitude(m.t, m.q, m.R, keep_calibration=True, reopen=reopen)
        self._couple_time_offset(w_b)
        self._set_status(m, "reinitialised")
        st.last_vision_t = m.t
        st.rej_since_t = None
        st.rej_count = 0
        self.bits |= _REINIT

    def _note_correlated_error(self, m: VisionMeasurement, p_prior: Vec3, last_t: float | None) -> None:
        """The variance vision's correlated error adds to the estimate (:mod:`fusion.vision_noise`): per body
        axis ``ρ R_ii (g − g0)`` at this update's gain ``K_i = P⁻_ii / (P⁻_ii + R_ii)`` and frame interval."""
        rho = self.settings.vision_correlated_fraction
        if rho <= 0.0 or last_t is None or not m.t > last_t:
            return
        phi = frame_correlation(m.t - last_t, self.settings.vision_correlation_time_s)
        fwd, smo = [], []
        for i in range(3):
            r = float(m.R[i, i])
            gf, gs = correlated_excess_variance(p_prior[i] / (p_prior[i] + r), phi)
            fwd.append(rho * r * gf)
            smo.append(rho * r * gs)
        self.vis_excess = (*fwd, *smo)

    def _gravity(self, t0: float, g0: Vec3, t1: float, g1: Vec3, a1: Vec3) -> None:
        """Gravity (roll/pitch) update from the accelerometer sample at t1, lever-arm compensated."""
        s = self.settings
        w1 = self.body_rate(g1, a1)
        fx, fy, fz = a1
        if self._use_arm:
            w0 = self.body_rate(g0, a1)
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
            if not self.replaying:
                self.counters["gravity_skipped"] += 1
            return
        r9 = rot_matrix_rows(self.st.q)
        # f̂ = R(q)ᵀ (−g_e): minus g times the third row of R.
        px, py, pz = -GRAVITY_M_S2 * r9[6], -GRAVITY_M_S2 * r9[7], -GRAVITY_M_S2 * r9[8]
        z = np.array([fx - px, fy - py, fz - pz])
        H3 = np.array([[0.0, -pz, py], [pz, 0.0, -px], [-py, px, 0.0]])
        ok, _nis = self._kalman_update(z, self._R_grav, H3, self._gate_gravity)
        if ok:
            self.st.last_gravity_t = t1
        if not self.replaying:
            self.counters["gravity_accepted" if ok else "gravity_rejected"] += 1

    # --- initialisation -------------------------------------------------------------------------------------

    def prior_cov(self, P_att: FloatArray) -> FloatArray:
        """Prior covariance (n, n): ``P_att`` (3, 3) on the attitude, the settings' priors elsewhere."""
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
        d += [s.time_offset_sigma_s**2] * self._ntd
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
        self.flush_cov()
        st = self.st
        st.q = q
        if keep_calibration and reopen:
            P = self.prior_cov(P_att)
            k = self.settings.reinit_bias_inflation**2
            P[3:6, 3:6] *= k
            if self._ntd:  # the time offset is no gyro error: keep what is known of it
                P[-1, -1] = st.P[-1, -1]
        elif keep_calibration:
            P = st.P.copy()
            P[:3, :] = 0.0
            P[:, :3] = 0.0
            P[:3, :3] = P_att
        else:
            st.b = (0.0, 0.0, 0.0)
            st.C = IDENTITY_C
            st.G = (0.0,) * 9
            st.K = (0.0, 0.0, 0.0)
            st.m = (0.0, 0.0, 0.0)
            st.td = 0.0
            P = self.prior_cov(P_att)
        st.P = P
        st.initialised = True
        st.yaw_unobserved = False
        st.accepted_since_init = 0
        rec = self.recorder
        if rec is not None:
            if rec.epochs and rec.epochs[-1].t == t:
                ep = rec.epochs[-1]
            else:
                ep = Epoch(t)
                rec.epochs.append(ep)
            ep.brk = True
            ep.Phi = ep.P_pred = ep.dx = None
            self._fill_epoch(ep)

    def _couple_time_offset(self, w_b: Vec3) -> None:
        """After an attitude (re-)initialisation from a vision measurement at ``t_cam + t̂_d`` with body rate
        ``w_b`` (rad/s): its error is ``δθ = −ω δt_d − v``, so ``P_θθ += σ_td² ω ωᵀ``, ``P_θ,td = −ω σ_td²``
        (without this, the attitude taken from a measurement a time offset away would look far more certain
        than it is)."""
        if not self._ntd:
            return
        P = self.st.P
        w = np.array(w_b)
        v = float(P[-1, -1])
        P[:3, :3] += v * np.outer(w, w)
        P[:3, -1] = -v * w
        P[-1, :3] = -v * w

    def _maybe_accel_init(self, t1: float, history: Reversible[HistoryRecord]) -> None:
        """Initialise roll and pitch from the mean specific force when static enough (yaw assumed)."""
        s = self.settings
        assert self.t_first is not None
        if t1 - self.t_first < s.accel_init_wait_s:
            return
        lo = t1 - s.accel_init_window_s
        acc = [self.a]
        gyr = [self.g]
        for rec in reversed(history):
            if rec.t_s < lo:
                break
            acc.append(rec.accel_m_s2)
            gyr.append(rec.gyro_rad_s)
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
        Winv = body_from_euler_matrix(e)
        sig = np.array([s.initial_tilt_sigma_rad, s.initial_tilt_sigma_rad, s.initial_yaw_sigma_rad])
        P_att = Winv @ np.diag(sig**2) @ Winv.T
        self._init_attitude(t1, (float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3])), P_att, keep_calibration=False)
        self.st.yaw_unobserved = True
        if not self.replaying:
            self.counters["initialisations"] += 1
