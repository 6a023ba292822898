"""Attitude from vision alone while the IMU is lost: a constant-rate Kalman tracker on Euler angles.

It is the fusion service's own estimate in ``vision_only`` mode, never a relay of the last vision message: each
measurement must be newer than the state, within a gate around the prediction (so one wild message — roll 90°
from a foreign publisher — is rejected and counted), and moves the state by the Kalman gain only.

The state is ``x = [φ θ ψ  φ̇ θ̇ ψ̇]`` (rad, rad/s) with its full 6×6 covariance, run by filterpy's
``KalmanFilter``; between measurements ``dt`` apart::

    predict:  x⁻ = F x,  F = [[I, dt I], [0, I]],  P⁻ = F P Fᵀ + Q(dt)   (Q: continuous white angular acceleration)
    gate:     |wrap(z − φ⁻)_i| ≤ max(GATE_MIN, GATE_SIGMAS · sqrt(S_ii)),  S = P⁻_φφ + R
    update:   filterpy's Kalman update with the innovation wrapped to (−π, π]

A measurement that fails the gate or is not newer than the state leaves the state untouched.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from fusion.conventions import wrap_angle_rad

__all__ = ["VisionOnlyTracker"]

RATE_NOISE_RAD_S2: Final = math.radians(200.0)
"""Angular acceleration noise density of the tracker, rad/s² per √(1/s): a rig manoeuvres within seconds."""
GATE_SIGMAS: Final = 5.0
GATE_MIN_RAD: Final = math.radians(3.0)
INITIAL_RATE_SIGMA_RAD_S: Final = math.radians(30.0)
MIN_MEAS_SIGMA_RAD: Final = math.radians(0.05)


class VisionOnlyTracker:
    """Euler angles (roll, pitch, yaw; rad) and their rates from vision alone; see the module docstring."""

    def __init__(self) -> None:
        self._kf: KalmanFilter | None = None
        self._t_s = 0.0
        self.accepted = 0
        self.rejected = 0

    @property
    def initialised(self) -> bool:
        return self._kf is not None

    def reset(self, t_s: float, euler_rad: NDArray[np.float64], sigma_rad: NDArray[np.float64],
              rate_rad_s: NDArray[np.float64] | None = None) -> None:
        """Start from an estimate at ``t_s`` (s): ``euler_rad`` (3,), ``sigma_rad`` (3,) 1σ, ``rate_rad_s`` (3,)
        Euler rates (zero if None)."""
        rate = np.zeros(3) if rate_rad_s is None else np.nan_to_num(np.asarray(rate_rad_s, dtype=np.float64))
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x = np.concatenate([np.asarray(euler_rad, dtype=np.float64), rate])
        var_angle = np.maximum(np.asarray(sigma_rad, dtype=np.float64), MIN_MEAS_SIGMA_RAD) ** 2
        kf.P = np.diag(np.concatenate([var_angle, np.full(3, INITIAL_RATE_SIGMA_RAD_S**2)]))
        kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self._kf = kf
        self._t_s = float(t_s)

    def clear(self) -> None:
        self._kf = None

    def update(self, t_s: float, euler_rad: NDArray[np.float64], sigma_rad: NDArray[np.float64]) -> bool:
        """One vision measurement at ``t_s`` (s): ``euler_rad`` (3,), 1σ ``sigma_rad`` (3,). Returns whether it was
        accepted (newer than the state and within the gate); the first one initialises the tracker."""
        z = np.asarray(euler_rad, dtype=np.float64)
        sigma = np.maximum(np.asarray(sigma_rad, dtype=np.float64), MIN_MEAS_SIGMA_RAD)
        kf = self._kf
        if kf is None:
            self.reset(t_s, z, sigma)
            self.accepted += 1
            return True
        dt = float(t_s) - self._t_s
        if not dt > 0:
            self.rejected += 1
            return False
        x_before, p_before = kf.x.copy(), kf.P.copy()
        kf.F = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
        kf.Q = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=RATE_NOISE_RAD_S2**2, block_size=3,
                                        order_by_dim=False)
        kf.predict()
        pred = kf.x[:3].copy()
        nu = np.asarray(wrap_angle_rad(z - pred), dtype=np.float64)
        r = np.diag(sigma**2)
        gate = np.maximum(GATE_MIN_RAD, GATE_SIGMAS * np.sqrt(np.diag(kf.P[:3, :3] + r)))
        if np.any(np.abs(nu) > gate):
            kf.x, kf.P = x_before, p_before
            self.rejected += 1
            return False
        kf.update(pred + nu, R=r)
        kf.x[:3] = wrap_angle_rad(kf.x[:3])
        self._t_s = float(t_s)
        self.accepted += 1
        return True

    def _filter(self) -> KalmanFilter:
        assert self._kf is not None
        return self._kf

    @property
    def t_s(self) -> float:
        self._filter()
        return self._t_s

    @property
    def euler_rad(self) -> NDArray[np.float64]:
        return np.asarray(self._filter().x[:3], dtype=np.float64).copy()

    @property
    def euler_rate_rad_s(self) -> NDArray[np.float64]:
        return np.asarray(self._filter().x[3:], dtype=np.float64).copy()

    @property
    def sigma_rad(self) -> NDArray[np.float64]:
        return np.sqrt(np.diag(self._filter().P)[:3])
