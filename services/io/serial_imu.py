"""Serial IMU reader: pyserial (``serial.serial_for_url``) + a pure protocol decoder from ``imu.protocols``.

``SerialImuSource(url, protocol, baudrate=115200, mounting=None)`` opens ``url`` (``/dev/ttyUSB0``,
``/dev/pts/N``, ``loop://``, ``socket://host:port``, ``rfc2217://...``) and ``read(timeout_s)`` returns the
samples decoded so far as :class:`SerialSample` (body FRD, rad/s, m/s²). Nothing here raises on device
trouble: garbage, partial frames and bad checksums are counted by the decoder and skipped; a device that
vanishes (unplugged, pty closed) is closed and reopened with exponential backoff (``backoff_initial_s``
doubling to ``backoff_max_s``), while ``read`` keeps returning ``[]``. Only a malformed URL or an unknown
protocol / mounting raises :class:`fusion.errors.RigInputError` at construction.

Timestamps (``t_s`` on the ``clock``, default ``time.time``, so ``t_ns`` is Unix-epoch nanoseconds):

* protocols with sensor time (csvline ``t_us``, WitMotion 0x50): ``t_s = sensor_t + offset``, where the
  offset is the smallest (host receive − sensor) seen, allowed to creep up by ``CLOCK_DRIFT_ALLOWANCE``
  (sensor clocks up to 200 ppm slow), and re-anchored (counter ``time_resyncs``) when a sample arrives more
  than ``RESYNC_THRESHOLD_S`` later than the mapping predicts (sensor reset).
* protocols without (VectorNav ASCII): host receive time; the k samples of one read are spread back from the
  read time at the measured mean sample interval. Times are forced strictly increasing.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
import serial
from numpy.typing import NDArray

from fusion.errors import RigInputError
from imu.protocols import PROTOCOL_NAMES, ImuSample, make_decoder

__all__ = [
    "BACKOFF_INITIAL_S",
    "BACKOFF_MAX_S",
    "CLOCK_DRIFT_ALLOWANCE",
    "RESYNC_THRESHOLD_S",
    "Counters",
    "SerialImuSource",
    "SerialSample",
    "open_serial_imu",
]

BACKOFF_INITIAL_S = 0.1
"""First reopen delay after a device vanished (s); doubles per failed attempt."""
BACKOFF_MAX_S = 5.0
"""Longest reopen delay (s)."""
CLOCK_DRIFT_ALLOWANCE = 2e-4
"""The sensor→host offset may grow this much per second of sensor time (a slow sensor clock)."""
RESYNC_THRESHOLD_S = 0.5
"""A sample later than this relative to the sensor→host mapping re-anchors it (sensor clock reset)."""
READ_CHUNK_BYTES = 4096
MIN_STEP_S = 1e-6
"""Output times are strictly increasing by at least this (s)."""


@dataclass(frozen=True)
class SerialSample:
    """One IMU sample from a serial device. Iterating yields ``(t_s, gyro_rad_s, accel_m_s2, temp_c)``."""

    t_s: float
    """Sample time on the source's clock (default Unix epoch), s."""
    gyro_rad_s: tuple[float, float, float]
    """Body FRD angular rate, rad/s."""
    accel_m_s2: tuple[float, float, float]
    """Body FRD specific force, m/s²."""
    temp_c: float | None
    """Sensor temperature, °C, if the protocol sends it."""
    sensor_t_s: float | None
    """Raw sensor time, s (None if the protocol has none)."""
    host_t_s: float
    """Host receive time of the bytes that completed this sample (clock of the source), s."""

    @property
    def t_ns(self) -> int:
        """``t_s`` as integer nanoseconds."""
        return round(self.t_s * 1e9)

    def __iter__(self) -> Iterator[Any]:
        return iter((self.t_s, self.gyro_rad_s, self.accel_m_s2, self.temp_c))


class Counters(dict[str, Any]):
    """The source's counters (a dict); calling it returns a plain-dict snapshot (``source.counters()``)."""

    def __call__(self) -> dict[str, Any]:
        return dict(self)


