"""`rig imu ...`: presets, simulate, allan, calibrate, capture, emulate."""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from fusion.errors import RigInputError
from fusion.formats import ImuTable, read_imu_csv, write_imu_csv

__all__ = ["register"]

imu_app = typer.Typer(
    name="imu",
    help="IMU tools: datasheet presets, simulated records, Allan deviation, static calibration, serial capture, "
    "protocol emulator.",
    no_args_is_help=True,
)

DEG = math.pi / 180.0


def _stderr_console() -> Any:
    from rich.console import Console

    return Console(stderr=True)


@imu_app.command("presets")
def presets(as_json: Annotated[bool, typer.Option("--json", help="Print every preset's settings as JSON.")] = False,
            ) -> None:
    """List the IMU presets with their key figures (ARW °/√h, bias instability °/h, accel noise µg/√Hz, ranges)."""
    import dataclasses

    from imu.presets import PRESET_NAMES, get_preset

    if as_json:
        out = {n: dataclasses.asdict(get_preset(n)) for n in PRESET_NAMES}
        typer.echo(json.dumps(out, indent=2, default=str))
        return
    typer.echo(f"{'preset':<16} {'ARW °/√h':>9} {'BI °/h':>8} {'RRW °/h/√h':>11} {'acc µg/√Hz':>11} "
               f"{'acc BI mg':>9} {'±°/s':>6} {'±g':>5} {'rate Hz':>7}  source")
    for n in PRESET_NAMES:
        m = get_preset(n)
        g, a = m.gyro, m.accel
        rng_g = "inf" if not math.isfinite(g.range_rad_s) else f"{g.range_rad_s / DEG:.0f}"
        rng_a = "inf" if not math.isfinite(a.range_m_s2) else f"{a.range_m_s2 / 9.80665:.0f}"
        typer.echo(
            f"{n:<16} {g.noise_density_rad_s_rthz / DEG * 60:>9.3f} {g.bias_instability_rad_s / DEG * 3600:>8.2f} "
            f"{g.rate_random_walk_rad_s2_rthz / DEG * 3600 * 60:>11.3g} "
            f"{a.noise_density_m_s2_rthz / 9.80665e-6:>11.0f} "
            f"{a.bias_instability_m_s2 / 9.80665e-3:>9.3f} {rng_g:>6} {rng_a:>5} {m.nominal_rate_hz:>7.0f}  {m.source}"
        )


@imu_app.command("simulate")
def simulate(
    out: Annotated[Path, typer.Option(help="IMU CSV to write (t_s, gx_rad_s, ..., az_m_s2, temp_c).")],
    preset: Annotated[str, typer.Option(help="IMU preset (see `rig imu presets`).")] = "mpu6050",
    scenario: Annotated[str, typer.Option(help="Truth motion: paper-pitch, rig-3dof, heave, static.")] = "static",
    duration: Annotated[float, typer.Option(help="Simulated time, s.")] = 600.0,
    rate: Annotated[float | None, typer.Option(help="Sample rate, Hz (default: the preset's nominal rate).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed (the same seed gives the same device and noise).")] = 1,
    lever_arm: Annotated[str, typer.Option(help="IMU position from the centre of rotation, body FRD, m: 'x,y,z'.")]
    = "0,0,0",
    fault: Annotated[list[str] | None, typer.Option(
        help="Scripted fault, repeatable: bias-step:t=S,sensor=gyro|accel,axis=0-2,step=V | "
        "saturation:start=S,end=S,sensor=..,axis=.. | stuck:start=S,end=S,sensor=..,axis=.. | dropout:start=S,end=S."
    )] = None,
    constant_temperature: Annotated[bool, typer.Option(
        help="Hold the temperature at 25 °C (an Allan bench run) instead of the preset's warm-up.")] = False,
) -> None:
    """Write a simulated IMU record (no images, no zenoh): for Allan or calibration runs and filter tests."""
    import dataclasses

    from fusion.motion import make_scenario
    from imu.faults import parse_fault
    from imu.model import TemperatureProfile
    from imu.presets import get_preset
    from imu.simulator import simulate_imu

    model = get_preset(preset)
    if constant_temperature:
        model = dataclasses.replace(model, temperature=TemperatureProfile())
    from services.cli.simulate import parse_lever_arm

    arm = parse_lever_arm(lever_arm)
    faults = tuple(parse_fault(f) for f in fault or ())
    r = rate if rate is not None else model.nominal_rate_hz
    table = simulate_imu(make_scenario(scenario), rate_hz=r, duration_s=duration, model=model, lever_arm_b_m=arm,
                         seed=seed, faults=faults)
    header = f"simulated IMU: preset {preset}, scenario {scenario}, rate {r} Hz, seed {seed}"
    write_imu_csv(out, table, comments=(header, *(f"fault: {f}" for f in fault or ())))
    typer.echo(f"{len(table)} samples written to {out}")


