"""Behaviour of the attitude filter: math helpers, settings, initialisation, delays, gating, recovery, flags.

Seeded simulated data from :mod:`fusion.filter_sim` (small stand-alone IMU model, vision = truth ⊗ noise).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from fusion.conventions import (
    attitude_error_rotvec,
    euler_from_quaternion,
    euler_rates_from_body_rates,
    matrix_from_quaternion,
    quaternion_from_rotvec,
    quaternion_multiply,
    rotvec_from_quaternion,
)
from fusion.ekf import FLAG_BITS, AttitudeFilter, FilterSettings, FusedEstimate, FusionFlags
from fusion.errors import RigInputError
from fusion.filter_math import euler_from_quat, euler_rate_rows, inv3, quat_exp, quat_log, quat_mul, rot_matrix_rows
from fusion.filter_sim import SimpleImuErrors, simulate_gyro_accel, simulate_vision, truth_table
from fusion.formats import ImuTable
from fusion.motion import make_scenario
from fusion.offline import fuse_offline, run_forward

DEG = math.pi / 180.0
VISION_SIGMA_RAD = 0.05 * DEG
WHITE_VISION = FilterSettings(vision_correlated_fraction=0.0)
"""The simulated vision of these tests has white errors (fusion.filter_sim): no correlated part to model."""
IMU_RATE_HZ = 200.0
VISION_RATE_HZ = 100.0
LATENCY_S = 0.030

SAME_STATE_TOL_RAD = 1e-9
"""Late / out-of-order / duplicated delivery must give the in-order result to round-off."""
TILT_INIT_TOL_DEG = 0.5
"""Accelerometer-tilt initialisation of a static rig (bias 0.03 m/s² ≈ 0.2°)."""
REINIT_TOL_DEG = 0.05
"""After re-initialising onto a shifted vision attitude, the estimate follows it this closely."""
STEADY_TOL_DEG = 0.03
"""Fused total attitude error (0.05° vision) well after convergence, per sample."""


def _data(name: str = "paper-pitch", duration_s: float = 8.0, seed: int = 0, **vision_kw: object):
    sc = make_scenario(name)
    imu, truth = simulate_gyro_accel(sc, rate_hz=IMU_RATE_HZ, duration_s=duration_s, seed=seed)
    vis = simulate_vision(
        sc,
        rate_hz=VISION_RATE_HZ,
        duration_s=duration_s,
        sigma_rad=VISION_SIGMA_RAD,
        seed=1000 + seed,
        t0_s=0.0031,
        latency_s=LATENCY_S,
        **vision_kw,  # type: ignore[arg-type]
    )
    return sc, imu, truth, vis


def _feed(filt: AttitudeFilter, imu: ImuTable, events: list[tuple[float, int]], vis) -> None:
    """Feed IMU samples and the vision measurements ``j`` that *arrive* at the given times (the rest at the end)."""
    events = sorted(events)
    k = 0
    for i in range(len(imu)):
        t = float(imu.t_s[i])
        while k < len(events) and events[k][0] <= t:
            j = events[k][1]
            filt.add_vision(float(vis.t_s[j]), vis.q_eb[j])
            k += 1
        filt.advance_imu(t, imu.gyro_rad_s[i], imu.accel_m_s2[i])
    for _, j in events[k:]:
        filt.add_vision(float(vis.t_s[j]), vis.q_eb[j])


# --- math helpers pinned to fusion.conventions -------------------------------------------------------------


def test_scalar_quaternion_helpers_match_conventions() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = rng.standard_normal(3) * rng.uniform(0.0, 3.0)
        b = rng.standard_normal(3) * 1e-5
        qa, qb = quaternion_from_rotvec(a), quaternion_from_rotvec(b)
        assert np.allclose(quat_exp(*a), qa, atol=1e-12)
        assert np.allclose(quat_exp(*b), qb, atol=1e-15)
        assert np.allclose(quat_mul(tuple(qa), tuple(qb)), quaternion_multiply(qa, qb), atol=1e-12)
        assert np.allclose(quat_log(tuple(qa)), rotvec_from_quaternion(qa), atol=1e-9)
        assert np.allclose(np.array(rot_matrix_rows(tuple(qa))).reshape(3, 3), matrix_from_quaternion(qa), atol=1e-12)
        e = euler_from_quaternion(qa)
        assert np.allclose(euler_from_quat(tuple(qa)), e, atol=1e-12)
        W = euler_rate_rows(tuple(e))
        w = rng.standard_normal(3)
        assert W is not None and np.allclose(np.array(W).reshape(3, 3) @ w, euler_rates_from_body_rates(e, w))
    S = rng.standard_normal((3, 3)) + 3.0 * np.eye(3)
    assert np.allclose(inv3(S), np.linalg.inv(S), atol=1e-12)
    assert np.all(np.isnan(inv3(np.ones((3, 3)))))  # singular: NaN, which every gate rejects
    locked = quaternion_from_rotvec(np.array([0.0, math.pi / 2, 0.0]))
    assert euler_rate_rows(euler_from_quat(tuple(locked))) is None
    assert np.allclose(euler_from_quat(tuple(locked)), euler_from_quaternion(locked), atol=1e-6)


# --- settings ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("gyro_noise_density_rad_s_rthz", -1.0),
        ("vision_sigma_rad", 0.0),
        ("calibration", "everything"),
        ("vision_gate_probability", 1.5),
        ("history_s", math.nan),
        ("lever_arm_b_m", (0.0, 1.0)),
        ("reinit_min_rejections", 0),
        ("gravity_enabled", "yes"),
        ("vision_sigma_scale", 0.0),
        ("init_confirm_rejections", 0),
    ],
)
def test_settings_reject_bad_values_naming_them(field: str, value: object) -> None:
    with pytest.raises(RigInputError, match=field):
        FilterSettings(**{field: value})  # type: ignore[arg-type]


def test_settings_from_mapping_and_imu_noise() -> None:
    with pytest.raises(RigInputError, match="bogus"):
        FilterSettings.from_mapping({"bogus": 1}, source="cfg.toml")
    s = FilterSettings.from_mapping({"calibration": "scale", "lever_arm_b_m": [0.1, 0, 0]})
    assert s.n_states == 9 + 1 and s.lever_arm_b_m == (0.1, 0.0, 0.0)  # + the time offset
    s2 = FilterSettings.from_imu_noise(
        gyro_noise_density_rad_s_rthz=1e-4,
        gyro_bias_rw_rad_s2_rthz=1e-5,
        turn_on_bias_rad_s=0.01,
        accel_noise_density_m_s2_rthz=0.004,
        g_sensitivity_rad_s_per_m_s2=1e-4,
    )
    assert s2.gyro_noise_density_rad_s_rthz == 1e-4
    assert s2.gyro_bias_sigma_rad_s > 0.01
    assert s2.g_sensitivity_states and s2.n_states == 24 + 1
    assert FilterSettings.from_mapping(s2.to_dict()) == s2


# --- initialisation and outputs ------------------------------------------------------------------------------


def test_outputs_none_until_vision_initialises_then_flagged_estimates() -> None:
    sc, imu, _, vis = _data(duration_s=2.0)
    filt = AttitudeFilter()
    first_vision_t = float(vis.t_s[0])
    outs = []
    j = 0
    for i in range(len(imu)):
        t = float(imu.t_s[i])
        while j < vis.t_s.size and vis.t_s[j] <= t:
            filt.add_vision(float(vis.t_s[j]), vis.q_eb[j])
            j += 1
        outs.append(filt.add_imu(t, imu.gyro_rad_s[i], imu.accel_m_s2[i]))
    assert outs[0] is None
    est = [o for o in outs if o is not None]
    assert est and isinstance(est[0], FusedEstimate)
    assert est[0].t_s >= first_vision_t
    assert all(o.flags.initialised and o.flags.vision_ok and not o.flags.coasting for o in est[5:])
    last = est[-1]
    truth = truth_table(sc, np.array([last.t_s]))
    err = np.linalg.norm(attitude_error_rotvec(truth.q_eb[0], last.q_eb))
    assert err < 0.1 * DEG
    # Euler rates come from the corrected body rates through the kinematic relation.
    assert np.allclose(last.euler_rate_rad_s, euler_rates_from_body_rates(last.euler_rad, last.body_rate_rad_s))
    snap = filt.snapshot()
    assert snap["initialised"] and snap["counters"]["vision_accepted"] > 100
    assert FusionFlags.from_bits(last.flags.to_bits()) == last.flags


def test_accelerometer_tilt_initialisation_without_vision() -> None:
    sc = make_scenario("static", offset_deg=(10.0, -5.0, 30.0))
    imu, _ = simulate_gyro_accel(sc, rate_hz=IMU_RATE_HZ, duration_s=3.0, seed=3)
    out = fuse_offline(imu, None, FilterSettings())
    flags = out.extra["flags"].astype(int)
    assert np.all(flags & FLAG_BITS["initialised"])
    assert np.all(flags & FLAG_BITS["yaw_unobserved"])
    assert np.all(flags & FLAG_BITS["coasting"])
    assert out.t_s[0] >= FilterSettings().accel_init_wait_s - 1e-9
    roll_pitch_err = np.rad2deg(out.euler_rad[-1, :2]) - np.array([10.0, -5.0])
    assert np.all(np.abs(roll_pitch_err) < TILT_INIT_TOL_DEG)
    assert out.extra["flags"][-1] != 0 and int(flags[-1]) & FLAG_BITS["gravity_used"]


def test_vision_after_tilt_init_takes_over_the_attitude() -> None:
    sc, imu, _, vis = _data(name="rig-3dof", duration_s=6.0)
    late = vis.t_s >= 2.0
    table = vis.table()
    from fusion.formats import AttitudeTable

    v2 = AttitudeTable(t_s=table.t_s[late], euler_rad=table.euler_rad[late], q_eb=table.q_eb[late])
    counters: dict[str, int] = {}
    out = fuse_offline(imu, v2, counters_out=counters)
    assert counters["reinitialisations"] == 1
    tr = truth_table(sc, out.t_s)
    err = np.rad2deg(np.linalg.norm(attitude_error_rotvec(tr.q_eb, out.q_eb), axis=1))
    assert np.all(err[out.t_s > 3.0] < 0.1)
    assert not np.any(out.extra["flags"][out.t_s > 2.1].astype(int) & FLAG_BITS["yaw_unobserved"])


# --- delays, ordering, duplicates ------------------------------------------------------------------------------


def test_late_out_of_order_and_duplicated_vision_give_the_in_order_result() -> None:
    _, imu, _, vis = _data(name="rig-3dof", duration_s=4.0)
    n = vis.t_s.size
    early = [(float(vis.t_s[j]) - 0.5, j) for j in range(n)]  # arrive before the IMU gets there: applied on time
    late = [(float(vis.arrival_s[j]), j) for j in range(n)]  # 30 ms after capture
    rng = np.random.default_rng(5)
    shuffled = [(float(vis.arrival_s[j] + rng.uniform(0.0, 0.1)), j) for j in range(n)]
    dup = range(0, n, 7)
    shuffled += [(float(vis.arrival_s[j] + 0.05), j) for j in dup]  # duplicates
    no_horizon = FilterSettings(delay_horizon_s=0.0)  # every late measurement rewinds the history
    f_a, f_b, f_c = AttitudeFilter(no_horizon), AttitudeFilter(no_horizon), AttitudeFilter(no_horizon)
    f_d, f_e = AttitudeFilter(), AttitudeFilter()  # default 50 ms horizon: late ones applied in order
    _feed(f_a, imu, early, vis)
    _feed(f_b, imu, late, vis)
    _feed(f_c, imu, shuffled, vis)
    _feed(f_d, imu, late, vis)
    _feed(f_e, imu, shuffled, vis)
    for f in (f_a, f_b, f_c, f_d, f_e):
        f.flush()
    assert f_a.counters["rewinds"] == 0 and f_a.counters["vision_accepted"] > 0.95 * n
    assert f_b.counters["rewinds"] == n
    assert f_c.counters["vision_duplicate"] == len(dup)
    assert f_d.counters["rewinds"] == 0
    assert 0 < f_e.counters["rewinds"] < n
    for other in (f_b, f_c, f_d, f_e):
        assert other.counters["vision_accepted"] == f_a.counters["vision_accepted"]
        # the whole retained history (0.5 s of states) is the in-order one
        assert len(other.history) == len(f_a.history)
        for ra, ro in zip(f_a.history, other.history, strict=True):
            assert ra.t_s == ro.t_s
            qa, qo = np.array(ra.state.q), np.array(ro.state.q)
            assert np.max(np.abs(attitude_error_rotvec(qo, qa))) < SAME_STATE_TOL_RAD
            assert np.allclose(ra.state.b, ro.state.b, atol=1e-12)  # bias
            assert np.allclose(ra.state.P, ro.state.P, rtol=1e-9, atol=1e-15)  # covariance


def test_too_old_and_future_measurements_are_rejected_and_counted() -> None:
    _, imu, _, vis = _data(duration_s=3.0)
    filt = AttitudeFilter(FilterSettings(delay_horizon_s=0.0, time_offset_state=False))  # stamps as given
    for i in range(len(imu)):
        filt.advance_imu(float(imu.t_s[i]), imu.gyro_rad_s[i], imu.accel_m_s2[i])
        if i == 10:
            assert filt.add_vision(float(imu.t_s[i]) - 0.001, vis.q_eb[0]).status == "initialised"
    t_end = float(imu.t_s[-1])
    assert filt.add_vision(t_end - 0.9, vis.q_eb[0]).status == "too_old"
    assert filt.add_vision(t_end + 5.0, vis.q_eb[0]).status == "future"
    assert filt.add_vision(t_end + 0.003, vis.q_eb[0]).status == "pending"
    assert filt.counters["vision_too_old"] == 1 and filt.counters["vision_future"] == 1
    with pytest.raises(RigInputError):
        filt.add_vision(t_end, [1.0, 0.0, math.nan, 0.0])
    with pytest.raises(RigInputError):
        filt.add_imu(t_end + 0.01, [0.0, 0.0], [0.0, 0.0, -9.8])


def test_irregular_and_missing_imu_samples() -> None:
    sc = make_scenario("rig-3dof")
    errors = SimpleImuErrors(timestamp_jitter_s=0.0008, drop_probability=0.05)
    imu, _ = simulate_gyro_accel(sc, rate_hz=IMU_RATE_HZ, duration_s=8.0, seed=9, errors=errors)
    # and one long hole of 0.2 s
    keep = ~((imu.t_s > 5.0) & (imu.t_s < 5.2))
    imu = ImuTable(t_s=imu.t_s[keep], gyro_rad_s=imu.gyro_rad_s[keep], accel_m_s2=imu.accel_m_s2[keep])
    vis = simulate_vision(sc, rate_hz=VISION_RATE_HZ, duration_s=8.0, sigma_rad=VISION_SIGMA_RAD, seed=19)
    counters: dict[str, int] = {}
    out = fuse_offline(imu, vis.table(), counters_out=counters)
    assert counters["imu_gaps"] >= 1
    assert np.any(out.extra["flags"].astype(int) & FLAG_BITS["imu_gap"])
    tr = truth_table(sc, out.t_s)
    err = np.rad2deg(np.linalg.norm(attitude_error_rotvec(tr.q_eb, out.q_eb), axis=1))
    assert np.sqrt(np.mean(err[out.t_s > 3.0] ** 2)) < STEADY_TOL_DEG


# --- gating and recovery ----------------------------------------------------------------------------------------


def test_nis_gate_rejects_outliers_and_counts_them() -> None:
    _, imu, _, vis = _data(duration_s=6.0, outlier_fraction=0.05)
    counters: dict[str, int] = {}
    fuse_offline(imu, vis.table(), counters_out=counters)
    n_out = int(np.count_nonzero(vis.outlier[1:]))
    assert n_out > 10
    assert counters["vision_rejected"] >= n_out
    assert counters["vision_rejected"] <= n_out + 0.01 * vis.t_s.size + 2
    assert counters["reinitialisations"] == 0


def test_reinitialise_from_vision_after_persistent_rejection() -> None:
    sc, imu, _, vis = _data(duration_s=8.0)
    shift = quaternion_from_rotvec(np.array([0.0, 0.0, 10.0 * DEG]))
    q = vis.q_eb.copy()
    after = vis.t_s >= 3.0
    q[after] = quaternion_multiply(shift, q[after])  # vision now says yaw + 10° (e.g. re-surveyed camera)
    from fusion.formats import AttitudeTable

    table = AttitudeTable(t_s=vis.t_s, euler_rad=np.zeros((vis.t_s.size, 3)), q_eb=q)
    counters: dict[str, int] = {}
    out = fuse_offline(imu, table, counters_out=counters)
    assert counters["reinitialisations"] == 1
    flags = out.extra["flags"].astype(int)
    reinit_t = out.t_s[np.nonzero(flags & FLAG_BITS["reinitialised"])[0][0]]
    s = FilterSettings()
    assert 3.0 + s.reinit_after_s <= reinit_t < 3.0 + s.reinit_after_s + 0.1
    rejected = (out.t_s > 3.1) & (out.t_s < reinit_t)
    assert np.all(flags[rejected] & FLAG_BITS["vision_rejected"])
    tr = truth_table(sc, out.t_s)
    target = quaternion_multiply(shift, tr.q_eb)
    err = np.rad2deg(np.linalg.norm(attitude_error_rotvec(target, out.q_eb), axis=1))
    assert np.all(err[out.t_s > reinit_t + 0.5] < REINIT_TOL_DEG)


def test_dropout_coasts_flagged_with_growing_sigma() -> None:
    _, imu, _, vis = _data(duration_s=10.0, dropouts_s=((4.0, 7.0),))
    out = fuse_offline(imu, vis.table(), WHITE_VISION)
    flags = out.extra["flags"].astype(int)
    s = FilterSettings()
    coast = (flags & FLAG_BITS["coasting"]) != 0
    expect = (out.t_s > 4.0 + s.vision_timeout_s + 0.02) & (out.t_s < 7.0)
    assert np.all(coast[expect])
    assert not np.any(coast[(out.t_s > 7.05) | ((out.t_s > 1.0) & (out.t_s < 4.0))])
    # Yaw has no aiding while coasting (gravity bounds roll and pitch): its σ grows.
    sig = out.sigma_rad[:, 2]
    idx = np.searchsorted(out.t_s, [4.05, 5.0, 6.0, 6.99])
    assert np.all(np.diff(sig[idx]) > 0.0)
    assert sig[idx[-1]] > 2.0 * sig[idx[0]]


# --- gravity / lever arm -------------------------------------------------------------------------------------------


def test_gravity_update_with_lever_arm_compensation_bounds_tilt_imu_only() -> None:
    sc = make_scenario("paper-pitch")
    arm = (0.25, 0.0, -0.1)
    imu, _ = simulate_gyro_accel(sc, rate_hz=IMU_RATE_HZ, duration_s=20.0, seed=4, lever_arm_b_m=arm)
    base = FilterSettings(accel_init_wait_s=0.0)
    errs = {}
    for label, s in (("comp", base.replace(lever_arm_b_m=arm)), ("none", base)):
        out = fuse_offline(imu, None, s)
        tr = truth_table(sc, out.t_s)
        k = out.t_s > 5.0
        errs[label] = float(np.sqrt(np.mean(np.rad2deg(out.euler_rad[k, 1] - tr.euler_rad[k, 1]) ** 2)))
    assert errs["comp"] < 0.3
    assert errs["comp"] < 0.5 * errs["none"]


# --- smoother ---------------------------------------------------------------------------------------------------


def test_rts_smoother_improves_accuracy_and_sigma() -> None:
    sc, imu, _, vis = _data(name="rig-3dof", duration_s=8.0, seed=2)
    fwd = fuse_offline(imu, vis.table(), smooth=False)
    smo = fuse_offline(imu, vis.table(), smooth=True)
    assert np.array_equal(fwd.t_s, smo.t_s)
    k = (fwd.t_s > 2.0) & (fwd.t_s < 7.0)
    tr = truth_table(sc, fwd.t_s)

    def rms(t):
        return float(np.sqrt(np.mean(np.sum(attitude_error_rotvec(tr.q_eb[k], t.q_eb[k]) ** 2, axis=1))))

    assert rms(smo) < 0.85 * rms(fwd)
    assert np.all(smo.sigma_rad[k] <= fwd.sigma_rad[k] + 1e-12)
    # recorded forward pass carries what the smoother needs
    _, rec = run_forward(imu, vis.table(), smoother=True)
    assert sum(ep.Phi is not None for ep in rec.epochs) > len(imu)


# --- measured behaviour on a low-cost MEMS IMU (imu.simulator), vision 0.05° with 30 ms latency -------------------

ACCURACY_RATIO = 0.3
"""Fused per-axis RMS / vision sigma (issue 6 target; measured ≈ 0.13–0.2)."""
ACCURACY_SEEDS = (0, 1, 2, 3)
ACCURACY_RATIO_ONE_SEED = 0.4
"""No single 10 s window may be far off the mean target."""
EULER_RATE_RMS_RAD_S = 0.003
"""Euler-rate RMS (issue 6 target; measured ≈ 0.0013)."""
BIAS_RMS_DEG_S = 0.01
"""Effective gyro bias error RMS over the last 5 s of a 30 s run, from a 0.5 °/s turn-on bias."""
NEES_EPOCHS_INSIDE = 0.9
"""Fraction of epochs whose N-seed average NEES lies in the 95 % chi-square(3N)/N bounds (ideal 0.95)."""
NIS_MEAN_TOL = 0.15
"""|mean NIS − 3| over all vision updates (5 %: R dominates S, so NIS checks the vision noise model)."""
DROPOUT_MAX_DEG = 0.2
"""Total attitude error while coasting through a 5 s vision dropout (issue 6 target)."""
RECOVERY_DEG = 0.02
"""1–3 s after vision returns, max error exceeds the steady-state max by at most this (issue 6 target)."""
OUTLIER_RMS_CHANGE = 0.10
"""5 % of vision replaced by 5° outliers changes the fused RMS by less than this fraction (issue 6 target)."""
BLOCK_ATTITUDE_TOL_DEG = 1e-3
"""Covariance in ≤ 20 ms blocks vs every IMU interval: attitude estimates agree this closely (a tenth of the
fused RMS error, ≈ 0.01°; measured ≤ 0.0005°) ..."""
BLOCK_SIGMA_TOL = 0.04
"""... and the 1σ outputs within this fraction after 3 s (between propagations they are the block start's;
measured ≤ 3 %; up to 4 % in the first seconds, while the bias and calibration are still uncertain)."""


def _low_cost_mems(*, bias_instability: bool = True):  # type: ignore[no-untyped-def]
    """The mpu6050 preset with issue 6's error levels: turn-on bias 0.5 °/s, scale/misalignment 0.3 % (1σ)."""
    import dataclasses

    from imu.presets import get_preset

    m = get_preset("mpu6050")
    g = dataclasses.replace(m.gyro, turn_on_bias_rad_s=0.5 * DEG, scale_factor_ppm=3000.0, misalignment_rad=0.003)
    if not bias_instability:
        g = dataclasses.replace(g, bias_instability_rad_s=0.0, bias_correlation_times_s=())
    return dataclasses.replace(m, gyro=g)


