"""The fusion filter's typed state: what a rewind restores (:class:`FilterState`) and one history entry
(:class:`HistoryRecord`).

The state is a mutable record whose fields the error-state core (:mod:`fusion.filter_core`) reassigns —
never mutates in place — so a :meth:`FilterState.copy` (shallow) is a snapshot: the covariance arrays are
fresh at every step and shared between a snapshot and the live state until the next one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.filter_math import Quat

__all__ = ["EMPTY_BLOCK", "IDENTITY_C", "CovBlock", "FilterState", "HistoryRecord", "Vec3"]

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

CovBlock = tuple[float, float, float, float, float, float, float, Quat]
"""Pending covariance block: ``(Σdt, Σu·dt (3), Σf·dt (3), product of the rotation increments)``."""

EMPTY_BLOCK: CovBlock = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (1.0, 0.0, 0.0, 0.0))

IDENTITY_C: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
"""The identity gyro correction matrix, row-major."""


@dataclass(slots=True, eq=False)
class FilterState:
    """Nominal state, error covariance and the bookkeeping a rewind must restore."""

    P: FloatArray
    """(n, n) error-state covariance (attitude error rad, bias rad/s, calibration, g-sensitivity, temperature
    coefficients, Gauss–Markov bias, time offset s — :attr:`fusion.filter_settings.FilterSettings.n_states`)."""
    initialised: bool = False
    """The attitude was initialised (from vision or accelerometer tilt)."""
    q: Quat = (1.0, 0.0, 0.0, 0.0)
    """Attitude ``q_eb`` [w, x, y, z], body → earth."""
    b: Vec3 = (0.0, 0.0, 0.0)
    """Gyro bias, rad/s, body axes."""
    C: tuple[float, ...] = IDENTITY_C
    """Gyro correction matrix, row-major (9,): ``ω = C (ω_meas − b − ...)``."""
    G: tuple[float, ...] = (0.0,) * 9
    """g-sensitivity, row-major (9,), (rad/s)/(m/s²)."""
    K: Vec3 = (0.0, 0.0, 0.0)
    """Gyro bias temperature coefficients, (rad/s)/°C."""
    m: Vec3 = (0.0, 0.0, 0.0)
    """Gauss–Markov part of the gyro bias, rad/s."""
    temp_offset_c: float = 0.0
    """Sample temperature minus the reference temperature, °C (held over samples without one)."""
    temp_hold: bool = True
    """The current interval has no temperature: the bias noise includes the temperature drift."""
    last_vision_t: float | None = None
    """Time of the latest accepted (or initialising) vision measurement, s."""
    rej_since_t: float | None = None
    """Time of the first vision rejection of the current run of rejections, s."""
    rej_count: int = 0
    """Vision rejections in a row."""
    accepted_since_init: int = 0
    """Vision updates accepted since the latest (re-)initialisation."""
    nis: float = math.nan
    """NIS of the latest gated vision measurement."""
    last_gravity_t: float | None = None
    """Time of the latest accepted gravity update, s."""
    yaw_unobserved: bool = False
    """Initialised from accelerometer tilt, no vision since (yaw assumed)."""
    acc: CovBlock = EMPTY_BLOCK
    """Covariance block not yet propagated (P is at the start of it)."""
    td: float = 0.0
    """Camera-to-IMU time offset estimate t̂_d, s (``t_imu = t_cam + t_d``; 0 unless estimated)."""

    def copy(self) -> FilterState:
        """A snapshot (shallow: the fields are immutable values or arrays never modified once shared)."""
        return FilterState(
            self.P,
            self.initialised,
            self.q,
            self.b,
            self.C,
            self.G,
            self.K,
            self.m,
            self.temp_offset_c,
            self.temp_hold,
            self.last_vision_t,
            self.rej_since_t,
            self.rej_count,
            self.accepted_since_init,
            self.nis,
            self.last_gravity_t,
            self.yaw_unobserved,
            self.acc,
            self.td,
        )


@dataclass(slots=True, eq=False)
class HistoryRecord:
    """The filter at one IMU sample: its time, the raw sample and the state after it."""

    t_s: float
    """Sample time, s (filter clock)."""
    gyro_rad_s: Vec3
    """Raw gyro sample, rad/s, body."""
    accel_m_s2: Vec3
    """Raw specific force, m/s², body."""
    state: FilterState
    """State at ``t_s`` (after the updates applied there)."""
    temp_c: float | None
    """The sample's temperature as given (°C; None: none)."""
