"""Truth motion of the rig: scenarios as pure functions of time.

A scenario gives, at any times ``t_s``, the model's attitude, Euler rates, body rates, body angular
acceleration and the position of the centre of rotation (heave), from which :meth:`MotionState.specific_force_b`
gives what an ideal accelerometer at a lever arm measures.

Built-in scenarios (every one starts at the rig zero: level, nose north, at t = 0):

``paper-pitch``
    Single-DOF sinusoidal pitch, roll = yaw = 0, as the paper's Figs. 8–9. Our reading of those figures:
    θ(t) = 20° · sin(2π · 0.5 Hz · t) — a ±20° swing with a 2 s period, peak pitch rate 62.8 °/s (1.10 rad/s).
``rig-3dof``
    Roll and pitch multi-sines inside the Cranfield rig's ±30° limits, yaw over the full circle (a 20 °/s
    turn plus a multi-sine), frequencies chosen incommensurate so the motion does not repeat.
``heave``
    ``rig-3dof`` plus heave of the centre of rotation up to 0.75 m (the rig's maximum),
    z(t) = −0.375 (1 − cos 2π·0.2 t) m.
``static``
    At rest, level (optionally at a fixed ``offset_deg`` attitude).

Each axis angle is ``offset + rate·t + Σ A_k sin(2π f_k t + φ_k)``, so derivatives are analytic. A user profile
from an attitude CSV (README, "File formats") is interpolated with cubic splines (:func:`scenario_from_csv`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from fusion.conventions import (
    GRAVITY_E_M_S2,
    body_rates_from_euler_rates,
    matrix_from_quaternion,
    quaternion_from_euler,
    wrap_angle_rad,
)
from fusion.errors import RigInputError

__all__ = [
    "SCENARIO_NAMES",
    "CsvProfile",
    "MotionState",
    "MultiSine",
    "Scenario",
    "SineTerm",
    "make_scenario",
    "scenario_from_csv",
    "scenario_from_dict",
]

FloatArray = NDArray[np.float64]

RIG_ROLL_PITCH_LIMIT_DEG = 30.0
"""Roll and pitch range of the Cranfield 3-DOF rig (±30°)."""
RIG_HEAVE_LIMIT_M = 0.75
"""Maximum heave travel of the Cranfield 4-DOF rig (m)."""


@dataclass(frozen=True)
class MotionState:
    """Truth kinematics at ``N`` times. Arrays indexed by sample; frames per :mod:`fusion.conventions`."""

    t_s: FloatArray
    """(N,) time, s."""
    euler_rad: FloatArray
    """(N, 3) roll, pitch, yaw (yaw wrapped to (−π, π])."""
    euler_rate_rad_s: FloatArray
    """(N, 3) Euler rates."""
    euler_acc_rad_s2: FloatArray
    """(N, 3) second derivatives of the Euler angles."""
    q_eb: FloatArray
    """(N, 4) attitude quaternion, body → earth."""
    omega_b_rad_s: FloatArray
    """(N, 3) body rates p, q, r."""
    alpha_b_rad_s2: FloatArray
    """(N, 3) body angular acceleration (d/dt of body rates)."""
    position_e_m: FloatArray
    """(N, 3) centre of rotation in NED (heave: z, negative is up)."""
    velocity_e_m_s: FloatArray
    """(N, 3) velocity of the centre of rotation, NED."""
    accel_e_m_s2: FloatArray
    """(N, 3) acceleration of the centre of rotation, NED."""

    def specific_force_b(self, lever_arm_b_m: ArrayLike = (0.0, 0.0, 0.0)) -> FloatArray:
        """Specific force (N, 3), m/s², body axes, at a body-fixed point ``lever_arm_b_m`` (3,) from the
        centre of rotation: ``f_b = R_beᵀ(a_e − g_e) + α × r + ω × (ω × r)``. Level at rest: [0, 0, −g]."""
        r = np.asarray(lever_arm_b_m, dtype=np.float64).reshape(3)
        R_eb = matrix_from_quaternion(self.q_eb)
        f_centre = np.einsum("nji,nj->ni", R_eb, self.accel_e_m_s2 - GRAVITY_E_M_S2)
        w = self.omega_b_rad_s
        return np.asarray(f_centre + np.cross(self.alpha_b_rad_s2, r) + np.cross(w, np.cross(w, r)), dtype=np.float64)

    def point_position_e(self, p_b_m: ArrayLike) -> FloatArray:
        """Earth (NED) position (N, 3), m, of a body-fixed point ``p_b_m`` (3,)."""
        p = np.asarray(p_b_m, dtype=np.float64).reshape(3)
        offset_e = np.einsum("nij,j->ni", matrix_from_quaternion(self.q_eb), p)
        return np.asarray(self.position_e_m + offset_e, dtype=np.float64)


class Scenario(Protocol):
    """A truth motion: a pure function of time."""

    @property
    def name(self) -> str: ...

    def sample(self, t_s: ArrayLike) -> MotionState:
        """Kinematics at times ``t_s`` (N,) or scalar, seconds."""
        ...

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form for ``rig.toml`` ``[scenario]``; :func:`scenario_from_dict` inverts it."""
        ...


