"""Self-checking vision measurements: a gallery of faulty cases, rendered with deliberate errors.

One short rig-3dof sequence (640×512, 25 Hz) is rendered three times: as it is, with the texture mirrored,
and with the texture on the wrong faces (vertex texture coordinates shifted: the audit's "faces in the wrong
order"). The estimator is anchored to a reference captured from the true rendering's first frame pair at its
true attitude, or believes a wrong mesh (scaled by 3 %) or wrong cameras (top camera rotated 1°). A bad
measurement (error > 5σ on any axis, against truth) must be withheld, never published as ok; on the
faultless sequence almost nothing is withheld.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
import pytest

from fusion.conventions import euler_error_rad, matrix_from_euler
from fusion.motion import make_scenario
from vision.camera import default_cameras
from vision.estimators.surface.selfcheck import SelfCheckSettings
from vision.reference import capture_reference, referenced_estimator

WIDTH, HEIGHT = 640, 512
RATE_HZ = 25.0
N_FRAMES = 30
BAD_SIGMA = 5.0
BAD_WITHHELD_MIN = 0.95
"""Of the measurements more than 5σ off, at least this share is withheld."""
GOOD_WITHHELD_MAX = 0.02
"""Of the faultless sequence's measurements, at most this share is withheld."""


@dataclass
class Sequence_:
    t_s: np.ndarray
    q_eb: np.ndarray
    euler_rad: np.ndarray
    frames: dict[str, list[list[np.ndarray]]]
    model: Any
    cameras: tuple[Any, ...]


@pytest.fixture(scope="module")
def seq() -> Sequence_:
    from vision.aircraft import default_aircraft
    from vision.sim.render import Renderer, frame_seed

    model = default_aircraft()
    cams = tuple(default_cameras(WIDTH, HEIGHT))
    t = np.arange(N_FRAMES) / RATE_HZ
    st = make_scenario("rig-3dof").sample(t)
    assert model.texture is not None and model.uv is not None
    variants = {
        "true": model,
        "mirrored_texture": replace(model, texture=np.ascontiguousarray(cv2.flip(model.texture, 1))),
        "texture_on_wrong_faces": replace(model, uv=np.ascontiguousarray(np.roll(model.uv, len(model.uv) // 3,
                                                                                 axis=0))),
    }
    frames: dict[str, list[list[np.ndarray]]] = {}
    for name, m in variants.items():
        with Renderer(m, cams) as r:
            frames[name] = [r.render(st.q_eb[i], st.position_e_m[i], seed=frame_seed(1, i, 0))
                            for i in range(N_FRAMES)]
    return Sequence_(t, st.q_eb, st.euler_rad, frames, model, cams)


class _Mesh:
    def __init__(self, vertices_b_m: Any, faces: Any, skeleton_b_m: Any) -> None:
        self.vertices_b_m, self.faces, self.skeleton_b_m = vertices_b_m, faces, skeleton_b_m


def _belief(seq: Sequence_, fault: str) -> tuple[tuple[Any, ...], Any]:
    cams, model = seq.cameras, seq.model
    if fault == "wrong_mesh":
        return cams, _Mesh(model.vertices_b_m * 1.03, model.faces, model.skeleton_b_m)
    if fault == "wrong_extrinsics":
        top = cams[0]
        dR = matrix_from_euler(np.radians([1.0, 0.0, 0.0]))
        return (replace(top, R_ce=dR @ top.R_ce, t_ce_m=dR @ top.t_ce_m), *cams[1:]), model
    return cams, model


def _run(seq: Sequence_, world: str, fault: str = "none",
         self_check: SelfCheckSettings | None = None) -> list[tuple[bool, np.ndarray, np.ndarray, tuple[str, ...]]]:
    cams, model = _belief(seq, fault)
    ref = capture_reference(cams, model, seq.frames["true"][0], seq.q_eb[0], np.zeros(3))
    est = referenced_estimator(cams, model, ref, self_check=self_check)
    out = []
    for i in range(N_FRAMES):
        m = est.process(float(seq.t_s[i]), seq.frames[world][i])
        err = np.degrees(np.abs(euler_error_rad(m.euler_rad, seq.euler_rad[i])))
        out.append((bool(m.ok), err, np.degrees(m.sigma_rad), m.flags))
    return out


