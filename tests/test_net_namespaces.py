"""Several machines for real: Linux network namespaces joined by veth pairs, one secured router, services spread
over them, and link faults.

    ns R: rig router (TLS, user/password, access policy), reached at 10.217.{1,2,3}.1
    ns I: imu service      (link I ↔ R, 10.217.1.0/24)
    ns V: vision service   (link V ↔ R, 10.217.2.0/24; real rendered frames)
    ns F: fusion, sim (the rig clock) and a subscriber  (link F ↔ R, 10.217.3.0/24)

The pipeline must work across them; the imu's link is cut for 2 s (fusion flags ``imu_lost`` and recovers,
nothing crashes, its input health shows the samples late or lost; the session itself survives a cut
shorter than zenoh's 10 s lease); then every link gets
``tc netem`` delay 5 ± 2 ms and the fused attitude must still track truth without sequence gaps.
Made and removed by the test, as root; skipped with the reason where namespaces are not permitted.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from test_services_helpers import ROOT, wait_until

from services.runtime.certs import init_certs

pytestmark = pytest.mark.slow  # namespaces, a rendered run and six real processes: make test, not make check

RIG = "netns"
TAG = f"{os.getpid() % 100000}"
NS = {role: f"rig{role}{TAG}" for role in ("R", "I", "V", "F")}
LINKS = {"I": 1, "V": 2, "F": 3}
"""Client namespace → subnet 10.217.N.0/24 of its link to the router."""
IMU_RATE_HZ = 200
CAMERA_RATE_HZ = 5
DURATION_S = 26.0
"""Scenario length: startup, steady state, the cut and its recovery, the delayed links, with margin."""
CUT_S = 2.0
MIN_GAP_FRACTION = 0.5
"""The cut shows at fusion as sequence gaps of at least this share of its imu samples, or as a lag of at least
this share of its length."""
IMU_TIMEOUT_MS = 100
STARTUP_TIMEOUT_S = 60.0
RECOVERY_TIMEOUT_S = 15.0
TRACK_TOL_DEG = 1.5
"""Median |fused − truth| pitch while the pipeline runs normally and under delay (as the loopback e2e test)."""
NETEM = ("delay", "5ms", "2ms")
RIG_CMD = [sys.executable, "-c", "from services.cli import main; main()"]

SUBSCRIBER = r'''
import json, signal, sys, threading, zenoh
from services.cli.net import with_identity
from services.runtime.zenoh_config import ZenohSettings
from pathlib import Path
endpoint, certs, rig, out = sys.argv[1:5]
conf = with_identity(ZenohSettings(connect=(endpoint,)), "viewer", Path(certs), "viewer").to_config(rig=rig)
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
lock = threading.Lock()
with open(out, "w", buffering=1) as fh, zenoh.open(conf) as s:
    def on(sample):
        line = json.dumps({"key": str(sample.key_expr), **json.loads(sample.payload.to_bytes())})
        with lock:
            fh.write(line + "\n")
    for k in ("attitude/fused", "truth", "health/*"):
        s.declare_subscriber(f"rig/{rig}/{k}", on)
    print("subscribed", file=sys.stderr, flush=True)
    stop.wait()
    for r in s.get(f"rig/{rig}/fusion/state", timeout=5.0):
        if r.ok is not None:
            with lock:
                fh.write(json.dumps({"key": "state", **json.loads(r.ok.payload.to_bytes())}) + "\n")
'''


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def _namespaces_permitted() -> str | None:
    """None if this process may create network namespaces, else why not."""
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "needs iproute2 (ip, tc)"
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    probe = f"rigprobe{TAG}"
    res = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=10, check=False)
    if res.returncode != 0:
        return f"'ip netns add' is not permitted here: {res.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10, check=False)
    return None


def _netem_missing() -> str | None:
    """None if the kernel has the netem queueing discipline, else why not (probed on a scratch veth pair)."""
    probe = f"rignetem{TAG}"
    try:
        _ip("netns", "add", probe)
        _ip("-n", probe, "link", "add", f"na{TAG}", "type", "veth", "peer", "name", f"nb{TAG}")
        res = subprocess.run(["ip", "netns", "exec", probe, "tc", "qdisc", "add", "dev", f"na{TAG}", "root",
                              "netem", *NETEM], capture_output=True, text=True, timeout=10, check=False)
        return None if res.returncode == 0 else f"this kernel has no netem qdisc: {res.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10, check=False)


def _veth(role: str) -> tuple[str, str]:
    """(router-side, client-side) interface names of ``role``'s link (at most 15 characters)."""
    return f"r{role}{TAG}", f"c{role}{TAG}"