def _mems_run(  # type: ignore[no-untyped-def]
    name: str, seed: int, duration_s: float, *, bias_instability: bool = True, **vision_kw: object
):
    """(scenario, imu table, true effective gyro bias (N, 3), vision, filter settings) for a seeded run."""
    from imu.filter_presets import settings_for_imu_model
    from imu.simulator import ImuSimulator

    sc = make_scenario(name)
    model = _low_cost_mems(bias_instability=bias_instability)
    sim = ImuSimulator(sc, model, IMU_RATE_HZ, (0.0, 0.0, 0.0), seed, ())
    chunk = sim.next_chunk(duration_s)
    f_true = sc.sample(chunk.table.t_s).specific_force_b()
    true_bias = chunk.gyro_bias_rad_s + f_true @ sim.device.gyro_g_matrix_rad_s_per_m_s2.T
    vis = simulate_vision(
        sc,
        rate_hz=100.0 if name == "paper-pitch" else 50.0,
        duration_s=duration_s,
        sigma_rad=VISION_SIGMA_RAD,
        seed=500 + seed,
        t0_s=0.0021,
        latency_s=LATENCY_S,
        **vision_kw,  # type: ignore[arg-type]
    )
    # The simulated vision errors here are white: no frame-to-frame correlated part in the vision noise model.
    return sc, chunk.table, true_bias, vis, settings_for_imu_model(model, IMU_RATE_HZ, base=WHITE_VISION)


