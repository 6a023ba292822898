"""Compiled (numba) output rows of the offline forward pass: the conversions of :func:`fusion.offline.fuse_offline`
from the batch kernel's rows (:data:`fusion.filter_kernels.NO` columns) to the fused attitude table, in one pass.

:func:`fused_rows` writes one row-major table (n, :data:`N_COLUMNS` or :data:`N_COLUMNS_TD`) in the column order of
the fused attitude CSV (:func:`fusion.formats.write_attitude_csv`), radians and rad/s (the writer scales to degrees):
time, Euler angles, Euler rates, Euler 1σ, quaternion (hemisphere-continuous), body rates, the upper triangle of the
attitude-error covariance, the effective gyro offset, NIS, flags, and with the time-offset state t̂_d and its 1σ;
plus the covariance (n, 3, 3). The arithmetic is that of the numpy code it replaces (:mod:`fusion.offline`,
:mod:`fusion.conventions`, :func:`fusion.filter_math.euler_rate_matrix` / :func:`~fusion.filter_math.euler_sigma_rad`),
operation for operation and in the same order (numpy's sums over 3 and 4 elements run left to right; einsum's
``ij,jk,ik->i`` over j, then k, from 0), so the values are the same bits; ``tests/test_output_kernels.py`` holds
the two paths equal. The one judgement not replicated bit for bit: the sign of the dot product of consecutive
quaternions (hemisphere continuity), summed left to right here, by einsum in numpy — they differ only when the
dot product is within rounding of 0 (consecutive attitudes 180° apart), never for a filter's output.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fusion.filter_kernels import O_B, O_BITS, O_C, O_DT, O_G, O_K, O_M, O_NIS, O_PATT, O_PTD, O_PTDTD, O_Q, O_TD, O_VX

if TYPE_CHECKING:
    from types import ModuleType

__all__ = ["N_COLUMNS", "N_COLUMNS_TD", "fused_rows"]

FloatArray = NDArray[np.float64]

# table columns (the fused CSV's order)
C_T, C_EULER, C_RATE, C_SIGMA, C_Q, C_W, C_COV, C_BIAS, C_NIS, C_FLAGS, C_TD, C_TD_SIGMA = (
    0, 1, 4, 7, 10, 14, 17, 23, 26, 27, 28, 29,
)
N_COLUMNS = 28
"""Columns without the time-offset state."""
N_COLUMNS_TD = 30
"""Columns with it (t̂_d, its 1σ)."""
_TRIU = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _norm4(a0: float, a1: float, a2: float, a3: float) -> float:
    return math.sqrt(((a0 * a0 + a1 * a1) + a2 * a2) + a3 * a3)


def _fused_rows_k(
    rows: FloatArray,
    i0: int,
    i1: int,
    t: FloatArray,
    t_ref: float,
    gyro: FloatArray,
    accel: FloatArray,
    to_vision: bool,
    min_cos: float,
    out: FloatArray,
    cov: Any,
    w_s: FloatArray,
) -> int:
    """Rows ``i0:i1`` of the batch kernel's ``rows`` into ``out`` (n, m) and ``cov`` (n, 3, 3); ``t`` (N,) relative
    sample times (s, the IMU delay taken off), ``t_ref`` added back; ``to_vision``: outputs in the vision clock
    (``fusion.offline._to_vision_clock``); ``min_cos`` the gimbal-lock bound of the Euler angles; ``w_s`` (n, 3)
    scratch. Returns 0, or −1 where a quaternion has a zero or non-finite norm (the numpy
    path then reports it)."""
    n = i1 - i0
    m = out.shape[1]
    td_cols = m >= N_COLUMNS_TD
    # pass 1: corrected body rate w = C u with u = g − (b + m) − G f − K dT, the effective offset g − u
    for r in range(n):
        i = i0 + r
        dT = rows[i, O_DT]
        u0 = 0.0
        u1 = 0.0
        u2 = 0.0
        for a in range(3):
            g = rows[i, O_G + 3 * a]
            gf = (g * accel[i, 0] + rows[i, O_G + 3 * a + 1] * accel[i, 1]) + rows[i, O_G + 3 * a + 2] * accel[i, 2]
            bias = rows[i, O_B + a] + rows[i, O_M + a]
            u = ((gyro[i, a] - bias) - gf) - rows[i, O_K + a] * dT
            out[r, C_BIAS + a] = gyro[i, a] - u
            if a == 0:
                u0 = u
            elif a == 1:
                u1 = u
            else:
                u2 = u
        for a in range(3):
            w_s[r, a] = (rows[i, O_C + 3 * a] * u0 + rows[i, O_C + 3 * a + 1] * u1) + rows[i, O_C + 3 * a + 2] * u2
    # pass 2: the attitude and P_att + vx I (in the vision clock), hemisphere, Euler angles, rates, 1σ
    pw = 0.0
    px = 0.0
    py = 0.0
    pz = 0.0
    negative = False
    for r in range(n):
        i = i0 + r
        td = rows[i, O_TD]
        var_td = rows[i, O_PTDTD]
        qw = rows[i, O_Q]
        qx = rows[i, O_Q + 1]
        qy = rows[i, O_Q + 2]
        qz = rows[i, O_Q + 3]
        if to_vision:
            ti = t[i]
            tau = ti + td
            # np.searchsorted(t, tau) (left) over the selected rows, from the row itself outwards
            if math.isnan(tau):
                k = n
            else:
                k = r
                while k > 0 and t[i0 + k - 1] >= tau:
                    k -= 1
                while k < n and t[i0 + k] < tau:
                    k += 1
            k = min(max(k, 1), max(n - 1, 1))
            kn = min(k, n - 1)
            j = k - 1 if abs(tau - t[i0 + k - 1]) <= abs(t[i0 + kn] - tau) else kn
            tj = t[i0 + j]
            h = tau - tj
            jn = j + 1 if h >= 0.0 else j - 1
            jn = min(max(jn, 0), n - 1)
            span = t[i0 + jn] - tj
            f = h / span if span != 0.0 else 0.0
            r0 = h * (w_s[j, 0] + 0.5 * f * (w_s[jn, 0] - w_s[j, 0]))
            r1 = h * (w_s[j, 1] + 0.5 * f * (w_s[jn, 1] - w_s[j, 1]))
            r2 = h * (w_s[j, 2] + 0.5 * f * (w_s[jn, 2] - w_s[j, 2]))
            angle = math.sqrt((r0 * r0 + r1 * r1) + r2 * r2)
            half = 0.5 * angle
            ks = 0.5 - angle * angle / 48.0 if angle < 1e-8 else math.sin(half) / angle
            dw, dx, dy, dz = math.cos(half), ks * r0, ks * r1, ks * r2
            jw = rows[i0 + j, O_Q]
            jx = rows[i0 + j, O_Q + 1]
            jy = rows[i0 + j, O_Q + 2]
            jz = rows[i0 + j, O_Q + 3]
            mw = jw * dw - jx * dx - jy * dy - jz * dz
            mx = jw * dx + jx * dw + jy * dz - jz * dy
            my = jw * dy - jx * dz + jy * dw + jz * dx
            mz = jw * dz + jx * dy - jy * dx + jz * dw
            nq = _norm4(mw, mx, my, mz)
            if not math.isfinite(nq) or nq < 1e-12:
                return -1
            qw, qx, qy, qz = mw / nq, mx / nq, my / nq, mz / nq
            wj0, wj1, wj2 = w_s[j, 0], w_s[j, 1], w_s[j, 2]
            c0 = rows[i0 + j, O_PTD]
            c1 = rows[i0 + j, O_PTD + 1]
            c2 = rows[i0 + j, O_PTD + 2]
            v = rows[i0 + j, O_PTDTD]
            for a in range(3):
                ca = c0 if a == 0 else (c1 if a == 1 else c2)
                wa = wj0 if a == 0 else (wj1 if a == 1 else wj2)
                for c in range(3):
                    cc = c0 if c == 0 else (c1 if c == 1 else c2)
                    wc = wj0 if c == 0 else (wj1 if c == 1 else wj2)
                    pj = rows[i0 + j, O_PATT + 3 * a + c] + rows[i0 + j, O_VX + a] * (1.0 if a == c else 0.0)
                    cov[r, a, c] = ((pj + ca * wc) + cc * wa) + wa * wc * v
        else:
            for a in range(3):
                for c in range(3):
                    cov[r, a, c] = rows[i, O_PATT + 3 * a + c] + rows[i, O_VX + a] * (1.0 if a == c else 0.0)
        # hemisphere continuity: the sign flips where consecutive (unflipped) quaternions have a negative dot product
        if r > 0 and ((qw * pw + qx * px) + qy * py) + qz * pz < 0.0:
            negative = not negative
        pw, px, py, pz = qw, qx, qy, qz
        if negative:
            qw, qx, qy, qz = qw * -1.0, qx * -1.0, qy * -1.0, qz * -1.0
        out[r, C_Q] = qw
        out[r, C_Q + 1] = qx
        out[r, C_Q + 2] = qy
        out[r, C_Q + 3] = qz
        # Euler angles: the rotation matrix of the normalised quaternion, eqs. 36-38 (fusion.conventions)
        nq = _norm4(qw, qx, qy, qz)
        if not math.isfinite(nq) or nq < 1e-12:
            return -1
        w, x, y, z = qw / nq, qx / nq, qy / nq, qz / nq
        r11 = 1.0 - 2.0 * (y * y + z * z)
        r12 = 2.0 * (x * y + w * z)  # (R_eb[1, 0])
        r13 = 2.0 * (x * z - w * y)  # (R_eb[2, 0])
        r21 = 2.0 * (x * y - w * z)  # (R_eb[0, 1])
        r22 = 1.0 - 2.0 * (x * x + z * z)
        r23 = 2.0 * (y * z + w * x)  # (R_eb[2, 1])
        r33 = 1.0 - 2.0 * (x * x + y * y)
        cos_theta = math.hypot(r11, r12)
        theta = math.atan2(-r13, cos_theta)
        if cos_theta < min_cos:
            psi = math.atan2(-r21, r22)
            phi = 0.0
        else:
            psi = math.atan2(r12, r11)
            phi = math.atan2(r23, r33)
        out[r, C_EULER] = phi
        out[r, C_EULER + 1] = theta
        out[r, C_EULER + 2] = psi
        # Euler rates W w and 1σ sqrt(diag(W P Wᵀ)) (fusion.filter_math.euler_rate_matrix: NaN at gimbal lock)
        ct = math.cos(theta)
        if abs(ct) >= 1e-6:
            sf, cf, tt = math.sin(phi), math.cos(phi), math.tan(theta)
            W00 = 1.0 + (0.0 * sf + 0.0 * cf) * tt
            W01 = 0.0 + (1.0 * sf + 0.0 * cf) * tt
            W02 = 0.0 + (0.0 * sf + 1.0 * cf) * tt
            W10 = 0.0 * cf - 0.0 * sf
            W11 = 1.0 * cf - 0.0 * sf
            W12 = 0.0 * cf - 1.0 * sf
            W20 = (0.0 * sf + 0.0 * cf) / ct
            W21 = (1.0 * sf + 0.0 * cf) / ct
            W22 = (0.0 * sf + 1.0 * cf) / ct
        else:
            W00 = W01 = W02 = W10 = W11 = W12 = W20 = W21 = W22 = math.nan
        w0, w1, w2 = w_s[r, 0], w_s[r, 1], w_s[r, 2]
        out[r, C_RATE] = (W00 * w0 + W01 * w1) + W02 * w2
        out[r, C_RATE + 1] = (W10 * w0 + W11 * w1) + W12 * w2
        out[r, C_RATE + 2] = (W20 * w0 + W21 * w1) + W22 * w2
        for a in range(3):
            Wa0 = W00 if a == 0 else (W10 if a == 1 else W20)
            Wa1 = W01 if a == 0 else (W11 if a == 1 else W21)
            Wa2 = W02 if a == 0 else (W12 if a == 1 else W22)
            acc = 0.0
            for jj in range(3):
                Wj = Wa0 if jj == 0 else (Wa1 if jj == 1 else Wa2)
                acc = acc + Wj * cov[r, jj, 0] * Wa0
                acc = acc + Wj * cov[r, jj, 1] * Wa1
                acc = acc + Wj * cov[r, jj, 2] * Wa2
            if acc < 0.0:  # noqa: PLR1730  (np.maximum(var, 0): NaN stays NaN, as max() need not keep it)
                acc = 0.0
            out[r, C_SIGMA + a] = math.sqrt(acc)
        out[r, C_T] = t[i] + t_ref
        out[r, C_W] = w0
        out[r, C_W + 1] = w1
        out[r, C_W + 2] = w2
        for c in range(6):
            ta, tb = _TRIU[c]
            out[r, C_COV + c] = cov[r, ta, tb]
        out[r, C_NIS] = rows[i, O_NIS]
        out[r, C_FLAGS] = float(np.int64(rows[i, O_BITS]))
        if td_cols:
            out[r, C_TD] = td
            out[r, C_TD_SIGMA] = math.sqrt(var_td if not var_td < 0.0 else 0.0)
    return 0


_BOUND: list[bool] = []


def _bind() -> None:
    """The kernel through numba's JIT (once per process; numba's disk cache)."""
    if _BOUND:
        return
    import numba

    from fusion.filter_kernels import _jit

    g = globals()
    g["_norm4"] = numba.njit(inline="always")(_norm4)
    g["_fused_rows_nb"] = _jit(_fused_rows_k, nogil=True)
    _BOUND.append(True)


def _kernel() -> Any:
    from fusion.kernels_aot import load

    aot: ModuleType | None = load()
    if aot is not None:
        return aot.fused_rows
    _bind()
    return _fused_rows_nb  # type: ignore[name-defined]  # noqa: F821  (bound by _bind)


def fused_rows(
    rows: FloatArray,
    sl: slice,
    t: FloatArray,
    t_ref: float,
    gyro: FloatArray,
    accel: FloatArray,
    *,
    time_offset: bool,
    to_vision: bool,
    min_cos: float,
    buffers: tuple[FloatArray, FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray] | None:
    """The fused table (n, :data:`N_COLUMNS_TD` with ``time_offset`` else :data:`N_COLUMNS`) and the covariance
    (n, 3, 3) of the batch kernel's ``rows[sl]`` (see :func:`_fused_rows_k`); None where a quaternion is degenerate.
    ``buffers``: (table, covariance, rate scratch (·, 3)) of at least n rows to fill (the results are their first n
    rows) instead of new arrays."""
    i0, i1 = int(sl.start), int(sl.stop)
    n = i1 - i0
    width = N_COLUMNS_TD if time_offset else N_COLUMNS
    if buffers is None:
        out, cov, w_s = np.empty((n, width)), np.empty((n, 3, 3)), np.empty((n, 3))
    else:
        out, cov, w_s = buffers[0][:n], buffers[1][:n], buffers[2][:n]
        if out.shape != (n, width) or cov.shape != (n, 3, 3) or w_s.shape != (n, 3):
            raise ValueError(f"fused_rows: buffers of shapes {[b.shape for b in buffers]} for {n} rows of {width}")
    code = _kernel()(
        np.ascontiguousarray(rows, dtype=np.float64),
        i0,
        i1,
        np.ascontiguousarray(t, dtype=np.float64),
        float(t_ref),
        np.ascontiguousarray(gyro, dtype=np.float64),
        np.ascontiguousarray(accel, dtype=np.float64),
        bool(to_vision),
        float(min_cos),
        out,
        cov,
        w_s,
    )
    return None if code != 0 else (out, cov)
