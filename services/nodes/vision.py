"""The ``vision`` service: camera frames → vision pipeline → ``rig/<rig>/vision/attitude``.

Sources
    ``run-dir`` — a simulated run directory (``frames.csv``, ``top/``, ``side/``): each frame pair is delivered
                  at its capture time on the rig clock, as the cameras would deliver it (clock ``sim``: the
                  epoch on the sim service's ``rig/<rig>/clock``; ``local``: now).
    ``video``   — two synchronised video files (top, side), delivered at their frame rate from now.
    ``camera``  — two live camera devices (``cv2.VideoCapture``), stamped at grab time.

The estimator is anchored to the rig's stored reference (:mod:`vision.reference`, rig.toml ``[reference]``):
whenever the service starts it re-acquires the current pose against the reference, so its attitude is absolute
from the first measurement; it never reads the rig file's ``[scenario]`` or ``rig/<rig>/truth``.

Each frame pair is processed by the estimator's ``.process`` and published as a
:class:`~services.runtime.messages.VisionAttitude` stamped at *capture* time (``t_ns``), with ``proc_ms`` (delivery to
publish). When processing falls behind by more than ``max_lag_ms``, older frames are skipped to catch up
(counted as ``frames_skipped``); when processing a frame pair takes longer than the frame interval (a
backlog could only grow), due frames are skipped in strides that keep the gap between processed frames within
``catch_up_gap_ms`` (short enough to track across); a frame that cannot be read is counted and skipped.

Health counts the measurements withheld per self-check (``withheld_<check>``) and turns ``degraded`` while
most of the latest frame pairs fail one (:data:`SELF_CHECK_DEGRADED` of :data:`SELF_CHECK_WINDOW`), its message
naming the checks: a wrong model or wrong cameras withhold nearly every frame, and silence alone says nothing.
It is also ``degraded`` while vision falls behind the cameras (the median age of its latest measurements above
:data:`KEEP_UP_BEHIND_S`), its message saying how old they are and how many frames it processes.

Run-dir frames are decoded ahead of their capture time by a background thread (:class:`RunDirFrames`; a
camera delivers decoded frames, so PNG decoding must not sit on the live path), and a frame skipped to catch
up is never decoded: while the service strides, the thread decodes only the frame the stride takes next.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError
from services.runtime.messages import VisionAttitude, cov_to_wire
from services.runtime.node import Node, NodeSettings, OutputPort, Pacer, settings_from_table

if TYPE_CHECKING:
    from services.rigfile import RigConfig

__all__ = [
    "SOURCES", "RunDirFrames", "VisionServiceSettings", "measurement_message", "run_vision_service", "vision_inputs",
]

SOURCES: Final = ("run-dir", "video", "camera")
CLOCKS: Final = ("sim", "local")

Images = Sequence[NDArray[np.uint8] | None]
Frame = tuple[float, Images | Callable[[], Images]]
"""``(t_s, images)``, or ``(t_s, loader)`` whose ``loader()`` returns the images (decoded only when used)."""
_PROC_MEAN_WEIGHT: Final = 0.2
"""Weight of the newest frame in the running mean processing time (≈ the last 5 frames)."""
PREFETCH_FRAMES: Final = 12
"""Run-dir frames decoded ahead of the one due (bounded memory: 12 pairs at 1280×1024 ≈ 30 MB)."""


class RunDirFrames:
    """The frames of a run directory (``frames.csv``: ``index, t_s, <camera>...``), decoded ahead by a thread.

    Iterating yields ``(t_s, loader)``; the thread keeps the next :data:`PREFETCH_FRAMES` frames after the
    iteration position decoded (:func:`services.io.png.read_png_gray`: the simulator's PNGs by one GIL-free
    inflate, others by OpenCV), so ``loader()`` normally returns at once.
    A missing or unreadable image comes back as ``None`` (counted in :attr:`unreadable`)."""

    def __init__(self, run_dir: Path, camera_names: Sequence[str], *, ahead: int = PREFETCH_FRAMES) -> None:
        from services.io.frames import read_frames_csv

        self.rows: list[tuple[float, tuple[Path, ...]]] = [(t, paths) for _, t, paths in read_frames_csv(
            run_dir, camera_names)]
        self._times = [t for t, _ in self.rows]
        self.ahead = max(1, ahead)
        self.unreadable = 0
        self.decoded = 0
        """Frame pairs decoded so far (by the thread or on demand)."""
        self._cache: dict[int, Images] = {}
        self._pos = 0  # index of the frame the consumer is at
        self._taken = -1  # index of the last frame the consumer decoded or took
        self._limit_s: float | None = None  # see expect()
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    def __len__(self) -> int:
        return len(self.rows)

    def _decode(self, i: int) -> Images:
        from services.io.png import read_png_gray

        with self._cond:
            self.decoded += 1
        return [read_png_gray(path) for path in self.rows[i][1]]

    def expect(self, limit_s: float | None) -> None:
        """Which frames to decode ahead: ``None``, each in turn (the consumer takes every frame); a time, only the
        last frame captured by then (a consumer that strides over frames to catch up takes that one next —
        decoding the others, 4–5 ms of CPU an image at 1280×1024, cost as much CPU as tracking at 100 Hz)."""
        with self._cond:
            self._limit_s = limit_s
            self._cond.notify_all()

    def _next_to_decode(self, nxt: int) -> int | None:
        """The frame the thread decodes next (called with the lock held; ``nxt``: the next in turn)."""
        if self._limit_s is not None:  # only the frame expected next, once
            j = bisect.bisect_right(self._times, self._limit_s) - 1
            return j if j > self._taken and j >= self._pos and j not in self._cache else None
        nxt = max(nxt, self._pos, self._taken + 1)  # the consumer skipped ahead: never decode stale frames
        while nxt in self._cache:
            nxt += 1
        return nxt if nxt < len(self.rows) and nxt < self._pos + self.ahead else None

    def _worker(self) -> None:
        nxt = 0
        while True:
            with self._cond:
                while True:
                    if self._closed:
                        return
                    i = self._next_to_decode(nxt)
                    if i is not None:
                        break
                    self._cond.wait(0.1)
            images = self._decode(i)
            with self._cond:
                if i >= self._pos and i > self._taken:
                    self._cache[i] = images
                self._cond.notify_all()
            nxt = i + 1

    def start(self) -> None:
        """Start decoding ahead (also done by the first iteration)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._worker, name="frame-prefetch", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop the decoding thread (waits for a decode in progress: a thread killed inside OpenCV at
        interpreter exit aborts the process)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    def _get(self, i: int) -> Images:
        with self._cond:
            # wait for the worker if it is decoding this frame or will next; else decode it here
            while i not in self._cache and not self._closed and i >= self._pos and (
                    self._next_to_decode(i) == i or self._limit_s is None):
                self._cond.wait(0.05)
            images = self._cache.pop(i, None)
            self._taken = max(self._taken, i)
        if images is None:  # closed meanwhile, or a frame behind the iteration position
            images = self._decode(i)
        if any(img is None for img in images):
            self.unreadable += 1
        return images

    def __iter__(self) -> Iterator[Frame]:
        self.start()
        try:
            for i, (t, _) in enumerate(self.rows):
                with self._cond:
                    self._pos = i
                    for k in [k for k in self._cache if k < i]:
                        del self._cache[k]
                    self._cond.notify_all()
                yield t, (lambda i=i: self._get(i))  # type: ignore[misc]
        finally:
            self.close()


