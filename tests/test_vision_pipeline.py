"""Vision methods on seeded rendered frames (640×512: the physics of the full-size rig at half the pixels), and
`rig vision` on a `rig simulate` run directory.

bench/paper.py measures the same at 1280×1024 over 10–20 s; these tests keep each case to a couple of seconds.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import vision.aircraft
from fusion.conventions import (
    attitude_error_rotvec,
    euler_from_quaternion,
    quaternion_from_rotvec,
    quaternion_multiply,
    wrap_angle_rad,
)
from fusion.formats import read_attitude_csv
from fusion.motion import MotionState, make_scenario
from vision.aircraft import AircraftModel
from vision.camera import Camera, default_cameras
from vision.pipeline import (
    DEFAULT_METHOD,
    METHODS,
    VisionSettings,
    estimate_run,
    make_estimator,
    measurements_to_table,
)
from vision.sim.render import Renderer, frame_seed

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / ".venv" / "bin" / "rig"
W, H = 640, 512
RATE_HZ = 100.0

# paper-pitch, 1 s, default method (targets at 1280×1024: 0.05° RMS, 0.2° max, 0.01 rad/s rate RMS; the
# same bounds hold at half the resolution).
DEFAULT_RMS_DEG = 0.05
DEFAULT_MAX_DEG = 0.2
DEFAULT_RATE_RMS_RAD_S = 0.01
MIN_FACTOR_OVER_PAPER = 10.0
"""The default method's angle RMS must beat the paper's pipeline on the same frames by at least this factor."""
# rig-3dof, 1.5 s from t = 2 s: the reported 1σ must be honest.
MIN_WITHIN_3_SIGMA = 0.9
"""Fraction of measurements with |error| ≤ 3σ, per axis (a Gaussian gives 0.997)."""
NEES_RANGE = (0.3, 2.0)
"""RMS of error/σ per axis: 1 for an honest σ; below the range σ is inflated, above it is overconfident."""
RIG3DOF_RMS_DEG = 0.15
"""rig-3dof accuracy at this reduced resolution (the target 0.1° is for 1280×1024; bench/paper.py)."""
CLI_RMS_DEG = 0.1
"""`rig vision` on a short simulated run: per-axis RMS against truth.csv."""


def _render(model: AircraftModel, cameras: tuple[Camera, Camera], scenario: str, t_s: np.ndarray,
            seed: int) -> tuple[MotionState, list[list[np.ndarray]]]:
    truth = make_scenario(scenario).sample(t_s)
    with Renderer(model, cameras) as r:
        frames = [r.render(truth.q_eb[i], truth.position_e_m[i], seed=frame_seed(seed, i, 0))
                  for i in range(len(t_s))]
    return truth, frames


def _settings(truth: MotionState) -> VisionSettings:
    e0 = np.degrees(truth.euler_rad[0])
    p0 = truth.position_e_m[0]
    return VisionSettings(reference_euler_deg=(float(e0[0]), float(e0[1]), float(e0[2])),
                          reference_position_m=(float(p0[0]), float(p0[1]), float(p0[2])))


@pytest.fixture(scope="module")
def model() -> AircraftModel:
    return vision.aircraft.default_aircraft()


@pytest.fixture(scope="module")
def cameras() -> tuple[Camera, Camera]:
    return default_cameras(W, H)


@pytest.fixture(scope="module")
def pitch_run(model: AircraftModel, cameras: tuple[Camera, Camera]) -> tuple[np.ndarray, MotionState, list]:
    t = np.arange(round(1.0 * RATE_HZ)) / RATE_HZ
    truth, frames = _render(model, cameras, "paper-pitch", t, seed=3)
    return t, truth, frames


def _errors(method: str, t: np.ndarray, truth: MotionState, frames: list, model: AircraftModel,
            cameras: tuple[Camera, Camera]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(angle errors deg (K, 3), 1σ deg (K, 3), Euler-rate errors rad/s (K, 3), fraction ok)."""
    s = _settings(truth)
    est = make_estimator(method, cameras, model, s)
    ms = [est.process(float(t[i]), frames[i]) for i in range(len(t))]
    ok = np.array([m.ok for m in ms])
    table = measurements_to_table(ms, method, s)
    assert table.sigma_rad is not None
    assert table.euler_rate_rad_s is not None
    err = np.degrees(wrap_angle_rad(table.euler_rad - truth.euler_rad[ok]))
    rate_err = table.euler_rate_rad_s - truth.euler_rate_rad_s[ok]
    return err, np.degrees(table.sigma_rad), rate_err, float(np.mean(ok))


