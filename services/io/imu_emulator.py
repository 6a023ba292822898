"""IMU emulator: a simulated IMU streamed in a real protocol's framing into a pty or a serial URL.

``rig imu emulate --protocol NAME`` runs :func:`run_emulator`. With no ``--port`` it creates a
pseudo-terminal, prints its path (``/dev/pts/N``) on stdout and writes to it, so that ``SerialImuSource`` (or
any serial program) can read it as if it were a USB-serial IMU. The pty's slave side is held open and put in
raw mode; bytes nobody reads are dropped when the pty buffer is full (like a UART), counted as
``bytes_dropped``.

Per sample (body FRD from :class:`imu.simulator.ImuSimulator`, turned into the sensor's axes with the inverse
mounting ``R_bsᵀ``):

* ``csvline``  — ``t_us,gx,gy,gz,ax,ay,az,temp*XX`` (sensor time = simulation time).
* ``vectornav`` — ``$VNIMU`` (default) or ``$VNYMR`` with the truth attitude (body Euler, deg) and an earth
  field of (0.20, 0.00, 0.45) gauss NED rotated into the body; checksum "xor", "crc16" or "none".
* ``witmotion`` — 0x50 time (wall-clock start + simulation time), 0x51 accel, 0x52 gyro, 0x53 angle frames.

``corrupt_fraction`` > 0 flips a random byte in that fraction of messages and inserts random garbage
between some, to show the decoders' counters at work.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import euler_from_quaternion, matrix_from_quaternion
from fusion.errors import RigInputError
from fusion.formats import ImuTable
from fusion.motion import Scenario, make_scenario
from imu.mounting import mounting_matrix
from imu.presets import get_preset
from imu.protocols import DEFAULT_MOUNTING, PROTOCOL_NAMES
from imu.protocols.csvline import encode_csvline
from imu.protocols.vectornav import encode_vnimu, encode_vnymr
from imu.protocols.witmotion import encode_accel, encode_angle, encode_gyro, encode_time
from imu.simulator import ImuSimulator
from services.runtime.stopflag import StopFlag

__all__ = ["EARTH_FIELD_E_GAUSS", "EmulatorSettings", "encode_table", "open_target", "run_emulator"]

EARTH_FIELD_E_GAUSS = np.array([0.20, 0.0, 0.45])
"""Magnetic field for VectorNav messages, NED, gauss."""
VN_MESSAGES = ("VNIMU", "VNYMR")
VN_CHECKSUMS = ("xor", "crc16", "none")
SEND_PERIOD_S = 0.005
"""Real-time pacing granularity (s): samples due within this window are written together."""


@dataclass(frozen=True)
class EmulatorSettings:
    """What to emulate and how to frame it."""

    protocol: str = "csvline"
    preset: str = "mpu6050"
    rate_hz: float = 100.0
    scenario: str = "static"
    seed: int = 1
    duration_s: float | None = None
    """Stop after this much simulated time (s); None = until stopped."""
    mounting: str | None = None
    """Sensor mounting (see imu.mounting); None = the protocol's usual axes."""
    vn_message: str = "VNIMU"
    checksum: str = "xor"
    """VectorNav checksum: xor, crc16, none. csvline: anything but "none" adds ``*XX``."""
    realtime: bool = True
    """Pace samples on the wall clock; False = as fast as the port accepts."""
    corrupt_fraction: float = 0.0
    """Fraction of messages with a flipped byte (plus garbage bursts), 0..1."""

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOL_NAMES:
            raise RigInputError(f"--protocol {self.protocol!r}: choose one of {', '.join(PROTOCOL_NAMES)}")
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 5000):
            raise RigInputError(f"--rate {self.rate_hz!r}: expected 0 < rate ≤ 5000 Hz")
        if self.duration_s is not None and not (self.duration_s > 0):
            raise RigInputError(f"--duration {self.duration_s!r}: expected > 0 s")
        if self.vn_message not in VN_MESSAGES:
            raise RigInputError(f"--message {self.vn_message!r}: choose one of {', '.join(VN_MESSAGES)}")
        if self.checksum not in VN_CHECKSUMS:
            raise RigInputError(f"--checksum {self.checksum!r}: choose one of {', '.join(VN_CHECKSUMS)}")
        if not (0.0 <= self.corrupt_fraction <= 1.0):
            raise RigInputError(f"--corrupt {self.corrupt_fraction!r}: expected a fraction in [0, 1]")


