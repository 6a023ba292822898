"""``rig service ros2``: the fused attitude for ROS 2 in rmw_zenoh's wire format, without ROS installed; and
``rig export --rosbag2``.

What a ROS 2 node on ``rmw_zenoh_cpp`` sees (its source, ros2/rmw_zenoh, ``rmw_zenoh_cpp/src/detail/``, is the
reference; docs/ros2.md cites the files):

* **Data key** ``<domain>/<topic without leading/trailing '/'>/<dds type>/<type hash>`` —
  ``liveliness_utils.cpp`` (``TopicInfo``: ``topic_keyexpr_``), e.g.
  ``0/demo/imu/sensor_msgs::msg::dds_::Imu_/RIHS01_7d9a…`` (dds type name from
  ``type_support_common.cpp`` ``_create_type_name``: ``<pkg>::msg::dds_::<Name>_``; type hash RIHS01 as
  ``rosidl_stringify_type_hash``, computed by rosbags' ``Typestore.hash_rihs01``).
* **Payload** CDR, little endian, with the 4-byte encapsulation header (``type_support.cpp``
  ``serialize_ros_message`` → ``serialize_encapsulation``), made here by rosbags' ``serialize_cdr``.
* **Attachment** (``attachment_helpers.cpp`` ``AttachmentData::serialize_to_zbytes``, zenoh-ext serializer):
  ``int64`` sequence number (from 1, +1 per message), ``int64`` source timestamp (ns, publication time), and
  the 16-byte publisher GID as a sequence (LEB128 length 16, then the bytes) — 33 bytes.
* **Liveliness tokens** (``liveliness_utils.cpp`` ``Entity::Entity``), which make ``ros2 node list`` /
  ``ros2 topic list`` show us: a node ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<node>`` and per
  publisher ``@ros2_lv/<domain>/<zid>/<nid>/<id>/MP/<enclave>/<ns>/<node>/<topic>/<dds type>/<hash>/<qos>``,
  '/' in names replaced by '%' (empty namespace and the default enclave '/' become '%'); QoS fields written
  only where they differ from rmw_zenoh's defaults (``qos.cpp``: reliable, transient local, keep last 42).
  The GID is XXH3-128 of the publisher's token key (low 64 bits, then high, little endian).

Frames: ROS uses ENU / FLU (REP 103): ``q_ros = q_enu_ned ⊗ q_eb ⊗ q_frd_flu``; angular velocity
``(p, −q, −r)``. ``orientation_covariance`` is diag(σ_roll², σ_pitch², σ_yaw²) (rad², the fused 1σ per Euler
angle — exact for small angles only); linear acceleration is not estimated (covariance[0] = −1, REP 145).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, cast

import numpy as np
import xxhash

from fusion.conventions import quaternion_multiply
from fusion.errors import RigInputError
from services.runtime.messages import FusedAttitude, PayloadError, Truth, VisionAttitude, cov_from_wire, decode, topics
from services.runtime.node import Node, NodeSettings

__all__ = [
    "IMU_TYPE",
    "QUATERNION_TYPE",
    "Ros2Publisher",
    "Ros2Settings",
    "attachment_bytes",
    "dds_type_name",
    "export_rosbag2",
    "imu_message",
    "liveliness_key",
    "q_ros_from_q_eb",
    "quaternion_message",
    "run_ros2_service",
    "topic_key",
    "typestore",
]

IMU_TYPE: Final = "sensor_msgs/msg/Imu"
QUATERNION_TYPE: Final = "geometry_msgs/msg/QuaternionStamped"
ADMIN_SPACE: Final = "@ros2_lv"
GID_SIZE: Final = 16
_Q_ENU_NED: Final = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
"""ENU ← NED: swap north/east, flip down (a half turn about the NE bisector)."""
_Q_FRD_FLU: Final = np.array([0.0, 1.0, 0.0, 0.0])
"""FRD ← FLU: a half turn about x."""

# rmw QoS enums (rmw/types.h) and rmw_zenoh's defaults (qos.cpp)
RELIABILITY_RELIABLE: Final = 1
DURABILITY_VOLATILE: Final = 2
HISTORY_KEEP_LAST: Final = 1
_DEFAULT_QOS: Final = {"reliability": 1, "durability": 1, "history": 1, "depth": 42}


@dataclass(frozen=True)
class Ros2Settings:
    """``rig service ros2``: ROS domain, topic prefix (default ``/<rig>``), node name/namespace, QoS depth."""

    domain_id: int = 0
    prefix: str | None = None
    node_name: str = "attitude_rig"
    namespace: str = "/"
    frame_id: str = "body_flu"
    depth: int = 10

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise RigInputError(f"ROS domain id {self.domain_id}: must be 0..232")
        if not self.node_name or not all(c.isalnum() or c == "_" for c in self.node_name):
            raise RigInputError(f"ROS node name {self.node_name!r}: letters, digits and '_' only")
        if self.depth < 1:
            raise RigInputError(f"QoS depth {self.depth}: must be ≥ 1")


_TYPESTORE: Any = None


def typestore() -> Any:
    """rosbags' ROS 2 Jazzy type store (message classes, CDR codec, RIHS01 hashes)."""
    global _TYPESTORE  # noqa: PLW0603  (built once; it parses every message definition)
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/Imu`` → ``sensor_msgs::msg::dds_::Imu_`` (rmw_zenoh's type name in keys and tokens)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """rmw_zenoh's ``mangle_name``: '/' → '%'."""
    return name.replace("/", "%")


def topic_key(domain_id: int, topic: str, ros_type: str) -> str:
    """The zenoh key of a ROS topic's data: ``<domain>/<topic>/<dds type>/<RIHS01 hash>``."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{typestore().hash_rihs01(ros_type)}"


def qos_keyexpr(reliability: int, durability: int, history: int, depth: int) -> str:
    """rmw_zenoh's ``qos_to_keyexpr``: values equal to its defaults left empty; deadline, lifespan, liveliness
    at their defaults."""

    def f(name: str, v: int) -> str:
        return "" if _DEFAULT_QOS[name] == v else str(v)

    return (f"{f('reliability', reliability)}:{f('durability', durability)}:{f('history', history)},"
            f"{f('depth', depth)}:,:,:,,")


def liveliness_key(
    domain_id: int, zid: str, nid: int, eid: int, *, node: str, namespace: str = "/", enclave: str = "/",
    topic: str | None = None, ros_type: str | None = None, qos: str = "",
) -> str:
    """A liveliness token key: the node's (``topic`` None) or one publisher's."""
    parts = [ADMIN_SPACE, str(domain_id), zid, str(nid), str(eid), "NN" if topic is None else "MP",
             mangle(enclave), mangle(namespace), mangle(node)]
    if topic is not None and ros_type is not None:
        parts += [mangle(topic), mangle(dds_type_name(ros_type)), typestore().hash_rihs01(ros_type), qos]
    return "/".join(parts)


def gid_of(token_key: str) -> bytes:
    """rmw_zenoh's entity GID: XXH3-128 of the token key, low then high 64 bits, little endian."""
    h = xxhash.xxh3_128_intdigest(token_key.encode())
    return struct.pack("<QQ", h & (2**64 - 1), h >> 64)


def attachment_bytes(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh expects on every sample: int64 seq, int64 timestamp, 16-byte GID (as a sequence)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"GID of {len(gid)} bytes, expected {GID_SIZE}")
    return struct.pack("<qq", sequence_number, source_timestamp_ns) + bytes([GID_SIZE]) + gid


def q_ros_from_q_eb(q_eb: Any) -> np.ndarray:
    """Body FRD → earth NED quaternion (w, x, y, z) → FLU → ENU (REP 103), (w, x, y, z)."""
    q = quaternion_multiply(quaternion_multiply(_Q_ENU_NED, np.asarray(q_eb, dtype=np.float64)), _Q_FRD_FLU)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _header(t_ns: int, frame_id: str) -> Any:
    ts = typestore()
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id=frame_id)


