"""Service skeleton on real zenoh sessions (a real router process on loopback): counters, health, liveliness,
config validation, clean exit on SIGTERM."""

from __future__ import annotations

import dataclasses
import json
import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh
from test_services_helpers import router, spawn, stop, wait_matched, wait_until

from fusion.errors import RigInputError
from services.nodes.sim import SimServiceSettings
from services.rigfile import load_rig
from services.runtime.messages import Health, ImuSample, encode, topics
from services.runtime.node import Node, NodeSettings, settings_from_table
from services.runtime.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings, zenoh_settings_from_table

EXIT_DEADLINE_S = 2.0
DELIVERY_TIMEOUT_S = 10.0


def _imu(seq: int) -> ImuSample:
    return ImuSample(
        t_ns=time.time_ns(), seq=seq, gx_rad_s=0.0, gy_rad_s=0.0, gz_rad_s=0.0, ax_m_s2=0.0, ay_m_s2=0.0, az_m_s2=-9.8
    )


def _settings(service: str, endpoint: str, rig: str) -> NodeSettings:
    return NodeSettings(
        service=service,
        rig=rig,
        zenoh=ZenohSettings(connect=(endpoint,)),
        install_signal_handlers=False,
        health_period_s=0.2,
    )


def test_counters_health_and_liveliness(tmp_path: Path) -> None:
    rig = "nodetest"
    t = topics(rig)
    # the subscriber's own health window must span the whole exchange (its lag figures are checked below)
    sub_settings = dataclasses.replace(_settings("sub", "tcp/127.0.0.1:1", rig), health_period_s=60.0)
    with router(tmp_path) as endpoint, Node(
        dataclasses.replace(sub_settings, zenoh=ZenohSettings(connect=(endpoint,)))
    ) as sub, Node(_settings("pub", endpoint, rig)) as pub:
        got: list[ImuSample] = []
        port_in = sub.subscribe(t.imu, ImuSample, lambda m, _a: got.append(m))
        out = pub.publish(t.imu)
        health_seen: list[Health] = []
        sub.subscribe(t.health("pub"), Health, lambda m, _a: health_seen.append(m), check_seq=True)
        wait_matched(out, DELIVERY_TIMEOUT_S, "the subscriber's route to rig/nodetest/imu/raw")
        for seq in (0, 1, 2, 5, 6):  # 3 and 4 missing: 2 gaps
            out.put_raw(encode(_imu(seq)))
        out.put_raw(b"not json at all")
        out.put_raw(b'{"v": 99, "t_ns": 1, "seq": 7}')
        out.put_raw(json.dumps({"v": 1, "t_ns": 1, "seq": 8, "gx_rad_s": "x"}).encode())
        out.put_raw(encode(_imu(2)))  # a late duplicate: out of order
        def pump() -> None:
            sub.poll(0.05)
            pub.poll(0.0)

        wait_until(lambda: len(got) >= 6 and health_seen, DELIVERY_TIMEOUT_S, "6 IMU samples and a health message",
                   step=pump)
        assert [m.seq for m in got] == [0, 1, 2, 5, 6, 2]
        st = port_in.stats
        assert st.received == 9
        assert st.decode_errors == 3
        assert st.seq_gaps == 2
        assert st.out_of_order == 1
        h = sub.health()
        imu_h = next(i for i in h.inputs if i.key == t.imu)
        assert imu_h.decode_errors == 3 and imu_h.seq_gaps == 2 and imu_h.lag_ms_p50 is not None
        assert health_seen[0].service == "pub" and health_seen[0].status == "ok"
        # liveliness token of each announced node
        replies = list(sub.session.liveliness().get(t.alive("*"), timeout=5.0))  # type: ignore[union-attr]
        alive = {str(r.ok.key_expr) for r in replies if r.ok is not None}
        assert {t.alive("pub"), t.alive("sub")} <= alive


