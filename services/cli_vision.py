"""`rig vision`: vision attitude (SPEC §4 attitude CSV with sigma columns) from a run directory or from two
video files plus a rig file."""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from numpy.typing import NDArray

from fusion.errors import RigInputError

__all__ = ["FrameSource", "iter_run_frames", "iter_video_frames", "register", "run_vision"]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v")


@dataclass
class FrameSource:
    """Counters of a frame iterator: frames read, and the ones missing or unreadable (reported, skipped)."""

    total: int = 0
    missing: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)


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


def _read_image(path: Path, source: FrameSource, where: str) -> NDArray[np.uint8] | None:
    import cv2

    if not path.is_file():
        source.missing.append(f"{where}: {path}")
        return None
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        source.unreadable.append(f"{where}: {path}")
        return None
    return np.asarray(img, dtype=np.uint8)


def iter_run_frames(
    rows: Sequence[tuple[int, float, Sequence[Path]]], camera_names: Sequence[str], source: FrameSource,
    limit: int | None = None,
) -> Iterator[tuple[float, list[NDArray[np.uint8] | None]]]:
    """Frame pairs ``(t_s, [image per camera])`` of a run directory's frames.csv ``rows``
    (:func:`services.simulate.read_frames_csv`).

    A frame whose file is missing or unreadable comes back as ``None`` and is counted in ``source``.
    """
    for lineno, t, paths in rows:
        if limit is not None and source.total >= limit:
            return
        imgs = [_read_image(path, source, f"frames.csv:{lineno} {name}") for name, path in zip(camera_names, paths,
                                                                                              strict=True)]
        source.total += 1
        yield t, imgs


def iter_video_frames(
    videos: Sequence[Path], fps: float | None, source: FrameSource, limit: int | None = None, t0_s: float = 0.0
) -> Iterator[tuple[float, list[NDArray[np.uint8] | None]]]:
    """Frame pairs from synchronised video files (one per camera, ``cv2.VideoCapture``); time = index / fps
    (the files' frame rate unless ``fps`` is given). Stops at the end of the shortest video."""
    import cv2

    caps = []
    for v in videos:
        if not v.is_file():
            raise RigInputError(f"{v}: video file not found")
        cap = cv2.VideoCapture(str(v))
        if not cap.isOpened():
            raise RigInputError(f"{v}: cannot open as a video (unsupported or corrupt file)")
        caps.append(cap)
    rate = fps if fps is not None else float(caps[0].get(cv2.CAP_PROP_FPS) or 0.0)
    if not rate or not np.isfinite(rate) or rate <= 0:
        raise RigInputError(f"{videos[0]}: the video has no frame rate; give --fps")
    try:
        i = 0
        while limit is None or i < limit:
            imgs: list[NDArray[np.uint8] | None] = []
            done = False
            for v, cap in zip(videos, caps, strict=True):
                ok, frame = cap.read()
                if not ok:
                    done = True
                    break
                if frame is None or frame.size == 0:
                    source.unreadable.append(f"{v}: frame {i}")
                    imgs.append(None)
                    continue
                gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                imgs.append(np.asarray(gray, dtype=np.uint8))
            if done:
                return
            source.total += 1
            yield t0_s + i / rate, imgs
            i += 1
    finally:
        for cap in caps:
            cap.release()


def run_vision(
    *,
    run_dir: Path | None,
    out: Path | None,
    method: str,
    reference_euler_deg: tuple[float, float, float] | None,
    reference_position_m: tuple[float, float, float] | None,
    reference_from_rig: bool,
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
    from services.rigfile import rig_parts
    from services.simulate import read_frames_csv

    cameras, model, scenario = rig_parts(rig_path)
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
    ref_e = reference_euler_deg
    ref_p = reference_position_m
    if reference_from_rig and scenario is None:
        raise RigInputError(f"{rig_path}: --reference-from-rig needs a [scenario] in the rig file")
    if reference_from_rig or (scenario is not None and ref_e is None and ref_p is None):
        # a simulated run: the model's pose in the first frame is known (as the vision service does); without
        # it a run that does not start level would be reported relative to its first frame
        assert scenario is not None
        # the reference is the first frame processed: the first pair whose files are there
        t0 = next((t for _, t, paths in rows if all(p.is_file() for p in paths)), rows[0][1] if rows else 0.0)
        st = scenario.sample(np.array([t0]))
        e0 = np.degrees(st.euler_rad[0])
        p0 = st.position_e_m[0]
        ref_e = (float(e0[0]), float(e0[1]), float(e0[2]))
        ref_p = (float(p0[0]), float(p0[1]), float(p0[2]))
    settings = VisionSettings(
        reference_euler_deg=ref_e if ref_e is not None else (0.0, 0.0, 0.0),
        reference_position_m=ref_p if ref_p is not None else (0.0, 0.0, 0.0),
    )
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
            table = estimate_run(cameras, model, frames, method, settings, progress)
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
        f"reference attitude (roll, pitch, yaw) deg: {', '.join(f'{v:g}' for v in settings.reference_euler_deg)}",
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
            help="Attitude of the model in the first frame: 'roll,pitch,yaw' in degrees (default: the rig file's"
                 " \\[scenario] at the first frame, else 0,0,0).")] = None,
        reference_position_m: Annotated[str | None, typer.Option(
            help="Centre of rotation in the first frame: 'x,y,z' earth NED metres (default: as the attitude).")]
            = None,
        reference_from_rig: Annotated[bool, typer.Option(
            help="Take the first-frame pose from the rig file's \\[scenario] (the default when it has one and no"
                 " --reference-euler-deg/--reference-position-m is given).")] = False,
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
        simulated or recorded run: writes SPEC §4 attitude CSV with sigma columns. Missing or unreadable
        frames are reported (file named), counted and skipped (``--strict``: exit 2); withheld (poor) fits are
        left out of the file."""
        if limit is not None and limit < 1:
            raise RigInputError(f"--limit: expected >= 1, got {limit}")
        run_vision(
            run_dir=run_dir, out=out, method=method,
            reference_euler_deg=_parse_triplet(reference_euler_deg, "--reference-euler-deg"),
            reference_position_m=_parse_triplet(reference_position_m, "--reference-position-m"),
            reference_from_rig=reference_from_rig, rig=rig, top_video=top_video, side_video=side_video,
            fps=fps, limit=limit, quiet=quiet, strict=strict,
        )
