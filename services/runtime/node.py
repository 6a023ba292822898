"""The one skeleton of every attitude-rig service process.

A :class:`Node` owns one zenoh session (``with Node(...) as node``), a liveliness token
``rig/<rig>/alive/<service>``, and a 1 Hz health message on ``rig/<rig>/health/<service>`` (per input: rate,
sequence gaps, decode errors, queue drops, lag; per output: rate; plus service notes). Subscriptions decode
in the service's own thread: the zenoh callback only copies the payload into the inbox, bounded per input
(``inbox_size`` messages each; a full input drops and counts its own oldest, so an IMU burst cannot evict
vision), and :meth:`Node.poll` dispatches in arrival order, so handlers never race.
Malformed payloads are counted and logged (rate-limited), never fatal. SIGINT/SIGTERM set a stop flag that
every wait observes, so a service exits within well under 2 s. Logs are one ``key=value`` line per event on
stderr (``RIG_LOG_FORMAT=json`` for JSON lines).

Never create a Node before forking: spawn child processes (see ``services/runtime/supervisor.py``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import signal
import socket
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import FrameType, TracebackType
from typing import Any, Final, Generic, TypeVar

import zenoh

from fusion.errors import RigInputError
from services.runtime.messages import (
    Health,
    InputHealth,
    Message,
    OutputHealth,
    PayloadError,
    Topics,
    decode,
    encode,
    topics,
)
from services.runtime.security import tls_preflight
from services.runtime.stopflag import StopFlag
from services.runtime.zenoh_config import ZenohSettings

__all__ = [
    "SERVICE_NAMES",
    "InputPort",
    "Logger",
    "Node",
    "NodeSettings",
    "OutputPort",
    "Pacer",
    "apply_process_priority",
    "settings_from_table",
]

SERVICE_NAMES: Final = ("sim", "imu", "vision", "fusion")

M = TypeVar("M", bound=Message)

LAG_WINDOW_MAX: Final = 20_000
"""Lag samples kept per health window (per input); beyond this the window keeps the latest."""
DECODE_ERROR_LOG_EVERY_S: Final = 5.0
"""At most one log line per input per this many seconds about bad payloads (all are counted)."""
SEQ_RESET_BACKSTEP: Final = 1000
"""A sequence number this far below the last one is a publisher restart, not a late message."""
SEQ_JUMP_MAX: Final = 100_000
"""A sequence number this far above the last one is a new or foreign publisher (counted as a reset), not
that many lost messages."""
OPEN_BACKOFF_MAX_S: Final = 5.0
"""Longest wait between two attempts to reach the zenoh network (s); each backoff step is logged once."""
INSTANCE_ENV: Final = "RIG_INSTANCE"
"""Environment variable carrying the rig instance id (``rig up`` sets one per run for all its children)."""


def new_instance_id() -> str:
    """A fresh rig instance id (12 hex digits)."""
    return uuid.uuid4().hex[:12]


def plain_zenoh_error(exc: BaseException) -> str:
    """A zenoh error in plain words: without the Rust source location zenoh appends (`` at /root/...rs:N``)."""
    text = str(exc).strip()
    text = re.sub(r"\s+at\s+\S+?\.rs:\d+\.?", "", text)
    return text.rstrip(". ") or type(exc).__name__


def apply_process_priority(log: Logger, *, nice: int | None = None, rt_priority: int | None = None) -> str:
    """Raise this process's scheduling priority before any thread exists (call before ``zenoh.open``: every
    thread zenoh starts later inherits it). ``nice`` (−20…19) or ``rt_priority`` (1…99, SCHED_FIFO); each
    defaults to the environment variable ``RIG_NICE`` / ``RIG_RT_PRIORITY``. Without the privilege (root or
    CAP_SYS_NICE) a warning is logged and the service runs at normal priority. Returns what was applied."""
    env_nice = os.environ.get("RIG_NICE", "").strip()
    env_rt = os.environ.get("RIG_RT_PRIORITY", "").strip()
    try:
        nice = nice if nice is not None else (int(env_nice) if env_nice else None)
        rt_priority = rt_priority if rt_priority is not None else (int(env_rt) if env_rt else None)
    except ValueError:
        raise RigInputError(f"RIG_NICE={env_nice!r} / RIG_RT_PRIORITY={env_rt!r}: expected integers") from None
    applied = []
    if nice is not None:
        if not -20 <= nice <= 19:
            raise RigInputError(f"nice = {nice!r}: expected -20..19")
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            applied.append(f"nice={nice}")
        except OSError as exc:
            log.warning("priority_not_set", nice=nice, error=str(exc))
    if rt_priority is not None:
        if not 1 <= rt_priority <= 99:
            raise RigInputError(f"rt_priority = {rt_priority!r}: expected 1..99 (SCHED_FIFO)")
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            applied.append(f"fifo={rt_priority}")
        except (OSError, AttributeError) as exc:
            log.warning("priority_not_set", rt_priority=rt_priority, error=str(exc))
    return ",".join(applied)


class Logger:
    """Structured log lines on stderr: ``t=... level=... svc=... event=... key=value ...`` or JSON lines."""

    def __init__(self, service: str, *, json_lines: bool | None = None, quiet: bool = False) -> None:
        self.service = service
        self.quiet = quiet
        fmt = os.environ.get("RIG_LOG_FORMAT", "kv")
        self.json_lines = json_lines if json_lines is not None else fmt == "json"
        self.debug_enabled = os.environ.get("RIG_LOG_LEVEL", "info") == "debug"

    def log(self, level: str, event: str, **fields: Any) -> None:
        """Write one line (``level`` is debug/info/warning/error)."""
        if (level == "debug" and not self.debug_enabled) or (self.quiet and level in ("debug", "info")):
            return
        now = time.time()
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(now)) + f".{int(now % 1 * 1000):03d}Z"
        record: dict[str, Any] = {"t": stamp, "level": level, "svc": self.service, "event": event, **fields}
        if self.json_lines:
            line = json.dumps(record, default=str)
        else:
            parts = []
            for k, v in record.items():
                text = v if isinstance(v, str) else json.dumps(v, default=str)
                if isinstance(v, str) and (not v or any(c in v for c in ' ="')):
                    text = json.dumps(v)
                parts.append(f"{k}={text}")
            line = " ".join(parts)
        # stderr closed (parent gone): logging must never kill a service
        with contextlib.suppress(BrokenPipeError, ValueError):
            print(line, file=sys.stderr, flush=True)

    def debug(self, event: str, **fields: Any) -> None:
        self.log("debug", event, **fields)

    def info(self, event: str, **fields: Any) -> None:
        self.log("info", event, **fields)

    def warning(self, event: str, **fields: Any) -> None:
        self.log("warning", event, **fields)

    def error(self, event: str, **fields: Any) -> None:
        self.log("error", event, **fields)


@dataclass
class _InputStats:
    received: int = 0
    decoded: int = 0
    seq_gaps: int = 0
    seq_resets: int = 0
    out_of_order: int = 0
    decode_errors: int = 0
    handler_errors: int = 0
    queue_drops: int = 0
    last_seq: int | None = None
    last_arrival_mono: float | None = None
    window_count: int = 0
    window_lag_ms: deque[float] = field(default_factory=lambda: deque(maxlen=LAG_WINDOW_MAX))
    last_error_log_mono: float = -1e9


class InputPort(Generic[M]):
    """One subscription: key, message type, handler ``(msg, arrival_ns) -> None`` and its counters."""

    def __init__(
        self, node: Node, key: str, msg_type: type[M], handler: Callable[[M, int], None], *, check_seq: bool
    ) -> None:
        self.node = node
        self.key = key
        self.msg_type = msg_type
        self.handler = handler
        self.check_seq = check_seq
        self.stats = _InputStats()
        self.raw_handler: Callable[[str, bytes, int], None] | None = None
        self._subscriber: Any = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # zenoh thread: copy and enqueue only; decoding happens in the service thread.
        key = str(sample.key_expr) if self.raw_handler is not None else self.key
        arrival_ns = time.time_ns()
        if self.node.closing:
            return  # the session is closing: publishing from a handler would fail (ZError: session closed)
        if self.node.settings.dispatch == "callback":
            # low-latency mode: handle right here on the zenoh thread, serialised by the node lock
            with self.node.lock:
                if self.node.closing:
                    return
                self.stats.received += 1
                try:
                    self._dispatch((key, sample.payload.to_bytes()), arrival_ns)
                except zenoh.ZError as exc:
                    if not self.node.closing:
                        self.node.log.warning("publish_failed", key=self.key, error=plain_zenoh_error(exc))
            return
        self.node._enqueue(self, (key, sample.payload.to_bytes()), arrival_ns)

    def _dispatch(self, item: tuple[str, bytes], arrival_ns: int) -> None:
        st = self.stats
        key, payload = item
        if self.raw_handler is not None:
            st.decoded += 1
            st.window_count += 1
            st.last_arrival_mono = time.monotonic()
            self.raw_handler(key, payload, arrival_ns)
            return
        try:
            msg = decode(payload, self.msg_type)
        except PayloadError as exc:
            st.decode_errors += 1
            now = time.monotonic()
            if now - st.last_error_log_mono >= DECODE_ERROR_LOG_EVERY_S:
                st.last_error_log_mono = now
                self.node.log.warning("bad_payload", key=self.key, error=str(exc)[:200], total=st.decode_errors)
            return
        st.decoded += 1
        st.window_count += 1
        st.last_arrival_mono = time.monotonic()
        st.window_lag_ms.append((arrival_ns - msg.t_ns) / 1e6)
        if self.check_seq:
            last = st.last_seq
            if last is not None:
                if msg.seq > last + SEQ_JUMP_MAX:
                    st.seq_resets += 1  # a new / foreign publisher, not lost messages
                elif msg.seq > last + 1:
                    st.seq_gaps += msg.seq - last - 1
                elif msg.seq <= last:
                    if msg.seq + SEQ_RESET_BACKSTEP < last or msg.seq == 0:
                        st.seq_resets += 1
                    else:
                        st.out_of_order += 1
            if last is None or msg.seq > last or msg.seq + SEQ_RESET_BACKSTEP < last or msg.seq == 0:
                st.last_seq = msg.seq
        try:
            self.handler(msg, arrival_ns)
        except RigInputError as exc:
            st.handler_errors += 1
            self.node.log.warning("rejected_input", key=self.key, error=str(exc)[:200], total=st.handler_errors)

    def health(self, window_s: float, now_mono: float) -> InputHealth:
        st = self.stats
        lags = sorted(st.window_lag_ms)
        out = InputHealth(
            key=self.key,
            received=st.received,
            rate_hz=round(st.window_count / window_s, 3) if window_s > 0 else 0.0,
            seq_gaps=st.seq_gaps,
            seq_resets=st.seq_resets,
            out_of_order=st.out_of_order,
            decode_errors=st.decode_errors,
            queue_drops=st.queue_drops,
            lag_ms_p50=round(lags[len(lags) // 2], 4) if lags else None,
            lag_ms_max=round(lags[-1], 4) if lags else None,
            last_age_ms=round((now_mono - st.last_arrival_mono) * 1e3, 3) if st.last_arrival_mono is not None else None,
        )
        st.window_count = 0
        st.window_lag_ms.clear()
        return out


class OutputPort:
    """One publisher with its sequence counter: build messages with ``seq=port.seq``, then :meth:`put`."""

    def __init__(self, node: Node, key: str, publisher: Any) -> None:
        self.node = node
        self.key = key
        self._publisher = publisher
        self.seq = 0
        self.published = 0
        self._window = 0

    @property
    def matched(self) -> bool:
        """True once at least one subscriber matches this publisher's key (zenoh's matching status): what a
        caller waits on before publishing something that must arrive."""
        return bool(self._publisher.matching_status.matching)

    def put(self, msg: Message) -> None:
        """Encode and publish ``msg``; advances :attr:`seq`."""
        self.put_raw(encode(msg))

    def put_raw(self, payload: bytes) -> None:
        """Publish raw bytes (record replay, tests); advances :attr:`seq` like :meth:`put`."""
        self._publisher.put(payload)
        self.seq += 1
        self.published += 1
        self._window += 1

    def health(self, window_s: float) -> OutputHealth:
        out = OutputHealth(
            key=self.key, published=self.published, rate_hz=round(self._window / window_s, 3) if window_s > 0 else 0.0
        )
        self._window = 0
        return out


@dataclass(frozen=True)
class NodeSettings:
    """Settings shared by every service process."""

    service: str
    rig: str = "demo"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    health_period_s: float = 1.0
    inbox_size: int = 16_384
    """Messages each input (and the queries) may hold in the inbox before its own oldest is dropped."""
    open_timeout_s: float | None = 30.0
    install_signal_handlers: bool = True
    announce: bool = True
    """Declare the liveliness token and publish health (False for tools such as ``rig listen``)."""
    instance: str = field(default_factory=lambda: os.environ.get(INSTANCE_ENV) or new_instance_id())
    """Rig instance id (``RIG_INSTANCE``; ``rig up`` sets one per run): the second liveliness token
    ``rig/<rig>/alive/<service>/<instance>`` tells this rig's processes from another one's on the same network."""
    exclusive: bool = False
    """Refuse to start while a process of this service from another rig instance is alive (sim, fusion)."""
    dispatch: str = "queue"
    """``queue``: zenoh callbacks only enqueue, handlers run in :meth:`Node.poll` (bounded inbox, drops counted).
    ``callback``: handlers run directly on zenoh's thread under :attr:`Node.lock` (one thread hop less: lower
    latency under CPU load; a slow handler then back-pressures the link instead of dropping)."""

    def __post_init__(self) -> None:
        topics(self.rig)  # validates the rig name
        if not self.service or "/" in self.service or "*" in self.service:
            raise RigInputError(f"service name {self.service!r}: one key chunk without '/' or '*'")
        if not self.health_period_s > 0:
            raise RigInputError(f"health_period_s = {self.health_period_s!r}: must be > 0")
        if self.inbox_size < 16:
            raise RigInputError(f"inbox_size = {self.inbox_size!r}: must be >= 16")
        if self.dispatch not in ("queue", "callback"):
            raise RigInputError(f"dispatch = {self.dispatch!r}: expected 'queue' or 'callback'")
        if not self.instance or "/" in self.instance or "*" in self.instance:
            raise RigInputError(f"rig instance id {self.instance!r}: one key chunk without '/' or '*'")
        if self.open_timeout_s is not None and self.open_timeout_s < 0:
            raise RigInputError(f"open_timeout_s = {self.open_timeout_s!r}: must be >= 0 (or None: forever)")


_QUERY_MARK: Final = object()


class Node:
    """One service process's zenoh presence: session, liveliness, health, inputs, outputs, queryables."""

    def __init__(self, settings: NodeSettings) -> None:
        self.settings = settings
        self.service = settings.service
        self.topics: Topics = topics(settings.rig)
        self.log = Logger(settings.service, quiet=not settings.announce)
        self.status = "starting"
        self.closing = False
        """True once the session is being closed: zenoh callbacks then return at once."""
        self.message = ""
        self.notes: dict[str, float | int | str | bool | None] = {}
        self.session: zenoh.Session | None = None
        self._stop = StopFlag()
        self._cond = threading.Condition()
        self.lock = threading.RLock()
        """Serialises handlers, queries and health (hold it when touching handler state from the loop)."""
        self._inbox: deque[tuple[Any, Any, int]] = deque()
        self._inbox_counts: dict[int, int] = {}  # id(port) → its messages in the inbox
        self._inputs: list[InputPort[Any]] = []
        self._outputs: list[OutputPort] = []
        self._declared: list[Any] = []
        self._token: Any = None
        self._instance_token: Any = None
        self._health_port: OutputPort | None = None
        self._t_start_mono = time.monotonic()
        self._last_health_mono = self._t_start_mono
        self._next_health_mono = self._t_start_mono
        self._old_handlers: dict[int, Any] = {}
        self.stop_reason = ""

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> Node:
        if self.settings.install_signal_handlers and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
        priority = apply_process_priority(self.log)
        self.log.info(
            "starting", rig=self.settings.rig, pid=os.getpid(), zenoh=self.settings.zenoh.describe(),
            priority=priority or "default",
        )
        self.session = self._open_session()
        if self.session is None:
            self._restore_signals()
            raise RigInputError(f"{self.service}: stopped before the zenoh session opened ({self.stop_reason})")
        if self.settings.exclusive:
            try:
                self._refuse_second_instance()
            except BaseException:
                self.session.close()  # type: ignore[no-untyped-call]
                self.session = None
                self._restore_signals()
                raise
        if self.settings.announce:
            alive = self.topics.alive(self.service)
            self._token = self.session.liveliness().declare_token(alive)
            self._instance_token = self.session.liveliness().declare_token(f"{alive}/{self.settings.instance}")
            self._health_port = self.publish(self.topics.health(self.service), block=False)
        self.status = "ok"
        self.log.info("started", alive=self.topics.alive(self.service) if self.settings.announce else None)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.status = "stopping"
        if self.session is not None and exc_type is None and self._health_port is not None:
            try:
                self.publish_health()
            except Exception as err:  # the session may already be unusable; exiting matters more
                self.log.debug("final_health_failed", error=str(err))
        if self.session is not None:
            with self.lock:  # no handler is running once this is held; later callbacks return at once
                self.closing = True
            for port in self._inputs:
                if port._subscriber is not None:
                    with contextlib.suppress(zenoh.ZError):
                        port._subscriber.undeclare()
                    port._subscriber = None
            self.session.close()  # type: ignore[no-untyped-call]  # undeclares subscribers, publishers, queryables and the liveliness token
            self.session = None
        self._restore_signals()
        self.log.info("stopped", reason=self.stop_reason or (exc_type.__name__ if exc_type else "done"))

    def _restore_signals(self) -> None:
        for sig, handler in self._old_handlers.items():
            signal.signal(sig, handler)
        self._old_handlers.clear()

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.stop(signal.Signals(signum).name)

    def _refuse_second_instance(self) -> None:
        """Raise if a process of this service from another rig instance is alive on this network."""
        assert self.session is not None
        alive = self.topics.alive(self.service)
        found: set[str] = set()
        for reply in self.session.liveliness().get(f"{alive}/**", timeout=2.0):
            if reply.ok is not None:
                found.add(str(reply.ok.key_expr))
        mine = self.settings.instance
        others = sorted(k.rsplit("/", 1)[-1] for k in found if k != alive and k.rsplit("/", 1)[-1] != mine)
        if others or (alive in found and not any(k != alive for k in found)):
            who = f"instance {', '.join(others)}" if others else "an instance without an id"
            raise RigInputError(
                f"{self.service}: rig {self.settings.rig!r} already has a {self.service} running ({who}, "
                f"{self.settings.zenoh.describe()}); refusing to start a second one (stop the other rig, or use "
                "another --rig name or router port)"
            )

    def _open_session(self) -> zenoh.Session | None:
        """Open the zenoh session, retrying with backoff (one plain log line per backoff step) until
        ``open_timeout_s``; then one error naming the endpoint and how to start a router."""
        deadline = None if self.settings.open_timeout_s is None else time.monotonic() + self.settings.open_timeout_s
        delay = 0.1
        attempt = 0
        where = self.settings.zenoh.describe()
        endpoints = ", ".join(self.settings.zenoh.effective()["connect"] or ()) or where
        sec = self.settings.zenoh.security
        while not self._stop.is_set():
            conf = self.settings.zenoh.to_config()
            # a certificate problem is final: say so once, in plain words, instead of retrying
            tls_ok = sec is not None and sec.tls and any(
                tls_preflight(ep, sec, self.settings.zenoh.identity or self.service)
                for ep in self.settings.zenoh.effective()["connect"] or ())
            try:
                session = zenoh.open(conf)
                if attempt:
                    self.log.info("zenoh_connected", endpoint=endpoints, attempts=attempt + 1)
                return session
            except zenoh.ZError as exc:
                attempt += 1
                reason = plain_zenoh_error(exc)
                if tls_ok and sec is not None and sec.auth:
                    who = self.settings.zenoh.identity
                    raise RigInputError(
                        f"{self.service}: the router at {endpoints} accepted TLS but refused the session: user "
                        f"{who!r} with {sec.path(f'{who}.password')} is not in its user list (the router's "
                        f"{sec.certs_dir.name}/users.txt), or the password differs"
                    ) from None
                if deadline is not None and time.monotonic() + delay > deadline:
                    raise RigInputError(
                        f"{self.service}: no zenoh router reachable at {endpoints} after "
                        f"{self.settings.open_timeout_s:g} s ({reason}); start one with `rig router` "
                        "(or `rig up`), or pass --connect ENDPOINT"
                    ) from None
                self.log.warning(
                    "zenoh_unreachable", endpoint=endpoints, attempt=attempt, retry_in_s=round(delay, 2),
                    message=f"no zenoh router at {endpoints} yet; retrying in {delay:g} s "
                    "(start one with `rig router`)", error=reason,
                )
                self._stop.wait(delay)
                delay = min(delay * 2, OPEN_BACKOFF_MAX_S)
        return None

    @property
    def running(self) -> bool:
        """False once :meth:`stop` was called (signal, handler, or test)."""
        return not self._stop.is_set()

    def stop(self, reason: str = "stop") -> None:
        """Ask the service loop to end (thread- and signal-safe)."""
        if not self.stop_reason:
            self.stop_reason = reason
        self._stop.set()
        # Waking the loop from a signal handler must not block on the condition's lock (it may be held by
        # the interrupted frame); poll() waits with a short timeout, so the flag is seen within 50 ms anyway.
        if self._cond.acquire(blocking=False):
            try:
                self._cond.notify_all()
            finally:
                self._cond.release()

    # ---------------------------------------------------------------- declarations
    def _require_session(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError("Node used outside its `with` block")
        return self.session

    def subscribe(
        self, key: str, msg_type: type[M], handler: Callable[[M, int], None], *, check_seq: bool = True
    ) -> InputPort[M]:
        """Subscribe ``key``; ``handler(msg, arrival_ns)`` runs in :meth:`poll`'s thread."""
        port: InputPort[M] = InputPort(self, key, msg_type, handler, check_seq=check_seq)
        port._subscriber = self._require_session().declare_subscriber(key, port._on_sample)
        self._inputs.append(port)
        return port

    def unsubscribe(self, port: InputPort[Any]) -> None:
        """Undeclare one subscription (its counters leave the health record)."""
        if port._subscriber is not None:
            port._subscriber.undeclare()
            port._subscriber = None
        if port in self._inputs:
            self._inputs.remove(port)

    def subscribe_raw(self, key: str, handler: Callable[[str, bytes, int], None]) -> InputPort[Any]:
        """Subscribe ``key`` (wildcards allowed) without decoding: ``handler(key, payload, arrival_ns)``."""
        port: InputPort[Any] = InputPort(self, key, Health, lambda _m, _a: None, check_seq=False)
        port.raw_handler = handler
        port._subscriber = self._require_session().declare_subscriber(key, port._on_sample)
        self._inputs.append(port)
        return port

    def publish(self, key: str, *, express: bool = False, block: bool = True) -> OutputPort:
        """Declare a JSON publisher on ``key``: reliable, and by default blocking when the transmit queue is full
        (``block``; zenoh's default would silently drop samples under load, which shows up as sequence gaps).
        ``express`` sends each sample at once instead of batching (lower latency, more packets)."""
        pub = self._require_session().declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            express=express,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
        )
        port = OutputPort(self, key, pub)
        self._outputs.append(port)
        return port

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        """Answer queries on ``key``; ``handler(query)`` runs in :meth:`poll`'s thread and must reply."""

        def on_query(query: zenoh.Query) -> None:
            self._enqueue(_QUERY_MARK, (handler, query), time.time_ns())

        self._declared.append(self._require_session().declare_queryable(key, on_query))

    # ---------------------------------------------------------------- loop
    def _enqueue(self, port: Any, payload: Any, arrival_ns: int) -> None:
        # Each input (and the queries) is bounded on its own: a full one drops its own oldest message, so
        # a burst on one input (IMU) cannot evict another's (vision).
        with self._cond:
            key = id(port)
            n = self._inbox_counts.get(key, 0)
            if n >= self.settings.inbox_size:
                for i, item in enumerate(self._inbox):
                    if item[0] is port:
                        del self._inbox[i]
                        break
                n -= 1
                if isinstance(port, InputPort):
                    port.stats.queue_drops += 1
            if isinstance(port, InputPort):
                port.stats.received += 1
            self._inbox.append((port, payload, arrival_ns))
            self._inbox_counts[key] = n + 1
            self._cond.notify()

    def poll(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for inputs, dispatch everything queued, publish health when due.

        Returns the number of items dispatched (0 on timeout or stop)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        n = 0
        while True:
            with self._cond:
                while not self._inbox and not self._stop.is_set():
                    now = time.monotonic()
                    remaining = min(deadline, self._next_health_mono) - now
                    if remaining <= 0:
                        break
                    self._cond.wait(min(remaining, 0.05))
                items = list(self._inbox)
                self._inbox.clear()
                self._inbox_counts.clear()
            if items:
                with self.lock:
                    for port, payload, arrival_ns in items:
                        if port is _QUERY_MARK:
                            handler, query = payload
                            try:
                                handler(query)
                            except RigInputError as exc:
                                query.reply_err(json.dumps({"error": str(exc)}))
                            finally:
                                query.drop()
                        else:
                            port._dispatch(payload, arrival_ns)
            n += len(items)
            now = time.monotonic()
            if now >= self._next_health_mono:
                with self.lock:
                    self.publish_health()
            if items or now >= deadline or self._stop.is_set():
                return n

    def sleep_until(self, t_mono: float) -> None:
        """Keep dispatching inputs and health until monotonic time ``t_mono`` (or stop)."""
        while self.running:
            remaining = t_mono - time.monotonic()
            if remaining <= 0:
                return
            self.poll(remaining)

    def spin(self) -> None:
        """Dispatch until stopped (for purely reactive services)."""
        while self.running:
            self.poll(0.25)

    # ---------------------------------------------------------------- health
    def health(self) -> Health:
        """The current health record (resets the per-window counters)."""
        now = time.monotonic()
        window = now - self._last_health_mono
        self._last_health_mono = now
        port = self._health_port
        return Health(
            t_ns=time.time_ns(),
            seq=port.seq if port is not None else 0,
            service=self.service,
            status=self.status,
            host=socket.gethostname(),
            pid=os.getpid(),
            uptime_s=round(now - self._t_start_mono, 3),
            inputs=[p.health(window, now) for p in self._inputs],
            outputs=[p.health(window) for p in self._outputs if p is not port],
            notes=dict(self.notes),
            message=self.message,
        )

    def check_router(self) -> None:
        """A client's link to its router, in the notes: ``router_connected`` and ``router_losses`` (times it was
        found gone; zenoh reconnects a client by itself, so a later health message shows it back). Logged."""
        if self.session is None or (self.settings.zenoh.effective()["mode"] or "client") != "client":
            return
        try:
            connected = any(True for _ in self.session.info.routers_zid())
        except zenoh.ZError:
            return
        was = self.notes.get("router_connected")
        if was is True and not connected:
            self.notes["router_losses"] = int(self.notes.get("router_losses") or 0) + 1
            self.log.warning("router_lost", message="the link to the zenoh router is down; zenoh reconnects")
        elif was is False and connected:
            self.log.info("router_reconnected", losses=self.notes.get("router_losses"))
        self.notes["router_connected"] = connected
        self.notes.setdefault("router_losses", 0)

    def publish_health(self) -> Health:
        """Publish :meth:`health` now and schedule the next one."""
        self.check_router()
        msg = self.health()
        self._next_health_mono = time.monotonic() + self.settings.health_period_s
        if self._health_port is not None:
            self._health_port.put(msg)
        return msg


class Pacer:
    """Maps scenario / sensor time ``t_s`` to the rig clock: ``t_ns = start_ns + t_s·1e9`` (UNIX epoch, ns),
    and waits for it on the monotonic clock while the node keeps dispatching."""

    def __init__(self, node: Node, start_ns: int) -> None:
        self.node = node
        self.start_ns = int(start_ns)
        self._mono0 = time.monotonic() + (self.start_ns - time.time_ns()) / 1e9

    def t_ns(self, t_s: float) -> int:
        """Rig-clock time (ns) of scenario time ``t_s`` (s)."""
        return self.start_ns + round(t_s * 1e9)

    def now_s(self) -> float:
        """Scenario time now (s; negative before the start)."""
        return time.monotonic() - self._mono0

    def wait_until(self, t_s: float) -> None:
        """Dispatch inputs until scenario time ``t_s`` (s) has come (or the node stops)."""
        self.node.sleep_until(self._mono0 + t_s)


# --------------------------------------------------------------------------- configuration
_T = TypeVar("_T")

def settings_from_table(cls: type[_T], table: Mapping[str, Any], where: str, **fixed: Any) -> _T:
    """Build the frozen settings dataclass ``cls`` from a TOML table; unknown keys are rejected with their
    names, lists become tuples, type/range errors come from ``cls.__post_init__``. ``fixed`` overrides."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - names)
    if unknown:
        raise RigInputError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(names))}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
    values.update(fixed)
    try:
        return cls(**values)
    except TypeError as exc:
        raise RigInputError(f"{where}: {exc}") from None