def _live(settings: FilterSettings, imu: ImuTable, vis) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    """Feed IMU samples and vision in arrival order (as live); the predicted outputs at every sample."""
    filt = AttitudeFilter(settings)
    filt.nis_log = {}
    order = np.argsort(vis.arrival_s, kind="stable")
    arr, tv, qv = vis.arrival_s[order].tolist(), vis.t_s[order].tolist(), vis.q_eb[order].tolist()
    rows = []
    j = 0
    temps = imu.temp_c.tolist() if imu.temp_c is not None else [None] * len(imu)
    for t, g, a, temp in zip(imu.t_s.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist(), temps, strict=True):
        while j < len(arr) and arr[j] <= t:
            filt.add_vision(tv[j], qv[j])
            j += 1
        if filt.advance_imu(t, g, a, temp):
            rows.append(filt.raw_state())
    return {
        "t": np.array([r[0] for r in rows]),
        "q": np.array([r[1] for r in rows]),
        "w": np.array([r[2] for r in rows]),
        "P": np.array([r[3] for r in rows]),
        "b": np.array([r[4] for r in rows]),
        "nis_t": np.array(list(filt.nis_log.keys())),
        "nis": np.array(list(filt.nis_log.values())),
    }


def _errors(sc, out: dict[str, np.ndarray], t_from: float):  # type: ignore[no-untyped-def]
    """Per-sample Euler errors (deg), Euler-rate errors (rad/s), total error (deg), NEES, from t_from."""
    from fusion.conventions import euler_from_quaternion, wrap_angle_rad
    from fusion.filter_math import euler_rate_matrix

    k = out["t"] >= t_from
    tr = truth_table(sc, out["t"][k])
    e = euler_from_quaternion(out["q"][k])
    ang = np.rad2deg(wrap_angle_rad(e - tr.euler_rad))
    rates = np.einsum("nij,nj->ni", euler_rate_matrix(e), out["w"][k]) - tr.euler_rate_rad_s
    d = attitude_error_rotvec(tr.q_eb, out["q"][k])
    nees = np.einsum("ni,ni->n", d, np.linalg.solve(out["P"][k], d[..., None])[..., 0])
    return ang, rates, np.rad2deg(np.linalg.norm(d, axis=1)), nees


