"""``rig router`` and ``rig up``: the zenoh router process and a supervisor of service child processes.

The supervisor never opens zenoh itself: it only spawns ``rig service NAME ...`` children (fresh
interpreters, never a fork of a process with an open session), restarts a child that crashes (exit code other
than 0 and 2, killed) with exponential backoff, and on SIGINT/SIGTERM sends SIGTERM to every child, waits, and
kills what is left. Exit code 2 is a configuration or input error (``rig: error: ...``): restarting cannot fix
it, so the supervisor stops every child and :meth:`Supervisor.run` returns 2. Exit 0 is a finished job (the
end of a run's frames or of a CSV): that child stays down, and with ``stop_when_finished`` (``rig up``
without ``--keep-running``) the whole rig stops. Every child gets the same rig instance id
(``RIG_INSTANCE``), which its liveliness token carries.
"""

from __future__ import annotations

import os
import signal
import socket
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
from services.runtime.node import (
    INSTANCE_ENV,
    SERVICE_NAMES,
    Logger,
    apply_process_priority,
    plain_zenoh_error,
    settings_from_table,
)
from services.runtime.parent import PARENT_ENV
from services.runtime.security import IDENTITY_ENV
from services.runtime.stopflag import StopFlag
from services.runtime.zenoh_config import ZenohSettings

if TYPE_CHECKING:
    from services.rigfile import RigConfig

__all__ = [
    "ChildSpec",
    "Supervisor",
    "SupervisorSettings",
    "check_listen_free",
    "rig_command",
    "run_router",
    "supervisor_settings_from_rigfile",
]

STOP_GRACE_S: Final = 3.0
"""Time a child gets to exit after SIGTERM before it is killed."""
CONFIG_ERROR_RC: Final = 2
"""A child's exit code for a configuration / input error (``rig: error: ...``): final, never restarted."""
ROUTER_READY_TIMEOUT_S: Final = 60.0
"""How long ``rig up`` waits for its router to accept connections before starting the services."""


def rig_command() -> list[str]:
    """The command that runs ``rig`` in a fresh interpreter of this environment."""
    return [sys.executable, "-c", "from services.cli import main; main()"]


