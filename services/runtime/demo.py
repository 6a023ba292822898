"""``rig demo``: the whole rig, simulated, on this machine, over zenoh, in real time.

1. Pre-render a simulated run directory with ``rig simulate`` (scenario ``paper-pitch``, 20 s, two cameras;
   cached in ``runs/demo`` and reused while the settings match).
2. Start a zenoh router (``tcp/127.0.0.1:7447``) and the services as child processes: ``fusion``, ``imu``
   (the live IMU simulator, paced at 400 Hz), ``vision`` (the run's frames delivered at their capture times
   and processed live by the vision pipeline) and, once they are up, ``sim`` (the scenario clock and truth).
3. Subscribe to everything: a live line (fused vs truth vs vision, rates and lags), and a recording.
4. At the end: the recording, CSVs, plots and a summary table (vision-only vs fused vs the paper's
   published error ranges, plus latency figures) in ``runs/demo/live-<UTC time>/``.

Every number comes from the messages the real services published; nothing is computed offline in their place.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Final

import numpy as np

from fusion.errors import RigInputError
from services.io.record import RecordedSample, Recorder, export_csv, fused_table, read_recording, vision_table
from services.runtime.messages import FusedAttitude, Health, PayloadError, VisionAttitude, decode, topics
from services.runtime.node import Logger, apply_process_priority
from services.runtime.stopflag import StopFlag
from services.runtime.supervisor import ChildSpec, Supervisor, rig_command
from services.runtime.zenoh_config import ZenohSettings

__all__ = ["PAPER_TABLE2", "DemoSettings", "run_demo"]

PAPER_TABLE2: Final = {
    "angle_deg": {"roll": (-0.0611, 0.0915), "pitch": (-3.2346, 1.0573), "yaw": (-0.0336, 0.0)},
    "rate_rad_s": {"roll": (-0.0036, 0.0034), "pitch": (-0.1134, 0.1117), "yaw": (-0.0118, 0.0043)},
}
"""Kasula et al., Table 2: error ranges [min, max] of the proposed vision method (paper-pitch experiment)."""

SERVICE_START_TIMEOUT_S: Final = 120.0
CLOCK_LEAD_S: Final = 1.5
"""The scenario starts this long after the sim service is launched (its start-up time)."""
LIVE_PERIOD_S: Final = 0.1
TAIL_S: Final = 1.0
"""Recording continues this long after the scenario's end (late vision, last fused)."""