def _bad(rows: list[tuple[bool, np.ndarray, np.ndarray, tuple[str, ...]]]) -> list[bool]:
    """Measurements (a fit with a finite 1σ) more than 5σ off on any axis."""
    return [bool(np.all(np.isfinite(s)) and np.any(e > BAD_SIGMA * s)) for _, e, s, _ in rows]


GALLERY = [("mirrored_texture", "none"), ("texture_on_wrong_faces", "none"), ("true", "wrong_mesh"),
           ("true", "wrong_extrinsics")]


@pytest.mark.parametrize(("world", "fault"), GALLERY)
def test_a_faulty_model_is_never_published_as_ok(seq: Sequence_, world: str, fault: str) -> None:
    rows = _run(seq, world, fault)
    bad = _bad(rows)
    ok_bad = [i for i, (r, b) in enumerate(zip(rows, bad, strict=True)) if b and r[0]]
    n_bad = sum(bad)
    flags = sorted({f for *_, fl in rows for f in fl})
    print(f"{world}/{fault}: {n_bad} bad, {n_bad - len(ok_bad)} of them withheld; {sum(not r[0] for r in rows)}"
          f"/{len(rows)} withheld; flags {flags}")
    assert len(ok_bad) <= (1.0 - BAD_WITHHELD_MIN) * max(n_bad, 1), [(i, rows[i]) for i in ok_bad]
    # and the fault shows: most frames are withheld with a self-check flag, or none is more than 5σ off
    flagged = sum(1 for ok, *_ in rows if not ok)
    assert n_bad == 0 or flagged >= n_bad


def test_the_gallery_fails_without_the_self_checks(seq: Sequence_) -> None:
    """Negative control: with the self-checks off, the wrong mesh and the wrong cameras publish measurements
    more than 5σ off as ok."""
    off = SelfCheckSettings(min_accept_fraction=0.0, max_view_rms_px=1e9, max_view_noise_ratio=1e9,
                            max_disagreement_sigma=1e9)
    published_bad = 0
    for world, fault in (("true", "wrong_mesh"), ("true", "wrong_extrinsics")):
        rows = _run(seq, world, fault, off)
        published_bad += sum(1 for r, b in zip(rows, _bad(rows), strict=True) if b and r[0])
    print(f"self-checks off: {published_bad} bad measurements published as ok")
    assert published_bad >= 3


def test_good_frames_are_not_withheld(seq: Sequence_) -> None:
    rows = _run(seq, "true")
    withheld = [r[3] for r in rows if not r[0]]
    bad = _bad(rows)
    print(f"true/none: {len(withheld)}/{len(rows)} withheld; {sum(bad)} bad")
    assert len(withheld) <= GOOD_WITHHELD_MAX * len(rows) + 0.5, withheld


TURNED_AWAY = range(116, 134)
"""Frames (t = 4.64–5.32 s) of rig-3dof where the side camera sees too little of the model for the two-camera
agreement check (fewer than ``min_view_points`` points); with a 3 % wrong mesh, a reference captured at frame 0
and every frame processed, 9 of them were published 5–10σ off at 640×512 (``bench/selfcheck.py``)."""


