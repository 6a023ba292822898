"""Cameras: the paper's top/side rig (eqs. 25–28), projection, inverse projection, serialisation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fusion.conventions import matrix_from_euler
from fusion.errors import RigInputError
from vision.camera import R_SIDE_CE, R_TOP_CE, Camera, default_cameras

INVERSE_TOL_PX = 1e-6
PINHOLE_TOL_PX = 1e-9
ENVELOPE_MARGIN_PX = 10.0


def test_rotations_are_the_paper_matrices() -> None:
    np.testing.assert_array_equal(R_TOP_CE, np.eye(3))
    np.testing.assert_array_equal(R_SIDE_CE, [[1, 0, 0], [0, 0, 1], [0, -1, 0]])


def test_default_rig_orientation_matches_physical_reading() -> None:
    top, side = default_cameras()
    c_top = top.project([[0.0, 0.0, 0.0]])[0]
    np.testing.assert_allclose(c_top, top.K[:2, 2], atol=1e-9)
    nose, right_wing, down = [[0.4, 0, 0]], [[0, 0.3, 0]], [[0, 0, 0.2]]
    # top: image x = nose, image y = right wing; camera above the rig looking down.
    assert top.project(nose)[0, 0] > c_top[0] + 100
    assert top.project(right_wing)[0, 1] > c_top[1] + 100
    assert top.center_e_m[2] < -2.0
    # side: image x = nose, image y = down; camera on the starboard (east) side looking west.
    c_side = side.project([[0.0, 0.0, 0.0]])[0]
    assert side.project(nose)[0, 0] > c_side[0] + 100
    assert side.project(down)[0, 1] > c_side[1] + 100
    assert side.center_e_m[1] > 2.0
    assert side.points_camera([[0, -1.0, 0]])[0, 2] > side.points_camera([[0, 0, 0]])[0, 2]


def test_pinhole_without_distortion_is_k_times_normalized() -> None:
    top, _ = default_cameras(dist=np.zeros(5))
    rng = np.random.default_rng(1)
    p_e = rng.uniform(-0.5, 0.5, (50, 3))
    x_c = top.points_camera(p_e)
    expected = (x_c[:, :2] / x_c[:, 2:]) @ top.K[:2, :2].T + top.K[:2, 2]
    np.testing.assert_allclose(top.project(p_e), expected, atol=PINHOLE_TOL_PX)


def test_normalized_from_pixels_inverts_project_with_distortion() -> None:
    for cam in default_cameras():
        assert cam.has_distortion
        rng = np.random.default_rng(2)
        uv = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], (200, 2))
        rays = cam.rays_e(uv)
        back = cam.project(cam.center_e_m + 2.5 * rays)
        np.testing.assert_allclose(back, uv, atol=INVERSE_TOL_PX)


@pytest.mark.parametrize("heave", [(0.0, 0.0), (-0.75, 0.0)])
def test_envelope_of_rig_motion_stays_in_both_frames(heave: tuple[float, float]) -> None:
    top, side = default_cameras(heave_range_e_m=heave)
    # Extremities of a ≈1 m × 0.78 m jet about its centre of rotation (nose, tail, wing tips, fin, belly).
    p_b = np.array([[0.53, 0, 0.0], [-0.49, 0, -0.02], [-0.12, 0.40, -0.01], [-0.12, -0.40, -0.01],
                    [-0.44, 0, -0.27], [-0.40, 0.19, 0.0], [0.1, 0, 0.08]])
    angles = np.deg2rad([-30, 0, 30])
    yaws = np.deg2rad(np.arange(0, 360, 30))
    for (roll, pitch, yaw), z in itertools.product(itertools.product(angles, angles, yaws), heave):
        p_e = np.asarray(p_b) @ matrix_from_euler([roll, pitch, yaw]).T + [0, 0, z]
        for cam in (top, side):
            uv = cam.project(p_e)
            assert np.all(uv >= ENVELOPE_MARGIN_PX), (cam.name, roll, pitch, yaw, uv)
            assert np.all(uv[:, 0] <= cam.width - 1 - ENVELOPE_MARGIN_PX), (cam.name, uv)
            assert np.all(uv[:, 1] <= cam.height - 1 - ENVELOPE_MARGIN_PX), (cam.name, uv)


def test_model_fills_most_of_the_frame() -> None:
    top, side = default_cameras()
    length_px_top = np.ptp(top.project([[0.5, 0, 0], [-0.5, 0, 0]])[:, 0])
    length_px_side = np.ptp(side.project([[0.5, 0, 0], [-0.5, 0, 0]])[:, 0])
    assert length_px_top > 0.5 * top.width
    assert length_px_side > 0.55 * side.width


def test_dict_round_trip_and_errors() -> None:
    for cam in default_cameras(640, 512):
        back = Camera.from_dict(cam.to_dict())
        for attr in ("K", "dist", "R_ce", "t_ce_m"):
            np.testing.assert_array_equal(getattr(back, attr), getattr(cam, attr))
        assert (back.name, back.width, back.height) == (cam.name, 640, 512)
    d = default_cameras()[0].to_dict()
    with pytest.raises(RigInputError, match=r"unknown key.*focal"):
        Camera.from_dict({**d, "focal": 3}, where="cameras.top")
    with pytest.raises(RigInputError, match="R_ce"):
        Camera.from_dict({**d, "R_ce": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]})
    with pytest.raises(RigInputError, match="width"):
        Camera.from_dict({**d, "width": 0})
    with pytest.raises(RigInputError, match=r"missing.*dist"):
        Camera.from_dict({k: v for k, v in d.items() if k != "dist"})


def test_with_size_scales_projection() -> None:
    top, _ = default_cameras(dist=np.zeros(5))
    half = top.with_size(640, 512)
    p = [[0.3, -0.2, 0.1]]
    np.testing.assert_allclose((top.project(p) + 0.5) / 2.0 - 0.5, half.project(p), atol=1e-9)
