"""`rig evaluate` as a user runs it: hand-computed figures, JSON, plot, and clean errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

RIG = [sys.executable, "-c", "from services.cli import main; main()"]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RIG, *args], capture_output=True, text=True, timeout=120, check=False)


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path]:
    truth = tmp_path / "truth.csv"
    est = tmp_path / "est.csv"
    t = np.arange(0.0, 2.01, 0.01)
    truth.write_text("t_s,roll_deg,pitch_deg,yaw_deg\n" + "".join(f"{x:.2f},0,{10 * x:.6f},179.5\n" for x in t))
    # Estimate at 4 instants; errors roll +1,-1,+1,-1; pitch +0.5 at one; yaw crosses ±180 (error +1° wraps).
    est.write_text(
        "t_s,roll_deg,pitch_deg,yaw_deg\n0.5,1,5.0,-179.5\n1.0,-1,10.0,179.5\n1.5,1,15.5,179.5\n2.0,-1,20.0,179.5\n"
    )
    return truth, est


def test_hand_computed_figures(files: tuple[Path, Path]) -> None:
    truth, est = files
    res = _run("evaluate", "--truth", str(truth), "--estimate", str(est), "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["n"] == 4
    roll = d["angle_deg"]["roll"]
    assert roll["rms"] == pytest.approx(1.0, abs=1e-6)
    assert roll["mean"] == pytest.approx(0.0, abs=1e-6)
    pitch = d["angle_deg"]["pitch"]
    assert pitch["rms"] == pytest.approx(np.sqrt(0.25 / 4), abs=1e-5)
    assert pitch["max_abs"] == pytest.approx(0.5, abs=1e-5)
    yaw = d["angle_deg"]["yaw"]
    assert yaw["max"] == pytest.approx(1.0, abs=1e-5)  # -179.5 vs 179.5 is +1°, not -359°
    assert yaw["rms"] == pytest.approx(0.5, abs=1e-5)
    assert d["rate_source"] == "differentiated"


@pytest.mark.slow
def test_text_table_and_plot(files: tuple[Path, Path], tmp_path: Path) -> None:
    truth, est = files
    png = tmp_path / "e.png"
    res = _run("evaluate", "--truth", str(truth), "--estimate", str(est), "--plot", str(png))
    assert res.returncode == 0, res.stderr
    assert "pitch" in res.stdout and "RMS" in res.stdout
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("t_s,roll_deg,pitch_deg\n0,1,2\n", "missing required column 'yaw_deg'"),
        ("t_s,roll_deg,pitch_deg,yaw_deg\n0,1,2,3\n0,1,2,3\n", "does not increase"),
        ("t_s,roll_deg,pitch_deg,yaw_deg\n0,1,NaN,3\n", "is NaN"),
    ],
)
def test_bad_csv_one_error_line(files: tuple[Path, Path], tmp_path: Path, content: str, needle: str) -> None:
    truth, _ = files
    bad = tmp_path / "bad.csv"
    bad.write_text(content)
    res = _run("evaluate", "--truth", str(truth), "--estimate", str(bad))
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0] and "bad.csv:" in lines[0]


@pytest.mark.slow
def test_help() -> None:
    assert _run("--help").returncode == 0
    res = _run("evaluate", "--help")
    assert res.returncode == 0 and "--truth" in res.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("evaluate", "--truth", "a.csv", "--estimate"), "--estimate"),
        (("evaluate", "--bogus"), "--bogus"),
        (("nosuch",), "nosuch"),
    ],
)
def test_usage_errors_are_one_line(args: tuple[str, ...], needle: str) -> None:
    res = _run(*args)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("rig: error:") and needle in lines[0]


def test_no_command_shows_help() -> None:
    res = _run()
    out = res.stdout + res.stderr
    assert res.returncode == 2 and "evaluate" in out and "Traceback" not in out and "rig: error" not in out
