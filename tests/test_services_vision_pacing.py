"""The vision service's frame pacing (services.nodes.vision._run_timed) on a virtual clock: what it processes
when the tracker is slower than the camera."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_services_helpers import FakeNode, FakePub

from services.nodes.vision import RunDirFrames, VisionServiceSettings, _run_timed
from vision.estimators.base import VisionMeasurement

CAMERA_RATE_HZ = 100.0
N_FRAMES = 1000
TRACK_S = 0.02
"""Tracking one frame pair: 20 ms (1280×1024 on one core: 50 pairs/s, slower than the 100 Hz camera)."""
TRACK_S_LIVE = 0.028
"""...and in the live demo at the full sensor beside the IMU, fusion and router on two cores: 25–30 ms."""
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
    def __init__(self, clock: _Clock, track_s: float = TRACK_S) -> None:
        self.clock = clock
        self.track_s = track_s
        self.t_last: float | None = None
        self.processed: list[tuple[float, float]] = []  # (capture time, publish time)
        self.reacquisitions = 0

    def process(self, t_s: float, images: Any) -> VisionMeasurement:
        if self.t_last is None:
            cost = FIRST_S
        elif t_s - self.t_last <= TRACKABLE_GAP_S:
            cost = self.track_s
        else:
            cost, self.reacquisitions = REACQUIRE_S, self.reacquisitions + 1
        self.clock.t_s += cost
        self.t_last = t_s
        self.processed.append((t_s, self.clock.t_s))
        return VisionMeasurement(t_s, np.array([1.0, 0, 0, 0]), np.zeros(3), np.full(3, 1e-4), True, 1.0, 100)


@pytest.mark.parametrize("track_s", [TRACK_S, TRACK_S_LIVE])
def test_vision_slower_than_the_camera_keeps_gaps_trackable(track_s: float) -> None:
    """It used to work off the backlog up to max_lag_ms (500 ms) and then stay there: every measurement reached
    fusion > 0.5 s late (`rig up --config RUN/rig.toml` on a default 1280×1024, 100 Hz run stayed imu_only while
    the fusion service kept 0.5 s of history; with the longer jumps of a loaded machine every frame also needed
    a re-acquisition). At the live demo's 28 ms a pair the acquisition's backlog (its first frames were never
    skipped) reached max_lag and every later frame was a re-acquisition: 105 of 2000 frames processed, age 0.46 s
    (p50)."""
    clock = _Clock()
    est = _Estimator(clock, track_s)
    frames = [(i / CAMERA_RATE_HZ, [None, None]) for i in range(N_FRAMES)]
    settings = VisionServiceSettings(source="run-dir", path="x")
    _run_timed(FakeNode("vision"), FakePub(), est, iter(frames), clock, settings)  # type: ignore[arg-type]
    t_cap, t_pub = np.array(est.processed).T
    age = t_pub - t_cap
    assert est.reacquisitions <= 2, est.reacquisitions
    assert np.percentile(age[50:], 99) < MAX_AGE_S, np.percentile(age, [50, 90, 100])  # was 0.52 s throughout
    assert len(t_cap) > 0.8 * N_FRAMES / (CAMERA_RATE_HZ * track_s)  # as fast as the tracker goes (1 in 2 at 20 ms)


def test_vision_faster_than_the_camera_processes_every_frame() -> None:
    clock = _Clock()
    est = _Estimator(clock)
    frames = [(i / 25.0, [None, None]) for i in range(200)]  # 25 Hz: 40 ms per frame, tracking 20 ms
    settings = VisionServiceSettings(source="run-dir", path="x")
    _run_timed(FakeNode("vision"), FakePub(), est, iter(frames), clock, settings)  # type: ignore[arg-type]
    assert len(est.processed) == 200 and est.reacquisitions == 0


def _run_dir(tmp_path: Path, n: int) -> list[np.ndarray]:
    """A run directory of ``n`` frame pairs at 100 Hz: small PNGs whose pixels say their frame and camera."""
    from services.io.png import write_png_gray

    images, lines = [], ["index,t_s,top,side"]
    for i in range(n):
        for cam in ("top", "side"):
            (tmp_path / cam).mkdir(exist_ok=True)
            img = np.random.default_rng(2 * i + (cam == "side")).integers(0, 256, (24, 32), dtype=np.uint8)
            write_png_gray(tmp_path / cam / f"{i:06d}.png", img)
            images.append(img)
        lines.append(f"{i},{i / CAMERA_RATE_HZ:.6f},top/{i:06d}.png,side/{i:06d}.png")
    (tmp_path / "frames.csv").write_text("\n".join(lines) + "\n")
    return images


@pytest.mark.parametrize("stride", [1, 4])
def test_run_dir_frames_decodes_only_what_a_stride_takes(tmp_path: Path, stride: int) -> None:
    """The decoding thread decodes ahead every frame for a consumer that takes each, and for one that strides
    (told by ``expect``) only the frames it takes: a 1280×1024 PNG costs 4–5 ms to decode, and at 100 Hz the
    strided-over frames cost as much CPU as the tracking."""
    n = 60
    images = _run_dir(tmp_path, n)
    frames = RunDirFrames(tmp_path, ["top", "side"])
    if stride > 1:
        frames.expect(0.0)  # as the service does from its first frame on when it is slower than the camera
    taken = []
    for i, (t_s, loader) in enumerate(frames):
        if i % stride:
            continue
        assert callable(loader)
        top, side = loader()
        assert np.array_equal(np.asarray(top), images[2 * i]) and np.array_equal(np.asarray(side), images[2 * i + 1])
        taken.append(i)
        frames.expect(None if stride == 1 else t_s + (stride + 0.5) / CAMERA_RATE_HZ)
        time.sleep(0.003)  # tracking: the thread decodes meanwhile
    assert len(taken) == -(-n // stride)
    assert frames.unreadable == 0
    # striding: the frames taken and the last one expected (past the end here), was all 60
    assert frames.decoded == (n if stride == 1 else len(taken) + 1), (frames.decoded, len(taken))


@pytest.mark.parametrize(("track_s", "status"), [(TRACK_S, "ok"), (0.06, "degraded")])
def test_health_says_when_vision_falls_behind_the_cameras(track_s: float, status: str) -> None:
    """Tracking at 60 ms a pair cannot keep up with a 100 Hz camera even in strides of 40 ms: the measurements
    fall ~max_lag behind and health says so (it said ``ok`` whatever the age); at 20 ms it keeps up."""
    clock = _Clock()
    est = _Estimator(clock, track_s)
    node = FakeNode("vision")
    frames = [(i / CAMERA_RATE_HZ, [None, None]) for i in range(N_FRAMES)]
    _run_timed(node, FakePub(), est, iter(frames), clock, VisionServiceSettings(source="run-dir", path="x"))  # type: ignore[arg-type]
    assert node.status == status, node.message
    assert node.polls >= len(est.processed) - 1  # health published when due, also behind (it was silent then)
    if status == "degraded":
        assert "cannot keep up with the cameras" in node.message and "10-ms frame interval" in node.message
    else:
        assert node.message == ""


def test_health_is_ok_again_once_vision_catches_up() -> None:
    """Slow (60 ms a pair) for the first 4 s, then fast (5 ms): degraded, then ok once the median age of the
    latest measurements is under 100 ms."""
    clock = _Clock()

    class _Speeding(_Estimator):
        def process(self, t_s: float, images: Any) -> VisionMeasurement:
            self.track_s = 0.06 if t_s < 4.0 else 0.005
            return super().process(t_s, images)

    est = _Speeding(clock)
    node = FakeNode("vision")
    statuses: list[str] = []

    class _Pub(FakePub):
        def put(self, msg: Any) -> None:
            super().put(msg)
            statuses.append(node.status)

    pub = _Pub()
    frames = [(i / CAMERA_RATE_HZ, [None, None]) for i in range(N_FRAMES)]
    _run_timed(node, pub, est, iter(frames), clock, VisionServiceSettings(source="run-dir", path="x"))  # type: ignore[arg-type]
    assert "degraded" in statuses
    assert node.status == "ok" and node.message == ""