def _quat(q_ros: np.ndarray) -> Any:
    Quaternion = typestore().types["geometry_msgs/msg/Quaternion"]
    return Quaternion(x=float(q_ros[1]), y=float(q_ros[2]), z=float(q_ros[3]), w=float(q_ros[0]))


def imu_message(
    t_ns: int, q_eb: Any, sigma_deg: tuple[float, float, float] | None, pqr_rad_s: tuple[float, float, float] | None,
    frame_id: str, cov_rotvec_frd_rad2: Any = None,
) -> Any:
    """A ``sensor_msgs/msg/Imu`` (ENU/FLU) of one attitude; None parts are 'not provided' (covariance[0] = −1).

    The orientation covariance is the rotation-vector covariance ``cov_rotvec_frd_rad2`` (3, 3; body FRD, rad²)
    turned to body FLU (``D Σ D``, ``D = diag(1, −1, −1)``) when given, else the diagonal of ``sigma_deg``.
    """
    ts = typestore()
    Imu = ts.types[IMU_TYPE]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    not_given = np.array([-1.0] + [0.0] * 8)
    if cov_rotvec_frd_rad2 is not None:
        d = np.array([1.0, -1.0, -1.0])
        cov_q = (np.asarray(cov_rotvec_frd_rad2, dtype=float) * np.outer(d, d)).reshape(9)
    elif sigma_deg is not None:
        cov_q = np.diag([math.radians(s) ** 2 for s in sigma_deg]).reshape(9)
    else:
        cov_q = not_given
    if pqr_rad_s is None:
        w, cov_w = Vector3(x=0.0, y=0.0, z=0.0), not_given
    else:
        w, cov_w = Vector3(x=pqr_rad_s[0], y=-pqr_rad_s[1], z=-pqr_rad_s[2]), np.zeros(9)
    return Imu(
        header=_header(t_ns, frame_id),
        orientation=_quat(q_ros_from_q_eb(q_eb)),
        orientation_covariance=cov_q,
        angular_velocity=w,
        angular_velocity_covariance=cov_w,
        linear_acceleration=Vector3(x=0.0, y=0.0, z=0.0),
        linear_acceleration_covariance=not_given.copy(),
    )


