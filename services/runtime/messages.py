"""Wire messages of attitude-rig (README: Zenoh topics): explicit typed records, one JSON codec, one error type.

Every payload is one JSON object (zenoh encoding ``application/json``) per sample with

* ``v``    — schema version, :data:`SCHEMA_VERSION`; a reader rejects any other value;
* ``t_ns`` — sensor time in integer nanoseconds on the rig clock (UNIX epoch, wall-clock aligned; a
  simulated source maps scenario time ``t_s`` to ``start_ns + t_s·1e9``). Capture time, not arrival time;
* ``seq``  — per-publisher counter, +1 per message, starting at 0 when the publisher starts.

Attitude fields are named as the CSV columns (README: File formats) (degrees at the edges), IMU fields as the IMU
columns. Readers ignore fields they do not know (so fields may be added within a version); a required
field that is missing, of the wrong type, or not finite is a :class:`PayloadError`, and so is anything
that is not a JSON object of the expected shape. :func:`decode` never raises anything else.

Key expressions (``<rig>`` defaults to ``demo``) are built by :func:`topics`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Annotated, Any, Final, TypeVar

import msgspec

from fusion.errors import RigInputError

__all__ = [
    "COV_ROTVEC_ORDER",
    "DEFAULT_RIG",
    "FUSED_MODES",
    "SCHEMA_VERSION",
    "Clock",
    "FusedAttitude",
    "Health",
    "ImuSample",
    "InputHealth",
    "Message",
    "OutputHealth",
    "PayloadError",
    "Topics",
    "Truth",
    "VisionAttitude",
    "cov_from_wire",
    "cov_to_wire",
    "decode",
    "decode_for_key",
    "encode",
    "message_type_for_key",
    "topics",
    "validate_rig_name",
]

SCHEMA_VERSION: Final = 1
DEFAULT_RIG: Final = "demo"
FUSED_MODES: Final = ("fused", "imu_only", "vision_only")
"""``FusedAttitude.mode``: IMU-propagated with recent vision updates / IMU-propagated with no recent vision
(coasting on the gyro) / IMU lost, attitude from vision alone."""

_RIG_NAME_RE: Final = re.compile(r"^[A-Za-z0-9_.\-]+$")

NonNegInt = Annotated[int, msgspec.Meta(ge=0)]
INT64_MAX: Final = 2**63 - 1
Int64NonNeg = Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)]
"""``t_ns`` and ``seq``: non-negative and within int64 (what every subscriber language can hold)."""


class PayloadError(RigInputError):
    """A payload that is not a valid message of the expected type and schema version."""


class _Msg(msgspec.Struct, frozen=True, kw_only=True):
    """Common header: schema version, sensor time (ns) and per-publisher sequence number."""

    v: int = SCHEMA_VERSION
    t_ns: Int64NonNeg
    seq: Int64NonNeg


class ImuSample(_Msg, frozen=True, kw_only=True):
    """One IMU sample, body FRD axes (the IMU CSV columns, README: File formats): angular rate (rad/s) and
    specific force (m/s²)."""

    gx_rad_s: float
    gy_rad_s: float
    gz_rad_s: float
    ax_m_s2: float
    ay_m_s2: float
    az_m_s2: float
    temp_c: float | None = None


class VisionAttitude(_Msg, frozen=True, kw_only=True):
    """One vision attitude measurement, stamped at frame capture time."""

    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    roll_sigma_deg: float | None = None
    pitch_sigma_deg: float | None = None
    yaw_sigma_deg: float | None = None
    qw: float | None = None
    qx: float | None = None
    qy: float | None = None
    qz: float | None = None
    """The same attitude as a unit quaternion (body → earth); optional as in the attitude CSV: all four or none."""
    cov_rotvec_rad2: list[float] | None = None
    """Covariance (rad²) of the attitude error as a rotation vector δθ in body axes FRD (``q_true = q ⊗ exp(δθ)``),
    upper triangle ``[xx, xy, xz, yy, yz, zz]`` (:data:`COV_ROTVEC_ORDER`): defined at every attitude, also near
    ±90° pitch where the Euler 1σ fields are null. Receivers prefer it to the Euler 1σ."""
    ok: bool = True
    quality: float = 1.0
    n_points: int = 0
    flags: list[str] = msgspec.field(default_factory=list)
    proc_ms: float | None = None

    def q_eb(self) -> tuple[float, float, float, float]:
        """Unit quaternion body → earth: the message's own (normalised), else from the Euler angles."""
        if self.qw is None or self.qx is None or self.qy is None or self.qz is None:
            from fusion.conventions import quaternion_from_euler

            q = quaternion_from_euler([math.radians(self.roll_deg), math.radians(self.pitch_deg),
                                       math.radians(self.yaw_deg)])
            return float(q[0]), float(q[1]), float(q[2]), float(q[3])
        n = math.sqrt(self.qw**2 + self.qx**2 + self.qy**2 + self.qz**2)
        return self.qw / n, self.qx / n, self.qy / n, self.qz / n


