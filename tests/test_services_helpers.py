"""Shared helpers for the services tests: free ports, a real router process, child processes, and
:func:`wait_until`, the one way these tests wait (on an observable condition, never a fixed sleep)."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

ROOT = Path(__file__).resolve().parents[1]
RIG = [sys.executable, "-c", "from services.cli import main; main()"]
ROUTER_START_TIMEOUT_S = 20.0
POLL_S = 0.02
"""Interval between two looks at a condition in :func:`wait_until` (it does not delay a condition already met)."""

_T = TypeVar("_T")


def wait_until(
    predicate: Callable[[], _T], timeout_s: float, what: str, *, step: Callable[[], object] | None = None
) -> _T:
    """Wait until ``predicate()`` is truthy and return its value; fail naming ``what`` after ``timeout_s``.

    ``step`` is what to do between two looks (e.g. ``lambda: node.poll(0.05)``, which itself blocks until a
    message arrives); by default a short sleep of :data:`POLL_S`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        if step is not None:
            step()
        else:
            time.sleep(POLL_S)


def _ephemeral_low() -> int:
    """The lowest port the kernel hands out as a connection's local port (Linux: 32768 by default)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port() -> int:
    """A free TCP port from a random range below the kernel's ephemeral ports (other engineers' tests run
    concurrently). Inside the ephemeral range a port can be taken between this check and the router's bind by
    any outgoing connection, and a probe of it can connect to itself (TCP simultaneous open) and report a
    listener that is not there: CI once saw a zenoh session refused by a "listening" router that way."""
    high = max(_ephemeral_low() - 1, 11000)
    for _ in range(100):
        port = random.randint(high - 10000, high)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port found")


def _listening(port: int) -> bool:
    with socket.socket() as s:
        # a connection whose local port is the target's is the socket connected to itself, not a listener
        return s.connect_ex(("127.0.0.1", port)) == 0 and s.getsockname()[1] != port


def wait_port(port: int, timeout_s: float = ROUTER_START_TIMEOUT_S) -> None:
    """Wait until something accepts TCP connections on loopback ``port``."""
    wait_until(lambda: _listening(port), timeout_s, f"a listener on port {port}")


def try_open(conf: object) -> object | None:
    """A zenoh session on ``conf``, or None while its router is not reachable yet (for :func:`wait_until`)."""
    import zenoh

    try:
        return zenoh.open(conf)  # type: ignore[arg-type]
    except zenoh.ZError:
        return None


def wait_matched(publisher: object, timeout_s: float = 10.0, what: str = "a matching subscriber") -> None:
    """Wait until a zenoh publisher (or an :class:`~services.runtime.node.OutputPort`) has a matching
    subscriber, so that what is published next is routed."""
    def matched() -> bool:
        if hasattr(publisher, "matching_status"):
            return bool(publisher.matching_status.matching)
        return bool(publisher.matched)  # type: ignore[attr-defined]

    wait_until(matched, timeout_s, what)


def spawn(args: Sequence[str], log: Path | None = None) -> subprocess.Popen[bytes]:
    """Start ``rig ARGS...`` as a child process (stderr to ``log``)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    err = open(log, "ab") if log is not None else subprocess.DEVNULL  # noqa: SIM115  (owned by the child)
    return subprocess.Popen([*RIG, *args], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 5.0) -> int:
    """SIGTERM, wait, SIGKILL if needed; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)


@contextmanager
def router(tmp_path: Path) -> Iterator[str]:
    """A real `rig router` on a free loopback port; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "router.log"
    proc = spawn(["router", "--listen", endpoint], log)
    try:
        wait_port(port)
        if proc.poll() is not None:
            raise AssertionError(f"rig router exited ({proc.returncode}): {log.read_text()}")
        yield endpoint
    finally:
        stop(proc)


class FakeLog:
    """A service node's logger that discards everything (service logic tested without a zenoh node)."""

    def info(self, *_a: Any, **_k: Any) -> None: ...

    def warning(self, *_a: Any, **_k: Any) -> None: ...


class FakeNode:
    """The parts of :class:`services.runtime.node.Node` a service's handlers touch: log, notes, status."""

    running = True

    def __init__(self, service: str = "fusion") -> None:
        self.log = FakeLog()
        self.notes: dict[str, Any] = {}
        self.service = service
        self.status = "ok"
        self.message = ""
        self.polls = 0

    def poll(self, _timeout_s: float) -> int:
        """No inputs to dispatch; counts the calls (where a real node publishes its health when due)."""
        self.polls += 1
        return 0


class FakePub:
    """A publish port that keeps what it is given; ``through_codec`` sends each message through the wire codec
    first (a message that cannot be encoded raises)."""

    def __init__(self, through_codec: bool = False) -> None:
        self.seq = 0
        self.msgs: list[Any] = []
        self._through_codec = through_codec

    def put(self, msg: Any) -> None:
        if self._through_codec:
            from services.runtime.messages import decode, encode

            msg = decode(encode(msg), type(msg))
        self.msgs.append(msg)
        self.seq += 1
