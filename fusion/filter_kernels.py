"""Compiled (numba) kernels of the fusion filter, and the choice between them and the numpy reference.

:mod:`fusion.filter_math` is the reference: plain Python and numpy, readable, pinned by the tests. This module
holds the same equations compiled with ``numba.njit(cache=True)``:

- :func:`propagate_cov`, :func:`joseph_update_att`, :func:`reset_attitude_cov` — drop-in replacements of the
  reference functions (same arguments, same results to round-off) used by the per-sample filter
  (:mod:`fusion.filter_core`) when the compiled kernels are selected;
- :func:`run_batch` — the offline forward pass of the steady filter (initialised, no IMU gap, no
  re-initialisation) over whole arrays: IMU propagation with the covariance accumulated over blocks of IMU
  intervals, vision (attitude + time offset) and gravity updates with their injection and reset, one output row
  per IMU sample. :mod:`fusion.filter_batch` drives it and hands every other sample to the reference filter.

Exploited structure: the error transition differs from I only in its 3 attitude rows (Φ P Φᵀ is one 3×n product,
written in place); the transition is accumulated between updates (one covariance step per block of
``covariance_interval_s``); the vision measurement touches the attitude columns and the time-offset column only
(``H P`` is 3×n, the Joseph form needs no n×n×n product).

Selection: ``RIG_FUSION_KERNELS=numpy`` in the environment selects the numpy reference everywhere; the filter
and ``fuse_offline`` also take ``kernels="numpy" | "numba"`` per instance. Compiled code is cached on disk
(numba's ``cache=True``: next to this file, or in the user's cache directory when the package directory is not
writable, or ``NUMBA_CACHE_DIR``); where no cache location is writable the kernels compile in memory each run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from fusion.filter_core import ErrorStateCore

__all__ = [
    "NO",
    "NX",
    "joseph_update_att",
    "propagate_cov",
    "reset_attitude_cov",
    "run_batch",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
F = TypeVar("F", bound=Callable[..., Any])

def _jit(fn: F, *, nogil: bool = False) -> F:
    """``numba.njit(cache=True)``; without a writable cache location, compiled in memory (no cache). ``nogil``: the
    GIL released while it runs (the offline kernels, which other threads may run beside: the CSV writer's)."""
    import numba

    try:
        return cast(F, numba.njit(cache=True, nogil=nogil)(fn))
    except RuntimeError:  # "cannot cache function ...: no locator available" (read-only install, no home)
        return cast(F, numba.njit(nogil=nogil)(fn))


# --- state layout of the batch kernel --------------------------------------------------------------------------

# x (NX,): the nominal state and the bookkeeping of fusion.filter_state.FilterState / ErrorStateCore
_Q, _B, _C, _G, _K, _M = 0, 4, 7, 16, 25, 28
_DTC, _TD = 31, 32  # temperature offset (°C), time offset t̂_d (s)
_ACC = 33  # pending covariance block: Σdt, Σu dt (3), Σf dt (3), product of the increments (4) → 33..43
_NIS, _LVT, _RST, _LGT = 44, 45, 46, 47  # latest NIS; last vision / first rejection / last gravity time (NaN: None)
_VX = 48  # vision's correlated excess variance (6)
_T, _G0, _A0 = 54, 55, 58  # state time, raw gyro and accelerometer sample there
_REJ, _NACC, _HOLD, _TREF = 61, 62, 63, 64  # rejections in a row, accepted since init, temp hold, T_ref (NaN)
NX = 65
"""Length of the batch kernel's state vector."""


def state_vector(core: ErrorStateCore) -> tuple[float, ...]:
    """The kernels' state vector ``x`` (:data:`NX` values, the layout above) of the Python filter's ``core``
    (None as NaN); :func:`load_state_vector` is its inverse."""
    st = core.st
    acc = st.acc
    return (
        *st.q, *st.b, *st.C, *st.G, *st.K, *st.m, st.temp_offset_c, st.td, *acc[:7], *acc[7], st.nis,
        _nan(st.last_vision_t), _nan(st.rej_since_t), _nan(st.last_gravity_t), *core.vis_excess,
        _nan(core.t), *core.g, *core.a, st.rej_count, st.accepted_since_init, 1.0 if st.temp_hold else 0.0,
        _nan(core.temp_ref_c),
    )  # fmt: skip


def load_state_vector(core: ErrorStateCore, v: list[float]) -> None:
    """The Python filter's ``core`` from the kernels' state vector ``v`` (``x.tolist()``; NaN as None): every field
    :func:`state_vector` packs. The covariance and the core's other fields are the caller's."""
    st = core.st
    st.q = (v[_Q], v[_Q + 1], v[_Q + 2], v[_Q + 3])
    st.b = (v[_B], v[_B + 1], v[_B + 2])
    st.C = tuple(v[_C : _C + 9])
    st.G = tuple(v[_G : _G + 9])
    st.K = (v[_K], v[_K + 1], v[_K + 2])
    st.m = (v[_M], v[_M + 1], v[_M + 2])
    st.temp_offset_c = v[_DTC]
    st.td = v[_TD]
    a = v[_ACC : _ACC + 11]
    st.acc = (a[0], a[1], a[2], a[3], a[4], a[5], a[6], (a[7], a[8], a[9], a[10]))
    st.nis = v[_NIS]
    st.last_vision_t = _none(v[_LVT])
    st.rej_since_t = _none(v[_RST])
    st.last_gravity_t = _none(v[_LGT])
    core.vis_excess = tuple(v[_VX : _VX + 6])
    core.t = v[_T]
    core.g = (v[_G0], v[_G0 + 1], v[_G0 + 2])
    core.a = (v[_A0], v[_A0 + 1], v[_A0 + 2])
    st.rej_count = round(v[_REJ])
    st.accepted_since_init = round(v[_NACC])
    st.temp_hold = v[_HOLD] != 0.0
    core.temp_ref_c = _none(v[_TREF])


def _nan(v: float | None) -> float:
    return math.nan if v is None else float(v)


def _none(v: float) -> float | None:
    return None if math.isnan(v) else float(v)

# cf (float settings)
_CF_TD_MAX, _CF_TD_MIN_RATE2, _CF_GM_TAU, _CF_GM_VAR, _CF_COV_IVL, _CF_GATE_V, _CF_GATE_G, _CF_RGRAV = range(8)
_CF_ARM = 8  # 8..10
_CF_MAX_GAP, _CF_GRAV_IVL, _CF_VIS_TIMEOUT, _CF_REINIT_AFTER, _CF_RHO, _CF_VIS_TAU = range(11, 17)
_CF_GRAV_GATE, _CF_GRAV_MAX_RATE, _CF_MAX_FUTURE = 17, 18, 19
NCF = 20
# ci (int settings)
_CI_NC, _CI_NG, _CI_NK, _CI_NM, _CI_NTD, _CI_OM, _CI_USE_ARM, _CI_GRAV_ON, _CI_GRAV_WITH_VISION = range(9)
_CI_INIT_CONFIRM_UPD, _CI_INIT_CONFIRM_REJ, _CI_REINIT_MIN_REJ = 9, 10, 11
NCI = 12
# counters
CNT_NAMES = (
    "imu_samples",
    "vision_received",
    "vision_accepted",
    "vision_rejected",
    "gravity_accepted",
    "gravity_rejected",
    "gravity_skipped",
)
# output row (NO,) per IMU sample
O_Q, O_B, O_M, O_C, O_G, O_K, O_PATT, O_PTD, O_PTDTD, O_VX, O_TD, O_NIS, O_BITS, O_DT = (
    0, 4, 7, 10, 19, 28, 31, 40, 43, 44, 50, 51, 52, 53,
)
NO = 54
"""Columns of the batch kernel's output rows."""

# batch return codes
DONE, STEP, GIVE_UP = 0, 1, 2
"""run_batch stopped at the end; at a sample the reference filter must take; at an event it cannot reproduce."""

_INIT, _VIS_OK, _COAST, _GRAV, _VIS_REJ = 1, 2, 4, 8, 16
_GRAVITY_M_S2 = 9.80665  # fusion.conventions.GRAVITY_M_S2 (a compiled kernel cannot read the module)


# --- drop-in kernels (same arguments as fusion.filter_math's) ---------------------------------------------------


def _propagate_cov_k(
    P: FloatArray,
    T: FloatArray,
    qd: FloatArray,
    dt: float,
    gap_var_rate: float,
    gm_from: int,
    gm_phi: float,
    gm_var: float,
) -> None:
    """``P ← Φ P Φᵀ + Q dt`` in place: see :func:`fusion.filter_math.propagate_cov`."""
    P0 = P
    n = P0.shape[0]
    M = np.zeros((3, n))
    for r in range(3):
        for k in range(n):
            tk = T[r, k]
            if tk != 0.0:
                for c in range(n):
                    M[r, c] += tk * P0[k, c]
    for a in range(3):
        for b in range(3):
            s = 0.0
            for k in range(n):
                s += M[a, k] * T[b, k]
            P[a, b] = s
        for c in range(3, n):
            P[a, c] = M[a, c]
            P[c, a] = M[a, c]
    for i in range(n):
        P[i, i] += qd[i] * dt
    if gap_var_rate != 0.0:
        for i in range(3):
            P[i, i] += gap_var_rate * dt
    if gm_from:
        o = gm_from
        for i in range(o, o + 3):
            for c in range(n):
                P[i, c] *= gm_phi
        for r in range(n):
            for i in range(o, o + 3):
                P[r, i] *= gm_phi
        for i in range(o, o + 3):
            P[i, i] += (1.0 - gm_phi * gm_phi) * gm_var


def _inv3_k(S: FloatArray, out: FloatArray) -> bool:
    """Cofactor inverse of a 3×3 into ``out`` (False for a singular / non-finite one), as filter_math.inv3."""
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 0], S[1, 1], S[1, 2]
    g, h, i = S[2, 0], S[2, 1], S[2, 2]
    A, B, Cc = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * Cc
    if det == 0.0 or not math.isfinite(det):
        return False
    k = 1.0 / det
    out[0, 0], out[0, 1], out[0, 2] = A * k, (c * h - b * i) * k, (b * f - c * e) * k
    out[1, 0], out[1, 1], out[1, 2] = B * k, (a * i - c * g) * k, (c * d - a * f) * k
    out[2, 0], out[2, 1], out[2, 2] = Cc * k, (b * g - a * h) * k, (a * e - b * d) * k
    return True


