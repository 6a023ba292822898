"""Calibration boards: spec strings and board TOML files, board geometry, printable images.

Two kinds, named as in OpenCV:

* ``chessboard:COLSxROWS:SQUARE_M`` — COLS × ROWS *inner* corners (OpenCV's ``patternSize``), squares of
  SQUARE_M metres; e.g. ``chessboard:9x6:0.025``.
* ``charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT[:legacy]`` — COLS × ROWS *squares*, ArUco markers of MARKER_M
  metres from dictionary DICT (``DICT_4X4_50`` … ``DICT_APRILTAG_36h11``), OpenCV ≥ 4.7 ``cv2.aruco.CharucoBoard``;
  e.g. ``charuco:11x8:0.030:0.022:DICT_5X5_250``. Add ``:legacy`` for boards printed by OpenCV < 4.6 (or
  other tools) with an even number of rows, whose first row starts with a marker instead of a black square
  (``CharucoBoard.setLegacyPattern``).

A board TOML holds the same in a ``[board]`` table::

    [board]
    kind = "charuco"          # or "chessboard"
    cols = 11                 # squares (charuco) / inner corners (chessboard)
    rows = 8
    square_m = 0.030
    marker_m = 0.022          # charuco only
    dictionary = "DICT_5X5_250"  # charuco only
    legacy = false            # charuco only

Board frame (the frame of :attr:`Board.corners_board_m` and of a ``--board-pose``): z = 0 on the printed face,
x to the right along the top row of the printed image, y down along its left column, z = x × y into the
board (away from a viewer of the printed face). Origin: the first inner corner (chessboard) or the outer
top-left corner of the squares (charuco), as OpenCV's object points.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError

__all__ = ["ARUCO_DICTIONARIES", "Board", "board_image", "load_board", "parse_board_spec"]

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

ARUCO_DICTIONARIES: tuple[str, ...] = tuple(
    sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int)))
"""Names accepted for a ChArUco board's dictionary (cv2.aruco.DICT_*)."""

_KINDS = ("chessboard", "charuco")
_MAX_CORNERS_PER_SIDE = 100


