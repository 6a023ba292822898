"""Error statistics of an attitude estimate against truth (the paper's Tables 2–4, plus RMS).

Truth is interpolated at the estimate's times (cubic splines of unwrapped Euler angles and of truth Euler
rates); estimate samples outside the truth's time span are left out. Angle errors are per-axis Euler
differences, wrapped, in degrees; the total attitude error is the angle of the rotation between estimate and
truth. Euler-rate errors are in rad/s, from the estimate's rate columns when it has them, otherwise from the
estimate's angles by central differences (``rate_source`` says which).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline

from fusion.conventions import attitude_error_rotvec, euler_error_rad, quaternion_from_euler, wrap_angle_rad
from fusion.errors import RigInputError
from fusion.formats import AttitudeTable

__all__ = ["AXES", "Alignment", "AxisStats", "ErrorReport", "align", "attitude_errors", "format_report"]

FloatArray = NDArray[np.float64]
AXES = ("roll", "pitch", "yaw")


@dataclass(frozen=True)
class Alignment:
    """Estimate and truth on the estimate's time base (M samples)."""

    t_s: FloatArray
    """(M,) times, s."""
    truth_euler_rad: FloatArray
    """(M, 3) truth roll, pitch, yaw."""
    est_euler_rad: FloatArray
    """(M, 3) estimated roll, pitch, yaw."""
    angle_error_rad: FloatArray
    """(M, 3) wrapped Euler differences, estimate − truth."""
    total_error_rad: FloatArray
    """(M,) angle of the rotation from truth to estimate."""
    truth_rate_rad_s: FloatArray
    """(M, 3) truth Euler rates."""
    est_rate_rad_s: FloatArray
    """(M, 3) estimated Euler rates."""
    rate_source: str
    """"columns" or "differentiated"."""
    est_sigma_rad: FloatArray | None
    """(M, 3) the estimate's 1σ, if it has sigma columns."""


