"""`rig simulate` and rig.toml: real rendered run directories, read back with the CSV readers."""

from __future__ import annotations

import csv
import subprocess
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import vision.aircraft
from fusion.conventions import matrix_from_quaternion
from fusion.errors import RigInputError
from fusion.formats import read_attitude_csv, read_imu_csv, write_imu_csv
from fusion.motion import make_scenario
from services.cli import app
from services.cli.simulate import PNG_BYTES_PER_PIXEL
from services.io.run_dir import build_rig, simulate_run
from services.rigfile import dump_rig, load_rig, rig_toml_text
from vision.aircraft import AircraftModel
from vision.camera import default_cameras
from vision.sim.render import RenderSettings

W, H = 320, 256
"""Image size of the small runs (speed); one test renders 1280×1024."""
CAMERA_RATE_HZ = 50.0
IMU_RATE_HZ = 400.0
DURATION_S = 0.4
SEED = 7

TRUTH_ANGLE_TOL_DEG = 2e-6
"""truth.csv is written with 6 decimals (deg): it must equal the scenario to that resolution."""
TRUTH_RATE_TOL_DEG_S = 2e-6
MIN_GYRO_TRUTH_CORRELATION = 0.99
"""Pitch-rate gyro vs truth over the swing (the mpu6050's ±20 °/s turn-on bias shifts, it does not decorrelate)."""
ACCEL_NORM_TOL_M_S2 = 0.6
"""|mean specific force| − g at the pivot (accelerometer bias of the preset, ≈ ±0.5 m/s²)."""
MIN_MODEL_LOCAL_STD_DN = 12.0
"""Mean 5×5 local standard deviation over the jet's (eroded) silhouette: paint, panel lines, roundels."""
MODEL_TO_BACKGROUND_TEXTURE = 3.0
"""...and at least this many times the background's (tunnel floor/wall + sensor noise)."""
CHANGE_DN = 18
"""A pixel "shows the model" if it differs from the model-free frame by more than this: above the largest
difference the bounded (Irwin–Hall, |g| ≤ 3.46σ) sensor noise of two frames can make at grey ≤ 200."""
MIN_FOOTPRINT_IN_SILHOUETTE = 0.995
"""Changed pixels must lie inside the projected silhouette (dilated 2 px): the jet is drawn where it is."""
MIN_SILHOUETTE_CHANGED = 0.7
"""...and most of the silhouette must be changed (paint differs from the floor/wall behind it)."""
GENERIC_PAINT_TO_BACKGROUND_TEXTURE = 1.5
"""A bare user mesh gets the generic painted-panel texture: sparser than the Hawk's, still above the background."""
MIN_SPAN_FRACTION = 0.5
"""At 1280×1024 the ≈1 m jet spans at least half the frame width in both views."""
PNG_SIZE_TOLERANCE = 0.15
"""The up-front size estimate of `rig simulate` is within this fraction of the frames it writes."""

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / ".venv" / "bin" / "rig"
runner = CliRunner()


@pytest.fixture(scope="module", autouse=True)
def _cached_hawk() -> Iterator[AircraftModel]:
    """Build the procedural Hawk once for the module (≈3 s each time otherwise)."""
    model = vision.aircraft.default_aircraft()
    mp = pytest.MonkeyPatch()
    mp.setattr(vision.aircraft, "default_aircraft", lambda **_: model)
    yield model
    mp.undo()


def _simulate(*args: str) -> None:
    result = runner.invoke(app, ["simulate", "--quiet", *args])
    if result.exit_code != 0:
        raise AssertionError(f"rig simulate {' '.join(args)} failed: {result.output}\n{result.exception!r}")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo's invocation form (--imu, --camera-rate, --imu-rate, --width, --height)."""
    out = tmp_path_factory.mktemp("run") / "paper"
    _simulate("--scenario", "paper-pitch", "--duration", str(DURATION_S), "--out", str(out), "--seed", str(SEED),
              "--imu", "mpu6050", "--camera-rate", str(CAMERA_RATE_HZ), "--imu-rate", str(IMU_RATE_HZ),
              "--width", str(W), "--height", str(H))
    return out


