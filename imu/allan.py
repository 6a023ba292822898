"""Overlapping Allan deviation of IMU data and the IEEE Std 952 slope fits.

For a rate signal y (gyro rad/s or accel m/s²) sampled at ``rate_hz``, the overlapping Allan deviation σ(τ)
is computed by :func:`allantools.oadev` (frequency data). From the log-log curve:

* **white noise N** (ARW / VRW, unit/√Hz): a slope −½ line σ = N/√τ fitted (fixed slope, least squares in
  log) to the first contiguous run of points (from short τ, left of the minimum) whose local slope is within
  ±``SLOPE_TOLERANCE`` of −½; N is its
  value at τ = 1 s. (Quantisation and the low-pass give other slopes at the shortest τ; those points are
  excluded by the slope test.)
* **bias instability B** (unit): the minimum σ_min divided by 0.664 (flicker floor factor), at τ_min,
  searched up to ``MIN_SEARCH_FRACTION`` of the record length.
* **random walk K** (RRW, unit/√s): a slope +½ line σ = K·√(τ/3) fitted to the longest run of points right of
  the minimum with local slope within the tolerance of +½; K is its value at τ = 3 s. None when no such region exists
  (run too short).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import RigInputError
from fusion.formats import ImuTable
from imu.model import FLICKER_FLOOR_FACTOR

__all__ = [
    "FLICKER_FLOOR_FACTOR",
    "SLOPE_TOLERANCE",
    "AllanFit",
    "AllanReport",
    "allan_deviation",
    "analyse_imu",
    "fit_allan",
    "plot_allan",
]

FloatArray = NDArray[np.float64]

SLOPE_TOLERANCE = 0.12
"""Points whose local log-log slope is within this of ∓½ are used for the white-noise / random-walk lines."""
TAUS_PER_DECADE = 12
"""Averaging-time grid density."""
MAX_TAU_FRACTION = 1.0 / 9.0
"""Largest τ as a fraction of the record length (the estimate gets too few averages beyond)."""
MIN_SEARCH_FRACTION = 1.0 / 20.0
"""The minimum (bias instability) is searched for τ up to this fraction of the record: beyond, the curve has
too few independent averages and its downward fluctuations would bias B low."""
MIN_SAMPLES = 100
"""Fewer samples than this cannot give a useful Allan curve."""


@dataclass(frozen=True)
class AllanFit:
    """Noise terms fitted to one Allan-deviation curve (units of the signal, e.g. rad/s)."""

    taus_s: FloatArray
    """(M,) averaging times, s."""
    adev: FloatArray
    """(M,) overlapping Allan deviation, unit."""
    white_noise: float | None
    """N: σ of the −½ line at τ = 1 s, unit/√Hz (ARW for a gyro, VRW for an accelerometer)."""
    bias_instability: float
    """B = σ_min / 0.664, unit."""
    tau_min_s: float
    """τ at the minimum, s."""
    random_walk: float | None
    """K: σ of the +½ line at τ = 3 s, unit/√s; None if the curve has no +½ region."""
    white_tau_range_s: tuple[float, float] | None = None
    """τ span of the points used for N."""
    random_walk_tau_range_s: tuple[float, float] | None = None
    """τ span of the points used for K."""


@dataclass(frozen=True)
class AllanReport:
    """Allan fits of the three gyro and three accelerometer axes of one IMU record."""

    rate_hz: float
    duration_s: float
    gyro: tuple[AllanFit, AllanFit, AllanFit]
    accel: tuple[AllanFit, AllanFit, AllanFit]
    n_gaps: int = 0
    """Number of sample intervals longer than 1.5× the median (drops); the analysis treats data as uniform."""
    notes: tuple[str, ...] = field(default=())


def allan_deviation(y: ArrayLike, rate_hz: float, taus_s: ArrayLike | None = None) -> tuple[FloatArray, FloatArray]:
    """(τ (M,) s, overlapping Allan deviation (M,)) of the rate series ``y`` (N,) sampled at ``rate_hz``.

    Default τ grid: log-spaced (``TAUS_PER_DECADE`` per decade) from one sample to ``MAX_TAU_FRACTION`` of the
    record, rounded to whole samples."""
    import allantools

    data = np.asarray(y, dtype=np.float64)
    if data.ndim != 1 or data.size < MIN_SAMPLES:
        raise RigInputError(f"Allan deviation needs a 1-D series of ≥ {MIN_SAMPLES} samples, got shape {data.shape}")
    if not np.all(np.isfinite(data)):
        raise RigInputError("Allan deviation: series contains NaN or infinite values")
    if taus_s is None:
        m_max = max(2.0, data.size * MAX_TAU_FRACTION)
        m = np.unique(np.round(np.logspace(0, math.log10(m_max), max(2, int(math.log10(m_max) * TAUS_PER_DECADE) + 1))))
        taus = m / rate_hz
    else:
        taus = np.asarray(taus_s, dtype=np.float64)
    t_out, ad, _err, _n = allantools.oadev(data, rate=rate_hz, data_type="freq", taus=taus)
    t_arr, ad_arr = np.asarray(t_out, dtype=np.float64), np.asarray(ad, dtype=np.float64)
    good = np.isfinite(ad_arr) & (ad_arr >= 0)
    return t_arr[good], ad_arr[good]


def _line_fit(taus: FloatArray, adev: FloatArray, sel: NDArray[np.bool_], slope: float, tau_ref: float) -> float:
    """Value at ``tau_ref`` of the fixed-slope log-log line through the selected points."""
    log_b = np.mean(np.log(adev[sel]) - slope * np.log(taus[sel]))
    return float(np.exp(log_b + slope * math.log(tau_ref)))


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the True runs of ``mask``."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def _first_run(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Only the first run of True values (the clean white-noise region at short τ)."""
    out = np.zeros_like(mask)
    runs = _runs(mask)
    if runs:
        out[runs[0][0] : runs[0][1]] = True
    return out