def _joseph_k(
    P: FloatArray,
    z: FloatArray,
    R: FloatArray,
    H3: FloatArray,
    has_h3: bool,
    h: FloatArray,
    has_h: bool,
    update_last: bool,
    dx: FloatArray,
    P_post: FloatArray,
) -> float:
    """:func:`fusion.filter_math.joseph_update_att` into ``dx`` (n,) and ``P_post`` (n, n); returns the NIS
    (NaN: ``S`` singular, nothing written). ``H = [H3 0 h]`` (``has_h3`` False: H3 = I; ``has_h`` False: no last
    column)."""
    n = P.shape[0]
    HP = np.empty((3, n))
    if has_h3:
        for r in range(3):
            for c in range(n):
                HP[r, c] = H3[r, 0] * P[0, c] + H3[r, 1] * P[1, c] + H3[r, 2] * P[2, c]
    else:
        HP[:, :] = P[:3, :]
    S = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            if has_h3:
                S[r, c] = HP[r, 0] * H3[c, 0] + HP[r, 1] * H3[c, 1] + HP[r, 2] * H3[c, 2] + R[r, c]
            else:
                S[r, c] = HP[r, c] + R[r, c]
    if has_h:
        last = n - 1
        for r in range(3):
            for c in range(n):
                HP[r, c] += h[r] * P[last, c]
        pl = np.empty(3)
        for c in range(3):
            if has_h3:
                pl[c] = H3[c, 0] * P[last, 0] + H3[c, 1] * P[last, 1] + H3[c, 2] * P[last, 2]
            else:
                pl[c] = P[last, c]
        for r in range(3):
            for c in range(3):
                S[r, c] += HP[r, last] * h[c] + h[r] * pl[c]
    SI = np.empty((3, 3))
    if not _inv3_k(S, SI):
        return math.nan
    y0 = SI[0, 0] * z[0] + SI[0, 1] * z[1] + SI[0, 2] * z[2]
    y1 = SI[1, 0] * z[0] + SI[1, 1] * z[1] + SI[1, 2] * z[2]
    y2 = SI[2, 0] * z[0] + SI[2, 1] * z[1] + SI[2, 2] * z[2]
    nis = z[0] * y0 + z[1] * y1 + z[2] * y2
    if not math.isfinite(nis):
        return math.nan
    Kg = np.empty((n, 3))
    for r in range(n):
        for c in range(3):
            Kg[r, c] = HP[0, r] * SI[0, c] + HP[1, r] * SI[1, c] + HP[2, r] * SI[2, c]
    if not update_last:
        Kg[n - 1, :] = 0.0
    # A = P − K HP
    for r in range(n):
        k0, k1, k2 = Kg[r, 0], Kg[r, 1], Kg[r, 2]
        for c in range(n):
            P_post[r, c] = P[r, c] - (k0 * HP[0, c] + k1 * HP[1, c] + k2 * HP[2, c])
    # W = K R − A Hᵀ (n, 3); P⁺ = A + W Kᵀ
    W = np.empty((n, 3))
    for r in range(n):
        for c in range(3):
            kr = Kg[r, 0] * R[0, c] + Kg[r, 1] * R[1, c] + Kg[r, 2] * R[2, c]
            ah = P_post[r, 0] * H3[c, 0] + P_post[r, 1] * H3[c, 1] + P_post[r, 2] * H3[c, 2] if has_h3 else P_post[r, c]
            if has_h:
                ah += P_post[r, n - 1] * h[c]
            W[r, c] = kr - ah
    for r in range(n):
        w0, w1, w2 = W[r, 0], W[r, 1], W[r, 2]
        for c in range(n):
            P_post[r, c] += w0 * Kg[c, 0] + w1 * Kg[c, 1] + w2 * Kg[c, 2]
    for r in range(n):
        dx[r] = Kg[r, 0] * z[0] + Kg[r, 1] * z[1] + Kg[r, 2] * z[2]
    return float(nis)