def _frames(run: Path) -> list[dict[str, str]]:
    with (run / "frames.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def _silhouette(model: AircraftModel, cam: object, q_eb: np.ndarray, z_m: float, shape: tuple[int, int]) -> np.ndarray:
    """Mask (uint8 0/255) of the model's projected triangles (camera.project, i.e. cv2.projectPoints)."""
    R = matrix_from_quaternion(q_eb)
    uv = cam.project(model.vertices_b_m @ R.T + np.array([0.0, 0.0, z_m]))  # type: ignore[attr-defined]
    mask = np.zeros(shape, np.uint8)
    for tri in np.round(uv[model.faces] * 16).astype(np.int32):  # one by one: fillPoly's even-odd rule would
        cv2.fillConvexPoly(mask, tri, 255, lineType=cv2.LINE_8, shift=4)  # cancel overlapping faces
    return mask


def _texture_stats(img: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(mean 5×5 local std inside the eroded silhouette, the same well outside it), DN."""
    f = img.astype(np.float64)
    mean = cv2.blur(f, (5, 5))
    std = np.sqrt(np.maximum(cv2.blur(f * f, (5, 5)) - mean * mean, 0.0))
    inner = cv2.erode(mask, np.ones((5, 5), np.uint8)) > 0
    outer = cv2.dilate(mask, np.ones((15, 15), np.uint8)) == 0
    return float(std[inner].mean()), float(std[outer].mean())


def test_run_dir_is_valid_and_truth_matches_the_scenario(run_dir: Path) -> None:
    n = round(DURATION_S * CAMERA_RATE_HZ)
    truth = read_attitude_csv(run_dir / "truth.csv")
    np.testing.assert_allclose(truth.t_s, np.arange(n) / CAMERA_RATE_HZ, atol=1e-9)
    st = make_scenario("paper-pitch").sample(truth.t_s)
    assert np.max(np.abs(np.degrees(truth.euler_rad - st.euler_rad))) < TRUTH_ANGLE_TOL_DEG
    assert truth.euler_rate_rad_s is not None and truth.q_eb is not None and truth.body_rate_rad_s is not None
    assert np.max(np.abs(np.degrees(truth.euler_rate_rad_s - st.euler_rate_rad_s))) < TRUTH_RATE_TOL_DEG_S
    np.testing.assert_allclose(truth.q_eb, st.q_eb, atol=1e-8)
    np.testing.assert_allclose(truth.body_rate_rad_s, st.omega_b_rad_s, atol=1e-7)
    assert np.degrees(truth.euler_rad[:, 1]).max() > 15.0  # the swing is really in the file

    imu = read_imu_csv(run_dir / "imu.csv")
    assert len(imu) == round(DURATION_S * IMU_RATE_HZ)
    np.testing.assert_allclose(np.diff(imu.t_s), 1.0 / IMU_RATE_HZ, atol=1e-6)
    gyro_truth = make_scenario("paper-pitch").sample(imu.t_s).omega_b_rad_s
    assert np.corrcoef(imu.gyro_rad_s[:, 1], gyro_truth[:, 1])[0, 1] > MIN_GYRO_TRUTH_CORRELATION
    assert abs(np.linalg.norm(imu.accel_m_s2.mean(axis=0)) - 9.80665) < ACCEL_NORM_TOL_M_S2

    rows = _frames(run_dir)
    assert list(rows[0]) == ["index", "t_s", "top", "side"]
    assert [int(r["index"]) for r in rows] == list(range(n))
    np.testing.assert_allclose([float(r["t_s"]) for r in rows], truth.t_s, atol=1e-9)
    for r in rows:
        assert (run_dir / r["top"]).is_file() and (run_dir / r["side"]).is_file()

    cfg = load_rig(run_dir / "rig.toml")
    assert cfg.scenario is not None and cfg.scenario.name == "paper-pitch"
    assert (cfg.imu.preset, cfg.imu.rate_hz, cfg.run.camera_rate_hz, cfg.run.seed) == (
        "mpu6050", IMU_RATE_HZ, CAMERA_RATE_HZ, SEED)
    for got, want in zip(cfg.cameras, default_cameras(W, H), strict=True):
        assert got.to_dict() == want.to_dict()


def test_images_show_a_textured_jet_in_both_views(run_dir: Path, _cached_hawk: AircraftModel) -> None:  # noqa: PT019
    truth = read_attitude_csv(run_dir / "truth.csv")
    rows = _frames(run_dir)
    cfg = load_rig(run_dir / "rig.toml")
    assert truth.q_eb is not None
    from vision.sim.render import Renderer

    with Renderer(_cached_hawk, cfg.cameras, cfg.render) as r:  # the tunnel alone: the model 100 m up
        empty = r.render(np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, -100.0]), seed=12345)
    for i in (0, len(rows) // 2, len(rows) - 1):
        for cam, bg in zip(cfg.cameras, empty, strict=True):
            img = cv2.imread(str(run_dir / rows[i][cam.name]), cv2.IMREAD_UNCHANGED)
            assert img is not None and img.dtype == np.uint8 and img.shape == (H, W)
            mask = _silhouette(_cached_hawk, cam, truth.q_eb[i], float(truth.extra["z_m"][i]), img.shape)
            inside, outside = _texture_stats(img, mask)
            assert inside > MIN_MODEL_LOCAL_STD_DN, (i, cam.name, inside)
            assert inside > MODEL_TO_BACKGROUND_TEXTURE * outside, (i, cam.name, inside, outside)
            changed = np.abs(img.astype(np.int16) - bg.astype(np.int16)) > CHANGE_DN
            near = cv2.dilate(mask, np.ones((5, 5), np.uint8)) > 0
            assert (changed & near).sum() >= MIN_FOOTPRINT_IN_SILHOUETTE * changed.sum(), (i, cam.name)
            assert changed[mask > 0].mean() > MIN_SILHOUETTE_CHANGED, (i, cam.name, changed[mask > 0].mean())


def test_same_seed_same_bytes_other_seed_other_noise(tmp_path: Path) -> None:
    args = ["--scenario", "rig-3dof", "--duration", "0.06", "--camera-rate", "50", "--width", "160",
            "--height", "128"]
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        _simulate(*args, "--out", str(tmp_path / name), "--seed", seed)
    files = ["rig.toml", "truth.csv", "imu.csv", "frames.csv", "top/000000.png", "side/000002.png"]
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    for f in ("imu.csv", "top/000000.png", "side/000002.png"):
        assert (tmp_path / "a" / f).read_bytes() != (tmp_path / "c" / f).read_bytes(), f
    assert (tmp_path / "a" / "truth.csv").read_bytes() == (tmp_path / "c" / "truth.csv").read_bytes()


def test_no_images_writes_truth_and_imu_only(tmp_path: Path) -> None:
    from imu.presets import get_preset
    from imu.simulator import simulate_imu

    out = tmp_path / "long"
    _simulate("--scenario", "heave", "--duration", "45", "--out", str(out), "--no-images", "--imu", "bmi088",
              "--imu-rate", "200", "--lever-arm", "0.1,0,-0.05", "--seed", "9")
    assert sorted(p.name for p in out.iterdir()) == ["imu.csv", "rig.toml", "truth.csv"]
    cfg = load_rig(out / "rig.toml")
    assert cfg.run.images is False and cfg.imu.lever_arm_b_m == (0.1, 0.0, -0.05)
    truth = read_attitude_csv(out / "truth.csv")
    assert len(truth) == 4500 and truth.extra["z_m"].min() < -0.7  # heave is in the truth
    # the chunked (progress) IMU stream is the imu simulator's one-shot stream
    got = read_imu_csv(out / "imu.csv")
    want = simulate_imu(make_scenario("heave"), rate_hz=200.0, duration_s=45.0, model=get_preset("bmi088"),
                        lever_arm_b_m=(0.1, 0.0, -0.05), seed=9)
    write_imu_csv(tmp_path / "want.csv", want)
    ref = read_imu_csv(tmp_path / "want.csv")
    assert len(got) == 9000
    np.testing.assert_array_equal(got.gyro_rad_s, ref.gyro_rad_s)
    np.testing.assert_array_equal(got.accel_m_s2, ref.accel_m_s2)


def test_user_mesh_and_skeleton(tmp_path: Path) -> None:
    import trimesh

    # a 0.8 × 0.5 × 0.12 m slab in millimetres, mesh axes forward-left-up (FLU)
    trimesh.creation.box(extents=(800.0, 500.0, 120.0)).export(tmp_path / "slab.stl")
    (tmp_path / "slab.toml").write_text(
        'units = "mm"\naxes = ["x", "-y", "-z"]\norigin = [0.0, 0.0, 0.0]\n[skeleton]\n'
        "nose = [400.0, 0.0, 0.0]\nleft_wing_tip = [0.0, 250.0, 0.0]\nright_wing_tip = [0.0, -250.0, 0.0]\n"
        "hs_mid = [-350.0, 0.0, 0.0]\nfin_tip = [-350.0, 0.0, 60.0]\ntail = [-400.0, 0.0, 0.0]\n")
    out = tmp_path / "run"
    _simulate("--scenario", "rig-3dof", "--duration", "0.04", "--camera-rate", "50", "--out", str(out),
              "--mesh", str(tmp_path / "slab.stl"), "--skeleton", str(tmp_path / "slab.toml"),
              "--width", str(W), "--height", str(H))
    text = (out / "rig.toml").read_text()
    assert 'mesh = "../slab.stl"' in text and 'skeleton = "../slab.toml"' in text
    cfg = load_rig(out / "rig.toml")
    np.testing.assert_allclose(cfg.model.bounds_b_m, [[-0.4, -0.25, -0.06], [0.4, 0.25, 0.06]], atol=1e-9)
    np.testing.assert_allclose(cfg.model.skeleton_b_m["left_wing_tip"], [0.0, -0.25, 0.0])  # FLU left = −y FRD
    truth = read_attitude_csv(out / "truth.csv")
    assert truth.q_eb is not None
    for cam in cfg.cameras:
        img = cv2.imread(str(out / cam.name / "000001.png"), cv2.IMREAD_UNCHANGED)
        mask = _silhouette(cfg.model, cam, truth.q_eb[1], 0.0, img.shape)
        inside, outside = _texture_stats(img, mask)
        assert inside > GENERIC_PAINT_TO_BACKGROUND_TEXTURE * outside, (cam.name, inside, outside)


@pytest.mark.parametrize(("edit", "needle"), [
    (('units = "mm"', 'units = "m"'), "model is 800 m across with units = 'm' — wrong units?"),
    (('units = "mm"', 'units = "in"'), "model is 20.32 m across"),
    (("fin_tip = [-350.0, 0.0, 60.0]", "fin_tip = [-350.0, 0.0, -260.0]"), "skeleton.fin_tip = [-350.0, 0.0, -260.0]"
     " is off the mesh"),
])
def test_user_mesh_in_wrong_units_or_skeleton_off_the_mesh_is_refused_at_once(
        tmp_path: Path, edit: tuple[str, str], needle: str) -> None:
    """A mesh in mm read as metres used to build a 1 km generic texture (hours); now one line, at once."""
    import time

    import trimesh

    trimesh.creation.box(extents=(800.0, 500.0, 120.0)).export(tmp_path / "slab.stl")
    text = ('units = "mm"\naxes = ["x", "-y", "-z"]\n[skeleton]\n'
            "nose = [400.0, 0.0, 0.0]\nleft_wing_tip = [0.0, 250.0, 0.0]\nright_wing_tip = [0.0, -250.0, 0.0]\n"
            "hs_mid = [-350.0, 0.0, 0.0]\nfin_tip = [-350.0, 0.0, 60.0]\ntail = [-400.0, 0.0, 0.0]\n")
    assert edit[0] in text
    (tmp_path / "slab.toml").write_text(text.replace(*edit))
    t0 = time.perf_counter()
    with pytest.raises(RigInputError) as err:
        vision.aircraft.load_aircraft(tmp_path / "slab.stl", tmp_path / "slab.toml")
    assert time.perf_counter() - t0 < 5.0
    assert needle in str(err.value) and "slab" in str(err.value), str(err.value)


@pytest.mark.slow
def test_full_resolution_frames(tmp_path: Path, _cached_hawk: AircraftModel) -> None:  # noqa: PT019
    out = tmp_path / "full"
    calls: list[tuple[str, int, int]] = []
    cfg = build_rig(scenario="paper-pitch", duration_s=0.03, camera_rate_hz=100.0)
    result = simulate_run(cfg, out, progress=lambda stage, done, total: calls.append((stage, done, total)))
    assert (result.n_frames, result.images) == (3, True)
    assert calls[-1] == ("frames", 3, 3) and ("imu", 1, 1) in calls
    rows = _frames(out)
    assert len(rows) == 3
    truth = read_attitude_csv(out / "truth.csv")
    assert truth.q_eb is not None
    for cam in load_rig(out / "rig.toml").cameras:
        img = cv2.imread(str(out / rows[2][cam.name]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (1024, 1280) and img.dtype == np.uint8
        mask = _silhouette(_cached_hawk, cam, truth.q_eb[2], 0.0, img.shape)
        cols = np.flatnonzero(mask.any(axis=0))
        assert cols[-1] - cols[0] > MIN_SPAN_FRACTION * 1280, cam.name
        inside, outside = _texture_stats(img, mask)
        assert inside > MODEL_TO_BACKGROUND_TEXTURE * outside, (cam.name, inside, outside)
    # what `rig simulate` says up front about the images' size holds for these frames
    per_px = sum(p.stat().st_size for p in out.glob("*/0*.png")) / (6 * 1280 * 1024)
    assert abs(per_px / PNG_BYTES_PER_PIXEL["tunnel"] - 1.0) < PNG_SIZE_TOLERANCE, per_px
    # ... and without the tunnel (the noise clipped at black compresses): one frame pair
    dark = tmp_path / "dark"
    cfg = build_rig(scenario="paper-pitch", duration_s=0.01, camera_rate_hz=100.0,
                    render=RenderSettings(background="none"))
    simulate_run(cfg, dark)
    per_px = sum(p.stat().st_size for p in dark.glob("*/0*.png")) / (2 * 1280 * 1024)
    assert abs(per_px / PNG_BYTES_PER_PIXEL["none"] - 1.0) < PNG_SIZE_TOLERANCE, per_px


def test_profile_csv_and_overwrite_rules(tmp_path: Path) -> None:
    src = tmp_path / "in"
    _simulate("--scenario", "rig-3dof", "--duration", "1", "--out", str(src), "--no-images")
    out = tmp_path / "replay"
    _simulate("--profile", str(src / "truth.csv"), "--duration", "0.8", "--out", str(out), "--no-images")
    cfg = load_rig(out / "rig.toml")
    assert 'path = "profile.csv"' in (out / "rig.toml").read_text()
    a = read_attitude_csv(src / "truth.csv")
    b = read_attitude_csv(out / "truth.csv")
    assert cfg.scenario is not None and len(b) == 80
    np.testing.assert_allclose(b.euler_rad, a.euler_rad[:80], atol=1e-7)
    # a previous run is overwritten; any other non-empty directory needs --force
    _simulate("--scenario", "static", "--duration", "0.5", "--out", str(out), "--no-images")
    assert load_rig(out / "rig.toml").scenario.name == "static"  # type: ignore[union-attr]
    assert not (out / "profile.csv").exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    result = runner.invoke(app, ["simulate", "--duration", "0.1", "--out", str(other), "--no-images", "--quiet"])
    assert isinstance(result.exception, RigInputError) and "--force" in str(result.exception)
    _simulate("--duration", "0.1", "--out", str(other), "--no-images", "--force")
    assert (other / "notes.txt").read_text() == "keep" and (other / "truth.csv").is_file()


def test_rig_toml_round_trip_and_errors(tmp_path: Path) -> None:
    cfg = build_rig(scenario="heave", duration_s=3.0, seed=2, imu_preset="adis16448", imu_rate_hz=1000.0,
                    imu_faults=[{"kind": "bias-step", "t_s": 1.0, "sensor": "gyro", "axis": 1, "step": 0.01}],
                    width=640, height=512)
    p = tmp_path / "rig.toml"
    dump_rig(cfg, p)
    extra = '\n[zenoh]\nmode = "peer"\nconnect = ["tcp/127.0.0.1:7447"]\n\n[services.imu]\nsource = "csv"\n'
    p.write_text(p.read_text() + extra)
    back = load_rig(p)
    assert back.extra_tables == {"zenoh": {"mode": "peer", "connect": ["tcp/127.0.0.1:7447"]},
                                 "services": {"imu": {"source": "csv"}}}
    assert back.imu.faults[0]["kind"] == "bias-step" and back.run.seed == 2
    assert back.cameras[0].t_ce_m[2] > 3.0  # raised for the heave
    assert rig_toml_text(back, tmp_path) == rig_toml_text(load_rig(p), tmp_path)
    dump_rig(back, tmp_path / "again.toml")
    assert load_rig(tmp_path / "again.toml").extra_tables == back.extra_tables

    from services.nodes.imu import sim_spec_from_rig

    assert back.scenario is not None
    spec = sim_spec_from_rig(load_rig(p).imu, back.scenario)
    assert (spec.preset, spec.rate_hz, len(spec.faults)) == ("adis16448", 1000.0, 1)

    bad = {
        "[bogus]\nx = 1\n": "bogus",
        "[imu]\nrate = 100\n": "[imu]: unknown key(s) rate",
        "[run]\nduration_s = -1.0\n": "duration_s",
        "[render]\nsamples = 3\n": "samples",
        "[cameras.top]\nname = \"top\"\n": "[cameras.side]",
        "[model]\nmesh = \"missing.stl\"\nskeleton = \"missing.toml\"\n": "missing.stl",
        "[scenario]\nname = \"paper-pitch\"\npitch_amp = 3\n": "pitch_amp",
        "[rig]\nname = 3\n": "name",
    }
    for text, needle in bad.items():
        f = tmp_path / "bad.toml"
        f.write_text(text)
        with pytest.raises(RigInputError) as err:
            load_rig(f)
        assert str(f) in str(err.value) and needle in str(err.value), (text, str(err.value))


@pytest.mark.parametrize(("args", "needle"), [
    (["--scenario", "loop-the-loop", "--duration", "1"], "unknown scenario"),
    (["--duration", "-2"], "--duration"),
    (["--duration", "1", "--mesh", "x.stl"], "--skeleton"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    proc = subprocess.run([str(RIG), "simulate", "--out", str(tmp_path / "o"), *args],
                          check=False, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rig: error:") and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_frames_csv_of_another_simulator(tmp_path: Path) -> None:
    """frames.csv as the CSV rules (README: File formats) allow it: a comment, CRLF, spaces after commas, columns
    reordered, an extra column; errors name the file's real line (comment lines counted)."""
    from services.io.frames import read_frames_csv

    f = tmp_path / "frames.csv"
    f.write_bytes(b"# other simulator\r\nindex, t_s, side, top, exposure_ms\r\n"
                  b"1, 0.0, cam_side/a.png, cam_top/a.png, 2\r\n\r\n# pause\r\n"
                  b"2, 0.04, cam_side/b.png, cam_top/b.png, 2\r\n")
    rows = read_frames_csv(tmp_path, ["top", "side"])
    assert rows == [(3, 0.0, (tmp_path / "cam_top/a.png", tmp_path / "cam_side/a.png")),
                    (6, 0.04, (tmp_path / "cam_top/b.png", tmp_path / "cam_side/b.png"))]
    for body, needle in (
        (b"# c\r\nindex,t_s,top,side\r\n0,0.0,a,b\r\n1,abc,a,b\r\n", "frames.csv:4: t_s: not a number: 'abc'"),
        (b"# c\r\nindex,t_s,top,side\r\n0,0.0,a,b\r\n1,0.0,a,b\r\n", "frames.csv:4: t_s: must be finite and"),
        (b"# c\r\nindex,t_s,top,side\r\n0,0.0,a,b\r\n1,0.1,a\r\n", "frames.csv:4: 3 fields, header has 4"),
        (b"index,t_s,top\r\n0,0.0,a\r\n", "frames.csv:1: missing column(s) side"),
    ):
        f.write_bytes(body)
        with pytest.raises(RigInputError) as err:
            read_frames_csv(tmp_path, ["top", "side"])
        assert needle in str(err.value), str(err.value)
