"""Allan deviation: the fits recover the simulator's noise terms; the CLI prints them and writes the plot."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusion.errors import RigInputError
from fusion.formats import write_imu_csv
from fusion.motion import make_scenario
from imu.allan import (
    FLICKER_FLOOR_FACTOR,
    PLAN_MIN_SEARCH_FRACTION,
    AllanFit,
    allan_deviation,
    analyse_imu,
    fit_allan,
    fit_axes,
    model_adev,
    sensor_terms,
    static_bench_model,
    static_run_plan,
)
from imu.model import AccelModel, GyroModel, ImuModel
from imu.presets import PRESET_NAMES, floor_design, get_preset
from imu.simulator import simulate_imu

RECOVERY_REL_TOL = 0.15
"""The issue's target: Allan fits within 15 % of the simulated parameters."""
MODEL_CURVE_REL_TOL = 0.12
"""Measured vs implied Allan deviation at τ with ≥ 200 averages (chi-square scatter of one curve, 3σ)."""
PRESET_RUN_SAMPLES = 150_000
"""Samples per planned run in the per-preset test (bench/allan.py uses 4 M; the fits' scatter is set by the run
length in units of the noise terms' time scales, which the plans fix, not by the sample count)."""
STATIC = make_scenario("static")
RIG = [str(Path(sys.executable).with_name("rig"))]


def _flicker_model(n_g: float, b_g: float, n_a: float, b_a: float) -> ImuModel:
    t_g, k_g = floor_design(n_g, b_g)
    t_a, k_a = floor_design(n_a, b_a)
    return ImuModel(
        name="allan-test",
        gyro=GyroModel(noise_density_rad_s_rthz=n_g, bias_instability_rad_s=b_g, bias_correlation_times_s=t_g,
                       rate_random_walk_rad_s2_rthz=k_g),
        accel=AccelModel(noise_density_m_s2_rthz=n_a, bias_instability_m_s2=b_a, bias_correlation_times_s=t_a,
                         bias_random_walk_m_s3_rthz=k_a),
    )


def test_numpy_overlapping_adev_equals_allantools() -> None:
    rng = np.random.default_rng(0)
    y = np.cumsum(rng.standard_normal(5000)) * 1e-3 + rng.standard_normal(5000)
    taus, ad = allan_deviation(y, 10.0, [0.1, 0.5, 2.0, 10.0])
    # Independent overlapping Allan deviation from its definition.
    x = np.concatenate([[0.0], np.cumsum(y) / 10.0])
    for tau, a in zip(taus, ad, strict=True):
        m = round(tau * 10)
        d = x[2 * m :] - 2 * x[m:-m] + x[: -2 * m]
        assert a == pytest.approx(np.sqrt(np.mean(d**2) / (2 * tau**2)), rel=1e-9)


def test_recovers_white_noise_and_bias_instability_on_a_long_static_run() -> None:
    # τc = (N / 0.664 B)² = 1 s for both sensors: the floor holds 2 s … 1000 s, minimum near 32 s.
    n_g, n_a = 1e-4, 2e-3
    model = _flicker_model(n_g, n_g / 0.664, n_a, n_a / 0.664)
    table = simulate_imu(STATIC, rate_hz=20.0, duration_s=4 * 3600.0, model=model, seed=21)
    report = analyse_imu(table)
    for fits, n, b in ((report.gyro, n_g, n_g / 0.664), (report.accel, n_a, n_a / 0.664)):
        for fit in fits:
            assert fit.white_noise == pytest.approx(n, rel=RECOVERY_REL_TOL)
            assert fit.bias_instability == pytest.approx(b, rel=RECOVERY_REL_TOL)
            assert 5.0 < fit.tau_min_s < 700.0


def test_recovers_rate_random_walk() -> None:
    n, k = 2e-4, 2e-5  # white/RRW crossing at √3·N/K ≈ 17 s
    model = ImuModel(gyro=GyroModel(noise_density_rad_s_rthz=n, rate_random_walk_rad_s2_rthz=k))
    table = simulate_imu(STATIC, rate_hz=20.0, duration_s=3 * 3600.0, model=model, seed=5)
    for fit in analyse_imu(table).gyro:
        assert fit.white_noise == pytest.approx(n, rel=RECOVERY_REL_TOL)
        assert fit.random_walk is not None
        assert fit.random_walk == pytest.approx(k, rel=RECOVERY_REL_TOL)


def test_pure_white_noise_has_no_random_walk_region() -> None:
    rng = np.random.default_rng(3)
    fit = fit_allan(*allan_deviation(rng.standard_normal(20000) * 0.01 * np.sqrt(100.0), 100.0))
    assert fit.white_noise == pytest.approx(0.01, rel=0.05)
    assert fit.random_walk is None