def _reset_k(P: FloatArray, d0: float, d1: float, d2: float) -> None:
    """:func:`fusion.filter_math.reset_attitude_cov` in place."""
    n = P.shape[0]
    hx, hy, hz = 0.5 * d0, 0.5 * d1, 0.5 * d2
    G3 = np.array([[1.0, hz, -hy], [-hz, 1.0, hx], [hy, -hx, 1.0]])
    top = np.empty((3, n))
    for r in range(3):
        for c in range(n):
            top[r, c] = G3[r, 0] * P[0, c] + G3[r, 1] * P[1, c] + G3[r, 2] * P[2, c]
    for r in range(3):
        for c in range(3, n):
            P[r, c] = top[r, c]
            P[c, r] = top[r, c]
        for c in range(3):
            P[r, c] = top[r, 0] * G3[c, 0] + top[r, 1] * G3[c, 1] + top[r, 2] * G3[c, 2]


# The compiled versions, bound on first use by _bind() (numba's import and its cache load cost ~0.7 s of start-up:
# a process that uses the ahead-of-time module, fusion.kernels_aot, never pays them).
_propagate_cov_nb: Any = None
_inv3_nb: Any = None
_joseph_nb: Any = None
_reset_nb: Any = None
_run_batch_nb: Any = None
_NONE3 = np.zeros(3)
_NONE33 = np.zeros((3, 3))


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
    """Compiled :func:`fusion.filter_math.propagate_cov` (a new array; ``P0`` left alone)."""
    # (C-contiguous float64 arrays and plain scalars: the one signature the cache holds, never a compile mid-run)
    P = np.array(P0, dtype=np.float64, order="C")
    _bind()
    _propagate_cov_nb(
        P, _c(T), _c(q_diag_rate), float(dt), float(gap_var_rate), int(gm_from), float(gm_phi), float(gm_var)
    )
    return P


def joseph_update_att(
    P: FloatArray,
    z: FloatArray,
    R: FloatArray,
    H3: FloatArray | None,
    h_last: FloatArray | None = None,
    *,
    update_last: bool = True,
) -> tuple[FloatArray, FloatArray | None, float]:
    """Compiled :func:`fusion.filter_math.joseph_update_att` (same arguments and results)."""
    n = P.shape[0]
    dx = np.zeros(n)
    P_post = np.empty((n, n))
    _bind()
    nis = _joseph_nb(
        _c(P),
        _c(z),
        _c(R),
        _NONE33 if H3 is None else _c(H3),
        H3 is not None,
        _NONE3 if h_last is None else _c(h_last),
        h_last is not None,
        bool(update_last),
        dx,
        P_post,
    )
    if not math.isfinite(nis):
        return np.zeros(n), None, math.nan
    return dx, P_post, float(nis)


def reset_attitude_cov(P: FloatArray, dth: tuple[float, float, float]) -> None:
    """Compiled :func:`fusion.filter_math.reset_attitude_cov` (in place)."""
    if not (P.flags.c_contiguous and P.dtype == np.float64):
        raise ValueError("reset_attitude_cov: P must be a C-contiguous float64 array (it is updated in place)")
    _bind()
    _reset_nb(P, float(dth[0]), float(dth[1]), float(dth[2]))


def _c(a: FloatArray) -> FloatArray:
    return np.ascontiguousarray(a, dtype=np.float64)


# --- the batch kernel --------------------------------------------------------------------------------------------


def _qmul(
    a0: float, a1: float, a2: float, a3: float, b0: float, b1: float, b2: float, b3: float
) -> tuple[float, float, float, float]:
    return (
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    )