@pytest.mark.parametrize("name", ["paper-pitch", "rig-3dof"])
def test_fused_accuracy_beats_vision_noise_and_euler_rates(name: str) -> None:
    # The target is a Monte Carlo mean (issue 6); one 10 s window of one seed scatters by ±0.05 around it.
    ratios = []
    for seed in ACCURACY_SEEDS:
        sc, imu, _, vis, s = _mems_run(name, seed=seed, duration_s=15.0)
        ang, rates, _, _ = _errors(sc, _live(s, imu, vis), t_from=5.0)
        ratios.append(np.sqrt(np.mean(ang**2, axis=0)) / np.rad2deg(VISION_SIGMA_RAD))
        assert np.all(np.sqrt(np.mean(rates**2, axis=0)) <= EULER_RATE_RMS_RAD_S)
    assert np.all(np.mean(ratios, axis=0) <= ACCURACY_RATIO), ratios
    assert np.all(np.max(ratios, axis=0) <= ACCURACY_RATIO_ONE_SEED), ratios


def test_consistency_nees_and_nis_over_seeds() -> None:
    from scipy.stats import chi2

    # 8 seeds: the fraction of epochs inside the bounds is a noisy statistic (NEES is correlated over
    # seconds); with 4 seeds it moved by ±0.03 between equally consistent filter variants.
    seeds = tuple(range(8))
    nees_runs, nis_all = [], []
    runs = [_mems_run("rig-3dof", seed=k, duration_s=14.0) for k in seeds]
    for sc, imu, _, vis, s in runs:
        out = _live(s, imu, vis)
        nees_runs.append(_errors(sc, out, t_from=4.0)[3])
        nis_all.append(out["nis"][out["nis_t"] >= 4.0])
    m = min(x.size for x in nees_runs)
    avg = np.mean([x[:m] for x in nees_runs], axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * len(seeds)) / len(seeds)
    assert lo <= avg.mean() <= hi
    assert np.mean((avg >= lo) & (avg <= hi)) >= NEES_EPOCHS_INSIDE
    assert abs(np.concatenate(nis_all).mean() - 3.0) <= NIS_MEAN_TOL
    # The check has teeth: a filter that ignores the gyro's scale/misalignment and bias drift is overconfident.
    sc, imu, _, vis, s = runs[0]
    bad = s.replace(calibration="none", g_sensitivity_states=False, gyro_bias_rw_rad_s2_rthz=1e-7)
    assert _errors(sc, _live(bad, imu, vis), t_from=4.0)[3].mean() > hi


