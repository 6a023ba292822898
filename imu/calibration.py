"""Static IMU calibration: gyro bias and accelerometer level / bias from still periods; TOML read/write.

From one still record (:func:`calibrate_static`):

* gyro bias = mean rate over the still period (rad/s, body FRD);
* level = roll and pitch of the IMU from the mean specific force f̄ (``roll = atan2(−f̄y, −f̄z)``,
  ``pitch = atan2(f̄x, √(f̄y² + f̄z²))``, fusion.conventions: level at rest f = [0, 0, −g]);
* accel bias is *not* observable from one attitude (it is indistinguishable from tilt) and is left 0,
  except its component along gravity: ``|f̄| − g`` is reported as ``accel_norm_error_m_s2``.

From several still records in different attitudes (:func:`calibrate_multi_position`, e.g. the six
faces-up/down positions), the accelerometer bias vector b is solved by least squares on
``|f̄_i − b| = g`` (Gauss–Newton); needs ≥ 4 positions that span the three axes.

Stillness: the record is cut into windows of ``window_s``; a window is still if every gyro axis's standard
deviation is below ``gyro_std_max_rad_s``, every accel axis's below ``accel_std_max_m_s2``, and |f̄| is within
``accel_norm_tolerance_m_s2`` of g. The longest run of consecutive still windows is used; if it is shorter
than ``min_still_s`` the calibration is refused with the numbers of the stillest window.

File (TOML, ``save_calibration`` / ``load_calibration``)::

    [imu_calibration]
    version = 1
    gyro_bias_rad_s = [bx, by, bz]          # subtract from gyro
    accel_bias_m_s2 = [bx, by, bz]          # subtract from accel (zeros unless multi-position)
    accel_bias_estimated = false
    level_roll_deg = 0.12                   # IMU tilt at calibration (informative / mounting check)
    level_pitch_deg = -0.40
    accel_norm_error_m_s2 = 0.03
    gyro_noise_rad_s = [...]                # per-axis std over the still period
    accel_noise_m_s2 = [...]
    still_duration_s = 60.0
    n_samples = 24000
    n_positions = 1
    temp_c = 25.3                           # mean, if the record had temperature
    source = "imu.csv"
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import GRAVITY_M_S2
from fusion.errors import RigInputError
from fusion.formats import ImuTable

__all__ = [
    "CALIBRATION_VERSION",
    "CalibrationSettings",
    "ImuCalibration",
    "StillSegment",
    "apply_calibration",
    "calibrate_multi_position",
    "calibrate_static",
    "find_still_segment",
    "load_calibration",
    "save_calibration",
]

FloatArray = NDArray[np.float64]
CALIBRATION_VERSION = 1

_G_UNIT_TOLERANCE = 0.1
"""A still record whose mean specific force is within this of 1 is taken to be in g (a hint in the error)."""


@dataclass(frozen=True)
class CalibrationSettings:
    """Stillness detection thresholds."""

    window_s: float = 1.0
    """Window length for the stillness test, s."""
    gyro_std_max_rad_s: float = 0.02
    """Largest per-axis gyro standard deviation in a still window, rad/s (≈ 1.1 °/s: MEMS noise passes,
    hand-held motion does not)."""
    accel_std_max_m_s2: float = 0.2
    """Largest per-axis accel standard deviation in a still window, m/s²."""
    accel_norm_tolerance_m_s2: float = 1.5
    """Largest | |f̄| − g | in a still window, m/s² (generous: uncalibrated MEMS biases reach ~0.8 m/s²)."""
    min_still_s: float = 5.0
    """Shortest usable still period, s."""

    def __post_init__(self) -> None:
        for name in ("window_s", "gyro_std_max_rad_s", "accel_std_max_m_s2", "accel_norm_tolerance_m_s2",
                     "min_still_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise RigInputError(f"CalibrationSettings.{name} must be > 0, got {v!r}")


@dataclass(frozen=True)
class StillSegment:
    """A still period found in a record: sample index range [start, stop) and its statistics."""

    start: int
    stop: int
    duration_s: float


@dataclass(frozen=True)
class ImuCalibration:
    """Static calibration result (body FRD). Correct samples with :func:`apply_calibration`."""

    gyro_bias_rad_s: tuple[float, float, float]
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias_estimated: bool = False
    level_roll_deg: float = 0.0
    level_pitch_deg: float = 0.0
    accel_norm_error_m_s2: float = 0.0
    gyro_noise_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_noise_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    still_duration_s: float = 0.0
    n_samples: int = 0
    n_positions: int = 1
    temp_c: float | None = None
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The ``[imu_calibration]`` table."""
        d: dict[str, Any] = {
            "version": CALIBRATION_VERSION,
            "gyro_bias_rad_s": list(self.gyro_bias_rad_s),
            "accel_bias_m_s2": list(self.accel_bias_m_s2),
            "accel_bias_estimated": self.accel_bias_estimated,
            "level_roll_deg": self.level_roll_deg,
            "level_pitch_deg": self.level_pitch_deg,
            "accel_norm_error_m_s2": self.accel_norm_error_m_s2,
            "gyro_noise_rad_s": list(self.gyro_noise_rad_s),
            "accel_noise_m_s2": list(self.accel_noise_m_s2),
            "still_duration_s": self.still_duration_s,
            "n_samples": self.n_samples,
            "n_positions": self.n_positions,
            "source": self.source,
        }
        if self.temp_c is not None:
            d["temp_c"] = self.temp_c
        d.update(self.extra)
        return d


