"""``rig record`` / ``rig replay``: zenoh traffic to and from recordings (MCAP or JSON lines), and CSV export.

Recording format (``.jsonl``, one JSON object per line)::

    {"format": "attitude-rig-recording", "version": 1, "keys": "rig/demo/**", "start_ns": 1765...}
    {"key": "rig/demo/imu/raw", "arrival_ns": 1765..., "payload": {"v": 1, "t_ns": ..., "seq": 0, ...}}
    {"key": "rig/demo/imu/raw", "arrival_ns": 1765..., "payload_text": "not json"}   # a malformed payload

``arrival_ns`` is the recorder's wall clock at reception; ``payload`` is the message as published (or
``payload_text`` / ``payload_b64`` when it was not JSON). Replay republishes every sample at its recorded
relative arrival time (optionally faster or slower, optionally to another rig name). MCAP recordings
(the default of ``rig record``) are written and read by :mod:`services.io.mcap_record`.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final

import msgspec
import numpy as np

from fusion.errors import RigInputError
from fusion.formats import AttitudeTable, ImuTable, write_attitude_csv, write_imu_csv
from services.runtime.messages import (
    FusedAttitude,
    ImuSample,
    PayloadError,
    Truth,
    VisionAttitude,
    cov_from_wire,
    decode,
    topics,
)
from services.runtime.node import Node, NodeSettings

__all__ = [
    "DEFAULT_REPLAY_TOPICS",
    "RECORDING_FORMAT",
    "RecordedSample",
    "Recorder",
    "export_csv",
    "fused_table",
    "imu_table",
    "read_recording",
    "replay",
    "run_record",
    "topic_selected",
    "truth_table",
    "vision_table",
    "wait_precise",
]

RECORDING_FORMAT: Final = "attitude-rig-recording"
RECORDING_VERSION: Final = 1
_ANY_JSON: Final = msgspec.json.Decoder()
_ENC: Final = msgspec.json.Encoder()


@dataclass(frozen=True)
class RecordedSample:
    """One recorded zenoh sample: key, recorder arrival time (ns) and payload bytes."""

    key: str
    arrival_ns: int
    payload: bytes


class Recorder:
    """Append samples to a JSON-lines recording (file handle owned by the caller or opened here)."""

    def __init__(self, path: str | Path, keys: str, start_ns: int) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[bytes] = open(self.path, "wb")  # noqa: SIM115  (closed in close(), used across callbacks)
        header = {"format": RECORDING_FORMAT, "version": RECORDING_VERSION, "keys": keys, "start_ns": start_ns}
        self._fh.write(_ENC.encode(header) + b"\n")
        self.count = 0

    def write(self, key: str, payload: bytes, arrival_ns: int) -> None:
        line: dict[str, Any] = {"key": key, "arrival_ns": arrival_ns}
        try:
            line["payload"] = _ANY_JSON.decode(payload)
        except msgspec.DecodeError:
            try:
                line["payload_text"] = payload.decode("utf-8")
            except UnicodeDecodeError:
                line["payload_b64"] = base64.b64encode(payload).decode("ascii")
        self._fh.write(_ENC.encode(line) + b"\n")
        self.count += 1

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def read_recording(path: str | Path) -> Iterator[RecordedSample]:
    """Samples of a recording in file order; a bad line raises RigInputError naming file and line."""
    p = Path(path)
    with open(p, "rb") as fh:
        for lineno, raw in enumerate(fh, start=1):
            if not raw.strip():
                continue
            try:
                obj = json.loads(raw)
            except json.JSONDecodeError as exc:
                raise RigInputError(f"{p}:{lineno}: not JSON ({exc.msg})") from None
            if lineno == 1:
                if not isinstance(obj, dict) or obj.get("format") != RECORDING_FORMAT:
                    raise RigInputError(f"{p}:1: not an attitude-rig recording (missing format header)")
                if obj.get("version") != RECORDING_VERSION:
                    raise RigInputError(f"{p}:1: recording version {obj.get('version')!r}, expected 1")
                continue
            try:
                key = obj["key"]
                arrival = int(obj["arrival_ns"])
                if "payload" in obj:
                    payload = _ENC.encode(obj["payload"])
                elif "payload_text" in obj:
                    payload = str(obj["payload_text"]).encode()
                else:
                    payload = base64.b64decode(obj["payload_b64"])
            except (KeyError, TypeError, ValueError) as exc:
                raise RigInputError(f"{p}:{lineno}: bad sample record ({exc})") from None
            yield RecordedSample(str(key), arrival, payload)


def run_record(
    node_settings: NodeSettings,
    out: Path,
    keys: str,
    *,
    duration_s: float | None = None,
    max_samples: int | None = None,
    images: Path | None = None,
    image_rate_hz: float = 5.0,
    ready: Any = None,
) -> int:
    """Record ``keys`` into ``out`` until stopped / ``duration_s`` / ``max_samples``; returns the sample count.

    ``out`` ending in ``.jsonl``: JSON lines (this module's format); anything else: MCAP
    (:mod:`services.io.mcap_record`). ``images``: a run directory whose camera frames are added to an MCAP
    recording at ``image_rate_hz``, placed on the rig clock by the recorded truth (``t_ns − t_s``).
    ``ready``: an object with ``set()`` (a threading.Event) set once the subscription is declared."""
    import time

    from services.io.mcap_record import McapRecorder, run_images

    jsonl = out.suffix.lower() == ".jsonl"
    if images is not None and jsonl:
        raise RigInputError(f"{out}: camera images go into MCAP recordings only (not .jsonl)")
    rec: Recorder | McapRecorder = (
        Recorder(out, keys, time.time_ns()) if jsonl else McapRecorder(out, node_settings.rig)
    )
    clock: dict[str, int] = {}

    def on_sample(key: str, payload: bytes, arrival_ns: int) -> None:
        rec.write(key, payload, arrival_ns)
        if images is not None and "start_ns" not in clock and key.endswith("/truth"):
            try:
                tr = decode(payload, Truth)
            except PayloadError:
                return
            clock["start_ns"] = tr.t_ns - round(tr.t_s * 1e9)

    with Node(node_settings) as node:
        try:
            node.subscribe_raw(keys, on_sample)
            if ready is not None:
                ready.set()
            deadline = math.inf if duration_s is None else time.monotonic() + duration_s
            while node.running and time.monotonic() < deadline and (max_samples is None or rec.count < max_samples):
                node.poll(min(0.2, max(0.0, deadline - time.monotonic())))
            node.stop("recorded")
            if images is not None and isinstance(rec, McapRecorder):
                if "start_ns" not in clock:
                    node.log.warning("no truth recorded: camera images not placed on the rig clock, left out")
                else:
                    for cam, t_ns, png in run_images(images, clock["start_ns"], image_rate_hz):
                        rec.write_image(cam, t_ns, png, t_ns)
        finally:
            rec.close()
        node.log.info("recorded", samples=rec.count, file=str(out))
        return rec.count


def _remap(key: str, rig: str | None) -> str:
    if rig is None:
        return key
    parts = key.split("/")
    if len(parts) >= 2 and parts[0] == "rig":
        parts[1] = topics(rig).rig
    return "/".join(parts)


DEFAULT_REPLAY_TOPICS: Final = ("imu/raw", "vision/attitude", "attitude/fused", "truth")
_SPIN_S: Final = 0.0002
"""Replay waits the last this-many seconds before a sample by spinning: sleeps overshoot by ~0.1 ms."""


def topic_selected(key: str, patterns: Sequence[str]) -> bool:
    """``key`` matches one of ``patterns``: a key suffix (``imu/raw``) or a zenoh key expression (``rig/*/truth``)."""
    import zenoh

    for pat in patterns:
        if key.endswith("/" + pat.strip("/")) or key == pat:
            return True
        if "*" in pat or "$" in pat:
            try:
                if zenoh.KeyExpr(pat).intersects(zenoh.KeyExpr(key)):
                    return True
            except zenoh.ZError:
                raise RigInputError(f"--topics {pat!r}: not a valid key expression") from None
    return False


def wait_precise(node: Node, t_mono: float) -> None:
    """Dispatch the node's inputs until shortly before monotonic ``t_mono``, then sleep/spin to it (≈10 µs)."""
    import time

    while node.running:
        remaining = t_mono - time.monotonic()
        if remaining <= 0.002:
            break
        node.poll(remaining - 0.0015)
    while True:
        remaining = t_mono - time.monotonic()
        if remaining <= 0:
            return
        if remaining > _SPIN_S:
            time.sleep(remaining - _SPIN_S)


def replay(
    node_settings: NodeSettings,
    path: Path,
    *,
    speed: float = 1.0,
    rig: str | None = None,
    include: Sequence[str] = DEFAULT_REPLAY_TOPICS,
    match_timeout_s: float = 3.0,
) -> int:
    """Republish a recording (MCAP or JSON lines; keys selected by ``include``, see :func:`topic_selected`) with
    its recorded arrival spacing ÷ ``speed``. Waits up to ``match_timeout_s`` for every key to have a subscriber
    (so that a live fusion started just before gets the first samples). Returns the number of samples published."""
    import time

    from services.io.mcap_record import read_samples

    if not speed > 0 or not math.isfinite(speed):
        raise RigInputError(f"replay speed {speed!r}: must be a finite number > 0")
    samples = [s for s in read_samples(path) if topic_selected(s.key, include)]
    if not samples:
        return 0
    samples.sort(key=lambda s: s.arrival_ns)
    with Node(node_settings) as node:
        ports = {}
        for key in sorted({s.key for s in samples}):
            ports[key] = node.publish(_remap(key, rig), express=True)
        deadline = time.monotonic() + match_timeout_s
        while node.running and time.monotonic() < deadline and not all(p.matched for p in ports.values()):
            node.poll(0.01)
        unmatched = [p.key for p in ports.values() if not p.matched]
        if unmatched:
            node.log.info("replaying without subscribers", keys=",".join(unmatched))
        t0_ns = samples[0].arrival_ns
        mono0 = time.monotonic() + 0.05
        n = 0
        for s in samples:
            wait_precise(node, mono0 + (s.arrival_ns - t0_ns) / 1e9 / speed)
            if not node.running:
                break
            ports[s.key].put_raw(s.payload)
            n += 1
        node.log.info("replayed", samples=n, file=str(path))
        return n


# --------------------------------------------------------------------------- CSV export
def _decoded(samples: Sequence[RecordedSample], suffix: str, cls: type[Any]) -> list[Any]:
    out = []
    for s in samples:
        if s.key.endswith(suffix):
            try:
                out.append(decode(s.payload, cls))
            except PayloadError:
                continue
    return out


def _t_ns_of(payload: bytes) -> int:
    try:
        obj = _ANY_JSON.decode(payload)
    except msgspec.DecodeError:
        return 2**63
    t = obj.get("t_ns") if isinstance(obj, dict) else None
    return t if isinstance(t, int) else 2**63


def _increasing(msgs: list[Any], t0_ns: int) -> tuple[list[Any], np.ndarray]:
    msgs = sorted(msgs, key=lambda m: m.t_ns)
    keep, last = [], None
    for m in msgs:
        if last is None or m.t_ns > last:
            keep.append(m)
            last = m.t_ns
    return keep, np.array([(m.t_ns - t0_ns) / 1e9 for m in keep], dtype=np.float64)


def _cols(msgs: Sequence[Any], names: Sequence[str]) -> np.ndarray:
    return np.array([[getattr(m, n) for n in names] for m in msgs], dtype=np.float64).reshape(len(msgs), len(names))


def _cov(msgs: Sequence[FusedAttitude | VisionAttitude]) -> np.ndarray | None:
    """(N, 3, 3) rotation-vector covariances of the records, or None unless every record has one."""
    if not msgs or any(m.cov_rotvec_rad2 is None for m in msgs):
        return None
    return np.array([cov_from_wire(m.cov_rotvec_rad2 or []) for m in msgs], dtype=np.float64).reshape(-1, 3, 3)


def truth_table(msgs: Sequence[Truth], t0_ns: int) -> AttitudeTable:
    """Truth records → :class:`AttitudeTable` with time relative to ``t0_ns``."""
    keep, t = _increasing(list(msgs), t0_ns)
    return AttitudeTable(
        t_s=t,
        euler_rad=np.radians(_cols(keep, ("roll_deg", "pitch_deg", "yaw_deg"))),
        euler_rate_rad_s=np.radians(_cols(keep, ("roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s"))),
        q_eb=_cols(keep, ("qw", "qx", "qy", "qz")),
        body_rate_rad_s=_cols(keep, ("p_rad_s", "q_rad_s", "r_rad_s")),
    )


def fused_table(msgs: Sequence[FusedAttitude], t0_ns: int) -> AttitudeTable:
    """Fused records → :class:`AttitudeTable` (extra column ``vision_only`` = 1 where the IMU was lost)."""
    keep, t = _increasing(list(msgs), t0_ns)
    return AttitudeTable(
        t_s=t,
        euler_rad=np.radians(_cols(keep, ("roll_deg", "pitch_deg", "yaw_deg"))),
        euler_rate_rad_s=np.radians(_cols(keep, ("roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s"))),
        sigma_rad=np.radians(_cols(keep, ("roll_sigma_deg", "pitch_sigma_deg", "yaw_sigma_deg"))),
        q_eb=_cols(keep, ("qw", "qx", "qy", "qz")),
        body_rate_rad_s=_cols(keep, ("p_rad_s", "q_rad_s", "r_rad_s")),
        cov_rotvec_rad2=_cov(keep),
        extra={"vision_only": np.array([1.0 if m.imu_lost else 0.0 for m in keep])},
    )


def vision_table(msgs: Sequence[VisionAttitude], t0_ns: int, *, ok_only: bool = True) -> AttitudeTable:
    """Vision records (only ``ok`` ones by default) → :class:`AttitudeTable` (sigma NaN where absent)."""
    keep, t = _increasing([m for m in msgs if m.ok or not ok_only], t0_ns)
    sig = np.array(
        [[math.nan if s is None else s for s in (m.roll_sigma_deg, m.pitch_sigma_deg, m.yaw_sigma_deg)] for m in keep],
        dtype=np.float64,
    ).reshape(len(keep), 3)
    cov = _cov(keep)
    return AttitudeTable(
        t_s=t,
        euler_rad=np.radians(_cols(keep, ("roll_deg", "pitch_deg", "yaw_deg"))),
        sigma_rad=None if np.isnan(sig).any() and cov is None else np.radians(sig),
        cov_rotvec_rad2=cov,
        q_eb=np.array([m.q_eb() for m in keep], dtype=np.float64).reshape(len(keep), 4),
        extra={"quality": np.array([m.quality for m in keep]), "n_points": np.array([float(m.n_points) for m in keep])},
    )


def imu_table(msgs: Sequence[ImuSample], t0_ns: int) -> ImuTable:
    """IMU records → :class:`ImuTable`."""
    keep, t = _increasing(list(msgs), t0_ns)
    temps = [m.temp_c for m in keep]
    return ImuTable(
        t_s=t,
        gyro_rad_s=_cols(keep, ("gx_rad_s", "gy_rad_s", "gz_rad_s")),
        accel_m_s2=_cols(keep, ("ax_m_s2", "ay_m_s2", "az_m_s2")),
        temp_c=None if any(x is None for x in temps) else np.array(temps, dtype=np.float64),
    )


def export_csv(
    samples: Sequence[RecordedSample], out_dir: Path, *, t0_ns: int | None = None, suffix: str = ""
) -> Mapping[str, Path]:
    """Write ``truth``, ``imu``, ``vision`` and ``fused`` CSVs (README: File formats) of a recording into ``out_dir``.

    Times are seconds from ``t0_ns`` (default: the first truth sample's scenario zero, else the first
    sample's ``t_ns``). Returns the files written by kind."""
    truth = _decoded(samples, "/truth", Truth)
    if t0_ns is None:
        if truth:
            t0_ns = min(m.t_ns - round(m.t_s * 1e9) for m in truth)
        else:
            t0_ns = min((_t_ns_of(s.payload) for s in samples), default=0)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    comment = [f"exported from a zenoh recording; t_s = (t_ns - {t0_ns}) / 1e9"]
    if truth:
        written["truth"] = out_dir / f"truth{suffix}.csv"
        write_attitude_csv(written["truth"], truth_table(truth, t0_ns), comment)
    imu = _decoded(samples, "/imu/raw", ImuSample)
    if imu:
        written["imu"] = out_dir / f"imu{suffix}.csv"
        write_imu_csv(written["imu"], imu_table(imu, t0_ns), comment)
    vision = _decoded(samples, "/vision/attitude", VisionAttitude)
    if any(m.ok for m in vision):
        written["vision"] = out_dir / f"vision{suffix}.csv"
        write_attitude_csv(written["vision"], vision_table(vision, t0_ns), comment)
    fused = _decoded(samples, "/attitude/fused", FusedAttitude)
    if fused:
        written["fused"] = out_dir / f"fused{suffix}.csv"
        write_attitude_csv(written["fused"], fused_table(fused, t0_ns), comment)
    return written

