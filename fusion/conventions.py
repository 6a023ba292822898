"""Attitude conventions of attitude-rig, stated once and pinned by ``tests/test_conventions.py``.

Frames
    Earth frame **NED**: x north, y east, z down; origin at the rig's centre of rotation.
    Body frame **FRD**: x out of the nose, y out of the right wing, z down through the belly.
    Camera frame **OpenCV**: x right, y down, z along the optical axis.

Attitude
    A unit quaternion ``q_eb = [w, x, y, z]`` (Hamilton product, scalar first) is the *active* rotation
    that takes body vectors to earth vectors: ``v_e = R_eb(q_eb) @ v_b``. ``q`` and ``-q`` are the same
    attitude; functions here return the canonical sign ``w >= 0``.

Euler angles
    Roll φ, pitch θ, yaw ψ (radians), Tait-Bryan z-y-x: ``R_eb = Rz(ψ) @ Ry(θ) @ Rx(φ)``. The paper's
    direction-cosine matrix (Kasula et al., eqs. 31–35, ``R = R_X R_Y R_Z``) is the transpose,
    earth → body: ``dcm_from_euler(e) == matrix_from_euler(e).T``. Extraction follows eqs. 36–38 with
    ``atan2`` for the right quadrant. Positive pitch raises the nose, positive roll lowers the right wing,
    positive yaw turns the nose east.

Rates
    Euler rates are (dφ/dt, dθ/dt, dψ/dt) (paper eq. 39); body rates (p, q, r) are the angular velocity
    of body relative to earth, resolved in body axes. They are related by
    ``p = φ' − ψ' sin θ``, ``q = θ' cos φ + ψ' sin φ cos θ``, ``r = −θ' sin φ + ψ' cos φ cos θ``,
    singular at θ = ±90° (gimbal lock), where :class:`GimbalLockError` is raised.

Gravity and specific force
    Gravity in earth is ``[0, 0, +g]`` (down); an accelerometer measures specific force ``f = a − g``,
    so level and at rest ``f_b = [0, 0, −9.80665] m/s²``.

Attitude error
    ``attitude_error_rotvec(q_est, q_ref)`` is the rotation vector δ (body axes of the reference) with
    ``q_est = q_ref ⊗ exp(δ/2)``, i.e. the small-angle right-multiplied error used by the filter.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import RigInputError

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

__all__ = [
    "GRAVITY_E_M_S2",
    "GRAVITY_M_S2",
    "GimbalLockError",
    "attitude_error_rotvec",
    "body_rates_from_euler_rates",
    "dcm_from_euler",
    "euler_error_rad",
    "euler_from_dcm",
    "euler_from_matrix",
    "euler_from_quaternion",
    "euler_rates_from_body_rates",
    "interpolate_quaternions",
    "matrix_from_euler",
    "matrix_from_quaternion",
    "quaternion_canonical",
    "quaternion_conjugate",
    "quaternion_from_euler",
    "quaternion_from_matrix",
    "quaternion_from_rotvec",
    "quaternion_multiply",
    "quaternion_normalize",
    "rotate_vector",
    "rotvec_from_quaternion",
    "skew",
    "wrap_angle_rad",
]

FloatArray = NDArray[np.float64]

GRAVITY_M_S2 = 9.80665
"""Standard gravity (m/s²)."""
GRAVITY_E_M_S2: FloatArray = np.array([0.0, 0.0, GRAVITY_M_S2])
"""Gravity vector in the NED earth frame (points down, +z)."""

GIMBAL_LOCK_MIN_COS_PITCH = 1e-6
"""Below this |cos θ| the Euler-rate relation is singular and roll/yaw are not separable."""


class GimbalLockError(RigInputError):
    """The Euler-rate relation was asked for too close to θ = ±90°."""


def _f64(x: ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)


def wrap_angle_rad(angle_rad: ArrayLike) -> FloatArray:
    """Wrap angles to (−π, π]. Any shape."""
    a = _f64(angle_rad)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    # mod maps +π to −π; keep +π so that the interval is (−π, π].
    return np.where(wrapped <= -np.pi, np.pi, wrapped)


def skew(v: ArrayLike) -> FloatArray:
    """Cross-product matrix ``[v]x`` with ``skew(a) @ b == cross(a, b)``; ``v`` shape (3,)."""
    x, y, z = _f64(v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# --- quaternions -------------------------------------------------------------------------------------


def quaternion_normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternion(s), shape (..., 4) ``[w, x, y, z]``; raises on a zero or non-finite quaternion."""
    qa = _f64(q)
    n = np.linalg.norm(qa, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-12):
        raise RigInputError("quaternion has zero or non-finite norm")
    return _f64(qa / n)


