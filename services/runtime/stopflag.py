"""A stop request that a signal handler may set.

``threading.Event.set()`` takes the event's internal, non-reentrant lock. A Python signal handler runs in the
main thread between two bytecodes, so when the main thread is inside ``Event.wait()`` holding that lock (on
entry, or re-acquiring it after a timeout), ``set()`` from the handler would wait for itself. This is
reproduced here: with the main thread spinning on ``Event.wait(0)``, the first signal whose handler calls
``set()`` hangs the process (tests/test_stopflag.py, with Event in place of StopFlag). One CI run saw ``rig
imu emulate`` ignore SIGTERM for 10 s, most likely this. :class:`StopFlag` has the same
``set``/``is_set``/``wait`` interface without the risk: ``set()`` only assigns a bool (atomic under the GIL)
and ``wait()`` polls in short sleeps.
"""

from __future__ import annotations

import math
import time

__all__ = ["POLL_S", "StopFlag"]

POLL_S = 0.02
"""Longest delay (s) between :meth:`StopFlag.set` and a waiter seeing it."""


class StopFlag:
    """Signal- and thread-safe stop request (see the module docstring for why not ``threading.Event``)."""

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        """Request the stop; safe from signal handlers and any thread (takes no lock)."""
        self._set = True

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float | None = None) -> bool:
        """Sleep until set or ``timeout`` seconds passed; True if set."""
        deadline = math.inf if timeout is None else time.monotonic() + max(0.0, timeout)
        while not self._set:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            time.sleep(min(POLL_S, remaining))
        return True