def _fmt_opt(x: float | None, scale: float, spec: str) -> str:
    return "—" if x is None else format(x * scale, spec)


@imu_app.command("allan")
def allan(
    file: Annotated[Path, typer.Argument(help="IMU CSV (README: File formats) of a static record, e.g. RUN/imu.csv.")],
    plot: Annotated[Path | None, typer.Option(help="Log-log plot PNG (default: FILE's name + _allan.png).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the fitted figures as JSON.")] = False,
    rate: Annotated[float | None, typer.Option(help="Sample rate, Hz (default: from the median time step).")] = None,
    preset: Annotated[str | None, typer.Option(
        help="Compare with this IMU preset: print its N, B, K and draw the Allan curve its terms imply.")] = None,
) -> None:
    """Overlapping Allan deviation per axis: angle / velocity random walk (slope −½ at τ = 1 s), bias
    instability (minimum / 0.664) and rate / bias random walk (slope +½ at τ = 3 s); writes the plot."""
    from imu.allan import analyse_imu, plot_allan, sensor_terms
    from imu.presets import get_preset

    model = get_preset(preset) if preset is not None else None
    table = read_imu_csv(file)
    report = analyse_imu(table, rate_hz=rate)
    plot_path = plot if plot is not None else file.with_name(file.stem + "_allan.png")
    plot_allan(report, str(plot_path), title=f"{file.name}: {report.duration_s:.0f} s at {report.rate_hz:.4g} Hz"
               + (f" (grey: preset {preset})" if preset else ""), model=model)
    if as_json:
        def fits(fs: Any) -> list[dict[str, Any]]:
            return [{"axis": ax, "white_noise": f.white_noise, "bias_instability": f.bias_instability,
                     "tau_min_s": f.tau_min_s, "random_walk": f.random_walk} for ax, f in zip("xyz", fs, strict=True)]
        typer.echo(json.dumps({"file": str(file), "rate_hz": report.rate_hz, "duration_s": report.duration_s,
                               "gyro_units": {"white_noise": "rad/s/√Hz", "bias_instability": "rad/s",
                                              "random_walk": "rad/s²/√Hz"},
                               "accel_units": {"white_noise": "m/s²/√Hz", "bias_instability": "m/s²",
                                               "random_walk": "m/s³/√Hz"},
                               "gyro": fits(report.gyro), "accel": fits(report.accel), "plot": str(plot_path),
                               "notes": list(report.notes),
                               "preset": None if model is None else {
                                   sensor: {"name": preset, "white_noise": terms[0], "bias_instability": terms[1],
                                            "random_walk": terms[3]}
                                   for sensor in ("gyro", "accel") if (terms := sensor_terms(model, sensor))},
                               }, indent=2))
        return
    typer.echo(f"{file}: {len(table)} samples, {report.duration_s:.1f} s at {report.rate_hz:.4g} Hz")
    for note in report.notes:
        typer.echo(f"note: {note}")
    typer.echo("gyro   ARW rad/s/√Hz (°/√h)        bias instability rad/s (°/h) @τ      RRW rad/s²/√Hz (°/h/√h)")
    for ax, f in zip("xyz", report.gyro, strict=True):
        typer.echo(
            f"  {ax}   {_fmt_opt(f.white_noise, 1, '.3e')} ({_fmt_opt(f.white_noise, 60 / DEG, '.3f')})"
            f"      {f.bias_instability:.3e} ({f.bias_instability * 3600 / DEG:.3f}) @{f.tau_min_s:.3g} s"
            f"    {_fmt_opt(f.random_walk, 1, '.3e')} ({_fmt_opt(f.random_walk, 3600 * 60 / DEG, '.3g')})"
        )
    typer.echo("accel  VRW m/s²/√Hz (µg/√Hz)         bias instability m/s² (mg) @τ        random walk m/s³/√Hz")
    for ax, f in zip("xyz", report.accel, strict=True):
        typer.echo(
            f"  {ax}   {_fmt_opt(f.white_noise, 1, '.3e')} ({_fmt_opt(f.white_noise, 1 / 9.80665e-6, '.0f')})"
            f"      {f.bias_instability:.3e} ({f.bias_instability / 9.80665e-3:.4f}) @{f.tau_min_s:.3g} s"
            f"    {_fmt_opt(f.random_walk, 1, '.3e')}"
        )
    if model is not None:
        for sensor in ("gyro", "accel"):
            n, b, _times, k = sensor_terms(model, sensor)
            typer.echo(f"preset {preset} {sensor}: N {n:.3e}, B {b:.3e}, K {k:.3e} (units as above)")
    typer.echo(f"plot written to {plot_path}")


