"""The PNG reader's compiled row filter (:func:`undo_up`), apart from :mod:`services.io.png` so that writing
frames never imports numba."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fusion.filter_kernels import _jit

__all__ = ["compile_kernel", "undo_up"]


def _undo_up(rows: NDArray[np.uint8], out: NDArray[np.uint8]) -> None:
    """``out`` (H, W) = the image of PNG rows (H, W + 1) that all have filter type Up: each row's filter byte
    dropped, the row above added modulo 256."""
    h, w = out.shape
    for j in range(w):
        out[0, j] = rows[0, j + 1]
    for i in range(1, h):
        for j in range(w):
            out[i, j] = out[i - 1, j] + rows[i, j + 1]  # uint8 + uint8 wraps modulo 256, as Up defines


undo_up = _jit(_undo_up, nogil=True)


def compile_kernel() -> None:
    """Compile :func:`undo_up` into numba's cache (``make`` does this once at install)."""
    undo_up(np.zeros((2, 3), dtype=np.uint8), np.zeros((2, 2), dtype=np.uint8))
