"""VectorNav ASCII protocol (VN-100/VN-200 family): ``$VNIMU`` and ``$VNYMR`` asynchronous outputs.

Messages are ``$<body>*<checksum>\\r\\n``; the checksum covers the bytes between ``$`` and ``*``:
two hex digits = 8-bit XOR, four hex digits = CRC16-CCITT (poly 0x1021, init 0, as VectorNav's
``calculateCRC``), the literal ``XX`` = checksum disabled on the sensor (accepted, counted as unchecked).

* ``$VNIMU,magX,magY,magZ,accelX,accelY,accelZ,gyroX,gyroY,gyroZ,temp,pressure`` — mag (gauss), accel
  (m/s²), gyro (rad/s), temperature (°C), pressure (kPa).
* ``$VNYMR,yaw,pitch,roll,magX,magY,magZ,accelX,accelY,accelZ,gyroX,gyroY,gyroZ`` — attitude (deg), mag,
  accel, gyro.
* ``$VNERR,...`` and register replies (``$VNRRG``, ``$VNWRG``, and other ``VN`` commands echoed back) are
  skipped; other async outputs (``$VNQMR``, ``$VNYPR``, ...) count as unsupported.

The VectorNav body frame is x forward, y right, z down (FRD): default mounting ``"frd"``. ASCII outputs carry
no sensor time, so samples have ``t_s = None`` (the reader stamps host receive time). Re-sync: a message
starts at the last ``$`` before its line end; everything else is garbage.
"""

from __future__ import annotations

import binascii
import re
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from imu.mounting import mounting_matrix
from imu.protocols.base import Decoder, ImuSample, new_counters, to_body
from imu.protocols.csvline import xor_checksum

__all__ = [
    "MAX_MESSAGE_BYTES",
    "VectorNavDecoder",
    "crc16_ccitt",
    "encode_vnimu",
    "encode_vnymr",
    "frame_message",
]

MAX_MESSAGE_BYTES = 256
"""Longest accepted message (``$`` to line end)."""
_NUMBER = re.compile(rb"^[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$")
_HEX = re.compile(rb"^[0-9A-Fa-f]+$")
SKIPPED_HEADERS = frozenset({b"VNERR", b"VNRRG", b"VNWRG", b"VNWNV", b"VNRFS", b"VNRST", b"VNTAR", b"VNASY",
                             b"VNKMD", b"VNSPS", b"VNSPR"})
"""Error and register/command replies (skipped)."""


def crc16_ccitt(body: bytes) -> int:
    """VectorNav's 16-bit CRC-CCITT (XMODEM: poly 0x1021, init 0) of ``body``: :func:`binascii.crc_hqx`."""
    return binascii.crc_hqx(body, 0)


def frame_message(body: bytes, checksum: str = "xor") -> bytes:
    """``$body*CK\\r\\n`` with ``checksum`` "xor" (2 hex), "crc16" (4 hex) or "none" (``XX``)."""
    if checksum == "xor":
        ck = b"%02X" % xor_checksum(body)
    elif checksum == "crc16":
        ck = b"%04X" % crc16_ccitt(body)
    elif checksum == "none":
        ck = b"XX"
    else:
        raise ValueError(f"checksum must be 'xor', 'crc16' or 'none', got {checksum!r}")
    return b"$" + body + b"*" + ck + b"\r\n"


def _fmt(values: Sequence[float], spec: str) -> bytes:
    return b",".join((format(float(v), spec)).encode("ascii") for v in values)


def encode_vnimu(mag_gauss: Sequence[float], accel_m_s2: Sequence[float], gyro_rad_s: Sequence[float],
                 temp_c: float, pressure_kpa: float, checksum: str = "xor") -> bytes:
    """A ``$VNIMU`` message (sensor axes) in VectorNav's number formats."""
    parts = [_fmt(mag_gauss, "+08.4f"), _fmt(accel_m_s2, "+08.3f"), _fmt(gyro_rad_s, "+09.6f"),
             _fmt([temp_c], "+05.1f"), _fmt([pressure_kpa], "+07.3f")]
    body = b"VNIMU," + b",".join(parts)
    return frame_message(body, checksum)


