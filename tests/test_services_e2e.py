"""End to end with real processes: router, sim, imu and fusion services (``rig service ...``), and a test-side
subscriber / vision publisher written with plain zenoh-python and ``json`` (no import of this package on the
wire path), exactly as the README tells a user to do.

Checks: fused attitude decodes per the documented fields and tracks truth; killing the imu process makes
fusion flag IMU loss and continue on vision; restarting it recovers; malformed payloads on every input topic
are counted in health and are not fatal.
"""

from __future__ import annotations

import json
import math
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh
from test_services_helpers import router, spawn, stop, wait_until

pytestmark = pytest.mark.slow  # real service processes over zenoh: make test, not make check

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "subscriber.py"
RIG = "e2e"
IMU_RATE_HZ = 400
VISION_EVERY_N_TRUTH = 4  # truth at 100 Hz → vision at 25 Hz
VISION_NOISE_DEG = 0.1
IMU_TIMEOUT_MS = 150
FUSED_TRACK_TOL_DEG = 1.5
VISION_ONLY_MIN_RATE_HZ = 15.0
STARTUP_TIMEOUT_S = 45.0
RECOVERY_TIMEOUT_S = 30.0

FUSED_FIELDS = (
    "v", "t_ns", "seq", "roll_deg", "pitch_deg", "yaw_deg", "roll_rate_deg_s", "pitch_rate_deg_s",
    "yaw_rate_deg_s", "roll_sigma_deg", "pitch_sigma_deg", "yaw_sigma_deg", "qw", "qx", "qy", "qz",
    "p_rad_s", "q_rad_s", "r_rad_s", "bgx_rad_s", "bgy_rad_s", "bgz_rad_s", "nis", "mode", "imu_lost",
    "vision_age_ms", "flags", "cov_rotvec_rad2",
)  # fmt: skip


def _query_json(session: zenoh.Session, selector: str) -> Any:
    replies = [r.ok for r in session.get(selector, timeout=10.0) if r.ok is not None]
    assert len(replies) == 1, f"{selector}: {len(replies)} replies"
    return json.loads(replies[0].payload.to_bytes())


