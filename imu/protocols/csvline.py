"""Plain CSV line protocol for Arduino-class boards (decoder and encoder).

One sample per line, ASCII::

    t_us,gx,gy,gz,ax,ay,az[,temp_c][*XX]\\n

* ``t_us`` — sensor clock, unsigned integer microseconds (e.g. Arduino ``micros()``); a 32-bit wrap-around
  (every 71.6 min) is unwrapped; any other backward jump counts as a clock reset and restarts the time base.
* ``gx, gy, gz`` — angular rate, rad/s; ``ax, ay, az`` — specific force, m/s² (level at rest, z down:
  ``az = -9.80665``), in the board's axes (the reader's mounting setting maps them to body FRD).
* ``temp_c`` — optional temperature, °C.
* ``*XX`` — optional checksum: two hex digits, XOR of every byte before ``*`` (as NMEA). A decoder with
  ``require_checksum=True`` rejects lines without it.
* Numbers are plain decimals (``-0.0123``, ``1.5e-3``); ``\\r\\n`` line ends are accepted; lines starting
  with ``#`` are comments (skipped, e.g. a boot banner); lines longer than 200 bytes are garbage.

Arduino sketch: ``Serial.print(micros()); Serial.print(','); Serial.print(gx, 6); ... Serial.println();``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from imu.mounting import mounting_matrix
from imu.protocols.base import Decoder, ImuSample, new_counters, to_body

__all__ = ["MAX_LINE_BYTES", "CsvLineDecoder", "encode_csvline", "xor_checksum"]

MAX_LINE_BYTES = 200
"""Longest accepted line (bytes, without the newline)."""
_NUMBER = re.compile(rb"^[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?$")
_UINT = re.compile(rb"^\d{1,20}$")
_HEX2 = re.compile(rb"^[0-9A-Fa-f]{2}$")
WRAP_US = 1 << 32


def xor_checksum(body: bytes) -> int:
    """8-bit XOR of ``body``."""
    c = 0
    for b in body:
        c ^= b
    return c


def encode_csvline(t_us: int, gyro_rad_s: Sequence[float], accel_m_s2: Sequence[float], temp_c: float | None = None,
                   checksum: bool = True) -> bytes:
    """One protocol line (sensor axes; rad/s, m/s², °C) with ``\\n``; ``t_us`` is taken modulo 2³²."""
    fields = [str(int(t_us) % WRAP_US)]
    fields += [f"{float(v):.7g}" for v in gyro_rad_s]
    fields += [f"{float(v):.7g}" for v in accel_m_s2]
    if temp_c is not None:
        fields.append(f"{float(temp_c):.2f}")
    body = ",".join(fields).encode("ascii")
    if checksum:
        body += b"*%02X" % xor_checksum(body)
    return body + b"\n"


class CsvLineDecoder(Decoder):
    """Decoder of the CSV line protocol. ``mounting``: see :func:`imu.mounting.mounting_matrix`."""

    name = "csvline"

    def __init__(self, mounting: str | NDArray[np.float64] = "frd", require_checksum: bool = False) -> None:
        self.R_bs = mounting_matrix(mounting)
        self.require_checksum = require_checksum
        self.counters = new_counters()
        self._buf = b""
        self._discarding = False  # inside an over-long line: drop until the next newline
        self._last_us: int | None = None
        self._wrap_us = 0

    def feed(self, data: bytes) -> list[ImuSample]:
        out: list[ImuSample] = []
        buf = self._buf + data
        start = 0
        while True:
            nl = buf.find(b"\n", start)
            if nl < 0:
                break
            line = buf[start:nl]
            start = nl + 1
            if self._discarding:
                self._discarding = False
                self.counters["garbage_bytes"] += len(line) + 1
                continue
            sample = self._line(line)
            if sample is not None:
                out.append(sample)
        rest = buf[start:]
        if len(rest) > MAX_LINE_BYTES:
            self.counters["garbage_bytes"] += len(rest)
            rest = b""
            self._discarding = True
        self._buf = rest
        return out

    def _line(self, raw: bytes) -> ImuSample | None:
        line = raw[:-1] if raw.endswith(b"\r") else raw
        if not line:
            self.counters["garbage_bytes"] += len(raw) + 1 if raw else 0
            return None
        if len(line) > MAX_LINE_BYTES or any(b < 0x20 or b > 0x7E for b in line):
            self.counters["garbage_bytes"] += len(raw) + 1
            return None
        if line.startswith(b"#"):
            self.counters["skipped_messages"] += 1
            return None
        body, star, cks = line.partition(b"*")
        if star:
            if not _HEX2.match(cks):
                self.counters["parse_errors"] += 1
                self.counters["garbage_bytes"] += len(raw) + 1
                return None
            if int(cks, 16) != xor_checksum(body):
                self.counters["checksum_errors"] += 1
                self.counters["garbage_bytes"] += len(raw) + 1
                return None
        elif self.require_checksum:
            self.counters["parse_errors"] += 1
            self.counters["garbage_bytes"] += len(raw) + 1
            return None
        fields = body.split(b",")
        if len(fields) not in (7, 8) or not _UINT.match(fields[0]) or not all(_NUMBER.match(f) for f in fields[1:]):
            self.counters["parse_errors"] += 1
            self.counters["garbage_bytes"] += len(raw) + 1
            return None
        values = [float(f) for f in fields[1:]]
        t_s = self._time_s(int(fields[0]))
        if not star:
            self.counters["unchecked_frames"] += 1
        self.counters["frames_ok"] += 1
        return ImuSample(
            t_s=t_s,
            gyro_rad_s=to_body(self.R_bs, values[0:3]),
            accel_m_s2=to_body(self.R_bs, values[3:6]),
            temp_c=values[6] if len(values) == 7 else None,
        )

    def _time_s(self, raw_us: int) -> float:
        t = raw_us + self._wrap_us
        if self._last_us is not None and t < self._last_us:
            if self._last_us - t > WRAP_US // 2 and raw_us < WRAP_US:
                self._wrap_us += WRAP_US
                t += WRAP_US
            else:
                self.counters["time_resets"] += 1
                self._wrap_us = 0
                t = raw_us
        self._last_us = t
        return t * 1e-6