def _motion_from_euler(
    t: FloatArray,
    e: FloatArray,
    de: FloatArray,
    dde: FloatArray,
    pos: FloatArray,
    vel: FloatArray,
    acc: FloatArray,
) -> MotionState:
    """Assemble a :class:`MotionState` from Euler angles and their first two derivatives (N, 3)."""
    phi, theta = e[:, 0], e[:, 1]
    dphi, dtheta = de[:, 0], de[:, 1]
    omega = body_rates_from_euler_rates(e, de)
    # ω = W(e) ė, so α = W(e) ë + Ẇ(e, ė) ė; Ẇ written out from W's rows.
    alpha_w = body_rates_from_euler_rates(e, dde)
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    dpsi = de[:, 2]
    alpha = alpha_w + np.stack(
        [
            -ct * dtheta * dpsi,
            -sf * dphi * dtheta + (cf * dphi * ct - sf * st * dtheta) * dpsi,
            -cf * dphi * dtheta + (-sf * dphi * ct - cf * st * dtheta) * dpsi,
        ],
        axis=-1,
    )
    e_wrapped = e.copy()
    e_wrapped[:, 2] = wrap_angle_rad(e[:, 2])
    return MotionState(
        t_s=t,
        euler_rad=e_wrapped,
        euler_rate_rad_s=de,
        euler_acc_rad_s2=dde,
        q_eb=quaternion_from_euler(e),
        omega_b_rad_s=omega,
        alpha_b_rad_s2=alpha,
        position_e_m=pos,
        velocity_e_m_s=vel,
        accel_e_m_s2=acc,
    )


@dataclass(frozen=True)
class SineTerm:
    """One sinusoid ``amplitude · sin(2π f t + phase)``; amplitude in deg (angles) or m (heave)."""

    amplitude: float
    frequency_hz: float
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        for label, value in (("amplitude", self.amplitude), ("frequency_hz", self.frequency_hz)):
            if not math.isfinite(value):
                raise RigInputError(f"sine term {label} must be finite, got {value!r}")
        if self.frequency_hz < 0.0:
            raise RigInputError(f"sine term frequency_hz must be >= 0, got {self.frequency_hz!r}")


