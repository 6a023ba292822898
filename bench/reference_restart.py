"""Vision (re)start against the stored rig reference, with real processes under `rig up`.

    python bench/reference_restart.py RUN_DIR [--kill-at 8] [--late-at 10]

``--kill-at``: `rig up` runs every service of RUN_DIR/rig.toml; the vision child is SIGKILLed when the sim
clock passes this time and the supervisor restarts it. ``--late-at``: `rig up` runs all but vision; a vision
service is started when the sim clock passes this time. Reports, for the first vision measurement after the
(re)start, its capture time, its attitude error against the run's truth, and the time from the kill / start to
its arrival.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from fusion.conventions import attitude_error_rotvec, euler_error_rad
from fusion.formats import read_attitude_csv
from services.runtime.messages import Clock, Health, VisionAttitude, decode, topics
from services.runtime.zenoh_config import ZenohSettings

RIG = [sys.executable, "-c", "from services.cli import main; main()"]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def measure(run_dir: Path, mode: str, at_s: float, rig_name: str = "refbench") -> dict[str, float]:
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    truth = read_attitude_csv(run_dir / "truth.csv")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    up_args = ["up", "--config", str(run_dir / "rig.toml"), "--rig", rig_name, "--connect", ep, "--router-listen", ep]
    if mode == "late":
        up_args += ["--only", "sim", "--only", "imu", "--only", "fusion"]
    log = open(run_dir.parent / f"reference_restart_{mode}.log", "wb")  # noqa: SIM115
    up = subprocess.Popen([*RIG, *up_args], env=env, stdout=log, stderr=log)
    late: subprocess.Popen[bytes] | None = None
    t = topics(rig_name)
    try:
        deadline = time.monotonic() + 60
        session = None
        while session is None:
            try:
                session = zenoh.open(ZenohSettings(connect=(ep,)).to_config())
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        with session:
            clock_sub = session.declare_subscriber(t.clock, zenoh.handlers.RingChannel(1))
            vis_sub = session.declare_subscriber(t.vision, zenoh.handlers.FifoChannel(100_000))
            health_sub = session.declare_subscriber(t.health("vision"), zenoh.handlers.RingChannel(1))
            start_ns = None
            while True:
                s = clock_sub.recv()
                c = decode(bytes(s.payload.to_bytes()), Clock)
                start_ns = c.start_ns
                if c.t_s >= at_s:
                    break
            if mode == "kill":
                pid = decode(bytes(health_sub.recv().payload.to_bytes()), Health).pid
                os.kill(pid, signal.SIGKILL)
            else:
                late = subprocess.Popen([*RIG, "service", "vision", "--config", str(run_dir / "rig.toml"), "--rig",
                                         rig_name, "--connect", ep], env=env, stdout=log, stderr=log)
            t_event = time.monotonic()
            t_event_ns = time.time_ns()
            while vis_sub.try_recv() is not None:
                pass
            while True:
                m = decode(bytes(vis_sub.recv().payload.to_bytes()), VisionAttitude)
                if m.t_ns > t_event_ns:  # captured after the kill / start
                    break
            t_first = time.monotonic() - t_event
            first_ok = None
            while first_ok is None:
                if m.ok:
                    first_ok = m
                else:
                    m = decode(bytes(vis_sub.recv().payload.to_bytes()), VisionAttitude)
            t_ok = time.monotonic() - t_event
    finally:
        for p in (late, up):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        log.close()
    t_s = (first_ok.t_ns - start_ns) / 1e9
    k = int(np.argmin(np.abs(truth.t_s - t_s)))
    err = float(np.degrees(np.linalg.norm(attitude_error_rotvec(np.array(first_ok.q_eb()), truth.q_eb[k]))))
    e = np.radians([first_ok.roll_deg, first_ok.pitch_deg, first_ok.yaw_deg])
    de = np.degrees(euler_error_rad(e, truth.euler_rad[k]))
    return {"mode": mode, "at_s": at_s, "first_capture_t_s": round(t_s, 3), "truth_dt_s": float(truth.t_s[k] - t_s),
            "error_deg": round(err, 4), "euler_error_deg": [round(float(x), 4) for x in de],
            "sigma_deg": [first_ok.roll_sigma_deg, first_ok.pitch_sigma_deg, first_ok.yaw_sigma_deg],
            "s_to_first_message": round(t_first, 2), "s_to_first_ok": round(t_ok, 2), "flags": first_ok.flags}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--kill-at", type=float, default=8.0)
    ap.add_argument("--late-at", type=float, default=10.0)
    a = ap.parse_args()
    print(measure(a.run_dir.resolve(), "kill", a.kill_at))
    print(measure(a.run_dir.resolve(), "late", a.late_at))


if __name__ == "__main__":
    main()
