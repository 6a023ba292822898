"""CSV files of attitude-rig (the formats of README, "File formats"): attitude (truth, vision, fused) and IMU.

Format: comma separated, one header row, ``#`` comment lines (and blank lines) allowed before and between
data rows; LF or CRLF line ends, an optional UTF-8 byte-order mark, RFC 4180 double quotes around fields.
Degrees and seconds in files, radians inside (:class:`AttitudeTable`).

Attitude columns: ``t_s, roll_deg, pitch_deg, yaw_deg`` required; optional ``roll_rate_deg_s, pitch_rate_deg_s,
yaw_rate_deg_s`` (Euler rates), ``roll_sigma_deg, pitch_sigma_deg, yaw_sigma_deg`` (1σ), ``qw, qx, qy, qz``,
``p_rad_s, q_rad_s, r_rad_s`` (body rates), ``cov_rotvec_xx_rad2, cov_rotvec_xy_rad2, cov_rotvec_xz_rad2,
cov_rotvec_yy_rad2, cov_rotvec_yz_rad2, cov_rotvec_zz_rad2`` (the upper triangle of the attitude-error covariance,
:data:`COV_ROTVEC_COLUMNS`). An empty sigma cell means "not defined" (pitch within the gimbal band, where the
covariance carries the uncertainty); it is allowed only beside the covariance columns (so are empty Euler-rate
cells). IMU columns: ``t_s, gx_rad_s, gy_rad_s, gz_rad_s, ax_m_s2, ay_m_s2, az_m_s2`` (body FRD), optional
``temp_c``. Other columns are kept in ``extra`` when numeric, else ignored.

Readers raise :class:`FormatError` naming file, line and column for: a missing required column, a column with
the wrong unit (``roll_rad`` where ``roll_deg`` is required), a non-numeric or NaN value in a used column, and
non-increasing time.
"""

from __future__ import annotations

import csv as csv_module
import io
import math
import warnings
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError

