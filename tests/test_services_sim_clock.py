"""A restarted sim service continues the clock the running IMU follows (real processes, real router)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
import zenoh
from test_services_helpers import router, spawn, stop, wait_until

from services.runtime.messages import Health, Truth, decode, topics
from services.runtime.zenoh_config import ZenohSettings

pytestmark = pytest.mark.slow  # real service processes over zenoh: make test, not make check

RIG_NAME = "clocktest"
TRUTH_TIMEOUT_S = 45.0
RESUME_T_TOL_S = 1.0
"""The first truth after the restart is at the current scenario time, give or take this (s)."""


def _next_truth(sub: zenoh.Subscriber[zenoh.handlers.FifoChannel[zenoh.Sample]], what: str) -> Truth:
    sample = wait_until(sub.try_recv, TRUTH_TIMEOUT_S, f"truth {what}")
    return decode(bytes(sample.payload.to_bytes()), Truth)


def _wait_imu_clock(session: zenoh.Session, epoch: int) -> None:
    sub = session.declare_subscriber(topics(RIG_NAME).health("imu"), zenoh.handlers.FifoChannel(100))
    def reports_epoch() -> bool:
        sample = sub.try_recv()
        return sample is not None and decode(bytes(sample.payload.to_bytes()), Health).notes.get("start_ns") == epoch

    try:
        wait_until(reports_epoch, TRUTH_TIMEOUT_S, "the imu's health reporting the sim clock")
    finally:
        sub.undeclare()


def test_restarted_sim_keeps_the_clock_of_the_running_imu(tmp_path: Path) -> None:
    with router(tmp_path) as endpoint:
        common = ["--connect", endpoint, "--rig", RIG_NAME]
        imu = spawn(["service", "imu", *common, "--clock", "sim", "--preset", "ideal", "--rate", "100"],
                    tmp_path / "imu.log")
        sim = spawn(["service", "sim", *common], tmp_path / "sim1.log")
        try:
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as session:
                sub = session.declare_subscriber(topics(RIG_NAME).truth, zenoh.handlers.FifoChannel(100_000))
                first = _next_truth(sub, "from the first sim")
                epoch = first.t_ns - round(first.t_s * 1e9)
                _wait_imu_clock(session, epoch)  # the imu follows that clock and says so in its health
                sim.send_signal(signal.SIGKILL)  # a crash: no goodbye
                sim.wait(10)
                while sub.try_recv() is not None:  # what the first sim sent
                    pass
                sim = spawn(["service", "sim", *common], tmp_path / "sim2.log")
                resumed = _next_truth(sub, "after the restart")
                now_t_s = (time.time_ns() - epoch) / 1e9
        finally:
            stop(sim)
            imu_rc = stop(imu)
    log = (tmp_path / "sim2.log").read_text()
    assert resumed.t_ns - round(resumed.t_s * 1e9) == epoch, log[-2000:]
    assert abs(resumed.t_s - now_t_s) < RESUME_T_TOL_S, (resumed.t_s, now_t_s)
    assert "resumed=true" in log
    assert imu_rc == 0