@dataclass(frozen=True)
class VisionServiceSettings:
    """``[services.vision]``: source, method, clock and catch-up policy."""

    source: str = "run-dir"
    path: str | None = None
    """``run-dir``: the run directory (default: the directory of the rig file)."""
    videos: tuple[str, ...] = ()
    """``video``: top and side video files."""
    devices: tuple[int | str, ...] = (0, 1)
    """``camera``: top and side devices (index or URL for ``cv2.VideoCapture``)."""
    fps: float | None = None
    """``video``: frame rate override (Hz); ``camera``: requested frame rate."""
    method: str | None = None
    """Vision method (default: :data:`vision.pipeline.DEFAULT_METHOD`)."""
    clock: str = "sim"
    start_ns: int | None = None
    start_delay_s: float = 0.5
    clock_timeout_s: float = 60.0
    max_lag_ms: float = 500.0
    """Skip to the newest frame when the one due is older than this (ms). Frame-to-frame trackers lose lock
    across skipped frames, and tracking is several times faster than the frame interval, so a backlog (e.g.
    the ~0.25 s initial detection on the first frame) is worked off rather than skipped; beyond this lag the
    measurement would be of little use (the fusion service keeps 2 s of history, offline fusion 0.5 s)."""
    catch_up_gap_ms: float = 40.0
    """When processing is slower than the camera, frames are skipped to catch up, but never so many that the
    gap between two processed frames exceeds this (ms; 40 ms: the tracker holds lock at 1280×1024 on
    paper-pitch). A camera slower than this (25 Hz) is not strided; ``max_lag_ms`` still applies."""
    acquire_frames: int = 25
    """While the first this-many frames are processed (tracker acquisition) the service never jumps to the newest
    frame, whatever its lag; it only strides (``catch_up_gap_ms``)."""
    cv_threads: int = 1
    """OpenCV worker threads (``cv2.setNumThreads``): 1 keeps the vision process on one core, leaving the
    other to the IMU → fusion path on a 2-core machine (0 = OpenCV's default, all cores)."""
    reference_euler_deg: tuple[float, float, float] | None = None
    """Without a stored rig reference (``[reference]``): the model's attitude in the first frame processed
    (deg). With one, leave it unset: the service then re-acquires its first frame against the reference."""

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise RigInputError(f"[services.vision] source = {self.source!r}: expected one of {', '.join(SOURCES)}")
        if self.clock not in CLOCKS:
            raise RigInputError(f"[services.vision] clock = {self.clock!r}: expected one of {', '.join(CLOCKS)}")
        if self.source == "video" and len(self.videos) != 2:
            raise RigInputError(f"[services.vision] source = 'video' needs videos = [top, side], got {self.videos!r}")
        if self.source == "camera" and len(self.devices) != 2:
            raise RigInputError(f"[services.vision] devices = {self.devices!r}: expected [top, side]")
        if self.fps is not None and not (isinstance(self.fps, int | float) and self.fps > 0):
            raise RigInputError(f"[services.vision] fps = {self.fps!r}: expected > 0 Hz")
        if not (isinstance(self.max_lag_ms, int | float) and self.max_lag_ms > 0):
            raise RigInputError(f"[services.vision] max_lag_ms = {self.max_lag_ms!r}: expected > 0 ms")
        if not (isinstance(self.catch_up_gap_ms, int | float) and self.catch_up_gap_ms > 0):
            raise RigInputError(f"[services.vision] catch_up_gap_ms = {self.catch_up_gap_ms!r}: expected > 0 ms")
        if not (isinstance(self.acquire_frames, int) and self.acquire_frames >= 0):
            raise RigInputError(f"[services.vision] acquire_frames = {self.acquire_frames!r}: expected >= 0")
        if not (isinstance(self.cv_threads, int) and 0 <= self.cv_threads <= 64):
            raise RigInputError(f"[services.vision] cv_threads = {self.cv_threads!r}: expected 0..64")
        if self.reference_euler_deg is not None and len(self.reference_euler_deg) != 3:
            raise RigInputError(f"[services.vision] reference_euler_deg = {self.reference_euler_deg!r}: expected 3")

    @classmethod
    def from_table(cls, table: Mapping[str, Any], **overrides: Any) -> VisionServiceSettings:
        given = {k: v for k, v in overrides.items() if v is not None}
        return settings_from_table(cls, table, "[services.vision]", **given)


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def measurement_message(m: Any, t_ns: int, seq: int, proc_ms: float) -> VisionAttitude:
    """A :class:`VisionAttitude` from a :class:`vision.pipeline.VisionMeasurement` (radians → degrees)."""
    e = np.degrees(np.asarray(m.euler_rad, dtype=np.float64))
    s = np.degrees(np.asarray(m.sigma_rad, dtype=np.float64))
    q = np.asarray(m.q_eb, dtype=np.float64)
    ok = bool(m.ok) and bool(np.all(np.isfinite(e))) and bool(np.all(np.isfinite(q)))
    if not np.all(np.isfinite(e)) or not np.all(np.isfinite(q)):
        e = np.zeros(3)
        q = np.array([1.0, 0.0, 0.0, 0.0])
    quality = float(m.quality) if np.isfinite(m.quality) else 0.0
    cov = getattr(m, "cov_rotvec_rad2", None)
    cov_wire = cov_to_wire(cov) if cov is not None and ok and np.all(np.isfinite(cov)) else None
    return VisionAttitude(
        t_ns=t_ns,
        seq=seq,
        roll_deg=float(e[0]),
        pitch_deg=float(e[1]),
        yaw_deg=float(e[2]),
        roll_sigma_deg=_finite_or_none(s[0]),
        pitch_sigma_deg=_finite_or_none(s[1]),
        yaw_sigma_deg=_finite_or_none(s[2]),
        qw=float(q[0]),
        qx=float(q[1]),
        qy=float(q[2]),
        qz=float(q[3]),
        cov_rotvec_rad2=cov_wire,
        ok=ok,
        quality=quality,
        n_points=int(m.n_points),
        flags=[str(f) for f in m.flags],
        proc_ms=round(proc_ms, 3),
    )


