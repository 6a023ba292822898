"""MCAP size and the cost of recording: bytes per second of a demo's ``recording.mcap``, and the fused latency
(arrival − sensor time at the demo's own subscriber) before, during and after a live ``rig record OUT.mcap``
process in the same run.

    .venv/bin/python bench/recording.py [--duration 30] [--width 640 --height 512] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repository's packages before this folder (bench/fusion.py is not `fusion`)
RIG = [sys.executable, "-c", "from services.cli import main; main()"]


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=512)
    ap.add_argument("--port", type=int, default=17447 + os.getpid() % 1000)
    ap.add_argument("--out", type=Path, default=Path("runs/bench-recording"))
    a = ap.parse_args()
    import zenoh

    from services.io.mcap_record import read_samples
    from services.runtime.zenoh_config import ZenohSettings

    a.out.mkdir(parents=True, exist_ok=True)
    run_dir = a.out / "run"
    demo = subprocess.Popen(
        [*RIG, "demo", "--duration", str(a.duration), "--width", str(a.width), "--height", str(a.height),
         "--port", str(a.port), "--run-dir", str(run_dir), "--no-live"],
        cwd=ROOT, stdout=open(a.out / "demo.out", "w"), stderr=subprocess.STDOUT,  # noqa: SIM115
    )
    endpoint = f"tcp/127.0.0.1:{a.port}"
    first = threading.Event()
    session = None
    while session is None and demo.poll() is None:
        try:
            session = zenoh.open(ZenohSettings(connect=(endpoint,)).to_config())
        except zenoh.ZError:
            time.sleep(0.5)
    assert session is not None, "demo ended before its router was up"
    session.declare_subscriber("rig/demo/attitude/fused", lambda _s: first.set())
    first.wait(600)
    t_fused0 = time.time_ns()
    time.sleep(a.duration / 3)
    live_mcap = a.out / "live.mcap"
    rec = subprocess.Popen([*RIG, "record", str(live_mcap), "--connect", endpoint, "--rig", "demo"], cwd=ROOT,
                           stderr=open(a.out / "record.log", "w"))  # noqa: SIM115
    rec_on = time.time_ns()
    time.sleep(a.duration / 3)
    rec.send_signal(signal.SIGTERM)
    rec.wait(30)
    rec_off = time.time_ns()
    session.close()
    demo.wait()
    live_dirs = sorted(run_dir.glob("live-*"))
    demo_mcap = live_dirs[-1] / "recording.mcap"
    samples = list(read_samples(demo_mcap))
    fused = [(s.arrival_ns, json.loads(s.payload)["t_ns"]) for s in samples if s.key.endswith("attitude/fused")]
    arr = np.array([x[0] for x in fused], dtype=np.int64)
    lag_ms = (arr - np.array([x[1] for x in fused], dtype=np.int64)) / 1e6
    span_s = (samples[-1].arrival_ns - samples[0].arrival_ns) / 1e9
    live_span_s = (rec_off - rec_on) / 1e9
    windows = {
        "before rig record": (arr >= t_fused0) & (arr < rec_on),
        "during rig record": (arr >= rec_on + 500_000_000) & (arr < rec_off),  # its start-up excluded
        "after rig record": arr >= rec_off,
    }
    by_key: dict[str, int] = {}
    for s in samples:
        k = s.key.split("/", 2)[2]
        by_key[k] = by_key.get(k, 0) + len(s.payload)
    report = {
        "demo": f"{a.duration:g} s paper-pitch, {a.width}x{a.height}",
        "demo_recording_mcap_bytes": demo_mcap.stat().st_size,
        "demo_recording_span_s": span_s,
        "demo_mcap_bytes_per_s": demo_mcap.stat().st_size / span_s,
        "demo_mcap_note": "includes 5 Hz PNG frames of both cameras and the model mesh once",
        "jsonl_bytes_per_s": (live_dirs[-1] / "recording.jsonl").stat().st_size / span_s,
        "live_record_mcap_bytes_per_s": live_mcap.stat().st_size / live_span_s,
        "payload_bytes_per_s_by_key": {k: v / span_s for k, v in sorted(by_key.items())},
        "fused_latency_ms": {
            name: {"n": int(m.sum()), "p50": _pct(lag_ms[m], 50), "p99": _pct(lag_ms[m], 99),
                   "max": float(lag_ms[m].max())}
            for name, m in windows.items() if m.any()
        },
    }
    (a.out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