def test_one_camera_frames_are_withheld_after_the_cameras_disagreed(seq: Sequence_) -> None:
    """One camera alone does not see a model 3 % too large (it reads as the right one 3 % nearer): a measurement
    only it supports is withheld while the last two-camera check failed. The sequence's first frames (where the
    cameras disagree), then a gap (frames the service skipped) to a stretch the side camera barely sees."""
    from vision.aircraft import default_aircraft
    from vision.sim.render import Renderer, frame_seed

    first = 8
    st = make_scenario("rig-3dof").sample(np.asarray(TURNED_AWAY, dtype=np.float64) / RATE_HZ)
    with Renderer(default_aircraft(), seq.cameras) as r:
        later = [r.render(st.q_eb[i], st.position_e_m[i], seed=frame_seed(1, k, 0)) for i, k in enumerate(TURNED_AWAY)]
    t = np.r_[seq.t_s[:first], np.asarray(TURNED_AWAY) / RATE_HZ]
    euler = np.r_[seq.euler_rad[:first], st.euler_rad]
    frames = seq.frames["true"][:first] + later
    cams, model = _belief(seq, "wrong_mesh")
    est = referenced_estimator(cams, model, capture_reference(cams, model, frames[0], seq.q_eb[0], np.zeros(3)))
    rows = []
    for i in range(len(t)):
        m = est.process(float(t[i]), frames[i])
        rows.append((bool(m.ok), np.degrees(np.abs(euler_error_rad(m.euler_rad, euler[i]))),
                     np.degrees(m.sigma_rad), m.flags))
    bad = _bad(rows)
    latched = [i for i, r in enumerate(rows) if "one_view_unverified" in r[3]]
    ok_bad = [(i, rows[i]) for i, b in enumerate(bad) if b and rows[i][0]]
    print(f"wrong mesh, side camera turned away: {sum(bad)} bad, {len(ok_bad)} published; one_view_unverified on "
          f"{len(latched)} of {len(rows)}")
    assert any(not r[0] and "views_disagree" in r[3] for r in rows[:first])
    assert latched and min(latched) >= first
    assert len(ok_bad) <= (1.0 - BAD_WITHHELD_MIN) * max(sum(bad), 1), ok_bad


NOISE_RATIO_GOOD_MAX = 1.5
"""A right model's residuals at white noise of the stated level: the noise ratio stays near 1."""


@pytest.mark.parametrize("view", [0, 1])
def test_one_camera_alone_shows_a_wrong_mesh_in_its_noise_ratio(view: int) -> None:
    """A measurement only one camera supports has no agreement check: its residuals must show a wrong mesh.
    The model's points are where the reference rays meet a 3 % larger surface (as a reference captured with the
    wrong mesh places them); at 640×512 their RMS stays under the absolute 0.6 px limit, the noise ratio does
    not."""
    from fusion.conventions import quaternion_from_matrix, rotvec_from_quaternion
    from vision.estimators.geometry import undistort_to_ideal_pixels
    from vision.estimators.posefit import PoseObservations, fit_pose
    from vision.estimators.surface.selfcheck import check_measurement

    cam = default_cameras(WIDTH, HEIGHT)[view]
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.35, 0.35, (200, 3)) * np.array([1.0, 1.0, 0.3])
    ray = (pts - cam.center_e_m) / np.linalg.norm(pts - cam.center_e_m, axis=1, keepdims=True)
    wrong = pts - 0.03 * np.linalg.norm(pts, axis=1, keepdims=True) * ray  # same reference pixel, larger surface
    R, c = matrix_from_euler(np.radians([10.0, -8.0, 25.0])), np.array([0.01, 0.0, -0.02])
    sigma_px = 0.015
    uv = undistort_to_ideal_pixels(cam, cam.project(pts @ R.T + c) + rng.normal(0, sigma_px, (len(pts), 2)))
    found = {}
    for name, model in (("right", pts), ("wrong", wrong)):
        obs = [PoseObservations(cam, uv, model, np.ones(len(pts)))]
        fit = fit_pose(obs, R, c, huber_px=1.0)
        check = check_measurement(obs, fit, len(pts), settings=SelfCheckSettings(), huber_px=1.0,
                                  min_residual_px=0.0, expected_var_px2=[np.full(len(pts), 2 * sigma_px**2)])
        err = float(np.degrees(np.linalg.norm(rotvec_from_quaternion(quaternion_from_matrix(fit.R_eb @ R.T)))))
        found[name] = check
        print(f"view {view} {name} mesh: RMS {check.view_rms_px[0]:.3f} px, noise ratio "
              f"{check.view_noise_ratio[0]:.2f}, flags {check.flags}, attitude error {err:.3f}°")
    assert found["right"].ok and found["right"].view_noise_ratio[0] < NOISE_RATIO_GOOD_MAX
    assert found["wrong"].view_rms_px[0] < SelfCheckSettings().max_view_rms_px  # the absolute limit alone passes it
    assert "view_residual" in found["wrong"].flags


