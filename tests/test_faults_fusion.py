"""Fault injection into a real fusion service process (real router, real zenoh sessions): one IMU sample stamped
20 s ahead, t_ns = 10**30, gyro 1e6 rad/s, a sequence number jumping to 2.5e9 and back, and, with the IMU
lost, a foreign publisher's vision stamped +1 h with roll 90°. Each is rejected and counted, never moves the
filter's clock, and the fused output goes on; at shutdown no callback traceback.

The test process is the IMU (400 Hz, level and at rest) and vision (40 Hz, 20 ms late) publisher."""

from __future__ import annotations

import itertools
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from test_services_helpers import router, spawn, wait_until

from services.runtime.zenoh_config import ZenohSettings

pytestmark = pytest.mark.slow  # a fusion service child process and ~20 s of live traffic

RIG = "faults"
IMU_PERIOD_S = 0.0025
VISION_EVERY = 10
"""One vision message per this many IMU samples (40 Hz)."""
VISION_LATE_NS = 20_000_000
STARTUP_TIMEOUT_S = 60.0
SETTLE_S = 1.0
"""Live traffic after an injection before the output is judged (s of the publisher's clock)."""
MAX_OUTPUT_GAP_S = 0.5
"""The fused output must not pause longer than this around an injected sample (a +20 s sample silenced it
for 20 s before)."""
MAX_ROLL_DEG = 2.0
"""At rest and level: a fused roll beyond this is the injected fault leaking through."""
INT64_MAX = 2**63 - 1
G = 9.80665


def _imu(t_ns: int, seq: int, gx: float = 0.0) -> bytes:
    return json.dumps({"t_ns": t_ns, "seq": seq, "gx_rad_s": gx, "gy_rad_s": 0.0, "gz_rad_s": 0.0,
                       "ax_m_s2": 0.0, "ay_m_s2": 0.0, "az_m_s2": -G}).encode()


def _vision(t_ns: int, seq: int, roll_deg: float = 0.0) -> bytes:
    r = math.radians(roll_deg)
    return json.dumps({"t_ns": t_ns, "seq": seq, "roll_deg": roll_deg, "pitch_deg": 0.0, "yaw_deg": 0.0,
                       "qw": math.cos(r / 2), "qx": math.sin(r / 2), "qy": 0.0, "qz": 0.0, "ok": True,
                       "n_points": 50, "roll_sigma_deg": 0.2, "pitch_sigma_deg": 0.2,
                       "yaw_sigma_deg": 0.2}).encode()


@dataclass
class Rig:
    """The live traffic: IMU + vision publisher thread, fused output and fusion health collected."""

    session: Any
    fused: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    health: dict[str, Any] = field(default_factory=dict)
    imu_on: bool = True
    inject: Callable[[int, int], bytes] | None = None
    vision_fn: Callable[[int, int], bytes] | None = None
    stop: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def run(self) -> None:
        imu = self.session.declare_publisher(f"rig/{RIG}/imu/raw")
        vis = self.session.declare_publisher(f"rig/{RIG}/vision/attitude")
        seq = vseq = i = 0
        t0 = time.monotonic()
        while not self.stop.is_set():
            i += 1
            delay = t0 + i * IMU_PERIOD_S - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            t_ns = time.time_ns()
            with self.lock:
                bad, self.inject = self.inject, None
                imu_on, vision_fn = self.imu_on, self.vision_fn
            if imu_on:
                imu.put(bad(t_ns, seq) if bad is not None else _imu(t_ns, seq))
                seq += 1
            if i % VISION_EVERY == 0:
                vis.put(vision_fn(t_ns, vseq) if vision_fn is not None else _vision(t_ns - VISION_LATE_NS, vseq))
                vseq += 1

    def notes(self) -> dict[str, Any]:
        return dict(self.health.get("notes", {}))

    def imu_input(self) -> dict[str, Any]:
        return next(i for i in self.health.get("inputs", []) if i["key"].endswith("/imu/raw"))

    def after(self, mark: int) -> list[tuple[int, dict[str, Any]]]:
        return self.fused[mark:]

    def wait_health_after(self, t_ns: int) -> None:
        """Wait for a health message published after ``t_ns`` plus the settle time."""
        wait_until(lambda: self.health.get("t_ns", 0) > t_ns + SETTLE_S * 1e9, STARTUP_TIMEOUT_S,
                   "fusion health after the injection")


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Rig, Any, Path]]:
    tmp = tmp_path_factory.mktemp("faults_fusion")
    with router(tmp) as endpoint:
        log = tmp / "fusion.log"
        proc = spawn(["service", "fusion", "--connect", endpoint, "--rig", RIG], log)
        session = zenoh.open(ZenohSettings(connect=(endpoint,)).to_config())
        r = Rig(session)
        session.declare_subscriber(f"rig/{RIG}/attitude/fused",
                                   lambda s: r.fused.append((time.time_ns(), json.loads(s.payload.to_bytes()))))
        session.declare_subscriber(f"rig/{RIG}/health/fusion",
                                   lambda s: r.health.update(json.loads(s.payload.to_bytes())))
        thread = threading.Thread(target=r.run, daemon=True)
        try:
            wait_until(lambda: r.health, STARTUP_TIMEOUT_S, "fusion health (the service up)")
            thread.start()
            wait_until(lambda: any(m["mode"] == "fused" for _, m in r.fused[-50:]), STARTUP_TIMEOUT_S,
                       "fused output")
            wait_until(lambda: r.notes().get("mode") == "fused", STARTUP_TIMEOUT_S, "health notes of the fused mode")
            yield r, proc, log
        finally:
            r.stop.set()
            thread.join(5.0)
            session.close()
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _inject(r: Rig, bad: Callable[[int, int], bytes]) -> tuple[int, int]:
    mark = len(r.fused)
    t_ns = time.time_ns()
    with r.lock:
        r.inject = bad
    wait_until(lambda: r.inject is None, 5.0, "the injected sample sent")
    r.wait_health_after(t_ns)
    return mark, t_ns