SELF_CHECK_WINDOW: Final = 50
"""Health judges the self-checks over this many of the latest frame pairs..."""
SELF_CHECK_DEGRADED: Final = 0.5
"""...``degraded`` once at least this share of them was withheld by a self-check (a wrong model or wrong cameras
fail on most frames; a faultless run withholds none, docs/vision.md)..."""
SELF_CHECK_RECOVERED: Final = 0.25
"""...and ``ok`` again below this share."""
KEEP_UP_WINDOW: Final = 50
"""Health judges whether vision keeps up with the cameras over this many of the latest processed frame pairs..."""
KEEP_UP_BEHIND_S: Final = 0.25
"""...``degraded`` while their median age at publication (capture → published) exceeds this (s: fusion then runs
its state that far behind, and a live subscriber's vision is that old)..."""
KEEP_UP_RECOVERED_S: Final = 0.1
"""...and ``ok`` again under this."""


class _Counters:
    def __init__(self) -> None:
        self.frames = 0
        self.published = 0
        self.withheld = 0
        self.skipped = 0
        self.unreadable = 0
        self.proc_ms_last = 0.0
        self.proc_ms_max = 0.0
        from vision.estimators.surface.selfcheck import SELF_CHECK_FLAGS

        # withheld per self-check reason (health: withheld_<flag>)
        self.by_check = dict.fromkeys(SELF_CHECK_FLAGS, 0)
        self.recent: deque[tuple[str, ...]] = deque(maxlen=SELF_CHECK_WINDOW)  # self-check flags of each frame
        self.recent_age_s: deque[float] = deque(maxlen=KEEP_UP_WINDOW)  # capture → published, per processed frame
        self.recent_skipped: deque[int] = deque(maxlen=KEEP_UP_WINDOW)  # frames skipped before each processed one
        self.checks_failing = ""  # why health is degraded, per cause ("" = not)
        self.behind = ""


