"""Compiled (numba) kernels of the per-sample live API (:class:`fusion.ekf.AttitudeFilter` with the compiled
kernels selected): the fused estimate's numbers in one call.

The reference is the Python of :mod:`fusion.ekf` (``AttitudeFilter._predicted`` and ``estimate``, the scalar
forms of :mod:`fusion.filter_math`); the kernel evaluates the same expressions in the same order (tests pin the
two to round-off). Per sample the estimate was the largest part of the live API's cost: some forty scalar
expressions and a dozen Python calls, which one compiled call replaces.

Compiled with ``numba.njit(cache=True)`` on first use (``python -m fusion.live_kernels`` warms the cache;
``make`` runs it after installing).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.filter_kernels import _jit

__all__ = ["EST_IN", "EST_OUT", "N_CAL", "O_PTD", "estimator", "warm_up"]

FloatArray = NDArray[np.float64]

# input vector (EST_IN,)
I_Q, I_DQ, I_G, I_A = 0, 4, 8, 11  # state attitude, predictor increment product, newest raw gyro and accelerometer
I_DT, I_VX = 14, 15  # temperature offset (°C); vision's correlated excess variance, forward (3)
I_LAG, I_VAR_RATE, I_VCLOCK = 18, 19, 20  # output lag (s), attitude variance growth (rad²/s), vision clock (1/0)
EST_IN = 21
N_CAL = 27
"""Length of the calibration vector: b (3), m (3), G (9), K (3), C (9) (they change at updates only)."""
# output vector (EST_OUT,): the fused estimate's layout of fusion.ekf (q, e, ė, ω, σ, bias, P_att 9, C 9), then σ_td²
O_PTD = 37
EST_OUT = 38

_GIMBAL_MIN_COS = 1e-6  # fusion.filter_math._GIMBAL_MIN_COS


def _estimate_k(x: FloatArray, cal: FloatArray, P: FloatArray, out: FloatArray) -> None:
    """The fused estimate at the newest sample from the input vector ``x``, the calibration ``cal`` and the
    covariance ``P`` into ``out``
    (NaN Euler rates and 1σ at gimbal lock)."""
    # q = normalize(q_state ⊗ Δq) (filter_math.quat_mul, quat_normalize)
    w1, x1, y1, z1 = x[0], x[1], x[2], x[3]
    w2, x2, y2, z2 = x[4], x[5], x[6], x[7]
    qw = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    qx = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    qy = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    qz = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if qw < 0.0:
        nq = -nq
    qw, qx, qy, qz = qw / nq, qx / nq, qy / nq, qz / nq
    # effective bias b + m + G f + K dT at the newest specific force, and the corrected rate C (g − bias)
    f0, f1, f2 = x[I_A], x[I_A + 1], x[I_A + 2]
    d = x[I_DT]
    G, K, C = 6, 15, 18
    b0 = cal[0] + cal[3] + cal[G] * f0 + cal[G + 1] * f1 + cal[G + 2] * f2 + cal[K] * d
    b1 = cal[1] + cal[4] + cal[G + 3] * f0 + cal[G + 4] * f1 + cal[G + 5] * f2 + cal[K + 1] * d
    b2 = cal[2] + cal[5] + cal[G + 6] * f0 + cal[G + 7] * f1 + cal[G + 8] * f2 + cal[K + 2] * d
    ux, uy, uz = x[I_G] - b0, x[I_G + 1] - b1, x[I_G + 2] - b2
    wx = cal[C] * ux + cal[C + 1] * uy + cal[C + 2] * uz
    wy = cal[C + 3] * ux + cal[C + 4] * uy + cal[C + 5] * uz
    wz = cal[C + 6] * ux + cal[C + 7] * uy + cal[C + 8] * uz
    # attitude covariance + vision's correlated excess + the growth over the output lag (+ the vision clock's terms)
    p = np.empty(9)
    for i in range(3):
        for j in range(3):
            p[3 * i + j] = P[i, j]
    p[0] += x[I_VX]
    p[4] += x[I_VX + 1]
    p[8] += x[I_VX + 2]
    lag = x[I_LAG]
    if lag > 0.0:
        grow = x[I_VAR_RATE] * lag
        p[0] += grow
        p[4] += grow
        p[8] += grow
    v = P[P.shape[0] - 1, P.shape[0] - 1]
    if x[I_VCLOCK] != 0.0:  # ekf._vision_clock_cov
        n1 = P.shape[0] - 1
        cc = (P[0, n1], P[1, n1], P[2, n1])
        ww = (wx, wy, wz)
        for i in range(3):
            for j in range(3):
                p[3 * i + j] = p[3 * i + j] + (cc[i] * ww[j] + ww[i] * cc[j] + v * ww[i] * ww[j])
    # Euler angles (filter_math.euler_from_quat)
    r0 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r1 = 2.0 * (qx * qy - qw * qz)
    r3 = 2.0 * (qx * qy + qw * qz)
    r4 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r6 = 2.0 * (qx * qz - qw * qy)
    r7 = 2.0 * (qy * qz + qw * qx)
    r8 = 1.0 - 2.0 * (qx * qx + qy * qy)
    cos_theta = math.hypot(r0, r3)
    theta = math.atan2(-r6, cos_theta)
    if cos_theta < _GIMBAL_MIN_COS:
        e0, e1, e2 = 0.0, theta, math.atan2(-r1, r4)
    else:
        e0, e1, e2 = math.atan2(r7, r8), theta, math.atan2(r3, r0)
    out[0], out[1], out[2], out[3] = qw, qx, qy, qz
    out[4], out[5], out[6] = e0, e1, e2
    # Euler rates and 1σ (filter_math.euler_rate_rows; NaN at gimbal lock)
    sf, cf = math.sin(e0), math.cos(e0)
    ct = math.cos(e1)
    if abs(ct) < _GIMBAL_MIN_COS:
        for i in range(7, 10):
            out[i] = math.nan
        for i in range(13, 16):
            out[i] = math.nan
    else:
        tt = math.sin(e1) / ct
        W = (1.0, sf * tt, cf * tt, 0.0, cf, -sf, 0.0, sf / ct, cf / ct)
        for k in range(3):
            a, bb, cw = W[3 * k], W[3 * k + 1], W[3 * k + 2]
            out[7 + k] = a * wx + bb * wy + cw * wz
            var = (
                a * (a * p[0] + bb * p[1] + cw * p[2])
                + bb * (a * p[3] + bb * p[4] + cw * p[5])
                + cw * (a * p[6] + bb * p[7] + cw * p[8])
            )
            out[13 + k] = math.sqrt(max(var, 0.0))
    out[10], out[11], out[12] = wx, wy, wz
    out[16], out[17], out[18] = b0, b1, b2
    for i in range(9):
        out[19 + i] = p[i]
        out[28 + i] = cal[C + i]
    out[O_PTD] = v


_COMPILED: dict[str, Any] = {}


def estimator() -> Any:
    """The compiled :func:`_estimate_k` (``x`` (EST_IN,), ``cal`` (N_CAL,), ``P`` (n, n) C-contiguous float64,
    ``out`` (EST_OUT,)), numba's dispatcher itself: the filter calls it once per sample."""
    k = _COMPILED.get("estimate")
    if k is None:
        k = _COMPILED["estimate"] = _jit(_estimate_k)
    return k


def warm_up() -> dict[str, float]:
    """Compile (or load from the cache) the kernels on a small case; seconds per kernel."""
    import time

    t0 = time.perf_counter()
    x = np.zeros(EST_IN)
    x[I_Q] = x[I_DQ] = 1.0
    cal = np.zeros(N_CAL)
    cal[18] = cal[22] = cal[26] = 1.0
    estimator()(x, cal, np.eye(16), np.zeros(EST_OUT))
    return {"estimate": time.perf_counter() - t0}


if __name__ == "__main__":
    for name, secs in warm_up().items():
        print(f"{name}: {secs:.2f} s")