def _qnorm(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def _qexp(vx: float, vy: float, vz: float) -> tuple[float, float, float, float]:
    a2 = vx * vx + vy * vy + vz * vz
    if a2 < 1e-12:
        c = 1.0 - a2 / 8.0
        h = 0.5 - a2 / 48.0
    else:
        a = math.sqrt(a2)
        c = math.cos(0.5 * a)
        h = math.sin(0.5 * a) / a
    return (c, h * vx, h * vy, h * vz)


def _qlog(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 / w if s < 1e-12 else 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


def _rot(w: float, x: float, y: float, z: float, r: FloatArray) -> None:
    r[0] = 1.0 - 2.0 * (y * y + z * z)
    r[1] = 2.0 * (x * y - w * z)
    r[2] = 2.0 * (x * z + w * y)
    r[3] = 2.0 * (x * y + w * z)
    r[4] = 1.0 - 2.0 * (x * x + z * z)
    r[5] = 2.0 * (y * z - w * x)
    r[6] = 2.0 * (x * z - w * y)
    r[7] = 2.0 * (y * z + w * x)
    r[8] = 1.0 - 2.0 * (x * x + y * y)


def _set_q(x: FloatArray, q: tuple[float, float, float, float]) -> None:
    x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3] = q[0], q[1], q[2], q[3]


def _rate_terms(
    x: FloatArray,
    ci: IntArray,
    ga0: float,
    ga1: float,
    ga2: float,
    gb0: float,
    gb1: float,
    gb2: float,
    f0: float,
    f1: float,
    f2: float,
) -> tuple[float, float, float, float, float, float]:
    """ErrorStateCore.rate_terms: ``u = (g_a + g_b)/2 − b − m − G f − K dT``, ``ω = C u``."""
    ux = 0.5 * (ga0 + gb0) - x[_B]
    uy = 0.5 * (ga1 + gb1) - x[_B + 1]
    uz = 0.5 * (ga2 + gb2) - x[_B + 2]
    if ci[_CI_NG]:
        ux -= x[_G] * f0 + x[_G + 1] * f1 + x[_G + 2] * f2
        uy -= x[_G + 3] * f0 + x[_G + 4] * f1 + x[_G + 5] * f2
        uz -= x[_G + 6] * f0 + x[_G + 7] * f1 + x[_G + 8] * f2
    if ci[_CI_NK]:
        d = x[_DTC]
        ux -= x[_K] * d
        uy -= x[_K + 1] * d
        uz -= x[_K + 2] * d
    if ci[_CI_NM]:
        ux -= x[_M]
        uy -= x[_M + 1]
        uz -= x[_M + 2]
    wx = x[_C] * ux + x[_C + 1] * uy + x[_C + 2] * uz
    wy = x[_C + 3] * ux + x[_C + 4] * uy + x[_C + 5] * uz
    wz = x[_C + 6] * ux + x[_C + 7] * uy + x[_C + 8] * uz
    return ux, uy, uz, wx, wy, wz


def _propagate_nominal(
    x: FloatArray, ci: IntArray, ta: float, ga: FloatArray, tb: float, gb: FloatArray, fm: FloatArray
) -> None:
    dt = tb - ta
    _, _, _, wx, wy, wz = _rate_terms(x, ci, ga[0], ga[1], ga[2], gb[0], gb[1], gb[2], fm[0], fm[1], fm[2])
    e = _qexp(wx * dt, wy * dt, wz * dt)
    _set_q(x, _qnorm(*_qmul(x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3], e[0], e[1], e[2], e[3])))


def _cov_step(
    x: FloatArray,
    P: FloatArray,
    T: FloatArray,
    r: FloatArray,
    cf: FloatArray,
    ci: IntArray,
    qd: FloatArray,
    qdh: FloatArray,
    dt: float,
    ux: float,
    uy: float,
    uz: float,
    qr: tuple[float, float, float, float],
    f0: float,
    f1: float,
    f2: float,
) -> None:
    """ErrorStateCore._cov_step: the closed-form attitude rows of Φ (transition_rows), then Φ P Φᵀ + Q dt."""
    _rot(qr[0], qr[1], qr[2], qr[3], r)
    T[:, :] = 0.0
    for i in range(3):
        T[i, 0], T[i, 1], T[i, 2] = r[i], r[i + 3], r[i + 6]
        for k in range(3):
            T[i, 3 + k] = -x[_C + 3 * i + k] * dt
    nc = ci[_CI_NC]
    if nc == 9:
        for i in range(3):
            T[i, 6 + 3 * i], T[i, 7 + 3 * i], T[i, 8 + 3 * i] = ux * dt, uy * dt, uz * dt
    elif nc == 3:
        T[0, 6], T[1, 7], T[2, 8] = ux * dt, uy * dt, uz * dt
    o = 6 + nc
    dT = x[_DTC]
    if ci[_CI_NG]:
        for i in range(3):
            for k in range(3):
                c = -x[_C + 3 * i + k] * dt
                T[i, o + 3 * k], T[i, o + 3 * k + 1], T[i, o + 3 * k + 2] = c * f0, c * f1, c * f2
        o += 9
    if ci[_CI_NK]:
        for i in range(3):
            for k in range(3):
                T[i, o + k] = -x[_C + 3 * i + k] * dt * dT
        o += 3
    if ci[_CI_NM]:
        for i in range(3):
            for k in range(3):
                T[i, o + k] = -x[_C + 3 * i + k] * dt
    q_diag = qdh if x[_HOLD] != 0.0 else qd
    if ci[_CI_NM]:
        phi = math.exp(-dt / cf[_CF_GM_TAU])
        _propagate_cov_k(P, T, q_diag, dt, 0.0, ci[_CI_OM], phi, cf[_CF_GM_VAR])
        x[_M], x[_M + 1], x[_M + 2] = x[_M] * phi, x[_M + 1] * phi, x[_M + 2] * phi
    else:
        _propagate_cov_k(P, T, q_diag, dt, 0.0, 0, 1.0, 0.0)


def _flush(
    x: FloatArray,
    P: FloatArray,
    T: FloatArray,
    r: FloatArray,
    cf: FloatArray,
    ci: IntArray,
    qd: FloatArray,
    qdh: FloatArray,
) -> None:
    """ErrorStateCore.flush_cov: one covariance step over the pending block with its mean u, f and rotation."""
    n = x[_ACC]
    if n <= 0.0:
        return
    k = 1.0 / n
    qr = _qnorm(x[_ACC + 7], x[_ACC + 8], x[_ACC + 9], x[_ACC + 10])
    ux, uy, uz = x[_ACC + 1] * k, x[_ACC + 2] * k, x[_ACC + 3] * k
    f0, f1, f2 = x[_ACC + 4] * k, x[_ACC + 5] * k, x[_ACC + 6] * k
    x[_ACC : _ACC + 11] = 0.0
    x[_ACC + 7] = 1.0
    _cov_step(x, P, T, r, cf, ci, qd, qdh, n, ux, uy, uz, qr, f0, f1, f2)