def encode_vnymr(ypr_deg: Sequence[float], mag_gauss: Sequence[float], accel_m_s2: Sequence[float],
                 gyro_rad_s: Sequence[float], checksum: str = "xor") -> bytes:
    """A ``$VNYMR`` message (yaw, pitch, roll in degrees; sensor axes)."""
    parts = [_fmt(ypr_deg, "+08.3f"), _fmt(mag_gauss, "+07.4f"), _fmt(accel_m_s2, "+07.3f"),
             _fmt(gyro_rad_s, "+010.6f")]
    body = b"VNYMR," + b",".join(parts)
    return frame_message(body, checksum)


class VectorNavDecoder(Decoder):
    """Decoder of ``$VNIMU`` / ``$VNYMR``. ``mounting``: see :func:`imu.mounting.mounting_matrix`."""

    name = "vectornav"

    def __init__(self, mounting: str | NDArray[np.float64] = "frd", require_checksum: bool = True) -> None:
        self.R_bs = mounting_matrix(mounting)
        self.require_checksum = require_checksum
        self.counters = new_counters()
        self._buf = b""
        self.last_ypr_deg: tuple[float, float, float] | None = None
        """Yaw, pitch, roll (deg) of the last ``$VNYMR``."""

    def feed(self, data: bytes) -> list[ImuSample]:
        out: list[ImuSample] = []
        buf = self._buf + data
        i = 0
        n = len(buf)
        while i < n:
            start = buf.find(b"$", i)
            if start < 0:
                self.counters["garbage_bytes"] += n - i
                i = n
                break
            self.counters["garbage_bytes"] += start - i
            nl = buf.find(b"\n", start)
            if nl < 0:
                if n - start > MAX_MESSAGE_BYTES:
                    # Too long to be a message: drop this '$' and look for the next one.
                    self.counters["garbage_bytes"] += 1
                    i = start + 1
                    continue
                i = start
                break
            nxt = buf.find(b"$", start + 1, nl)
            if nxt >= 0:
                self.counters["garbage_bytes"] += nxt - start
                i = nxt
                continue
            sample = self._message(buf[start + 1 : nl])
            i = nl + 1
            if sample is not None:
                out.append(sample)
        self._buf = buf[i:]
        return out

    def _reject(self, counter: str, raw: bytes) -> None:
        self.counters[counter] += 1
        self.counters["garbage_bytes"] += len(raw) + 2

    def _message(self, raw: bytes) -> ImuSample | None:
        line = raw[:-1] if raw.endswith(b"\r") else raw
        body, star, ck = line.rpartition(b"*")
        if not star or len(line) > MAX_MESSAGE_BYTES:
            self._reject("parse_errors", raw)
            return None
        if ck == b"XX":
            if self.require_checksum:
                self._reject("checksum_errors", raw)
                return None
            unchecked = True
        else:
            unchecked = False
            if not _HEX.match(ck) or len(ck) not in (2, 4):
                self._reject("parse_errors", raw)
                return None
            expected = xor_checksum(body) if len(ck) == 2 else crc16_ccitt(body)
            if int(ck, 16) != expected:
                self._reject("checksum_errors", raw)
                return None
        fields = body.split(b",")
        header = fields[0]
        if header in SKIPPED_HEADERS:
            self.counters["skipped_messages"] += 1
            return None
        if header not in (b"VNIMU", b"VNYMR"):
            if header.startswith(b"VN") and header.isalpha():
                self.counters["unsupported_messages"] += 1
            else:
                self._reject("parse_errors", raw)
            return None
        want = 12 if header == b"VNIMU" else 13
        if len(fields) != want or not all(_NUMBER.match(f) for f in fields[1:]):
            self._reject("parse_errors", raw)
            return None
        v = [float(f) for f in fields[1:]]
        if unchecked:
            self.counters["unchecked_frames"] += 1
        self.counters["frames_ok"] += 1
        if header == b"VNIMU":
            return ImuSample(t_s=None, gyro_rad_s=to_body(self.R_bs, v[6:9]), accel_m_s2=to_body(self.R_bs, v[3:6]),
                             temp_c=v[9])
        self.last_ypr_deg = (v[0], v[1], v[2])
        return ImuSample(t_s=None, gyro_rad_s=to_body(self.R_bs, v[9:12]), accel_m_s2=to_body(self.R_bs, v[6:9]))