def _set_status(node: Node, c: _Counters) -> None:
    """Health's status from its causes: ``degraded`` with their messages while any holds, else ``ok``."""
    causes = [m for m in (c.checks_failing, c.behind) if m]
    if node.status in ("ok", "degraded"):
        node.status = "degraded" if causes else "ok"
        node.message = "; ".join(causes)


def _self_check_health(node: Node, c: _Counters, flags: Sequence[str]) -> None:
    """Count a frame's self-check failures and keep health's status on them: ``degraded``, with the failing
    checks in ``message``, while most recent frames fail one — the images do not match the model or the cameras
    (a wrong mesh, a wrong reference, cameras moved since calibration); measurements are withheld meanwhile."""
    failed = tuple(f for f in flags if f in c.by_check)
    for f in failed:
        c.by_check[f] += 1
    c.recent.append(failed)
    n_failed = sum(1 for fl in c.recent if fl)
    share = n_failed / SELF_CHECK_WINDOW
    if not c.checks_failing and share >= SELF_CHECK_DEGRADED:
        counts = {f: sum(f in fl for fl in c.recent) for f in c.by_check}
        reasons = ", ".join(f"{f} {n}" for f, n in counts.items() if n)
        c.checks_failing = (f"vision self-checks failed on {n_failed} of the last {SELF_CHECK_WINDOW} frame pairs "
                            f"({reasons}): the images do not match the model or the cameras — check the mesh, "
                            f"the camera calibration and the stored reference")
        node.log.warning("self_checks_failing", message=c.checks_failing)
    elif c.checks_failing and share < SELF_CHECK_RECOVERED:
        c.checks_failing = ""
        node.log.info("self_checks_passing", failed=n_failed, window=SELF_CHECK_WINDOW)
    _set_status(node, c)


