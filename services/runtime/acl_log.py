"""The router's log of refused publications and queries (``acl_denied``).

Zenoh reports access-control decisions only as Rust trace lines on the process's standard output, one per
decision (allowed ones too). :func:`start_denial_log` points file descriptor 1 of the router process at a
pipe, turns on that one trace target, and a thread keeps only the refusals of what a session *sent*
(``ingress``: a put, or a query under ``fusion/``), logging the first of each (user, action, key) at once
and a count per (user, action, key) every :data:`SUMMARY_EVERY_S`. Everything else zenoh writes there
(warnings and errors) is passed on to stderr without the Rust source locations.

Call it once, in a process of its own, before the first zenoh session opens (zenoh's log setup is
process-wide and can be made only once).
"""

from __future__ import annotations

import os
import re
import sys
import threading
import time
from collections import Counter
from typing import Final

import zenoh

from services.runtime.node import Logger

__all__ = ["SUMMARY_EVERY_S", "DenialLog", "start_denial_log"]

SUMMARY_EVERY_S: Final = 10.0
PENDING_S: Final = 0.2
"""An uncached decision waits this long for the rest of a declaration's evaluation before it counts."""
_ANSI: Final = re.compile(r"\x1b\[[0-9;]*m")
_DENIED: Final = re.compile(
    r"(?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? is unauthorized to "
    r"(?P<action>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)"
)
_USER: Final = re.compile(r"Username\((?P<user>[^)]*)\)")
_CN: Final = re.compile(r"CertCommonName\((?P<cn>[^)]*)\)")
_LOCATION: Final = re.compile(r"\s+at\s+\S+?\.rs:\d+\.?")
_ZENOH_LINE: Final = re.compile(r"^\S+\s+(?P<level>[A-Z]+)\s+(?:\S+\s+)?ThreadId\(\d+\)\s+(?P<text>.*)$")
_HINT: Final = re.compile(r"\s*Hint: increase the system open file limit\.?")
_FILTER: Final = "warn,zenoh::net::routing::interceptor::access_control=trace"


class DenialLog:
    """Parses zenoh's access-control trace lines; counts and logs refusals."""

    def __init__(self, log: Logger) -> None:
        self.log = log
        self.users: dict[str, str] = {}
        """zenoh session id → user name (or certificate common name), from the uncached decision lines."""
        self.counts: Counter[tuple[str, str, str]] = Counter()
        self._reported: Counter[tuple[str, str, str]] = Counter()
        self._declared: set[tuple[str, str]] = set()
        self._pending: list[tuple[float, str, str, str]] = []
        self.lock = threading.Lock()

    def feed(self, raw_line: str) -> None:
        """One line of zenoh's output."""
        line = _ANSI.sub("", raw_line).rstrip()
        m = _DENIED.search(line)
        if m is None:
            if " is authorized to " in line or "access_control" in line or not line.strip():
                return
            w = _ZENOH_LINE.match(line)
            text = _LOCATION.sub("", _HINT.sub("", w["text"] if w else line)).strip()
            self.log.log("error" if w and w["level"] == "ERROR" else "warning", "zenoh", message=text)
            return
        zid = m["zid"]
        if m["subject"]:
            um, cm = _USER.search(m["subject"]), _CN.search(m["subject"])
            self.users[zid] = um["user"] if um else (cm["cn"] if cm else zid)
        action, key = m["action"].lower(), m["key"]
        if m["flow"] != "ingress":
            return  # what the router would forward to a session: not something the session tried
        with self.lock:
            if action == "delete" and m["cached"] is None:
                # zenoh evaluates every action on a key once when a session declares it (a subscription, a
                # publisher); no rig process deletes, so a delete decision marks that evaluation in advance
                self._declared.add((zid, key))
                return
            if not (action == "put" or (action == "query" and "/fusion/" in key)):
                return
            if m["cached"] is not None:
                self._count(zid, action, key)  # a message on a declared publisher: always a real refusal
            else:
                self._pending.append((time.monotonic(), zid, action, key))

    def flush(self, min_age_s: float = PENDING_S) -> None:
        """Decide the uncached decisions older than ``min_age_s``: refusals unless they were part of a
        declaration's evaluation in advance."""
        now = time.monotonic()
        with self.lock:
            keep: list[tuple[float, str, str, str]] = []
            for item in self._pending:
                t, zid, action, key = item
                if now - t < min_age_s:
                    keep.append(item)
                elif (zid, key) not in self._declared:
                    self._count(zid, action, key)
            self._pending = keep

    def _count(self, zid: str, action: str, key: str) -> None:
        who = self.users.get(zid, zid)
        item = (who, action, key)
        first = item not in self.counts
        self.counts[item] += 1
        if first:
            self.log.warning("acl_denied", user=who, action=action, key=key, session=zid,
                             message=f"refused: {who} may not {action} on {key}")

    def summary(self) -> None:
        """Log the refusals counted since the last summary (nothing if none)."""
        self.flush()
        with self.lock:
            new = {k: n - self._reported[k] for k, n in self.counts.items() if n > self._reported[k]}
            self._reported = Counter(self.counts)
        for (who, action, key), n in sorted(new.items()):
            self.log.warning("acl_denied_count", user=who, action=action, key=key, count=n,
                             total=self.counts[(who, action, key)])


def start_denial_log(log: Logger) -> DenialLog:
    """Capture zenoh's output of this process (fd 1) and start the reader and summary threads."""
    read_fd, write_fd = os.pipe()
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(write_fd, 1)
    os.close(write_fd)
    sys.stdout = os.fdopen(saved, "w", buffering=1, closefd=True)  # Python's own prints keep the old stdout
    zenoh.init_log_from_env_or(_FILTER)
    denials = DenialLog(log)

    def reader() -> None:
        with os.fdopen(read_fd, "r", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                denials.feed(line)

    def summaries() -> None:
        next_summary = time.monotonic() + SUMMARY_EVERY_S
        while True:
            time.sleep(PENDING_S / 2)
            denials.flush()
            if time.monotonic() >= next_summary:
                next_summary += SUMMARY_EVERY_S
                denials.summary()

    threading.Thread(target=reader, name="acl-log", daemon=True).start()
    threading.Thread(target=summaries, name="acl-summary", daemon=True).start()
    return denials