@dataclass(frozen=True)
class Board:
    """A planar calibration board (see the module docstring for the board frame).

    Attributes:
        kind: ``"chessboard"`` or ``"charuco"``.
        cols, rows: inner corners (chessboard) or squares (charuco) along x and y.
        square_m: side of one square, m.
        marker_m: side of one ArUco marker, m (charuco; 0 for a chessboard).
        dictionary: ArUco dictionary name (charuco; "" for a chessboard).
        legacy: charuco legacy layout (OpenCV < 4.6 boards with an even number of rows).
    """

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float = 0.0
    dictionary: str = ""
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise RigInputError(f"board kind {self.kind!r}: expected one of {', '.join(_KINDS)}")
        lo = 2 if self.kind == "chessboard" else 3
        for name in ("cols", "rows"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= _MAX_CORNERS_PER_SIDE:
                what = "inner corners" if self.kind == "chessboard" else "squares"
                raise RigInputError(f"board {name}: expected {lo}..{_MAX_CORNERS_PER_SIDE} {what}, got {v!r}")
        if not (isinstance(self.square_m, int | float) and math.isfinite(self.square_m)
                and 1e-3 <= self.square_m <= 1.0):
            raise RigInputError(f"board square size: expected 0.001..1 m, got {self.square_m!r}")
        if self.kind == "charuco":
            if not (isinstance(self.marker_m, int | float) and math.isfinite(self.marker_m)
                    and 0 < self.marker_m < self.square_m):
                raise RigInputError(f"board marker size: expected 0 < marker < square ({self.square_m:g} m), "
                                    f"got {self.marker_m!r}")
            if self.dictionary not in ARUCO_DICTIONARIES:
                raise RigInputError(f"board dictionary {self.dictionary!r}: expected one of cv2.aruco's DICT_* "
                                    "(e.g. DICT_4X4_50, DICT_5X5_250, DICT_6X6_250, DICT_APRILTAG_36h11)")
            markers = (self.cols * self.rows) // 2
            size = int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0])
            if markers > size:
                raise RigInputError(f"board {self.spec}: needs {markers} markers, dictionary {self.dictionary} "
                                    f"has {size}")
        elif self.marker_m or self.dictionary or self.legacy:
            raise RigInputError("board: a chessboard takes no marker size, dictionary or legacy flag")

    # --- geometry -------------------------------------------------------------------------------------------

    @property
    def spec(self) -> str:
        """The spec string of this board (parse_board_spec(board.spec) == board)."""
        if self.kind == "chessboard":
            return f"chessboard:{self.cols}x{self.rows}:{self.square_m:g}"
        tail = ":legacy" if self.legacy else ""
        return f"charuco:{self.cols}x{self.rows}:{self.square_m:g}:{self.marker_m:g}:{self.dictionary}{tail}"

    @property
    def squares(self) -> tuple[int, int]:
        """Squares along x and y (a chessboard has one more than its inner corners)."""
        return (self.cols + 1, self.rows + 1) if self.kind == "chessboard" else (self.cols, self.rows)

    @property
    def size_m(self) -> tuple[float, float]:
        """Extent of the squares (width along x, height along y), m."""
        sx, sy = self.squares
        return sx * self.square_m, sy * self.square_m

    @property
    def squares_origin_m(self) -> tuple[float, float]:
        """Board-frame (x, y) of the outer top-left corner of the squares, m."""
        return (-self.square_m, -self.square_m) if self.kind == "chessboard" else (0.0, 0.0)

    @property
    def n_corners(self) -> int:
        """Number of inner (chessboard) corners the board has."""
        sx, sy = self.squares
        return (sx - 1) * (sy - 1)

    @property
    def corners_board_m(self) -> FloatArray:
        """(n_corners, 3) board-frame corner positions, m, indexed by corner id (OpenCV's order: row by row)."""
        if self.kind == "charuco":
            return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        jj, ii = np.mgrid[0:self.rows, 0:self.cols]
        return np.column_stack([ii.ravel() * self.square_m, jj.ravel() * self.square_m,
                                np.zeros(ii.size)]).astype(np.float64)

    def cv_board(self) -> Any:
        """The ``cv2.aruco.CharucoBoard`` of a ChArUco board (legacy layout applied)."""
        if self.kind != "charuco":
            raise RigInputError(f"board {self.spec}: not a ChArUco board")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), float(self.square_m), float(self.marker_m), dictionary)
        board.setLegacyPattern(bool(self.legacy))
        return board

    @property
    def pose_unique(self) -> bool:
        """True if a detection fixes the board's orientation (ChArUco ids); a chessboard's corner order is
        ambiguous under a half turn, so it cannot place a camera."""
        return self.kind == "charuco"


_SPEC_RE = re.compile(r"^(\d+)x(\d+)$")


