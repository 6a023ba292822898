"""attitude-rig fusion layer: attitude conventions, rig motion, file formats, metrics and the filter.

The lowest layer: imports nothing else of ours. Conventions are stated once, in :mod:`fusion.conventions`.
"""

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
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
    from fusion.formats import (
        AttitudeTable,
        ImuTable,
        read_attitude_csv,
        read_imu_csv,
        write_attitude_csv,
        write_imu_csv,
    )
    from fusion.metrics import ErrorReport, attitude_errors
    from fusion.motion import SCENARIO_NAMES, MotionState, Scenario, make_scenario

_HOME = {
    "conventions": ("GRAVITY_M_S2", "attitude_error_rotvec", "body_rates_from_euler_rates", "euler_from_quaternion",
                    "euler_rates_from_body_rates", "matrix_from_quaternion", "quaternion_from_euler"),
    "errors": ("RigInputError",),
    "formats": ("AttitudeTable", "ImuTable", "read_attitude_csv", "read_imu_csv", "write_attitude_csv",
                "write_imu_csv"),
    "metrics": ("ErrorReport", "attitude_errors"),
    "motion": ("SCENARIO_NAMES", "MotionState", "Scenario", "make_scenario"),
}  # fmt: skip
_MODULE_OF = {name: module for module, names in _HOME.items() for name in names}


def __getattr__(name: str) -> Any:
    """The package's names are imported on first use (a command such as ``rig fuse`` then does not pay for
    scipy's interpolation and statistics modules it never calls)."""
    import importlib
    import importlib.util

    module = _MODULE_OF.get(name)
    if module is None:
        if name.startswith("_") or importlib.util.find_spec(f"fusion.{name}") is None:
            raise AttributeError(f"module 'fusion' has no attribute {name!r}")
        return importlib.import_module(f"fusion.{name}")  # a submodule (as the eager imports had loaded them)
    value = getattr(importlib.import_module(f"fusion.{module}"), name)
    globals()[name] = value
    return value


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