def _capture(port: str, protocol: str, baud: int, mounting: str | None, duration_s: float,
             show_progress: bool = True) -> tuple[ImuTable, dict[str, Any]]:
    """Read ``duration_s`` of samples from a serial IMU into a table (times relative to the first sample)."""
    from services.io.serial_imu import SerialImuSource

    rows: list[tuple[float, tuple[float, float, float], tuple[float, float, float], float | None]] = []
    with SerialImuSource(port, protocol, baudrate=baud, mounting=mounting) as src:
        t_end = time.monotonic() + duration_s
        from rich.progress import Progress

        with Progress(console=_stderr_console(), transient=True, disable=not show_progress) as progress:
            task = progress.add_task(f"reading {port}", total=duration_s)
            while (now := time.monotonic()) < t_end:
                rows.extend((s.t_s, s.gyro_rad_s, s.accel_m_s2, s.temp_c) for s in src.read(min(0.1, t_end - now)))
                progress.update(task, completed=duration_s - (t_end - time.monotonic()))
        counters = src.counters()
    if len(rows) < 2:
        raise RigInputError(f"{port}: received {len(rows)} IMU samples in {duration_s} s ({protocol}); counters "
                            f"{counters}")
    t = np.array([r[0] for r in rows])
    temps = [r[3] for r in rows]
    table = ImuTable(
        t_s=t - t[0],
        gyro_rad_s=np.array([r[1] for r in rows]),
        accel_m_s2=np.array([r[2] for r in rows]),
        temp_c=None if any(v is None for v in temps) else np.array(temps, dtype=np.float64),
    )
    return table, counters


@imu_app.command("capture")
def capture(
    port: Annotated[str, typer.Option(help="pyserial URL: /dev/ttyUSB0, /dev/pts/N, socket://host:port, loop://.")],
    out: Annotated[Path, typer.Option(help="IMU CSV to write (t_s from the first sample).")],
    protocol: Annotated[str, typer.Option(help="csvline, vectornav or witmotion.")] = "csvline",
    duration: Annotated[float, typer.Option(help="How long to record, s.")] = 10.0,
    baud: Annotated[int, typer.Option(help="Baud rate (ignored by ptys).")] = 115_200,
    mounting: Annotated[str | None, typer.Option(
        help="Sensor axes → body FRD: frd, flu, rfu, 'euler:R,P,Y' (deg) or 'matrix:r11,...,r33' "
        "(default: the protocol's usual axes).")] = None,
) -> None:
    """Record a serial IMU to an IMU CSV and print the decoder counters."""
    table, counters = _capture(port, protocol, baud, mounting, duration)
    write_imu_csv(out, table, comments=(f"captured from {port} ({protocol})",))
    typer.echo(f"{len(table)} samples written to {out}")
    typer.echo(json.dumps(counters))


@imu_app.command("calibrate")
def calibrate(
    files: Annotated[list[Path] | None, typer.Argument(
        help="Still IMU CSV record(s). One file: gyro bias + level. ≥ 4 files in different attitudes "
        "(e.g. 6 faces): also the accelerometer bias vector.")] = None,
    out: Annotated[Path, typer.Option(help="Calibration TOML to write (\\[imu_calibration]).")] = Path("calib.toml"),
    port: Annotated[str | None, typer.Option(help="Calibrate live from this serial URL instead of files.")] = None,
    protocol: Annotated[str, typer.Option(help="Live: csvline, vectornav or witmotion.")] = "csvline",
    duration: Annotated[float, typer.Option(help="Live: how long to record the still IMU, s.")] = 30.0,
    baud: Annotated[int, typer.Option(help="Live: baud rate.")] = 115_200,
    mounting: Annotated[str | None, typer.Option(help="Live: sensor mounting (see `rig imu capture --help`).")]
    = None,
    min_still: Annotated[float, typer.Option(help="Shortest acceptable still period, s.")] = 5.0,
    gyro_std_max: Annotated[float, typer.Option(help="Stillness: max gyro std per axis in 1 s, rad/s.")] = 0.02,
    accel_std_max: Annotated[float, typer.Option(help="Stillness: max accel std per axis in 1 s, m/s².")] = 0.2,
) -> None:
    """Static calibration from a still period: gyro bias (rad/s), level (roll/pitch, deg) and, with ≥ 4
    positions, accelerometer bias (m/s²). Refuses (exit 2) if the IMU was not still."""
    from imu.calibration import CalibrationSettings, calibrate_multi_position, calibrate_static, save_calibration

    settings = CalibrationSettings(min_still_s=min_still, gyro_std_max_rad_s=gyro_std_max,
                                   accel_std_max_m_s2=accel_std_max)
    if port is not None:
        if files:
            raise RigInputError("give either FILES or --port, not both")
        table, _ = _capture(port, protocol, baud, mounting, duration)
        cal = calibrate_static(table, settings, source=f"{port} ({protocol})")
    elif not files:
        raise RigInputError("rig imu calibrate needs FILE(s) or --port URL")
    elif len(files) == 1:
        cal = calibrate_static(read_imu_csv(files[0]), settings, source=str(files[0]))
    else:
        tables = [read_imu_csv(f) for f in files]
        cal = calibrate_multi_position(tables, settings, source=", ".join(str(f) for f in files))
    save_calibration(out, cal)
    g = cal.gyro_bias_rad_s
    typer.echo(f"still period {cal.still_duration_s:.1f} s, {cal.n_samples} samples, {cal.n_positions} position(s)")
    typer.echo(f"gyro bias rad/s: [{g[0]:+.6f}, {g[1]:+.6f}, {g[2]:+.6f}]")
    typer.echo(f"level: roll {cal.level_roll_deg:+.3f} deg, pitch {cal.level_pitch_deg:+.3f} deg; "
               f"| |f| − g | = {cal.accel_norm_error_m_s2:+.4f} m/s²")
    if cal.accel_bias_estimated:
        a = cal.accel_bias_m_s2
        typer.echo(f"accel bias m/s²: [{a[0]:+.5f}, {a[1]:+.5f}, {a[2]:+.5f}]")
    typer.echo(f"calibration written to {out}")