def _accumulate(
    x: FloatArray,
    P: FloatArray,
    T: FloatArray,
    r: FloatArray,
    cf: FloatArray,
    ci: IntArray,
    qd: FloatArray,
    qdh: FloatArray,
    dt: float,
    ux: float,
    uy: float,
    uz: float,
    fm: FloatArray,
    dq: tuple[float, float, float, float],
) -> None:
    """ErrorStateCore._accumulate: add one interval to the pending block; flush when it is long enough."""
    n = x[_ACC] + dt
    x[_ACC] = n
    x[_ACC + 1] = x[_ACC + 1] + ux * dt
    x[_ACC + 2] = x[_ACC + 2] + uy * dt
    x[_ACC + 3] = x[_ACC + 3] + uz * dt
    x[_ACC + 4] = x[_ACC + 4] + fm[0] * dt
    x[_ACC + 5] = x[_ACC + 5] + fm[1] * dt
    x[_ACC + 6] = x[_ACC + 6] + fm[2] * dt
    a = _qmul(x[_ACC + 7], x[_ACC + 8], x[_ACC + 9], x[_ACC + 10], dq[0], dq[1], dq[2], dq[3])
    x[_ACC + 7], x[_ACC + 8], x[_ACC + 9], x[_ACC + 10] = a[0], a[1], a[2], a[3]
    if n >= cf[_CF_COV_IVL]:
        _flush(x, P, T, r, cf, ci, qd, qdh)


def _inject(x: FloatArray, P: FloatArray, cf: FloatArray, ci: IntArray, d: FloatArray) -> None:
    """ErrorStateCore._inject: multiplicative attitude, additive others (t̂_d clamped), then the reset."""
    n = P.shape[0]
    e = _qexp(d[0], d[1], d[2])
    _set_q(x, _qnorm(*_qmul(x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3], e[0], e[1], e[2], e[3])))
    for k in range(3):
        x[_B + k] = x[_B + k] + d[3 + k]
    nc = ci[_CI_NC]
    if nc == 9:
        for k in range(9):
            x[_C + k] = x[_C + k] + d[6 + k]
    elif nc == 3:
        x[_C] += d[6]
        x[_C + 4] += d[7]
        x[_C + 8] += d[8]
    if ci[_CI_NG]:
        o = 6 + nc
        for k in range(9):
            x[_G + k] = x[_G + k] + d[o + k]
    if ci[_CI_NK]:
        o = 6 + nc + ci[_CI_NG]
        for k in range(3):
            x[_K + k] = x[_K + k] + d[o + k]
    if ci[_CI_NM]:
        o = ci[_CI_OM]
        for k in range(3):
            x[_M + k] = x[_M + k] + d[o + k]
    if ci[_CI_NTD]:
        lim = cf[_CF_TD_MAX]
        x[_TD] = min(max(x[_TD] + d[n - 1], -lim), lim)
    _reset_k(P, d[0], d[1], d[2])


def _kalman(
    x: FloatArray,
    P: FloatArray,
    Pp: FloatArray,
    dxv: FloatArray,
    cf: FloatArray,
    ci: IntArray,
    z: FloatArray,
    R: FloatArray,
    H3: FloatArray,
    has_h3: bool,
    h: FloatArray,
    has_h: bool,
    update_last: bool,
    gate: float,
) -> tuple[bool, float]:
    """ErrorStateCore._kalman_update: gated Joseph update, symmetrised P, injection."""
    nis = _joseph_k(P, z, R, H3, has_h3, h, has_h, update_last, dxv, Pp)
    if not nis <= gate:  # also rejects NaN
        return False, nis
    n = P.shape[0]
    for r in range(n):
        for c in range(n):
            P[r, c] = (Pp[r, c] + Pp[c, r]) * 0.5
    _inject(x, P, cf, ci, dxv)
    return True, nis


def _excess(gain: float, phi: float) -> tuple[float, float]:
    """fusion.vision_noise.correlated_excess_variance."""
    k = min(max(gain, 0.0), 1.0)
    p = min(max(phi, 0.0), 1.0 - 1e-12)
    if k <= 0.0:
        return 0.0, 0.0
    a = 1.0 - k
    b = a * p
    gf0 = k / (2.0 - k)
    gf = gf0 * (1.0 + b) / (1.0 - b)
    c2 = (k / (1.0 + a)) ** 2
    one_a2 = 1.0 - a * a
    gs0 = c2 * (1.0 + a * a) / one_a2
    gs = gs0 + c2 * 2.0 * ((2.0 / one_a2 - 1.0) * b / (1.0 - b) + b / (1.0 - b) ** 2)
    return max(gf - gf0, 0.0), max(gs - gs0, 0.0)


def _vision(
    x: FloatArray,
    P: FloatArray,
    Pp: FloatArray,
    dxv: FloatArray,
    cf: FloatArray,
    ci: IntArray,
    cnt: IntArray,
    mt: float,
    mq: FloatArray,
    R: FloatArray,
    w0: float,
    w1: float,
    w2: float,
    z: FloatArray,
    H3: FloatArray,
    h: FloatArray,
) -> tuple[int, int]:
    """ErrorStateCore._vision on an initialised state: (1 = re-initialisation needed, else 0; event bits)."""
    qe = _qmul(x[_Q], -x[_Q + 1], -x[_Q + 2], -x[_Q + 3], mq[0], mq[1], mq[2], mq[3])
    z[0], z[1], z[2] = _qlog(qe[0], qe[1], qe[2], qe[3])
    p0, p1, p2 = P[0, 0], P[1, 1], P[2, 2]
    last_t = x[_LVT]
    if ci[_CI_NTD]:
        h[0], h[1], h[2] = w0, w1, w2
        moving = w0 * w0 + w1 * w1 + w2 * w2 >= cf[_CF_TD_MIN_RATE2]
        ok, nis = _kalman(x, P, Pp, dxv, cf, ci, z, R, H3, False, h, True, moving, cf[_CF_GATE_V])
    else:
        ok, nis = _kalman(x, P, Pp, dxv, cf, ci, z, R, H3, False, h, False, True, cf[_CF_GATE_V])
    if ok:
        rho = cf[_CF_RHO]
        if rho > 0.0 and not math.isnan(last_t) and mt > last_t:
            dts = mt - last_t
            phi = math.exp(-dts / cf[_CF_VIS_TAU]) if math.isfinite(dts) and dts > 0.0 else 0.0
            pp = (p0, p1, p2)
            for i in range(3):
                rr = R[i, i]
                gf, gs = _excess(pp[i] / (pp[i] + rr), phi)
                x[_VX + i] = rho * rr * gf
                x[_VX + 3 + i] = rho * rr * gs
    x[_NIS] = nis
    if ok:
        x[_NACC] += 1.0
        cnt[2] += 1
        x[_LVT] = mt
        x[_RST] = math.nan
        x[_REJ] = 0.0
        return 0, 0
    if math.isnan(x[_RST]):
        x[_RST] = mt
    x[_REJ] += 1.0
    rej = x[_REJ]
    if x[_NACC] < ci[_CI_INIT_CONFIRM_UPD] and rej >= ci[_CI_INIT_CONFIRM_REJ]:
        return 1, _VIS_REJ
    if rej >= ci[_CI_REINIT_MIN_REJ] and mt - x[_RST] >= cf[_CF_REINIT_AFTER]:
        return 1, _VIS_REJ
    cnt[3] += 1
    return 0, _VIS_REJ


