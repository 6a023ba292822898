"""Model registration (vision.registration) on rendered 1280×1024 frame pairs, tunnel background on.

The outline stages, then the photometric stage against the model's unlit rendered appearance; a wrong texture
must leave the outline result as it is.

Seeded: the true poses are fixed, the nominal poses are the truth rotated 3° about a seeded random axis and moved
10 mm in a seeded random direction. bench/registration.py measures the same over more cases and the vision RMS of a
run referenced to the registered pose.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from fusion.conventions import (
    attitude_error_rotvec,
    quaternion_from_euler,
    quaternion_from_rotvec,
    quaternion_multiply,
)
from fusion.errors import RigInputError
from vision.aircraft import AircraftModel, default_aircraft, load_aircraft
from vision.camera import Camera, default_cameras
from vision.registration import (
    AppearancePredictor,
    RegistrationError,
    RegistrationSettings,
    register_model,
    rendered_appearance,
)
from vision.sim.render import Renderer, frame_seed

W, H = 1280, 1024
SEED = 12
START_ANGLE_DEG = 3.0
START_SHIFT_M = 0.010
HOPELESS_ANGLE_DEG = 30.0

# Two poses away from level and the level one (the hard case: roll barely changes a top and a side silhouette,
# docs/vision.md "Model registration").
TRUE_POSES = (((2.0, 20.0, 5.0), (0.003, -0.002, 0.004)), ((-10.0, -8.0, 40.0), (0.0, 0.01, -0.005)),
              ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
ATTITUDE_TOL_DEG = 0.015
"""Registered attitude error bound on these poses (photometric stage; bench/registration.py measures
0.0006–0.0034° on its four poses, level included; the outline stages alone: 0.017–0.036°)."""
POSITION_TOL_MM = 0.06
"""Registered position error bound (bench: 0.005–0.013 mm; outline stages alone: 0.06–0.52 mm)."""
COVERAGE_SIGMA = 3.0
"""Each body axis's attitude and position error is within this many of its reported 1σ."""
MAX_RESIDUAL_PX = 0.6
"""Outline residual RMS per view at a converged registration (measured ≈ 0.45–0.55 px)."""
MIN_SIGMA_DEG, MAX_SIGMA_DEG = 1e-4, 0.2
"""The reported attitude 1σ is positive and small."""
USER_ATTITUDE_TOL_DEG = 0.1
USER_POSITION_TOL_MM = 2.0
"""The trimesh monoplane (generic texture, thin box wings): measured ≈ 0.03° / 1–1.5 mm."""


def _nominal(q_true: NDArray[np.float64], p_true: NDArray[np.float64], rng: np.random.Generator, angle_deg: float
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    return (quaternion_multiply(quaternion_from_rotvec(np.radians(angle_deg) * axis), q_true),
            p_true + START_SHIFT_M * d)


def _truth(i: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    e, p = TRUE_POSES[i]
    return quaternion_from_euler(np.radians(e)), np.asarray(p, dtype=np.float64)


@pytest.fixture(scope="module")
def cameras() -> tuple[Camera, Camera]:
    return default_cameras(W, H)


@pytest.fixture(scope="module")
def jet() -> AircraftModel:
    return default_aircraft()


@pytest.fixture(scope="module")
def jet_appearance(jet: AircraftModel, cameras: tuple[Camera, Camera]) -> Iterator[AppearancePredictor]:
    """One unlit renderer of the jet's appearance for the module (opening one costs seconds)."""
    with rendered_appearance(jet, cameras) as predict:
        yield predict


@pytest.fixture(scope="module")
def jet_images(jet: AircraftModel, cameras: tuple[Camera, Camera]) -> list[list[NDArray[np.uint8]]]:
    """Per true pose, the (top, side) pair; the last entry: the tunnel without the model in view."""
    with Renderer(jet, cameras) as r:
        pairs = [r.render(*_truth(i), seed=frame_seed(SEED, i, 0)) for i in range(len(TRUE_POSES))]
        pairs.append(r.render(quaternion_from_euler(np.zeros(3)), (0.0, 0.0, 30.0), seed=SEED))
    return pairs


def _monoplane(tmp: Path) -> AircraftModel:
    import trimesh

    rot_y = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])
    move = trimesh.transformations.translation_matrix
    parts = [trimesh.creation.cylinder(radius=0.05, height=0.9, sections=32, transform=rot_y),
             trimesh.creation.box(extents=(0.16, 0.8, 0.02), transform=move([0.05, 0.0, 0.05])),
             trimesh.creation.box(extents=(0.08, 0.3, 0.012), transform=move([-0.4, 0.0, 0.0])),
             trimesh.creation.box(extents=(0.1, 0.012, 0.14), transform=move([-0.4, 0.0, 0.09]))]
    trimesh.util.concatenate(parts).export(tmp / "monoplane.stl")
    (tmp / "monoplane.toml").write_text(
        'units = "m"\naxes = ["x", "-y", "-z"]\n[skeleton]\nnose = [0.45, 0.0, 0.0]\n'
        "left_wing_tip = [0.05, 0.4, 0.05]\nright_wing_tip = [0.05, -0.4, 0.05]\nhs_mid = [-0.4, 0.0, 0.0]\n"
        "fin_tip = [-0.4, 0.0, 0.16]\ntail = [-0.45, 0.0, 0.0]\n")
    return load_aircraft(tmp / "monoplane.stl", tmp / "monoplane.toml")