def quaternion_message(t_ns: int, q_eb: Any, frame_id: str) -> Any:
    """A ``geometry_msgs/msg/QuaternionStamped``: the attitude (ENU ← FLU) at sensor time ``t_ns``."""
    QuaternionStamped = typestore().types[QUATERNION_TYPE]
    return QuaternionStamped(header=_header(t_ns, frame_id), quaternion=_quat(q_ros_from_q_eb(q_eb)))


def _fused_imu(f: FusedAttitude, frame_id: str) -> Any:
    sig = (f.roll_sigma_deg, f.pitch_sigma_deg, f.yaw_sigma_deg)
    sigma = None if None in sig else cast("tuple[float, float, float]", sig)
    cov = None if f.cov_rotvec_rad2 is None else cov_from_wire(f.cov_rotvec_rad2)
    return imu_message(f.t_ns, (f.qw, f.qx, f.qy, f.qz), sigma, (f.p_rad_s, f.q_rad_s, f.r_rad_s), frame_id, cov)


class Ros2Publisher:
    """One ROS 2 publisher on a zenoh session: data key, liveliness token, GID, sequence numbers."""

    def __init__(self, session: Any, settings: Ros2Settings, zid: str, eid: int, topic: str, ros_type: str) -> None:
        self.topic = topic
        self.ros_type = ros_type
        self.key = topic_key(settings.domain_id, topic, ros_type)
        qos = qos_keyexpr(RELIABILITY_RELIABLE, DURABILITY_VOLATILE, HISTORY_KEEP_LAST, settings.depth)
        self.token_key = liveliness_key(settings.domain_id, zid, 0, eid, node=settings.node_name,
                                        namespace=settings.namespace, topic=topic, ros_type=ros_type, qos=qos)
        self.gid = gid_of(self.token_key)
        import zenoh

        self._pub = session.declare_publisher(self.key, encoding=zenoh.Encoding.ZENOH_BYTES,
                                              reliability=zenoh.Reliability.RELIABLE)
        self._token = session.liveliness().declare_token(self.token_key)
        self.sequence_number = 1
        self.published = 0

    def put(self, msg: Any) -> None:
        payload = bytes(typestore().serialize_cdr(msg, self.ros_type))
        self._pub.put(payload, attachment=attachment_bytes(self.sequence_number, time.time_ns(), self.gid))
        self.sequence_number += 1
        self.published += 1


