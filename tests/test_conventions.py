"""The attitude convention, pinned three independent ways: the paper's eq. 35 written out, scipy, physics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fusion.conventions import (
    GRAVITY_M_S2,
    GimbalLockError,
    attitude_error_rotvec,
    body_rates_from_euler_rates,
    dcm_from_euler,
    euler_error_rad,
    euler_from_dcm,
    euler_from_matrix,
    euler_from_quaternion,
    euler_rates_from_body_rates,
    interpolate_quaternions,
    matrix_from_euler,
    matrix_from_quaternion,
    quaternion_from_euler,
    quaternion_from_matrix,
    quaternion_from_rotvec,
    quaternion_multiply,
    rotate_vector,
    rotvec_from_quaternion,
    wrap_angle_rad,
)

EXACT = 1e-12
ROUND_TRIP = 1e-9
GIMBAL_MARGIN_RAD = math.radians(0.5)

PHI, THETA, PSI = math.radians(10.0), math.radians(20.0), math.radians(30.0)


def paper_eq35(phi: float, theta: float, psi: float) -> np.ndarray:
    """Kasula et al. eq. 35, typed in literally (earth → body)."""
    c, s = math.cos, math.sin
    return np.array(
        [
            [c(theta) * c(psi), c(theta) * s(psi), -s(theta)],
            [
                s(phi) * s(theta) * c(psi) - c(phi) * s(psi),
                s(phi) * s(theta) * s(psi) + c(phi) * c(psi),
                s(phi) * c(theta),
            ],
            [
                c(phi) * s(theta) * c(psi) + s(phi) * s(psi),
                c(phi) * s(theta) * s(psi) - s(phi) * c(psi),
                c(phi) * c(theta),
            ],
        ]
    )


def paper_eq31_33(phi: float, theta: float, psi: float) -> np.ndarray:
    """R = R_X R_Y R_Z with eqs. 31–33."""
    c, s = math.cos, math.sin
    RX = np.array([[1, 0, 0], [0, c(phi), s(phi)], [0, -s(phi), c(phi)]])
    RY = np.array([[c(theta), 0, -s(theta)], [0, 1, 0], [s(theta), 0, c(theta)]])
    RZ = np.array([[c(psi), s(psi), 0], [-s(psi), c(psi), 0], [0, 0, 1]])
    return RX @ RY @ RZ


def test_paper_dcm_is_transpose_of_body_to_earth() -> None:
    e = np.array([PHI, THETA, PSI])
    np.testing.assert_allclose(dcm_from_euler(e), paper_eq35(PHI, THETA, PSI), atol=EXACT)
    np.testing.assert_allclose(paper_eq31_33(PHI, THETA, PSI), paper_eq35(PHI, THETA, PSI), atol=EXACT)
    np.testing.assert_allclose(matrix_from_euler(e), paper_eq35(PHI, THETA, PSI).T, atol=EXACT)
    np.testing.assert_allclose(
        matrix_from_quaternion(quaternion_from_euler(e)), paper_eq35(PHI, THETA, PSI).T, atol=EXACT
    )


def test_paper_extraction_eqs_36_38() -> None:
    R = paper_eq35(PHI, THETA, PSI)
    theta = math.atan(-R[0, 2] / math.sqrt(R[0, 0] ** 2 + R[0, 1] ** 2))
    psi = math.atan(R[0, 1] / R[0, 0])
    phi = math.atan(R[1, 2] / R[2, 2])
    np.testing.assert_allclose(euler_from_dcm(R), [phi, theta, psi], atol=EXACT)


def test_matches_scipy_intrinsic_zyx_and_scalar_first_quaternion() -> None:
    rot = Rotation.from_euler("ZYX", [PSI, THETA, PHI])
    e = np.array([PHI, THETA, PSI])
    np.testing.assert_allclose(matrix_from_euler(e), rot.as_matrix(), atol=EXACT)
    q_scipy = rot.as_quat(scalar_first=True)
    q_scipy = q_scipy if q_scipy[0] >= 0 else -q_scipy
    np.testing.assert_allclose(quaternion_from_euler(e), q_scipy, atol=EXACT)
    v = np.array([0.3, -1.2, 2.0])
    np.testing.assert_allclose(rotate_vector(quaternion_from_euler(e), v), rot.apply(v), atol=EXACT)


def test_physical_facts() -> None:
    nose_b = np.array([1.0, 0.0, 0.0])
    right_wing_b = np.array([0.0, 1.0, 0.0])
    up = math.radians(10.0)
    # Positive pitch raises the nose: body x gets a negative earth z (NED z is down).
    assert rotate_vector(quaternion_from_euler([0.0, up, 0.0]), nose_b)[2] < -0.17
    # Positive roll lowers the right wing: body y gets a positive earth z.
    assert rotate_vector(quaternion_from_euler([up, 0.0, 0.0]), right_wing_b)[2] > 0.17
    # Positive yaw turns the nose east: body x gets a positive earth y.
    assert rotate_vector(quaternion_from_euler([0.0, 0.0, up]), nose_b)[1] > 0.17
    # Level at rest an accelerometer reads -g on z: f_b = R_be (0 - g_e).
    g_e = np.array([0.0, 0.0, GRAVITY_M_S2])
    f_b = matrix_from_euler([0.0, 0.0, 1.0]).T @ (-g_e)
    np.testing.assert_allclose(f_b, [0.0, 0.0, -GRAVITY_M_S2], atol=EXACT)
    # Nose up by θ: the accelerometer x axis sees +g sin θ.
    f_b = matrix_from_euler([0.0, up, 0.0]).T @ (-g_e)
    assert f_b[0] == pytest.approx(GRAVITY_M_S2 * math.sin(up))


euler_strategy = st.tuples(
    st.floats(-math.pi + 1e-6, math.pi - 1e-6),
    st.floats(-math.pi / 2 + GIMBAL_MARGIN_RAD, math.pi / 2 - GIMBAL_MARGIN_RAD),
    st.floats(-math.pi + 1e-6, math.pi - 1e-6),
)


@settings(max_examples=300, deadline=None)
@given(euler_strategy)
def test_round_trips_outside_gimbal_band(e: tuple[float, float, float]) -> None:
    ea = np.array(e)
    q = quaternion_from_euler(ea)
    assert q[0] >= 0.0
    np.testing.assert_allclose(euler_error_rad(euler_from_quaternion(q), ea), 0.0, atol=ROUND_TRIP)
    np.testing.assert_allclose(euler_from_matrix(matrix_from_euler(ea)), ea, atol=ROUND_TRIP)
    # q and -q are the same attitude.
    np.testing.assert_allclose(euler_from_quaternion(-q), euler_from_quaternion(q), atol=ROUND_TRIP)
    np.testing.assert_allclose(quaternion_from_matrix(matrix_from_quaternion(-q)), q, atol=ROUND_TRIP)
    np.testing.assert_allclose(np.linalg.norm(attitude_error_rotvec(-q, q)), 0.0, atol=1e-7)
    rv = rotvec_from_quaternion(q)
    np.testing.assert_allclose(
        quaternion_from_rotvec(rv) * np.sign(quaternion_from_rotvec(rv)[0] + 1e-300), q, atol=1e-9
    )


@settings(max_examples=200, deadline=None)
@given(euler_strategy, st.tuples(*[st.floats(-3.0, 3.0)] * 3))
def test_euler_rates_body_rates_inverse(e: tuple[float, float, float], d: tuple[float, float, float]) -> None:
    pqr = body_rates_from_euler_rates(np.array(e), np.array(d))
    np.testing.assert_allclose(euler_rates_from_body_rates(np.array(e), pqr), d, atol=1e-6)


def test_body_rates_match_quaternion_kinematics() -> None:
    e0 = np.array([0.2, -0.3, 1.0])
    de = np.array([0.5, -0.2, 0.8])
    h = 1e-6
    q0, q1 = quaternion_from_euler(e0), quaternion_from_euler(e0 + h * de)
    from fusion.conventions import quaternion_conjugate

    w_fd = rotvec_from_quaternion(quaternion_multiply(quaternion_conjugate(q0), q1)) / h
    np.testing.assert_allclose(body_rates_from_euler_rates(e0, de), w_fd, atol=1e-5)


def test_gimbal_band_is_explicit() -> None:
    with pytest.raises(GimbalLockError):
        euler_rates_from_body_rates([0.0, math.pi / 2, 0.0], [0.1, 0.0, 0.0])
    # At exactly θ = 90° roll and yaw merge; extraction returns roll 0 and the same rotation.
    e = np.array([0.3, math.pi / 2, 0.5])
    back = euler_from_matrix(matrix_from_euler(e))
    assert back[0] == 0.0
    assert back[1] == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(matrix_from_euler(back), matrix_from_euler(e), atol=1e-9)


def test_wrap_and_error() -> None:
    np.testing.assert_allclose(wrap_angle_rad([math.pi, -math.pi, 3 * math.pi, 0.1]), [math.pi, math.pi, math.pi, 0.1])
    np.testing.assert_allclose(
        euler_error_rad([0, 0, math.radians(179)], [0, 0, math.radians(-179)]), [0, 0, math.radians(-2)]
    )
    q_ref = quaternion_from_euler([0.1, 0.2, 0.3])
    delta = np.array([0.01, -0.02, 0.005])
    q_est = quaternion_multiply(q_ref, quaternion_from_rotvec(delta))
    np.testing.assert_allclose(attitude_error_rotvec(q_est, q_ref), delta, atol=1e-12)


def test_interpolate_quaternions_slerp_midpoint() -> None:
    q = quaternion_from_euler(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    mid = interpolate_quaternions([0.0, 2.0], q, [1.0, 5.0])
    np.testing.assert_allclose(euler_from_quaternion(mid), [[0, 0, 0.5], [0, 0, 1.0]], atol=1e-12)