def test_gyro_bias_converges_from_turn_on_bias() -> None:
    # Without the preset's 15 °/h bias instability (bench/fusion.py measures the full preset: ≈ 0.006 °/s RMS,
    # worst seed ≈ 0.01): the convergence from a 0.5 °/s turn-on bias with warm-up drift and g-sensitivity.
    # The time offset is not estimated here: on paper-pitch's single-frequency pitch oscillation the attitude
    # error of a g-sensitivity term G_yx f_x (f_x ∝ sin θ, integrated ∝ cos ∝ ω_y) has the time offset's
    # signature ω δt_d (correlation −0.99 at 30 s), so with t_d estimated the effective y bias (which includes
    # G f) is less well determined: 0.0135 °/s RMS instead of 0.0034 (docs/fusion.md, time offset).
    _, imu, true_bias, vis, s = _mems_run("paper-pitch", seed=2, duration_s=30.0, bias_instability=False)
    s = s.replace(time_offset_state=False)
    out = _live(s, imu, vis)
    idx = np.clip(np.searchsorted(imu.t_s, out["t"] + s.imu_delay_s - 1e-9), 0, len(imu) - 1)
    err = np.rad2deg(out["b"] - true_bias[idx])
    assert np.max(np.abs(np.rad2deg(true_bias[0]))) > 0.2  # there was a bias to find
    late = out["t"] >= 25.0
    assert np.all(np.sqrt(np.mean(err[late] ** 2, axis=0)) <= BIAS_RMS_DEG_S)


