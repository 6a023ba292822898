"""`rig up`: a supervisor starting router + services as child processes, restarting a crashed child with
backoff, and stopping everything on Ctrl-C (SIGINT)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import zenoh
from test_services_helpers import POLL_S, free_port, spawn, stop, wait_port, wait_until

from services.runtime.zenoh_config import ZenohSettings

pytestmark = pytest.mark.slow  # real child processes (rig up, rig evaluate): make test, not make check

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
        wait_port(port, STARTUP_TIMEOUT_S)  # the router of `rig up`
        session = zenoh.open(ZenohSettings(connect=(endpoint,)).to_config())
        with session:

            def on_health(sample: zenoh.Sample) -> None:
                h = json.loads(sample.payload.to_bytes())
                pids.setdefault(h["service"], set()).add(h["pid"])

            session.declare_subscriber(f"rig/{RIG}/health/*", on_health)
            wait_until(lambda: {"sim", "fusion"} <= pids.keys(), STARTUP_TIMEOUT_S, "health of sim and fusion")
            first_sim = next(iter(pids["sim"]))
            os.kill(first_sim, signal.SIGKILL)  # a crash
            wait_until(lambda: len(pids["sim"]) >= 2, RESTART_TIMEOUT_S, "the crashed sim service's restart")
        all_pids = set().union(*pids.values())
        t0 = time.monotonic()
        up.send_signal(signal.SIGINT)
        rc = up.wait(STOP_TIMEOUT_S)
        assert rc == 0
        assert time.monotonic() - t0 < STOP_TIMEOUT_S
        wait_until(lambda: not [p for p in all_pids if _alive(p)], 2.0, "no child left running after Ctrl-C")
    finally:
        stop(up)
    log = (tmp_path / "up.log").read_text()
    assert "event=child_exited child=sim" in log


def test_child_that_exits_0_stays_down_a_crashed_one_is_restarted() -> None:
    """Exit 0 is a finished job (the end of a run's frames): the next check() respawned it all the same, so
    `rig up --config RUN/rig.toml` restarted vision every 5 s after its frames ended."""
    import subprocess
    import sys

    from services.runtime.supervisor import ChildSpec, Supervisor

    crash_argv = (sys.executable, "-c", "raise SystemExit(1)")  # a crash (exit 2 would be a final config error)
    sup = Supervisor([ChildSpec("done", ("--help",)), ChildSpec("crash", (), command=crash_argv)], backoff_s=0.05,
                     backoff_max_s=0.05, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sup.start()
    done, crash = sup.child("done"), sup.child("crash")
    def check() -> None:
        sup.check()
        time.sleep(POLL_S)

    try:
        wait_until(lambda: crash.restarts >= 1 and done.proc is None, RESTART_TIMEOUT_S,
                   "the crashed child restarted and the finished one exited", step=check)
        # while the crashed child is restarted once more (its backoff elapsed, check() ran), the finished one
        # stays down
        wait_until(lambda: crash.restarts >= 2, RESTART_TIMEOUT_S, "one more restart of the crashed child",
                   step=check)
        assert done.restarts == 0 and done.proc is None and done.finished
    finally:
        sup.stop()


def _zombie_or_gone(pid: int) -> bool:
    """The process has exited (gone, or a zombie waiting for a reaper that is no longer there)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs Linux /proc (PR_SET_PDEATHSIG)")
def test_a_sigkilled_rig_up_takes_its_children_along(tmp_path: Path) -> None:
    port = free_port()
    log = tmp_path / "up.log"
    up = spawn(["up", "--only", "fusion", "--rig", RIG, "--connect", f"tcp/127.0.0.1:{port}", "--keep-running"], log)
    try:
        wait_port(port)
        wait_until(lambda: "svc=fusion event=started" in log.read_text(), STARTUP_TIMEOUT_S, "fusion to start")
        pids = {line.split("child=")[1].split()[0]: int(line.split("pid=")[1].split()[0])
                for line in log.read_text().splitlines() if "event=spawned" in line}
        assert set(pids) == {"router", "fusion"}, pids
        assert all(_alive(p) for p in pids.values())
        up.send_signal(signal.SIGKILL)  # no handler runs: only the children's own guard can stop them
        up.wait()
        wait_until(lambda: all(_zombie_or_gone(p) for p in pids.values()), STOP_TIMEOUT_S,
                   "the children of the killed rig up to exit")
        text = log.read_text()
        assert "svc=fusion event=stopped reason=SIGTERM" in text and "svc=router event=router_down" in text
    finally:
        stop(up)
        for pid in locals().get("pids", {}).values():
            if not _zombie_or_gone(pid):
                os.kill(pid, signal.SIGKILL)
