"""WitMotion binary protocol (WT901, HWT901B, JY901, ...): 11-byte frames ``0x55, type, 8 data bytes, sum``.

``sum`` = (sum of the first 10 bytes) & 0xFF. Data are little-endian int16 unless noted:

* ``0x50`` time: YY MM DD hh mm ss, ms (uint16) — the module's clock (20YY, UTC assumed).
* ``0x51`` acceleration: ax, ay, az (``/32768 × accel_range_g × g``), temperature (``/100`` °C).
* ``0x52`` angular rate: wx, wy, wz (``/32768 × gyro_range_dps`` °/s), voltage / temperature (ignored).
* ``0x53`` angle: roll, pitch, yaw (``/32768 × 180°``), version (kept as :attr:`last_rpy_deg`).
* ``0x54``…``0x5A`` (magnetometer, pressure, GPS, quaternion, ...): valid but unused (counted unsupported).

A sample is emitted when a rate frame (0x52) directly follows an acceleration frame (0x51) in the byte stream
(the module sends 0x50, 0x51, 0x52, 0x53, ... back to back each cycle; enable at least acceleration and
angular velocity). Frames separated by anything else are never paired, so losses never mix two cycles. The
sample's time is that of a 0x50 frame directly before the 0x51, else None (the reader stamps host time).

Re-sync is by checksum: at every candidate ``0x55`` followed by a known type byte the checksum is tested; on
failure the decoder advances **one byte** (not 11, not to the next 0x55 after the frame) and searches again,
so a 0x55 inside data never costs a valid frame that follows. An 8-bit sum passes by chance 1 time in 256
(e.g. a truncated frame followed by the start of a real one); when a checksum-valid frame has another valid
frame starting inside it, the one followed by a further valid frame (frames come back to back) wins.

WitMotion axes are x forward, y left, z up as printed on the case (at rest level az = +1 g): default
mounting ``"flu"``.
"""

from __future__ import annotations

import datetime as _dt
import math
import struct
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import GRAVITY_M_S2
from imu.mounting import mounting_matrix
from imu.protocols.base import Decoder, ImuSample, new_counters, to_body

__all__ = [
    "FRAME_BYTES",
    "WitMotionDecoder",
    "encode_accel",
    "encode_angle",
    "encode_gyro",
    "encode_time",
    "frame",
]

FRAME_BYTES = 11
HEADER = 0x55
TYPE_TIME, TYPE_ACCEL, TYPE_GYRO, TYPE_ANGLE = 0x50, 0x51, 0x52, 0x53
KNOWN_TYPES = frozenset(range(0x50, 0x5B))
DEFAULT_ACCEL_RANGE_G = 16.0
DEFAULT_GYRO_RANGE_DPS = 2000.0
EPOCH = _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC)


def frame(type_byte: int, data: bytes) -> bytes:
    """An 11-byte frame of ``type_byte`` with 8 ``data`` bytes and its sum checksum."""
    if len(data) != 8:
        raise ValueError(f"WitMotion frame data must be 8 bytes, got {len(data)}")
    head = bytes((HEADER, type_byte)) + data
    return head + bytes((sum(head) & 0xFF,))


def _i16(values: Sequence[float], scale: float) -> list[int]:
    return [max(-32768, min(32767, round(float(v) / scale * 32768.0))) for v in values]


def encode_accel(accel_m_s2: Sequence[float], temp_c: float = 25.0, range_g: float = DEFAULT_ACCEL_RANGE_G) -> bytes:
    """0x51 frame (sensor axes); saturates at the range like the module."""
    ax, ay, az = _i16(accel_m_s2, range_g * GRAVITY_M_S2)
    return frame(TYPE_ACCEL, struct.pack("<hhhh", ax, ay, az, max(-32768, min(32767, round(temp_c * 100.0)))))


def encode_gyro(gyro_rad_s: Sequence[float], range_dps: float = DEFAULT_GYRO_RANGE_DPS, voltage_cv: int = 330) -> bytes:
    """0x52 frame (sensor axes), rad/s in."""
    wx, wy, wz = _i16([math.degrees(v) for v in gyro_rad_s], range_dps)
    return frame(TYPE_GYRO, struct.pack("<hhhh", wx, wy, wz, voltage_cv))


def encode_angle(rpy_deg: Sequence[float], version: int = 1) -> bytes:
    """0x53 frame: roll, pitch, yaw in degrees."""
    r, p, y = _i16(rpy_deg, 180.0)
    return frame(TYPE_ANGLE, struct.pack("<hhhH", r, p, y, version & 0xFFFF))


def encode_time(t_s: float) -> bytes:
    """0x50 frame for epoch time ``t_s`` (s, UTC; years 2000–2255), millisecond resolution."""
    when = EPOCH + _dt.timedelta(seconds=round(t_s * 1000.0) / 1000.0)
    ms = when.microsecond // 1000
    return frame(TYPE_TIME, struct.pack("<BBBBBBH", when.year - 2000, when.month, when.day, when.hour, when.minute,
                                        when.second, ms))


def _valid_at(buf: bytes, k: int, n: int) -> bool | None:
    """Whether a valid frame starts at ``k`` (None: not enough bytes yet to tell)."""
    if k >= n:
        return None
    if buf[k] != HEADER:
        return False
    if k + 1 >= n:
        return None
    if buf[k + 1] not in KNOWN_TYPES:
        return False
    if k + FRAME_BYTES > n:
        return None
    return sum(buf[k : k + 10]) & 0xFF == buf[k + 10]


