"""Rig topics as Foxglove SDK channels: one JSON channel per zenoh key, plus derived channels for viewers.

The same :class:`RigChannels` feeds an MCAP file (``rig record``, ``rig demo``) or a Foxglove WebSocket server
(``rig view``): it logs into one :class:`foxglove.Context`, and whatever sinks that context has (an MCAP writer,
a server) receive the messages.

Channels
--------
* **Rig topics** — channel topic = the zenoh key (``rig/<rig>/attitude/fused``, ...), message encoding
  ``json``, payload = the published JSON bytes unchanged (so the sensor ``t_ns`` and ``seq`` stay in the
  payload); schema ``rig.<Type>`` (``rig.FusedAttitude``, ``rig.ImuSample``, ``rig.VisionAttitude``,
  ``rig.Truth``, ``rig.Health``) of encoding ``jsonschema``, generated from the msgspec definitions in
  :mod:`services.runtime.messages` by :func:`msgspec.json.schema`. Keys without a record type (the
  simulated clock, fusion state) are schemaless JSON channels. Log time = arrival time at the recorder.
* **Derived** (topics start with ``/``, so they never collide with zenoh keys and replay skips them):

  - ``/rig/<rig>/tf/<source>`` (``foxglove.FrameTransform``) for source ``fused``, ``vision``, ``truth``:
    parent ``earth`` (NED) → child ``body_<source>`` (body FRD), rotation = the message's ``q_eb``,
    translation the truth's ``north_m, east_m, down_m`` (zero for the estimates: attitude only);
    timestamp = sensor ``t_ns``;
  - ``/rig/<rig>/tf/world`` (``foxglove.FrameTransform``): ``world`` (z up) → ``earth`` (NED) — a half
    turn about north, so a 3D panel with display frame ``world`` shows the model upright;
  - ``/rig/<rig>/scene`` (``foxglove.SceneUpdate``): the model mesh (binary STL) locked to
    ``body_fused`` (opaque), ``body_vision`` (blue ghost) and ``body_truth`` (green ghost);
  - ``/rig/<rig>/error`` (``rig.AttitudeError``): fused − truth per axis (deg, wrapped to ±180) with the
    fused 1σ, truth extrapolated to the fused sample's ``t_ns`` with its Euler rates;
  - ``/rig/<rig>/camera/<name>`` (``foxglove.CompressedImage``): camera frames (PNG), when given.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import foxglove
import msgspec
import numpy as np
from foxglove.channels import CompressedImageChannel, FrameTransformChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CompressedImage,
    FrameTransform,
    ModelPrimitive,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)

from services.runtime.messages import (
    FusedAttitude,
    Health,
    ImuSample,
    PayloadError,
    Truth,
    VisionAttitude,
    decode,
    message_type_for_key,
)

__all__ = [
    "DERIVED_PREFIX",
    "ERROR_SCHEMA_NAME",
    "SCHEMA_ENCODING",
    "AttitudeError",
    "RigChannels",
    "is_derived_topic",
    "json_schema",
    "schema_name",
    "stl_bytes",
]

SCHEMA_ENCODING: Final = "jsonschema"
DERIVED_PREFIX: Final = "/"
"""Derived (viewer) channels start with this; zenoh keys never do."""
ERROR_SCHEMA_NAME: Final = "rig.AttitudeError"
WORLD_FRAME: Final = "world"
EARTH_FRAME: Final = "earth"
_Q_WORLD_EARTH: Final = Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)
"""world (north, west, up) ← earth (north, east, down): a half turn about north."""
_WORLD_PERIOD_NS: Final = 1_000_000_000
_TRUTH_MAX_AGE_NS: Final = 200_000_000
"""A truth older than this (relative to a fused sample) gives no error sample."""

_GHOSTS: Final = {
    "fused": Color(r=0.85, g=0.85, b=0.85, a=1.0),
    "vision": Color(r=0.2, g=0.45, b=1.0, a=0.35),
    "truth": Color(r=0.2, g=0.9, b=0.3, a=0.35),
}


class AttitudeError(msgspec.Struct, frozen=True, kw_only=True):
    """Fused minus truth (deg, wrapped to ±180) at the fused sample's sensor time ``t_ns``, with the fused 1σ (deg)."""

    t_ns: int
    roll_err_deg: float
    pitch_err_deg: float
    yaw_err_deg: float
    roll_sigma_deg: float | None  # null where the Euler 1σ is undefined (pitch at ±90°)
    pitch_sigma_deg: float | None
    yaw_sigma_deg: float | None
    truth_age_ms: float


def schema_name(cls: type[Any]) -> str:
    """The MCAP / Foxglove schema name of a wire message type: ``rig.<ClassName>``."""
    return f"rig.{cls.__name__}"


