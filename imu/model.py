"""IMU error-model settings: one frozen dataclass per sensor, every error term a documented setting with units.

The model (applied per sample by :mod:`imu.simulator`, in this order)::

    ω_m = LPF[(I + S_g + M_g) ω + G f + b_g(t)] + n_g      then clip to ±range, quantise to the LSB
    f_m = LPF[(I + S_a + M_a) f + b_a(t)] + n_a
    b(t) = b_on + b_GM(t) + b_RW(t) + k_T (T(t) − T_ref)

``ω`` and ``f`` are the true body rate (rad/s) and specific force (m/s²) at the IMU's lever arm, body FRD.

Terms and how they appear in an Allan deviation plot σ(τ):

* **noise density** ``N`` (white noise; angle / velocity random walk): σ(τ) = N/√τ, read at τ = 1 s.
  Each discrete sample has standard deviation ``N·√rate``.
* **bias instability** ``B`` (flicker-like): a flat Allan floor σ = 0.664·B (IEEE Std 952 convention). It is
  produced by a sum of first-order Gauss–Markov processes with time constants ``bias_correlation_times_s``
  whose variances are solved (non-negative least squares) to make the floor flat to ~±2 % for τ from
  2·min(T) to max(T). Outside that band the term falls off (σ ∝ √τ below, 1/√τ above).
* **rate random walk** ``K`` (bias random walk): σ(τ) = K·√(τ/3), read at τ = 3 s.
* **turn-on bias** (1σ per axis, drawn once per simulated device = per seed; constant).
* **scale factor** (1σ ppm per axis), **misalignment / cross-axis** (1σ rad per off-diagonal element of the
  sensitivity matrix), **g-sensitivity** of the gyro (1σ (rad/s)/(m/s²) per element of ``G``): drawn per
  device.
* **range** (symmetric saturation), **bandwidth** (2nd-order Butterworth low-pass at ``bandwidth_hz``; ignored
  when 0 or ≥ 0.45·rate; filters signal and bias, not the white noise, so that ``N`` stays the in-band
  density), **LSB** (quantisation step; 0 = none).
* **temperature coefficient** of the bias (1σ per axis, drawn per device) times the temperature excursion
  from ``TemperatureProfile.ref_c``; the temperature follows a warm-up ``T(t) = final − (final − start)·
  exp(−t/τ)``.
* **timestamp jitter** (1σ s, Gaussian on the reported time, clipped to ±0.45/rate so time stays increasing)
  and **drop probability** (each sample independently lost).

"Datasheet ± initial tolerance" figures are read as 3σ bounds (1σ = tolerance/3) in :mod:`imu.presets`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError

__all__ = [
    "DEG",
    "DEG_H",
    "AccelModel",
    "GyroModel",
    "ImuModel",
    "TemperatureProfile",
    "flicker_weights",
    "gauss_markov_avar",
    "log_spaced_times",
]

DEG = math.pi / 180.0
"""One degree in radians."""
DEG_H = DEG / 3600.0
"""One degree per hour in rad/s."""

LOWPASS_MAX_FRACTION_OF_RATE = 0.45
"""A gyro low-pass cut-off at or above this fraction of the sample rate is not applied (it would be above
Nyquist): :mod:`imu.simulator` and the filter presets' delay."""
FLICKER_FLOOR_FACTOR = 0.664
"""Allan floor of a flicker (bias-instability) process: σ_min = 0.664·B (IEEE Std 952-1997, Annex C)."""


