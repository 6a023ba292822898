"""Vision without truth: the stored rig reference (vision.reference, `rig reference`, rig.toml [reference]).

On a rendered rig-3dof run (small images, short): `rig simulate` writes the run's reference; an estimator
anchored to it measures absolute attitude from whatever frame it starts on (first start, late start, restart),
at attitudes far from the reference; a reference captured for another model or other cameras is refused; the
vision and fusion outputs do not change when the rig file's [scenario] is wrong; and with real processes a
vision service started late, then SIGKILLed and started again, publishes an absolute first measurement.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import tomli_w

from fusion.conventions import attitude_error_rotvec, quaternion_from_euler
from fusion.formats import read_attitude_csv
from fusion.motion import make_scenario
from services.io.frames import read_frames_csv
from services.rigfile import load_rig
from vision.estimators.base import VisionSettings
from vision.estimators.surface import SurfaceEstimator
from vision.reference import capture_reference, load_reference, referenced_estimator, save_reference

WIDTH, HEIGHT = 640, 512
CAMERA_RATE_HZ = 25.0
DURATION_S = 24.0
"""Long enough for a late start and a restart of the vision service (each ~5 s to its first measurement on a
loaded machine) within the rendered frames."""
FIRST_TOL_DEG = 0.25
"""A re-acquired first measurement at 640×512 is within this of truth (measured: ≤ 0.18° over the full yaw
circle, median 0.06°; at 1280×1024 about half)."""
ABSOLUTE_TOL_DEG = FIRST_TOL_DEG
"""Real processes: the first measurement after a (re)start lands on a timing-dependent frame; wherever it lands it
is within the single-frame tolerance."""
MIRRORED_FRAMES = (275, 276, 279)
"""Frames (t = 11.00–11.16 s) whose descriptor pose was the near-planar top view's tilt-mirrored PnP solution
(13–20° off) on images rendered with one texture read per pixel: one tracking pass from it settled 1.2–1.4° off
and was published ok; tracked again until it reproduces itself it is 0.03–0.07° off (measured). With the texture
integrated over each pixel these frames may re-acquire directly; the near-level attitudes stay the hard case."""
ASSUMED_OFF_DEG = 5.0
"""Negative control: assuming the model at the reference pose in a late first frame is off by more than this."""
LATE_FRAMES = (60, 150, 240)
"""Start frames (t = 2.4, 6, 9.6 s: yaw 60°…175° away from the reference)."""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "run"
    subprocess.run([sys.executable, "-c", "from services.cli import main; main()", "simulate", "--scenario",
                    "rig-3dof", "--duration", str(DURATION_S), "--camera-rate", str(CAMERA_RATE_HZ), "--width",
                    str(WIDTH), "--height", str(HEIGHT), "--out", str(out)], check=True, capture_output=True)
    return out


def _frame(run: Path, k: int) -> tuple[float, list[Any]]:
    rows = read_frames_csv(run, ["top", "side"])
    _, t, paths = rows[k]
    return t, [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]


def _error_deg(run: Path, t_s: float, q_eb: Any) -> float:
    truth = read_attitude_csv(run / "truth.csv")
    i = int(np.argmin(np.abs(truth.t_s - t_s)))
    assert abs(truth.t_s[i] - t_s) < 1e-6
    return float(np.degrees(np.linalg.norm(attitude_error_rotvec(q_eb, truth.q_eb[i]))))


def test_simulate_writes_the_runs_reference(run_dir: Path) -> None:
    cfg = load_rig(run_dir / "rig.toml")
    assert cfg.reference_dir == (run_dir / "reference").resolve()
    ref = load_reference(cfg.reference_dir)
    ref.check_against(cfg.cameras, cfg.model, "test")
    truth = read_attitude_csv(run_dir / "truth.csv")
    assert np.degrees(np.linalg.norm(attitude_error_rotvec(ref.q_eb, truth.q_eb[0]))) < 1e-9
    assert all(len(X) >= 20 for X, _ in ref.points)
    assert all(len(d) >= 50 for d, _ in ref.keyframe)
    _, imgs = _frame(run_dir, 0)
    assert all(np.array_equal(a, b) for a, b in zip(ref.images, imgs, strict=True))


@pytest.mark.parametrize("k", LATE_FRAMES)
def test_a_late_start_measures_absolute_attitude(run_dir: Path, k: int) -> None:
    cfg = load_rig(run_dir / "rig.toml")
    ref = load_reference(cfg.reference_dir)
    t, imgs = _frame(run_dir, k)
    m = referenced_estimator(cfg.cameras, cfg.model, ref).process(t, imgs)
    assert m.ok, m.flags
    assert _error_deg(run_dir, t, m.q_eb) < FIRST_TOL_DEG
    # and it keeps tracking from there
    t2, imgs2 = _frame(run_dir, k + 1)
    est = referenced_estimator(cfg.cameras, cfg.model, ref)
    est.process(t, imgs)
    m2 = est.process(t2, imgs2)
    assert m2.ok and _error_deg(run_dir, t2, m2.q_eb) < FIRST_TOL_DEG
    # negative control: the old way (model assumed at the reference pose in the first frame processed)
    e = ref.euler_deg
    plain = SurfaceEstimator(cfg.cameras, cfg.model, VisionSettings(reference_euler_deg=(e[0], e[1], e[2])))
    m0 = plain.process(t, imgs)
    assert _error_deg(run_dir, t, m0.q_eb) > ASSUMED_OFF_DEG


def test_a_reference_for_another_model_or_cameras_is_refused(run_dir: Path, tmp_path: Path) -> None:
    from dataclasses import replace

    from fusion.errors import RigInputError

    cfg = load_rig(run_dir / "rig.toml")
    ref = load_reference(cfg.reference_dir)
    top = cfg.cameras[0]
    moved = replace(top, t_ce_m=top.t_ce_m + np.array([0.001, 0.0, 0.0]))
    with pytest.raises(RigInputError, match="another cameras"):
        ref.check_against((moved, cfg.cameras[1]), cfg.model, "x")

    class Other:
        vertices_b_m = cfg.model.vertices_b_m * 1.01
        faces = cfg.model.faces
        skeleton_b_m = cfg.model.skeleton_b_m

    with pytest.raises(RigInputError, match="another model"):
        ref.check_against(cfg.cameras, Other(), "x")
    broken = tmp_path / "broken"
    shutil.copytree(cfg.reference_dir, broken)
    (broken / "keyframe_side.npz").write_bytes(b"not an npz")
    with pytest.raises(RigInputError, match=r"keyframe_side\.npz"):
        load_reference(broken)


def test_a_reference_captured_at_another_frame_and_attitude(run_dir: Path, tmp_path: Path) -> None:
    """What a lab does: a frame pair and the attitude it was at (here the truth stands in for the
    inclinometer); the run's first frame is then measured against that reference."""
    cfg = load_rig(run_dir / "rig.toml")
    truth = read_attitude_csv(run_dir / "truth.csv")
    k = 100
    t, imgs = _frame(run_dir, k)
    i = int(np.argmin(np.abs(truth.t_s - t)))
    ref = capture_reference(cfg.cameras, cfg.model, imgs, truth.q_eb[i], np.zeros(3),
                            given_attitude_deg=np.degrees(truth.euler_rad[i]))
    save_reference(ref, tmp_path / "ref100")
    ref2 = load_reference(tmp_path / "ref100")
    t0, imgs0 = _frame(run_dir, 0)
    m = referenced_estimator(cfg.cameras, cfg.model, ref2).process(t0, imgs0)
    assert m.ok and _error_deg(run_dir, t0, m.q_eb) < FIRST_TOL_DEG