def _keep_up_health(node: Node, c: _Counters, age_s: float, skipped: int, frame_interval_s: float,
                    proc_s: float) -> None:
    """Record a processed frame's age at publication and the frames skipped before it; health turns ``degraded``
    while vision falls behind the cameras (median age over :data:`KEEP_UP_WINDOW` frames above
    :data:`KEEP_UP_BEHIND_S`), its message saying how far and what to change."""
    c.recent_age_s.append(age_s)
    c.recent_skipped.append(skipped)
    if len(c.recent_age_s) < KEEP_UP_WINDOW:
        return
    age_p50 = float(np.median(c.recent_age_s))
    if age_p50 > KEEP_UP_BEHIND_S or (c.behind and age_p50 >= KEEP_UP_RECOVERED_S):
        was = c.behind
        used = KEEP_UP_WINDOW / (KEEP_UP_WINDOW + sum(c.recent_skipped))
        interval = f" at a {frame_interval_s * 1e3:.0f}-ms frame interval" if math.isfinite(frame_interval_s) else ""
        c.behind = (f"vision cannot keep up with the cameras: its measurements are {age_p50 * 1e3:.0f} ms old "
                    f"(median of the last {KEEP_UP_WINDOW}), {100 * used:.0f} % of the frames processed{interval}, "
                    f"processing {proc_s * 1e3:.0f} ms a frame pair — lower the camera rate or the image size, or "
                    f"give vision more CPU")
        if not was:
            node.log.warning("falling_behind", message=c.behind)
    elif c.behind:
        c.behind = ""
        node.log.info("keeping_up", age_ms_p50=round(age_p50 * 1e3, 1))
    _set_status(node, c)


def _process_and_publish(
    node: Node, pub: OutputPort, estimator: Any, t_s: float, t_ns: int, images: Sequence[Any], c: _Counters
) -> None:
    t0 = time.monotonic()
    if any(img is None for img in images):
        c.unreadable += 1
    m = estimator.process(t_s, images)
    proc_ms = (time.monotonic() - t0) * 1e3
    msg = measurement_message(m, t_ns, pub.seq, proc_ms)
    pub.put(msg)
    c.frames += 1
    c.published += 1
    c.withheld += 0 if msg.ok else 1
    c.proc_ms_last = proc_ms
    c.proc_ms_max = max(c.proc_ms_max, proc_ms)
    _self_check_health(node, c, m.flags)
    node.notes.update(
        frames=c.frames,
        withheld=c.withheld,
        **{f"withheld_{f}": n for f, n in c.by_check.items()},
        frames_skipped=c.skipped,
        frames_unreadable=c.unreadable,
        proc_ms_last=round(proc_ms, 2),
        proc_ms_max=round(c.proc_ms_max, 2),
    )