def _longest_run(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Only the longest run of True values."""
    out = np.zeros_like(mask)
    runs = _runs(mask)
    if runs:
        a, b = max(runs, key=lambda r: r[1] - r[0])
        out[a:b] = True
    return out


def fit_allan(taus_s: ArrayLike, adev: ArrayLike, max_tau_for_min_s: float | None = None) -> AllanFit:
    """Fit white noise, bias instability and random walk to one Allan curve (see the module docstring).

    ``max_tau_for_min_s``: search the minimum only up to this τ (default: all; :func:`analyse_imu` passes
    ``MIN_SEARCH_FRACTION`` of the record)."""
    taus = np.asarray(taus_s, dtype=np.float64)
    ad = np.asarray(adev, dtype=np.float64)
    if taus.size and np.all(ad == 0.0):
        # A constant signal (ideal sensor at rest, or an axis pinned at its range): no noise at all.
        return AllanFit(taus_s=taus, adev=ad, white_noise=0.0, bias_instability=0.0, tau_min_s=float(taus[0]),
                        random_walk=None)
    keep = ad > 0.0
    taus, ad = taus[keep], ad[keep]
    if taus.size < 3:
        raise RigInputError("Allan fit needs at least 3 averaging times with non-zero deviation")
    searchable = taus <= max_tau_for_min_s if max_tau_for_min_s is not None else np.ones(taus.size, dtype=bool)
    if not searchable.any():
        searchable[0] = True
    i_min = int(np.flatnonzero(searchable)[np.argmin(ad[searchable])])
    log_t, log_a = np.log(taus), np.log(ad)
    # Local slope at each point: centred difference (one-sided at the ends).
    slope = np.gradient(log_a, log_t)
    idx = np.arange(taus.size)

    white_sel = _first_run((idx <= i_min) & (np.abs(slope + 0.5) < SLOPE_TOLERANCE))
    white: float | None = None
    white_range = None
    if white_sel.any():
        white = _line_fit(taus, ad, white_sel, -0.5, 1.0)
        white_range = (float(taus[white_sel].min()), float(taus[white_sel].max()))
    elif i_min > 0:
        j = int(np.argmin(np.abs(slope[: i_min + 1] + 0.5)))
        white = float(ad[j] * math.sqrt(taus[j]))
        white_range = (float(taus[j]), float(taus[j]))

    rw_sel = _longest_run((idx >= i_min) & (np.abs(slope - 0.5) < SLOPE_TOLERANCE))
    rw: float | None = None
    rw_range = None
    if rw_sel.any():
        rw = _line_fit(taus, ad, rw_sel, 0.5, 3.0)
        rw_range = (float(taus[rw_sel].min()), float(taus[rw_sel].max()))
    return AllanFit(
        taus_s=taus,
        adev=ad,
        white_noise=white,
        bias_instability=float(ad[i_min] / FLICKER_FLOOR_FACTOR),
        tau_min_s=float(taus[i_min]),
        random_walk=rw,
        white_tau_range_s=white_range,
        random_walk_tau_range_s=rw_range,
    )


def analyse_imu(table: ImuTable, rate_hz: float | None = None) -> AllanReport:
    """Allan fits for every gyro and accelerometer axis of ``table`` (static data expected).

    ``rate_hz``: sample rate; default 1 / median sample interval."""
    t = np.asarray(table.t_s, dtype=np.float64)
    if t.size < MIN_SAMPLES:
        raise RigInputError(f"Allan analysis needs ≥ {MIN_SAMPLES} samples, got {t.size}")
    dt = np.diff(t)
    med = float(np.median(dt))
    if not med > 0:
        raise RigInputError("Allan analysis: sample times are not increasing")
    rate = float(rate_hz) if rate_hz is not None else 1.0 / med
    n_gaps = int(np.sum(dt > 1.5 * med))
    notes: list[str] = []
    if n_gaps:
        notes.append(f"{n_gaps} gaps longer than 1.5 sample periods: data treated as uniformly sampled")
    tau_cap = MIN_SEARCH_FRACTION * t.size / rate
    fits_g = tuple(fit_allan(*allan_deviation(table.gyro_rad_s[:, i], rate), tau_cap) for i in range(3))
    fits_a = tuple(fit_allan(*allan_deviation(table.accel_m_s2[:, i], rate), tau_cap) for i in range(3))
    return AllanReport(
        rate_hz=rate,
        duration_s=float(t[-1] - t[0]),
        gyro=(fits_g[0], fits_g[1], fits_g[2]),
        accel=(fits_a[0], fits_a[1], fits_a[2]),
        n_gaps=n_gaps,
        notes=tuple(notes),
    )


def plot_allan(report: AllanReport, path: str, title: str = "") -> None:
    """Write a two-panel log-log Allan plot (gyro, accel) with the fitted −½ / +½ lines and the B floor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), constrained_layout=True)
    for ax, fits, unit, name in (
        (axes[0], report.gyro, "rad/s", "gyro"),
        (axes[1], report.accel, "m/s²", "accel"),
    ):
        for axis_name, fit, colour in zip("xyz", fits, ("C0", "C1", "C2"), strict=True):
            if not np.any(fit.adev > 0):
                continue
            ax.loglog(fit.taus_s, fit.adev, color=colour, label=f"{name} {axis_name}")
            t = fit.taus_s
            if fit.white_noise is not None:
                ax.loglog(t, fit.white_noise / np.sqrt(t), "--", color=colour, lw=0.8)
            if fit.random_walk is not None:
                ax.loglog(t, fit.random_walk * np.sqrt(t / 3.0), ":", color=colour, lw=0.8)
            ax.axhline(FLICKER_FLOOR_FACTOR * fit.bias_instability, color=colour, lw=0.5, alpha=0.6)
            ax.plot([fit.tau_min_s], [FLICKER_FLOOR_FACTOR * fit.bias_instability], "o", color=colour, ms=4)
        ax.set_xlabel("averaging time τ (s)")
        ax.set_ylabel(f"Allan deviation ({unit})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"{name}: -- slope −½ (N at τ=1 s), ·· slope +½ (K at τ=3 s), — 0.664·B")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