@pytest.mark.parametrize("i", range(len(TRUE_POSES)))
def test_registration_from_3_deg_10_mm_off_recovers_the_true_pose(
        i: int, jet: AircraftModel, cameras: tuple[Camera, Camera],
        jet_images: list[list[NDArray[np.uint8]]], jet_appearance: AppearancePredictor) -> None:
    q_true, p_true = _truth(i)
    q_nom, p_nom = _nominal(q_true, p_true, np.random.default_rng(SEED + i), START_ANGLE_DEG)
    reg = register_model(cameras, jet, jet_images[i], q_nom, p_nom, appearance=jet_appearance)
    assert reg.converged, reg.message
    assert reg.method == "photometric", reg.message
    assert len(reg.n_patches) == 2 and min(reg.n_patches) >= 50, reg.message
    assert all(0 < r <= 0.1 for r in reg.patch_residual_px), reg.message
    err_deg = float(np.degrees(np.linalg.norm(attitude_error_rotvec(reg.q_eb, q_true))))
    err_mm = float(1e3 * np.linalg.norm(reg.p_e_m - p_true))
    assert err_deg <= ATTITUDE_TOL_DEG, reg.message
    assert err_mm <= POSITION_TOL_MM, reg.message
    axis_err_deg = np.degrees(attitude_error_rotvec(reg.q_eb, q_true))
    assert np.all(np.abs(axis_err_deg) <= COVERAGE_SIGMA * reg.sigma_rot_deg), (axis_err_deg, reg.sigma_rot_deg)
    assert np.all(np.abs(reg.p_e_m - p_true) <= COVERAGE_SIGMA * reg.sigma_pos_m), (reg.p_e_m - p_true,
                                                                                     reg.sigma_pos_m)
    # the start really was off: the fit moved it
    assert np.degrees(np.linalg.norm(attitude_error_rotvec(q_nom, q_true))) > 10 * err_deg
    assert len(reg.residual_px) == 2 and all(0 < r <= MAX_RESIDUAL_PX for r in reg.residual_px)
    assert np.all((reg.sigma_rot_deg > MIN_SIGMA_DEG) & (reg.sigma_rot_deg < MAX_SIGMA_DEG))
    assert np.all((reg.sigma_pos_m > 0) & (reg.sigma_pos_m < 0.001))
    assert reg.q_eb.shape == (4,) and reg.p_e_m.shape == (3,) and reg.q_eb[0] >= 0
    assert reg.raise_if_failed() is reg


def test_a_wrong_texture_keeps_the_outline_result(jet: AircraftModel, cameras: tuple[Camera, Camera],
                                                  jet_images: list[list[NDArray[np.uint8]]]) -> None:
    """The photometric stage with a mirrored texture (the images show the right one) does not fit: the
    registration says so and returns exactly the outline stages' pose, never a worse one."""
    q_true, p_true = _truth(2)  # level
    q_nom, p_nom = _nominal(q_true, p_true, np.random.default_rng(SEED + 2), START_ANGLE_DEG)
    outline = register_model(cameras, jet, jet_images[2], q_nom, p_nom, RegistrationSettings(photometric=False))
    assert outline.converged and outline.method == "outline", outline.message
    assert jet.texture is not None
    mirrored = replace(jet, texture=np.ascontiguousarray(jet.texture[:, ::-1]))
    with rendered_appearance(mirrored, cameras) as predict:
        reg = register_model(cameras, mirrored, jet_images[2], q_nom, p_nom, appearance=predict)
    assert reg.converged, reg.message
    assert reg.method == "outline", reg.message
    assert "photometric stage not used" in reg.message and "match the predicted appearance" in reg.message
    np.testing.assert_array_equal(reg.q_eb, outline.q_eb)
    np.testing.assert_array_equal(reg.p_e_m, outline.p_e_m)
    np.testing.assert_array_equal(reg.sigma_rot_deg, outline.sigma_rot_deg)


