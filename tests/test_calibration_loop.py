"""The calibration loop end to end, with real processes and rendered images: `rig simulate --calibration`
renders board photos with the simulator's cameras → `rig calibrate intrinsics/place/relative` write a copy of
the run's rig.toml → `rig vision` on the rendered paper-pitch run with the calibrated cameras, compared with the
true ones. At 640×512 (the full-size figures are bench/calibration.py's)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fusion.formats import read_attitude_csv
from services.rigfile import load_rig
from vision.calibration.extrinsics import rotation_angle_deg
from vision.camera import Camera

RIG = [sys.executable, "-c", "from services.cli import main; main()"]
BOARD = "charuco:10x8:0.07:0.052:DICT_5X5_250"
WIDTH, HEIGHT = 640, 512

# At half the full size a pixel is twice as coarse; the full-size targets (0.1 %, 0.5 px, 0.02°, 1 mm) are
# measured by bench/calibration.py.
FOCAL_TOL_PCT = 0.1
PRINCIPAL_TOL_PX = 1.5
ROTATION_TOL_DEG = 0.15
CENTRE_TOL_MM = 10.0
CAMERA_ERROR_MAX_DEG = 0.025
"""What the cameras may add to vision's total-angle RMS, as the root of the difference of squares against the run
with the true cameras (measured: calibrated 0.008°, and 0.020° with the vision of the previous release, which then
had 0.034° with the true cameras; the negative control's 0.1° turn of one camera adds 0.042–0.052°). An additive
figure, so that a better vision does not make calibrated cameras fail a ratio to its smaller error."""
"""Vision RMS with calibrated cameras / with the true cameras."""


def _rig(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([*RIG, *args], cwd=cwd, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, f"rig {' '.join(args)}:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr
    return proc


def _vision_rms(run: Path, rig_file: Path, out: str) -> float:
    if rig_file.parent != run:
        # Other cameras need their own rig reference (a reference is tied to the cameras it was taken with):
        # captured from the first frame pair at its attitude, as a lab would with an inclinometer.
        truth = read_attitude_csv(run / "truth.csv")
        attitude = ",".join(f"{x:.9f}" for x in np.degrees(truth.euler_rad[0]))
        _rig("reference", "capture", "--rig", str(rig_file), "--run", str(run), "--frame", "0", "--attitude",
             attitude, "--no-register", cwd=run.parent)
    _rig("vision", str(run), "--rig", str(rig_file), "--out", out, "--quiet", cwd=run.parent)
    proc = _rig("evaluate", "--truth", str(run / "truth.csv"), "--estimate", out, "--json", cwd=run.parent)
    return float(json.loads(proc.stdout)["total_angle_deg"]["rms"])


@pytest.fixture(scope="module")
def loop(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    base = tmp_path_factory.mktemp("calib_loop")
    _rig("simulate", "--scenario", "paper-pitch", "--duration", "1", "--camera-rate", "10", "--width", str(WIDTH),
         "--height", str(HEIGHT), "--out", "run", "--calibration", BOARD, "--quiet", cwd=base)
    run = base / "run"
    cal = base / "calibrated.toml"
    shutil.copyfile(run / "rig.toml", cal)
    logs = {}
    for cam in ("top", "side"):
        logs[cam] = _rig("calibrate", "intrinsics", "--rig", str(cal), "--camera", cam, "--board", BOARD,
                         f"run/calibration/{cam}/*.png", cwd=base)
    truth = tomllib.loads((run / "calibration" / "truth.toml").read_text())
    pose = next(v["board_pose"] for v in truth["views"] if v["kind"] == "place")
    logs["place"] = _rig("calibrate", "place", "--rig", str(cal), "--board", BOARD, "--board-pose", pose,
                         "--camera", "top", "run/calibration/place/top.png", cwd=base)
    logs["relative"] = _rig("calibrate", "relative", "--rig", str(cal), "--board", BOARD, "--from",
                            "top:run/calibration/shared/top/*.png", "--to", "side:run/calibration/shared/side/*.png",
                            cwd=base)
    return {"base": base, "run": run, "cal": cal, "truth": truth, "logs": logs}


def test_calibrated_cameras_match_the_simulator(loop: dict[str, object]) -> None:
    cal = load_rig(loop["cal"])  # type: ignore[arg-type]
    truth = loop["truth"]
    for c in cal.cameras:
        t = Camera.from_dict(truth["cameras"][c.name])  # type: ignore[index]
        assert abs(c.K[0, 0] / t.K[0, 0] - 1) * 100 < FOCAL_TOL_PCT, c.name
        assert abs(c.K[1, 1] / t.K[1, 1] - 1) * 100 < FOCAL_TOL_PCT, c.name
        assert np.max(np.abs(c.K[:2, 2] - t.K[:2, 2])) < PRINCIPAL_TOL_PX, c.name
        assert rotation_angle_deg(c.R_ce @ t.R_ce.T) < ROTATION_TOL_DEG, c.name
        assert np.linalg.norm(c.center_e_m - t.center_e_m) * 1000 < CENTRE_TOL_MM, c.name
        assert not np.allclose(c.K, t.K)  # estimated, not copied
    logs = loop["logs"]
    out = logs["top"].stdout  # type: ignore[index]
    assert "reprojection RMS" in out and "fx =" in out and "(1σ)" in out
    assert "baseline" in logs["relative"].stdout  # type: ignore[index]


def test_other_tables_of_the_rig_file_are_kept(loop: dict[str, object]) -> None:
    run_t = tomllib.loads((loop["run"] / "rig.toml").read_text())  # type: ignore[operator]
    cal_t = tomllib.loads(Path(loop["cal"]).read_text())  # type: ignore[arg-type]
    for table in ("scenario", "imu", "model", "render", "run"):
        assert cal_t[table] == run_t[table], table
    assert cal_t["cameras"]["top"]["K"] != run_t["cameras"]["top"]["K"]


def _excess_deg(rms_deg: float, rms_true_deg: float) -> float:
    """The RMS the cameras add: √(rms² − rms_true²), 0 if the run is no worse than with the true cameras."""
    return float(np.sqrt(max(rms_deg**2 - rms_true_deg**2, 0.0)))


def test_vision_with_calibrated_cameras(loop: dict[str, object]) -> None:
    run, cal, base = loop["run"], loop["cal"], loop["base"]
    rms_true = _vision_rms(run, run / "rig.toml", "vision_true.csv")  # type: ignore[operator, arg-type]
    rms_cal = _vision_rms(run, cal, "vision_cal.csv")  # type: ignore[arg-type]
    assert _excess_deg(rms_cal, rms_true) <= CAMERA_ERROR_MAX_DEG, (rms_cal, rms_true)
    # negative control: the side camera turned by 0.1° about north must fail the same check (the vision
    # estimate is insensitive to focal length but not to the cameras' relative rotation)
    import cv2
    import tomli_w

    bad = Path(base) / "bad.toml"  # type: ignore[arg-type]
    data = tomllib.loads(Path(cal).read_text())  # type: ignore[arg-type]
    dR, _ = cv2.Rodrigues(np.array([np.radians(0.1), 0.0, 0.0]))
    side = data["cameras"]["side"]
    side["R_ce"] = (dR @ np.array(side["R_ce"])).tolist()
    side["t_ce_m"] = (dR @ np.array(side["t_ce_m"])).tolist()
    bad.write_text(tomli_w.dumps(data))
    rms_bad = _vision_rms(run, bad, "vision_bad.csv")  # type: ignore[arg-type]
    assert _excess_deg(rms_bad, rms_true) > CAMERA_ERROR_MAX_DEG, (rms_bad, rms_true)


def test_relative_keeps_pairs_in_step_when_a_photo_is_unreadable(loop: dict[str, object]) -> None:
    base, cal = Path(loop["base"]), Path(loop["cal"])  # type: ignore[arg-type]
    shared = base / "shared_copy"
    shutil.copytree(Path(loop["run"]) / "calibration" / "shared", shared)  # type: ignore[arg-type]
    (shared / "top" / "003.png").write_text("not an image")
    rig_copy = base / "copy.toml"
    shutil.copyfile(cal, rig_copy)
    proc = _rig("calibrate", "relative", "--rig", str(rig_copy), "--board", BOARD, "--from",
                "top:shared_copy/top/*.png", "--to", "side:shared_copy/side/*.png", cwd=base)
    assert "skipped pair shared_copy/top/003.png + shared_copy/side/003.png" in proc.stderr
    a, b = load_rig(cal).cameras[1], load_rig(rig_copy).cameras[1]
    assert rotation_angle_deg(a.R_ce @ b.R_ce.T) < ROTATION_TOL_DEG / 3  # the same pairs but one: same pose
    assert np.linalg.norm(a.center_e_m - b.center_e_m) * 1000 < CENTRE_TOL_MM / 3
