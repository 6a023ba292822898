"""`rig fuse`: offline fusion of an IMU CSV and a vision attitude CSV into a fused attitude CSV (docs/fusion.md).

The filter's noise settings for an :mod:`imu` preset come from :func:`imu.filter_presets.settings_for_imu_model`.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np

from fusion.ekf import FLAG_BITS, FilterSettings
from fusion.errors import RigInputError
from fusion.formats import AttitudeTable, ImuTable, read_attitude_csv, read_imu_csv, write_attitude_csv
from fusion.offline import fuse_offline, still_segment
from imu.filter_presets import settings_for_imu_model

if TYPE_CHECKING:
    import typer

__all__ = ["fast_args", "load_filter_config", "register", "run"]

def load_filter_config(path: Path, base: FilterSettings | None = None) -> FilterSettings:
    """FilterSettings from a TOML file: fields at top level or in a ``[fusion]`` table, over ``base``."""
    try:
        data: dict[str, Any] = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise RigInputError(f"{path}: not valid TOML: {exc}") from None
    table = data.get("fusion", data)
    if not isinstance(table, dict):
        raise RigInputError(f"{path}: [fusion] must be a table")
    merged = (base or FilterSettings()).to_dict()
    merged.update(table)
    return FilterSettings.from_mapping(merged, source=str(path))


def register(app: typer.Typer) -> None:
    """Add `rig fuse`. (typer is imported here, not by :func:`run`: `rig fuse` with plain options runs without it;
    the command's annotations name it, so typer resolves them in this module's namespace.)"""
    global typer  # noqa: PLW0603
    import typer

    @app.command("fuse")
    def fuse(
        imu: Annotated[Path, typer.Option(help="IMU CSV (t_s, gx_rad_s.. rad/s, ax_m_s2.. m/s², body FRD).")],
        out: Annotated[Path, typer.Option(help="Fused attitude CSV to write (degrees, deg/s, with extra columns).")],
        vision: Annotated[
            Path | None, typer.Option(help="Vision attitude CSV (capture-time t_s, degrees; sigma columns used).")
        ] = None,
        smooth: Annotated[
            bool, typer.Option("--smooth", help="Fixed-interval RTS smoother over the whole run (post-test).")
        ] = False,
        config: Annotated[
            Path | None,
            typer.Option(help="TOML of filter settings (FilterSettings fields, top level or in a \\[fusion] table)."),
        ] = None,
        imu_preset: Annotated[
            str | None,
            typer.Option(
                help="Tie the noise settings to an IMU preset (mpu6050, icm20948, bmi088, ...). Default: the"
                " \\[imu] preset and lever arm of a rig.toml beside the IMU file (a `rig simulate` run), else"
                " the FilterSettings defaults."
            ),
        ] = None,
    ) -> None:
        """Offline fusion: gyro-propagated multiplicative EKF with vision and gravity updates.

        Output rows at every IMU sample from initialisation on: roll/pitch/yaw (deg), Euler rates (deg/s), 1σ
        (deg), quaternion, body rates p/q/r (rad/s, bias/scale corrected), plus gyro_bias_x/y/z_rad_s, nis
        (latest vision NIS) and flags (bit mask: initialised=1, vision_ok=2, coasting=4, gravity_used=8,
        vision_rejected=16, reinitialised=32, imu_gap=64, yaw_unobserved=128).
        """
        run(imu, out, vision, smooth, config, imu_preset)


def run(
    imu: Path,
    out: Path,
    vision: Path | None = None,
    smooth: bool = False,
    config: Path | None = None,
    imu_preset: str | None = None,
) -> None:
    """The `rig fuse` command's work (its options, parsed by typer or by :func:`fast_args`)."""
    imu_table, vision_table = _read_inputs(imu, vision)
    rate_hz = 1.0 / float(np.median(np.diff(imu_table.t_s))) if len(imu_table) > 1 else 200.0
    settings, source, preset = _base_settings(imu, imu_preset, rate_hz)
    for warning in _check_inputs(imu, imu_table, vision, vision_table, preset):
        _say(f"rig fuse: warning: {warning}")
    learned: list[str] = []
    if source == _DEFAULTS_NOTE:
        # No preset: learn what the data can tell. The time offset (sample-time convention, filter and
        # transport delays) is estimated by the filter itself; the gyro white noise from a still stretch.
        seg = still_segment(imu_table)
        if seg is not None:
            settings = settings.replace(gyro_noise_density_rad_s_rthz=seg.gyro_noise_density_rad_s_rthz)
            learned.append(
                f"gyro white noise {np.degrees(seg.gyro_noise_density_rad_s_rthz):.5f} deg/s/rtHz from the still"
                f" stretch {seg.t0_s:.2f}-{seg.t1_s:.2f} s"
            )
        else:
            learned.append("no still stretch (>= 2 s): gyro white noise left at the default")
    if config is not None:
        settings = load_filter_config(config, settings)
    counters: dict[str, int] = {}
    if not sys.stderr.isatty():  # no terminal, no bar (and no rich.progress import: ~0.1 s of start-up)
        table = fuse_offline(imu_table, vision_table, settings, smooth=smooth, counters_out=counters)
    else:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(
            TextColumn("fuse"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} IMU samples"),
            TimeRemainingColumn(),
            transient=True,
            console=_stderr_console(),
        ) as bar:
            task = bar.add_task("fuse", total=len(imu_table))

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            table = fuse_offline(
                imu_table, vision_table, settings, smooth=smooth, progress=progress, counters_out=counters
            )
    comments = [
        f"rig fuse --imu {imu}"
        + (f" --vision {vision}" if vision else "")
        + (" --smooth" if smooth else "")
        + (f" --config {config}" if config else "")
        + (f" --imu-preset {imu_preset}" if imu_preset else ""),
        "flags bits: " + ", ".join(f"{k}={v}" for k, v in FLAG_BITS.items()),
        f"filter settings: {settings.to_dict()}",
    ]
    write_attitude_csv(out, table, comments=comments)
    flags = table.extra["flags"].astype(np.int64)
    coasting = int(np.count_nonzero(flags & FLAG_BITS["coasting"]))
    if source:
        _say(f"filter noise model: {source}")
    if source == _DEFAULTS_NOTE:
        d = FilterSettings()
        _say(
            "defaults used: gyro white noise"
            f" {np.degrees(d.gyro_noise_density_rad_s_rthz):.4f} deg/s/rtHz, turn-on bias prior"
            f" {np.degrees(d.gyro_bias_sigma_rad_s):.1f} deg/s, scale/misalignment priors"
            f" {d.scale_sigma * 100:.1f} %,"
            f" vision {np.degrees(d.vision_sigma_rad):.2f} deg where a row has no sigma, IMU samples taken as"
            f" instants with no delay, camera-to-IMU time offset prior {d.time_offset_sigma_s * 1e3:.0f} ms (1σ)"
            " estimated; learned from the data: " + "; ".join(learned)
        )
    _say(
        f"fused {len(table)} of {len(imu_table)} IMU samples -> {out}"
        f" ({'smoothed' if smooth else 'forward filter'}; {coasting} samples coasting on IMU only)"
    )
    _say(
        "vision: {vision_accepted} accepted, {vision_rejected} rejected by the NIS gate, {vision_too_old} too old,"
        " {vision_duplicate} duplicates; {reinitialisations} re-initialisations; gravity: {gravity_accepted}"
        " accepted, {gravity_rejected} rejected".format(**counters)
    )
    if "time_offset_s" in table.extra and len(table):
        td_ms, sd_ms = table.extra["time_offset_s"][-1] * 1e3, table.extra["time_offset_sigma_s"][-1] * 1e3
        _say(
            f"camera-to-IMU time offset t_d (t_imu = t_cam + t_d): {td_ms:+.3f} ms ± {sd_ms:.3f} ms (1σ) at the"
            f" end; outputs stamped in the {settings.time_offset_output_clock} clock"
        )
    if source == _DEFAULTS_NOTE and counters["vision_rejected"] > counters["vision_accepted"]:
        # the defaults' gyro priors (turn-on bias 1σ 0.6 °/s, no low-pass delay) do not fit a MEMS part
        # such as the MPU-6050 (several °/s of turn-on bias): the filter then rejects correct vision
        _say(
            "rig fuse: most vision was rejected with the FilterSettings defaults: give the IMU's --imu-preset"
            " (rig imu presets) or its noise, bias and delay in --config"
        )


