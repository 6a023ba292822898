"""Compiled (numba) kernels of the per-sample live API (:class:`fusion.ekf.AttitudeFilter` with the compiled
kernels selected): the fused estimate's numbers in one call.

The reference is the Python of :mod:`fusion.ekf` (``AttitudeFilter._predicted`` and ``estimate``, the scalar
forms of :mod:`fusion.filter_math`); the kernel evaluates the same expressions in the same order (tests pin the
two to round-off). Per sample the estimate was the largest part of the live API's cost: some forty scalar
expressions and a dozen Python calls, which one compiled call replaces.

Compiled with ``numba.njit(cache=True)`` on first use (``python -m fusion.live_kernels`` warms the cache;
``make`` runs it after installing).

The steady-sample step (:func:`stepper`, driven by :mod:`fusion.live_fast`) is the per-sample filter's whole
common path in one call: the output predictor, the integration of the due samples (with their covariance
blocks and a pending vision measurement, by the batch kernel's helpers of :mod:`fusion.filter_kernels`), the
history rows and the estimate.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion import filter_kernels as fk
from fusion.filter_kernels import _jit
from fusion.filter_records import FLAG_BITS

__all__ = ["EST_IN", "EST_OUT", "N_CAL", "O_PTD", "estimator", "stepper", "warm_up"]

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
_YAW_UNOBS = FLAG_BITS["yaw_unobserved"]


def _estimate_k(x: FloatArray, cal: FloatArray, P: FloatArray, out: FloatArray) -> None:
    """The fused estimate at the newest sample from the input vector ``x``, the calibration ``cal`` and the
    covariance ``P`` into ``out``
    (NaN Euler rates and 1σ at gimbal lock)."""
    # q = normalize(q_state ⊗ Δq) (filter_math.quat_mul, quat_normalize)
    qw, qx, qy, qz = fk._qnorm(*fk._qmul(x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]))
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


# --- the steady-sample step -------------------------------------------------------------------------------------
#
# One call per IMU sample of the per-sample filter (fusion.live_fast drives it): the output predictor's push of the
# new sample, the integration of every queued sample that is due and steady (no measurement due, no IMU gap, no
# gravity update, a known temperature reference) into the state vector ``x`` (the layout of fusion.filter_kernels:
# ErrorStateCore.advance's common branch, its covariance blocks and ErrorStateCore.flush_cov), one history row per
# integrated sample, then the estimate. Anything else stops the call (the Python filter takes that sample).

# queue rows Q (cap, QW): t, g (3), a (3), the predictor increment (4), temp (°C), temp given (1/0)
QW = 13
# history rows H (cap, HW): t, g (3), a (3), q (4), covariance block (11), m (3), dT, temp hold, temp, temp given,
# covariance generation (index into the Python list of the covariance arrays of this stretch)
HW = 31
H_T, H_G, H_A, H_Q, H_ACC, H_M, H_DTC, H_HOLD, H_TEMP, H_TFLAG, H_GEN = 0, 1, 4, 7, 11, 22, 25, 26, 27, 28, 29
# float work vector F: settings (NCF) | q_diag (n) | q_diag hold (n) | T (3n) | r (9) | predictor | estimate scratch
F_NEW_T, F_NEW_G, F_NEW_A, F_DQW = 0, 1, 4, 7  # offsets in the predictor block: newest t, g, a; Δq (4)
F_DUE, F_VCLOCK, F_VAR_RATE, F_YAW = 11, 12, 13, 14  # next due measurement time (inf: none); flags and rates
# the next pending vision measurement (the kernel applies it where it is the only one in its interval): the next
# one's due time (inf: none), its capture time, q (4), R (9), loaded (1/0); out: its filter time, the sample's temp
F_DUE2, F_MTCAM, F_MQ, F_MR, F_MOK, F_MT, F_MTEMP, F_MTFLAG = 15, 16, 17, 21, 30, 31, 32, 33
F_PRED = 34
# int work vector I: settings (NCI of fusion.filter_kernels) | queue head, queue length, history rows, covariance
# generation, event bits of the current interval, samples integrated
I_HEAD, I_LEN, I_NREC, I_GEN, I_BITS = 0, 1, 2, 3, 4
I_STEPS = 5  # samples integrated by the kernel in all (a count for tests and benchmarks)
I_LEN_ALL = 6
# return codes (low 3 bits; the number of samples integrated is the rest, ``r >> 3``)
R_DONE, R_PYTHON, R_SWAP, R_FULL, R_VISION = 0, 1, 2, 3, 4


def f_layout(n: int, ncf: int) -> tuple[int, int, int, int, int, int, int, int]:
    """Offsets in ``F`` for ``n`` error states: q_diag, q_diag hold, T, r, predictor, estimate input, calibration,
    total length."""
    o_qd = ncf
    o_qdh = o_qd + n
    o_t = o_qdh + n
    o_r = o_t + 3 * n
    o_pred = o_r + 9
    o_xe = o_pred + F_PRED
    o_cal = o_xe + EST_IN
    return o_qd, o_qdh, o_t, o_r, o_pred, o_xe, o_cal, o_cal + N_CAL


def _pop_k(Q: FloatArray, F: FloatArray, I: Any, pr: int, k: int) -> None:
    """The queue's head ``k`` out: Δq ← normalize(conj(dq0) ⊗ Δq) (AttitudeFilter.advance_imu)."""
    o = pr + F_DQW
    F[o], F[o + 1], F[o + 2], F[o + 3] = fk._qnorm(
        *fk._qmul(Q[k, 7], -Q[k, 8], -Q[k, 9], -Q[k, 10], F[o], F[o + 1], F[o + 2], F[o + 3])
    )
    I[I_HEAD] = (k + 1) % Q.shape[0]
    I[I_LEN] -= 1


