"""Paper benchmark: every vision method on ``paper-pitch`` and ``rig-3dof``, laid out like the paper's Tables 2/3
(error ranges of the Euler angles in degrees and of the Euler rates in rad/s), plus RMS and max |error|, side by
side with the paper's published numbers; the sensitivity analysis of §III.H (Table 5, Figs. 17–19); and the
throughput of tracking + pose (rendering excluded).

Data: the default rig (top and side camera, 1280×1024), the procedural Hawk (or ``--mesh/--skeleton``), rendered
in memory by :class:`vision.sim.render.Renderer` at ``--rate`` Hz (default 100) from :func:`fusion.motion.make_scenario`
truth; noise seeded per frame (:func:`vision.sim.render.frame_seed`). Frames are cached as ``.npy`` memory maps under
``--cache`` (default ``bench/out/cache``) so that a re-run costs no rendering. Seed 1 starts the scenario at
t = 0 (paper-pitch then starts level, as the paper's initial frame); any other seed also starts it at a seeded
random time in [0, 20) s (another stretch of the motion, another first-frame attitude). Every method is told
the first frame's attitude and position (``VisionSettings.reference_*``, as ``rig vision --reference-from-rig``).

Statistics are over the measurements each method passes on (``ok``); the withheld ones are counted.
Euler rates: backward difference (paper eq. 39) for ``paper``/``dlt``, Savitzky–Golay for the others
(``measurements_to_table``); the backward-difference rates of every method are in the extra table.

Run: ``.venv/bin/python bench/paper.py [--duration-pitch 10] [--duration-3dof 20] [--seeds 1,2]
[--methods paper,dlt,...] [--scenarios paper-pitch,rig-3dof] [--width 1280 --height 1024] [--mesh F --skeleton F]
[--no-figures] [--no-cache]``. Writes ``bench/out/paper.md`` (``--out``) and PNG figures to ``bench/out/``.
Timings are wall clock and process CPU time; other processes on the cores make the wall figures pessimistic
(the report records the cores and the load average).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

# RIG_BENCH_CODE=DIR imports the package from another checkout (``--baseline``: old code, same harness and frames)
sys.path.insert(0, os.environ.get("RIG_BENCH_CODE") or str(Path(__file__).resolve().parents[1]))

from fusion.conventions import wrap_angle_rad
from fusion.motion import MotionState, make_scenario
from vision.aircraft import AircraftModel, default_aircraft, load_aircraft
from vision.camera import Camera, default_cameras
from vision.estimators.skeleton_methods import SkeletonEstimator
from vision.pipeline import (
    DEFAULT_METHOD,
    METHODS,
    VisionMeasurement,
    VisionSettings,
    euler_rates,
    make_estimator,
    measurements_to_table,
)
from vision.sensitivity import SensitivityResult, skeleton_sensitivity
from vision.sim.render import Renderer, RenderSettings, frame_seed

FloatArray = NDArray[np.float64]
OUT_DIR = Path(__file__).resolve().parent / "out"
AXES = ("roll", "pitch", "yaw")
SYM = ("φ", "θ", "ψ")
START_RANGE_S = 20.0

# The paper's published numbers (Kasula et al., §IV): Table 2 (proposed method), Table 3 (DLT triangulation),
# both on its single-DOF sinusoidal pitch run; Table 5 (sensitivity, degrees).
PAPER_TABLES: dict[str, dict[str, Any]] = {
    "paper": {"table": "Table 2",
              "angles_deg": [(-0.0611, 0.0915), (-3.2346, 1.0573), (-0.0336, 0.0)],
              "rates_rad_s": [(-0.0036, 0.0034), (-0.1134, 0.1117), (-0.0118, 0.0043)]},
    "dlt": {"table": "Table 3",
            "angles_deg": [(-8.4232, 9.1544), (-0.5285, 5.4768), (-18.3760, 20.7626)],
            "rates_rad_s": [(-1.0423, 1.5736), (-1.8154, 1.7763), (-1.7981, 2.0070)]},
}
PAPER_TABLE5_DEG = (-0.0027, 0.1547, -0.0011)

TARGETS = {
    "paper-pitch": {"rms_deg": 0.05, "max_deg": 0.2, "rate_rms_rad_s": 0.01},
    "rig-3dof": {"rms_deg": 0.1},
    "throughput_fps": 100.0,
}


# --- data --------------------------------------------------------------------------------------------------


@dataclass
class RunData:
    """Rendered frames (memory map (N, 2, H, W) uint8) and truth of one scenario/seed."""

    scenario: str
    seed: int
    t_s: FloatArray
    truth: MotionState
    frames: NDArray[np.uint8]
    render_s: float


def _start_time(seed: int) -> float:
    return 0.0 if seed == 1 else float(np.random.default_rng([seed, 7]).uniform(0.0, START_RANGE_S))


def make_run(scenario: str, duration_s: float, seed: int, rate_hz: float, model: AircraftModel,
             model_key: str, cameras: Sequence[Camera], cache: Path | None) -> RunData:
    """Render (or load from ``cache``) ``duration_s`` of ``scenario`` at ``rate_hz``."""
    t0 = _start_time(seed)
    n = round(duration_s * rate_hz)
    t = t0 + np.arange(n) / rate_hz
    truth = make_scenario(scenario).sample(t)
    h, w = cameras[0].height, cameras[0].width
    key = json.dumps([scenario, n, seed, rate_hz, model_key, [c.to_dict() for c in cameras],
                      RenderSettings().to_dict(), 1], sort_keys=True, default=str)
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    path = done = None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        path = cache / f"{scenario}_s{seed}_{n}f_{w}x{h}_{digest}.npy"
        done = path.with_suffix(".done")
        if done.is_file() and path.is_file():
            frames = np.load(path, mmap_mode="r")
            return RunData(scenario, seed, t, truth, frames, float(done.read_text() or 0.0))
    if path is not None:
        frames = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=(n, 2, h, w))
    else:
        frames = np.zeros((n, 2, h, w), dtype=np.uint8)
    tic = time.perf_counter()
    with Renderer(model, cameras) as r:
        for i in range(n):
            imgs = r.render(truth.q_eb[i], truth.position_e_m[i], seed=frame_seed(seed, i, 0))
            frames[i, 0], frames[i, 1] = imgs[0], imgs[1]
            if i % 200 == 199:
                print(f"  rendered {i + 1}/{n} frames of {scenario} (seed {seed})", flush=True)
    render_s = time.perf_counter() - tic
    if path is not None and done is not None:
        assert isinstance(frames, np.memmap)
        frames.flush()
        done.write_text(f"{render_s:.3f}")
    return RunData(scenario, seed, t, truth, frames, render_s)


# --- evaluation --------------------------------------------------------------------------------------------


@dataclass
class MethodResult:
    """One method on one run: statistics of its passed-on measurements (angles deg, rates rad/s)."""

    method: str
    scenario: str
    seed: int
    n_frames: int
    n_ok: int
    t_s: FloatArray
    est_deg: FloatArray
    truth_deg: FloatArray
    err_deg: FloatArray
    sigma_deg: FloatArray
    rate_est: FloatArray
    rate_truth: FloatArray
    rate_err: FloatArray
    wall_s: float
    cpu_s: float
    flags: dict[str, int] = field(default_factory=dict)
    err_all_deg: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    rate_err_all: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def ok_fraction(self) -> float:
        return self.n_ok / max(self.n_frames, 1)

    @property
    def fps(self) -> float:
        return self.n_frames / max(self.wall_s, 1e-9)

    @property
    def cpu_fps(self) -> float:
        return self.n_frames / max(self.cpu_s, 1e-9)

    def rms(self) -> FloatArray:
        return _rms(self.err_deg)

    def max_abs(self) -> FloatArray:
        return _maxabs(self.err_deg)

    def rate_rms(self) -> FloatArray:
        return _rms(self.rate_err)

    def coverage(self, k: float = 3.0) -> FloatArray:
        """Fraction of measurements with |error| ≤ k σ, per axis."""
        if len(self.err_deg) == 0:
            return np.full(3, np.nan)
        return np.asarray(np.mean(np.abs(self.err_deg) <= k * self.sigma_deg, axis=0), dtype=np.float64)

    def nees(self) -> FloatArray:
        """RMS of error/σ per axis (1 = honest σ)."""
        if len(self.err_deg) == 0:
            return np.full(3, np.nan)
        return _rms(self.err_deg / np.maximum(self.sigma_deg, 1e-12))


def _rms(x: FloatArray) -> FloatArray:
    return np.sqrt(np.mean(x**2, axis=0)) if len(x) else np.full(3, np.nan)


def _maxabs(x: FloatArray) -> FloatArray:
    return np.max(np.abs(x), axis=0) if len(x) else np.full(3, np.nan)


def run_method(method: str, run: RunData, cameras: Sequence[Camera], model: AircraftModel,
               keep: list[Any] | None = None, overrides: dict[str, Any] | None = None) -> MethodResult:
    """Run one method over the frames, timing only ``process`` (tracking + pose)."""
    e0 = np.degrees(run.truth.euler_rad[0])
    p0 = run.truth.position_e_m[0]
    settings = VisionSettings(reference_euler_deg=(float(e0[0]), float(e0[1]), float(e0[2])),
                              reference_position_m=(float(p0[0]), float(p0[1]), float(p0[2])),
                              **(overrides or {}))
    est = make_estimator(method, cameras, model, settings)
    ms: list[VisionMeasurement] = []
    wall = cpu = 0.0
    for i in range(len(run.t_s)):
        images = [np.asarray(run.frames[i, 0]), np.asarray(run.frames[i, 1])]
        # the process CPU clock sums every thread (~0.1-1 ms a call): read it outside the wall-clock window
        c0 = time.process_time()
        w0 = time.perf_counter()
        m = est.process(float(run.t_s[i]), images)
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
        ms.append(m)
    if keep is not None:
        keep.append(est)
    flags: dict[str, int] = {}
    for m in ms:
        for f in m.flags:
            base = f.split("_")[0] if f.startswith("redetect") else f
            flags[base] = flags.get(base, 0) + 1
    ok = np.array([m.ok for m in ms])
    n_ok = int(np.sum(ok))
    # Every frame's estimate, withheld ones included (what the method computed, flagged or not): the paper
    # reports its whole run.
    e_all = np.array([m.euler_rad for m in ms])
    err_all = np.degrees(wrap_angle_rad(e_all - run.truth.euler_rad))
    rate_all = euler_rates(run.t_s, e_all, "backward" if method in ("paper", "dlt") else "savgol")
    rate_err_all = rate_all - run.truth.euler_rate_rad_s
    if n_ok == 0:
        z = np.zeros((0, 3))
        return MethodResult(method, run.scenario, run.seed, len(ms), 0, np.zeros(0), z, z, z, z, z, z, z, wall, cpu,
                            flags, err_all, rate_err_all)
    table = measurements_to_table(ms, method, settings)
    sel = np.nonzero(ok)[0]
    truth_e = run.truth.euler_rad[sel]
    err = np.degrees(wrap_angle_rad(table.euler_rad - truth_e))
    tr_deg = np.degrees(truth_e)
    est_deg = tr_deg + err  # the estimate on the truth's branch (yaw unwrapped the same way)
    assert table.euler_rate_rad_s is not None
    assert table.sigma_rad is not None
    rate_truth = run.truth.euler_rate_rad_s[sel]
    return MethodResult(method, run.scenario, run.seed, len(ms), n_ok, table.t_s, est_deg, tr_deg, err,
                        np.degrees(table.sigma_rad), table.euler_rate_rad_s, rate_truth,
                        table.euler_rate_rad_s - rate_truth, wall, cpu, flags, err_all, rate_err_all)


# --- sensitivity (§III.H) ----------------------------------------------------------------------------------


def sensitivity_from_paper_run(run: RunData, cameras: Sequence[Camera], model: AircraftModel, frame: int,
                               perturbation_m: float, seed: int) -> tuple[SensitivityResult, int, float]:
    """The paper's Jacobians (§III.H) from a ``paper`` run over frames 0..``frame``: P_i = the initial skeleton,
    P_f = the skeleton assembled from the corners tracked to ``frame`` (both (3, N) earth metres, the points
    usable in both). Returns (result, number of points, t of the frame)."""
    e0 = np.degrees(run.truth.euler_rad[0])
    p0 = run.truth.position_e_m[0]
    settings = VisionSettings(reference_euler_deg=(float(e0[0]), float(e0[1]), float(e0[2])),
                              reference_position_m=(float(p0[0]), float(p0[1]), float(p0[2])))
    est = SkeletonEstimator("paper", cameras, model, settings)
    for i in range(frame + 1):
        est.process(float(run.t_s[i]), [np.asarray(run.frames[i, 0]), np.asarray(run.frames[i, 1])])
    assert est.P_i is not None
    assert est.pixels is not None
    assert est.valid is not None
    P_f, usable = est._points_3d(est.pixels, est.valid)
    use = usable & np.all(np.isfinite(est.P_i), axis=1)
    res = skeleton_sensitivity(P_f[use].T, est.P_i[use].T, R_ref=est.R_ref, perturbation_m=perturbation_m, seed=seed)
    return res, int(np.sum(use)), float(run.t_s[frame])


def sensitivity_sigma(res_J_f: FloatArray, res_J_i: FloatArray, perturbation_m: float) -> FloatArray:
    """1σ (3,) of the first-order angle change for i.i.d. uniform ±perturbation on every coordinate."""
    var_u = perturbation_m**2 / 3.0
    return np.asarray(np.sqrt(var_u * (np.sum(res_J_f**2, axis=(1, 2)) + np.sum(res_J_i**2, axis=(1, 2)))),
                      dtype=np.float64)


# --- figures -----------------------------------------------------------------------------------------------


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _all_frames(res: MethodResult, rate_hz: float, rates: bool) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(t (N,), truth (N, 3), estimate (N, 3)) over every frame, withheld ones included (angles deg / rad/s)."""
    t = _start_time(res.seed) + np.arange(res.n_frames) / rate_hz
    st = make_scenario(res.scenario).sample(t)
    if rates:
        return t, st.euler_rate_rad_s, st.euler_rate_rad_s + res.rate_err_all
    tru = np.degrees(st.euler_rad)
    return t, tru, tru + res.err_all_deg


