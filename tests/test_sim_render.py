"""Renderer: geometric fidelity against cv2.projectPoints, determinism, noise, blur, the default jet's look."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.conventions import matrix_from_quaternion, quaternion_from_euler
from fusion.errors import RigInputError
from vision.aircraft import SKELETON_NAMES, AircraftModel, default_aircraft
from vision.camera import default_cameras
from vision.sim.render import Renderer, RenderSettings

FIDELITY_TOL_PX = 0.1
"""A rendered feature's centroid must be within this of where cv2.projectPoints puts it."""
DISC_RADIUS_M = 0.016
DISC_SEGMENTS = 96
ISOLATION_PX = 60.0
MIN_AREA_PX2 = 150.0
NOISE_STD_TOL_DN = 0.4
MIN_MODEL_STD_DN = 25.0
"""The painted jet must show real texture (grey-level spread over its pixels)."""
MIN_CORNERS = 300
"""Shi-Tomasi corners on the jet in one view (KLT needs plenty of trackable features)."""

ATTITUDES_DEG = [(0, 0, 0), (20, -15, 40), (-25, 25, -120), (10, 30, 200), (-30, -30, 75)]
SQUARE_CENTERS_B_M = np.array([[0.40, 0.0, -0.03], [-0.10, 0.30, 0.05], [-0.20, -0.30, -0.06], [-0.40, 0.0, -0.20],
                               [0.10, 0.12, 0.10], [0.25, -0.2, -0.12]])


