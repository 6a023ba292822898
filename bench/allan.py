"""Allan bench: for every IMU preset, long static simulated runs, Allan-fitted, against the preset's figures.

    .venv/bin/python bench/allan.py [--quick] [--preset NAME ...] [--out DIR] [--max-samples N]

What an Allan test on a bench does: the IMU at rest, constant temperature (the preset's warm-up profile is
replaced by a constant 25 °C), recorded for a long time. Each sensor (gyro, accelerometer) of each preset
gets its own runs, planned by :func:`imu.allan.static_run_plan`: a "floor" run (``PLAN_FLOOR_SPAN`` white/
floor crossing times) that identifies white noise N and bias instability B, and, if the preset has a random
walk, a "random-walk" run (``PLAN_RW_SPAN`` × the τ where the random walk takes over) that identifies K —
the presets' K takes over ~1000× later than N meets the floor, too far apart for one run in a sample budget.
Rates are the preset's nominal rate lowered to fit ``--max-samples``. At such decimated rates the LSB is
removed (at the native rate the white noise dithers it: LSB²/12 is < 1 % of the per-sample white variance
for every preset) and the low-pass is above Nyquist (not applied); white noise keeps its density, so the
curve at τ ≥ one sample is the native-rate one.

Prints one row per preset, sensor and axis: true (preset) and fitted N (ARW / VRW), B, K and the error in
%, then a worst-axis summary; writes ``DIR/allan.md`` (the same tables) and ``DIR/allan_<preset>.png``
(log-log Allan deviation, fitted slope −½ / +½ lines, 0.664·B floor, and the curve the preset's terms imply).

Reference for B: the preset's bias instability. The EuRoC/Kalibr preset has no flicker term (B = 0); its
Allan minimum is the white/random-walk crossing, and the reference there is the model curve's minimum / 0.664
(marked *). The floor of the other presets is a sum of Gauss–Markov processes designed flat to ~±2 %
(imu.model.flicker_weights), so fitted B reads a few % high by design.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.motion import make_scenario
from imu.allan import (
    FLICKER_FLOOR_FACTOR,
    PLAN_MAX_SAMPLES,
    PLAN_MIN_SEARCH_FRACTION,
    AllanFit,
    AllanReport,
    fit_axes,
    model_adev,
    plot_allan,
    sensor_terms,
    static_bench_model,
    static_run_plan,
)
from imu.model import ImuModel
from imu.presets import PRESET_NAMES, get_preset
from imu.simulator import simulate_imu

SEED = 2026
SENSORS = ("gyro", "accel")
UNITS = {"gyro": ("rad/s/√Hz", "rad/s", "rad/s²/√Hz"), "accel": ("m/s²/√Hz", "m/s²", "m/s³/√Hz")}


def run_sensor(model: ImuModel, sensor: str, target: str, max_samples: int, seed: int,
               ) -> tuple[tuple[AllanFit, ...], str, float]:
    """(three axis fits, run description, wall s) of one planned static run for ``sensor``."""
    duration, rate = static_run_plan(model, sensor, target=target, max_samples=max_samples)
    t0 = time.perf_counter()
    table = simulate_imu(make_scenario("static"), rate_hz=rate, duration_s=duration, model=model, seed=seed)
    fits = fit_axes(table.gyro_rad_s if sensor == "gyro" else table.accel_m_s2, rate, PLAN_MIN_SEARCH_FRACTION)
    wall = time.perf_counter() - t0
    return fits, f"{_span(duration)} @ {rate:.3g} Hz", wall


def _span(duration_s: float) -> str:
    days = duration_s / 86400.0
    if days >= 365.0:
        return f"{days / 365.25:.3g} years"
    if days >= 2.0:
        return f"{days:.3g} d"
    return f"{duration_s / 3600.0:.3g} h" if duration_s >= 3600.0 else f"{duration_s:.0f} s"


def stitch(floor: AllanFit, rw: AllanFit, join_tau_s: float) -> AllanFit:
    """One curve for the plot: the floor run up to ``join_tau_s``, the random-walk run beyond (the floor run's
    longest τ rest on few averages; the random-walk run has thousands there); N and B from the floor run, K from
    the random-walk run."""
    return dataclasses.replace(
        floor,
        taus_s=np.concatenate([floor.taus_s[floor.taus_s <= join_tau_s], rw.taus_s[rw.taus_s > join_tau_s]]),
        adev=np.concatenate([floor.adev[floor.taus_s <= join_tau_s], rw.adev[rw.taus_s > join_tau_s]]),
        random_walk=rw.random_walk,
        random_walk_tau_range_s=rw.random_walk_tau_range_s,
    )


def b_reference(model: ImuModel, sensor: str, fits: tuple[AllanFit, ...]) -> tuple[float, bool]:
    """(reference B, is-model-minimum) — see the module docstring."""
    n, b, _t, k = sensor_terms(model, sensor)
    if b > 0 or (n == 0 and k == 0):
        return b, False
    taus = np.geomspace(float(fits[0].taus_s[0]), float(fits[0].taus_s[-1]), 2000)
    return float(np.min(model_adev(taus, model, sensor))) / FLICKER_FLOOR_FACTOR, True


def _num(x: float | None) -> str:
    if x is None:
        return "not identified"
    return "0" if x == 0 else f"{x:.4g}"


def _err(fit: float | None, ref: float) -> tuple[str, float | None]:
    if fit is None:
        return "—", None
    if ref == 0:
        return ("exact" if fit == 0 else "≠ 0"), (0.0 if fit == 0 else None)
    e = 100.0 * (fit - ref) / ref
    return f"{e:+.1f}", e


def _worst(errors: list[float | None]) -> str:
    if not errors:
        return "—"
    if any(e is None for e in errors):
        return "non-zero on a noiseless sensor"
    return f"{max(abs(e) for e in errors if e is not None):.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", action="append", choices=PRESET_NAMES, help="only this preset (repeatable)")
    ap.add_argument("--quick", action="store_true", help="8× fewer samples per run (a smoke run)")
    ap.add_argument("--max-samples", type=int, default=PLAN_MAX_SAMPLES, help="samples per run")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out",
                    help="directory for allan.md and the plots")
    args = ap.parse_args()
    names = list(args.preset or PRESET_NAMES)
    max_samples = args.max_samples // (8 if args.quick else 1)
    args.out.mkdir(parents=True, exist_ok=True)

    rows = ["| preset | sensor | run | axis | N true | N fit | err % | B true | B fit | err % | K true | K fit "
            "| err % |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    summary = ["| preset | sensor | worst N err % | worst B err % | worst K err % | K identified |",
               "|---|---|---|---|---|---|"]
    print("\n".join(rows), flush=True)
    t_all = time.perf_counter()
    plots: list[str] = []
    for p_idx, name in enumerate(names):
        model = static_bench_model(get_preset(name))
        per_sensor: dict[str, tuple[AllanFit, ...]] = {}
        runs: dict[str, str] = {}
        joins: dict[str, float] = {}
        for s_idx, sensor in enumerate(SENSORS):
            seed = SEED + 10 * p_idx + 2 * s_idx
            floor_fits, run, wall = run_sensor(model, sensor, "floor", max_samples, seed)
            fits = floor_fits
            if sensor_terms(model, sensor)[3] > 0:  # a random walk to identify: its own long run
                rw_fits, rw_run, rw_wall = run_sensor(model, sensor, "random_walk", max_samples, seed + 1)
                join = PLAN_MIN_SEARCH_FRACTION * static_run_plan(model, sensor, max_samples=max_samples)[0]
                fits = tuple(stitch(f, r, join) for f, r in zip(floor_fits, rw_fits, strict=True))
                joins[sensor] = join
                run, wall = f"{run}; K: {rw_run}", wall + rw_wall
            per_sensor[sensor], runs[sensor] = fits, run
            n_ref, _b, _t, k_ref = sensor_terms(model, sensor)
            b_ref, b_is_model = b_reference(model, sensor, fits)
            errors: dict[str, list[float | None]] = {"N": [], "B": [], "K": []}
            n_k = 0
            for axis, fit in zip("xyz", fits, strict=True):
                cells = []
                for key, ref, got in (("N", n_ref, fit.white_noise), ("B", b_ref, fit.bias_instability),
                                      ("K", k_ref, fit.random_walk)):
                    text, e = _err(got, ref)
                    if got is not None:  # an unidentified K is counted in "K identified", not as an error
                        errors[key].append(e)
                        n_k += key == "K" and ref > 0
                    ref_text = f"{_num(ref)}*" if key == "B" and b_is_model else _num(ref)
                    cells += [ref_text, _num(got), text]
                row = f"| {name} | {sensor} | {run} ({wall:.0f} s) | {axis} | " + " | ".join(cells) + " |"
                rows.append(row)
                print(row, flush=True)
            k_text = f"{n_k}/3" if k_ref > 0 else "no K term"
            summary.append(f"| {name} | {sensor} | " + " | ".join(_worst(errors[k]) for k in ("N", "B", "K"))
                           + f" | {k_text} |")
        report = AllanReport(rate_hz=0.0, duration_s=0.0, gyro=per_sensor["gyro"],  # type: ignore[arg-type]
                             accel=per_sensor["accel"])  # type: ignore[arg-type]
        png = args.out / f"allan_{name}.png"
        plot_allan(report, str(png), model=model, join_tau_s=joins,
                   title=f"{name}, static at 25 °C — gyro {runs['gyro']}; accel {runs['accel']}")
        plots.append(png.name)
    total = time.perf_counter() - t_all
    print()
    print("\n".join(summary))
    print(f"\ntotal {total:.0f} s; plots in {args.out}")

    cmd = "python bench/allan.py" + (" --quick" if args.quick else "") + "".join(
        f" --preset {n}" for n in args.preset or ())
    md = [
        "# Allan bench: simulated static runs vs preset figures",
        "",
        f"`{cmd}` — {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, seed {SEED}, ≤ {max_samples:,} samples per run, "
        f"{total:.0f} s in all.",
        "",
        "N = white noise (ARW for the gyro, VRW for the accelerometer) at τ = 1 s, B = bias instability "
        "(Allan minimum / 0.664), K = rate / bias random walk at τ = 3 s. Units: gyro N rad/s/√Hz, B rad/s, "
        "K rad/s²/√Hz; accel N m/s²/√Hz, B m/s², K m/s³/√Hz. Error = (fit − true) / true. "
        "\\* no flicker term in the preset (EuRoC/Kalibr model): reference = model curve minimum / 0.664.",
        "",
        "## Worst axis per preset and sensor (|error| %)",
        "",
        *summary,
        "",
        "## Every axis",
        "",
        *rows,
        "",
        "## Plots",
        "",
        *[f"![{p}]({p})" for p in plots],
        "",
    ]
    (args.out / "allan.md").write_text("\n".join(md), encoding="utf-8")


if __name__ == "__main__":
    main()
