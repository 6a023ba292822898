"""Faults scripted in time for the IMU simulator, to exercise a filter's fault handling.

Each fault is a frozen dataclass; times are simulation seconds (same clock as the scenario). ``sensor`` is
``"gyro"`` or ``"accel"`` and ``axis`` 0, 1, 2 = body x, y, z (FRD).

* :class:`BiasStep` — from ``t_s`` on, the axis's bias jumps by ``step`` (rad/s or m/s²).
* :class:`SaturationBurst` — during [t_start_s, t_end_s) the axis's input is driven by an extra ``value``
  (default: twice the full-scale range), so the output pins at the range limit (a shock / knock).
* :class:`StuckAxis` — during [t_start_s, t_end_s) the axis repeats the last value before the fault.
* :class:`DropoutBurst` — samples in [t_start_s, t_end_s) are not delivered at all.

Text form (for the command line): ``bias-step:t=10,sensor=gyro,axis=2,step=0.01``,
``saturation:start=5,end=5.2,sensor=accel,axis=0[,value=400]``, ``stuck:start=3,end=4,sensor=gyro,axis=1``,
``dropout:start=8,end=8.5``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

from fusion.errors import RigInputError

__all__ = [
    "FAULT_KINDS",
    "BiasStep",
    "DropoutBurst",
    "Fault",
    "SaturationBurst",
    "StuckAxis",
    "fault_from_dict",
    "fault_to_dict",
    "faults_from_sequence",
    "parse_fault",
]

Sensor = Literal["gyro", "accel"]


def _check_sensor_axis(owner: str, sensor: str, axis: int) -> None:
    if sensor not in ("gyro", "accel"):
        raise RigInputError(f"{owner}.sensor must be 'gyro' or 'accel', got {sensor!r}")
    if axis not in (0, 1, 2):
        raise RigInputError(f"{owner}.axis must be 0, 1 or 2 (body x, y, z), got {axis!r}")


def _check_interval(owner: str, start: float, end: float) -> None:
    if not (math.isfinite(start) and math.isfinite(end) and end > start):
        raise RigInputError(f"{owner}: need finite t_start_s < t_end_s, got {start!r}, {end!r}")


@dataclass(frozen=True)
class BiasStep:
    """From ``t_s`` on, add ``step`` (rad/s for gyro, m/s² for accel) to one axis's bias."""

    t_s: float
    sensor: Sensor
    axis: int
    step: float

    def __post_init__(self) -> None:
        _check_sensor_axis("BiasStep", self.sensor, self.axis)
        if not (math.isfinite(self.t_s) and math.isfinite(self.step)):
            raise RigInputError(f"BiasStep: t_s and step must be finite, got {self.t_s!r}, {self.step!r}")


@dataclass(frozen=True)
class SaturationBurst:
    """During [t_start_s, t_end_s), drive one axis with an extra ``value`` (None = 2 × range) so it saturates."""

    t_start_s: float
    t_end_s: float
    sensor: Sensor
    axis: int
    value: float | None = None

    def __post_init__(self) -> None:
        _check_sensor_axis("SaturationBurst", self.sensor, self.axis)
        _check_interval("SaturationBurst", self.t_start_s, self.t_end_s)
        if self.value is not None and not math.isfinite(self.value):
            raise RigInputError(f"SaturationBurst.value must be finite, got {self.value!r}")


@dataclass(frozen=True)
class StuckAxis:
    """During [t_start_s, t_end_s), one axis repeats its last output before the fault."""

    t_start_s: float
    t_end_s: float
    sensor: Sensor
    axis: int

    def __post_init__(self) -> None:
        _check_sensor_axis("StuckAxis", self.sensor, self.axis)
        _check_interval("StuckAxis", self.t_start_s, self.t_end_s)


@dataclass(frozen=True)
class DropoutBurst:
    """Samples with nominal time in [t_start_s, t_end_s) are lost."""

    t_start_s: float
    t_end_s: float

    def __post_init__(self) -> None:
        _check_interval("DropoutBurst", self.t_start_s, self.t_end_s)


Fault = BiasStep | SaturationBurst | StuckAxis | DropoutBurst
FAULT_KINDS: dict[str, type[BiasStep] | type[SaturationBurst] | type[StuckAxis] | type[DropoutBurst]] = {
    "bias-step": BiasStep,
    "saturation": SaturationBurst,
    "stuck": StuckAxis,
    "dropout": DropoutBurst,
}
_ALIASES = {"t": "t_s", "start": "t_start_s", "end": "t_end_s"}


def fault_to_dict(fault: Fault) -> dict[str, Any]:
    """Plain-data form ``{"kind": ..., fields...}`` (for TOML)."""
    kind = next(k for k, cls in FAULT_KINDS.items() if isinstance(fault, cls))
    return {"kind": kind, **{k: v for k, v in asdict(fault).items() if v is not None}}


def fault_from_dict(d: Mapping[str, Any]) -> Fault:
    """Inverse of :func:`fault_to_dict`; RigInputError names the bad key or value."""
    data = dict(d)
    kind = data.pop("kind", None)
    cls = FAULT_KINDS.get(str(kind))
    if cls is None:
        raise RigInputError(f"unknown fault kind {kind!r}; choose one of {', '.join(FAULT_KINDS)}")
    fields = {_ALIASES.get(k, k): v for k, v in data.items()}
    allowed = set(cls.__dataclass_fields__)
    unknown = set(fields) - allowed
    if unknown:
        raise RigInputError(f"fault {kind!r}: unknown field(s) {', '.join(sorted(unknown))}; allowed {sorted(allowed)}")
    try:
        conv: dict[str, Any] = {}
        for k, v in fields.items():
            if k == "sensor":
                conv[k] = str(v)
            elif k == "axis":
                conv[k] = int(v)
            else:
                conv[k] = float(v)
        return cls(**conv)
    except TypeError as exc:
        raise RigInputError(f"fault {kind!r}: missing field(s): {exc}") from exc
    except ValueError as exc:
        if isinstance(exc, RigInputError):
            raise
        raise RigInputError(f"fault {kind!r}: bad value in {data!r}") from exc


def parse_fault(text: str) -> Fault:
    """Parse ``kind:key=value,key=value`` (see the module docstring)."""
    kind, _, rest = text.partition(":")
    d: dict[str, Any] = {"kind": kind.strip()}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise RigInputError(f"fault {text!r}: expected key=value, got {item!r}")
        d[key.strip()] = value.strip()
    return fault_from_dict(d)


def faults_from_sequence(items: Sequence[Mapping[str, Any]]) -> tuple[Fault, ...]:
    """Faults from a list of dicts (e.g. a TOML array of tables)."""
    return tuple(fault_from_dict(i) for i in items)
