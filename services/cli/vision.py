"""`rig vision`: vision attitude (the attitude CSV with sigma columns, docs/vision.md) from a run directory or
from two video files plus a rig file."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from numpy.typing import NDArray

from fusion.errors import RigInputError
from services.io.frames import FrameSource, iter_run_frames, iter_video_frames, read_frames_csv

__all__ = ["register", "run_vision"]

def _parse_triplet(text: str | None, what: str) -> tuple[float, float, float] | None:
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError as exc:
        raise RigInputError(f"{what}: expected three comma-separated numbers, got {text!r}") from exc
    if len(vals) != 3 or not all(np.isfinite(vals)):
        raise RigInputError(f"{what}: expected three finite comma-separated numbers, got {text!r}")
    return (vals[0], vals[1], vals[2])


def run_vision(
    *,
    run_dir: Path | None,
    out: Path | None,
    method: str,
    reference_euler_deg: tuple[float, float, float] | None,
    reference_position_m: tuple[float, float, float] | None,
    use_reference: bool | None,
    rig: Path | None,
    top_video: Path | None,
    side_video: Path | None,
    fps: float | None,
    limit: int | None,
    quiet: bool,
    strict: bool = False,
) -> tuple[Path, FrameSource, int]:
    """Implementation of `rig vision` (also usable from scripts). Returns (out path, counters, rows written)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from fusion.formats import write_attitude_csv
    from vision.pipeline import METHODS, VisionMeasurement, VisionSettings, estimate_run

    if method not in METHODS:
        raise RigInputError(f"--method: unknown method {method!r}; choose one of {', '.join(METHODS)}")
    videos: list[Path] | None = None
    if top_video is not None or side_video is not None:
        if top_video is None or side_video is None:
            raise RigInputError("--top-video and --side-video must be given together")
        videos = [top_video, side_video]
    if run_dir is None and videos is None:
        raise RigInputError("give a run directory, or --top-video/--side-video with --rig")
    if run_dir is not None and not run_dir.is_dir():
        raise RigInputError(f"{run_dir}: not a directory")
    rig_path = rig if rig is not None else (run_dir / "rig.toml" if run_dir is not None else None)
    if rig_path is None:
        raise RigInputError("--rig: a rig file is needed with video files")
    if not rig_path.is_file():
        raise RigInputError(f"{rig_path}: rig file not found")
    from services.rigfile import load_rig

    rigfile = load_rig(rig_path)
    cameras, model = rigfile.cameras, rigfile.model
    if len(cameras) != 2:
        raise RigInputError(f"{rig_path}: expected two cameras (top, side), got {len(cameras)}")
    source = FrameSource()
    rows: list[tuple[int, float, tuple[Path, ...]]] = []  # frames.csv of a run directory (none for videos)
    if videos is not None:
        frames = iter_video_frames(videos, fps, source, limit)
        total = None
    else:
        assert run_dir is not None
        names = [c.name for c in cameras]
        rows = read_frames_csv(run_dir, names)
        frames = iter_run_frames(rows, names, source, limit)
        total = len(rows)
        if limit is not None:
            total = min(total, limit)
    if strict:
        frames = _strict(frames, source)
    settings = VisionSettings(
        reference_euler_deg=reference_euler_deg if reference_euler_deg is not None else (0.0, 0.0, 0.0),
        reference_position_m=reference_position_m if reference_position_m is not None else (0.0, 0.0, 0.0),
    )
    # The rig's stored reference (never the [scenario]): absolute attitude by re-acquisition against it.
    estimator = None
    ref_dir = rigfile.reference_dir
    explicit = reference_euler_deg is not None or reference_position_m is not None
    if use_reference and explicit:
        raise RigInputError("--reference and --reference-euler-deg/--reference-position-m exclude each other")
    if use_reference is None:
        use_reference = ref_dir is not None and not explicit
    if use_reference:
        from vision.reference import load_reference, referenced_estimator

        if ref_dir is None:
            raise RigInputError(f"{rig_path}: --reference needs a [reference] table (`rig reference capture`)")
        if method != "surface":
            raise RigInputError(f"--method {method}: the stored reference needs method 'surface' (give "
                                f"--reference-euler-deg for the other methods, or --no-reference)")
        reference = load_reference(ref_dir)
        reference.check_against(cameras, model, str(ref_dir))
        estimator = referenced_estimator(cameras, model, reference)
        e_ref = reference.euler_deg
        settings = VisionSettings(reference_euler_deg=(float(e_ref[0]), float(e_ref[1]), float(e_ref[2])),
                                  reference_position_m=(float(reference.p_e_m[0]), float(reference.p_e_m[1]),
                                                        float(reference.p_e_m[2])))
    out_path = out if out is not None else ((run_dir or Path(".")) / "vision.csv")
    console = Console(stderr=True)
    counts = {"ok": 0, "withheld": 0}

    with Progress(TextColumn("vision [bold]{task.fields[method]}[/]"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("withheld {task.fields[withheld]}"), TimeRemainingColumn(), console=console,
                  disable=quiet, transient=False) as bar:
        task = bar.add_task("vision", total=total, method=method, withheld=0)

        def progress(m: VisionMeasurement) -> None:
            counts["ok" if m.ok else "withheld"] += 1
            bar.update(task, advance=1, withheld=counts["withheld"])

        try:
            table = estimate_run(cameras, model, frames, method, settings, progress, estimator=estimator)
        except RigInputError as exc:
            bad = [f"{len(items)} {label} (first: {items[0]})"
                   for label, items in (("missing", source.missing), ("unreadable", source.unreadable)) if items]
            if not bad:
                raise
            raise RigInputError(f"{exc}; frame files {', '.join(bad)}") from None
    if source.total == 0:
        raise RigInputError("no frames to process")
    comments = [
        f"rig vision --method {method}",
        (f"stored rig reference {ref_dir} at (roll, pitch, yaw) deg: " if estimator is not None else
         "first frame assumed at (roll, pitch, yaw) deg: ")
        + ', '.join(f'{v:g}' for v in settings.reference_euler_deg),
        f"frames {source.total}, missing {len(source.missing)}, unreadable {len(source.unreadable)}, "
        f"withheld {counts['withheld']}",
    ]
    out_path.parent.mkdir(parents=True, exist_ok=True)
    write_attitude_csv(out_path, table, comments)
    if not quiet:
        # Plain lines (not the rich console): one message per line, never wrapped or cropped.
        for label, items in (("missing", source.missing), ("unreadable", source.unreadable)):
            for item in items[:5]:
                print(f"rig vision: {label} frame skipped: {item}", file=sys.stderr)
            if len(items) > 5:
                print(f"rig vision: ... and {len(items) - 5} more {label} frame(s)", file=sys.stderr)
        print(f"rig vision: {len(table.t_s)} attitude rows → {out_path} ({counts['withheld']} withheld, "
              f"{len(source.missing)} missing, {len(source.unreadable)} unreadable)", file=sys.stderr)
    return out_path, source, len(table.t_s)


def _strict(frames: Iterator[tuple[float, list[NDArray[np.uint8] | None]]],
            source: FrameSource) -> Iterator[tuple[float, list[NDArray[np.uint8] | None]]]:
    """Pass frames through; the first missing or unreadable one is an error (``--strict``)."""
    for t, imgs in frames:
        if source.missing:
            raise RigInputError(f"missing frame file {source.missing[0]}")
        if source.unreadable:
            raise RigInputError(f"unreadable frame {source.unreadable[0]} (not a PNG/image cv2 can decode)")
        yield t, imgs


def register(app: typer.Typer) -> None:
    """Add `rig vision`."""

    @app.command("vision")
    def vision(
        run_dir: Annotated[
            Path | None, typer.Argument(help="Run directory (rig.toml, frames.csv, top/, side/).")
        ] = None,
        method: Annotated[str, typer.Option(help="Estimator: paper, dlt, kabsch, reprojection, surface (default: "
                                                 "the most accurate).")] = "surface",
        out: Annotated[Path | None, typer.Option(help="Output attitude CSV (default DIR/vision.csv).")] = None,
        reference_euler_deg: Annotated[str | None, typer.Option(
            help="Without a stored reference: attitude of the model in the first frame, 'roll,pitch,yaw' in "
                 "degrees (default 0,0,0).")] = None,
        reference_position_m: Annotated[str | None, typer.Option(
            help="Centre of rotation in the first frame: 'x,y,z' earth NED metres (default: as the attitude).")]
            = None,
        use_reference: Annotated[bool | None, typer.Option(
            "--reference/--no-reference",
            help="Measure against the rig's stored reference (rig.toml \\[reference]; absolute attitude by "
                 "re-acquisition, whatever the first frame's pose). Default: when the rig file has one and no "
                 "--reference-euler-deg/--reference-position-m is given.")] = None,
        rig: Annotated[Path | None, typer.Option(help="Rig file (default DIR/rig.toml); required with videos.")] = None,
        top_video: Annotated[Path | None, typer.Option(help="Top-camera video file (instead of a run dir).")] = None,
        side_video: Annotated[Path | None, typer.Option(help="Side-camera video file (with --top-video).")] = None,
        fps: Annotated[float | None, typer.Option(help="Video frame rate (Hz) if the files do not say.")] = None,
        limit: Annotated[int | None, typer.Option(help="Process at most this many frame pairs.")] = None,
        quiet: Annotated[bool, typer.Option(help="No progress bar or summary.")] = False,
        strict: Annotated[bool, typer.Option(
            help="A missing or unreadable frame file is an error (exit 2) instead of a skipped, reported frame.")]
            = False,
    ) -> None:
        """Vision attitude (Euler angles in degrees, Euler rates in deg/s, 1σ in degrees, quaternion) of a
        simulated or recorded run: writes an attitude CSV with sigma columns. Missing or unreadable
        frames are reported (file named), counted and skipped (--strict: exit 2); withheld (poor) fits are
        left out of the file."""
        if limit is not None and limit < 1:
            raise RigInputError(f"--limit: expected >= 1, got {limit}")
        run_vision(
            run_dir=run_dir, out=out, method=method,
            reference_euler_deg=_parse_triplet(reference_euler_deg, "--reference-euler-deg"),
            reference_position_m=_parse_triplet(reference_position_m, "--reference-position-m"),
            use_reference=use_reference, rig=rig, top_video=top_video, side_video=side_video,
            fps=fps, limit=limit, quiet=quiet, strict=strict,
        )
