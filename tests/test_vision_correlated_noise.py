"""Vision errors correlated from frame to frame (a white part plus a first-order Gauss–Markov part, as the
vision noise model of :mod:`fusion.vision_noise` assumes): the fused 1σ stays honest, forward and smoothed,
over seeds and scenarios, and the estimate itself is the white-noise filter's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.conventions import (
    euler_error_rad,
    euler_from_quaternion,
    quaternion_from_rotvec,
    quaternion_multiply,
)
from fusion.filter_settings import FilterSettings
from fusion.filter_sim import simulate_gyro_accel, truth_table
from fusion.formats import AttitudeTable
from fusion.motion import make_scenario
from fusion.offline import fuse_offline
from fusion.vision_noise import correlated_excess_variance

IMU_RATE_HZ = 100.0
VISION_RATE_HZ = 50.0
DURATION_S = 16.0
T_FROM_S = 3.0
VISION_SIGMA_DEG = 0.05
CORRELATED_FRACTION = 0.8
CORRELATION_TIME_S = 0.2
SEEDS = (1, 2, 3)
COVERAGE_RANGE = (0.55, 0.92)
"""Fraction of errors within 1σ, per axis, pooled over the seeds and both scenarios (0.68 if honest). Measured:
forward 0.60 / 0.60 / 0.63, smoothed 0.70 / 0.68 / 0.90 (smoothed yaw is conservative: the model's steady-gain
approximation); errors correlated over ~0.2 s leave ~60 independent samples per run, hence the width."""
WHITE_MODEL_MAX_COVERAGE = 0.5
"""The same data with the white-noise model (correlated fraction 0): the 1σ is optimistic."""


def _correlated_vision(scenario: str, seed: int) -> AttitudeTable:
    """50 Hz vision = truth ⊗ exp(w + c): w white, c Gauss–Markov (τ = CORRELATION_TIME_S), per body axis."""
    sc = make_scenario(scenario)
    t = np.arange(0.0, DURATION_S, 1.0 / VISION_RATE_HZ) + 0.0031
    rng = np.random.default_rng(500 + seed)
    sig = math.radians(VISION_SIGMA_DEG)
    phi = math.exp(-1.0 / (VISION_RATE_HZ * CORRELATION_TIME_S))
    sc_c = sig * math.sqrt(CORRELATED_FRACTION)
    c = np.empty((t.size, 3))
    c[0] = rng.normal(0.0, sc_c, 3)
    for k in range(1, t.size):
        c[k] = phi * c[k - 1] + rng.normal(0.0, sc_c * math.sqrt(1.0 - phi * phi), 3)
    w = rng.normal(0.0, sig * math.sqrt(1.0 - CORRELATED_FRACTION), (t.size, 3))
    q = quaternion_multiply(truth_table(sc, t).q_eb, quaternion_from_rotvec(w + c))
    cov = np.broadcast_to(np.eye(3) * sig**2, (t.size, 3, 3)).copy()
    return AttitudeTable(t_s=t, euler_rad=euler_from_quaternion(q), q_eb=q, cov_rotvec_rad2=cov)


def _coverage_and_rms(settings: FilterSettings, smooth: bool) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    inside, sq, q_out = [], [], []
    for scenario in ("paper-pitch", "rig-3dof"):
        for seed in SEEDS:
            imu, _ = simulate_gyro_accel(make_scenario(scenario), rate_hz=IMU_RATE_HZ, duration_s=DURATION_S,
                                         seed=seed)  # fmt: skip
            out = fuse_offline(imu, _correlated_vision(scenario, seed), settings, smooth=smooth)
            assert out.sigma_rad is not None and out.q_eb is not None
            k = out.t_s >= T_FROM_S
            err = np.abs(euler_error_rad(out.euler_rad[k], truth_table(make_scenario(scenario), out.t_s[k]).euler_rad))
            inside.append(err <= out.sigma_rad[k])
            sq.append(err**2)
            q_out.append(out.q_eb)
    return np.mean(np.concatenate(inside), axis=0), np.sqrt(np.mean(np.concatenate(sq), axis=0)), q_out


@pytest.mark.parametrize("smooth", [False, True], ids=["forward", "smoothed"])
def test_fused_sigma_is_honest_with_correlated_vision(smooth: bool) -> None:
    model = FilterSettings(vision_correlated_fraction=CORRELATED_FRACTION, vision_correlation_time_s=CORRELATION_TIME_S)
    cov, rms, q = _coverage_and_rms(model, smooth)
    assert np.all((cov >= COVERAGE_RANGE[0]) & (cov <= COVERAGE_RANGE[1])), cov
    # Negative control: the white-noise model on the same data is overconfident; its estimate is the same.
    cov_w, rms_w, q_w = _coverage_and_rms(FilterSettings(vision_correlated_fraction=0.0), smooth)
    assert np.all(cov_w < WHITE_MODEL_MAX_COVERAGE), cov_w
    assert all(np.array_equal(a, b) for a, b in zip(q, q_w, strict=True))
    assert np.array_equal(rms, rms_w)


def test_correlated_excess_limits() -> None:
    # White errors add nothing; a constant error passes whole into both the filter's and the smoother's estimate.
    assert correlated_excess_variance(0.05, 0.0) == (0.0, 0.0)
    gf, gs = correlated_excess_variance(0.05, 1.0)
    gf0, gs0 = 0.05 / 1.95, (0.05 / 1.95) ** 2 * (1 + 0.95**2) / (1 - 0.95**2)
    assert gf + gf0 == pytest.approx(1.0, abs=1e-6) and gs + gs0 == pytest.approx(1.0, abs=1e-6)
    # Against the sums they close: the forward filter's weights K(1 − K)^j, the smoother's ∝ (1 − K)^|j|.
    K, phi = 0.04, 0.95
    j = np.arange(2000)
    w = K * (1 - K) ** j
    C = phi ** np.abs(j[:, None] - j[None, :])
    assert correlated_excess_variance(K, phi)[0] == pytest.approx(w @ C @ w - w @ w, rel=1e-9)
    jj = np.arange(-1000, 1001)
    ws = (1 - K) ** np.abs(jj)
    ws /= ws.sum()
    Cs = phi ** np.abs(jj[:, None] - jj[None, :])
    assert correlated_excess_variance(K, phi)[1] == pytest.approx(ws @ Cs @ ws - ws @ ws, rel=1e-6)