def run_router(
    settings: ZenohSettings,
    stop: StopFlag | threading.Event | None = None,
    *,
    rig: str = "demo",
    services: Sequence[str] = SERVICE_NAMES,
) -> None:
    """Run a zenoh router (mode router) until SIGINT/SIGTERM or ``stop`` is set. With ``settings.security``
    it enforces TLS, credentials and the access policy of rig ``rig`` running ``services``."""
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
        conf = settings.to_config(rig=rig, services=services)
        sec = settings.security
        if sec is not None and sec.acl and sec.log_denied:
            from services.runtime.acl_log import start_denial_log

            start_denial_log(log)
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise RigInputError(
                f"cannot start the zenoh router ({settings.describe()}): {plain_zenoh_error(exc)}"
                + ("; is another `rig router` or `rig up` running there?" if "in use" in str(exc) else "")
            ) from None
        with session:
            token = session.liveliness().declare_token(topics(rig).alive("router"))
            log.info("router_up", zenoh=settings.describe(), pid=os.getpid(), priority=priority or "default",
                     services=",".join(services) if sec is not None and sec.acl else None)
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
    command: tuple[str, ...] | None = None
    """The full argv instead of ``rig ARGS`` (tests)."""
    ready_port: int | None = None
    """A loopback TCP port this child listens on (the router): the next children start once it accepts."""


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
        stop_when_finished: bool = False,
        instance: str | None = None,
    ) -> None:
        from services.runtime.node import new_instance_id

        self.children = [_Child(s) for s in specs]
        self.stop_when_finished = stop_when_finished
        self.instance = instance or new_instance_id()
        self.exit_code = 0
        """What :meth:`run` returns: 0, or 2 after a child's configuration error (or a router that never came up)."""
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
        argv = list(child.spec.command) if child.spec.command else [*rig_command(), *child.spec.args]
        env = dict(os.environ if self.env is None else self.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[INSTANCE_ENV] = self.instance
        env.update(child.spec.env or {})
        env[PARENT_ENV] = str(os.getpid())  # the child dies with this supervisor (services.runtime.parent)
        child.proc = subprocess.Popen(argv, env=env, stdout=self._stdout, stderr=self._stderr)
        child.started_mono = time.monotonic()
        self.log.info("spawned", child=child.spec.name, pid=child.proc.pid, restarts=child.restarts)

    def start(self, names: Sequence[str] | None = None) -> None:
        """Spawn the children (all, or those named), in order; after a child with a ``ready_port``, wait until
        that port accepts connections (or the child exits: then stop, see :meth:`check`)."""
        for c in self.children:
            if names is None or c.spec.name in names:
                self._spawn(c)
                if c.spec.ready_port is not None and not self._wait_ready(c):
                    return

    def _wait_ready(self, child: _Child) -> bool:
        assert child.spec.ready_port is not None
        assert child.proc is not None
        deadline = time.monotonic() + ROUTER_READY_TIMEOUT_S
        while not self.stop_event.is_set():
            if child.proc.poll() is not None:
                self.check()  # reports it (a configuration error stops the rig)
                return not self.stop_event.is_set()
            with socket.socket() as s:
                # a socket whose local port is the target's has connected to itself (TCP simultaneous open)
                if (s.connect_ex(("127.0.0.1", child.spec.ready_port)) == 0
                        and s.getsockname()[1] != child.spec.ready_port):
                    return True
            if time.monotonic() > deadline:
                self.fail(f"{child.spec.name} did not accept connections on port {child.spec.ready_port} "
                          f"within {ROUTER_READY_TIMEOUT_S:g} s")
                return False
            self.stop_event.wait(0.05)
        return False

    def fail(self, message: str) -> None:
        """Stop the rig with exit code 2 and one error line."""
        self.exit_code = CONFIG_ERROR_RC
        self.log.error("rig_stopped", reason=message)
        print(f"rig up: error: {message}; stopping the rig", file=sys.stderr, flush=True)
        self.stop_event.set()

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
            # exit code 0 is a finished job (end of a file), 2 a configuration error: neither is a crash
            restart = c.spec.restart and rc not in (0, CONFIG_ERROR_RC)
            self.log.log("info" if rc == 0 else "warning", "child_exited", child=c.spec.name, rc=rc, restart=restart)
            c.proc = None
            if rc == CONFIG_ERROR_RC and not self.stop_event.is_set():
                c.finished = True
                self.fail(f"{c.spec.name} exited with a configuration error (exit 2, its message is above); "
                          "restarting it cannot help")
                continue
            if rc == 0 and self.stop_when_finished and not self.stop_event.is_set():
                c.finished = True
                self.log.info("rig_finished", child=c.spec.name)
                print(f"rig up: {c.spec.name} finished its input (exit 0, e.g. the end of the run's frames); "
                      "stopping the rig (--keep-running stays up)", file=sys.stderr, flush=True)
                self.stop_event.set()
                continue
            if rc == 0 and not self.stop_when_finished:
                print(f"rig up: {c.spec.name} finished its input (exit 0); the other services keep running",
                      file=sys.stderr, flush=True)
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

    def run(self) -> int:
        """Supervise until SIGINT/SIGTERM (main thread) or :attr:`stop_event`; then stop all children.
        Returns :attr:`exit_code` (0, or 2 after a configuration error)."""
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
            self.log.info("stopped", rc=self.exit_code)
        return self.exit_code


def up_specs(
    config: Path | None,
    settings: SupervisorSettings,
    zenoh_settings: ZenohSettings,
    *,
    rig: str | None = None,
    router_listen: Sequence[str] | None = None,
    start_ns: int | None = None,
    acl_services: Sequence[str] | None = None,
) -> list[ChildSpec]:
    """Children of ``rig up``: the router (if configured) then each service of ``settings.run``. The router's
    access policy (on a secure network) covers ``acl_services`` (default ``settings.run``): the rig's whole
    service list, also the services that run on other machines."""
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
        if config is not None:
            args += ["--config", str(config)]
        if rig is not None:
            args += ["--rig", rig]
        for name in acl_services if acl_services is not None else settings.run:
            args += ["--service", name]
        specs.append(ChildSpec("router", tuple(args), ready_port=_loopback_port(args),
                               env={IDENTITY_ENV: "router"}))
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
        specs.append(ChildSpec(name, tuple(args), env={IDENTITY_ENV: name}))
    return specs


def _tcp_host_port(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a ``tcp/`` or ``tls/HOST:PORT`` zenoh endpoint (options after ``#`` or ``?`` dropped),
    else None."""
    if not endpoint.startswith(("tcp/", "tls/")):
        return None
    rest = endpoint[4:].split("#", 1)[0].split("?", 1)[0]
    host, _, port = rest.rpartition(":")
    if not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def _loopback_port(router_args: Sequence[str]) -> int | None:
    """The port of the router's first loopback/any-address TCP listen endpoint (to wait on), else None."""
    eps = [router_args[i + 1] for i, a in enumerate(router_args[:-1]) if a == "--listen"] or ["tcp/127.0.0.1:7447"]
    for ep in eps:
        hp = _tcp_host_port(ep)
        if hp is not None and hp[0] in ("127.0.0.1", "localhost", "0.0.0.0", "::", ""):
            return hp[1]
    return None


def check_listen_free(endpoints: Sequence[str]) -> None:
    """Raise :class:`RigInputError` if a TCP listen endpoint of the router is already in use (another rig's
    router): ``rig up`` must not start services that would join that rig's network."""
    for ep in endpoints:
        hp = _tcp_host_port(ep)
        if hp is None:
            continue
        host, port = hp
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free; a listener is not
            try:
                s.bind((host or "0.0.0.0", port))
            except OSError as exc:
                raise RigInputError(
                    f"router endpoint {ep} is already in use ({exc.strerror}): another `rig up` or `rig router` "
                    "is running there; stop it, or start this rig on another port (--connect tcp/127.0.0.1:PORT), "
                    "or join it with --no-router"
                ) from None
