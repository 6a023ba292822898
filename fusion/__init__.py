"""attitude-rig fusion layer: attitude conventions, rig motion, file formats, metrics and the filter.

The lowest layer: imports nothing else of ours. Conventions are stated once, in :mod:`fusion.conventions`.
"""

from fusion.conventions import (
    GRAVITY_M_S2,
    attitude_error_rotvec,
    body_rates_from_euler_rates,
    euler_from_quaternion,
    euler_rates_from_body_rates,
    matrix_from_quaternion,
    quaternion_from_euler,
)
from fusion.errors import RigInputError
from fusion.formats import AttitudeTable, ImuTable, read_attitude_csv, read_imu_csv, write_attitude_csv, write_imu_csv
from fusion.metrics import ErrorReport, attitude_errors
from fusion.motion import SCENARIO_NAMES, MotionState, Scenario, make_scenario

__all__ = [
    "GRAVITY_M_S2",
    "SCENARIO_NAMES",
    "AttitudeTable",
    "ErrorReport",
    "ImuTable",
    "MotionState",
    "RigInputError",
    "Scenario",
    "attitude_error_rotvec",
    "attitude_errors",
    "body_rates_from_euler_rates",
    "euler_from_quaternion",
    "euler_rates_from_body_rates",
    "make_scenario",
    "matrix_from_quaternion",
    "quaternion_from_euler",
    "read_attitude_csv",
    "read_imu_csv",
    "write_attitude_csv",
    "write_imu_csv",
]
