"""The ``sim`` service: owns the scenario clock and publishes ground truth on ``rig/<rig>/truth``.

Scenario time ``t_s = 0`` is rig-clock time ``start_ns`` (UNIX epoch ns, default: now + ``start_delay_s``);
each :class:`~services.messages.Truth` carries both ``t_ns = start_ns + t_s·1e9`` and ``t_s``, so the other
simulated sources (``imu --source sim``, ``vision --source run-dir``) take the epoch from the first truth
message they receive (``--clock sim``) and stay on the same clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusion.errors import RigInputError
from fusion.motion import MotionState, Scenario, make_scenario, scenario_from_dict
from services.messages import Truth
from services.node import Node, NodeSettings, Pacer, settings_from_table

__all__ = ["SimServiceSettings", "run_sim_service", "scenario_for", "truth_messages"]

CHUNK_S = 0.1
"""Scenario samples are computed in vectorised chunks of this length (s)."""


@dataclass(frozen=True)
class SimServiceSettings:
    """``[services.sim]``: truth publication rate (Hz), duration (s; None = until stopped), clock start."""

    rate_hz: float = 100.0
    duration_s: float | None = None
    start_ns: int | None = None
    start_delay_s: float = 0.5

    def __post_init__(self) -> None:
        if not (isinstance(self.rate_hz, int | float) and 0 < self.rate_hz <= 10_000):
            raise RigInputError(f"[services.sim] rate_hz = {self.rate_hz!r}: expected 0 < rate_hz <= 10000 Hz")
        if self.duration_s is not None and not (isinstance(self.duration_s, int | float) and self.duration_s > 0):
            raise RigInputError(f"[services.sim] duration_s = {self.duration_s!r}: expected > 0 s")
        if self.start_ns is not None and not (isinstance(self.start_ns, int) and self.start_ns >= 0):
            raise RigInputError(f"[services.sim] start_ns = {self.start_ns!r}: expected a UNIX time in ns")
        if not (isinstance(self.start_delay_s, int | float) and 0 <= self.start_delay_s <= 3600):
            raise RigInputError(f"[services.sim] start_delay_s = {self.start_delay_s!r}: expected 0..3600 s")

    @classmethod
    def from_table(cls, table: Mapping[str, Any], **overrides: Any) -> SimServiceSettings:
        given = {k: v for k, v in overrides.items() if v is not None}
        return settings_from_table(cls, table, "[services.sim]", **given)


def scenario_for(body: Mapping[str, Any], name: str | None) -> Scenario:
    """The scenario of a rig file body (``[scenario]`` table), or the built-in ``name`` (default paper-pitch)."""
    if name is not None:
        return make_scenario(name)
    table = body.get("scenario")
    if table is None:
        return make_scenario("paper-pitch")
    if not isinstance(table, Mapping):
        raise RigInputError("[scenario] must be a table")
    return scenario_from_dict(table)


def truth_messages(state: MotionState, pacer: Pacer, seq0: int, scenario: str) -> list[Truth]:
    """Truth records for every sample of ``state`` (times in scenario seconds), sequence numbers from ``seq0``."""
    e_deg = np.degrees(state.euler_rad)
    de_deg = np.degrees(state.euler_rate_rad_s)
    out = []
    for i, t in enumerate(state.t_s.tolist()):
        q = state.q_eb[i]
        w = state.omega_b_rad_s[i]
        p = state.position_e_m[i]
        out.append(
            Truth(
                t_ns=pacer.t_ns(t),
                seq=seq0 + i,
                t_s=t,
                roll_deg=float(e_deg[i, 0]),
                pitch_deg=float(e_deg[i, 1]),
                yaw_deg=float(e_deg[i, 2]),
                roll_rate_deg_s=float(de_deg[i, 0]),
                pitch_rate_deg_s=float(de_deg[i, 1]),
                yaw_rate_deg_s=float(de_deg[i, 2]),
                qw=float(q[0]),
                qx=float(q[1]),
                qy=float(q[2]),
                qz=float(q[3]),
                p_rad_s=float(w[0]),
                q_rad_s=float(w[1]),
                r_rad_s=float(w[2]),
                north_m=float(p[0]),
                east_m=float(p[1]),
                down_m=float(p[2]),
                scenario=scenario,
            )
        )
    return out


def run_sim_service(node_settings: NodeSettings, settings: SimServiceSettings, scenario: Scenario) -> None:
    """Run the sim service until stopped (or ``duration_s`` of scenario time has been published)."""
    start_ns = settings.start_ns
    if start_ns is None:
        start_ns = time.time_ns() + round(settings.start_delay_s * 1e9)
    dt = 1.0 / settings.rate_hz
    n_total = math.inf if settings.duration_s is None else math.floor(settings.duration_s * settings.rate_hz) + 1
    with Node(node_settings) as node:
        pub = node.publish(node.topics.truth)
        pacer = Pacer(node, start_ns)
        node.notes.update(scenario=scenario.name, start_ns=start_ns, rate_hz=settings.rate_hz)
        node.log.info("clock", start_ns=start_ns, scenario=scenario.name, rate_hz=settings.rate_hz)
        k = 0
        chunk = max(1, round(CHUNK_S * settings.rate_hz))
        while node.running and k < n_total:
            n = int(min(chunk, n_total - k))
            t = (k + np.arange(n)) * dt
            msgs = truth_messages(scenario.sample(t), pacer, pub.seq, scenario.name)
            for msg in msgs:
                pacer.wait_until(msg.t_s)
                if not node.running:
                    break
                pub.put(msg)
                node.notes["t_s"] = round(msg.t_s, 3)
            k += n
        if node.running:
            node.stop("duration reached")