def _vision_sample(
    x: FloatArray,
    P: FloatArray,
    Pn: FloatArray,
    Q: FloatArray,
    F: FloatArray,
    I: Any,
    ci: Any,
    T: FloatArray,
    r: FloatArray,
    cf: FloatArray,
    qd: FloatArray,
    qdh: FloatArray,
    pr: int,
    k: int,
    t1: float,
    span: float,
) -> bool:
    """ErrorStateCore.advance with one vision measurement in the interval (the batch kernel's helpers: nominal to
    its stamp, the covariance block flushed, the update, the rest of the interval), the covariance into ``Pn``;
    False (``x`` restored, nothing else changed): a re-initialisation, for the Python filter."""
    n = P.shape[0]
    xs = x.copy()
    Pn[:, :] = P
    g0 = np.empty(3)
    g1 = np.empty(3)
    gm = np.empty(3)
    fm = np.empty(3)
    for i in range(3):
        g0[i] = x[fk._G0 + i]
        g1[i] = Q[k, 1 + i]
        fm[i] = 0.5 * (x[fk._A0 + i] + Q[k, 4 + i])
    t0 = x[fk._T]
    tm = F[pr + F_MTCAM] + x[fk._TD]
    mt = tm if tm > t0 else t0
    f = (mt - t0) / span
    for i in range(3):
        gm[i] = g0[i] + f * (g1[i] - g0[i])
    if mt > t0:
        fk._propagate_nominal(x, ci, t0, g0, mt, gm, fm)
    fk._flush(x, Pn, T, r, cf, ci, qd, qdh)
    w0 = w1 = w2 = 0.0
    if ci[fk._CI_NTD]:
        _, _, _, w0, w1, w2 = fk._rate_terms(x, ci, gm[0], gm[1], gm[2], gm[0], gm[1], gm[2], fm[0], fm[1], fm[2])
    cnt = np.zeros(8, dtype=np.int64)
    mq = F[pr + F_MQ : pr + F_MQ + 4]
    R = F[pr + F_MR : pr + F_MR + 9].reshape((3, 3))
    code, bits = fk._vision(x, Pn, np.empty((n, n)), np.zeros(n), cf, ci, cnt, mt, mq, R, w0, w1, w2, np.zeros(3),
                            np.zeros((3, 3)), np.zeros(3))  # fmt: skip
    if code:
        x[:] = xs
        return False
    if t1 > mt:
        fk._propagate_nominal(x, ci, mt, gm, t1, g1, fm)
    ux, uy, uz, wx, wy, wz = fk._rate_terms(x, ci, g0[0], g0[1], g0[2], g1[0], g1[1], g1[2], fm[0], fm[1], fm[2])
    fk._accumulate(x, Pn, T, r, cf, ci, qd, qdh, span, ux, uy, uz, fm,
                   fk._qexp(wx * span, wy * span, wz * span))  # fmt: skip
    x[fk._T] = t1
    for i in range(3):
        x[fk._G0 + i] = Q[k, 1 + i]
        x[fk._A0 + i] = Q[k, 4 + i]
    I[I_BITS] = bits
    I[I_STEPS] += 1
    F[pr + F_MT] = mt
    F[pr + F_MTEMP] = Q[k, 11]
    F[pr + F_MTFLAG] = Q[k, 12]
    F[pr + F_MOK] = 0.0
    _pop_k(Q, F, I, pr, k)
    return True


