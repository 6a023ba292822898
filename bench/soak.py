"""Soak bench: a 1 kHz IMU and 25 Hz vision through `rig up` for N minutes (default 10).

Runs ``rig up`` (router, sim, imu at 1 kHz, fusion; ``--secure``: the router with TLS, user/password and the
access policy of ``rig certs init``) as a child process. This process subscribes to the fused attitude, truth
and health, and publishes the vision stream (identity ``vision`` when secured): truth attitude of each 25 Hz
frame time plus 0.1° noise, stamped at that capture time — the real vision service would need rendered frames
for the whole soak, so its measurements stand in for it here.

Reports:
- sequence gaps: fused messages at this subscriber, IMU samples at fusion (its input health), truth here;
- latency of the fused attitude: arrival here − the IMU sample time it belongs to (p50 / p99 / max, ms;
  the first WARMUP_S skipped);
- fused − truth pitch/roll/yaw error (median, p99, degrees), a sanity check that the filter kept working;
- RSS of every process (rig up, router, each service, this bench) after warm-up and at the end, MB.

    .venv/bin/python bench/soak.py                    # 10 minutes
    .venv/bin/python bench/soak.py --minutes 1.5 --secure --json
"""

from __future__ import annotations

import argparse
import bisect
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from latency import free_port  # bench/latency.py (this script's folder is on sys.path)

from fusion.conventions import quaternion_from_euler
from fusion.motion import make_scenario
from services.cli.net import with_identity
from services.runtime.certs import init_certs
from services.runtime.messages import VisionAttitude, encode
from services.runtime.supervisor import rig_command
from services.runtime.zenoh_config import ZenohSettings

