"""The camera-to-IMU time offset state, seeded and short (bench/fusion.py --offsets is the full study): the
offset is found for instantaneous and interval-mean samples, the fused error and consistency match the
zero-offset run, and t̂_d does not drift while the model is still."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.conventions import attitude_error_rotvec
from fusion.ekf import AttitudeFilter, FilterSettings
from fusion.filter_sim import simulate_gyro_accel, simulate_vision
from fusion.formats import ImuTable
from fusion.motion import Scenario, make_scenario

IMU_RATE_HZ = 200.0
VISION_RATE_HZ = 50.0
VISION_SIGMA_RAD = math.radians(0.05)
DURATION_S = 20.0
WARMUP_S = 5.0
SEEDS = 3

TD_TOL_S = 0.3e-3
"""|t̂_d − expected| at the end of each run (the bench's target is 0.2 ms at 30 s over 10 seeds)."""
RMS_RATIO_MAX = 1.15
"""Fused RMS (worst axis, mean over seeds) / the zero-offset run's."""
STILL_DRIFT_MAX_S = 1e-9
"""t̂_d change over a still run (unobservable there: the update leaves it alone)."""


def _interval_mean(sc: Scenario, imu: ImuTable) -> ImuTable:
    """Motion part replaced by its mean over the interval before each stamp (8-point rule)."""
    dt = 1.0 / IMU_RATE_HZ
    w0 = sc.sample(imu.t_s).omega_b_rad_s
    wm = np.mean([sc.sample(imu.t_s - dt * (k + 0.5) / 8.0).omega_b_rad_s for k in range(8)], axis=0)
    return ImuTable(t_s=imu.t_s, gyro_rad_s=imu.gyro_rad_s + wm - w0, accel_m_s2=imu.accel_m_s2)


def _run(td_s: float, convention: str, seed: int) -> tuple[np.ndarray, float, float]:
    """Per-axis RMS (rad) after WARMUP_S, time-averaged NEES and t̂_d (s) of one live run; the IMU stamps
    are on their own clock t + t_d, vision at true capture times (t_imu = t_cam + t_d)."""
    sc = make_scenario("rig-3dof")
    imu, _ = simulate_gyro_accel(sc, rate_hz=IMU_RATE_HZ, duration_s=DURATION_S, seed=seed)
    if convention == "interval-mean":
        imu = _interval_mean(sc, imu)
    vis = simulate_vision(sc, rate_hz=VISION_RATE_HZ, duration_s=DURATION_S, sigma_rad=VISION_SIGMA_RAD,
                          seed=100 + seed, t0_s=0.0021, latency_s=0.03)  # fmt: skip
    filt = AttitudeFilter(FilterSettings(vision_correlated_fraction=0.0))  # white simulated vision: no consider term
    t_imu = (imu.t_s + td_s).tolist()
    arr = (vis.arrival_s + td_s).tolist()
    j = 0
    rows = []
    for i, t in enumerate(t_imu):
        while j < len(arr) and arr[j] <= t:
            filt.add_vision(float(vis.t_s[j]), vis.q_eb[j])
            j += 1
        if filt.advance_imu(t, imu.gyro_rad_s[i], imu.accel_m_s2[i]):
            rows.append(filt.raw_state())
    t_out = np.array([r[0] for r in rows])
    k = t_out >= WARMUP_S
    q = np.array([r[1] for r in rows])[k]
    P = np.array([r[3] for r in rows])[k]
    d = attitude_error_rotvec(sc.sample(t_out[k]).q_eb, q)
    nees = np.einsum("ni,ni->n", d, np.linalg.solve(P, d[..., None])[..., 0])
    return np.sqrt(np.mean(d**2, axis=0)), float(nees.mean()), filt.time_offset_s


@pytest.mark.parametrize("convention", ["instant", "interval-mean"])
def test_time_offset_is_found_and_costs_no_accuracy(convention: str) -> None:
    half = 0.5 / IMU_RATE_HZ if convention == "interval-mean" else 0.0
    ref = np.mean([_run(0.0, convention, s)[0] for s in range(SEEDS)], axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * SEEDS) / SEEDS
    for td in (-10e-3, 15e-3):
        runs = [_run(td, convention, s) for s in range(SEEDS)]
        for _, _, td_hat in runs:
            assert abs(td_hat - (td + half)) < TD_TOL_S, (td, td_hat)
        rms = np.mean([r[0] for r in runs], axis=0)
        assert np.max(rms / ref) <= RMS_RATIO_MAX, (td, rms / ref)
        nees = float(np.mean([r[1] for r in runs]))
        assert lo <= nees <= hi, (td, nees)


def test_time_offset_does_not_drift_while_still() -> None:
    sc = make_scenario("static")
    imu, _ = simulate_gyro_accel(sc, rate_hz=IMU_RATE_HZ, duration_s=10.0, seed=1)
    vis = simulate_vision(sc, rate_hz=VISION_RATE_HZ, duration_s=10.0, sigma_rad=VISION_SIGMA_RAD, seed=2)
    filt = AttitudeFilter(FilterSettings(delay_horizon_s=0.0))
    j = 0
    for i, t in enumerate(imu.t_s.tolist()):
        while j < vis.t_s.size and vis.t_s[j] <= t:
            filt.add_vision(float(vis.t_s[j]), vis.q_eb[j])
            j += 1
        filt.advance_imu(t, imu.gyro_rad_s[i], imu.accel_m_s2[i])
    assert filt.counters["vision_accepted"] > 0.95 * vis.t_s.size
    assert abs(filt.time_offset_s) < STILL_DRIFT_MAX_S
    assert math.sqrt(filt.state.P[-1, -1]) > 0.9 * FilterSettings().time_offset_sigma_s  # nothing learned


SMOOTHER_RECORD_TOL = 1e-18
"""Round-off allowed in ``P_pred − Φ P Φᵀ`` (rad², s²…): the recorded process noise must be a covariance."""


def test_smoother_record_is_consistent_with_the_time_offset_and_gauss_markov_states() -> None:
    """The smoother's recorded transition Φ must be the one the filter propagated with: ``P_pred − Φ P Φᵀ`` (the
    process noise) positive semi-definite at every step, so the smoothed covariance is one too. (The recorded Φ
    once decayed the time offset like a Gauss–Markov bias state: smoothed attitude variances came out negative
    for ~0.1 s after initialisation.)"""
    from fusion.offline import fuse_offline, run_forward
    from imu.filter_presets import settings_for_imu_model
    from imu.presets import get_preset
    from imu.simulator import simulate_imu

    sc = make_scenario("rig-3dof")
    model = get_preset("mpu6050")
    imu = simulate_imu(sc, rate_hz=IMU_RATE_HZ, duration_s=3.0, model=model, seed=7)
    vis = simulate_vision(sc, rate_hz=VISION_RATE_HZ, duration_s=3.0, sigma_rad=VISION_SIGMA_RAD, seed=8)
    settings = settings_for_imu_model(model, IMU_RATE_HZ)
    assert settings.time_offset_state and settings.gyro_bias_gm_states  # both kinds of state in one filter
    _, rec = run_forward(imu, vis.table(sigma_rad=VISION_SIGMA_RAD), settings, smoother=True)
    worst = math.inf
    for prev, ep in zip(rec.epochs, rec.epochs[1:], strict=False):
        if ep.brk or ep.Phi is None or ep.P_pred is None or prev.P is None:
            continue
        Q = ep.P_pred - ep.Phi @ prev.P @ ep.Phi.T
        worst = min(worst, float(np.linalg.eigvalsh(0.5 * (Q + Q.T))[0]))
    assert worst > -SMOOTHER_RECORD_TOL, worst
    out = fuse_offline(imu, vis.table(sigma_rad=VISION_SIGMA_RAD), settings, smooth=True)
    assert out.cov_rotvec_rad2 is not None
    assert np.linalg.eigvalsh(out.cov_rotvec_rad2)[:, 0].min() > 0.0


LIVE_OFFLINE_MAX_DEG = 1e-6
"""Live per-sample fusion vs ``fuse_offline`` on the same samples, with every measurement delivered before it is
due: the same computation (measured 1.6e-15°; the bound leaves room for a compiled kernel's round-off)."""
CAUSAL_WINDOW_S = 3.0
"""Delivered at capture time instead, measurements due in the live filter's past (t̂_d < 0 while it converges)
are applied by rewinding, but outputs already published stay as they were; offline has every measurement in time.
The two then differ only while t̂_d converges (measured: 0.73° in the first 2 s, 1.6e-15° after 3 s)."""


@pytest.mark.parametrize("delivery", ["before_due", "at_capture"])
def test_live_fusion_reproduces_offline_with_the_time_offset_state(delivery: str) -> None:
    """With t̂_d estimated, live and offline fusion are one computation; the only difference is causal."""
    from fusion.conventions import euler_from_quaternion
    from fusion.formats import AttitudeTable
    from fusion.offline import fuse_offline

    sc = make_scenario("paper-pitch")
    imu, _ = simulate_gyro_accel(sc, rate_hz=400.0, duration_s=6.0, seed=3)
    vis = simulate_vision(sc, rate_hz=25.0, duration_s=6.0, sigma_rad=math.radians(0.3), seed=4, t0_s=0.0021)
    settings = FilterSettings(time_offset_output_clock="imu", delay_horizon_s=0.0, history_s=2.0)
    sigma = np.full(3, math.radians(0.3))
    table = AttitudeTable(t_s=vis.t_s, euler_rad=euler_from_quaternion(vis.q_eb),
                          sigma_rad=np.tile(sigma, (len(vis.t_s), 1)), q_eb=vis.q_eb)
    offline = fuse_offline(imu, table, settings)
    lead_s = 0.03 if delivery == "before_due" else 0.0
    arrival = (vis.t_s - lead_s).tolist()
    filt = AttitudeFilter(settings)
    live: dict[int, np.ndarray] = {}
    j = 0
    for i, t in enumerate(imu.t_s.tolist()):
        while j < len(arrival) and arrival[j] <= t:
            filt.add_vision(float(vis.t_s[j]), vis.q_eb[j], sigma)
            j += 1
        est = filt.add_imu(t, imu.gyro_rad_s[i], imu.accel_m_s2[i])
        if est is not None:
            live[round(float(est.t_s) * 1e9)] = np.asarray(est.q_eb)
    keys = np.round(offline.t_s * 1e9).astype(np.int64)
    assert all(int(k) in live for k in keys)
    err_deg = np.degrees(np.linalg.norm(
        attitude_error_rotvec(np.array([live[int(k)] for k in keys]), offline.q_eb), axis=1))
    rewinds = filt.counters["rewinds"]
    if delivery == "before_due":
        assert rewinds == 0
        assert float(err_deg.max()) <= LIVE_OFFLINE_MAX_DEG
    else:
        assert rewinds > 0, "no measurement was due in the past: the case does not test the causal difference"
        assert float(err_deg[offline.t_s >= CAUSAL_WINDOW_S].max()) <= LIVE_OFFLINE_MAX_DEG


def test_vision_clock_outputs_from_views_equal_the_gathered_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where every sample is its own nearest (|t̂_d| below half an IMU interval) the vision-clock outputs are built
    from views: bit for bit what the general path (gathering the nearest samples) gives."""
    from fusion import offline
    from fusion.conventions import quaternion_normalize

    rng = np.random.default_rng(3)
    n = 2000
    t = np.cumsum(rng.uniform(0.9e-3, 1.1e-3, n))
    q = quaternion_normalize(rng.normal(size=(n, 4)))
    w = rng.normal(size=(n, 3))
    A = rng.normal(size=(n, 3, 3)) * 1e-3
    P = np.einsum("nij,nkj->nik", A, A)
    c, v = rng.normal(size=(n, 3)) * 1e-6, rng.uniform(1e-8, 1e-6, n)
    for td in (np.full(n, 2e-5), np.full(n, -7.3e-3)):  # own nearest; ~7 samples away (the general path)
        own = offline._to_vision_clock(t, q, w, td, P, c, v)
        with monkeypatch.context() as m:
            m.setattr(offline.np, "array_equal", lambda *_a, **_k: False)
            gathered = offline._to_vision_clock(t, q, w, td, P, c, v)
        assert own[0].tobytes() == gathered[0].tobytes() and own[1].tobytes() == gathered[1].tobytes()
    assert P.tobytes() == np.einsum("nij,nkj->nik", A, A).tobytes()  # the input covariance is left alone
