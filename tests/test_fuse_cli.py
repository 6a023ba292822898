"""`rig fuse` as a user runs it: IMU CSV from imu.simulator, synthetic vision CSV, forward / smoothed, TOML config,
bad input → exit 2 with one line."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusion.conventions import attitude_error_rotvec
from fusion.filter_sim import simulate_vision, truth_table
from fusion.formats import read_attitude_csv, write_attitude_csv, write_imu_csv
from fusion.motion import make_scenario
from fusion.offline import EXTRA_COLUMNS
from imu.presets import get_preset
from imu.simulator import simulate_imu

RIG = [sys.executable, "-c", "from services.cli import main; main()"]
DEG = math.pi / 180.0
VISION_SIGMA_DEG = 0.05
DURATION_S = 10.0

FORWARD_RATIO = 0.4
"""Fused per-axis RMS / vision sigma after 3 s, CSV round trip, raw mpu6050 preset (±20 °/s turn-on bias, ±3 %
scale): still converging at 10 s (the issue's 0.3 target set-up is tested in test_fusion_filter.py)."""
SMOOTH_GAIN = 0.85
"""The RTS smoother's RMS is below this fraction of the forward filter's."""


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RIG, *args], capture_output=True, text=True, timeout=120, check=False)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("fuse")
    sc = make_scenario("rig-3dof")
    imu = simulate_imu(sc, rate_hz=200.0, duration_s=DURATION_S, model=get_preset("mpu6050"), seed=7)
    write_imu_csv(d / "imu.csv", imu, comments=["imu.simulator mpu6050 seed 7, rig-3dof"])
    vis = simulate_vision(sc, rate_hz=50.0, duration_s=DURATION_S, sigma_rad=VISION_SIGMA_DEG * DEG, seed=8)
    write_attitude_csv(d / "vision.csv", vis.table(sigma_rad=VISION_SIGMA_DEG * DEG))
    # As `rig simulate` leaves it: rig fuse takes the IMU noise model (and lever arm) from the run's rig.toml.
    (d / "rig.toml").write_text('[imu]\npreset = "mpu6050"\nrate_hz = 200.0\nlever_arm_b_m = [0.0, 0.0, 0.0]\n')
    return d


def _rms_deg(path: Path, t_from: float) -> np.ndarray:
    est = read_attitude_csv(path)
    assert est.q_eb is not None
    k = est.t_s >= t_from
    tr = truth_table(make_scenario("rig-3dof"), est.t_s[k])
    d = np.rad2deg(attitude_error_rotvec(tr.q_eb, est.q_eb[k]))
    return np.sqrt(np.mean(d**2, axis=0))


@pytest.mark.slow
def test_fuse_forward_and_smoothed(run_dir: Path) -> None:
    fwd, smo = run_dir / "fused.csv", run_dir / "smoothed.csv"
    res = _run("fuse", "--imu", str(run_dir / "imu.csv"), "--vision", str(run_dir / "vision.csv"), "--out", str(fwd))
    assert res.returncode == 0, res.stderr
    assert "accepted" in res.stderr and "Traceback" not in res.stderr
    assert "rig.toml ([imu] preset mpu6050" in res.stderr
    assert int(res.stderr.split("gravity: ")[1].split(" accepted")[0]) == 0  # default: not while vision is OK
    out = read_attitude_csv(fwd)
    for name in EXTRA_COLUMNS:
        assert name in out.extra
    assert out.sigma_rad is not None and out.euler_rate_rad_s is not None and out.body_rate_rad_s is not None
    flags = out.extra["flags"].astype(int)
    assert np.all(flags & 1)  # rows start at initialisation
    assert np.all(flags[out.t_s > 1.0] & 2)  # vision_ok
    assert np.all(_rms_deg(fwd, 3.0) <= FORWARD_RATIO * VISION_SIGMA_DEG)
    vis = str(run_dir / "vision.csv")
    res = _run("fuse", "--imu", str(run_dir / "imu.csv"), "--vision", vis, "--out", str(smo), "--smooth")
    assert res.returncode == 0, res.stderr
    assert "smoothed" in res.stderr
    assert np.linalg.norm(_rms_deg(smo, 3.0)) < SMOOTH_GAIN * np.linalg.norm(_rms_deg(fwd, 3.0))


def test_fuse_config_toml_applies_and_rejects_unknown_keys(run_dir: Path) -> None:
    cfg = run_dir / "tight.toml"
    # By default gravity (accelerometer tilt) updates are used only without vision; this config turns them on.
    cfg.write_text("[fusion]\ngravity_with_vision = true\ngravity_interval_s = 0.1\nhistory_s = 0.4\n")
    out = run_dir / "tight.csv"
    res = _run(
        "fuse", "--imu", str(run_dir / "imu.csv"), "--vision", str(run_dir / "vision.csv"), "--out", str(out),
        "--config", str(cfg), "--imu-preset", "mpu6050",
    )  # fmt: skip
    assert "--imu-preset mpu6050" in res.stderr
    assert res.returncode == 0, res.stderr
    gravity_accepted = int(res.stderr.split("gravity: ")[1].split(" accepted")[0])
    assert gravity_accepted >= 20  # of ≤ 100 (samples far from 1 g are skipped)
    assert "'history_s': 0.4" in out.read_text().splitlines()[2]
    assert "0 re-initialisations" in res.stderr
    bad = run_dir / "bad.toml"
    bad.write_text("vision_gate_probabilty = 0.9\n")
    res = _run("fuse", "--imu", str(run_dir / "imu.csv"), "--out", str(out), "--config", str(bad))
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "vision_gate_probabilty" in res.stderr


