"""Scalar quaternion helpers for the filter's per-sample inner loop.

The conversions of :mod:`fusion.conventions` work on numpy arrays of any shape; at 200+ Hz the per-call
overhead of numpy on a single 4-vector dominates, so the filter's propagation uses these plain-float
versions of the *same* conventions (Hamilton, ``[w, x, y, z]``, ``q_eb`` body → earth, right-multiplied
body-frame error ``q_true = q_est ⊗ exp(δθ)``). ``tests/test_fusion_filter.py`` pins them against
:mod:`fusion.conventions`.
"""

from __future__ import annotations

import math

__all__ = ["Quat", "quat_exp", "quat_log", "quat_mul", "quat_normalize", "rot_matrix_rows"]

Quat = tuple[float, float, float, float]


def quat_mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a ⊗ b`` of two ``[w, x, y, z]`` quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def quat_normalize(q: Quat) -> Quat:
    """Unit quaternion with ``w >= 0``."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def quat_exp(vx: float, vy: float, vz: float) -> Quat:
    """Quaternion of the rotation vector ``(vx, vy, vz)`` (rad); exact, with the series near zero."""
    a2 = vx * vx + vy * vy + vz * vz
    if a2 < 1e-12:
        c = 1.0 - a2 / 8.0
        h = 0.5 - a2 / 48.0
    else:
        a = math.sqrt(a2)
        c = math.cos(0.5 * a)
        h = math.sin(0.5 * a) / a
    return (c, h * vx, h * vy, h * vz)


def quat_log(q: Quat) -> tuple[float, float, float]:
    """Rotation vector (rad, angle in [0, π]) of a unit quaternion (either sign)."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 / w if s < 1e-12 else 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


def rot_matrix_rows(q: Quat) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Row-major rotation matrix ``R(q)`` (the active rotation of ``q``) as 9 floats."""
    w, x, y, z = q
    return (
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )
