"""Static calibration: gyro bias and level from one still record, accel bias from six positions, refusal when
moving, the TOML file, `rig imu calibrate`, and the imu service applying the file before it publishes
(a real router and `rig service imu` process, a plain zenoh subscriber)."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from test_services_helpers import router, spawn, stop

from fusion.conventions import GRAVITY_M_S2
from fusion.errors import RigInputError
from fusion.formats import write_imu_csv
from fusion.motion import make_scenario
from imu.calibration import (
    ImuCalibration,
    apply_calibration,
    calibrate_multi_position,
    calibrate_static,
    load_calibration,
    save_calibration,
)
from imu.presets import get_preset
from imu.simulator import ImuSimulator
from services.runtime.messages import ImuSample, decode, topics
from services.runtime.zenoh_config import ZenohSettings

RIG = [str(Path(sys.executable).with_name("rig"))]
STILL_S = 30.0
RATE_HZ = 200.0
GYRO_BIAS_ATOL_RAD_S = 2e-3
"""Gyro bias estimate vs the simulated device's mean bias over the record (MEMS white noise over 30 s at
200 Hz averages to ~2e-5 rad/s; the rest is bias drift within the record and quantisation)."""
LEVEL_ATOL_DEG = 0.5
"""Level from one position: accel bias (mpu6050: 1σ 16 mg ≈ 0.9°) is indistinguishable from tilt, so the
ideal-accel check is tight and the MEMS one is within bias/g."""
ACCEL_BIAS_ATOL_M_S2 = 0.03
"""Six-position accel bias vs the device's turn-on bias (scale factor ±1 % and misalignment ±0.7 % of g leak
into it: ~0.1 m/s² worst case; the bmi088 preset used here has ±0.17 % / ±0.17 %)."""
LIVE_RATE_HZ = 100.0
LIVE_DURATION_S = 7.0
"""Live calibration record: ≥ 5 s must be still (the default --min-still), in whole 1 s windows."""
SERVICE_SAMPLES = 200
RECEIVE_TIMEOUT_S = 30.0


def _still(model_name: str, offset_deg: tuple[float, float, float] = (0.0, 0.0, 0.0), seed: int = 3,
           ) -> tuple[ImuSimulator, object]:
    scen = make_scenario("static", offset_deg=list(offset_deg), enforce_rig_limits=False)
    sim = ImuSimulator(scen, get_preset(model_name), RATE_HZ, seed=seed)
    return sim, sim.next_chunk(STILL_S)


def _static_gyro_offset(sim: ImuSimulator, chunk: object) -> np.ndarray:
    """What a still gyro reads on average: its mean bias plus the g-sensitivity response to gravity."""
    g_response = sim.device.gyro_g_matrix_rad_s_per_m_s2 @ np.array([0.0, 0.0, -GRAVITY_M_S2])
    return np.asarray(chunk.gyro_bias_rad_s.mean(axis=0) + g_response)  # type: ignore[attr-defined]


def test_still_record_gives_gyro_bias_and_level() -> None:
    sim, chunk = _still("mpu6050")
    cal = calibrate_static(chunk.table, source="sim")  # type: ignore[attr-defined]
    truth_bias = _static_gyro_offset(sim, chunk)
    assert np.abs(truth_bias).max() > 0.05  # a real MEMS turn-on bias (several °/s): the check is not trivial
    assert np.allclose(cal.gyro_bias_rad_s, truth_bias, atol=GYRO_BIAS_ATOL_RAD_S)
    assert cal.still_duration_s >= STILL_S - 1.0 and not cal.accel_bias_estimated
    corrected = apply_calibration(chunk.table, cal)  # type: ignore[attr-defined]
    assert np.abs(corrected.gyro_rad_s.mean(axis=0)).max() < GYRO_BIAS_ATOL_RAD_S
    # An ideal accelerometer tilted by a known roll / pitch: level is read back exactly.
    _, tilted = _still("ideal", offset_deg=(4.0, -7.0, 30.0))
    lev = calibrate_static(tilted.table)  # type: ignore[attr-defined]
    assert lev.level_roll_deg == pytest.approx(4.0, abs=1e-6)
    assert lev.level_pitch_deg == pytest.approx(-7.0, abs=1e-6)
    assert lev.accel_norm_error_m_s2 == pytest.approx(0.0, abs=1e-9)


def test_six_positions_give_the_accel_bias() -> None:
    faces = [(0, 0, 0), (180, 0, 0), (90, 0, 0), (-90, 0, 0), (0, 89, 0), (0, -89, 0)]
    seed = 12  # one device, turned to each face
    chunks = [_still("bmi088", f, seed=seed)[1] for f in faces]
    sim = ImuSimulator(make_scenario("static"), get_preset("bmi088"), RATE_HZ, seed=seed)
    cal = calibrate_multi_position([c.table for c in chunks])  # type: ignore[attr-defined]
    assert cal.accel_bias_estimated and cal.n_positions == 6
    assert np.abs(sim.device.accel_bias_m_s2).max() > 0.03  # ±20 mg datasheet zero-g offset
    assert np.allclose(cal.accel_bias_m_s2, sim.device.accel_bias_m_s2, atol=ACCEL_BIAS_ATOL_M_S2)
    with pytest.raises(RigInputError, match="span"):
        calibrate_multi_position([chunks[0].table] * 4)  # type: ignore[attr-defined]


def test_moving_record_is_refused_with_the_numbers() -> None:
    sim = ImuSimulator(make_scenario("rig-3dof"), get_preset("mpu6050"), RATE_HZ, seed=1)
    with pytest.raises(RigInputError, match=r"not still.*gyro std"):
        calibrate_static(sim.next_samples(20.0))


def test_still_record_in_g_is_refused_with_the_unit_named() -> None:
    """An accelerometer logged in g (|f| = 1 at rest): refused as before, but the error now says why."""
    from fusion.formats import ImuTable

    _, chunk = _still("mpu6050")
    t = chunk.table  # type: ignore[attr-defined]
    in_g = ImuTable(t_s=t.t_s, gyro_rad_s=t.gyro_rad_s, accel_m_s2=t.accel_m_s2 / GRAVITY_M_S2)
    with pytest.raises(RigInputError, match=r"not still.*accelerometer columns look like g, IMU CSV files hold m/s²"):
        calibrate_static(in_g)
    sim = ImuSimulator(make_scenario("rig-3dof"), get_preset("mpu6050"), RATE_HZ, seed=1)
    with pytest.raises(RigInputError) as err:
        calibrate_static(sim.next_samples(20.0))
    assert "look like g" not in str(err.value)


def test_calibration_file_round_trip_and_errors(tmp_path: Path) -> None:
    cal = ImuCalibration(gyro_bias_rad_s=(0.01, -0.02, 0.003), accel_bias_m_s2=(0.1, 0.0, -0.05),
                         accel_bias_estimated=True, level_roll_deg=1.5, temp_c=31.0, source="x.csv")
    path = tmp_path / "calib.toml"
    save_calibration(path, cal)
    assert "[imu_calibration]" in path.read_text()
    assert load_calibration(path) == cal
    bad = tmp_path / "bad.toml"
    for text, match in (("x = [", "not valid TOML"), ("[other]\na = 1", "no \\[imu_calibration\\]"),
                        ("[imu_calibration]\nversion = 1", "missing gyro_bias_rad_s"),
                        ("[imu_calibration]\ngyro_bias_rad_s = [1, 2]", "3 finite numbers"),
                        ("[imu_calibration]\nversion = 7\ngyro_bias_rad_s = [0, 0, 0]", "version")):
        bad.write_text(text)
        with pytest.raises(RigInputError, match=match):
            load_calibration(bad)


@pytest.mark.slow
def test_rig_imu_calibrate_writes_the_file_and_refuses_motion(tmp_path: Path) -> None:
    still = tmp_path / "still.csv"
    sim, chunk = _still("mpu6050", seed=5)
    write_imu_csv(still, chunk.table)  # type: ignore[attr-defined]
    out = tmp_path / "calib.toml"
    res = subprocess.run([*RIG, "imu", "calibrate", str(still), "--out", str(out)], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 0, res.stderr
    assert "gyro bias rad/s" in res.stdout and out.is_file()
    cal = load_calibration(out)
    assert np.allclose(cal.gyro_bias_rad_s, _static_gyro_offset(sim, chunk), atol=GYRO_BIAS_ATOL_RAD_S)
    moving = tmp_path / "moving.csv"
    write_imu_csv(moving, ImuSimulator(make_scenario("rig-3dof"), get_preset("mpu6050"), RATE_HZ, seed=1)
                  .next_samples(20.0))
    res = subprocess.run([*RIG, "imu", "calibrate", str(moving), "--out", str(tmp_path / "no.toml")],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 2 and "not still" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "no.toml").exists()


@pytest.mark.slow
@pytest.mark.parametrize("given_by", ["rig-file", "flag"])
def test_imu_service_applies_the_calibration_file(tmp_path: Path, given_by: str) -> None:
    # A still MEMS record, calibrated from itself; the service replays it (csv source) with the file set in
    # [services.imu] or by `--calibration`: what it publishes has the gyro bias removed, the raw record not.
    _, chunk = _still("mpu6050", seed=7)
    table = chunk.table  # type: ignore[attr-defined]
    imu_csv = tmp_path / "imu.csv"
    write_imu_csv(imu_csv, table)
    cal = calibrate_static(table)
    calib = tmp_path / "calib.toml"
    save_calibration(calib, cal)
    rig_name = "caltest"
    with router(tmp_path) as endpoint:
        rig_toml = tmp_path / "rig.toml"
        rig_toml.write_text(
            f'[rig]\nname = "{rig_name}"\n\n[zenoh]\nconnect = ["{endpoint}"]\n\n'
            f'[services.imu]\nsource = "csv"\npath = "{imu_csv}"\nclock = "local"\nstart_delay_s = 1.0\n'
            + (f'calibration = "{calib}"\n' if given_by == "rig-file" else "")
        )
        flag = ["--calibration", str(calib)] if given_by == "flag" else []
        got: list[ImuSample] = []
        with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as session:
            sub = session.declare_subscriber(topics(rig_name).imu, zenoh.handlers.FifoChannel(4096))
            proc = spawn(["service", "imu", "--config", str(rig_toml), *flag], tmp_path / "imu.log")
            try:
                deadline = time.monotonic() + RECEIVE_TIMEOUT_S
                while len(got) < SERVICE_SAMPLES and time.monotonic() < deadline:
                    sample = sub.try_recv()
                    if sample is None:
                        time.sleep(0.01)
                        continue
                    got.append(decode(bytes(sample.payload.to_bytes()), ImuSample))
            finally:
                rc = stop(proc)
    assert len(got) >= SERVICE_SAMPLES, (tmp_path / "imu.log").read_text()[-2000:]
    assert rc == 0
    gyro = np.array([[m.gx_rad_s, m.gy_rad_s, m.gz_rad_s] for m in got])
    accel = np.array([[m.ax_m_s2, m.ay_m_s2, m.az_m_s2] for m in got])
    n = len(got)
    raw = table.gyro_rad_s[:n]
    assert np.abs(raw.mean(axis=0)).max() > 0.05  # uncalibrated: degrees per second of bias
    assert np.allclose(gyro, raw - np.array(cal.gyro_bias_rad_s), atol=1e-9)
    assert np.abs(gyro.mean(axis=0)).max() < GYRO_BIAS_ATOL_RAD_S
    assert np.allclose(accel, table.accel_m_s2[:n], atol=1e-9)  # one position: accel bias not estimated (0)
    assert math.isclose(float(np.linalg.norm(accel.mean(axis=0))), GRAVITY_M_S2, rel_tol=0.05)


def test_imu_service_rejects_a_missing_or_bad_calibration_setting(tmp_path: Path) -> None:
    from services.nodes.imu import ImuServiceSettings, run_imu_service
    from services.runtime.node import NodeSettings

    csv = tmp_path / "imu.csv"
    write_imu_csv(csv, _still("ideal")[1].table)  # type: ignore[attr-defined]
    settings = ImuServiceSettings(source="csv", calibration=str(tmp_path / "nope.toml"))
    with pytest.raises(RigInputError, match="calibration"):
        run_imu_service(NodeSettings(service="imu", rig="x", install_signal_handlers=False), settings, csv_path=csv)
    with pytest.raises(RigInputError, match="mounting"):
        ImuServiceSettings.from_table({"source": "serial", "port": "loop://", "mounting": "sideways"})


@pytest.mark.slow
def test_rig_imu_calibrate_live_from_an_emulated_serial_imu(tmp_path: Path) -> None:
    # `rig imu emulate` (a still mpu6050 on a pty) → `rig imu calibrate --port PTY`: the file holds the emulated
    # device's gyro offset (turn-on bias + g-sensitivity response).
    emu = subprocess.Popen([*RIG, "imu", "emulate", "--protocol", "csvline", "--preset", "mpu6050", "--rate",
                            str(LIVE_RATE_HZ), "--seed", "4", "--duration", "60"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        assert emu.stdout is not None
        pty = emu.stdout.readline().strip()
        out = tmp_path / "live.toml"
        res = subprocess.run([*RIG, "imu", "calibrate", "--port", pty, "--protocol", "csvline", "--duration",
                              str(LIVE_DURATION_S), "--out", str(out)], capture_output=True, text=True, check=False,
                             timeout=120)
    finally:
        emu.terminate()
        emu.communicate(timeout=10)
    assert res.returncode == 0, res.stderr
    cal = load_calibration(out)
    assert cal.still_duration_s >= LIVE_DURATION_S - 2.0 and cal.source.startswith(pty)
    sim = ImuSimulator(make_scenario("static"), get_preset("mpu6050"), LIVE_RATE_HZ, seed=4)
    chunk = sim.next_chunk(LIVE_DURATION_S)
    assert np.allclose(cal.gyro_bias_rad_s, _static_gyro_offset(sim, chunk), atol=GYRO_BIAS_ATOL_RAD_S)
