"""The ``fusion`` service: IMU + vision → EKF → ``rig/<rig>/attitude/fused``.

* Subscribes ``rig/<rig>/imu/raw`` and ``rig/<rig>/vision/attitude``; the filter runs on sensor time
  (``t_ns``), so late vision (capture time in the past) and out-of-order messages are handled by the filter's
  history; an IMU sample older than the newest one is counted (``imu_out_of_order``) and skipped.
* Publishes one :class:`~services.runtime.messages.FusedAttitude` per IMU sample (or every ``decimate``-th),
  stamped with the time the estimate refers to: that IMU sample's ``t_ns`` minus the IMU's signal delay when
  the filter compensates one (``imu_delay_s``, set from the IMU preset's low-pass group delay).
  ``mode`` = ``fused`` / ``imu_only`` (no recent vision).
* IMU loss: no IMU for ``imu_timeout_ms`` of the service's monotonic clock (``FusionService(clock=...)``, default the
  machine's) → ``imu_lost = true``, ``mode = vision_only``,
  one message per usable vision measurement (attitude from vision, rates by finite differences). When IMU
  samples come back after a short loss (≤ ``imu_resume_max_gap_s`` of sensor time, e.g. a starved process or
  a cable glitch) the filter simply continues across the gap (it inflates its covariance for the hole); after a
  longer loss, or if the IMU clock went backwards (a restarted source), it is reset and re-initialised from
  the IMU and the next vision measurement; until it is, output stays vision_only (flag ``recovering``).
* Queryable ``rig/<rig>/fusion/state`` (JSON: mode, counters, settings, filter snapshot; with parameter
  ``reset=true`` it resets first) and ``rig/<rig>/fusion/reset`` (resets the filter, replies the counters).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import zenoh

from fusion.conventions import body_rates_from_euler_rates
from fusion.errors import RigInputError
from fusion.filter_records import FusionFlags
from fusion.plausibility import INT64_MAX, SensorLimits, check_attitude_deg, imu_sample_problem
from fusion.vision_only import VisionOnlyTracker
from services.runtime.messages import FusedAttitude, ImuSample, VisionAttitude, cov_from_wire, cov_to_wire
from services.runtime.node import Node, NodeSettings, OutputPort, settings_from_table

if TYPE_CHECKING:
    from services.rigfile import ImuConfig

__all__ = ["FusionService", "FusionServiceSettings", "filter_settings_for", "run_fusion_service"]

FILTER_COUNTERS: Final = (
    "vision_accepted", "vision_rejected", "vision_too_old", "vision_future", "vision_duplicate",
    "initialisations", "reinitialisations", "gravity_accepted", "gravity_rejected", "imu_gaps",
)
"""The filter's outcome counters (fusion.ekf) that health and the state query report, summed over resets."""
SERVICE_HISTORY_S: Final = 2.0
"""The live service keeps 2 s of filter history (FilterSettings' default 0.5 s is for files): vision from a
loaded machine or over a network can be that late and is still applied, not dropped as too old."""
LATENCY_WINDOW: Final = 25
"""Vision latencies (newest IMU time − capture time at arrival) kept for the delay horizon."""
LATENCY_QUANTILE: Final = 0.5
"""The horizon follows the median latency of a full window: a start-up backlog or a few slow frames do not
stretch it (those are applied by rewinding the history, as before), a sustained latency does."""
LATENCY_MARGIN_S: Final = 0.02
DEFAULT_VISION_SIGMA_DEG: Final = 0.5
"""1σ assumed for a vision measurement that carried no sigma, in vision-only mode (deg)."""
REJECT_LOG_EVERY_S: Final = 5.0
"""At most one warning per input per this many seconds about rejected samples (all are counted)."""


