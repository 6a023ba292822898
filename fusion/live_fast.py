"""The per-sample filter's steady-sample fast path (:class:`fusion.ekf.AttitudeFilter` with the compiled kernels):
one compiled call per IMU sample (:func:`fusion.live_kernels.stepper`) on preallocated arrays that are the filter's
state while it runs.

While the fast path holds the state (:attr:`LiveFast.on`), the state vector ``x`` (the layout of
:mod:`fusion.filter_kernels`), the covariance ``P``, the output predictor's queue ``Q`` and Δq, and the history
rows ``H`` are the truth; the Python state (:class:`fusion.filter_state.FilterState`, the core's sample, the
history records) is as of the hand-over. The output predictor always lives in the arrays. A sample the kernel
does not cover — a measurement due in its interval, an IMU gap, a gravity update, the first temperature, the
filter not initialised or recording — stops the call: :meth:`LiveFast.exit` writes the state back (the history
records made from the rows), the Python filter (the reference) takes the sample, and :meth:`LiveFast.enter` packs
the state again for the next call. Every Python reader of the state (``add_vision``, ``estimate``, ``state``,
``history``, ``snapshot``, ...) calls :meth:`AttitudeFilter._sync` first, which hands the state back.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fusion import filter_kernels as fk
from fusion import live_kernels as lk
from fusion.delay_buffer import _insert_sorted, _key
from fusion.filter_math import quat_mul, quat_normalize
from fusion.filter_records import UpdateResult, VisionMeasurement
from fusion.filter_state import FilterState, HistoryRecord

if TYPE_CHECKING:
    from fusion.ekf import AttitudeFilter

__all__ = ["LiveFast"]

FloatArray = NDArray[np.float64]

_QUEUE_ROWS = 256  # initial queue capacity (grows: the horizon / IMU interval decides)
_OUT_ROWS = 256  # estimate rows per block
_HISTORY_ROWS = 1024  # history rows between hand-overs (full: the records are made and the rows reused)


class _Segment:
    """The history rows of one stretch of the fast path, the state they share the other fields of and their
    covariance arrays."""

    __slots__ = ("Ps", "base", "rows")

    def __init__(self, base: FilterState, rows: FloatArray, Ps: list[FloatArray]) -> None:
        self.base, self.rows, self.Ps = base, rows, Ps


class _RowRecord(HistoryRecord):
    """A history record of the fast path: its time, the rest from its row when read (most records are never
    read: only a rewind or the ``history`` property reads them)."""

    __slots__ = ("_i", "_seg", "_st")

    _seg: _Segment
    _i: int

    def _row(self) -> list[float]:
        r: list[float] = self._seg.rows[self._i].tolist()
        return r

    @property
    def state(self) -> FilterState:
        try:
            return self._st
        except AttributeError:
            pass
        r = self._row()
        s = self._seg.base.copy()
        s.q = (r[7], r[8], r[9], r[10])
        s.acc = (r[11], r[12], r[13], r[14], r[15], r[16], r[17], (r[18], r[19], r[20], r[21]))
        s.m = (r[22], r[23], r[24])
        s.temp_offset_c = r[25]
        s.temp_hold = r[26] != 0.0
        s.P = self._seg.Ps[round(r[29])]
        self._st: FilterState = s
        return s

    @state.setter
    def state(self, value: FilterState) -> None:
        self._st = value

    @property
    def gyro_rad_s(self) -> tuple[float, float, float]:
        r = self._row()
        return (r[1], r[2], r[3])

    @gyro_rad_s.setter
    def gyro_rad_s(self, value: tuple[float, float, float]) -> None:
        raise AttributeError("a history record's sample is read-only")

    @property
    def accel_m_s2(self) -> tuple[float, float, float]:
        r = self._row()
        return (r[4], r[5], r[6])

    @accel_m_s2.setter
    def accel_m_s2(self, value: tuple[float, float, float]) -> None:
        raise AttributeError("a history record's sample is read-only")

    @property
    def temp_c(self) -> float | None:
        r = self._row()
        return r[27] if r[28] else None

    @temp_c.setter
    def temp_c(self, value: float | None) -> None:
        raise AttributeError("a history record's sample is read-only")


class LiveFast:
    """Arrays and hand-over of the fast path for one :class:`~fusion.ekf.AttitudeFilter`."""

    def __init__(self, filt: AttitudeFilter) -> None:
        from fusion.filter_batch import _Bridge  # (the settings arrays of the batch kernel: the same helpers)

        br = _Bridge(filt)
        self.filt = filt
        self.core = filt._core  # the fast path is the filter's friend: it hands the state over exactly
        self.buffer = filt._buffer
        n = filt.settings.n_states
        o_qd, o_qdh, _, _, o_pred, _, _, nf = lk.f_layout(n, fk.NCF)
        F = np.zeros(nf)
        F[: fk.NCF] = br.cf
        F[o_qd : o_qd + n] = br.qd
        F[o_qdh : o_qdh + n] = br.qdh
        self.pr = pr = o_pred
        F[pr + lk.F_DQW] = 1.0
        F[pr + lk.F_VCLOCK] = 1.0 if filt._vision_clock else 0.0
        F[pr + lk.F_VAR_RATE] = filt._gyro_var_rate
        self.F = F
        self.ci = br.ci
        self.I = np.zeros(lk.I_LEN_ALL, dtype=np.int64)
        self.x = np.zeros(fk.NX)
        self.Q = np.zeros((_QUEUE_ROWS, lk.QW))
        self.H = np.zeros((_HISTORY_ROWS, lk.HW))
        self.out_i = _OUT_ROWS  # the estimate's row in the current block (a new block when full)
        self.out_rows: list[FloatArray] = []
        self.out_views: tuple[list[FloatArray], ...] = ()
        self.P: FloatArray = np.zeros((n, n))
        self.Pn: FloatArray = np.empty((n, n))
        self.Ps: list[FloatArray] = []
        self.on = False
        """``x``, ``P`` and the history rows are the state (else the Python filter's objects are)."""
        self.steady = False
        """... and the kernel may integrate samples (initialised, not recording)."""
        self.dirty = False  # samples integrated since the hand-over
        self.temp_in: float | None = None  # the latest integrated sample's temperature as given
        self.step: Any = lk.stepper()

    def new_out_block(self) -> None:
        """A block of estimate rows and the views of each row's fields (made by numpy in bulk: one view at a time
        cost more than the rest of the estimate's record). An estimate's arrays are views of its own row."""
        m = _OUT_ROWS
        blk = np.empty((m, lk.EST_OUT + 1))
        self.out_rows = list(blk)
        self.out_views = (
            *(list(blk[:, a:b]) for a, b in ((0, 4), (4, 7), (7, 10), (10, 13), (13, 16), (16, 19))),
            list(blk[:, 19:28].reshape(m, 3, 3)),
            list(blk[:, 28:37].reshape(m, 3, 3)),
        )
        self.out_i = 0

    # --- the predictor queue ---------------------------------------------------------------------------------

    def first(self, t1: float, g1: tuple[float, float, float], a1: tuple[float, float, float],
              tv: float, tflag: float) -> None:  # fmt: skip
        """The first sample: the predictor starts there (Δq = 1)."""
        F, pr = self.F, self.pr
        F[pr + lk.F_NEW_T] = t1
        F[pr + lk.F_NEW_G : pr + lk.F_NEW_G + 3] = g1
        F[pr + lk.F_NEW_A : pr + lk.F_NEW_A + 3] = a1
        F[pr + lk.F_DQW : pr + lk.F_DQW + 4] = (1.0, 0.0, 0.0, 0.0)
        k = (int(self.I[lk.I_HEAD]) + int(self.I[lk.I_LEN])) % self.Q.shape[0]
        self.Q[k] = (t1, *g1, *a1, 1.0, 0.0, 0.0, 0.0, tv, tflag)
        self.I[lk.I_LEN] += 1

    def grow(self) -> None:
        """Double the queue capacity (the rows kept in order from the head)."""
        Q, cap = self.Q, self.Q.shape[0]
        h, m = int(self.I[lk.I_HEAD]), int(self.I[lk.I_LEN])
        rows = np.concatenate((Q[h:], Q[:h]))[:m]
        self.Q = np.zeros((2 * cap, lk.QW))
        self.Q[:m] = rows
        self.I[lk.I_HEAD] = 0

    def pop(self) -> tuple[float, tuple[float, float, float], tuple[float, float, float], float | None]:
        """Take the queue's head for the Python filter (Δq divided by its increment, as the reference)."""
        h = int(self.I[lk.I_HEAD])
        row = self.Q[h].tolist()
        self.I[lk.I_HEAD] = (h + 1) % self.Q.shape[0]
        self.I[lk.I_LEN] -= 1
        F, o = self.F, self.pr + lk.F_DQW
        w2, x2, y2, z2 = F[o : o + 4].tolist()
        F[o : o + 4] = quat_normalize(quat_mul((row[7], -row[8], -row[9], -row[10]), (w2, x2, y2, z2)))
        return row[0], (row[1], row[2], row[3]), (row[4], row[5], row[6]), (row[11] if row[12] else None)

    def dq_window(self) -> tuple[float, float, float, float]:
        """The predictor's Δq."""
        o = self.pr + lk.F_DQW
        w, x, y, z = self.F[o : o + 4].tolist()
        return (w, x, y, z)

    def kernel_samples(self) -> int:
        """Samples the kernel integrated (the rest went through the Python filter)."""
        return int(self.I[lk.I_STEPS])

    def queued(self) -> int:
        """Samples in the predictor queue."""
        return int(self.I[lk.I_LEN])

    def add_pending(self, m: VisionMeasurement, newest_t: float | None, max_future_s: float) -> UpdateResult | None:
        """:meth:`fusion.delay_buffer.DelayBuffer.add_vision` for a measurement stamped after the state time (pending
        or future) while the fast path holds the state; None: any other (the Python filter takes it, the state
        handed back first). A time key already present may belong to a measurement the history has dropped since
        the hand-over (the records are made at the next one): the Python decides that too."""
        buf = self.buffer
        key = _key(m.t_cam)
        t_state = float(self.x[fk._T])
        td = self.core.st.td
        if key in buf._keys or not m.t_cam + td > t_state:
            return None
        if newest_t is not None and m.t_cam + td > newest_t + max_future_s:
            buf.core.counters["vision_future"] += 1
            return UpdateResult(m.t_cam, "future")
        first = buf._pending[0] if buf._pending else None
        _insert_sorted(buf._pending, m)
        buf._keys.add(key)
        if buf._pending[0] is not first or len(buf._pending) < 3:
            self.load_pending()
        return UpdateResult(m.t_cam, "pending")

    def load_pending(self) -> None:
        """The next pending measurement into ``F`` (its due time at t̂_d; the next one's due time)."""
        pend = self.buffer._pending
        td = self.core.st.td
        F, pr = self.F, self.pr
        if not pend:
            F[pr + lk.F_DUE] = F[pr + lk.F_DUE2] = math.inf
            F[pr + lk.F_MOK] = 0.0
            return
        m = pend[0]
        F[pr + lk.F_DUE] = m.t_cam + td
        F[pr + lk.F_DUE2] = pend[1].t_cam + td if len(pend) > 1 else math.inf
        F[pr + lk.F_MTCAM : pr + lk.F_MR + 9] = (m.t_cam, *m.q, *m.R.ravel().tolist())
        F[pr + lk.F_MOK] = 1.0

    def vision_done(self) -> None:
        """After the kernel applied the next pending measurement in a sample: its bookkeeping (as
        ErrorStateCore._vision's), the state handed back whole, the sample's history record."""
        self.P = self.Pn
        self.Pn = np.empty_like(self.Pn)
        self.flush_records()  # (the rows before it share the state of the hand-over)
        core, buf = self.core, self.buffer
        st = core.st
        F, pr = self.F, self.pr
        m = buf._pending.pop(0)
        m.t = float(F[pr + lk.F_MT])
        buf._applied.append(m)
        fk.load_state_vector(core, self.x.tolist())
        nis = st.nis
        st.P = self.P
        core.temp_in = float(F[pr + lk.F_MTEMP]) if F[pr + lk.F_MTFLAG] else None
        core.bits = int(self.I[lk.I_BITS])
        core._gap_var_rate = 0.0
        self.on = self.dirty = False
        m.nis = nis
        if core.nis_log is not None:
            core.nis_log[m.t_cam] = nis
        core._set_status(m, "accepted" if st.rej_count == 0 else "rejected")
        buf._push_record()

    # --- hand-over --------------------------------------------------------------------------------------------

    def enter(self) -> None:
        """Pack the Python state into ``x``/``P`` (the kernel's state from now on)."""
        core = self.core
        st = core.st
        self.x[:] = fk.state_vector(core)
        P = st.P
        if not (P.flags.c_contiguous and P.dtype == np.float64):
            P = st.P = np.ascontiguousarray(P, dtype=np.float64)
        self.P = P
        self.Ps = [P]
        I = self.I
        I[lk.I_GEN] = 0
        I[lk.I_NREC] = 0
        I[lk.I_BITS] = core.bits
        F, pr = self.F, self.pr
        self.load_pending()
        F[pr + lk.F_YAW] = 1.0 if st.yaw_unobserved else 0.0
        self.steady = st.initialised and core.t is not None and core.recorder is None and not core.replaying
        self.on = True
        self.dirty = False

    def swap(self) -> None:
        """The kernel propagated the covariance into ``Pn``: it is the state's now (a fresh array each block)."""
        self.P = self.Pn
        self.Ps.append(self.Pn)
        self.Pn = np.empty_like(self.Pn)

    def flush_records(self) -> None:
        """History records of the rows integrated so far, into the delay buffer: each a :class:`_RowRecord`, its
        state made from its row when read (a rewind, the ``history`` property)."""
        I = self.I
        m = int(I[lk.I_NREC])
        if m == 0:
            return
        rows = self.H[:m].copy()
        seg = _Segment(self.core.st.copy(), rows, self.Ps)
        hist = self.buffer.history
        new = object.__new__
        for i, t in enumerate(rows[:, lk.H_T].tolist()):
            r = new(_RowRecord)
            r.t_s = t
            r._seg = seg
            r._i = i
            hist.append(r)
        self.temp_in = float(rows[m - 1, lk.H_TEMP]) if rows[m - 1, lk.H_TFLAG] else None
        self.buffer.trim()
        I[lk.I_NREC] = 0
        self.Ps = [self.P]
        I[lk.I_GEN] = 0

    def exit(self) -> None:
        """Hand the state back to the Python filter (history records made, the fields the kernel changed written)."""
        if not self.on:
            return
        self.flush_records()
        self.on = False
        if not self.dirty:
            return
        core = self.core
        st = core.st
        v = self.x.tolist()
        st.q = (v[0], v[1], v[2], v[3])
        o = fk._ACC
        st.acc = (v[o], v[o + 1], v[o + 2], v[o + 3], v[o + 4], v[o + 5], v[o + 6],
                  (v[o + 7], v[o + 8], v[o + 9], v[o + 10]))  # fmt: skip
        o = fk._M
        st.m = (v[o], v[o + 1], v[o + 2])
        st.temp_offset_c = v[fk._DTC]
        st.temp_hold = v[fk._HOLD] != 0.0
        st.P = self.P
        core.t = v[fk._T]
        o = fk._G0
        core.g = (v[o], v[o + 1], v[o + 2])
        o = fk._A0
        core.a = (v[o], v[o + 1], v[o + 2])
        core.temp_in = self.temp_in
        core.bits = int(self.I[lk.I_BITS])
        core._gap_var_rate = 0.0
        self.dirty = False
