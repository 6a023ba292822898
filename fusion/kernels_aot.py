"""The offline kernels compiled ahead of time (numba's ``pycc``) into one extension module, ``fusion/_kernels_aot``.

A process that loads it never imports numba: numba's import and the first use of its JIT (loading the target and
the cached kernels) cost about 0.7 s of CPU, more than the whole 300,000-sample fused pass of ``rig fuse``.
``make`` builds it after installing (``python -m fusion.kernels_aot``, about a minute of CPU, a C compiler
needed); without it, or after an edit of the kernels' source (the module records a hash of it), the same kernels
run through numba's JIT with its disk cache. ``RIG_FUSION_AOT=0`` ignores the module.

Exported (the same functions as the JIT runs, with fixed argument types): :func:`fusion.filter_kernels.run_batch`,
the CSV kernels of :mod:`fusion.csv_kernels` and the output rows of :mod:`fusion.output_kernels`; the CSV writer in
a second module without numba's reference counting (:data:`PLAIN_MODULE`). Every exported function releases the
GIL while it runs (the CSV writer formats on two threads).
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = ["AOT_ENV", "MODULE", "PLAIN_MODULE", "build", "load", "load_plain", "source_hash"]

AOT_ENV = "RIG_FUSION_AOT"
MODULE = "_kernels_aot"
PLAIN_MODULE = "_kernels_aot_plain"
"""A second module, built without numba's reference counting (NRT), for :data:`PLAIN` kernels: they allocate
nothing, and the counting of their buffer through the inlined helpers costs the CSV writer ~13 % of its time."""
PLAIN = ("format_rows",)
_HERE = Path(__file__).resolve().parent
_SOURCES = ("filter_kernels.py", "csv_kernels.py", "output_kernels.py")

_F1, _F2, _F3, _I1, _U1 = "float64[::1]", "float64[:, ::1]", "float64[:, :, ::1]", "int64[::1]", "uint8[::1]"
SIGNATURES = {
    "run_batch": (
        "_run_batch_k",
        f"int64({_F1}, {_F2}, {_F2}, {_F1}, {_F1}, {_F2}, {_F3}, {_F1}, {_F2}, {_F1}, {_I1}, {_F1}, {_F1}, {_I1},"
        f" {_F2}, {_I1}, int64, float64)",
    ),
    "format_rows": ("_format_rows_k", f"int64({_F2}, {_I1}, {_I1}, {_I1}, {_I1}, boolean, {_U1}, {_I1})"),
    "parse_rows": ("_parse_rows_k", f"int64({_U1}, {_F2})"),
    "fused_rows": (
        "_fused_rows_k",
        f"int64({_F2}, int64, int64, {_F1}, float64, {_F2}, {_F2}, boolean, float64, {_F2}, {_F3}, {_F2})",
    ),
}
"""Exported name → (kernel in its module, numba signature)."""


def source_hash() -> int:
    """CRC-32 of the kernels' source files (the module is used only when it was built from these)."""
    crc = 0
    for name in _SOURCES:
        crc = zlib.crc32((_HERE / name).read_bytes(), crc)
    return crc


_LOADED: list[ModuleType | None] = []


def load() -> ModuleType | None:
    """The ahead-of-time module if it is built from the current sources (and not disabled), else None (once per
    process)."""
    if _LOADED:
        return _LOADED[0]
    mod: ModuleType | None = None
    if os.environ.get(AOT_ENV, "1") != "0":
        try:
            import importlib

            mod = importlib.import_module(f"fusion.{MODULE}")
            if int(mod.source_hash()) != source_hash():
                mod = None  # built from other sources: the JIT compiles the current ones
        except (ImportError, OSError, AttributeError):
            mod = None
    _LOADED.append(mod)
    return mod


def load_plain() -> ModuleType | None:
    """The module of the :data:`PLAIN` kernels, where :func:`load` gives the main one and it is built from the same
    sources; else None."""
    main = load()
    if main is None:
        return None
    try:
        import importlib

        mod = importlib.import_module(f"fusion.{PLAIN_MODULE}")
        return mod if int(mod.source_hash()) == int(main.source_hash()) else None
    except (ImportError, OSError, AttributeError):
        return None


def build(out_dir: Path = _HERE) -> Path:
    """Compile the exported kernels into ``out_dir/_kernels_aot*.so`` and the :data:`PLAIN` ones into
    ``out_dir/_kernels_aot_plain*.so`` (for this machine's CPU); returns the first's path."""
    from fusion import csv_kernels, filter_kernels, output_kernels

    filter_kernels._bind()  # (the helpers' names bound to their compiled versions, as the JIT has them)
    csv_kernels._bind()
    output_kernels._bind()
    crc = source_hash()

    def _source_hash() -> int:
        return crc

    with _gil_released():
        for module_name, names, nrt in (
            (PLAIN_MODULE, PLAIN, False),  # (first: a process loads the main one only when both are current)
            (MODULE, tuple(n for n in SIGNATURES if n not in PLAIN), True),
        ):
            _compile(module_name, names, nrt, out_dir, _source_hash)
    return next(out_dir.glob(f"{MODULE}.*so"))


@contextmanager
def _gil_released() -> Iterator[None]:
    """pycc's compile flags with ``release_gil`` set while the modules are built: every exported function releases
    the GIL while it runs (none touches a Python object), so that the CSV writer's threads format side by side.
    (pycc has no option for it: its module compiler builds its ``Flags`` itself.)"""
    import numba.pycc.compiler as pycc_compiler

    base = pycc_compiler.Flags  # type: ignore[attr-defined]

    class _NoGilFlags(base):  # type: ignore[misc,valid-type]
        def __init__(self, *args: Any) -> None:  # (numba copies flags as type(flags)(flags))
            super().__init__(*args)
            self.release_gil = True

    pycc_compiler.Flags = _NoGilFlags  # type: ignore[attr-defined]
    try:
        yield
    finally:
        pycc_compiler.Flags = base  # type: ignore[attr-defined]


def _compile(module_name: str, names: tuple[str, ...], nrt: bool, out_dir: Path, source_hash_fn: Any) -> None:
    """One extension module ``module_name`` of the exported kernels ``names`` (numba's reference counting ``nrt``)."""
    from numba.pycc import CC  # type: ignore[attr-defined]

    from fusion import csv_kernels, filter_kernels, output_kernels

    cc = CC(module_name)  # type: ignore[no-untyped-call]
    cc.output_dir = str(out_dir)
    cc.target_cpu = "host"
    cc.verbose = False
    cc.use_nrt = nrt
    for name in names:
        kernel, sig = SIGNATURES[name]
        module = next(m for m in (filter_kernels, csv_kernels, output_kernels) if hasattr(m, kernel))
        cc.export(name, sig)(getattr(module, kernel))  # type: ignore[no-untyped-call]
    cc.export("source_hash", "int64()")(source_hash_fn)  # type: ignore[no-untyped-call]
    cc.compile()


if __name__ == "__main__":
    import time

    t0 = time.process_time()
    path = build()
    print(f"{path}: {time.process_time() - t0:.1f} s of CPU")