_VALUE_OPTIONS = {
    "--imu": "imu", "--out": "out", "--vision": "vision", "--config": "config", "--imu-preset": "imu_preset"
}
_PATH_OPTIONS = frozenset({"imu", "out", "vision", "config"})


def fast_args(argv: list[str]) -> dict[str, Any] | None:
    """`rig fuse`'s options (the arguments after ``fuse``) as :func:`run`'s keywords, the values typer gives, for
    the plain forms only: ``--name value`` or ``--name=value`` of each option at most once, a value neither empty
    nor starting with ``-``, ``--smooth``, ``--imu`` and ``--out`` given. None for anything else (``--help``, an
    unknown or repeated option, a missing value...): typer then parses, with its help and its messages. (typer
    builds a pydantic validator per option: ~0.1 s of start-up in a batch tool timed start-up included.)"""
    kw: dict[str, Any] = {}
    i = 0
    while i < len(argv):
        arg = argv[i]
        i += 1
        if arg == "--smooth":
            if "smooth" in kw:
                return None
            kw["smooth"] = True
            continue
        name, eq, value = arg.partition("=")
        key = _VALUE_OPTIONS.get(name)
        if key is None or key in kw:
            return None
        if not eq:
            if i >= len(argv):
                return None
            value = argv[i]
            i += 1
        if not value or value.startswith("-"):
            return None
        kw[key] = Path(value) if key in _PATH_OPTIONS else value
    if "imu" not in kw or "out" not in kw:
        return None
    return kw


