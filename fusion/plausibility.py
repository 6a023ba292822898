"""Plausibility of sensor data before it reaches the filter: values within the sensor's range, specific force
near g at rest, Euler angles within their ranges, sample times within int64 and not ahead of the receiver.

Pure checks over arrays and numbers; the callers (``rig fuse``, the imu and fusion services) pick the limits
(an IMU preset's full-scale range, or the generic limits below) and report the findings.

* Beyond the range: a sensor cannot report a value beyond its full scale, so such a value is a wrong unit
  (degrees per second under a ``_rad_s`` header, milli-g under ``_m_s2``) or corrupt data: refused.
* ``|f|`` far from g while the gyro is quiet: the accelerometer is in g, not m/s² (refused), or miscalibrated
  (warned).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError
from fusion.formats import AttitudeTable, ImuTable, read_csv_rows

__all__ = [
    "GENERIC_ACCEL_RANGE_M_S2",
    "GENERIC_GYRO_RANGE_RAD_S",
    "INT64_MAX",
    "RANGE_MARGIN",
    "Finding",
    "SensorLimits",
    "check_attitude_deg",
    "check_attitude_file",
    "check_imu_arrays",
    "check_imu_file",
    "imu_sample_problem",
]

G_M_S2: Final = 9.80665
INT64_MAX: Final = 2**63 - 1
GENERIC_GYRO_RANGE_RAD_S: Final = math.radians(2000.0)
"""Full scale of a MEMS gyro when the part is not known: ±2000 °/s (the largest common setting)."""
GENERIC_ACCEL_RANGE_M_S2: Final = 32.0 * G_M_S2
"""Full scale of an accelerometer when the part is not known: ±32 g."""
RANGE_MARGIN: Final = 1.05
"""A value up to 5 % beyond the nominal full scale is still a (saturated, scaled) reading."""
REST_GYRO_RAD_S: Final = 0.05
"""Samples with |ω| below this (rad/s) count as 'at rest' for the |f| ≈ g check."""
REST_MIN_SAMPLES: Final = 50
F_REFUSE_BAND: Final = (0.5, 2.0)
"""Median |f| at rest outside this band (× g): a unit error (g instead of m/s²), refused."""
F_WARN_BAND: Final = (0.9, 1.1)
"""Median |f| at rest outside this band (× g): warned (miscalibrated or moving)."""
ROLL_YAW_LIMIT_DEG: Final = 360.0
PITCH_LIMIT_DEG: Final = 90.0 + 1e-6


@dataclass(frozen=True)
class SensorLimits:
    """Full-scale ranges of one IMU: ±``gyro_rad_s`` per axis, ±``accel_m_s2`` per axis; ``source`` says where
    they come from (a preset name or 'generic')."""

    gyro_rad_s: float = GENERIC_GYRO_RANGE_RAD_S
    accel_m_s2: float = GENERIC_ACCEL_RANGE_M_S2
    source: str = "generic ±2000 °/s, ±32 g"

    def __post_init__(self) -> None:
        if not (self.gyro_rad_s > 0 and self.accel_m_s2 > 0):
            raise RigInputError(f"sensor limits must be > 0, got gyro {self.gyro_rad_s!r}, accel {self.accel_m_s2!r}")


GYRO_COLUMNS: Final = ("gx_rad_s", "gy_rad_s", "gz_rad_s")
ACCEL_COLUMNS: Final = ("ax_m_s2", "ay_m_s2", "az_m_s2")


def imu_sample_problem(
    gyro_rad_s: tuple[float, float, float], accel_m_s2: tuple[float, float, float], limits: SensorLimits
) -> str | None:
    """Why one IMU sample (body rates rad/s, specific force m/s², each (3,)) is implausible, or None."""
    for name, v in zip(GYRO_COLUMNS, gyro_rad_s, strict=True):
        if not math.isfinite(v) or abs(v) > limits.gyro_rad_s * RANGE_MARGIN:
            return f"{name} = {v:.6g} rad/s beyond the gyro range ±{limits.gyro_rad_s:.4g} rad/s ({limits.source})"
    for name, v in zip(ACCEL_COLUMNS, accel_m_s2, strict=True):
        if not math.isfinite(v) or abs(v) > limits.accel_m_s2 * RANGE_MARGIN:
            return (f"{name} = {v:.6g} m/s² beyond the accelerometer range ±{limits.accel_m_s2:.4g} m/s² "
                    f"({limits.source})")
    return None


@dataclass(frozen=True)
class Finding:
    """One implausible value: row index (0-based, data rows), column name, value and the reason."""

    row: int
    column: str
    value: float
    reason: str


def check_imu_arrays(
    gyro_rad_s: NDArray[np.float64], accel_m_s2: NDArray[np.float64], limits: SensorLimits
) -> tuple[Finding | None, list[str]]:
    """Check an IMU table: ``gyro_rad_s`` (N, 3) body rates, rad/s; ``accel_m_s2`` (N, 3) specific force, m/s².

    Returns (the first value that must be refused, or None; warnings). Refused: a value beyond the range (a
    wrong unit: deg/s under ``_rad_s`` gives values 57× too large), a median |f| at rest outside
    ``F_REFUSE_BAND`` × g (g instead of m/s²). Warned: median |f| at rest outside ``F_WARN_BAND`` × g."""
    gyro = np.asarray(gyro_rad_s, dtype=np.float64)
    accel = np.asarray(accel_m_s2, dtype=np.float64)
    warnings: list[str] = []
    for arr, columns, limit, unit, hint in (
        (gyro, GYRO_COLUMNS, limits.gyro_rad_s, "rad/s", "degrees per second under a _rad_s header?"),
        (accel, ACCEL_COLUMNS, limits.accel_m_s2, "m/s²", "milli-g or another unit under a _m_s2 header?"),
    ):
        bad = np.abs(arr) > limit * RANGE_MARGIN
        if np.any(bad):
            row, col = (int(v) for v in np.argwhere(bad)[0])
            value = float(arr[row, col])
            n_bad = int(np.count_nonzero(np.any(bad, axis=1)))
            return Finding(
                row, columns[col], value,
                f"{value:.6g} {unit} is beyond the sensor range ±{limit:.4g} {unit} ({limits.source}); "
                f"{n_bad} row(s) are; {hint}",
            ), warnings
    if len(gyro) == 0:
        return None, warnings
    f_norm = np.sqrt(np.einsum("ij,ij->i", accel, accel))  # (norm(axis=1) takes 3× as long on 300k rows)
    rest = np.einsum("ij,ij->i", gyro, gyro) < REST_GYRO_RAD_S**2
    sample = f_norm[rest] if np.count_nonzero(rest) >= REST_MIN_SAMPLES else f_norm
    median_g = float(np.median(sample)) / G_M_S2
    where = "at rest" if sample is not f_norm else "over the file"
    if not F_REFUSE_BAND[0] <= median_g <= F_REFUSE_BAND[1]:
        row = int(np.argmax(rest)) if np.any(rest) else 0
        return Finding(
            row, "ax_m_s2", float(f_norm[row]),
            f"the median specific force {where} is |f| = {median_g * G_M_S2:.4g} m/s² ({median_g:.3g} g), "
            f"far from g = {G_M_S2} m/s²: accelerations in g instead of m/s²?",
        ), warnings
    if not F_WARN_BAND[0] <= median_g <= F_WARN_BAND[1]:
        warnings.append(
            f"median |f| {where} = {median_g * G_M_S2:.4g} m/s² ({median_g:.3g} g), expected about g = "
            f"{G_M_S2} m/s²: accelerometer scale or bias off?"
        )
    return None, warnings


def check_attitude_deg(euler_deg: NDArray[np.float64]) -> Finding | None:
    """The first Euler angle out of range in ``euler_deg`` (N, 3) roll, pitch, yaw in degrees: |roll|, |yaw|
    ≤ 360°, |pitch| ≤ 90° (Tait-Bryan z-y-x); None if all are in range."""
    e = np.asarray(euler_deg, dtype=np.float64)
    limits = np.array([ROLL_YAW_LIMIT_DEG, PITCH_LIMIT_DEG, ROLL_YAW_LIMIT_DEG])
    bad = np.abs(e) > limits
    if not np.any(bad):
        return None
    row, col = (int(v) for v in np.argwhere(bad)[0])
    name = ("roll_deg", "pitch_deg", "yaw_deg")[col]
    return Finding(
        row, name, float(e[row, col]),
        f"{e[row, col]:.6g}° is out of range (|{name.split('_')[0]}| ≤ {limits[col]:.0f}°): radians or another "
        "convention?",
    )


def _line_of(path: str | Path, row: int) -> int:
    """File line number (1-based) of data row ``row`` (0-based) of an attitude-rig CSV."""
    _, _, rows = read_csv_rows(path)
    return rows[row][0] if 0 <= row < len(rows) else 0


def check_imu_file(path: str | Path, table: ImuTable, limits: SensorLimits) -> list[str]:
    """Check an IMU CSV read into ``table``; an implausible value → :class:`RigInputError` naming the file,
    line and column; returns warnings (``file: ...``)."""
    finding, warnings = check_imu_arrays(table.gyro_rad_s, table.accel_m_s2, limits)
    if finding is not None:
        raise RigInputError(f"{path} line {_line_of(path, finding.row)}, column {finding.column}: {finding.reason}")
    return [f"{path}: {w}" for w in warnings]


def check_attitude_file(path: str | Path, table: AttitudeTable) -> None:
    """Check an attitude CSV read into ``table`` (angles in radians): an angle out of range →
    :class:`RigInputError` naming the file, line and column."""
    finding = check_attitude_deg(np.degrees(table.euler_rad))
    if finding is not None:
        raise RigInputError(f"{path} line {_line_of(path, finding.row)}, column {finding.column}: {finding.reason}")
