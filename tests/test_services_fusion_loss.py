"""The fusion service's IMU-loss state machine without zenoh: a short loss continues the filter across the gap,
a long one (or an IMU clock that went backwards) resets it; vision-only output while lost."""

from __future__ import annotations

import math

from test_services_helpers import FakeNode, FakePub

from services.nodes.fusion import FusionService, FusionServiceSettings, filter_settings_for
from services.runtime.messages import ImuSample, VisionAttitude

IMU_TIMEOUT_MS = 20.0
T0_NS = 1_800_000_000_000_000_000
G = 9.80665


def _imu(k: int, t_ns: int) -> ImuSample:
    return ImuSample(t_ns=t_ns, seq=k, gx_rad_s=0.0, gy_rad_s=0.0, gz_rad_s=0.0, ax_m_s2=0.0, ay_m_s2=0.0, az_m_s2=-G)


def _vision(k: int, t_ns: int) -> VisionAttitude:
    return VisionAttitude(t_ns=t_ns, seq=k, roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, roll_sigma_deg=0.1,
                          pitch_sigma_deg=0.1, yaw_sigma_deg=0.1, qw=1.0, qx=0.0, qy=0.0, qz=0.0)  # fmt: skip


def _feed(svc: FusionService, k0: int, t0_ns: int, n: int) -> int:
    """n IMU samples at 1 kHz from t0_ns, vision at 25 Hz; returns the next sample time."""
    for i in range(n):
        t = t0_ns + i * 1_000_000
        svc.on_imu(_imu(k0 + i, t), t)
        if i % 40 == 0:
            svc.on_vision(_vision((k0 + i) // 40, t), t)
    return t0_ns + n * 1_000_000


class _Clock:
    """The service's monotonic clock, ns, advanced by the test."""

    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns


def _lose(svc: FusionService, clock: _Clock) -> None:
    clock.now_ns += int(0.5 * IMU_TIMEOUT_MS * 1e6)
    svc.check_imu()
    assert not svc.imu_lost, "lost before the timeout"
    clock.now_ns += int(IMU_TIMEOUT_MS * 1e6)
    svc.check_imu()
    assert svc.imu_lost and svc.mode == "vision_only"


def test_short_imu_loss_continues_long_loss_resets() -> None:
    settings = FusionServiceSettings(imu_timeout_ms=IMU_TIMEOUT_MS, imu_resume_max_gap_s=1.0)
    pub = FakePub()
    clock = _Clock()
    svc = FusionService(FakeNode(), pub, settings, filter_settings_for(settings, None), clock=clock)  # type: ignore[arg-type]
    t = _feed(svc, 0, T0_NS, 500)
    assert pub.msgs and pub.msgs[-1].mode == "fused"

    # short loss (0.2 s of sensor time): vision-only output while lost, then the filter simply continues
    _lose(svc, clock)
    n_before = len(pub.msgs)
    svc.on_vision(_vision(100, t + 100_000_000), t + 100_000_000)
    assert pub.msgs[-1].mode == "vision_only" and pub.msgs[-1].imu_lost
    t = _feed(svc, 500, t + 200_000_000, 200)
    assert svc.counters["imu_resumed"] == 1 and svc.counters["resets"] == 0
    fused_after = [m for m in pub.msgs[n_before:] if m.mode != "vision_only"]
    assert fused_after and not fused_after[0].imu_lost, "no IMU-rate output right after a short loss"
    assert all(math.isfinite(m.pitch_deg) and abs(m.pitch_deg) < 1.0 for m in fused_after)

    # long loss (5 s): reset and re-initialise
    _lose(svc, clock)
    _feed(svc, 700, t + 5_000_000_000, 800)
    assert svc.counters["resets"] == 1 and svc.counters["imu_resumed"] == 1
    assert pub.msgs[-1].mode in ("fused", "imu_only") and not pub.msgs[-1].imu_lost


VISION_LATENCY_NS = 30_000_000
"""Vision delivered 30 ms after capture (as bench/fusion.py): most measurements arrive before the filter's
state reaches their time, so they are pending when added and applied later."""


def test_late_vision_is_counted_when_applied_and_its_age_is_reported() -> None:
    settings = FusionServiceSettings(imu_timeout_ms=60_000.0)
    pub = FakePub()
    node = FakeNode()
    svc = FusionService(node, pub, settings, filter_settings_for(settings, None))  # type: ignore[arg-type]
    n_vision = 0
    for i in range(3000):  # 3 s of 1 kHz IMU, 25 Hz vision captured 30 ms before it is delivered
        t = T0_NS + i * 1_000_000
        svc.on_imu(_imu(i, t), t)
        if i % 40 == 0 and i * 1_000_000 >= VISION_LATENCY_NS:
            svc.on_vision(_vision(n_vision, t - VISION_LATENCY_NS), t)
            n_vision += 1
    svc.update_notes()
    notes = node.notes
    assert notes["vision_used"] == n_vision
    applied = notes["vision_accepted"] + notes["initialisations"]
    assert applied + notes["vision_pending"] == n_vision and notes["vision_pending"] <= 2
    assert notes["vision_rejected"] == 0
    ages = [m.vision_age_ms for m in pub.msgs[-200:]]
    assert all(a is not None for a in ages)
    # capture → output: at least the delivery latency, at most latency + one vision period + the output lag
    assert min(ages) >= VISION_LATENCY_NS / 1e6 - 1.0 and max(ages) <= 150.0  # type: ignore[type-var]


def test_the_delay_horizon_follows_vision_latency_so_late_vision_is_applied_in_order() -> None:
    # Vision 0.8 s late (a loaded machine): beyond FilterSettings' 0.5 s default history, within the service's.
    # The state then runs that far behind the newest IMU sample: once the horizon has grown (0.8 s), the
    # measurements are applied in time order without rewinds; the output stays at the newest IMU sample.
    late_ns = 800_000_000
    settings = FusionServiceSettings(imu_timeout_ms=60_000.0)
    pub = FakePub()
    node = FakeNode()
    svc = FusionService(node, pub, settings, filter_settings_for(settings, None))  # type: ignore[arg-type]
    n_vision = 0
    n_imu = 6000
    for i in range(n_imu):
        t = T0_NS + i * 1_000_000
        svc.on_imu(_imu(i, t), t)
        if i % 40 == 0 and i * 1_000_000 > late_ns:  # captured after the first IMU sample
            svc.on_vision(_vision(n_vision, t - late_ns), t)
            n_vision += 1
        if i == n_imu // 2:
            rewinds_half = svc.filter.counters["rewinds"]
    svc.update_notes()
    notes = node.notes
    assert notes["vision_too_old"] == 0 and notes["vision_rejected"] == 0
    assert notes["vision_accepted"] >= n_vision - 2  # the first one initialises (after the accelerometer's tilt)
    assert abs(notes["delay_horizon_ms"] - (late_ns / 1e6 + 20.0)) < 2.0
    assert svc.filter.counters["rewinds"] == rewinds_half  # none in the second half
    assert pub.msgs[-1].t_ns == T0_NS + (n_imu - 1) * 1_000_000 and pub.msgs[-1].mode == "fused"
