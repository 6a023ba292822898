"""Latency bench: IMU publish → fused publish through the real fusion service, on loopback.

Starts a zenoh router and ``rig service fusion`` as child processes, then publishes ``ImuSample`` messages
at ``--rate`` Hz (default 1 kHz) for ``--duration`` s (default 60) from this process — a level, slowly
pitching rig with gravity and gyro noise, plus a 25 Hz vision attitude stream so that the filter does its
full work (late vision updates rewind and replay the IMU history). Each IMU sample is stamped with its publish
time (``t_ns`` = wall clock), and each fused message carries its IMU sample's ``t_ns``, so
``latency = fused arrival − IMU publish`` (publish → fusion → fused publish → delivery to this subscriber).

Prints: samples published / fused received, sequence gaps (fused seq, and IMU seq as counted by the fusion
service's health), median / p90 / p99 / max latency, and PASS/FAIL against the targets
(zero gaps, median ≤ 2 ms, p99 ≤ 10 ms). ``--json`` adds a machine-readable line.

    .venv/bin/python bench/latency.py                 # the full 60 s run
    .venv/bin/python bench/latency.py --duration 10   # smoke
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.conventions import quaternion_from_euler
from services.runtime.messages import FusedAttitude, Health, ImuSample, VisionAttitude, decode, encode, topics
from services.runtime.node import Logger, apply_process_priority
from services.runtime.supervisor import rig_command
from services.runtime.zenoh_config import ZenohSettings

TARGET_MEDIAN_MS = 2.0
TARGET_P99_MS = 10.0
WARMUP_S = 1.5
"""Fused output starts once the filter is initialised (~0.5 s); latency statistics skip the first seconds."""
VISION_RATE_HZ = 25.0
VISION_DELAY_S = 0.03
"""Vision measurements are published this late (capture time in the past), like a real camera pipeline."""
PITCH_AMPLITUDE_RAD = math.radians(5.0)
PITCH_FREQ_HZ = 0.5
GYRO_NOISE_RAD_S = 0.002
ACCEL_NOISE_M_S2 = 0.02


def free_port() -> int:
    """A free TCP port in a random range below Linux's ephemeral ports (32768 up), where no outgoing
    connection can take it before the router binds it (tests of several engineers run at once)."""
    for _ in range(50):
        port = random.randint(20000, 32000)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def wait_port(port: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"router did not come up on port {port}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="publishing time, s (default 60)")
    ap.add_argument("--rate", type=float, default=1000.0, help="IMU rate, Hz (default 1000)")
    ap.add_argument("--no-vision", action="store_true", help="IMU only (no vision stream)")
    ap.add_argument("--json", action="store_true", help="also print one JSON line with the figures")
    ap.add_argument("--dispatch", default="callback", choices=("callback", "queue"), help="fusion node dispatch")
    ap.add_argument("--nice", type=int, default=None,
                    help="run router, fusion and this publisher at this niceness (RIG_NICE, e.g. -10; needs root)")
    ap.add_argument("--rt", type=int, default=None,
                    help="... or SCHED_FIFO at this priority (RIG_RT_PRIORITY, e.g. 10; needs root)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out" / "latency.md",
                    help="markdown report (default bench/out/latency.md)")
    ap.add_argument("--raw", type=Path, help="also save (IMU t_ns, latency ms) of every fused message to this .npy")
    args = ap.parse_args()

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rig = f"bench{os.getpid()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if args.nice is not None:
        env["RIG_NICE"] = str(args.nice)
    if args.rt is not None:
        env["RIG_RT_PRIORITY"] = str(args.rt)
    log = open(os.devnull, "w")  # noqa: SIM115  (children's logs; closed at exit)
    procs = [
        subprocess.Popen([*rig_command(), "router", "--listen", endpoint], env=env, stderr=log),
    ]
    try:
        wait_port(port)
        procs.append(
            subprocess.Popen(
                [*rig_command(), "service", "fusion", "--rig", rig, "--connect", endpoint, "--imu-timeout-ms", "2000",
                 "--dispatch", args.dispatch],
                env=env,
                stderr=log,
            )
        )
        apply_process_priority(Logger("bench"), nice=args.nice, rt_priority=args.rt)
        conf = ZenohSettings(connect=(endpoint,)).to_config()
        with zenoh.open(conf) as session:
            return run(session, args, rig)
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


def run(session: zenoh.Session, args: argparse.Namespace, rig: str) -> int:
    t = topics(rig)
    lat_ms: list[float] = []
    stamp_ns: list[int] = []
    fused_seqs: list[int] = []
    health: dict[str, Health] = {}
    lock = threading.Lock()
    alive = threading.Event()

    def on_fused(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        msg = decode(sample.payload.to_bytes(), FusedAttitude)
        with lock:
            lat_ms.append((now - msg.t_ns) / 1e6)
            stamp_ns.append(msg.t_ns)
            fused_seqs.append(msg.seq)

    def on_health(sample: zenoh.Sample) -> None:
        h = decode(sample.payload.to_bytes(), Health)
        health[h.service] = h

    def on_alive(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            alive.set()

    session.declare_subscriber(t.fused, on_fused)
    session.declare_subscriber(t.health("fusion"), on_health)
    session.liveliness().declare_subscriber(t.alive("fusion"), on_alive, history=True)
    imu_pub = session.declare_publisher(
        t.imu,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
        express=True,
    )
    vis_pub = session.declare_publisher(
        t.vision, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.BLOCK
    )
    if not alive.wait(60.0):
        print("fusion service did not come up", file=sys.stderr)
        return 2
    time.sleep(0.5)  # routes settle

    load0 = os.getloadavg()[0]
    rng = np.random.default_rng(7)
    dt = 1.0 / args.rate
    n_total = round(args.duration * args.rate)
    start_ns = time.time_ns()
    mono0 = time.monotonic()
    vis_queue: list[tuple[float, int, float]] = []  # (publish at mono, capture t_ns, pitch rad)
    next_vis_t = 0.0
    vis_seq = 0
    behind_max_ms = 0.0
    gn = rng.standard_normal((n_total, 3)) * GYRO_NOISE_RAD_S
    an = rng.standard_normal((n_total, 3)) * ACCEL_NOISE_M_S2
    w = 2 * math.pi * PITCH_FREQ_HZ
    g = 9.80665
    print(f"publishing {n_total} IMU samples at {args.rate:.0f} Hz for {args.duration:.0f} s ...", file=sys.stderr)
    for k in range(n_total):
        target = mono0 + k * dt
        now = time.monotonic()
        if target > now:
            time.sleep(target - now)
        else:
            behind_max_ms = max(behind_max_ms, (now - target) * 1e3)
        ts = k * dt
        theta = PITCH_AMPLITUDE_RAD * math.sin(w * ts)
        q_rate = PITCH_AMPLITUDE_RAD * w * math.cos(w * ts)
        t_ns = time.time_ns()
        msg = ImuSample(
            t_ns=t_ns,
            seq=k,
            gx_rad_s=float(gn[k, 0]),
            gy_rad_s=q_rate + float(gn[k, 1]),
            gz_rad_s=float(gn[k, 2]),
            ax_m_s2=g * math.sin(theta) + float(an[k, 0]),
            ay_m_s2=float(an[k, 1]),
            az_m_s2=-g * math.cos(theta) + float(an[k, 2]),
        )
        imu_pub.put(encode(msg))
        if not args.no_vision:
            if ts >= next_vis_t:
                vis_queue.append((time.monotonic() + VISION_DELAY_S, t_ns, theta))
                next_vis_t += 1.0 / VISION_RATE_HZ
            while vis_queue and vis_queue[0][0] <= time.monotonic():
                _, cap_ns, th = vis_queue.pop(0)
                q = quaternion_from_euler([0.0, th, 0.0])
                vis_pub.put(
                    encode(
                        VisionAttitude(
                            t_ns=cap_ns,
                            seq=vis_seq,
                            roll_deg=0.0,
                            pitch_deg=math.degrees(th),
                            yaw_deg=0.0,
                            roll_sigma_deg=0.1,
                            pitch_sigma_deg=0.1,
                            yaw_sigma_deg=0.1,
                            qw=float(q[0]),
                            qx=float(q[1]),
                            qy=float(q[2]),
                            qz=float(q[3]),
                        )
                    )
                )
                vis_seq += 1
    elapsed = time.monotonic() - mono0
    time.sleep(1.5)  # last fused messages and one more health record
    with lock:
        lats = np.array(lat_ms)
        stamps = np.array(stamp_ns, dtype=np.int64)
        seqs = list(fused_seqs)
    steady = lats[stamps >= start_ns + int(WARMUP_S * 1e9)]
    if args.raw is not None:
        np.save(args.raw, np.column_stack([(stamps - start_ns) / 1e9, lats]))
    fused_gaps = sum(b - a - 1 for a, b in itertools.pairwise(seqs) if b > a + 1)
    fused_nonmono = sum(1 for a, b in itertools.pairwise(seqs) if b <= a)
    h = health.get("fusion")
    imu_in = next((i for i in h.inputs if i.key.endswith("/imu/raw")), None) if h else None
    imu_gaps = imu_in.seq_gaps if imu_in else -1
    imu_drops = imu_in.queue_drops if imu_in else -1
    first_s = (int(stamps[0]) - start_ns) / 1e9 if stamps.size else math.nan
    expected = n_total - round(first_s * args.rate) if stamps.size else n_total
    if steady.size:
        med, p90, p99, mx = (float(np.percentile(steady, q)) for q in (50, 90, 99, 100))
    else:
        med = p90 = p99 = mx = math.nan
    ok = fused_gaps == 0 and imu_gaps == 0 and med <= TARGET_MEDIAN_MS and p99 <= TARGET_P99_MS
    load = os.getloadavg()[0]
    # stalls: one-second windows whose worst latency exceeds the p99 target (CPU contention shows up here)
    sec = ((stamps - start_ns) // 1_000_000_000).astype(np.int64) if stamps.size else np.zeros(0, np.int64)
    worst = [float(lats[sec == k].max()) for k in np.unique(sec) if k >= WARMUP_S]
    stalls = sum(1 for w_ms in worst if w_ms > TARGET_P99_MS)
    prio = f"SCHED_FIFO {args.rt}" if args.rt is not None else (f"nice {args.nice}" if args.nice is not None else
                                                                    "default (nice 0, SCHED_OTHER)")
    lines = [
        f"IMU published          {n_total} samples in {elapsed:.1f} s ({n_total / elapsed:.1f} Hz); "
        f"publisher max behind schedule {behind_max_ms:.1f} ms",
        f"fused received         {len(seqs)} (first at {first_s:.2f} s = filter initialisation; "
        f"expected after that {expected})",
        f"sequence gaps          fused: {fused_gaps} (non-monotonic {fused_nonmono}); "
        f"imu at fusion: {imu_gaps} (queue drops {imu_drops})",
        f"latency IMU->fused ms  median {med:.3f}  p90 {p90:.3f}  p99 {p99:.3f}  max {mx:.3f}  "
        f"(n = {steady.size}, after {WARMUP_S} s warm-up)",
        f"stalls                 {stalls} of {len(worst)} one-second windows had a latency > {TARGET_P99_MS} ms",
        f"targets                zero gaps, median <= {TARGET_MEDIAN_MS} ms, p99 <= {TARGET_P99_MS} ms: "
        f"{'PASS' if ok else 'FAIL'}",
        f"machine                {os.cpu_count()} cores, 1-min load average {load0:.2f} at start, {load:.2f} at end "
        f"(other work on the machine competes for the CPU); priority {prio}; dispatch {args.dispatch}",
    ]
    print("\n".join(lines))
    if args.json:
        print(json.dumps({
            "imu_published": n_total, "fused_received": len(seqs), "fused_seq_gaps": fused_gaps,
            "imu_seq_gaps": imu_gaps, "imu_queue_drops": imu_drops, "median_ms": med, "p90_ms": p90,
            "p99_ms": p99, "max_ms": mx, "stall_windows": stalls, "rate_hz": args.rate, "duration_s": args.duration,
            "pass": ok, "load_average": [load0, load], "priority": prio,
        }))  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        cmd = " ".join(["python", "bench/latency.py", *sys.argv[1:]])
        vision = "" if args.no_vision else (
            f", plus {VISION_RATE_HZ:.0f} Hz vision published {VISION_DELAY_S * 1e3:.0f} ms late"
        )
        args.out.write_text(
            "# Latency: IMU publish -> fused publish (zenoh, loopback)\n\n"
            f"`{cmd}` — {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n\n"
            "Router, `rig service fusion` and this publisher/subscriber as separate processes on 127.0.0.1; "
            f"{args.rate:.0f} Hz IMU for {args.duration:.0f} s{vision}. "
            "Latency = arrival of the fused message at the subscriber − the IMU sample's publish time.\n\n"
            "```\n" + "\n".join(lines) + "\n```\n"
        )
        print(f"written {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
