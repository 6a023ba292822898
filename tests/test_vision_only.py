"""The vision-only tracker (fusion service's fallback while the IMU is lost): tracking, gating, wrap, honest 1σ."""

from __future__ import annotations

import math

import numpy as np

from fusion.vision_only import VisionOnlyTracker

RATE_DEG_S = np.array([10.0, -5.0, 20.0])
SIGMA_DEG = 0.2
RATE_TOL_DEG_S = 2.0
"""The tracker follows a manoeuvring rig (high bandwidth), so its rate at one instant is noisy (≈ 8°/s 1σ at
0.2° / 25 Hz); averaged over the last 2 s of a constant-rate ramp it is within 2°/s."""
WITHIN_1SIGMA_BAND = (0.55, 0.80)
"""Fraction of per-axis errors inside the tracker's 1σ on a noisy ramp (0.68 for an honest Gaussian 1σ)."""


def _ramp(seed: int, n: int = 100, rate_hz: float = 25.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    truth = np.radians(np.array([5.0, 2.0, 170.0]) + RATE_DEG_S * t[:, None])
    meas = truth + rng.normal(0.0, math.radians(SIGMA_DEG), truth.shape)
    return t, truth, meas


def test_tracks_a_constant_rate_ramp_and_learns_its_rate() -> None:
    t, _truth, meas = _ramp(1)
    tracker = VisionOnlyTracker()
    sigma = np.full(3, math.radians(SIGMA_DEG))
    rates = []
    for ti, zi in zip(t, meas, strict=True):
        assert tracker.update(float(ti), zi, sigma)
        rates.append(tracker.euler_rate_rad_s)
    assert tracker.accepted == len(t) and tracker.rejected == 0
    np.testing.assert_allclose(np.degrees(np.mean(rates[-50:], axis=0)), RATE_DEG_S, atol=RATE_TOL_DEG_S)


def test_yaw_crosses_180_without_a_jump() -> None:
    """The ramp's yaw goes 170° → 250° (wrapped to −110°): the innovation is wrapped, nothing is rejected."""
    t, truth, meas = _ramp(2)
    tracker = VisionOnlyTracker()
    sigma = np.full(3, math.radians(SIGMA_DEG))
    for ti, zi in zip(t, np.asarray(np.angle(np.exp(1j * meas))), strict=True):
        assert tracker.update(float(ti), zi, sigma)
    err = np.angle(np.exp(1j * (tracker.euler_rad - truth[-1])))
    assert np.all(np.abs(np.degrees(err)) < 5 * SIGMA_DEG)


def test_a_wild_message_and_an_old_one_are_rejected_and_leave_the_state_untouched() -> None:
    t, _truth, meas = _ramp(3, n=50)
    tracker = VisionOnlyTracker()
    sigma = np.full(3, math.radians(SIGMA_DEG))
    for ti, zi in zip(t, meas, strict=True):
        tracker.update(float(ti), zi, sigma)
    before = (tracker.t_s, tracker.euler_rad, tracker.sigma_rad)
    wild = meas[-1] + np.radians([90.0, 0.0, 0.0])
    assert not tracker.update(float(t[-1]) + 0.04, wild, sigma)
    assert not tracker.update(float(t[-1]) - 0.5, meas[-5], sigma)
    assert tracker.rejected == 2
    assert tracker.t_s == before[0]
    np.testing.assert_array_equal(tracker.euler_rad, before[1])
    np.testing.assert_array_equal(tracker.sigma_rad, before[2])


def test_sigma_is_honest_on_a_noisy_ramp() -> None:
    inside = []
    sigma = np.full(3, math.radians(SIGMA_DEG))
    for seed in range(10, 30):
        t, truth, meas = _ramp(seed)
        tracker = VisionOnlyTracker()
        for k, (ti, zi) in enumerate(zip(t, meas, strict=True)):
            tracker.update(float(ti), zi, sigma)
            if k >= 25:
                err_rad = np.angle(np.exp(1j * (tracker.euler_rad - truth[k])))
                inside.append(np.abs(err_rad) <= tracker.sigma_rad)
    fraction = float(np.mean(inside))
    assert WITHIN_1SIGMA_BAND[0] <= fraction <= WITHIN_1SIGMA_BAND[1], fraction
