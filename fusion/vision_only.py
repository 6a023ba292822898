"""Attitude from vision alone while the IMU is lost: a per-axis constant-rate Kalman tracker on Euler angles.

It is the fusion service's own estimate in ``vision_only`` mode, never a relay of the last vision message: each
measurement must be newer than the state, within a gate around the prediction (so one wild message — roll 90°
from a foreign publisher — is rejected and counted), and moves the state by the Kalman gain only.

Per axis (angle φ, rate ω; rad, rad/s), between measurements ``dt`` apart::

    predict:  φ⁻ = φ + ω dt,   P⁻ = P + Pω dt² + q dt³/3 (angle),  Pω⁻ = Pω + q dt
    gate:     |wrap(z − φ⁻)| ≤ max(GATE_MIN, GATE_SIGMAS · sqrt(P⁻ + R))
    update:   k = P⁻ / (P⁻ + R),  φ = φ⁻ + k ν,  ω = ω + k_ω ν with k_ω = P_φω / (P⁻ + R),  P = (1 − k) P⁻

The cross-covariance is dropped (a diagonal tracker): adequate for a fallback whose σ is reported honestly
large.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import wrap_angle_rad

__all__ = ["VisionOnlyTracker"]

RATE_NOISE_RAD_S2: Final = math.radians(200.0)
"""Angular acceleration noise density of the tracker, rad/s² per √(1/s): a rig manoeuvres within seconds."""
GATE_SIGMAS: Final = 5.0
GATE_MIN_RAD: Final = math.radians(3.0)
INITIAL_RATE_SIGMA_RAD_S: Final = math.radians(30.0)
MIN_MEAS_SIGMA_RAD: Final = math.radians(0.05)


@dataclass
class _State:
    t_s: float
    angle_rad: NDArray[np.float64]
    rate_rad_s: NDArray[np.float64]
    var_angle: NDArray[np.float64]
    var_rate: NDArray[np.float64]


class VisionOnlyTracker:
    """Euler angles (roll, pitch, yaw; rad) and their rates from vision alone; see the module docstring."""

    def __init__(self) -> None:
        self._s: _State | None = None
        self.accepted = 0
        self.rejected = 0

    @property
    def initialised(self) -> bool:
        return self._s is not None

    def reset(self, t_s: float, euler_rad: NDArray[np.float64], sigma_rad: NDArray[np.float64],
              rate_rad_s: NDArray[np.float64] | None = None) -> None:
        """Start from an estimate at ``t_s`` (s): ``euler_rad`` (3,), ``sigma_rad`` (3,) 1σ, ``rate_rad_s`` (3,)
        Euler rates (zero if None)."""
        rate = np.zeros(3) if rate_rad_s is None else np.nan_to_num(np.asarray(rate_rad_s, dtype=np.float64))
        self._s = _State(float(t_s), np.asarray(euler_rad, dtype=np.float64).copy(), rate,
                         np.maximum(np.asarray(sigma_rad, dtype=np.float64), MIN_MEAS_SIGMA_RAD) ** 2,
                         np.full(3, INITIAL_RATE_SIGMA_RAD_S**2))

    def clear(self) -> None:
        self._s = None

    def update(self, t_s: float, euler_rad: NDArray[np.float64], sigma_rad: NDArray[np.float64]) -> bool:
        """One vision measurement at ``t_s`` (s): ``euler_rad`` (3,), 1σ ``sigma_rad`` (3,). Returns whether it was
        accepted (newer than the state and within the gate); the first one initialises the tracker."""
        z = np.asarray(euler_rad, dtype=np.float64)
        r = np.maximum(np.asarray(sigma_rad, dtype=np.float64), MIN_MEAS_SIGMA_RAD) ** 2
        s = self._s
        if s is None:
            self.reset(t_s, z, np.sqrt(r))
            self.accepted += 1
            return True
        dt = float(t_s) - s.t_s
        if not dt > 0:
            self.rejected += 1
            return False
        q = RATE_NOISE_RAD_S2**2
        pred = s.angle_rad + s.rate_rad_s * dt
        p_angle = s.var_angle + s.var_rate * dt**2 + q * dt**3 / 3.0
        p_rate = s.var_rate + q * dt
        p_cross = s.var_rate * dt + q * dt**2 / 2.0
        nu = np.asarray(wrap_angle_rad(z - pred), dtype=np.float64)
        gate = np.maximum(GATE_MIN_RAD, GATE_SIGMAS * np.sqrt(p_angle + r))
        if np.any(np.abs(nu) > gate):
            self.rejected += 1
            return False
        k_angle = p_angle / (p_angle + r)
        k_rate = p_cross / (p_angle + r)
        s.angle_rad = np.asarray(wrap_angle_rad(pred + k_angle * nu), dtype=np.float64)
        s.rate_rad_s = s.rate_rad_s + k_rate * nu
        s.var_angle = (1.0 - k_angle) * p_angle
        s.var_rate = p_rate - k_rate * p_cross
        s.t_s = float(t_s)
        self.accepted += 1
        return True

    @property
    def t_s(self) -> float:
        assert self._s is not None
        return self._s.t_s

    @property
    def euler_rad(self) -> NDArray[np.float64]:
        assert self._s is not None
        return self._s.angle_rad.copy()

    @property
    def euler_rate_rad_s(self) -> NDArray[np.float64]:
        assert self._s is not None
        return self._s.rate_rad_s.copy()

    @property
    def sigma_rad(self) -> NDArray[np.float64]:
        assert self._s is not None
        return np.sqrt(self._s.var_angle)
