"""Compiled (numba) CSV text formatting: the printf formats of :mod:`fusion.formats`, written byte for byte.

:func:`format_rows` writes whole tables of ``%.Nf`` and ``%.Ng`` cells into one byte buffer, the same text as
Python's ``%`` operator (``numpy.savetxt``) writes: the decimal digits are the exactly rounded ones (round half to
even on exact ties, as Python's correctly rounded formatting does). Exactness comes from an error-free product:
``x · 10^k`` (10^k exact in float64 for k ≤ 22) is split into ``p + e`` exactly (Dekker's product), and the
rounding decision compares that exact sum with the half-integer. A cell outside the exact range (``|x · 10^N|``
≥ 2^52 for ``f``, a power of ten beyond 10^22 or a negative one for ``g``, infinities) marks its row: the caller
formats those rows with Python's ``%`` (:mod:`fusion.formats`).

NaN is ``nan`` (Python never writes ``-nan``), or an empty cell in the columns that allow it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from types import ModuleType

__all__ = ["KIND_F", "KIND_G", "format_rows"]

KIND_F = 0
"""``%.Nf``"""
KIND_G = 1
"""``%.Ng``"""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_SPLIT = 134217729.0  # 2^27 + 1 (Dekker's split of a float64 into two 26-bit halves)
_P10 = np.array([10.0**k for k in range(23)])  # exact in float64
_I10 = np.array([10**k for k in range(19)], dtype=np.int64)
_DIGIT_PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), dtype=np.uint8).copy()
_MAX_F = 4503599627370496.0  # 2^52: below it, x·10^N's integer and fractional parts are exact in float64


def _g_tables() -> tuple[IntArray, FloatArray]:
    """Per biased binary exponent ``eb`` (0–2046): ⌊log10 2^(eb−1023)⌋ and the correctly rounded float64 of 10 to
    one more: ⌊log10 x⌋ = X + (x ≥ T) but where T's rounding differs from the power of ten (subnormals: a low
    guess, then outside the exact range)."""
    xs = [math.floor((eb - 1023) * 0.30102999566398120) if eb else -324 for eb in range(2047)]
    ts = [float(10 ** (v + 1)) if v + 1 >= 0 else 1 / 10 ** -(v + 1) for v in xs]
    return np.array(xs, dtype=np.int64), np.array(ts)


_G_X, _G_T = _g_tables()


def _two_prod(a: float, b: float) -> tuple[float, float]:
    """(p, e) with p = fl(a·b) and p + e = a·b exactly (Dekker; no overflow or underflow in range)."""
    p = a * b
    t = _SPLIT * a
    ah = t - (t - a)
    al = a - ah
    t = _SPLIT * b
    bh = t - (t - b)
    bl = b - bh
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


def _round_scaled(ax: float, k: int) -> int:
    """round-half-even(ax · 10^k) exactly, for ax ≥ 0, 0 ≤ k ≤ 22 and ax · 10^k < 2^52."""
    p = ax * _P10[k]
    f = math.floor(p)
    d = p - f  # exact; the exact product is f + d + e with |e| ≤ ulp(p)/2 ≤ 2^-53 p
    if abs(d - 0.5) > p * 2.3e-16:  # far from the half-integer: the rounded product decides
        return int(f) + 1 if d > 0.5 else int(f)
    p, e = _two_prod(ax, _P10[k])  # (the same p)
    t = d - 0.5  # exact (Sterbenz, d ≥ 1/4 here): d + e − 1/2 = t + e, compared exactly with 0
    if t > -e:
        return int(f) + 1
    if t < -e:
        return int(f)
    fi = int(f)
    return fi + 1 if fi % 2 == 1 else fi  # an exact tie: to even


def _n_digits(v: int) -> int:
    """Decimal digits of v ≥ 0 (1 for 0)."""
    n = 1
    while n < 19 and v >= _I10[n]:
        n += 1
    return n


def _put_digits(buf: Any, pos: int, v: int, n: int) -> int:
    """The last ``n`` decimal digits of v ≥ 0 (zero-padded) at ``pos``, two at a time; returns the new position."""
    u = np.uint64(v)
    i = pos + n
    while i - pos >= 2:
        q = u // np.uint64(100)
        r = u - q * np.uint64(100)
        r2 = r + r  # (unsigned: the table index needs no negative-index wrap-around)
        buf[i - 1] = _DIGIT_PAIRS[r2 + np.uint64(1)]
        buf[i - 2] = _DIGIT_PAIRS[r2]
        u = q
        i -= 2
    if i > pos:
        buf[i - 1] = np.uint8(48 + u)
    return pos + n


def _put_uint(buf: Any, pos: int, v: int, width: int) -> int:
    """Decimal digits of v ≥ 0, zero-padded to ``width`` (at least one digit); returns the new position."""
    return _put_digits(buf, pos, v, max(_n_digits(v), width))


def _put_small(buf: Any, pos: int, v: int) -> int:
    """Decimal digits of v ≥ 0 (no padding; up to 999 without a loop); returns the new position."""
    if v < 10:
        buf[pos] = np.uint8(48 + v)
        return pos + 1
    if v < 100:
        buf[pos] = _DIGIT_PAIRS[2 * v]
        buf[pos + 1] = _DIGIT_PAIRS[2 * v + 1]
        return pos + 2
    if v < 1000:
        q = v // 100
        r = v - q * 100
        buf[pos] = np.uint8(48 + q)
        buf[pos + 1] = _DIGIT_PAIRS[2 * r]
        buf[pos + 2] = _DIGIT_PAIRS[2 * r + 1]
        return pos + 3
    return _put_uint(buf, pos, v, 1)


def _cell_f_c(buf: Any, pos: int, x: float, prec: int, scale_f: float, scale_i: int) -> int:
    """``%.{prec}f`` of finite x for 1 ≤ prec ≤ 22 given as constants with ``scale_f`` = 10.0^prec (exact) and
    ``scale_i`` = 10^prec (inlined with literals: the loop over the fraction digits unrolled, the division by
    10^prec a multiplication); −1: outside the exact range."""
    ax = abs(x)
    p = ax * scale_f
    if not p < _MAX_F:
        return -1
    f = math.floor(p)
    d = p - f  # exact; the exact product is f + d + e with |e| ≤ ulp(p)/2 ≤ 2^-53 p
    # far from the half-integer the rounded product decides; near it, the exact product
    D = int(f) + (1 if d > 0.5 else 0) if abs(d - 0.5) > p * 2.3e-16 else _round_scaled(ax, prec)
    buf[pos] = 45  # '-' (also for −0 and values rounding to 0, as printf), kept only for a negative sign
    pos += 1 if math.copysign(1.0, x) < 0.0 else 0
    ip = D // scale_i
    pos = _put_small(buf, pos, ip)
    buf[pos] = 46
    return _put_digits(buf, pos + 1, D - ip * scale_i, prec)


def _cell_f(buf: Any, pos: int, x: float, prec: int) -> int:
    """``%.{prec}f`` of finite x; −1: outside the exact range."""
    if prec == 6:
        return _cell_f_c(buf, pos, x, 6, 1e6, 1_000_000)
    if prec == 9:
        return _cell_f_c(buf, pos, x, 9, 1e9, 1_000_000_000)
    if prec == 8:
        return _cell_f_c(buf, pos, x, 8, 1e8, 100_000_000)
    if prec == 3:
        return _cell_f_c(buf, pos, x, 3, 1e3, 1_000)
    return _cell_f_any(buf, pos, x, prec)


def _cell_f_any(buf: Any, pos: int, x: float, prec: int) -> int:
    """``%.{prec}f`` of finite x (any precision up to 22); −1: outside the exact range."""
    ax = abs(x)
    if ax * _P10[prec] >= _MAX_F:
        return -1
    D = _round_scaled(ax, prec)
    if math.copysign(1.0, x) < 0.0:
        buf[pos] = 45  # '-' (also for −0 and values rounding to 0, as printf)
        pos += 1
    scale = _I10[prec]
    ip = int(ax)  # (the integer part without a division by the variable scale; + 1 where the rounding carried)
    frac = D - ip * scale
    if frac >= scale:
        ip += 1
        frac -= scale
    pos = _put_uint(buf, pos, ip, 1)
    if prec > 0:
        buf[pos] = 46
        pos += 1
        pos = _put_digits(buf, pos, frac, prec)
    return pos


def _cell_g(buf: Any, pos: int, x: float, prec: int) -> int:
    """``%.{prec}g`` of finite x; −1: outside the exact range."""
    if prec == 6:
        return _cell_g_c(buf, pos, x, 6)
    if prec == 9:
        return _cell_g_c(buf, pos, x, 9)
    return _cell_g_c(buf, pos, x, prec)


def _put_sig(buf: Any, pos: int, D: int, nd: int, prec: int) -> int:
    """The ``nd`` digits of D at ``pos`` (the loop unrolled for the common ``nd == prec``, a constant inlined)."""
    if nd == prec:
        return _put_digits(buf, pos, D, prec)
    return _put_digits(buf, pos, D, nd)


def _cell_g_c(buf: Any, pos: int, x: float, prec: int) -> int:
    """``%.{prec}g`` of finite x (``prec`` a constant where inlined from :func:`_cell_g`); −1: outside the exact
    range."""
    if prec == 0:
        prec = 1
    if prec > 15:  # (the significant digits would not stay below 2^52)
        return -1
    neg = math.copysign(1.0, x) < 0.0
    ax = abs(x)
    if ax == 0.0:
        if neg:
            buf[pos] = 45
            pos += 1
        buf[pos] = 48
        return pos + 1
    if ax < _P10[prec] and ax == math.floor(ax):  # an integer below 10^prec (a count, flags): its digits
        buf[pos] = 45
        pos += 1 if neg else 0
        return _put_uint(buf, pos, int(ax), 1)
    # ⌊log10 ax⌋ guessed from the binary exponent and one comparison (exact but at a power of ten's rounding,
    # which the loop below corrects, as where the rounding carries)
    eb = np.float64(ax).view(np.int64) >> 52  # (the biased exponent: ax > 0)
    X = _G_X[eb] + (1 if ax >= _G_T[eb] else 0)
    lo, hi = _I10[prec - 1], _I10[prec]
    D = 0
    for _ in range(4):
        k = prec - 1 - X
        if k < 0 or k > 22:
            return -1
        D = _round_scaled(ax, k)
        if hi <= D:
            X += 1
        elif lo > D:
            X -= 1
        else:
            break
    else:
        return -1
    buf[pos] = 45
    pos += 1 if neg else 0
    # significant digits, trailing zeros dropped
    nd = prec
    while nd > 1 and D % 10 == 0:
        D //= 10
        nd -= 1
    # D has nd digits: written once, then the decimal point moved in (no division by a variable power of ten)
    if -4 <= X < prec:
        if X >= 0:
            n_int = X + 1
            pos = _put_sig(buf, pos, D, nd, prec)
            if nd <= n_int:  # an integer: zeros up to the units
                for _ in range(n_int - nd):
                    buf[pos] = 48
                    pos += 1
            else:
                for i in range(nd - n_int):  # the fraction digits one place right, the point before them
                    buf[pos - i] = buf[pos - i - 1]
                buf[pos - (nd - n_int)] = 46
                pos += 1
        else:
            buf[pos] = 48
            buf[pos + 1] = 46
            pos += 2
            for _ in range(-X - 1):
                buf[pos] = 48
                pos += 1
            pos = _put_sig(buf, pos, D, nd, prec)
    else:
        pos = _put_sig(buf, pos + 1, D, nd, prec)  # (one place free for the leading digit)
        start = pos - nd - 1
        buf[start] = buf[start + 1]
        if nd > 1:
            buf[start + 1] = 46
        else:
            pos -= 1
        buf[pos] = 101  # 'e'
        buf[pos + 1] = 45 if X < 0 else 43
        aX = abs(X)  # (≤ 22 here: k within 0..22)
        buf[pos + 2] = _DIGIT_PAIRS[2 * aX]
        buf[pos + 3] = _DIGIT_PAIRS[2 * aX + 1]
        pos += 4
    return pos


def _format_rows_k(
    data: FloatArray,
    kind: IntArray,
    prec: IntArray,
    empty_nan: IntArray,
    us: IntArray,
    use_us: bool,
    buf: Any,
    ends: IntArray,
) -> int:
    """Rows of ``data`` (n, m) as text lines into ``buf``; ``ends[i]`` the end of row i (a row outside the exact
    range is left empty, its ``ends`` negative). ``use_us``: column 0 from the integer microseconds ``us``.
    Returns the number of rows left to the caller."""
    n, m = data.shape
    pos = 0
    bad = 0
    for i in range(n):
        start = pos
        ok = True
        for j in range(m):
            if j > 0:
                buf[pos] = 44
                pos += 1
            if j == 0 and use_us:
                u = us[i]
                if u < 0:
                    buf[pos] = 45
                    pos += 1
                    u = -u
                pos = _put_uint(buf, pos, u // 1_000_000, 1)
                buf[pos] = 46
                pos = _put_digits(buf, pos + 1, u % 1_000_000, 6)
                continue
            x = data[i, j]
            if math.isnan(x):
                if empty_nan[j] == 0:
                    buf[pos] = 110
                    buf[pos + 1] = 97
                    buf[pos + 2] = 110
                    pos += 3
                continue
            if math.isinf(x):
                ok = False
                break
            r = _cell_f(buf, pos, x, prec[j]) if kind[j] == KIND_F else _cell_g(buf, pos, x, prec[j])
            if r < 0:
                ok = False
                break
            pos = r
        if ok:
            buf[pos] = 10
            pos += 1
            ends[i] = pos
        else:
            pos = start
            ends[i] = -1 - pos
            bad += 1
    return bad


_INLINE = (
    "_two_prod",
    "_round_scaled",
    "_n_digits",
    "_put_digits",
    "_put_uint",
    "_put_small",
    "_cell_f_c",
    "_cell_f_any",
    "_cell_f",
    "_put_sig",
    "_cell_g_c",
    "_cell_g",
)
_BOUND: list[bool] = []


def _bind() -> None:
    """Bind the helpers (numba ``inline="always"``: per-cell calls would cost as much as the cell's arithmetic)
    and the two kernels to numba's JIT (once per process; numba's disk cache)."""
    if _BOUND:
        return
    import numba

    from fusion.filter_kernels import _jit

    g = globals()
    for name in _INLINE:
        g[name] = numba.njit(inline="always")(g[name])
    g["_format_rows_nb"] = _jit(_format_rows_k, nogil=True)  # (the writer's threads run it side by side)
    g["_parse_rows_nb"] = _jit(_parse_rows_k, nogil=True)
    _BOUND.append(True)


def _kernel(name: str) -> Any:
    """The compiled kernel ``name`` (``format_rows`` / ``parse_rows``): ahead of time (:mod:`fusion.kernels_aot`)
    where built, else numba's JIT."""
    from fusion.kernels_aot import PLAIN, load, load_plain

    aot: ModuleType | None = load_plain() if name in PLAIN else load()
    if aot is not None:
        return getattr(aot, name)
    _bind()
    return globals()[f"_{name}_nb"]