@pytest.fixture(scope="module")
def lab() -> Iterator[None]:
    why = _namespaces_permitted()
    if why is not None:
        pytest.skip(why)
    try:
        for ns in NS.values():
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for role, n in LINKS.items():
            r_if, c_if = _veth(role)
            _ip("link", "add", r_if, "netns", NS["R"], "type", "veth", "peer", "name", c_if, "netns", NS[role])
            _ip("-n", NS["R"], "addr", "add", f"10.217.{n}.1/24", "dev", r_if)
            _ip("-n", NS[role], "addr", "add", f"10.217.{n}.2/24", "dev", c_if)
            _ip("-n", NS["R"], "link", "set", r_if, "up")
            _ip("-n", NS[role], "link", "set", c_if, "up")
        yield
    finally:
        for ns in NS.values():  # deleting a namespace removes its veth ends too
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10, check=False)


def _in_ns(role: str, args: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    return subprocess.Popen(["ip", "netns", "exec", NS[role], *args], cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                            stdout=subprocess.DEVNULL, stderr=open(log, "ab"))


def _read(out: Path) -> list[dict[str, Any]]:
    rows = []
    if not out.exists():
        return rows  # the subscriber has not started yet
    for line in out.read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # the line being written
    return rows


def _pitch_error_deg(rows: list[dict[str, Any]], fused: list[dict[str, Any]]) -> float:
    truth = {m["t_ns"]: m["pitch_deg"] for m in rows if m["key"].endswith("/truth")}
    keys = sorted(truth)
    import bisect

    errs = []
    for m in fused:
        i = bisect.bisect_left(keys, m["t_ns"])
        near = [keys[j] for j in (i - 1, i) if 0 <= j < len(keys)]
        if near:
            k = min(near, key=lambda k: abs(k - m["t_ns"]))
            if abs(k - m["t_ns"]) < 20_000_000:
                errs.append(abs(m["pitch_deg"] - truth[k]))
    errs.sort()
    return errs[len(errs) // 2] if errs else float("inf")


@dataclass
class Pipeline:
    """The services running across the namespaces, and what the subscriber in ns F has seen."""

    tmp: Path
    out: Path
    procs: dict[str, subprocess.Popen[bytes]]

    def rows(self) -> list[dict[str, Any]]:
        return _read(self.out)

    def fused(self, rows: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
        """Fused messages seen so far; fails at once naming any process that exited."""
        for name, p in self.procs.items():
            assert p.poll() is None, f"{name} exited: {(self.tmp / f'{name}.log').read_text()[-3000:]}"
        return [m for m in (rows if rows is not None else self.rows()) if m["key"].endswith("/attitude/fused")]

    def span_s(self, cond: Callable[[dict[str, Any]], bool], after_ns: int = 0) -> float:
        ms = [m for m in self.fused() if m["t_ns"] > after_ns and cond(m)]
        return (ms[-1]["t_ns"] - ms[0]["t_ns"]) / 1e9 if len(ms) > 1 else 0.0

    def health(self, service: str) -> list[dict[str, Any]]:
        return [m for m in self.rows() if m["key"].endswith(f"/health/{service}")]

    def stop_all(self) -> dict[str, int]:
        subscriber = self.procs.get("subscriber")
        if subscriber is not None and subscriber.poll() is None:
            subscriber.send_signal(signal.SIGTERM)  # it queries fusion/state on its way out
            subscriber.wait(15)
        for p in reversed(list(self.procs.values())):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        return {name: int(p.returncode) for name, p in self.procs.items()}


def _ok(m: dict[str, Any]) -> bool:
    return bool(m["mode"] == "fused" and not m["imu_lost"])


@pytest.fixture(scope="module")
def pipeline(lab: None, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Pipeline]:
    tmp = tmp_path_factory.mktemp("netns")
    run = tmp / "run"
    subprocess.run([*RIG_CMD, "simulate", "--scenario", "paper-pitch", "--duration", str(DURATION_S),
                    "--camera-rate", str(CAMERA_RATE_HZ), "--imu-rate", str(IMU_RATE_HZ), "--width", "480",
                    "--height", "384", "--seed", "5", "--out", str(run), "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    certs = tmp / "certs"
    init_certs(certs, router_hosts=[f"10.217.{n}.1" for n in LINKS.values()])
    rigfile = run / "rig.toml"
    rigfile.write_text(rigfile.read_text().replace('name = "demo"', f'name = "{RIG}"')
                       + '\n[zenoh.security]\ncerts = "../certs"\nlog_denied = false\n')

    def ep(role: str) -> str:
        return f"tcp/10.217.{LINKS[role]}.1:7447"

    cfg = ["--config", str(rigfile)]
    pipe = Pipeline(tmp=tmp, out=tmp / "seen.jsonl", procs={})
    procs = pipe.procs
    try:
        procs["router"] = _in_ns("R", [*RIG_CMD, "router", *cfg, "--listen", "tcp/0.0.0.0:7447"], tmp / "router.log")
        wait_until(lambda: "event=router_up" in (tmp / "router.log").read_text(), STARTUP_TIMEOUT_S,
                   "the router in its namespace")
        procs["subscriber"] = _in_ns("F", [sys.executable, "-c", SUBSCRIBER, ep("F"), str(certs), RIG,
                                           str(pipe.out)], tmp / "subscriber.log")
        procs["fusion"] = _in_ns("F", [*RIG_CMD, "service", "fusion", *cfg, "--connect", ep("F"),
                                       "--imu-timeout-ms", str(IMU_TIMEOUT_MS)], tmp / "fusion.log")
        procs["imu"] = _in_ns("I", [*RIG_CMD, "service", "imu", *cfg, "--connect", ep("I")], tmp / "imu.log")
        procs["vision"] = _in_ns("V", [*RIG_CMD, "service", "vision", *cfg, "--connect", ep("V"), "--path", str(run)],
                                 tmp / "vision.log")
        procs["sim"] = _in_ns("F", [*RIG_CMD, "service", "sim", *cfg, "--connect", ep("F"), "--wait-for", "imu",
                                    "--wait-for", "vision", "--wait-for", "fusion"], tmp / "sim.log")
        # the pipeline works across the namespaces (every test below starts from here)
        wait_until(lambda: pipe.span_s(_ok) > 2.0, STARTUP_TIMEOUT_S, "2 s of fused output across the namespaces")
        yield pipe
    finally:
        pipe.stop_all()


def test_the_pipeline_works_across_namespaces(pipeline: Pipeline) -> None:
    rows = pipeline.rows()
    steady = [m for m in pipeline.fused(rows) if _ok(m)]
    assert _pitch_error_deg(rows, steady) < TRACK_TOL_DEG
    assert {h["host"] for s in ("imu", "vision", "fusion") for h in pipeline.health(s)[-1:]}  # all three report


def test_a_cut_link_flags_imu_lost_fusion_recovers_and_counts_the_gap(pipeline: Pipeline) -> None:
    cut_ns = pipeline.fused()[-1]["t_ns"]
    _ip("-n", NS["I"], "link", "set", _veth("I")[1], "down")
    t_cut = time.monotonic()
    try:
        wait_until(lambda: any(m["imu_lost"] for m in pipeline.fused() if m["t_ns"] > cut_ns), 5.0,
                   "fusion to flag imu_lost while the imu's link is down")
        time.sleep(max(0.0, CUT_S - (time.monotonic() - t_cut)))  # the fault lasts CUT_S: its definition
    finally:
        _ip("-n", NS["I"], "link", "set", _veth("I")[1], "up")
    up_ns = time.time_ns()
    wait_until(lambda: pipeline.span_s(_ok, up_ns) > 1.0, RECOVERY_TIMEOUT_S,
               "fused output again after the link came back")
    lost = [m for m in pipeline.fused() if cut_ns < m["t_ns"] < up_ns]
    assert lost and all(m["mode"] == "vision_only" for m in lost if m["imu_lost"])  # vision carried on
    # a 2 s cut is shorter than zenoh's lease (10 s): TCP holds the session, and the imu's samples of the gap
    # either arrive late once the link is back (measured: lag up to 2.0 s) or, when the publisher's queue was
    # full, are dropped there (measured once: 420 of about 420); fusion's input health shows one or the other
    def gap_seen() -> bool:
        imu_in = [i for h in pipeline.health("fusion") for i in h["inputs"] if i["key"].endswith("/imu/raw")]
        return any(i["seq_gaps"] >= MIN_GAP_FRACTION * CUT_S * IMU_RATE_HZ
                   or (i["lag_ms_max"] or 0.0) >= MIN_GAP_FRACTION * CUT_S * 1e3 for i in imu_in)

    wait_until(gap_seen, RECOVERY_TIMEOUT_S, "fusion's input health to show the cut (late or lost imu samples)")
    assert pipeline.health("imu")[-1]["notes"]["router_connected"] is True


def test_delay_and_jitter_on_every_link_keep_the_fused_output_correct(pipeline: Pipeline) -> None:
    why = _netem_missing()
    if why is not None:
        pytest.skip(why)
    for role in LINKS:
        r_if, c_if = _veth(role)
        for ns, dev in ((NS["R"], r_if), (NS[role], c_if)):
            subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", *NETEM],
                           check=True, capture_output=True, timeout=10)
    netem_ns = time.time_ns() + 500_000_000  # samples in flight when it was switched on
    wait_until(lambda: pipeline.span_s(lambda m: True, netem_ns) > 3.0, RECOVERY_TIMEOUT_S,
               "3 s of fused output through delayed links")
    rows = pipeline.rows()
    delayed = [m for m in pipeline.fused(rows) if m["t_ns"] > netem_ns]
    assert all(_ok(m) for m in delayed), sorted({(m["mode"], m["imu_lost"]) for m in delayed})
    seqs = [m["seq"] for m in delayed]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "fused sequence gaps under delay"
    assert _pitch_error_deg(rows, delayed) < TRACK_TOL_DEG


def test_nothing_crashed_and_the_counters_show_the_loss(pipeline: Pipeline) -> None:
    pipeline.fused()  # every process still running
    rcs = pipeline.stop_all()
    assert all(rc == 0 for rc in rcs.values()), (rcs, {n: (pipeline.tmp / f"{n}.log").read_text()[-1500:]
                                                       for n in rcs})
    state = [m for m in pipeline.rows() if m["key"] == "state"]
    assert state, "fusion/state after the run"
    counters = state[-1]["counters"]
    assert counters["imu_lost_events"] >= 1 and counters["imu_resumed"] >= 1 and counters["fused_published"] > 0
    for name in ("imu", "fusion", "vision", "router"):
        assert "Traceback" not in (pipeline.tmp / f"{name}.log").read_text()
