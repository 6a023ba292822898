"""The ``imu`` service: publishes :class:`~services.runtime.messages.ImuSample` on ``rig/<rig>/imu/raw``.

Sources
    ``sim``     — :class:`imu.simulator.ImuSimulator` driven by the rig's scenario, each sample published at
                  its sensor time (generated a few tens of ms ahead, paced on the clock).
    ``csv``     — an IMU CSV (README: File formats), e.g. a run directory's ``imu.csv``, replayed at its times.
    ``serial``  — a real IMU on a serial port (``--port URL --protocol NAME``), stamped at reception
                  (``services.io.serial_imu``).

Calibration (every source): ``[services.imu] calibration = "calib.toml"`` — a file written by ``rig imu
calibrate`` (``[imu_calibration]``, :mod:`imu.calibration`); its gyro and accelerometer biases are subtracted
from every sample before it is published (the health notes show the file and the biases). A relative path is
taken from the current directory, as ``path``. ``mounting`` (serial source): the sensor's axes → body FRD
(:mod:`imu.mounting`; default: the protocol's usual axes).

Clock (simulated sources): ``sim`` takes the scenario epoch from the first ``rig/<rig>/clock`` message (so
the IMU is on the sim service's clock, also after a restart); ``local`` starts the scenario now (+ delay);
``start_ns`` pins it. A restarted simulated IMU resumes at the current scenario time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from fusion.errors import RigInputError
from fusion.formats import ImuTable, read_imu_csv
from fusion.motion import Scenario
from fusion.plausibility import SensorLimits, check_imu_file, imu_sample_problem
from services.runtime.messages import Clock, ImuSample
from services.runtime.node import Logger, Node, NodeSettings, OutputPort, Pacer, settings_from_table

if TYPE_CHECKING:
    from imu.calibration import ImuCalibration
    from services.rigfile import ImuConfig

__all__ = [
    "SOURCES",
    "ImuServiceSettings",
    "SimImuSpec",
    "imu_messages",
    "run_imu_service",
    "sim_spec_from_rig",
    "wait_for_sim_clock",
]

SOURCES: Final = ("sim", "csv", "serial")
CLOCKS: Final = ("sim", "local")
SIM_LOOKAHEAD_S: Final = 0.05
"""The simulator generates this much sensor time ahead of the clock (s); samples still go out on time."""


@dataclass(frozen=True)
class ImuServiceSettings:
    """``[services.imu]``: source and its parameters; clock for simulated sources."""

    source: str = "sim"
    path: str | None = None
    """``csv`` source: the IMU CSV (default: ``imu.csv`` next to the rig file)."""
    port: str | None = None
    """``serial`` source: a pyserial URL (``/dev/ttyUSB0``, ``loop://``, ``socket://host:port``)."""
    protocol: str = "csvline"
    baud: int = 115_200
    mounting: str | None = None
    """``serial`` source: sensor axes → body FRD (``frd``, ``flu``, ``rfu``, ``euler:R,P,Y``, ``matrix:...``)."""
    calibration: str | None = None
    """IMU calibration TOML (``rig imu calibrate``); its biases are subtracted from every sample."""
    clock: str = "sim"
    start_ns: int | None = None
    start_delay_s: float = 0.5
    clock_timeout_s: float = 60.0
    """How long to wait for the sim clock (``rig/<rig>/clock``) before giving up (s)."""

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise RigInputError(f"[services.imu] source = {self.source!r}: expected one of {', '.join(SOURCES)}")
        if self.clock not in CLOCKS:
            raise RigInputError(f"[services.imu] clock = {self.clock!r}: expected one of {', '.join(CLOCKS)}")
        if self.source == "serial" and not self.port:
            raise RigInputError("[services.imu] source = 'serial' needs port (e.g. /dev/ttyUSB0 or loop://)")
        if not (isinstance(self.baud, int) and self.baud > 0):
            raise RigInputError(f"[services.imu] baud = {self.baud!r}: expected a positive integer")
        if not (isinstance(self.start_delay_s, int | float) and 0 <= self.start_delay_s <= 3600):
            raise RigInputError(f"[services.imu] start_delay_s = {self.start_delay_s!r}: expected 0..3600 s")
        if not (isinstance(self.clock_timeout_s, int | float) and self.clock_timeout_s > 0):
            raise RigInputError(f"[services.imu] clock_timeout_s = {self.clock_timeout_s!r}: expected > 0 s")
        if self.mounting is not None:
            from imu.mounting import mounting_matrix

            try:
                mounting_matrix(self.mounting)
            except RigInputError as exc:
                raise RigInputError(f"[services.imu] {exc}") from None
        if self.calibration is not None and not (isinstance(self.calibration, str) and self.calibration):
            raise RigInputError(f"[services.imu] calibration = {self.calibration!r}: expected a file path")

    @classmethod
    def from_table(cls, table: Mapping[str, Any], **overrides: Any) -> ImuServiceSettings:
        given = {k: v for k, v in overrides.items() if v is not None}
        return settings_from_table(cls, table, "[services.imu]", **given)


@dataclass(frozen=True)
class SimImuSpec:
    """What the simulated IMU needs from the rig file (``[imu]``) and the scenario."""

    scenario: Scenario
    preset: str = "mpu6050"
    rate_hz: float = 400.0
    """Sample rate, Hz, when [imu] has no rate_hz: the same default as `rig simulate` (services.rigfile)."""
    lever_arm_b_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 1
    faults: tuple[Any, ...] = field(default=())


def sim_spec_from_rig(imu: ImuConfig, scenario: Scenario, **overrides: Any) -> SimImuSpec:
    """The simulated IMU of a rig file's ``[imu]`` table (preset, rate_hz, lever_arm_b_m, seed, faults); the
    ``overrides`` that are not None win."""
    from imu.faults import faults_from_sequence

    values: dict[str, Any] = {
        "preset": imu.preset,
        "rate_hz": imu.rate_hz,
        "lever_arm_b_m": imu.lever_arm_b_m,
        "seed": imu.seed,
        "faults": faults_from_sequence(imu.faults),
    }
    values.update({k: v for k, v in overrides.items() if v is not None})
    return SimImuSpec(scenario=scenario, **values)


def imu_messages(table: ImuTable, pacer: Pacer, seq0: int) -> list[ImuSample]:
    """ImuSample records for the rows of ``table`` (times in scenario seconds), sequence numbers from ``seq0``."""
    g = table.gyro_rad_s.tolist()
    a = table.accel_m_s2.tolist()
    temp = table.temp_c.tolist() if table.temp_c is not None else [None] * len(table)
    return [
        ImuSample(
            t_ns=pacer.t_ns(t),
            seq=seq0 + i,
            gx_rad_s=g[i][0],
            gy_rad_s=g[i][1],
            gz_rad_s=g[i][2],
            ax_m_s2=a[i][0],
            ay_m_s2=a[i][1],
            az_m_s2=a[i][2],
            temp_c=temp[i],
        )
        for i, t in enumerate(table.t_s.tolist())
    ]


def wait_for_sim_clock(node: Node, timeout_s: float) -> int | None:
    """Scenario epoch (rig-clock ns of t_s = 0) from the first message on ``rig/<rig>/clock`` (the sim
    service's clock; never the truth), or None if stopped."""
    found: dict[str, int] = {}

    def on_clock(msg: Clock, _arrival_ns: int) -> None:
        found.setdefault("start_ns", msg.start_ns)

    port = node.subscribe(node.topics.clock, Clock, on_clock, check_seq=False)
    node.status = "waiting_clock"
    node.log.info("waiting_for_clock", key=node.topics.clock)
    deadline = time.monotonic() + timeout_s
    while node.running and "start_ns" not in found:
        if time.monotonic() > deadline:
            raise RigInputError(f"{node.service}: no clock on {node.topics.clock} within {timeout_s} s (sim clock)")
        node.poll(0.1)
    # stay subscribed: the clock is this service's input, its rate / gaps / bad payloads show in health
    _ = port
    node.status = "ok"
    return found.get("start_ns")


def _start_ns(node: Node, settings: ImuServiceSettings) -> int | None:
    if settings.start_ns is not None:
        return settings.start_ns
    if settings.clock == "sim":
        return wait_for_sim_clock(node, settings.clock_timeout_s)
    return time.time_ns() + round(settings.start_delay_s * 1e9)


def _publish_paced(node: Node, pub: OutputPort, pacer: Pacer, msgs: list[ImuSample], t_s: list[float]) -> None:
    for msg, t in zip(msgs, t_s, strict=True):
        pacer.wait_until(t)
        if not node.running:
            return
        pub.put(msg)


def _calibrated(table: ImuTable, cal: ImuCalibration | None) -> ImuTable:
    if cal is None:
        return table
    from imu.calibration import apply_calibration

    return apply_calibration(table, cal)


def _run_sim(node: Node, pub: OutputPort, settings: ImuServiceSettings, spec: SimImuSpec,
             cal: ImuCalibration | None) -> None:
    from imu.presets import get_preset
    from imu.simulator import ImuSimulator

    start_ns = _start_ns(node, settings)
    if start_ns is None:
        return
    pacer = Pacer(node, start_ns)
    # Resume at the current scenario time (a restarted IMU does not replay the past); the first sample is
    # on the rate grid so restarts see the same sample times as an uninterrupted run.
    t0 = max(0.0, math.ceil(pacer.now_s() * spec.rate_hz) / spec.rate_hz)
    sim = ImuSimulator(
        spec.scenario, get_preset(spec.preset), spec.rate_hz, spec.lever_arm_b_m, spec.seed, spec.faults, t0_s=t0
    )
    node.notes.update(source="sim", preset=spec.preset, rate_hz=spec.rate_hz, start_ns=start_ns, t0_s=t0)
    node.log.info("imu_sim", preset=spec.preset, rate_hz=spec.rate_hz, t0_s=t0, start_ns=start_ns)
    while node.running:
        table = _calibrated(sim.next_samples(max(pacer.now_s(), sim.next_t_s) + SIM_LOOKAHEAD_S), cal)
        if len(table) == 0:
            pacer.wait_until(sim.next_t_s)
            continue
        _publish_paced(node, pub, pacer, imu_messages(table, pacer, pub.seq), table.t_s.tolist())


def _run_csv(node: Node, pub: OutputPort, settings: ImuServiceSettings, path: Path,
             cal: ImuCalibration | None) -> None:
    table = _calibrated(read_imu_csv(path), cal)
    start_ns = _start_ns(node, settings)
    if start_ns is None:
        return
    pacer = Pacer(node, start_ns)
    now = pacer.now_s()
    first = int(np.searchsorted(table.t_s, now)) if now > table.t_s[0] else 0
    node.notes.update(source="csv", path=str(path), start_ns=start_ns, samples=len(table))
    node.log.info("imu_csv", path=str(path), samples=len(table), first=first)
    chunk = 200
    for i in range(first, len(table), chunk):
        if not node.running:
            return
        sub = ImuTable(
            t_s=table.t_s[i : i + chunk],
            gyro_rad_s=table.gyro_rad_s[i : i + chunk],
            accel_m_s2=table.accel_m_s2[i : i + chunk],
            temp_c=None if table.temp_c is None else table.temp_c[i : i + chunk],
        )
        _publish_paced(node, pub, pacer, imu_messages(sub, pacer, pub.seq), sub.t_s.tolist())
    node.stop("end of file")


def _serial_status(node: Node, source: Any, port: str, seen_failures: int, was_connected: bool) -> tuple[int, bool]:
    """Log each failed open at once (one line per backoff step) and keep health's status and message on the
    port's state: ``degraded`` with the reason while it cannot be opened."""
    failures = int(source.counters()["open_failures"]) + int(source.counters()["disconnects"])
    connected = bool(source.connected)
    if failures > seen_failures and not connected:
        reason = source.last_error or "unknown error"
        retry = source.retry_in_s
        node.log.warning("serial_unavailable", port=port, reason=reason, attempt=failures, retry_in_s=round(retry, 2),
                         message=f"cannot open serial port {port}: {reason}; retrying in {retry:.1f} s")
        node.status = "degraded"
        node.message = f"serial port {port} cannot be opened: {reason} (retrying with backoff)"
    elif connected and not was_connected:
        node.log.info("serial_connected", port=port)
        node.status = "ok"
        node.message = ""
    return max(failures, seen_failures), connected


def _run_serial(node: Node, pub: OutputPort, settings: ImuServiceSettings, cal: ImuCalibration | None,
                limits: SensorLimits) -> None:
    from services.io.serial_imu import open_serial_imu

    assert settings.port is not None
    source = open_serial_imu(settings.port, protocol=settings.protocol, baud=settings.baud, mounting=settings.mounting)
    bg = cal.gyro_bias_rad_s if cal is not None else (0.0, 0.0, 0.0)
    ba = cal.accel_bias_m_s2 if cal is not None else (0.0, 0.0, 0.0)
    node.notes.update(source="serial", port=str(settings.port), protocol=settings.protocol, rejected_range=0)
    seen_failures = 0
    was_connected = False
    last_reject_log = -1e9
    try:
        while node.running:
            seen_failures, was_connected = _serial_status(node, source, settings.port, seen_failures, was_connected)
            for sample in source.read(timeout_s=0.05):
                problem = imu_sample_problem(sample.gyro_rad_s, sample.accel_m_s2, limits)
                if problem is not None:  # a corrupt frame that passed the protocol's checks: not published
                    n_rejected = int(node.notes.get("rejected_range") or 0) + 1
                    node.notes["rejected_range"] = n_rejected
                    if time.monotonic() - last_reject_log >= 5.0:
                        last_reject_log = time.monotonic()
                        node.log.warning("rejected_sample", port=settings.port, reason=problem, total=n_rejected)
                    continue
                pub.put(
                    ImuSample(
                        t_ns=sample.t_ns,
                        seq=pub.seq,
                        gx_rad_s=sample.gyro_rad_s[0] - bg[0],
                        gy_rad_s=sample.gyro_rad_s[1] - bg[1],
                        gz_rad_s=sample.gyro_rad_s[2] - bg[2],
                        ax_m_s2=sample.accel_m_s2[0] - ba[0],
                        ay_m_s2=sample.accel_m_s2[1] - ba[1],
                        az_m_s2=sample.accel_m_s2[2] - ba[2],
                        temp_c=sample.temp_c,
                    )
                )
            node.notes.update(
                {k: v for k, v in source.counters().items() if isinstance(v, int | float | str | bool)}
            )
            node.poll(0.0)
    finally:
        source.close()


def run_imu_service(
    node_settings: NodeSettings,
    settings: ImuServiceSettings,
    *,
    sim_spec: SimImuSpec | None = None,
    csv_path: Path | None = None,
    preset: str | None = None,
) -> None:
    """Run the imu service until stopped (or the end of a CSV). ``preset``: the IMU preset whose ranges the
    csv and serial sources' samples are checked against (default: generic limits)."""
    if settings.source == "sim" and sim_spec is None:
        raise RigInputError("imu --source sim needs a scenario and [imu] settings")
    if settings.source == "csv" and (csv_path is None or not csv_path.is_file()):
        raise RigInputError(f"imu --source csv: IMU CSV {str(csv_path)!r} does not exist")
    if settings.source == "csv":
        from imu.limits import sensor_limits_for_preset

        assert csv_path is not None
        for warning in check_imu_file(csv_path, read_imu_csv(csv_path), sensor_limits_for_preset(preset)):
            Logger("imu").warning("implausible_input", message=warning)
    cal = None
    if settings.calibration is not None:
        from imu.calibration import load_calibration

        if not Path(settings.calibration).is_file():
            raise RigInputError(f"[services.imu] calibration {settings.calibration!r} does not exist")
        cal = load_calibration(settings.calibration)
    with Node(node_settings) as node:
        pub = node.publish(node.topics.imu, express=True)
        if cal is not None:
            node.notes.update(calibration=str(settings.calibration),
                              gyro_bias_rad_s=",".join(f"{v:.6g}" for v in cal.gyro_bias_rad_s),
                              accel_bias_m_s2=",".join(f"{v:.6g}" for v in cal.accel_bias_m_s2))
            node.log.info("imu_calibration", path=str(settings.calibration), gyro_bias_rad_s=cal.gyro_bias_rad_s,
                          accel_bias_m_s2=cal.accel_bias_m_s2)
        if settings.source == "sim":
            assert sim_spec is not None
            _run_sim(node, pub, settings, sim_spec, cal)
        elif settings.source == "csv":
            assert csv_path is not None
            _run_csv(node, pub, settings, csv_path, cal)
        else:
            from imu.limits import sensor_limits_for_preset

            _run_serial(node, pub, settings, cal, sensor_limits_for_preset(preset))
