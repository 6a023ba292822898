"""`rig simulate`: write a simulated run directory (docs/simulator.md) — rig.toml, truth.csv, imu.csv, frames.csv,
top/, side/."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from fusion.errors import RigInputError

__all__ = ["register", "run_simulate"]


_FLAGS = {
    "run.camera_rate_hz": "--camera-rate", "run.duration_s": "--duration", "run.seed": "--seed",
    "run.width": "--width", "run.height": "--height", "imu.rate_hz": "--imu-rate", "imu.seed": "--seed",
    "render.exposure_s": "--exposure", "render.background": "--background",
}
"""Rig-file keys → the option that set them, for error messages."""


def parse_lever_arm(text: str) -> tuple[float, float, float]:
    """``--lever-arm 'x,y,z'`` (body FRD, m) → a 3-tuple; one clear error otherwise."""
    try:
        arm = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise RigInputError(f"--lever-arm {text!r}: expected 'x,y,z' in metres") from None
    if len(arm) != 3:
        raise RigInputError(f"--lever-arm {text!r}: expected 3 numbers 'x,y,z' in metres")
    return arm[0], arm[1], arm[2]


def run_simulate(
    *,
    scenario: str | None,
    profile: Path | None,
    duration: float,
    out: Path,
    seed: int = 1,
    imu: str = "mpu6050",
    camera_rate: float = 100.0,
    imu_rate: float | None = None,
    lever_arm: str = "0,0,0",
    fault: list[str] | None = None,
    mesh: Path | None = None,
    skeleton: Path | None = None,
    width: int = 1280,
    height: int = 1024,
    no_images: bool = False,
    exposure: float = 0.0,
    background: str = "tunnel",
    force: bool = False,
    quiet: bool = False,
    calibration: str | None = None,
) -> Any:
    """Implementation of `rig simulate` (also usable from scripts); returns the SimulateResult."""
    from dataclasses import replace

    from fusion.motion import Scenario, make_scenario, scenario_from_csv
    from imu.faults import fault_to_dict, parse_fault
    from services.io.run_dir import build_rig, simulate_run
    from vision.sim.render import RenderSettings

    if profile is not None and scenario is not None:
        raise RigInputError("give --scenario NAME or --profile CSV, not both")
    scen: Scenario
    if profile is not None:
        if not profile.is_file():
            raise RigInputError(f"--profile {profile}: file not found")
        scen = scenario_from_csv(profile)
    else:
        scen = make_scenario(scenario or "paper-pitch")
    if not duration > 0:
        raise RigInputError(f"--duration {duration!r}: expected > 0 s")
    render = replace(RenderSettings(), exposure_s=exposure, background=background) if (
        exposure or background != "tunnel") else RenderSettings()
    faults = [fault_to_dict(parse_fault(f)) for f in fault or ()]
    if calibration is not None:
        from vision.calibration.boards import load_board

        load_board(calibration)  # a bad board spec fails before the run is rendered
    try:
        cfg = build_rig(
            scenario=scen, duration_s=duration, seed=seed, imu_preset=imu, imu_rate_hz=imu_rate,
            lever_arm_b_m=parse_lever_arm(lever_arm), imu_faults=faults, camera_rate_hz=camera_rate, width=width,
            height=height, mesh=mesh, skeleton=skeleton, images=not no_images, render=render,
        )
    except RigInputError as exc:
        msg = str(exc)
        for key, flag in _FLAGS.items():
            msg = msg.replace(key, flag)
        raise RigInputError(msg) from None
    if quiet:
        result = simulate_run(cfg, out, force=force)
        if calibration is not None:
            _simulate_calibration(cfg, calibration, out, seed, quiet)
        return result

    from rich.console import Console

    typer.echo(f"rig simulate: writing {_expected_size(cfg)} to {out}", err=True)
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = Console(stderr=True)
    with Progress(TextColumn("simulate [bold]{task.description}[/]"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False) as bar:
        tasks: dict[str, Any] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                label = "IMU" if stage == "imu" else f"frames ({len(cfg.cameras)} views)"
                tasks[stage] = bar.add_task(label, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        result = simulate_run(cfg, out, force=force, progress=progress)
    what = (f"{result.n_frames} frames × {len(cfg.cameras)} views at {cfg.run.width}×{cfg.run.height} "
            f"({result.frames_per_s * len(cfg.cameras):.1f} images/s), " if result.images else "no images, ")
    console.print(f"rig simulate: {cfg.scenario.name if cfg.scenario else '?'} {duration:g} s: {what}"
                  f"{result.n_imu} IMU samples ({cfg.imu.preset}, {cfg.imu.rate_hz:g} Hz) → {out} "
                  f"in {result.wall_s:.1f} s")
    if calibration is not None:
        _simulate_calibration(cfg, calibration, out, seed, quiet)
    return result


def _simulate_calibration(cfg: Any, board: str, out: Path, seed: int, quiet: bool) -> None:
    """``--calibration B``: board photos of the run's cameras into OUT/calibration (services.io.calibration)."""
    from services.io.calibration import write_calibration_set

    truth = write_calibration_set(cfg.cameras, board, out / "calibration", seed=seed, render=cfg.render)
    if not quiet:
        place = [v["board_pose"] for v in truth["views"] if v["kind"] == "place"]
        print(f"rig simulate: calibration photos of {board} → {out / 'calibration'} ({len(truth['views'])} views; "
              f"truth.toml holds the true cameras)" + (f"; place/top.png board pose {place[0]}" if place else ""))
