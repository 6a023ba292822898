"""Image features: regions of interest, Harris corners with sub-pixel refinement (paper §III.A), and
pyramidal Lucas–Kanade tracking with a forward–backward check (paper §III.B).

Images are 8-bit grayscale (H, W) arrays; points are pixels (N, 2) float ``(u, v)`` = (column, row).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import RigInputError

__all__ = [
    "FeatureSettings",
    "LKResult",
    "crop_box",
    "detect_harris",
    "roi_mask_from_segments",
    "track_lk",
]

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]


@dataclass(frozen=True)
class FeatureSettings:
    """Corner detection and tracking parameters.

    Attributes:
        harris_k: Harris response ``det M − k tr(M)²`` (eq. 7) free parameter.
        harris_block_px: window W of the structure matrix (pixels).
        quality_level: corners weaker than this fraction of the strongest are dropped.
        min_distance_px: minimum spacing of corners.
        max_corners: cap on corners per detection.
        subpix_window_px: half-size of the ``cv2.cornerSubPix`` window.
        lk_window_px: side of the LK window (odd).
        lk_levels: pyramid levels above the full image.
        lk_iterations: LK iterations per level; lk_eps: convergence (pixels).
        fb_max_px: forward–backward round-trip error above which a track is dropped.
        crop_margin_px: margin around the points when tracking on a crop (speed; 0 = whole image).
    """

    harris_k: float = 0.04
    harris_block_px: int = 5
    quality_level: float = 0.01
    min_distance_px: float = 4.0
    max_corners: int = 400
    subpix_window_px: int = 4
    lk_window_px: int = 21
    lk_levels: int = 3
    lk_iterations: int = 30
    lk_eps: float = 0.01
    fb_max_px: float = 0.5
    crop_margin_px: int = 80

    def __post_init__(self) -> None:
        if not 0.0 < self.harris_k < 0.25:
            raise RigInputError(f"FeatureSettings.harris_k: expected 0 < k < 0.25, got {self.harris_k!r}")
        if self.lk_window_px < 5 or self.lk_window_px % 2 == 0:
            raise RigInputError(f"FeatureSettings.lk_window_px: expected an odd number >= 5, got {self.lk_window_px!r}")
        if not 0 <= self.lk_levels <= 6:
            raise RigInputError(f"FeatureSettings.lk_levels: expected 0..6, got {self.lk_levels!r}")
        if self.fb_max_px <= 0:
            raise RigInputError(f"FeatureSettings.fb_max_px: expected > 0 pixels, got {self.fb_max_px!r}")
        if not 0.0 < self.quality_level < 1.0:
            raise RigInputError(f"FeatureSettings.quality_level: expected in (0, 1), got {self.quality_level!r}")
        if self.max_corners < 1 or self.harris_block_px < 2 or self.subpix_window_px < 1 or self.crop_margin_px < 0:
            raise RigInputError("FeatureSettings: max_corners >= 1, harris_block_px >= 2, subpix_window_px >= 1, "
                                f"crop_margin_px >= 0 required, got {self}")


def roi_mask_from_segments(
    shape: tuple[int, int], segments_px: ArrayLike, half_width_px: float, end_margin_px: float
) -> Image:
    """Region-of-interest mask (H, W) uint8 (255 inside): the union of rectangles along line segments,
    e.g. nose → tail (fuselage length) and left → right wing tip (span), paper §III.A.

    Args:
        shape: (H, W) of the image.
        segments_px: (S, 2, 2) segment end points (pixels).
        half_width_px: half-width across each segment; end_margin_px: extension beyond its ends.
    """
    mask = np.zeros(shape, dtype=np.uint8)
    for a, b in np.asarray(segments_px, dtype=np.float64).reshape(-1, 2, 2):
        d = b - a
        length = float(np.linalg.norm(d))
        e = d / length if length > 1e-9 else np.array([1.0, 0.0])
        n = np.array([-e[1], e[0]])
        a2, b2 = a - end_margin_px * e, b + end_margin_px * e
        poly = np.array([a2 + half_width_px * n, b2 + half_width_px * n, b2 - half_width_px * n,
                         a2 - half_width_px * n])
        cv2.fillConvexPoly(mask, np.round(poly).astype(np.int32), 255)
    return mask


def detect_harris(
    image: Image, mask: Image | None, settings: FeatureSettings, *, use_harris: bool = True
) -> FloatArray:
    """Harris (or Shi–Tomasi with ``use_harris=False``) corners (N, 2) pixels in ``mask``, refined to
    sub-pixel accuracy with ``cv2.cornerSubPix``."""
    off = np.zeros(2)
    if mask is not None:
        # Detect on the mask's bounding box only (much faster for a small model in a large frame).
        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            return np.zeros((0, 2))
        pad = settings.harris_block_px + settings.subpix_window_px + 2
        x0, y0 = max(int(xs.min()) - pad, 0), max(int(ys.min()) - pad, 0)
        x1, y1 = min(int(xs.max()) + pad + 1, image.shape[1]), min(int(ys.max()) + pad + 1, image.shape[0])
        image = np.ascontiguousarray(image[y0:y1, x0:x1])
        mask = np.ascontiguousarray(mask[y0:y1, x0:x1])
        off = np.array([x0, y0], dtype=np.float64)
    pts = cv2.goodFeaturesToTrack(
        image,
        maxCorners=settings.max_corners,
        qualityLevel=settings.quality_level,
        minDistance=settings.min_distance_px,
        mask=mask,
        blockSize=settings.harris_block_px,
        useHarrisDetector=use_harris,
        k=settings.harris_k,
    )
    if pts is None or len(pts) == 0:
        return np.zeros((0, 2))
    pts = np.ascontiguousarray(pts.reshape(-1, 1, 2).astype(np.float32))
    w = settings.subpix_window_px
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.001)
    refined = cv2.cornerSubPix(image, pts, (w, w), (-1, -1), criteria)
    return np.asarray(refined.reshape(-1, 2), dtype=np.float64) + off


def crop_box(points_px: FloatArray, shape: tuple[int, int], margin_px: int) -> tuple[int, int, int, int]:
    """Integer box ``(x0, y0, x1, y1)`` around finite points (N, 2) plus a margin, clipped to ``shape``."""
    h, w = shape
    good = np.all(np.isfinite(points_px), axis=1)
    if margin_px <= 0 or not np.any(good):
        return 0, 0, w, h
    p = points_px[good]
    x0 = int(max(0, np.floor(p[:, 0].min()) - margin_px))
    y0 = int(max(0, np.floor(p[:, 1].min()) - margin_px))
    x1 = int(min(w, np.ceil(p[:, 0].max()) + margin_px + 1))
    y1 = int(min(h, np.ceil(p[:, 1].max()) + margin_px + 1))
    return x0, y0, x1, y1


@dataclass(frozen=True)
class LKResult:
    """Tracks from :func:`track_lk`: ``points_px`` (N, 2), ``ok`` (N,) bool, ``fb_error_px`` (N,)."""

    points_px: FloatArray
    ok: NDArray[np.bool_]
    fb_error_px: FloatArray


def track_lk(
    prev: Image,
    cur: Image,
    points_px: FloatArray,
    settings: FeatureSettings,
    *,
    initial_px: FloatArray | None = None,
    forward_backward: bool = True,
) -> LKResult:
    """Pyramidal Lucas–Kanade (eqs. 8–17, ``cv2.calcOpticalFlowPyrLK``) of points (N, 2) from ``prev`` to
    ``cur``, optionally started at predicted positions ``initial_px`` (N, 2), with a forward–backward check
    (track back to ``prev``; drop tracks whose round trip misses by more than ``fb_max_px``).

    Works on a crop around the points (``crop_margin_px``) for speed; results are full-image pixels.
    """
    n = len(points_px)
    if n == 0:
        return LKResult(np.zeros((0, 2)), np.zeros(0, dtype=bool), np.zeros(0))
    both = points_px if initial_px is None else np.vstack([points_px, initial_px])
    x0, y0, x1, y1 = crop_box(both, prev.shape[:2], settings.crop_margin_px)
    off = np.array([x0, y0], dtype=np.float64)
    a = prev[y0:y1, x0:x1]
    b = cur[y0:y1, x0:x1]
    p0 = np.ascontiguousarray((points_px - off).astype(np.float32).reshape(-1, 1, 2))
    win = (settings.lk_window_px, settings.lk_window_px)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, settings.lk_iterations, settings.lk_eps)
    flags = 0
    p1_init = None
    if initial_px is not None:
        p1_init = np.ascontiguousarray((initial_px - off).astype(np.float32).reshape(-1, 1, 2))
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, _ = cv2.calcOpticalFlowPyrLK(
        a, b, p0, p1_init, winSize=win, maxLevel=settings.lk_levels, criteria=criteria, flags=flags
    )
    ok = st.reshape(-1).astype(bool)
    fb = np.zeros(n)
    if forward_backward:
        p0b, st_b, _ = cv2.calcOpticalFlowPyrLK(
            b, a, p1, p0.copy(), winSize=win, maxLevel=settings.lk_levels, criteria=criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1).astype(np.float64)
        ok &= st_b.reshape(-1).astype(bool) & (fb <= settings.fb_max_px)
    pts = p1.reshape(-1, 2).astype(np.float64) + off
    h, w = cur.shape[:2]
    ok &= (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    return LKResult(pts, ok, fb)
