"""Image size: the renderer's geometry at several sizes, the optical blur option, and vision's attitude-correlated
error at 640×512 (see docs/vision.md, "Accuracy and image size")."""

from __future__ import annotations

import numpy as np
import pytest
from test_sim_render import ATTITUDES_DEG, FLAT, _boundary, _marker_model, _polygon_area, _polygon_centroid

from fusion.conventions import matrix_from_quaternion, quaternion_from_euler, wrap_angle_rad
from fusion.errors import RigInputError
from fusion.motion import make_scenario
from vision.aircraft import default_aircraft
from vision.camera import default_cameras
from vision.estimators.base import VisionSettings
from vision.pipeline import make_estimator
from vision.sim.render import Renderer, RenderSettings, frame_seed

SIZES = [(640, 512), (800, 600), (1001, 777), (1920, 1200)]
"""Image sizes of the fidelity check: the demo's, a 4:3 one, an odd one, a wide one."""
REF_WIDTH_PX = 1280
"""Window sizes and dot-isolation limits below are given at this width and scaled with the image."""
FIDELITY_MAX_PX = 0.1
"""A rendered dot's centroid must be within this of where cv2.projectPoints puts it (worst dot)."""
FIDELITY_MEAN_PX = 0.01
"""The mean offset over all dots (per axis) must be below this: no pixel-centre convention error."""
FIDELITY_ATTITUDE_MEAN_PX = 0.03
"""The mean offset of one attitude's dots (per axis, 7–12 dots each) must be below this (measured at most 0.020 px
at 640×512, 0.011 at 800×600, 0.007 at 1001×777, 0.010 at 1920×1200; one dot scatters by ~0.02 px RMS)."""
MIN_DOTS = 25

SLOPE_SEED, SLOPE_DURATION_S, SLOPE_RATE_HZ = 5, 3.0, 25.0
SLOPE_GOAL_DEG_PER_DEG = 2e-4
"""|least-squares slope| of an error axis against a moving truth axis wanted at 640×512 (noise, not structure)."""
SLOPE_MAX_DEG_PER_DEG = {"paper-pitch": 2.0e-4, "rig-3dof": 7.5e-4}
"""What is reached with sensor noise (measured, 3 s: paper-pitch roll vs pitch 0.00013 °/° with the points' constant
offsets learnt, 0.00025 without them, 0.00049 with the patches warped at the predicted pose only, 0.0018 with a
single trilinear texture read and pixel-sized detection limits; rig-3dof worst pair (roll vs pitch) 0.00068, was
0.0008, 0.0009 and 0.0021). The learnt offsets take out the reference frame's noise frozen into the reference
patches, bar its rigid part (docs/vision.md, "Accuracy and image size")."""
ROLL_RMS_MAX_DEG = {"paper-pitch": 0.017, "rig-3dof": 0.017}
"""Roll RMS at 640×512 (measured 0.0157° / 0.0154°; 0.0153° / 0.0178° without the learnt offsets, 0.0164° / 0.0300°
warped at the prediction only, 0.031° / 0.041° before that)."""
MIN_POINTS_TOP = 60
"""Tracked points of the top view at 640×512 (detection limits scale with the model's image size; was 37)."""
NOISE_FREE = RenderSettings(read_noise_dn=0.0, shot_noise_gain=0.0)

PSF_SIGMA_PX = 0.7
PSF_DETAIL_RATIO_MAX = 0.8
"""With the optical blur on, the jet's fine detail (Laplacian energy) must drop at least to this fraction."""


