"""The delay buffer around the error-state core: a ring of past states (``history_s``) and the vision
measurements of that window, so that a measurement stamped in the past rewinds the core to the record
before its stamp and re-propagates the stored IMU samples, re-applying every measurement of the window in
time order (late, out-of-order and duplicated measurements give the same result as in-order ones).
Measurements stamped after the state time wait until the IMU reaches them.

With the camera-to-IMU time offset estimated, a measurement captured at ``t_cam`` (camera clock) is due at
IMU time ``t_cam + t̂_d`` with the estimate of the state it is applied to (decided when the core reaches it,
in a replay too), so the result does not depend on the order in which measurements arrive.
"""

from __future__ import annotations

from collections import deque

from fusion.filter_core import ErrorStateCore
from fusion.filter_records import UpdateResult, VisionMeasurement
from fusion.filter_state import HistoryRecord, Vec3

__all__ = ["DUPLICATE_TOL_S", "DelayBuffer"]

DUPLICATE_TOL_S = 1e-9
"""Vision measurements whose capture times (camera clock) round to the same multiple of this (s) are duplicates."""


def _key(t_s: float) -> int:
    return round(t_s / DUPLICATE_TOL_S)


def _due(m: VisionMeasurement, td: float, t_state: float | None) -> None:
    """Set the filter time of ``m`` (about to be applied in the interval after ``t_state``): t_cam + t̂_d, not
    before the interval start (t̂_d may have decreased since it was found due)."""
    t = m.t_cam + td
    m.t = t if t_state is None or t > t_state else t_state


def _insert_sorted(lst: list[VisionMeasurement], m: VisionMeasurement) -> None:
    i = len(lst)
    while i > 0 and lst[i - 1].t_cam > m.t_cam:
        i -= 1
    lst.insert(i, m)


class DelayBuffer:
    """History of core states and the measurements inside it; feeds the core in time order."""

    def __init__(self, core: ErrorStateCore, history_s: float) -> None:
        self.core = core
        self._history_s = history_s
        self.history: deque[HistoryRecord] = deque()
        """One record per integrated IMU sample, oldest first (read-only outside this class)."""
        self._applied: list[VisionMeasurement] = []
        self._pending: list[VisionMeasurement] = []
        self._keys: set[int] = set()  # time keys of applied + pending measurements (duplicate detection)

    def clear(self) -> None:
        """Forget the history and every measurement."""
        self.history.clear()
        self._applied = []
        self._pending = []
        self._keys = set()

    @property
    def pending(self) -> int:
        """Measurements stamped after the state time (applied when the IMU gets there)."""
        return len(self._pending)

    def process_imu(self, t1: float, g1: Vec3, a1: Vec3, temp_c: float | None) -> None:
        """Advance the core to one IMU sample (with the measurements stamped up to it) and record it."""
        core = self.core
        core.counters["imu_samples"] += 1
        if core.t is None:
            core.first_sample(t1, g1, a1, temp_c)
            self._drop_too_old_pending()
            self._push_record()
            return
        meas: list[VisionMeasurement] = []
        pend = self._pending
        td = core.st.td
        while pend and pend[0].t_cam + td <= t1:
            m = pend.pop(0)
            _due(m, td, core.t)
            meas.append(m)
            self._applied.append(m)
        core.advance(t1, g1, a1, meas, temp_c, self.history)
        self._push_record()

    def add_vision(self, m: VisionMeasurement, newest_t: float | None, max_future_s: float) -> UpdateResult:
        """Take a vision measurement: duplicate, pending (after the state time; ``future`` beyond
        ``newest_t + max_future_s``), ``too_old`` (before the history) or late (rewind and replay now)."""
        t_cam = m.t_cam
        counters = self.core.counters
        key = _key(m.t_cam)
        if key in self._keys:
            counters["vision_duplicate"] += 1
            return UpdateResult(m.t_cam, "duplicate")
        t_state = self.core.t
        td = self.core.st.td
        if t_state is None or t_cam + td > t_state:
            if newest_t is not None and t_cam + td > newest_t + max_future_s:
                counters["vision_future"] += 1
                return UpdateResult(m.t_cam, "future")
            _insert_sorted(self._pending, m)
            self._keys.add(key)
            return UpdateResult(m.t_cam, "pending")
        # Late: rewind to the last record strictly before its due time and re-propagate.
        hist = self.history
        k = len(hist) - 1
        while k >= 0 and hist[k].t_s >= t_cam + hist[k].state.td:
            k -= 1
        if k < 0:
            counters["vision_too_old"] += 1
            return UpdateResult(m.t_cam, "too_old")
        counters["vision_late"] += 1
        m.t = t_cam + hist[k].state.td
        _insert_sorted(self._applied, m)
        self._keys.add(key)
        self._rewind_and_replay(k)
        return UpdateResult(m.t_cam, m.status, m.nis)

    def _push_record(self) -> None:
        hist = self.history
        core = self.core
        t = core.t
        assert t is not None
        hist.append(HistoryRecord(t, core.g, core.a, core.st.copy(), core.temp_in))
        self.trim()

    def trim(self) -> None:
        """Drop the records older than the history (at least two kept) and the measurements before the oldest."""
        hist = self.history
        limit = hist[-1].t_s - self._history_s
        while len(hist) > 2 and hist[0].t_s < limit:
            hist.popleft()
        applied = self._applied
        oldest = hist[0].t_s
        if applied and applied[0].t <= oldest:
            i = 0
            while i < len(applied) and applied[i].t <= oldest:
                self._keys.discard(_key(applied[i].t_cam))
                i += 1
            del applied[:i]

    def _rewind_and_replay(self, k: int) -> None:
        """Restore record ``k`` and re-propagate the later stored IMU samples with every measurement."""
        core = self.core
        core.counters["rewinds"] += 1
        hist = self.history
        later = [hist.pop() for _ in range(len(hist) - 1 - k)]
        later.reverse()
        start = hist[k]
        core.restore(start)
        if core.recorder is not None:
            core.recorder.truncate_after(start.t_s)
        core.replaying = True
        try:
            applied = self._applied
            i = 0
            while i < len(applied) and applied[i].t <= start.t_s:
                i += 1
            for rec in later:
                t1 = rec.t_s
                meas: list[VisionMeasurement] = []
                td = core.st.td
                while i < len(applied) and applied[i].t_cam + td <= t1:
                    _due(applied[i], td, core.t)
                    meas.append(applied[i])
                    i += 1
                core.advance(t1, rec.gyro_rad_s, rec.accel_m_s2, meas, rec.temp_c, hist)
                self._push_record()
        finally:
            core.replaying = False

    def _drop_too_old_pending(self) -> None:
        t_state = self.core.t
        assert t_state is not None
        keep = []
        td = self.core.st.td
        for m in self._pending:
            if m.t_cam + td < t_state:
                self.core.counters["vision_too_old"] += 1
                self._keys.discard(_key(m.t_cam))
            else:
                keep.append(m)
        self._pending = keep
