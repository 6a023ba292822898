"""Board detection in one grey image, with sub-pixel corner refinement.

* Chessboard: ``cv2.findChessboardCorners`` (adaptive threshold, normalised image, fast check) — the whole
  board must be visible; then ``cv2.cornerSubPix`` with a window of ≈ 0.35 of the smallest corner spacing
  (never reaching a neighbouring corner).
* ChArUco: ``cv2.aruco.CharucoDetector.detectBoard`` (markers, then the chessboard corners between them,
  interpolated with the markers' homographies and refined by OpenCV), a second ``cornerSubPix`` pass with a
  window inside the white margin between corner and markers (where that margin is ≥ 4 px), and
  ``CharucoBoard.matchImagePoints`` for the object points. A partial board is fine as long as enough corners
  are found.

A view that cannot be used (no board, too few corners, corners on one line, a board so blurred that the
refinement does not converge) gives a :class:`Detection` with ``ok = False`` and the reason; never an
exception, so that callers skip it with a message naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vision.calibration.boards import Board

__all__ = ["MIN_CORNERS", "Detection", "detect_board", "failed_detection"]

FloatArray = NDArray[np.float64]

MIN_CORNERS = 8
"""Fewest corners a usable view has (``calibrateCamera`` needs 4; 8 keeps a view's pose well conditioned)."""
_MIN_SPREAD = 0.15
"""Smallest ratio of the second to the first singular value of the detected corners' board positions
(corners along one line or in a sliver do not constrain a view)."""
_MAX_REFINE_SHIFT_PX = 2.0
"""A corner that ``cornerSubPix`` moves further than this from the detector's estimate is not a corner (a
blurred or saturated board); the view is rejected."""
_MIN_HALF_WINDOW_PX = 4
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 60, 1e-4)


@dataclass(frozen=True)
class Detection:
    """The board corners found in one image.

    Attributes:
        ok: True if the view can be used.
        reason: why not (empty if ok).
        ids: (N,) int corner ids (indices into :attr:`Board.corners_board_m`).
        image_points_px: (N, 2) refined pixel positions (OpenCV pixel centres at integers).
        object_points_m: (N, 3) the same corners in the board frame, m.
        image_size: (width, height) of the image, px.
    """

    ok: bool
    reason: str
    ids: NDArray[np.int32]
    image_points_px: FloatArray
    object_points_m: FloatArray
    image_size: tuple[int, int]

    @property
    def n(self) -> int:
        """Number of corners."""
        return len(self.ids)


def _fail(reason: str, size: tuple[int, int]) -> Detection:
    return Detection(False, reason, np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros((0, 3)), size)


def failed_detection(reason: str) -> Detection:
    """An unusable view with ``reason`` (e.g. a file that is not an image), for callers that keep views in order."""
    return _fail(reason, (0, 0))


def _refine_half_window(board: Board, spacing_px: float) -> int:
    """Half size (px) of the ``cornerSubPix`` window: ≈ 0.35 of the corner spacing for a chessboard; inside the
    white margin between a ChArUco corner and the nearest marker (a marker edge in the window biases it)."""
    if board.kind == "chessboard":
        return int(np.clip(0.35 * spacing_px, 2, 11))
    margin_px = spacing_px * (board.square_m - board.marker_m) / (2.0 * board.square_m)
    return int(min(11, 0.9 * margin_px))


def _refine(gray: NDArray[np.uint8], corners_px: FloatArray, half: int) -> FloatArray:
    pts = np.ascontiguousarray(corners_px.reshape(-1, 1, 2), dtype=np.float32)
    cv2.cornerSubPix(gray, pts, (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _spacing_px(board: Board, ids: NDArray[np.int32], uv: FloatArray) -> float:
    """Smallest image distance between corners that are neighbours on the board."""
    obj = board.corners_board_m[ids]
    best = np.inf
    for i in range(len(ids)):
        d_obj = np.linalg.norm(obj - obj[i], axis=1)
        near = np.abs(d_obj - board.square_m) < 1e-6 * board.square_m + 1e-9
        if np.any(near):
            best = min(best, float(np.min(np.linalg.norm(uv[near] - uv[i], axis=1))))
    return best if np.isfinite(best) else 10.0


def _charuco_detector(board: Board) -> Any:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    charuco_params = cv2.aruco.CharucoParameters()
    charuco_params.minMarkers = 1
    return cv2.aruco.CharucoDetector(board.cv_board(), charuco_params, params)


def detect_board(board: Board, image: NDArray[np.uint8]) -> Detection:
    """Find ``board`` in a grey (H, W) uint8 ``image`` (a colour image is converted)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    if img.dtype != np.uint8 or img.ndim != 2:
        return _fail(f"not an 8-bit image (dtype {img.dtype}, shape {img.shape})", (0, 0))
    gray = np.ascontiguousarray(img)
    size = (int(gray.shape[1]), int(gray.shape[0]))
    if board.kind == "chessboard":
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
        if not found or corners is None:
            return _fail(f"no complete {board.cols}×{board.rows} chessboard found (blurred, partly outside the "
                         "image or hidden?)", size)
        ids = np.arange(board.n_corners, dtype=np.int32)
        raw = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    else:
        ch_corners, ch_ids, _marker_corners, marker_ids = _charuco_detector(board).detectBoard(gray)
        n_markers = 0 if marker_ids is None else len(marker_ids)
        if ch_ids is None or len(ch_ids) == 0:
            if n_markers:
                return _fail(f"{n_markers} marker(s) decoded but no board corner between them: not this board's "
                             f"layout (check COLSxROWS and the :legacy flag of {board.spec})", size)
            return _fail("no ChArUco marker decoded (blurred, too small, overexposed or not in view?)", size)
        ids = np.asarray(ch_ids, dtype=np.int32).reshape(-1)
        raw = np.asarray(ch_corners, dtype=np.float64).reshape(-1, 2)
    if len(ids) < MIN_CORNERS:
        return _fail(f"only {len(ids)} corner(s) found (a usable view has >= {MIN_CORNERS}; partial board?)", size)
    half = _refine_half_window(board, _spacing_px(board, ids, raw))
    # ChArUco corners come refined by the detector already (its window avoids the markers); a second pass only
    # where the margin leaves room for a window of useful size
    refined = _refine(gray, raw, half) if half >= _MIN_HALF_WINDOW_PX else raw
    shift = np.linalg.norm(refined - raw, axis=1)
    if float(np.max(shift)) > _MAX_REFINE_SHIFT_PX:
        return _fail(f"sub-pixel refinement moved a corner {float(np.max(shift)):.1f} px (blurred or "
                     "overexposed board)", size)
    if board.kind == "charuco":
        obj, img_pts = board.cv_board().matchImagePoints(refined.reshape(-1, 1, 2).astype(np.float32),
                                                         ids.reshape(-1, 1))
        obj_m = np.asarray(obj, dtype=np.float64).reshape(-1, 3)
        refined = np.asarray(img_pts, dtype=np.float64).reshape(-1, 2)
    else:
        obj_m = board.corners_board_m[ids]
    centred = obj_m[:, :2] - obj_m[:, :2].mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] <= 0 or sv[1] / sv[0] < _MIN_SPREAD:
        return _fail(f"the {len(ids)} corners found lie almost on one line (partial board?)", size)
    return Detection(True, "", ids, refined, obj_m, size)
