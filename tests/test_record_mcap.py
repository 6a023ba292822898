"""MCAP recordings: channels named by zenoh key, schemas generated from the msgspec definitions, log time =
arrival, derived FrameTransform channels; live `rig record` and `rig replay` processes on a real router."""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from test_services_helpers import RIG as RIG_CMD
from test_services_helpers import router, spawn, stop, wait_matched, wait_until

from fusion.conventions import quaternion_from_euler
from services.io.mcap_channels import json_schema, schema_name
from services.io.mcap_record import read_samples, write_mcap
from services.io.record import RecordedSample, Recorder
from services.runtime.messages import FusedAttitude, ImuSample, Truth, encode
from services.runtime.zenoh_config import ZenohSettings

RIG = "mcaptest"
SPACING_TOL_MS = 0.1
"""Median |replayed spacing − recorded spacing| allowed."""


def _q(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    q = quaternion_from_euler([math.radians(roll), math.radians(pitch), math.radians(yaw)])
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def _truth(i: int, t_ns: int) -> Truth:
    r, p, y = 5.0 * math.sin(i / 10), 10.0, 30.0
    return Truth(t_ns=t_ns, seq=i, t_s=i * 0.01, roll_deg=r, pitch_deg=p, yaw_deg=y, roll_rate_deg_s=0.0,
                 pitch_rate_deg_s=0.0, yaw_rate_deg_s=0.0, qw=_q(r, p, y)[0], qx=_q(r, p, y)[1], qy=_q(r, p, y)[2],
                 qz=_q(r, p, y)[3], p_rad_s=0.0, q_rad_s=0.0, r_rad_s=0.0, north_m=0.0, east_m=0.0, down_m=-0.1)


def _fused(i: int, t_ns: int, droll: float = 0.5) -> FusedAttitude:
    r, p, y = 5.0 * math.sin(i / 10) + droll, 10.0, 30.0
    q = _q(r, p, y)
    return FusedAttitude(t_ns=t_ns, seq=i, roll_deg=r, pitch_deg=p, yaw_deg=y, roll_rate_deg_s=0.0,
                         pitch_rate_deg_s=0.0, yaw_rate_deg_s=0.0, roll_sigma_deg=0.1, pitch_sigma_deg=0.2,
                         yaw_sigma_deg=0.3, qw=q[0], qx=q[1], qy=q[2], qz=q[3], p_rad_s=0.0, q_rad_s=0.0, r_rad_s=0.0)


def _samples(t0_ns: int, n: int = 50) -> list[RecordedSample]:
    out = []
    for i in range(n):
        t_ns = t0_ns + i * 10_000_000
        out.append(RecordedSample(f"rig/{RIG}/truth", t_ns + 1_000, encode(_truth(i, t_ns))))
        out.append(RecordedSample(f"rig/{RIG}/attitude/fused", t_ns + 3_000_000, encode(_fused(i, t_ns))))
    return out


def test_mcap_channels_schemas_log_times_and_transforms(tmp_path: Path) -> None:
    t0 = 1_800_000_000_000_000_000
    samples = _samples(t0)
    path = tmp_path / "rec.mcap"
    assert write_mcap(path, RIG, samples) == len(samples)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        fused_ch = topics[f"rig/{RIG}/attitude/fused"]
        assert fused_ch.message_encoding == "json"
        schema = summary.schemas[fused_ch.schema_id]
        assert schema.name == "rig.FusedAttitude" and schema.encoding == "jsonschema"
        # generated from the msgspec definition (one source of truth), titled with the schema name
        expected = msgspec.json.schema(FusedAttitude)
        expected["title"] = "rig.FusedAttitude"
        assert json.loads(schema.data) == expected
        assert summary.schemas[topics[f"rig/{RIG}/truth"].schema_id].name == schema_name(Truth) == "rig.Truth"
        for derived in ("tf/fused", "tf/truth", "tf/world", "scene", "error"):
            assert f"/rig/{RIG}/{derived}" in topics
        assert summary.schemas[topics[f"/rig/{RIG}/tf/fused"].schema_id].name == "foxglove.FrameTransform"
        fused_log = [(m.log_time, json.loads(m.data)) for _s, c, m in reader.iter_messages(topics=[fused_ch.topic])]
        assert [t for t, _ in fused_log] == [s.arrival_ns for s in samples if s.key.endswith("fused")]
        assert [p["t_ns"] for _, p in fused_log] == [t0 + i * 10_000_000 for i in range(50)]  # sensor time kept
        errs = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=[f"/rig/{RIG}/error"])]
        assert len(errs) == 50
        assert all(abs(e["roll_err_deg"] - 0.5) < 1e-6 and abs(e["pitch_err_deg"]) < 1e-9 for e in errs)
        # the first transform is earth → body_fused with the fused quaternion at the sensor time
        from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

        _s, _c, tf_msg = next(iter(reader.iter_messages(topics=[f"/rig/{RIG}/tf/fused"])))
        q = _fused(0, t0)
        expected_tf = FrameTransform(timestamp=Timestamp(sec=t0 // 10**9, nsec=t0 % 10**9), parent_frame_id="earth",
                                     child_frame_id="body_fused", translation=Vector3(x=0.0, y=0.0, z=-0.1),
                                     rotation=Quaternion(x=q.qx, y=q.qy, z=q.qz, w=q.qw))
        assert tf_msg.data == expected_tf.encode()
        assert tf_msg.log_time == samples[1].arrival_ns
    assert list(read_samples(path)) == samples  # the rig channels read back exactly, derived ones skipped


def test_jsonl_recordings_stay_readable_and_convert(tmp_path: Path) -> None:
    samples = _samples(1_800_000_000_000_000_000, 10)
    old = tmp_path / "old.jsonl"
    with Recorder(old, f"rig/{RIG}/**", 0) as rec:
        for s in samples:
            rec.write(s.key, s.payload, s.arrival_ns)
    assert list(read_samples(old)) == samples
    out = tmp_path / "conv.mcap"
    res = subprocess.run([*RIG_CMD, "convert", str(old), str(out)],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert list(read_samples(out)) == samples
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 40)
    res = subprocess.run([*RIG_CMD, "replay", str(bad)], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 2 and "not a readable MCAP recording" in res.stderr and "Traceback" not in res.stderr


def test_json_schema_is_valid_for_real_payloads() -> None:
    """Each generated schema names its type and lists the fields the codec writes."""
    for cls, msg in ((FusedAttitude, _fused(0, 1)), (Truth, _truth(0, 1))):
        schema = json.loads(json_schema(cls))
        props = schema["$defs"][cls.__name__]["properties"]
        assert set(json.loads(encode(msg))) <= set(props)


@pytest.mark.slow
def test_live_record_and_replay_timing(tmp_path: Path) -> None:
    """`rig record` (a real process) records what is published; `rig replay` republishes it with the
    recorded spacing (median error ≤ 0.1 ms) at speed 1 and scaled at speed 2."""
    with router(tmp_path) as endpoint:
        out = tmp_path / "live.mcap"
        rec = spawn(["record", str(out), "--rig", RIG, "--connect", endpoint], tmp_path / "record.log")
        try:
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as session:
                pub = session.declare_publisher(f"rig/{RIG}/imu/raw", express=True)
                wait_matched(pub, 20.0, "the recorder's subscriber")
                rng = np.random.default_rng(1)
                sent = []
                for i in range(400):
                    t_ns = time.time_ns()
                    pub.put(encode(ImuSample(t_ns=t_ns, seq=i, gx_rad_s=0.0, gy_rad_s=0.0, gz_rad_s=0.0,
                                             ax_m_s2=0.0, ay_m_s2=0.0, az_m_s2=-9.81)))
                    sent.append(t_ns)
                    time.sleep(0.0015 + 0.002 * rng.random())  # irregular spacing, 1.5–3.5 ms
        finally:
            assert stop(rec) == 0, (tmp_path / "record.log").read_text()
        recorded = [s for s in read_samples(out) if s.key.endswith("imu/raw")]
        assert [json.loads(s.payload)["t_ns"] for s in recorded] == sent
        rec_spacing_ms = np.diff([s.arrival_ns for s in recorded]) / 1e6
        for speed in (1.0, 2.0):
            got: list[int] = []
            done = threading.Event()
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as session:
                def on(sample: zenoh.Sample, got: list[int] = got, done: threading.Event = done) -> None:
                    got.append(time.monotonic_ns())
                    if len(got) == len(recorded):
                        done.set()

                sub = session.declare_subscriber(f"rig/{RIG}_r/imu/raw", on)
                rp = spawn(["replay", str(out), "--connect", endpoint, "--to-rig", f"{RIG}_r", "--speed", str(speed),
                            "--topics", "imu/raw"], tmp_path / "replay.log")
                try:
                    assert done.wait(30.0), f"{len(got)} of {len(recorded)} replayed samples arrived"
                finally:
                    assert stop(rp, 10.0) == 0, (tmp_path / "replay.log").read_text()
                sub.undeclare()
            err_ms = np.diff(got) / 1e6 - rec_spacing_ms / speed
            med = float(np.median(np.abs(err_ms)))
            print(f"replay speed {speed:g}: median |spacing error| {med * 1e3:.1f} µs, p95 "
                  f"{np.percentile(np.abs(err_ms), 95) * 1e3:.1f} µs over {len(err_ms)} spacings")
            assert med <= SPACING_TOL_MS


def _open_writer(fifo: Path) -> int | None:
    """The FIFO's write end, or None while no process has it open for reading."""
    try:
        return os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
    except OSError as exc:
        if exc.errno == errno.ENXIO:
            return None
        raise


def test_a_recorder_stopped_while_it_starts_exits_cleanly(tmp_path: Path) -> None:
    """SIGTERM before the recorder's node runs (here: while it reads its rig file, a FIFO held open and empty)
    is a clean stop, exit 0, as SIGTERM while it runs is; it used to kill the process (-15)."""
    fifo = tmp_path / "rig.toml"
    os.mkfifo(fifo)
    rec = spawn(["record", str(tmp_path / "x.mcap"), "--config", str(fifo)], tmp_path / "record.log")
    fd = wait_until(lambda: _open_writer(fifo), 20.0, "rig record to open its rig file")
    try:
        rec.send_signal(signal.SIGTERM)
        assert rec.wait(10.0) == 0, (tmp_path / "record.log").read_text()
    finally:
        os.close(fd)
        stop(rec)
    assert not (tmp_path / "x.mcap").exists()


def test_camera_frames_at_a_reduced_rate(tmp_path: Path) -> None:
    import cv2
    from foxglove.messages import CompressedImage, Timestamp

    from services.io.mcap_record import run_images

    run = tmp_path / "run"
    (run / "top").mkdir(parents=True)
    (run / "side").mkdir()
    rows = ["index,t_s,top,side"]
    for i in range(25):  # 1 s at 25 Hz
        for cam in ("top", "side"):
            img = np.full((8, 12), 10 * i + (cam == "side"), dtype=np.uint8)
            cv2.imwrite(str(run / cam / f"{i:06d}.png"), img)
        rows.append(f"{i},{i / 25:.6f},top/{i:06d}.png,side/{i:06d}.png")
    (run / "frames.csv").write_text("\n".join(rows) + "\n")
    start = 1_800_000_000_000_000_000
    frames = list(run_images(run, start, 5.0))
    assert [t for cam, t, _ in frames if cam == "top"] == [start + k * 200_000_000 for k in range(5)]
    path = tmp_path / "img.mcap"
    write_mcap(path, RIG, _samples(start, 10), images=frames, mesh=None)
    with open(path, "rb") as fh:
        msgs = list(make_reader(fh).iter_messages(topics=[f"/rig/{RIG}/camera/top"]))
    assert len(msgs) == 5 and msgs[0][0].name == "foxglove.CompressedImage"
    _s, _c, m = msgs[1]
    png = (run / "top" / "000005.png").read_bytes()
    expected = CompressedImage(timestamp=Timestamp(sec=(start + 200_000_000) // 10**9, nsec=200_000_000),
                               frame_id="camera_top", data=png, format="png")
    assert m.log_time == start + 200_000_000 and m.data == expected.encode()


def test_a_recording_cut_short_reads_its_complete_chunks(tmp_path: Path) -> None:
    """A recorder killed before closing its file leaves no summary: the complete chunks still read."""
    samples = _samples(1_800_000_000_000_000_000, 3000)  # several 1 MiB chunks
    path = tmp_path / "full.mcap"
    write_mcap(path, RIG, samples, mesh=None)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    got = list(read_samples(cut))
    assert 0 < len(got) < len(samples)
    assert got == samples[: len(got)]  # a prefix, in order, unchanged
