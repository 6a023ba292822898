"""Work overlapped on a second CPU (fusion.overlap): the tables filled by a helper thread, its errors raised in the
caller's thread, nothing threaded with one CPU."""

from __future__ import annotations

import types

import numpy as np
import pytest

from fusion import formats, overlap
from fusion.overlap import PrefaultedTables


def test_prefaulted_tables_are_zeros_threaded_or_not() -> None:
    for threaded in (True, False):
        tables = PrefaultedTables([(1000, 7), (10, 3, 3)], threaded=threaded)
        a, b = tables.tables()
        assert a.shape == (1000, 7) and b.shape == (10, 3, 3)
        assert not np.any(a) and not np.any(b) and a.dtype == np.float64


def test_a_failure_of_the_helper_thread_is_raised_by_tables(monkeypatch: pytest.MonkeyPatch) -> None:
    class _NoPages:
        def fill(self, value: float) -> None:
            raise MemoryError("no pages")

    monkeypatch.setattr(overlap, "np", types.SimpleNamespace(empty=lambda shape: _NoPages(), zeros=np.zeros))
    tables = PrefaultedTables([(4,)], threaded=True)
    with pytest.raises(RuntimeError, match="filling the offline tables failed: MemoryError") as info:
        tables.tables()
    assert isinstance(info.value.__cause__, MemoryError)


def test_one_cpu_runs_nothing_beside(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(overlap.os, "sched_getaffinity", lambda pid: {0})
    assert not overlap.second_cpu()
    assert formats.writer_threads() == 1
    assert PrefaultedTables([(3,)])._thread is None
    monkeypatch.setattr(overlap.os, "sched_getaffinity", lambda pid: {0, 1})
    assert overlap.second_cpu() and formats.writer_threads() == 2
