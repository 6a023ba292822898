"""Offline forward pass over whole arrays: the compiled batch kernel (:func:`fusion.filter_kernels.run_batch`)
for the steady filter, the reference filter (:class:`fusion.ekf.AttitudeFilter`) for everything else.

The data are fed as :func:`fusion.offline.run_forward` feeds them (vision rows in capture-time order just
before the IMU sample that passes them, the state at every sample). The kernel takes the initialised filter
sample by sample and stops at a sample it does not cover — an IMU gap, a vision re-initialisation — which the
reference filter then takes (its state handed over both ways, exactly); before initialisation the reference
filter runs. Events the kernel cannot reproduce exactly without the history the reference keeps (a vision row
that would be late or duplicated, more than 16 rows in one IMU interval) make the whole run fall back to the
reference filter. ``tests/test_filter_kernels.py`` pins both paths to each other.

Output: one row per IMU sample, the fields of the forward record's sample epochs
(:class:`fusion.filter_records.Epoch`) in the columns ``O_*`` of :mod:`fusion.filter_kernels`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import euler_from_quaternion
from fusion.delay_buffer import DUPLICATE_TOL_S
from fusion.ekf import AttitudeFilter
from fusion.filter_math import Quat, body_from_euler_matrix
from fusion.filter_records import Epoch, VisionMeasurement
from fusion.filter_settings import FilterSettings
from fusion.filter_state import HistoryRecord
from fusion.overlap import PrefaultedTables

__all__ = ["rows_from_epochs", "run_samples"]

FloatArray = NDArray[np.float64]
ProgressFn = Callable[[int, int], None]

_SETTLED_TD_VAR_S2 = 1e-3**2
"""The kernel takes over once t̂_d is known to 1 ms (1σ): a vision update then cannot move it by a frame interval,
which would make the next row late (a rewind, which needs the history the kernel does not keep)."""
_CHUNK = 20_000  # samples per kernel call (progress reports in between)
_PROGRESS_EVERY = 2000


def _row_from_epoch(ep: Epoch, out: FloatArray) -> None:
    from fusion import filter_kernels as k

    assert ep.P is not None
    P = ep.P
    out[k.O_Q : k.O_Q + 4] = ep.q
    out[k.O_B : k.O_B + 3] = ep.b
    out[k.O_M : k.O_M + 3] = ep.m
    out[k.O_C : k.O_C + 9] = ep.C
    out[k.O_G : k.O_G + 9] = ep.G
    out[k.O_K : k.O_K + 3] = ep.K
    out[k.O_PATT : k.O_PATT + 9] = P[:3, :3].ravel()
    out[k.O_PTD : k.O_PTD + 3] = P[:3, -1]
    out[k.O_PTDTD] = P[-1, -1]
    out[k.O_VX : k.O_VX + 6] = ep.vx
    out[k.O_TD] = ep.td
    out[k.O_NIS] = ep.nis
    out[k.O_BITS] = ep.bits
    out[k.O_DT] = ep.dT


def rows_from_epochs(samples: list[Epoch]) -> FloatArray:
    """Output rows (N, NO) of a forward record's sample epochs (the reference path)."""
    from fusion.filter_kernels import NO

    out = np.zeros((len(samples), NO))
    for i, ep in enumerate(samples):
        _row_from_epoch(ep, out[i])
    return out


def _quat(q: FloatArray) -> Quat:
    w, x, y, z = q.tolist()
    return (w, x, y, z)


