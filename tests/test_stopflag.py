"""StopFlag: set from a signal handler while the main thread waits on it (see services/runtime/stopflag.py)."""

from __future__ import annotations

import os
import signal
import threading
import time
from typing import Any

from services.runtime.stopflag import StopFlag

SIGNALS = 300
"""Signals sent at the waiting main thread."""
HANDLER_DEADLINE_S = 2.0
"""A handler not done this long after its signal is stuck."""


def test_wait_times_out_and_returns_promptly_once_set() -> None:
    flag = StopFlag()
    t0 = time.monotonic()
    assert flag.wait(0.05) is False
    assert time.monotonic() - t0 >= 0.05
    flag.set()
    assert flag.is_set() and flag.wait(10.0) is True


def test_set_from_a_signal_handler_never_deadlocks_a_waiter() -> None:
    """Signals sent to the process while the main thread spins on ``wait(0)`` must each be handled.

    Each SIGUSR1's handler sets the flag the main thread is waiting on. With ``threading.Event`` in place of
    StopFlag the first one deadlocks (the handler's set() waits for the lock the interrupted wait() holds);
    the watchdog then sends SIGUSR2, whose handler raises out of the stuck set(), and the test fails."""
    current: list[Any] = [StopFlag()]
    handled = [0]
    stuck: list[int] = []

    def on_usr1(_sig: int, _frame: object) -> None:
        current[0].set()
        handled[0] += 1

    def on_usr2(_sig: int, _frame: object) -> None:
        raise TimeoutError("a signal handler's set() is stuck")

    def sender() -> None:
        for i in range(SIGNALS):
            before = handled[0]
            os.kill(os.getpid(), signal.SIGUSR1)
            t0 = time.monotonic()
            while handled[0] == before:
                if time.monotonic() - t0 > HANDLER_DEADLINE_S:
                    stuck.append(i)
                    os.kill(os.getpid(), signal.SIGUSR2)
                    return
                time.sleep(0.0005)

    old = {sig: signal.signal(sig, h) for sig, h in ((signal.SIGUSR1, on_usr1), (signal.SIGUSR2, on_usr2))}
    thread = threading.Thread(target=sender, daemon=True)
    try:
        thread.start()
        while thread.is_alive():
            flag = StopFlag()
            current[0] = flag
            flag.wait(0)
    finally:
        thread.join(5)
        for sig, h in old.items():
            signal.signal(sig, h)
    assert not stuck and handled[0] == SIGNALS
