"""ROS 2 over rmw_zenoh's wire format (no ROS here): our samples decoded with rosbags' CDR deserialiser, keys,
attachments (decoded with zenoh-ext's deserialiser) and liveliness tokens as rmw_zenoh's source defines them;
`rig export --rosbag2` read back by rosbags."""

from __future__ import annotations

import math
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from rosbags.rosbag2 import Reader
from scipy.spatial.transform import Rotation
from test_record_mcap import _fused, _samples
from test_services_helpers import RIG as RIG_CMD
from test_services_helpers import router, spawn, stop, wait_matched, wait_until
from zenoh.ext import Int64, z_deserialize

from fusion.conventions import quaternion_from_euler, rotate_vector
from services.io.mcap_record import write_mcap
from services.nodes.ros2 import (
    IMU_TYPE,
    QUATERNION_TYPE,
    attachment_bytes,
    gid_of,
    imu_message,
    liveliness_key,
    q_ros_from_q_eb,
    qos_keyexpr,
    topic_key,
    typestore,
)
from services.runtime.messages import encode
from services.runtime.zenoh_config import ZenohSettings

IMU_HASH = "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b"
"""sensor_msgs/msg/Imu's type hash (as `ros2 topic info -v` prints it on Jazzy)."""
KEYEXPR_PARTS = 13
"""rmw_zenoh's liveliness_utils.cpp: KeyexprIndex AdminSpace … TopicQoS (KEYEXPR_INDEX_MAX + 1)."""


def test_keys_qos_and_tokens_follow_rmw_zenoh() -> None:
    assert topic_key(0, "/demo/imu", IMU_TYPE) == f"0/demo/imu/sensor_msgs::msg::dds_::Imu_/{IMU_HASH}"
    assert typestore().hash_rihs01(IMU_TYPE) == IMU_HASH
    # rmw_zenoh's defaults (reliable, transient local, keep last 42) are left empty; volatile = 2, depth 10
    assert qos_keyexpr(1, 2, 1, 10) == ":2:,10:,:,:,,"
    assert qos_keyexpr(1, 1, 1, 42) == "::,:,:,:,,"
    tok = liveliness_key(3, "a1b2", 0, 1, node="attitude_rig", topic="/demo/imu", ros_type=IMU_TYPE,
                         qos=":2:,10:,:,:,,")
    assert tok == ("@ros2_lv/3/a1b2/0/1/MP/%/%/attitude_rig/%demo%imu/sensor_msgs::msg::dds_::Imu_/"
                   f"{IMU_HASH}/:2:,10:,:,:,,")
    assert len(tok.split("/")) == KEYEXPR_PARTS
    node_tok = liveliness_key(3, "a1b2", 0, 0, node="attitude_rig")
    assert node_tok == "@ros2_lv/3/a1b2/0/0/NN/%/%/attitude_rig"
    zenoh.KeyExpr(tok)  # a valid zenoh key
    att = attachment_bytes(7, 1_700_000_000_123_456_789, gid_of(tok))
    seq, ts, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(att))
    assert (int(seq), int(ts), bytes(gid)) == (7, 1_700_000_000_123_456_789, gid_of(tok))
    assert len(att) == 33


def test_frames_enu_flu_and_cdr_round_trip() -> None:
    q_eb = quaternion_from_euler([0.2, -0.3, 2.5])
    q_ros = q_ros_from_q_eb(q_eb)
    rot = Rotation.from_quat([q_ros[1], q_ros[2], q_ros[3], q_ros[0]])
    for flu in np.eye(3):
        ned = rotate_vector(q_eb, flu * [1.0, -1.0, -1.0])
        assert np.allclose(rot.apply(flu), [ned[1], ned[0], -ned[2]])
    msg = imu_message(1_700_000_000_000_000_001, q_eb, (0.1, 0.2, 0.3), (0.01, 0.02, 0.03), "body_flu")
    raw = bytes(typestore().serialize_cdr(msg, IMU_TYPE))
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little endian encapsulation
    back = typestore().deserialize_cdr(raw, IMU_TYPE)
    assert back.header.stamp.sec == 1_700_000_000 and back.header.stamp.nanosec == 1
    assert (back.angular_velocity.x, back.angular_velocity.y, back.angular_velocity.z) == (0.01, -0.02, -0.03)
    assert back.orientation_covariance[8] == pytest.approx(math.radians(0.3) ** 2)
    assert back.linear_acceleration_covariance[0] == -1.0


