"""Serial path: every driver through a real pty and loop://, device loss + reopen, and `rig imu emulate` end to end."""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from fusion.conventions import GRAVITY_M_S2
from fusion.errors import RigInputError
from imu.protocols import PROTOCOL_NAMES
from imu.protocols.csvline import encode_csvline
from imu.protocols.vectornav import encode_vnimu, encode_vnymr
from imu.protocols.witmotion import encode_accel, encode_angle, encode_gyro, encode_time
from services.io.serial_imu import SerialImuSource, SerialSample

RIG = str(Path(sys.executable).with_name("rig"))
N_FRAMES = 200
READ_DEADLINE_S = 5.0
WRITE_CHUNK_BYTES = 512
"""Bytes per write into the pty / loop:// (both buffer ~4 KB; the reader drains between writes)."""
DRAIN_TIMEOUT_S = 0.02
EPOCH_FLOAT_RESOLUTION_S = 5e-7
"""Two float64 ulps of a Unix-epoch time in seconds (2.4e-7 s near 1.8e9 s)."""
EMULATE_RATE_HZ = 200.0
EMULATE_READ_S = 1.5
SIGTERM_EXIT_S = 10.0
"""The emulator must exit this soon after SIGTERM (it takes ≈ 0.2 s)."""
RATE_REL_TOL = 0.35
"""Samples per second received vs emulated (2 shared cores: start-up and scheduling jitter)."""
WIT_ACCEL_LSB = 16 * GRAVITY_M_S2 / 32768
EMULATE_URL_SAMPLES = 100
EMULATE_URL_DEADLINE_S = 15.0
"""Emulator start-up (a Python process with numpy/scipy on 2 shared cores) plus half a second of samples."""


def _frames(protocol: str, n: int, t0_us: int = 0) -> tuple[bytes, list[tuple[float, float, float]]]:
    """n frames in sensor axes for mounting 'frd', and the gyro each should decode to."""
    chunks, gyros = [], []
    for k in range(n):
        g = (0.001 * k, -0.002, 0.25)
        a = (0.1, -0.2, -GRAVITY_M_S2)
        if protocol == "csvline":
            chunks.append(encode_csvline(t0_us + 2500 * k, g, a, 25.0))
        elif protocol == "vectornav":
            if k % 2:
                chunks.append(encode_vnimu((0.2, 0.0, 0.4), a, g, 25.0, 101.3, "crc16"))
            else:
                chunks.append(encode_vnymr((0.0, 0.0, 0.0), (0.2, 0.0, 0.4), a, g, "xor"))
        else:
            chunks.append(encode_time(1.7e9 + 0.0025 * k) + encode_accel(a) + encode_gyro(g) + encode_angle((0, 0, 0)))
        gyros.append(g)
    return b"".join(chunks), gyros


def _read_n(src: SerialImuSource, n: int, deadline_s: float = READ_DEADLINE_S) -> list[SerialSample]:
    out: list[SerialSample] = []
    t_end = time.monotonic() + deadline_s
    while len(out) < n and time.monotonic() < t_end:
        out.extend(src.read(0.1))
    return out


def _drain(src: SerialImuSource) -> list[SerialSample]:
    """Everything decodable that has arrived (reads until a short read returns nothing)."""
    out: list[SerialSample] = []
    while batch := src.read(DRAIN_TIMEOUT_S):
        out.extend(batch)
    return out


def _check(protocol: str, got: list[SerialSample], gyros: list[tuple[float, float, float]]) -> None:
    assert len(got) == len(gyros)
    tol = 1.1e-3 if protocol == "witmotion" else 1e-6
    assert np.allclose([s.gyro_rad_s for s in got], gyros, atol=tol)
    assert np.allclose([s.accel_m_s2 for s in got], [(0.1, -0.2, -GRAVITY_M_S2)] * len(got), atol=5e-3)
    t = np.array([s.t_s for s in got])
    assert np.all(np.diff(t) > 0)
    assert abs(t[-1] - time.time()) < 60 or protocol == "witmotion"  # host-clock based for csvline / vectornav
    t_s, gyro, accel, temp = got[0]  # tuple-style unpacking for callers that want it
    assert gyro == got[0].gyro_rad_s and t_s == got[0].t_s and accel == got[0].accel_m_s2 and temp == got[0].temp_c


@pytest.fixture
def pty_pair() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        yield master, os.ttyname(slave)
    finally:
        for fd in (master, slave):
            with contextlib.suppress(OSError):
                os.close(fd)