@pytest.mark.parametrize("case", ["missing_column", "no_such_file", "nan", "bad_toml_value"])
def test_fuse_bad_input_exits_2_with_one_line(run_dir: Path, case: str) -> None:
    imu = run_dir / "imu.csv"
    args = ["fuse", "--imu", str(imu), "--vision", str(run_dir / "vision.csv"), "--out", str(run_dir / "x.csv")]
    if case == "missing_column":
        bad = run_dir / "imu_missing.csv"
        lines = [ln for ln in imu.read_text().splitlines() if not ln.startswith("#")]
        bad.write_text("\n".join(",".join(ln.split(",")[:6]) for ln in lines) + "\n")
        args[2] = str(bad)
        expect = "az_m_s2"
    elif case == "no_such_file":
        args[4] = str(run_dir / "nope.csv")
        expect = "nope.csv"
    elif case == "nan":
        bad = run_dir / "imu_nan.csv"
        lines = imu.read_text().splitlines()
        lines[50] = ",".join(["nan" if k == 2 else v for k, v in enumerate(lines[50].split(","))])
        bad.write_text("\n".join(lines) + "\n")
        args[2] = str(bad)
        expect = "imu_nan.csv"
    else:
        cfg = run_dir / "neg.toml"
        cfg.write_text("gyro_noise_density_rad_s_rthz = -1.0\n")
        args += ["--config", str(cfg)]
        expect = "gyro_noise_density_rad_s_rthz"
    res = _run(*args)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    assert res.stderr.strip().count("\n") == 0
    assert expect in res.stderr