@pytest.mark.slow
def test_cli_allan_prints_fits_and_writes_plot(tmp_path: Path) -> None:
    model = _flicker_model(1e-4, 1.5e-4, 2e-3, 3e-3)
    model = dataclasses.replace(model, name="cli")
    table = simulate_imu(STATIC, rate_hz=50.0, duration_s=600.0, model=model, seed=2)
    path = tmp_path / "imu.csv"
    write_imu_csv(path, table)
    res = subprocess.run([*RIG, "imu", "allan", str(path), "--json", "--preset", "bmi088"], capture_output=True,
                         text=True, check=False)
    assert res.returncode == 0, res.stderr
    import json

    out = json.loads(res.stdout)
    assert out["gyro"][0]["white_noise"] == pytest.approx(1e-4, rel=RECOVERY_REL_TOL)
    assert out["preset"]["accel"]["white_noise"] == get_preset("bmi088").accel.noise_density_m_s2_rthz
    assert Path(out["plot"]).stat().st_size > 10_000
    res = subprocess.run([*RIG, "imu", "allan", str(tmp_path / "missing.csv")], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 2 and res.stderr.startswith("rig: error:") and "Traceback" not in res.stderr


def _planned_fits(model: ImuModel, sensor: str, target: str, seed: int) -> tuple[AllanFit, AllanFit, AllanFit]:
    duration, rate = static_run_plan(model, sensor, target=target, max_samples=PRESET_RUN_SAMPLES)
    table = simulate_imu(STATIC, rate_hz=rate, duration_s=duration, model=model, seed=seed)
    assert len(table) <= PRESET_RUN_SAMPLES + 1
    return fit_axes(table.gyro_rad_s if sensor == "gyro" else table.accel_m_s2, rate, PLAN_MIN_SEARCH_FRACTION)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_preset_static_run_recovers_its_noise_terms(name: str) -> None:
    # Static, constant temperature (an Allan bench). N and B from a "floor" run, K from a "random-walk" run.
    model = static_bench_model(get_preset(name))
    for k, sensor in enumerate(("gyro", "accel")):
        n, b, _times, rw = sensor_terms(model, sensor)
        fits = _planned_fits(model, sensor, "floor", seed=100 + 2 * PRESET_NAMES.index(name) + k)
        if n == 0 and b == 0 and rw == 0:  # the ideal IMU: a constant output, exactly no noise
            assert all(f.white_noise == 0 and f.bias_instability == 0 for f in fits)
            continue
        if b > 0:
            b_ref = b
        else:  # Kalibr-style model, no flicker term: the minimum is the white / random-walk crossing
            taus = np.geomspace(1e-2, 1e5, 4000)
            b_ref = float(np.min(model_adev(taus, model, sensor))) / FLICKER_FLOOR_FACTOR
        for fit in fits:
            assert fit.white_noise == pytest.approx(n, rel=RECOVERY_REL_TOL), f"{name} {sensor} N"
            assert fit.bias_instability == pytest.approx(b_ref, rel=RECOVERY_REL_TOL), f"{name} {sensor} B"
        if rw > 0:
            for fit in _planned_fits(model, sensor, "random_walk", seed=200 + 2 * PRESET_NAMES.index(name) + k):
                assert fit.random_walk is not None, f"{name} {sensor}: no random-walk region"
                assert fit.random_walk == pytest.approx(rw, rel=RECOVERY_REL_TOL), f"{name} {sensor} K"


def test_model_adev_matches_a_simulated_curve_and_the_plan_rejects_bad_targets() -> None:
    model = static_bench_model(get_preset("bmi088"))
    duration, rate = static_run_plan(model, "accel", max_samples=PRESET_RUN_SAMPLES)
    table = simulate_imu(STATIC, rate_hz=rate, duration_s=duration, model=model, seed=8)
    taus, ad = allan_deviation(table.accel_m_s2[:, 0], rate)
    short = taus < duration / 200  # ≥ 200 averages: the estimate is within a few % of its expectation
    ratio = ad[short] / model_adev(taus[short], model, "accel")
    assert np.all(np.abs(ratio - 1.0) < MODEL_CURVE_REL_TOL)
    with pytest.raises(RigInputError, match="target"):
        static_run_plan(model, "gyro", target="everything")
    with pytest.raises(RigInputError, match="sensor"):
        sensor_terms(model, "magnetometer")


def test_flicker_weights_nnls_matches_scipy() -> None:
    """The exact small non-negative least squares (every support tried) that replaced scipy.optimize.nnls in the
    start-up path finds scipy's minimiser, here on random designs where some weights are active at 0."""
    from scipy.optimize import nnls

    from imu.model import _nnls_small

    rng = np.random.default_rng(3)
    clipped = 0
    for k in range(1, 7):
        for _ in range(10):
            A = rng.normal(size=(40, k))
            b = rng.normal(size=40)
            x_ref = nnls(A, b)[0]
            x = _nnls_small(A, b)
            clipped += int(np.sum(x_ref == 0.0))
            np.testing.assert_allclose(x, x_ref, rtol=0.0, atol=1e-12 * max(1.0, float(np.max(np.abs(x_ref)))))
    assert clipped > 0  # the constraint was active somewhere