def _body_rate(x: FloatArray, g0: float, g1: float, g2: float, f: FloatArray) -> tuple[float, float, float]:
    """ErrorStateCore.body_rate: ``C (g − (b + m + G f + K dT))``."""
    d = x[_DTC]
    e0 = x[_B] + x[_M] + x[_G] * f[0] + x[_G + 1] * f[1] + x[_G + 2] * f[2] + x[_K] * d
    e1 = x[_B + 1] + x[_M + 1] + x[_G + 3] * f[0] + x[_G + 4] * f[1] + x[_G + 5] * f[2] + x[_K + 1] * d
    e2 = x[_B + 2] + x[_M + 2] + x[_G + 6] * f[0] + x[_G + 7] * f[1] + x[_G + 8] * f[2] + x[_K + 2] * d
    ux, uy, uz = g0 - e0, g1 - e1, g2 - e2
    return (
        x[_C] * ux + x[_C + 1] * uy + x[_C + 2] * uz,
        x[_C + 3] * ux + x[_C + 4] * uy + x[_C + 5] * uz,
        x[_C + 6] * ux + x[_C + 7] * uy + x[_C + 8] * uz,
    )


def _gravity(
    x: FloatArray,
    P: FloatArray,
    Pp: FloatArray,
    dxv: FloatArray,
    r: FloatArray,
    cf: FloatArray,
    ci: IntArray,
    cnt: IntArray,
    t0: float,
    g0: FloatArray,
    t1: float,
    g1: FloatArray,
    a1: FloatArray,
    z: FloatArray,
    H3: FloatArray,
    h: FloatArray,
    Rg: FloatArray,
) -> None:
    """ErrorStateCore._gravity: roll/pitch from the lever-arm compensated accelerometer sample at t1."""
    w1 = _body_rate(x, g1[0], g1[1], g1[2], a1)
    fx, fy, fz = a1[0], a1[1], a1[2]
    if ci[_CI_USE_ARM]:
        w0 = _body_rate(x, g0[0], g0[1], g0[2], a1)
        inv = 1.0 / (t1 - t0)
        al = ((w1[0] - w0[0]) * inv, (w1[1] - w0[1]) * inv, (w1[2] - w0[2]) * inv)
        ra = (cf[_CF_ARM], cf[_CF_ARM + 1], cf[_CF_ARM + 2])
        wr = (w1[1] * ra[2] - w1[2] * ra[1], w1[2] * ra[0] - w1[0] * ra[2], w1[0] * ra[1] - w1[1] * ra[0])
        cx = al[1] * ra[2] - al[2] * ra[1] + w1[1] * wr[2] - w1[2] * wr[1]
        cy = al[2] * ra[0] - al[0] * ra[2] + w1[2] * wr[0] - w1[0] * wr[2]
        cz = al[0] * ra[1] - al[1] * ra[0] + w1[0] * wr[1] - w1[1] * wr[0]
        fx, fy, fz = fx - cx, fy - cy, fz - cz
    fnorm = math.sqrt(fx * fx + fy * fy + fz * fz)
    wnorm = math.sqrt(w1[0] ** 2 + w1[1] ** 2 + w1[2] ** 2)
    if abs(fnorm - _GRAVITY_M_S2) > cf[_CF_GRAV_GATE] or wnorm > cf[_CF_GRAV_MAX_RATE]:
        cnt[6] += 1
        return
    _rot(x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3], r)
    px, py, pz = -_GRAVITY_M_S2 * r[6], -_GRAVITY_M_S2 * r[7], -_GRAVITY_M_S2 * r[8]
    z[0], z[1], z[2] = fx - px, fy - py, fz - pz
    H3[0, 0], H3[0, 1], H3[0, 2] = 0.0, -pz, py
    H3[1, 0], H3[1, 1], H3[1, 2] = pz, 0.0, -px
    H3[2, 0], H3[2, 1], H3[2, 2] = -py, px, 0.0
    ok, _ = _kalman(x, P, Pp, dxv, cf, ci, z, Rg, H3, True, h, False, True, cf[_CF_GATE_G])
    if ok:
        x[_LGT] = t1
        cnt[4] += 1
    else:
        cnt[5] += 1


