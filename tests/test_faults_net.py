"""Fault injection, the zenoh side, with real processes: a router port in use, a second fusion for the same rig,
no router at all, a serial port that cannot be opened, a child's configuration error under `rig up`, and a
child that finished its input. Each ends with one clear line and the right exit code, or degrades visibly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from test_services_helpers import RIG, ROOT, free_port, router, spawn, stop, wait_until

from services.runtime.supervisor import ChildSpec, Supervisor
from services.runtime.zenoh_config import ZenohSettings

EXIT_TIMEOUT_S = 150.0
"""A refusing process must have exited by then (start-up of a `rig` interpreter on a loaded machine)."""
LISTEN_GIVE_UP_S = 10.0
"""`rig listen`'s router timeout (services.cli.net.LISTEN_OPEN_TIMEOUT_S)."""


def _run(args: list[str], timeout_s: float = EXIT_TIMEOUT_S, env: dict[str, str] | None = None,
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RIG, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout_s, check=False,
                          env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})))


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if "error:" in ln]


@pytest.mark.slow
def test_up_on_a_port_in_use_exits_2_and_joins_nothing(tmp_path: Path) -> None:
    with router(tmp_path) as endpoint:
        res = _run(["up", "--connect", endpoint, "--rig", "other", "--only", "fusion"])
    assert res.returncode == 2, res.stderr
    (line,) = _error_lines(res.stderr)
    assert line.startswith("rig: error: router endpoint") and "already in use" in line, line
    assert "spawned" not in res.stderr  # no child started: nothing joined the other rig's network


@pytest.mark.slow
def test_second_fusion_for_the_same_rig_is_refused(tmp_path: Path) -> None:
    with router(tmp_path) as endpoint:
        first = spawn(["service", "fusion", "--connect", endpoint, "--rig", "dup"], tmp_path / "first.log")
        try:
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as s:
                def alive() -> bool:
                    return any(r.ok is not None for r in s.liveliness().get("rig/dup/alive/fusion/*", timeout=1.0))

                wait_until(alive, EXIT_TIMEOUT_S, "the first fusion's instance token")
            res = _run(["service", "fusion", "--connect", endpoint, "--rig", "dup"], env={"RIG_INSTANCE": "second"})
            assert res.returncode == 2, res.stderr
            (line,) = _error_lines(res.stderr)
            assert "already has a fusion running" in line and "refusing to start a second one" in line, line
            assert first.poll() is None, "the first fusion must keep running"
        finally:
            assert stop(first) == 0


@pytest.mark.slow
def test_no_router_listen_times_out_naming_the_endpoint(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    res = _run(["listen", "--connect", endpoint], timeout_s=LISTEN_GIVE_UP_S + EXIT_TIMEOUT_S)
    assert res.returncode == 2, res.stderr
    assert time.monotonic() - t0 < LISTEN_GIVE_UP_S + EXIT_TIMEOUT_S
    (line,) = _error_lines(res.stderr)
    assert f"no zenoh router reachable at {endpoint}" in line and "rig router" in line, line
    assert ".rs:" not in res.stderr and "cargo" not in res.stderr, res.stderr  # no zenoh Rust source paths
    retries = [ln for ln in res.stderr.splitlines() if "event=zenoh_unreachable" in ln]
    steps = [float(ln.split("retry_in_s=")[1].split()[0]) for ln in retries]
    assert len(steps) >= 3 and steps == sorted(steps), steps  # one line per backoff step, the waits growing
    assert all("retrying in" in ln for ln in retries)


@pytest.mark.slow
def test_serial_port_missing_is_logged_and_degraded(tmp_path: Path) -> None:
    with router(tmp_path) as endpoint:
        log = tmp_path / "imu.log"
        proc = spawn(["service", "imu", "--source", "serial", "--port", "/dev/does-not-exist", "--connect", endpoint,
                      "--rig", "ser"], log)
        health: dict[str, object] = {}
        try:
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as s:
                s.declare_subscriber("rig/ser/health/imu",
                                     lambda smp: health.update(json.loads(smp.payload.to_bytes())))
                wait_until(lambda: health.get("status") == "degraded", EXIT_TIMEOUT_S, "health degraded")
            assert "/dev/does-not-exist" in str(health["message"]) and "No such file" in str(health["message"])
            text = log.read_text()
            assert "event=serial_unavailable" in text and "retrying in" in text, text
            assert "Traceback" not in text
        finally:
            assert stop(proc) == 0


def _sup(specs: list[ChildSpec], **kw: object) -> Supervisor:
    return Supervisor(specs, backoff_s=0.05, backoff_max_s=0.05, stdout=subprocess.DEVNULL,
                      stderr=subprocess.DEVNULL, **kw)  # type: ignore[arg-type]


SLEEPER = (sys.executable, "-c", "import time; time.sleep(60)")


def test_supervisor_stops_on_a_childs_configuration_error(capfd: pytest.CaptureFixture[str]) -> None:
    """Exit 2 is final: the rig stops (the other child too) and run() returns 2, with one line saying so."""
    sup = _sup([ChildSpec("other", (), command=SLEEPER),
                ChildSpec("fusion", (), command=(sys.executable, "-c", "raise SystemExit(2)"))])
    t0 = time.monotonic()
    assert sup.run() == 2
    assert time.monotonic() - t0 < EXIT_TIMEOUT_S
    assert sup.child("fusion").restarts == 0
    err = capfd.readouterr().err
    assert "rig up: error: fusion exited with a configuration error (exit 2" in err, err


def test_supervisor_end_of_input_ends_the_rig_unless_keep_running(capfd: pytest.CaptureFixture[str]) -> None:
    done = (sys.executable, "-c", "pass")
    sup = _sup([ChildSpec("other", (), command=SLEEPER), ChildSpec("vision", (), command=done)],
               stop_when_finished=True)
    assert sup.run() == 0
    assert "vision finished its input" in capfd.readouterr().err
    keep = _sup([ChildSpec("other", (), command=SLEEPER), ChildSpec("vision", (), command=done)])
    keep.start()
    try:
        def step() -> None:
            keep.check()
            time.sleep(0.02)

        wait_until(lambda: keep.child("vision").finished, EXIT_TIMEOUT_S, "vision finished", step=step)
        assert not keep.stop_event.is_set() and keep.child("other").proc is not None
        assert keep.child("other").proc.poll() is None  # type: ignore[union-attr]
        assert "the other services keep running" in capfd.readouterr().err
    finally:
        keep.stop()


@pytest.mark.slow
def test_up_with_an_unknown_key_exits_2(tmp_path: Path) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[services.fusion]\nbogus = 1\n")
    res = _run(["up", "--config", str(cfg), "--only", "fusion", "--connect", f"tcp/127.0.0.1:{free_port()}"])
    assert res.returncode == 2, res.stderr
    assert "unknown key(s) bogus" in res.stderr
    assert "fusion exited with a configuration error (exit 2" in res.stderr, res.stderr
    assert res.stderr.count("spawned child=fusion") == 1  # never restarted


def test_zenoh_errors_in_plain_words() -> None:
    from services.runtime.node import plain_zenoh_error

    raw = ("Can not create a new TCP listener bound to tcp/127.0.0.1:7651: [127.0.0.1:7651: Address already in use "
           "(os error 98) at /root/.cargo/git/checkouts/zenoh/io/zenoh-link-commons/src/tcp.rs:61.] at "
           "/root/.cargo/x/orchestrator.rs:447.")
    plain = plain_zenoh_error(Exception(raw))
    assert ".rs:" not in plain and "cargo" not in plain
    assert plain.endswith("Address already in use (os error 98)]")
