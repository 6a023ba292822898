"""Fault injection, files and command line: implausible sensor data in `rig fuse` (deg/s under _rad_s headers,
accelerations in g, angles out of range) is refused with file, line and column and exit 2; the help shows no
`<bool>` after flags nor RST double backticks; `rig simulate` states its output size first; the package
metadata uses an SPDX license string. Each case runs `rig` as a child process."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fusion.filter_sim import simulate_vision
from fusion.formats import write_attitude_csv, write_imu_csv
from fusion.motion import make_scenario
from fusion.plausibility import SensorLimits, check_attitude_deg, check_imu_arrays
from imu.presets import get_preset
from imu.simulator import simulate_imu

RIG = [sys.executable, "-c", "from services.cli import main; main()"]
ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 3.0
COMMENT_LINES = 1
"""write_imu_csv(comments=[...]) writes one comment line before the header."""


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RIG, *args], capture_output=True, text=True, timeout=120, check=False)


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("faults_inputs")
    sc = make_scenario("rig-3dof")
    imu = simulate_imu(sc, rate_hz=200.0, duration_s=DURATION_S, model=get_preset("mpu6050"), seed=3)
    write_imu_csv(d / "imu.csv", imu, comments=["imu.simulator mpu6050 seed 3"])
    vis = simulate_vision(sc, rate_hz=25.0, duration_s=DURATION_S, sigma_rad=math.radians(0.1), seed=4)
    write_attitude_csv(d / "vision.csv", vis.table(sigma_rad=math.radians(0.1)))
    return d


def _one_error_line(res: subprocess.CompletedProcess[str]) -> str:
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("rig: error:")]
    assert len(lines) == 1, res.stderr
    return lines[0]


@pytest.mark.slow  # `rig` child processes
def test_fuse_refuses_deg_s_under_rad_s_headers(good: Path, tmp_path: Path) -> None:
    from fusion.formats import read_imu_csv

    imu = read_imu_csv(good / "imu.csv")
    bad = replace(imu, gyro_rad_s=np.degrees(imu.gyro_rad_s))  # deg/s written under gx_rad_s...
    write_imu_csv(tmp_path / "imu.csv", bad, comments=["deg/s under rad/s headers"])
    row = int(np.argwhere(np.abs(bad.gyro_rad_s) > math.radians(2000) * 1.05)[0][0])
    line = _one_error_line(_run("fuse", "--imu", str(tmp_path / "imu.csv"), "--out", str(tmp_path / "f.csv")))
    assert f"imu.csv line {row + 2 + COMMENT_LINES}, column g" in line, line
    assert "beyond the sensor range" in line and "degrees per second" in line, line
    assert not (tmp_path / "f.csv").exists()
    # the same file with the run's preset (mpu6050, ±250 °/s) beside it: refused at the preset's range
    (tmp_path / "rig.toml").write_text('[imu]\npreset = "mpu6050"\nrate_hz = 200.0\n')
    line = _one_error_line(_run("fuse", "--imu", str(tmp_path / "imu.csv"), "--out", str(tmp_path / "f.csv")))
    assert "preset mpu6050" in line, line


@pytest.mark.slow  # `rig` child processes
def test_fuse_refuses_accel_in_g_and_angles_out_of_range(good: Path, tmp_path: Path) -> None:
    from fusion.formats import read_attitude_csv, read_imu_csv

    imu = read_imu_csv(good / "imu.csv")
    write_imu_csv(tmp_path / "imu_g.csv", replace(imu, accel_m_s2=imu.accel_m_s2 / 9.80665))
    line = _one_error_line(_run("fuse", "--imu", str(tmp_path / "imu_g.csv"), "--out", str(tmp_path / "f.csv")))
    assert "in g instead of m/s²" in line and "imu_g.csv line" in line, line

    vis = read_attitude_csv(good / "vision.csv")
    euler = vis.euler_rad.copy()
    euler[7, 1] = math.radians(120.0)  # pitch beyond ±90°
    write_attitude_csv(tmp_path / "vision.csv", replace(vis, euler_rad=euler, q_eb=None))
    line = _one_error_line(_run("fuse", "--imu", str(good / "imu.csv"), "--vision", str(tmp_path / "vision.csv"),
                                "--out", str(tmp_path / "f.csv")))
    assert "vision.csv line 9, column pitch_deg" in line and "out of range" in line, line


def test_plausibility_negative_controls(good: Path) -> None:
    """The checks pass good data and would fail on each fault alone (so the CLI tests can fail)."""
    from fusion.formats import read_imu_csv

    imu = read_imu_csv(good / "imu.csv")
    limits = SensorLimits()
    finding, warnings = check_imu_arrays(imu.gyro_rad_s, imu.accel_m_s2, limits)
    assert finding is None and not warnings
    gyro = imu.gyro_rad_s.copy()
    gyro[5, 2] = 1e6
    finding, _ = check_imu_arrays(gyro, imu.accel_m_s2, limits)
    assert finding is not None and (finding.row, finding.column) == (5, "gz_rad_s")
    _, warnings = check_imu_arrays(imu.gyro_rad_s, imu.accel_m_s2 * 1.3, limits)
    assert warnings and "accelerometer scale" in warnings[0]
    assert check_attitude_deg(np.array([[179.0, 89.0, -359.0]])) is None


@pytest.mark.slow  # `rig` child processes
def test_help_has_no_bool_metavar_nor_rst_backticks() -> None:
    for cmd in (["demo"], ["up"], ["fuse"], ["simulate"], ["vision"], ["service", "fusion"], ["listen"]):
        res = _run(*cmd, "--help")
        assert res.returncode == 0, res.stderr
        assert "<bool>" not in res.stdout, (cmd, res.stdout)
        assert "``" not in res.stdout, (cmd, res.stdout)
        assert "<float>" in res.stdout or "<path>" in res.stdout or "<str>" in res.stdout  # value types stay


@pytest.mark.slow  # `rig` child processes
def test_simulate_states_output_size_first(tmp_path: Path) -> None:
    res = _run("simulate", "--scenario", "static", "--duration", "0.5", "--out", str(tmp_path / "run"),
               "--no-images")
    assert res.returncode == 0, res.stderr
    first = next(ln for ln in res.stderr.splitlines() if ln.startswith("rig simulate:"))
    assert first.startswith("rig simulate: writing ") and "about" in first and "MB" in first, first


def test_pyproject_uses_spdx_license() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "MIT"
    assert all((ROOT / f).is_file() for f in meta["project"]["license-files"])
    floor = next(r for r in meta["build-system"]["requires"] if r.startswith("setuptools"))
    assert int(floor.split(">=")[1].split(".")[0]) >= 77  # SPDX license expressions need setuptools 77