def test_default_method_accuracy_on_paper_pitch(pitch_run, model, cameras) -> None:
    t, truth, frames = pitch_run
    err, _, rate_err, ok = _errors(DEFAULT_METHOD, t, truth, frames, model, cameras)
    assert ok == 1.0
    rms = np.sqrt(np.mean(err**2, axis=0))
    assert np.all(rms <= DEFAULT_RMS_DEG), rms
    assert np.all(np.max(np.abs(err), axis=0) <= DEFAULT_MAX_DEG), np.max(np.abs(err), axis=0)
    rate_rms = np.sqrt(np.mean(rate_err**2, axis=0))
    assert np.all(rate_rms <= DEFAULT_RATE_RMS_RAD_S), rate_rms


@pytest.mark.slow
def test_default_method_beats_the_papers_pipeline(pitch_run, model, cameras) -> None:
    t, truth, frames = pitch_run
    err_d, *_ = _errors(DEFAULT_METHOD, t, truth, frames, model, cameras)
    err_p, *_ = _errors("paper", t, truth, frames, model, cameras)
    factor = np.sqrt(np.mean(err_p**2)) / np.sqrt(np.mean(err_d**2))
    assert factor >= MIN_FACTOR_OVER_PAPER, factor


@pytest.mark.slow
def test_sigma_is_honest_on_rig_3dof(model, cameras) -> None:
    t = 2.0 + np.arange(round(1.5 * RATE_HZ)) / RATE_HZ
    truth, frames = _render(model, cameras, "rig-3dof", t, seed=5)
    err, sigma, _, ok = _errors(DEFAULT_METHOD, t, truth, frames, model, cameras)
    assert ok > 0.95
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) <= RIG3DOF_RMS_DEG)
    within = np.mean(np.abs(err) <= 3.0 * sigma, axis=0)
    assert np.all(within >= MIN_WITHIN_3_SIGMA), within
    nees = np.sqrt(np.mean((err / sigma) ** 2, axis=0))
    assert np.all(nees >= NEES_RANGE[0]), nees
    assert np.all(nees <= NEES_RANGE[1]), nees


REF_ERROR_DEG = 0.02
"""A reference attitude error (body axes) well above the estimator's run-to-run spread (~0.002° at 640×512: any
change of the reference flips some threshold decision — a re-detection, an outlier — within a few frames)..."""
REF_ERROR_GAIN_MAX = 1.3
"""...must leave every measurement of a run off by at most this multiple of itself from the run with the true
reference: a reference error is at most a constant rotation of the output, not amplified by the model's motion
(measured here, 0.02° about body x / y / z: 1.00 / 1.16 / 1.00 at most, 0.51 / 0.98 / 0.82 of it on average
along its axis — the surface points lie on the mesh wherever the mesh was put, so the motion takes part of a roll
error out — and a pitch error adds 0.16 of itself in roll)."""