def _step_k(
    x: FloatArray,
    P: FloatArray,
    Pn: FloatArray,
    Q: FloatArray,
    H: FloatArray,
    F: FloatArray,
    I: Any,  # (int64 array)
    ci: Any,
    out: FloatArray,
    t1: float,
    gx: float,
    gy: float,
    gz: float,
    ax: float,
    ay: float,
    az: float,
    temp: float,
    tflag: float,
    push: bool,
    fast: bool,
    limit: float,
) -> int:
    """See the block comment above; ``fast``: ``x``/``P`` are the state (else only the predictor runs)."""
    n = P.shape[0]
    ncf = fk.NCF
    o_qd, o_qdh, o_t, o_r = ncf, ncf + n, ncf + 2 * n, ncf + 5 * n
    o_pred = o_r + 9
    o_xe = o_pred + F_PRED
    o_cal = o_xe + EST_IN
    cf = F[0:ncf]
    qd = F[o_qd : o_qd + n]
    qdh = F[o_qdh : o_qdh + n]
    T = F[o_t : o_t + 3 * n].reshape((3, n))
    r = F[o_r : o_r + 9]
    pr = o_pred
    cap = Q.shape[0]
    # --- the output predictor: Δq ← Δq ⊗ exp(ω dt) of the new sample (AttitudeFilter.advance_imu)
    if push:
        pg0, pg1, pg2 = F[pr + F_NEW_G], F[pr + F_NEW_G + 1], F[pr + F_NEW_G + 2]
        fm0 = 0.5 * (F[pr + F_NEW_A] + ax)
        fm1 = 0.5 * (F[pr + F_NEW_A + 1] + ay)
        fm2 = 0.5 * (F[pr + F_NEW_A + 2] + az)
        _, _, _, wx, wy, wz = fk._rate_terms(x, ci, pg0, pg1, pg2, gx, gy, gz, fm0, fm1, fm2)
        dt = t1 - F[pr + F_NEW_T]
        c, dx, dy, dz = fk._qexp(wx * dt, wy * dt, wz * dt)
        F[pr + F_DQW], F[pr + F_DQW + 1], F[pr + F_DQW + 2], F[pr + F_DQW + 3] = fk._qmul(
            F[pr + F_DQW], F[pr + F_DQW + 1], F[pr + F_DQW + 2], F[pr + F_DQW + 3], c, dx, dy, dz
        )
        k = (I[I_HEAD] + I[I_LEN]) % cap
        Q[k, 0], Q[k, 1], Q[k, 2], Q[k, 3], Q[k, 4], Q[k, 5], Q[k, 6] = t1, gx, gy, gz, ax, ay, az
        Q[k, 7], Q[k, 8], Q[k, 9], Q[k, 10], Q[k, 11], Q[k, 12] = c, dx, dy, dz, temp, tflag
        I[I_LEN] += 1
        F[pr + F_NEW_T] = t1
        F[pr + F_NEW_G], F[pr + F_NEW_G + 1], F[pr + F_NEW_G + 2] = gx, gy, gz
        F[pr + F_NEW_A], F[pr + F_NEW_A + 1], F[pr + F_NEW_A + 2] = ax, ay, az
    steps = 0
    # --- the queued samples now older than the horizon, into the state while they are steady
    while I[I_LEN] > 0 and Q[I[I_HEAD], 0] <= limit:
        if not fast:
            return R_PYTHON
        k = I[I_HEAD]
        s1 = Q[k, 0]
        t0 = x[fk._T]
        span = s1 - t0
        due = not F[pr + F_DUE] > s1
        if span > cf[fk._CF_MAX_GAP]:
            return R_PYTHON + 8 * steps
        if due and (F[pr + F_MOK] == 0.0 or not F[pr + F_DUE2] > s1 or F[pr + F_YAW] != 0.0):
            return R_PYTHON + 8 * steps
        if ci[fk._CI_GRAV_ON]:
            ivl = cf[fk._CF_GRAV_IVL]
            if math.floor(s1 / ivl) != math.floor(t0 / ivl):
                lv = x[fk._LVT]
                if ci[fk._CI_GRAV_WITH_VISION] or math.isnan(lv) or s1 - lv > cf[fk._CF_VIS_TIMEOUT]:
                    return R_PYTHON + 8 * steps
        if ci[fk._CI_NK]:
            if Q[k, 12] != 0.0 and math.isfinite(Q[k, 11]):
                if math.isnan(x[fk._TREF]):
                    return R_PYTHON + 8 * steps  # the first temperature: the Python sets the reference
                x[fk._DTC] = Q[k, 11] - x[fk._TREF]
                x[fk._HOLD] = 0.0
            else:
                x[fk._HOLD] = 1.0
        if I[I_NREC] >= H.shape[0]:
            return R_FULL + 8 * steps
        if due:
            if _vision_sample(x, P, Pn, Q, F, I, ci, T, r, cf, qd, qdh, pr, k, s1, span):
                return R_VISION + 8 * (steps + 1)
            return R_PYTHON + 8 * steps
        _pop_k(Q, F, I, pr, k)
        # ErrorStateCore.advance, the common branch (no measurement in the interval)
        g1x, g1y, g1z, a1x, a1y, a1z = Q[k, 1], Q[k, 2], Q[k, 3], Q[k, 4], Q[k, 5], Q[k, 6]
        G0 = fk._G0
        A0 = fk._A0
        fmx = 0.5 * (x[A0] + a1x)
        fmy = 0.5 * (x[A0 + 1] + a1y)
        fmz = 0.5 * (x[A0 + 2] + a1z)
        ux, uy, uz, wx, wy, wz = fk._rate_terms(x, ci, x[G0], x[G0 + 1], x[G0 + 2], g1x, g1y, g1z, fmx, fmy, fmz)
        c, dx, dy, dz = fk._qexp(wx * span, wy * span, wz * span)
        x[0], x[1], x[2], x[3] = fk._qnorm(*fk._qmul(x[0], x[1], x[2], x[3], c, dx, dy, dz))
        o = fk._ACC
        nb = x[o] + span
        x[o] = nb
        x[o + 1] = x[o + 1] + ux * span
        x[o + 2] = x[o + 2] + uy * span
        x[o + 3] = x[o + 3] + uz * span
        x[o + 4] = x[o + 4] + fmx * span
        x[o + 5] = x[o + 5] + fmy * span
        x[o + 6] = x[o + 6] + fmz * span
        x[o + 7], x[o + 8], x[o + 9], x[o + 10] = fk._qmul(x[o + 7], x[o + 8], x[o + 9], x[o + 10], c, dx, dy, dz)
        swapped = False
        if nb >= cf[fk._CF_COV_IVL]:
            # flush_cov into the fresh array Pn (P is shared with the history and stays as it is)
            Pn[:, :] = P
            fk._flush(x, Pn, T, r, cf, ci, qd, qdh)
            I[I_GEN] += 1
            swapped = True
        x[fk._T] = s1
        x[G0], x[G0 + 1], x[G0 + 2] = g1x, g1y, g1z
        x[A0], x[A0 + 1], x[A0 + 2] = a1x, a1y, a1z
        I[I_BITS] = 0
        # the history row (DelayBuffer._push_record; the Python makes the records from the rows)
        j = I[I_NREC]
        H[j, H_T] = s1
        for i in range(3):
            H[j, H_G + i] = Q[k, 1 + i]
            H[j, H_A + i] = Q[k, 4 + i]
            H[j, H_M + i] = x[fk._M + i]
        for i in range(4):
            H[j, H_Q + i] = x[i]
        for i in range(11):
            H[j, H_ACC + i] = x[o + i]
        H[j, H_DTC] = x[fk._DTC]
        H[j, H_HOLD] = x[fk._HOLD]
        H[j, H_TEMP] = Q[k, 11]
        H[j, H_TFLAG] = Q[k, 12]
        H[j, H_GEN] = I[I_GEN]
        I[I_NREC] = j + 1
        I[I_STEPS] += 1
        steps += 1
        if swapped:
            return R_SWAP + 8 * steps
    if not fast:
        return R_DONE
    # --- the estimate at the newest sample (AttitudeFilter._estimate_compiled's inputs, then _estimate_k)
    xe = F[o_xe : o_xe + EST_IN]
    cal = F[o_cal : o_cal + N_CAL]
    for i in range(4):
        xe[I_Q + i] = x[i]
        xe[I_DQ + i] = F[pr + F_DQW + i]
    for i in range(3):
        xe[I_G + i] = F[pr + F_NEW_G + i]
        xe[I_A + i] = F[pr + F_NEW_A + i]
        xe[I_VX + i] = x[fk._VX + i]
        cal[i] = x[fk._B + i]
        cal[3 + i] = x[fk._M + i]
        cal[15 + i] = x[fk._K + i]
    for i in range(9):
        cal[6 + i] = x[fk._G + i]
        cal[18 + i] = x[fk._C + i]
    xe[I_DT] = x[fk._DTC]
    xe[I_LAG] = F[pr + F_NEW_T] - (x[fk._T] - x[fk._ACC])
    xe[I_VAR_RATE] = F[pr + F_VAR_RATE]
    xe[I_VCLOCK] = F[pr + F_VCLOCK]
    _estimate_nb(xe, cal, P, out)
    # ErrorStateCore.output_bits
    t = x[fk._T]
    b = I[I_BITS] | fk._INIT
    lv = x[fk._LVT]
    if not math.isnan(lv) and t - lv <= cf[fk._CF_VIS_TIMEOUT]:
        b |= fk._VIS_OK
    else:
        b |= fk._COAST
    lg = x[fk._LGT]
    if not math.isnan(lg) and t - lg <= 2.0 * cf[fk._CF_GRAV_IVL]:
        b |= fk._GRAV
    if x[fk._REJ] > 0.0:
        b |= fk._VIS_REJ
    if F[pr + F_YAW] != 0.0:
        b |= _YAW_UNOBS
    out[EST_OUT] = b
    return R_DONE + 8 * steps