@pytest.mark.parametrize("protocol", PROTOCOL_NAMES)
def test_driver_through_a_pty(protocol: str, pty_pair: tuple[int, str]) -> None:
    master, path = pty_pair
    data, gyros = _frames(protocol, N_FRAMES)
    with SerialImuSource(path, protocol, mounting="frd") as src:
        assert src.connected
        os.write(master, b"\x00\xffjunk\n" + data[:1000])
        got = _read_n(src, 5)
        # The rest in small writes, as a UART delivers it, read as it comes: the pty buffer holds only ~4 KB, a
        # writer that runs ahead of the reader blocks (as a real UART would overrun).
        for i in range(1000, len(data), WRITE_CHUNK_BYTES):
            os.write(master, data[i : i + WRITE_CHUNK_BYTES])
            got += _drain(src)
        got += _read_n(src, N_FRAMES - len(got))
        _check(protocol, got, gyros)
        c = src.counters()
        assert c["frames_ok"] >= N_FRAMES and c["garbage_bytes"] > 0 and c["bytes_read"] == len(data) + 7


@pytest.mark.parametrize("protocol", PROTOCOL_NAMES)
def test_driver_through_loop_url(protocol: str) -> None:
    data, gyros = _frames(protocol, N_FRAMES)
    with SerialImuSource("loop://", protocol, mounting="frd") as src:
        got: list[SerialSample] = []
        for i in range(0, len(data), WRITE_CHUNK_BYTES):  # loop:// queues at most 4096 bytes: read as we write
            assert src.send(data[i : i + WRITE_CHUNK_BYTES])
            got += _drain(src)
        got += _read_n(src, N_FRAMES - len(got))
        _check(protocol, got, gyros)
        assert src.counters["checksum_errors"] == 0


def test_sensor_time_is_mapped_onto_the_host_clock() -> None:
    data, _ = _frames("csvline", 50, t0_us=10_000_000)
    with SerialImuSource("loop://", "csvline") as src:
        src.send(data)
        got = _read_n(src, 50)
    sensor = np.array([s.sensor_t_s for s in got])
    t = np.array([s.t_s for s in got])
    assert np.allclose(np.diff(t), np.diff(sensor), atol=EPOCH_FLOAT_RESOLUTION_S)  # sensor spacing kept
    assert abs(t[-1] - time.time()) < 5.0  # on the host clock


def test_vanished_device_is_reopened_with_backoff(tmp_path: Path) -> None:
    link = tmp_path / "imu"
    m1, s1 = os.openpty()
    tty.setraw(s1)
    os.symlink(os.ttyname(s1), link)
    src = SerialImuSource(str(link), "csvline", backoff_initial_s=0.05, backoff_max_s=0.2)
    m2 = s2 = -1
    try:
        os.write(m1, _frames("csvline", 10)[0])
        assert len(_read_n(src, 10)) == 10
        os.close(m1)
        os.close(s1)  # the device vanishes: reads fail, reopen attempts fail
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            assert src.read(0.1) == []
        c = src.counters()
        assert c["disconnects"] == 1 and c["open_failures"] >= 3 and not c["connected"]
        assert src.last_error
        # The device comes back (new pty behind the same path).
        m2, s2 = os.openpty()
        tty.setraw(s2)
        link.unlink()
        os.symlink(os.ttyname(s2), link)
        got: list[SerialSample] = []
        t_end = time.monotonic() + READ_DEADLINE_S
        while not got and time.monotonic() < t_end:
            if src.connected:
                os.write(m2, _frames("csvline", 5, t0_us=10**6)[0])
            got = src.read(0.1)
        assert got, "no samples after the device came back"
        assert src.counters["reopens"] == 1
    finally:
        src.close()
        for fd in (m2, s2):
            if fd >= 0:
                os.close(fd)


def test_bad_url_and_protocol_are_input_errors() -> None:
    with pytest.raises(RigInputError, match="bogus"):
        SerialImuSource("bogus://x", "csvline")
    with pytest.raises(RigInputError, match="unknown IMU protocol"):
        SerialImuSource("loop://", "nmea")
    # A missing device is not an error at construction: it is retried.
    with SerialImuSource("/dev/does-not-exist", "csvline", backoff_initial_s=0.01) as src:
        assert src.read(0.05) == [] and src.counters["open_failures"] >= 1


