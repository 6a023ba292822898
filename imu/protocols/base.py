"""Shared pieces of the IMU byte protocols: the decoded sample, the counter set, the mounting transform."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["COUNTER_NAMES", "Decoder", "ImuSample", "new_counters", "to_body"]

Vec3 = tuple[float, float, float]

COUNTER_NAMES = (
    "frames_ok",
    "checksum_errors",
    "garbage_bytes",
    "parse_errors",
    "skipped_messages",
    "unsupported_messages",
    "unchecked_frames",
    "time_resets",
)
"""Decoder counters: frames decoded; frames with a bad checksum; bytes discarded (not part of a decoded or
deliberately skipped message); well-framed messages whose fields do not parse; messages skipped on purpose
(comments, ``$VNERR``, register replies); valid messages of a type this decoder does not use; frames accepted
without a checksum; backward jumps of the sensor clock (reset)."""


@dataclass(frozen=True)
class ImuSample:
    """One decoded IMU sample, body FRD (after the mounting rotation): s, rad/s, m/s², °C.

    Iterating yields ``(t_s, gyro_rad_s, accel_m_s2, temp_c)``."""

    t_s: float | None
    """Sensor time, s, when the protocol carries one, else None (the reader stamps host time)."""
    gyro_rad_s: Vec3
    """Angular rate about body x, y, z, rad/s."""
    accel_m_s2: Vec3
    """Specific force along body x, y, z, m/s²."""
    temp_c: float | None = None
    """Sensor temperature, °C, if sent."""

    def __iter__(self) -> Iterator[object]:
        return iter((self.t_s, self.gyro_rad_s, self.accel_m_s2, self.temp_c))


def new_counters() -> dict[str, int]:
    """A fresh counter dict with every name of :data:`COUNTER_NAMES` at 0."""
    return dict.fromkeys(COUNTER_NAMES, 0)


def to_body(R_bs: NDArray[np.float64], v_s: tuple[float, float, float] | list[float]) -> Vec3:
    """``R_bs @ v_s`` as a tuple (sensor axes → body FRD)."""
    x, y, z = (R_bs @ np.asarray(v_s, dtype=np.float64)).tolist()
    return (float(x), float(y), float(z))


class Decoder:
    """Interface of a byte-stream decoder: ``feed(data) -> list[ImuSample]`` and ``counters``."""

    name = "base"
    counters: dict[str, int]

    def feed(self, data: bytes) -> list[ImuSample]:
        """Consume ``data`` (any chunking) and return the samples completed by it."""
        raise NotImplementedError
