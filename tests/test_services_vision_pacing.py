"""The vision service's frame pacing (services.nodes.vision._run_timed) on a virtual clock: what it processes
when the tracker is slower than the camera."""

from __future__ import annotations

from typing import Any

import numpy as np
from test_services_helpers import FakeNode, FakePub

from services.nodes.vision import VisionServiceSettings, _run_timed
from vision.estimators.base import VisionMeasurement

CAMERA_RATE_HZ = 100.0
N_FRAMES = 1000
TRACK_S = 0.02
"""Tracking one frame pair: 20 ms (1280×1024 on one core: 50 pairs/s, slower than the 100 Hz camera)."""
TRACKABLE_GAP_S = 0.045
"""Largest gap the frame-to-frame tracker bridges (measured: 40 ms on paper-pitch at 1280×1024)."""
REACQUIRE_S = 0.35
"""A frame after a longer gap needs a re-acquisition (SIFT keyframes + PnP: 250–500 ms)."""
FIRST_S = 0.25
"""Initial detection."""
MAX_AGE_S = 0.2
"""Capture → publish, p99 after the start (the fused state runs this far behind to use it; offline fusion keeps
0.5 s of history)."""


class _Clock:
    t_s = -0.1

    def now_s(self) -> float:
        return self.t_s

    def wait_until(self, t_s: float) -> None:
        self.t_s = max(self.t_s, t_s)

    def t_ns(self, t_s: float) -> int:
        return round(t_s * 1e9)


class _Estimator:
    def __init__(self, clock: _Clock) -> None:
        self.clock = clock
        self.t_last: float | None = None
        self.processed: list[tuple[float, float]] = []  # (capture time, publish time)
        self.reacquisitions = 0

    def process(self, t_s: float, images: Any) -> VisionMeasurement:
        if self.t_last is None:
            cost = FIRST_S
        elif t_s - self.t_last <= TRACKABLE_GAP_S:
            cost = TRACK_S
        else:
            cost, self.reacquisitions = REACQUIRE_S, self.reacquisitions + 1
        self.clock.t_s += cost
        self.t_last = t_s
        self.processed.append((t_s, self.clock.t_s))
        return VisionMeasurement(t_s, np.array([1.0, 0, 0, 0]), np.zeros(3), np.full(3, 1e-4), True, 1.0, 100)


def test_vision_slower_than_the_camera_keeps_gaps_trackable() -> None:
    """It used to work off the backlog up to max_lag_ms (500 ms) and then stay there: every measurement reached
    fusion > 0.5 s late (`rig up --config RUN/rig.toml` on a default 1280×1024, 100 Hz run stayed imu_only while
    the fusion service kept 0.5 s of history; with the longer jumps of a loaded machine every frame also needed
    a re-acquisition)."""
    clock = _Clock()
    est = _Estimator(clock)
    frames = [(i / CAMERA_RATE_HZ, [None, None]) for i in range(N_FRAMES)]
    settings = VisionServiceSettings(source="run-dir", path="x")
    _run_timed(FakeNode("vision"), FakePub(), est, iter(frames), clock, settings)  # type: ignore[arg-type]
    t_cap, t_pub = np.array(est.processed).T
    age = t_pub - t_cap
    assert est.reacquisitions <= 2, est.reacquisitions
    assert np.percentile(age[50:], 99) < MAX_AGE_S, np.percentile(age, [50, 90, 100])  # was 0.52 s throughout
    assert len(t_cap) > 0.4 * N_FRAMES  # about one frame in two: as fast as the tracker goes


def test_vision_faster_than_the_camera_processes_every_frame() -> None:
    clock = _Clock()
    est = _Estimator(clock)
    frames = [(i / 25.0, [None, None]) for i in range(200)]  # 25 Hz: 40 ms per frame, tracking 20 ms
    settings = VisionServiceSettings(source="run-dir", path="x")
    _run_timed(FakeNode("vision"), FakePub(), est, iter(frames), clock, settings)  # type: ignore[arg-type]
    assert len(est.processed) == 200 and est.reacquisitions == 0