def test_a_hopeless_start_is_refused(jet: AircraftModel, cameras: tuple[Camera, Camera],
                                     jet_images: list[list[NDArray[np.uint8]]]) -> None:
    q_true, p_true = _truth(0)
    q_nom, p_nom = _nominal(q_true, p_true, np.random.default_rng(SEED + 100), HOPELESS_ANGLE_DEG)
    reg = register_model(cameras, jet, jet_images[0], q_nom, p_nom)
    assert not reg.converged
    assert "not converged" in reg.message
    with pytest.raises(RegistrationError, match="model registration: not converged"):
        reg.raise_if_failed()


def test_images_without_the_model_are_refused(jet: AircraftModel, cameras: tuple[Camera, Camera],
                                              jet_images: list[list[NDArray[np.uint8]]]) -> None:
    q_true, p_true = _truth(0)
    q_nom, p_nom = _nominal(q_true, p_true, np.random.default_rng(SEED + 200), START_ANGLE_DEG)
    reg = register_model(cameras, jet, jet_images[-1], q_nom, p_nom)
    assert not reg.converged
    assert "matches an image edge" in reg.message


def test_a_user_mesh_registers(tmp_path: Path, cameras: tuple[Camera, Camera]) -> None:
    model = _monoplane(tmp_path)
    q_true, p_true = _truth(0)
    with Renderer(model, cameras) as r:
        images = r.render(q_true, p_true, seed=frame_seed(SEED, 7, 0))
    q_nom, p_nom = _nominal(q_true, p_true, np.random.default_rng(SEED + 300), START_ANGLE_DEG)
    reg = register_model(cameras, model, images, q_nom, p_nom)  # opens its own appearance renderer
    assert reg.converged, reg.message
    assert reg.method == "photometric", reg.message
    assert np.degrees(np.linalg.norm(attitude_error_rotvec(reg.q_eb, q_true))) <= USER_ATTITUDE_TOL_DEG
    assert 1e3 * np.linalg.norm(reg.p_e_m - p_true) <= USER_POSITION_TOL_MM


def test_bad_input_raises_one_clear_error(jet: AircraftModel, cameras: tuple[Camera, Camera],
                                          jet_images: list[list[NDArray[np.uint8]]]) -> None:
    q, p = _truth(0)
    images = jet_images[0]
    with pytest.raises(RegistrationError, match="one image per camera"):
        register_model(cameras, jet, images[:1], q, p)
    with pytest.raises(RegistrationError, match="camera 'side' image"):
        register_model(cameras, jet, [images[0], images[1][::2, ::2]], q, p)
    with pytest.raises(RegistrationError, match="unit quaternion"):
        register_model(cameras, jet, images, np.array([1.0, 1.0, 0.0, 0.0]), p)
    with pytest.raises(RegistrationError, match="p_e_nominal_m"):
        register_model(cameras, jet, images, q, np.array([0.0, np.nan, 0.0]))
    with pytest.raises(RegistrationError, match="in no camera's view"):
        register_model(cameras, jet, images, q, np.array([0.0, 0.0, 50.0]))
    assert issubclass(RegistrationError, RigInputError)
    with pytest.raises(RigInputError, match=r"registration\.coarse_levels"):
        RegistrationSettings(coarse_levels=(1, 2))
    with pytest.raises(RigInputError, match=r"registration\.huber_px"):
        RegistrationSettings(huber_px=0.0)


def test_the_appearance_renderer_survives_another_renderer(jet: AircraftModel) -> None:
    """Each renderer draws in its own OpenGL context, whichever was opened last (the appearance renderer of a
    registration is opened beside the simulator's)."""
    cams = default_cameras(320, 256)
    R, p = np.eye(3), np.zeros(3)
    with rendered_appearance(jet, cams) as predict:
        before = predict(R, p)
        with Renderer(jet, cams) as other:
            lit = other.render(quaternion_from_euler(np.zeros(3)), p, seed=1)
            during = predict(R, p)
            lit_again = other.render(quaternion_from_euler(np.zeros(3)), p, seed=1)
    for a, b in zip(before, during, strict=True):
        assert a.mean() > 1.0
        np.testing.assert_array_equal(a, b)
    for a, b in zip(lit, lit_again, strict=True):
        np.testing.assert_array_equal(a, b)