PNG_BYTES_PER_PIXEL = {"tunnel": 0.55, "none": 0.42}
"""Bytes per pixel of the run's 8-bit grayscale PNGs (services.io.png) by ``--background``: the sensor noise does
not compress (tunnel measured at 640×512 and 1280×1024: 0.55; 1280×1024 rig-3dof frames 0.548 tunnel, 0.424 none,
where the noise is clipped at black around the model)."""
IMU_CSV_BYTES_PER_ROW = 90
TRUTH_CSV_BYTES_PER_ROW = 150


def _expected_size(cfg: Any) -> str:
    """What a run directory of ``cfg`` will hold and about how large it will be (said before writing)."""
    n_frames = int(cfg.run.n_frames)
    n_imu = int(cfg.run.duration_s * cfg.imu.rate_hz)
    total = n_imu * IMU_CSV_BYTES_PER_ROW + n_frames * TRUTH_CSV_BYTES_PER_ROW
    what = f"{n_imu} IMU samples, "
    if cfg.run.images:
        n_images = n_frames * len(cfg.cameras)
        total += round(n_images * cfg.run.width * cfg.run.height * PNG_BYTES_PER_PIXEL[cfg.render.background])
        what += f"{n_images} images ({n_frames} frames × {len(cfg.cameras)} views at {cfg.run.width}×{cfg.run.height})"
    else:
        what += f"truth at {n_frames} frame times, no images"
    size = f"{total / 1e9:.2f} GB" if total >= 1e9 else f"{total / 1e6:.1f} MB"
    return f"{what}, about {size}"


def register(app: typer.Typer) -> None:
    """Add `rig simulate`."""

    @app.command("simulate")
    def simulate(
        out: Annotated[Path, typer.Option(help="Run directory to write (rig.toml, truth.csv, imu.csv, frames.csv, "
                                          "top/, side/).")],
        duration: Annotated[float, typer.Option(help="Simulated time, s.")],
        scenario: Annotated[str | None, typer.Option(
            help="Truth motion: paper-pitch, rig-3dof, heave, static (default paper-pitch).")] = None,
        profile: Annotated[Path | None, typer.Option(
            help="User motion profile: attitude CSV (t_s, roll_deg, pitch_deg, yaw_deg[, z_m]) instead of "
                 "--scenario.")] = None,
        seed: Annotated[int, typer.Option(help="Run seed (camera noise and IMU); same seed → identical files.")]
        = 1,
        imu: Annotated[str, typer.Option(help="IMU preset (see `rig imu presets`).")] = "mpu6050",
        camera_rate: Annotated[float, typer.Option(help="Camera frame rate, Hz (both views).")] = 100.0,
        imu_rate: Annotated[float | None, typer.Option(help="IMU sample rate, Hz (default 400).")] = None,
        lever_arm: Annotated[str, typer.Option(
            help="IMU position from the centre of rotation, body FRD, m: 'x,y,z'.")] = "0,0,0",
        fault: Annotated[list[str] | None, typer.Option(
            help="Scripted IMU fault, repeatable (see `rig imu simulate --help`).")] = None,
        mesh: Annotated[Path | None, typer.Option(
            help="User aircraft mesh (STL/OBJ/PLY/GLB; units and axes per the --skeleton file).")] = None,
        skeleton: Annotated[Path | None, typer.Option(help="Skeleton TOML of the --mesh.")] = None,
        width: Annotated[int, typer.Option(help="Image width, px.")] = 1280,
        height: Annotated[int, typer.Option(help="Image height, px.")] = 1024,
        no_images: Annotated[bool, typer.Option(
            "--no-images", help="Truth and IMU only (no rendering), e.g. for long IMU runs.")] = False,
        exposure: Annotated[float, typer.Option(help="Exposure time for motion blur, s (0 = sharp).")] = 0.0,
        background: Annotated[str, typer.Option(help="Background: tunnel or none.")] = "tunnel",
        force: Annotated[bool, typer.Option(
            help="Write into a non-empty directory that is not a previous run.")] = False,
        quiet: Annotated[bool, typer.Option(help="No progress bar or summary.")] = False,
        calibration: Annotated[str | None, typer.Option(
            help="Also render board photos for `rig calibrate` into OUT/calibration (board spec, e.g. "
                 "charuco:12x9:0.05:0.037:DICT_5X5_250), with the true cameras in truth.toml.")] = None,
    ) -> None:
        """Simulate a rig run: truth motion, IMU record and rendered top/side camera frames (a run
        directory, docs/simulator.md). A previous run in --out is overwritten."""
        run_simulate(
            scenario=scenario, profile=profile, duration=duration, out=out, seed=seed, imu=imu,
            camera_rate=camera_rate, imu_rate=imu_rate, lever_arm=lever_arm, fault=fault, mesh=mesh,
            skeleton=skeleton, width=width, height=height, no_images=no_images, exposure=exposure,
            background=background, force=force, quiet=quiet, calibration=calibration,
        )
