"""Scalar quaternion helpers for the filter's per-sample inner loop.

The conversions of :mod:`fusion.conventions` work on numpy arrays of any shape; at 200+ Hz the per-call
overhead of numpy on a single 4-vector dominates, so the filter's propagation uses these plain-float
versions of the *same* conventions (Hamilton, ``[w, x, y, z]``, ``q_eb`` body → earth, right-multiplied
body-frame error ``q_true = q_est ⊗ exp(δθ)``). ``tests/test_fusion_filter.py`` pins them against
:mod:`fusion.conventions`.
"""

from __future__ import annotations

import math

__all__ = [
    "Quat",
    "euler_from_quat",
    "euler_rate_rows",
    "quat_exp",
    "quat_log",
    "quat_mul",
    "quat_normalize",
    "rot_matrix_rows",
]

_GIMBAL_MIN_COS = 1e-6
"""As :data:`fusion.conventions.GIMBAL_LOCK_MIN_COS_PITCH`."""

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


def euler_from_quat(q: Quat) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) of ``q_eb`` — :func:`fusion.conventions.euler_from_quaternion` for one sample."""
    r = rot_matrix_rows(q)
    # The paper's DCM is R_ebᵀ: dcm[0][0] = r[0], dcm[0][1] = r[3], dcm[0][2] = r[6], dcm[1][2] = r[7], ...
    cos_theta = math.hypot(r[0], r[3])
    theta = math.atan2(-r[6], cos_theta)
    if cos_theta < _GIMBAL_MIN_COS:
        return (0.0, theta, math.atan2(-r[1], r[4]))
    return (math.atan2(r[7], r[8]), theta, math.atan2(r[3], r[0]))


def euler_rate_rows(e: tuple[float, float, float]) -> tuple[float, ...] | None:
    """Row-major ``W`` with ``ė = W ω`` (paper eq. 39, z-y-x Euler angles) at ``e``; None at gimbal lock."""
    sf, cf = math.sin(e[0]), math.cos(e[0])
    ct = math.cos(e[1])
    if abs(ct) < _GIMBAL_MIN_COS:
        return None
    tt = math.sin(e[1]) / ct
    return (1.0, sf * tt, cf * tt, 0.0, cf, -sf, 0.0, sf / ct, cf / ct)
