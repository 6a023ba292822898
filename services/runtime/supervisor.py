"""``rig router`` and ``rig up``: the zenoh router process and a supervisor of service child processes.

The supervisor never opens zenoh itself: it only spawns ``rig service NAME ...`` children (fresh
interpreters, never a fork of a process with an open session), restarts a child that crashes (non-zero exit,
killed) with exponential backoff — one that exits 0 has finished its job (end of a file) and stays down —
and on SIGINT/SIGTERM sends SIGTERM to every child, waits, and kills what is left.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, Final

import zenoh

from fusion.errors import RigInputError
from services.runtime.messages import topics
from services.runtime.node import SERVICE_NAMES, Logger, apply_process_priority, settings_from_table
from services.runtime.stopflag import StopFlag
from services.runtime.zenoh_config import ZenohSettings

if TYPE_CHECKING:
    from services.rigfile import RigConfig

__all__ = [
    "ChildSpec",
    "Supervisor",
    "SupervisorSettings",
    "rig_command",
    "run_router",
    "supervisor_settings_from_rigfile",
]

STOP_GRACE_S: Final = 3.0
"""Time a child gets to exit after SIGTERM before it is killed."""


def rig_command() -> list[str]:
    """The command that runs ``rig`` in a fresh interpreter of this environment."""
    return [sys.executable, "-c", "from services.cli import main; main()"]


def run_router(settings: ZenohSettings, stop: StopFlag | threading.Event | None = None, *, rig: str = "demo") -> None:
    """Run a zenoh router (mode router) until SIGINT/SIGTERM or ``stop`` is set."""
    log = Logger("router")
    stop = stop or StopFlag()
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            stop.set()

        for sig in (signal.SIGINT.value, signal.SIGTERM.value):
            old[sig] = signal.signal(sig, on_signal)
    try:
        priority = apply_process_priority(log)
        conf = settings.to_config()
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise RigInputError(f"cannot start the zenoh router ({settings.describe()}): {exc}") from None
        with session:
            token = session.liveliness().declare_token(topics(rig).alive("router"))
            log.info("router_up", zenoh=settings.describe(), pid=os.getpid(), priority=priority or "default")
            while not stop.wait(0.1):
                pass
            token.undeclare()  # type: ignore[no-untyped-call]
        log.info("router_down")
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


@dataclass(frozen=True)
class ChildSpec:
    """One supervised process: a name and its argv (after the ``rig`` command)."""

    name: str
    args: tuple[str, ...]
    restart: bool = True
    env: Mapping[str, str] | None = None
    """Extra environment of this child (e.g. ``RIG_NICE``), over the supervisor's."""


@dataclass(frozen=True)
class SupervisorSettings:
    """``[services]`` table: what ``rig up`` starts and how it restarts crashed children."""

    run: tuple[str, ...] = SERVICE_NAMES
    router: bool = True
    restart_backoff_s: float = 0.5
    restart_backoff_max_s: float = 10.0
    per_service: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in self.run:
            if name not in SERVICE_NAMES:
                raise RigInputError(f"[services] run: unknown service {name!r}; expected {', '.join(SERVICE_NAMES)}")
        if not isinstance(self.router, bool):
            raise RigInputError(f"[services] router = {self.router!r}: expected true/false")
        if not 0 < self.restart_backoff_s <= self.restart_backoff_max_s:
            raise RigInputError(
                f"[services] restart_backoff_s = {self.restart_backoff_s!r}: expected 0 < it <= restart_backoff_max_s"
            )


def supervisor_settings_from_rigfile(rigfile: RigConfig) -> SupervisorSettings:
    """The ``[services]`` table of ``rigfile`` (per-service sub-tables kept for the children)."""
    table = dict(rigfile.services)
    per = {name: table.pop(name) for name in SERVICE_NAMES if name in table}
    return settings_from_table(SupervisorSettings, table, f"{rigfile.where} [services]", per_service=per)


class _Child:
    def __init__(self, spec: ChildSpec) -> None:
        self.spec = spec
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self.backoff_s = 0.0
        self.next_start_mono = 0.0
        self.started_mono = 0.0
        self.finished = False
        """Exited 0 (or not restartable): stays down."""


