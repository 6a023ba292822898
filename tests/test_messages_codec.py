"""Wire messages: round trips, version and validation errors, and garbage never raising anything but PayloadError."""

from __future__ import annotations

import contextlib
import json
import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.conventions import quaternion_from_euler
from fusion.errors import RigInputError
from services.runtime.messages import (
    SCHEMA_VERSION,
    Clock,
    FusedAttitude,
    Health,
    ImuSample,
    InputHealth,
    OutputHealth,
    PayloadError,
    Truth,
    VisionAttitude,
    decode,
    decode_for_key,
    encode,
    message_type_for_key,
    topics,
)

ALL_TYPES = (ImuSample, VisionAttitude, FusedAttitude, Truth, Clock, Health)
GARBAGE_EXAMPLES = 300

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
t_ns = st.integers(min_value=0, max_value=2**63 - 1)
seq = st.integers(min_value=0, max_value=2**63 - 1)


def _imu(**kw: object) -> ImuSample:
    base: dict[str, object] = {
        "t_ns": 1_700_000_000_000_000_000,
        "seq": 7,
        "gx_rad_s": 0.01,
        "gy_rad_s": -0.02,
        "gz_rad_s": 0.5,
        "ax_m_s2": 0.1,
        "ay_m_s2": 0.0,
        "az_m_s2": -9.80665,
        "temp_c": 25.5,
    }
    base.update(kw)
    return ImuSample(**base)  # type: ignore[arg-type]


def _fused() -> FusedAttitude:
    return FusedAttitude(
        t_ns=123,
        seq=4,
        roll_deg=1.0,
        pitch_deg=-2.5,
        yaw_deg=179.0,
        roll_rate_deg_s=0.1,
        pitch_rate_deg_s=30.0,
        yaw_rate_deg_s=0.0,
        roll_sigma_deg=0.2,
        pitch_sigma_deg=0.3,
        yaw_sigma_deg=0.5,
        qw=1.0,
        qx=0.0,
        qy=0.0,
        qz=0.0,
        p_rad_s=0.0,
        q_rad_s=0.5,
        r_rad_s=0.0,
        bgx_rad_s=1e-3,
        nis=2.5,
        mode="imu_only",
        flags=["initialised", "coasting"],
        vision_age_ms=250.0,
    )


def _samples() -> list[object]:
    vision = VisionAttitude(
        t_ns=5,
        seq=0,
        roll_deg=0.0,
        pitch_deg=10.0,
        yaw_deg=0.0,
        roll_sigma_deg=0.1,
        pitch_sigma_deg=None,
        yaw_sigma_deg=0.1,
        qw=0.996,
        qx=0.0,
        qy=0.087,
        qz=0.0,
        ok=False,
        quality=0.3,
        n_points=5,
        flags=["few_points"],
        proc_ms=12.5,
    )
    truth = Truth(
        t_ns=9,
        seq=1,
        t_s=0.5,
        roll_deg=0.0,
        pitch_deg=5.0,
        yaw_deg=0.0,
        roll_rate_deg_s=0.0,
        pitch_rate_deg_s=3.0,
        yaw_rate_deg_s=0.0,
        qw=1.0,
        qx=0.0,
        qy=0.0,
        qz=0.0,
        p_rad_s=0.0,
        q_rad_s=0.05,
        r_rad_s=0.0,
        down_m=-0.2,
        scenario="paper-pitch",
    )
    health = Health(
        t_ns=11,
        seq=2,
        service="fusion",
        status="degraded",
        inputs=[InputHealth(key="rig/demo/imu/raw", received=10, rate_hz=1000.0, seq_gaps=1, lag_ms_p50=0.4)],
        outputs=[OutputHealth(key="rig/demo/attitude/fused", published=9, rate_hz=999.0)],
        notes={"imu_lost": True, "filter": "ekf"},
    )
    clock = Clock(t_ns=1_500_000_000, seq=3, t_s=0.5, start_ns=1_000_000_000)
    return [_imu(), _imu(temp_c=None), vision, _fused(), truth, clock, health]


