"""Offline fusion of an IMU table and (optionally) a vision attitude table: ``rig fuse``.

Vision measurements are fed to the filter in capture-time order just before the IMU sample that passes
them, so the run needs no rewinds (the filter would handle late ones the same way). Output: one row per
IMU sample from initialisation on (earlier samples have no valid attitude and are left out), with the
attitude columns (README, "File formats"; the attitude-error covariance as ``cov_rotvec_*_rad2``, the Euler 1σ
empty where undefined) plus ``extra`` columns ``gyro_bias_x_rad_s``, ``gyro_bias_y_rad_s``,
``gyro_bias_z_rad_s`` (effective gyro offset ``b + G f``, rad/s), ``nis`` (latest vision NIS; NaN before any)
and ``flags`` (bit mask,
:data:`fusion.ekf.FLAG_BITS`). With ``smooth=True`` a fixed-interval RTS smoother replaces the attitude,
rates, bias and sigma by their smoothed values (``nis``/``flags`` stay those of the forward pass).
"""

from __future__ import annotations

import gc
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import (
    GRAVITY_M_S2,
    euler_from_quaternion,
    quaternion_from_euler,
    quaternion_from_rotvec,
    quaternion_multiply,
    quaternion_normalize,
)
from fusion.ekf import AttitudeFilter
from fusion.errors import RigInputError
from fusion.filter_batch import rows_from_epochs
from fusion.filter_math import euler_rate_matrix, euler_sigma_rad
from fusion.filter_records import Epoch, ForwardRecord
from fusion.filter_settings import FilterSettings, resolve_kernels
from fusion.formats import AttitudeTable, ImuTable
from fusion.overlap import PrefaultedTables
from fusion.smoother import rts_smooth

__all__ = [
    "EXTRA_COLUMNS",
    "TIME_OFFSET_COLUMNS",
    "ProgressFn",
    "StillSegment",
    "fuse_offline",
    "hemisphere_continuous",
    "run_forward",
    "still_segment",
]

FloatArray = NDArray[np.float64]
ProgressFn = Callable[[int, int], None]
"""Called as ``progress(done, total)`` with sample counts."""

EXTRA_COLUMNS = ("gyro_bias_x_rad_s", "gyro_bias_y_rad_s", "gyro_bias_z_rad_s", "nis", "flags")
TIME_OFFSET_COLUMNS = ("time_offset_s", "time_offset_sigma_s")
"""Extra columns when the filter estimates the camera-to-IMU time offset (``t_imu = t_cam + t_d``)."""
_PROGRESS_EVERY = 2000


def _relative_times(imu: ImuTable, vision: AttitudeTable | None) -> tuple[FloatArray, FloatArray]:
    """IMU and vision times relative to the first IMU sample (s; vision: every row, before ``_vision_arrays``'s
    selection). From the exact integer-nanosecond stamps where the files gave them: absolute epoch seconds
    (~1.7e9) parsed into float64 are only good to ~1.2e-7 s, which would quantise every interval."""
    t_ref = _t_ref(imu)
    exact = imu.t_ns is not None and len(imu) > 0
    t_imu = (imu.t_ns - imu.t_ns[0]) * 1e-9 if exact and imu.t_ns is not None else imu.t_s - t_ref
    if vision is None:
        return np.ascontiguousarray(t_imu), np.zeros(0)
    if exact and imu.t_ns is not None and vision.t_ns is not None:
        tv = (vision.t_ns - imu.t_ns[0]) * 1e-9
    else:
        tv = vision.t_s - t_ref
    return np.ascontiguousarray(t_imu), np.ascontiguousarray(tv)


def _vision_arrays(
    vision: AttitudeTable, t_rel: FloatArray | None = None
) -> tuple[FloatArray, FloatArray, FloatArray | None, FloatArray | None]:
    """Capture times (``t_rel``, else the table's), quaternions, Euler 1σ and covariances of the usable rows."""
    q = vision.q_eb if vision.q_eb is not None else quaternion_from_euler(vision.euler_rad)
    keep = np.ones(len(vision), dtype=bool)
    ok = vision.extra.get("ok")
    if ok is not None:
        keep &= ok != 0.0
    sigma = vision.sigma_rad
    cov = vision.cov_rotvec_rad2
    if cov is None and sigma is not None:
        # Euler 1σ only: rows where it is undefined (gimbal band, empty cells) cannot be weighted: skipped.
        keep &= np.all(np.isfinite(sigma), axis=1)
    return (
        (vision.t_s if t_rel is None else t_rel)[keep],
        q[keep],
        None if sigma is None or cov is not None else sigma[keep],
        None if cov is None else cov[keep],
    )