def _output_row(x: FloatArray, P: FloatArray, cf: FloatArray, bits: int, out: FloatArray) -> None:
    n = P.shape[0]
    out[O_Q : O_Q + 4] = x[_Q : _Q + 4]
    out[O_B : O_B + 3] = x[_B : _B + 3]
    out[O_M : O_M + 3] = x[_M : _M + 3]
    out[O_C : O_C + 9] = x[_C : _C + 9]
    out[O_G : O_G + 9] = x[_G : _G + 9]
    out[O_K : O_K + 3] = x[_K : _K + 3]
    for a in range(3):
        for b in range(3):
            out[O_PATT + 3 * a + b] = P[a, b]
        out[O_PTD + a] = P[a, n - 1]
    out[O_PTDTD] = P[n - 1, n - 1]
    out[O_VX : O_VX + 6] = x[_VX : _VX + 6]
    out[O_TD] = x[_TD]
    out[O_NIS] = x[_NIS]
    out[O_DT] = x[_DTC]
    t = x[_T]
    b = bits | _INIT
    lv = x[_LVT]
    if not math.isnan(lv) and t - lv <= cf[_CF_VIS_TIMEOUT]:
        b |= _VIS_OK
    else:
        b |= _COAST
    lg = x[_LGT]
    if not math.isnan(lg) and t - lg <= 2.0 * cf[_CF_GRAV_IVL]:
        b |= _GRAV
    if x[_REJ] > 0.0:
        b |= _VIS_REJ
    out[O_BITS] = b


_MAX_MEAS = 16  # vision measurements inside one IMU interval (more: handed to the reference filter)


def _run_batch_k(
    t_imu: FloatArray,
    gyro: FloatArray,
    accel: FloatArray,
    temp: FloatArray,
    tv: FloatArray,
    qv: FloatArray,
    Rv: FloatArray,
    x: FloatArray,
    P: FloatArray,
    cf: FloatArray,
    ci: IntArray,
    qd: FloatArray,
    qdh: FloatArray,
    cnt: IntArray,
    out: FloatArray,
    pos: IntArray,
    i_end: int,
    imu_delay_s: float,
) -> int:
    """Forward pass over the samples ``pos[0]`` to ``i_end`` (exclusive); next vision row to add ``pos[1]``, first
    pending row ``pos[2]``
    (``pos`` updated in place). Returns :data:`DONE`, :data:`STEP` (sample ``pos[0]`` needs the reference filter:
    IMU gap or re-initialisation; state, counters and ``pos`` as before it) or :data:`GIVE_UP`."""
    n = P.shape[0]
    nv = tv.shape[0]
    T = np.zeros((3, n))
    r = np.empty(9)
    dxv = np.zeros(n)
    Pp = np.empty((n, n))
    Psnap = np.empty((n, n))
    xs = np.empty(NX)
    cs = np.empty_like(cnt)
    z = np.zeros(3)
    H3 = np.zeros((3, 3))
    h = np.zeros(3)
    Rg = np.zeros((3, 3))
    for k in range(3):
        Rg[k, k] = cf[_CF_RGRAV]
    mt = np.empty(_MAX_MEAS)
    mj = np.empty(_MAX_MEAS, dtype=np.int64)
    g0 = np.empty(3)
    a0 = np.empty(3)
    g1 = np.empty(3)
    a1 = np.empty(3)
    gc = np.empty(3)
    gcov = np.empty(3)
    gm = np.empty(3)
    fm = np.empty(3)
    nk = ci[_CI_NK]
    j = pos[1]
    jp = pos[2]
    for i in range(pos[0], i_end):
        ti = t_imu[i]
        t1 = ti - imu_delay_s
        t0 = x[_T]
        span = t1 - t0
        if span > cf[_CF_MAX_GAP]:
            pos[0], pos[1], pos[2] = i, j, jp
            return STEP
        xs[:] = x
        cs[:] = cnt
        j_save, jp_save = j, jp
        # run_forward: vision rows due at t_cam + t̂_d are added before the IMU sample that passes them
        td = x[_TD]
        while j < nv and tv[j] + td <= ti:
            cnt[1] += 1
            if (j > 0 and tv[j] - tv[j - 1] < 2e-9) or not tv[j] + td > t0 or tv[j] + td > t0 + cf[_CF_MAX_FUTURE]:
                pos[0], pos[1], pos[2] = i, j, jp
                return GIVE_UP  # a possible duplicate, late (a rewind) or too far ahead
            j += 1
        # DelayBuffer.process_imu: the pending measurements due up to t1, at t_cam + t̂_d (not before t0)
        cnt[0] += 1
        nmeas = 0
        while jp < j and tv[jp] + td <= t1:
            tm = tv[jp] + td
            mt[nmeas] = tm if tm > t0 else t0
            mj[nmeas] = jp
            nmeas += 1
            jp += 1
            if nmeas == _MAX_MEAS:
                pos[0], pos[1], pos[2] = i, j, jp
                return GIVE_UP
        if nmeas:
            Psnap[:, :] = P
        # ErrorStateCore.advance on an initialised state, no gap, covariance in blocks
        if nk:
            tc_ = temp[i]
            if math.isnan(tc_):
                x[_HOLD] = 1.0
            else:
                if math.isnan(x[_TREF]):
                    x[_TREF] = tc_
                x[_DTC] = tc_ - x[_TREF]
                x[_HOLD] = 0.0
        for k in range(3):
            g0[k] = x[_G0 + k]
            a0[k] = x[_A0 + k]
            g1[k] = gyro[i, k]
            a1[k] = accel[i, k]
            fm[k] = 0.5 * (a0[k] + a1[k])
        bits = 0
        tc = t0
        tcov = t0
        gc[:] = g0
        gcov[:] = g0
        if nmeas == 0:
            ux, uy, uz, wx, wy, wz = _rate_terms(x, ci, g0[0], g0[1], g0[2], g1[0], g1[1], g1[2], fm[0], fm[1], fm[2])
            dq = _qexp(wx * span, wy * span, wz * span)
            _set_q(x, _qnorm(*_qmul(x[_Q], x[_Q + 1], x[_Q + 2], x[_Q + 3], dq[0], dq[1], dq[2], dq[3])))
            _accumulate(x, P, T, r, cf, ci, qd, qdh, span, ux, uy, uz, fm, dq)
            tc = tcov = t1
        reinit = False
        for k in range(nmeas):
            tm = mt[k]
            f = (tm - t0) / span
            for c in range(3):
                gm[c] = g0[c] + f * (g1[c] - g0[c])
            if tm > tc:
                _propagate_nominal(x, ci, tc, gc, tm, gm, fm)
            tc = tm
            gc[:] = gm
            _flush(x, P, T, r, cf, ci, qd, qdh)
            w0 = w1 = w2 = 0.0
            if ci[_CI_NTD]:
                _, _, _, w0, w1, w2 = _rate_terms(x, ci, gm[0], gm[1], gm[2], gm[0], gm[1], gm[2], fm[0], fm[1], fm[2])
            jm = mj[k]
            code, b = _vision(x, P, Pp, dxv, cf, ci, cnt, tm, qv[jm], Rv[jm], w0, w1, w2, z, H3, h)
            bits |= b
            if code:
                reinit = True
                break
        if reinit:
            x[:] = xs
            P[:, :] = Psnap
            cnt[:] = cs
            pos[0], pos[1], pos[2] = i, j_save, jp_save
            return STEP
        if t1 > tc:
            _propagate_nominal(x, ci, tc, gc, t1, g1, fm)
        if t1 > tcov:
            dt = t1 - tcov
            ux, uy, uz, wx, wy, wz = _rate_terms(
                x, ci, gcov[0], gcov[1], gcov[2], g1[0], g1[1], g1[2], fm[0], fm[1], fm[2]
            )
            _accumulate(x, P, T, r, cf, ci, qd, qdh, dt, ux, uy, uz, fm, _qexp(wx * dt, wy * dt, wz * dt))
        ivl = cf[_CF_GRAV_IVL]
        grav_due = ci[_CI_GRAV_ON] != 0 and math.floor(t1 / ivl) != math.floor(t0 / ivl)
        if grav_due and ci[_CI_GRAV_WITH_VISION] == 0 and not math.isnan(x[_LVT]):
            grav_due = t1 - x[_LVT] > cf[_CF_VIS_TIMEOUT]
        x[_T] = t1
        for k in range(3):
            x[_G0 + k] = g1[k]
            x[_A0 + k] = a1[k]
        if grav_due:
            _flush(x, P, T, r, cf, ci, qd, qdh)
            _gravity(x, P, Pp, dxv, r, cf, ci, cnt, t0, g0, t1, g1, a1, z, H3, h, Rg)
        _output_row(x, P, cf, bits, out[i])
    pos[0], pos[1], pos[2] = i_end, j, jp
    return DONE


