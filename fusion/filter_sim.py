"""Seeded simulated measurements for testing and benchmarking the filter (pure functions of a seed).

- :func:`simulate_vision`: truth attitude ⊗ a small random rotation (isotropic, 1σ per axis ``sigma_rad``),
  stamped at capture time, with an arrival time = capture + latency, optional outliers and dropouts.
- :func:`simulate_gyro_accel`: a small stand-alone IMU model (white noise, turn-on bias, bias random walk,
  scale factor and misalignment, accelerometer noise and bias, irregular and missing samples) used where
  the full :mod:`imu` simulator is not wanted (fusion/ must not import imu/).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import quaternion_from_rotvec, quaternion_multiply
from fusion.formats import AttitudeTable, ImuTable
from fusion.motion import Scenario

__all__ = ["SimpleImuErrors", "SimulatedVision", "simulate_gyro_accel", "simulate_vision", "truth_table"]

FloatArray = NDArray[np.float64]
_DEG = math.pi / 180.0


@dataclass(frozen=True)
class SimpleImuErrors:
    """Error magnitudes of :func:`simulate_gyro_accel` (1σ; drawn once per seed where constant)."""

    gyro_noise_density_rad_s_rthz: float = 0.005 * _DEG
    gyro_bias_rw_rad_s2_rthz: float = 1.0e-5
    turn_on_bias_rad_s: float = 0.5 * _DEG
    scale_factor: float = 0.003
    misalignment_rad: float = 0.003
    accel_noise_density_m_s2_rthz: float = 400e-6 * 9.80665
    accel_bias_m_s2: float = 0.03
    timestamp_jitter_s: float = 0.0
    drop_probability: float = 0.0


@dataclass(frozen=True)
class SimulatedVision:
    """Vision measurements: capture times, attitudes, arrival times and which ones are outliers."""

    t_s: FloatArray
    """(M,) capture time, s."""
    q_eb: FloatArray
    """(M, 4) measured attitude."""
    arrival_s: FloatArray
    """(M,) arrival time (capture + latency), s."""
    outlier: NDArray[np.bool_]
    """(M,) True where the measurement is an outlier."""

    def table(self, sigma_rad: float | None = None) -> AttitudeTable:
        """As an :class:`AttitudeTable` (optionally with constant sigma columns)."""
        from fusion.conventions import euler_from_quaternion

        sig = None if sigma_rad is None else np.full((self.t_s.size, 3), float(sigma_rad))
        return AttitudeTable(t_s=self.t_s, euler_rad=euler_from_quaternion(self.q_eb), sigma_rad=sig, q_eb=self.q_eb)


def truth_table(scenario: Scenario, t_s: FloatArray) -> AttitudeTable:
    """Truth attitude, Euler rates and body rates of ``scenario`` at times ``t_s`` (N,)."""
    st = scenario.sample(t_s)
    return AttitudeTable(
        t_s=np.asarray(t_s, dtype=np.float64),
        euler_rad=st.euler_rad,
        euler_rate_rad_s=st.euler_rate_rad_s,
        q_eb=st.q_eb,
        body_rate_rad_s=st.omega_b_rad_s,
    )


def simulate_vision(
    scenario: Scenario,
    *,
    rate_hz: float,
    duration_s: float,
    sigma_rad: float,
    seed: int,
    latency_s: float = 0.0,
    t0_s: float = 0.0,
    outlier_fraction: float = 0.0,
    outlier_angle_rad: float = 5.0 * _DEG,
    dropouts_s: tuple[tuple[float, float], ...] = (),
) -> SimulatedVision:
    """Vision attitudes at ``rate_hz`` from ``t0_s`` over ``duration_s``: truth ⊗ exp(noise), noise
    isotropic N(0, sigma_rad²) per body axis; a fraction of them replaced by rotations of
    ``outlier_angle_rad`` about random axes; none inside the ``dropouts_s`` (start, end) windows."""
    rng = np.random.default_rng(seed)
    t = t0_s + np.arange(0.0, duration_s, 1.0 / rate_hz)
    keep = np.ones(t.size, dtype=bool)
    for a, b in dropouts_s:
        keep &= ~((t >= a) & (t < b))
    t = t[keep]
    q_true = scenario.sample(t).q_eb
    noise = rng.standard_normal((t.size, 3)) * sigma_rad
    out = rng.random(t.size) < outlier_fraction
    axes = rng.standard_normal((t.size, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    noise[out] = axes[out] * outlier_angle_rad
    q = quaternion_multiply(q_true, quaternion_from_rotvec(noise))
    return SimulatedVision(t_s=t, q_eb=q, arrival_s=t + latency_s, outlier=out)


def simulate_gyro_accel(
    scenario: Scenario,
    *,
    rate_hz: float,
    duration_s: float,
    seed: int,
    errors: SimpleImuErrors | None = None,
    lever_arm_b_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    t0_s: float = 0.0,
) -> tuple[ImuTable, dict[str, FloatArray]]:
    """IMU samples of ``scenario``: ``gyro = (I + S + M) ω + b(t) + n``, ``accel = f + b_a + n_a``.

    Returns the table and the drawn truths: ``bias_rad_s`` (N, 3) bias at each sample, ``sensitivity``
    (3, 3) ``I + S + M``.
    """
    e = errors or SimpleImuErrors()
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    t = t0_s + np.arange(0.0, duration_s, dt)
    if e.timestamp_jitter_s > 0.0:
        t = t + np.clip(rng.standard_normal(t.size) * e.timestamp_jitter_s, -0.45 * dt, 0.45 * dt)
    if e.drop_probability > 0.0:
        t = t[rng.random(t.size) >= e.drop_probability]
    st = scenario.sample(t)
    sens = np.eye(3) + np.diag(rng.standard_normal(3) * e.scale_factor)
    off = rng.standard_normal((3, 3)) * e.misalignment_rad
    sens += off - np.diag(np.diag(off))
    b0 = rng.standard_normal(3) * e.turn_on_bias_rad_s
    steps = rng.standard_normal((t.size, 3)) * e.gyro_bias_rw_rad_s2_rthz * math.sqrt(dt)
    steps[0] = 0.0
    bias = b0 + np.cumsum(steps, axis=0)
    gyro = st.omega_b_rad_s @ sens.T + bias
    gyro += rng.standard_normal(gyro.shape) * e.gyro_noise_density_rad_s_rthz * math.sqrt(rate_hz)
    ba = rng.standard_normal(3) * e.accel_bias_m_s2
    accel = st.specific_force_b(lever_arm_b_m) + ba
    accel += rng.standard_normal(accel.shape) * e.accel_noise_density_m_s2_rthz * math.sqrt(rate_hz)
    return ImuTable(t_s=t, gyro_rad_s=gyro, accel_m_s2=accel), {"bias_rad_s": bias, "sensitivity": sens}