def test_dropout_coasts_within_bound_and_recovers() -> None:
    a, b = 10.0, 15.0
    sc, imu, _, vis, s = _mems_run("rig-3dof", seed=3, duration_s=19.0, dropouts_s=((a, b),))
    out = _live(s, imu, vis)
    _, _, total, _ = _errors(sc, out, t_from=0.0)
    t = out["t"]
    steady = total[(t >= 5.0) & (t < a)]
    assert np.max(total[(t >= a) & (t < b + 0.05)]) <= DROPOUT_MAX_DEG
    assert np.max(total[(t >= b + 1.0) & (t < b + 3.0)]) <= np.max(steady) + RECOVERY_DEG


def test_outliers_change_rms_by_less_than_target() -> None:
    sc, imu, _, clean, s = _mems_run("paper-pitch", seed=4, duration_s=12.0)
    _, _, _, dirty, _ = _mems_run("paper-pitch", seed=4, duration_s=12.0, outlier_fraction=0.05)
    assert np.count_nonzero(dirty.outlier) > 30
    r_clean = np.sqrt(np.mean(_errors(sc, _live(s, imu, clean), 4.0)[0] ** 2, axis=0))
    r_dirty = np.sqrt(np.mean(_errors(sc, _live(s, imu, dirty), 4.0)[0] ** 2, axis=0))
    assert np.all(np.abs(r_dirty / r_clean - 1.0) < OUTLIER_RMS_CHANGE)


def test_covariance_blocks_match_per_interval_propagation() -> None:
    assert FilterSettings().covariance_interval_s > 0.0
    _, imu, _, vis, s = _mems_run("rig-3dof", seed=5, duration_s=8.0)
    fast = fuse_offline(imu, vis.table(), s)
    ref = fuse_offline(imu, vis.table(), s.replace(covariance_interval_s=0.0))
    assert np.array_equal(fast.t_s, ref.t_s)
    k = fast.t_s > 3.0
    d = np.rad2deg(np.linalg.norm(attitude_error_rotvec(ref.q_eb[k], fast.q_eb[k]), axis=1))
    assert np.max(d) < BLOCK_ATTITUDE_TOL_DEG
    assert fast.sigma_rad is not None and ref.sigma_rad is not None
    assert np.max(np.abs(fast.sigma_rad[k] / ref.sigma_rad[k] - 1.0)) < BLOCK_SIGMA_TOL


def test_vision_sigma_scale_widens_the_vision_noise() -> None:
    _, imu, _, vis = _data(duration_s=4.0)
    one = fuse_offline(imu, vis.table(sigma_rad=VISION_SIGMA_RAD))
    four = fuse_offline(imu, vis.table(sigma_rad=VISION_SIGMA_RAD), FilterSettings(vision_sigma_scale=4.0))
    wide = fuse_offline(imu, vis.table(sigma_rad=4.0 * VISION_SIGMA_RAD))
    assert one.sigma_rad is not None and four.sigma_rad is not None and wide.sigma_rad is not None
    k = one.t_s > 2.0
    # 4× the measurement sigma: the fused 1σ grows (by about √4 at these rates, not 4×: the IMU carries more)
    assert np.all(four.sigma_rad[k] > 1.5 * one.sigma_rad[k])
    assert np.allclose(four.sigma_rad[k], wide.sigma_rad[k], rtol=1e-9)


# --- structured update, Gauss–Markov and temperature states ---------------------------------------------------

JOSEPH_TOL = 1e-12
"""Structured Joseph update vs filterpy's KalmanFilter.update (relative, round-off)."""
TEMP_COEFF_TOL_DEG_S_PER_C = 0.002
"""Estimated gyro bias temperature coefficient vs the simulated device's, after a 30 °C warm-up in 30 s
(measured ≤ 3.5e-4 °/s/°C over seeds 0–2; the preset's 1σ is 0.053 °/s/°C)."""
TEMP_BIAS_RMS_DEG_S = 0.006
"""Effective gyro bias error RMS after 20 s in that warm-up with the temperature states (measured ≤ 0.0032)."""
NO_TEMP_BIAS_FACTOR = 3.0
"""Without temp_c the filter follows the same warm-up drift as a random walk: at least this much worse
(measured ≈ 10×), but still converged."""
NO_TEMP_BIAS_RMS_DEG_S = 0.06
"""... and within this (measured ≈ 0.03 °/s)."""
NO_TEMP_ATTITUDE_RMS_DEG = 0.05
"""... with the fused attitude still better than the 0.05° vision alone (measured ≈ 0.018°: the unmodelled
1.5 °/s drift over the run costs accuracy)."""


def test_joseph_update_matches_filterpy() -> None:
    from filterpy.kalman import KalmanFilter

    from fusion.filter_math import joseph_update_att

    rng = np.random.default_rng(3)
    n = 30
    A = rng.standard_normal((n, n))
    P = A @ A.T * 1e-4 + np.eye(n) * 1e-6
    R = np.diag([1e-6, 2e-6, 3e-6])
    z = rng.standard_normal(3) * 1e-3
    for H3 in (None, rng.standard_normal((3, 3))):
        H = np.zeros((3, n))
        H[:, :3] = np.eye(3) if H3 is None else H3
        kf = KalmanFilter(dim_x=n, dim_z=3)
        kf.x = np.zeros((n, 1))
        kf.P = P.copy()
        kf.update(z.reshape(3, 1), R=R, H=H)
        dx, P_post, nis = joseph_update_att(P, z, R, H3)
        assert P_post is not None
        assert np.max(np.abs(P_post - kf.P)) <= JOSEPH_TOL * np.max(np.abs(kf.P))
        assert np.max(np.abs(dx - kf.x[:, 0])) <= JOSEPH_TOL * np.max(np.abs(kf.x))
        assert nis == pytest.approx(float(kf.mahalanobis) ** 2, rel=1e-9)


