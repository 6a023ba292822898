"""Mounting rotation: sensor axes → body FRD axes (``v_b = R_bs @ v_s``).

Many IMU boards print FLU (x forward, y left, z up) or RFU (x right, y forward, z up) axes; the rig's body
frame is FRD. A mounting is given as

* a preset name: ``"frd"`` (identity), ``"flu"`` (x fwd, y left, z up: diag(1, −1, −1)),
  ``"rfu"`` (x right, y fwd, z up), ``"fru"`` is not right-handed and is rejected;
* ``"euler:ROLL,PITCH,YAW"`` in degrees: ``R_bs = matrix_from_euler(radians(...))``, i.e. the sensor frame is
  the body frame rotated by these z-y-x Euler angles (fusion.conventions);
* ``"matrix:r11,r12,...,r33"`` or a 3×3 nested list (row-major ``R_bs``), proper orthonormal to 1e-6.

A sensor mounted upside down on a FRD board is ``"euler:180,0,0"``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import matrix_from_euler
from fusion.errors import RigInputError

__all__ = ["MOUNTING_PRESETS", "ORTHONORMAL_TOLERANCE", "mounting_matrix"]

MOUNTING_PRESETS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "frd": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "flu": ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),
    "rfu": ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
}
"""Named mountings, each ``R_bs`` (body ← sensor), row-major."""
ORTHONORMAL_TOLERANCE = 1e-6
"""Largest |R Rᵀ − I| element (and |det R − 1|) accepted for a given matrix."""


def _check(R: NDArray[np.float64], spec: object) -> NDArray[np.float64]:
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise RigInputError(f"mounting {spec!r}: need a finite 3×3 matrix")
    err = float(np.max(np.abs(R @ R.T - np.eye(3))))
    if err > ORTHONORMAL_TOLERANCE or abs(float(np.linalg.det(R)) - 1.0) > ORTHONORMAL_TOLERANCE:
        raise RigInputError(f"mounting {spec!r}: not a proper rotation (|R Rᵀ − I| = {err:.2g}, det = "
                            f"{float(np.linalg.det(R)):.6g})")
    return R


def mounting_matrix(spec: str | Sequence[Sequence[float]] | NDArray[np.float64]) -> NDArray[np.float64]:
    """``R_bs`` (3, 3) for a mounting spec (see the module docstring); RigInputError names a bad spec."""
    if isinstance(spec, str):
        text = spec.strip().lower()
        if text in MOUNTING_PRESETS:
            return np.array(MOUNTING_PRESETS[text], dtype=np.float64)
        kind, sep, rest = text.partition(":")
        try:
            values = [float(v) for v in rest.split(",")] if sep else []
        except ValueError:
            raise RigInputError(f"mounting {spec!r}: values must be numbers") from None
        if kind == "euler" and len(values) == 3:
            return _check(matrix_from_euler(np.radians(values)), spec)
        if kind == "matrix" and len(values) == 9:
            return _check(np.array(values, dtype=np.float64).reshape(3, 3), spec)
        raise RigInputError(
            f"unknown mounting {spec!r}; use one of {', '.join(MOUNTING_PRESETS)}, 'euler:R,P,Y' (deg) or "
            "'matrix:r11,...,r33'"
        )
    try:
        R = np.array(spec, dtype=np.float64)
    except (TypeError, ValueError):
        raise RigInputError(f"mounting {spec!r}: not a 3×3 matrix") from None
    return _check(R, spec)
