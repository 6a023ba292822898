"""The paper's aircraft skeleton (§III.E): corner points found in each view, mapped between views, and
assembled into 3D points by the per-view back-projection of eqs. 18–21.

Which view finds which point (paper §III.E): the **top** view gives the nose tip, the wing tips and the
horizontal-stabiliser (HS) midpoint; the **side** view gives the nose tip, the fin (vertical-stabiliser) tip
and the HS midpoint. We also take the tail cone from both. A point found in one view only is mapped into the
other: back-projected at the depth of the centre of rotation (eqs. 18–21), projected (eqs. 22–24), and snapped
to the nearest Harris corner there if one is close. Cameras not named "top"/"side" find every point directly.

Regions of interest (§III.A) are bands along the fuselage (nose → tail) and the span (wing tip → wing tip)
placed with the model at the reference attitude.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import matrix_from_quaternion
from vision.camera import Camera
from vision.estimators.geometry import back_project_at_depth, combine_view_points
from vision.features import FeatureSettings, detect_harris, roi_mask_from_segments

__all__ = [
    "PRIMARY_VIEWS",
    "SkeletonPixels",
    "assemble_skeleton",
    "initial_skeleton_pixels",
    "skeleton_names",
]

FloatArray = NDArray[np.float64]

PRIMARY_VIEWS: Mapping[str, tuple[str, ...]] = {
    "nose": ("top", "side"),
    "left_wing_tip": ("top",),
    "right_wing_tip": ("top",),
    "hs_mid": ("top", "side"),
    "fin_tip": ("side",),
    "tail": ("top", "side"),
}
"""Views (camera names) in which each skeleton point is detected directly (paper §III.E)."""

ROI_HALF_WIDTH_FRACTION = 0.12
"""Half-width of the fuselage/span ROI bands as a fraction of the model's projected length."""
ROI_END_MARGIN_FRACTION = 0.08
"""Extension of the ROI bands beyond the skeleton end points (fraction of the projected length)."""
SNAP_RADIUS_FRACTION = 0.05
"""A corner farther than this fraction of the projected length from where a point is expected is not it."""


def skeleton_names(skeleton_b_m: Mapping[str, FloatArray]) -> tuple[str, ...]:
    """The skeleton point names in the model's order."""
    return tuple(skeleton_b_m)


def _is_primary(name: str, camera: Camera) -> bool:
    views = PRIMARY_VIEWS.get(name)
    if views is None or camera.name not in ("top", "side"):
        return True
    return camera.name in views


@dataclass(frozen=True)
class SkeletonPixels:
    """Skeleton corner pixels in every view of the reference frame.

    Attributes:
        names: the N skeleton point names.
        pixels: (V, N, 2) pixel positions per camera.
        detected: (V, N) True where a Harris corner was found for the point in that view (else the point was
            mapped from the other view or, failing a corner, placed at its expected position).
        harris_error_px: (V, N, 2) detected − expected pixel (the paper's Table 1), NaN where not detected.
    """

    names: tuple[str, ...]
    pixels: FloatArray
    detected: NDArray[np.bool_]
    harris_error_px: FloatArray


def _nearest(corners: FloatArray, target: FloatArray, radius: float) -> FloatArray | None:
    if len(corners) == 0:
        return None
    d = np.linalg.norm(corners - target, axis=1)
    i = int(np.argmin(d))
    return corners[i] if d[i] <= radius else None


def initial_skeleton_pixels(
    cameras: Sequence[Camera],
    skeleton_b_m: Mapping[str, FloatArray],
    images: Sequence[NDArray[np.uint8]],
    q_ref_eb: FloatArray,
    position_ref_e_m: FloatArray,
    settings: FeatureSettings,
) -> SkeletonPixels:
    """Find the skeleton corners in the reference images (paper §III.A and §III.E).

    Args:
        cameras: V cameras; images: V grayscale images (H, W) of the reference frame.
        skeleton_b_m: skeleton points (name → (3,) body FRD metres).
        q_ref_eb: (4,) reference attitude; position_ref_e_m: (3,) centre of rotation, earth NED metres.
    """
    names = skeleton_names(skeleton_b_m)
    P_b = np.array([skeleton_b_m[n] for n in names], dtype=np.float64)
    P_e = P_b @ matrix_from_quaternion(q_ref_eb).T + position_ref_e_m
    idx = {n: i for i, n in enumerate(names)}
    V, N = len(cameras), len(names)
    pixels = np.zeros((V, N, 2))
    detected = np.zeros((V, N), dtype=bool)
    err = np.full((V, N, 2), np.nan)
    corners_per_view: list[FloatArray] = []
    scales: list[float] = []
    expected = [cam.project(P_e) for cam in cameras]
    for v, (cam, img) in enumerate(zip(cameras, images, strict=True)):
        exp = expected[v]
        span = float(np.ptp(exp[:, 0]) + np.ptp(exp[:, 1]))
        scale = max(span, 20.0)
        scales.append(scale)
        segs = []
        if "nose" in idx and "tail" in idx:
            segs.append([exp[idx["nose"]], exp[idx["tail"]]])
        if "left_wing_tip" in idx and "right_wing_tip" in idx:
            segs.append([exp[idx["left_wing_tip"]], exp[idx["right_wing_tip"]]])
        if "hs_mid" in idx and "fin_tip" in idx:
            segs.append([exp[idx["hs_mid"]], exp[idx["fin_tip"]]])
        if not segs:
            segs = [[p, p] for p in exp]
        mask = roi_mask_from_segments(img.shape[:2], np.array(segs), ROI_HALF_WIDTH_FRACTION * scale,
                                      ROI_END_MARGIN_FRACTION * scale)
        corners = detect_harris(img, mask, settings, use_harris=True)
        corners_per_view.append(corners)
        for n, name in enumerate(names):
            pixels[v, n] = exp[n]
            if not _is_primary(name, cam):
                continue
            c = _nearest(corners, exp[n], SNAP_RADIUS_FRACTION * scale)
            if c is not None:
                pixels[v, n] = c
                detected[v, n] = True
                err[v, n] = c - exp[n]
    # Map points found in one view only into the other views (eqs. 18–21 then 22–24), then snap.
    for v, cam in enumerate(cameras):
        for n, name in enumerate(names):
            if _is_primary(name, cam):
                continue
            src = [w for w in range(V) if w != v and detected[w, n]]
            if not src:
                continue
            X = back_project_at_depth(cameras[src[0]], pixels[src[0], n][None], position_ref_e_m)
            mapped = cam.project(X)[0]
            c = _nearest(corners_per_view[v], mapped, SNAP_RADIUS_FRACTION * scales[v])
            pixels[v, n] = mapped if c is None else c
    return SkeletonPixels(names, pixels, detected, err)


def assemble_skeleton(
    cameras: Sequence[Camera], pixels: FloatArray, valid: NDArray[np.bool_], depth_point_e_m: FloatArray
) -> FloatArray:
    """3D skeleton (N, 3) earth metres from pixels (V, N, 2) in V views (paper §III.E with eqs. 18–21):
    each view's back-projection at the depth of ``depth_point_e_m`` fixes the coordinates across its optical
    axis; the views are merged by :func:`combine_view_points` (top: x, y; side: x, z)."""
    per_view = [back_project_at_depth(cam, pixels[v], depth_point_e_m) for v, cam in enumerate(cameras)]
    return combine_view_points(cameras, per_view, valid)
