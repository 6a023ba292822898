"""Calibration boards and detection on synthetic board images (exact homographies, no renderer): spec strings
and board files, sub-pixel corner accuracy, the ChArUco legacy layout, partial and blurred boards skipped
with a reason, coverage, and photo-like degradation."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion.errors import RigInputError
from vision.calibration import (
    PhotoSettings,
    board_image,
    calibrate_intrinsics,
    coverage_image,
    detect_board,
    load_board,
    parse_board_spec,
    realistic_photo,
)
from vision.calibration.detect import Detection

CORNER_TOL_PX = {"chessboard": 0.08, "charuco": 0.25}
"""Largest corner error on a clean, homography-warped board with ~35 px squares. ChArUco corners sit 4 px from
the markers here, too close for a second refinement window, so OpenCV's own refinement (~0.1 px RMS) stands."""
PX_PER_SQUARE = 40
MARGIN_PX = 30


def _warped(spec: str, H: np.ndarray, size: tuple[int, int] = (800, 600)) -> tuple[np.ndarray, np.ndarray, object]:
    """Board image warped by homography H (board-image px → output px), anti-aliased by 4× supersampling;
    returns (image, true corner pixels (n_corners, 2), board)."""
    board = load_board(spec)
    img, margin = board_image(board, PX_PER_SQUARE, margin_squares=0.75)
    s = 4
    S = np.diag([s, s, 1.0])
    # pixel centres: output pixel (u, v) of the big image covers [s*u - 0.5, ...]; map centres consistently
    A = np.array([[1, 0, (s - 1) / 2], [0, 1, (s - 1) / 2], [0, 0, 1.0]])
    big = cv2.warpPerspective(img, A @ S @ H, (size[0] * s, size[1] * s), flags=cv2.INTER_LINEAR,
                              borderValue=200)
    out = cv2.resize(big, size, interpolation=cv2.INTER_AREA)
    ox, oy = board.squares_origin_m
    m_to_px = PX_PER_SQUARE / board.square_m
    xy = board.corners_board_m[:, :2]
    # board-image pixel centre coordinates of the corners: edges at integer boundaries → centre coords - 0.5
    src = np.column_stack([(xy[:, 0] - ox) * m_to_px + margin - 0.5, (xy[:, 1] - oy) * m_to_px + margin - 0.5])
    dst = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(-1, 2)
    return out, dst, board


H_TILT = np.array([[0.9, 0.12, 60.0], [-0.05, 0.85, 50.0], [1.5e-4, -1.0e-4, 1.0]])


@pytest.mark.parametrize("spec", ["chessboard:9x6:0.025", "charuco:9x7:0.03:0.022:DICT_5X5_250"])
def test_corners_sub_pixel_on_a_tilted_board(spec: str) -> None:
    img, truth, board = _warped(spec, H_TILT)
    det = detect_board(board, img)  # type: ignore[arg-type]
    assert det.ok, det.reason
    err = det.image_points_px - truth[det.ids]
    assert det.n >= 0.9 * len(truth)
    tol = CORNER_TOL_PX[board.kind]  # type: ignore[attr-defined]
    assert np.max(np.linalg.norm(err, axis=1)) < tol
    assert np.sqrt(np.mean(err ** 2)) < tol / 2
    # negative control: the pixel-centre convention matters at this tolerance
    assert np.max(np.linalg.norm(err + 0.5, axis=1)) > tol


def test_spec_strings_and_board_file(tmp_path: Path) -> None:
    b = parse_board_spec("charuco:11x8:0.030:0.022:DICT_5X5_250")
    assert (b.kind, b.cols, b.rows, b.square_m, b.marker_m, b.dictionary, b.legacy) == (
        "charuco", 11, 8, 0.03, 0.022, "DICT_5X5_250", False)
    assert parse_board_spec(b.spec) == b
    assert b.n_corners == 70 and b.size_m == pytest.approx((0.33, 0.24))
    c = parse_board_spec("chessboard:9x6:0.025")
    assert c.n_corners == 54 and c.squares == (10, 7)
    assert load_board("charuco:5x4:0.04:0.03:dict_4x4_50:legacy").legacy
    f = tmp_path / "board.toml"
    f.write_text('[board]\nkind = "charuco"\ncols = 11\nrows = 8\nsquare_m = 0.030\nmarker_m = 0.022\n'
                 'dictionary = "DICT_5X5_250"\n')
    assert load_board(str(f)) == b


@pytest.mark.parametrize(("spec", "fragment"), [
    ("foo", "expected chessboard:"),
    ("chessboard:9x6", "fields"),
    ("chessboard:9by6:0.025", "COLSxROWS"),
    ("chessboard:9x6:abc", "not a number"),
    ("chessboard:1x6:0.025", "inner corners"),
    ("charuco:11x8:0.03:0.04:DICT_5X5_250", "marker"),
    ("charuco:11x8:0.03:0.022:DICT_NOPE", "dictionary"),
    ("charuco:20x20:0.03:0.022:DICT_4X4_50", "needs 200 markers"),
    ("charuco:11x8:0.03:0.022:DICT_5X5_250:old", "legacy"),
])
def test_bad_specs_are_one_clear_error(spec: str, fragment: str) -> None:
    with pytest.raises(RigInputError, match=fragment) as exc:
        load_board(spec)
    assert "\n" not in str(exc.value)


