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
  the minimum whose local slope (least squares over ±``RW_SLOPE_HALF_WIDTH`` points: the curve is noisy at
  long τ) is within the tolerance of +½, each point weighted by 1/τ (∝ its number of independent averages);
  K is its value at τ = 3 s. None when no such region exists (run too short).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import RigInputError
from fusion.formats import ImuTable
from imu.model import FLICKER_FLOOR_FACTOR, ImuModel, flicker_weights, gauss_markov_avar

__all__ = [
    "FLICKER_FLOOR_FACTOR",
    "PLAN_MAX_SAMPLES",
    "PLAN_MIN_SEARCH_FRACTION",
    "SLOPE_TOLERANCE",
    "AllanFit",
    "AllanReport",
    "allan_deviation",
    "analyse_imu",
    "fit_allan",
    "fit_axes",
    "model_adev",
    "plot_allan",
    "sensor_terms",
    "static_bench_model",
    "static_run_plan",
]

FloatArray = NDArray[np.float64]

SLOPE_TOLERANCE = 0.12
"""Points whose local log-log slope is within this of ∓½ are used for the white-noise / random-walk lines."""
TAUS_PER_DECADE = 12
"""Averaging-time grid density."""
RW_SLOPE_HALF_WIDTH = 3
"""The random-walk region's local slope is fitted over ±this many grid points (±¼ decade)."""
MAX_TAU_FRACTION = 1.0 / 9.0
"""Largest τ as a fraction of the record length (the estimate gets too few averages beyond)."""
MIN_SEARCH_FRACTION = 1.0 / 20.0
"""The minimum (bias instability) is searched for τ up to this fraction of the record: beyond, the curve has
too few independent averages and its downward fluctuations would bias B low."""
MIN_SAMPLES = 100
"""Fewer samples than this cannot give a useful Allan curve."""
PLAN_MIN_SEARCH_FRACTION = 1.0 / 100.0
"""Minimum search limit for runs of :func:`static_run_plan` (≥ 100 averages at every τ searched). Those runs
reach far past the τ where the random walk takes over, and there one realisation's curve scatters by tens of
% (a random walk has few independent long-term degrees of freedom): with the default 1/20 one bench axis read
B 15 % low from a dip at τ ≈ 1300·τc, with 1/100 the search stops at 300·τc, past the floor minimum (~32·τc)."""
PLAN_MAX_SAMPLES = 4_000_000
"""Default sample budget of :func:`static_run_plan`."""
PLAN_FLOOR_SPAN = 30_000.0
"""Run length, in white/floor crossing times τc, of a run that identifies N and B: the minimum (near 32·τc
for the presets' floors) then has ~1000 independent averages, and its scatter over seeds and axes is ±5 %
(at 3000·τc it is −20 … +10 %: the minimum of a noisy curve)."""
PLAN_RW_SPAN = 100_000.0
"""Run length, in multiples of the τ where the random walk takes over, of a run that identifies K. A random
walk's Allan deviation at long τ rests on few independent averages: at 10 000× one axis in ~50 fits lands
−21 % (slope never reaching +½ over a decade), at 100 000× every fit of 48 is within +0.2 … +5 %."""
PLAN_WHITE_ONLY_S = 100.0
"""Run length, s, of a white-noise-only (or noiseless) sensor."""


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


def _line_fit(taus: FloatArray, adev: FloatArray, sel: NDArray[np.bool_], slope: float, tau_ref: float,
              weights: FloatArray | None = None) -> float:
    """Value at ``tau_ref`` of the fixed-slope log-log line through the selected points (optionally weighted)."""
    log_b = np.average(np.log(adev[sel]) - slope * np.log(taus[sel]), weights=None if weights is None else weights[sel])
    return float(np.exp(log_b + slope * math.log(tau_ref)))


def _window_slope(log_t: FloatArray, log_a: FloatArray, half_width: int) -> FloatArray:
    """Local log-log slope at each point: least-squares slope over the ±``half_width`` neighbouring points
    (fewer at the ends) — steadier than a centred difference where the curve is noisy (long τ)."""
    n = log_t.size
    out = np.empty(n)
    for i in range(n):
        a, b = max(0, i - half_width), min(n, i + half_width + 1)
        if b - a < 2:
            out[i] = 0.0
            continue
        t, y = log_t[a:b], log_a[a:b]
        tc = t - t.mean()
        out[i] = float(np.sum(tc * (y - y.mean())) / np.sum(tc * tc))
    return out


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

    rw_slope = _window_slope(log_t, log_a, RW_SLOPE_HALF_WIDTH)
    rw_sel = _longest_run((idx >= i_min) & (np.abs(rw_slope - 0.5) < SLOPE_TOLERANCE))
    rw: float | None = None
    rw_range = None
    if rw_sel.any():
        # Weights ∝ 1/τ: the number of independent averages, so the few-average points at the longest τ
        # (the noisiest of the curve) do not pull the line.
        rw = _line_fit(taus, ad, rw_sel, 0.5, 3.0, weights=1.0 / taus)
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
    return AllanReport(
        rate_hz=rate,
        duration_s=float(t[-1] - t[0]),
        gyro=fit_axes(table.gyro_rad_s, rate),
        accel=fit_axes(table.accel_m_s2, rate),
        n_gaps=n_gaps,
        notes=tuple(notes),
    )