def _overlap_verdict(buf: bytes, i: int, n: int) -> int | None:
    """For a checksum-valid frame at ``i``: ``i`` to accept it, ``j > i`` to resync at a rival frame start ``j``
    inside it, None when more bytes are needed to decide.

    A random 11-byte window passes the 8-bit checksum 1 time in 256, e.g. a truncated frame followed by the
    start of a real one. Real frames come back to back, so a rival valid frame at ``j`` inside this one wins
    if a valid frame follows it (at ``j + 11``) and none follows this one (at ``i + 11``). Rivals are rare
    (a 0x55 and a type byte inside the data), so this almost never delays a frame."""
    for j in range(i + 1, i + FRAME_BYTES):
        if buf[j] != HEADER:
            continue
        rival = _valid_at(buf, j, n)
        if rival is None:
            return None
        if not rival:
            continue
        after_i = _valid_at(buf, i + FRAME_BYTES, n)
        after_j = _valid_at(buf, j + FRAME_BYTES, n)
        if after_i is None or after_j is None:
            return None
        if after_j and not after_i:
            return j
    return i


class WitMotionDecoder(Decoder):
    """Decoder of WitMotion 0x55 frames. ``mounting``: see :func:`imu.mounting.mounting_matrix`."""

    name = "witmotion"

    def __init__(self, mounting: str | NDArray[np.float64] = "flu", accel_range_g: float = DEFAULT_ACCEL_RANGE_G,
                 gyro_range_dps: float = DEFAULT_GYRO_RANGE_DPS) -> None:
        self.R_bs = mounting_matrix(mounting)
        self.accel_scale = accel_range_g * GRAVITY_M_S2 / 32768.0
        self.gyro_scale = math.radians(gyro_range_dps) / 32768.0
        self.counters = new_counters()
        self._buf = b""
        self._base = 0  # stream offset of self._buf[0]
        self._accel_end = -1  # stream offset just after the last 0x51 frame
        self._time_end = -1  # stream offset just after the last 0x50 frame
        self._accel: tuple[float, float, float] | None = None
        self._temp: float | None = None
        self._time: float | None = None
        self._accel_time: float | None = None
        self.last_rpy_deg: tuple[float, float, float] | None = None
        """Roll, pitch, yaw (deg, module axes) of the last 0x53 frame."""

    def feed(self, data: bytes) -> list[ImuSample]:
        out: list[ImuSample] = []
        buf = self._buf + data
        n = len(buf)
        i = 0
        c = self.counters
        while n - i >= FRAME_BYTES:
            if buf[i] != HEADER:
                j = buf.find(b"\x55", i)
                if j < 0:
                    c["garbage_bytes"] += n - i
                    i = n
                    break
                c["garbage_bytes"] += j - i
                i = j
                continue
            kind = buf[i + 1]
            if kind not in KNOWN_TYPES:
                c["garbage_bytes"] += 1
                i += 1
                continue
            if sum(buf[i : i + 10]) & 0xFF != buf[i + 10]:
                c["checksum_errors"] += 1
                c["garbage_bytes"] += 1
                i += 1
                continue
            verdict = _overlap_verdict(buf, i, n)
            if verdict is None:
                break  # a rival frame start inside this frame cannot be judged yet: wait for more bytes
            if verdict > i:
                # This frame is a checksum coincidence straddling a real frame that starts inside it.
                c["checksum_errors"] += 1
                c["garbage_bytes"] += verdict - i
                i = verdict
                continue
            sample = self._frame(kind, buf[i + 2 : i + 10], self._base + i)
            i += FRAME_BYTES
            if sample is not None:
                out.append(sample)
        rest = buf[i:]
        # Keep only a possible frame start; bytes before the first 0x55 can never begin a frame.
        j = rest.find(b"\x55")
        if j < 0:
            c["garbage_bytes"] += len(rest)
            rest = b""
        elif j > 0:
            c["garbage_bytes"] += j
            rest = rest[j:]
        self._base += n - len(rest)
        self._buf = rest
        return out

    def _frame(self, kind: int, d: bytes, at: int) -> ImuSample | None:
        """Handle one valid frame of ``kind`` with data ``d`` that starts at stream offset ``at``."""
        c = self.counters
        end = at + FRAME_BYTES
        if kind == TYPE_ACCEL:
            ax, ay, az, t = struct.unpack("<hhhh", d)
            self._accel = (ax * self.accel_scale, ay * self.accel_scale, az * self.accel_scale)
            self._temp = t / 100.0
            self._accel_time = self._time if self._time_end == at else None
            self._accel_end = end
            c["frames_ok"] += 1
            return None
        if kind == TYPE_GYRO:
            wx, wy, wz, _v = struct.unpack("<hhhh", d)
            c["frames_ok"] += 1
            if self._accel is None or self._accel_end != at:
                return None
            sample = ImuSample(
                t_s=self._accel_time,
                gyro_rad_s=to_body(self.R_bs, [wx * self.gyro_scale, wy * self.gyro_scale, wz * self.gyro_scale]),
                accel_m_s2=to_body(self.R_bs, list(self._accel)),
                temp_c=self._temp,
            )
            self._accel = None
            return sample
        if kind == TYPE_ANGLE:
            r, p, y, _ver = struct.unpack("<hhhH", d)
            self.last_rpy_deg = (r / 32768.0 * 180.0, p / 32768.0 * 180.0, y / 32768.0 * 180.0)
            c["frames_ok"] += 1
            return None
        if kind == TYPE_TIME:
            yy, mo, dd, hh, mi, ss, ms = struct.unpack("<BBBBBBH", d)
            try:
                when = _dt.datetime(2000 + yy, mo, dd, hh, mi, ss, ms * 1000, tzinfo=_dt.UTC)
            except ValueError:
                c["parse_errors"] += 1
                return None
            self._time = (when - EPOCH).total_seconds()
            self._time_end = end
            c["frames_ok"] += 1
            return None
        c["unsupported_messages"] += 1
        return None