def _rig(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", "from services.cli import main; main()", *args], cwd=cwd,
                          capture_output=True, text=True, check=False)


def _with_wrong_scenario(run_dir: Path, path: Path) -> Path:
    data = tomllib.loads((run_dir / "rig.toml").read_text(encoding="utf-8"))
    data["scenario"] = make_scenario("paper-pitch").to_dict()  # valid, but not this run's motion
    data["reference"] = {"path": str((run_dir / "reference").resolve())}
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return path


def test_rig_vision_and_fuse_do_not_read_the_scenario(run_dir: Path, tmp_path: Path) -> None:
    wrong_rig = _with_wrong_scenario(run_dir, tmp_path / "wrong.toml")
    assert load_rig(wrong_rig).scenario is not None  # a valid, but wrong, scenario
    outs = {}
    for label, rig in (("right", run_dir / "rig.toml"), ("wrong", wrong_rig)):
        vis = tmp_path / f"vision_{label}.csv"
        r = _rig("vision", str(run_dir), "--rig", str(rig), "--out", str(vis), "--limit", "40", "--quiet")
        assert r.returncode == 0, r.stderr
        fused = tmp_path / f"fused_{label}.csv"
        r = _rig("fuse", "--imu", str(run_dir / "imu.csv"), "--vision", str(vis), "--out", str(fused))
        assert r.returncode == 0, r.stderr
        outs[label] = (read_attitude_csv(vis), read_attitude_csv(fused))
    for a, b in zip(outs["right"], outs["wrong"], strict=True):
        assert np.array_equal(a.t_s, b.t_s) and np.array_equal(a.euler_rad, b.euler_rad)
        assert np.array_equal(a.sigma_rad, b.sigma_rad)
    vis = outs["right"][0]
    truth = read_attitude_csv(run_dir / "truth.csv")
    err = np.degrees(np.linalg.norm(attitude_error_rotvec(vis.q_eb, truth.q_eb[: len(vis.t_s)]), axis=1))
    assert np.max(err) < FIRST_TOL_DEG