def fit_axes(data: ArrayLike, rate_hz: float, min_search_fraction: float = MIN_SEARCH_FRACTION,
             ) -> tuple[AllanFit, AllanFit, AllanFit]:
    """Allan fits of the three columns of ``data`` (N, 3), uniformly sampled at ``rate_hz``; the minimum is
    searched up to ``min_search_fraction`` of the record (runs of :func:`static_run_plan`:
    ``PLAN_MIN_SEARCH_FRACTION``)."""
    d = np.asarray(data, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise RigInputError(f"Allan fit_axes needs an (N, 3) array, got shape {d.shape}")
    cap = min_search_fraction * d.shape[0] / rate_hz
    x, y, z = (fit_allan(*allan_deviation(d[:, i], rate_hz), cap) for i in range(3))
    return x, y, z


def sensor_terms(model: ImuModel, sensor: str) -> tuple[float, float, tuple[float, ...], float]:
    """(white noise N, bias instability B, Gauss–Markov times (s), random walk K) of ``model``'s ``sensor``
    (``"gyro"`` or ``"accel"``), in that sensor's units."""
    if sensor == "gyro":
        g = model.gyro
        return (g.noise_density_rad_s_rthz, g.bias_instability_rad_s, g.bias_correlation_times_s,
                g.rate_random_walk_rad_s2_rthz)
    if sensor == "accel":
        a = model.accel
        return (a.noise_density_m_s2_rthz, a.bias_instability_m_s2, a.bias_correlation_times_s,
                a.bias_random_walk_m_s3_rthz)
    raise RigInputError(f"sensor must be 'gyro' or 'accel', got {sensor!r}")


def static_bench_model(model: ImuModel) -> ImuModel:
    """``model`` as an Allan bench sees it: constant 25 °C (no warm-up drift) and no LSB — runs planned by
    :func:`static_run_plan` are decimated, and quantisation, dithered away by the white noise at the native
    rate (LSB²/12 is < 1 % of the per-sample white variance for every preset), would not be at low rates."""
    import dataclasses

    from imu.model import TemperatureProfile

    return dataclasses.replace(
        model,
        temperature=TemperatureProfile(),
        gyro=dataclasses.replace(model.gyro, lsb_rad_s=0.0),
        accel=dataclasses.replace(model.accel, lsb_m_s2=0.0),
    )


def model_adev(taus_s: ArrayLike, model: ImuModel, sensor: str) -> FloatArray:
    """The Allan deviation (M,) the simulator's noise terms imply for ``sensor`` at ``taus_s`` (M,) s:
    σ² = N²/τ + Σ Gauss–Markov σ²(τ) (:func:`imu.model.gauss_markov_avar`) + K²τ/3 (white noise, flicker-like
    floor and random walk; constant errors do not show in an Allan deviation)."""
    taus = np.asarray(taus_s, dtype=np.float64)
    n, b, times, k = sensor_terms(model, sensor)
    avar = n**2 / taus + k**2 * taus / 3.0
    for t, var in zip(times, flicker_weights(times, b), strict=True):
        if var > 0:
            avar = avar + gauss_markov_avar(taus, t, float(var))
    return np.asarray(np.sqrt(avar))


def static_run_plan(model: ImuModel, sensor: str, *, target: str = "floor",
                    max_samples: int = PLAN_MAX_SAMPLES) -> tuple[float, float]:
    """(duration s, rate Hz) of a static run that lets :func:`fit_allan` identify ``sensor``'s terms.

    ``target="floor"``: white noise N and bias instability B. With a floor (B > 0), τc = (N / 0.664·B)² is
    where white noise meets it and the run is ``PLAN_FLOOR_SPAN``·τc. ``target="random_walk"``: K, over
    ``PLAN_RW_SPAN`` × the τ where K·√(τ/3) meets the floor. N and K are decades apart in τ (the presets'
    random walk takes over at 1000·τc), so one run within a sample budget cannot resolve both: the bench
    makes one run of each. Without a floor (Kalibr-style white + random walk) the white/random-walk crossing
    τx = √3·N/K plays both roles (floor run 300·τx). The rate is the model's nominal rate, lowered to fit
    ``max_samples``: white noise keeps its density at any rate, so the Allan curve at τ ≥ one sample does not
    depend on it (the low-pass, at or above 0.45·rate, is then not applied)."""
    if target not in ("floor", "random_walk"):
        raise RigInputError(f"static_run_plan: target must be 'floor' or 'random_walk', got {target!r}")
    n, b, _times, k = sensor_terms(model, sensor)
    floor = FLICKER_FLOOR_FACTOR * b
    if floor > 0 and n > 0:
        duration = PLAN_FLOOR_SPAN * (n / floor) ** 2
        if target == "random_walk" and k > 0:
            duration = PLAN_RW_SPAN * 3.0 * (floor / k) ** 2
    elif n > 0 and k > 0:
        tau_x = math.sqrt(3.0) * n / k
        duration = (PLAN_RW_SPAN if target == "random_walk" else PLAN_FLOOR_SPAN / 10.0) * tau_x
    else:
        duration = PLAN_WHITE_ONLY_S
    rate = min(model.nominal_rate_hz, max_samples / duration)
    return duration, rate


def plot_allan(report: AllanReport, path: str, title: str = "", model: ImuModel | None = None,
               join_tau_s: dict[str, float] | None = None) -> None:
    """Write a two-panel log-log Allan plot (gyro, accel) with the fitted −½ / +½ lines and the B floor; with
    ``model``, also the Allan deviation its noise terms imply (:func:`model_adev`, thick grey). ``join_tau_s``
    (per sensor name): τ where a curve stitched from two runs changes run (marked by a vertical line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), constrained_layout=True)
    for ax, fits, unit, name in (
        (axes[0], report.gyro, "rad/s", "gyro"),
        (axes[1], report.accel, "m/s²", "accel"),
    ):
        if model is not None:
            spans = [f.taus_s for f in fits if f.taus_s.size]
            if spans:
                t_all = np.geomspace(min(float(t[0]) for t in spans), max(float(t[-1]) for t in spans), 200)
                expected = model_adev(t_all, model, name)
                if np.any(expected > 0):
                    ax.loglog(t_all, expected, color="0.6", lw=4, alpha=0.5, label="model (preset)", zorder=0)
        plotted: list[FloatArray] = []
        for axis_name, fit, colour in zip("xyz", fits, ("C0", "C1", "C2"), strict=True):
            if not np.any(fit.adev > 0):
                continue
            plotted.append(fit.adev)
            terms = [f"N={fit.white_noise:.3g}" if fit.white_noise is not None else "N=—",
                     f"B={fit.bias_instability:.3g}",
                     f"K={fit.random_walk:.3g}" if fit.random_walk is not None else "K=—"]
            ax.loglog(fit.taus_s, fit.adev, color=colour, lw=1.4, label=f"{axis_name}: {', '.join(terms)}")
            t = fit.taus_s
            if fit.white_noise is not None:
                ax.loglog(t, fit.white_noise / np.sqrt(t), "--", color=colour, lw=0.8)
            if fit.random_walk is not None:
                ax.loglog(t, fit.random_walk * np.sqrt(t / 3.0), ":", color=colour, lw=1.0)
            ax.axhline(FLICKER_FLOOR_FACTOR * fit.bias_instability, color=colour, lw=0.5, alpha=0.6)
            ax.plot([fit.tau_min_s], [FLICKER_FLOOR_FACTOR * fit.bias_instability], "o", color=colour, ms=4)
        if plotted:
            lo = min(float(np.min(a)) for a in plotted)
            hi = max(float(np.max(a)) for a in plotted)
            ax.set_ylim(lo / 3.0, hi * 3.0)
            ax.legend(fontsize=8, title=f"fitted: N {unit}/√Hz, B {unit}, K {unit}/√s", title_fontsize=8)
        else:
            ax.text(0.5, 0.5, "no noise: Allan deviation is 0 at every τ", transform=ax.transAxes, ha="center")
        if join_tau_s and name in join_tau_s:
            ax.axvline(join_tau_s[name], color="0.3", lw=0.6, ls="-.")
            ax.annotate("floor run | random-walk run", (join_tau_s[name], 0.02), xycoords=("data", "axes fraction"),
                        ha="center", fontsize=7, color="0.3")
        ax.set_xlabel("averaging time τ (s)")
        ax.set_ylabel(f"Allan deviation ({unit})")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title(f"{name}: -- slope −½ (N at 1 s), ·· slope +½ (K at 3 s), — 0.664·B, ● minimum", fontsize=9)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