_HELPERS: tuple[Callable[..., Any], ...] = (
    _propagate_cov_k, _inv3_k, _joseph_k, _reset_k, _qmul, _qnorm, _qexp, _qlog, _rot, _set_q, _rate_terms,
    _propagate_nominal, _cov_step, _flush, _accumulate, _inject, _kalman, _excess, _vision, _body_rate, _gravity,
    _output_row,
)  # fmt: skip
_BOUND: list[bool] = []


def _bind() -> None:
    """Bind every kernel and helper name of this module to its numba dispatcher (once per process; compiled on
    first call or loaded from numba's cache). numba resolves the helpers' names when it compiles a caller."""
    if _BOUND:
        return
    g = globals()
    for f in _HELPERS:
        g[f.__name__] = _jit(f)
    for name in ("propagate_cov", "inv3", "joseph", "reset"):  # (the drop-ins are helpers of the batch kernel too)
        g[f"_{name}_nb"] = g[f"_{name}_k"]
    g["_run_batch_nb"] = _jit(_run_batch_k)
    _BOUND.append(True)


def run_batch(
    t_imu: FloatArray,
    gyro: FloatArray,
    accel: FloatArray,
    temp: FloatArray,
    tv: FloatArray,
    qv: FloatArray,
    Rv: FloatArray,
    x: FloatArray,
    P: FloatArray,
    cf: FloatArray,
    ci: IntArray,
    qd: FloatArray,
    qdh: FloatArray,
    cnt: IntArray,
    out: FloatArray,
    pos: IntArray,
    i_end: int,
    imu_delay_s: float,
) -> int:
    """Compiled :func:`_run_batch_k` (the kernel of :mod:`fusion.filter_batch`): the ahead-of-time module where it
    is built and current (:mod:`fusion.kernels_aot`), else numba's JIT (cached)."""
    from fusion.kernels_aot import load

    args = (t_imu, gyro, accel, temp, tv, qv, Rv, x, P, cf, ci, qd, qdh, cnt, out, pos, int(i_end), float(imu_delay_s))
    aot = load()
    if aot is not None:
        return int(aot.run_batch(*args))
    _bind()
    return int(_run_batch_nb(*args))


def warm_up() -> dict[str, float]:
    """Compile (or load from the cache) every kernel on a small case; seconds per kernel. ``python -m
    fusion.filter_kernels`` runs it (``make`` does after installing, so that the first run does not compile)."""
    import time

    n = 16
    P = np.eye(n) * 1e-4
    T = np.zeros((3, n))
    T[:, :3] = np.eye(3)
    qd = np.full(n, 1e-8)
    z = np.full(3, 1e-3)
    R = np.eye(3) * 1e-6
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    propagate_cov(P, T, qd, 0.01, 0.0, 0, 1.0, 0.0)
    times["propagate_cov"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    joseph_update_att(P, z, R, None, np.ones(3))
    times["joseph_update_att"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    reset_attitude_cov(P, (0.0, 0.0, 0.0))
    times["reset_attitude_cov"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    x = np.zeros(NX)
    x[_Q] = x[_C] = x[_C + 4] = x[_C + 8] = 1.0
    x[_ACC + 7] = 1.0
    x[_LVT] = x[_RST] = x[_LGT] = x[_TREF] = math.nan
    cf = np.ones(NCF)
    ci = np.zeros(NCI, dtype=np.int64)
    ci[_CI_NC] = 9
    ci[_CI_NTD] = 1
    m = 4
    pos = np.array([1, 0, 0], dtype=np.int64)
    _bind()  # (numba's JIT, also where the ahead-of-time module exists: this warms numba's cache)
    _run_batch_nb(
        np.arange(m, dtype=np.float64) * 0.01, np.zeros((m, 3)), np.zeros((m, 3)), np.zeros(m), np.array([0.015]),
        np.array([[1.0, 0.0, 0.0, 0.0]]), R[None], x, P, cf, ci, qd, qd, np.zeros(len(CNT_NAMES), dtype=np.int64),
        np.zeros((m, NO)), pos, m, 0.0,
    )  # fmt: skip
    times["run_batch"] = time.perf_counter() - t0
    return times


if __name__ == "__main__":
    for name, secs in warm_up().items():
        print(f"{name}: {secs:.2f} s")
