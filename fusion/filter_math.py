"""Numeric kernels of the fusion filter: scalar quaternion helpers for the per-sample inner loop, the
covariance propagation and reset, the structured Joseph update, and the Euler-angle Jacobians.

Plain functions over floats and numpy arrays (no filter object), so that a compiled kernel can replace them.

The conversions of :mod:`fusion.conventions` work on numpy arrays of any shape; at 200+ Hz the per-call
overhead of numpy on a single 4-vector dominates, so the filter's propagation uses these plain-float
versions of the *same* conventions (Hamilton, ``[w, x, y, z]``, ``q_eb`` body → earth, right-multiplied
body-frame error ``q_true = q_est ⊗ exp(δθ)``). ``tests/test_fusion_filter.py`` pins them against
:mod:`fusion.conventions`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.conventions import body_rates_from_euler_rates

__all__ = [
    "Quat",
    "body_from_euler_matrix",
    "euler_from_quat",
    "euler_rate_matrix",
    "euler_rate_rows",
    "euler_sigma_rad",
    "inv3",
    "joseph_update_att",
    "propagate_cov",
    "quat_exp",
    "quat_log",
    "quat_mul",
    "quat_normalize",
    "reset_attitude_cov",
    "rot_matrix_rows",
    "transition_rows",
]

_GIMBAL_MIN_COS = 1e-6
"""As :data:`fusion.conventions.GIMBAL_LOCK_MIN_COS_PITCH`."""

Quat = tuple[float, float, float, float]
FloatArray = NDArray[np.float64]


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


def euler_sigma_rad(euler_rad: ArrayLike, P_att: ArrayLike, W: FloatArray | None = None) -> FloatArray:
    """1σ of roll, pitch, yaw (..., 3) from the body-axis attitude-error covariance ``P_att`` (..., 3, 3).

    ``δe = W(e) δθ`` with ``W`` the Euler-rate matrix (:func:`fusion.conventions.euler_rates_from_body_rates`
    applied to the unit vectors; ``W``: :func:`euler_rate_matrix` of ``euler_rad`` when the caller has it);
    NaN at gimbal lock.
    """
    e = np.asarray(euler_rad, dtype=np.float64)
    P = np.asarray(P_att, dtype=np.float64)
    if W is None:
        W = euler_rate_matrix(e)
    var = np.einsum("...ij,...jk,...ik->...i", W, P, W)
    return np.asarray(np.sqrt(np.maximum(var, 0.0)), dtype=np.float64)


def euler_rate_matrix(e: FloatArray) -> FloatArray:
    """``W`` (..., 3, 3) with ``ė = W ω``; NaN rows at gimbal lock. Column j is
    :func:`fusion.conventions.euler_rates_from_body_rates` of the unit vector j, the same operations (and bits)
    with the trigonometric functions evaluated once."""
    flat = e.reshape(-1, 3)
    out = np.full((flat.shape[0], 3, 3), np.nan)
    ok = np.abs(np.cos(flat[:, 1])) >= 1e-6
    if np.any(ok):
        ee = flat[ok]
        phi, theta = ee[:, 0], ee[:, 1]
        sf, cf, ct = np.sin(phi), np.cos(phi), np.cos(theta)
        tt = np.tan(theta)
        cols = np.empty((ee.shape[0], 3, 3))
        for j in range(3):
            p, q, r = (1.0 if j == 0 else 0.0), (1.0 if j == 1 else 0.0), (1.0 if j == 2 else 0.0)
            cols[:, 0, j] = p + (q * sf + r * cf) * tt
            cols[:, 1, j] = q * cf - r * sf
            cols[:, 2, j] = (q * sf + r * cf) / ct
        out[ok] = cols
    return out.reshape((*e.shape[:-1], 3, 3))


def body_from_euler_matrix(e: FloatArray) -> FloatArray:
    """``W⁻¹`` (3, 3) with ``ω = W⁻¹ ė`` at Euler angles ``e`` (3,) (defined everywhere)."""
    out = np.empty((3, 3))
    for j in range(3):
        unit = np.zeros(3)
        unit[j] = 1.0
        out[:, j] = body_rates_from_euler_rates(e, unit)
    return out


def inv3(S: FloatArray) -> FloatArray:
    """Inverse of a 3×3 matrix by cofactors (NaN for a singular one, which then fails every gate)."""
    a, b, c, d, e, f, g, h, i = S.ravel().tolist()
    A, B, Cc = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * Cc
    if det == 0.0 or not math.isfinite(det):
        return np.full((3, 3), math.nan)
    k = 1.0 / det
    return np.array(
        [
            [A * k, (c * h - b * i) * k, (b * f - c * e) * k],
            [B * k, (a * i - c * g) * k, (c * d - a * f) * k],
            [Cc * k, (b * g - a * h) * k, (a * e - b * d) * k],
        ]
    )


def joseph_update_att(
    P: FloatArray,
    z: FloatArray,
    R: FloatArray,
    H3: FloatArray | None,
    h_last: FloatArray | None = None,
    *,
    update_last: bool = True,
) -> tuple[FloatArray, FloatArray | None, float]:
    """Kalman update of a zero error state with covariance ``P`` (n, n) by ``z`` (3,) = ``H x + v``,
    ``H = [H3 0]`` (3, n) — only the attitude-error columns; ``H3`` (3, 3), None for the identity — and
    ``v ~ N(0, R)``. Returns ``(δx (n,), P⁺ (n, n), NIS)``; ``P⁺`` None when ``S`` is singular.

    ``h_last`` (3,): H also has this last column (the time-offset state: ``ω̂``). ``update_last`` False: the
    last state is a Schmidt "consider" state here (its gain row zeroed; the Joseph form below is exact for
    any gain, so P⁺ stays the covariance of the estimate).

    The Joseph form of filterpy's ``KalmanFilter.update``, ``P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ`` (kept
    positive semi-definite for any gain), evaluated without n×n×n products: with ``HP = H P`` (3, n),
    ``S = HP[:, :3] H3ᵀ + R``, ``K = HPᵀ S⁻¹``, ``A = P − K HP`` (= (I − K H) P) and
    ``A (I − K H)ᵀ = A − (A[:, :3] H3ᵀ) Kᵀ``; NIS = ``zᵀ S⁻¹ z``.
    """
    P3 = P[:3]
    if H3 is None:
        HP = P3
        S = P3[:, :3] + R
    else:
        HP = H3 @ P3
        S = HP[:, :3] @ H3.T + R
    if h_last is not None:
        HP = HP + np.outer(h_last, P[-1])
        hd = HP[:, -1]
        S = S + np.outer(hd, h_last) + np.outer(h_last, P[-1, :3] if H3 is None else H3 @ P[-1, :3])
    SI = inv3(S)
    y = SI @ z
    nis = float(z @ y)
    if not math.isfinite(nis):
        return np.zeros(P.shape[0]), None, math.nan
    K = HP.T @ SI
    if not update_last:
        K[-1] = 0.0
    A = P - K @ HP
    AH = A[:, :3] if H3 is None else A[:, :3] @ H3.T
    if h_last is not None:
        AH = AH + np.outer(A[:, -1], h_last)
    P_post = A + (K @ R - AH) @ K.T  # = A − A Hᵀ Kᵀ + K R Kᵀ in one product
    return K @ z, P_post, nis


def transition_rows(
    T: FloatArray,
    r: Sequence[float],
    C: Sequence[float],
    u: tuple[float, float, float],
    fm: tuple[float, float, float],
    dT: float,
    dt: float,
    n_calibration: int,
    n_g_sensitivity: int,
    n_temp: int,
    n_gm: int,
    n_td: int = 0,
) -> None:
    """Fill ``T`` (3, n) with the attitude rows of the error transition Φ over ``dt`` (s).

    ``r`` row-major R(ω dt) (9,), ``C`` row-major gyro correction (9,), ``u`` the mean bias-corrected raw rate
    (rad/s), ``fm`` the mean specific force (m/s²), ``dT`` the temperature offset (°C); the state counts select
    the columns: ``δθ⁺ = R(ω dt)ᵀ δθ − C dt δb + C U(u) dt δc − C F(f) dt δG − C dT dt δK − C dt δm``
    (the other states are random walks; the time offset, ``n_td`` = 1, only enters the vision measurement:
    a zero column). C U ≈ U and is used as U: C − I is a fraction of a percent, a
    second-order term.
    """
    ux, uy, uz = u
    c0, c1, c2, c3, c4, c5, c6, c7, c8 = [-c * dt for c in C]
    nc = n_calibration
    # Rows of T, concatenated (row-major 3 × n): attitude, bias, calibration, g-sensitivity columns.
    if nc == 9:
        vx, vy, vz = ux * dt, uy * dt, uz * dt
        row0 = [r[0], r[3], r[6], c0, c1, c2, vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        row1 = [r[1], r[4], r[7], c3, c4, c5, 0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0]
        row2 = [r[2], r[5], r[8], c6, c7, c8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, vx, vy, vz]
    elif nc == 3:
        # Diagonal δC: ω error = diag(u) δs (the off-diagonal C terms held at their estimate).
        row0 = [r[0], r[3], r[6], c0, c1, c2, ux * dt, 0.0, 0.0]
        row1 = [r[1], r[4], r[7], c3, c4, c5, 0.0, uy * dt, 0.0]
        row2 = [r[2], r[5], r[8], c6, c7, c8, 0.0, 0.0, uz * dt]
    else:
        row0 = [r[0], r[3], r[6], c0, c1, c2]
        row1 = [r[1], r[4], r[7], c3, c4, c5]
        row2 = [r[2], r[5], r[8], c6, c7, c8]
    if n_g_sensitivity:
        # ∂ω/∂δG_kj = −C[:, k] f_j  →  row i: −dt C_ik f_j for (k, j) row-major.
        fx, fy, fz = fm
        row0 += [c0 * fx, c0 * fy, c0 * fz, c1 * fx, c1 * fy, c1 * fz, c2 * fx, c2 * fy, c2 * fz]
        row1 += [c3 * fx, c3 * fy, c3 * fz, c4 * fx, c4 * fy, c4 * fz, c5 * fx, c5 * fy, c5 * fz]
        row2 += [c6 * fx, c6 * fy, c6 * fz, c7 * fx, c7 * fy, c7 * fz, c8 * fx, c8 * fy, c8 * fz]
    if n_temp:
        # ∂ω/∂δk_k = −C[:, k] dT  →  row i: −dt C_ik dT.
        row0 += [c0 * dT, c1 * dT, c2 * dT]
        row1 += [c3 * dT, c4 * dT, c5 * dT]
        row2 += [c6 * dT, c7 * dT, c8 * dT]
    if n_gm:
        # ∂ω/∂δm = −C (as the bias).
        row0 += [c0, c1, c2]
        row1 += [c3, c4, c5]
        row2 += [c6, c7, c8]
    if n_td:
        row0.append(0.0)
        row1.append(0.0)
        row2.append(0.0)
    T.flat[:] = row0 + row1 + row2


def propagate_cov(
    P0: FloatArray,
    T: FloatArray,
    q_diag_rate: FloatArray,
    dt: float,
    gap_var_rate: float,
    gm_from: int,
    gm_phi: float,
    gm_var: float,
) -> FloatArray:
    """``Φ P Φᵀ + Q dt`` as a new (n, n) array (``P0`` is left alone: earlier states keep references to it).

    ``Φ = [[T], [0 I]]`` with ``T`` (3, n) from :func:`transition_rows` — only the attitude rows differ from I,
    so one 3×n product serves: ``M = T P``; ``P⁺[:3, :3] = M Tᵀ``, ``P⁺[:3, 3:] = M[:, 3:]`` (and its
    transpose), ``P⁺[3:, 3:] = P[3:, 3:]``. ``q_diag_rate`` (n,) noise density per error state,
    ``gap_var_rate`` extra attitude variance per second (rad²/s). Gauss–Markov states from index
    ``gm_from`` (0: none): φ = ``gm_phi`` on Φ's diagonal (rows and columns scaled; the attitude rows already
    hold T's −C dt columns for them; the 3 states from there), noise ``(1 − φ²) gm_var``.
    """
    M = T @ P0
    P = P0.copy()
    P[:3, :3] = M @ T.T
    Mb = M[:, 3:]
    P[:3, 3:] = Mb
    P[3:, :3] = Mb.T
    diag = P.reshape(-1)[:: P.shape[0] + 1]  # a view of P's diagonal
    diag += q_diag_rate * dt
    if gap_var_rate:
        diag[:3] += gap_var_rate * dt
    if gm_from:
        o = gm_from
        P[o : o + 3, :] *= gm_phi
        P[:, o : o + 3] *= gm_phi
        diag[o : o + 3] += (1.0 - gm_phi * gm_phi) * gm_var
    return P


def reset_attitude_cov(P: FloatArray, dth: tuple[float, float, float]) -> None:
    """Error reset after injecting ``δθ`` (rad), in place: ``P ← G P Gᵀ``, ``G = blockdiag(I − [δθ/2]×, I)``.

    The error is now expressed about the corrected attitude (first order); only the attitude rows and
    columns change (two 3×n products).
    """
    hx, hy, hz = 0.5 * dth[0], 0.5 * dth[1], 0.5 * dth[2]
    G3 = np.array([[1.0, hz, -hy], [-hz, 1.0, hx], [hy, -hx, 1.0]])
    top = G3 @ P[:3, :]  # rows G3 P[:3], then the columns by symmetry
    Pb = top[:, 3:]
    P[:3, 3:] = Pb
    P[3:, :3] = Pb.T
    P[:3, :3] = top[:, :3] @ G3.T