COV_ROTVEC_ORDER: Final = ("xx", "xy", "xz", "yy", "yz", "zz")
"""Order of the 6 values of a ``cov_rotvec_rad2`` field: the upper triangle of the 3×3 covariance, row by row."""
_TRIU: Final = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def cov_to_wire(cov: Any) -> list[float]:
    """A (3, 3) covariance → the 6 upper-triangle values of a ``cov_rotvec_rad2`` field (symmetrised)."""
    return [0.5 * (float(cov[a][b]) + float(cov[b][a])) for a, b in _TRIU]


def cov_from_wire(values: list[float]) -> list[list[float]]:
    """The 6 values of a ``cov_rotvec_rad2`` field → the (3, 3) covariance as nested lists."""
    out = [[0.0] * 3 for _ in range(3)]
    for (a, b), v in zip(_TRIU, values, strict=True):
        out[a][b] = out[b][a] = float(v)
    return out


QUATERNION_NORM_TOL: Final = 0.01
"""A message's quaternion must have |‖q‖ − 1| within this (it is then normalised)."""


class FusedAttitude(_Msg, frozen=True, kw_only=True):
    """One fused attitude estimate (EKF output), published at IMU rate (or decimated)."""

    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    roll_rate_deg_s: float
    pitch_rate_deg_s: float
    yaw_rate_deg_s: float
    roll_sigma_deg: float | None
    pitch_sigma_deg: float | None
    yaw_sigma_deg: float | None
    """Euler 1σ; null where undefined (pitch within the gimbal-lock threshold of ±90°: see ``cov_rotvec_rad2``)."""
    qw: float
    qx: float
    qy: float
    qz: float
    p_rad_s: float
    q_rad_s: float
    r_rad_s: float
    cov_rotvec_rad2: list[float] | None = None
    """The filter's attitude-error covariance (rad², body axes, upper triangle as in :class:`VisionAttitude`)."""
    bgx_rad_s: float = 0.0
    bgy_rad_s: float = 0.0
    bgz_rad_s: float = 0.0
    nis: float | None = None
    time_offset_ms: float | None = None
    """Camera-to-IMU time offset estimate t̂_d, ms (``t_imu = t_cam + t_d``; None when not estimated)."""
    time_offset_sigma_ms: float | None = None
    """Its 1σ, ms."""
    mode: str = "fused"
    imu_lost: bool = False
    vision_age_ms: float | None = None
    flags: list[str] = msgspec.field(default_factory=list)


class Truth(_Msg, frozen=True, kw_only=True):
    """Ground-truth rig motion from the scenario clock (simulation only)."""

    t_s: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    roll_rate_deg_s: float
    pitch_rate_deg_s: float
    yaw_rate_deg_s: float
    qw: float
    qx: float
    qy: float
    qz: float
    p_rad_s: float
    q_rad_s: float
    r_rad_s: float
    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    scenario: str = ""


class Clock(_Msg, frozen=True, kw_only=True):
    """The simulated rig clock (simulation only): scenario time ``t_s`` is rig-clock time ``t_ns``, so the
    scenario epoch is ``start_ns = t_ns - t_s·1e9``. The services that follow the simulated clock (imu,
    vision) read this, never the truth."""

    t_s: float
    start_ns: int