def test_covariance_kernels_match_the_dense_products() -> None:
    """propagate_cov = Φ P Φᵀ + Q dt with Φ = [[T], [0 φ-scaled I]]; reset_attitude_cov = G P Gᵀ."""
    from fusion.filter_math import propagate_cov, reset_attitude_cov, transition_rows

    rng = np.random.default_rng(4)
    nc, ng, nk, nm = 9, 9, 3, 3
    n = 6 + nc + ng + nk + nm
    A = rng.standard_normal((n, n))
    P = A @ A.T * 1e-4 + np.eye(n) * 1e-6
    P_before = P.copy()
    T = np.zeros((3, n))
    r = tuple(rot_matrix_rows(quat_exp(0.01, -0.02, 0.005)))
    C = tuple((np.eye(3) + rng.standard_normal((3, 3)) * 1e-3).ravel().tolist())
    dt, phi, gm_var = 0.01, 0.99, 1e-8
    transition_rows(T, r, C, (0.1, -0.2, 0.3), (0.5, -0.1, -9.8), 2.5, dt, nc, ng, nk, nm)
    q = rng.uniform(1e-9, 1e-7, n)
    o = n - nm
    q[o:] = 0.0  # the Gauss–Markov noise is (1 − φ²)σ², not a density
    got = propagate_cov(P, T, q, dt, 1e-6, o, phi, gm_var)
    assert np.array_equal(P, P_before)  # a new array: the history keeps the old one
    Phi = np.eye(n)
    Phi[:3] = T  # the attitude rows hold the bias, calibration and Gauss–Markov columns
    Phi[o:, o:] *= phi
    want = Phi @ P @ Phi.T + np.diag(q * dt)
    want[np.arange(3), np.arange(3)] += 1e-6 * dt
    want[np.arange(o, n), np.arange(o, n)] += (1.0 - phi * phi) * gm_var
    assert np.allclose(got, want, rtol=1e-12, atol=1e-18)
    assert np.allclose(got, got.T, rtol=0.0, atol=1e-18)

    dth = (0.003, -0.001, 0.002)
    G = np.eye(n)
    hx, hy, hz = 0.5 * dth[0], 0.5 * dth[1], 0.5 * dth[2]
    G[:3, :3] = [[1.0, hz, -hy], [-hz, 1.0, hx], [hy, -hx, 1.0]]
    P2 = got.copy()
    reset_attitude_cov(P2, dth)
    assert np.allclose(P2, G @ got @ G.T, rtol=1e-12, atol=1e-18)


def test_history_records_are_snapshots() -> None:
    _, imu, _, vis = _data(duration_s=2.0)
    filt = AttitudeFilter(FilterSettings(delay_horizon_s=0.0))
    _feed(filt, imu, [(float(t), j) for j, t in enumerate(vis.t_s)], vis)
    hist = filt.history
    assert len(hist) > 10
    ts = [rec.t_s for rec in hist]
    assert ts == sorted(ts)
    assert all(a.state is not b.state for a, b in zip(hist, list(hist)[1:], strict=False))
    assert hist[-1].state is not filt.state  # the live state moves on, the record stays
    q_last = hist[-1].state.q
    filt.advance_imu(float(imu.t_s[-1]) + 0.005, imu.gyro_rad_s[-1], imu.accel_m_s2[-1])
    assert filt.history[-2].state.q == q_last


def test_settings_for_mems_preset_model_gauss_markov_and_temperature() -> None:
    from imu.filter_presets import BIAS_TRACKING_TIME_S, settings_for_imu_model
    from imu.model import flicker_weights
    from imu.presets import get_preset

    m = _low_cost_mems()
    g = m.gyro
    s = settings_for_imu_model(m, IMU_RATE_HZ)
    assert s.gyro_bias_gm_states and s.gyro_temp_states and s.g_sensitivity_states
    assert s.n_states == 30 + 1
    var = flicker_weights(g.bias_correlation_times_s, g.bias_instability_rad_s)
    # The fastest Gauss–Markov part of the bias instability → states; the slower ones → 2σ²/T random walk.
    assert s.gyro_bias_gm_time_s == g.bias_correlation_times_s[0]
    assert s.gyro_bias_gm_sigma_rad_s == pytest.approx(math.sqrt(var[0]))
    q_slow = sum(2.0 * v / t for v, t in zip(var[1:], g.bias_correlation_times_s[1:], strict=True))
    assert s.gyro_bias_rw_rad_s2_rthz == pytest.approx(math.sqrt(g.rate_random_walk_rad_s2_rthz**2 + q_slow))
    tp = m.temperature
    ramp = g.temp_coeff_rad_s_per_c * abs(tp.final_c - tp.start_c) / tp.time_constant_s
    assert s.gyro_temp_drift_rw_rad_s2_rthz == pytest.approx(ramp * math.sqrt(BIAS_TRACKING_TIME_S))
    assert s.gyro_temp_coeff_sigma_rad_s_per_c == pytest.approx(1.5 * g.temp_coeff_rad_s_per_c)
    # A part without bias instability or temperature coefficient: neither state.
    bare = get_preset("mpu6050")
    bare_g = dataclasses.replace(
        bare.gyro, bias_instability_rad_s=0.0, bias_correlation_times_s=(), temp_coeff_rad_s_per_c=0.0
    )
    s0 = settings_for_imu_model(dataclasses.replace(bare, gyro=bare_g), IMU_RATE_HZ)
    assert not s0.gyro_bias_gm_states and not s0.gyro_temp_states and s0.n_states == 24 + 1


