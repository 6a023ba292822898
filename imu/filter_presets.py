"""IMU preset → filter settings: the EKF's noise, bias and calibration priors from an :mod:`imu.presets` error
model (:class:`imu.model.ImuModel`), used by ``rig fuse`` and the fusion service alike."""

from __future__ import annotations

import math

import numpy as np

from fusion.ekf import FilterSettings
from imu.model import LOWPASS_MAX_FRACTION_OF_RATE, ImuModel, flicker_weights

__all__ = ["BIAS_TRACKING_TIME_S", "settings_for_imu_model"]

BIAS_TRACKING_TIME_S = 3.0
"""Time scale (s) over which the filter's bias estimate averages with 0.05° vision at 50–100 Hz (its
bandwidth (q_b/r)^¼ ≈ 0.5–1 rad/s): the bias-instability and temperature terms are matched to a random walk
there."""


def settings_for_imu_model(model: ImuModel, rate_hz: float, base: FilterSettings | None = None) -> FilterSettings:
    """Filter settings for an IMU error model (an :mod:`imu.presets` preset) sampled at ``rate_hz``.

    Gyro white noise includes the quantisation noise (LSB²/12 per sample). The bias random walk adds, to the
    rate random walk, the random-walk equivalent over the filter's bias-tracking time τ
    (:data:`BIAS_TRACKING_TIME_S`) of the bias instability (Allan floor 0.664·B matched at τ: 0.664·B·√(3/τ)).
    A model with a bias temperature coefficient turns on the filter's temperature states (prior from the
    coefficient's 1σ), driven by the samples' ``temp_c``; the random-walk equivalent of the warm-up drift
    (k_T·|ΔT|/τ_T, a ramp a ≈ a random walk a·√τ) is kept as ``gyro_temp_drift_rw_rad_s2_rthz`` for samples
    without a temperature. Both equivalents measured in ``bench/fusion.py``: with a 10 s equivalent and no
    temperature term the average NEES was ≈ 4 instead of 3. Turn-on bias, scale factor and misalignment
    priors come from the model's 1σ figures; ``imu_delay_s`` is the group delay of the model's gyro
    low-pass filter (bandwidth_hz) at low frequency.
    """
    g, a = model.gyro, model.accel
    delay = _lowpass_delay_s(g.bandwidth_hz, rate_hz)
    quant = g.lsb_rad_s / math.sqrt(12.0 * rate_hz) if g.lsb_rad_s > 0 else 0.0
    noise = math.hypot(g.noise_density_rad_s_rthz, quant)
    tau = BIAS_TRACKING_TIME_S
    # Bias instability: the model's own Gauss–Markov parts. The fastest becomes the filter's Gauss–Markov
    # states; each slower one (time constant T ≫ the bias-tracking time) enters the random walk with the
    # variance its increments grow by at short lags, 2σ²/T per second.
    gm_var = flicker_weights(g.bias_correlation_times_s, g.bias_instability_rad_s)
    gm_times = g.bias_correlation_times_s
    fast = next((j for j, v in enumerate(gm_var) if v > 0.0), None)
    q_slow = sum(2.0 * float(v) / t for j, (v, t) in enumerate(zip(gm_var, gm_times, strict=True)) if j != fast)
    tp = model.temperature
    ramp = g.temp_coeff_rad_s_per_c * abs(tp.final_c - tp.start_c) / tp.time_constant_s
    bias_rw = math.sqrt(g.rate_random_walk_rad_s2_rthz**2 + q_slow)
    return FilterSettings.from_imu_noise(
        gyro_noise_density_rad_s_rthz=max(noise, 1e-7),
        gyro_bias_rw_rad_s2_rthz=bias_rw,
        turn_on_bias_rad_s=max(g.turn_on_bias_rad_s, 1e-5),
        accel_noise_density_m_s2_rthz=a.noise_density_m_s2_rthz,
        accel_bias_m_s2=a.turn_on_bias_m_s2,
        rate_hz=rate_hz,
        scale_error=max(g.scale_factor_ppm * 1e-6, 1e-5),
        misalignment_rad=max(g.misalignment_rad, 1e-5),
        imu_delay_s=delay,
        g_sensitivity_rad_s_per_m_s2=g.g_sensitivity_rad_s_per_m_s2,
        temp_coeff_rad_s_per_c=g.temp_coeff_rad_s_per_c,
        temp_drift_rw_rad_s2_rthz=ramp * math.sqrt(tau),
        bias_gm_sigma_rad_s=0.0 if fast is None else math.sqrt(float(gm_var[fast])),
        bias_gm_time_s=3.0 if fast is None else float(gm_times[fast]),
        base=base,
    )


def _lowpass_delay_s(bandwidth_hz: float, rate_hz: float) -> float:
    """Low-frequency group delay (s) of the simulator's 2nd-order Butterworth gyro low-pass (0 when off).

    The same operations as ``scipy.signal.butter(2, f_c / (f_s / 2))`` (prototype poles, pre-warped low-pass,
    bilinear transform, polynomial expansion) and ``scipy.signal.group_delay`` at 1e-3 rad/sample, in numpy:
    the same float64 result without importing scipy.signal (over a second of ``rig fuse``'s start-up)."""
    if not 0.0 < bandwidth_hz < LOWPASS_MAX_FRACTION_OF_RATE * rate_hz:
        return 0.0
    wn = bandwidth_hz / (0.5 * rate_hz)
    warped = float(2 * 2.0 * np.tan(np.pi * wn / 2.0))
    poles = warped * -np.exp(1j * np.pi * np.arange(-1, 2, 2, dtype=np.float64) / 4)  # 2nd order
    k = 1.0 * warped**2
    p_z = (4.0 + poles) / (4.0 - poles)
    k_z = k * np.real(1.0 / np.prod(4.0 - poles))
    b = np.multiply(np.atleast_1d(np.asarray(k_z)), _poly(-np.ones(2)))
    a = _poly(p_z)
    c = np.convolve(b, np.conjugate(a[::-1]))
    z = np.exp(-1j * (2 * np.pi * np.atleast_1d(1e-3) / (2 * np.pi)))
    num = np.polyval((c * np.arange(c.size))[::-1], z)
    den = np.polyval(c[::-1], z)
    return float(np.real(num / den)[0] - a.size + 1) / rate_hz


def _poly(zeros: np.ndarray) -> np.ndarray:
    """Polynomial coefficients from roots, as scipy.signal's (real where the roots are conjugate pairs)."""
    a = np.ones((1,), dtype=zeros.dtype)
    one = np.ones_like(zeros[0])
    for zero in zeros:
        a = np.convolve(a, np.stack((one, -zero)), mode="full")
    if np.iscomplexobj(a) and np.all(np.sort(np.imag(zeros)) == np.sort(np.imag(np.conj(zeros)))):
        a = np.array(np.real(a), copy=True)
    return a
