"""Replaying a recording of IMU + vision into a live fusion service (real processes on a real router) gives
the offline `rig fuse` result of the same data."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from test_services_helpers import RIG as RIG_CMD
from test_services_helpers import router, spawn, stop, wait_until

from fusion.conventions import quaternion_from_euler
from fusion.formats import AttitudeTable, read_attitude_csv, read_imu_csv, write_attitude_csv
from services.io.mcap_record import write_mcap
from services.io.record import RecordedSample
from services.runtime.messages import ImuSample, VisionAttitude, encode
from services.runtime.zenoh_config import ZenohSettings

RIG = "replayfuse"
START_NS = 1_700_000_000_000_000_000  # in the past: fusion refuses samples stamped ahead of its clock
IMU_TRANSPORT_NS = 5_000_000
"""Recorded IMU samples arrive 5 ms after their sample time. With vision replayed at its capture time, this is the
margin by which vision reaches fusion before the IMU sample it precedes (two publishers: zenoh orders neither
against the other). At 0.5 ms a loaded machine reordered them in the first 0.5 s, while the filter was
initialising: 0.385° once, and 0.06° before that."""
STARTUP_S = 0.5
"""The filter's start-up (initialisation from the first samples) is left out of the comparison: which of the two
publishers' first samples reaches fusion first is not ordered, and it decides the initialisation (measured: 0.19°
and 0.385° in [0, 0.5) s in two runs, 29 of the first rows initialised later; 3e-5° from 0.5 s on in both)."""
VISION_LATENCY_NS = 40_000_000
"""Recorded vision arrives 40 ms after capture (a processing delay)."""
QUIET_S = 0.5
"""The fused stream has ended when nothing arrived for this long after the replay finished."""
MATCH_NS = 1_000
AGREEMENT_MAX_DEG = 0.1
AGREEMENT_RMS_DEG = 0.01
"""Live fused minus offline fused, when both run the same filter on the same samples: not bit-identical,
consistent with the live filter clock being UNIX-epoch seconds in float64 (a 238 ns quantum at 1.7e9 s; the
matched rows are 237 ns apart) while `rig fuse` counts seconds from the run start. On a quiet machine the
largest difference is 3e-4°; under load a vision sample replayed at its capture time can reach the service
after the IMU sample it precedes (two publishers: no order between them), and outputs published before it
differ: measured once 0.06° max over t = 1–2 s, RMS 0.0014 / 0.0043 / 0.0024° (roll, pitch, yaw). The bounds
cover that; a replay that does not reproduce the offline result is off by degrees."""
PREDICTOR_MAX_DEG = 1.0
PREDICTOR_RMS_DEG = 0.15
"""The same with the live output predictor (delay horizon) on: it outputs before late vision is in."""


def _vision_csv(truth: AttitudeTable, out: Path, rate_hz: float = 25.0, sigma_deg: float = 0.3) -> AttitudeTable:
    rng = np.random.default_rng(7)
    step = max(1, round((1.0 / rate_hz) / float(np.median(np.diff(truth.t_s)))))
    sel = np.arange(0, len(truth), step)
    euler = truth.euler_rad[sel] + np.radians(sigma_deg) * rng.standard_normal((len(sel), 3))
    table = AttitudeTable(t_s=truth.t_s[sel], euler_rad=euler,
                          sigma_rad=np.full((len(sel), 3), np.radians(sigma_deg)),
                          q_eb=np.array([quaternion_from_euler(e) for e in euler]))
    write_attitude_csv(out, table, ["synthetic vision: truth + 0.3° noise"])
    return table


@pytest.mark.slow
@pytest.mark.parametrize(
    ("horizon", "latency_ns", "max_deg", "rms_deg"),
    [
        # the live filter without its output predictor, vision on time: the same computation as `rig fuse`
        ("zero", 0, AGREEMENT_MAX_DEG, AGREEMENT_RMS_DEG),
        # as deployed: the output is predicted over the vision delay horizon from the state that has seen
        # vision up to then (offline has seen all of it): start-up transient, then a few hundredths of a degree
        ("default", VISION_LATENCY_NS, PREDICTOR_MAX_DEG, PREDICTOR_RMS_DEG),
    ],
)
def test_replay_into_live_fusion_matches_offline_fuse(
    tmp_path: Path, horizon: str, latency_ns: int, max_deg: float, rms_deg: float
) -> None:
    run = tmp_path / "run"
    res = subprocess.run([*RIG_CMD, "simulate", "--scenario", "paper-pitch", "--duration", "6", "--out", str(run),
                          "--no-images", "--seed", "3", "--quiet"], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    imu = read_imu_csv(run / "imu.csv")
    vision = _vision_csv(read_attitude_csv(run / "truth.csv"), run / "vision.csv")
    # the recording: IMU arrives IMU_TRANSPORT_NS after its sample time, vision latency_ns after capture
    samples = [
        RecordedSample(f"rig/{RIG}/imu/raw", START_NS + round(t * 1e9) + IMU_TRANSPORT_NS,
                       encode(ImuSample(t_ns=START_NS + round(t * 1e9), seq=i, gx_rad_s=g[0], gy_rad_s=g[1],
                                        gz_rad_s=g[2], ax_m_s2=a[0], ay_m_s2=a[1], az_m_s2=a[2])))
        for i, (t, g, a) in enumerate(zip(imu.t_s.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist(),
                                          strict=True))
    ]
    for i, (t, e, q) in enumerate(zip(vision.t_s.tolist(), np.degrees(vision.euler_rad).tolist(),
                                      vision.q_eb.tolist(), strict=True)):
        t_ns = START_NS + round(t * 1e9)
        samples.append(RecordedSample(f"rig/{RIG}/vision/attitude", t_ns + latency_ns, encode(VisionAttitude(
            t_ns=t_ns, seq=i, roll_deg=e[0], pitch_deg=e[1], yaw_deg=e[2], roll_sigma_deg=0.3, pitch_sigma_deg=0.3,
            yaw_sigma_deg=0.3, qw=q[0], qx=q[1], qy=q[2], qz=q[3]))))
    samples.sort(key=lambda s: s.arrival_ns)
    # Without the time-offset state: with it, vision delivered at capture time is due in the live filter's past
    # while t̂_d < 0 converges, and outputs already published cannot have it (causal; tests/test_time_offset.py
    # checks the two paths agree once it has converged and when vision comes before it is due).
    clock = "time_offset_state = false\n"
    rig_toml = tmp_path / "rig-replay.toml"
    rig_toml.write_text((run / "rig.toml").read_text() + "\n[services.fusion.filter]\n" + clock
                        + ("delay_horizon_s = 0.0\n" if horizon == "zero" else ""))
    fuse_cfg = tmp_path / "fuse.toml"
    fuse_cfg.write_text("[fusion]\n" + clock)
    rec = tmp_path / "rec.mcap"
    write_mcap(rec, RIG, samples, mesh=None)

    res = subprocess.run([*RIG_CMD, "fuse", "--imu", str(run / "imu.csv"), "--vision", str(run / "vision.csv"),
                          "--out", str(tmp_path / "offline.csv"), "--config", str(fuse_cfg)],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    offline = read_attitude_csv(tmp_path / "offline.csv")

    live: dict[int, list[float]] = {}
    with router(tmp_path) as endpoint:
        fusion = spawn(["service", "fusion", "--config", str(rig_toml), "--rig", RIG, "--connect", endpoint],
                       tmp_path / "fusion.log")
        try:
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as session:
                last_mono = [time.monotonic()]

                def on(sample: zenoh.Sample) -> None:
                    m = json.loads(sample.payload.to_bytes())
                    live[m["t_ns"]] = [m["roll_deg"], m["pitch_deg"], m["yaw_deg"]]
                    last_mono[0] = time.monotonic()

                session.declare_subscriber(f"rig/{RIG}/attitude/fused", on)
                wait_until(lambda: list(session.liveliness().get(f"rig/{RIG}/alive/fusion")), 30.0,
                           "the fusion service's liveliness token")
                t0 = time.monotonic()
                rp = subprocess.run([*RIG_CMD, "replay", str(rec), "--rig", RIG, "--connect", endpoint,
                                     "--topics", "imu/raw", "--topics", "vision/attitude"],
                                    capture_output=True, text=True, check=False, timeout=60)
                assert rp.returncode == 0, rp.stderr
                # the filter's output trails its input by its vision delay window: wait for the stream to end
                wait_until(lambda: time.monotonic() - last_mono[0] > QUIET_S, 10.0, "the end of the fused stream")
                wall_s = time.monotonic() - t0
        finally:
            assert stop(fusion) == 0, (tmp_path / "fusion.log").read_text()
    # offline times went through the CSV's decimal text: match each offline row to the live sample within 1 µs
    live_t = np.array(sorted(live), dtype=np.int64)
    off_t_ns = START_NS + np.round(offline.t_s * 1e9).astype(np.int64)
    j = np.clip(np.searchsorted(live_t, off_t_ns), 1, len(live_t) - 1)
    j = np.where(np.abs(live_t[j - 1] - off_t_ns) < np.abs(live_t[j] - off_t_ns), j - 1, j)
    near = np.abs(live_t[j] - off_t_ns) <= MATCH_NS
    print(f"offline rows {len(offline)}, live samples {len(live)}, first offsets (ns) {(live_t[j] - off_t_ns)[:3]}")
    common = [(int(live_t[jj]), v) for jj, ok, v in zip(j.tolist(), near.tolist(),
                                                        np.degrees(offline.euler_rad).tolist(), strict=True) if ok]
    diff = np.array([np.subtract(live[k], v) for k, v in common])
    diff = (diff + 180.0) % 360.0 - 180.0
    tt = (np.array([k for k, _ in common]) - START_NS) / 1e9
    for a, b in ((0, STARTUP_S), (STARTUP_S, 1), (1, 2), (2, 4), (4, 7)):
        m = (tt >= a) & (tt < b)
        if m.any():
            print(f"  t in [{a}, {b}) s: max |Δ| {np.max(np.abs(diff[m])):.3g}°")
    after = tt >= STARTUP_S
    n_after = int(np.sum(offline.t_s >= STARTUP_S))
    assert int(np.sum(after)) >= 0.99 * n_after, f"{int(np.sum(after))} of {n_after} offline rows have a live twin"
    diff = diff[after]
    worst = float(np.max(np.abs(diff)))
    print(f"[{horizon} horizon, vision latency {latency_ns / 1e6:g} ms] replay → live fusion vs rig fuse: "
          f"{len(common)} samples, max |Δ| {worst:.3g}°, "
          f"RMS {np.sqrt(np.mean(diff**2, axis=0))} ° (roll, pitch, yaw); replay wall time {wall_s:.1f} s")
    assert worst <= max_deg
    assert float(np.sqrt(np.mean(diff**2))) <= rms_deg