def test_queue_drops_are_counted(tmp_path: Path) -> None:
    rig = "droptest"
    t = topics(rig)
    with router(tmp_path) as endpoint:
        small = NodeSettings(
            service="slow", rig=rig, zenoh=ZenohSettings(connect=(endpoint,)), inbox_size=16,
            install_signal_handlers=False,
        )  # fmt: skip
        with Node(small) as sub, Node(_settings("fast", endpoint, rig)) as pub:
            port_in = sub.subscribe(t.imu, ImuSample, lambda m, _a: None)
            out = pub.publish(t.imu)
            wait_matched(out, DELIVERY_TIMEOUT_S)
            for seq in range(200):  # nobody polls `sub` meanwhile: its inbox overflows
                out.put(_imu(seq))
            wait_until(lambda: port_in.stats.received >= 200, DELIVERY_TIMEOUT_S, "200 samples received")
            sub.poll(0.0)
            assert port_in.stats.received == 200
            assert port_in.stats.queue_drops == 200 - 16
            assert port_in.stats.decoded == 16


@pytest.mark.slow
def test_service_exits_cleanly_on_sigterm_and_sigint(tmp_path: Path) -> None:
    """sim, imu and fusion, busy (IMU through fusion at 1 kHz), exit with 0 within 2 s of SIGINT / SIGTERM."""
    signals = {"fusion": signal.SIGINT, "imu": signal.SIGTERM, "sim": signal.SIGINT}
    with router(tmp_path) as endpoint:
        common = ["--connect", endpoint, "--rig", "exittest"]
        procs = {name: spawn(["service", name, *common], tmp_path / f"{name}.log") for name in signals}
        try:
            conf = ZenohSettings(connect=(endpoint,)).to_config()
            with zenoh.open(conf) as s:
                sub = s.declare_subscriber(topics("exittest").fused, zenoh.handlers.RingChannel(8))
                wait_until(lambda: sub.try_recv() is not None, 45.0, "fused output (the services running)")
            t0 = time.monotonic()
            for name, p in procs.items():
                p.send_signal(signals[name])
            rcs = {name: p.wait(10) for name, p in procs.items()}
            elapsed = time.monotonic() - t0
            assert rcs == {"fusion": 0, "imu": 0, "sim": 0}, rcs
            assert elapsed < EXIT_DEADLINE_S, f"exit took {elapsed:.2f} s"
        finally:
            for p in procs.values():
                stop(p)
    for name, sig in signals.items():
        assert f"event=stopped reason={sig.name}" in (tmp_path / f"{name}.log").read_text(), name


@pytest.mark.slow
def test_service_waits_for_router_then_connects(tmp_path: Path) -> None:
    from test_services_helpers import free_port, wait_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    svc = spawn(["service", "sim", "--connect", endpoint, "--rig", "latertest"], tmp_path / "sim.log")
    try:
        # the service is up and retrying: it has logged its first failed connection attempt
        wait_until(lambda: "event=zenoh_unreachable" in (tmp_path / "sim.log").read_text(), 30.0,
                   "the sim service's first failed attempt to connect")
        assert svc.poll() is None, "a service must keep retrying while the router is not up yet"
        rproc = spawn(["router", "--listen", endpoint], tmp_path / "router.log")
        try:
            wait_port(port)
            conf = ZenohSettings(connect=(endpoint,)).to_config()
            with zenoh.open(conf) as s:
                sub = s.declare_subscriber(topics("latertest").truth, zenoh.handlers.RingChannel(8))
                wait_until(lambda: sub.try_recv() is not None, 30.0, "truth from the service once the router is up")
        finally:
            stop(rproc)
    finally:
        assert stop(svc) == 0