class InputHealth(msgspec.Struct, frozen=True, kw_only=True):
    """Counters of one subscribed key (totals since start unless named per window)."""

    key: str
    received: NonNegInt = 0
    rate_hz: float = 0.0
    seq_gaps: NonNegInt = 0
    seq_resets: NonNegInt = 0
    out_of_order: NonNegInt = 0
    decode_errors: NonNegInt = 0
    queue_drops: NonNegInt = 0
    lag_ms_p50: float | None = None
    lag_ms_max: float | None = None
    last_age_ms: float | None = None


class OutputHealth(msgspec.Struct, frozen=True, kw_only=True):
    """Counters of one published key."""

    key: str
    published: NonNegInt = 0
    rate_hz: float = 0.0


class Health(_Msg, frozen=True, kw_only=True):
    """1 Hz status of one service; ``t_ns`` is the wall clock at publication."""

    service: str
    status: str = "ok"
    host: str = ""
    pid: int = 0
    uptime_s: float = 0.0
    inputs: list[InputHealth] = msgspec.field(default_factory=list)
    outputs: list[OutputHealth] = msgspec.field(default_factory=list)
    notes: dict[str, float | int | str | bool | None] = msgspec.field(default_factory=dict)
    message: str = ""


Message = ImuSample | VisionAttitude | FusedAttitude | Truth | Clock | Health
M = TypeVar("M", bound=_Msg)

_ENCODER: Final = msgspec.json.Encoder()
_DECODERS: Final[dict[type[Any], msgspec.json.Decoder[Any]]] = {
    cls: msgspec.json.Decoder(cls) for cls in (ImuSample, VisionAttitude, FusedAttitude, Truth, Clock, Health)
}
_VERSION_DECODER: Final = msgspec.json.Decoder(dict[str, Any])
_STRUCTS: Final[tuple[type[msgspec.Struct], ...]] = (*_DECODERS, InputHealth, OutputHealth)
_FLOAT_FIELDS: Final[dict[type[Any], tuple[str, ...]]] = {
    cls: tuple(
        f.name
        for f in msgspec.structs.fields(cls)
        if f.type is float or (isinstance(f.type, type) and issubclass(f.type, float)) or f.type == (float | None)
    )
    for cls in _STRUCTS
}


def _check_finite(msg: msgspec.Struct) -> None:
    for name in _FLOAT_FIELDS[type(msg)]:
        value = getattr(msg, name)
        if value is not None and not math.isfinite(value):
            raise PayloadError(f"{type(msg).__name__}.{name} = {value!r} is not finite")
    if isinstance(msg, Health):
        for item in (*msg.inputs, *msg.outputs):
            _check_finite(item)
    cov = getattr(msg, "cov_rotvec_rad2", None)
    if cov is not None:
        name = type(msg).__name__
        if len(cov) != 6 or not all(math.isfinite(c) for c in cov):
            raise PayloadError(f"{name}.cov_rotvec_rad2 must be 6 finite numbers (xx, xy, xz, yy, yz, zz)")
        if cov[0] < 0.0 or cov[3] < 0.0 or cov[5] < 0.0:
            raise PayloadError(f"{name}.cov_rotvec_rad2: variances (xx, yy, zz) must be >= 0, got {cov}")
    if isinstance(msg, VisionAttitude):
        q = (msg.qw, msg.qx, msg.qy, msg.qz)
        given = [c for c in q if c is not None]
        if given and len(given) != 4:
            raise PayloadError("VisionAttitude: give all of qw, qx, qy, qz or none (Euler angles are then used)")
        if given and abs(math.sqrt(sum(c * c for c in given)) - 1.0) > QUATERNION_NORM_TOL:
            raise PayloadError(f"VisionAttitude: quaternion {q} is not a unit quaternion")


def encode(msg: Message) -> bytes:
    """Serialise one message to JSON bytes; non-finite floats raise :class:`PayloadError` (JSON has no NaN)."""
    if type(msg) not in _DECODERS:
        raise PayloadError(f"not a wire message: {type(msg).__name__}")
    _check_finite(msg)
    return _ENCODER.encode(msg)