@pytest.mark.parametrize("msg", _samples(), ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(msg: object) -> None:
    payload = encode(msg)  # type: ignore[arg-type]
    assert decode(payload, type(msg)) == msg  # type: ignore[type-var]
    as_json = json.loads(payload)
    assert as_json["v"] == SCHEMA_VERSION
    assert {"t_ns", "seq"} <= as_json.keys()


def test_field_names_follow_spec_columns() -> None:
    fused = json.loads(encode(_fused()))
    for name in (
        "roll_deg", "pitch_deg", "yaw_deg", "roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s",
        "roll_sigma_deg", "pitch_sigma_deg", "yaw_sigma_deg", "qw", "qx", "qy", "qz", "p_rad_s", "q_rad_s", "r_rad_s",
    ):  # fmt: skip
        assert name in fused
    imu = json.loads(encode(_imu()))
    assert {"gx_rad_s", "gy_rad_s", "gz_rad_s", "ax_m_s2", "ay_m_s2", "az_m_s2", "temp_c"} <= imu.keys()


@given(t=t_ns, n=seq, g=st.tuples(finite, finite, finite), a=st.tuples(finite, finite, finite))
@settings(max_examples=100, deadline=None)
def test_imu_round_trip_property(t: int, n: int, g: tuple[float, ...], a: tuple[float, ...]) -> None:
    msg = ImuSample(
        t_ns=t, seq=n, gx_rad_s=g[0], gy_rad_s=g[1], gz_rad_s=g[2], ax_m_s2=a[0], ay_m_s2=a[1], az_m_s2=a[2]
    )
    assert decode(encode(msg), ImuSample) == msg


def test_wrong_version_is_named() -> None:
    doc = json.loads(encode(_imu()))
    doc["v"] = SCHEMA_VERSION + 1
    with pytest.raises(PayloadError, match=r"schema version v=2"):
        decode(json.dumps(doc).encode(), ImuSample)
    doc["v"] = "1"
    with pytest.raises(PayloadError):
        decode(json.dumps(doc).encode(), ImuSample)
    del doc["v"]  # documented: an absent `v` reads as the current version (every encoder writes it)
    assert decode(json.dumps(doc).encode(), ImuSample).v == SCHEMA_VERSION


@pytest.mark.parametrize(
    "mutate",
    [
        lambda d: d.pop("gx_rad_s"),
        lambda d: d.update(gx_rad_s="fast"),
        lambda d: d.update(gx_rad_s=None),
        lambda d: d.update(t_ns=-1),
        lambda d: d.update(seq=1.5),
        lambda d: d.update(az_m_s2=1e400),
    ],
    ids=["missing", "string", "null", "negative_time", "float_seq", "overflow"],
)
def test_invalid_fields_raise_payload_error(mutate: object) -> None:
    doc = json.loads(encode(_imu()))
    mutate(doc)  # type: ignore[operator]
    text = json.dumps(doc).replace("Infinity", "1e400")
    with pytest.raises(PayloadError):
        decode(text.encode(), ImuSample)


def test_nan_cannot_be_encoded_or_decoded() -> None:
    with pytest.raises(PayloadError, match="not finite"):
        encode(_imu(gx_rad_s=math.nan))
    with pytest.raises(PayloadError):
        decode(b'{"v":1,"t_ns":0,"seq":0,"gx_rad_s":NaN}', ImuSample)


def test_payload_error_is_rig_input_error() -> None:
    assert issubclass(PayloadError, RigInputError)


def test_unknown_fields_are_ignored_for_forward_compatibility() -> None:
    doc = json.loads(encode(_imu()))
    doc["future_field"] = [1, 2, 3]
    assert decode(json.dumps(doc), ImuSample) == _imu()


def test_key_to_type() -> None:
    t = topics("rig-7")
    assert message_type_for_key(t.imu) is ImuSample
    assert message_type_for_key(t.vision) is VisionAttitude
    assert message_type_for_key(t.fused) is FusedAttitude
    assert message_type_for_key(t.truth) is Truth
    assert message_type_for_key(t.clock) is Clock
    assert message_type_for_key(t.health("fusion")) is Health
    assert message_type_for_key("rig/x/other") is None
    assert decode_for_key(t.imu, encode(_imu())) == _imu()
    with pytest.raises(PayloadError):
        decode_for_key("rig/x/other", b"{}")
    with pytest.raises(RigInputError):
        topics("bad/name")
    with pytest.raises(RigInputError):
        topics("*")


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=20,
)