@dataclass(frozen=True)
class FusionServiceSettings:
    """``[services.fusion]``: output decimation, IMU-loss timeout, and the filter settings table."""

    decimate: int = 1
    """Publish every n-th IMU-rate estimate (1 = every IMU sample)."""
    imu_timeout_ms: float = 100.0
    """No IMU sample for this long (wall clock) → IMU lost, publish vision-only attitude."""
    filter: Mapping[str, Any] = field(default_factory=dict)
    """``[services.fusion.filter]``: fields of :class:`fusion.filter_settings.FilterSettings`."""
    imu_resume_max_gap_s: float = 1.0
    """IMU back within this much sensor time of its last sample → continue the filter across the gap; else reset."""
    imu_preset: str | None = None
    """Tie the filter noise model to this IMU preset (default: the rig file's ``[imu] preset``)."""
    dispatch: str = "callback"
    """Node dispatch mode (:class:`services.runtime.node.NodeSettings`): ``callback`` = lowest latency."""
    max_future_ms: float = 1000.0
    """A sample stamped more than this ahead of its arrival time (receiver's clock), or jumping this much further
    ahead of its stream than the arrival times did, is rejected (clock skew between machines must be below)."""
    follow_vision_latency: bool = True
    """Hold the filter state as far behind the newest IMU sample as vision arrives late (median of the last
    25, + 20 ms; never below the filter's ``delay_horizon_s``, at most 0.9 × ``history_s``), so late
    vision is applied in time order instead of by rewinding the history at every measurement; the output
    stays at the newest IMU sample (predicted with the corrected gyro)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.decimate, int) and self.decimate >= 1):
            raise RigInputError(f"[services.fusion] decimate = {self.decimate!r}: expected an integer >= 1")
        if not (isinstance(self.imu_timeout_ms, int | float) and 5 <= self.imu_timeout_ms <= 60_000):
            raise RigInputError(f"[services.fusion] imu_timeout_ms = {self.imu_timeout_ms!r}: expected 5..60000 ms")
        if not (isinstance(self.imu_resume_max_gap_s, int | float) and 0 <= self.imu_resume_max_gap_s <= 60):
            raise RigInputError(
                f"[services.fusion] imu_resume_max_gap_s = {self.imu_resume_max_gap_s!r}: expected 0..60 s"
            )
        if not isinstance(self.filter, Mapping):
            raise RigInputError("[services.fusion] filter must be a table")
        if not (isinstance(self.max_future_ms, int | float) and 1 <= self.max_future_ms <= 3_600_000):
            raise RigInputError(f"[services.fusion] max_future_ms = {self.max_future_ms!r}: expected 1..3600000 ms")
        if not isinstance(self.follow_vision_latency, bool):
            raise RigInputError(
                f"[services.fusion] follow_vision_latency = {self.follow_vision_latency!r}: expected true or false"
            )

    @classmethod
    def from_table(cls, table: Mapping[str, Any], **overrides: Any) -> FusionServiceSettings:
        given = {k: v for k, v in overrides.items() if v is not None}
        return settings_from_table(cls, table, "[services.fusion]", **given)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "__dataclass_fields__"):
        return _jsonable(dataclasses.asdict(x))
    return x


def _finite_or_none(x: Any) -> float | None:
    """A float, or None where it is not finite (an undefined Euler 1σ: JSON has no NaN)."""
    v = float(x)
    return v if math.isfinite(v) else None


def _ms(t_s: float) -> float | None:
    """Seconds → milliseconds (µs resolution); None for NaN (not estimated)."""
    return round(float(t_s) * 1e3, 4) if math.isfinite(float(t_s)) else None


def _floats(x: Any, n: int) -> list[float]:
    """The ``n`` values of an array-like (any shape) as Python floats, row-major."""
    values: list[float] = np.asarray(x, dtype=np.float64).reshape(n).tolist()
    return values


_FLAG_NAMES: dict[int, tuple[FusionFlags, list[str]]] = {}
"""_flag_names of each FusionFlags instance seen (the filter shares one instance per bit mask)."""


def _flag_names(flags: Any) -> list[str]:
    """FusionFlags (dataclass of bools, an enum.Flag, or a sequence of names) → sorted list of set names."""
    if flags is None:
        return []
    if type(flags) is FusionFlags:  # frozen: its names once per instance (a fresh list each call)
        hit = _FLAG_NAMES.get(id(flags))
        if hit is None or hit[0] is not flags:
            hit = _FLAG_NAMES[id(flags)] = (flags, [k for k in flags.__dataclass_fields__ if getattr(flags, k) is True])
        return list(hit[1])
    if isinstance(flags, list | tuple | set | frozenset):
        return sorted(str(f) for f in flags)
    if hasattr(flags, "__dataclass_fields__"):
        return [k for k in flags.__dataclass_fields__ if getattr(flags, k) is True]
    if hasattr(flags, "name") and hasattr(flags, "__iter__"):  # enum.Flag
        return [str(f.name) for f in flags]
    return [str(flags)]


class FusionService:
    """The fusion service state machine (zenoh-free apart from the publish port; unit-testable)."""

    def __init__(
        self,
        node: Node,
        pub: OutputPort,
        settings: FusionServiceSettings,
        filter_settings: Any,
        *,
        clock: Callable[[], int] = time.monotonic_ns,
        limits: SensorLimits | None = None,
    ) -> None:
        """``clock``: monotonic ns of the IMU-loss timeout (arrival times of IMU samples); the wall clock's
        ``time.monotonic_ns`` unless a test drives it. ``limits``: the IMU's ranges (default generic)."""
        from fusion.ekf import AttitudeFilter

        self.clock = clock
        self.node = node
        self.pub = pub
        self.settings = settings
        self.filter_settings = filter_settings
        self.filter = AttitudeFilter(filter_settings)
        self.vision_latency_s: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.t_ref_ns: int | None = None
        self._last_q: Any = None  # the latest published quaternion (4,) (hemisphere continuity)
        self.last_imu_t_ns: int | None = None
        self.last_imu_arrival_ns: int | None = None
        """``clock`` time of the newest accepted IMU sample's arrival, ns."""
        self.limits = limits or SensorLimits()
        self._last_arrival: dict[str, tuple[int, int]] = {}
        """Per stream (imu, vision): (t_ns, arrival_ns) of its last accepted sample."""
        self._last_reject_log: dict[str, float] = {}
        self.tracker = VisionOnlyTracker()
        self.last_estimate: tuple[int, Any, Any, Any] | None = None
        """(t_ns, euler_rad, euler_rate_rad_s, sigma_rad) of the last fused estimate published."""
        self.imu_lost = False
        self.recovering = False
        self.n_imu = 0
        self.counters: dict[str, int] = {
            "imu_used": 0,
            "imu_out_of_order": 0,
            "imu_rejected_time": 0,
            "imu_rejected_range": 0,
            "vision_rejected_time": 0,
            "vision_rejected_range": 0,
            "vision_only_rejected": 0,
            "vision_used": 0,
            "vision_withheld": 0,
            "fused_published": 0,
            "vision_only_published": 0,
            "imu_lost_events": 0,
            "imu_resumed": 0,
            "resets": 0,
        }
        self.last_vision: VisionAttitude | None = None
        self._filter_totals = dict.fromkeys(FILTER_COUNTERS, 0)
        """The filter's outcome counters summed over the filters before the last reset."""
        self.last_nis: float | None = None
        self.mode = "initialising"
        self._vision_only_t_ref_ns = 0

    # ------------------------------------------------------------------ time
    def _t_s(self, t_ns: int) -> float:
        if self.t_ref_ns is None:
            self.t_ref_ns = t_ns
        return (t_ns - self.t_ref_ns) / 1e9

    # ------------------------------------------------------------------ input checks
    def _time_problem(self, stream: str, t_ns: int, arrival_ns: int) -> str | None:
        """Why ``t_ns`` (a sample of ``stream`` arriving at ``arrival_ns``, receiver's wall clock) is not a
        plausible sensor time, or None."""
        window_ns = round(self.settings.max_future_ms * 1e6)
        if t_ns > INT64_MAX - window_ns:
            return f"t_ns = {t_ns} is beyond the int64 range"
        ahead_ns = t_ns - arrival_ns
        if ahead_ns > window_ns:
            return f"stamped {ahead_ns / 1e9:.3f} s ahead of the receiver's clock (at most {window_ns / 1e9:g} s)"
        last = self._last_arrival.get(stream)
        if last is not None:
            jump_ns = (t_ns - last[0]) - (arrival_ns - last[1])
            if jump_ns > window_ns:
                return (f"jumps {(t_ns - last[0]) / 1e9:.3f} s ahead of the stream's last sample in "
                        f"{(arrival_ns - last[1]) / 1e9:.3f} s of arrival time")
        return None

    def _reject(self, counter: str, stream: str, msg: Any, reason: str) -> None:
        self.counters[counter] += 1
        now = time.monotonic()
        if now - self._last_reject_log.get(counter, -1e9) >= REJECT_LOG_EVERY_S:
            self._last_reject_log[counter] = now
            self.node.log.warning("rejected_sample", input=stream, seq=msg.seq, t_ns=msg.t_ns, reason=reason,
                                  total=self.counters[counter])

    # ------------------------------------------------------------------ inputs
    def on_imu(self, msg: ImuSample, arrival_ns: int) -> None:
        problem = self._time_problem("imu", msg.t_ns, arrival_ns)
        if problem is not None:
            self._reject("imu_rejected_time", "imu", msg, problem)
            return
        problem = imu_sample_problem((msg.gx_rad_s, msg.gy_rad_s, msg.gz_rad_s),
                                     (msg.ax_m_s2, msg.ay_m_s2, msg.az_m_s2), self.limits)
        if problem is not None:
            self._reject("imu_rejected_range", "imu", msg, problem)
            return
        if self.last_imu_t_ns is not None and msg.t_ns <= self.last_imu_t_ns:
            self.counters["imu_out_of_order"] += 1
            return
        now = self.clock()
        self._last_arrival["imu"] = (msg.t_ns, arrival_ns)
        if self.imu_lost:
            self.imu_lost = False
            last = self.last_imu_t_ns
            gap_s = None if last is None else (msg.t_ns - last) / 1e9
            if gap_s is not None and 0 < gap_s <= self.settings.imu_resume_max_gap_s and self.filter.initialised:
                self.counters["imu_resumed"] += 1
                self.node.log.info("imu_recovered", t_ns=msg.t_ns, gap_s=round(gap_s, 4), action="continue")
            else:
                self.recovering = True
                self._reset_filter("imu_recovered")
                self.node.log.info("imu_recovered", t_ns=msg.t_ns, gap_s=gap_s, action="reset")
        self.last_imu_arrival_ns = now
        self.last_imu_t_ns = msg.t_ns
        est = self.filter.add_imu(
            self._t_s(msg.t_ns),
            (msg.gx_rad_s, msg.gy_rad_s, msg.gz_rad_s),  # (finite floats: checked above)
            (msg.ax_m_s2, msg.ay_m_s2, msg.az_m_s2),
            msg.temp_c,  # drives the filter's gyro temperature-coefficient states (None: held)
        )
        self.counters["imu_used"] += 1
        if est is None:
            self.mode = "initialising"
            return
        self.recovering = False
        self.tracker.clear()
        self.n_imu += 1
        if self.n_imu % self.settings.decimate:
            return
        # the estimate's own time: the IMU sample time minus the IMU's signal delay when the filter compensates
        # it (FilterSettings.imu_delay_s, e.g. the MPU-6050's low-pass group delay)
        assert self.t_ref_ns is not None
        self._publish_estimate(est, self.t_ref_ns + round(float(est.t_s) * 1e9))

    def on_vision(self, msg: VisionAttitude, arrival_ns: int) -> None:
        if not msg.ok:
            self.counters["vision_withheld"] += 1
            return
        problem = self._time_problem("vision", msg.t_ns, arrival_ns)
        if problem is not None:
            self._reject("vision_rejected_time", "vision", msg, problem)
            return
        finding = check_attitude_deg(np.array([[msg.roll_deg, msg.pitch_deg, msg.yaw_deg]]))
        if finding is not None:
            self._reject("vision_rejected_range", "vision", msg, f"{finding.column}: {finding.reason}")
            return
        self._last_arrival["vision"] = (msg.t_ns, arrival_ns)
        self.last_vision = msg
        self.counters["vision_used"] += 1
        if self.imu_lost or self.recovering:
            self._publish_vision_only(msg)
        if self.imu_lost:
            return  # the filter is reset when the IMU comes back; nothing to propagate against now
        if self.last_imu_t_ns is not None:
            self._follow_latency((self.last_imu_t_ns - msg.t_ns) / 1e9)
        # The rotation-vector covariance where the message has one (defined at every attitude), else its Euler 1σ.
        cov = None if msg.cov_rotvec_rad2 is None else np.array(cov_from_wire(msg.cov_rotvec_rad2))
        sig = [msg.roll_sigma_deg, msg.pitch_sigma_deg, msg.yaw_sigma_deg]
        sigma_rad = None if any(s is None for s in sig) else np.radians(np.array(sig, dtype=np.float64))
        q = np.array(msg.q_eb())
        result = self.filter.add_vision(self._t_s(msg.t_ns), q, sigma_rad, cov)
        nis = float(result.nis)
        if math.isfinite(nis):
            self.last_nis = nis
        # Outcomes are counted from the filter (filter_counters): a measurement stamped after the filter's
        # state time is only "pending" here and is accepted or rejected when the IMU reaches its time.

    def _follow_latency(self, late_s: float) -> None:
        """Set the filter's delay horizon from the recent vision latencies (FusionServiceSettings)."""
        if not self.settings.follow_vision_latency or self.filter_settings.delay_horizon_s == 0.0:
            return
        self.vision_latency_s.append(late_s)
        if len(self.vision_latency_s) < LATENCY_WINDOW:  # not on the start-up backlog
            return
        want = max(self.filter_settings.delay_horizon_s,
                   float(np.quantile(self.vision_latency_s, LATENCY_QUANTILE)) + LATENCY_MARGIN_S)
        if abs(want - self.filter.delay_horizon_s) > 0.25 * LATENCY_MARGIN_S:
            self.filter.delay_horizon_s = want

    # ------------------------------------------------------------------ outputs
    def _publish_estimate(self, est: Any, t_ns: int) -> None:
        # Per published sample: scalar arithmetic on the estimate's floats (math.degrees is numpy's degrees, the
        # same product) instead of a dozen numpy calls on 3-vectors.
        deg = math.degrees
        e0, e1, e2 = _floats(est.euler_rad, 3)
        e_deg = [deg(e0), deg(e1), deg(e2)]
        r0, r1, r2 = _floats(est.euler_rate_rad_s, 3)
        de_deg = [deg(r0), deg(r1), deg(r2)]
        extra_flags = []
        if not (math.isfinite(de_deg[0]) and math.isfinite(de_deg[1]) and math.isfinite(de_deg[2])):
            # gimbal lock: Euler rates undefined (body rates still valid)
            de_deg = [v if math.isfinite(v) else 0.0 for v in de_deg]
            extra_flags.append("euler_rates_undefined")
        s0, s1, s2 = _floats(est.sigma_rad, 3)
        s_deg = [deg(s0), deg(s1), deg(s2)]  # NaN in the gimbal band → null
        cov = getattr(est, "cov_rotvec_rad2", None)
        cov_wire = None
        if cov is not None:
            c = _floats(cov, 9)
            if all(map(math.isfinite, c)):
                cov_wire = cov_to_wire([c[0:3], c[3:6], c[6:9]])
        self.last_estimate = (t_ns, np.radians(e_deg), np.radians(de_deg), np.radians(s_deg))
        q = _floats(est.q_eb, 4)
        last_q = self._last_q
        if last_q is not None and q[0] * last_q[0] + q[1] * last_q[1] + q[2] * last_q[2] + q[3] * last_q[3] < 0.0:
            q = [-q[0], -q[1], -q[2], -q[3]]  # hemisphere continuity: q and −q are one attitude (w crossing 0)
        self._last_q = q
        w = _floats(est.body_rate_rad_s, 3)
        b = _floats(est.gyro_bias_rad_s, 3)
        flags = _flag_names(getattr(est, "flags", None)) + extra_flags
        coasting = "coasting" in flags
        self.mode = "imu_only" if coasting else "fused"
        nis = getattr(est, "nis", None)
        nis_f = float(nis) if nis is not None and math.isfinite(float(nis)) else self.last_nis
        t_vis = self.filter.last_vision_t_s
        age = None if t_vis is None or self.t_ref_ns is None else (t_ns - self.t_ref_ns) / 1e6 - t_vis * 1e3
        self.pub.put(
            FusedAttitude(
                t_ns=t_ns,
                seq=self.pub.seq,
                roll_deg=float(e_deg[0]),
                pitch_deg=float(e_deg[1]),
                yaw_deg=float(e_deg[2]),
                roll_rate_deg_s=float(de_deg[0]),
                pitch_rate_deg_s=float(de_deg[1]),
                yaw_rate_deg_s=float(de_deg[2]),
                roll_sigma_deg=_finite_or_none(s_deg[0]),
                pitch_sigma_deg=_finite_or_none(s_deg[1]),
                yaw_sigma_deg=_finite_or_none(s_deg[2]),
                cov_rotvec_rad2=cov_wire,
                qw=float(q[0]),
                qx=float(q[1]),
                qy=float(q[2]),
                qz=float(q[3]),
                p_rad_s=float(w[0]),
                q_rad_s=float(w[1]),
                r_rad_s=float(w[2]),
                bgx_rad_s=float(b[0]),
                bgy_rad_s=float(b[1]),
                bgz_rad_s=float(b[2]),
                nis=nis_f,
                time_offset_ms=_ms(getattr(est, "time_offset_s", math.nan)),
                time_offset_sigma_ms=_ms(getattr(est, "time_offset_sigma_s", math.nan)),
                mode=self.mode,
                imu_lost=False,
                vision_age_ms=None if age is None else round(age, 3),
                flags=flags,
            )
        )
        self.counters["fused_published"] += 1

    def _publish_vision_only(self, msg: VisionAttitude) -> None:
        """Update the vision-only tracker with ``msg`` and publish its estimate (if the measurement passed)."""
        from fusion.conventions import quaternion_from_euler

        t_ref = self._vision_only_t_ref_ns
        if not self.tracker.initialised:
            t_ref = msg.t_ns
            last = self.last_estimate
            if last is not None and 0 <= msg.t_ns - last[0] <= 5e9:
                t_ref = last[0]
                self.tracker.reset(0.0, last[1], last[3], last[2])
            self._vision_only_t_ref_ns = t_ref
        sig = [msg.roll_sigma_deg, msg.pitch_sigma_deg, msg.yaw_sigma_deg]
        sigma = np.radians([DEFAULT_VISION_SIGMA_DEG if s is None else float(s) for s in sig])
        z = np.radians([msg.roll_deg, msg.pitch_deg, msg.yaw_deg])
        if not self.tracker.update((msg.t_ns - t_ref) / 1e9, z, sigma):
            self._reject("vision_only_rejected", "vision", msg, "outside the vision-only tracker's gate (or not newer)")
            return
        e = self.tracker.euler_rad
        rate = self.tracker.euler_rate_rad_s
        s_deg = np.degrees(self.tracker.sigma_rad)
        flags = ["imu_lost" if self.imu_lost else "recovering", "vision_only", "rates_from_vision"]
        try:
            pqr = np.asarray(body_rates_from_euler_rates(e, rate), dtype=np.float64)
        except RigInputError:  # gimbal lock: body rates undefined from Euler rates
            pqr = np.zeros(3)
        q = np.asarray(quaternion_from_euler(e), dtype=np.float64)
        e_deg = np.degrees(e)
        if self._last_q is not None and float(q @ np.asarray(self._last_q, dtype=np.float64)) < 0.0:
            q = -q
        self._last_q = q
        self.mode = "vision_only"
        self.pub.put(
            FusedAttitude(
                t_ns=t_ref + round(self.tracker.t_s * 1e9),
                seq=self.pub.seq,
                roll_deg=float(e_deg[0]),
                pitch_deg=float(e_deg[1]),
                yaw_deg=float(e_deg[2]),
                roll_rate_deg_s=float(np.degrees(rate[0])),
                pitch_rate_deg_s=float(np.degrees(rate[1])),
                yaw_rate_deg_s=float(np.degrees(rate[2])),
                roll_sigma_deg=_finite_or_none(s_deg[0]),
                pitch_sigma_deg=_finite_or_none(s_deg[1]),
                yaw_sigma_deg=_finite_or_none(s_deg[2]),
                qw=float(q[0]),
                qx=float(q[1]),
                qy=float(q[2]),
                qz=float(q[3]),
                p_rad_s=float(pqr[0]),
                q_rad_s=float(pqr[1]),
                r_rad_s=float(pqr[2]),
                nis=None,
                mode="vision_only",
                imu_lost=self.imu_lost,
                vision_age_ms=0.0,
                flags=flags,
            )
        )
        self.counters["vision_only_published"] += 1

    # ------------------------------------------------------------------ supervision
    def check_imu(self) -> None:
        """Flag IMU loss after ``imu_timeout_ms`` without IMU samples (call from the loop)."""
        if self.imu_lost or self.last_imu_arrival_ns is None:
            return
        if (self.clock() - self.last_imu_arrival_ns) / 1e6 > self.settings.imu_timeout_ms:
            self.imu_lost = True
            self.tracker.clear()  # restarts from the last fused estimate at the next vision measurement
            self.mode = "vision_only"
            self.counters["imu_lost_events"] += 1
            self.node.log.warning("imu_lost", timeout_ms=self.settings.imu_timeout_ms, last_t_ns=self.last_imu_t_ns)

    def _reset_filter(self, reason: str) -> None:
        for key in FILTER_COUNTERS:
            self._filter_totals[key] += self.filter.counters[key]
        self.filter.reset()
        self.t_ref_ns = None
        self.last_imu_t_ns = None
        self.last_nis = None
        self.n_imu = 0
        self.counters["resets"] += 1
        self.node.log.info("filter_reset", reason=reason)

    def filter_counters(self) -> dict[str, int]:
        """Measurement outcomes as the filter decided them, over the service's life, and the pending gauge."""
        out = {key: self._filter_totals[key] + self.filter.counters[key] for key in FILTER_COUNTERS}
        out["vision_pending"] = self.filter.pending_vision
        return out

    def update_notes(self) -> None:
        self.node.notes.update(self.counters)
        self.node.notes.update(self.filter_counters())
        self.node.notes.update(mode=self.mode, imu_lost=self.imu_lost, last_nis=self.last_nis,
                               delay_horizon_ms=round(self.filter.delay_horizon_s * 1e3, 1))
        if self.filter.settings.time_offset_state:
            P = self.filter.state.P
            self.node.notes.update(time_offset_ms=_ms(self.filter.time_offset_s),
                                   time_offset_sigma_ms=_ms(math.sqrt(max(float(P[-1, -1]), 0.0))))
        self.node.status = "degraded" if self.imu_lost else ("ok" if self.mode in ("fused",) else "degraded")
        self.node.message = {
            "fused": "",
            "imu_only": "no recent vision: coasting on the IMU",
            "vision_only": "IMU lost: publishing vision-only attitude",
            "initialising": "waiting for IMU/vision to initialise the filter",
        }.get(self.mode, "")

    def state(self) -> dict[str, Any]:
        snap: Any
        try:
            snap = self.filter.snapshot()
        except Exception as exc:  # the snapshot is diagnostic; a failure must not break the queryable
            snap = {"error": str(exc)}
        out: dict[str, Any] = _jsonable(
            {
                "service": self.node.service,
                "t_ns": time.time_ns(),
                "mode": self.mode,
                "imu_lost": self.imu_lost,
                "last_imu_t_ns": self.last_imu_t_ns,
                "t_ref_ns": self.t_ref_ns,
                "counters": {**self.counters, **self.filter_counters()},
                "settings": {
                    "decimate": self.settings.decimate,
                    "imu_timeout_ms": self.settings.imu_timeout_ms,
                    "filter": self.filter_settings,
                },
                "filter": snap,
            }
        )
        return out

    def on_state_query(self, query: zenoh.Query) -> None:
        reset = (query.parameters.get("reset") or "").lower() in ("1", "true", "yes")
        if reset:
            self._reset_filter("query")
        query.reply(query.key_expr, json.dumps(self.state()), encoding=zenoh.Encoding.APPLICATION_JSON)

    def on_reset_query(self, query: zenoh.Query) -> None:
        self._reset_filter("query")
        query.reply(
            query.key_expr,
            json.dumps({"ok": True, "resets": self.counters["resets"]}),
            encoding=zenoh.Encoding.APPLICATION_JSON,
        )