RIG = "soak"
IMU_RATE_HZ = 1000.0
VISION_RATE_HZ = 25.0
VISION_NOISE_DEG = 0.1
WARMUP_S = 10.0
"""Statistics and the first RSS reading start this long after the first fused message."""
STARTUP_TIMEOUT_S = 90.0


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else math.nan


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--secure", action="store_true", help="TLS + user/password + access policy")
    ap.add_argument("--json", action="store_true", help="also print one JSON line")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="rig-soak-"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    doc: dict[str, Any] = {
        "rig": {"name": RIG},
        "scenario": make_scenario("rig-3dof").to_dict(),
        "imu": {"preset": "mpu6050", "rate_hz": IMU_RATE_HZ},
        "zenoh": {"connect": [endpoint]},
        # the rig's service list includes vision (the router's access policy lets it publish); `rig up` starts the
        # others, this bench is the vision publisher
        "services": {"run": ["sim", "imu", "vision", "fusion"]},
    }
    certs = tmp / "certs"
    if args.secure:
        init_certs(certs, router_hosts=("127.0.0.1",))
        doc["zenoh"]["security"] = {"certs": "certs"}
    rigfile = tmp / "rig.toml"
    rigfile.write_text(tomli_w.dumps(doc))
    log_path = tmp / "up.log"
    up = subprocess.Popen([*rig_command(), "up", "--config", str(rigfile), "--keep-running",
                           "--only", "sim", "--only", "imu", "--only", "fusion"],
                          stdout=subprocess.DEVNULL, stderr=open(log_path, "wb"),  # noqa: SIM115
                          env={**os.environ, "PYTHONUNBUFFERED": "1", "RIG_IDENTITY": ""})

    zs = ZenohSettings(connect=(endpoint,))
    if args.secure:
        sub_conf = with_identity(zs, "viewer", certs, "viewer").to_config(rig=RIG)
        pub_conf = with_identity(zs, "vision", certs, "vision").to_config(rig=RIG)
    else:
        sub_conf, pub_conf = zs.to_config(), zs.to_config()

    lock = threading.Lock()
    fused: list[tuple[int, int, int, float, float, float]] = []  # arrival_ns, t_ns, seq, roll, pitch, yaw
    truth_t: list[int] = []
    truth_att: dict[int, tuple[float, float, float]] = {}
    truth_seq: list[int] = []
    health: dict[str, dict[str, Any]] = {}
    rng = np.random.default_rng(7)
    vision_state = {"next_ns": 0, "seq": 0}
    period_ns = round(1e9 / VISION_RATE_HZ)

    def session_open(conf: zenoh.Config) -> zenoh.Session:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            try:
                return zenoh.open(conf)
            except zenoh.ZError:
                if time.monotonic() > deadline or up.poll() is not None:
                    raise
                time.sleep(0.5)

    pub_session = session_open(pub_conf)
    vision_pub = pub_session.declare_publisher(f"rig/{RIG}/vision/attitude")

    def on_fused(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        m = json.loads(sample.payload.to_bytes())
        with lock:
            fused.append((now, m["t_ns"], m["seq"], m["roll_deg"], m["pitch_deg"], m["yaw_deg"]))

    def on_truth(sample: zenoh.Sample) -> None:
        m = json.loads(sample.payload.to_bytes())
        t = m["t_ns"]
        with lock:
            truth_t.append(t)
            truth_seq.append(m["seq"])
            truth_att[t] = (m["roll_deg"], m["pitch_deg"], m["yaw_deg"])
        if t >= vision_state["next_ns"]:  # a camera frame at this truth time
            vision_state["next_ns"] = t + period_ns
            r, p, y = (a + float(rng.normal(0.0, VISION_NOISE_DEG)) for a in (m["roll_deg"], m["pitch_deg"],
                                                                            m["yaw_deg"]))
            q = quaternion_from_euler([math.radians(r), math.radians(p), math.radians(y)])
            vision_pub.put(encode(VisionAttitude(
                t_ns=t, seq=vision_state["seq"], roll_deg=r, pitch_deg=p, yaw_deg=y, roll_sigma_deg=VISION_NOISE_DEG,
                pitch_sigma_deg=VISION_NOISE_DEG, yaw_sigma_deg=VISION_NOISE_DEG, qw=float(q[0]), qx=float(q[1]),
                qy=float(q[2]), qz=float(q[3]))))
            vision_state["seq"] += 1

    def on_health(sample: zenoh.Sample) -> None:
        m = json.loads(sample.payload.to_bytes())
        with lock:
            health[m["service"]] = m

    def pids() -> dict[str, int]:
        out = {"rig up": up.pid, "bench": os.getpid()}
        for line in log_path.read_text(errors="replace").splitlines():
            if "event=spawned" in line:
                out[line.split("child=")[1].split()[0]] = int(line.split("pid=")[1].split()[0])
        return out

    rc = 0
    with session_open(sub_conf) as sub:
        sub.declare_subscriber(f"rig/{RIG}/attitude/fused", on_fused)
        sub.declare_subscriber(f"rig/{RIG}/truth", on_truth)
        sub.declare_subscriber(f"rig/{RIG}/health/*", on_health)
        t_wait = time.monotonic()
        while not fused:
            if up.poll() is not None or time.monotonic() - t_wait > STARTUP_TIMEOUT_S:
                print(log_path.read_text()[-3000:], file=sys.stderr)
                return 1
            time.sleep(0.1)
        time.sleep(WARMUP_S)
        with lock:
            i0 = len(fused)
            t0_ns = fused[-1][1]
        rss_start = {name: _rss_mb(pid) for name, pid in pids().items()}
        cpu_start = os.times()
        t_end = time.monotonic() + args.minutes * 60.0
        while time.monotonic() < t_end and up.poll() is None:
            time.sleep(1.0)
        rss_end = {name: _rss_mb(pid) for name, pid in pids().items()}
        with lock:
            steady = fused[i0:]
            t_truth, truth_copy, tseq = list(truth_t), dict(truth_att), list(truth_seq)
            fusion_health = health.get("fusion", {})
        up_alive = up.poll() is None
        state = [json.loads(r.ok.payload.to_bytes()) for r in sub.get(f"rig/{RIG}/fusion/state", timeout=5.0)
                 if r.ok is not None]
        counters = state[0].get("counters", {}) if state else {}
    pub_session.close()  # type: ignore[no-untyped-call]
    up.send_signal(signal.SIGINT)
    try:
        up_rc = up.wait(20)
    except subprocess.TimeoutExpired:
        up.kill()
        up_rc = up.wait()

    seqs = [s for _, _, s, *_ in steady]
    fused_gaps = sum(max(0, b - a - 1) for a, b in itertools.pairwise(seqs))
    tseq_after = [s for t, s in zip(t_truth, tseq, strict=False) if t >= t0_ns]
    truth_gaps = sum(max(0, b - a - 1) for a, b in itertools.pairwise(tseq_after))
    imu_in = [i for i in fusion_health.get("inputs", []) if i["key"].endswith("/imu/raw")]
    imu_gaps = imu_in[0]["seq_gaps"] if imu_in else None
    imu_drops = imu_in[0]["queue_drops"] if imu_in else None
    lat_ms = [(a - t) / 1e6 for a, t, *_ in steady]
    errs: dict[str, list[float]] = {"roll": [], "pitch": [], "yaw": []}
    for _, t, _, r, p, y in steady[:: max(1, len(steady) // 20000)]:
        k = bisect.bisect_left(t_truth, t)
        near = [t_truth[j] for j in (k - 1, k) if 0 <= j < len(t_truth)]
        if not near:
            continue
        tt = min(near, key=lambda x: abs(x - t))
        if abs(tt - t) > 10_000_000:
            continue
        tr = truth_copy[tt]
        errs["roll"].append(abs(r - tr[0]))
        errs["pitch"].append(abs(p - tr[1]))
        errs["yaw"].append(abs((y - tr[2] + 180.0) % 360.0 - 180.0))
    span_s = (steady[-1][1] - steady[0][1]) / 1e9 if len(steady) > 1 else 0.0
    report = {
        "minutes": args.minutes, "secure": args.secure, "fused_messages": len(steady),
        "fused_rate_hz": round(len(steady) / span_s, 1) if span_s else None,
        "fused_seq_gaps": fused_gaps, "imu_seq_gaps_at_fusion": imu_gaps, "imu_queue_drops_at_fusion": imu_drops,
        "truth_seq_gaps": truth_gaps,
        "latency_ms": {"p50": round(_pct(lat_ms, 50), 3), "p99": round(_pct(lat_ms, 99), 3),
                       "max": round(max(lat_ms), 3) if lat_ms else None},
        "error_deg": {ax: {"median": round(_pct(v, 50), 3), "p99": round(_pct(v, 99), 3)} for ax, v in errs.items()},
        "rss_mb": {name: {"start": None if rss_start.get(name) is None else round(rss_start[name] or 0, 1),
                          "end": None if rss_end.get(name) is None else round(rss_end[name] or 0, 1)}
                   for name in rss_end},
        "fusion_counters": {k: counters.get(k) for k in ("vision_used", "vision_rejected", "vision_too_old",
                                                          "vision_withheld", "imu_lost_events", "resets")},
        "bench_cpu_s": round(sum(os.times()[:2]) - sum(cpu_start[:2]), 1),
        "rig_up_alive_to_the_end": up_alive, "rig_up_rc": up_rc,
    }
    print(f"soak {args.minutes:g} min{' (secure)' if args.secure else ''}: {len(steady)} fused messages "
          f"({report['fused_rate_hz']} Hz); seq gaps fused={fused_gaps} imu@fusion={imu_gaps} truth={truth_gaps}")
    lat = report["latency_ms"]
    print(f"  latency IMU sample → fused here: p50 {lat['p50']} ms, p99 {lat['p99']} ms, max {lat['max']} ms")
    print("  |fused − truth|: " + ", ".join(f"{ax} median {v['median']}° p99 {v['p99']}°"
                                           for ax, v in report["error_deg"].items()))
    print("  RSS MB start → end: " + ", ".join(f"{n} {v['start']} → {v['end']}" for n, v in report["rss_mb"].items()))
    print(f"  fusion counters: {report['fusion_counters']}")
    if args.json:
        print(json.dumps(report))
    if fused_gaps or imu_gaps or not up_alive:
        rc = 1
    return rc


if __name__ == "__main__":
    sys.exit(main())
