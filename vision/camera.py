"""Pinhole cameras with OpenCV's distortion model, and the default top/side rig (paper eqs. 25–28).

A :class:`Camera` maps earth (NED) points to pixels exactly as ``cv2.projectPoints`` does::

    X_c = R_ce @ X_e + t_ce_m                      (OpenCV camera frame: x right, y down, z optical axis)
    (x, y) = (X_c / Z_c, Y_c / Z_c), distorted by dist = (k1, k2, p1, p2, k3)
    (u, v) = (fx x_d + cx, fy y_d + cy)            pixels; pixel *centres* at integer (u, v), (0, 0) top-left

Our reading of the paper's extrinsics (eqs. 25–28)
    The paper's R_T, R_S rotate body axes at zero attitude (= earth NED axes at the rig's centre of rotation)
    into camera axes, and t_T = (0, 0, −50), t_S = (0, 50, 0) are the camera *positions* in those axes, in
    unstated units (a stand-off distance).

    * **Top camera**: above the centre of rotation (earth z = −standoff, NED z is down), looking down (+z).
      ``R_ce = R_T = I``: image x = north = the nose at zero attitude, image y = east = the right wing.
    * **Side camera**: on the starboard (+y, east) side at ``y = +standoff``, level with the centre of
      rotation, looking west (−y). ``R_ce = R_S`` (eq. 26): image x = north (nose), image y = down, optical
      axis = west.

    We use a realistic stand-off of :data:`DEFAULT_STANDOFF_M` = 3 m and choose the focal length so that the
    ≈1 m model fills most of the 1280×1024 frame over the rig's motion (roll/pitch ±30°, yaw over the full
    circle). For a heave run, ``heave_range_e_m`` (the NED z range of the centre of rotation) raises the top
    camera to keep its stand-off from the highest position and widens/re-centres the side view.

    The default lenses have a small barrel distortion (:data:`DEFAULT_DIST`); the renderer applies the same
    model, so ``Camera.project`` is where the renderer draws a point (pinned by ``tests/test_sim_render.py``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import RigInputError

__all__ = [
    "DEFAULT_DIST",
    "DEFAULT_STANDOFF_M",
    "R_SIDE_CE",
    "R_TOP_CE",
    "Camera",
    "default_cameras",
    "distort_normalized",
    "undistort_normalized",
]

FloatArray = NDArray[np.float64]

DEFAULT_STANDOFF_M = 3.0
"""Distance of each default camera from the centre of rotation (m); the paper's "50" in eqs. 27–28."""

DEFAULT_DIST: tuple[float, float, float, float, float] = (-0.04, 0.02, 0.0, 0.0, 0.0)
"""Default OpenCV distortion (k1, k2, p1, p2, k3): mild barrel, ≈5 px at the frame corners."""

R_TOP_CE: FloatArray = np.eye(3)
"""Paper eq. 25: earth (NED) → top camera. Image x = north, image y = east, optical axis down."""