def filter_settings_for(
    settings: FusionServiceSettings, imu: ImuConfig | None, *, where: str = "[services.fusion.filter]"
) -> Any:
    """FilterSettings: the ``filter`` table over the defaults, with the noise model of the IMU preset
    (``settings.imu_preset`` or the rig's ``[imu] preset``, at its ``rate_hz``) and the rig's ``[imu]
    lever_arm_b_m``, unless the table sets those fields itself. ``imu`` None: the rig file has no ``[imu]`` table
    (or there is no rig file): the defaults, or ``settings.imu_preset`` at 1 kHz."""
    from fusion.filter_settings import FilterSettings

    table = dict(settings.filter)
    base = FilterSettings.from_mapping(table, source=where) if table else FilterSettings()
    preset = settings.imu_preset or (imu.preset if imu is not None else None)
    if preset is not None:
        from imu.filter_presets import settings_for_imu_model
        from imu.presets import get_preset

        model = get_preset(str(preset))
        tuned = settings_for_imu_model(model, imu.rate_hz if imu is not None else 1000.0, base=base)
        # fields the user set explicitly win over the preset-derived ones
        base = tuned.replace(**{k: getattr(base, k) for k in table}) if table else tuned
    if "history_s" not in table:
        base = base.replace(history_s=max(base.history_s, SERVICE_HISTORY_S))
    if "lever_arm_b_m" not in table and imu is not None:
        base = base.replace(lever_arm_b_m=tuple(float(v) for v in imu.lever_arm_b_m))
    return base


def run_fusion_service(
    node_settings: NodeSettings, settings: FusionServiceSettings, filter_settings: Any,
    limits: SensorLimits | None = None,
) -> None:
    """Run the fusion service until stopped (``limits``: the IMU's ranges for the input checks)."""
    node_settings = dataclasses.replace(node_settings, dispatch=settings.dispatch, exclusive=True)
    with Node(node_settings) as node:
        pub = node.publish(node.topics.fused, express=True)
        svc = FusionService(node, pub, settings, filter_settings, limits=limits)
        node.subscribe(node.topics.imu, ImuSample, svc.on_imu)
        node.subscribe(node.topics.vision, VisionAttitude, svc.on_vision)
        node.queryable(node.topics.fusion_state, svc.on_state_query)
        node.queryable(node.topics.fusion_reset, svc.on_reset_query)
        check_period_s = min(0.02, settings.imu_timeout_ms / 4e3)
        while node.running:
            node.poll(check_period_s)
            with node.lock:
                svc.check_imu()
                svc.update_notes()
