"""Full-scale ranges of an IMU preset as :class:`fusion.plausibility.SensorLimits` (generic limits when the
part is unknown or its preset has no finite range)."""

from __future__ import annotations

import math

from fusion.plausibility import GENERIC_ACCEL_RANGE_M_S2, GENERIC_GYRO_RANGE_RAD_S, SensorLimits

__all__ = ["sensor_limits_for_preset"]


def sensor_limits_for_preset(preset: str | None) -> SensorLimits:
    """Limits of the IMU preset ``preset`` (``imu.presets``), or the generic ones for None."""
    if preset is None:
        return SensorLimits()
    from imu.presets import get_preset

    model = get_preset(preset)
    gyro = model.gyro.range_rad_s if math.isfinite(model.gyro.range_rad_s) else GENERIC_GYRO_RANGE_RAD_S
    accel = model.accel.range_m_s2 if math.isfinite(model.accel.range_m_s2) else GENERIC_ACCEL_RANGE_M_S2
    return SensorLimits(
        gyro, accel, f"preset {preset}: ±{math.degrees(gyro):.0f} °/s, ±{accel / 9.80665:.0f} g"
    )