def _disc(center: np.ndarray, normal_axis: int, radius: float, n: int = DISC_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """A flat disc (a round paint dot): boundary vertices (n, 3) and the fan triangles around its centre."""
    a, b = [k for k in range(3) if k != normal_axis]
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.tile(center, (n, 1))
    ring[:, a] += radius * np.cos(phi)
    ring[:, b] += radius * np.sin(phi)
    verts = np.vstack([ring, center])
    faces = np.column_stack([np.full(n, n), np.arange(n), (np.arange(n) + 1) % n])
    return verts, faces


def _marker_model(normal_axis: int) -> tuple[AircraftModel, list[np.ndarray]]:
    verts, faces, squares = [], [], []
    n = 0
    for c in SQUARE_CENTERS_B_M:
        v, f = _disc(c.copy(), normal_axis, DISC_RADIUS_M)
        verts.append(v)
        faces.append(f + n)
        n += len(v)
        squares.append(v[:-1])
    v_all = np.vstack(verts)
    skel = {name: np.zeros(3) for name in SKELETON_NAMES}
    model = AircraftModel(v_all, np.vstack(faces).astype(np.int32), None, None, np.ones(len(v_all), np.float32), skel,
                          normals_b=np.tile(np.eye(3)[normal_axis], (len(v_all), 1)))
    return model, squares


def _polygon_centroid(uv: np.ndarray) -> np.ndarray:
    x, y = uv[:, 0], uv[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = cross.sum() / 2
    return np.array([((x + x1) * cross).sum() / (6 * area), ((y + y1) * cross).sum() / (6 * area)])


def _polygon_area(uv: np.ndarray) -> float:
    x, y = uv[:, 0], uv[:, 1]
    return float(abs((x * np.roll(y, -1) - np.roll(x, -1) * y).sum()) / 2)


def _boundary(corners: np.ndarray, n: int = 4) -> np.ndarray:
    """The polygon's edges, densely sampled (lens distortion bends them)."""
    t = np.linspace(0, 1, n, endpoint=False)[:, None]
    m = len(corners)
    return np.vstack([corners[i] + t * (corners[(i + 1) % m] - corners[i]) for i in range(m)])


FLAT = RenderSettings(background="none", read_noise_dn=0.0, shot_noise_gain=0.0, ambient=1.0, key_light=0.0,
                      fill_light=0.0)


@pytest.mark.parametrize("heave", [(0.0, 0.0), (-0.75, 0.0)])
def test_rendered_points_match_cv2_projectpoints(heave: tuple[float, float]) -> None:
    cameras = default_cameras(heave_range_e_m=heave)
    worst, total = 0.0, 0
    # round dots facing up (seen by the top camera) and facing starboard (seen by the side camera)
    for cam_index, normal_axis in ((0, 2), (1, 1)):
        model, squares = _marker_model(normal_axis)
        with Renderer(model, cameras, FLAT) as renderer:
            for k, att in enumerate(ATTITUDES_DEG):
                q = quaternion_from_euler(np.deg2rad(att))
                p_e = np.array([0.0, 0.0, heave[0] * (k % 2)])
                img = renderer.render(q, p_e, seed=0)[cam_index].astype(np.float64)
                cam = cameras[cam_index]
                R = matrix_from_quaternion(q)
                outlines = [cam.project(_boundary(c4) @ R.T + p_e) for c4 in squares]
                expected_all = [_polygon_centroid(o) for o in outlines]
                checked = 0
                for i, expected in enumerate(expected_all):
                    others = [np.hypot(*(expected - e)) for j, e in enumerate(expected_all) if j != i]
                    if min(others) < ISOLATION_PX or _polygon_area(outlines[i]) < MIN_AREA_PX2:
                        continue  # overlapping another dot, or seen almost edge-on, in this view
                    c = np.round(expected).astype(int)
                    win = img[c[1] - 28:c[1] + 29, c[0] - 28:c[0] + 29]
                    assert win.sum() > 255 * 0.8 * MIN_AREA_PX2, f"dot not drawn near {expected} ({cam.name}, {att})"
                    vv, uu = np.mgrid[c[1] - 28:c[1] + 29, c[0] - 28:c[0] + 29]
                    measured = np.array([(uu * win).sum(), (vv * win).sum()]) / win.sum()
                    err = float(np.hypot(*(measured - expected)))
                    worst = max(worst, err)
                    checked += 1
                    assert err < FIDELITY_TOL_PX, (cam.name, att, expected, measured, err)
                total += checked
    assert total >= 25, total
    print(f"worst projection error {worst:.4f} px over {total} dots")


def test_skeleton_points_project_onto_the_jet() -> None:
    model = default_aircraft()
    cameras = default_cameras()
    with Renderer(model, cameras, RenderSettings(read_noise_dn=0, shot_noise_gain=0, background="none")) as r:
        q = quaternion_from_euler(np.deg2rad([5, 10, 20]))
        imgs = r.render(q, seed=1)
    R = matrix_from_quaternion(q)
    top_vis = ("nose", "left_wing_tip", "right_wing_tip", "fin_tip", "tail")
    side_vis = ("nose", "fin_tip", "tail")
    for cam, img, names in ((cameras[0], imgs[0], top_vis), (cameras[1], imgs[1], side_vis)):
        for name in names:
            u, v = np.round(cam.project(model.skeleton_b_m[name] @ R.T)[0]).astype(int)
            assert img[v - 3:v + 4, u - 3:u + 4].max() > 6, (cam.name, name)


def test_default_jet_is_textured_and_fills_the_frame() -> None:
    import cv2

    model = default_aircraft()
    cameras = default_cameras()
    with Renderer(model, cameras, RenderSettings(background="none")) as r:
        imgs = r.render(quaternion_from_euler(np.deg2rad([0, 5, 0])), seed=3)
    for cam, img in zip(cameras, imgs, strict=True):
        mask = img > 12
        _ys, xs = np.nonzero(mask)
        assert np.ptp(xs) > 0.55 * cam.width, cam.name
        assert img[mask].std() > MIN_MODEL_STD_DN, cam.name
        corners = cv2.goodFeaturesToTrack(img, 2000, 0.01, 4, mask=mask.astype(np.uint8))
        assert corners is not None
        assert len(corners) > MIN_CORNERS, (cam.name, len(corners))


def test_deterministic_for_a_seed_and_noise_statistics() -> None:
    model = default_aircraft()
    cameras = default_cameras(320, 256)
    st = RenderSettings(read_noise_dn=2.0, shot_noise_gain=0.0, background="none")
    with Renderer(model, cameras, st) as r:
        q = quaternion_from_euler(np.deg2rad([3, -4, 10]))
        a = r.render(q, seed=7)
        b = r.render(q, seed=7)
        c = r.render(q, seed=8)
    for x, y, z in zip(a, b, c, strict=True):
        np.testing.assert_array_equal(x, y)
        assert not np.array_equal(x, z)
    with Renderer(model, cameras, RenderSettings(background="none", read_noise_dn=0, shot_noise_gain=0)) as r:
        clean = r.render(q, seed=7)
    # away from the model (clean == 0) the noise is clipped at 0, so compare on the model's bright pixels
    diff = a[0].astype(float) - clean[0].astype(float)
    sel = (clean[0] > 40) & (clean[0] < 215)
    assert abs(diff[sel].std() - 2.0) < NOISE_STD_TOL_DN
    assert abs(diff[sel].mean()) < 0.2


def test_stage_profile_hook_leaves_the_images_alone() -> None:
    """bench/render.py --stages: the hook sees every stage of every view in order, the frames stay the same
    (odd width: the packed readback is cut to the image), with and without motion blur."""
    model = default_aircraft()
    cameras = default_cameras(322, 256)
    q = quaternion_from_euler(np.deg2rad([3, -4, 10]))
    for st, q_frame, per_view in ((RenderSettings(), q, ["model", "resolve", "sensor", "readback"]),
                                  (RenderSettings(exposure_s=0.01, blur_subframes=2), np.vstack([q, q]),
                                   ["model", "resolve", "blur"] * 2 + ["sensor", "readback"])):
        seen: list[str] = []
        with Renderer(model, cameras, st) as r:
            plain = r.render(q_frame, seed=3)
            hooked = r.render(q_frame, seed=3, stage_done=seen.append)
        assert seen == per_view * len(cameras)
        for a, b in zip(plain, hooked, strict=True):
            assert a.shape == (256, 322) and a.flags.c_contiguous and a.flags.writeable
            np.testing.assert_array_equal(a, b)


def test_motion_blur_smears_along_the_motion() -> None:
    model = default_aircraft()
    cameras = default_cameras(640, 512)
    st = RenderSettings(read_noise_dn=0, shot_noise_gain=0, background="none", exposure_s=0.02, blur_subframes=8)
    with Renderer(model, cameras, st) as r:
        yaws = np.deg2rad(np.linspace(-3, 3, 8))
        qs = quaternion_from_euler(np.column_stack([np.zeros(8), np.zeros(8), yaws]))
        blurred = r.render(qs, np.zeros(3), seed=0)[0].astype(float)
        sharp = r.render(qs[4], np.zeros(3), seed=0)[0].astype(float)
    gx_b = np.abs(np.diff(blurred, axis=0)).mean()
    gx_s = np.abs(np.diff(sharp, axis=0)).mean()
    assert gx_b < 0.8 * gx_s


def test_tunnel_background_is_textured() -> None:
    model = default_aircraft()
    cameras = default_cameras(640, 512)
    with Renderer(model, cameras, RenderSettings()) as r:
        imgs = r.render(quaternion_from_euler([0, 0, 0]), seed=2)
    for img in imgs:
        corner = img[:100, :100].astype(float)
        assert 30 < corner.mean() < 200
        assert corner.std() > 4


def test_bad_settings_and_poses_raise() -> None:
    with pytest.raises(RigInputError, match="samples"):
        RenderSettings(samples=3)
    with pytest.raises(RigInputError, match="background"):
        RenderSettings(background="sky")
    model, _ = _marker_model(2)
    with Renderer(model, default_cameras(64, 64), FLAT) as r, pytest.raises(RigInputError, match="poses"):
        r.render(np.full(4, np.nan), seed=0)