@imu_app.command("emulate")
def emulate(
    protocol: Annotated[str, typer.Option(help="csvline, vectornav or witmotion.")],
    port: Annotated[str | None, typer.Option(
        help="Write to this pyserial URL (e.g. /dev/ttyUSB1 of a null-modem pair); default: a new pty whose "
        "path is printed on stdout.")] = None,
    preset: Annotated[str, typer.Option(help="Simulated IMU preset.")] = "mpu6050",
    rate: Annotated[float, typer.Option(help="Sample rate, Hz.")] = 100.0,
    scenario: Annotated[str, typer.Option(help="Truth motion: paper-pitch, rig-3dof, heave, static.")] = "static",
    seed: Annotated[int, typer.Option(help="Random seed.")] = 1,
    duration: Annotated[float | None, typer.Option(help="Stop after this much time, s (default: until Ctrl-C).")]
    = None,
    mounting: Annotated[str | None, typer.Option(
        help="Sensor axes the emulated device uses (default: the protocol's usual: csvline/vectornav frd, "
        "witmotion flu).")] = None,
    message: Annotated[str, typer.Option(help="VectorNav message: VNIMU or VNYMR.")] = "VNIMU",
    checksum: Annotated[str, typer.Option(help="VectorNav: xor, crc16, none; csvline: none = no *XX.")] = "xor",
    fast: Annotated[bool, typer.Option(help="Do not pace on the wall clock (write as fast as accepted).")] = False,
    corrupt: Annotated[float, typer.Option(help="Fraction of messages to corrupt (bit flip + garbage), 0..1.")]
    = 0.0,
    baud: Annotated[int, typer.Option(help="Baud rate for --port.")] = 115_200,
) -> None:
    """Stream a simulated IMU in a protocol's real framing into a pty (path printed) or a serial URL."""
    from imu.mounting import mounting_matrix
    from services.io.imu_emulator import EmulatorSettings, open_target, run_emulator
    from services.runtime.stopflag import StopFlag

    settings = EmulatorSettings(protocol=protocol, preset=preset, rate_hz=rate, scenario=scenario, seed=seed,
                                duration_s=duration, mounting=mounting, vn_message=message, checksum=checksum,
                                realtime=not fast, corrupt_fraction=corrupt)
    if mounting is not None:
        mounting_matrix(mounting)
    from fusion.motion import make_scenario
    from imu.presets import get_preset

    get_preset(preset)
    make_scenario(scenario)
    target = open_target(port, baud)
    stop = StopFlag()  # not threading.Event: set() from a signal handler could deadlock

    def _on_signal(signum: int, frame: object) -> None:
        del signum, frame
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    print(target.path, flush=True)
    print(f"emulating {protocol} ({preset}, {rate:g} Hz, {scenario}) on {target.path}; Ctrl-C to stop",
          file=sys.stderr, flush=True)
    try:
        result = run_emulator(settings, target, stop)
    finally:
        target.close()
    print(f"sent {result['samples']} samples, {result['bytes']} bytes ({result['bytes_dropped']} dropped)",
          file=sys.stderr)


def register(app: typer.Typer) -> None:
    """Add the `rig imu` command group."""
    app.add_typer(imu_app, name="imu")
