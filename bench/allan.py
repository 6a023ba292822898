"""Allan bench: for every IMU preset, a long static simulated run, Allan-fitted, against the preset's figures.

    .venv/bin/python bench/allan.py [--quick] [--preset NAME ...] [--plots DIR]

The static run is what an Allan test on a bench does: constant temperature (the preset's warm-up profile is
replaced by a constant 25 °C), no motion. The run length is 3000 × the longer of the gyro/accel white-noise /
floor crossing times τc (so the floor minimum near 32·τc has ~100 independent averages), and the rate is the
preset's nominal rate reduced so that the run has at most ~4 M samples. At such decimated rates the LSB is
removed (at the native rate the white noise dithers it: its variance LSB²/12 is < 1 % of the white noise
for every preset) and the low-pass is above Nyquist (not applied). Prints one table row per preset and
sensor: preset value, fitted value, ratio, for N (ARW / VRW), B (bias instability) and K (random walk).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.motion import make_scenario
from imu.allan import analyse_imu, plot_allan
from imu.model import ImuModel, TemperatureProfile
from imu.presets import PRESET_NAMES, get_preset
from imu.simulator import simulate_imu

MAX_SAMPLES = 4_000_000
RUN_LENGTH_TAU_C = 3000.0
MIN_DURATION_S = 4 * 3600.0
SEED = 2026


def _tau_c(n: float, b: float) -> float:
    return (n / (0.664 * b)) ** 2 if b > 0 and n > 0 else 0.0


def bench_model(model: ImuModel) -> ImuModel:
    """The preset as an Allan bench sees it: constant temperature, no LSB (see module docstring)."""
    return dataclasses.replace(
        model,
        temperature=TemperatureProfile(),
        gyro=dataclasses.replace(model.gyro, lsb_rad_s=0.0),
        accel=dataclasses.replace(model.accel, lsb_m_s2=0.0),
    )


def run_length(model: ImuModel, quick: bool) -> tuple[float, float]:
    """(duration s, rate Hz) of the static run for ``model``."""
    tc = max(
        _tau_c(model.gyro.noise_density_rad_s_rthz, model.gyro.bias_instability_rad_s),
        _tau_c(model.accel.noise_density_m_s2_rthz, model.accel.bias_instability_m_s2),
    )
    duration = max(MIN_DURATION_S, RUN_LENGTH_TAU_C * tc)
    max_samples = MAX_SAMPLES / (8 if quick else 1)
    if quick:
        duration /= 4
    rate = min(model.nominal_rate_hz, max(1.0, max_samples / duration))
    return duration, rate


def _fmt(x: float | None) -> str:
    return "—" if x is None or x == 0 else f"{x:.3e}"


def _ratio(fit: float | None, ref: float) -> str:
    if fit is None or ref == 0:
        return "—"
    return f"{fit / ref:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", action="append", choices=PRESET_NAMES)
    ap.add_argument("--quick", action="store_true", help="quarter-length runs, 8× fewer samples")
    ap.add_argument("--plots", type=Path, help="directory for one Allan plot per preset")
    args = ap.parse_args()
    names = [n for n in (args.preset or PRESET_NAMES) if n != "ideal"]
    scenario = make_scenario("static")
    print("| preset | sensor | run | N preset | N fit | ratio | B preset | B fit | ratio | K preset | K fit | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for k, name in enumerate(names):
        model = bench_model(get_preset(name))
        duration, rate = run_length(model, args.quick)
        t0 = time.perf_counter()
        table = simulate_imu(scenario, rate_hz=rate, duration_s=duration, model=model, seed=SEED + k)
        report = analyse_imu(table)
        elapsed = time.perf_counter() - t0
        run = f"{duration / 3600:.0f} h @ {rate:.3g} Hz ({elapsed:.0f} s)"
        g, a = model.gyro, model.accel
        for sensor, fits, n_ref, b_ref, k_ref in (
            ("gyro", report.gyro, g.noise_density_rad_s_rthz, g.bias_instability_rad_s, g.rate_random_walk_rad_s2_rthz),
            ("accel", report.accel, a.noise_density_m_s2_rthz, a.bias_instability_m_s2, a.bias_random_walk_m_s3_rthz),
        ):
            for axis, fit in zip("xyz", fits, strict=True):
                # Without a flicker term (Kalibr model) the Allan minimum is the white/RW crossing, not B.
                b_fit = fit.bias_instability if b_ref > 0 else None
                print(
                    f"| {name} | {sensor} {axis} | {run} | {_fmt(n_ref)} | {_fmt(fit.white_noise)} | "
                    f"{_ratio(fit.white_noise, n_ref)} | {_fmt(b_ref)} | {_fmt(b_fit)} | {_ratio(b_fit, b_ref)} | "
                    f"{_fmt(k_ref)} | {_fmt(fit.random_walk)} | {_ratio(fit.random_walk, k_ref)} |"
                )
        sys.stdout.flush()
        if args.plots:
            args.plots.mkdir(parents=True, exist_ok=True)
            plot_allan(report, str(args.plots / f"allan_{name}.png"), title=f"{name}: static run {run}")


if __name__ == "__main__":
    main()
