"""Vision geometry on synthetic projections: DLT, eq. 40, Kabsch, the joint pose fit and its 1σ, the paper's
skeleton back-projection, the §III.H Jacobians, Euler-rate estimators and mesh ray casting."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.conventions import euler_from_matrix, matrix_from_euler
from vision.aircraft import default_aircraft
from vision.camera import default_cameras
from vision.estimators.geometry import (
    kabsch_rotation,
    paper_rotation,
    ray_mesh_intersect,
    triangulate_dlt,
    undistort_to_ideal_pixels,
)
from vision.estimators.posefit import PoseObservations, euler_covariance, fit_pose
from vision.estimators.surface import cast_pixels
from vision.pipeline import euler_rates
from vision.sensitivity import euler_from_skeletons, skeleton_sensitivity
from vision.skeleton import assemble_skeleton

DLT_TOL_M = 1e-9
ROTATION_TOL = 1e-9
FIT_TOL_DEG = 0.1
FIT_MAX_SIGMAS = 5.0
SIGMA_RATIO_RANGE = (0.6, 1.6)
PAPER_SKELETON_PITCH_TOL_DEG = 0.1
JACOBIAN_TOL = 1e-6
JACOBIAN_FD_TOL_PX = 1e-5
"""Pose-fit Jacobian against central differences (pixels per unit step, relative to the largest)."""
PATCH_SHIFT_TOL_PX = 0.03
"""A known sub-pixel shift of a textured image is found by the patch alignment within this."""
SAVGOL_RATE_TOL_RAD_S = 2e-3
RAY_TOL_PX = 1e-6

EULER_CASES_DEG = [(0.0, 0.0, 0.0), (5.0, -10.0, 30.0), (-20.0, 25.0, 170.0), (12.0, 3.0, -95.0)]


@pytest.fixture(scope="module")
def cams():
    return default_cameras(640, 512)


@pytest.fixture(scope="module")
def skeleton_b():
    return np.array(list(default_aircraft().skeleton_b_m.values()))


def _project(cams, points_b, euler_deg, c=(0.0, 0.0, 0.0)):
    R = matrix_from_euler(np.radians(euler_deg))
    Pe = points_b @ R.T + np.asarray(c)
    return R, Pe, [cam.project(Pe) for cam in cams]


@pytest.mark.parametrize("euler_deg", EULER_CASES_DEG)
def test_dlt_triangulation_is_exact_on_noise_free_pixels(cams, skeleton_b, euler_deg):
    _, Pe, uv = _project(cams, skeleton_b, euler_deg, c=(0.02, -0.01, -0.1))
    X = triangulate_dlt(cams[0], cams[1], uv[0], uv[1])
    assert np.max(np.abs(X - Pe)) < DLT_TOL_M


def test_paper_rotation_is_exact_without_translation_and_not_a_rotation_with_it(skeleton_b):
    R = matrix_from_euler(np.radians([5.0, -10.0, 30.0]))
    Pi = skeleton_b.T
    assert np.max(np.abs(paper_rotation(R @ Pi, Pi) - R)) < ROTATION_TOL
    shifted = paper_rotation(R @ Pi + np.array([[0.05], [0.0], [0.0]]), Pi)
    # R = P_f P_i† soaks up a translation: no longer orthogonal.
    assert np.max(np.abs(shifted @ shifted.T - np.eye(3))) > 1e-3
    K = kabsch_rotation(Pi.T, (R @ Pi).T + np.array([0.05, 0.0, 0.0]))
    assert np.max(np.abs(K - R)) < ROTATION_TOL
    assert np.linalg.det(K) == pytest.approx(1.0)


@pytest.mark.parametrize("euler_deg", EULER_CASES_DEG)
def test_joint_pose_fit_recovers_pose_and_sigma_is_consistent(cams, euler_deg):
    rng = np.random.default_rng(7)
    pts_b = rng.uniform(-0.35, 0.35, (40, 3))
    R, _, uv = _project(cams, pts_b, euler_deg, c=(0.01, 0.0, -0.05))
    noise_px = 0.3
    errors, sigmas = [], []
    for _ in range(30):
        obs = [PoseObservations(cam, undistort_to_ideal_pixels(cam, u + rng.normal(0, noise_px, u.shape)), pts_b,
                                np.ones(len(pts_b))) for cam, u in zip(cams, uv, strict=True)]
        R0 = matrix_from_euler(np.radians(np.asarray(euler_deg) + 2.0))
        fit = fit_pose(obs, R0, np.zeros(3), huber_px=3.0)
        assert fit.converged
        e = np.degrees(euler_from_matrix(fit.R_eb) - euler_from_matrix(R))
        errors.append(e)
        sigmas.append(np.degrees(np.sqrt(np.diag(euler_covariance(fit.R_eb, fit.cov[:3, :3])))))
    errors, sigmas = np.array(errors), np.array(sigmas)
    assert np.max(np.abs(errors)) < FIT_TOL_DEG
    assert np.all(np.max(np.abs(errors), axis=0) < FIT_MAX_SIGMAS * np.mean(sigmas, axis=0))
    ratio = np.std(errors, axis=0) / np.mean(sigmas, axis=0)
    assert np.all(ratio > SIGMA_RATIO_RANGE[0])
    assert np.all(ratio < SIGMA_RATIO_RANGE[1])


def test_paper_skeleton_back_projection_tracks_pure_pitch(cams, skeleton_b):
    valid = np.ones((2, len(skeleton_b)), dtype=bool)
    _, _, uv0 = _project(cams, skeleton_b, (0.0, 0.0, 0.0))
    P_i = assemble_skeleton(cams, np.stack(uv0), valid, np.zeros(3))
    for pitch in (5.0, 10.0, 20.0):
        _, _, uv = _project(cams, skeleton_b, (0.0, pitch, 0.0))
        P_f = assemble_skeleton(cams, np.stack(uv), valid, np.zeros(3))
        e = np.degrees(euler_from_matrix(paper_rotation(P_f.T, P_i.T)))
        assert e[1] == pytest.approx(pitch, abs=PAPER_SKELETON_PITCH_TOL_DEG)


def test_sensitivity_jacobians_match_finite_differences(cams, skeleton_b):
    valid = np.ones((2, len(skeleton_b)), dtype=bool)
    P = [assemble_skeleton(cams, np.stack(_project(cams, skeleton_b, e)[2]), valid, np.zeros(3)).T
         for e in ((0.0, 0.0, 0.0), (0.0, 15.0, 0.0))]
    P_i, P_f = P
    res = skeleton_sensitivity(P_f, P_i, perturbation_m=1e-4, seed=3)
    h = 1e-6
    for n in range(P_f.shape[1]):
        for k in range(3):
            d = np.zeros_like(P_f)
            d[k, n] = h
            num_f = (euler_from_skeletons(P_f + d, P_i) - euler_from_skeletons(P_f - d, P_i)) / (2 * h)
            num_i = (euler_from_skeletons(P_f, P_i + d) - euler_from_skeletons(P_f, P_i - d)) / (2 * h)
            assert np.max(np.abs(num_f - res.J_f[:, n, k])) < JACOBIAN_TOL
            assert np.max(np.abs(num_i - res.J_i[:, n, k])) < JACOBIAN_TOL
    # First order (eqs. 44-46) predicts the exact change of a small perturbation.
    assert np.max(np.abs(res.change_rad - res.change_exact_rad)) < 0.05 * np.max(np.abs(res.change_exact_rad))


def test_euler_rates_backward_lags_and_savgol_does_not():
    t = np.arange(0.0, 4.0, 0.01)
    w = 2 * np.pi * 0.5
    e = np.zeros((len(t), 3))
    e[:, 1] = np.radians(20.0) * np.sin(w * t)
    truth = np.radians(20.0) * w * np.cos(w * t)
    sg = euler_rates(t, e, "savgol", window=15, order=3)
    bwd = euler_rates(t, e, "backward")
    assert np.max(np.abs(sg[:, 1] - truth)) < SAVGOL_RATE_TOL_RAD_S
    # Backward difference is half a sample late: error ≈ |θ''| Δt / 2.
    assert np.max(np.abs(bwd[1:, 1] - truth[1:])) > 5 * SAVGOL_RATE_TOL_RAD_S


def test_ray_casting_hits_the_mesh_where_it_projects(cams):
    model = default_aircraft()
    tri = model.vertices_b_m[model.faces]
    cam = cams[0]
    rng = np.random.default_rng(1)
    # Face centroids of faces seen from above (normal pointing up, −z) are on the visible surface.
    cen = tri.mean(axis=1)
    uv = cam.project(cen[rng.choice(len(cen), 60, replace=False)])
    pts, faces = cast_pixels(cam, uv, tri)
    hit = faces >= 0
    assert np.mean(hit) > 0.9
    assert np.max(np.abs(cam.project(pts[hit]) - uv[hit])) < RAY_TOL_PX
    # The brute-force Möller–Trumbore agrees on the first hit.
    t_bf, f_bf = ray_mesh_intersect(cam.center_e_m, cam.rays_e(uv[hit]), tri)
    d = np.linalg.norm(pts[hit] - cam.center_e_m, axis=1)
    assert np.allclose(t_bf, d, atol=1e-9)
    assert np.all(f_bf == faces[hit])


WARP_TOL_PX = 0.01
"""The surface-induced (quadratic, mesh sub-grid) patch warp vs exact projection of every patch pixel."""
AFFINE_BIAS_MIN_PX = 0.02
"""...where the tangent-plane affine warp is off by more than this at 640×512 (the bias the quadratic warp
removes; twice that at 1280×1024)."""
WARP_GAIN = 10.0
"""The quadratic warp is at least this many times closer than the affine one."""


def test_surface_patch_warp_follows_a_curved_surface(cams):
    from vision.estimators.surface import SurfaceWarp
    from vision.pipeline import VisionSettings

    surface_warp = SurfaceWarp(VisionSettings().template_half_px)
    h = surface_warp.half
    full = np.array([[x, y] for y in range(-h, h + 1) for x in range(-h, h + 1)], dtype=float)

    def cylinder(o: np.ndarray) -> np.ndarray:  # a 5 cm radius fuselage side, 0.8 mm per reference pixel
        a = o[:, 0] * 0.0008 / 0.05
        return np.column_stack([o[:, 1] * 0.0008, 0.05 * np.sin(a), -0.05 * np.cos(a)]) + np.array([0.1, 0.0, 0.0])

    R = matrix_from_euler(np.radians([10.0, 20.0, 30.0]))
    c = np.array([0.01, 0.0, 0.0])
    for cam in cams:
        A, warp, centre = surface_warp.warp(cam, cylinder(surface_warp.sub_offsets_px)[None], R, c)
        exact = cam.project(cylinder(full) @ R.T + c) - cam.project(cylinder(np.zeros((1, 2))) @ R.T + c)
        assert np.max(np.abs(centre - cam.project(cylinder(np.zeros((1, 2))) @ R.T + c))) < 1e-9
        quad_err = np.max(np.abs(warp[0] - exact))
        affine_err = np.max(np.abs(full @ A[0].T - exact))
        assert quad_err < WARP_TOL_PX
        assert affine_err > AFFINE_BIAS_MIN_PX
        assert affine_err > WARP_GAIN * quad_err


@pytest.mark.parametrize("with_position", [True, False])
def test_pose_fit_jacobian_matches_finite_differences(cams, with_position):
    from vision.estimators.posefit import _residuals_and_jacobian, rotation_exp

    rng = np.random.default_rng(5)
    R = matrix_from_euler(np.radians([8.0, -15.0, 40.0]))
    c = np.array([0.02, -0.01, 0.03])
    obs = [PoseObservations(cam, rng.uniform(0, 1000, (40, 2)), rng.normal(0, 0.3, (40, 3)), np.ones(40))
           for cam in cams]
    r0, J = _residuals_and_jacobian(obs, R, c, with_position)
    k = 6 if with_position else 3
    assert J.shape == (len(r0), k)
    step = 1e-6
    for i in range(k):
        d = np.zeros(6)
        d[i] = step
        Rp, Rm = rotation_exp(d[:3]) @ R, rotation_exp(-d[:3]) @ R
        rp, _ = _residuals_and_jacobian(obs, Rp, c + d[3:], with_position)
        rm, _ = _residuals_and_jacobian(obs, Rm, c - d[3:], with_position)
        fd = (rp - rm) / (2 * step)
        assert np.max(np.abs(fd - J[:, i])) < JACOBIAN_FD_TOL_PX * max(1.0, np.max(np.abs(fd))), i
    # the residual itself is the pinhole projection minus the observation
    X_c = (obs[0].points_b_m @ R.T + c) @ cams[0].R_ce.T + cams[0].t_ce_m
    uv = X_c[:, :2] / X_c[:, 2:] @ cams[0].K[:2, :2].T + cams[0].K[:2, 2]
    assert np.allclose(r0[: 2 * 40].reshape(-1, 2), uv - obs[0].uv_px, atol=1e-9)


def test_patch_alignment_with_kept_products_equals_fresh_and_finds_a_shift():
    from vision.estimators.surface.align import align_templates, sample_templates, template_products

    rng = np.random.default_rng(2)
    import cv2

    img = cv2.GaussianBlur(rng.uniform(0, 255, (200, 240)).astype(np.float32), (0, 0), 2.0)
    img = np.clip(img * 3.0 - 250.0, 0, 255).astype(np.uint8)
    px = np.array([[60.0, 50.0], [120.0, 100.0], [180.0, 140.0], [90.0, 150.0]])
    shift = np.array([0.37, -0.21])
    moved = cv2.warpAffine(img, np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]]), (240, 200),
                           flags=cv2.INTER_LINEAR)
    half = 7
    tmpl, grad = sample_templates(img.astype(np.float32), px, half)
    tmpl, grad = tmpl.astype(np.float32), grad.astype(np.float32)
    A = np.tile(np.eye(2), (len(px), 1, 1))
    fresh, ncc_f = align_templates(moved, px, A, tmpl, grad, half, 8)
    kept, ncc_k = align_templates(moved, px, A, tmpl, grad, half, 8, None, template_products(tmpl, grad, half))
    assert np.array_equal(fresh, kept) and np.array_equal(ncc_f, ncc_k)
    assert np.max(np.abs(fresh - (px + shift))) < PATCH_SHIFT_TOL_PX
    assert np.all(ncc_f > 0.95)
    # negative control: from the unshifted image the shift is not found
    still, _ = align_templates(img, px, A, tmpl, grad, half, 8)
    assert np.min(np.abs(still - (px + shift))) > 0.1



ALIGN_VARIANCE_RATIO = (0.35, 1.2)
"""The alignment's own expected variance against the scatter of its positions over white-noise realisations
(patches at fractional positions, noise in the reference patch and in the image): within this ratio. It is a
lower bound (measured 0.47–0.56 here, 0.66–0.90 at whole-pixel positions): bilinear sampling correlates
neighbouring samples' noise and the reference patch's noise enters its gradient; the ratio is far inside the
3×-of-noise margin the self-check leaves, and the 9× change of the noise variance must show in it."""


def test_alignment_variance_predicts_the_scatter_of_aligned_positions():
    import cv2

    from vision.estimators.surface.align import (
        align_templates,
        alignment_variance,
        sample_templates,
        template_products,
    )

    rng = np.random.default_rng(5)
    clean = cv2.GaussianBlur(rng.uniform(0, 255, (260, 300)).astype(np.float32), (0, 0), 2.0)
    clean = np.clip((clean - 128.0) * 3.0 + 128.0, 10, 245)
    px = np.column_stack([rng.uniform(30, 270, 40), rng.uniform(30, 230, 40)])
    half = 7
    A = np.tile(np.eye(2), (len(px), 1, 1))
    for noise in (2.0, 6.0):  # DN: the prediction follows the noise level
        found, predicted = [], []
        for _ in range(120):
            ref = np.clip(clean + rng.normal(0, noise, clean.shape), 0, 255).astype(np.float32)
            img = np.clip(clean + rng.normal(0, noise, clean.shape), 0, 255).astype(np.float32)
            tmpl, grad = sample_templates(ref, px, half)
            tmpl, grad = tmpl.astype(np.float32), grad.astype(np.float32)
            prods = template_products(tmpl, grad, half)
            pos, ncc = align_templates(img, px, A, tmpl, grad, half, 10, None, prods)
            found.append(pos - px)
            predicted.append(alignment_variance(A, prods[1], ncc, half))
        scatter = np.var(np.asarray(found), axis=0).sum(axis=1)  # per patch, x + y (px²)
        ratio = float(np.mean(np.asarray(predicted)) / np.mean(scatter))
        print(f"noise {noise} DN: predicted / actual variance {ratio:.2f}")
        assert ALIGN_VARIANCE_RATIO[0] < ratio < ALIGN_VARIANCE_RATIO[1]


KERNEL_POSE_TOL_RAD = 1e-9
KERNEL_PATCH_TOL_PX = 1e-4
"""The compiled kernels against their numpy references: equal to round-off (sums in another order; the
alignment's float32 products summed in float64)."""


def test_compiled_fit_and_alignment_equal_the_numpy_references(cams, monkeypatch):
    from vision.estimators import posefit
    from vision.estimators.surface import align

    rng = np.random.default_rng(11)
    pts_b = rng.uniform(-0.35, 0.35, (60, 3))
    _, _, uv = _project(cams, pts_b, (5.0, -10.0, 30.0), c=(0.01, 0.0, -0.05))
    # a few gross outliers exercise the Huber weights; prior weights and clusters vary
    obs = [PoseObservations(cam, undistort_to_ideal_pixels(cam, u + rng.normal(0, 0.3, u.shape)
                                                          + (rng.uniform(size=u.shape) < 0.05) * 8.0),
                            pts_b, rng.uniform(0.5, 1.5, len(pts_b)), rng.integers(0, 6, len(pts_b)))
           for cam, u in zip(cams, uv, strict=True)]
    R0 = matrix_from_euler(np.radians([7.0, -8.0, 31.0]))
    fits = {}
    for kernels in ("numba", "numpy"):
        monkeypatch.setattr(posefit, "KERNELS", kernels)
        fits[kernels] = [fit_pose(obs, R0, np.zeros(3), huber_px=1.0),
                         fit_pose(obs[:1], R0, np.zeros(3), fit_position=False, huber_px=1.0)]
    for a, b in zip(fits["numba"], fits["numpy"], strict=True):
        assert a.converged == b.converged and a.iterations == b.iterations
        assert np.max(np.abs(a.R_eb - b.R_eb)) < KERNEL_POSE_TOL_RAD
        assert np.allclose(a.cov, b.cov, rtol=1e-6, atol=0) and np.allclose(a.residual_px, b.residual_px, atol=1e-7)
    import cv2

    img = cv2.GaussianBlur(rng.uniform(0, 255, (200, 240)).astype(np.float32), (0, 0), 2.0)
    img = np.clip(img * 3.0 - 250.0, 0, 255).astype(np.uint8)
    px = rng.uniform(40, 160, (12, 2))
    tmpl, grad = align.sample_templates(img.astype(np.float32), px, 7)
    tmpl, grad = tmpl.astype(np.float32), grad.astype(np.float32)
    A = np.tile(np.array([[1.02, 0.05], [-0.03, 0.97]]), (len(px), 1, 1))
    moved = cv2.warpAffine(img, np.array([[1.0, 0.0, 0.6], [0.0, 1.0, -0.4]]), (240, 200), flags=cv2.INTER_LINEAR)
    out = {}
    for kernels in ("numba", "numpy"):
        monkeypatch.setattr(align, "KERNELS", kernels)
        out[kernels] = align.align_templates(moved, px, A, tmpl, grad, 7, 8)
    assert np.max(np.abs(out["numba"][0] - out["numpy"][0])) < KERNEL_PATCH_TOL_PX
    assert np.max(np.abs(out["numba"][1] - out["numpy"][1])) < 1e-5
    assert np.max(np.abs(out["numba"][0] - px)) > 0.3  # the patches moved
    # the surface warp (compiled) equals the numpy warp to round-off; the undistortion bit for bit
    from vision.estimators import geometry

    warp = align.SurfaceWarp(7)
    X_sub = rng.uniform(-0.3, 0.3, (20, 1, 3)) + rng.uniform(-0.01, 0.01, (20, len(warp.sub_offsets_px), 3))
    R = matrix_from_euler(np.radians([3.0, 5.0, -2.0]))
    uv = rng.uniform(0, 1000, (50, 2))
    res = {}
    for kernels in ("numba", "numpy"):
        monkeypatch.setattr(align, "KERNELS", kernels)
        monkeypatch.setattr(geometry, "KERNELS", kernels)
        res[kernels] = (warp.warp_xy(cams[0], X_sub, R, np.zeros(3)), undistort_to_ideal_pixels(cams[1], uv))
    (A_a, (wx_a, wy_a), c_a), (A_b, (wx_b, wy_b), c_b) = res["numba"][0], res["numpy"][0]
    assert np.allclose(A_a, A_b, rtol=1e-12, atol=1e-12) and np.allclose(c_a, c_b, rtol=0, atol=1e-9)
    assert np.max(np.abs(wx_a - wx_b)) < 1e-5 and np.max(np.abs(wy_a - wy_b)) < 1e-5
    assert np.max(np.abs(wx_a)) > 1.0  # a real warp
    assert np.array_equal(res["numba"][1], res["numpy"][1]) and np.max(np.abs(res["numba"][1] - uv)) > 0.1