@dataclass(frozen=True)
class StillSegment:
    """The longest still stretch of an IMU table and the gyro white noise measured on it."""

    t0_s: float
    """Start, s (the table's clock)."""
    t1_s: float
    """End, s."""
    gyro_noise_density_rad_s_rthz: float
    """Angle random walk density (mean over the axes) from the Allan deviation at ``STILL_TAU_S``:
    ``N = σ_A(τ) √τ`` (above a typical IMU low-pass's correlation time, below bias instability)."""


STILL_WINDOW_S = 0.5
"""Stillness is judged per window of this length ..."""
STILL_GYRO_STD_RAD_S = 0.005
"""... a window is still when every gyro axis varies by less than this (1σ, rad/s: 0.3 °/s) ..."""
STILL_ACCEL_STD_M_S2 = 0.1
"""... every accelerometer axis by less than this (1σ) ..."""
STILL_GRAVITY_TOL_M_S2 = 0.3
"""... and the mean specific force is g within this."""
STILL_MIN_S = 2.0
"""A still segment shorter than this tells nothing reliable (fewer than 20 Allan clusters)."""
STILL_TAU_S = 0.1
"""Allan cluster time for the white-noise level."""


def still_segment(imu: ImuTable) -> StillSegment | None:
    """The longest run of still windows (:data:`STILL_WINDOW_S`) of at least :data:`STILL_MIN_S`, with the gyro
    white noise measured on it; None when the data has none (the settings' noise level then stands)."""
    t = imu.t_s
    if len(imu) < 10:
        return None
    rate_hz = 1.0 / float(np.median(np.diff(t)))
    w = max(round(STILL_WINDOW_S * rate_hz), 4)
    n_win = len(imu) // w
    if n_win < 2:
        return None
    g = imu.gyro_rad_s[: n_win * w].reshape(n_win, w, 3)
    a = imu.accel_m_s2[: n_win * w].reshape(n_win, w, 3)
    still = (
        np.all(g.std(axis=1) < STILL_GYRO_STD_RAD_S, axis=1)
        & np.all(a.std(axis=1) < STILL_ACCEL_STD_M_S2, axis=1)
        & (np.abs(np.linalg.norm(a.mean(axis=1), axis=1) - GRAVITY_M_S2) < STILL_GRAVITY_TOL_M_S2)
    )
    best, run_start, best_span = None, None, 0
    for k in range(n_win + 1):
        if k < n_win and still[k]:
            if run_start is None:
                run_start = k
        elif run_start is not None:
            if k - run_start > best_span:
                best, best_span = (run_start, k), k - run_start
            run_start = None
    if best is None or best_span * w / rate_hz < STILL_MIN_S:
        return None
    i0, i1 = best[0] * w, best[1] * w
    m = max(round(STILL_TAU_S * rate_hz), 1)
    seg = imu.gyro_rad_s[i0:i1]
    k = seg.shape[0] // m
    means = seg[: k * m].reshape(k, m, 3).mean(axis=1)
    adev = np.sqrt(0.5 * np.mean(np.diff(means, axis=0) ** 2, axis=0))
    tau = m / rate_hz
    return StillSegment(float(t[i0]), float(t[i1 - 1]), float(np.mean(adev) * math.sqrt(tau)))


def _mat_vec(A: FloatArray, x: FloatArray) -> FloatArray:
    """``A_n x_n`` for (N, 3, 3) and (N, 3) (column sums: several times faster than einsum at this size)."""
    out: FloatArray = A[:, :, 0] * x[:, 0:1] + A[:, :, 1] * x[:, 1:2] + A[:, :, 2] * x[:, 2:3]
    return out