def format_rows(
    data: FloatArray,
    kinds: list[int],
    precs: list[int],
    empty_nan: list[int],
    us: IntArray | None,
    *,
    buf: NDArray[np.uint8] | None = None,
) -> tuple[NDArray[np.uint8], IntArray]:
    """Text of every row of ``data`` (n, m) (``kinds``/``precs`` per column, ``empty_nan`` the column indices
    whose NaN is an empty cell, ``us`` integer microseconds for column 0 or None): (bytes buffer, ends) with
    ``ends[i]`` the end of row i's line (newline included) in the buffer, or ``-1 - start`` for a row to be
    formatted by the caller (nothing written for it). ``buf``: a buffer to reuse when large enough (the one
    returned by an earlier call)."""
    n, m = data.shape
    width = 1 + sum(pr + 19 if kd == KIND_F else pr + 10 for kd, pr in zip(kinds, precs, strict=True))
    if buf is None or buf.size < n * width + 1:
        buf = np.empty(n * width + 1, dtype=np.uint8)
    ends = np.empty(n, dtype=np.int64)
    en = np.zeros(m, dtype=np.int64)
    en[list(empty_nan)] = 1
    _kernel("format_rows")(
        np.ascontiguousarray(data, dtype=np.float64),
        np.asarray(kinds, dtype=np.int64),
        np.asarray(precs, dtype=np.int64),
        en,
        np.zeros(1, dtype=np.int64) if us is None else np.ascontiguousarray(us, dtype=np.int64),
        us is not None,
        buf,
        ends,
    )
    return buf, ends