def test_board_file_errors(tmp_path: Path) -> None:
    f = tmp_path / "b.toml"
    f.write_text('[board]\nkind = "chessboard"\ncols = 9\nrows = 6\nsquare = 0.02\n')
    with pytest.raises(RigInputError, match="unknown key"):
        load_board(str(f))
    with pytest.raises(RigInputError, match="not found"):
        load_board(str(tmp_path / "missing.toml"))


def test_legacy_layout_needs_the_legacy_flag() -> None:
    legacy = load_board("charuco:5x4:0.04:0.03:DICT_4X4_50:legacy")
    modern = load_board("charuco:5x4:0.04:0.03:DICT_4X4_50")
    img, _ = board_image(legacy, 60)
    img = cv2.copyMakeBorder(img, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255)
    assert detect_board(legacy, img).ok
    wrong = detect_board(modern, img)
    assert not wrong.ok and "legacy" in wrong.reason


@pytest.mark.parametrize("spec", ["chessboard:9x6:0.025", "charuco:9x7:0.03:0.022:DICT_5X5_250"])
def test_blurred_and_partial_boards_are_skipped_with_a_reason(spec: str) -> None:
    img, _, board = _warped(spec, H_TILT)
    blurred = cv2.GaussianBlur(img, (0, 0), 9.0)
    det = detect_board(board, blurred)  # type: ignore[arg-type]
    assert not det.ok and det.reason and det.n == 0
    partial = img.copy()
    partial[:, 150:] = 200  # all but a strip of the board hidden
    det = detect_board(board, partial)  # type: ignore[arg-type]
    assert not det.ok and det.reason
    noise = np.random.default_rng(1).integers(0, 255, (300, 400), dtype=np.uint8)
    assert not detect_board(board, noise).ok  # type: ignore[arg-type]


K_TEST = np.array([[700.0, 0.0, 399.5], [0.0, 700.0, 299.5], [0.0, 0.0, 1.0]])


def _pose_homography(spec: str, rvec: np.ndarray, t_m: np.ndarray) -> np.ndarray:
    """Board-image px → pixels of the pinhole K_TEST with the board at (rvec, t_m) in the camera."""
    board = load_board(spec)
    margin = round(0.75 * PX_PER_SQUARE)
    m2p = PX_PER_SQUARE / board.square_m
    ox, oy = board.squares_origin_m
    M = np.array([[m2p, 0, margin - 0.5 - ox * m2p], [0, m2p, margin - 0.5 - oy * m2p], [0, 0, 1.0]])
    R, _ = cv2.Rodrigues(rvec)
    G = K_TEST @ np.column_stack([R[:, 0], R[:, 1], t_m])
    return G @ np.linalg.inv(M)


def _views(spec: str, n: int, corner_only: bool = False) -> list[tuple[str, Detection]]:
    """Views of the board by the pinhole K_TEST (no distortion), tilted up to ~35°, spread over the image
    (or all near its top-left corner)."""
    rng = np.random.default_rng(3)
    out = []
    for i in range(n):
        rvec = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3)])
        x, y = (-0.22, -0.17) if corner_only else (rng.uniform(-0.25, 0.1), rng.uniform(-0.2, 0.05))
        img, _, board = _warped(spec, _pose_homography(spec, rvec, np.array([x, y, 0.6])))
        det = detect_board(board, img)  # type: ignore[arg-type]
        if det.ok:
            out.append((f"view{i}.png", det))
    return out


def test_coverage_warning_when_corners_stay_in_one_part_of_the_image() -> None:
    spread = calibrate_intrinsics(_views("chessboard:6x5:0.025", 8))
    corner = calibrate_intrinsics(_views("chessboard:6x5:0.025", 8, corner_only=True))
    assert spread.coverage > corner.coverage
    assert not corner.coverage_ok
    pic = coverage_image([d for _, d in _views("chessboard:6x5:0.025", 2)], 800, 600)
    assert pic.shape == (300, 400, 3) and pic.dtype == np.uint8
    assert len(spread.sigma) == 9 and np.all(spread.sigma > 0)
    assert all(v.rms_px < 0.2 for v in spread.views)
    assert spread.K[0, 0] == pytest.approx(K_TEST[0, 0], rel=0.01)


def test_outlier_view_is_dropped_by_name() -> None:
    views = _views("chessboard:6x5:0.025", 8)
    _, det = views[2]
    bad = Detection(True, "", det.ids, det.image_points_px + np.random.default_rng(0).normal(0, 3.0, (det.n, 2)),
                    det.object_points_m, det.image_size)
    res = calibrate_intrinsics([*views[:2], ("shaky.png", bad), *views[3:]])
    assert len(views) >= 7
    assert [v.label for v in res.dropped] == ["shaky.png"]
    assert "shaky.png" not in {v.label for v in res.views}


def test_realistic_photo_changes_the_image_but_keeps_the_corners() -> None:
    img, truth, board = _warped("charuco:9x7:0.03:0.022:DICT_5X5_250", H_TILT)
    photo = realistic_photo(img, PhotoSettings(), seed=4)
    assert photo.shape == img.shape and photo.dtype == np.uint8
    diff = np.abs(photo.astype(int) - img.astype(int))
    assert diff.mean() > 3.0  # vignetting, light, noise, JPEG changed it
    assert int(photo[0, 0]) < int(img[0, 0])  # a corner of the frame is darker (vignetting)
    det = detect_board(board, photo)  # type: ignore[arg-type]
    assert det.ok, det.reason
    assert np.sqrt(np.mean((det.image_points_px - truth[det.ids]) ** 2)) < 0.25
    with pytest.raises(RigInputError, match="jpeg_quality"):
        PhotoSettings(jpeg_quality=101)