def test_a_reference_error_is_not_amplified(model, cameras) -> None:
    t = np.arange(40) / 25.0
    truth, frames = _render(model, cameras, "rig-3dof", t, seed=7)

    def run(q_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e = np.degrees(euler_from_quaternion(q_ref))
        p0 = truth.position_e_m[0]
        s = VisionSettings(reference_euler_deg=(float(e[0]), float(e[1]), float(e[2])),
                           reference_position_m=(float(p0[0]), float(p0[1]), float(p0[2])))
        table = estimate_run(cameras, model, zip(t, frames, strict=True), settings=s)
        assert table.q_eb is not None
        return np.searchsorted(t, table.t_s), table.q_eb

    idx_true, q_true = run(truth.q_eb[0])
    assert len(idx_true) == len(t)
    for axis in np.eye(3):
        delta = np.radians(REF_ERROR_DEG) * axis
        idx, q = run(quaternion_multiply(truth.q_eb[0], quaternion_from_rotvec(delta)))
        assert np.array_equal(idx, idx_true)
        diff = np.degrees(np.linalg.norm(attitude_error_rotvec(q, q_true), axis=-1))
        assert diff[0] == pytest.approx(REF_ERROR_DEG, rel=1e-3)  # the reference frame itself: the error as given
        assert np.max(diff) <= REF_ERROR_GAIN_MAX * REF_ERROR_DEG, (axis, np.max(diff))


@pytest.mark.parametrize("method", METHODS)
def test_missing_frames_are_flagged_not_fatal(pitch_run, model, cameras, method: str) -> None:
    t, truth, frames = pitch_run
    n = 30
    missing = {5: (0,), 6: (0, 1), 7: (1,), 8: (0, 1)}
    s = _settings(truth)
    est = make_estimator(method, cameras, model, s)
    ms = []
    for i in range(n):
        imgs: list[np.ndarray | None] = list(frames[i])
        for v in missing.get(i, ()):
            imgs[v] = None
        ms.append(est.process(float(t[i]), imgs))
    for i in missing:
        assert not ms[i].ok
        assert "missing_frame" in ms[i].flags
        assert np.all(np.isinf(ms[i].sigma_rad))
    after = [m for i, m in enumerate(ms) if i > max(missing)]
    if method == DEFAULT_METHOD:  # the skeleton methods may lose corners on their own (flagged, tested below)
        assert np.mean([m.ok for m in after]) >= 0.9
    # The offline run leaves them out of the table (and never crashes on them).
    pairs = [(float(t[i]), [None if v in missing.get(i, ()) else frames[i][v] for v in range(2)]) for i in range(n)]
    table = estimate_run(cameras, model, pairs, method, s)
    assert len(table.t_s) <= n - len(missing)
    assert not np.any(np.isin(np.round(table.t_s, 6), np.round(t[list(missing)], 6)))


# --- rig vision on a rig simulate run directory ------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory, model: AircraftModel) -> Iterator[Path]:
    from services.io.run_dir import build_rig, simulate_run

    mp = pytest.MonkeyPatch()
    mp.setattr(vision.aircraft, "default_aircraft", lambda **_: model)
    out = tmp_path_factory.mktemp("vision") / "run"
    cfg = build_rig(scenario="paper-pitch", duration_s=0.4, seed=2, width=W, height=H, camera_rate_hz=RATE_HZ)
    simulate_run(cfg, out)
    yield out
    mp.undo()


def _rig(*args: str) -> tuple[int, str]:
    from services.cli import app

    res = CliRunner().invoke(app, list(args))
    return res.exit_code, res.output


def _rig_process(*args: str) -> tuple[int, str]:
    """The installed `rig` (its error handling: one line on stderr, exit 2)."""
    res = subprocess.run([str(RIG), *args], capture_output=True, text=True, timeout=120, check=False)
    return res.returncode, res.stderr


def test_rig_vision_on_a_simulated_run(run_dir: Path) -> None:
    code, out = _rig("vision", str(run_dir), "--quiet")
    assert code == 0, out
    vis = read_attitude_csv(run_dir / "vision.csv")
    truth = read_attitude_csv(run_dir / "truth.csv")
    assert len(vis.t_s) == len(truth.t_s)
    np.testing.assert_allclose(vis.t_s, truth.t_s)
    err = np.degrees(wrap_angle_rad(vis.euler_rad - truth.euler_rad))
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) <= CLI_RMS_DEG)
    assert vis.sigma_rad is not None
    assert vis.euler_rate_rad_s is not None
    assert vis.q_eb is not None
    assert np.all(vis.sigma_rad > 0)
    assert {"quality", "n_points", "rms_px", "pitch_rate_bwd_deg_s"} <= set(vis.extra)
    text = (run_dir / "vision.csv").read_text()
    assert text.startswith("# rig vision --method surface")