def _sines(terms: Sequence[SineTerm], t: FloatArray, scale: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    x = np.zeros_like(t)
    dx = np.zeros_like(t)
    ddx = np.zeros_like(t)
    for term in terms:
        w = 2.0 * math.pi * term.frequency_hz
        a = term.amplitude * scale
        arg = w * t + term.phase_rad
        x += a * np.sin(arg)
        dx += a * w * np.cos(arg)
        ddx -= a * w * w * np.sin(arg)
    return x, dx, ddx


@dataclass(frozen=True)
class MultiSine:
    """Euler angles as offsets, constant rates and sums of sines; heave as raised-cosine terms.

    ``roll``, ``pitch``, ``yaw``: sine terms in degrees. ``yaw_rate_deg_s``: a constant turn. ``offset_deg``:
    [roll, pitch, yaw] offsets. ``heave``: terms (A m, f Hz) giving z = −Σ A/2 · (1 − cos 2π f t) (up is −z).
    """

    name: str
    roll: tuple[SineTerm, ...] = ()
    pitch: tuple[SineTerm, ...] = ()
    yaw: tuple[SineTerm, ...] = ()
    yaw_rate_deg_s: float = 0.0
    offset_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heave: tuple[SineTerm, ...] = ()
    enforce_rig_limits: bool = True

    def __post_init__(self) -> None:
        if len(self.offset_deg) != 3 or not all(math.isfinite(v) for v in self.offset_deg):
            raise RigInputError(f"scenario {self.name!r}: offset_deg must be 3 finite numbers, got {self.offset_deg!r}")
        if not math.isfinite(self.yaw_rate_deg_s):
            raise RigInputError(f"scenario {self.name!r}: yaw_rate_deg_s must be finite")
        if self.enforce_rig_limits:
            limited = (("roll", self.roll, self.offset_deg[0]), ("pitch", self.pitch, self.offset_deg[1]))
            for axis, terms, off in limited:
                peak = abs(off) + sum(abs(t.amplitude) for t in terms)
                if peak > RIG_ROLL_PITCH_LIMIT_DEG + 1e-9:
                    raise RigInputError(
                        f"scenario {self.name!r}: {axis} can reach {peak:.1f}°, beyond the rig's "
                        f"±{RIG_ROLL_PITCH_LIMIT_DEG:.0f}° (set enforce_rig_limits = false to allow)"
                    )
            travel = sum(abs(t.amplitude) for t in self.heave)
            if travel > RIG_HEAVE_LIMIT_M + 1e-9:
                raise RigInputError(
                    f"scenario {self.name!r}: heave travel {travel:.2f} m exceeds the rig's {RIG_HEAVE_LIMIT_M} m"
                )

    def sample(self, t_s: ArrayLike) -> MotionState:
        """Kinematics at times ``t_s`` (N,) seconds."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        deg = math.pi / 180.0
        e = np.empty((t.size, 3))
        de = np.empty_like(e)
        dde = np.empty_like(e)
        for i, terms in enumerate((self.roll, self.pitch, self.yaw)):
            e[:, i], de[:, i], dde[:, i] = _sines(terms, t, deg)
            e[:, i] += self.offset_deg[i] * deg
        e[:, 2] += self.yaw_rate_deg_s * deg * t
        de[:, 2] += self.yaw_rate_deg_s * deg
        pos = np.zeros((t.size, 3))
        vel = np.zeros_like(pos)
        acc = np.zeros_like(pos)
        for term in self.heave:
            w = 2.0 * math.pi * term.frequency_hz
            half = 0.5 * term.amplitude
            arg = w * t + term.phase_rad
            pos[:, 2] -= half * (1.0 - np.cos(arg))
            vel[:, 2] -= half * w * np.sin(arg)
            acc[:, 2] -= half * w * w * np.cos(arg)
        return _motion_from_euler(t, e, de, dde, pos, vel, acc)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (degrees, Hz, m) for ``rig.toml``."""

        def terms(ts: tuple[SineTerm, ...]) -> list[list[float]]:
            return [[t.amplitude, t.frequency_hz, t.phase_rad] for t in ts]

        return {
            "name": self.name,
            "kind": "multisine",
            "roll": terms(self.roll),
            "pitch": terms(self.pitch),
            "yaw": terms(self.yaw),
            "yaw_rate_deg_s": self.yaw_rate_deg_s,
            "offset_deg": list(self.offset_deg),
            "heave": terms(self.heave),
            "enforce_rig_limits": self.enforce_rig_limits,
        }


def _rig3dof_axes() -> dict[str, Any]:
    return {
        "roll": (SineTerm(14.0, 0.31), SineTerm(8.0, 0.73), SineTerm(4.0, 1.37)),
        "pitch": (SineTerm(12.0, 0.23), SineTerm(9.0, 0.61), SineTerm(5.0, 1.13)),
        "yaw": (SineTerm(25.0, 0.17), SineTerm(6.0, 0.89)),
        "yaw_rate_deg_s": 20.0,
    }


def _builtin(name: str) -> MultiSine:
    if name == "paper-pitch":
        return MultiSine(name, pitch=(SineTerm(20.0, 0.5),))
    if name == "rig-3dof":
        return MultiSine(name, **_rig3dof_axes())
    if name == "heave":
        return MultiSine(name, heave=(SineTerm(RIG_HEAVE_LIMIT_M, 0.2),), **_rig3dof_axes())
    if name == "static":
        return MultiSine(name)
    raise RigInputError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIO_NAMES)} or give a CSV profile")