# --- reading -----------------------------------------------------------------------------------------------------

_MAX_EXACT_INT = 9007199254740992  # 2^53: integers up to it are exact in float64


def _parse_rows_k(text: Any, out: FloatArray) -> int:
    """Cells of ``text`` (uint8: rows of ``out.shape[1]`` comma-separated decimals, LF line ends) into ``out``.

    Each cell is ``nan``, ``[+-]inf`` or ``[+-]digits[.digits][(e|E)[+-]digits]`` with at most 2^53 as its digit
    string's integer and a power of ten within ±22: then ``m · 10^k`` or ``m / 10^-k`` of two exact float64 is the
    correctly rounded value, what every correct decimal parser (numpy's, Python's) returns. Returns the rows
    parsed, or −1 − the row of a cell outside that form (the caller then parses the whole text otherwise)."""
    n: int = out.shape[0]
    m: int = out.shape[1]
    size = text.shape[0]
    pos = 0
    for i in range(n):
        for j in range(m):
            neg = False
            if pos < size and (text[pos] == 45 or text[pos] == 43):
                neg = text[pos] == 45
                pos += 1
            if pos + 2 < size and text[pos] == 110 and text[pos + 1] == 97 and text[pos + 2] == 110 and not neg:
                v = math.nan  # "nan" (as Python and numpy write it)
                pos += 3
            elif pos + 2 < size and text[pos] == 105 and text[pos + 1] == 110 and text[pos + 2] == 102:
                v = math.inf  # "inf", "-inf"
                pos += 3
            else:
                mant = 0
                digits = 0
                exp10 = 0
                while pos < size and 48 <= text[pos] <= 57:
                    if mant > 0 or text[pos] != 48:
                        if mant >= 100_000_000_000_000_000:  # (more digits than an int64 holds: not exact here)
                            return -1 - i
                        mant = mant * 10 + (text[pos] - 48)
                    digits += 1
                    pos += 1
                if pos < size and text[pos] == 46:
                    pos += 1
                    while pos < size and 48 <= text[pos] <= 57:
                        if mant > 0 or text[pos] != 48:
                            if mant >= 100_000_000_000_000_000:
                                return -1 - i
                            mant = mant * 10 + (text[pos] - 48)
                        exp10 -= 1
                        digits += 1
                        pos += 1
                if digits == 0:
                    return -1 - i
                if pos < size and (text[pos] == 101 or text[pos] == 69):
                    pos += 1
                    eneg = False
                    if pos < size and (text[pos] == 45 or text[pos] == 43):
                        eneg = text[pos] == 45
                        pos += 1
                    e = 0
                    ed = 0
                    while pos < size and 48 <= text[pos] <= 57 and ed < 6:
                        e = e * 10 + (text[pos] - 48)
                        ed += 1
                        pos += 1
                    if ed == 0:
                        return -1 - i
                    exp10 += -e if eneg else e
                if mant > _MAX_EXACT_INT:
                    return -1 - i
                if mant == 0:
                    v = 0.0
                elif 0 <= exp10 <= 22:
                    v = float(mant) * _P10[exp10]
                elif -22 <= exp10 < 0:
                    v = float(mant) / _P10[-exp10]
                else:
                    return -1 - i
            out[i, j] = -v if neg else v
            want = 44 if j < m - 1 else 10
            if pos < size and text[pos] == want:
                pos += 1
            elif not (j == m - 1 and pos == size):
                return -1 - i
    return n


