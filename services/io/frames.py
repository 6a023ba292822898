"""Camera frames from files: a run directory's ``frames.csv`` and PNGs, or synchronised video files.

Used by ``rig vision`` and by the vision service; ``rig simulate`` writes the run-directory layout
(:mod:`services.io.run_dir`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError

__all__ = [
    "VIDEO_SUFFIXES",
    "FrameSource",
    "frame_paths",
    "iter_run_frames",
    "iter_video_frames",
    "read_frames_csv",
]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v")


@dataclass
class FrameSource:
    """Counters of a frame iterator: frames read, and the ones missing or unreadable (reported, skipped)."""

    total: int = 0
    missing: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)


def frame_paths(index: int) -> tuple[str, str]:
    """Relative image paths of frame ``index`` (top, side)."""
    return f"top/{index:06d}.png", f"side/{index:06d}.png"


def read_frames_csv(run_dir: Path, camera_names: Sequence[str]) -> list[tuple[int, float, tuple[Path, ...]]]:
    """Rows of ``run_dir/frames.csv`` (``index, t_s, top, side``; the CSV rules of docs/simulator.md: comments,
    CRLF, extra columns, columns in any order): (line number, t_s, image path per camera, resolved against
    ``run_dir``). A missing file or column, a row with the wrong number of fields, or a t_s that is not a finite
    increasing number, is a :class:`RigInputError` naming the file and line. An empty path cell is a missing
    frame (reported later)."""
    from fusion.formats import read_csv_rows

    frames_csv = run_dir / "frames.csv"
    if not frames_csv.is_file():
        raise RigInputError(f"{frames_csv}: no frames.csv in the run directory (was it simulated with --no-images?)")
    header, header_line, data = read_csv_rows(frames_csv)
    lacking = [c for c in ("t_s", *camera_names) if c not in header]
    if lacking:
        raise RigInputError(f"{frames_csv}:{header_line}: missing column(s) {', '.join(lacking)} "
                            f"(header: {', '.join(header)})")
    j_t = header.index("t_s")
    j_cams = [header.index(name) for name in camera_names]
    rows: list[tuple[int, float, tuple[Path, ...]]] = []
    last = -math.inf
    for lineno, cells in data:
        try:
            t = float(cells[j_t])
        except ValueError:
            raise RigInputError(f"{frames_csv}:{lineno}: t_s: not a number: {cells[j_t]!r}") from None
        if not math.isfinite(t) or t <= last:
            raise RigInputError(f"{frames_csv}:{lineno}: t_s: must be finite and increasing, got {cells[j_t]!r}")
        last = t
        rows.append((lineno, t, tuple(run_dir / cells[j] for j in j_cams)))
    return rows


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
    (:func:`services.io.run_dir.read_frames_csv`).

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