SCENARIO_NAMES: tuple[str, ...] = ("paper-pitch", "rig-3dof", "heave", "static")


def _terms_from(value: Any, where: str) -> tuple[SineTerm, ...]:
    if isinstance(value, SineTerm):
        return (value,)
    try:
        out = []
        for item in value:
            if isinstance(item, SineTerm):
                out.append(item)
            else:
                vals = [float(v) for v in item]
                if len(vals) not in (2, 3):
                    raise ValueError
                out.append(SineTerm(*vals))
        return tuple(out)
    except (TypeError, ValueError) as exc:
        raise RigInputError(
            f"{where}: expected a list of [amplitude, frequency_hz(, phase_rad)], got {value!r}"
        ) from exc


_MULTISINE_KEYS = {"roll", "pitch", "yaw", "yaw_rate_deg_s", "offset_deg", "heave", "enforce_rig_limits"}


def make_scenario(name: str, **overrides: Any) -> Scenario:
    """A built-in scenario by name, with optional overrides of :class:`MultiSine` fields.

    Overrides: ``roll``/``pitch``/``yaw``/``heave`` as lists of ``[amplitude, frequency_hz(, phase_rad)]``,
    ``yaw_rate_deg_s``, ``offset_deg``, ``enforce_rig_limits``. Unknown names or keys raise RigInputError.
    """
    base = _builtin(name)
    unknown = set(overrides) - _MULTISINE_KEYS
    if unknown:
        raise RigInputError(f"scenario {name!r}: unknown setting(s) {', '.join(sorted(unknown))}")
    fields_: dict[str, Any] = {}
    for key, value in overrides.items():
        if key in ("roll", "pitch", "yaw", "heave"):
            fields_[key] = _terms_from(value, f"scenario {name!r} {key}")
        elif key == "offset_deg":
            try:
                off = tuple(float(v) for v in value)
            except (TypeError, ValueError) as exc:
                raise RigInputError(f"scenario {name!r}: offset_deg must be 3 numbers, got {value!r}") from exc
            fields_[key] = off
        elif key == "yaw_rate_deg_s":
            try:
                fields_[key] = float(value)
            except (TypeError, ValueError) as exc:
                raise RigInputError(f"scenario {name!r}: yaw_rate_deg_s must be a number, got {value!r}") from exc
        else:
            fields_[key] = bool(value)
    if not fields_:
        return base
    return MultiSine(
        name=name,
        roll=fields_.get("roll", base.roll),
        pitch=fields_.get("pitch", base.pitch),
        yaw=fields_.get("yaw", base.yaw),
        yaw_rate_deg_s=fields_.get("yaw_rate_deg_s", base.yaw_rate_deg_s),
        offset_deg=fields_.get("offset_deg", base.offset_deg),
        heave=fields_.get("heave", base.heave),
        enforce_rig_limits=fields_.get("enforce_rig_limits", base.enforce_rig_limits),
    )


