"""`rig demo` end to end, shortened: pre-render (rig simulate), router + fusion + imu + vision + sim as real
processes, live recording, summary with vision-only vs fused errors, plots and CSVs in the run directory; then
`rig up --config <run>/rig.toml` on the same simulated run (vision from the run directory)."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
from pathlib import Path
from typing import Any

import pytest
import zenoh
from test_services_helpers import RIG, ROOT, free_port, spawn, stop, try_open, wait_until

pytestmark = pytest.mark.slow  # real service processes over zenoh: make test, not make check

DURATION_S = 3.0
CAMERA_RATE_HZ = 20.0
IMU_RATE_HZ = 400.0
FUSED_MAX_TOTAL_RMS_DEG = 0.5
"""Fused attitude error (root-sum-square of roll/pitch/yaw RMS) must stay below this."""
FUSED_LAG_P50_MAX_MS = 100.0
"""Median age of the fused attitude at the subscriber (loose: the test machine is shared)."""
DEMO_TIMEOUT_S = 150.0
UP_TIMEOUT_S = 60.0


def _total_rms(row: dict) -> float:
    a = row["angle_deg"]
    return float(sum(a[k]["rms"] ** 2 for k in ("roll", "pitch", "yaw")) ** 0.5)


def test_demo_end_to_end_then_rig_up_on_its_run(tmp_path: Path) -> None:
    run_dir = tmp_path / "demo"
    args = [
        "demo", "--duration", f"{DURATION_S:g}", "--camera-rate", f"{CAMERA_RATE_HZ:g}", "--imu-rate",
        f"{IMU_RATE_HZ:g}", "--port", str(free_port()), "--run-dir", str(run_dir), "--no-live",
    ]  # fmt: skip
    proc = subprocess.run([*RIG, *args], cwd=ROOT, capture_output=True, text=True, timeout=DEMO_TIMEOUT_S, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "fused error BELOW vision-only" in proc.stdout, proc.stdout
    lives = sorted(run_dir.glob("live-*"))
    assert len(lives) == 1
    out = lives[0]
    for name in ("recording.jsonl", "fused.csv", "vision.csv", "truth.csv", "imu.csv", "summary.txt",
                 "pitch_overview.png", "fused_vs_truth.png", "services.log"):  # fmt: skip
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    err = summary["errors"]
    fused, held = _total_rms(err["fused"]), _total_rms(err["vision_held"])
    assert fused < held, (fused, held)
    assert fused < FUSED_MAX_TOTAL_RMS_DEG, fused
    assert summary["counts"]["imu_seq_gaps_at_fusion"] == 0
    assert summary["counts"]["vision_ok"] > 0.5 * DURATION_S * CAMERA_RATE_HZ
    assert summary["lag"]["fused_ms"]["p50"] < FUSED_LAG_P50_MAX_MS
    assert summary["timing"]["prerender_s"] is not None  # first run: pre-rendered
    # the recording replays: every line is one sample with key, arrival time and payload
    first = json.loads((out / "recording.jsonl").read_text().splitlines()[1])
    assert first["key"].startswith("rig/demo/")
    from services.io.mcap_record import read_samples

    n_jsonl = len((out / "recording.jsonl").read_text().splitlines()) - 1  # the header line
    assert sum(1 for _ in read_samples(out / "recording.mcap")) == n_jsonl  # the MCAP has the same samples

    _rig_up_on_run(run_dir, tmp_path)


def _rig_up_on_run(run_dir: Path, tmp_path: Path) -> None:
    """`rig up --config RUN/rig.toml`: sim, imu, vision (the run's frames) and fusion; fused uses vision."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    up = spawn(["up", "--config", str(run_dir / "rig.toml"), "--connect", endpoint], tmp_path / "up.log")
    got: dict[str, list[dict[str, Any]]] = {"fused": [], "vision": []}
    lock = threading.Lock()
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        session: Any = wait_until(lambda: try_open(conf), UP_TIMEOUT_S, "the router of `rig up`")
        with session:

            def collector(kind: str) -> Any:
                def on_sample(sample: zenoh.Sample) -> None:
                    with lock:
                        got[kind].append(json.loads(sample.payload.to_bytes()))

                return on_sample

            session.declare_subscriber("rig/demo/attitude/fused", collector("fused"))
            session.declare_subscriber("rig/demo/vision/attitude", collector("vision"))
            def flowing() -> bool:
                assert up.poll() is None, (tmp_path / "up.log").read_text()[-3000:]
                with lock:
                    fused_with_vision = [m for m in got["fused"] if m["mode"] == "fused"]
                    n_vision_ok = sum(1 for m in got["vision"] if m["ok"])
                return bool(fused_with_vision) and n_vision_ok >= 10

            wait_until(flowing, UP_TIMEOUT_S, "rig up: fused output with vision and 10 good vision measurements")
        up.send_signal(signal.SIGINT)
        assert up.wait(10) == 0
    finally:
        stop(up)