def test_reference_cli_capture_show_check(run_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "lab"
    shutil.copytree(run_dir, run, ignore=shutil.ignore_patterns("reference"))
    data = tomllib.loads((run / "rig.toml").read_text(encoding="utf-8"))
    del data["reference"]
    (run / "rig.toml").write_text(tomli_w.dumps(data), encoding="utf-8")
    r = _rig("reference", "show", "--rig", str(run / "rig.toml"))
    assert r.returncode == 2 and "no [reference]" in r.stderr
    r = _rig("reference", "capture", "--rig", str(run / "rig.toml"), "--attitude", "0,0,0", "--no-register")
    assert r.returncode == 0, r.stderr
    assert load_rig(run / "rig.toml").reference_dir == (run / "reference").resolve()
    r = _rig("reference", "check", "--rig", str(run / "rig.toml"), "--run", str(run), "--frame", "150")
    assert r.returncode == 0, r.stderr + r.stdout
    assert "ok" in r.stdout
    r = _rig("reference", "capture", "--rig", str(run / "rig.toml"), "--attitude", "0,0", "--no-register")
    assert r.returncode == 2 and "--attitude" in r.stderr


@pytest.mark.parametrize("k", MIRRORED_FRAMES)
def test_reacquisition_from_a_mirrored_descriptor_pose(run_dir: Path, k: int) -> None:
    cfg = load_rig(run_dir / "rig.toml")
    ref = load_reference(cfg.reference_dir)
    t, imgs = _frame(run_dir, k)
    m = referenced_estimator(cfg.cameras, cfg.model, ref).process(t, imgs)
    assert m.ok, m.flags
    assert _error_deg(run_dir, t, m.q_eb) < FIRST_TOL_DEG


def test_an_unverified_reacquisition_is_withheld(run_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A re-acquired pose is published ok only once tracking from it reproduces it: allowed a single pass
    (never verified), the frame is withheld and the next one re-acquired again."""
    import vision.estimators.surface.estimator as surface_estimator

    cfg = load_rig(run_dir / "rig.toml")
    ref = load_reference(cfg.reference_dir)
    monkeypatch.setattr(surface_estimator, "_REACQ_PASSES", 1)
    est = referenced_estimator(cfg.cameras, cfg.model, ref)
    for k in (MIRRORED_FRAMES[0], MIRRORED_FRAMES[0] + 1):
        t, imgs = _frame(run_dir, k)
        m = est.process(t, imgs)
        assert not m.ok and "reacquire_unverified" in m.flags, m.flags


def test_the_registration_sigma_is_carried_into_the_measurement_sigma(run_dir: Path) -> None:
    """The registered reference pose's 1σ is an error every measurement inherits (a common bias): it enters each
    measurement's covariance. The attitude moves only within the measurement's own 1σ: a re-acquired frame is
    verified against its 1σ, so a larger one can end its re-tracking a pass earlier (measured 0.0006°)."""
    from dataclasses import replace

    from vision.estimators.base import rotvec_sigma_rad

    cfg = load_rig(run_dir / "rig.toml")
    ref = load_reference(cfg.reference_dir)
    t, imgs = _frame(run_dir, LATE_FRAMES[0])
    plain = referenced_estimator(cfg.cameras, cfg.model, ref).process(t, imgs)
    sigma_reg_deg = 0.2
    registered = replace(ref, registration={"registered": True, "sigma_rot_deg": [sigma_reg_deg] * 3,
                                            "sigma_pos_m": [1e-3] * 3})
    m = referenced_estimator(cfg.cameras, cfg.model, registered).process(t, imgs)
    assert plain.ok and m.ok, (plain.flags, m.flags)
    sig_plain, sig_reg = np.degrees(rotvec_sigma_rad(plain.cov_rotvec_rad2)), np.degrees(rotvec_sigma_rad(
        m.cov_rotvec_rad2))
    moved_deg = np.degrees(np.linalg.norm(attitude_error_rotvec(m.q_eb, plain.q_eb)))
    assert moved_deg <= float(np.min(sig_plain)), (moved_deg, sig_plain)
    assert np.all(sig_reg >= sigma_reg_deg) and np.all(sig_plain < 0.5 * sigma_reg_deg), (sig_plain, sig_reg)


REGISTER_FRAME = 60
"""A frame where the model is pitched and rolled (registration is weakest for a level model: docs/vision.md)."""
NOMINAL_OFF_DEG = 2.0
"""The attitude given to ``rig reference capture`` is this far off the truth, in every axis."""
REGISTERED_GAIN = 3.0
"""Registration brings the stored attitude at least this many times closer to the truth than the nominal one."""
PHOTOMETRIC_TOL_DEG = 0.03
"""...and, with the photometric stage against the model's texture, within this of the truth at 640×512."""


@pytest.mark.slow
def test_reference_cli_capture_registers_the_model(run_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "lab"
    shutil.copytree(run_dir, run, ignore=shutil.ignore_patterns("reference"))
    data = tomllib.loads((run / "rig.toml").read_text(encoding="utf-8"))
    del data["reference"]
    (run / "rig.toml").write_text(tomli_w.dumps(data), encoding="utf-8")
    truth = read_attitude_csv(run / "truth.csv")
    t_s, _ = _frame(run, REGISTER_FRAME)
    k = int(np.argmin(np.abs(truth.t_s - t_s)))
    q_true = quaternion_from_euler(truth.euler_rad[k])
    nominal = np.degrees(truth.euler_rad[k]) + NOMINAL_OFF_DEG
    r = _rig("reference", "capture", "--rig", str(run / "rig.toml"), "--run", str(run), "--frame",
             str(REGISTER_FRAME), "--attitude", ",".join(f"{x:.6f}" for x in nominal))
    assert r.returncode == 0, r.stderr
    ref = load_reference(run / "reference")
    off_nominal = np.degrees(np.linalg.norm(attitude_error_rotvec(quaternion_from_euler(np.radians(nominal)), q_true)))
    off_registered = np.degrees(np.linalg.norm(attitude_error_rotvec(ref.q_eb, q_true)))
    assert off_registered * REGISTERED_GAIN < off_nominal, (off_registered, off_nominal)
    assert ref.registration["method"] == "photometric", ref.registration["message"]
    assert off_registered <= PHOTOMETRIC_TOL_DEG, ref.registration["message"]


# --- real processes: late start and restart of the vision service ---------------------------------------

LATE_START_T_S = 2.0
"""The vision service is started once the sim clock is past this (s)."""
FIRST_MEASUREMENT_TIMEOUT_S = 60.0


@pytest.mark.slow
def test_vision_service_late_start_and_restart_is_absolute(run_dir: Path, tmp_path: Path) -> None:
    """sim (the right rig file) owns the clock; vision runs from a rig file with a wrong [scenario]. Started
    late, and SIGKILLed and started again, its first measurement is ok and absolute."""
    import zenoh
    from test_services_helpers import router, spawn, stop, wait_until

    from services.runtime.messages import Clock, Truth, VisionAttitude, decode, topics
    from services.runtime.zenoh_config import ZenohSettings

    rig_name = "reftest"
    wrong_rig = _with_wrong_scenario(run_dir, tmp_path / "wrong.toml")
    truth_csv = read_attitude_csv(run_dir / "truth.csv")
    with router(tmp_path) as endpoint:
        common = ["--connect", endpoint, "--rig", rig_name]
        procs: list[subprocess.Popen[bytes]] = []
        try:
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as session:
                t = topics(rig_name)
                truth_sub = session.declare_subscriber(t.truth, zenoh.handlers.RingChannel(10))
                clock_sub = session.declare_subscriber(t.clock, zenoh.handlers.RingChannel(10))
                vis_sub = session.declare_subscriber(t.vision, zenoh.handlers.FifoChannel(10_000))
                procs.append(spawn(["service", "sim", "--config", str(run_dir / "rig.toml"), *common],
                                   tmp_path / "sim.log"))

                def sim_past(t_s: float) -> bool:
                    s = truth_sub.try_recv()
                    return s is not None and decode(bytes(s.payload.to_bytes()), Truth).t_s > t_s

                wait_until(lambda: sim_past(LATE_START_T_S), FIRST_MEASUREMENT_TIMEOUT_S, "the sim clock")
                clock = decode(bytes(wait_until(clock_sub.try_recv, 10.0, "a clock message").payload.to_bytes()),
                               Clock)
                results = []
                for attempt in ("late start", "restart"):
                    vision = spawn(["service", "vision", "--config", str(wrong_rig), "--path", str(run_dir),
                                    *common], tmp_path / f"vision_{attempt.replace(' ', '_')}.log")
                    procs.append(vision)
                    sample = wait_until(vis_sub.try_recv, FIRST_MEASUREMENT_TIMEOUT_S, f"vision after {attempt}")
                    first = decode(bytes(sample.payload.to_bytes()), VisionAttitude)
                    results.append((attempt, first, (first.t_ns - clock.start_ns) / 1e9))
                    vision.send_signal(signal.SIGKILL)
                    vision.wait(10)
                    while vis_sub.try_recv() is not None:
                        pass
        finally:
            for p in procs:
                stop(p)
    sim_log = (tmp_path / "sim.log").read_text(encoding="utf-8")
    assert "clock" in sim_log
    t_firsts = []
    for attempt, first, t_s in results:
        assert first.ok, (attempt, first.flags)
        k = int(np.argmin(np.abs(truth_csv.t_s - t_s)))  # the frame's capture time on the sim clock
        assert abs(truth_csv.t_s[k] - t_s) < 1e-3, (attempt, t_s)
        err = float(np.degrees(np.linalg.norm(attitude_error_rotvec(np.array(first.q_eb()), truth_csv.q_eb[k]))))
        print(f"{attempt}: first measurement at t = {t_s:.3f} s, error {err:.4f} deg")
        assert err < ABSOLUTE_TOL_DEG, (attempt, err)
        assert t_s > LATE_START_T_S, (attempt, t_s)
        t_firsts.append(t_s)
    assert t_firsts[1] > t_firsts[0]
