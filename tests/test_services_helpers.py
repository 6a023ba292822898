"""Shared helpers for the services tests: free ports, a real router process, child processes."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RIG = [sys.executable, "-c", "from services.cli import main; main()"]
ROUTER_START_TIMEOUT_S = 20.0


def free_port() -> int:
    """A free TCP port from a random high range (other engineers' tests run concurrently)."""
    for _ in range(100):
        port = random.randint(21000, 59000)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port found")


def wait_port(port: int, timeout_s: float = ROUTER_START_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listening on port {port} after {timeout_s} s")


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
    proc = spawn(["router", "--listen", endpoint], tmp_path / "router.log")
    try:
        wait_port(port)
        yield endpoint
    finally:
        stop(proc)