class Supervisor:
    """Start children, restart crashed ones with backoff, stop all on request."""

    def __init__(
        self,
        specs: Sequence[ChildSpec],
        *,
        backoff_s: float = 0.5,
        backoff_max_s: float = 10.0,
        env: Mapping[str, str] | None = None,
        log: Logger | None = None,
        stdout: Any = None,
        stderr: Any = None,
    ) -> None:
        self.children = [_Child(s) for s in specs]
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self.env = dict(env) if env is not None else None
        self.log = log or Logger("supervisor")
        self.stop_event = StopFlag()
        self._stdout = stdout
        self._stderr = stderr

    def child(self, name: str) -> _Child:
        for c in self.children:
            if c.spec.name == name:
                return c
        raise KeyError(name)

    def _spawn(self, child: _Child) -> None:
        child.finished = False
        argv = [*rig_command(), *child.spec.args]
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env.update(child.spec.env or {})
        child.proc = subprocess.Popen(argv, env=env, stdout=self._stdout, stderr=self._stderr)
        child.started_mono = time.monotonic()
        self.log.info("spawned", child=child.spec.name, pid=child.proc.pid, restarts=child.restarts)

    def start(self, names: Sequence[str] | None = None) -> None:
        """Spawn the children (all, or those named), in order."""
        for c in self.children:
            if names is None or c.spec.name in names:
                self._spawn(c)

    def check(self) -> None:
        """Restart children that have exited (with backoff); call periodically."""
        now = time.monotonic()
        for c in self.children:
            if c.proc is None:
                if c.finished:
                    continue
                if c.spec.restart and now >= c.next_start_mono and not self.stop_event.is_set():
                    c.restarts += 1
                    self._spawn(c)
                continue
            rc = c.proc.poll()
            if rc is None:
                if c.backoff_s and now - c.started_mono > 30.0:
                    c.backoff_s = 0.0  # it has run well for a while: forget earlier crashes
                continue
            restart = c.spec.restart and rc != 0  # exit code 0 is a finished job (end of a file), not a crash
            self.log.log("info" if rc == 0 else "warning", "child_exited", child=c.spec.name, rc=rc, restart=restart)
            c.proc = None
            if not restart:
                c.finished = True  # was respawned by the next check() all the same (proc None, restart set)
                continue
            c.backoff_s = self.backoff_s if c.backoff_s == 0 else min(c.backoff_s * 2, self.backoff_max_s)
            c.next_start_mono = now + c.backoff_s

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """SIGTERM every child (reverse start order), wait ``grace_s``, SIGKILL what is left."""
        self.stop_event.set()
        procs = [c.proc for c in reversed(self.children) if c.proc is not None and c.proc.poll() is None]
        for p in procs:
            p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.log.warning("child_killed", pid=p.pid)
                p.kill()
                p.wait()
        for c in self.children:
            c.proc = None

    def kill_child(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to one child (tests and demos of failure handling)."""
        c = self.child(name)
        if c.proc is not None:
            c.proc.send_signal(sig)

    def run(self) -> None:
        """Supervise until SIGINT/SIGTERM (main thread) or :attr:`stop_event`; then stop all children."""
        old: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():

            def on_signal(signum: int, _frame: FrameType | None) -> None:
                self.stop_event.set()

            for sig in (signal.SIGINT.value, signal.SIGTERM.value):
                old[sig] = signal.signal(sig, on_signal)
        try:
            if all(c.proc is None for c in self.children):
                self.start()
            while not self.stop_event.wait(0.1):
                self.check()
        finally:
            self.stop()
            for sig, handler in old.items():
                signal.signal(sig, handler)
            self.log.info("stopped")


def up_specs(
    config: Path | None,
    settings: SupervisorSettings,
    zenoh_settings: ZenohSettings,
    *,
    rig: str | None = None,
    router_listen: Sequence[str] | None = None,
    start_ns: int | None = None,
) -> list[ChildSpec]:
    """Children of ``rig up``: the router (if configured) then each service of ``settings.run``."""
    specs: list[ChildSpec] = []
    if settings.router:
        listen = list(router_listen) if router_listen else None
        args = ["router"]
        for ep in listen or ():
            args += ["--listen", ep]
        if listen is None and zenoh_settings.connect:
            # the services' connect endpoint is where the router must listen
            for ep in zenoh_settings.connect:
                args += ["--listen", ep]
        specs.append(ChildSpec("router", tuple(args)))
    common = [*zenoh_settings.to_args()]
    if config is not None:
        common += ["--config", str(config)]
    if rig is not None:
        common += ["--rig", rig]
    for name in settings.run:
        args = ["service", name, *common]
        if name == "sim" and start_ns is not None:
            args += ["--start-ns", str(start_ns)]
        elif name == "sim":
            # the clock starts once the other services are up (a late vision would miss the first frames)
            for other in settings.run:
                if other != "sim":
                    args += ["--wait-for", other]
        specs.append(ChildSpec(name, tuple(args)))
    return specs