def _positive(text: str, what: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise RigInputError(f"board {spec!r}: {what} {text!r} is not a number (metres)") from None
    return v


def parse_board_spec(spec: str) -> Board:
    """A :class:`Board` from ``chessboard:COLSxROWS:SQUARE_M`` or
    ``charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT[:legacy]``; one clear RigInputError otherwise."""
    parts = spec.strip().split(":")
    kind = parts[0].lower()
    usage = ("expected chessboard:COLSxROWS:SQUARE_M (inner corners) or "
             "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT[:legacy] (squares), or a board .toml file")
    if kind not in _KINDS:
        raise RigInputError(f"board {spec!r}: {usage}")
    n_fields = "3 fields" if kind == "chessboard" else "5 or 6 fields"
    if (kind == "chessboard" and len(parts) != 3) or (kind == "charuco" and len(parts) not in (5, 6)):
        raise RigInputError(f"board {spec!r}: {len(parts)} field(s), {usage} ({n_fields})")
    m = _SPEC_RE.match(parts[1].lower())
    if m is None:
        raise RigInputError(f"board {spec!r}: size {parts[1]!r} is not COLSxROWS (e.g. 9x6)")
    cols, rows = int(m.group(1)), int(m.group(2))
    square = _positive(parts[2], "square size", spec)
    try:
        if kind == "chessboard":
            return Board("chessboard", cols, rows, square)
        marker = _positive(parts[3], "marker size", spec)
        legacy = False
        if len(parts) == 6:
            if parts[5].lower() != "legacy":
                raise RigInputError(f"last field {parts[5]!r}: expected 'legacy' or nothing")
            legacy = True
        return Board("charuco", cols, rows, square, marker, _dictionary_name(parts[4]),
                     legacy)
    except RigInputError as exc:
        raise RigInputError(f"board {spec!r}: {exc}") from None


def _dictionary_name(name: str) -> str:
    """Accept dictionary names case-insensitively (``dict_5x5_250``, ``DICT_APRILTAG_36h11``)."""
    for known in ARUCO_DICTIONARIES:
        if known.lower() == name.lower():
            return known
    return name


def load_board(text_or_path: str) -> Board:
    """``--board``: a spec string or a board TOML file (``[board]`` table; see the module docstring)."""
    if text_or_path.lower().endswith(".toml") or (":" not in text_or_path and Path(text_or_path).exists()):
        p = Path(text_or_path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise RigInputError(f"--board {text_or_path}: file not found") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise RigInputError(f"{p}: not valid TOML: {exc}") from None
        t = data.get("board")
        if not isinstance(t, dict):
            raise RigInputError(f"{p}: expected a [board] table")
        allowed = ("kind", "cols", "rows", "square_m", "marker_m", "dictionary", "legacy")
        unknown = sorted(set(t) - set(allowed))
        if unknown:
            raise RigInputError(f"{p} [board]: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(allowed)})")
        missing = [k for k in ("kind", "cols", "rows", "square_m") if k not in t]
        if missing:
            raise RigInputError(f"{p} [board]: missing key(s) {', '.join(missing)}")
        try:
            return Board(str(t["kind"]), t["cols"], t["rows"], t["square_m"], t.get("marker_m", 0.0),
                         _dictionary_name(str(t.get("dictionary", ""))), t.get("legacy", False))
        except RigInputError as exc:
            raise RigInputError(f"{p} [board]: {exc}") from None
    return parse_board_spec(text_or_path)


def board_image(board: Board, px_per_square: int, margin_squares: float = 0.5) -> tuple[U8Array, float]:
    """The printable board as an 8-bit grey image and its scale.

    Args:
        board: the board.
        px_per_square: pixels per square (an integer, so square edges fall on pixel boundaries).
        margin_squares: white margin around the squares, in squares.

    Returns:
        (image (H, W) uint8, with the squares' outer top-left corner at pixel boundary (m, m), m = margin px),
        margin in pixels (float, = round(margin_squares · px_per_square)).
    """
    if not isinstance(px_per_square, int) or px_per_square < 8:
        raise RigInputError(f"board image: expected >= 8 pixels per square, got {px_per_square!r}")
    sx, sy = board.squares
    margin = round(margin_squares * px_per_square)
    w, h = sx * px_per_square, sy * px_per_square
    if max(w, h) + 2 * margin > 30000:
        raise RigInputError(f"board image: {w + 2 * margin}×{h + 2 * margin} px is too large (lower --dpi)")
    if board.kind == "charuco":
        inner = np.asarray(board.cv_board().generateImage((w, h), marginSize=0, borderBits=1), dtype=np.uint8)
    else:
        jj, ii = np.mgrid[0:sy, 0:sx]
        cells = np.where((ii + jj) % 2 == 0, 0, 255).astype(np.uint8)  # top-left square black
        inner = np.kron(cells, np.ones((px_per_square, px_per_square), dtype=np.uint8))
    out = np.full((h + 2 * margin, w + 2 * margin), 255, dtype=np.uint8)
    out[margin:margin + h, margin:margin + w] = inner
    return out, float(margin)
