"""`rig calibrate` command line: printing a board, and every bad input as one clear error line (exit 2, no
traceback), with the rig file left untouched."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from vision.calibration import board_image, load_board

RIG = [sys.executable, "-c", "from services.cli import main; main()"]
BOARD = "charuco:5x4:0.04:0.03:DICT_4X4_50"


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RIG, *args], cwd=cwd, capture_output=True, text=True, timeout=120, check=False)


def _one_error(proc: subprocess.CompletedProcess[str], fragment: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in proc.stderr
    errors = [ln for ln in lines if ln.startswith("rig: error:")]
    assert len(errors) == 1, proc.stderr
    assert fragment in errors[0], errors[0]


def test_board_print_has_the_size_and_dpi(tmp_path: Path) -> None:
    proc = _run("calibrate", "board", "--board", "charuco:11x8:0.030:0.022:DICT_5X5_250", "--out", "b.png",
                "--dpi", "300", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    with Image.open(tmp_path / "b.png") as im:
        assert im.info["dpi"] == pytest.approx((300, 300), abs=0.01)
        px_per_square = round(0.030 / 0.0254 * 300)
        assert im.size == (12 * px_per_square, 9 * px_per_square)  # 11×8 squares + half a square each side
    img = cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_GRAYSCALE)
    from vision.calibration import detect_board

    assert detect_board(load_board("charuco:11x8:0.030:0.022:DICT_5X5_250"), img).n == 70
    assert "mm" in proc.stdout


def test_bad_inputs_are_one_line(tmp_path: Path) -> None:
    img, _ = board_image(load_board(BOARD), 60)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.copyMakeBorder(img, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255))
    (tmp_path / "broken.toml").write_text("[cameras\n")
    rig_ok = tmp_path / "rig.toml"
    rig_ok.write_text('[rig]\nname = "lab"\n')
    cases = [
        (("calibrate", "board", "--board", "chessboard:9x6", "--out", "x.png"), "fields"),
        (("calibrate", "board", "--board", BOARD, "--out", "x.jpg"), ".png"),
        (("calibrate", "intrinsics", "--rig", "r.toml", "--camera", "top", "--board", BOARD, "nothing*.png"),
         "no image file matches"),
        (("calibrate", "intrinsics", "--rig", "r.toml", "--camera", "top", "--board", BOARD, "a.png"),
         "usable view"),
        (("calibrate", "intrinsics", "--rig", "broken.toml", "--camera", "top", "--board", BOARD, *["a.png"] * 4),
         "not valid TOML"),
        (("calibrate", "place", "a.png", "--rig", "rig.toml", "--board", "chessboard:9x6:0.025",
          "--board-pose", "0,0,0,0,0,0", "--camera", "top"), "ChArUco"),
        (("calibrate", "place", "a.png", "--rig", "rig.toml", "--board", BOARD, "--board-pose", "0,0,0",
          "--camera", "top"), "ROLL,PITCH,YAW,N,E,D"),
        (("calibrate", "place", "a.png", "--rig", "rig.toml", "--board", BOARD, "--board-pose", "0,0,0,0,0,0",
          "--camera", "top"), "no intrinsics yet"),
        (("calibrate", "relative", "--rig", "rig.toml", "--board", BOARD, "--from", "top", "--to", "side:*.png"),
         "NAME:GLOB"),
        (("calibrate", "intrinsics", "--rig", "r.toml", "--camera", "front", "--board", BOARD, "a.png"),
         "the rig's cameras are top, side"),
        (("calibrate", "relative", "--rig", "rig.toml", "--board", BOARD, "--from", "top:*.png", "--to",
          "side:*.png"), "no intrinsics yet"),
    ]
    for args, fragment in cases:
        _one_error(_run(*args, cwd=tmp_path), fragment)
    assert not (tmp_path / "r.toml").exists()
    assert rig_ok.read_text() == '[rig]\nname = "lab"\n'
    assert (tmp_path / "broken.toml").read_text() == "[cameras\n"


def test_writer_keeps_other_tables_and_rejects_unknown_cameras(tmp_path: Path) -> None:
    from fusion.errors import RigInputError
    from services.io.calibration import update_rig_camera

    rig = tmp_path / "rig.toml"
    rig.write_text('[rig]\nname = "lab"\n\n[zenoh]\nmode = "client"\n')
    K = [[1000.0, 0.0, 639.5], [0.0, 1000.0, 511.5], [0.0, 0.0, 1.0]]
    upd = update_rig_camera(rig, "top", {"K": K, "dist": [0.0] * 5, "width": 1280, "height": 1024})
    assert not upd.created and "side" in upd.incomplete
    data = tomllib.loads(rig.read_text())
    assert data["rig"] == {"name": "lab"} and data["zenoh"] == {"mode": "client"}
    assert data["cameras"]["top"]["K"] == K
    assert "K = [[1000.0, 0.0, 639.5], [0.0, 1000.0, 511.5], [0.0, 0.0, 1.0]]" in rig.read_text()  # one line
    before = rig.read_text()
    with pytest.raises(RigInputError, match="cameras are top, side"):
        update_rig_camera(rig, "front", {"K": K})
    with pytest.raises(RigInputError, match="K"):
        update_rig_camera(rig, "top", {"K": [[1.0, 2.0], [3.0, 4.0]]})
    assert rig.read_text() == before
    # once both cameras are complete the file must load as a rig
    pose = {"R_ce": np.eye(3).tolist(), "t_ce_m": [0.0, 0.0, 3.0]}
    update_rig_camera(rig, "top", pose)
    side = {"K": K, "dist": [0.0] * 5, "width": 1280, "height": 1024,
            "R_ce": [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]], "t_ce_m": [0.0, 0.0, 3.0]}
    assert update_rig_camera(rig, "side", side).incomplete == ""
    from services.rigfile import load_rig

    cfg = load_rig(rig)
    assert cfg.name == "lab" and cfg.cameras[1].K[0, 0] == 1000.0