_COMPILED: dict[str, Any] = {}
_estimate_nb: Any = None  # the compiled _estimate_k (bound by stepper())


def estimator() -> Any:
    """The compiled :func:`_estimate_k` (``x`` (EST_IN,), ``cal`` (N_CAL,), ``P`` (n, n) C-contiguous float64,
    ``out`` (EST_OUT,)), numba's dispatcher itself: the filter calls it once per sample."""
    k = _COMPILED.get("estimate")
    if k is None:
        fk._bind()  # (the quaternion helpers it calls)
        k = _COMPILED["estimate"] = _jit(_estimate_k)
    return k


def stepper() -> Any:
    """The compiled :func:`_step_k` (numba's dispatcher; one call per IMU sample, :mod:`fusion.live_fast`)."""
    k = _COMPILED.get("step")
    if k is None:
        fk._bind()  # (the helpers it calls: numba resolves them when it compiles this kernel)
        globals()["_estimate_nb"] = estimator()
        g = globals()
        for f in (_pop_k, _vision_sample):
            g[f.__name__] = _jit(f)
        k = _COMPILED["step"] = _jit(_step_k)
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
    times = {"estimate": time.perf_counter() - t0}
    # the steady-sample step, through a short live run (its vision branch too)
    from fusion.ekf import AttitudeFilter

    t0 = time.perf_counter()
    filt = AttitudeFilter(kernels="numba")
    for i in range(120):
        if i % 10 == 0:
            filt.add_vision(0.001 * i, (1.0, 0.0, 0.0, 0.0))
        filt.add_imu(0.001 * i, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665))
    times["step"] = time.perf_counter() - t0
    return times


if __name__ == "__main__":
    for name, secs in warm_up().items():
        print(f"{name}: {secs:.2f} s")