def quaternion_canonical(q: ArrayLike) -> FloatArray:
    """Same attitude with the sign chosen so that ``w >= 0``; shape (..., 4)."""
    qa = _f64(q)
    sign = np.where(qa[..., :1] < 0.0, -1.0, 1.0)
    return _f64(qa * sign)


def quaternion_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate (inverse of a unit quaternion); shape (..., 4)."""
    return _f64(_f64(q) * np.array([1.0, -1.0, -1.0, -1.0]))


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product ``a ⊗ b`` (apply ``b`` first, then ``a``); shapes (..., 4), broadcast."""
    qa, qb = _f64(a), _f64(b)
    w1, x1, y1, z1 = np.moveaxis(qa, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(qb, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def _rotation(q: ArrayLike) -> Rotation:
    from scipy.spatial.transform import Rotation  # (imported where used: ~0.5 s of start-up)

    return Rotation.from_quat(quaternion_normalize(q), scalar_first=True)


def _quat(rot: Rotation) -> FloatArray:
    return quaternion_canonical(np.asarray(rot.as_quat(scalar_first=True), dtype=np.float64))


def rotate_vector(q_eb: ArrayLike, v_b: ArrayLike) -> FloatArray:
    """``v_e = R_eb(q_eb) v_b``; ``q_eb`` (..., 4), ``v_b`` (..., 3), broadcast."""
    return _f64(np.einsum("...ij,...j->...i", matrix_from_quaternion(q_eb), _f64(v_b)))


def matrix_from_quaternion(q_eb: ArrayLike) -> FloatArray:
    """Rotation matrix ``R_eb`` (body → earth), shape (..., 3, 3), from ``q_eb`` (..., 4)."""
    qa = quaternion_normalize(q_eb)
    w, x, y, z = np.moveaxis(qa, -1, 0)
    return _f64(np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    ))


def quaternion_from_matrix(R_eb: ArrayLike) -> FloatArray:
    """``q_eb`` (..., 4), canonical sign, from a rotation matrix ``R_eb`` (..., 3, 3).

    Batches go through scipy's ``Rotation.from_matrix``; one matrix (the vision estimator converts three a frame)
    by the same Shepperd method in Python floats (:func:`_quaternion_from_one_matrix`), without scipy's per-call
    overhead: ~11 µs instead of ~190 µs, identical for orthonormal matrices."""
    Ra = _f64(R_eb)
    flat = Ra.reshape(-1, 3, 3)
    if flat.shape[0] == 1:
        return _quaternion_from_one_matrix(flat[0].tolist()).reshape((*Ra.shape[:-2], 4))
    from scipy.spatial.transform import Rotation

    q = _quat(Rotation.from_matrix(flat))
    return q.reshape((*Ra.shape[:-2], 4))


def _quaternion_from_one_matrix(m: list[list[float]]) -> FloatArray:
    """:func:`quaternion_from_matrix` of one matrix (rows as Python floats): [w, x, y, z], w ≥ 0. As scipy: the
    largest of the diagonal and the trace picks the component computed from it, the others come from the
    off-diagonal sums and differences."""
    tr = m[0][0] + m[1][1] + m[2][2]
    dec = (m[0][0], m[1][1], m[2][2], tr)
    c = dec.index(max(dec))
    if c == 3:
        v = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1], 1.0 + tr]
    else:
        j, k = (c + 1) % 3, (c + 2) % 3
        v = [0.0, 0.0, 0.0, m[k][j] - m[j][k]]
        v[c] = 1.0 - tr + 2.0 * m[c][c]
        v[j] = m[j][c] + m[c][j]
        v[k] = m[k][c] + m[c][k]
    q = np.array([v[3], v[0], v[1], v[2]])
    q /= np.linalg.norm(q)
    return -q if q[0] < 0.0 else q


