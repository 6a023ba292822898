"""`rig fuse --imu --vision --out` without a preset on files from an independent generator (written here with
scipy and the csv module, not our simulator or CSV writer): interval-mean IMU samples (the mean rate over the
interval before each stamp, as integrating sensors and many simulators give) at 250 Hz, a still stretch at
the start, vision at 40 Hz. The filter must find the half-sample offset itself and learn the noise level."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.formats import read_attitude_csv

RIG = [sys.executable, "-c", "from services.cli import main; main()"]
IMU_RATE_HZ = 250.0
VISION_RATE_HZ = 40.0
DURATION_S = 30.0
STILL_S = 4.0
GYRO_NOISE_DEG_S_RTHZ = 0.004
VISION_SIGMA_DEG = 0.05
G = 9.80665

FOREIGN_RMS_DEG = 0.02
"""Fused per-axis RMS after 10 s (our benchmark's usual level: ~0.3 × the 0.05° vision sigma)."""
TD_TOL_S = 0.3e-3
"""t̂_d at the end within this of dt/2 (the interval-mean convention seen as instants)."""
NOISE_REL_TOL = 0.3
"""Learned gyro white noise within this fraction of the generator's."""
REJECTED_MAX = 0.02
"""At most this fraction of the (good) vision rejected by the NIS gate."""


def _euler_deg(t: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (deg) of the generator's motion: still, then a smooth ramp into three sinusoids."""
    x = np.clip((t - STILL_S) / 1.5, 0.0, 1.0)
    env = x * x * (3.0 - 2.0 * x)
    roll = 20.0 * np.sin(2 * math.pi * 0.45 * t)
    pitch = 5.0 + 15.0 * np.sin(2 * math.pi * 0.3 * t + 1.0)
    yaw = 30.0 * np.sin(2 * math.pi * 0.2 * t + 0.5)
    return np.stack([env * roll, 5.0 + env * (pitch - 5.0), env * yaw], axis=1)


def _rot(t: np.ndarray) -> Rotation:
    e = _euler_deg(t)
    return Rotation.from_euler("ZYX", e[:, ::-1], degrees=True)  # body → earth, z-y-x Tait-Bryan


def _write(path: Path, header: list[str], rows: np.ndarray) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([f"{v:.9f}" for v in r])


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    d = tmp_path_factory.mktemp("foreign")
    rng = np.random.default_rng(42)
    dt = 1.0 / IMU_RATE_HZ
    t = np.arange(1, int(DURATION_S * IMU_RATE_HZ) + 1) * dt
    # Interval-mean gyro: the rotation over (t − dt, t] divided by dt (what an integrating gyro reports).
    gyro = (_rot(t - dt).inv() * _rot(t)).as_rotvec() / dt
    gyro += np.deg2rad(np.array([0.3, -0.2, 0.25]))  # turn-on bias
    gyro += rng.standard_normal(gyro.shape) * np.deg2rad(GYRO_NOISE_DEG_S_RTHZ) * math.sqrt(IMU_RATE_HZ)
    sub = np.linspace(0.0, 1.0, 9)[1:]  # interval mean of the specific force
    f = np.mean([_rot(t - dt + s * dt).inv().apply(np.array([0.0, 0.0, -G])) for s in sub], axis=0)
    f += rng.standard_normal(f.shape) * 0.02
    _write(d / "imu.csv", ["t_s", "gx_rad_s", "gy_rad_s", "gz_rad_s", "ax_m_s2", "ay_m_s2", "az_m_s2"],
           np.column_stack([t, gyro, f]))  # fmt: skip
    tv = np.arange(0.0, DURATION_S, 1.0 / VISION_RATE_HZ) + 0.011
    noise = Rotation.from_rotvec(rng.standard_normal((tv.size, 3)) * np.deg2rad(VISION_SIGMA_DEG))
    qv = (_rot(tv) * noise).as_quat()  # x, y, z, w
    ev = (_rot(tv) * noise).as_euler("ZYX", degrees=True)[:, ::-1]
    _write(d / "vision.csv", ["t_s", "roll_deg", "pitch_deg", "yaw_deg", "qw", "qx", "qy", "qz"],
           np.column_stack([tv, ev, qv[:, 3], qv[:, :3]]))  # fmt: skip
    proc = subprocess.run(
        [*RIG, "fuse", "--imu", str(d / "imu.csv"), "--vision", str(d / "vision.csv"), "--out", str(d / "f.csv")],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    return d, proc


def test_foreign_files_get_the_usual_accuracy(foreign: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    d, proc = foreign
    assert proc.returncode == 0, proc.stderr
    out = read_attitude_csv(d / "f.csv")
    assert out.q_eb is not None
    k = out.t_s > 10.0
    err = (_rot(out.t_s[k]).inv() * Rotation.from_quat(np.column_stack([out.q_eb[k, 1:], out.q_eb[k, 0]])))
    rms = np.sqrt(np.mean(np.rad2deg(err.as_rotvec()) ** 2, axis=0))
    assert np.all(rms < FOREIGN_RMS_DEG), rms
    td = out.extra["time_offset_s"][-1]
    assert abs(td - 0.5 / IMU_RATE_HZ) < TD_TOL_S, td
    assert np.all(np.einsum("ij,ij->i", out.q_eb[1:], out.q_eb[:-1]) > 0.0)  # hemisphere continuity


def test_foreign_summary_states_defaults_and_what_was_learned(
    foreign: tuple[Path, subprocess.CompletedProcess[str]],
) -> None:
    _, proc = foreign
    assert proc.returncode == 0, proc.stderr
    err = proc.stderr
    assert "defaults used:" in err and "camera-to-IMU time offset" in err
    line = next(ln for ln in err.splitlines() if "gyro white noise" in ln and "still stretch" in ln)
    learned = float(line.split("gyro white noise")[-1].split("deg/s/rtHz")[0])
    assert abs(learned / GYRO_NOISE_DEG_S_RTHZ - 1.0) < NOISE_REL_TOL, line
    acc = int(err.split("vision: ")[1].split(" accepted")[0])
    rej = int(err.split("accepted, ")[1].split(" rejected")[0])
    assert rej <= REJECTED_MAX * (acc + rej), err