def _as_slice(idx: NDArray[np.intp]) -> NDArray[np.intp] | slice:
    """The indices as a slice where they are one contiguous run (the usual case: every row from initialisation on),
    so that the (N, 54) output rows are viewed, not copied."""
    if idx.size and int(idx[-1]) - int(idx[0]) + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def hemisphere_continuous(q: FloatArray) -> FloatArray:
    """Quaternions (N, 4) with the sign of each chosen so that consecutive ones have a non-negative dot
    product (q and −q are one attitude; the filter normalises to w ≥ 0, which flips the sign where w
    crosses 0)."""
    if q.shape[0] < 2:
        return q
    flip = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0.0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
    return np.asarray(q * sign[:, None], dtype=np.float64)


def _to_vision_clock(
    t: FloatArray,
    q: FloatArray,
    w: FloatArray,
    td: FloatArray,
    P_att: FloatArray,
    P_td: FloatArray,
    var_td: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Outputs at IMU stamps ``t`` (N,) re-expressed in the vision clock: the attitude at IMU time
    ``t + t̂_d`` (N,), from the sample nearest to it and the linearly interpolated corrected rate ``w``
    (N, 3) (across an IMU gap too: the nearest sample is on the near side); beyond the ends, from the first
    / last. Covariance: the error is ``δθ + ω δt_d`` (``P_att + ω P_td,θ + P_θ,td ωᵀ + σ_td² ω ωᵀ``, ``P_td``
    (N, 3) the cross covariance ``P_θ,td`` — zeros for the smoothed attitude, whose cross term with t_d the
    smoother does not keep — and ``var_td`` (N,) σ_td²)."""
    n = t.size
    tau = t + td
    # From the sample nearest to τ, towards its neighbour on τ's side (forwards or backwards in time).
    k = np.clip(np.searchsorted(t, tau), 1, max(n - 1, 1))
    j = np.where(np.abs(tau - t[k - 1]) <= np.abs(t[np.minimum(k, n - 1)] - tau), k - 1, np.minimum(k, n - 1))
    # Usually (|t̂_d| below half an IMU interval) every sample is its own nearest: then views instead of gathers;
    # where only a few are not (a start-up transient of t̂_d), copies with those rows gathered.
    moved = np.flatnonzero(j != np.arange(n))
    own = moved.size == 0
    few = moved.size <= n // 8

    def at_j(a: FloatArray) -> FloatArray:
        if own:
            return a
        if not few:
            return a[j]
        out = a.copy()
        out[moved] = a[j[moved]]
        return out

    tj, wj = at_j(t), at_j(w)
    h = tau - tj
    jn = np.clip(np.where(h >= 0.0, j + 1, j - 1), 0, n - 1)
    span = t[jn] - tj
    f = np.divide(h, span, out=np.zeros(n), where=span != 0.0)
    # ∫ of the rate from t_j over h with the rate linear between t_j and its neighbour: h (w_j + f/2 (w_n − w_j))
    rot = h[:, None] * (wj + 0.5 * f[:, None] * (w[jn] - wj))
    q_out = quaternion_normalize(quaternion_multiply(at_j(q), quaternion_from_rotvec(rot)))
    # All from sample j, whose attitude is carried: H P_j Hᵀ with H = [I ω_j] (positive semi-definite).
    c = at_j(P_td)
    v = at_j(var_td)
    cw = c[:, :, None] * wj[:, None, :]
    # ((P + cw) + cwᵀ) + σ² ω ωᵀ, summed in place (the same operations in the same order as the expression)
    P_out = P_att.copy() if own else at_j(P_att)
    P_out += cw
    P_out += cw.transpose(0, 2, 1)
    ww = wj[:, :, None] * wj[:, None, :]
    ww *= v[:, None, None]
    P_out += ww
    return q_out, P_out


def _t_ref(imu: ImuTable) -> float:
    """The time offline runs are relative to: the first IMU sample's (s)."""
    return float(imu.t_s[0]) if len(imu) else 0.0


def _run_batch(
    imu: ImuTable,
    vision: AttitudeTable | None,
    settings: FilterSettings | None,
    progress: ProgressFn | None,
) -> tuple[tuple[AttitudeFilter, FloatArray] | None, PrefaultedTables]:
    """The compiled forward pass (:func:`fusion.filter_batch.run_samples`), fed as :func:`run_forward` feeds; with
    the tables it and :func:`_compiled_table` fill (rows; fused table, covariance and rate scratch, sized for every
    sample), zeroed by a helper thread while the reference filter takes the first samples and the kernel the rest
    (:class:`fusion.overlap.PrefaultedTables`)."""
    from fusion import output_kernels as ok
    from fusion.filter_batch import run_samples
    from fusion.filter_kernels import NO

    s = settings or FilterSettings()
    n = len(imu)
    width = ok.N_COLUMNS_TD if s.time_offset_state else ok.N_COLUMNS
    tables = PrefaultedTables([(n, NO), (n, width), (n, 3, 3), (n, 3)])
    t_imu, tv_all = _relative_times(imu, vision)
    if vision is not None:
        tv, qv, sv, cv = _vision_arrays(vision, tv_all)
    else:
        tv, qv, sv, cv = np.zeros(0), np.zeros((0, 4)), None, None
    res = run_samples(
        t_imu,
        np.ascontiguousarray(imu.gyro_rad_s, dtype=np.float64),
        np.ascontiguousarray(imu.accel_m_s2, dtype=np.float64),
        imu.temp_c,
        np.ascontiguousarray(tv),
        np.ascontiguousarray(qv, dtype=np.float64),
        sv,
        cv,
        s,
        progress=progress,
        tables=tables,
    )
    return res, tables


def run_forward(
    imu: ImuTable,
    vision: AttitudeTable | None,
    settings: FilterSettings | None = None,
    *,
    smoother: bool = False,
    progress: ProgressFn | None = None,
    kernels: str | None = None,
) -> tuple[AttitudeFilter, ForwardRecord]:
    """Run the filter over the data sample by sample; returns it (counters) and its forward record."""
    # Offline the measurements are fed in time order just before the IMU sample that passes them: the
    # live output predictor (delay_horizon_s) would only add work, so the state follows every sample.
    filt = AttitudeFilter((settings or FilterSettings()).replace(delay_horizon_s=0.0), kernels=kernels)
    rec = filt.record(smoother=smoother)
    # Times relative to the first IMU sample (as the service does): absolute epoch seconds (~1.7e9) would
    # quantise every dt to ~2e-7 s in float arithmetic. The record's epochs are relative; rec.t_ref_s is added
    # back to the outputs.
    t_rel, tv_all = _relative_times(imu, vision)
    if vision is not None:
        tv, qv, sv, cv = _vision_arrays(vision, tv_all)
    else:
        tv, qv, sv, cv = np.zeros(0), np.zeros((0, 4)), None, None
    rec.t_ref_s = _t_ref(imu)
    # Plain lists: per-element numpy indexing would dominate the per-sample cost.
    t_imu, gyro, accel = t_rel.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()
    temp: list[float | None] = imu.temp_c.tolist() if imu.temp_c is not None else [None] * len(t_imu)
    n = len(t_imu)
    j, nv = 0, tv.size
    tvl, qvl = tv.tolist(), qv.tolist()
    add_v, adv = filt.add_vision, filt.advance_imu
    # The record grows by a few small objects per sample (none in reference cycles): Python's cyclic garbage
    # collector re-scanning them would cost ~30 % of the run, so it is paused for the loop.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(n):
            ti = t_imu[i]
            while j < nv and tvl[j] + filt.time_offset_s <= ti:  # due at t_cam + t̂_d
                add_v(tvl[j], qvl[j], None if sv is None else sv[j], None if cv is None else cv[j])
                j += 1
            adv(ti, gyro[i], accel[i], temp[i])
            if progress is not None and (i % _PROGRESS_EVERY == 0 or i == n - 1):
                progress(i + 1, n)
    finally:
        if gc_was_enabled:
            gc.enable()
    while j < nv:  # measurements after the last IMU sample: still pending → counted, never applied
        add_v(tvl[j], qvl[j], None if sv is None else sv[j], None if cv is None else cv[j])
        j += 1
    filt.flush()
    return filt, rec


def _compiled_table(
    imu: ImuTable,
    filt: AttitudeFilter,
    rows: FloatArray,
    good: NDArray[np.bool_],
    t: FloatArray,
    t_ref: float,
    gyro: FloatArray,
    accel: FloatArray,
    tables: PrefaultedTables | None = None,
) -> AttitudeTable | None:
    """:func:`fuse_offline`'s forward-pass table by the compiled conversions (:mod:`fusion.output_kernels`, the
    same values as the numpy code below them): its columns are views of one row-major array in the fused CSV's
    order, which :func:`fusion.formats.write_attitude_csv` writes without stacking them. None where the rows
    from initialisation on are not one run, or a quaternion is degenerate (the numpy path then takes them)."""
    from fusion import output_kernels as ok
    from fusion.conventions import GIMBAL_LOCK_MIN_COS_PITCH

    sl = _as_slice(np.nonzero(good)[0])
    if not isinstance(sl, slice):
        return None
    s = filt.settings
    buffers = None if tables is None else (tables.table(1), tables.table(2), tables.table(3))
    res = ok.fused_rows(
        rows, sl, t, t_ref, gyro, accel,
        time_offset=s.time_offset_state,
        to_vision=s.time_offset_state and s.time_offset_output_clock == "vision",
        min_cos=GIMBAL_LOCK_MIN_COS_PITCH,
        buffers=buffers,
    )  # fmt: skip
    if res is None:
        return None
    out, cov = res
    extra = {
        EXTRA_COLUMNS[0]: out[:, ok.C_BIAS],
        EXTRA_COLUMNS[1]: out[:, ok.C_BIAS + 1],
        EXTRA_COLUMNS[2]: out[:, ok.C_BIAS + 2],
        "nis": out[:, ok.C_NIS],
        "flags": out[:, ok.C_FLAGS],
    }
    if s.time_offset_state:
        extra[TIME_OFFSET_COLUMNS[0]] = out[:, ok.C_TD]
        extra[TIME_OFFSET_COLUMNS[1]] = out[:, ok.C_TD_SIGMA]
    return AttitudeTable(
        t_s=out[:, ok.C_T],
        t_ns=None if imu.t_ns is None else imu.t_ns[0] + np.rint(t[sl] * 1e9).astype(np.int64),
        euler_rad=out[:, ok.C_EULER : ok.C_EULER + 3],
        euler_rate_rad_s=out[:, ok.C_RATE : ok.C_RATE + 3],
        sigma_rad=out[:, ok.C_SIGMA : ok.C_SIGMA + 3],
        q_eb=out[:, ok.C_Q : ok.C_Q + 4],
        body_rate_rad_s=out[:, ok.C_W : ok.C_W + 3],
        cov_rotvec_rad2=cov,
        extra=extra,
    )


def fuse_offline(
    imu: ImuTable,
    vision: AttitudeTable | None,
    settings: FilterSettings | None = None,
    smooth: bool = False,
    progress: ProgressFn | None = None,
    *,
    counters_out: dict[str, int] | None = None,
    kernels: str | None = None,
) -> AttitudeTable:
    """Fused attitude at every IMU sample (from initialisation on) as an :class:`AttitudeTable`.

    ``imu`` body-frame gyro/accel; ``vision`` capture-time-stamped attitudes (``q_eb`` or Euler angles,
    ``sigma_rad`` per row when present; rows with an extra column ``ok`` = 0 are skipped). The filter's
    counters (accepted / rejected / too-old measurements, ...) are copied into ``counters_out`` if given.
    ``kernels``: ``numba`` (the compiled forward pass, :mod:`fusion.filter_batch`) or ``numpy`` (the reference
    filter); None: ``$RIG_FUSION_KERNELS``, else ``numba``.
    """
    if len(imu) < 2:
        raise RigInputError("fuse: the IMU table needs at least 2 samples")
    from fusion import filter_kernels as fk  # the output-row layout (numba is imported on first kernel use)

    kern = resolve_kernels(kernels)
    res, tables = (None, None) if smooth or kern == "numpy" else _run_batch(imu, vision, settings, progress)
    rec: ForwardRecord | None = None
    if res is None:
        filt, rec = run_forward(imu, vision, settings, smoother=smooth, progress=progress, kernels=kern)
        samples: list[Epoch] = [ep for ep in rec.epochs if ep.sample]
        rows = rows_from_epochs(samples)
        t = np.array([ep.t for ep in samples])  # relative to t_ref
        gyro = np.array([ep.gyro for ep in samples], dtype=np.float64).reshape(-1, 3)
        accel = np.array([ep.accel for ep in samples], dtype=np.float64).reshape(-1, 3)
    else:
        filt, rows = res
        t = _relative_times(imu, None)[0] - filt.settings.imu_delay_s
        gyro, accel = imu.gyro_rad_s, imu.accel_m_s2
    t_ref = _t_ref(imu)
    bits = rows[:, fk.O_BITS].astype(np.int64)
    good = (bits & 1) != 0
    if not np.any(good):
        raise RigInputError(
            "fuse: the filter never initialised (no usable vision attitude and no static accelerometer window)"
        )
    if res is not None:
        table = _compiled_table(imu, filt, rows, good, t, t_ref, gyro, accel, tables)
        if table is not None:
            if counters_out is not None:
                counters_out.update(filt.counters)
            return table
    dT = rows[:, fk.O_DT]  # temperature − the filter's reference, °C
    idx: NDArray[np.intp] | slice
    if smooth:
        assert rec is not None
        sm = rts_smooth(rec)
        idx = sm.index
        q = sm.q_eb
        b = sm.gyro_bias_rad_s
        u = gyro[idx] - b - _mat_vec(sm.g_sensitivity, accel[idx]) - sm.temp_coeff * dT[idx, None]
        w = _mat_vec(sm.gyro_correction, u)
        # + what vision's correlated error leaves in the smoothed estimate (fusion.vision_noise)
        vx_s = rows[idx, fk.O_VX + 3 : fk.O_VX + 6]
        P_att = sm.P_att + vx_s[:, :, None] * np.eye(3)
        P_td = np.zeros((idx.size, 3))
    else:
        idx = _as_slice(np.nonzero(good)[0])
        sel = rows[idx]
        q = sel[:, fk.O_Q : fk.O_Q + 4]
        b = sel[:, fk.O_B : fk.O_B + 3] + sel[:, fk.O_M : fk.O_M + 3]
        C = sel[:, fk.O_C : fk.O_C + 9].reshape(-1, 3, 3)
        G = sel[:, fk.O_G : fk.O_G + 9].reshape(-1, 3, 3)
        K = sel[:, fk.O_K : fk.O_K + 3]
        u = gyro[idx] - b - _mat_vec(G, accel[idx]) - K * dT[idx, None]
        w = _mat_vec(C, u)
        P_att = sel[:, fk.O_PATT : fk.O_PATT + 9].reshape(-1, 3, 3)
        vx_f = sel[:, fk.O_VX : fk.O_VX + 3]
        P_att = P_att + vx_f[:, :, None] * np.eye(3)  # vision's correlated error (fusion.vision_noise)
        P_td = sel[:, fk.O_PTD : fk.O_PTD + 3]
    td = rows[idx, fk.O_TD]
    var_td = rows[idx, fk.O_PTDTD]
    if filt.settings.time_offset_state and filt.settings.time_offset_output_clock == "vision":
        q, P_att = _to_vision_clock(t[idx], q, w, td, P_att, P_td, var_td)
    q = hemisphere_continuous(q)
    euler = euler_from_quaternion(q)
    W = euler_rate_matrix(euler)
    rates = _mat_vec(W, w)
    sigma = euler_sigma_rad(euler, P_att, W)
    nis = rows[idx, fk.O_NIS]
    b_eff = gyro[idx] - u  # = b + G f + K dT: the gyro offset at the current specific force and temperature
    extra = {
        EXTRA_COLUMNS[0]: b_eff[:, 0].copy(),
        EXTRA_COLUMNS[1]: b_eff[:, 1].copy(),
        EXTRA_COLUMNS[2]: b_eff[:, 2].copy(),
        "nis": nis,
        "flags": bits[idx].astype(np.float64),
    }
    if filt.settings.time_offset_state:
        extra[TIME_OFFSET_COLUMNS[0]] = td
        extra[TIME_OFFSET_COLUMNS[1]] = np.sqrt(np.maximum(var_td, 0.0))
    if counters_out is not None:
        counters_out.update(filt.counters)
    return AttitudeTable(
        t_s=t[idx] + t_ref,
        t_ns=None if imu.t_ns is None else imu.t_ns[0] + np.rint(t[idx] * 1e9).astype(np.int64),
        euler_rad=euler,
        euler_rate_rad_s=rates,
        sigma_rad=sigma,
        q_eb=q,
        body_rate_rad_s=w,
        cov_rotvec_rad2=np.ascontiguousarray(P_att, dtype=np.float64),
        extra=extra,
    )