def _check_nonneg(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
            raise RigInputError(f"{owner}.{name} must be a finite number ≥ 0, got {value!r}")


def _check_times(owner: str, times: tuple[float, ...], bias_instability: float) -> None:
    ok = all(isinstance(t, int | float) and math.isfinite(t) and t > 0 for t in times)
    if not isinstance(times, tuple) or not ok:
        raise RigInputError(f"{owner}.bias_correlation_times_s must be a tuple of positive seconds, got {times!r}")
    if bias_instability > 0.0 and len(times) == 0:
        raise RigInputError(f"{owner}.bias_correlation_times_s is empty but bias_instability is {bias_instability!r}")
    if list(times) != sorted(times) or len(set(times)) != len(times):
        raise RigInputError(f"{owner}.bias_correlation_times_s must be strictly increasing, got {times!r}")


def log_spaced_times(lo_s: float, hi_s: float, per_decade: int = 1) -> tuple[float, ...]:
    """Gauss–Markov time constants (s), geometrically spaced from ``lo_s`` to ``hi_s``, ``per_decade`` per decade."""
    if not (0 < lo_s < hi_s) or per_decade < 1:
        raise RigInputError(f"log_spaced_times needs 0 < lo < hi and per_decade ≥ 1, got {lo_s}, {hi_s}, {per_decade}")
    n = max(2, round(math.log10(hi_s / lo_s) * per_decade) + 1)
    return tuple(float(v) for v in np.geomspace(lo_s, hi_s, n))


def gauss_markov_avar(tau_s: NDArray[np.float64], time_constant_s: float, variance: float) -> NDArray[np.float64]:
    """Allan variance (unit²) at averaging times ``tau_s`` (M,) of a stationary first-order Gauss–Markov
    process with ``variance`` (unit²) and ``time_constant_s``: σ²(τ) = σ²T²/τ²·(2u − 3 + 4e^−u − e^−2u), u = τ/T."""
    u = tau_s / time_constant_s
    return np.asarray(variance * time_constant_s**2 / tau_s**2 * (2 * u - 3 + 4 * np.exp(-u) - np.exp(-2 * u)))


def _nnls_small(A: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """argmin ‖A x − b‖ subject to x ≥ 0 for a few columns (A (M, K), K ≤ 12; b (M,)), exactly: the optimum is
    the unconstrained least-squares solution on its own support, so every support is tried and the best
    non-negative one kept (2^K small solves). The same minimiser as ``scipy.optimize.nnls`` (Lawson–Hanson) to
    rounding, without importing scipy.optimize (half a second of every command's start-up); more columns use it."""
    k = A.shape[1]
    if k > 12:
        from scipy.optimize import nnls  # (imported where used)

        return np.asarray(nnls(A, b)[0], dtype=np.float64)
    best = np.zeros(k)
    best_r = float(b @ b)
    for mask in range(1, 1 << k):
        cols = [c for c in range(k) if mask >> c & 1]
        sub = A[:, cols]
        x, *_ = np.linalg.lstsq(sub, b, rcond=None)
        if np.any(x < 0.0):
            continue
        r = b - sub @ x
        rr = float(r @ r)
        if rr < best_r:
            best_r = rr
            best = np.zeros(k)
            best[cols] = x
    return best


def flicker_weights(times_s: tuple[float, ...], bias_instability: float) -> NDArray[np.float64]:
    """Stationary variances (unit²) of the Gauss–Markov processes with ``times_s`` whose summed Allan deviation
    is flat at ``0.664·bias_instability`` for τ in [2·min(T), max(T)] (non-negative least squares)."""
    if bias_instability <= 0.0 or not times_s:
        return np.zeros(len(times_s))
    if len(times_s) == 1:
        # One process: its Allan peak (≈ 0.6177·σ at τ ≈ 1.89·T) is put at the floor value.
        peak = math.sqrt(float(np.max(gauss_markov_avar(np.geomspace(0.1, 10, 400) * times_s[0], times_s[0], 1.0))))
        return np.array([(FLICKER_FLOOR_FACTOR * bias_instability / peak) ** 2])
    lo, hi = 2.0 * times_s[0], times_s[-1]
    taus = np.geomspace(lo, max(hi, 1.01 * lo), 80)
    A = np.stack([gauss_markov_avar(taus, T, 1.0) for T in times_s], axis=1)
    w = _nnls_small(A, np.ones(taus.size))
    return np.asarray(w * (FLICKER_FLOOR_FACTOR * bias_instability) ** 2, dtype=np.float64)


@dataclass(frozen=True)
class GyroModel:
    """Gyroscope error terms (three identical axes). Defaults: an ideal sensor."""

    noise_density_rad_s_rthz: float = 0.0
    """White rate noise (angle random walk), rad/s/√Hz. Allan σ(1 s) = this value."""
    bias_instability_rad_s: float = 0.0
    """Bias instability B, rad/s; Allan floor 0.664·B."""
    bias_correlation_times_s: tuple[float, ...] = ()
    """Time constants, s, of the Gauss–Markov processes that make the bias-instability floor."""
    rate_random_walk_rad_s2_rthz: float = 0.0
    """Rate random walk K, rad/s²/√Hz (= rad/s/√s); Allan σ(3 s) = K."""
    turn_on_bias_rad_s: float = 0.0
    """Turn-on (initial) bias, 1σ per axis, rad/s."""
    scale_factor_ppm: float = 0.0
    """Scale-factor error, 1σ per axis, ppm."""
    misalignment_rad: float = 0.0
    """Axis misalignment / cross-axis sensitivity, 1σ per off-diagonal element, rad."""
    g_sensitivity_rad_s_per_m_s2: float = 0.0
    """Linear-acceleration (g) sensitivity, 1σ per element of the 3×3 matrix, (rad/s)/(m/s²)."""
    range_rad_s: float = math.inf
    """Full-scale range, ±rad/s; outputs saturate there."""
    bandwidth_hz: float = 0.0
    """Low-pass (2nd-order Butterworth) cut-off, Hz; 0 = none."""
    lsb_rad_s: float = 0.0
    """Quantisation step, rad/s; 0 = none."""
    temp_coeff_rad_s_per_c: float = 0.0
    """Bias temperature coefficient, 1σ per axis, (rad/s)/°C."""

    def __post_init__(self) -> None:
        _check_nonneg(
            "GyroModel",
            noise_density_rad_s_rthz=self.noise_density_rad_s_rthz,
            bias_instability_rad_s=self.bias_instability_rad_s,
            rate_random_walk_rad_s2_rthz=self.rate_random_walk_rad_s2_rthz,
            turn_on_bias_rad_s=self.turn_on_bias_rad_s,
            scale_factor_ppm=self.scale_factor_ppm,
            misalignment_rad=self.misalignment_rad,
            g_sensitivity_rad_s_per_m_s2=self.g_sensitivity_rad_s_per_m_s2,
            bandwidth_hz=self.bandwidth_hz,
            lsb_rad_s=self.lsb_rad_s,
            temp_coeff_rad_s_per_c=self.temp_coeff_rad_s_per_c,
        )
        if not (self.range_rad_s > 0):
            raise RigInputError(f"GyroModel.range_rad_s must be > 0, got {self.range_rad_s!r}")
        _check_times("GyroModel", self.bias_correlation_times_s, self.bias_instability_rad_s)


@dataclass(frozen=True)
class AccelModel:
    """Accelerometer error terms (three identical axes). Defaults: an ideal sensor."""

    noise_density_m_s2_rthz: float = 0.0
    """White acceleration noise (velocity random walk), m/s²/√Hz. Allan σ(1 s) = this value."""
    bias_instability_m_s2: float = 0.0
    """Bias instability B, m/s²; Allan floor 0.664·B."""
    bias_correlation_times_s: tuple[float, ...] = ()
    """Time constants, s, of the Gauss–Markov processes that make the bias-instability floor."""
    bias_random_walk_m_s3_rthz: float = 0.0
    """Bias random walk K, m/s³/√Hz; Allan σ(3 s) = K."""
    turn_on_bias_m_s2: float = 0.0
    """Turn-on (initial) bias, 1σ per axis, m/s²."""
    scale_factor_ppm: float = 0.0
    """Scale-factor error, 1σ per axis, ppm."""
    misalignment_rad: float = 0.0
    """Axis misalignment / cross-axis sensitivity, 1σ per off-diagonal element, rad."""
    range_m_s2: float = math.inf
    """Full-scale range, ±m/s²; outputs saturate there."""
    bandwidth_hz: float = 0.0
    """Low-pass (2nd-order Butterworth) cut-off, Hz; 0 = none."""
    lsb_m_s2: float = 0.0
    """Quantisation step, m/s²; 0 = none."""
    temp_coeff_m_s2_per_c: float = 0.0
    """Bias temperature coefficient, 1σ per axis, (m/s²)/°C."""

    def __post_init__(self) -> None:
        _check_nonneg(
            "AccelModel",
            noise_density_m_s2_rthz=self.noise_density_m_s2_rthz,
            bias_instability_m_s2=self.bias_instability_m_s2,
            bias_random_walk_m_s3_rthz=self.bias_random_walk_m_s3_rthz,
            turn_on_bias_m_s2=self.turn_on_bias_m_s2,
            scale_factor_ppm=self.scale_factor_ppm,
            misalignment_rad=self.misalignment_rad,
            bandwidth_hz=self.bandwidth_hz,
            lsb_m_s2=self.lsb_m_s2,
            temp_coeff_m_s2_per_c=self.temp_coeff_m_s2_per_c,
        )
        if not (self.range_m_s2 > 0):
            raise RigInputError(f"AccelModel.range_m_s2 must be > 0, got {self.range_m_s2!r}")
        _check_times("AccelModel", self.bias_correlation_times_s, self.bias_instability_m_s2)


@dataclass(frozen=True)
class TemperatureProfile:
    """Sensor temperature over time: a first-order warm-up from ``start_c`` to ``final_c``."""

    start_c: float = 25.0
    """Temperature at t = 0 s, °C."""
    final_c: float = 25.0
    """Settled temperature, °C."""
    time_constant_s: float = 600.0
    """Warm-up time constant, s."""
    ref_c: float = 25.0
    """Temperature at which the bias temperature drift is zero, °C."""

    def __post_init__(self) -> None:
        for name in ("start_c", "final_c", "ref_c"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and -100.0 <= v <= 200.0):
                raise RigInputError(f"TemperatureProfile.{name} must be in [-100, 200] °C, got {v!r}")
        if not (self.time_constant_s > 0 and math.isfinite(self.time_constant_s)):
            raise RigInputError(f"TemperatureProfile.time_constant_s must be > 0, got {self.time_constant_s!r}")

    def temp_c(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Temperature (N,), °C, at times ``t_s`` (N,), s."""
        decay = np.exp(-np.maximum(t_s, 0.0) / self.time_constant_s)
        return np.asarray(self.final_c - (self.final_c - self.start_c) * decay)


@dataclass(frozen=True)
class ImuModel:
    """A complete IMU: gyro, accelerometer, temperature profile and sampling imperfections."""

    name: str = "custom"
    """Preset name (informative)."""
    gyro: GyroModel = field(default_factory=GyroModel)
    accel: AccelModel = field(default_factory=AccelModel)
    temperature: TemperatureProfile = field(default_factory=TemperatureProfile)
    timestamp_jitter_s: float = 0.0
    """Timestamp jitter, 1σ, s (clipped to ±0.45 sample periods)."""
    drop_probability: float = 0.0
    """Probability that a sample is lost, in [0, 1)."""
    nominal_rate_hz: float = 400.0
    """The sensor's usual output data rate, Hz (a default for commands; the simulator takes its own rate)."""
    source: str = ""
    """Where the figures come from (datasheet, paper)."""

    def __post_init__(self) -> None:
        if not isinstance(self.gyro, GyroModel) or not isinstance(self.accel, AccelModel):
            raise RigInputError("ImuModel.gyro / accel must be GyroModel / AccelModel")
        _check_nonneg("ImuModel", timestamp_jitter_s=self.timestamp_jitter_s)
        if not (0.0 <= self.drop_probability < 1.0):
            raise RigInputError(f"ImuModel.drop_probability must be in [0, 1), got {self.drop_probability!r}")
        if not (self.nominal_rate_hz > 0):
            raise RigInputError(f"ImuModel.nominal_rate_hz must be > 0, got {self.nominal_rate_hz!r}")