class _Bridge:
    """The reference filter's state ↔ the kernel's state vector, covariance and settings arrays."""

    def __init__(self, filt: AttitudeFilter) -> None:
        from fusion import filter_kernels as k

        self.k = k
        self.filt = filt
        core = filt._core  # the batch driver is the core's friend: it hands the state over exactly
        s = filt.settings
        cf = np.zeros(k.NCF)
        cf[k._CF_TD_MAX] = core._td_max_s
        cf[k._CF_TD_MIN_RATE2] = core._td_min_rate2
        cf[k._CF_GM_TAU] = core._gm_tau_s
        cf[k._CF_GM_VAR] = core._gm_var
        cf[k._CF_COV_IVL] = core._cov_interval_s
        cf[k._CF_GATE_V] = core._gate_vision
        cf[k._CF_GATE_G] = core._gate_gravity
        cf[k._CF_RGRAV] = float(core._R_grav[0, 0])
        cf[k._CF_ARM : k._CF_ARM + 3] = core._arm
        cf[k._CF_MAX_GAP] = core._max_gap_s
        cf[k._CF_GRAV_IVL] = core._grav_ivl_s
        cf[k._CF_VIS_TIMEOUT] = core._vision_timeout_s
        cf[k._CF_REINIT_AFTER] = s.reinit_after_s
        cf[k._CF_RHO] = s.vision_correlated_fraction
        cf[k._CF_VIS_TAU] = s.vision_correlation_time_s
        cf[k._CF_GRAV_GATE] = s.gravity_gate_m_s2
        cf[k._CF_GRAV_MAX_RATE] = s.gravity_max_rate_rad_s
        cf[k._CF_MAX_FUTURE] = s.max_future_s
        ci = np.zeros(k.NCI, dtype=np.int64)
        ci[k._CI_NC], ci[k._CI_NG], ci[k._CI_NK] = core._nc, core._ng, core._nk
        ci[k._CI_NM], ci[k._CI_NTD], ci[k._CI_OM] = core._nm, core._ntd, core._om
        ci[k._CI_USE_ARM] = int(core._use_arm)
        ci[k._CI_GRAV_ON] = int(core._grav_on)
        ci[k._CI_GRAV_WITH_VISION] = int(core._grav_with_vision)
        ci[k._CI_INIT_CONFIRM_UPD] = s.init_confirm_updates
        ci[k._CI_INIT_CONFIRM_REJ] = s.init_confirm_rejections
        ci[k._CI_REINIT_MIN_REJ] = s.reinit_min_rejections
        self.cf, self.ci = cf, ci
        self.qd = np.asarray(core._q_diag_rate, dtype=np.float64)
        self.qdh = np.asarray(core._q_diag_rate_hold, dtype=np.float64)
        self.x = np.zeros(k.NX)
        self.P = np.zeros((s.n_states, s.n_states))

    def to_kernel(self) -> None:
        k, core = self.k, self.filt._core
        assert core.t is not None
        self.x[:] = k.state_vector(core)
        self.P[:, :] = core.st.P

    def from_kernel(self, temp_in: float | None) -> None:
        k, core = self.k, self.filt._core
        k.load_state_vector(core, self.x.tolist())
        st = core.st
        core.temp_in = temp_in
        st.P = self.P.copy()
        # the façade's newest sample (offline: no output predictor, the state is at the newest sample)
        self.filt._newest_t, self.filt._newest_g, self.filt._newest_a = core.t, core.g, core.a


def _vision_noise(
    filt: AttitudeFilter, qv: FloatArray, sv: FloatArray | None, cv: FloatArray | None
) -> tuple[FloatArray, FloatArray] | None:
    """Unit quaternions (w ≥ 0) and measurement covariances of the vision rows as ``add_vision`` forms them,
    vectorised; None when a row is invalid (the reference filter then reports it)."""
    s = filt.settings
    n = qv.shape[0]
    if n == 0:
        return np.zeros((0, 4)), np.zeros((0, 3, 3))
    w, x, y, z = qv[:, 0], qv[:, 1], qv[:, 2], qv[:, 3]
    n2 = w * w + x * x + y * y + z * z
    if not np.all(np.isfinite(qv)) or np.any(n2 < 1e-18):
        return None
    norm = np.sqrt(n2)
    norm = np.where(w < 0.0, -norm, norm)
    q = qv / norm[:, None]
    if cv is not None:
        if not np.all(np.isfinite(cv)) or np.any(np.diagonal(cv, axis1=1, axis2=2) < 0.0):
            return None
        k = s.vision_sigma_scale**2
        R = 0.5 * k * (cv + cv.transpose(0, 2, 1)) + np.eye(3) * s.vision_sigma_floor_rad**2
    elif sv is None:
        R = np.broadcast_to(filt._R_vision_default, (n, 3, 3)).copy()
    else:
        if not np.all(np.isfinite(sv)) or np.any(sv < 0.0):
            return None
        sig = np.maximum(sv * s.vision_sigma_scale, s.vision_sigma_floor_rad)
        e = euler_from_quaternion(q)
        Winv = np.stack([body_from_euler_matrix(ei) for ei in e]) if n < 64 else _winv(e)
        R = np.einsum("nij,nj,nkj->nik", Winv, sig**2, Winv)
    return np.ascontiguousarray(q), np.ascontiguousarray(R)