def _run_timed(
    node: Node, pub: OutputPort, estimator: Any, frames: Iterator[Frame], pacer: Pacer, settings: VisionServiceSettings
) -> None:
    """Deliver each frame at its capture time ``t_s`` (scenario seconds), skipping ahead when too far behind."""
    c = _Counters()
    max_lag_s = settings.max_lag_ms / 1e3
    pending: Frame | None = None
    max_gap_s = settings.catch_up_gap_ms / 1e3
    proc_s = 0.0  # running mean processing time of a frame pair (pacer clock, s)
    t_prev: float | None = None
    t_done: float | None = None  # capture time of the last frame processed
    jumping = False  # more than max_lag behind: skipping to the newest due frame
    expect: Callable[[float | None], None] | None = getattr(frames, "expect", None)
    skipped_before = 0  # frames skipped when the last processed one was published
    for frame in frames:
        if not node.running:
            return
        t_s, images = frame
        dt_s = math.inf if t_prev is None else t_s - t_prev
        t_prev = t_s
        # The first processed frame is a full detection (~0.2 s, more on a loaded machine) and the tracker
        # needs the frames after it: during acquisition the backlog is never jumped over, only strided.
        acquiring = 0 < c.frames < settings.acquire_frames
        lag_s = pacer.now_s() - t_s
        # Processing slower than the camera (1280×1024 at 100 Hz on two cores): working off every frame, the
        # backlog can only grow to max_lag and then jump max_lag of motion, which the tracker cannot bridge
        # (every frame then needs a re-acquisition, slower still, and arrives too late for fusion). Catch up
        # by striding instead: skip a due frame while the next one still keeps the gap since the last
        # processed frame within catch_up_gap_ms. Also while acquiring: working off its backlog frame by frame
        # (28 ms a pair live at 1280×1024 beside fusion) reached max_lag, and every jump after it needed a
        # re-acquisition, which put the next frame beyond max_lag again.
        striding = (proc_s > dt_s and lag_s > dt_s and t_done is not None and t_s + dt_s - t_done <= max_gap_s)
        # Beyond max_lag the measurement is of little use: jump to the newest due frame (skipping only back
        # under max_lag kept every measurement max_lag old, and the fused state that far behind).
        jumping = not acquiring and (lag_s > max_lag_s or (jumping and lag_s > dt_s))
        if jumping or striding:
            # behind: this frame is stale; keep it only as the newest candidate
            if pending is not None:
                c.skipped += 1
            pending = frame
            continue
        if pending is not None:
            c.skipped += 1  # a fresher frame exists: drop the stale one
            pending = None
        pacer.wait_until(t_s)
        if not node.running:
            return
        pair = _images(images)
        if expect is not None:  # a run directory's decoder: meanwhile decode only the frame a stride takes next
            expect(t_s + max_gap_s if proc_s > dt_s else None)
        t0_s = pacer.now_s()
        _process_and_publish(node, pub, estimator, t_s, pacer.t_ns(t_s), pair, c)
        proc_s += _PROC_MEAN_WEIGHT * (pacer.now_s() - t0_s - proc_s)
        t_done = t_s
        _keep_up_health(node, c, pacer.now_s() - t_s, c.skipped - skipped_before, dt_s, proc_s)
        skipped_before = c.skipped
        node.poll(0.0)  # health when due: behind the cameras, wait_until never waits (and health was silent)
    if pending is not None and node.running:
        t_s, images = pending
        _process_and_publish(node, pub, estimator, t_s, pacer.t_ns(t_s), _images(images), c)


def _images(item: Images | Callable[[], Images]) -> Images:
    return item() if callable(item) else item


def _run_camera(node: Node, pub: OutputPort, estimator: Any, settings: VisionServiceSettings) -> None:
    import cv2

    caps: list[Any] = []
    for dev in settings.devices:
        cap = cv2.VideoCapture(int(dev) if isinstance(dev, int) or str(dev).isdigit() else str(dev))
        if not cap.isOpened():
            for opened in caps:
                opened.release()
            raise RigInputError(f"camera device {dev!r}: cannot open (cv2.VideoCapture)")
        if settings.fps is not None:
            cap.set(cv2.CAP_PROP_FPS, float(settings.fps))
        caps.append(cap)
    c = _Counters()
    t_first_ns: int | None = None
    try:
        while node.running:
            # grab both first (close in time), then decode: the pair is stamped at the first grab
            t_ns = time.time_ns()
            grabbed = [cap.grab() for cap in caps]
            images: list[Any] = []
            for ok, cap in zip(grabbed, caps, strict=True):
                frame = cap.retrieve()[1] if ok else None
                if frame is not None and frame.ndim == 3:
                    frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                images.append(None if frame is None else np.ascontiguousarray(frame, dtype=np.uint8))
            if all(img is None for img in images):
                c.unreadable += 1
                node.poll(0.05)
                continue
            if t_first_ns is None:
                t_first_ns = t_ns
            _process_and_publish(node, pub, estimator, (t_ns - t_first_ns) / 1e9, t_ns, images, c)
            node.poll(0.0)
    finally:
        for cap in caps:
            cap.release()