def encode_table(table: ImuTable, settings: EmulatorSettings, R_bs: NDArray[np.float64], scenario: Scenario,
                 epoch_start_s: float = 0.0) -> list[bytes]:
    """One protocol message group per sample of ``table`` (body FRD → sensor axes by ``R_bsᵀ``)."""
    if len(table) == 0:
        return []
    R_sb = R_bs.T
    gyro_s = table.gyro_rad_s @ R_sb.T
    accel_s = table.accel_m_s2 @ R_sb.T
    temp = table.temp_c if table.temp_c is not None else np.full(len(table), 25.0)
    out: list[bytes] = []
    p = settings.protocol
    if p == "csvline":
        ck = settings.checksum != "none"
        for t, g, a, tc in zip(table.t_s.tolist(), gyro_s.tolist(), accel_s.tolist(), temp.tolist(), strict=True):
            out.append(encode_csvline(round(t * 1e6), g, a, tc, checksum=ck))
        return out
    truth = scenario.sample(table.t_s)
    euler_deg = np.degrees(euler_from_quaternion(truth.q_eb))
    if p == "vectornav":
        mag_b = np.einsum("nji,j->ni", matrix_from_quaternion(truth.q_eb), EARTH_FIELD_E_GAUSS)
        mag_s = mag_b @ R_sb.T
        for i in range(len(table)):
            if settings.vn_message == "VNIMU":
                out.append(encode_vnimu(mag_s[i], accel_s[i], gyro_s[i], float(temp[i]), 101.325, settings.checksum))
            else:
                ypr = (euler_deg[i, 2], euler_deg[i, 1], euler_deg[i, 0])
                out.append(encode_vnymr(ypr, mag_s[i], accel_s[i], gyro_s[i], settings.checksum))
        return out
    for i in range(len(table)):
        out.append(
            encode_time(epoch_start_s + float(table.t_s[i]))
            + encode_accel(accel_s[i], float(temp[i]))
            + encode_gyro(gyro_s[i])
            + encode_angle(euler_deg[i])
        )
    return out


def _corrupt(messages: list[bytes], fraction: float, rng: np.random.Generator) -> list[bytes]:
    if fraction <= 0:
        return messages
    out: list[bytes] = []
    for msg in messages:
        b = bytearray(msg)
        if rng.random() < fraction:
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        if rng.random() < fraction:
            out.append(rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes())
        out.append(bytes(b))
    return out


class _PtyTarget:
    """Master side of a fresh pty; the slave is kept open (raw) so writes never fail with EIO."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.dropped = 0

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                # Nobody reads the port: the tty buffer is full; drop the rest like a UART would.
                self.dropped += len(view)
                return
            view = view[n:]

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class _SerialTarget:
    def __init__(self, url: str, baudrate: int) -> None:
        import serial

        try:
            self.port: Any = serial.serial_for_url(url, baudrate=baudrate, timeout=0.1, write_timeout=1.0)
        except ValueError as exc:
            raise RigInputError(f"--port {url!r}: {exc}") from None
        except Exception as exc:
            raise RigInputError(f"--port {url!r}: cannot open: {exc}") from None
        self.path = url
        self.dropped = 0

    def write(self, data: bytes) -> None:
        import serial

        try:
            self.port.write(data)
        except serial.SerialTimeoutException:
            self.dropped += len(data)
        except (serial.SerialException, OSError) as exc:  # the other end went away: one clear line, exit 2
            raise RigInputError(f"--port {self.path!r}: write failed: {exc}") from None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.port.close()


def open_target(port: str | None, baudrate: int = 115_200) -> _PtyTarget | _SerialTarget:
    """A fresh pty (``port`` None) or the serial URL ``port``."""
    return _PtyTarget() if port is None else _SerialTarget(port, baudrate)


def run_emulator(
    settings: EmulatorSettings,
    target: _PtyTarget | _SerialTarget,
    stop: StopFlag | threading.Event | None = None,
    on_progress: Callable[[float, int], None] | None = None,
) -> dict[str, Any]:
    """Stream simulated samples to ``target`` until ``duration_s`` (simulated) or ``stop``; returns counters."""
    model = get_preset(settings.preset)
    mounting = settings.mounting or DEFAULT_MOUNTING[settings.protocol]
    R_bs = mounting_matrix(mounting)
    scenario = make_scenario(settings.scenario)
    sim = ImuSimulator(scenario, model, settings.rate_hz, seed=settings.seed)
    rng = np.random.default_rng(settings.seed + 7919)
    epoch_start = time.time()
    wall0 = time.monotonic()
    end_t = settings.duration_s if settings.duration_s is not None else math.inf
    sent_samples = 0
    sent_bytes = 0
    while not (stop is not None and stop.is_set()):
        sim_now = time.monotonic() - wall0 + SEND_PERIOD_S if settings.realtime else sim.next_t_s + 0.1
        until = min(sim_now, end_t)
        table = sim.next_samples(until)
        if len(table):
            msgs = _corrupt(encode_table(table, settings, R_bs, scenario, epoch_start), settings.corrupt_fraction, rng)
            data = b"".join(msgs)
            target.write(data)
            sent_samples += len(table)
            sent_bytes += len(data)
            if on_progress is not None:
                on_progress(float(table.t_s[-1]), sent_samples)
        if sim.next_t_s >= end_t:
            break
        if settings.realtime:
            delay = sim.next_t_s - (time.monotonic() - wall0)
            if delay > 0:
                if stop is not None:
                    stop.wait(min(delay, SEND_PERIOD_S * 4))
                else:
                    time.sleep(min(delay, SEND_PERIOD_S * 4))
    return {"samples": sent_samples, "bytes": sent_bytes, "bytes_dropped": target.dropped, "path": target.path}
