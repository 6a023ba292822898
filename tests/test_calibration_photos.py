"""Calibration on photo-like board images: a stronger ("real") lens, defocus, uneven light, vignetting,
sensor noise and JPEG files; a blurred and a partial board among them are skipped with a message naming the
file, never a traceback."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.calibration import PhotoSettings, load_board, realistic_photo
from vision.camera import Camera, default_cameras
from vision.sim.boards import calibration_views, render_views

RIG = [sys.executable, "-c", "from services.cli import main; main()"]
BOARD = "charuco:10x8:0.07:0.052:DICT_5X5_250"
LENS_DIST = (-0.12, 0.06, 4e-4, -3e-4, 0.0)
"""A stronger barrel lens than the simulator's default, with a little decentring."""
N_VIEWS = 16
FOCAL_TOL_PCT = 0.3
PRINCIPAL_TOL_PX = 2.0
K1_TOL = 0.01


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Camera]:
    out = tmp_path_factory.mktemp("photos")
    top, _ = default_cameras(640, 512, dist=LENS_DIST)
    board = load_board(BOARD)
    views = calibration_views([top], board, seed=5, n_dedicated=N_VIEWS, n_shared=0)
    views = [v for v in views if v.kind == "dedicated"]
    rng = np.random.default_rng(8)
    for view, images in render_views([top], board, views, seed=5):
        st = PhotoSettings(defocus_sigma_px=float(rng.uniform(0.4, 1.2)), vignetting=float(rng.uniform(0.2, 0.5)),
                           light_gradient=float(rng.uniform(0.1, 0.4)), light_angle_deg=float(rng.uniform(0, 360)),
                           jpeg_quality=int(rng.integers(75, 95)))
        photo = realistic_photo(images["top"], st, seed=view.index)
        cv2.imwrite(str(out / f"img_{view.index:02d}.jpg"), photo, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if view.index == 0:
            blurred = realistic_photo(images["top"], PhotoSettings(defocus_sigma_px=7.0, motion_blur_px=15.0), 1)
            cv2.imwrite(str(out / "img_blurred.jpg"), blurred)
            partial = photo.copy()
            partial[:, 40:] = int(np.median(photo))  # the board all but out of the frame
            cv2.imwrite(str(out / "img_partial.jpg"), partial)
    (out / "img_notes.jpg").write_text("not an image")
    return out, top


def test_intrinsics_from_photos(photos: tuple[Path, Camera]) -> None:
    folder, truth = photos
    rig_file = folder / "new_rig.toml"
    proc = subprocess.run([*RIG, "calibrate", "intrinsics", "--rig", str(rig_file), "--camera", "top", "--board",
                           BOARD, str(folder / "img_*.jpg")], capture_output=True, text=True, timeout=300,
                          check=False)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    for name in ("img_blurred.jpg", "img_partial.jpg", "img_notes.jpg"):
        lines = [ln for ln in proc.stderr.splitlines() if name in ln]
        assert lines and "skipped" in lines[0], (name, proc.stderr)
    cam = tomllib.loads(rig_file.read_text())["cameras"]["top"]
    K = np.array(cam["K"])
    assert abs(K[0, 0] / truth.K[0, 0] - 1) * 100 < FOCAL_TOL_PCT
    assert abs(K[1, 1] / truth.K[1, 1] - 1) * 100 < FOCAL_TOL_PCT
    assert np.max(np.abs(K[:2, 2] - truth.K[:2, 2])) < PRINCIPAL_TOL_PX
    assert abs(cam["dist"][0] - LENS_DIST[0]) < K1_TOL
    assert (cam["width"], cam["height"]) == (640, 512)
    # a new rig file without poses: written, and the report says what is still missing
    assert "not complete yet" in proc.stdout and "R_ce" in proc.stdout