@dataclass(frozen=True)
class DemoSettings:
    """What the demo simulates and where it writes."""

    scenario: str = "paper-pitch"
    duration_s: float = 20.0
    camera_rate_hz: float = 25.0
    imu_rate_hz: float = 400.0
    """The simulated IMU's rate (Hz): 400, as ``rig simulate``'s default. At 1 kHz the IMU → fusion → recorder path
    takes so much of a 2-core machine that vision (25 Hz at 640×512) falls behind: 444 of 500 frames skipped
    at 1 kHz against 13 at 400 Hz in one measurement."""
    imu_preset: str = "mpu6050"
    seed: int = 1
    width: int | None = 640
    height: int | None = 512
    """Camera images: 640×512 by default (1280×1024 takes ~3× longer to pre-render, ~620 MB on disk, and its
    PNG decoding plus vision processing at 25 Hz needs more than the one core this 2-core machine can spare
    next to the IMU, fusion and router; vision error at 640×512 is still < 0.1°)."""
    vision_nice: int = 5
    """Without real-time priority for the IMU → fusion path (see ``rt_priority``), the vision process runs at
    this niceness: it yields the CPU to that path (whose latency matters at the IMU rate) and absorbs a shortfall by
    skipping frames. With real-time priority available it runs at normal priority."""
    method: str | None = None
    run_dir: Path = Path("runs/demo")
    fresh: bool = False
    port: int = 7447
    rig: str = "demo"
    kill_imu_at_s: float | None = None
    """Kill the imu process at this scenario time (the supervisor restarts it): shows IMU-loss handling."""
    live: bool = True
    rt_priority: int | None = 10
    """Router, imu and fusion run SCHED_FIFO at this priority, vision 5 below it, when the user may (root or
    CAP_SYS_NICE; otherwise all run at normal priority, vision at ``vision_nice``): the IMU → fusion path
    then keeps its millisecond latency and vision its frame rate even when other work loads the machine.
    None: normal priority."""
    extra_simulate_args: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if not 1.0 <= self.duration_s <= 600.0:
            raise RigInputError(f"demo duration {self.duration_s!r} s: expected 1..600 s")
        if not 1.0 <= self.camera_rate_hz <= 200.0:
            raise RigInputError(f"demo camera rate {self.camera_rate_hz!r} Hz: expected 1..200 Hz")
        if not 50.0 <= self.imu_rate_hz <= 4000.0:
            raise RigInputError(f"demo IMU rate {self.imu_rate_hz!r} Hz: expected 50..4000 Hz")
        for name, v in (("width", self.width), ("height", self.height)):
            if v is not None and not 64 <= v <= 4096:
                raise RigInputError(f"demo image {name} {v!r} px: expected 64..4096")
        if not 1 <= self.port <= 65535:
            raise RigInputError(f"demo port {self.port!r}: expected 1..65535")
        topics(self.rig)

    def simulate_stamp(self) -> dict[str, Any]:
        """The settings that determine the pre-rendered run (compared to reuse it)."""
        return {
            "scenario": self.scenario,
            "duration_s": self.duration_s,
            "camera_rate_hz": self.camera_rate_hz,
            "imu_rate_hz": self.imu_rate_hz,
            "imu_preset": self.imu_preset,
            "seed": self.seed,
            "width": self.width,
            "height": self.height,
            "extra": list(self.extra_simulate_args),
        }


# ----------------------------------------------------------------------------------------------- run dir
def _prepare_run_dir(s: DemoSettings, log: Any) -> tuple[Path, float | None]:
    """The pre-rendered run directory and the time it took to render it now (None: reused)."""
    run = s.run_dir
    stamp_path = run / "demo-simulate.json"
    stamp = s.simulate_stamp()
    if (not s.fresh and (run / "frames.csv").is_file() and (run / "rig.toml").is_file() and stamp_path.is_file()
            and (run / "reference" / "reference.json").is_file()):  # a run from before the stored reference: redo
        try:
            if json.loads(stamp_path.read_text()) == stamp:
                log(f"rig demo: reusing the pre-rendered run in {run} (--fresh to render again)")
                return run, None
        except (OSError, json.JSONDecodeError):
            pass
    run.mkdir(parents=True, exist_ok=True)
    args = [
        "simulate", "--scenario", s.scenario, "--duration", f"{s.duration_s:g}", "--out", str(run),
        "--seed", str(s.seed), "--imu", s.imu_preset, "--camera-rate", f"{s.camera_rate_hz:g}",
        "--imu-rate", f"{s.imu_rate_hz:g}",
    ]  # fmt: skip
    if s.width is not None and s.height is not None:
        args += ["--width", str(s.width), "--height", str(s.height)]
    args += list(s.extra_simulate_args)
    log(f"rig demo: pre-rendering the simulated run (first run only): rig {' '.join(args)}")
    t0 = time.monotonic()
    rc = subprocess.call([*rig_command(), *args])
    if rc != 0:
        raise RigInputError(f"rig simulate failed (exit {rc}); see the messages above")
    stamp_path.write_text(json.dumps(stamp))
    return run, time.monotonic() - t0