R_SIDE_CE: FloatArray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Paper eq. 26: earth (NED) → side camera. Image x = north, image y = down, optical axis west (−y)."""

# Envelope of the default ≈1.0 m × 0.78 m model over the rig's motion, about the centre of rotation (m).
_SWEEP_RADIUS_M = 0.58
"""Largest horizontal distance of any model point from the centre of rotation (nose/tail), with margin."""
_VERTICAL_HALF_EXTENT_M = 0.48
"""Largest vertical excursion of a model point at roll/pitch ±30° (fin tip: 0.46 m nose-down), with margin."""
_FILL = 0.95
"""Fraction of the half-frame the envelope may use."""

_TOL_ORTHO = 1e-6
_DICT_KEYS = ("name", "width", "height", "K", "dist", "R_ce", "t_ce_m")


def _readonly(a: ArrayLike, shape: tuple[int, ...], what: str) -> FloatArray:
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RigInputError(f"camera {what}: not numeric: {a!r}") from exc
    if arr.shape != shape:
        raise RigInputError(f"camera {what}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RigInputError(f"camera {what}: non-finite value in {arr.tolist()}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera fixed in the earth (NED) frame.

    Attributes:
        name: camera id, e.g. ``"top"`` or ``"side"``.
        K: (3, 3) intrinsic matrix in pixels ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (s = 0 here).
        dist: (5,) OpenCV distortion ``k1, k2, p1, p2, k3``.
        R_ce: (3, 3) rotation earth (NED) → camera (OpenCV).
        t_ce_m: (3,) translation (m), ``X_c = R_ce @ X_e + t_ce_m``.
        width, height: image size in pixels.
    """

    name: str
    K: FloatArray
    dist: FloatArray
    R_ce: FloatArray
    t_ce_m: FloatArray
    width: int
    height: int
    _rvec: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise RigInputError(f"camera name: expected a non-empty string, got {self.name!r}")
        for attr in ("width", "height"):
            value = getattr(self, attr)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 8 <= int(value) <= 16384:
                raise RigInputError(f"camera {self.name} {attr}: expected an integer 8..16384 pixels, got {value!r}")
            object.__setattr__(self, attr, int(value))
        K = _readonly(self.K, (3, 3), f"{self.name} K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
            raise RigInputError(f"camera {self.name} K: expected [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, "
                                f"got {K.tolist()}")
        dist = _readonly(self.dist, (5,), f"{self.name} dist")
        R = _readonly(self.R_ce, (3, 3), f"{self.name} R_ce")
        if np.max(np.abs(R @ R.T - np.eye(3))) > _TOL_ORTHO or np.linalg.det(R) < 0:
            raise RigInputError(f"camera {self.name} R_ce: not a proper rotation matrix: {R.tolist()}")
        t = _readonly(self.t_ce_m, (3,), f"{self.name} t_ce_m")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "R_ce", R)
        object.__setattr__(self, "t_ce_m", t)
        rvec, _ = cv2.Rodrigues(R)
        rv = np.asarray(rvec, dtype=np.float64).reshape(3)
        rv.setflags(write=False)
        object.__setattr__(self, "_rvec", rv)

    # --- geometry -------------------------------------------------------------------------------------

    @property
    def center_e_m(self) -> FloatArray:
        """Camera centre (3,) in earth NED metres: ``−R_ceᵀ t_ce_m``."""
        return np.asarray(-self.R_ce.T @ self.t_ce_m, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        """True if any distortion coefficient is non-zero."""
        return bool(np.any(self.dist != 0.0))

    def points_camera(self, points_e_m: ArrayLike) -> FloatArray:
        """Earth points (N, 3) NED metres → camera-frame points (N, 3) metres (OpenCV axes)."""
        p = np.asarray(points_e_m, dtype=np.float64).reshape(-1, 3)
        return np.asarray(p @ self.R_ce.T + self.t_ce_m, dtype=np.float64)

    def project(self, points_e_m: ArrayLike) -> FloatArray:
        """Pixels (N, 2) of earth points (N, 3) NED metres, by ``cv2.projectPoints`` (with distortion).

        Points behind the camera are not rejected here; check ``points_camera(...)[:, 2] > 0`` if needed.
        """
        p = np.ascontiguousarray(np.asarray(points_e_m, dtype=np.float64).reshape(-1, 1, 3))
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        uv, _ = cv2.projectPoints(p, self._rvec, np.asarray(self.t_ce_m), np.asarray(self.K), np.asarray(self.dist))
        return np.asarray(uv, dtype=np.float64).reshape(-1, 2)

    def normalized_from_pixels(self, uv_px: ArrayLike) -> FloatArray:
        """Undistorted normalized image coordinates (N, 2) (x/z, y/z) of pixels (N, 2).

        Newton inverse of the distortion model, converged to ~1e-12 (OpenCV's default 5 iterations are not).
        """
        uv = np.ascontiguousarray(np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2))
        if uv.shape[0] == 0:
            return np.zeros((0, 2))
        if not self.has_distortion:
            xy = (uv.reshape(-1, 2) - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T
            return np.asarray(xy, dtype=np.float64)
        xy_d = (uv.reshape(-1, 2) - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T
        return undistort_normalized(xy_d, self.dist)

    def rays_e(self, uv_px: ArrayLike) -> FloatArray:
        """Unit viewing-ray directions (N, 3) in earth NED of pixels (N, 2); rays start at ``center_e_m``."""
        xy = self.normalized_from_pixels(uv_px)
        d_c = np.column_stack([xy, np.ones(len(xy))])
        d_e = d_c @ self.R_ce  # R_ceᵀ applied to each row
        return np.asarray(d_e / np.linalg.norm(d_e, axis=1, keepdims=True), dtype=np.float64)

    # --- (de)serialisation ---------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for rig.toml ``[cameras.<name>]``: name, width, height, K, dist, R_ce, t_ce_m (lists)."""
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R_ce": self.R_ce.tolist(),
            "t_ce_m": self.t_ce_m.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "camera") -> Camera:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise :class:`RigInputError` naming ``where``."""
        if not isinstance(d, Mapping):
            raise RigInputError(f"{where}: expected a table, got {type(d).__name__}")
        unknown = sorted(set(d) - set(_DICT_KEYS))
        if unknown:
            raise RigInputError(f"{where}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(_DICT_KEYS)})")
        missing = [k for k in _DICT_KEYS if k not in d]
        if missing:
            raise RigInputError(f"{where}: missing key(s) {', '.join(missing)}")
        try:
            return cls(
                name=d["name"], K=d["K"], dist=d["dist"], R_ce=d["R_ce"], t_ce_m=d["t_ce_m"],
                width=d["width"], height=d["height"],
            )
        except RigInputError as exc:
            raise RigInputError(f"{where}: {exc}") from exc

    def with_size(self, width: int, height: int) -> Camera:
        """The same lens scaled to another resolution (focal length and principal point scale with it)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 2] = (self.K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (self.K[1, 2] + 0.5) * sy - 0.5
        return Camera(self.name, K, self.dist, self.R_ce, self.t_ce_m, width, height)


def distort_normalized(xy: ArrayLike, dist: ArrayLike) -> FloatArray:
    """OpenCV's distortion (k1, k2, p1, p2, k3) applied to undistorted normalized coordinates (N, 2)."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    k1, k2, p1, p2, k3 = (float(c) for c in np.asarray(dist, dtype=np.float64))
    x, y = p[:, 0], p[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.column_stack([xd, yd])


def undistort_normalized(xy_d: ArrayLike, dist: ArrayLike, iterations: int = 30) -> FloatArray:
    """Inverse of :func:`distort_normalized` (N, 2) by Newton's method (analytic Jacobian)."""
    target = np.asarray(xy_d, dtype=np.float64).reshape(-1, 2)
    k1, k2, p1, p2, k3 = (float(c) for c in np.asarray(dist, dtype=np.float64))
    xy = target.copy()
    for _ in range(iterations):
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        g = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)
        res = distort_normalized(xy, dist) - target
        j11 = radial + g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
        det = j11 * j22 - j12 * j12
        step = np.column_stack([(j22 * res[:, 0] - j12 * res[:, 1]) / det, (j11 * res[:, 1] - j12 * res[:, 0]) / det])
        xy -= step
        if float(np.max(np.abs(step), initial=0.0)) < 1e-15:
            break
    return xy