def json_schema(cls: type[Any]) -> bytes:
    """JSON Schema (bytes) of a msgspec wire type, titled with :func:`schema_name`."""
    schema = msgspec.json.schema(cls)
    schema["title"] = schema_name(cls)
    return json.dumps(schema, separators=(",", ":")).encode()


def is_derived_topic(topic: str) -> bool:
    """True for the viewer channels this module derives (not a zenoh key)."""
    return topic.startswith(DERIVED_PREFIX)


def stl_bytes(vertices_m: np.ndarray, faces: np.ndarray) -> bytes:
    """Binary STL of a triangle mesh: ``vertices_m`` (N, 3) metres, ``faces`` (M, 3) vertex indices."""
    v = np.asarray(vertices_m, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]  # (M, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    rec = np.zeros(len(f), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"] = n
    rec["v"] = tri
    header = b"attitude-rig model".ljust(80, b"\0")
    return header + np.uint32(len(f)).tobytes() + rec.tobytes()


def _ts(t_ns: int) -> Timestamp:
    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _wrap_deg(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


@dataclass
class _Last:
    truth: Truth | None = None


class RigChannels:
    """Channels of one rig in one Foxglove context; :meth:`log` takes a raw zenoh sample (key, payload, arrival).

    Thread-safe (zenoh callbacks may call :meth:`log` from several threads). ``mesh`` (vertices m, faces) is
    the model drawn in the scene; None draws no scene."""

    def __init__(
        self,
        context: foxglove.Context,
        rig: str,
        *,
        mesh: tuple[np.ndarray, np.ndarray] | None = None,
        derived: bool = True,
    ) -> None:
        self.context = context
        self.rig = rig
        self.derived = derived
        self._lock = threading.Lock()
        self._channels: dict[str, foxglove.Channel] = {}
        self._schemas: dict[type[Any], foxglove.Schema] = {}
        self._tf: dict[str, FrameTransformChannel] = {}
        self._images: dict[str, CompressedImageChannel] = {}
        self._last = _Last()
        self._next_world_ns = 0
        self._mesh_stl = stl_bytes(*mesh) if mesh is not None else None
        self._scene_logged = False
        self.count = 0
        self.bytes_in = 0
        prefix = f"/rig/{rig}"
        self.world_topic = f"{prefix}/tf/world"
        self.scene_topic = f"{prefix}/scene"
        self.error_topic = f"{prefix}/error"
        self._world = FrameTransformChannel(self.world_topic, context=context)
        self._scene = SceneUpdateChannel(self.scene_topic, context=context) if self._mesh_stl else None
        self._error = foxglove.Channel(
            self.error_topic,
            schema=foxglove.Schema(name=ERROR_SCHEMA_NAME, encoding=SCHEMA_ENCODING, data=json_schema(AttitudeError)),
            message_encoding="json",
            context=context,
        )

    # ------------------------------------------------------------------ raw rig topics
    def _schema(self, cls: type[Any]) -> foxglove.Schema:
        s = self._schemas.get(cls)
        if s is None:
            s = foxglove.Schema(name=schema_name(cls), encoding=SCHEMA_ENCODING, data=json_schema(cls))
            self._schemas[cls] = s
        return s

    def channel(self, key: str) -> foxglove.Channel:
        """The JSON channel of zenoh key ``key`` (created on first use, schema from the key's message type)."""
        ch = self._channels.get(key)
        if ch is None:
            cls = message_type_for_key(key)
            if cls is None:
                ch = foxglove.Channel(key, message_encoding="json", context=self.context)
            else:
                ch = foxglove.Channel(key, schema=self._schema(cls), message_encoding="json", context=self.context)
            self._channels[key] = ch
        return ch

    def log(self, key: str, payload: bytes, arrival_ns: int) -> None:
        """Log one zenoh sample on its channel (log time ``arrival_ns``) and the derived channels it feeds."""
        with self._lock:
            self.channel(key).log(bytes(payload), log_time=arrival_ns)
            self.count += 1
            self.bytes_in += len(payload)
            if self.derived:
                self._derive(key, payload, arrival_ns)

    # ------------------------------------------------------------------ derived
    def log_scene(self, log_time_ns: int) -> None:
        """Log the model scene (one entity per source, each locked to its body frame)."""
        if self._scene is None or self._mesh_stl is None:
            return
        entities = [
            SceneEntity(
                timestamp=_ts(log_time_ns),
                frame_id=f"body_{source}",
                id=f"model_{source}",
                frame_locked=True,
                models=[
                    ModelPrimitive(
                        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0, y=0, z=0, w=1)),
                        scale=Vector3(x=1.0, y=1.0, z=1.0),
                        color=color,
                        override_color=True,
                        media_type="model/stl",
                        data=self._mesh_stl,
                    )
                ],
            )
            for source, color in _GHOSTS.items()
        ]
        self._scene.log(SceneUpdate(entities=entities), log_time=log_time_ns)

    def log_scene_now(self) -> None:
        """Log the model scene again (a viewer that subscribed late gets it), stamped now."""
        import time

        with self._lock:
            self.log_scene(time.time_ns())

    def _log_world(self, arrival_ns: int) -> None:
        if arrival_ns >= self._next_world_ns:
            self._world.log(
                FrameTransform(
                    timestamp=_ts(arrival_ns),
                    parent_frame_id=WORLD_FRAME,
                    child_frame_id=EARTH_FRAME,
                    translation=Vector3(x=0.0, y=0.0, z=0.0),
                    rotation=_Q_WORLD_EARTH,
                ),
                log_time=arrival_ns,
            )
            self._next_world_ns = arrival_ns + _WORLD_PERIOD_NS
        if not self._scene_logged:
            self.log_scene(arrival_ns)
            self._scene_logged = True

    def _tf_channel(self, source: str) -> FrameTransformChannel:
        ch = self._tf.get(source)
        if ch is None:
            ch = FrameTransformChannel(f"/rig/{self.rig}/tf/{source}", context=self.context)
            self._tf[source] = ch
        return ch

    def _log_tf(self, source: str, t_ns: int, q_eb: Sequence[float], ned_m: Sequence[float], arrival_ns: int) -> None:
        self._tf_channel(source).log(
            FrameTransform(
                timestamp=_ts(t_ns),
                parent_frame_id=EARTH_FRAME,
                child_frame_id=f"body_{source}",
                translation=Vector3(x=float(ned_m[0]), y=float(ned_m[1]), z=float(ned_m[2])),
                rotation=Quaternion(x=float(q_eb[1]), y=float(q_eb[2]), z=float(q_eb[3]), w=float(q_eb[0])),
            ),
            log_time=arrival_ns,
        )

    def _derive(self, key: str, payload: bytes, arrival_ns: int) -> None:
        cls = message_type_for_key(key)
        if cls is None or cls is Health or cls is ImuSample:
            return
        try:
            msg = decode(payload, cls)
        except PayloadError:
            return
        self._log_world(arrival_ns)
        if isinstance(msg, Truth):
            self._last.truth = msg
            self._log_tf("truth", msg.t_ns, (msg.qw, msg.qx, msg.qy, msg.qz),
                         (msg.north_m, msg.east_m, msg.down_m), arrival_ns)
        elif isinstance(msg, VisionAttitude):
            if msg.ok:
                self._log_tf("vision", msg.t_ns, msg.q_eb(), (0.0, 0.0, 0.0), arrival_ns)
        elif isinstance(msg, FusedAttitude):
            truth = self._last.truth
            ned = (truth.north_m, truth.east_m, truth.down_m) if truth is not None else (0.0, 0.0, 0.0)
            self._log_tf("fused", msg.t_ns, (msg.qw, msg.qx, msg.qy, msg.qz), ned, arrival_ns)
            if truth is not None and abs(msg.t_ns - truth.t_ns) <= _TRUTH_MAX_AGE_NS:
                dt_s = (msg.t_ns - truth.t_ns) / 1e9
                err = AttitudeError(
                    t_ns=msg.t_ns,
                    roll_err_deg=_wrap_deg(msg.roll_deg - (truth.roll_deg + truth.roll_rate_deg_s * dt_s)),
                    pitch_err_deg=_wrap_deg(msg.pitch_deg - (truth.pitch_deg + truth.pitch_rate_deg_s * dt_s)),
                    yaw_err_deg=_wrap_deg(msg.yaw_deg - (truth.yaw_deg + truth.yaw_rate_deg_s * dt_s)),
                    roll_sigma_deg=msg.roll_sigma_deg,
                    pitch_sigma_deg=msg.pitch_sigma_deg,
                    yaw_sigma_deg=msg.yaw_sigma_deg,
                    truth_age_ms=dt_s * 1e3,
                )
                if all(math.isfinite(x) for x in (err.roll_err_deg, err.pitch_err_deg, err.yaw_err_deg)):
                    self._error.log(msgspec.json.encode(err), log_time=arrival_ns)

    def log_image(self, camera: str, t_ns: int, png: bytes, log_time_ns: int) -> None:
        """Log one camera frame (PNG bytes, sensor time ``t_ns``) on ``/rig/<rig>/camera/<camera>``."""
        with self._lock:
            ch = self._images.get(camera)
            if ch is None:
                ch = CompressedImageChannel(f"/rig/{self.rig}/camera/{camera}", context=self.context)
                self._images[camera] = ch
            ch.log(CompressedImage(timestamp=_ts(t_ns), frame_id=f"camera_{camera}", data=png, format="png"),
                   log_time=log_time_ns)
