"""The ``sim`` service: owns the scenario clock and publishes ground truth on ``rig/<rig>/truth``.

Scenario time ``t_s = 0`` is rig-clock time ``start_ns`` (UNIX epoch ns, default: now + ``start_delay_s``);
each :class:`~services.runtime.messages.Truth` carries both ``t_ns = start_ns + t_s·1e9`` and ``t_s``, so the other
simulated sources (``imu --source sim``, ``vision --source run-dir``) take the epoch from the first truth
message they receive (``--clock sim``) and stay on the same clock.

A sim service started without ``start_ns`` first listens to the other services' health for
``resume_wait_s``: if one of them already follows a clock (its ``start_ns`` note), the sim continues that clock
from the current scenario time instead of starting a new one — so a crashed sim that ``rig up`` restarts does
not put truth on a different clock from the IMU and vision already running.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fusion.errors import RigInputError
from fusion.motion import MotionState, Scenario, make_scenario
from services.runtime.messages import Clock, Health, Truth
from services.runtime.node import Node, NodeSettings, Pacer, settings_from_table

if TYPE_CHECKING:
    from services.rigfile import RigConfig

__all__ = [
    "SimServiceSettings", "find_running_clock", "run_sim_service", "scenario_for", "truth_messages",
    "wait_for_services",
]

CHUNK_S = 0.1
"""Scenario samples are computed in vectorised chunks of this length (s)."""
CLOCK_RATE_HZ = 10.0
"""Rate of the clock messages on ``rig/<rig>/clock`` (Hz; at most the truth rate)."""


@dataclass(frozen=True)
class SimServiceSettings:
    """``[services.sim]``: truth publication rate (Hz), duration (s; None = until stopped), clock start."""

    rate_hz: float = 100.0
    duration_s: float | None = None
    start_ns: int | None = None
    start_delay_s: float = 0.5
    wait_for: tuple[str, ...] = ()
    """Services whose liveliness token (``rig/<rig>/alive/<name>``) must exist before the clock starts
    (``rig up`` sets the others it starts: a late-starting vision service would otherwise miss the first
    frames). Ignored when ``start_ns`` is given."""
    wait_timeout_s: float = 120.0
    resume_clock: bool = True
    """Without ``start_ns``: continue the clock that running services follow (their health's ``start_ns``)."""
    resume_wait_s: float = 1.5
    """How long to listen for that health (s; health is published at 1 Hz)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.rate_hz, int | float) and 0 < self.rate_hz <= 10_000):
            raise RigInputError(f"[services.sim] rate_hz = {self.rate_hz!r}: expected 0 < rate_hz <= 10000 Hz")
        if self.duration_s is not None and not (isinstance(self.duration_s, int | float) and self.duration_s > 0):
            raise RigInputError(f"[services.sim] duration_s = {self.duration_s!r}: expected > 0 s")
        if self.start_ns is not None and not (isinstance(self.start_ns, int) and self.start_ns >= 0):
            raise RigInputError(f"[services.sim] start_ns = {self.start_ns!r}: expected a UNIX time in ns")
        if not (isinstance(self.start_delay_s, int | float) and 0 <= self.start_delay_s <= 3600):
            raise RigInputError(f"[services.sim] start_delay_s = {self.start_delay_s!r}: expected 0..3600 s")

        if not all(isinstance(n, str) and n and "/" not in n for n in self.wait_for):
            raise RigInputError(f"[services.sim] wait_for = {self.wait_for!r}: expected service names")
        if not (isinstance(self.wait_timeout_s, int | float) and self.wait_timeout_s > 0):
            raise RigInputError(f"[services.sim] wait_timeout_s = {self.wait_timeout_s!r}: expected > 0 s")
        if not isinstance(self.resume_clock, bool):
            raise RigInputError(f"[services.sim] resume_clock = {self.resume_clock!r}: expected true or false")
        if not (isinstance(self.resume_wait_s, int | float) and 0 <= self.resume_wait_s <= 60):
            raise RigInputError(f"[services.sim] resume_wait_s = {self.resume_wait_s!r}: expected 0..60 s")

    @classmethod
    def from_table(cls, table: Mapping[str, Any], **overrides: Any) -> SimServiceSettings:
        given = {k: v for k, v in overrides.items() if v is not None}
        return settings_from_table(cls, table, "[services.sim]", **given)


def scenario_for(rig: RigConfig, name: str | None) -> Scenario:
    """The built-in scenario ``name``, else the rig file's ``[scenario]`` (a csv profile's path already resolved
    against the rig file's directory), else paper-pitch."""
    if name is not None:
        return make_scenario(name)
    return rig.scenario if rig.scenario is not None else make_scenario("paper-pitch")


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


def wait_for_services(node: Node, names: tuple[str, ...], timeout_s: float) -> bool:
    """Wait until every service of ``names`` has its liveliness token; False if stopped meanwhile."""
    assert node.session is not None
    missing = set(names)
    deadline = time.monotonic() + timeout_s
    node.status = "waiting_services"
    node.log.info("waiting_for_services", services=sorted(missing))
    while missing and node.running:
        if time.monotonic() > deadline:
            raise RigInputError(f"sim: service(s) {', '.join(sorted(missing))} not alive within {timeout_s:g} s")
        for reply in node.session.liveliness().get(node.topics.alive("*"), timeout=1.0):
            if reply.ok is not None:
                missing.discard(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        if missing:
            node.poll(0.2)
    node.status = "ok"
    return node.running


def find_running_clock(node: Node, wait_s: float) -> int | None:
    """The ``start_ns`` that another service of this rig reports in its health within ``wait_s``, else None."""
    found: list[int] = []

    def on_health(msg: Health, _arrival_ns: int) -> None:
        start = msg.notes.get("start_ns")
        if msg.service != node.service and isinstance(start, int) and not isinstance(start, bool) and start > 0:
            found.append(start)

    port = node.subscribe(node.topics.health("*"), Health, on_health, check_seq=False)
    deadline = time.monotonic() + wait_s
    while node.running and not found and time.monotonic() < deadline:
        node.poll(min(0.1, max(0.0, deadline - time.monotonic())))
    node.unsubscribe(port)
    return found[0] if found else None


def run_sim_service(node_settings: NodeSettings, settings: SimServiceSettings, scenario: Scenario) -> None:
    """Run the sim service until stopped (or ``duration_s`` of scenario time has been published)."""
    dt = 1.0 / settings.rate_hz
    n_total = math.inf if settings.duration_s is None else math.floor(settings.duration_s * settings.rate_hz) + 1
    # one clock per rig: a second sim (another rig's `rig up` on the same network) refuses to start
    with Node(dataclasses.replace(node_settings, exclusive=True)) as node:
        start_ns = settings.start_ns
        resumed = False
        if start_ns is None and settings.resume_clock:
            start_ns = find_running_clock(node, settings.resume_wait_s)
            resumed = start_ns is not None
        if start_ns is None:
            if settings.wait_for and not wait_for_services(node, settings.wait_for, settings.wait_timeout_s):
                return
            start_ns = time.time_ns() + round(settings.start_delay_s * 1e9)
        pub = node.publish(node.topics.truth)
        # the simulated clock on its own key: the imu and vision services follow it without reading truth
        clock_pub = node.publish(node.topics.clock)
        clock_every = max(1, round(settings.rate_hz / CLOCK_RATE_HZ))
        pacer = Pacer(node, start_ns)
        # A resumed clock continues at the current scenario time (no burst of the truth already past).
        k = max(0, math.ceil((time.time_ns() - start_ns) / 1e9 * settings.rate_hz)) if resumed else 0
        node.notes.update(scenario=scenario.name, start_ns=start_ns, rate_hz=settings.rate_hz)
        node.log.info("clock", start_ns=start_ns, scenario=scenario.name, rate_hz=settings.rate_hz,
                      resumed=resumed, t0_s=round(k / settings.rate_hz, 3))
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
                if msg.seq % clock_every == 0:
                    clock_pub.put(Clock(t_ns=msg.t_ns, seq=clock_pub.seq, t_s=msg.t_s, start_ns=start_ns))
                node.notes["t_s"] = round(msg.t_s, 3)
            k += n
        if node.running:
            node.stop("duration reached")