class SerialImuSource:
    """An IMU on a serial URL. See the module docstring. Context manager (``close()`` on exit)."""

    def __init__(
        self,
        url: str,
        protocol: str,
        baudrate: int = 115_200,
        mounting: str | NDArray[np.float64] | None = None,
        *,
        clock: Callable[[], float] = time.time,
        backoff_initial_s: float = BACKOFF_INITIAL_S,
        backoff_max_s: float = BACKOFF_MAX_S,
    ) -> None:
        if protocol not in PROTOCOL_NAMES:
            raise RigInputError(f"unknown IMU protocol {protocol!r}; choose one of {', '.join(PROTOCOL_NAMES)}")
        if not (isinstance(baudrate, int) and baudrate > 0):
            raise RigInputError(f"serial baudrate must be a positive integer, got {baudrate!r}")
        if not isinstance(url, str) or not url:
            raise RigInputError(f"serial URL must be a non-empty string, got {url!r}")
        self.url = url
        self.protocol = protocol
        self.baudrate = baudrate
        self.decoder = make_decoder(protocol, mounting)
        self._clock = clock
        self._backoff_initial = backoff_initial_s
        self._backoff_max = backoff_max_s
        self._backoff = backoff_initial_s
        self._next_open = 0.0  # monotonic time of the next open attempt
        self._port: Any = None
        self._ever_opened = False
        self._closed = False
        self.last_error: str | None = None
        self._offset: float | None = None
        self._last_sensor_t: float | None = None
        self._last_t: float | None = None
        self._last_read_t: float | None = None
        self._dt_est: float | None = None
        self._own = Counters(
            bytes_read=0, samples=0, opens=0, reopens=0, open_failures=0, disconnects=0, time_resyncs=0,
            connected=False,
        )
        self._try_open(first=True)

    # --- connection -------------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """True while the port is open."""
        return self._port is not None

    @property
    def retry_in_s(self) -> float:
        """Seconds until the next attempt to (re)open the port (0 while connected)."""
        return 0.0 if self._port is not None else max(0.0, self._next_open - time.monotonic())

    @property
    def counters(self) -> Counters:
        """Decoder counters (frames_ok, checksum_errors, garbage_bytes, ...) plus bytes_read, samples, opens,
        reopens, open_failures, disconnects, time_resyncs, connected."""
        out = Counters(self.decoder.counters)
        out.update(self._own)
        out["connected"] = self.connected
        return out

    def _try_open(self, first: bool = False) -> None:
        try:
            port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.0)
        except ValueError as exc:
            # serial_for_url raises ValueError for an unknown URL scheme / bad parameters: user input.
            if first:
                raise RigInputError(f"serial port {self.url!r}: {exc}") from None
            self._schedule_reopen(str(exc))
            return
        except Exception as exc:  # device absent / busy / permission: retry later, never crash
            self._own["open_failures"] += 1
            self._schedule_reopen(f"{type(exc).__name__}: {exc}")
            return
        self._port = port
        self._own["opens"] += 1
        if self._ever_opened:
            self._own["reopens"] += 1
        self._ever_opened = True
        self._backoff = self._backoff_initial
        self.last_error = None

    def _schedule_reopen(self, reason: str) -> None:
        self.last_error = reason
        self._next_open = time.monotonic() + self._backoff
        self._backoff = min(self._backoff_max, 2.0 * self._backoff)

    def _lost(self, exc: BaseException) -> None:
        self._own["disconnects"] += 1
        port, self._port = self._port, None
        with contextlib.suppress(Exception):
            port.close()
        self._schedule_reopen(f"{type(exc).__name__}: {exc}")

    # --- reading ----------------------------------------------------------------------------------------

    def read(self, timeout_s: float = 0.1) -> list[SerialSample]:
        """Samples decoded within ``timeout_s`` (returns as soon as at least one is complete); never raises."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while not self._closed:
            now = time.monotonic()
            remaining = deadline - now
            if self._port is None:
                if now >= self._next_open:
                    self._try_open()
                    continue
                wait = min(remaining, self._next_open - now)
                if wait <= 0:
                    return []
                time.sleep(wait)
                continue
            try:
                waiting = self._port.in_waiting
                if waiting:
                    data = self._port.read(min(waiting, READ_CHUNK_BYTES))
                elif remaining <= 0:
                    return []
                else:
                    self._port.timeout = min(remaining, 0.05)
                    data = self._port.read(1)
            except Exception as exc:  # pyserial / OS / termios error = the device went away
                self._lost(exc)
                continue
            if data:
                samples = self._decode(data)
                if samples:
                    return samples
            elif remaining <= 0:
                return []
        return []

    def _decode(self, data: bytes) -> list[SerialSample]:
        host_t = self._clock()
        self._own["bytes_read"] += len(data)
        decoded = self.decoder.feed(data)
        if not decoded:
            return []
        self._own["samples"] += len(decoded)
        offsets = self._sensor_offsets(decoded, host_t)
        n = len(decoded)
        out = [self._stamp(s, host_t, n - 1 - j, off) for j, (s, off) in enumerate(zip(decoded, offsets, strict=True))]
        if self._last_read_t is not None:
            dt = (host_t - self._last_read_t) / len(decoded)
            self._dt_est = dt if self._dt_est is None else 0.9 * self._dt_est + 0.1 * dt
        self._last_read_t = host_t
        return out

    def _sensor_offsets(self, decoded: list[ImuSample], host_t: float) -> list[float | None]:
        """Sensor → host offset (s) for each sample of one read (None: no sensor time).

        The samples of one read all arrive at ``host_t``; the last one bounds the offset tightest, so every
        sample of a segment (samples between clock resyncs) gets the offset reached at the segment's end: the
        sensor spacing within a read is kept exactly."""
        segment: list[int | None] = []  # per sample: index of its resync segment
        ends: list[float] = []  # per segment: the offset at its last sample
        for s in decoded:
            if s.t_s is None:
                segment.append(None)
                continue
            candidate = host_t - s.t_s
            if self._offset is None or self._last_sensor_t is None:
                self._offset, resync = candidate, True
            else:
                resync = self._advance_offset(s.t_s, candidate)
            if resync or not ends:
                ends.append(self._offset)
            else:
                ends[-1] = self._offset
            self._last_sensor_t = s.t_s
            segment.append(len(ends) - 1)
        return [None if k is None else ends[k] for k in segment]

    def _advance_offset(self, sensor_t: float, candidate: float) -> bool:
        """Update the offset with one sample's ``candidate`` (host − sensor); True if it re-anchored."""
        assert self._offset is not None
        assert self._last_sensor_t is not None
        crept = self._offset + CLOCK_DRIFT_ALLOWANCE * max(0.0, sensor_t - self._last_sensor_t)
        if candidate - crept > RESYNC_THRESHOLD_S or sensor_t < self._last_sensor_t:
            self._own["time_resyncs"] += 1
            self._offset = candidate
            return True
        self._offset = min(crept, candidate)
        return False

    def _stamp(self, s: ImuSample, host_t: float, back: int, offset: float | None) -> SerialSample:
        t = host_t - back * (self._dt_est or 0.0) if s.t_s is None or offset is None else s.t_s + offset
        if self._last_t is not None and t <= self._last_t:
            t = self._last_t + MIN_STEP_S
        self._last_t = t
        return SerialSample(t_s=t, gyro_rad_s=s.gyro_rad_s, accel_m_s2=s.accel_m_s2, temp_c=s.temp_c,
                            sensor_t_s=s.t_s, host_t_s=host_t)

    def send(self, data: bytes) -> bool:
        """Write ``data`` to the device (e.g. a VectorNav ``$VNWRG`` command); False if not connected / failed."""
        if self._port is None:
            return False
        try:
            self._port.write(data)
            self._port.flush()
        except Exception as exc:  # the device went away
            self._lost(exc)
            return False
        return True

    def close(self) -> None:
        """Close the port (idempotent); ``read`` returns ``[]`` afterwards."""
        self._closed = True
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()

    def __enter__(self) -> SerialImuSource:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def open_serial_imu(url: str, protocol: str = "csvline", baud: int = 115_200,
                    mounting: str | NDArray[np.float64] | None = None) -> SerialImuSource:
    """Convenience constructor used by the ``imu`` service (``[services.imu] port/protocol/baud``)."""
    return SerialImuSource(url, protocol, baudrate=baud, mounting=mounting)