@pytest.mark.slow
def test_rig_vision_missing_and_unreadable_frames(run_dir: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "run"
    shutil.copytree(run_dir, bad)
    (bad / "side" / "000003.png").unlink()
    (bad / "top" / "000007.png").write_bytes(b"this is not a png")
    code, out = _rig("vision", str(bad), "--out", str(bad / "v.csv"))
    assert code == 0, out
    assert "missing frame skipped" in out and "000003.png" in out
    assert "unreadable frame skipped" in out and "000007.png" in out
    vis = read_attitude_csv(bad / "v.csv")
    assert len(vis.t_s) == 40 - 2
    code, err = _rig_process("vision", str(bad), "--strict", "--quiet", "--out", str(bad / "v2.csv"))
    assert code == 2
    assert "missing frame file" in err and "000003.png" in err
    assert len(err.strip().splitlines()) == 1, err
    (bad / "side" / "000003.png").write_bytes((run_dir / "side" / "000003.png").read_bytes())
    code, err = _rig_process("vision", str(bad), "--strict", "--quiet", "--out", str(bad / "v2.csv"))
    assert code == 2
    assert "unreadable frame" in err and "000007.png" in err
    assert len(err.strip().splitlines()) == 1, err
    (bad / "frames.csv").unlink()
    code, err = _rig_process("vision", str(bad), "--quiet")
    assert code == 2
    assert "frames.csv" in err
    assert len(err.strip().splitlines()) == 1, err


def test_rig_vision_run_that_does_not_start_level(run_dir: Path, tmp_path: Path) -> None:
    """frames.csv starting at t = 0.25 s (pitch 14°): the first frame is re-acquired against the run's stored
    reference (as the vision service does), not assumed at a silent 0, 0, 0; --reference-euler-deg overrides it."""
    lines = (run_dir / "frames.csv").read_text().splitlines()
    late = tmp_path / "late"
    late.mkdir()
    (late / "rig.toml").write_text((run_dir / "rig.toml").read_text().replace(
        'path = "reference"', f'path = "{(run_dir / "reference").as_posix()}"'))
    (late / "frames.csv").write_text("\n".join([lines[0], *(
        ",".join([c if k < 2 else str(run_dir / c) for k, c in enumerate(ln.split(","))]) for ln in lines[26:36])]))
    code, out = _rig("vision", str(late), "--quiet")
    assert code == 0, out
    vis = read_attitude_csv(late / "vision.csv")
    truth = read_attitude_csv(run_dir / "truth.csv")
    np.testing.assert_allclose(vis.t_s, truth.t_s[25:35])
    assert np.degrees(truth.euler_rad[25, 1]) > 10.0
    err = np.degrees(wrap_angle_rad(vis.euler_rad - truth.euler_rad[25:35]))
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) <= CLI_RMS_DEG), err
    code, out = _rig("vision", str(late), "--quiet", "--reference-euler-deg", "0,0,0", "--out", str(late / "z.csv"))
    assert code == 0, out
    rel = read_attitude_csv(late / "z.csv")
    assert abs(np.degrees(rel.euler_rad[0, 1])) < CLI_RMS_DEG


@pytest.mark.slow
def test_rig_vision_all_frames_missing_says_so(run_dir: Path, tmp_path: Path) -> None:
    elsewhere = tmp_path / "moved"
    elsewhere.mkdir()
    (elsewhere / "rig.toml").write_text((run_dir / "rig.toml").read_text().replace(
        'path = "reference"', f'path = "{(run_dir / "reference").as_posix()}"'))
    (elsewhere / "frames.csv").write_text((run_dir / "frames.csv").read_text())  # relative paths, no images here
    code, err = _rig_process("vision", str(elsewhere), "--quiet", "--limit", "3")
    assert code == 2
    assert "no usable measurement" in err and "6 missing" in err and "top/000000.png" in err, err
    assert len(err.strip().splitlines()) == 1, err


def test_no_usable_measurement_says_why() -> None:
    """Every frame withheld (a 320×256 run: the surface patches find no room on the model): the error names the
    withheld reasons instead of only 'no usable measurement'."""
    from fusion.errors import RigInputError
    from vision.estimators.base import VisionMeasurement

    nan3 = np.full(3, np.nan)
    ms = [VisionMeasurement(i * 0.01, np.array([1.0, 0, 0, 0]), nan3, nan3, False, 0.0, 0,
                            ("few_points",) if i else ("few_points", "reacquire_failed")) for i in range(4)]
    with pytest.raises(RigInputError) as err:
        measurements_to_table(ms, "surface", VisionSettings())
    assert "no usable measurement in 4 frame(s) (withheld: few_points ×4, reacquire_failed ×1)" in str(err.value)
    assert "large enough" in str(err.value)