def test_fuse_imu_file_from_elsewhere_says_which_settings_and_what_to_give(run_dir: Path, tmp_path: Path) -> None:
    """An MPU-6050 record without a rig.toml beside it: the defaults' gyro priors reject most vision, silently
    before (fused 0.07° on a 0.005° vision); now the source of the settings is named and --imu-preset advised."""
    (tmp_path / "imu.csv").write_text((run_dir / "imu.csv").read_text())
    out = tmp_path / "fused.csv"
    res = _run("fuse", "--imu", str(tmp_path / "imu.csv"), "--vision", str(run_dir / "vision.csv"), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "filter noise model: FilterSettings defaults" in res.stderr, res.stderr
    accepted = int(res.stderr.split("vision: ")[1].split(" accepted")[0])
    rejected = int(res.stderr.split("accepted, ")[1].split(" rejected")[0])
    assert (rejected > accepted) == ("--imu-preset (rig imu presets)" in res.stderr), res.stderr


def test_fuse_start_up_imports_only_what_it_uses() -> None:
    """`rig fuse` (a batch tool timed start-up included) does not import zenoh, the renderer, OpenCV, matplotlib,
    scipy's statistics / signal / interpolation / optimisation modules or rich's progress bar (its module; the bar
    is imported on a terminal only); what it computes without them — the simulator low-pass's
    group delay and the chi-square gate thresholds — equals scipy's to the last bit."""
    code = (
        "import sys, json\n"
        "from services.cli import build_app\n"
        "build_app(('fuse',))\n"
        "from fusion.offline import fuse_offline\n"
        "from imu.filter_presets import settings_for_imu_model, _lowpass_delay_s\n"
        "from imu.presets import get_preset\n"
        "s = settings_for_imu_model(get_preset('mpu6050'), 1000.0)\n"
        "out = [s.vision_gate_nis, s.gravity_gate_nis, s.imu_delay_s, _lowpass_delay_s(5.0, 1000.0)]\n"
        "heavy = ('zenoh', 'cv2', 'moderngl', 'matplotlib', 'scipy.stats', 'scipy.signal', 'scipy.interpolate',"
        " 'scipy.optimize', 'rich.progress')\n"
        "print(json.dumps([out, sorted(m for m in heavy if m in sys.modules)]))\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    import json

    (nis_v, nis_g, delay, delay5), loaded = json.loads(res.stdout)
    assert loaded == []
    from scipy.signal import butter, group_delay
    from scipy.stats import chi2

    from imu.filter_presets import settings_for_imu_model

    s = settings_for_imu_model(get_preset("mpu6050"), 1000.0)
    assert nis_v == float(chi2.ppf(s.vision_gate_probability, 3))
    assert nis_g == float(chi2.ppf(s.gravity_gate_probability, 3))
    for got, fc in ((delay, get_preset("mpu6050").gyro.bandwidth_hz), (delay5, 5.0)):
        b, a = butter(2, fc / 500.0)
        assert got == float(group_delay((b, a), w=[1e-3])[1][0]) / 1000.0
    from fusion.filter_settings import chi2_3dof_quantile

    p = np.array([1e-6, 0.01, 0.3, 0.5, 0.9, 0.99, 0.9995, 1 - 1e-9])
    np.testing.assert_allclose([chi2_3dof_quantile(float(v)) for v in p], chi2.ppf(p, 3), rtol=1e-13)


def test_fuse_plain_options_skip_typer_with_the_values_typer_gives(monkeypatch: pytest.MonkeyPatch) -> None:
    """`rig fuse` with plain options runs without typer's parse: the same values as typer passes; anything else
    (help, unknown, repeated or missing options, values like options) is left to typer."""
    from services.cli import build_app
    from services.cli import fuse as fuse_cli

    got: list[dict[str, object]] = []
    monkeypatch.setattr(fuse_cli, "run", lambda *a: got.append(dict(zip(("imu", "out", "vision", "smooth", "config",
                                                                          "imu_preset"), a, strict=True))))  # fmt: skip
    app = build_app(("fuse",))
    for argv in (
        ["--imu", "a.csv", "--out", "o.csv"],
        ["--out=o.csv", "--imu", "d/a.csv", "--vision", "v.csv", "--smooth", "--config", "c.toml"],
        ["--imu", "a.csv", "--imu-preset", "mpu6050", "--out", "./x/o.csv", "--vision=v.csv"],
    ):
        app(["fuse", *argv], standalone_mode=False)
        fast = fuse_cli.fast_args(argv)
        assert fast is not None
        assert {"vision": None, "smooth": False, "config": None, "imu_preset": None, **fast} == got[-1], argv
    for argv in (
        ["--imu", "a.csv"],
        ["--imu", "a.csv", "--out", "o.csv", "--help"],
        ["--imu", "a.csv", "--out", "o.csv", "--out", "p.csv"],
        ["--imu", "a.csv", "--out", "-o.csv"],
        ["--imu", "a.csv", "--out="],
        ["--imu", "a.csv", "--out", "o.csv", "--smooth", "--smooth"],
        ["--imu", "a.csv", "--out", "o.csv", "--imu-pre", "x"],
        ["--imu", "a.csv", "--out", "o.csv", "extra"],
        ["--imu", "a.csv", "--out"],
    ):
        assert fuse_cli.fast_args(argv) is None, argv


def test_fuse_with_plain_options_imports_no_typer(run_dir: Path, tmp_path: Path) -> None:
    """`rig fuse` with plain options runs and prints without typer (nor click, pydantic): ~0.06 s of start-up; its
    stderr lines are the ones typer's path prints (the same run through typer's parse, `--out=` spelling)."""
    code = (
        "import sys\n"
        "from services.cli import _run_fuse_directly\n"
        "rc = _run_fuse_directly(sys.argv[1:])\n"
        "print(rc, sorted(m for m in ('typer', 'click', 'pydantic') if m in sys.modules))\n"
    )
    args = ["--imu", str(run_dir / "imu.csv"), "--vision", str(run_dir / "vision.csv")]
    fast = subprocess.run([sys.executable, "-c", code, *args, "--out", str(tmp_path / "a.csv")],
                          capture_output=True, text=True, timeout=120, check=True)  # fmt: skip
    assert fast.stdout.split("\n")[0] == "0 []", fast.stdout + fast.stderr
    typed = _run("fuse", *args, "--out", "-", "--out", str(tmp_path / "b.csv"))  # (repeated: typer parses, last wins)
    assert typed.returncode == 0, typed.stderr
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert fast.stderr.replace(str(tmp_path / "a.csv"), "OUT") == typed.stderr.replace(str(tmp_path / "b.csv"), "OUT")


def test_a_large_previous_output_is_replaced_whole(run_dir: Path, tmp_path: Path) -> None:
    """A previous (large) output file: a refused input leaves it as it was; a run replaces it whole — the new file
    holds the new run only, no tail of the old one, and equals a fresh run's."""
    fresh, old = tmp_path / "fresh.csv", tmp_path / "old.csv"
    args = ["fuse", "--imu", str(run_dir / "imu.csv"), "--vision", str(run_dir / "vision.csv")]
    res = _run(*args, "--out", str(fresh))
    assert res.returncode == 0, res.stderr
    stale = b"# an old run\n" + b"9" * (17 << 20)
    old.write_bytes(stale)
    bad = tmp_path / "bad_imu.csv"
    bad.write_text((run_dir / "imu.csv").read_text().replace("\n0.010000,", "\n0.001000,", 1))  # time goes back
    res = _run("fuse", "--imu", str(bad), "--vision", str(run_dir / "vision.csv"), "--imu-preset", "mpu6050",
               "--out", str(old))
    assert res.returncode == 2, res.stderr
    assert old.read_bytes() == stale  # refused: the old output untouched
    res = _run(*args, "--out", str(old))
    assert res.returncode == 0, res.stderr
    assert old.read_bytes() == fresh.read_bytes()
