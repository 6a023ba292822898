"""Pure byte decoders (and encoders, for the emulator) of the supported IMU serial protocols.

``make_decoder(name, mounting=...)`` returns a decoder with ``feed(data: bytes) -> list[ImuSample]`` and a
``counters`` dict (:data:`COUNTER_NAMES`). Serial-port I/O lives in ``services.io.serial_imu``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError
from imu.protocols.base import COUNTER_NAMES, Decoder, ImuSample
from imu.protocols.csvline import CsvLineDecoder
from imu.protocols.vectornav import VectorNavDecoder
from imu.protocols.witmotion import WitMotionDecoder

__all__ = [
    "COUNTER_NAMES",
    "DEFAULT_MOUNTING",
    "PROTOCOL_NAMES",
    "CsvLineDecoder",
    "Decoder",
    "ImuSample",
    "VectorNavDecoder",
    "WitMotionDecoder",
    "make_decoder",
]

PROTOCOL_NAMES: tuple[str, ...] = ("csvline", "vectornav", "witmotion")
DEFAULT_MOUNTING: dict[str, str] = {"csvline": "frd", "vectornav": "frd", "witmotion": "flu"}
"""Each protocol's usual sensor axes (used when no mounting is given)."""


def make_decoder(protocol: str, mounting: str | NDArray[np.float64] | None = None) -> Decoder:
    """A fresh decoder for ``protocol`` (one of :data:`PROTOCOL_NAMES`) with mounting ``R_bs``."""
    if protocol not in PROTOCOL_NAMES:
        raise RigInputError(f"unknown IMU protocol {protocol!r}; choose one of {', '.join(PROTOCOL_NAMES)}")
    m = DEFAULT_MOUNTING[protocol] if mounting is None else mounting
    if protocol == "csvline":
        return CsvLineDecoder(m)
    if protocol == "vectornav":
        return VectorNavDecoder(m)
    return WitMotionDecoder(m)
