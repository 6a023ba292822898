"""IMU simulator: streaming = one-shot, error terms at their set levels, scripted faults, presets."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from fusion.conventions import GRAVITY_M_S2
from fusion.errors import RigInputError
from fusion.motion import make_scenario
from imu.faults import BiasStep, DropoutBurst, SaturationBurst, StuckAxis, fault_to_dict, parse_fault
from imu.model import AccelModel, GyroModel, ImuModel, TemperatureProfile
from imu.presets import PRESET_NAMES, get_preset
from imu.simulator import ImuSimulator, simulate_imu

WHITE_STD_REL_TOL = 0.02
"""Sample std of white noise vs N·√rate (n = 60 000 per axis: standard error ≈ 0.3 %)."""
DEVICE_SPREAD_REL_TOL = 0.15
"""Spread of per-device draws over 300 seeds × 3 axes vs the 1σ setting (standard error ≈ 4 %)."""
EXACT_ATOL = 1e-12
LOWPASS_GAIN_AT_CUTOFF = 1.0 / math.sqrt(2.0)
LOWPASS_GAIN_TOL = 0.03
DROP_FRACTION_SIGMAS = 4.0
FAULT_STEP_ATOL_RAD_S = 2e-3
"""A 0.1 rad/s bias step read from 1 s means either side (bmi088 white noise and LSB average to < 1e-3)."""
LOWPASS_SETTLE_SAMPLES = 5
"""Samples for the bmi088 accel low-pass (145 Hz at 400 Hz) to follow a step to within an LSB of the range."""
CSV_ROUND_TRIP_ATOL = 1e-9
"""imu.csv keeps 10+ significant digits."""

STATIC = make_scenario("static")
MOVING = make_scenario("rig-3dof")


def _only(gyro: GyroModel | None = None, accel: AccelModel | None = None, **kw: object) -> ImuModel:
    return ImuModel(name="test", gyro=gyro or GyroModel(), accel=accel or AccelModel(), **kw)  # type: ignore[arg-type]


def _all_terms_model() -> ImuModel:
    m = get_preset("mpu6050")
    return dataclasses.replace(m, timestamp_jitter_s=2e-4, drop_probability=0.01)


def test_chunks_concatenate_to_the_one_shot_run() -> None:
    faults = (
        BiasStep(1.0, "gyro", 2, 0.05),
        SaturationBurst(1.5, 1.6, "accel", 0, None),
        StuckAxis(2.02, 2.5, "gyro", 1),
        DropoutBurst(3.0, 3.3),
    )
    model = _all_terms_model()
    whole = simulate_imu(MOVING, rate_hz=200, duration_s=4.0, model=model, lever_arm_b_m=(0.1, 0, 0.05), seed=7,
                         faults=faults)
    sim = ImuSimulator(MOVING, model, 200, (0.1, 0, 0.05), 7, faults)
    parts = [sim.next_samples(u) for u in (0.0, 0.013, 1.0, 1.55, 2.3, 2.30001, 3.1, 4.0)]
    for name in ("t_s", "gyro_rad_s", "accel_m_s2", "temp_c"):
        joined = np.concatenate([getattr(p, name) for p in parts])
        assert np.array_equal(joined, getattr(whole, name)), name
    assert np.all(np.diff(whole.t_s) > 0)


def test_same_seed_same_output_other_seed_differs() -> None:
    model = get_preset("bmi088")
    a = simulate_imu(STATIC, rate_hz=100, duration_s=2, model=model, seed=3)
    b = simulate_imu(STATIC, rate_hz=100, duration_s=2, model=model, seed=3)
    c = simulate_imu(STATIC, rate_hz=100, duration_s=2, model=model, seed=4)
    assert np.array_equal(a.gyro_rad_s, b.gyro_rad_s)
    assert not np.allclose(a.gyro_rad_s, c.gyro_rad_s)


def test_ideal_imu_reproduces_truth_at_the_lever_arm() -> None:
    lever = (0.3, -0.1, 0.2)
    table = simulate_imu(MOVING, rate_hz=100, duration_s=5, model=get_preset("ideal"), lever_arm_b_m=lever, seed=0)
    truth = MOVING.sample(table.t_s)
    assert np.allclose(table.gyro_rad_s, truth.omega_b_rad_s, atol=EXACT_ATOL)
    assert np.allclose(table.accel_m_s2, truth.specific_force_b(lever), atol=EXACT_ATOL)
    # The lever arm matters in this scenario (otherwise the check above would not test it).
    assert np.max(np.abs(truth.specific_force_b(lever) - truth.specific_force_b())) > 1e-3


def test_static_level_reads_minus_g() -> None:
    table = simulate_imu(STATIC, rate_hz=50, duration_s=1, model=get_preset("ideal"), seed=0)
    assert np.allclose(table.accel_m_s2, [0.0, 0.0, -GRAVITY_M_S2], atol=EXACT_ATOL)


def test_white_noise_level_matches_noise_density() -> None:
    rate = 400.0
    n_g, n_a = 2e-4, 3e-3
    model = _only(GyroModel(noise_density_rad_s_rthz=n_g), AccelModel(noise_density_m_s2_rthz=n_a))
    table = simulate_imu(STATIC, rate_hz=rate, duration_s=150, model=model, seed=1)
    g_std = table.gyro_rad_s.std(axis=0)
    a_std = (table.accel_m_s2 - [0, 0, -GRAVITY_M_S2]).std(axis=0)
    assert np.allclose(g_std, n_g * math.sqrt(rate), rtol=WHITE_STD_REL_TOL)
    assert np.allclose(a_std, n_a * math.sqrt(rate), rtol=WHITE_STD_REL_TOL)
    # White: neighbouring samples uncorrelated.
    x = table.gyro_rad_s[:, 0]
    assert abs(np.corrcoef(x[:-1], x[1:])[0, 1]) < 0.02


def test_turn_on_bias_is_constant_per_device_with_the_set_spread() -> None:
    sigma_g, sigma_a = 0.01, 0.2
    model = _only(GyroModel(turn_on_bias_rad_s=sigma_g), AccelModel(turn_on_bias_m_s2=sigma_a))
    table = simulate_imu(STATIC, rate_hz=10, duration_s=3, model=model, seed=11)
    sim = ImuSimulator(STATIC, model, 10, seed=11)
    assert np.allclose(table.gyro_rad_s, sim.device.gyro_bias_rad_s, atol=EXACT_ATOL)
    assert np.allclose(table.accel_m_s2 - [0, 0, -GRAVITY_M_S2], sim.device.accel_bias_m_s2, atol=EXACT_ATOL)
    draws_g = np.array([ImuSimulator(STATIC, model, 10, seed=s).device.gyro_bias_rad_s for s in range(300)])
    draws_a = np.array([ImuSimulator(STATIC, model, 10, seed=s).device.accel_bias_m_s2 for s in range(300)])
    assert draws_g.std() == pytest.approx(sigma_g, rel=DEVICE_SPREAD_REL_TOL)
    assert draws_a.std() == pytest.approx(sigma_a, rel=DEVICE_SPREAD_REL_TOL)
    assert abs(draws_g.mean()) < 3 * sigma_g / math.sqrt(draws_g.size)


def test_bias_random_walk_variance_grows_linearly() -> None:
    k = 1e-3  # rad/s/√s
    model = _only(GyroModel(rate_random_walk_rad_s2_rthz=k))
    finals = np.array([simulate_imu(STATIC, rate_hz=20, duration_s=100, model=model, seed=s).gyro_rad_s[-1]
                       for s in range(60)])
    # Var(b(T)) = K²·T; 180 draws → standard error of the std ≈ 5 %.
    assert finals.std() == pytest.approx(k * math.sqrt(100.0), rel=DEVICE_SPREAD_REL_TOL)


def test_scale_factor_and_misalignment_form_the_sensitivity_matrix() -> None:
    model = _only(GyroModel(scale_factor_ppm=5000.0, misalignment_rad=0.01),
                  AccelModel(scale_factor_ppm=3000.0, misalignment_rad=0.005))
    table = simulate_imu(MOVING, rate_hz=50, duration_s=20, model=model, seed=5)
    sim = ImuSimulator(MOVING, model, 50, seed=5)
    truth = MOVING.sample(table.t_s)
    assert np.allclose(table.gyro_rad_s, truth.omega_b_rad_s @ sim.device.gyro_matrix.T, atol=EXACT_ATOL)
    assert np.allclose(table.accel_m_s2, truth.specific_force_b() @ sim.device.accel_matrix.T, atol=EXACT_ATOL)
    # Least-squares slope of output vs truth recovers the diagonal (scale factor) per axis.
    for i in range(3):
        slope = np.linalg.lstsq(truth.omega_b_rad_s, table.gyro_rad_s[:, i], rcond=None)[0]
        assert np.allclose(slope, sim.device.gyro_matrix[i], atol=1e-9)
    scales = np.array([np.diag(ImuSimulator(STATIC, model, 10, seed=s).device.gyro_matrix) - 1 for s in range(300)])
    assert scales.std() == pytest.approx(5000e-6, rel=DEVICE_SPREAD_REL_TOL)


def test_gyro_g_sensitivity() -> None:
    model = _only(GyroModel(g_sensitivity_rad_s_per_m_s2=1e-3))
    table = simulate_imu(STATIC, rate_hz=10, duration_s=1, model=model, seed=2)
    sim = ImuSimulator(STATIC, model, 10, seed=2)
    expected = sim.device.gyro_g_matrix_rad_s_per_m_s2 @ np.array([0.0, 0.0, -GRAVITY_M_S2])
    assert np.allclose(table.gyro_rad_s, expected, atol=EXACT_ATOL)


def test_range_saturates_and_lsb_quantises() -> None:
    range_rad_s, lsb = 0.2, 1e-3
    model = _only(GyroModel(range_rad_s=range_rad_s, lsb_rad_s=lsb), AccelModel(range_m_s2=5.0, lsb_m_s2=0.01))
    table = simulate_imu(MOVING, rate_hz=100, duration_s=30, model=model, seed=0)
    truth = MOVING.sample(table.t_s).omega_b_rad_s
    assert np.abs(truth).max() > range_rad_s  # the scenario exceeds the range
    assert np.abs(table.gyro_rad_s).max() <= range_rad_s + 1e-12
    assert np.any(np.isclose(np.abs(table.gyro_rad_s), range_rad_s))
    assert np.allclose(table.accel_m_s2[:, 2], -5.0)  # gravity beyond ±5 m/s² pins z
    inside = np.abs(truth) < range_rad_s - lsb
    assert np.all(np.abs(table.gyro_rad_s - truth)[inside] <= lsb / 2 + 1e-12)
    codes = table.gyro_rad_s / lsb
    assert np.allclose(codes, np.round(codes), atol=1e-6)


def test_lowpass_attenuates_3db_at_its_cutoff() -> None:
    cutoff = 2.0
    scen = make_scenario("paper-pitch", pitch=[[5.0, cutoff]])
    model = _only(GyroModel(bandwidth_hz=cutoff))
    table = simulate_imu(scen, rate_hz=200, duration_s=10, model=model, seed=0)
    truth = scen.sample(table.t_s).omega_b_rad_s[:, 1]
    settled = table.t_s > 3.0
    gain = np.std(table.gyro_rad_s[settled, 1]) / np.std(truth[settled])
    assert gain == pytest.approx(LOWPASS_GAIN_AT_CUTOFF, abs=LOWPASS_GAIN_TOL)


def test_temperature_drift_follows_the_profile() -> None:
    prof = TemperatureProfile(start_c=20.0, final_c=40.0, time_constant_s=50.0, ref_c=20.0)
    model = _only(GyroModel(temp_coeff_rad_s_per_c=1e-3), temperature=prof)
    table = simulate_imu(STATIC, rate_hz=5, duration_s=300, model=model, seed=9)
    sim = ImuSimulator(STATIC, model, 5, seed=9)
    assert table.temp_c is not None
    assert table.temp_c[0] == pytest.approx(20.0) and table.temp_c[-1] == pytest.approx(40.0, abs=0.1)
    expected = (table.temp_c - 20.0)[:, None] * sim.device.gyro_temp_coeff_rad_s_per_c
    assert np.allclose(table.gyro_rad_s, expected, atol=EXACT_ATOL)


def test_jitter_and_drop_probability() -> None:
    rate, jitter, p = 100.0, 5e-4, 0.05
    model = _only(timestamp_jitter_s=jitter, drop_probability=p)
    sim = ImuSimulator(STATIC, model, rate, seed=4)
    chunk = sim.next_chunk(200.0)
    n_total = 20000
    kept = len(chunk.table)
    sigma = math.sqrt(n_total * p * (1 - p))
    assert abs((n_total - kept) - n_total * p) < DROP_FRACTION_SIGMAS * sigma
    err = chunk.table.t_s - chunk.index / rate
    assert err.std() == pytest.approx(jitter, rel=0.05)
    assert np.all(np.diff(chunk.table.t_s) > 0)


def test_scripted_faults() -> None:
    model = _only(GyroModel(noise_density_rad_s_rthz=1e-4, range_rad_s=2.0), AccelModel(range_m_s2=40.0))
    faults = (
        BiasStep(2.0, "gyro", 0, 0.1),
        SaturationBurst(3.0, 3.5, "gyro", 2),
        StuckAxis(4.0, 5.0, "accel", 1),
        DropoutBurst(6.0, 6.5),
    )
    scen = make_scenario("rig-3dof")
    table = simulate_imu(scen, rate_hz=100, duration_s=8, model=model, seed=1, faults=faults)
    ideal = simulate_imu(scen, rate_hz=100, duration_s=8, model=_only(), seed=1, faults=(DropoutBurst(6.0, 6.5),))
    t = table.t_s
    d = table.gyro_rad_s[:, 0] - ideal.gyro_rad_s[:, 0]
    assert np.mean(d[t >= 2.0]) - np.mean(d[t < 2.0]) == pytest.approx(0.1, abs=1e-3)
    burst = (t >= 3.0) & (t < 3.5)
    assert np.allclose(table.gyro_rad_s[burst, 2], 2.0)
    assert not np.any(np.isclose(table.gyro_rad_s[~burst, 2], 2.0))
    stuck = (t >= 4.0) & (t < 5.0)
    before = table.accel_m_s2[np.flatnonzero(stuck)[0] - 1, 1]
    assert np.all(table.accel_m_s2[stuck, 1] == before)
    assert np.ptp(table.accel_m_s2[(t >= 5.0) & (t < 6.0), 1]) > 0
    assert not np.any((t >= 6.0) & (t < 6.5))
    assert len(table) == 800 - 50


def test_fault_text_form_round_trips() -> None:
    f = parse_fault("bias-step:t=10,sensor=gyro,axis=2,step=0.01")
    assert f == BiasStep(10.0, "gyro", 2, 0.01)
    assert fault_to_dict(f) == {"kind": "bias-step", "t_s": 10.0, "sensor": "gyro", "axis": 2, "step": 0.01}
    assert parse_fault("dropout:start=1,end=2") == DropoutBurst(1.0, 2.0)
    for bad in ("nope:t=1", "bias-step:t=1,sensor=mag,axis=0,step=1", "stuck:start=2,end=1,sensor=gyro,axis=0",
                "bias-step:t=1", "dropout:start=1,end=2,extra=3"):
        with pytest.raises(RigInputError):
            parse_fault(bad)


def test_presets_are_complete_and_validated() -> None:
    for name in PRESET_NAMES:
        m = get_preset(name)
        assert m.name == name and m.source
    with pytest.raises(RigInputError, match="unknown IMU preset"):
        get_preset("nope")
    adis = get_preset("adis16448-euroc")
    assert adis.gyro.noise_density_rad_s_rthz == 1.6968e-4
    assert adis.gyro.rate_random_walk_rad_s2_rthz == 1.9393e-5
    assert adis.accel.noise_density_m_s2_rthz == 2.0e-3
    assert adis.accel.bias_random_walk_m_s3_rthz == 3.0e-3
    with pytest.raises(RigInputError, match="noise_density"):
        GyroModel(noise_density_rad_s_rthz=-1.0)
    with pytest.raises(RigInputError, match="drop_probability"):
        ImuModel(drop_probability=1.0)
    with pytest.raises(RigInputError, match="rate_hz"):
        ImuSimulator(STATIC, get_preset("ideal"), 0.0)


def test_rig_toml_imu_faults_reach_rig_simulate_and_the_imu_service_alike(tmp_path: Path) -> None:
    # A rig.toml as a user writes it: [imu] with an array of fault tables (short keys t/start/end accepted).
    # `rig simulate`'s core (services.io.run_dir) and the imu service's sim source must both apply them, and
    # produce the same samples from the same file (rate, seed and preset defaults included).
    from fusion.formats import read_imu_csv
    from services.io.run_dir import simulate_run
    from services.nodes.imu import sim_spec_from_rig
    from services.rigfile import load_rig

    rig = tmp_path / "rig.toml"
    rig.write_text(
        '[scenario]\nname = "static"\n\n[run]\nduration_s = 8.0\nimages = false\n\n'
        '[imu]\npreset = "bmi088"\n\n'
        '[[imu.faults]]\nkind = "bias-step"\nt = 2.0\nsensor = "gyro"\naxis = 0\nstep = 0.1\n\n'
        '[[imu.faults]]\nkind = "saturation"\nstart = 3.0\nend = 3.5\nsensor = "accel"\naxis = 2\n\n'
        '[[imu.faults]]\nkind = "stuck"\nstart = 4.0\nend = 5.0\nsensor = "gyro"\naxis = 1\n\n'
        '[[imu.faults]]\nkind = "dropout"\nstart = 6.0\nend = 6.5\n'
    )
    cfg = load_rig(rig)
    simulate_run(cfg, tmp_path / "run")
    table = read_imu_csv(tmp_path / "run" / "imu.csv")
    t = table.t_s
    rate = cfg.imu.rate_hz
    model = get_preset("bmi088")
    g_step = np.mean(table.gyro_rad_s[(t > 2.0) & (t < 3.0), 0]) - np.mean(table.gyro_rad_s[t < 2.0, 0])
    assert g_step == pytest.approx(0.1, abs=FAULT_STEP_ATOL_RAD_S)
    burst = (t >= 3.0 + LOWPASS_SETTLE_SAMPLES / rate) & (t < 3.5)  # the knock passes the sensor's low-pass
    assert np.allclose(table.accel_m_s2[burst, 2], model.accel.range_m_s2, atol=model.accel.lsb_m_s2)
    outside = (t < 3.0) | (t > 3.5 + LOWPASS_SETTLE_SAMPLES / rate)
    assert np.all(np.abs(table.accel_m_s2[outside, 2]) < 0.5 * model.accel.range_m_s2)
    stuck = (t >= 4.0) & (t < 5.0)
    assert np.ptp(table.gyro_rad_s[stuck, 1]) == 0.0 and np.ptp(table.gyro_rad_s[(t > 5.0) & (t < 6.0), 1]) > 0
    gap = (t >= 6.0 - 0.5 / rate) & (t < 6.5)
    assert not gap.any() and len(table) == round(8.0 * rate) - round(0.5 * rate)

    spec = sim_spec_from_rig(load_rig(rig).imu, cfg.scenario)  # type: ignore[arg-type]
    assert (spec.preset, spec.rate_hz, spec.seed) == (cfg.imu.preset, rate, cfg.imu.seed)
    service = ImuSimulator(spec.scenario, get_preset(spec.preset), spec.rate_hz, spec.lever_arm_b_m, spec.seed,
                           spec.faults).next_samples(8.0)
    assert np.allclose(service.gyro_rad_s, table.gyro_rad_s, atol=CSV_ROUND_TRIP_ATOL)
    assert np.allclose(service.accel_m_s2, table.accel_m_s2, atol=CSV_ROUND_TRIP_ATOL)