MONOPLANE_FRAMES = 50
"""2 s of rig-3dof at 25 Hz: the monoplane's reference error reads as roll 0.1–0.25° off from the second frame."""


def test_a_reference_locked_to_the_pixel_grid_carries_its_error_in_the_1sigma(tmp_path: Any) -> None:
    """The monoplane's generic texture is a grid of 0.42-px panel lines (640×512, perfect lens) that at the level
    reference lies along the pixel rows: every reference patch on a line shares one sub-pixel error (pixel
    locking), a rigid error of the reference batch that no residual shows. Its size is that of the learnt
    offsets' spread: carried as the batch's anchoring covariance, no measurement is published more than 5σ off
    (34 of 50 were, with 1σ 0.014–0.02° and roll 0.1–0.25° off)."""
    from test_registration import _monoplane

    from vision.sim.render import Renderer, frame_seed

    model = _monoplane(tmp_path)
    cams = tuple(default_cameras(WIDTH, HEIGHT))
    t = np.arange(MONOPLANE_FRAMES) / RATE_HZ
    st = make_scenario("rig-3dof").sample(t)
    with Renderer(model, cams) as r:
        frames = [r.render(st.q_eb[i], st.position_e_m[i], seed=frame_seed(1, i, 0)) for i in range(len(t))]
    est = referenced_estimator(cams, model, capture_reference(cams, model, frames[0], st.q_eb[0], st.position_e_m[0]))
    rows = []
    for i in range(len(t)):
        m = est.process(float(t[i]), frames[i])
        rows.append((bool(m.ok), np.degrees(np.abs(euler_error_rad(m.euler_rad, st.euler_rad[i]))),
                     np.degrees(m.sigma_rad), m.flags))
    bad_ok = [(i, rows[i][1].round(3), rows[i][2].round(3)) for i, b in enumerate(_bad(rows)) if b and rows[i][0]]
    roll = [r[1][0] for r in rows if r[0]]
    print(f"monoplane: {sum(r[0] for r in rows)}/{len(rows)} ok, roll error up to {max(roll):.3f}°, "
          f"{len(bad_ok)} published > 5σ")
    assert max(roll) > 0.1  # the reference error is there: this checks its 1σ, not its absence
    assert not bad_ok, bad_ok


@pytest.mark.parametrize(("fault", "status"), [("wrong_extrinsics", "degraded"), ("none", "ok")])
def test_the_vision_service_health_says_when_the_self_checks_keep_failing(seq: Sequence_, fault: str,
                                                                          status: str) -> None:
    """Withheld measurements alone leave a user guessing: the service's health turns ``degraded``, naming the
    failing checks, when most recent frame pairs fail a self-check (camera 1° off), and stays ``ok`` on the
    faultless sequence; the per-check counts are in its notes."""
    from test_services_helpers import FakeNode, FakePub

    from services.nodes.vision import _Counters, _process_and_publish
    from vision.estimators.surface.selfcheck import SELF_CHECK_FLAGS

    cams, model = _belief(seq, fault)
    est = referenced_estimator(cams, model, capture_reference(cams, model, seq.frames["true"][0], seq.q_eb[0],
                                                              np.zeros(3)))
    node, pub, c = FakeNode("vision"), FakePub(through_codec=True), _Counters()
    for i in range(N_FRAMES):
        t = float(seq.t_s[i])
        _process_and_publish(node, pub, est, t, round(t * 1e9), seq.frames["true"][i], c)  # type: ignore[arg-type]
    failed = {f: node.notes[f"withheld_{f}"] for f in SELF_CHECK_FLAGS}
    print(f"{fault}: status {node.status!r}, withheld {node.notes['withheld']}/{N_FRAMES}, {failed}; {node.message}")
    assert node.status == status
    if status == "degraded":
        assert "self-checks failed" in node.message and any(f"{f} " in node.message for f, n in failed.items() if n)
        assert sum(failed.values()) >= N_FRAMES // 2
    else:
        assert node.message == "" and sum(failed.values()) == 0