@dataclass(frozen=True)
class CsvProfile:
    """A user-defined motion: an attitude CSV (README, "File formats") interpolated by cubic splines (unwrapped angles).

    Outside the file's time span the profile holds its end values (rates zero). An optional ``z_m`` column
    gives heave of the centre of rotation (NED, m).
    """

    name: str
    path: str
    t_s: FloatArray = field(repr=False)
    euler_rad: FloatArray = field(repr=False)
    z_m: FloatArray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.t_s.size < 4:
            raise RigInputError(f"{self.path}: a motion profile needs at least 4 samples, got {self.t_s.size}")

    def sample(self, t_s: ArrayLike) -> MotionState:
        """Kinematics at times ``t_s`` (N,) seconds."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        tc = np.clip(t, self.t_s[0], self.t_s[-1])
        inside = ((t >= self.t_s[0]) & (t <= self.t_s[-1]))[:, None]
        spline = CubicSpline(self.t_s, np.unwrap(self.euler_rad, axis=0), axis=0)
        e = spline(tc)
        de = np.where(inside, spline(tc, 1), 0.0)
        dde = np.where(inside, spline(tc, 2), 0.0)
        pos = np.zeros((t.size, 3))
        vel = np.zeros_like(pos)
        acc = np.zeros_like(pos)
        if self.z_m is not None:
            zs = CubicSpline(self.t_s, self.z_m)
            pos[:, 2] = zs(tc)
            vel[:, 2] = np.where(inside[:, 0], zs(tc, 1), 0.0)
            acc[:, 2] = np.where(inside[:, 0], zs(tc, 2), 0.0)
        return _motion_from_euler(t, e, de, dde, pos, vel, acc)

    def to_dict(self) -> dict[str, Any]:
        """``{"name", "kind": "csv", "path"}``."""
        return {"name": self.name, "kind": "csv", "path": self.path}


def scenario_from_csv(path: str | Path) -> CsvProfile:
    """A :class:`CsvProfile` from an attitude CSV (``t_s, roll_deg, pitch_deg, yaw_deg[, z_m]``)."""
    from fusion.formats import read_attitude_csv  # formats imports nothing from here; kept local for clarity

    table = read_attitude_csv(path)
    z = table.extra.get("z_m")
    return CsvProfile(
        name=Path(path).stem, path=str(path), t_s=table.t_s, euler_rad=table.euler_rad, z_m=None if z is None else z
    )


def scenario_from_dict(d: Mapping[str, Any]) -> Scenario:
    """Inverse of ``Scenario.to_dict()`` (a ``rig.toml`` ``[scenario]`` table)."""
    data = dict(d)
    kind = data.pop("kind", "multisine")
    if kind == "csv":
        if "path" not in data:
            raise RigInputError("scenario of kind 'csv' needs a 'path'")
        return scenario_from_csv(str(data["path"]))
    if kind != "multisine":
        raise RigInputError(f"scenario kind must be 'multisine' or 'csv', got {kind!r}")
    name = data.pop("name", None)
    if not isinstance(name, str):
        raise RigInputError("scenario needs a 'name'")
    if name in SCENARIO_NAMES:
        return make_scenario(name, **data)
    unknown = set(data) - _MULTISINE_KEYS
    if unknown:
        raise RigInputError(f"scenario {name!r}: unknown setting(s) {', '.join(sorted(unknown))}")
    return MultiSine(
        name=name,
        roll=_terms_from(data.get("roll", ()), f"scenario {name!r} roll"),
        pitch=_terms_from(data.get("pitch", ()), f"scenario {name!r} pitch"),
        yaw=_terms_from(data.get("yaw", ()), f"scenario {name!r} yaw"),
        yaw_rate_deg_s=float(data.get("yaw_rate_deg_s", 0.0)),
        offset_deg=tuple(float(v) for v in data.get("offset_deg", (0.0, 0.0, 0.0))),  # type: ignore[arg-type]
        heave=_terms_from(data.get("heave", ()), f"scenario {name!r} heave"),
        enforce_rig_limits=bool(data.get("enforce_rig_limits", True)),
    )
