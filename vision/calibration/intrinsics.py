"""One camera's intrinsics from board views: ``cv2.calibrateCamera`` with outlier views dropped, 1σ of every
parameter, and how well the corners cover the image.

Model: OpenCV's pinhole with ``dist = (k1, k2, p1, p2, k3)`` (all five estimated by default), zero skew, pixel
centres at integer coordinates. Per view, the reprojection RMS (px) is reported; a view whose RMS exceeds
``max(outlier_factor × median, outlier_floor_px)`` is dropped (by name) and the camera calibrated again, until
none is. The 1σ of (fx, fy, cx, cy, k1, k2, p1, p2, k3) are OpenCV's ``stdDeviationsIntrinsics`` (from the
Gauss-Newton covariance scaled by the residual variance).

Coverage: the image is divided into :data:`COVERAGE_GRID` cells; a cell is covered when any corner of any
kept view falls in it. Corners that never reach the image edges leave the distortion there extrapolated, so
below ``min_coverage`` :attr:`IntrinsicsResult.coverage_ok` is False (the command line warns and writes the
coverage picture, :func:`coverage_image`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError
from vision.calibration.detect import Detection

__all__ = ["COVERAGE_GRID", "IntrinsicsResult", "IntrinsicsSettings", "ViewError", "calibrate_intrinsics",
           "corners_image", "coverage_image"]

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

_cv: Any = cv2  # OpenCV's stubs reject lists of float32 arrays that it accepts

COVERAGE_GRID = (8, 6)
"""(columns, rows) of coverage cells over the image."""
PARAM_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class IntrinsicsSettings:
    """Settings of :func:`calibrate_intrinsics`.

    Attributes:
        fix_k3: estimate only k1, k2, p1, p2 (k3 = 0), for short lenses with few views.
        fix_tangential: p1 = p2 = 0.
        outlier_factor: a view is an outlier above this multiple of the median view RMS ...
        outlier_floor_px: ... and above this RMS (px), so that a set of excellent views keeps its spread.
        min_views: fewest views to calibrate from (after dropping outliers).
        min_coverage: fraction of coverage cells below which the coverage is reported as poor.
    """

    fix_k3: bool = False
    fix_tangential: bool = False
    outlier_factor: float = 3.0
    outlier_floor_px: float = 0.5
    min_views: int = 4
    min_coverage: float = 0.6

    def __post_init__(self) -> None:
        if not (math.isfinite(self.outlier_factor) and self.outlier_factor > 1.0):
            raise RigInputError(f"intrinsics outlier_factor: expected > 1, got {self.outlier_factor!r}")
        if not (math.isfinite(self.outlier_floor_px) and self.outlier_floor_px > 0):
            raise RigInputError(f"intrinsics outlier_floor_px: expected > 0 px, got {self.outlier_floor_px!r}")
        if not isinstance(self.min_views, int) or self.min_views < 3:
            raise RigInputError(f"intrinsics min_views: expected an integer >= 3, got {self.min_views!r}")
        if not 0.0 <= self.min_coverage <= 1.0:
            raise RigInputError(f"intrinsics min_coverage: expected 0..1, got {self.min_coverage!r}")

    @property
    def flags(self) -> int:
        """``cv2.calibrateCamera`` flags."""
        f = 0
        if self.fix_k3:
            f |= cv2.CALIB_FIX_K3
        if self.fix_tangential:
            f |= cv2.CALIB_ZERO_TANGENT_DIST
        return f


@dataclass(frozen=True)
class ViewError:
    """Reprojection error of one view: ``label`` (the file), RMS over its corners (px), corner count."""

    label: str
    rms_px: float
    n_corners: int


@dataclass(frozen=True)
class IntrinsicsResult:
    """A camera calibration.

    Attributes:
        K: (3, 3) intrinsic matrix, px.
        dist: (5,) k1, k2, p1, p2, k3.
        width, height: image size, px.
        rms_px: reprojection RMS over all kept corners, px.
        sigma: 1σ of :data:`PARAM_NAMES` (fx, fy, cx, cy in px; distortion unitless), (9,).
        views: per kept view, its error.
        dropped: views dropped as outliers, with their error at the time they were dropped.
        coverage: fraction of coverage cells holding a corner.
        coverage_ok: coverage >= the settings' min_coverage.
        rvecs, tvecs: per kept view, the board pose in the camera (Rodrigues (3,), m (3,)).
    """

    K: FloatArray
    dist: FloatArray
    width: int
    height: int
    rms_px: float
    sigma: FloatArray
    views: tuple[ViewError, ...]
    dropped: tuple[ViewError, ...]
    coverage: float
    coverage_ok: bool
    rvecs: tuple[FloatArray, ...]
    tvecs: tuple[FloatArray, ...]

    @property
    def sigma_by_name(self) -> dict[str, float]:
        """1σ per parameter name."""
        return {n: float(s) for n, s in zip(PARAM_NAMES, self.sigma, strict=True)}


def _calibrate(dets: Sequence[Detection], size: tuple[int, int], flags: int) -> tuple[
        float, FloatArray, FloatArray, FloatArray, FloatArray, list[FloatArray], list[FloatArray]]:
    obj = [np.ascontiguousarray(d.object_points_m, dtype=np.float32).reshape(-1, 1, 3) for d in dets]
    img = [np.ascontiguousarray(d.image_points_px, dtype=np.float32).reshape(-1, 1, 2) for d in dets]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    try:
        rms, K, dist, rvecs, tvecs, std_int, _std_ext, per_view = _cv.calibrateCameraExtended(
            obj, img, size, None, None, flags=flags, criteria=criteria)
    except cv2.error as exc:
        raise RigInputError(f"calibrateCamera failed: {str(exc).strip().splitlines()[-1]}") from None
    return (float(rms), np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64).reshape(-1)[:5],
            np.asarray(std_int, dtype=np.float64).reshape(-1)[:9], np.asarray(per_view, dtype=np.float64).reshape(-1),
            [np.asarray(r, dtype=np.float64).reshape(3) for r in rvecs],
            [np.asarray(t, dtype=np.float64).reshape(3) for t in tvecs])


def coverage_fraction(points_px: FloatArray, width: int, height: int) -> tuple[float, NDArray[np.bool_]]:
    """(fraction of covered cells, (rows, cols) bool grid) of pixel points (N, 2) over a width × height image."""
    gx, gy = COVERAGE_GRID
    grid = np.zeros((gy, gx), dtype=bool)
    if len(points_px):
        ix = np.clip((points_px[:, 0] + 0.5) * gx / width, 0, gx - 1).astype(int)
        iy = np.clip((points_px[:, 1] + 0.5) * gy / height, 0, gy - 1).astype(int)
        grid[iy, ix] = True
    return float(grid.mean()), grid


def calibrate_intrinsics(views: Sequence[tuple[str, Detection]],
                         settings: IntrinsicsSettings | None = None) -> IntrinsicsResult:
    """Calibrate one camera from labelled detections (all ``ok``, one image size).

    Args:
        views: (label, detection) per usable image; the label (file name) names dropped views.
        settings: see :class:`IntrinsicsSettings`.
    """
    st = settings if settings is not None else IntrinsicsSettings()
    usable = [(label, d) for label, d in views if d.ok]
    if len(usable) < st.min_views:
        raise RigInputError(f"intrinsics: {len(usable)} usable view(s) of the board, need at least {st.min_views}")
    sizes = {d.image_size for _, d in usable}
    if len(sizes) != 1:
        listed = ", ".join(f"{w}×{h}" for w, h in sorted(sizes))
        raise RigInputError(f"intrinsics: the images differ in size ({listed}); one camera, one size")
    size = next(iter(sizes))
    kept = list(usable)
    dropped: list[ViewError] = []
    while True:
        rms, K, dist, std, per_view, rvecs, tvecs = _calibrate([d for _, d in kept], size, st.flags)
        limit = max(st.outlier_factor * float(np.median(per_view)), st.outlier_floor_px)
        worst = int(np.argmax(per_view))
        if per_view[worst] <= limit or len(kept) <= st.min_views:
            break
        label, det = kept.pop(worst)  # one at a time: a bad view inflates the others' errors
        dropped.append(ViewError(label, float(per_view[worst]), det.n))
    pts = np.concatenate([d.image_points_px for _, d in kept])
    cov, _ = coverage_fraction(pts, *size)
    return IntrinsicsResult(
        K=K, dist=dist, width=size[0], height=size[1], rms_px=rms, sigma=std,
        views=tuple(ViewError(label, float(e), d.n) for (label, d), e in zip(kept, per_view, strict=True)),
        dropped=tuple(dropped), coverage=cov, coverage_ok=cov >= st.min_coverage,
        rvecs=tuple(rvecs), tvecs=tuple(tvecs))


def coverage_image(detections: Sequence[Detection], width: int, height: int, scale: float = 0.5) -> U8Array:
    """A colour (BGR) picture of where the corners fell: covered cells green, empty cells red, one dot per
    corner; ``scale`` shrinks the image size."""
    w, h = max(8, round(width * scale)), max(8, round(height * scale))
    pts = np.concatenate([d.image_points_px for d in detections]) if detections else np.zeros((0, 2))
    frac, grid = coverage_fraction(pts, width, height)
    out = np.full((h, w, 3), 32, dtype=np.uint8)
    gx, gy = COVERAGE_GRID
    for j in range(gy):
        for i in range(gx):
            x0, x1 = round(i * w / gx), round((i + 1) * w / gx)
            y0, y1 = round(j * h / gy), round((j + 1) * h / gy)
            colour = (40, 110, 40) if grid[j, i] else (40, 40, 150)
            out[y0:y1, x0:x1] = colour
            cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (90, 90, 90), 1)
    for p in pts:
        cv2.circle(out, (round(p[0] * scale), round(p[1] * scale)), 1, (255, 255, 255), -1, lineType=cv2.LINE_AA)
    cv2.putText(out, f"coverage {100 * frac:.0f}% of {gx}x{gy} cells, {len(pts)} corners", (8, 22),
                cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def corners_image(image: NDArray[np.uint8], detection: Detection) -> U8Array:
    """A colour (BGR) copy of ``image`` with the detected corners marked (circle and corner id)."""
    img = np.asarray(image)
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    for cid, p in zip(detection.ids, detection.image_points_px, strict=True):
        c = (round(float(p[0])), round(float(p[1])))
        cv2.circle(out, c, 5, (0, 0, 255), 1, lineType=cv2.LINE_AA)
        cv2.drawMarker(out, c, (0, 255, 0), cv2.MARKER_CROSS, 6, 1)
        cv2.putText(out, str(int(cid)), (c[0] + 4, c[1] - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 200, 255), 1,
                    cv2.LINE_AA)
    return np.asarray(out, dtype=np.uint8)