__all__ = [
    "ATTITUDE_COLUMNS",
    "COV_ROTVEC_COLUMNS",
    "IMU_COLUMNS",
    "AttitudeTable",
    "FormatError",
    "ImuTable",
    "read_attitude_csv",
    "read_csv_rows",
    "read_imu_csv",
    "write_attitude_csv",
    "write_imu_csv",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

ATTITUDE_COLUMNS = ("t_s", "roll_deg", "pitch_deg", "yaw_deg")
_RATE_COLUMNS = ("roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s")
_SIGMA_COLUMNS = ("roll_sigma_deg", "pitch_sigma_deg", "yaw_sigma_deg")
_Q_COLUMNS = ("qw", "qx", "qy", "qz")
_BODY_RATE_COLUMNS = ("p_rad_s", "q_rad_s", "r_rad_s")
COV_ROTVEC_COLUMNS = (
    "cov_rotvec_xx_rad2", "cov_rotvec_xy_rad2", "cov_rotvec_xz_rad2",
    "cov_rotvec_yy_rad2", "cov_rotvec_yz_rad2", "cov_rotvec_zz_rad2",
)
"""Upper triangle (xx, xy, xz, yy, yz, zz) of the attitude-error covariance, rad²: the rotation vector δθ in body
axes (FRD) with ``q_true = q ⊗ exp(δθ)``. Defined at every attitude, also where the Euler 1σ is not."""
_TRIU = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
IMU_COLUMNS = ("t_s", "gx_rad_s", "gy_rad_s", "gz_rad_s", "ax_m_s2", "ay_m_s2", "az_m_s2")


def _check_t_ns(t_ns: IntArray | None, n: int) -> None:
    if t_ns is not None and t_ns.shape != (n,):
        raise RigInputError(f"t_ns must have shape ({n},), got {t_ns.shape}")


class FormatError(RigInputError):
    """A CSV file that does not follow the file formats (README, "File formats"); names file, line and column."""


@dataclass(frozen=True)
class AttitudeTable:
    """Attitude time series. All angles in radians; arrays indexed by sample."""

    t_s: FloatArray
    """(N,) time, s (sensor time), strictly increasing."""
    euler_rad: FloatArray
    """(N, 3) roll, pitch, yaw."""
    euler_rate_rad_s: FloatArray | None = None
    """(N, 3) Euler rates, or None."""
    sigma_rad: FloatArray | None = None
    """(N, 3) 1σ of roll, pitch, yaw, or None."""
    q_eb: FloatArray | None = None
    """(N, 4) quaternion [w, x, y, z], body → earth, or None."""
    body_rate_rad_s: FloatArray | None = None
    """(N, 3) body rates p, q, r, or None."""
    cov_rotvec_rad2: FloatArray | None = None
    """(N, 3, 3) attitude-error covariance, rad², body axes (:data:`COV_ROTVEC_COLUMNS`), or None. Where it is
    given, ``sigma_rad`` may be NaN (Euler 1σ undefined near ±90° pitch)."""
    extra: dict[str, FloatArray] = field(default_factory=dict)
    """Other numeric columns by name, (N,) each."""
    t_ns: IntArray | None = None
    """(N,) the same times as integer nanoseconds, exact as written in the file (``t_s`` as a float64 of epoch
    seconds is only good to ~2.4e-7 s), or None. Readers fill it; writers use it for the time column."""

    def __post_init__(self) -> None:
        n = self.t_s.shape[0]
        _check_t_ns(self.t_ns, n)
        for label, arr, width in (
            ("euler_rad", self.euler_rad, 3),
            ("euler_rate_rad_s", self.euler_rate_rad_s, 3),
            ("sigma_rad", self.sigma_rad, 3),
            ("q_eb", self.q_eb, 4),
            ("body_rate_rad_s", self.body_rate_rad_s, 3),
        ):
            if arr is not None and arr.shape != (n, width):
                raise RigInputError(f"AttitudeTable.{label} must have shape ({n}, {width}), got {arr.shape}")
        if self.cov_rotvec_rad2 is not None and self.cov_rotvec_rad2.shape != (n, 3, 3):
            raise RigInputError(
                f"AttitudeTable.cov_rotvec_rad2 must have shape ({n}, 3, 3), got {self.cov_rotvec_rad2.shape}"
            )
        for name, col in self.extra.items():
            if col.shape != (n,):
                raise RigInputError(f"AttitudeTable.extra[{name!r}] must have shape ({n},), got {col.shape}")

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def euler_deg(self) -> FloatArray:
        """(N, 3) roll, pitch, yaw in degrees."""
        return np.rad2deg(self.euler_rad)


@dataclass(frozen=True)
class ImuTable:
    """IMU samples in body FRD axes."""

    t_s: FloatArray
    """(N,) sample time, s, strictly increasing."""
    gyro_rad_s: FloatArray
    """(N, 3) angular rate about body x, y, z, rad/s."""
    accel_m_s2: FloatArray
    """(N, 3) specific force along body x, y, z, m/s² (level at rest: z = −9.80665)."""
    temp_c: FloatArray | None = None
    """(N,) sensor temperature, °C, or None."""
    t_ns: IntArray | None = None
    """(N,) the sample times as integer nanoseconds, exact as written in the file, or None (see
    :attr:`AttitudeTable.t_ns`)."""

    def __post_init__(self) -> None:
        n = self.t_s.shape[0]
        _check_t_ns(self.t_ns, n)
        if self.gyro_rad_s.shape != (n, 3) or self.accel_m_s2.shape != (n, 3):
            raise RigInputError(
                f"ImuTable needs gyro and accel of shape ({n}, 3), got {self.gyro_rad_s.shape}, {self.accel_m_s2.shape}"
            )
        if self.temp_c is not None and self.temp_c.shape != (n,):
            raise RigInputError(f"ImuTable.temp_c must have shape ({n},), got {self.temp_c.shape}")

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


# --- reading -----------------------------------------------------------------------------------------------


@dataclass
class _Csv:
    path: str
    header: list[str]
    header_line: int
    rows: list[list[str]]
    row_lines: list[int]
    data: FloatArray | None = None
    """Fast path: every cell parsed at once (N, width); ``rows`` / ``row_lines`` are then empty, and any check that
    fails is repeated on the row-by-row parse, which names the line."""
    raw: bytes = b""
    """Fast path: the file's bytes (byte-order mark removed) ..."""
    body_start: int = 0
    """... and where the rows after the header row start in them."""

    def col(self, name: str) -> int:
        return self.header.index(name)

    @property
    def n_rows(self) -> int:
        return len(self.rows) if self.data is None else int(self.data.shape[0])

    def text_column(self, j: int) -> list[str]:
        """The cells of column ``j`` as written."""
        if self.data is None:
            return [row[j] for row in self.rows]
        body = self.raw[self.body_start :].decode("utf-8")
        lines = [ln for ln in body.split("\n") if ln.strip()]
        if j == 0:
            return [ln.split(",", 1)[0].strip() for ln in lines]
        return [ln.split(",")[j].strip() for ln in lines]


class _RecheckError(Exception):
    """A check failed on the fast parse: repeat it row by row (for the message naming file, line and column)."""


def _read_text(p: str) -> str:
    try:
        # utf-8-sig: a byte-order mark (spreadsheets, Windows tools) is not part of the first column's name
        with open(p, encoding="utf-8-sig", newline="") as fh:
            return fh.read()
    except UnicodeDecodeError as exc:
        raise FormatError(f"{p}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from exc


_BOM = b"\xef\xbb\xbf"


def _read_ascii(p: str) -> bytes | None:
    """The file's bytes after an optional byte-order mark if they are all ASCII (then they are its text), else None."""
    with open(p, "rb") as fh:
        raw = fh.read()
    if raw.startswith(_BOM):
        raw = raw[len(_BOM) :]
    return raw if raw.isascii() else None


def _load_fast(p: str, raw: bytes) -> _Csv | None:
    """Plain numeric files (no quotes, no comment or blank lines after the header, LF line ends, every cell a
    number): all cells in one vectorised parse. ``raw``: the file's UTF-8 bytes without a byte-order mark. None:
    anything else (the row-by-row parse takes it)."""
    pos, lineno, end = 0, 0, len(raw)
    line = ""
    while pos < end:
        nl = raw.find(b"\n", pos)
        stop = end if nl < 0 else nl
        lineno += 1
        line = raw[pos:stop].decode("utf-8").strip()
        pos = stop + 1
        if line and not line.startswith("#"):
            break
    else:
        return None
    if '"' in line or raw.find(b"\r", 0, pos) >= 0:
        return None
    header = [c.strip() for c in line.split(",")]
    if len(set(header)) != len(header):
        return None
    data = None
    if end - pos >= _COMPILED_MIN_BYTES:  # (the compiled parse: the same float64 values, several times faster)
        from fusion.csv_kernels import parse_rows

        data = parse_rows(raw, len(header), start=pos)  # (None for a quote, "#", CR or an empty line too)
    if data is None:
        if (
            raw.find(b'"', pos) >= 0
            or raw.find(b"#", pos) >= 0
            or raw.find(b"\r", pos) >= 0
            or raw.find(b"\n\n", pos) >= 0
        ):
            return None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # (loadtxt warns on an empty body)
                data = np.loadtxt(
                    p, delimiter=",", dtype=np.float64, ndmin=2, comments=None, skiprows=lineno, encoding="utf-8-sig"
                )
        except (ValueError, UserWarning):
            return None
    if data.shape[0] == 0 or data.shape[1] != len(header):
        return None
    return _Csv(p, header, lineno, [], [], data, raw, min(pos, end))


_EXACT_FLOAT_TIME_S = 1e6


def _ns_from_text(cells: list[str]) -> IntArray | None:
    """Decimal seconds as written (``[-]int[.frac]``) → exact integer nanoseconds (digits past 1 ns dropped);
    None if a cell has another form (exponent, inf, nan)."""
    joined = "".join(cells)
    if not cells or any(c in joined for c in "eEnNiIxX"):
        return None
    try:
        a = np.array(cells, dtype=str)
        neg = np.strings.startswith(a, "-")
        a = np.strings.lstrip(a, "+-")
        ip, _, fp = np.strings.partition(a, ".")
        ip = np.where(np.strings.str_len(ip) == 0, "0", ip)
        fp = np.strings.ljust(fp.astype("U9"), 9, "0")  # (the cast to 9 characters drops sub-ns digits)
        ns = ip.astype(np.int64) * 1_000_000_000 + fp.astype(np.int64)
    except (ValueError, OverflowError):
        return None
    out: IntArray = np.where(neg, -ns, ns)
    return out


def _load(path: str | Path, *, fast: bool = True) -> _Csv:
    p = str(path)
    text: str | None = None
    blob = _read_ascii(p) if fast else None  # (an ASCII file's bytes are its text: no decoding for the fast parse)
    if fast:
        if blob is None:
            text = _read_text(p)
            blob = text.encode("utf-8")
        csv = _load_fast(p, blob)
        if csv is not None:
            return csv
        if text is None:
            text = blob.decode("ascii")
    if text is None:
        text = _read_text(p)
    header: list[str] | None = None
    header_line = 0
    rows: list[list[str]] = []
    row_lines: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        # RFC 4180 quoting ("t_s","roll_deg",... as csv.writer(quoting=QUOTE_ALL) writes it); one record per line
        cells = [c.strip() for c in next(csv_module.reader([line]))] if '"' in line else [
            c.strip() for c in line.split(",")]
        if header is None:
            header = cells
            header_line = lineno
            dup = {c for c in cells if cells.count(c) > 1}
            if dup:
                raise FormatError(f"{p}:{lineno}: duplicate column(s) {', '.join(sorted(dup))} in header")
            continue
        rows.append(cells)
        row_lines.append(lineno)
    if header is None:
        raise FormatError(f"{p}: no header row (file is empty or only comments)")
    return _Csv(p, header, header_line, rows, row_lines)


def read_csv_rows(path: str | Path) -> tuple[list[str], int, list[tuple[int, list[str]]]]:
    """Any attitude-rig CSV (e.g. a run directory's ``frames.csv``), read as the attitude and IMU readers read theirs:
    (column names, header line number, [(line number, cells)] of the data rows). Comments, blank lines, a
    byte-order mark, CRLF and quotes are handled; a row whose number of fields differs from the header's, or no
    data row, is a :class:`FormatError` naming the file and line."""
    csv = _load(path, fast=False)
    _check_rows(csv)
    return csv.header, csv.header_line, list(zip(csv.row_lines, csv.rows, strict=True))


def _require(csv: _Csv, names: Sequence[str]) -> None:
    for name in names:
        if name in csv.header:
            continue
        base = name.split("_")[0]
        wrong = [c for c in csv.header if c.split("_")[0] == base and c != name]
        if wrong:
            raise FormatError(
                f"{csv.path}:{csv.header_line}: column {wrong[0]!r} has the wrong unit or name; expected {name!r}"
            )
        raise FormatError(f"{csv.path}:{csv.header_line}: missing required column {name!r}")


def _column(csv: _Csv, name: str, *, allow_empty: bool = False) -> FloatArray:
    j = csv.col(name)
    if csv.data is not None:
        col: FloatArray = csv.data[:, j]
        if not np.all(np.isfinite(col)):
            raise _RecheckError(name)
        return col
    out = np.empty(len(csv.rows), dtype=np.float64)
    for i, row in enumerate(csv.rows):
        if allow_empty and j < len(row) and row[j] == "":
            out[i] = math.nan
            continue
        if j >= len(row) or row[j] == "":
            raise FormatError(f"{csv.path}:{csv.row_lines[i]}: column {name!r} is empty")
        try:
            v = float(row[j])
        except ValueError:
            raise FormatError(f"{csv.path}:{csv.row_lines[i]}: column {name!r}: {row[j]!r} is not a number") from None
        if not math.isfinite(v):
            raise FormatError(f"{csv.path}:{csv.row_lines[i]}: column {name!r} is {row[j]} (must be finite)")
        out[i] = v
    return out


def _columns(csv: _Csv, names: Sequence[str]) -> FloatArray:
    return np.stack([_column(csv, n) for n in names], axis=-1)


def _optional(csv: _Csv, names: Sequence[str], *, allow_empty: bool = False) -> FloatArray | None:
    present = [n for n in names if n in csv.header]
    if not present:
        return None
    if len(present) != len(names):
        missing = [n for n in names if n not in csv.header]
        raise FormatError(f"{csv.path}:{csv.header_line}: column group incomplete, missing {', '.join(missing)}")
    return np.stack([_column(csv, n, allow_empty=allow_empty) for n in names], axis=-1)


def _check_rows(csv: _Csv) -> None:
    if csv.data is not None:
        return  # (the fast parse has every row of the header's width, and at least one)
    width = len(csv.header)
    for i, row in enumerate(csv.rows):
        if len(row) != width:
            raise FormatError(f"{csv.path}:{csv.row_lines[i]}: {len(row)} fields, header has {width}")
    if not csv.rows:
        raise FormatError(f"{csv.path}: header but no data rows")


def _time(csv: _Csv) -> tuple[FloatArray, IntArray | None]:
    """The time column (s) and the same as exact integer nanoseconds (None where the cells are not plain
    decimals)."""
    t = _column(csv, "t_s")
    bad = np.nonzero(np.diff(t) <= 0.0)[0]
    if bad.size and csv.data is not None:
        raise _RecheckError("t_s")
    if bad.size:
        i = int(bad[0]) + 1
        raise FormatError(
            f"{csv.path}:{csv.row_lines[i]}: column 't_s': time {float(t[i])!r} does not increase"
            f" (previous {float(t[i - 1])!r})"
        )
    if float(np.max(np.abs(t))) < _EXACT_FLOAT_TIME_S:
        # |t| < 1e6 s: the float64 is within 1e-10 s of the decimal as written, so its nanoseconds are exact
        t_ns: IntArray | None = np.rint(t * 1e9).astype(np.int64)
    else:
        t_ns = _ns_from_text(csv.text_column(csv.col("t_s")))
    if t_ns is not None and (t_ns.shape != t.shape or np.any(np.diff(t_ns) <= 0)):
        t_ns = None
    return t, t_ns


def _extra(csv: _Csv, used: Iterable[str]) -> dict[str, FloatArray]:
    used_set = set(used)
    out: dict[str, FloatArray] = {}
    for name in csv.header:
        if name in used_set:
            continue
        j = csv.col(name)
        if csv.data is not None:
            out[name] = csv.data[:, j].copy()
            continue
        try:
            out[name] = np.array([float(r[j]) for r in csv.rows], dtype=np.float64)
        except ValueError:
            continue  # non-numeric extra columns are allowed and ignored
    return out


def read_attitude_csv(path: str | Path) -> AttitudeTable:
    """Read an attitude CSV into an :class:`AttitudeTable` (radians)."""
    try:
        return _attitude_table(_load(path))
    except _RecheckError:
        return _attitude_table(_load(path, fast=False))


def _attitude_table(csv: _Csv) -> AttitudeTable:
    _require(csv, ATTITUDE_COLUMNS)
    _check_rows(csv)
    t, t_ns = _time(csv)
    euler = np.deg2rad(_columns(csv, ATTITUDE_COLUMNS[1:]))
    cov6 = _optional(csv, COV_ROTVEC_COLUMNS)
    # Euler 1σ and rates may be left empty where undefined (gimbal band) when the covariance is on file.
    rates = _optional(csv, _RATE_COLUMNS, allow_empty=cov6 is not None)
    sigma = _optional(csv, _SIGMA_COLUMNS, allow_empty=cov6 is not None)
    q = _optional(csv, _Q_COLUMNS)
    pqr = _optional(csv, _BODY_RATE_COLUMNS)
    cov: FloatArray | None = None
    if cov6 is not None:
        cov = np.empty((csv.n_rows, 3, 3))
        for k, (a, b) in enumerate(_TRIU):
            cov[:, a, b] = cov6[:, k]
            cov[:, b, a] = cov6[:, k]
        bad = np.nonzero(np.any(np.diagonal(cov, axis1=1, axis2=2) < 0.0, axis=1))[0]
        if bad.size:
            _recheck_fast(csv)
            raise FormatError(f"{csv.path}:{csv.row_lines[int(bad[0])]}: covariance diagonal must be >= 0")
    if sigma is not None and np.any(sigma < 0):
        _recheck_fast(csv)
        i = int(np.nonzero(np.any(sigma < 0, axis=1))[0][0])
        raise FormatError(f"{csv.path}:{csv.row_lines[i]}: sigma columns must be >= 0")
    if q is not None:
        norms = np.linalg.norm(q, axis=1)
        bad = np.nonzero(np.abs(norms - 1.0) > 1e-3)[0]
        if bad.size:
            _recheck_fast(csv)
            i = int(bad[0])
            raise FormatError(f"{csv.path}:{csv.row_lines[i]}: quaternion qw..qz has norm {norms[i]:.6f}, not 1")
    used = (*ATTITUDE_COLUMNS, *_RATE_COLUMNS, *_SIGMA_COLUMNS, *_Q_COLUMNS, *_BODY_RATE_COLUMNS, *COV_ROTVEC_COLUMNS)
    return AttitudeTable(
        t_s=t,
        euler_rad=euler,
        euler_rate_rad_s=None if rates is None else np.deg2rad(rates),
        sigma_rad=None if sigma is None else np.deg2rad(sigma),
        q_eb=q,
        body_rate_rad_s=pqr,
        cov_rotvec_rad2=cov,
        extra=_extra(csv, used),
        t_ns=t_ns,
    )


def read_imu_csv(path: str | Path) -> ImuTable:
    """Read an IMU CSV into an :class:`ImuTable`."""
    try:
        return _imu_table(_load(path))
    except _RecheckError:
        return _imu_table(_load(path, fast=False))


def _imu_table(csv: _Csv) -> ImuTable:
    _require(csv, IMU_COLUMNS)
    _check_rows(csv)
    t, t_ns = _time(csv)
    return ImuTable(
        t_s=t,
        gyro_rad_s=_columns(csv, IMU_COLUMNS[1:4]),
        accel_m_s2=_columns(csv, IMU_COLUMNS[4:7]),
        temp_c=_column(csv, "temp_c") if "temp_c" in csv.header else None,
        t_ns=t_ns,
    )


def _recheck_fast(csv: _Csv) -> None:
    if csv.data is not None:
        raise _RecheckError("row check")


# --- writing -----------------------------------------------------------------------------------------------


def _time_text(t_ns: IntArray) -> list[str]:
    """Exact ``%.6f`` of integer-nanosecond times (rounded half up to the microsecond)."""
    us = (t_ns + 500) // 1000
    a = np.abs(us)
    whole, frac = (a // 1_000_000).tolist(), (a % 1_000_000).tolist()
    return [
        f"-{w}.{f:06d}" if neg else f"{w}.{f:06d}" for w, f, neg in zip(whole, frac, (us < 0).tolist(), strict=True)
    ]


_COMPILED_MIN_BYTES = 2_000_000
"""Files from this many bytes of data rows on are parsed by the compiled reader (:mod:`fusion.csv_kernels`, the
same values) when every cell is a plain decimal; smaller ones by ``numpy.loadtxt``."""
_COMPILED_MIN_CELLS = 200_000
"""Tables from this many cells on are formatted by the compiled writer (:mod:`fusion.csv_kernels`, the same
text); smaller ones by ``numpy.savetxt`` (no numba import for them)."""


def _write(
    path: str | Path,
    names: list[str],
    cols: list[FloatArray],
    fmts: list[str],
    comments: Iterable[str],
    empty_if_nan: Sequence[int] = (),
    t_ns: IntArray | None = None,
    *,
    compiled: bool | None = None,
    data: FloatArray | None = None,
    scales: FloatArray | None = None,
) -> None:
    """One line per row, ``fmts`` (printf) per column (``numpy.savetxt``'s text); NaN in the ``empty_if_nan``
    columns is an empty cell; ``t_ns`` given and the times large enough for float64 to lose digits (epoch
    seconds): column 0 written exactly from it. ``compiled``: the compiled writer (byte-identical), None: for
    tables from :data:`_COMPILED_MIN_CELLS` cells on. ``data``: the rows (N, columns) instead of ``cols``, each
    column multiplied by ``scales`` (columns,) when given (block by block on the compiled path)."""
    if data is None:
        data = np.column_stack(cols) if cols else np.empty((0, 0))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    cells = list(empty_if_nan)
    exact = (
        t_ns is not None
        and data.size > 0
        and float(np.max(np.abs(data[:, 0]))) >= _EXACT_FLOAT_TIME_S  # (below: the float's %.6f is exact)
        and bool(np.all(np.abs(t_ns * 1e-9 - data[:, 0]) <= 1e-6))  # (a table whose t_s was changed: as is)
    )
    specs = [_FMT_SPEC.get(f) for f in fmts]
    if compiled is None:
        compiled = data.size >= _COMPILED_MIN_CELLS
    if scales is not None and not (compiled and data.size and all(s is not None for s in specs)):
        data = data * scales  # (x · 1.0 is x)
        scales = None
    with open(p, "w", encoding="utf-8", newline="\n") as fh:
        for c in comments:
            for line in str(c).splitlines():
                fh.write(f"# {line}\n")
        fh.write(",".join(names) + "\n")
        if compiled and data.size and all(s is not None for s in specs):
            _write_compiled(fh, data, fmts, specs, cells, t_ns if exact else None, scales)
        elif exact and t_ns is not None:
            line_fmt = ",".join(["%s", *fmts[1:]])
            stamps = _time_text(t_ns)
            for row, ts in zip(data.tolist(), stamps, strict=True):
                row[0] = ts
                fh.write(_empty_nan(line_fmt % tuple(row), cells) + "\n")
        elif data.size and cells and np.any(np.isnan(data[:, cells])):
            # An undefined value (an Euler 1σ or rate in the gimbal band) is an empty cell in those columns.
            buf = io.StringIO()
            np.savetxt(buf, data, fmt=fmts, delimiter=",")
            for line in buf.getvalue().splitlines():
                fh.write(_empty_nan(line, cells) + "\n")
        else:
            np.savetxt(fh, data, fmt=fmts, delimiter=",")


_FMT_SPEC: dict[str, tuple[int, int]] = {
    **{f"%.{n}f": (0, n) for n in range(18)},
    **{f"%.{n}g": (1, n) for n in range(16)},  # (up to 15 significant digits: below 2^52, exact)
}
"""printf formats the compiled writer takes: ``%.Nf`` → (0, N), ``%.Ng`` → (1, N)."""


_BLOCK_ROWS = 4096
"""Rows formatted per call of the compiled writer (its text buffer, ~2 MB, reused: a buffer for the whole table
would cost a page fault per 4 kB written)."""
_SLOTS_PER_THREAD = 2
"""Blocks in flight per formatting thread (each with its own text and scaled-rows buffers, reused)."""


def writer_threads() -> int:
    """Threads that format the compiled writer's blocks: 2 when this process may run on two CPUs or more (the
    compiled formatter releases the GIL; the main thread writes the blocks in order meanwhile), else 1 (no thread:
    the blocks are formatted and written in turn)."""
    from fusion.overlap import second_cpu

    return 2 if second_cpu() else 1


class _Slot:
    """One block's buffers: the scaled rows and their text (reused by every block this slot formats)."""

    __slots__ = ("scaled", "text")

    def __init__(self, rows: int, width: int, scaled: bool) -> None:
        self.scaled = np.empty((rows, width)) if scaled else None
        self.text: NDArray[np.uint8] | None = None


def _write_compiled(
    fh: io.TextIOWrapper,
    data: FloatArray,
    fmts: list[str],
    specs: list[tuple[int, int] | None],
    cells: list[int],
    t_ns: IntArray | None,
    scales: FloatArray | None = None,
    threads: int | None = None,
) -> None:
    """The rows' text by :func:`fusion.csv_kernels.format_rows`, block by block (each column times ``scales`` when
    given); the few rows outside its exact range (huge values, infinities) by Python's ``%``, as the other paths.
    ``threads`` (None: :func:`writer_threads`) format the blocks while this thread writes them in order: the same
    bytes. An error while formatting a block is raised here, after the blocks before it were written (as the
    single-threaded writer leaves the file)."""
    from fusion.csv_kernels import format_rows

    us = None if t_ns is None else (t_ns + 500) // 1000
    kinds = [s[0] for s in specs if s is not None]
    precs = [s[1] for s in specs if s is not None]
    fh.flush()
    raw = cast(io.BufferedWriter, fh.buffer)
    line_fmt = ",".join(["%s" if t_ns is not None else fmts[0], *fmts[1:]])
    n = data.shape[0]
    starts = range(0, n, _BLOCK_ROWS)
    if threads is None:
        threads = writer_threads() if len(starts) > 1 else 1
    rows = min(n, _BLOCK_ROWS)
    slots = [_Slot(rows, data.shape[1], scales is not None) for _ in range(max(threads, 1) * _SLOTS_PER_THREAD)]

    def text_of(i0: int, slot: _Slot) -> tuple[int, FloatArray, NDArray[np.uint8], IntArray]:
        i1 = min(n, i0 + _BLOCK_ROWS)
        try:
            block = data[i0:i1]
            if slot.scaled is not None and scales is not None:
                block = np.multiply(block, scales, out=slot.scaled[: i1 - i0])
            slot.text, ends = format_rows(block, kinds, precs, cells, None if us is None else us[i0:i1], buf=slot.text)
        except Exception as exc:
            exc.add_note(f"(the CSV writer, formatting rows {i0}..{i1 - 1} of {n})")
            raise
        return i0, block, slot.text, ends

    def write(i0: int, block: FloatArray, text_buf: NDArray[np.uint8], ends: IntArray) -> None:
        bad = np.flatnonzero(ends < 0)
        text = text_buf.data
        stamps = _time_text(t_ns[i0 : i0 + block.shape[0]][bad]) if t_ns is not None else []
        start = 0
        for k, i in enumerate(bad.tolist()):
            at = -1 - int(ends[i])
            raw.write(text[start:at])
            row = block[i].tolist()
            if t_ns is not None:
                row[0] = stamps[k]
            raw.write((_empty_nan(line_fmt % tuple(row), cells) + "\n").encode())
            start = at
        good = ends[ends >= 0]
        raw.write(text[start : max(start, int(good[-1]) if good.size else 0)])

    if threads <= 1:
        for i0 in starts:
            write(*text_of(i0, slots[0]))
        return
    from concurrent.futures import Future, ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="rig-csv-writer")
    pending: deque[Future[tuple[int, FloatArray, NDArray[np.uint8], IntArray]]] = deque()
    try:
        for k, i0 in enumerate(starts):
            if len(pending) == len(slots):  # (the oldest block's slot is free once it is written)
                write(*pending.popleft().result())
            pending.append(pool.submit(text_of, i0, slots[k % len(slots)]))
        while pending:
            write(*pending.popleft().result())
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _empty_nan(line: str, cells: Sequence[int]) -> str:
    if not cells or "nan" not in line:
        return line
    parts = line.split(",")
    for j in cells:
        if parts[j].lstrip("+-") == "nan":
            parts[j] = ""
    return ",".join(parts)


def write_attitude_csv(path: str | Path, table: AttitudeTable, comments: Iterable[str] = ()) -> None:
    """Write an :class:`AttitudeTable` as an attitude CSV (degrees); ``extra`` columns appended."""
    names = list(ATTITUDE_COLUMNS)
    fmts = ["%.6f"] + ["%.6f"] * 3
    # (array, its columns, scale to the file's unit) in the file's column order
    pieces: list[tuple[FloatArray, int, float]] = [(table.t_s, 1, 1.0), (table.euler_rad, 3, 180.0 / math.pi)]
    undefined_ok: list[int] = []  # columns whose NaN (gimbal band, beside the covariance) is an empty cell
    for group, arr, scale, fmt in (
        (_RATE_COLUMNS, table.euler_rate_rad_s, 180.0 / math.pi, "%.6f"),
        (_SIGMA_COLUMNS, table.sigma_rad, 180.0 / math.pi, "%.6g"),
        (_Q_COLUMNS, table.q_eb, 1.0, "%.9f"),
        (_BODY_RATE_COLUMNS, table.body_rate_rad_s, 1.0, "%.8f"),
    ):
        if arr is not None:
            if table.cov_rotvec_rad2 is not None and group in (_RATE_COLUMNS, _SIGMA_COLUMNS):
                undefined_ok.extend(range(len(names), len(names) + len(group)))
            names.extend(group)
            pieces.append((arr, len(group), scale))
            fmts.extend([fmt] * len(group))
    cov_at = len(names)
    if table.cov_rotvec_rad2 is not None:
        names.extend(COV_ROTVEC_COLUMNS)
        fmts.extend(["%.6g"] * len(COV_ROTVEC_COLUMNS))
    extra_at = len(names)
    for name in table.extra:
        names.append(name)
        fmts.append("%.9g")
    rows = _rows_of(table, pieces, cov_at, extra_at, len(names))
    if rows is not None:
        _write(path, names, [], fmts, comments, undefined_ok, table.t_ns, data=rows[0], scales=rows[1])
        return
    cols: list[FloatArray] = []
    for arr, width, scale in pieces:
        if width == 1:
            cols.append(arr)
        elif arr is table.euler_rad:
            cols.extend(np.rad2deg(arr).T)
        else:
            cols.extend((arr * scale).T)
    if table.cov_rotvec_rad2 is not None:
        cols.extend(table.cov_rotvec_rad2[:, a, b] for a, b in _TRIU)
    cols.extend(table.extra.values())
    _write(path, names, cols, fmts, comments, undefined_ok, table.t_ns)


def _rows_of(
    table: AttitudeTable, pieces: list[tuple[FloatArray, int, float]], cov_at: int, extra_at: int, width: int
) -> tuple[FloatArray, FloatArray] | None:
    """The file's rows (N, ``width``) before the unit scaling and the scale of each column, when every column of
    ``table`` is a view of N consecutive rows of one row-major array in the file's column order (as
    :func:`fusion.offline.fuse_offline` makes them), with the covariance's upper triangle at ``cov_at`` (the same
    bits as ``cov_rotvec_rad2``); else None (the columns are stacked)."""
    owner = table.t_s.base
    if not isinstance(owner, np.ndarray) or owner.ndim != 2 or owner.shape[1] != width:
        return None
    if not owner.flags.c_contiguous or owner.dtype != np.float64:
        return None
    n = len(table)
    row_bytes = owner.strides[0]
    first, extra = divmod(table.t_s.__array_interface__["data"][0] - owner.__array_interface__["data"][0], row_bytes)
    if extra != 0 or not 0 <= first <= owner.shape[0] - n:
        return None
    base = owner[first : first + n]  # (the table's rows of a larger array: fuse_offline's, sized for every sample)
    start = base.__array_interface__["data"][0]

    def at(arr: FloatArray, col: int, w: int) -> bool:
        shape = (n,) if w == 1 and arr.ndim == 1 else (n, w)
        return (
            arr.base is owner
            and arr.shape == shape
            and arr.strides[0] == row_bytes
            and arr.__array_interface__["data"][0] == start + 8 * col
        )

    col = 0
    for arr, w, _ in pieces:
        if not at(arr, col, w):
            return None
        col += w
    if col != (cov_at if table.cov_rotvec_rad2 is not None else extra_at):
        return None
    if table.cov_rotvec_rad2 is not None:
        cov = table.cov_rotvec_rad2
        for k, (a, b) in enumerate(_TRIU):
            if not np.array_equal(base[:, cov_at + k].view(np.int64), cov[:, a, b].view(np.int64)):
                return None
    for k, c in enumerate(table.extra.values()):
        if not at(c, extra_at + k, 1):
            return None
    scales = np.ones(width)
    col = 0
    for _, w, scale in pieces:
        scales[col : col + w] = scale  # (np.rad2deg is the same product)
        col += w
    return base, scales


def write_imu_csv(path: str | Path, table: ImuTable, comments: Iterable[str] = ()) -> None:
    """Write an :class:`ImuTable` as an IMU CSV."""
    names = list(IMU_COLUMNS)
    cols: list[FloatArray] = [table.t_s, *table.gyro_rad_s.T, *table.accel_m_s2.T]
    fmts = ["%.6f"] + ["%.9g"] * 6
    if table.temp_c is not None:
        names.append("temp_c")
        cols.append(table.temp_c)
        fmts.append("%.3f")
    _write(path, names, cols, fmts, comments, t_ns=table.t_ns)