@pytest.mark.slow
def test_ros2_service_publishes_rmw_zenoh_samples_and_tokens(tmp_path: Path) -> None:
    rig = "ros2test"
    with router(tmp_path) as endpoint:
        svc = spawn(["service", "ros2", "--rig", rig, "--connect", endpoint, "--domain", "5"], tmp_path / "ros2.log")
        try:
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as session:
                got: list[zenoh.Sample] = []
                ready = threading.Event()

                def on(sample: zenoh.Sample) -> None:
                    got.append(sample)
                    if len(got) >= 6:
                        ready.set()

                session.declare_subscriber("5/**", on)
                tokens: list[str] = []

                def live_tokens() -> list[str]:
                    tokens[:] = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/5/**") if r.ok]
                    return tokens if len(tokens) >= 3 else []

                wait_until(live_tokens, 20.0, "the ros2 service's liveliness tokens")
                pub = session.declare_publisher(f"rig/{rig}/attitude/fused")
                wait_matched(pub, 10.0, "the ros2 service's subscriber")
                t0 = time.time_ns()
                for i in range(3):
                    pub.put(encode(_fused(i, t0 + i * 1_000_000)))
                assert ready.wait(10.0), f"{len(got)} ROS samples"
        finally:
            assert stop(svc) == 0, (tmp_path / "ros2.log").read_text()
    node_tok = [t for t in tokens if "/NN/" in t]
    pub_toks = {t.split("/")[9]: t for t in tokens if "/MP/" in t}
    assert len(node_tok) == 1 and node_tok[0].endswith("/NN/%/%/attitude_rig")
    assert set(pub_toks) == {f"%{rig}%imu", f"%{rig}%attitude"}
    assert all(len(t.split("/")) == KEYEXPR_PARTS for t in pub_toks.values())
    zid = node_tok[0].split("/")[2]
    by_key: dict[str, list[zenoh.Sample]] = {}
    for s in got:
        by_key.setdefault(str(s.key_expr), []).append(s)
    imu_key = f"5/{rig}/imu/sensor_msgs::msg::dds_::Imu_/{IMU_HASH}"
    q_key = f"5/{rig}/attitude/geometry_msgs::msg::dds_::QuaternionStamped_/{typestore().hash_rihs01(QUATERNION_TYPE)}"
    assert set(by_key) == {imu_key, q_key}
    for key, ros_type, tok_name in ((imu_key, IMU_TYPE, f"%{rig}%imu"), (q_key, QUATERNION_TYPE, f"%{rig}%attitude")):
        tok = pub_toks[tok_name]
        assert tok.split("/")[2] == zid
        for i, s in enumerate(by_key[key]):
            assert s.attachment is not None
            seq, ts, gid = z_deserialize(tuple[Int64, Int64, bytes], s.attachment)
            assert int(seq) == i + 1  # rmw_zenoh numbers from 1
            assert abs(int(ts) - time.time_ns()) < 60e9
            assert bytes(gid) == gid_of(tok)
            msg = typestore().deserialize_cdr(s.payload.to_bytes(), ros_type)
            f = _fused(i, t0 + i * 1_000_000)
            q = q_ros_from_q_eb((f.qw, f.qx, f.qy, f.qz))
            quat = msg.orientation if ros_type == IMU_TYPE else msg.quaternion
            assert (quat.w, quat.x, quat.y, quat.z) == pytest.approx(tuple(q))
            assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == f.t_ns


def test_export_rosbag2_reads_back(tmp_path: Path) -> None:
    samples = _samples(1_800_000_000_000_000_000, 20)
    rec = tmp_path / "rec.mcap"
    write_mcap(rec, "mcaptest", samples, mesh=None)
    out = tmp_path / "bag"
    res = subprocess.run([*RIG_CMD, "export", str(rec), "--rosbag2", str(out)], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 0, res.stderr
    with Reader(out) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert set(topics) == {f"/mcaptest/{s}/{k}" for s in ("fused", "truth") for k in ("imu", "attitude")}
        assert topics["/mcaptest/fused/imu"].msgtype == IMU_TYPE
        msgs = [(c.topic, t, typestore().deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()]
    fused = [(t, m) for topic, t, m in msgs if topic == "/mcaptest/fused/attitude"]
    assert [t for t, _ in fused] == [s.arrival_ns for s in samples if s.key.endswith("fused")]
    f0 = _fused(0, 1_800_000_000_000_000_000)
    q = q_ros_from_q_eb((f0.qw, f0.qx, f0.qy, f0.qz))
    assert (fused[0][1].quaternion.w, fused[0][1].quaternion.z) == pytest.approx((q[0], q[3]))