def _emulate(args: list[str]) -> tuple[subprocess.Popen[str], str]:
    # PYTHONFAULTHANDLER: if it ever ignores SIGTERM, SIGABRT makes it print where it is stuck (_terminate).
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
    proc = subprocess.Popen([RIG, "imu", "emulate", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    assert proc.stdout is not None
    path = proc.stdout.readline().strip()
    if not path:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"rig imu emulate printed no path: {err}")
    return proc, path


def _terminate(proc: subprocess.Popen[str]) -> str:
    """SIGTERM the emulator, as Ctrl-C would; its stderr. Failing to exit within 10 s fails with its stacks."""
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=SIGTERM_EXIT_S)[1]
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        err = proc.communicate()[1]
        pytest.fail(f"rig imu emulate ignored SIGTERM for {SIGTERM_EXIT_S} s; its stacks on SIGABRT:\n{err}")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("protocol", "extra"),
    [
        ("csvline", ["--preset", "mpu6050"]),
        ("vectornav", ["--preset", "ideal", "--message", "VNYMR", "--checksum", "crc16"]),
        ("witmotion", ["--preset", "ideal", "--corrupt", "0.05"]),
    ],
)
def test_rig_imu_emulate_end_to_end_through_a_pty(protocol: str, extra: list[str]) -> None:
    proc, path = _emulate(["--protocol", protocol, "--rate", str(EMULATE_RATE_HZ), "--duration", "30", *extra])
    try:
        assert path.startswith("/dev/")
        with SerialImuSource(path, protocol) as src:  # the protocol's default mounting undoes the emulator's
            _read_n(src, 20)  # settle: skip whatever queued before we opened
            t0 = time.monotonic()
            got: list[SerialSample] = []
            while time.monotonic() - t0 < EMULATE_READ_S:
                got.extend(src.read(0.1))
            elapsed = time.monotonic() - t0
            c = src.counters()
    finally:
        err = _terminate(proc)
    assert proc.returncode == 0, err
    assert "sent" in err
    assert len(got) / elapsed == pytest.approx(EMULATE_RATE_HZ, rel=RATE_REL_TOL)
    accel = np.array([s.accel_m_s2 for s in got])
    gyro = np.array([s.gyro_rad_s for s in got])
    if protocol == "csvline":  # a real MEMS preset: level ±(bias, misalignment), gyro ≈ bias
        assert np.allclose(accel.mean(axis=0), [0, 0, -GRAVITY_M_S2], atol=1.0)
        assert np.all(np.abs(gyro.mean(axis=0)) < 0.5)
    else:  # ideal sensor at rest: exact up to the wire format's resolution, and body FRD after the mounting
        assert np.allclose(accel, [0, 0, -GRAVITY_M_S2], atol=WIT_ACCEL_LSB)
        assert np.allclose(gyro, 0.0, atol=1e-6)
    if protocol == "witmotion":
        assert c["checksum_errors"] > 0 and c["garbage_bytes"] > 0  # --corrupt at work, and survived


class _NullModem:
    """A software null-modem between two TCP listeners: bytes from the first client (the emulator, through
    pyserial's ``socket://`` URL) go to the second (the reader, also ``socket://``)."""

    def __init__(self) -> None:
        self.listeners = [socket.create_server(("127.0.0.1", 0)) for _ in range(2)]
        self.urls = [f"socket://127.0.0.1:{sock.getsockname()[1]}" for sock in self.listeners]
        self.relayed = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        conns: list[socket.socket | None] = [None, None]
        pending = bytearray()
        try:
            while not self._stop.is_set():
                waiting = [s for s, c in zip(self.listeners, conns, strict=True) if c is None]
                readable = waiting + ([conns[0]] if conns[0] is not None else [])
                ready, _, _ = select.select(readable, [], [], 0.05)
                for sock in ready:
                    if sock in self.listeners:
                        conns[self.listeners.index(sock)] = sock.accept()[0]
                    else:
                        data = sock.recv(65536)
                        if not data:
                            return
                        pending += data
                if conns[1] is not None and pending:
                    conns[1].sendall(pending)
                    self.relayed += len(pending)
                    pending.clear()
        finally:
            for c in conns:
                if c is not None:
                    c.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for sock in self.listeners:
            sock.close()


@pytest.mark.slow
@pytest.mark.parametrize("protocol", PROTOCOL_NAMES)
def test_rig_imu_emulate_into_a_serial_url(protocol: str) -> None:
    # Emulator process → pyserial socket:// URL → null-modem → SerialImuSource on another socket:// URL.
    modem = _NullModem()
    try:
        with SerialImuSource(modem.urls[1], protocol) as src:
            proc, path = _emulate(["--protocol", protocol, "--port", modem.urls[0], "--preset", "ideal",
                                   "--rate", str(EMULATE_RATE_HZ), "--duration", "30"])
            try:
                assert path == modem.urls[0]
                got = _read_n(src, EMULATE_URL_SAMPLES, deadline_s=EMULATE_URL_DEADLINE_S)
            finally:
                err = _terminate(proc)
            c = src.counters()
    finally:
        modem.close()
    assert proc.returncode == 0, err
    assert len(got) >= EMULATE_URL_SAMPLES, c
    accel = np.array([s.accel_m_s2 for s in got])
    assert np.allclose(accel, [0, 0, -GRAVITY_M_S2], atol=WIT_ACCEL_LSB)  # ideal IMU at rest, body FRD
    assert np.allclose([s.gyro_rad_s for s in got], 0.0, atol=1e-6)
    assert c["checksum_errors"] == 0 and modem.relayed > 0
