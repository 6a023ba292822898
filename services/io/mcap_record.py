"""MCAP recordings of rig traffic: write (through the Foxglove SDK) and read (through ``mcap``).

A recording holds every zenoh sample on a JSON channel named by its key, log time = arrival, plus the
derived viewer channels of :mod:`services.io.mcap_channels`. :func:`read_samples` reads an MCAP recording
or a JSON-lines recording of the earlier format (:mod:`services.io.record`) into the same
:class:`~services.io.record.RecordedSample` records, so replay, export and the demo's analysis take either.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, Final

import foxglove
import numpy as np

from fusion.errors import RigInputError
from services.io.mcap_channels import RigChannels, is_derived_topic
from services.io.record import RecordedSample, read_recording

__all__ = [
    "MCAP_MAGIC",
    "McapRecorder",
    "is_mcap",
    "read_samples",
    "run_images",
    "write_mcap",
]

MCAP_MAGIC: Final = b"\x89MCAP0\r\n"


def default_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The simulator's model mesh (body FRD metres, faces) for the viewer scene."""
    from vision.sim.hawk import hawk_mesh

    v, f = hawk_mesh()
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


class McapRecorder:
    """Write samples into an MCAP file (zstd chunks): ``write(key, payload, arrival_ns)`` as a zenoh callback.

    ``mesh``: the model drawn in the derived scene (default: the simulator's model; None: no scene)."""

    def __init__(
        self,
        path: str | Path,
        rig: str,
        *,
        mesh: tuple[np.ndarray, np.ndarray] | str | None = "default",
        derived: bool = True,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.context = foxglove.Context()
        self._writer = foxglove.open_mcap(self.path, allow_overwrite=True, context=self.context)
        m = default_mesh() if mesh == "default" else mesh
        self.channels = RigChannels(self.context, rig, mesh=m if not isinstance(m, str) else None, derived=derived)
        self._closed = False

    @property
    def count(self) -> int:
        return self.channels.count

    def write(self, key: str, payload: bytes, arrival_ns: int) -> None:
        self.channels.log(key, payload, arrival_ns)

    def write_image(self, camera: str, t_ns: int, png: bytes, log_time_ns: int) -> None:
        self.channels.log_image(camera, t_ns, png, log_time_ns)

    def close(self) -> None:
        if not self._closed:
            self._writer.close()
            self._closed = True

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def run_images(
    run_dir: Path, start_ns: int, rate_hz: float, cameras: Sequence[str] = ("top", "side")
) -> Iterator[tuple[str, int, bytes]]:
    """(camera, sensor t_ns, PNG bytes) of a run directory's frames, decimated to about ``rate_hz``.

    ``start_ns``: rig-clock time of scenario time 0 (the frames' ``t_s``)."""
    from services.io.frames import read_frames_csv

    if not rate_hz > 0:
        raise RigInputError(f"image rate {rate_hz!r} Hz: must be > 0")
    next_t = -math.inf
    for _line, t_s, paths in read_frames_csv(run_dir, cameras):
        if t_s + 1e-9 < next_t:
            continue
        next_t = t_s + 1.0 / rate_hz
        t_ns = start_ns + round(t_s * 1e9)
        for cam, p in zip(cameras, paths, strict=True):
            if p.is_file():
                yield cam, t_ns, p.read_bytes()


def write_mcap(
    path: Path,
    rig: str,
    samples: Iterable[RecordedSample],
    *,
    images: Iterable[tuple[str, int, bytes]] = (),
    mesh: tuple[np.ndarray, np.ndarray] | str | None = "default",
) -> int:
    """Write ``samples`` (and camera ``images`` at their sensor time) into MCAP ``path``; returns the sample count.

    Images are logged at their sensor time (they were never on the wire, so they have no arrival time)."""
    with McapRecorder(path, rig, mesh=mesh) as rec:
        pending = sorted(images, key=lambda x: x[1])
        i = 0
        for s in samples:
            while i < len(pending) and pending[i][1] <= s.arrival_ns:
                cam, t_ns, png = pending[i]
                rec.write_image(cam, t_ns, png, t_ns)
                i += 1
            rec.write(s.key, s.payload, s.arrival_ns)
        for cam, t_ns, png in pending[i:]:
            rec.write_image(cam, t_ns, png, t_ns)
        return rec.count


def is_mcap(path: Path) -> bool:
    """True if ``path`` starts with the MCAP magic."""
    with open(path, "rb") as fh:
        return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def _read_mcap(path: Path) -> Iterator[RecordedSample]:
    """Rig samples in log-time order; a file cut short (a recorder killed before it closed the file) has no
    summary: its complete chunks are read in file order instead, and sorted."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    def wanted(channel: Any) -> bool:
        return not is_derived_topic(channel.topic) and channel.message_encoding == "json"

    with open(path, "rb") as fh:
        try:
            reader = make_reader(fh)
            out = [RecordedSample(c.topic, int(m.log_time), bytes(m.data))
                   for _s, c, m in reader.iter_messages(log_time_order=True) if wanted(c)]
        except (McapError, EOFError, ValueError, struct.error) as exc:
            first_error = exc
        else:
            yield from out
            return
    partial: list[RecordedSample] = []
    channels: dict[int, Any] = {}
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels and wanted(channels[rec.channel_id]):
                    partial.append(RecordedSample(channels[rec.channel_id].topic, int(rec.log_time), bytes(rec.data)))
        except (McapError, EOFError, ValueError, struct.error):
            pass  # the cut (or damage): what came before it is complete
    if not partial:
        raise RigInputError(f"{path}: not a readable MCAP recording ({first_error})") from None
    partial.sort(key=lambda x: x.arrival_ns)
    yield from partial


def read_samples(path: str | Path) -> Iterator[RecordedSample]:
    """Rig samples (zenoh key, arrival ns, payload) of an MCAP or JSON-lines recording, in arrival order.

    MCAP: the JSON channels named by zenoh keys (derived viewer channels are skipped)."""
    p = Path(path)
    if not p.is_file():
        raise RigInputError(f"recording {str(p)!r} does not exist")
    if is_mcap(p):
        yield from _read_mcap(p)
    else:
        yield from read_recording(p)