def _vec3(v: FloatArray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def find_still_segment(table: ImuTable, settings: CalibrationSettings | None = None) -> StillSegment:
    """The longest still period of ``table`` (see the module docstring); RigInputError if none is long enough."""
    s = settings or CalibrationSettings()
    t = table.t_s
    n = len(table)
    if n < 2:
        raise RigInputError(f"calibration needs a record of at least 2 samples, got {n}")
    rate = (n - 1) / float(t[-1] - t[0])
    w = max(2, round(s.window_s * rate))
    n_win = n // w
    if n_win < 1:
        raise RigInputError(f"calibration record is {t[-1] - t[0]:.2f} s long; need ≥ {s.min_still_s} s still")
    g = table.gyro_rad_s[: n_win * w].reshape(n_win, w, 3)
    a = table.accel_m_s2[: n_win * w].reshape(n_win, w, 3)
    g_std = g.std(axis=1).max(axis=1)
    a_std = a.std(axis=1).max(axis=1)
    norm_err = np.abs(np.linalg.norm(a.mean(axis=1), axis=1) - GRAVITY_M_S2)
    still = (g_std < s.gyro_std_max_rad_s) & (a_std < s.accel_std_max_m_s2) & (norm_err < s.accel_norm_tolerance_m_s2)
    best = (0, 0)
    run_start = None
    for i, ok in enumerate([*still.tolist(), False]):
        if ok and run_start is None:
            run_start = i
        elif not ok and run_start is not None:
            if i - run_start > best[1] - best[0]:
                best = (run_start, i)
            run_start = None
    start, stop = best[0] * w, best[1] * w
    duration = (stop - start) / rate
    if duration < s.min_still_s:
        k = int(np.argmin(g_std / s.gyro_std_max_rad_s + a_std / s.accel_std_max_m_s2))
        f_norm = float(np.linalg.norm(a[k].mean(axis=0)))
        # |f| ≈ 1 at rest: the accelerometer columns hold g, not m/s² (a logger's raw unit)
        units = (f"; |f| = {f_norm:.3f} at rest: the accelerometer columns look like g, IMU CSV files hold m/s²"
                 if abs(f_norm - 1.0) < _G_UNIT_TOLERANCE else "")
        raise RigInputError(
            f"IMU is not still: longest still period {duration:.1f} s < {s.min_still_s:.1f} s required; stillest "
            f"{s.window_s:g} s window (t = {t[k * w]:.1f} s) has gyro std {g_std[k]:.4f} rad/s (limit "
            f"{s.gyro_std_max_rad_s}), accel std {a_std[k]:.3f} m/s² (limit {s.accel_std_max_m_s2}), "
            f"| |f| − g | = {norm_err[k]:.2f} m/s² (limit {s.accel_norm_tolerance_m_s2}){units}"
        )
    return StillSegment(start=start, stop=stop, duration_s=duration)


def _level_deg(f: FloatArray) -> tuple[float, float]:
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    return math.degrees(roll), math.degrees(pitch)


def calibrate_static(table: ImuTable, settings: CalibrationSettings | None = None, source: str = "") -> ImuCalibration:
    """Gyro bias and level from the longest still period of one record."""
    seg = find_still_segment(table, settings)
    g = table.gyro_rad_s[seg.start : seg.stop]
    a = table.accel_m_s2[seg.start : seg.stop]
    f = a.mean(axis=0)
    roll, pitch = _level_deg(f)
    temp = None if table.temp_c is None else float(np.mean(table.temp_c[seg.start : seg.stop]))
    return ImuCalibration(
        gyro_bias_rad_s=_vec3(g.mean(axis=0)),
        level_roll_deg=roll,
        level_pitch_deg=pitch,
        accel_norm_error_m_s2=float(np.linalg.norm(f) - GRAVITY_M_S2),
        gyro_noise_rad_s=_vec3(g.std(axis=0)),
        accel_noise_m_s2=_vec3(a.std(axis=0)),
        still_duration_s=seg.duration_s,
        n_samples=seg.stop - seg.start,
        temp_c=temp,
        source=source,
    )


def _solve_accel_bias(means: FloatArray) -> FloatArray:
    """b minimising Σ(|f_i − b| − g)² (Gauss–Newton from b = 0). ``means`` (P, 3) m/s²."""
    b = np.zeros(3)
    for _ in range(50):
        d = means - b
        r = np.linalg.norm(d, axis=1)
        J = -d / r[:, None]  # ∂|f − b|/∂b
        step, *_ = np.linalg.lstsq(J, -(r - GRAVITY_M_S2), rcond=None)
        b = b + step
        if np.linalg.norm(step) < 1e-10:
            break
    return b


def calibrate_multi_position(tables: Sequence[ImuTable], settings: CalibrationSettings | None = None,
                             source: str = "") -> ImuCalibration:
    """Gyro bias (all positions) and accelerometer bias vector from ≥ 4 still records in different attitudes;
    level is that of the first record (bias-corrected)."""
    if len(tables) < 4:
        raise RigInputError(f"multi-position accel calibration needs ≥ 4 positions, got {len(tables)}")
    cals = [calibrate_static(t, settings) for t in tables]
    segs = [find_still_segment(t, settings) for t in tables]
    means = np.array([t.accel_m_s2[s.start : s.stop].mean(axis=0) for t, s in zip(tables, segs, strict=True)])
    dirs = means / np.linalg.norm(means, axis=1, keepdims=True)
    sv = np.linalg.svd(dirs, compute_uv=False)
    if sv[-1] < 0.3 * sv[0]:
        raise RigInputError(
            "multi-position calibration: the positions do not span the three axes (turn the IMU so each axis "
            f"points up and down; singular values of the gravity directions {np.round(sv, 3).tolist()})"
        )
    b = _solve_accel_bias(means)
    n = np.array([c.n_samples for c in cals], dtype=np.float64)
    gyro_bias = np.sum([np.array(c.gyro_bias_rad_s) * k for c, k in zip(cals, n, strict=True)], axis=0) / n.sum()
    resid = np.linalg.norm(means - b, axis=1) - GRAVITY_M_S2
    f0 = means[0] - b
    roll, pitch = _level_deg(f0)
    first = cals[0]
    return ImuCalibration(
        gyro_bias_rad_s=_vec3(gyro_bias),
        accel_bias_m_s2=_vec3(b),
        accel_bias_estimated=True,
        level_roll_deg=roll,
        level_pitch_deg=pitch,
        accel_norm_error_m_s2=float(np.sqrt(np.mean(resid**2))),
        gyro_noise_rad_s=first.gyro_noise_rad_s,
        accel_noise_m_s2=first.accel_noise_m_s2,
        still_duration_s=float(sum(c.still_duration_s for c in cals)),
        n_samples=int(n.sum()),
        n_positions=len(tables),
        temp_c=first.temp_c,
        source=source,
    )


def apply_calibration(table: ImuTable, cal: ImuCalibration) -> ImuTable:
    """``table`` with the biases subtracted (gyro − b_g, accel − b_a)."""
    return ImuTable(
        t_s=table.t_s,
        gyro_rad_s=table.gyro_rad_s - np.asarray(cal.gyro_bias_rad_s),
        accel_m_s2=table.accel_m_s2 - np.asarray(cal.accel_bias_m_s2),
        temp_c=table.temp_c,
    )


def save_calibration(path: str | Path, cal: ImuCalibration) -> None:
    """Write ``[imu_calibration]`` TOML (see the module docstring)."""
    import tomli_w

    Path(path).write_text(tomli_w.dumps({"imu_calibration": cal.to_dict()}), encoding="utf-8")


def _triple(d: dict[str, Any], key: str, path: str, default: tuple[float, float, float] | None = None,
            ) -> tuple[float, float, float]:
    if key not in d:
        if default is not None:
            return default
        raise RigInputError(f"{path}: [imu_calibration] is missing {key}")
    v = d[key]
    try:
        vals = [float(x) for x in v]
    except (TypeError, ValueError):
        raise RigInputError(f"{path}: [imu_calibration] {key} = {v!r}: expected 3 numbers") from None
    if len(vals) != 3 or not all(math.isfinite(x) for x in vals):
        raise RigInputError(f"{path}: [imu_calibration] {key} = {v!r}: expected 3 finite numbers")
    return (vals[0], vals[1], vals[2])


def load_calibration(path: str | Path) -> ImuCalibration:
    """Read a calibration TOML written by :func:`save_calibration`; RigInputError names a bad field."""
    p = str(path)
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise RigInputError(f"{p}: not valid TOML: {exc}") from None
    d = data.get("imu_calibration")
    if not isinstance(d, dict):
        raise RigInputError(f"{p}: no [imu_calibration] table")
    version = d.get("version", CALIBRATION_VERSION)
    if version != CALIBRATION_VERSION:
        raise RigInputError(
            f"{p}: [imu_calibration] version = {version!r}: this rig reads version {CALIBRATION_VERSION}"
        )
    zero = (0.0, 0.0, 0.0)
    known = {"version", "gyro_bias_rad_s", "accel_bias_m_s2", "accel_bias_estimated", "level_roll_deg",
             "level_pitch_deg", "accel_norm_error_m_s2", "gyro_noise_rad_s", "accel_noise_m_s2", "still_duration_s",
             "n_samples", "n_positions", "temp_c", "source"}
    try:
        return ImuCalibration(
            gyro_bias_rad_s=_triple(d, "gyro_bias_rad_s", p),
            accel_bias_m_s2=_triple(d, "accel_bias_m_s2", p, zero),
            accel_bias_estimated=bool(d.get("accel_bias_estimated", False)),
            level_roll_deg=float(d.get("level_roll_deg", 0.0)),
            level_pitch_deg=float(d.get("level_pitch_deg", 0.0)),
            accel_norm_error_m_s2=float(d.get("accel_norm_error_m_s2", 0.0)),
            gyro_noise_rad_s=_triple(d, "gyro_noise_rad_s", p, zero),
            accel_noise_m_s2=_triple(d, "accel_noise_m_s2", p, zero),
            still_duration_s=float(d.get("still_duration_s", 0.0)),
            n_samples=int(d.get("n_samples", 0)),
            n_positions=int(d.get("n_positions", 1)),
            temp_c=None if "temp_c" not in d else float(d["temp_c"]),
            source=str(d.get("source", "")),
            extra={k: v for k, v in d.items() if k not in known},
        )
    except (TypeError, ValueError) as exc:
        if isinstance(exc, RigInputError):
            raise
        raise RigInputError(f"{p}: [imu_calibration] has a field of the wrong type: {exc}") from None