def _may_raise_priority() -> bool:
    """Whether this process may use real-time scheduling (probed on a short-lived child, not on ourselves)."""
    try:
        rc = subprocess.call(
            [sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"],
            stderr=subprocess.DEVNULL,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return rc == 0


def _port_free(port: int) -> bool:
    """Nothing listens on 127.0.0.1:``port`` (a socket of a just-finished run in TIME_WAIT does not count)."""
    with socket.socket() as sock:
        sock.settimeout(1.0)
        if sock.connect_ex(("127.0.0.1", port)) == 0 and sock.getsockname()[1] != port:  # not connected to itself
            return False
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


# ----------------------------------------------------------------------------------------------- live state
class _Live:
    """What the demo process sees on the wire (zenoh callback thread writes, main thread reads)."""

    def __init__(self, recorder: Recorder, t: Any) -> None:
        self.lock = threading.Lock()
        self.recorder = recorder
        self.t = t
        self.samples: list[RecordedSample] = []
        self.last_fused: FusedAttitude | None = None
        self.last_vision: VisionAttitude | None = None
        self.health: dict[str, Health] = {}
        self.fused_lag_ms: list[float] = []
        self.vision_lag_ms: list[float] = []
        self.fused_count = 0
        self.vision_count = 0
        self.imu_lost_seen = False
        self.imu_rate_hz = DemoSettings.imu_rate_hz
        self.camera_rate_hz = 25.0

    def on_sample(self, sample: Any) -> None:
        arrival = time.time_ns()
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        with self.lock:
            self.samples.append(RecordedSample(key, arrival, payload))
            try:
                if key == self.t.fused:
                    f = decode(payload, FusedAttitude)
                    self.last_fused = f
                    self.fused_count += 1
                    self.fused_lag_ms.append((arrival - f.t_ns) / 1e6)
                    self.imu_lost_seen |= f.imu_lost
                elif key == self.t.vision:
                    v = decode(payload, VisionAttitude)
                    self.last_vision = v
                    self.vision_count += 1
                    self.vision_lag_ms.append((arrival - v.t_ns) / 1e6)
                elif "/health/" in key:
                    h = decode(payload, Health)
                    self.health[h.service] = h
            except PayloadError:
                pass


def _pct(x: list[float] | np.ndarray, q: float) -> float:
    a = np.asarray(x, dtype=np.float64)
    return float(np.percentile(a, q)) if a.size else math.nan


def _live_line(live: _Live, scenario: Any, start_ns: int, duration_s: float) -> str:
    with live.lock:
        f, v = live.last_fused, live.last_vision
        lag_f = live.fused_lag_ms[-200:]
        lag_v = live.vision_lag_ms[-25:]
    if f is None:
        return "waiting for fused attitude ..."
    t = (f.t_ns - start_ns) / 1e9
    truth = np.degrees(scenario.sample(np.array([t])).euler_rad[0])
    parts = [
        f"t {t:5.1f}/{duration_s:.0f} s",
        f"pitch truth {truth[1]:+7.2f}°",
        f"fused {f.pitch_deg:+7.2f}° ({f.pitch_deg - truth[1]:+6.3f})",
    ]
    if v is not None:
        tv = (v.t_ns - start_ns) / 1e9
        tv_truth = np.degrees(scenario.sample(np.array([tv])).euler_rad[0])
        parts.append(f"vision {v.pitch_deg:+7.2f}° ({v.pitch_deg - tv_truth[1]:+6.3f} @capture)")
    parts.append(f"lag fused {_pct(lag_f, 50):4.1f} ms vision {_pct(lag_v, 50):5.1f} ms")
    parts.append(f"mode {f.mode}{' IMU-LOST' if f.imu_lost else ''}")
    return " | ".join(parts)


def _wait_alive(session: Any, t: Any, names: list[str], timeout_s: float, stop: StopFlag) -> None:
    deadline = time.monotonic() + timeout_s
    missing = set(names)
    while missing and not stop.is_set():
        if time.monotonic() > deadline:
            raise RigInputError(f"demo: service(s) {', '.join(sorted(missing))} did not come up in {timeout_s:.0f} s")
        for reply in session.liveliness().get(t.alive("*"), timeout=1.0):
            if reply.ok is not None:
                missing.discard(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        if missing:
            time.sleep(0.2)


# ----------------------------------------------------------------------------------------------- analysis
def _held_vision(fused_msgs: list[tuple[int, FusedAttitude]], vision_msgs: list[tuple[int, VisionAttitude]],
                 t0_ns: int) -> Any:
    """Vision-only as a live subscriber holds it: at each fused sample, the newest usable vision measurement
    that had *arrived* by the time that fused sample arrived (rates: difference of the two newest)."""
    from fusion.formats import AttitudeTable

    vis = sorted([(a, m) for a, m in vision_msgs if m.ok], key=lambda x: x[0])
    if len(vis) < 3 or not fused_msgs:
        return None
    v_arr = np.array([a for a, _ in vis], dtype=np.int64)
    v_t = np.array([(m.t_ns - t0_ns) / 1e9 for _, m in vis])
    v_e = np.radians([[m.roll_deg, m.pitch_deg, m.yaw_deg] for _, m in vis])
    v_rate = np.zeros_like(v_e)
    v_rate[1:] = np.diff(np.unwrap(v_e, axis=0), axis=0) / np.maximum(np.diff(v_t), 1e-6)[:, None]
    f_sorted = sorted(fused_msgs, key=lambda x: x[1].t_ns)
    f_arr = np.array([a for a, _ in f_sorted], dtype=np.int64)
    f_t = np.array([(m.t_ns - t0_ns) / 1e9 for _, m in f_sorted])
    idx = np.searchsorted(v_arr, f_arr, side="right") - 1
    keep = idx >= 1
    if np.count_nonzero(keep) < 2:
        return None
    t = f_t[keep]
    uniq = np.concatenate([[True], np.diff(t) > 0])
    return AttitudeTable(t_s=t[uniq], euler_rad=v_e[idx[keep]][uniq], euler_rate_rad_s=v_rate[idx[keep]][uniq])


def _truth_table(scenario: Any, t_end_s: float) -> Any:
    from fusion.formats import AttitudeTable

    t = np.arange(0.0, t_end_s + 1e-9, 1e-3)
    st = scenario.sample(t)
    return AttitudeTable(t_s=t, euler_rad=st.euler_rad, euler_rate_rad_s=st.euler_rate_rad_s, q_eb=st.q_eb)


def _summary(live: _Live, scenario: Any, start_ns: int, duration_s: float, out: Path) -> dict[str, Any]:
    from fusion.metrics import align, attitude_errors
    from fusion.plots import plot_alignment

    fused_msgs: list[tuple[int, FusedAttitude]] = []
    vision_msgs: list[tuple[int, VisionAttitude]] = []
    for s in live.samples:
        try:
            if s.key == live.t.fused:
                fused_msgs.append((s.arrival_ns, decode(s.payload, FusedAttitude)))
            elif s.key == live.t.vision:
                vision_msgs.append((s.arrival_ns, decode(s.payload, VisionAttitude)))
        except PayloadError:
            continue
    truth = _truth_table(scenario, duration_s + 2.0)
    window = {"t_from_s": 0.5, "t_to_s": duration_s}  # skip the filter's first half second (initialisation)
    rows: dict[str, Any] = {}
    tables: dict[str, Any] = {}
    fused_live = [m for _, m in fused_msgs]  # everything the fused topic delivered (vision-only stretches too)
    if len(fused_live) > 10:
        tables["fused"] = fused_table(fused_live, start_ns)
    vis_ok = [m for _, m in vision_msgs if m.ok]
    if len(vis_ok) > 3:
        tables["vision"] = vision_table(vis_ok, start_ns)
    held = _held_vision(fused_msgs, vision_msgs, start_ns)
    if held is not None:
        tables["vision_held"] = held
    for name, table in tables.items():
        try:
            rows[name] = attitude_errors(truth, table, **window).to_dict()
        except RigInputError as exc:
            rows[name] = {"error": str(exc)}
    plots = {}
    for name in ("fused", "vision"):
        if name in tables:
            try:
                path = out / f"{name}_vs_truth.png"
                plot_alignment(align(truth, tables[name], **window), path, title=f"{name} (live) vs truth")
                plots[name] = str(path)
            except RigInputError:
                pass
    _plot_overview(out / "pitch_overview.png", truth, tables, duration_s)
    plots["overview"] = str(out / "pitch_overview.png")
    fused_lag = np.array([(a - m.t_ns) / 1e6 for a, m in fused_msgs if not m.imu_lost])
    vision_lag = np.array([(a - m.t_ns) / 1e6 for a, m in vision_msgs])
    proc = np.array([m.proc_ms for _, m in vision_msgs if m.proc_ms is not None])
    health = {k: asdict_health(h) for k, h in live.health.items()}
    fusion_h = live.health.get("fusion")
    imu_in = next((i for i in fusion_h.inputs if i.key.endswith("/imu/raw")), None) if fusion_h else None
    vis_h = live.health.get("vision")
    expected_fused = duration_s * float(live.imu_rate_hz)
    lags = {
        "fused_ms": {"p50": _pct(fused_lag, 50), "p99": _pct(fused_lag, 99), "max": _pct(fused_lag, 100)},
        "vision_ms": {"p50": _pct(vision_lag, 50), "p99": _pct(vision_lag, 99), "max": _pct(vision_lag, 100)},
        "vision_proc_ms": {"p50": _pct(proc, 50), "max": _pct(proc, 100)},
    }
    counts = {
        "fused_messages": len(fused_msgs),
        "vision_messages": len(vision_msgs),
        "vision_ok": len(vis_ok),
        "vision_frames_skipped": (vis_h.notes.get("frames_skipped") if vis_h else None),
        "imu_seq_gaps_at_fusion": imu_in.seq_gaps if imu_in else None,
        "imu_queue_drops_at_fusion": imu_in.queue_drops if imu_in else None,
        "imu_lost_events": (fusion_h.notes.get("imu_lost_events") if fusion_h else None),
        "fused_expected_approx": expected_fused,
    }
    rates = {"camera_hz": live.camera_rate_hz, "imu_hz": live.imu_rate_hz}
    return {
        "errors": rows, "lag": lags, "counts": counts, "plots": plots, "health": health, "paper": PAPER_TABLE2,
        "rates": rates,
    }


def asdict_health(h: Health) -> dict[str, Any]:
    import msgspec

    return msgspec.structs.asdict(h) | {"inputs": [msgspec.structs.asdict(i) for i in h.inputs]}


def _plot_overview(path: Path, truth: Any, tables: Mapping[str, Any], duration_s: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    keep = truth.t_s <= duration_s
    axes[0].plot(truth.t_s[keep], np.degrees(truth.euler_rad[keep, 1]), "k-", lw=1.0, label="truth")
    styles = {"vision": ("o", "tab:orange", "vision (capture time)"), "fused": ("-", "tab:blue", "fused (live)"),
              "vision_held": ("-", "tab:red", "vision held (live)")}  # fmt: skip
    for name, (style, color, label) in styles.items():
        if name not in tables:
            continue
        tab = tables[name]
        ms = 2 if style == "o" else None
        sel = tab.t_s <= duration_s  # the scenario; the recording's tail (after the last frame) is not plotted
        t_s, pitch = tab.t_s[sel], tab.euler_rad[sel, 1]
        axes[0].plot(t_s, np.degrees(pitch), style, color=color, ms=ms, lw=0.8, label=label)
        tr = np.interp(t_s, truth.t_s, np.unwrap(truth.euler_rad[:, 1]))
        axes[1].plot(t_s, np.degrees(pitch - tr), style, color=color, ms=ms, lw=0.8, label=label)
    axes[0].set_ylabel("pitch (deg)")
    axes[1].set_ylabel("pitch error (deg)")
    axes[1].set_xlabel("scenario time (s)")
    axes[0].legend(loc="upper right")
    axes[1].legend(loc="upper right")
    axes[0].set_title("rig demo: paper-pitch over zenoh — truth, live vision, live fused")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _total_rms(row: Mapping[str, Any] | None) -> float:
    """Root-sum-square of the roll, pitch and yaw RMS errors (deg), NaN without data."""
    if not row or "error" in row:
        return math.nan
    a = row["angle_deg"]
    return float(math.sqrt(sum(float(a[k]["rms"]) ** 2 for k in ("roll", "pitch", "yaw"))))


def _verdict(summary: Mapping[str, Any]) -> list[str]:
    err = summary["errors"]
    fused, held, capt = (_total_rms(err.get(k)) for k in ("fused", "vision_held", "vision"))
    if not math.isfinite(fused) or not math.isfinite(held):
        return ["verdict  not enough data for a comparison"]
    ratio = held / fused if fused > 0 else math.inf
    line = (
        f"verdict  attitude error (RSS of roll/pitch/yaw RMS): fused {fused:.4f}° vs vision-only live {held:.4f}°"
        f" -> fused error {'BELOW' if fused < held else 'NOT below'} vision-only ({ratio:.0f}x lower)"
    )
    out = [line]
    if math.isfinite(capt):
        out.append(
            f"         (vision at its own capture times, known only after its lag: {capt:.4f}°; the fused output"
            " has that accuracy at every IMU sample, without the lag)"
            if fused <= 1.5 * capt
            else f"         (vision at its own capture times, known only after its lag: {capt:.4f}°)"
        )
    return out


def format_summary(summary: Mapping[str, Any], duration_s: float) -> str:
    """The summary table as text (also written to summary.txt)."""
    lines = []
    rates = summary.get("rates", {"camera_hz": DemoSettings.camera_rate_hz, "imu_hz": DemoSettings.imu_rate_hz})
    names = {
        "vision": f"vision only, at capture times ({rates['camera_hz']:g} Hz)",
        "vision_held": f"vision only, live (newest received, at {rates['imu_hz']:g} Hz)",
        "fused": "fused EKF, live (every IMU sample)",
    }
    head = f"{'estimate':<47}{'roll RMS':>9}{'pitch RMS':>10}{'pitch max':>10}{'pitch range [min, max]':>26}"
    head += f"{'yaw RMS':>9}{'q-rate RMS':>11}{'q-rate range':>20}"
    lines += [f"angle errors in degrees, pitch-rate (dθ/dt) errors in rad/s, t = 0.5 … {duration_s:.0f} s", head]
    for key in ("vision", "vision_held", "fused"):
        r = summary["errors"].get(key)
        if r is None or "error" in r:
            lines.append(f"{names[key]:<47}  (no data{': ' + r['error'] if r else ''})")
            continue
        a, rr = r["angle_deg"], r["rate_rad_s"]
        lines.append(
            f"{names[key]:<47}{a['roll']['rms']:>9.4f}{a['pitch']['rms']:>10.4f}{a['pitch']['max_abs']:>10.4f}"
            f"{'[' + format(a['pitch']['min'], '+.4f') + ', ' + format(a['pitch']['max'], '+.4f') + ']':>26}"
            f"{a['yaw']['rms']:>9.4f}{rr['pitch']['rms']:>11.4f}"
            f"{'[' + format(rr['pitch']['min'], '+.3f') + ', ' + format(rr['pitch']['max'], '+.3f') + ']':>20}"
        )
    p = summary["paper"]
    rng = p["angle_deg"]["pitch"]
    rrng = p["rate_rad_s"]["pitch"]
    lines.append(
        f"{'paper Table 2 (proposed vision method)':<47}{'-':>9}{'-':>10}{max(abs(rng[0]), abs(rng[1])):>10.4f}"
        f"{'[' + format(rng[0], '+.4f') + ', ' + format(rng[1], '+.4f') + ']':>26}{'-':>9}{'-':>11}"
        f"{'[' + format(rrng[0], '+.3f') + ', ' + format(rrng[1], '+.3f') + ']':>20}"
    )
    lag, c = summary["lag"], summary["counts"]
    lines.append("")
    lines.extend(_verdict(summary))
    fl, vl, pl = lag["fused_ms"], lag["vision_ms"], lag["vision_proc_ms"]
    lines.append(
        f"lag  fused (estimate time -> fused received): p50 {fl['p50']:.2f} ms, p99 {fl['p99']:.2f} ms,"
        f" max {fl['max']:.1f} ms"
    )
    lines.append(
        f"     vision (capture -> attitude received): p50 {vl['p50']:.1f} ms, p99 {vl['p99']:.1f} ms,"
        f" max {vl['max']:.1f} ms; processing p50 {pl['p50']:.1f} ms, max {pl['max']:.1f} ms"
    )
    lines.append(
        f"keep-up  fused messages {c['fused_messages']} (~{c['fused_expected_approx']:.0f} expected), "
        f"IMU sequence gaps at fusion {c['imu_seq_gaps_at_fusion']}, queue drops {c['imu_queue_drops_at_fusion']}; "
        f"vision {c['vision_messages']} measurements ({c['vision_ok']} usable), frames skipped to keep up "
        f"{c['vision_frames_skipped']}; IMU-loss events {c['imu_lost_events']}"
    )
    tm = summary.get("timing")
    if tm:
        pre = "reused" if tm["prerender_s"] is None else f"{tm['prerender_s']:.1f} s (first run)"
        lines.append(
            f"time  scenario {tm['scenario_s']:g} s ran live in {tm['live_wall_s']:.1f} s wall"
            f" (incl. start lead and tail); cameras {tm['camera']}; pre-render {pre}"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- main
def run_demo(s: DemoSettings, *, log: Any = None) -> dict[str, Any]:
    """Run the demo; returns the summary (also written to the run's live directory)."""
    import zenoh

    from services.rigfile import load_rig

    def _log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    log = log or _log
    if not _port_free(s.port):
        raise RigInputError(
            f"demo: tcp/127.0.0.1:{s.port} is in use (a router or another demo running?); use --port N"
        )
    run, render_s = _prepare_run_dir(s, log)
    scenario = load_rig(run / "rig.toml").scenario
    if scenario is None:
        raise RigInputError(f"{run / 'rig.toml'}: no [scenario] table")
    out = run / time.strftime("live-%Y%m%dT%H%M%SZ", time.gmtime())
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{s.port}"
    t = topics(s.rig)
    common = ["--connect", endpoint, "--rig", s.rig, "--config", str(run / "rig.toml")]
    vision_args = ["service", "vision", *common, "--source", "run-dir", "--path", str(run)]
    if s.method:
        vision_args += ["--method", s.method]
    rt_ok = s.rt_priority is not None and _may_raise_priority()
    rt_env = {"RIG_RT_PRIORITY": str(s.rt_priority)} if rt_ok else None
    # vision: real-time too, below the IMU → fusion path (a frame-to-frame tracker loses lock when frames are
    # skipped, so vision must not be starved by other work either); nice 5 without real-time scheduling
    vision_env = {"RIG_NICE": str(s.vision_nice)}
    if rt_ok and s.rt_priority is not None:
        vision_env = {"RIG_RT_PRIORITY": str(max(1, s.rt_priority - 5))}
    specs = [
        ChildSpec("router", ("router", "--listen", endpoint, "--rig", s.rig), env=rt_env),
        ChildSpec("fusion", ("service", "fusion", *common, "--imu-preset", s.imu_preset), env=rt_env),
        ChildSpec("imu", ("service", "imu", *common, "--source", "sim"), env=rt_env),
        ChildSpec("vision", tuple(vision_args), restart=False, env=vision_env),
        ChildSpec("sim", ("service", "sim", *common), restart=False),
    ]
    logs = open(out / "services.log", "ab")  # noqa: SIM115  (children's stderr; closed below)
    env = dict(os.environ, RIG_LOG_FORMAT="kv")
    sup = Supervisor(
        specs, backoff_s=0.5, backoff_max_s=2.0, env=env, stderr=logs, stdout=subprocess.DEVNULL,
        log=Logger("demo", quiet=True),  # warnings only (a crashed child); the rest is in services.log
    )
    stop = StopFlag()
    old = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(_sig: int, _frame: FrameType | None) -> None:
            stop.set()

        for sig in (signal.SIGINT.value, signal.SIGTERM.value):
            old[sig] = signal.signal(sig, on_signal)
    summary: dict[str, Any] = {}
    recorder = Recorder(out / "recording.jsonl", f"rig/{s.rig}/**", time.time_ns())
    live = _Live(recorder, t)
    live.imu_rate_hz, live.camera_rate_hz = s.imu_rate_hz, s.camera_rate_hz
    start_ns = 0
    live_wall_s = math.nan
    try:
        sup.start(["router", "fusion", "imu", "vision"])
        log(f"rig demo: services starting (logs: {out / 'services.log'}) ...")
        session = None
        deadline = time.monotonic() + 30.0
        while session is None and not stop.is_set():
            try:
                if rt_ok and s.rt_priority is not None:
                    # this process measures the lags: it must not be starved either (by vision, say)
                    apply_process_priority(Logger("demo", quiet=True), rt_priority=s.rt_priority)
                session = zenoh.open(ZenohSettings(connect=(endpoint,)).to_config())
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise RigInputError("demo: the zenoh router did not start") from None
                time.sleep(0.2)
        if session is None:
            raise RigInputError("demo: interrupted")
        with session:
            session.declare_subscriber(f"rig/{s.rig}/**", live.on_sample)
            _wait_alive(session, t, ["fusion", "imu", "vision"], SERVICE_START_TIMEOUT_S, stop)
            start_ns = time.time_ns() + int(CLOCK_LEAD_S * 1e9)
            sup.child("sim").spec = ChildSpec(
                "sim",
                ("service", "sim", *common, "--start-ns", str(start_ns), "--duration", f"{s.duration_s + TAIL_S:g}"),
                restart=False,
            )
            sup.start(["sim"])
            live_t0 = time.monotonic()
            log(f"rig demo: scenario {scenario.name} for {s.duration_s:g} s, live (fused vs truth vs vision):")
            killed = False
            last_line_mono = 0.0
            end_mono = time.monotonic() + CLOCK_LEAD_S + s.duration_s + TAIL_S + 0.5
            while not stop.is_set() and not sup.stop_event.is_set() and time.monotonic() < end_mono:
                time.sleep(LIVE_PERIOD_S)
                sup.check()
                now_s = (time.time_ns() - start_ns) / 1e9
                if s.kill_imu_at_s is not None and not killed and now_s >= s.kill_imu_at_s:
                    sup.kill_child("imu")
                    killed = True
                tty = sys.stderr.isatty()
                if s.live and (tty or time.monotonic() - last_line_mono >= 1.0):  # 10 Hz in place, else 1 Hz
                    last_line_mono = time.monotonic()
                    line = _live_line(live, scenario, start_ns, s.duration_s)
                    sys.stderr.write("\r\x1b[2K" + line[:240] if tty else line + "\n")
                    sys.stderr.flush()
            if sup.exit_code:
                raise RigInputError("rig demo: a service exited with a configuration error (its message is above)")
            live_wall_s = time.monotonic() - live_t0
            if rt_ok:  # the analysis below is not real-time work
                with contextlib.suppress(OSError):
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            if s.live and sys.stderr.isatty():
                sys.stderr.write("\n")
            time.sleep(0.3)
    finally:
        sup.stop()
        # written after the run: no file I/O on the receiving thread (a write stalled by the kernel's dirty-page
        # throttling would delay every later sample and show up as lag)
        with live.lock:
            for smp in live.samples:
                recorder.write(smp.key, smp.payload, smp.arrival_ns)
        recorder.close()
        logs.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if stop.is_set():
        log("rig demo: interrupted; summarising what was recorded")
    if not live.samples:
        raise RigInputError("demo: nothing was received from the services (see services.log)")
    samples = list(read_recording(out / "recording.jsonl"))
    from services.io.mcap_record import run_images, write_mcap

    frames = run_images(run, start_ns, 5.0) if start_ns and (run / "frames.csv").is_file() else ()
    write_mcap(out / "recording.mcap", s.rig, samples, images=frames)
    export_csv(samples, out, t0_ns=start_ns)
    summary = _summary(live, scenario, start_ns, s.duration_s, out)
    summary["run_dir"] = str(run)
    summary["timing"] = {
        "prerender_s": render_s,
        "scenario_s": s.duration_s,
        "live_wall_s": live_wall_s,
        "camera": f"{s.width or 1280}x{s.height or 1024} at {s.camera_rate_hz:g} Hz",
    }
    summary["out_dir"] = str(out)
    summary["settings"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    text = format_summary(summary, s.duration_s)
    (out / "summary.txt").write_text(text + "\n")
    print(text)
    print(f"\nrecording, CSVs, plots and summary in {out}")
    return summary
