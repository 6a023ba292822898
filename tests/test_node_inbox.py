"""The node's inbox is bounded per input: a burst on one input drops that input's oldest messages, never
another input's (real zenoh sessions through a router on loopback)."""

from __future__ import annotations

import time
from pathlib import Path

from test_services_helpers import router, wait_matched, wait_until

from services.runtime.messages import ImuSample, VisionAttitude, topics
from services.runtime.node import Node, NodeSettings
from services.runtime.zenoh_config import ZenohSettings

DELIVERY_TIMEOUT_S = 10.0
INBOX = 16
BURST = 200
VISION_N = 5


def _imu(seq: int) -> ImuSample:
    return ImuSample(
        t_ns=time.time_ns(), seq=seq, gx_rad_s=0.0, gy_rad_s=0.0, gz_rad_s=0.0, ax_m_s2=0.0, ay_m_s2=0.0, az_m_s2=-9.8
    )


def _vision(seq: int) -> VisionAttitude:
    return VisionAttitude(t_ns=time.time_ns(), seq=seq, roll_deg=0.0, pitch_deg=1.0, yaw_deg=2.0)


def test_imu_burst_does_not_evict_vision(tmp_path: Path) -> None:
    rig = "inboxtest"
    t = topics(rig)
    with router(tmp_path) as endpoint:
        conn = ZenohSettings(connect=(endpoint,))
        slow = NodeSettings(service="slow", rig=rig, zenoh=conn, inbox_size=INBOX, install_signal_handlers=False)
        fast = NodeSettings(service="fast", rig=rig, zenoh=conn, install_signal_handlers=False)
        with Node(slow) as sub, Node(fast) as pub:
            got_v: list[VisionAttitude] = []
            got_i: list[ImuSample] = []
            port_v = sub.subscribe(t.vision, VisionAttitude, lambda m, _a: got_v.append(m))
            port_i = sub.subscribe(t.imu, ImuSample, lambda m, _a: got_i.append(m))
            out_v, out_i = pub.publish(t.vision), pub.publish(t.imu)
            wait_matched(out_v, DELIVERY_TIMEOUT_S)
            wait_matched(out_i, DELIVERY_TIMEOUT_S)
            for seq in range(VISION_N):  # vision first: the oldest messages in the inbox ...
                out_v.put(_vision(seq))
            wait_until(lambda: port_v.stats.received >= VISION_N, DELIVERY_TIMEOUT_S, "vision received")
            for seq in range(BURST):  # ... then an IMU burst far beyond the inbox, nobody polling
                out_i.put(_imu(seq))
            wait_until(lambda: port_i.stats.received >= BURST, DELIVERY_TIMEOUT_S, "IMU burst received")
            sub.poll(0.0)
            assert [m.seq for m in got_v] == list(range(VISION_N))
            assert port_v.stats.queue_drops == 0
            assert port_i.stats.queue_drops == BURST - INBOX
            assert [m.seq for m in got_i] == list(range(BURST - INBOX, BURST))  # the newest IMU samples kept
