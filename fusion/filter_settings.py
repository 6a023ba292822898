"""Settings of the attitude filter: one frozen, validated object; defaults in one place.

Defaults describe a low-cost MEMS IMU (MPU-6050 class: gyro noise 0.005 °/s/√Hz, turn-on bias up to
~0.5 °/s, scale and misalignment errors ~0.3 %) and a vision system with ~0.05° per-axis noise. Services tie
them to an IMU preset with :meth:`FilterSettings.from_imu_noise`; ``rig fuse --config FILE`` reads a TOML
table of these fields with :meth:`FilterSettings.from_mapping`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fusion.errors import RigInputError

__all__ = ["CALIBRATION_MODES", "KERNELS", "KERNELS_ENV", "OUTPUT_CLOCKS", "FilterSettings", "resolve_kernels"]

KERNELS = ("numba", "numpy")
"""Numeric kernel sets of the filter: compiled (:mod:`fusion.filter_kernels`, the default) and the numpy
reference (:mod:`fusion.filter_math`)."""
KERNELS_ENV = "RIG_FUSION_KERNELS"
"""Environment variable selecting the default kernel set (``numba`` or ``numpy``)."""


def resolve_kernels(kernels: str | None, default: str = "numba") -> str:
    """``kernels`` (None: ``$RIG_FUSION_KERNELS``, else ``default``) checked against :data:`KERNELS`."""
    k = kernels if kernels is not None else os.environ.get(KERNELS_ENV, "").strip().lower() or default
    if k not in KERNELS:
        src = "kernels" if kernels is not None else f"${KERNELS_ENV}"
        raise RigInputError(f"{src} must be one of {', '.join(KERNELS)}, got {k!r}")
    return k

OUTPUT_CLOCKS = ("vision", "imu")
"""Clocks the fused output can be stamped in when the time offset is estimated."""

CALIBRATION_MODES = ("full", "scale", "none")
"""Gyro calibration states: ``full`` = 3×3 correction matrix (3 scale + 6 misalignment, 15-state filter),
``scale`` = diagonal only (9 states), ``none`` = attitude and bias only (6 states)."""

_DEG = math.pi / 180.0


def _chi2_3dof_log_tails(x: float) -> tuple[float, float]:
    """(log P(X ≤ x), log P(X > x)) of the chi-square distribution with 3 degrees of freedom, x > 0."""
    y = 0.5 * x
    if y < 2.0:  # the lower tail by its series, P(3/2, y) = y^1.5 e^−y / Γ(5/2) Σ yⁿ / ((5/2)(7/2)…)
        term, total, n = 1.0, 1.0, 1
        while term > 1e-17 * total:
            term *= y / (1.5 + n)
            total += term
            n += 1
        lower = y**1.5 * math.exp(-y) / (0.75 * math.sqrt(math.pi)) * total
        return math.log(lower), math.log1p(-lower)
    upper = math.erfc(math.sqrt(y)) + math.sqrt(2.0 * x / math.pi) * math.exp(-y)  # closed form for 3 dof
    return math.log1p(-upper), math.log(upper)


def chi2_3dof_quantile(p: float) -> float:
    """The p-quantile of the chi-square distribution with 3 degrees of freedom (0 < p < 1), to round-off.

    Newton's method on the logarithm of the smaller tail (closed forms for 3 dof): no scipy.stats import (about a
    second of start-up) for two gate thresholds."""
    if not 0.0 < p < 1.0:
        raise RigInputError(f"chi-square quantile: probability must be in (0, 1), got {p}")
    lower_tail = p < 0.5
    target = math.log(p) if lower_tail else math.log1p(-p)
    x = 2.366 if lower_tail else max(3.0 - 2.0 * target, 2.366)  # (the median; above it for the usual gates)
    for _ in range(200):
        log_lo, log_hi = _chi2_3dof_log_tails(x)
        dens = math.sqrt(x / (2.0 * math.pi)) * math.exp(-0.5 * x)
        if lower_tail:  # Newton on log F(x) = log p (dF/dx = density) ...
            step = (target - log_lo) * math.exp(log_lo) / dens
        else:  # ... or on log Q(x) = log(1 − p) (dQ/dx = −density)
            step = (log_hi - target) * math.exp(log_hi) / dens
        x_new = min(max(x + step, 0.5 * x), 2.0 * x)
        if abs(x_new - x) <= 1e-15 * x:
            return x_new
        x = x_new
    return x


@dataclass(frozen=True)
class FilterSettings:
    """Noise model, priors, gates and delays of :class:`fusion.ekf.AttitudeFilter`.

    Units are in the names: ``_rad_s_rthz`` is rad/s/√Hz (angle random walk density), ``_rad_s2_rthz`` is
    rad/s²/√Hz = rad/s/√s (bias random walk), ``_m_s2`` m/s², ``_s`` seconds.
    """

    # --- gyro noise model -------------------------------------------------------------------------------------
    gyro_noise_density_rad_s_rthz: float = 0.005 * _DEG
    """Gyro white noise (angle random walk) density."""
    gyro_bias_rw_rad_s2_rthz: float = 2.0e-5
    """Gyro bias random walk density."""
    gyro_bias_sigma_rad_s: float = 0.6 * _DEG
    """Prior 1σ of the unknown turn-on gyro bias (per axis)."""
    calibration: str = "full"
    """Gyro calibration states, one of :data:`CALIBRATION_MODES`."""
    scale_sigma: float = 0.005
    """Prior 1σ of each gyro scale-factor error (fraction; 0.005 = 0.5 %)."""
    misalignment_sigma_rad: float = 0.005
    """Prior 1σ of each gyro cross-axis (misalignment) term (rad)."""
    g_sensitivity_states: bool = False
    """Also estimate the gyro's g-sensitivity matrix G (9 states; ω_meas includes G f): worth it for MEMS
    parts with ~0.1 °/s/g when the rig tilts (gravity in body axes changes with attitude)."""
    g_sensitivity_sigma_rad_s_per_m_s2: float = 2.0e-4
    """Prior 1σ of each element of G ((rad/s)/(m/s²); 0.1 °/s/g ≈ 1.8e-4)."""
    calibration_rw_rthz: float = 1.0e-6
    """Random walk density of the calibration terms (1/√s); keeps them adaptable."""
    gyro_bias_gm_states: bool = False
    """Also estimate a first-order Gauss–Markov part of the gyro bias (3 states, rad/s; the bias is then
    ``b + m``): the fastest component of the bias instability, which varies within seconds but does not grow
    as a random walk would. ``gyro_bias_rw_rad_s2_rthz`` then covers only the slower components."""
    gyro_bias_gm_sigma_rad_s: float = 1.0e-4
    """Stationary 1σ per axis of that Gauss–Markov part (rad/s)."""
    gyro_bias_gm_time_s: float = 3.0
    """Its correlation time (s)."""
    gyro_temp_states: bool = False
    """Also estimate the gyro bias temperature coefficient k (3 states, rad/s/°C): the bias is
    ``b + k (T − T_ref)`` with T the IMU sample's ``temp_c`` and T_ref the first temperature the filter sees
    (b is the bias at T_ref). Samples without a temperature hold the last one (and add
    ``gyro_temp_drift_rw_rad_s2_rthz`` to the bias random walk)."""
    gyro_temp_coeff_sigma_rad_s_per_c: float = 1.0e-3
    """Prior 1σ of each gyro bias temperature coefficient ((rad/s)/°C; 0.05 °/s/°C ≈ 8.7e-4)."""
    gyro_temp_drift_rw_rad_s2_rthz: float = 0.0
    """Random-walk equivalent (rad/s/√s) of the temperature-driven bias drift, added to
    ``gyro_bias_rw_rad_s2_rthz`` wherever the temperature is not modelled: every interval when
    ``gyro_temp_states`` is off, intervals without ``temp_c`` when it is on."""
    # --- accelerometer / gravity update -----------------------------------------------------------------------
    gravity_enabled: bool = True
    """Use the accelerometer's gravity direction to correct roll and pitch."""
    gravity_with_vision: bool = False
    """Also apply gravity updates while vision is OK (off: with 0.05° vision at 50–100 Hz a gravity sample
    (σ ≈ 1° in tilt) carries < 0.1 % of the weight and the accelerometer bias it brings is not modelled)."""
    gravity_sigma_m_s2: float = 0.15
    """1σ of one accelerometer sample as a gravity measurement (noise + uncompensated bias + dynamics)."""
    gravity_interval_s: float = 0.05
    """Interval between gravity updates."""
    gravity_gate_m_s2: float = 0.4
    """Use a sample only when | |f| − g | (after lever-arm compensation) is below this."""
    gravity_max_rate_rad_s: float = 3.0
    """... and the body rate magnitude is below this."""
    lever_arm_b_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """IMU position relative to the centre of rotation, body FRD, m (for ω̇ × r + ω × (ω × r))."""
    # --- vision update ----------------------------------------------------------------------------------------
    vision_sigma_rad: float = 0.05 * _DEG
    """1σ per axis of a vision attitude when the measurement carries no sigma."""
    vision_sigma_scale: float = 1.0
    """Multiplies every vision sigma or covariance (the measurement's or ``vision_sigma_rad``): for a vision
    whose own 1σ is too small or too large per frame. Frame-to-frame correlation of its errors is modelled by
    ``vision_correlated_fraction`` (scaling R for it, 3–5 on ``rig simulate`` + ``rig vision``, also lowers the
    weight of vision and changes the RMS)."""
    vision_correlated_fraction: float = 0.8
    """Share ρ of each vision measurement's error variance that is correlated from frame to frame (a first-order
    Gauss–Markov error per axis, :mod:`fusion.vision_noise`); the fused covariance adds what of it the
    averaging cannot remove (the estimate itself is unchanged). 0 = white vision errors. Default: measured on
    ``rig simulate`` + ``rig vision`` (surface method; docs/fusion.md)."""
    vision_correlation_time_s: float = 0.5
    """Correlation time τ_c of that correlated part (s)."""
    vision_sigma_floor_rad: float = 1.0e-5
    """Lower bound on any vision sigma (guards against a zero sigma column)."""
    # --- gates, recovery --------------------------------------------------------------------------------------
    vision_gate_probability: float = 0.9995
    """Chi-square (3 dof) probability of the vision NIS gate."""
    gravity_gate_probability: float = 0.999
    """Chi-square (3 dof) probability of the gravity NIS gate."""
    vision_timeout_s: float = 0.25
    """No accepted vision for this long → output flagged ``coasting`` (IMU only)."""
    reinit_after_s: float = 1.0
    """Vision rejected continuously for this long ...."""
    reinit_min_rejections: int = 10
    """... and at least this many times → re-initialise the attitude from vision."""
    init_confirm_updates: int = 5
    """Until this many vision updates are accepted after an initialisation, the attitude is unconfirmed ...."""
    init_confirm_rejections: int = 3
    """... and this many consecutive rejections re-initialise it from the latest measurement at once (the
    first measurement may have been an outlier)."""
    reinit_bias_inflation: float = 10.0
    """On such a re-initialisation the calibration covariance is re-opened to its prior, the gyro bias's to
    this many times its prior 1σ (persistent rejection usually means a gyro error outside the prior)."""
    # --- timing -----------------------------------------------------------------------------------------------
    delay_horizon_s: float = 0.05
    """Live use: the filter state runs this far behind the newest IMU sample, so that vision measurements
    up to this late are applied in time order without rewinding; the outputs are predicted forward to the
    newest sample with the corrected gyro (as PX4's EKF2 output predictor). Later ones rewind the history."""
    covariance_interval_s: float = 0.01
    """The covariance is propagated in blocks of IMU intervals up to this long (and always up to the start of
    each measurement's interval); the nominal attitude still follows every IMU sample. 0 = every IMU
    interval. Speed: the n×n propagation (30×30 for a MEMS preset) is the largest per-sample cost. The 1σ
    outputs between two propagations are those of the block start (live: plus gyro noise over the lag) —
    measured ≤ 3 % low at rig-3dof rates with 0.01 s."""
    history_s: float = 0.5
    """Length of the state/IMU history for late (delayed) measurements."""
    max_future_s: float = 1.0
    """A measurement stamped more than this ahead of the latest IMU sample is rejected."""
    imu_delay_s: float = 0.0
    """Signal delay of the IMU samples (e.g. the group delay of its digital low-pass filter): a sample stamped
    t is treated as measured at t − imu_delay_s (outputs carry the compensated time)."""
    max_imu_gap_s: float = 0.05
    """An IMU interval longer than this is flagged ``imu_gap``; it is still integrated (rate interpolated
    linearly), with the covariance propagated to every measurement inside it and inflated for the
    unknown rate changes in the hole (see ``gap_angular_accel_rad_s2``)."""
    gap_angular_accel_rad_s2: float = 3.0
    """Typical angular acceleration of the rig: a gap of length T adds (a·T²/4)² per axis to the attitude
    variance (the error of integrating a linearly interpolated rate)."""
    time_offset_state: bool = True
    """Estimate the camera-to-IMU time offset ``t_d`` online (one error state; Li & Mourikis 2014, OpenVINS'
    convention ``t_imu = t_cam + t_d``): a vision attitude stamped ``t_cam`` is applied at IMU time
    ``t_cam + t̂_d`` and its residual is ``δθ + ω̂ δt_d``. It absorbs, on top of ``imu_delay_s``, an unknown
    IMU filter delay, a camera trigger latency, and the sample-time convention of a foreign IMU file:
    samples that are the mean rate over the interval before their stamp (integrating sensors, many
    simulators) are treated as instants ``dt/2`` late, so the filter finds ``t̂_d ≈ t_d + dt/2`` (set
    ``imu_delay_s = dt/2`` to declare that convention instead)."""
    time_offset_output_clock: str = "vision"
    """Clock of the fused output with the time offset estimated, one of :data:`OUTPUT_CLOCKS`. ``vision``: the
    offset is taken as the IMU's (its stamps' convention, filter or transport delay — as ``imu_delay_s``):
    the output stamped ``t`` is the attitude at vision-clock time ``t``, i.e. ``q(t + t̂_d) = q ⊗ exp(ω t̂_d)``
    (its 1σ includes ``ω σ_td``). ``imu``: the offset is the camera's (trigger latency, a late capture
    stamp): outputs are at the IMU's own stamps (OpenVINS' choice)."""
    time_offset_sigma_s: float = 0.02
    """Prior 1σ of ``t_d`` (s)."""
    time_offset_max_s: float = 0.1
    """``t̂_d`` is clamped to ±this (s; below ``history_s``, so that a shifted measurement stays in the history)."""
    time_offset_rw_s_rthz: float = 1.0e-5
    """Random walk density of ``t_d`` (s/√s): tiny, keeps it adaptable."""
    time_offset_min_rate_rad_s: float = 0.02
    """Below this body rate ``t_d`` is unobservable: the update leaves ``t̂_d`` alone (Schmidt: its gain row is
    zero), so the estimate does not drift while the model is still."""
    # --- initialisation ---------------------------------------------------------------------------------------
    accel_init_wait_s: float = 0.5
    """Without vision for this long after the first IMU sample, initialise from accelerometer tilt."""
    accel_init_window_s: float = 0.1
    """Accelerometer samples averaged for the tilt initialisation."""
    initial_tilt_sigma_rad: float = 2.0 * _DEG
    """1σ of roll and pitch after an accelerometer initialisation."""
    initial_yaw_rad: float = 0.0
    """Yaw assumed by an accelerometer initialisation (yaw is not observable from gravity)."""
    initial_yaw_sigma_rad: float = 0.5
    """1σ of that assumed yaw."""

    def __post_init__(self) -> None:
        positive = (
            "gyro_noise_density_rad_s_rthz",
            "gyro_bias_sigma_rad_s",
            "scale_sigma",
            "misalignment_sigma_rad",
            "g_sensitivity_sigma_rad_s_per_m_s2",
            "gyro_temp_coeff_sigma_rad_s_per_c",
            "gyro_bias_gm_sigma_rad_s",
            "gyro_bias_gm_time_s",
            "gravity_sigma_m_s2",
            "gravity_interval_s",
            "gravity_gate_m_s2",
            "gravity_max_rate_rad_s",
            "vision_sigma_rad",
            "vision_sigma_floor_rad",
            "vision_sigma_scale",
            "vision_correlation_time_s",
            "vision_timeout_s",
            "reinit_after_s",
            "reinit_bias_inflation",
            "history_s",
            "max_future_s",
            "max_imu_gap_s",
            "gap_angular_accel_rad_s2",
            "initial_tilt_sigma_rad",
            "initial_yaw_sigma_rad",
            "time_offset_sigma_s",
            "time_offset_max_s",
        )
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0.0:
                raise RigInputError(f"FilterSettings.{name} must be a positive finite number, got {v!r}")
        non_negative = (
            "gyro_bias_rw_rad_s2_rthz",
            "calibration_rw_rthz",
            "gyro_temp_drift_rw_rad_s2_rthz",
            "accel_init_wait_s",
            "accel_init_window_s",
            "imu_delay_s",
            "delay_horizon_s",
            "covariance_interval_s",
            "time_offset_rw_s_rthz",
            "time_offset_min_rate_rad_s",
        )
        for name in non_negative:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0.0:
                raise RigInputError(f"FilterSettings.{name} must be a finite number >= 0, got {v!r}")
        rho = self.vision_correlated_fraction
        if isinstance(rho, bool) or not isinstance(rho, int | float) or not 0.0 <= rho < 1.0:
            raise RigInputError(f"FilterSettings.vision_correlated_fraction must be in [0, 1), got {rho!r}")
        if not isinstance(self.initial_yaw_rad, int | float) or not math.isfinite(self.initial_yaw_rad):
            raise RigInputError(f"FilterSettings.initial_yaw_rad must be finite, got {self.initial_yaw_rad!r}")
        if self.time_offset_output_clock not in OUTPUT_CLOCKS:
            raise RigInputError(
                f"FilterSettings.time_offset_output_clock must be one of {', '.join(OUTPUT_CLOCKS)},"
                f" got {self.time_offset_output_clock!r}"
            )
        if self.calibration not in CALIBRATION_MODES:
            raise RigInputError(
                f"FilterSettings.calibration must be one of {', '.join(CALIBRATION_MODES)}, got {self.calibration!r}"
            )
        for name in ("vision_gate_probability", "gravity_gate_probability"):
            p = getattr(self, name)
            if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 < p < 1.0:
                raise RigInputError(f"FilterSettings.{name} must be in (0, 1), got {p!r}")
        for name in ("reinit_min_rejections", "init_confirm_updates", "init_confirm_rejections"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise RigInputError(f"FilterSettings.{name} must be an integer >= 1, got {v!r}")
        for name in (
            "gravity_enabled",
            "gravity_with_vision",
            "g_sensitivity_states",
            "gyro_temp_states",
            "gyro_bias_gm_states",
            "time_offset_state",
        ):
            if not isinstance(getattr(self, name), bool):
                raise RigInputError(f"FilterSettings.{name} must be true or false, got {getattr(self, name)!r}")
        arm = self.lever_arm_b_m
        if (
            not isinstance(arm, tuple | list)
            or len(arm) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in arm)
        ):
            raise RigInputError(f"FilterSettings.lever_arm_b_m must be 3 finite numbers (m), got {arm!r}")
        object.__setattr__(self, "lever_arm_b_m", tuple(float(v) for v in arm))
        if self.time_offset_state and self.time_offset_max_s >= 0.9 * self.history_s:
            raise RigInputError(
                f"FilterSettings.time_offset_max_s ({self.time_offset_max_s}) must be below 0.9 × history_s"
                f" ({self.history_s})"
            )

    # --- derived ----------------------------------------------------------------------------------------------
    @property
    def vision_gate_nis(self) -> float:
        """NIS threshold of the vision gate (chi-square, 3 dof)."""
        return chi2_3dof_quantile(self.vision_gate_probability)

    @property
    def gravity_gate_nis(self) -> float:
        """NIS threshold of the gravity gate (chi-square, 3 dof)."""
        return chi2_3dof_quantile(self.gravity_gate_probability)

    @property
    def n_calibration_states(self) -> int:
        """Number of gyro calibration error states (9, 3 or 0)."""
        return {"full": 9, "scale": 3, "none": 0}[self.calibration]

    @property
    def n_g_sensitivity_states(self) -> int:
        """Number of g-sensitivity error states (9 or 0)."""
        return 9 if self.g_sensitivity_states else 0

    @property
    def n_temp_states(self) -> int:
        """Number of gyro temperature-coefficient error states (3 or 0)."""
        return 3 if self.gyro_temp_states else 0

    @property
    def n_gm_states(self) -> int:
        """Number of Gauss–Markov gyro-bias error states (3 or 0)."""
        return 3 if self.gyro_bias_gm_states else 0

    @property
    def n_time_offset_states(self) -> int:
        """Number of camera-to-IMU time-offset error states (1 or 0; the last error state)."""
        return 1 if self.time_offset_state else 0

    @property
    def n_states(self) -> int:
        """Error-state dimension: δθ (3) + gyro bias (3) + calibration + g-sensitivity + temperature + GM bias
        + time offset."""
        return (
            6
            + self.n_calibration_states
            + self.n_g_sensitivity_states
            + self.n_temp_states
            + self.n_gm_states
            + self.n_time_offset_states
        )

    def replace(self, **changes: Any) -> FilterSettings:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (TOML-able) of every field."""
        d = dataclasses.asdict(self)
        d["lever_arm_b_m"] = list(self.lever_arm_b_m)
        return d

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], *, source: str = "settings") -> FilterSettings:
        """Settings from a mapping of field names (e.g. a TOML table); unknown keys are rejected.

        ``source`` names the file in error messages.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise RigInputError(
                f"{source}: unknown filter setting(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}"
            )
        values = dict(d)
        if "lever_arm_b_m" in values and isinstance(values["lever_arm_b_m"], list):
            values["lever_arm_b_m"] = tuple(values["lever_arm_b_m"])
        try:
            return cls(**values)
        except RigInputError as exc:
            raise RigInputError(f"{source}: {exc}") from exc
        except TypeError as exc:  # e.g. a string where a number was expected, caught by comparisons
            raise RigInputError(f"{source}: {exc}") from exc

    @classmethod
    def from_imu_noise(
        cls,
        *,
        gyro_noise_density_rad_s_rthz: float,
        gyro_bias_rw_rad_s2_rthz: float,
        turn_on_bias_rad_s: float,
        accel_noise_density_m_s2_rthz: float,
        accel_bias_m_s2: float = 0.05,
        rate_hz: float = 200.0,
        scale_error: float = 0.003,
        misalignment_rad: float = 0.003,
        imu_delay_s: float = 0.0,
        g_sensitivity_rad_s_per_m_s2: float = 0.0,
        temp_coeff_rad_s_per_c: float = 0.0,
        temp_drift_rw_rad_s2_rthz: float = 0.0,
        bias_gm_sigma_rad_s: float = 0.0,
        bias_gm_time_s: float = 3.0,
        base: FilterSettings | None = None,
    ) -> FilterSettings:
        """Settings tied to an IMU's datasheet / preset figures.

        ``turn_on_bias_rad_s``, ``scale_error`` (fraction) and ``misalignment_rad`` are 1σ-like magnitudes of
        the unknown errors; the priors are set somewhat wider (×1.5) so that the filter is not overconfident.
        The gravity-measurement sigma combines the per-sample accelerometer noise at ``rate_hz`` with the
        uncompensated accelerometer bias; ``imu_delay_s`` is the IMU's signal delay (low-pass group delay);
        a non-zero ``g_sensitivity_rad_s_per_m_s2`` (1σ per element) turns on the g-sensitivity states, a
        non-zero ``temp_coeff_rad_s_per_c`` (bias temperature coefficient, 1σ per axis) the temperature states;
        ``temp_drift_rw_rad_s2_rthz`` is the random-walk equivalent of the temperature drift for intervals
        without a temperature (``bias_rw`` must not include it); a non-zero ``bias_gm_sigma_rad_s`` (stationary
        1σ of a Gauss–Markov bias part with correlation time ``bias_gm_time_s``) the Gauss–Markov states
        (``bias_rw`` must not include that part either). Other fields come from ``base`` (default:
        the defaults).
        """
        b = base or cls()
        per_sample = accel_noise_density_m_s2_rthz * math.sqrt(max(rate_hz, 1e-9) / 2.0)
        gravity_sigma = math.sqrt(per_sample**2 + accel_bias_m_s2**2 + 0.05**2)
        return dataclasses.replace(
            b,
            gyro_noise_density_rad_s_rthz=float(gyro_noise_density_rad_s_rthz),
            gyro_bias_rw_rad_s2_rthz=float(gyro_bias_rw_rad_s2_rthz),
            gyro_bias_sigma_rad_s=max(1.5 * float(turn_on_bias_rad_s), 1e-6),
            scale_sigma=max(1.5 * float(scale_error), 1e-6),
            misalignment_sigma_rad=max(1.5 * float(misalignment_rad), 1e-6),
            gravity_sigma_m_s2=gravity_sigma,
            imu_delay_s=float(imu_delay_s),
            g_sensitivity_states=b.g_sensitivity_states or g_sensitivity_rad_s_per_m_s2 > 0.0,
            g_sensitivity_sigma_rad_s_per_m_s2=max(1.5 * float(g_sensitivity_rad_s_per_m_s2), 1e-6),
            gyro_temp_states=b.gyro_temp_states or temp_coeff_rad_s_per_c > 0.0,
            gyro_temp_coeff_sigma_rad_s_per_c=max(1.5 * float(temp_coeff_rad_s_per_c), 1e-7),
            gyro_temp_drift_rw_rad_s2_rthz=float(temp_drift_rw_rad_s2_rthz),
            gyro_bias_gm_states=b.gyro_bias_gm_states or bias_gm_sigma_rad_s > 0.0,
            gyro_bias_gm_sigma_rad_s=max(float(bias_gm_sigma_rad_s), 1e-7),
            gyro_bias_gm_time_s=float(bias_gm_time_s),
        )