def _warm_up_run(seed: int):  # type: ignore[no-untyped-def]
    """A 30 °C warm-up in 30 s (τ 30 s) on the low-cost MEMS model without bias instability / g-sensitivity:
    (scenario, imu, true bias (N, 3), true temperature coefficients (3,), vision, settings)."""
    from imu.filter_presets import settings_for_imu_model
    from imu.model import TemperatureProfile
    from imu.simulator import ImuSimulator

    m = _low_cost_mems(bias_instability=False)
    g = dataclasses.replace(m.gyro, g_sensitivity_rad_s_per_m_s2=0.0)
    m = dataclasses.replace(
        m, gyro=g, temperature=TemperatureProfile(start_c=20.0, final_c=50.0, time_constant_s=30.0, ref_c=25.0)
    )
    sc = make_scenario("paper-pitch")
    sim = ImuSimulator(sc, m, IMU_RATE_HZ, (0.0, 0.0, 0.0), seed, ())
    chunk = sim.next_chunk(30.0)
    vis = simulate_vision(sc, rate_hz=50.0, duration_s=30.0, sigma_rad=VISION_SIGMA_RAD, seed=77 + seed, t0_s=0.0021)
    s = settings_for_imu_model(m, IMU_RATE_HZ)
    return sc, chunk.table, chunk.gyro_bias_rad_s, sim.device.gyro_temp_coeff_rad_s_per_c, vis, s


def _bias_rms_deg_s(imu: ImuTable, true_bias: np.ndarray, out: dict[str, np.ndarray], s: FilterSettings) -> np.ndarray:
    k = out["t"] >= 20.0
    idx = np.searchsorted(imu.t_s, out["t"][k] + s.imu_delay_s - 1e-9)
    return np.asarray(np.rad2deg(np.sqrt(np.mean((out["b"][k] - true_bias[idx]) ** 2, axis=0))))


def _feed_with_temperatures(filt: AttitudeFilter, imu: Any, vis: Any, temps: list[Any]) -> Iterator[int]:
    """Each IMU sample with its temperature, the vision measurements due before it first; yields its index."""
    j = 0
    for i, t in enumerate(imu.t_s.tolist()):
        while j < vis.t_s.size and vis.t_s[j] <= t:
            filt.add_vision(float(vis.t_s[j]), vis.q_eb[j])
            j += 1
        filt.advance_imu(t, imu.gyro_rad_s[i], imu.accel_m_s2[i], temps[i])
        yield i


def test_temperature_states_recover_the_coefficient_and_work_without_temp_c() -> None:
    sc, imu, true_bias, k_true, vis, s = _warm_up_run(seed=0)
    assert s.gyro_temp_states and imu.temp_c is not None
    filt = AttitudeFilter(s)
    temps = imu.temp_c.tolist()
    for _ in _feed_with_temperatures(filt, imu, vis, temps):
        pass
    snap = filt.snapshot()
    assert snap["temp_ref_c"] == pytest.approx(temps[0])
    k_est = np.array(snap["gyro_temp_coeff_rad_s_per_c"])
    assert np.all(np.abs(np.rad2deg(k_est - k_true)) <= TEMP_COEFF_TOL_DEG_S_PER_C)

    no_temp = dataclasses.replace(imu, temp_c=None)
    with_t, without_t = _live(s, imu, vis), _live(s, no_temp, vis)
    rms_with = _bias_rms_deg_s(imu, true_bias, with_t, s)
    rms_without = _bias_rms_deg_s(imu, true_bias, without_t, s)
    assert np.all(rms_with <= TEMP_BIAS_RMS_DEG_S), rms_with
    assert np.all(rms_without >= NO_TEMP_BIAS_FACTOR * rms_with), (rms_without, rms_with)
    assert np.all(rms_without <= NO_TEMP_BIAS_RMS_DEG_S), rms_without
    ang, _, _, _ = _errors(sc, without_t, t_from=5.0)
    assert np.all(np.sqrt(np.mean(ang**2, axis=0)) <= NO_TEMP_ATTITUDE_RMS_DEG)

    # Offline (and smoothed) with the temperature column: the bias columns include the K·dT term.
    for smooth in (False, True):
        out = fuse_offline(imu, vis.table(), s, smooth=smooth)
        b = np.stack([out.extra[f"gyro_bias_{a}_rad_s"] for a in "xyz"], axis=1)
        k = out.t_s >= 20.0
        idx = np.searchsorted(imu.t_s, out.t_s[k] + s.imu_delay_s - 1e-9)
        rms = np.rad2deg(np.sqrt(np.mean((b[k] - true_bias[idx]) ** 2, axis=0)))
        assert np.all(rms <= TEMP_BIAS_RMS_DEG_S), (smooth, rms)


def test_missing_temperature_samples_hold_the_last_one() -> None:
    _, imu, _, _, vis, s = _warm_up_run(seed=1)
    assert imu.temp_c is not None
    filt = AttitudeFilter(s)
    temps: list[float | None] = imu.temp_c.tolist()
    for i in range(len(temps)):
        if 1000 <= i < 2000:
            temps[i] = None if i % 2 else math.nan
    for i in _feed_with_temperatures(filt, imu, vis, temps):
        if i == 1500:
            assert filt.state.temp_offset_c == pytest.approx(float(imu.temp_c[999]) - float(imu.temp_c[0]))
            assert filt.state.temp_hold
    assert not filt.state.temp_hold
    est = filt.estimate()
    assert est is not None and np.all(np.isfinite(est.gyro_bias_rad_s))


def test_live_estimate_record_has_every_field() -> None:
    """The live estimate is built without the dataclass's __init__ (speed): it must carry exactly its fields, and
    compare equal to one built through __init__."""
    f = AttitudeFilter(FilterSettings(time_offset_state=True))
    est = None
    for i in range(60):
        if i == 5:
            f.add_vision(i * 0.005, (1.0, 0.0, 0.0, 0.0), (0.01, 0.01, 0.01))
        est = f.add_imu(i * 0.005, (0.01, 0.0, 0.0), (0.0, 0.0, -9.80665)) or est
    assert est is not None
    names = [fl.name for fl in dataclasses.fields(FusedEstimate)]
    assert sorted(vars(est)) == sorted(names)
    again = FusedEstimate(**{n: getattr(est, n) for n in names})
    assert all(np.array_equal(getattr(again, n), getattr(est, n), equal_nan=True) for n in names if n != "flags")
    assert again.flags == est.flags and np.isfinite(est.time_offset_s)
    with pytest.raises(dataclasses.FrozenInstanceError):
        est.t_s = 0.0  # type: ignore[misc]