def run_vision_service(
    node_settings: NodeSettings,
    settings: VisionServiceSettings,
    *,
    estimator: Any,
    frames: Iterator[Frame] | None,
) -> None:
    """Run the vision service until stopped / end of the frames. ``frames`` (run-dir, video) yields
    ``(t_s, [top, side])`` with ``t_s`` in scenario seconds (run-dir) or from the first frame (video)."""
    import cv2

    from services.nodes.imu import wait_for_sim_clock

    if settings.cv_threads > 0:
        cv2.setNumThreads(settings.cv_threads)
    with Node(node_settings) as node:
        pub = node.publish(node.topics.vision)
        node.notes.update(source=settings.source, method=str(getattr(estimator, "method", settings.method)))
        if settings.source == "camera":
            _run_camera(node, pub, estimator, settings)
            return
        assert frames is not None
        try:
            if isinstance(frames, RunDirFrames):
                frames.start()  # decode the first frames while waiting for the clock
            if settings.start_ns is not None:
                start_ns: int | None = settings.start_ns
            elif settings.clock == "sim" and settings.source == "run-dir":
                start_ns = wait_for_sim_clock(node, settings.clock_timeout_s)
            else:
                start_ns = time.time_ns() + round(settings.start_delay_s * 1e9)
            if start_ns is None:
                return
            node.notes["start_ns"] = start_ns
            _run_timed(node, pub, estimator, frames, Pacer(node, start_ns), settings)
        finally:
            if isinstance(frames, RunDirFrames):
                frames.close()
        if node.running:
            node.stop("end of frames")


def vision_inputs(rigfile: RigConfig, settings: VisionServiceSettings) -> tuple[Any, Any]:
    """(estimator, frame iterator or None) for the vision service from the rig file: its cameras, its model
    and its stored reference (``[reference]``), never its ``[scenario]``.

    With a reference, the estimator re-acquires its first frame pair (whenever the service starts: first start,
    late start, restart) against it and reports absolute attitude. Without one, ``reference_euler_deg`` must
    say where the model is in the first frame processed (a restarted service assumes that again)."""

    from services.io.frames import FrameSource, iter_video_frames
    from vision.pipeline import DEFAULT_METHOD, VisionSettings, make_estimator

    if rigfile.path is None:
        raise RigInputError("rig service vision needs --config RIG.toml (cameras and model)")
    cameras, model = rigfile.cameras, rigfile.model
    frames: Any = None
    if settings.source == "run-dir":
        run_dir = Path(settings.path) if settings.path else rigfile.path.parent
        if not (run_dir / "frames.csv").is_file():
            raise RigInputError(f"{run_dir}: no frames.csv (simulate it with `rig simulate ... --out {run_dir}`)")
        frames = RunDirFrames(run_dir, [c.name for c in cameras])
    elif settings.source == "video":
        frames = iter_video_frames([Path(v) for v in settings.videos], settings.fps, FrameSource())
    method = settings.method or DEFAULT_METHOD
    ref = settings.reference_euler_deg
    ref_dir = rigfile.reference_dir
    if ref_dir is not None and ref is None:
        from vision.reference import load_reference, referenced_estimator

        if method != "surface":
            raise RigInputError(f"{rigfile.where} [reference]: the stored reference needs method 'surface' "
                                f"(method {method!r} measures relative to its first frame: give "
                                f"[services.vision] reference_euler_deg instead)")
        reference = load_reference(ref_dir)
        reference.check_against(cameras, model, str(ref_dir))
        return referenced_estimator(cameras, model, reference), frames
    if ref is None:
        raise RigInputError(f"{rigfile.where}: the vision service needs a stored rig reference ([reference] "
                            f"path; `rig reference capture`) or [services.vision] reference_euler_deg (the "
                            f"model's attitude in the first frame it processes)")
    estimator = make_estimator(method, cameras, model, VisionSettings(reference_euler_deg=ref))
    return estimator, frames