def figure_angles(res: MethodResult, path: Path, *, rates: bool = False, rate_hz: float = 100.0) -> None:
    """Figs. 11/13 (angles) or 12/14 (rates) layout: estimate vs truth per axis, error below. Where the method
    withheld frames, its estimate over every frame is drawn too (the paper plots its whole run)."""
    plt = _plt()
    fig, axs = plt.subplots(2, 3, figsize=(13, 6), sharex=True)
    unit = "rad/s" if rates else "°"
    est = res.rate_est if rates else res.est_deg
    tru = res.rate_truth if rates else res.truth_deg
    err = res.rate_err if rates else res.err_deg
    names = ("roll rate φ̇", "pitch rate θ̇", "yaw rate ψ̇") if rates else ("roll φ", "pitch θ", "yaw ψ")
    partial = res.n_ok < res.n_frames and len(res.err_all_deg) == res.n_frames
    if partial:
        t_all, tru_all, est_all = _all_frames(res, rate_hz, rates)
    for k in range(3):
        ax = axs[0, k]
        ax2 = axs[1, k]
        if partial:
            ax.plot(t_all, tru_all[:, k], "k-", lw=1.0, label="truth")
            ax.plot(t_all, est_all[:, k], "-", color="orange", lw=0.8, label="every frame (withheld incl.)")
            ax2.plot(t_all, est_all[:, k] - tru_all[:, k], "-", color="orange", lw=0.6)
        else:
            ax.plot(res.t_s, tru[:, k], "k-", lw=1.0, label="truth")
        ax.plot(res.t_s, est[:, k], "r--", lw=0.9, label=f"vision ({res.method}), passed on")
        ax.set_title(names[k])
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
        ax2.plot(res.t_s, err[:, k], "b.", ms=1.5) if partial else ax2.plot(res.t_s, err[:, k], "b-", lw=0.7)
        if not rates:
            ax2.fill_between(res.t_s, -3 * res.sigma_deg[:, k], 3 * res.sigma_deg[:, k], color="0.8", alpha=0.6,
                             label="±3σ (reported)")
            ax2.legend(loc="upper right", fontsize=7)
        ax2.set_ylabel(f"error ({unit})")
        ax2.set_xlabel("t (s)")
        ax2.grid(alpha=0.3)
    axs[0, 0].legend(loc="upper right", fontsize=8)
    what = "Euler rates" if rates else "Euler angles"
    fig.suptitle(f"{res.scenario}: {res.method} vs truth, {what} (seed {res.seed}, {res.n_ok}/{res.n_frames} ok)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def figure_method_vs_method(a: MethodResult, b: MethodResult, path: Path) -> None:
    """Figs. 15/16 layout: difference of two methods' angles and rates on their common frames."""
    plt = _plt()
    common, ia, ib = np.intersect1d(np.round(a.t_s, 6), np.round(b.t_s, 6), return_indices=True)
    fig, axs = plt.subplots(2, 3, figsize=(13, 5.5), sharex=True)
    for k in range(3):
        axs[0, k].plot(common, a.est_deg[ia, k] - b.est_deg[ib, k], "m-", lw=0.8)
        axs[0, k].set_title(f"{SYM[k]}: {a.method} − {b.method} (°)")
        axs[1, k].plot(common, a.rate_est[ia, k] - b.rate_est[ib, k], "g-", lw=0.8)
        axs[1, k].set_title(f"{SYM[k]}̇: {a.method} − {b.method} (rad/s)")
        axs[1, k].set_xlabel("t (s)")
        for ax in axs[:, k]:
            ax.grid(alpha=0.3)
    fig.suptitle(f"{a.scenario}: {a.method} vs {b.method} (paper Figs. 15–16)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def figure_all_errors(results: Sequence[MethodResult], path: Path) -> None:
    """Angle errors of every method, one panel per axis (log |error|)."""
    plt = _plt()
    fig, axs = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for r in results:
        for k in range(3):
            axs[k].semilogy(r.t_s, np.maximum(np.abs(r.err_deg[:, k]), 1e-5), lw=0.7,
                            label=f"{r.method} (RMS {r.rms()[k]:.3g}°)")
    for k in range(3):
        axs[k].set_ylabel(f"|{SYM[k]} error| (°)")
        axs[k].legend(fontsize=7, loc="upper right", ncol=3)
        axs[k].grid(alpha=0.3, which="both")
    axs[2].set_xlabel("t (s)")
    fig.suptitle(f"{results[0].scenario}: angle error of every method (seed {results[0].seed})")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def figure_sensitivity(res: SensitivityResult, axis: int, path: Path) -> None:
    """Figs. 17–19 layout: the sensitivity coefficients of one angle w.r.t. every skeleton coordinate."""
    plt = _plt()
    n = res.J_f.shape[1]
    fig, axs = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    x = np.arange(n)
    for ax, J, label in ((axs[0], res.J_f, "P_f (final frame)"), (axs[1], res.J_i, "P_i (initial frame)")):
        for c, comp in enumerate("XYZ"):
            ax.bar(x + (c - 1) * 0.27, np.degrees(J[axis, :, c]) * 1e-3, width=0.27, label=f"∂/∂{comp}")
        ax.set_xticks(x, [f"pt {i + 1}" for i in range(n)])
        ax.set_title(label)
        ax.grid(alpha=0.3, axis="y")
    axs[0].set_ylabel(f"∂{SYM[axis]}/∂coordinate (° per mm)")
    axs[1].legend(fontsize=8)
    fig.suptitle(f"DCM {AXES[axis]} sensitivity (paper Fig. {17 + axis})")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --- report ------------------------------------------------------------------------------------------------


def _rng(x: FloatArray, k: int, fmt: str = "{:+.4f}") -> str:
    if len(x) == 0:
        return "—"
    return f"[{fmt.format(float(np.min(x[:, k])))}, {fmt.format(float(np.max(x[:, k])))}]"


def _fmt3(v: FloatArray, fmt: str = "{:.4f}") -> str:
    return " / ".join(fmt.format(float(x)) for x in v)


def _total_rms(r: MethodResult) -> float:
    return float(np.sqrt(np.mean(r.err_deg**2))) if len(r.err_deg) else float("nan")


MIN_COMMON_FRAMES = 50
"""An improvement factor over `paper` needs at least this many frames that both methods pass on."""


def _common_factor(p: MethodResult, r: MethodResult) -> tuple[float, float, float, int]:
    """(factor, paper RMS, method RMS, frames) of angle RMS on the frames both pass on (NaN if too few)."""
    _, ip, ir = np.intersect1d(np.round(p.t_s, 6), np.round(r.t_s, 6), return_indices=True)
    if len(ip) < MIN_COMMON_FRAMES:
        return float("nan"), float("nan"), float("nan"), len(ip)
    a = float(np.sqrt(np.mean(p.err_deg[ip] ** 2)))
    b = float(np.sqrt(np.mean(r.err_deg[ir] ** 2)))
    return a / max(b, 1e-12), a, b, len(ip)


def _baseline_rms(p: MethodResult) -> float:
    """The `paper` method's angle RMS over *every* frame (the paper reports its whole run; most of its frames
    are withheld here once corners are lost, and the few passed-on ones are no fair baseline)."""
    return float(np.sqrt(np.mean(p.err_all_deg**2))) if len(p.err_all_deg) else float("nan")


def report(results: list[MethodResult], sens: tuple[SensitivityResult, float, int, float] | None,
           args: argparse.Namespace, render_info: list[str], figures: list[str]) -> str:
    """The markdown report."""
    lines: list[str] = []
    add = lines.append
    add("# Paper benchmark: vision attitude on rendered frames (bench/paper.py)")
    add("")
    argv = [a for a in sys.argv[1:] if a != "--replot"]
    add(f"Command: `{' '.join(['.venv/bin/python', 'bench/paper.py', *argv])}`"
        + (" (figures and this report redrawn by `--replot`)  " if args.replot else "  "))
    load = os.getloadavg()
    add(f"Machine: {os.cpu_count()} cores, load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} "
        "(1/5/15 min) when the report was written — shared with other jobs, so wall-clock rates are pessimistic.  ")
    add(f"Rig: default top/side cameras {args.width}×{args.height}, {args.rate:g} Hz, model "
        f"{'procedural Hawk' if args.mesh is None else args.mesh}; default method `{DEFAULT_METHOD}`.  ")
    for s in render_info:
        add(f"{s}  ")
    add("")
    scenarios = list(dict.fromkeys(r.scenario for r in results))
    seeds = sorted({r.seed for r in results})
    # Headline.
    add("## Headline")
    add("")
    for sc in scenarios:
        for seed in seeds:
            rs = {r.method: r for r in results if r.scenario == sc and r.seed == seed}
            if DEFAULT_METHOD in rs and "paper" in rs:
                d, p = rs[DEFAULT_METHOD], rs["paper"]
                fac, a, b, n_c = _common_factor(p, d)
                p_max = float(np.max(_maxabs(p.err_all_deg)))
                if np.isfinite(fac):
                    add(f"- **{sc}, seed {seed}: `{DEFAULT_METHOD}` is {fac:.0f}× more accurate than the paper's "
                        f"method** on the {n_c} frames the paper's method passes on (angle RMS {b:.4f}° vs {a:.4f}°). "
                        f"The paper's method keeps its six corners for {100 * p.ok_fraction:.0f}% of the run and "
                        f"flags the rest; over every frame its RMS is {_baseline_rms(p):.2f}° (worst {p_max:.1f}°) vs "
                        f"{_total_rms(d):.4f}° (worst {float(np.max(d.max_abs())):.4f}°).")
                else:
                    add(f"- **{sc}, seed {seed}: the paper's method loses its corners within {p.n_ok} frames** "
                        f"(flagged from then on; over every frame its RMS is {_baseline_rms(p):.1f}°, worst "
                        f"{p_max:.1f}°); `{DEFAULT_METHOD}`: RMS {_total_rms(d):.4f}°, worst "
                        f"{float(np.max(d.max_abs())):.4f}°, {100 * d.ok_fraction:.0f}% of frames passed on.")
    add("")
    for sc in scenarios:
        for seed in seeds:
            rs = [r for r in results if r.scenario == sc and r.seed == seed]
            if not rs:
                continue
            add(f"## {sc}, seed {seed} ({rs[0].n_frames} frame pairs, t = {rs[0].t_s[0] if len(rs[0].t_s) else 0:.2f} s"
                f" …)")
            add("")
            add("### Error ranges (paper Table 2/3 layout): [min, max] of angle error (°) and Euler-rate error "
                "(rad/s)")
            add("")
            add("| method | ok | φ (°) | θ (°) | ψ (°) | φ̇ (rad/s) | θ̇ (rad/s) | ψ̇ (rad/s) |")
            add("|---|---|---|---|---|---|---|---|")
            for r in rs:
                add(f"| `{r.method}` | {100 * r.ok_fraction:.1f}% | " + " | ".join(_rng(r.err_deg, k) for k in range(3))
                    + " | " + " | ".join(_rng(r.rate_err, k) for k in range(3)) + " |")
                if r.n_ok < r.n_frames:
                    add(f"| `{r.method}`, all frames incl. withheld | 100% | "
                        + " | ".join(_rng(r.err_all_deg, k) for k in range(3)) + " | "
                        + " | ".join(_rng(r.rate_err_all, k) for k in range(3)) + " |")
                if sc == "paper-pitch" and r.method in PAPER_TABLES:
                    pt = PAPER_TABLES[r.method]
                    add(f"| *paper's {pt['table']}* (`{r.method}`, Simscape) | — | "
                        + " | ".join(f"*[{a:+.4f}, {b:+.4f}]*" for a, b in pt["angles_deg"]) + " | "
                        + " | ".join(f"*[{a:+.4f}, {b:+.4f}]*" for a, b in pt["rates_rad_s"]) + " |")
            add("")
            add("### Accuracy, 1σ honesty, speed")
            add("")
            add("| method | angle RMS φ/θ/ψ (°) | max abs err φ/θ/ψ (°) | rate RMS φ̇/θ̇/ψ̇ (rad/s) | × better than "
                "`paper` (RMS on common passed-on frames) | RMS, all frames (°) | mean σ φ/θ/ψ (°) | within 3σ | "
                "RMS(err/σ) | frame pairs/s (wall, CPU) | flags |")
            add("|---|---|---|---|---|---|---|---|---|---|---|")
            p = next((r for r in rs if r.method == "paper"), None)
            for r in rs:
                fac = _common_factor(p, r)[0] if p is not None else float("nan")
                fac_s = f"{fac:.1f}" if np.isfinite(fac) else "n/a"
                sig = np.mean(r.sigma_deg, axis=0) if len(r.sigma_deg) else np.full(3, np.nan)
                flags = ", ".join(f"{k} {v}" for k, v in sorted(r.flags.items())) or "—"
                add(f"| `{r.method}` | {_fmt3(r.rms())} | {_fmt3(r.max_abs())} | {_fmt3(r.rate_rms())} | {fac_s} | "
                    f"{_fmt3(_rms(r.err_all_deg), '{:.3f}')} | {_fmt3(sig)} | {_fmt3(r.coverage(), '{:.2f}')} | "
                    f"{_fmt3(r.nees(), '{:.2f}')} | "
                    f"{r.fps:.0f}, {r.cpu_fps:.0f} | {flags} |")
            add("")
    # Targets.
    add("## Targets (default method)")
    add("")
    add("| target | scenario, seed | measured | met |")
    add("|---|---|---|---|")
    for r in results:
        if r.method != DEFAULT_METHOD:
            continue
        tg = TARGETS.get(r.scenario)
        if not isinstance(tg, dict):
            continue
        rms, mx, rr = r.rms(), r.max_abs(), r.rate_rms()
        add(f"| per-axis RMS ≤ {tg['rms_deg']}° | {r.scenario}, {r.seed} | {_fmt3(rms)} | "
            f"{'yes' if np.all(rms <= tg['rms_deg']) else 'NO'} |")
        if "max_deg" in tg:
            add(f"| max abs error ≤ {tg['max_deg']}° | {r.scenario}, {r.seed} | {_fmt3(mx)} | "
                f"{'yes' if np.all(mx <= tg['max_deg']) else 'NO'} |")
        if "rate_rms_rad_s" in tg:
            add(f"| Euler-rate RMS ≤ {tg['rate_rms_rad_s']} rad/s | {r.scenario}, {r.seed} | {_fmt3(rr)} | "
                f"{'yes' if np.all(rr <= tg['rate_rms_rad_s']) else 'NO'} |")
        add(f"| ≥ {TARGETS['throughput_fps']:.0f} frame pairs/s (tracking + pose) | {r.scenario}, {r.seed} | "
            f"{r.fps:.0f} wall, {r.cpu_fps:.0f} CPU | {'yes' if r.fps >= 100.0 else 'NO'} |")
    best: dict[tuple[str, int], str] = {}
    for sc in scenarios:
        for seed in seeds:
            rs = [r for r in results if r.scenario == sc and r.seed == seed and r.ok_fraction > 0.9]
            if rs:
                best[(sc, seed)] = min(rs, key=_total_rms).method
    add("")
    add("Most accurate method (angle RMS, ≥ 90 % frames passed on): "
        + "; ".join(f"{sc} seed {sd}: `{m}`" for (sc, sd), m in best.items()) + ".")
    add("")
    if sens is not None:
        res, pert_m, n_pts, t_f = sens
        add("## Sensitivity analysis (paper §III.H, Table 5, Figs. 17–19)")
        add("")
        add(f"Jacobians of φ, θ, ψ of `R = P_f P_i†` (eq. 40) with respect to the {n_pts} skeleton points' world "
            f"coordinates (X, Y, Z), from the `paper` run on paper-pitch: P_i = initial skeleton, P_f = skeleton at "
            f"t = {t_f:.2f} s (θ = 20°). Perturbation: every coordinate uniform in ±1 (unit: {pert_m * 1e3:g} mm; the "
            "paper does not state its unit), first order (eqs. 44–46) vs exact; the 1σ column is the spread of the "
            "first-order change over such random perturbations.")
        add("")
        mc = sensitivity_sigma(res.J_f, res.J_i, pert_m)
        add("| angle | change, first order (°) | change, exact (°) | paper Table 5 (°) | 1σ of the change over "
            "random perturbations (°) | largest coefficient (° / mm) |")
        add("|---|---|---|---|---|---|")
        for k in range(3):
            big = max(float(np.max(np.abs(res.J_f[k]))), float(np.max(np.abs(res.J_i[k]))))
            add(f"| {SYM[k]} | {math.degrees(res.change_rad[k]):+.4f} | {math.degrees(res.change_exact_rad[k]):+.4f} | "
                f"{PAPER_TABLE5_DEG[k]:+.4f} | {math.degrees(mc[k]):.4f} | {math.degrees(big) * 1e-3:.4f} |")
        add("")
    if figures:
        add("## Figures")
        add("")
        for f in figures:
            add(f"- `{f}`")
        add("")
    return "\n".join(lines)


def write_bare_mesh(out_dir: Path) -> tuple[Path, Path]:
    """A "user mesh" for the benchmark: the Hawk's geometry without its paint, as an STL in millimetres with
    forward-left-up axes and a centre of rotation offset from the mesh origin, plus its skeleton TOML. Loaded
    by :func:`vision.aircraft.load_aircraft`, it gets the generic painted-panel texture (fewer, other features)."""
    import trimesh

    model = default_aircraft()
    out_dir.mkdir(parents=True, exist_ok=True)
    flu = np.array([1.0, -1.0, -1.0])
    origin_mm = np.array([120.0, 0.0, 35.0])
    verts_mm = model.vertices_b_m * flu * 1e3 + origin_mm
    # FRD → FLU is a rotation (180° about x): the winding, and so the outward normals, are kept
    mesh = trimesh.Trimesh(verts_mm, np.asarray(model.faces), process=False)
    stl = out_dir / "hawk_bare.stl"
    data = mesh.export(file_type="stl")
    if not stl.is_file() or stl.read_bytes() != data:  # unchanged files keep the frame cache valid
        stl.write_bytes(data)
    lines = ['units = "mm"', 'axes = ["x", "-y", "-z"]', f"origin = [{origin_mm[0]}, {origin_mm[1]}, {origin_mm[2]}]",
             "[skeleton]"]
    for name, p_b in model.skeleton_b_m.items():
        q = p_b * flu * 1e3 + origin_mm
        lines.append(f"{name} = [{q[0]:.3f}, {q[1]:.3f}, {q[2]:.3f}]")
    toml = out_dir / "hawk_bare.toml"
    text = "\n".join(lines) + "\n"
    if not toml.is_file() or toml.read_text() != text:
        toml.write_text(text)
    return stl, toml


def replot(results: Sequence[MethodResult], sens: tuple[SensitivityResult, float, int, float] | None,
           args: argparse.Namespace, tag: str) -> list[str]:
    """All figures of a run from its results (first seed of each scenario)."""
    figures: list[str] = []
    if sens is not None:
        for k in range(3):
            p = args.figdir / f"paper_fig{17 + k}_sensitivity_{AXES[k]}{tag}.png"
            figure_sensitivity(sens[0], k, p)
            figures.append(_rel(p))
    for sc in dict.fromkeys(r.scenario for r in results):
        seed = min(r.seed for r in results if r.scenario == sc)
        this = [r for r in results if r.scenario == sc and r.seed == seed]
        figures.extend(_scenario_figures(this, sc, args, tag))
    return figures


def _scenario_figures(this: Sequence[MethodResult], sc: str, args: argparse.Namespace, tag: str) -> list[str]:
    figures: list[str] = []
    for r in this:
        if r.n_ok == 0:
            continue
        for rates in (False, True):
            p = args.figdir / f"paper_{sc}_{r.method}_{'rates' if rates else 'angles'}{tag}.png"
            figure_angles(r, p, rates=rates, rate_hz=args.rate)
            figures.append(_rel(p))
    byname = {r.method: r for r in this}
    if "dlt" in byname and "paper" in byname and byname["dlt"].n_ok and byname["paper"].n_ok:
        p = args.figdir / f"paper_{sc}_dlt_vs_paper{tag}.png"
        figure_method_vs_method(byname["dlt"], byname["paper"], p)
        figures.append(_rel(p))
    p = args.figdir / f"paper_{sc}_errors_all{tag}.png"
    figure_all_errors([r for r in this if r.n_ok], p)
    figures.append(_rel(p))
    return figures


def _rel(p: Path) -> str:
    root = OUT_DIR.parent.parent
    return str(p.relative_to(root)) if p.is_relative_to(root) else str(p)


# --- main --------------------------------------------------------------------------------------------------


def _baseline_throughput(args: argparse.Namespace, scenario: str, n: int, argv: Sequence[str] | None) -> str:
    """One throughput repeat of the checkout ``args.baseline`` on the same frames (this script in a child process
    with ``RIG_BENCH_CODE``): its JSON line (fps, cpu_fps, rms, ok)."""
    import subprocess

    cmd = [sys.executable, str(Path(__file__).resolve()), "--throughput", str(n), "--repeats", "1", "--scenarios",
           scenario, "--seeds", str(args.seeds).split(",")[0], "--rate", str(args.rate), "--width", str(args.width),
           "--height", str(args.height), "--duration-pitch", str(args.duration_pitch), "--duration-3dof",
           str(args.duration_3dof), "--cache", str(args.cache), *[f"--set={kv}" for kv in args.set]]
    if args.no_cache:
        cmd.append("--no-cache")
    env = {**os.environ, "RIG_BENCH_CODE": str(args.baseline.resolve()), "RIG_BENCH_JSON": "1"}
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return [line for line in out.splitlines() if line.startswith("{")][-1]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenarios", default="paper-pitch,rig-3dof")
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma list of {', '.join(METHODS)}")
    ap.add_argument("--duration-pitch", type=float, default=10.0, help="paper-pitch duration (s), paper Fig. 8")
    ap.add_argument("--duration-3dof", type=float, default=20.0, help="rig-3dof duration (s)")
    ap.add_argument("--seeds", default="1", help="comma list of seeds (1 = scenario from t = 0)")
    ap.add_argument("--rate", type=float, default=100.0, help="camera rate (Hz)")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--mesh", type=Path, default=None, help="user mesh (with --skeleton)")
    ap.add_argument("--skeleton", type=Path, default=None)
    ap.add_argument("--bare-mesh", action="store_true",
                    help="use a user mesh: the Hawk geometry as a bare STL (generic texture), see write_bare_mesh")
    ap.add_argument("--cache", type=Path, default=OUT_DIR / "cache")
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--no-sensitivity", action="store_true")
    ap.add_argument("--out", type=Path, default=OUT_DIR / "paper.md")
    ap.add_argument("--figdir", type=Path, default=OUT_DIR)
    ap.add_argument("--tag", default="", help="suffix for figure names (e.g. a mesh name)")
    ap.add_argument("--throughput", type=int, default=0, metavar="N",
                    help="only measure throughput: the default method on the first N frames of each scenario, "
                         "--repeats times (median and best)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", type=Path, default=None, metavar="DIR",
                    help="with --throughput: also run the code of another checkout DIR (e.g. the previous "
                         "commit's `git archive`) on the same frames with this harness, alternating repeats, "
                         "and print the ratio")
    ap.add_argument("--update", action="store_true",
                    help="run only --methods and replace their results in the last run's .pkl, then report")
    ap.add_argument("--replot", action="store_true", help="figures and report again from the results of the "
                                                           "last run (the .pkl next to --out)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a VisionSettings field (experiments), e.g. --set template_half_px=5")
    args = ap.parse_args(argv)
    overrides: dict[str, Any] = {}
    for kv in args.set:
        k, _, v = kv.partition("=")
        try:
            overrides[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k.strip()] = v
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            ap.error(f"unknown method {m!r}")
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    if args.bare_mesh:
        args.mesh, args.skeleton = write_bare_mesh(OUT_DIR / "usermesh")
        args.tag = args.tag or "usermesh"
    if (args.mesh is None) != (args.skeleton is None):
        ap.error("--mesh and --skeleton go together")
    if args.mesh is not None:
        model = load_aircraft(args.mesh, args.skeleton)
        model_key = hashlib.sha1(args.mesh.read_bytes() + args.skeleton.read_bytes()).hexdigest()
    else:
        model = default_aircraft()
        model_key = "default"
    cameras = default_cameras(args.width, args.height)
    cache = None if args.no_cache else args.cache
    results: list[MethodResult] = []
    render_info: list[str] = []
    figures: list[str] = []
    sens: tuple[SensitivityResult, float, int, float] | None = None
    args.figdir.mkdir(parents=True, exist_ok=True)
    tag = f"_{args.tag}" if args.tag else ""
    if args.replot:
        import pickle

        with args.out.with_suffix(".pkl").open("rb") as fh:
            results, sens, render_info, _ = pickle.load(fh)
        figures = replot(results, sens, args, tag)
        md = report(results, sens, args, render_info, figures)
        args.out.write_text(md + "\n")
        print(md)
        return 0
    if args.throughput:
        for sc in scenarios:
            dur = args.duration_pitch if sc == "paper-pitch" else args.duration_3dof
            run = make_run(sc, dur, seeds[0], args.rate, model, model_key, cameras, cache)
            n = min(args.throughput, len(run.t_s))
            sub = RunData(run.scenario, run.seed, run.t_s[:n], make_scenario(sc).sample(run.t_s[:n]), run.frames[:n],
                          run.render_s)
            fps, cpu, base_fps, base_cpu = [], [], [], []
            r: MethodResult | None = None
            base_line = ""
            for _ in range(args.repeats):
                r = run_method(DEFAULT_METHOD, sub, cameras, model, None, overrides)
                fps.append(r.fps)
                cpu.append(r.cpu_fps)
                if args.baseline is not None:
                    base_line = _baseline_throughput(args, sc, n, argv)
                    b = json.loads(base_line)
                    base_fps.append(b["fps"])
                    base_cpu.append(b["cpu_fps"])
            assert r is not None
            load = os.getloadavg()
            if os.environ.get("RIG_BENCH_JSON"):
                print(json.dumps({"fps": r.fps, "cpu_fps": r.cpu_fps, "rms": r.rms().tolist(), "ok": r.ok_fraction}))
                return 0
            print(f"throughput {DEFAULT_METHOD} {sc} {n} frame pairs {args.width}x{args.height}: wall median "
                  f"{np.median(fps):.0f} best {max(fps):.0f} pairs/s; CPU {np.median(cpu):.0f} pairs per CPU-s; "
                  f"RMS {_fmt3(r.rms())}° (ok {100 * r.ok_fraction:.0f} %); load {load[0]:.1f}", flush=True)
            if args.baseline is not None:
                b = json.loads(base_line)
                print(f"  baseline {args.baseline}: wall median {np.median(base_fps):.0f} pairs/s, CPU "
                      f"{np.median(base_cpu):.0f} pairs per CPU-s, RMS {_fmt3(np.array(b['rms']))}° (ok "
                      f"{100 * b['ok']:.0f} %); ratio this / baseline: wall "
                      f"{np.median(fps) / np.median(base_fps):.2f}, CPU {np.median(cpu) / np.median(base_cpu):.2f}",
                      flush=True)
        return 0
    for sc in scenarios:
        dur = args.duration_pitch if sc == "paper-pitch" else args.duration_3dof
        for seed in seeds:
            print(f"{sc}, seed {seed}: {dur:g} s at {args.rate:g} Hz", flush=True)
            run = make_run(sc, dur, seed, args.rate, model, model_key, cameras, cache)
            render_info.append(f"{sc} seed {seed}: {len(run.t_s)} frame pairs from t = {run.t_s[0]:.3f} s, rendering "
                               f"{run.render_s / max(len(run.t_s), 1) * 1e3:.0f} ms/pair (excluded from throughput)")
            this: list[MethodResult] = []
            for m in methods:
                r = run_method(m, run, cameras, model, None, overrides)
                this.append(r)
                print(f"  {m:13s} ok {100 * r.ok_fraction:5.1f}%  RMS {_fmt3(r.rms())}°  max {_fmt3(r.max_abs())}°  "
                      f"rate RMS {_fmt3(r.rate_rms())} rad/s  3σ {_fmt3(r.coverage(), '{:.2f}')}  "
                      f"{r.fps:.0f} pairs/s ({r.cpu_fps:.0f} CPU)", flush=True)
                if m == "paper" and sc == "paper-pitch" and sens is None and not args.no_sensitivity:
                    # At the first pitch maximum (t = 0.5 s, θ = 20°), all six corners still tracked.
                    frame = min(int(np.argmax(run.truth.euler_rad[: int(args.rate), 1])), len(run.t_s) - 1)
                    sres, n_pts, t_f = sensitivity_from_paper_run(run, cameras, model, frame, 1e-3, seed)
                    sens = (sres, 1e-3, n_pts, t_f)
                    if not args.no_figures:
                        for k in range(3):
                            p = args.figdir / f"paper_fig{17 + k}_sensitivity_{AXES[k]}{tag}.png"
                            figure_sensitivity(sres, k, p)
                            figures.append(_rel(p))
            results.extend(this)
            if args.no_figures or seed != seeds[0]:
                continue
            figures.extend(_scenario_figures(this, sc, args, tag))
    import pickle

    if args.update:
        with args.out.with_suffix(".pkl").open("rb") as fh:
            old, old_sens, old_info, _ = pickle.load(fh)
        new_keys = {(r.method, r.scenario, r.seed) for r in results}
        results = [r if (r.method, r.scenario, r.seed) not in new_keys
                   else next(n for n in results if (n.method, n.scenario, n.seed) == (r.method, r.scenario, r.seed))
                   for r in old] + [r for r in results if (r.method, r.scenario, r.seed)
                                    not in {(o.method, o.scenario, o.seed) for o in old}]
        sens = sens if sens is not None else old_sens
        render_info = old_info
        figures = replot(results, sens, args, tag) if not args.no_figures else figures
    with (args.out.with_suffix(".pkl")).open("wb") as fh:
        pickle.dump((results, sens, render_info, figures), fh)
    md = report(results, sens, args, render_info, figures)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(md + "\n")
    print()
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
