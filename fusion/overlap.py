"""Offline work overlapped on a second CPU (``rig fuse``): whether there is one, and large tables whose fresh pages
a helper thread touches while this one computes.

A table of a few hundred MB costs its first write a page fault per page (the kernel zeroing it): about a tenth of
``rig fuse``'s CPU on a 300 s, 1 kHz file. :class:`PrefaultedTables` has a thread write zeros into them while the
caller runs the reference filter's first samples (Python, which the thread does not wait for: numpy's fill releases
the GIL), so the compiled passes that fill them later find their pages present. With one CPU nothing is overlapped.
"""

from __future__ import annotations

import os
import threading

import numpy as np
from numpy.typing import NDArray

__all__ = ["PrefaultedTables", "second_cpu"]

FloatArray = NDArray[np.float64]


def second_cpu() -> bool:
    """True when this process may run on two CPUs or more (``os.sched_getaffinity``, else ``os.cpu_count``)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # (no sched_getaffinity on this platform)
        cpus = os.cpu_count() or 1
    return cpus >= 2


class PrefaultedTables:
    """float64 tables of the given shapes, zero-filled; with a second CPU by a helper thread started here.

    :meth:`tables` waits for the thread and returns them: the caller must not touch them before (the thread writes
    every element). Without a second CPU (or ``threaded=False``) they are ``np.zeros`` and nothing waits."""

    def __init__(self, shapes: list[tuple[int, ...]], *, threaded: bool | None = None) -> None:
        if threaded is None:
            threaded = second_cpu()
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        if not threaded:
            self._tables = [np.zeros(s) for s in shapes]
            return
        self._tables = [np.empty(s) for s in shapes]
        self._thread = threading.Thread(target=self._touch, name="rig-prefault", daemon=True)
        self._thread.start()

    def _touch(self) -> None:
        try:
            for a in self._tables:
                a.fill(0.0)
        except BaseException as exc:  # (raised in the caller's thread by tables())
            self._error = exc

    def tables(self) -> list[FloatArray]:
        """The tables, once the helper thread has filled them; its error, if any, raised here."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None
            if self._error is not None:
                raise RuntimeError(f"filling the offline tables failed: {self._error!r}") from self._error
        return self._tables