def _read_inputs(imu: Path, vision: Path | None) -> tuple[ImuTable, AttitudeTable | None]:
    """The IMU table and the vision table; with a second CPU the vision file is read on a helper thread meanwhile
    (the compiled parse releases the GIL). An unreadable IMU file is reported first, as when read in turn."""
    from fusion.overlap import second_cpu

    if vision is None:
        return read_imu_csv(imu), None
    if not second_cpu():
        imu_table = read_imu_csv(imu)
        return imu_table, read_attitude_csv(vision)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="rig-fuse-vision") as pool:
        vision_read = pool.submit(read_attitude_csv, vision)
        try:
            imu_table = read_imu_csv(imu)
        except BaseException:
            vision_read.cancel()
            raise
        return imu_table, vision_read.result()


def _base_settings(
    imu: Path, imu_preset: str | None, rate_hz: float
) -> tuple[FilterSettings, str, str | None]:
    """Settings before ``--config``: from ``--imu-preset``, else from the ``rig.toml`` of a run directory
    holding the IMU file (its ``[imu]`` preset and lever arm), else the defaults. Also says which, and the
    IMU preset used (None: the defaults)."""
    from imu.presets import get_preset

    if imu_preset is not None:
        return settings_for_imu_model(get_preset(imu_preset), rate_hz), f"--imu-preset {imu_preset}", imu_preset
    rig_toml = imu.parent / "rig.toml"
    if rig_toml.is_file():
        from services.rigfile import load_rig

        cfg = load_rig(rig_toml).imu
        arm = cfg.lever_arm_b_m
        base = FilterSettings(lever_arm_b_m=(float(arm[0]), float(arm[1]), float(arm[2])))
        note = f"{rig_toml} ([imu] preset {cfg.preset}, lever arm {list(cfg.lever_arm_b_m)} m)"
        return settings_for_imu_model(get_preset(cfg.preset), rate_hz, base=base), note, cfg.preset
    return FilterSettings(), _DEFAULTS_NOTE, None


def _check_inputs(
    imu: Path, imu_table: Any, vision: Path | None, vision_table: Any, preset: str | None
) -> list[str]:
    """Implausible values (beyond the IMU's range: ``preset``'s, else generic; |f| far from g at rest; angles
    out of range) → RigInputError naming file, line and column; returns warnings."""
    from fusion.plausibility import check_attitude_file, check_imu_file
    from imu.limits import sensor_limits_for_preset

    warnings = check_imu_file(imu, imu_table, sensor_limits_for_preset(preset))
    if vision is not None and vision_table is not None:
        check_attitude_file(vision, vision_table)
    return warnings


_DEFAULTS_NOTE = "FilterSettings defaults (no --imu-preset, no rig.toml beside the IMU file)"


def _say(message: str) -> None:
    """One line to stderr (what ``typer.echo(message, err=True)`` writes)."""
    print(message, file=sys.stderr, flush=True)


def _stderr_console() -> Any:
    from rich.console import Console

    return Console(stderr=True)