def decode(payload: bytes | bytearray | memoryview | str, msg_type: type[M]) -> M:
    """Parse one JSON payload as ``msg_type``; anything wrong (syntax, shape, version, NaN) → :class:`PayloadError`."""
    msg: M = _decode(payload, msg_type)
    return msg


def _decode(payload: bytes | bytearray | memoryview | str, msg_type: type[Any]) -> Any:
    decoder = _DECODERS.get(msg_type)
    if decoder is None:
        raise PayloadError(f"not a wire message type: {msg_type!r}")
    try:
        msg = decoder.decode(payload)
    except msgspec.ValidationError as exc:
        version = _peek_version(payload)
        if version is not None and version != SCHEMA_VERSION:
            raise PayloadError(
                f"{msg_type.__name__}: schema version v={version!r}, this build reads v={SCHEMA_VERSION}"
            ) from None
        raise PayloadError(f"{msg_type.__name__}: {exc}") from None
    except (msgspec.DecodeError, ValueError, TypeError, RecursionError, MemoryError) as exc:
        raise PayloadError(f"{msg_type.__name__}: {exc}") from None
    if msg.v != SCHEMA_VERSION:
        raise PayloadError(f"{msg_type.__name__}: schema version v={msg.v!r}, this build reads v={SCHEMA_VERSION}")
    _check_finite(msg)
    return msg


def _peek_version(payload: bytes | bytearray | memoryview | str) -> object:
    try:
        return _VERSION_DECODER.decode(payload).get("v")
    except (msgspec.DecodeError, ValueError, TypeError, RecursionError):
        return None


def validate_rig_name(rig: str) -> str:
    """Return ``rig`` if it is usable as one key-expression chunk (letters, digits, ``_ . -``), else raise."""
    if not _RIG_NAME_RE.match(rig):
        raise RigInputError(f"rig name {rig!r}: use letters, digits, '_', '.', '-' only (one key chunk)")
    return rig


@dataclass(frozen=True)
class Topics:
    """The key expressions of one rig (README: Zenoh topics)."""

    rig: str

    @property
    def prefix(self) -> str:
        return f"rig/{self.rig}"

    @property
    def imu(self) -> str:
        return f"rig/{self.rig}/imu/raw"

    @property
    def vision(self) -> str:
        return f"rig/{self.rig}/vision/attitude"

    @property
    def fused(self) -> str:
        return f"rig/{self.rig}/attitude/fused"

    @property
    def truth(self) -> str:
        return f"rig/{self.rig}/truth"

    @property
    def clock(self) -> str:
        return f"rig/{self.rig}/clock"

    @property
    def fusion_state(self) -> str:
        return f"rig/{self.rig}/fusion/state"

    @property
    def fusion_reset(self) -> str:
        return f"rig/{self.rig}/fusion/reset"

    def health(self, service: str = "*") -> str:
        return f"rig/{self.rig}/health/{service}"

    def alive(self, service: str = "*") -> str:
        return f"rig/{self.rig}/alive/{service}"


def topics(rig: str = DEFAULT_RIG) -> Topics:
    """Key expressions for rig ``rig`` (validated)."""
    return Topics(validate_rig_name(rig))


_SUFFIX_TYPES: Final[tuple[tuple[str, type[Any]], ...]] = (
    ("/imu/raw", ImuSample),
    ("/vision/attitude", VisionAttitude),
    ("/attitude/fused", FusedAttitude),
    ("/truth", Truth),
    ("/clock", Clock),
)


def message_type_for_key(key: str) -> type[Message] | None:
    """The message type published on ``key`` (``rig/<rig>/...``), or None for keys without a record type."""
    for suffix, cls in _SUFFIX_TYPES:
        if key.endswith(suffix):
            found: type[Message] = cls
            return found
    if "/health/" in key:
        return Health
    return None


def decode_for_key(key: str, payload: bytes | bytearray | memoryview | str) -> Message:
    """Decode ``payload`` as the message type of ``key``; unknown key or bad payload → :class:`PayloadError`."""
    cls = message_type_for_key(key)
    if cls is None:
        raise PayloadError(f"no message type for key {key!r}")
    msg: Message = _decode(payload, cls)
    return msg