def _winv(e: FloatArray) -> FloatArray:
    """``W⁻¹`` (N, 3, 3) of :func:`fusion.filter_math.body_from_euler_matrix` for N Euler triples (N, 3)."""
    from fusion.conventions import body_rates_from_euler_rates

    out = np.empty((e.shape[0], 3, 3))
    for j in range(3):
        unit = np.zeros_like(e)
        unit[:, j] = 1.0
        out[:, :, j] = body_rates_from_euler_rates(e, unit)
    return out


def run_samples(
    imu_t_s: FloatArray,
    gyro: FloatArray,
    accel: FloatArray,
    temp: FloatArray | None,
    tv: FloatArray,
    qv: FloatArray,
    sv: FloatArray | None,
    cv: FloatArray | None,
    settings: FilterSettings,
    *,
    progress: ProgressFn | None = None,
    tables: PrefaultedTables | None = None,
) -> tuple[AttitudeFilter, FloatArray] | None:
    """The offline forward pass with the batch kernel: ``(filter, output rows (N, NO))``; None when the data
    need the reference filter throughout (see the module docstring).

    ``imu_t_s`` (N,) relative IMU times, s; ``gyro``, ``accel`` (N, 3); ``temp`` (N,) °C or None; vision rows:
    ``tv`` (M,) relative capture times, ``qv`` (M, 4), ``sv`` (M, 3) Euler 1σ or None, ``cv`` (M, 3, 3) or None.
    ``tables``: zeroed tables whose first, (N, NO), takes the rows (the reference filter's first samples are kept
    aside until the kernel takes over, so that a helper thread may fill it meanwhile); None: one made here.
    """
    from fusion import filter_kernels as k

    # The samples the kernel hands over go through the reference filter with its numpy kernels (the compiled
    # drop-ins would only add their load time: a few hundred samples before the time offset has settled).
    filt = AttitudeFilter(settings.replace(delay_horizon_s=0.0), kernels="numpy")
    rec = filt.record(smoother=False)
    noise = _vision_noise(filt, qv, sv, cv)
    if noise is None:
        return None
    qn, Rv = noise
    core = filt._core
    buf = filt._buffer
    n = imu_t_s.shape[0]
    nv = tv.shape[0]
    pre = tables if tables is not None else PrefaultedTables([(n, k.NO)])
    out: FloatArray | None = None  # (the rows table, once the kernel takes over or the run ends)
    early: dict[int, FloatArray] = {}  # rows of the reference filter's samples before that

    def rows_table() -> FloatArray:
        nonlocal out
        if out is None:
            out = pre.table(0)
            assert out.shape == (n, k.NO)
            for row_i, row in early.items():
                out[row_i] = row
            early.clear()
        return out
    temp_k = np.full(n, math.nan) if temp is None else np.ascontiguousarray(temp, dtype=np.float64)
    t_list = imu_t_s.tolist()
    tvl = tv.tolist()
    bridge = _Bridge(filt)
    pos = np.zeros(3, dtype=np.int64)
    cnt = np.zeros(len(k.CNT_NAMES), dtype=np.int64)
    add_v, adv = filt.add_vision, filt.advance_imu
    fast_used = False
    history_events = ("rewinds", "vision_late", "vision_too_old", "vision_future", "vision_duplicate")
    j = 0  # next vision row to add

    def reference_step(i: int) -> bool:
        """Sample i (with the vision rows due before it) through the reference filter; False: give up."""
        nonlocal j
        before = [filt.counters[c] for c in history_events]
        ti = t_list[i]
        while j < nv and tvl[j] + filt.time_offset_s <= ti:
            add_v(tvl[j], qv[j], None if sv is None else sv[j], None if cv is None else cv[j])
            j += 1
        adv(ti, gyro[i], accel[i], None if temp is None else float(temp[i]))
        if fast_used and [filt.counters[c] for c in history_events] != before:
            return False  # it needed the history the kernel does not keep
        if rec.epochs:  # (the first sample only starts the state: no epoch, its row stays 0 = not initialised)
            if out is None:
                early[i] = np.zeros(k.NO)
                _row_from_epoch(rec.epochs[-1], early[i])
            else:
                _row_from_epoch(rec.epochs[-1], out[i])
            rec.epochs.clear()
        return True

    i = 0
    next_report = 0
    while i < n:
        st = core.st
        if (
            core.t is None
            or not st.initialised
            or st.yaw_unobserved
            or st.accepted_since_init < settings.init_confirm_updates
            or (core._ntd and float(st.P[-1, -1]) > _SETTLED_TD_VAR_S2)
        ):
            if not reference_step(i):
                return None
            i += 1
            if progress is not None and (i >= next_report or i == n):
                progress(i, n)
                next_report = i + _PROGRESS_EVERY
            continue
        # Hand over to the kernel: pending vision rows are the latest added ones.
        pend = buf._pending
        jp = j - len(pend)
        if any(m.t_cam != tvl[jp + c] for c, m in enumerate(pend)):
            return None
        bridge.to_kernel()
        rows = rows_table()
        pos[0], pos[1], pos[2] = i, j, jp
        cnt[:] = 0
        code = k.DONE
        while pos[0] < n:
            code = k.run_batch(
                imu_t_s, gyro, accel, temp_k, tv, qn, Rv, bridge.x, bridge.P, bridge.cf, bridge.ci,
                bridge.qd, bridge.qdh, cnt, rows, pos, min(int(pos[0]) + _CHUNK, n), filt._imu_delay_s,
            )  # fmt: skip
            if progress is not None:
                progress(int(pos[0]), n)
            if code != k.DONE:
                break
        if code == k.GIVE_UP:
            return None
        fast_used = True
        i, j, jp = int(pos[0]), int(pos[1]), int(pos[2])
        for name, c in zip(k.CNT_NAMES, cnt.tolist(), strict=True):
            filt.counters[name] += c
        last = i - 1
        bridge.from_kernel(None if temp is None or last < 0 else float(temp[last]))
        # The reference filter's buffers: the kernel's pending rows, one history record (no rewinds from here).
        td = core.st.td
        buf._pending = [
            VisionMeasurement(tvl[c] + td, _quat(qn[c]), Rv[c], tvl[c])
            for c in range(jp, j)
        ]
        buf._applied = []
        buf._keys = {round(tvl[c] / DUPLICATE_TOL_S) for c in range(jp, j)}
        buf.history.clear()
        assert core.t is not None
        buf.history.append(HistoryRecord(core.t, core.g, core.a, core.st.copy(), core.temp_in))
        if code == k.STEP:
            if not reference_step(i):
                return None
            i += 1
    while j < nv:  # measurements after the last IMU sample: still pending → counted, never applied
        add_v(tvl[j], qv[j], None if sv is None else sv[j], None if cv is None else cv[j])
        j += 1
    filt.flush()
    return filt, rows_table()
