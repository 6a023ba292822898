"""`rig up`: a supervisor starting router + services as child processes, restarting a crashed child with
backoff, and stopping everything on Ctrl-C (SIGINT)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import zenoh
from test_services_helpers import free_port, spawn, stop

from services.zenoh_config import ZenohSettings

RIG = "uptest"
STARTUP_TIMEOUT_S = 45.0
RESTART_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 8.0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_up_restarts_crashed_child_and_stops_all(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    up = spawn(
        ["up", "--connect", endpoint, "--rig", RIG, "--only", "sim", "--only", "fusion"], tmp_path / "up.log"
    )
    pids: dict[str, set[int]] = {}
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            try:
                session = zenoh.open(ZenohSettings(connect=(endpoint,)).to_config())
                break
            except zenoh.ZError:
                assert time.monotonic() < deadline, "router of `rig up` never came up"
                time.sleep(0.2)
        with session:

            def on_health(sample: zenoh.Sample) -> None:
                h = json.loads(sample.payload.to_bytes())
                pids.setdefault(h["service"], set()).add(h["pid"])

            session.declare_subscriber(f"rig/{RIG}/health/*", on_health)
            while not ({"sim", "fusion"} <= pids.keys()):
                assert time.monotonic() < deadline, f"services did not start: {pids}"
                time.sleep(0.1)
            first_sim = next(iter(pids["sim"]))
            os.kill(first_sim, signal.SIGKILL)  # a crash
            deadline = time.monotonic() + RESTART_TIMEOUT_S
            while len(pids["sim"]) < 2:
                assert time.monotonic() < deadline, "crashed sim service was not restarted"
                time.sleep(0.1)
        all_pids = set().union(*pids.values())
        t0 = time.monotonic()
        up.send_signal(signal.SIGINT)
        rc = up.wait(STOP_TIMEOUT_S)
        assert rc == 0
        assert time.monotonic() - t0 < STOP_TIMEOUT_S
        time.sleep(0.2)
        assert not [p for p in all_pids if _alive(p)], "children left running after Ctrl-C"
    finally:
        stop(up)
    log = (tmp_path / "up.log").read_text()
    assert "event=child_exited child=sim" in log


def test_child_that_exits_0_stays_down_a_crashed_one_is_restarted() -> None:
    """Exit 0 is a finished job (the end of a run's frames): the next check() respawned it all the same, so
    `rig up --config RUN/rig.toml` restarted vision every 5 s after its frames ended."""
    import subprocess

    from services.supervisor import ChildSpec, Supervisor

    sup = Supervisor([ChildSpec("done", ("--help",)), ChildSpec("crash", ("evaluate",))], backoff_s=0.05,
                     backoff_max_s=0.05, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sup.start()
    done, crash = sup.child("done"), sup.child("crash")
    deadline = time.monotonic() + RESTART_TIMEOUT_S
    try:
        while crash.restarts < 1 or done.proc is not None:
            assert time.monotonic() < deadline, (crash.restarts, done.proc)
            sup.check()
            time.sleep(0.05)
        for _ in range(5):
            sup.check()
            time.sleep(0.05)
        assert done.restarts == 0 and done.proc is None and done.finished
    finally:
        sup.stop()