def _dot_offsets(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Rendered − projected centroids (N, 2) px of flat round dots at several attitudes, both views, and the index
    (N,) of each dot's attitude in ``ATTITUDES_DEG``."""
    cameras = default_cameras(width, height)
    scale = width / REF_WIDTH_PX
    half = max(6, round(28 * scale))
    offsets, which = [], []
    for cam_index, normal_axis in ((0, 2), (1, 1)):
        model, discs = _marker_model(normal_axis)
        cam = cameras[cam_index]
        with Renderer(model, cameras, FLAT) as renderer:
            for k, att in enumerate(ATTITUDES_DEG):
                q = quaternion_from_euler(np.deg2rad(att))
                img = renderer.render(q, seed=0)[cam_index].astype(np.float64)
                R = matrix_from_quaternion(q)
                outlines = [cam.project(_boundary(d, 32) @ R.T) for d in discs]
                expected = [_polygon_centroid(o) for o in outlines]
                for i, e in enumerate(expected):
                    others = [np.hypot(*(e - x)) for j, x in enumerate(expected) if j != i]
                    if min(others) < 60 * scale or _polygon_area(outlines[i]) < 150 * scale**2:
                        continue  # overlapping another dot, or seen almost edge-on
                    c = np.round(e).astype(int)
                    win = img[c[1] - half:c[1] + half + 1, c[0] - half:c[0] + half + 1]
                    vv, uu = np.mgrid[c[1] - half:c[1] + half + 1, c[0] - half:c[0] + half + 1]
                    measured = np.array([(uu * win).sum(), (vv * win).sum()]) / win.sum()
                    offsets.append(measured - e)
                    which.append(k)
    return np.array(offsets), np.array(which)


@pytest.mark.parametrize(("width", "height"), SIZES)
def test_rendered_points_match_projectpoints_at_every_size(width: int, height: int) -> None:
    off, which = _dot_offsets(width, height)
    assert len(off) >= MIN_DOTS, len(off)
    worst = float(np.hypot(*off.T).max())
    mean = np.abs(off.mean(axis=0))
    assert worst < FIDELITY_MAX_PX, (width, height, worst)
    assert np.all(mean < FIDELITY_MEAN_PX), (width, height, mean)
    # no attitude-dependent offset either: the mean over each attitude's dots
    per_attitude = np.array([off[which == k].mean(axis=0) for k in np.unique(which)])
    assert np.all(np.abs(per_attitude) < FIDELITY_ATTITUDE_MEAN_PX), (width, height, per_attitude)


def test_optical_blur_softens_the_texture_not_the_geometry() -> None:
    import cv2

    model = default_aircraft()
    cameras = default_cameras(640, 512)
    q = quaternion_from_euler(np.deg2rad([4, 8, 15]))
    base = {"background": "none", "read_noise_dn": 0.0, "shot_noise_gain": 0.0}
    with Renderer(model, cameras, RenderSettings(**base)) as r:
        sharp = r.render(q, seed=1)
    with Renderer(model, cameras, RenderSettings(**base, psf_sigma_px=0.0)) as r:
        zero = r.render(q, seed=1)
    with Renderer(model, cameras, RenderSettings(**base, psf_sigma_px=PSF_SIGMA_PX)) as r:
        soft = r.render(q, seed=1)
    with Renderer(model, cameras, RenderSettings(**base, texture_filter="centre")) as r:
        centre = r.render(q, seed=1)
    for a, b, c, d in zip(sharp, zero, soft, centre, strict=True):
        np.testing.assert_array_equal(a, b)  # 0 = the default: a perfect lens, the pixel integrated
        inner = cv2.erode((a > 12).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        lap_a = cv2.Laplacian(a.astype(np.float64), cv2.CV_64F)[inner]
        lap_c = cv2.Laplacian(c.astype(np.float64), cv2.CV_64F)[inner]
        assert np.mean(lap_c**2) < PSF_DETAIL_RATIO_MAX * np.mean(lap_a**2)
        # one trilinear read at the pixel centre takes the mip level of the footprint's longer axis: softer than
        # the pixel's integral from quarter-pixel taps (measured 0.6× the Laplacian energy)
        lap_d = cv2.Laplacian(d.astype(np.float64), cv2.CV_64F)[inner]
        assert np.mean(lap_d**2) < 0.85 * np.mean(lap_a**2)
        assert np.mean((a > 12) != (d > 12)) < 0.002
        # the outline (coverage) is not blurred: the silhouette stays where it was
        assert np.mean((a > 12) != (c > 12)) < 0.002
    with pytest.raises(RigInputError, match="psf_sigma_px"):
        RenderSettings(psf_sigma_px=-1.0)
    with pytest.raises(RigInputError, match="psf_sigma_px"):
        RenderSettings(psf_sigma_px=5.0)
    with pytest.raises(RigInputError, match="texture_filter"):
        RenderSettings(texture_filter="bilinear")
    with pytest.raises(RigInputError, match="texture_filter"):
        RenderSettings(texture_filter="centre", psf_sigma_px=0.5)


def _sweep_640(scenario: str, render: RenderSettings | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """A 640×512 run of ``scenario`` through ``surface`` (rendered with ``render``, default the simulator's):
    vision errors (N, 3) ° and truth Euler angles (N, 3) ° of its ok frames, and the top view's tracked points at the
    end."""
    scen = make_scenario(scenario)
    t = np.arange(round(SLOPE_DURATION_S * SLOPE_RATE_HZ)) / SLOPE_RATE_HZ
    truth = scen.sample(t)
    z = scen.sample(np.linspace(0.0, SLOPE_DURATION_S, 602)).position_e_m[:, 2]
    cameras = default_cameras(640, 512, heave_range_e_m=(float(z.min()), float(z.max())))
    model = default_aircraft()
    e0, p0 = np.degrees(truth.euler_rad[0]), truth.position_e_m[0]
    settings = VisionSettings(reference_euler_deg=(float(e0[0]), float(e0[1]), float(e0[2])),
                              reference_position_m=(float(p0[0]), float(p0[1]), float(p0[2])))
    est = make_estimator("surface", cameras, model, settings)
    errs, angles = [], []
    with Renderer(model, cameras, render) as r:
        for i in range(len(t)):
            imgs = r.render(truth.q_eb[i], truth.position_e_m[i], seed=frame_seed(SLOPE_SEED, i, 0))
            m = est.process(float(t[i]), imgs)
            if m.ok:
                errs.append(np.degrees(wrap_angle_rad(m.euler_rad - truth.euler_rad[i])))
                angles.append(np.degrees(truth.euler_rad[i]))
    top_points = int(np.sum(est.views[0].alive))  # type: ignore[attr-defined]
    return np.array(errs), np.array(angles), top_points


_SWEEPS: dict[str, tuple[np.ndarray, np.ndarray, int]] = {}


def _sweep_cached(scenario: str) -> tuple[np.ndarray, np.ndarray, int]:
    if scenario not in _SWEEPS:
        _SWEEPS[scenario] = _sweep_640(scenario)
    return _SWEEPS[scenario]


def _slopes(err: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """|least-squares slope| (3, 3) of each error axis (rows) against each truth axis that moves > 1° (columns;
    0 for one that does not)."""
    out = np.zeros((3, 3))
    for k in range(3):
        if np.ptp(angles[:, k]) > 1.0:
            out[:, k] = np.abs(np.polyfit(angles[:, k], err, 1)[0])
    return out


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper-pitch", "rig-3dof"])
def test_vision_error_at_640_follows_the_attitude_less(scenario: str) -> None:
    err, angles, top_points = _sweep_cached(scenario)
    assert len(err) > 0.9 * SLOPE_DURATION_S * SLOPE_RATE_HZ
    assert top_points >= MIN_POINTS_TOP, top_points
    worst = float(_slopes(err, angles).max())
    assert worst < SLOPE_MAX_DEG_PER_DEG[scenario], (scenario, worst)
    roll_rms = float(np.sqrt(np.mean(err[:, 0] ** 2)))
    assert roll_rms < ROLL_RMS_MAX_DEG[scenario], (scenario, roll_rms)


@pytest.mark.slow
def test_vision_error_at_640_is_not_correlated_with_the_attitude_without_sensor_noise() -> None:
    # Without sensor noise the chain (renderer, patch warp and alignment, pose fit) leaves no attitude-correlated
    # error at 640×512 (measured 3 s: largest |slope| 0.00012 °/°, roll vs pitch 0.00011; 0.00032 with the
    # patches warped at the predicted pose only). With noise, the reference frame's noise frozen into the reference
    # patches adds a per-run structure (the test above).
    err, angles, _ = _sweep_640("paper-pitch", NOISE_FREE)
    assert len(err) > 0.9 * SLOPE_DURATION_S * SLOPE_RATE_HZ
    worst = float(_slopes(err, angles).max())
    assert worst < SLOPE_GOAL_DEG_PER_DEG, worst