def _intrinsics(f_px: float, width: int, height: int) -> FloatArray:
    return np.array([[f_px, 0.0, (width - 1) / 2.0], [0.0, f_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def default_cameras(
    width: int = 1280,
    height: int = 1024,
    *,
    standoff_m: float = DEFAULT_STANDOFF_M,
    heave_range_e_m: tuple[float, float] = (0.0, 0.0),
    dist: ArrayLike = DEFAULT_DIST,
) -> tuple[Camera, Camera]:
    """The default (top, side) cameras of paper eqs. 25–28 (see the module docstring for our reading).

    Args:
        width, height: image size (pixels).
        standoff_m: distance of each camera from the centre of rotation (m), > 0.8.
        heave_range_e_m: (min, max) NED z (m) of the centre of rotation over the run (heave; negative = up).
            The top camera keeps ``standoff_m`` above the highest position; the side camera is centred on
            the mid position and its focal length shortened so the whole travel stays in view.
        dist: OpenCV distortion (5,) for both lenses.
    """
    if not np.isfinite(standoff_m) or standoff_m <= 0.8:
        raise RigInputError(f"default_cameras standoff_m: expected > 0.8 m, got {standoff_m!r}")
    z_lo, z_hi = (float(v) for v in heave_range_e_m)
    if not (np.isfinite(z_lo) and np.isfinite(z_hi)) or z_lo > z_hi or z_hi - z_lo > standoff_m:
        raise RigInputError(f"default_cameras heave_range_e_m: expected (min, max) with a span below the "
                            f"stand-off, got {heave_range_e_m!r}")
    half_w, half_h = 0.5 * width, 0.5 * height
    # Top: the swept circle (full yaw) at the depth of its nearest part (nose raised by pitch) fits the
    # shorter image side.
    near_top = standoff_m - _VERTICAL_HALF_EXTENT_M
    f_top = _FILL * min(half_w, half_h) * near_top / _SWEEP_RADIUS_M
    top = Camera("top", _intrinsics(f_top, width, height), np.asarray(dist, dtype=np.float64), R_TOP_CE,
                 np.array([0.0, 0.0, standoff_m - z_lo]), width, height)
    # Side: horizontally the swept radius (nose towards the camera when yawed), vertically the pitch/roll
    # excursion plus half the heave travel, both at the depth of the nearest part.
    near_side = standoff_m - _SWEEP_RADIUS_M
    z_mid = 0.5 * (z_lo + z_hi)
    half_v = _VERTICAL_HALF_EXTENT_M + 0.5 * (z_hi - z_lo)
    f_side = _FILL * min(half_w * near_side / _SWEEP_RADIUS_M, half_h * near_side / half_v)
    center_side_e = np.array([0.0, standoff_m, z_mid])
    side = Camera("side", _intrinsics(f_side, width, height), np.asarray(dist, dtype=np.float64), R_SIDE_CE,
                  -R_SIDE_CE @ center_side_e, width, height)
    return top, side
