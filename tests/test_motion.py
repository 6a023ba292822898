"""Truth motion: scenario shapes, and rates/accelerations against finite differences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusion.conventions import GRAVITY_M_S2, quaternion_conjugate, quaternion_multiply, rotvec_from_quaternion
from fusion.errors import RigInputError
from fusion.formats import AttitudeTable, write_attitude_csv
from fusion.motion import SCENARIO_NAMES, make_scenario, scenario_from_csv, scenario_from_dict

STEP_S = 1e-4
RATE_FD_TOL_RAD_S = 1e-5
ACC_FD_TOL_RAD_S2 = 2e-4
SF_FD_TOL_M_S2 = 1e-3


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_rates_and_accelerations_match_finite_differences(name: str) -> None:
    scenario = make_scenario(name)
    t = np.linspace(0.3, 7.3, 71)
    m0, mp, mm = scenario.sample(t), scenario.sample(t + STEP_S), scenario.sample(t - STEP_S)
    w_fd = rotvec_from_quaternion(quaternion_multiply(quaternion_conjugate(mm.q_eb), mp.q_eb)) / (2 * STEP_S)
    np.testing.assert_allclose(m0.omega_b_rad_s, w_fd, atol=RATE_FD_TOL_RAD_S)
    alpha_fd = (mp.omega_b_rad_s - mm.omega_b_rad_s) / (2 * STEP_S)
    np.testing.assert_allclose(m0.alpha_b_rad_s2, alpha_fd, atol=ACC_FD_TOL_RAD_S2)
    e_fd = (
        np.unwrap(np.stack([mm.euler_rad, mp.euler_rad]), axis=0)[1]
        - np.unwrap(np.stack([mm.euler_rad, mp.euler_rad]), axis=0)[0]
    ) / (2 * STEP_S)
    np.testing.assert_allclose(m0.euler_rate_rad_s, e_fd, atol=RATE_FD_TOL_RAD_S)
    # Specific force at a lever arm against a second difference of that point's earth position.
    lever = np.array([0.12, -0.05, 0.03])
    p0, pp, pm = m0.point_position_e(lever), mp.point_position_e(lever), mm.point_position_e(lever)
    a_e = (pp - 2 * p0 + pm) / STEP_S**2
    from fusion.conventions import GRAVITY_E_M_S2, matrix_from_quaternion

    f_fd = np.einsum("nji,nj->ni", matrix_from_quaternion(m0.q_eb), a_e - GRAVITY_E_M_S2)
    np.testing.assert_allclose(m0.specific_force_b(lever), f_fd, atol=SF_FD_TOL_M_S2)


def test_scenario_shapes() -> None:
    t = np.linspace(0, 20, 4001)
    pitch = make_scenario("paper-pitch").sample(t)
    assert np.rad2deg(np.abs(pitch.euler_rad[:, 1])).max() == pytest.approx(20.0, abs=1e-3)
    assert np.abs(pitch.euler_rad[:, [0, 2]]).max() == 0.0
    rig = make_scenario("rig-3dof").sample(np.linspace(0, 60, 6001))
    assert np.rad2deg(np.abs(rig.euler_rad[:, :2])).max() <= 30.0
    assert np.ptp(np.unwrap(rig.euler_rad[:, 2])) > 2 * np.pi  # yaw covers the full circle
    heave = make_scenario("heave").sample(t)
    assert heave.position_e_m[:, 2].min() == pytest.approx(-0.75, abs=1e-3)
    static = make_scenario("static").sample(t)
    np.testing.assert_allclose(static.specific_force_b(), np.tile([0, 0, -GRAVITY_M_S2], (t.size, 1)))
    for name in SCENARIO_NAMES:
        start = make_scenario(name).sample([0.0])
        np.testing.assert_allclose(start.euler_rad, 0.0, atol=1e-12)


def test_dict_round_trip_and_overrides() -> None:
    s = make_scenario("paper-pitch", pitch=[[10.0, 1.0]])
    back = scenario_from_dict(s.to_dict())
    t = np.linspace(0, 3, 31)
    np.testing.assert_allclose(back.sample(t).euler_rad, s.sample(t).euler_rad)
    with pytest.raises(RigInputError, match="beyond the rig"):
        make_scenario("paper-pitch", pitch=[[45.0, 1.0]])
    with pytest.raises(RigInputError, match="unknown scenario"):
        make_scenario("barrel-roll")
    with pytest.raises(RigInputError, match="unknown setting"):
        make_scenario("static", wobble=3)


def test_csv_profile_reproduces_a_scenario(tmp_path: Path) -> None:
    src = make_scenario("rig-3dof")
    t = np.arange(0, 10, 0.01)
    m = src.sample(t)
    write_attitude_csv(tmp_path / "p.csv", AttitudeTable(t_s=t, euler_rad=m.euler_rad))
    prof = scenario_from_csv(tmp_path / "p.csv")
    tq = np.linspace(1, 9, 50)
    np.testing.assert_allclose(prof.sample(tq).omega_b_rad_s, src.sample(tq).omega_b_rad_s, atol=1e-3)
    assert scenario_from_dict(prof.to_dict()).name == "p"