def _max_gap_s(items: list[tuple[int, dict[str, Any]]]) -> float:
    arrivals = [a for a, _ in items]
    return max((b - a) / 1e9 for a, b in itertools.pairwise(arrivals))


def test_sample_stamped_20_s_ahead_is_rejected(rig: tuple[Rig, Any, Path]) -> None:
    r, _, _ = rig
    before = r.notes().get("imu_rejected_time", 0)
    lost_before = r.notes()["imu_lost_events"]
    mark, _ = _inject(r, lambda t, q: _imu(t + 20_000_000_000, q))
    out = r.after(mark)
    assert r.notes()["imu_rejected_time"] == before + 1
    assert r.notes()["imu_lost_events"] == lost_before  # the loss timer runs on accepted samples only
    assert _max_gap_s(out) < MAX_OUTPUT_GAP_S, "the fused output paused after the future sample"
    assert all(m["t_ns"] < time.time_ns() for _, m in out)
    assert all(abs(m["roll_deg"]) < MAX_ROLL_DEG and m["mode"] == "fused" for _, m in out[-100:])


def test_t_ns_beyond_int64_is_a_bad_payload(rig: tuple[Rig, Any, Path]) -> None:
    r, _, _ = rig
    before = r.imu_input()["decode_errors"]
    mark, _ = _inject(r, lambda _t, q: _imu(10**30, q))
    assert r.imu_input()["decode_errors"] == before + 1
    out = r.after(mark)
    assert all(m["t_ns"] <= INT64_MAX for _, m in out)
    assert _max_gap_s(out) < MAX_OUTPUT_GAP_S


def test_gyro_beyond_range_is_rejected(rig: tuple[Rig, Any, Path]) -> None:
    r, _, _ = rig
    before = r.notes().get("imu_rejected_range", 0)
    mark, _ = _inject(r, lambda t, q: _imu(t, q, gx=1e6))
    assert r.notes()["imu_rejected_range"] == before + 1
    out = r.after(mark)
    assert max(abs(m["roll_deg"]) for _, m in out) < MAX_ROLL_DEG, "the 1e6 rad/s sample reached the filter"


def test_seq_jump_and_back_are_resets_not_gaps(rig: tuple[Rig, Any, Path]) -> None:
    r, _, _ = rig
    gaps_before = r.imu_input()["seq_gaps"]
    resets_before = r.imu_input()["seq_resets"]
    _inject(r, lambda t, _q: _imu(t, 2_500_000_000))
    assert r.imu_input()["seq_gaps"] - gaps_before < 10, r.imu_input()
    assert r.imu_input()["seq_resets"] == resets_before + 2  # the jump up and the return


def test_vision_only_is_the_filters_estimate_not_a_relay(rig: tuple[Rig, Any, Path]) -> None:
    r, _, _ = rig
    foreign_before = r.notes().get("vision_rejected_time", 0)
    with r.lock:
        r.imu_on = False
    wait_until(lambda: r.notes().get("imu_lost"), STARTUP_TIMEOUT_S, "imu_lost in health")
    mark = len(r.fused)
    with r.lock:  # a foreign client: +1 h, roll 90°
        r.vision_fn = lambda t, q: _vision(t + 3_600_000_000_000, q, roll_deg=90.0)
    r.wait_health_after(time.time_ns())
    assert not [m for _, m in r.after(mark) if abs(m["roll_deg"]) > MAX_ROLL_DEG], "foreign vision relayed"
    assert r.notes()["vision_rejected_time"] > foreign_before
    with r.lock:  # our own vision, level: the vision-only output is the tracker's estimate, flagged
        r.vision_fn = lambda t, q: _vision(t - VISION_LATE_NS, q, roll_deg=0.0)
    mark = len(r.fused)
    wait_until(lambda: len([1 for _, m in r.after(mark) if m["mode"] == "vision_only"]) >= 10, STARTUP_TIMEOUT_S,
               "vision-only output")
    vo = [m for _, m in r.after(mark) if m["mode"] == "vision_only"]
    assert all(m["imu_lost"] and "vision_only" in m["flags"] and abs(m["roll_deg"]) < MAX_ROLL_DEG for m in vo)
    assert all(m["roll_sigma_deg"] > 0 for m in vo)
    with r.lock:
        r.vision_fn = None
        r.imu_on = True
    wait_until(lambda: any(m["mode"] == "fused" for _, m in r.fused[-20:]), STARTUP_TIMEOUT_S, "fused again")


def test_shutdown_under_traffic_prints_no_callback_error(rig: tuple[Rig, Any, Path]) -> None:
    _, proc, log = rig
    proc.send_signal(signal.SIGINT)
    assert proc.wait(STARTUP_TIMEOUT_S) == 0
    text = log.read_text()
    assert "event=stopped" in text
    assert "callback error" not in text.lower() and "Traceback" not in text and "ZError" not in text, text