@pytest.mark.parametrize("msg_type", ALL_TYPES, ids=lambda c: c.__name__)
@given(data=st.binary(max_size=200))
@settings(max_examples=GARBAGE_EXAMPLES, deadline=None)
def test_random_bytes_only_raise_payload_error(msg_type: type, data: bytes) -> None:
    with contextlib.suppress(PayloadError):
        decode(data, msg_type)


@pytest.mark.parametrize("msg_type", ALL_TYPES, ids=lambda c: c.__name__)
@given(value=json_values)
@settings(max_examples=GARBAGE_EXAMPLES, deadline=None)
def test_random_json_only_raises_payload_error(msg_type: type, value: object) -> None:
    with contextlib.suppress(PayloadError):
        decode(json.dumps(value).encode(), msg_type)


@given(
    drop=st.sets(st.sampled_from(sorted(msgspec.structs.asdict(_fused()).keys())), max_size=4),
    replace=st.dictionaries(st.sampled_from(sorted(msgspec.structs.asdict(_fused()).keys())), json_values, max_size=3),
)
@settings(max_examples=GARBAGE_EXAMPLES, deadline=None)
def test_mutated_fused_decodes_or_payload_error(drop: set[str], replace: dict[str, object]) -> None:
    doc = msgspec.structs.asdict(_fused())
    for name in drop:
        doc.pop(name)
    doc.update(replace)
    try:
        msg = decode(json.dumps(doc).encode(), FusedAttitude)
    except PayloadError:
        return
    assert isinstance(msg, FusedAttitude)
    assert all(math.isfinite(getattr(msg, n)) for n in ("roll_deg", "pitch_deg", "yaw_deg", "qw"))


def test_deep_nesting_is_payload_error() -> None:
    with pytest.raises(PayloadError):
        decode(b"[" * 100_000, Health)
    with pytest.raises(PayloadError):
        decode(b'{"notes":' + b"[" * 100_000, Health)


def test_vision_quaternion_is_optional_and_checked() -> None:
    # A client written from the README may send Euler angles only (the quaternion columns are optional).
    euler_only = b'{"t_ns": 5, "seq": 0, "roll_deg": 10.0, "pitch_deg": -20.0, "yaw_deg": 170.0}'
    msg = decode(euler_only, VisionAttitude)
    assert msg.v == SCHEMA_VERSION and msg.ok and msg.qw is None
    q = np.array(msg.q_eb())
    assert np.allclose(q, quaternion_from_euler(np.radians([10.0, -20.0, 170.0])), atol=1e-12)
    with_q = VisionAttitude(t_ns=5, seq=0, roll_deg=10.0, pitch_deg=-20.0, yaw_deg=170.0,
                            qw=float(q[0]) * 1.005, qx=float(q[1]) * 1.005, qy=float(q[2]) * 1.005,
                            qz=float(q[3]) * 1.005)  # fmt: skip
    assert np.allclose(decode(encode(with_q), VisionAttitude).q_eb(), q, atol=1e-12)  # normalised
    for bad, match in (
        (b'{"t_ns": 5, "seq": 0, "roll_deg": 0, "pitch_deg": 0, "yaw_deg": 0, "qw": 1.0}', "all of qw"),
        (b'{"t_ns": 5, "seq": 0, "roll_deg": 0, "pitch_deg": 0, "yaw_deg": 0, "qw": 0, "qx": 0, "qy": 0, "qz": 0}',
         "not a unit quaternion"),
        (b'{"t_ns": 5, "roll_deg": 0, "pitch_deg": 0, "yaw_deg": 0}', "seq"),
    ):
        with pytest.raises(PayloadError, match=match):
            decode(bad, VisionAttitude)