@dataclass(frozen=True)
class AxisStats:
    """Statistics of one error series, in the unit of the series."""

    rms: float
    mean: float
    min: float
    max: float
    max_abs: float

    @classmethod
    def of(cls, e: FloatArray) -> AxisStats:
        """Statistics of the error samples ``e`` (M,)."""
        return cls(
            rms=float(np.sqrt(np.mean(e * e))),
            mean=float(np.mean(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            max_abs=float(np.max(np.abs(e))),
        )

    def to_dict(self) -> dict[str, float]:
        """``{"rms", "mean", "min", "max", "max_abs"}``."""
        return {"rms": self.rms, "mean": self.mean, "min": self.min, "max": self.max, "max_abs": self.max_abs}


@dataclass(frozen=True)
class ErrorReport:
    """Per-axis error statistics: angles in degrees, Euler rates in rad/s (as the paper's Table 2)."""

    n: int
    t_from_s: float
    t_to_s: float
    angle_deg: dict[str, AxisStats]
    rate_rad_s: dict[str, AxisStats]
    total_angle_deg: AxisStats
    rate_source: str
    within_1sigma: dict[str, float] | None
    """Fraction of samples with |error| ≤ 1σ per axis (≈ 0.68 for an honest Gaussian σ), if σ is given."""

    def to_dict(self) -> dict[str, Any]:
        """Plain data for ``--json``."""
        return {
            "n": self.n,
            "t_from_s": self.t_from_s,
            "t_to_s": self.t_to_s,
            "angle_deg": {k: v.to_dict() for k, v in self.angle_deg.items()},
            "rate_rad_s": {k: v.to_dict() for k, v in self.rate_rad_s.items()},
            "total_angle_deg": self.total_angle_deg.to_dict(),
            "rate_source": self.rate_source,
            "within_1sigma": self.within_1sigma,
        }


def _unwrapped_spline(t: FloatArray, euler: FloatArray) -> CubicSpline:
    return CubicSpline(t, np.unwrap(euler, axis=0), axis=0)


def align(
    truth: AttitudeTable, estimate: AttitudeTable, *, t_from_s: float | None = None, t_to_s: float | None = None
) -> Alignment:
    """Truth interpolated at the estimate's times inside ``[t_from_s, t_to_s]`` and the truth's span."""
    if len(truth) < 2:
        raise RigInputError("truth needs at least 2 samples")
    lo = truth.t_s[0] if t_from_s is None else max(float(t_from_s), float(truth.t_s[0]))
    hi = truth.t_s[-1] if t_to_s is None else min(float(t_to_s), float(truth.t_s[-1]))
    keep = (estimate.t_s >= lo) & (estimate.t_s <= hi)
    if np.count_nonzero(keep) < 2:
        raise RigInputError(
            f"fewer than 2 estimate samples inside the truth's time span [{truth.t_s[0]:.3f}, {truth.t_s[-1]:.3f}] s"
            " (and the chosen window)"
        )
    t = estimate.t_s[keep]
    spline = _unwrapped_spline(truth.t_s, truth.euler_rad)
    truth_euler = wrap_angle_rad(spline(t))
    if truth.euler_rate_rad_s is not None:
        truth_rate = CubicSpline(truth.t_s, truth.euler_rate_rad_s, axis=0)(t)
    else:
        truth_rate = spline(t, 1)
    est_euler = estimate.euler_rad[keep]
    if estimate.euler_rate_rad_s is not None:
        est_rate = estimate.euler_rate_rad_s[keep]
        source = "columns"
    else:
        est_rate = np.gradient(np.unwrap(estimate.euler_rad, axis=0), estimate.t_s, axis=0)[keep]
        source = "differentiated"
    q_truth = quaternion_from_euler(truth_euler)
    q_est = estimate.q_eb[keep] if estimate.q_eb is not None else quaternion_from_euler(est_euler)
    total = np.linalg.norm(attitude_error_rotvec(q_est, q_truth), axis=-1)
    return Alignment(
        t_s=t,
        truth_euler_rad=truth_euler,
        est_euler_rad=est_euler,
        angle_error_rad=euler_error_rad(est_euler, truth_euler),
        total_error_rad=total,
        truth_rate_rad_s=np.asarray(truth_rate, dtype=np.float64),
        est_rate_rad_s=np.asarray(est_rate, dtype=np.float64),
        rate_source=source,
        est_sigma_rad=None if estimate.sigma_rad is None else estimate.sigma_rad[keep],
    )


def attitude_errors(
    truth: AttitudeTable, estimate: AttitudeTable, *, t_from_s: float | None = None, t_to_s: float | None = None
) -> ErrorReport:
    """Per-axis error statistics of ``estimate`` against ``truth`` (see module docstring)."""
    a = align(truth, estimate, t_from_s=t_from_s, t_to_s=t_to_s)
    err_deg = np.rad2deg(a.angle_error_rad)
    rate_err = a.est_rate_rad_s - a.truth_rate_rad_s
    within = None
    if a.est_sigma_rad is not None:
        within = {
            ax: float(np.mean(np.abs(a.angle_error_rad[:, i]) <= a.est_sigma_rad[:, i])) for i, ax in enumerate(AXES)
        }
    return ErrorReport(
        n=int(a.t_s.size),
        t_from_s=float(a.t_s[0]),
        t_to_s=float(a.t_s[-1]),
        angle_deg={ax: AxisStats.of(err_deg[:, i]) for i, ax in enumerate(AXES)},
        rate_rad_s={ax: AxisStats.of(rate_err[:, i]) for i, ax in enumerate(AXES)},
        total_angle_deg=AxisStats.of(np.rad2deg(a.total_error_rad)),
        rate_source=a.rate_source,
        within_1sigma=within,
    )


def format_report(report: ErrorReport) -> str:
    """A plain-text table of the report, the paper's Table 2 layout plus RMS and mean."""
    lines = [
        f"{report.n} samples, t = {report.t_from_s:.3f} … {report.t_to_s:.3f} s; rates {report.rate_source}",
        f"{'angle':<7}{'RMS °':>10}{'mean °':>10}{'max|e| °':>10}   {'range [min, max] °':<24}",
    ]
    for ax, s in report.angle_deg.items():
        lines.append(f"{ax:<7}{s.rms:>10.4f}{s.mean:>10.4f}{s.max_abs:>10.4f}   [{s.min:+.4f}, {s.max:+.4f}]")
    t = report.total_angle_deg
    lines.append(f"{'total':<7}{t.rms:>10.4f}{t.mean:>10.4f}{t.max_abs:>10.4f}")
    lines.append(f"{'rate':<7}{'RMS r/s':>10}{'mean r/s':>10}{'max|e|':>10}   {'range [min, max] rad/s':<24}")
    for ax, s in report.rate_rad_s.items():
        lines.append(f"{ax:<7}{s.rms:>10.4f}{s.mean:>10.4f}{s.max_abs:>10.4f}   [{s.min:+.4f}, {s.max:+.4f}]")
    if report.within_1sigma is not None:
        parts = ", ".join(f"{ax} {v:.2f}" for ax, v in report.within_1sigma.items())
        lines.append(f"fraction of |error| ≤ 1σ (0.68 if σ is honest): {parts}")
    return "\n".join(lines)
