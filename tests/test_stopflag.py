"""StopFlag: set from a signal handler while the main thread waits on it (see services/stopflag.py)."""

from __future__ import annotations

import signal
import time

from services.stopflag import POLL_S, StopFlag

SIGNAL_STORM_S = 1.0
"""How long SIGALRM fires every 200 µs at the waiting main thread."""


def test_wait_times_out_and_returns_promptly_once_set() -> None:
    flag = StopFlag()
    t0 = time.monotonic()
    assert flag.wait(0.05) is False
    assert time.monotonic() - t0 >= 0.05
    flag.set()
    assert flag.is_set() and flag.wait(10.0) is True


def test_set_from_a_signal_handler_never_deadlocks_a_waiter() -> None:
    """Every alarm sets the flag the main thread is waiting on, at whatever bytecode it happens to be.

    set() takes no lock, so a handler landing anywhere in wait() cannot block on it: every wait must end,
    each within the poll period of its set()."""
    current: list[StopFlag] = [StopFlag()]
    fired = [0]

    def on_alarm(_sig: int, _frame: object) -> None:
        fired[0] += 1
        current[0].set()

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, 0.0002, 0.0002)
    ended = 0
    try:
        t_end = time.monotonic() + SIGNAL_STORM_S
        while time.monotonic() < t_end:
            flag = StopFlag()
            current[0] = flag
            t0 = time.monotonic()
            flag.wait(1.0)
            assert time.monotonic() - t0 < 1.0 - POLL_S  # ended by a set(), not by the timeout
            ended += 1
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0, 0)
        signal.signal(signal.SIGALRM, old)
    assert fired[0] > 100 and ended > 0.5 * SIGNAL_STORM_S / POLL_S  # each wait sees its set() within POLL_S