def _client(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


class World:
    """Test-side view: fused messages, truth by time, health by service; a vision emulator from truth."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.fused: list[dict[str, Any]] = []
        self.truth: dict[int, float] = {}  # t_ns → pitch_deg
        self.health: dict[str, dict[str, Any]] = {}
        self._n_truth = 0
        self._vis_seq = 0
        self._rng = random.Random(3)
        self.vision_pub = session.declare_publisher(f"rig/{RIG}/vision/attitude", encoding="application/json")
        self.subs = [
            session.declare_subscriber(f"rig/{RIG}/attitude/fused", self._on_fused),
            session.declare_subscriber(f"rig/{RIG}/truth", self._on_truth),
            session.declare_subscriber(f"rig/{RIG}/health/*", self._on_health),
        ]

    def _on_fused(self, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.fused.append(msg)

    def _on_health(self, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.health[msg["service"]] = msg

    def _on_truth(self, sample: zenoh.Sample) -> None:
        truth = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.truth[truth["t_ns"]] = truth["pitch_deg"]
        self._n_truth += 1
        if self._n_truth % VISION_EVERY_N_TRUTH:
            return
        noisy = {k: truth[k] + self._rng.gauss(0.0, VISION_NOISE_DEG) for k in ("roll_deg", "pitch_deg", "yaw_deg")}
        r, p, y = (math.radians(noisy[k]) for k in ("roll_deg", "pitch_deg", "yaw_deg"))
        cr, sr, cp, sp, cy, sy = (
            math.cos(r / 2),
            math.sin(r / 2),
            math.cos(p / 2),
            math.sin(p / 2),
            math.cos(y / 2),
            math.sin(y / 2),
        )
        vision = {
            "v": 1,
            "t_ns": truth["t_ns"],
            "seq": self._vis_seq,
            **noisy,
            "roll_sigma_deg": VISION_NOISE_DEG,
            "pitch_sigma_deg": VISION_NOISE_DEG,
            "yaw_sigma_deg": VISION_NOISE_DEG,
            "qw": cr * cp * cy + sr * sp * sy,
            "qx": sr * cp * cy - cr * sp * sy,
            "qy": cr * sp * cy + sr * cp * sy,
            "qz": cr * cp * sy - sr * sp * cy,
            "ok": True,
        }
        self._vis_seq += 1
        self.vision_pub.put(json.dumps(vision))

    def since(self, t_mono_index: int) -> list[dict[str, Any]]:
        with self.lock:
            return self.fused[t_mono_index:]

    def mark(self) -> int:
        with self.lock:
            return len(self.fused)

    def wait_for(self, cond: Callable[[dict[str, Any]], bool], start: int, timeout_s: float, what: str) -> int:
        """Index of the first fused message at or after ``start`` satisfying ``cond``."""
        scanned = start

        def found() -> int | None:
            nonlocal scanned
            with self.lock:
                for i in range(scanned, len(self.fused)):
                    if cond(self.fused[i]):
                        return i + 1  # 1-based: index 0 is a hit too
                scanned = len(self.fused)
            return None

        return int(wait_until(found, timeout_s, what)) - 1

    def pitch_error_deg(self, msgs: list[dict[str, Any]]) -> float:
        """Median |fused pitch − truth pitch| at matching times (truth at 100 Hz: nearest sample)."""
        with self.lock:
            items = sorted(self.truth.items())
        if not items:
            return math.inf
        import bisect

        keys = [k for k, _ in items]
        errs = []
        for m in msgs:
            i = bisect.bisect_left(keys, m["t_ns"])
            cand = [j for j in (i - 1, i) if 0 <= j < len(keys)]
            j = min(cand, key=lambda j: abs(keys[j] - m["t_ns"]))
            if abs(keys[j] - m["t_ns"]) < 20_000_000:
                errs.append(abs(m["pitch_deg"] - items[j][1]))
        errs.sort()
        return errs[len(errs) // 2] if errs else math.inf


def test_fusion_imu_loss_recovery_and_malformed_inputs(tmp_path: Path) -> None:
    with router(tmp_path) as endpoint:
        common = ["--connect", endpoint, "--rig", RIG]
        imu_args = ["service", "imu", *common, "--preset", "mpu6050", "--rate", str(IMU_RATE_HZ)]
        procs = {
            "fusion": spawn(
                ["service", "fusion", *common, "--imu-timeout-ms", str(IMU_TIMEOUT_MS), "--imu-preset", "mpu6050"],
                tmp_path / "fusion.log",
            ),
            "imu": spawn(imu_args, tmp_path / "imu.log"),
            "sim": spawn(["service", "sim", *common, "--start-ns", str(time.time_ns() + 3_000_000_000)],
                         tmp_path / "sim.log"),
        }  # fmt: skip
        try:
            with zenoh.open(_client(endpoint)) as session:
                world = World(session)
                # 1. fused attitude flows, decodes per the documented fields, and tracks truth
                i0 = world.wait_for(
                    lambda m: m["mode"] == "fused" and not m["imu_lost"], 0, STARTUP_TIMEOUT_S, "fused output"
                )
                wait_until(lambda: len(world.since(i0)) >= 2 * IMU_RATE_HZ, 20.0, "2 s of fused output")
                steady = world.since(i0)
                assert all(set(FUSED_FIELDS) <= m.keys() for m in steady)
                assert all(m["v"] == 1 for m in steady)
                seqs = [m["seq"] for m in steady]
                assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "fused sequence has gaps"
                assert world.pitch_error_deg(steady[len(steady) // 2 :]) < FUSED_TRACK_TOL_DEG
                q = steady[-1]
                assert abs(q["qw"] ** 2 + q["qx"] ** 2 + q["qy"] ** 2 + q["qz"] ** 2 - 1.0) < 1e-6

                # the README's minimal subscriber (plain zenoh-python) decodes the same stream
                example = subprocess.run(  # noqa: PLW1510 (the return code is asserted below)
                    [sys.executable, str(EXAMPLE), "--connect", endpoint, "--rig", RIG, "--count", "5"],
                    capture_output=True,
                    text=True,
                    timeout=60,
                )
                assert example.returncode == 0, example.stderr
                lines = example.stdout.strip().splitlines()
                assert len(lines) == 5 and all("pitch=" in ln and "mode=" in ln for ln in lines), lines

                # the fusion queryables: state (counters, settings, filter snapshot) and reset
                state = _query_json(session, f"rig/{RIG}/fusion/state")
                assert state["mode"] == "fused" and state["counters"]["fused_published"] > 0
                assert state["filter"]["initialised"] is True
                resets = state["counters"]["resets"]
                reply = _query_json(session, f"rig/{RIG}/fusion/reset")
                assert reply == {"ok": True, "resets": resets + 1}
                mark = world.mark()
                world.wait_for(lambda m: m["mode"] == "fused", mark + 1, RECOVERY_TIMEOUT_S, "fused after reset")

                # 2. kill the IMU: fusion flags the loss and continues on vision
                procs["imu"].send_signal(signal.SIGKILL)
                procs["imu"].wait(5)
                mark = world.mark()
                i_lost = world.wait_for(lambda m: m["imu_lost"], mark, 5.0, "imu_lost flag")
                def lost_span_s() -> float:
                    msgs = world.since(i_lost)
                    return (msgs[-1]["t_ns"] - msgs[0]["t_ns"]) / 1e9 if msgs else 0.0

                wait_until(lambda: lost_span_s() >= 1.5, 10.0, "1.5 s of vision-only output")
                lost = world.since(i_lost)
                t_span_s = (lost[-1]["t_ns"] - lost[0]["t_ns"]) / 1e9
                assert all(m["imu_lost"] and m["mode"] == "vision_only" for m in lost)
                assert len(lost) / max(t_span_s, 1e-9) > VISION_ONLY_MIN_RATE_HZ
                assert world.pitch_error_deg(lost) < FUSED_TRACK_TOL_DEG
                with world.lock:
                    fusion_health = world.health["fusion"]
                assert fusion_health["notes"]["imu_lost"] is True

                # 3. restart the IMU: fusion recovers (IMU-rate fused output, flag cleared)
                procs["imu"] = spawn(imu_args, tmp_path / "imu.log")
                mark = world.mark()
                i_back = world.wait_for(
                    lambda m: not m["imu_lost"] and m["mode"] == "fused", mark, RECOVERY_TIMEOUT_S, "recovery"
                )
                wait_until(lambda: len(world.since(i_back)) >= IMU_RATE_HZ, 10.0, "1 s of output after recovery")
                back = world.since(i_back)
                assert all(not m["imu_lost"] for m in back)
                assert world.pitch_error_deg(back) < FUSED_TRACK_TOL_DEG

                # 4. malformed payloads on every input topic: counted, not fatal
                garbage = [
                    b"\x00\xff garbage",
                    b"{}",
                    b'{"v": 7, "t_ns": 1, "seq": 1}',
                    b"[1, 2, 3]",
                    b'{"v":1,"t_ns":-5}',
                ]
                for key in ("imu/raw", "vision/attitude", "clock"):
                    for payload in garbage:
                        session.put(f"rig/{RIG}/{key}", payload)
                counts: dict[str, int] = {}

                def all_counted() -> bool:
                    with world.lock:
                        fh = world.health.get("fusion", {})
                        ih = world.health.get("imu", {})
                    counts.update({i["key"].split("/", 2)[2]: i["decode_errors"] for i in fh.get("inputs", [])})
                    for i in ih.get("inputs", []):
                        if i["key"].endswith("/clock"):  # the imu's clock input (it never reads the truth)
                            counts["clock@imu"] = i["decode_errors"]
                    return all(counts.get(k, 0) >= len(garbage) for k in ("imu/raw", "vision/attitude", "clock@imu"))

                wait_until(all_counted, 10.0, "decode errors counted in the health of fusion and imu")
                mark = world.mark()
                wait_until(lambda: len(world.since(mark)) > IMU_RATE_HZ // 4, 5.0,
                           "fusion publishing after the bad payloads")
                for name, p in procs.items():
                    assert p.poll() is None, f"{name} died"
        finally:
            rcs = {name: stop(p) for name, p in procs.items()}
        assert rcs == {"fusion": 0, "imu": 0, "sim": 0}, rcs