# ------------------------------------------------------------------------------------------ configuration
def test_zenoh_settings_defaults_and_overrides(tmp_path: Path) -> None:
    eff = ZenohSettings().effective()
    assert eff == {"mode": "client", "connect": (DEFAULT_ENDPOINT,), "listen": None, "multicast_scouting": False}
    conf = ZenohSettings().to_config()
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == [DEFAULT_ENDPOINT]
    peer = ZenohSettings(mode="peer", connect=("tcp/10.0.0.2:7447",), listen=("tcp/0.0.0.0:7448",))
    c2 = peer.to_config()
    assert json.loads(c2.get_json("mode")) == "peer"
    assert json.loads(c2.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7448"]
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", connect: { endpoints: ["tcp/10.1.1.1:7447"] }, // comment\n }')
    from_file = ZenohSettings(config_file=f)
    c3 = from_file.to_config()
    assert json.loads(c3.get_json("mode")) == "peer"
    assert json.loads(c3.get_json("connect/endpoints")) == ["tcp/10.1.1.1:7447"]
    merged = from_file.merged(ZenohSettings(connect=("tcp/10.9.9.9:7447",)))
    assert json.loads(merged.to_config().get_json("connect/endpoints")) == ["tcp/10.9.9.9:7447"]
    assert merged.to_args() == ["--connect", "tcp/10.9.9.9:7447", "--zenoh-config", str(f)]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "satellite"}, "zenoh mode"),
        ({"connect": ("127.0.0.1:7447",)}, "endpoint"),
        ({"config_file": Path("/nonexistent/z.json5")}, "does not exist"),
    ],
)
def test_zenoh_settings_reject_bad_values(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(RigInputError, match=match):
        ZenohSettings(**kwargs)  # type: ignore[arg-type]


def test_bad_zenoh_config_file_is_one_error(tmp_path: Path) -> None:
    f = tmp_path / "bad.json5"
    f.write_text("{ mode: ")
    with pytest.raises(RigInputError, match=r"bad\.json5"):
        ZenohSettings(config_file=f).to_config()


def _load_sim(path: Path) -> SimServiceSettings:
    return SimServiceSettings.from_table(load_rig(path).service_table("sim"))


def test_rig_file_sections_are_validated(tmp_path: Path) -> None:
    good = tmp_path / "rig.toml"
    good.write_text(
        '[rig]\nname = "tunnel-2"\n[zenoh]\nconnect = ["tcp/192.168.1.10:7447"]\n'
        '[services]\nrun = ["sim", "fusion"]\n[services.sim]\nrate_hz = 50.0\n'
    )
    rf = load_rig(good)
    assert rf.name == "tunnel-2"
    assert rf.zenoh.connect == ("tcp/192.168.1.10:7447",)
    assert SimServiceSettings.from_table(rf.service_table("sim")).rate_hz == 50.0
    assert rf.services["run"] == ["sim", "fusion"] and rf.scenario is None
    for text, match in [
        ("[zenoh]\nconect = []\n", "unknown key"),
        ("[services]\nfoo = 1\n", "unknown key"),
        ("[services.sim]\nrate = 5\n", "unknown key"),
        ("[services.sim]\nrate_hz = -5\n", "rate_hz"),
        ('[rig]\nname = "a/b"\n', "rig name"),
        ("[zenoh\n", "rig.toml"),
    ]:
        good.write_text(text)
        with pytest.raises(RigInputError, match=match):
            _load_sim(good)
    with pytest.raises(RigInputError, match="does not exist"):
        load_rig(tmp_path / "missing.toml")
    with pytest.raises(RigInputError, match="unknown key"):
        zenoh_settings_from_table({"mode": "client", "listen_endpoints": []})
    with pytest.raises(RigInputError, match="unknown key"):
        settings_from_table(SimServiceSettings, {"rat_hz": 1}, "[services.sim]")


def test_stop_from_another_thread_ends_poll_quickly(tmp_path: Path) -> None:
    with router(tmp_path) as endpoint, Node(_settings("stoptest", endpoint, "stoptest")) as node:
        threading.Timer(0.2, node.stop, args=("test",)).start()
        t0 = time.monotonic()
        node.spin()
        assert time.monotonic() - t0 < 1.0
        assert node.stop_reason == "test"