def run_ros2_service(node_settings: NodeSettings, settings: Ros2Settings) -> None:
    """Subscribe ``rig/<rig>/attitude/fused`` and publish it as ROS 2 ``Imu`` on ``<prefix>/imu`` and
    ``QuaternionStamped`` on ``<prefix>/attitude`` until stopped."""
    prefix = settings.prefix or f"/{node_settings.rig}"
    if not prefix.startswith("/") or "//" in prefix or prefix.endswith("/"):
        raise RigInputError(f"ROS topic prefix {prefix!r}: must look like /name or /a/b")
    t = topics(node_settings.rig)
    with Node(node_settings) as node:
        session = node.session
        if session is None:
            raise RigInputError("ros2: no zenoh session")
        zid = str(session.info.zid())
        node_token = session.liveliness().declare_token(
            liveliness_key(settings.domain_id, zid, 0, 0, node=settings.node_name, namespace=settings.namespace)
        )
        imu_pub = Ros2Publisher(session, settings, zid, 1, f"{prefix}/imu", IMU_TYPE)
        q_pub = Ros2Publisher(session, settings, zid, 2, f"{prefix}/attitude", QUATERNION_TYPE)
        node.log.info("ros2 publishing", imu=imu_pub.key, attitude=q_pub.key, domain=settings.domain_id)

        def on_fused(f: FusedAttitude, _arrival_ns: int) -> None:
            imu_pub.put(_fused_imu(f, settings.frame_id))
            q_pub.put(quaternion_message(f.t_ns, (f.qw, f.qx, f.qy, f.qz), settings.frame_id))

        node.subscribe(t.fused, FusedAttitude, on_fused)
        try:
            node.spin()
        finally:
            node_token.undeclare()  # type: ignore[no-untyped-call]


# ------------------------------------------------------------------------------------------ rosbag2 export
def export_rosbag2(recording: Path, out: Path, *, ros_prefix: str | None = None) -> Mapping[str, int]:
    """Write a rosbag2 (MCAP storage, CDR) of a recording: per source (fused, vision, truth) ``Imu`` on
    ``<prefix>/<source>/imu`` and ``QuaternionStamped`` on ``<prefix>/<source>/attitude``, stamped at the
    sensor ``t_ns``, bag time = arrival. Returns messages per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from services.io.mcap_record import read_samples

    if out.exists():
        raise RigInputError(f"{out}: exists (rosbag2 writes a new directory)")
    samples = list(read_samples(recording))
    if not samples:
        raise RigInputError(f"{recording}: no samples")
    rig = samples[0].key.split("/")[1] if samples[0].key.startswith("rig/") else "rig"
    prefix = ros_prefix or f"/{rig}"
    ts = typestore()
    counts: dict[str, int] = {}
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns: dict[str, Any] = {}

        def write(topic: str, ros_type: str, msg: Any, log_ns: int) -> None:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, ros_type, typestore=ts)
            writer.write(conns[topic], log_ns, bytes(ts.serialize_cdr(msg, ros_type)))
            counts[topic] = counts.get(topic, 0) + 1

        for s in samples:
            try:
                if s.key.endswith("/attitude/fused"):
                    f = decode(s.payload, FusedAttitude)
                    src, q, msg = "fused", (f.qw, f.qx, f.qy, f.qz), _fused_imu(f, "body_flu")
                    t_ns = f.t_ns
                elif s.key.endswith("/vision/attitude"):
                    v = decode(s.payload, VisionAttitude)
                    if not v.ok:
                        continue
                    sig = (v.roll_sigma_deg, v.pitch_sigma_deg, v.yaw_sigma_deg)
                    sigma = None if any(x is None for x in sig) else (float(sig[0] or 0), float(sig[1] or 0),
                                                                       float(sig[2] or 0))
                    src, q, t_ns = "vision", v.q_eb(), v.t_ns
                    msg = imu_message(t_ns, q, sigma, None, "body_flu")
                elif s.key.endswith("/truth"):
                    tr = decode(s.payload, Truth)
                    src, q, t_ns = "truth", (tr.qw, tr.qx, tr.qy, tr.qz), tr.t_ns
                    msg = imu_message(t_ns, q, None, (tr.p_rad_s, tr.q_rad_s, tr.r_rad_s), "body_flu")
                else:
                    continue
            except PayloadError:
                continue
            write(f"{prefix}/{src}/imu", IMU_TYPE, msg, s.arrival_ns)
            write(f"{prefix}/{src}/attitude", QUATERNION_TYPE, quaternion_message(t_ns, q, "body_flu"), s.arrival_ns)
    return counts