def quaternion_from_rotvec(rotvec: ArrayLike) -> FloatArray:
    """Quaternion (..., 4) of the rotation vector (..., 3) (axis × angle, radians)."""
    rv = _f64(rotvec)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle → 1/2 as angle → 0; use the series there to stay exact for tiny updates.
    small = angle < 1e-8
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), k * rv], axis=-1)


def rotvec_from_quaternion(q: ArrayLike) -> FloatArray:
    """Rotation vector (..., 3), angle in [0, π], of quaternion(s) (..., 4)."""
    qa = quaternion_canonical(quaternion_normalize(q))
    w = np.clip(qa[..., :1], -1.0, 1.0)
    v = qa[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    k = np.where(small, 2.0 / np.where(small, w, 1.0), angle / np.where(small, 1.0, s))
    return k * v


# --- Euler angles (paper eqs. 31–38) -------------------------------------------------------------------


def dcm_from_euler(euler_rad: ArrayLike) -> FloatArray:
    """The paper's DCM ``R = R_X R_Y R_Z`` (eq. 35), earth → body, shape (..., 3, 3)."""
    e = _f64(euler_rad)
    phi, theta, psi = np.moveaxis(e, -1, 0)
    cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    return np.stack(
        [
            np.stack([ct * cp, ct * sp, -st], axis=-1),
            np.stack([sf * st * cp - cf * sp, sf * st * sp + cf * cp, sf * ct], axis=-1),
            np.stack([cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct], axis=-1),
        ],
        axis=-2,
    )


def euler_from_dcm(dcm: ArrayLike) -> FloatArray:
    """Euler angles (..., 3) [φ, θ, ψ] from the paper's earth → body DCM, by eqs. 36–38 (with atan2).

    In the gimbal-lock band (cos θ below ``GIMBAL_LOCK_MIN_COS_PITCH``) roll and yaw are not separable:
    roll is set to 0 and the whole rotation about the vertical is returned as yaw.
    """
    R = _f64(dcm)
    r11, r12, r13 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r23, r33 = R[..., 1, 2], R[..., 2, 2]
    cos_theta = np.hypot(r11, r12)
    theta = np.arctan2(-r13, cos_theta)
    locked = cos_theta < GIMBAL_LOCK_MIN_COS_PITCH
    psi = np.where(locked, np.arctan2(-R[..., 1, 0], R[..., 1, 1]), np.arctan2(r12, r11))
    phi = np.where(locked, 0.0, np.arctan2(r23, r33))
    return np.stack([phi, theta, psi], axis=-1)


def matrix_from_euler(euler_rad: ArrayLike) -> FloatArray:
    """``R_eb = Rz(ψ) Ry(θ) Rx(φ)`` (body → earth), shape (..., 3, 3), from [φ, θ, ψ] (..., 3)."""
    return np.swapaxes(dcm_from_euler(euler_rad), -1, -2)


def euler_from_matrix(R_eb: ArrayLike) -> FloatArray:
    """Euler angles (..., 3) [φ, θ, ψ] from ``R_eb`` (..., 3, 3)."""
    return euler_from_dcm(np.swapaxes(_f64(R_eb), -1, -2))


def quaternion_from_euler(euler_rad: ArrayLike) -> FloatArray:
    """``q_eb`` (..., 4), canonical sign, from Euler angles [φ, θ, ψ] (..., 3), radians."""
    e = _f64(euler_rad)
    half = 0.5 * e
    cf, sf = np.cos(half[..., 0]), np.sin(half[..., 0])
    ct, st = np.cos(half[..., 1]), np.sin(half[..., 1])
    cp, sp = np.cos(half[..., 2]), np.sin(half[..., 2])
    q = np.stack(
        [
            cp * ct * cf + sp * st * sf,
            cp * ct * sf - sp * st * cf,
            cp * st * cf + sp * ct * sf,
            sp * ct * cf - cp * st * sf,
        ],
        axis=-1,
    )
    return quaternion_canonical(q)


def euler_from_quaternion(q_eb: ArrayLike) -> FloatArray:
    """Euler angles (..., 3) [φ, θ, ψ] in radians from ``q_eb`` (..., 4); see :func:`euler_from_dcm`."""
    return euler_from_matrix(matrix_from_quaternion(q_eb))


# --- rates ---------------------------------------------------------------------------------------------


def _check_gimbal(cos_theta: FloatArray, what: str) -> None:
    if np.any(np.abs(cos_theta) < GIMBAL_LOCK_MIN_COS_PITCH):
        raise GimbalLockError(f"{what}: pitch is within the gimbal-lock band of ±90°; Euler rates are singular")


def body_rates_from_euler_rates(euler_rad: ArrayLike, euler_rate_rad_s: ArrayLike) -> FloatArray:
    """Body rates [p, q, r] (..., 3) in rad/s from Euler angles and Euler rates (..., 3)."""
    e, d = _f64(euler_rad), _f64(euler_rate_rad_s)
    phi, theta = e[..., 0], e[..., 1]
    dphi, dtheta, dpsi = d[..., 0], d[..., 1], d[..., 2]
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    return np.stack(
        [dphi - dpsi * st, dtheta * cf + dpsi * sf * ct, -dtheta * sf + dpsi * cf * ct],
        axis=-1,
    )


def euler_rates_from_body_rates(euler_rad: ArrayLike, body_rate_rad_s: ArrayLike) -> FloatArray:
    """Euler rates [φ', θ', ψ'] (..., 3) in rad/s from Euler angles and body rates [p, q, r] (..., 3).

    Raises :class:`GimbalLockError` where |cos θ| < ``GIMBAL_LOCK_MIN_COS_PITCH``.
    """
    e, w = _f64(euler_rad), _f64(body_rate_rad_s)
    phi, theta = e[..., 0], e[..., 1]
    p, q, r = w[..., 0], w[..., 1], w[..., 2]
    sf, cf, ct = np.sin(phi), np.cos(phi), np.cos(theta)
    _check_gimbal(ct, "euler_rates_from_body_rates")
    tt = np.tan(theta)
    return np.stack(
        [p + (q * sf + r * cf) * tt, q * cf - r * sf, (q * sf + r * cf) / ct],
        axis=-1,
    )


# --- errors and interpolation ----------------------------------------------------------------------------


def attitude_error_rotvec(q_est: ArrayLike, q_ref: ArrayLike) -> FloatArray:
    """Rotation vector δ (..., 3), radians, with ``q_est = q_ref ⊗ exp(δ)``; sign of q irrelevant."""
    q_err = quaternion_multiply(quaternion_conjugate(quaternion_normalize(q_ref)), quaternion_normalize(q_est))
    return rotvec_from_quaternion(q_err)


def euler_error_rad(euler_est_rad: ArrayLike, euler_ref_rad: ArrayLike) -> FloatArray:
    """Per-axis Euler differences (..., 3), est − ref, each wrapped to (−π, π]."""
    return wrap_angle_rad(_f64(euler_est_rad) - _f64(euler_ref_rad))


def interpolate_quaternions(t_src_s: ArrayLike, q_src: ArrayLike, t_query_s: ArrayLike) -> FloatArray:
    """Spherical-linear interpolation of attitudes ``q_src`` (N, 4) at times ``t_src_s`` (N,) to
    ``t_query_s`` (M,); query times outside the source span are clamped to its ends."""
    t_src = _f64(t_src_s)
    t_q = np.clip(_f64(t_query_s), t_src[0], t_src[-1])
    from scipy.spatial.transform import Slerp

    slerp = Slerp(t_src, _rotation(q_src))
    return _quat(slerp(t_q))
