"""Offline work overlapped on a second CPU (``rig fuse``): whether there is one, and large tables whose fresh pages
a helper thread touches while this one computes.

A table of a few hundred MB costs its first write a page fault per page (the kernel zeroing it): about a tenth of
``rig fuse``'s CPU on a 300 s, 1 kHz file. :class:`PrefaultedTables` has a thread write zeros into them, one after
the other, while the caller runs the reference filter's first samples and the compiled pass (numpy's fill releases
the GIL), so the compiled passes that fill them find their pages present. With one CPU nothing is overlapped.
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
    """float64 tables of the given shapes, zero-filled; with a second CPU by a helper thread started here, in order.

    :meth:`table` waits until its table is filled and returns it (the caller must not touch a table before: the
    thread writes every element), so that a table needed first is ready while the next ones are still being
    filled. Without a second CPU (or ``threaded=False``) they are ``np.zeros`` and nothing waits."""

    def __init__(self, shapes: list[tuple[int, ...]], *, threaded: bool | None = None) -> None:
        if threaded is None:
            threaded = second_cpu()
        self._error: BaseException | None = None
        self._filled = [threading.Event() for _ in shapes]
        self._thread: threading.Thread | None = None
        if not threaded:
            self._tables = [np.zeros(s) for s in shapes]
            for e in self._filled:
                e.set()
            return
        self._tables = [np.empty(s) for s in shapes]
        self._thread = threading.Thread(target=self._touch, name="rig-prefault", daemon=True)
        self._thread.start()

    def _touch(self) -> None:
        try:
            for a, filled in zip(self._tables, self._filled, strict=True):
                a.fill(0.0)
                filled.set()
        except BaseException as exc:  # (raised in the caller's thread by table())
            self._error = exc
        finally:
            for e in self._filled:
                e.set()

    def table(self, i: int) -> FloatArray:
        """Table ``i``, once the helper thread has filled it; the thread's error, if any, raised here."""
        self._filled[i].wait()
        if self._error is not None:
            raise RuntimeError(f"filling the offline tables failed: {self._error!r}") from self._error
        return self._tables[i]

    def tables(self) -> list[FloatArray]:
        """Every table (:meth:`table` of each)."""
        return [self.table(i) for i in range(len(self._tables))]