_PARSE_SPLIT_MIN_BYTES = 4_000_000
"""Texts from this size on are parsed in two halves side by side where a second CPU is available (the compiled
parse releases the GIL); the halves are split at a line end, each row parsed as in one pass: the same values."""


def parse_rows(text: bytes, n_columns: int, *, start: int = 0, threads: int | None = None) -> FloatArray | None:
    """(rows, ``n_columns``) of the decimals in ``text[start:]`` (:func:`_parse_rows_k`'s form), or None where a cell
    has another form, or a row another width. ``threads``: 2 parses the second half of the lines on a helper thread
    (None: 2 for texts from :data:`_PARSE_SPLIT_MIN_BYTES` with a second CPU, else 1)."""
    raw = np.frombuffer(text, dtype=np.uint8, offset=min(start, len(text)))
    kernel = _kernel("parse_rows")
    if threads is None:
        from fusion.overlap import second_cpu

        threads = 2 if raw.size >= _PARSE_SPLIT_MIN_BYTES and second_cpu() else 1
    mid = text.find(b"\n", start + raw.size // 2) if threads > 1 else -1  # (the line end nearest past the middle)
    if mid < 0 or mid + 1 >= len(text):
        n = text.count(b"\n", start) + (1 if raw.size and raw[-1] != 10 else 0)
        out = np.empty((n, n_columns))
        return out if kernel(raw, out) == n else None
    k = text.count(b"\n", start, mid + 1)  # rows of the first half (each ends with its line end)
    n = k + text.count(b"\n", mid + 1) + (1 if raw[-1] != 10 else 0)
    out = np.empty((n, n_columns))
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="rig-csv-reader") as pool:
        second = pool.submit(kernel, raw[mid + 1 - start :], out[k:])
        first = kernel(raw[: mid + 1 - start], out[:k])
        return out if first == k and second.result() == n - k else None