@pytest.mark.parametrize("method", ["surface", "paper"])
def test_images_of_another_size_than_the_rig_cameras_are_an_error(model, cameras, method: str) -> None:
    """A run directory whose rig.toml has no [cameras] (defaults 1280×1024) with 640×512 frames gave garbage
    (every frame but the first withheld, no error); now one clear line."""
    from fusion.errors import RigInputError

    est = make_estimator(method, cameras, model, VisionSettings())
    small = np.zeros((H // 2, W // 2), np.uint8)
    with pytest.raises(RigInputError, match=rf"camera 'top' image is {W // 2}×{H // 2}, but the rig file's camera"
                                            rf" is {W}×{H}"):
        est.process(0.0, [small, np.zeros((H, W), np.uint8)])
    with pytest.raises(RigInputError, match=r"camera 'side' image is .*\(not grayscale\)"):
        est.process(0.0, [np.zeros((H, W), np.uint8), np.zeros((H, W, 3), np.uint8)])


# --- loss of lock and re-acquisition (default method) ------------------------------------------------------

REACQUIRE_WITHIN_FRAMES = 3
"""After a loss of lock the default method must be ok again within this many processed frames."""


def _process(est, t: np.ndarray, frames: list, plan: dict[int, str]) -> dict:
    """Feed frames by ``plan`` (index → "none": both images missing, "skip": not fed, default: fed)."""
    out = {}
    for i in range(len(t)):
        what = plan.get(i, "img")
        if what == "skip":
            continue
        out[i] = est.process(float(t[i]), [None, None] if what == "none" else frames[i])
    return out


def test_reacquires_after_a_gap_in_fast_pitch(pitch_run, model, cameras) -> None:
    # paper-pitch at its fastest (63°/s): 20 frame pairs missing, the model pitches 11° meanwhile.
    t, truth, frames = pitch_run
    n, gap = 60, range(5, 25)
    est = make_estimator(DEFAULT_METHOD, cameras, model, _settings(truth))
    ms = _process(est, t[:n], frames, dict.fromkeys(gap, "none"))
    after = list(range(gap.stop, n))
    first_ok = next(i for i in after if ms[i].ok)
    assert first_ok - gap.stop < REACQUIRE_WITHIN_FRAMES, first_ok
    assert "reacquired" in ms[first_ok].flags
    settled = [i for i in after if i >= first_ok]
    assert all(ms[i].ok for i in settled)
    err = np.degrees(np.array([wrap_angle_rad(ms[i].euler_rad - truth.euler_rad[i]) for i in settled]))
    sigma = np.degrees(np.array([ms[i].sigma_rad for i in settled]))
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) <= DEFAULT_RMS_DEG), err
    assert np.all(np.abs(err) <= DEFAULT_MAX_DEG), err
    assert np.mean(np.abs(err) <= 3.0 * sigma) >= MIN_WITHIN_3_SIGMA
    assert not any("reacquired" in ms[i].flags for i in settled[10:])  # the flag ends once tracking settled


@pytest.mark.slow
def test_reacquires_when_frames_are_skipped_on_rig_3dof(model, cameras) -> None:
    # A live service that keeps up by processing every 20th frame for 2.6 s (the model turns up to ~8° between
    # processed frames: constant-velocity prediction and KLT alone lose lock here), then every frame again.
    t_all = 2.0 + np.arange(320) / 100.0
    fed = [i for i in range(len(t_all)) if not 40 <= i < 300 or i % 20 == 0]
    truth_all = make_scenario("rig-3dof").sample(t_all)
    _, frames_fed = _render(model, cameras, "rig-3dof", t_all[fed], seed=7)
    frames: list = [None] * len(t_all)
    for i, f in zip(fed, frames_fed, strict=True):
        frames[i] = f
    est = make_estimator(DEFAULT_METHOD, cameras, model, _settings(truth_all))
    ms = _process(est, t_all, frames, {i: "skip" for i in range(len(t_all)) if i not in fed})
    stretch = [i for i in fed if 40 <= i < 300]
    assert np.mean([ms[i].ok for i in stretch]) >= 0.8
    tail = [i for i in fed if i >= 300 + REACQUIRE_WITHIN_FRAMES]
    assert all(ms[i].ok for i in tail)
    ok_i = [i for i in fed if ms[i].ok]
    err = np.degrees(np.array([wrap_angle_rad(ms[i].euler_rad - truth_all.euler_rad[i]) for i in ok_i]))
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) <= RIG3DOF_RMS_DEG), np.sqrt(np.mean(err**2, axis=0))


def test_reacquires_half_a_turn_from_the_reference(model, cameras) -> None:
    # rig-3dof: tracking starts at t = 2 s, then the stream jumps to t = 11.5 s (yaw 180° further round).
    t = np.concatenate([2.0 + np.arange(5) / RATE_HZ, 11.5 + np.arange(10) / RATE_HZ])
    truth, frames = _render(model, cameras, "rig-3dof", t, seed=11)
    assert abs(np.degrees(wrap_angle_rad(truth.euler_rad[5, 2] - truth.euler_rad[0, 2]))) > 160.0
    est = make_estimator(DEFAULT_METHOD, cameras, model, _settings(truth))
    ms = [est.process(float(t[i]), frames[i]) for i in range(len(t))]
    assert all(m.ok for m in ms[:5])
    first_ok = next(i for i in range(5, len(t)) if ms[i].ok)
    assert first_ok - 5 < REACQUIRE_WITHIN_FRAMES, first_ok
    assert all(m.ok for m in ms[first_ok:])
    err = np.degrees(np.array([wrap_angle_rad(m.euler_rad - truth.euler_rad[i])
                               for i, m in enumerate(ms) if i >= first_ok]))
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) <= RIG3DOF_RMS_DEG), err
