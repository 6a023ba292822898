"""A secured rig network with real processes on loopback: `rig up --certs` (a TLS router with user/password
authentication and the access policy generated from the rig's service list, and a real fusion service that
gets its identity from the supervisor), and zenoh sessions of this test as the other identities.

Each check has its positive control in the same run: what the policy allows arrives, so what it refuses
could have arrived too.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from test_services_helpers import ROOT, free_port, stop, wait_port, wait_until

from services.cli.net import with_identity
from services.runtime.certs import init_certs
from services.runtime.messages import ImuSample, VisionAttitude, encode
from services.runtime.zenoh_config import ZenohSettings

RIG = "sec"
G = 9.80665
IMU_PERIOD_S = 0.005
"""The test's IMU publisher: 200 Hz, level and at rest."""
VISION_PERIOD_S = 0.04
FOREIGN_YAW_DEG = 10.0
"""The foreign vision publisher claims this yaw (the true attitude is level, yaw 0)."""
YAW_UNCHANGED_DEG = 0.5
"""Fused yaw while only refused publishers claim otherwise: within this of 0."""
YAW_TAKEN_DEG = 5.0
"""Fused yaw once an allowed publisher claims FOREIGN_YAW_DEG: beyond this (the control)."""
FLOW_TIMEOUT_S = 30.0
RIG_CMD = [sys.executable, "-c", "from services.cli import main; main()"]


def _rig(args: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    return subprocess.Popen([*RIG_CMD, *args], cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                            stdout=subprocess.DEVNULL, stderr=open(log, "ab"))


def _run_rig(args: list[str], timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RIG_CMD, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
                          env={**os.environ, "RIG_IDENTITY": ""}, check=False)


@dataclass
class SecureRig:
    """A running `rig up --certs` (router + fusion) and what a test needs to reach it."""

    endpoint: str
    certs: Path
    tmp: Path
    proc: subprocess.Popen[bytes]
    log: Path
    sessions: list[zenoh.Session] = field(default_factory=list)

    def config(self, identity: str, certs: Path | None = None) -> zenoh.Config:
        zs = with_identity(ZenohSettings(connect=(self.endpoint,)), identity, certs or self.certs, identity)
        return zs.to_config(rig=RIG)

    def open(self, identity: str) -> zenoh.Session:
        session = zenoh.open(self.config(identity))
        self.sessions.append(session)
        return session

    def router_log(self) -> str:
        return self.log.read_text(errors="replace")


@pytest.fixture(scope="module")
def secure_rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureRig]:
    tmp = tmp_path_factory.mktemp("secure")
    init_certs(tmp / "certs", router_hosts=("127.0.0.1",))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rigfile = tmp / "rig.toml"
    rigfile.write_text(f'[rig]\nname = "{RIG}"\n\n[zenoh]\nconnect = ["{endpoint}"]\n\n'
                       '[zenoh.security]\ncerts = "certs"\n')
    log = tmp / "up.log"
    proc = _rig(["up", "--config", str(rigfile), "--only", "fusion", "--keep-running"], log)
    rig = SecureRig(endpoint=endpoint, certs=tmp / "certs", tmp=tmp, proc=proc, log=log)
    try:
        wait_port(port)
        wait_until(lambda: "svc=fusion event=started" in rig.router_log() or proc.poll() is not None,
                   FLOW_TIMEOUT_S, "the secured fusion service to start")
        assert proc.poll() is None, rig.router_log()[-3000:]
        yield rig
    finally:
        for s in rig.sessions:
            s.close()  # type: ignore[no-untyped-call]
        rc = stop(proc, timeout_s=10.0)
        assert rc == 0, rig.router_log()[-3000:]


class _Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, dict[str, Any]]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    def of(self, key_suffix: str) -> list[dict[str, Any]]:
        with self.lock:
            return [m for k, m in self.items if k.endswith(key_suffix)]


def _vision(seq: int, yaw_deg: float) -> bytes:
    half = math.radians(yaw_deg) / 2
    return encode(VisionAttitude(t_ns=time.time_ns(), seq=seq, roll_deg=0.0, pitch_deg=0.0, yaw_deg=yaw_deg,
                                 roll_sigma_deg=0.1, pitch_sigma_deg=0.1, yaw_sigma_deg=0.1,
                                 qw=math.cos(half), qx=0.0, qy=0.0, qz=math.sin(half)))


def test_the_rig_config_is_a_tls_router_with_credentials_and_a_deny_by_default_policy(secure_rig: SecureRig) -> None:
    text = secure_rig.router_log()
    assert f"listen=tls/127.0.0.1:{secure_rig.endpoint.rsplit(':', 1)[1]}" in text
    assert "security=tls+auth+acl" in text and "services=sim,imu,vision,fusion" in text
    assert "identity=fusion" in text  # `rig up` handed the child its identity


def test_without_credentials_or_tls_no_session_opens(secure_rig: SecureRig) -> None:
    anonymous = zenoh.Config()  # the right CA, but no user/password
    for key, value in (("mode", "client"), ("connect/endpoints", [secure_rig.endpoint.replace("tcp/", "tls/")]),
                       ("scouting/multicast/enabled", False),
                       ("transport/link/tls/root_ca_certificate", str(secure_rig.certs / "ca.crt"))):
        anonymous.insert_json5(key, json.dumps(value))
    with pytest.raises(zenoh.ZError):
        zenoh.open(anonymous)
    plain = zenoh.Config()  # no TLS at all: the router accepts tls/ only
    for key, value in (("mode", "client"), ("connect/endpoints", [secure_rig.endpoint]),
                       ("scouting/multicast/enabled", False)):
        plain.insert_json5(key, json.dumps(value))
    with pytest.raises(zenoh.ZError):
        zenoh.open(plain)
    # the control: the same endpoint with the viewer's credentials opens
    secure_rig.open("viewer")


def test_wrong_password_and_wrong_ca_fail_with_one_clear_line(secure_rig: SecureRig, tmp_path: Path) -> None:
    bad_pw = tmp_path / "bad-pw"
    shutil.copytree(secure_rig.certs, bad_pw)
    (bad_pw / "viewer.password").write_text("not-the-password\n")
    other_ca = tmp_path / "other-ca"
    init_certs(other_ca, identities=("viewer",), router_hosts=("127.0.0.1",))
    for certs, expected in ((bad_pw, "refused the session: user 'viewer'"),
                            (other_ca, "its certificate is not accepted with")):
        res = _run_rig(["listen", "--certs", str(certs), "--connect", secure_rig.endpoint, "--count", "1",
                        "--rig", RIG])
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 2, res.stderr
        assert len(lines) == 1 and lines[0].startswith("rig: error: ") and expected in lines[0], res.stderr
        assert "Traceback" not in res.stderr and ".rs:" not in res.stderr


def test_viewer_cannot_publish_and_a_foreign_vision_publisher_leaves_fusion_unchanged(secure_rig: SecureRig) -> None:
    seen = _Collector()
    viewer = secure_rig.open("viewer")
    viewer.declare_subscriber(f"rig/{RIG}/**", seen)
    imu, foreign_viewer, foreign_imu = secure_rig.open("imu"), secure_rig.open("viewer"), secure_rig.open("imu")
    pub_imu = imu.declare_publisher(f"rig/{RIG}/imu/raw")
    forged_imu = foreign_viewer.declare_publisher(f"rig/{RIG}/imu/raw")
    forged_vision = foreign_imu.declare_publisher(f"rig/{RIG}/vision/attitude")
    stop_flag = threading.Event()
    phase = {"vision_session": None}

    def publish() -> None:
        k = 0
        while not stop_flag.is_set():
            pub_imu.put(encode(ImuSample(t_ns=time.time_ns(), seq=k, gx_rad_s=0.0, gy_rad_s=0.0, gz_rad_s=0.0,
                                         ax_m_s2=0.0, ay_m_s2=0.0, az_m_s2=-G)))
            if k % 8 == 0:
                forged_imu.put(encode(ImuSample(t_ns=time.time_ns(), seq=k, gx_rad_s=0.0, gy_rad_s=0.0,
                                                gz_rad_s=1.0, ax_m_s2=0.0, ay_m_s2=0.0, az_m_s2=-G)))
                forged_vision.put(_vision(k // 8, FOREIGN_YAW_DEG))
                control = phase["vision_session"]
                if control is not None:
                    control.put(_vision(k // 8, FOREIGN_YAW_DEG))
            k += 1
            time.sleep(IMU_PERIOD_S)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        wait_until(lambda: len(seen.of("/attitude/fused")) > 100, FLOW_TIMEOUT_S, "fused output from the IMU")
        n0 = len(seen.of("/attitude/fused"))
        wait_until(lambda: len(seen.of("/attitude/fused")) > n0 + 200, FLOW_TIMEOUT_S, "1 s more fused output")
        fused = seen.of("/attitude/fused")[n0:]
        assert max(abs(m["yaw_deg"]) for m in fused) < YAW_UNCHANGED_DEG, "a refused vision publisher moved yaw"
        assert max(abs(m["r_rad_s"]) for m in fused) < 0.1, "a refused IMU publisher reached fusion"
        assert not seen.of("/vision/attitude"), "the viewer saw a vision message from the imu identity"
        imu_msgs = seen.of("/imu/raw")
        assert imu_msgs and all(m["gz_rad_s"] == 0.0 for m in imu_msgs), "a viewer's IMU message was forwarded"
        # the control: the same claim from the vision identity is taken
        phase["vision_session"] = secure_rig.open("vision").declare_publisher(f"rig/{RIG}/vision/attitude")
        wait_until(lambda: any(abs(m["yaw_deg"]) > YAW_TAKEN_DEG for m in seen.of("/attitude/fused")[-50:]),
                   FLOW_TIMEOUT_S, "fusion to follow the allowed vision publisher (the control)")
    finally:
        stop_flag.set()
        thread.join(5.0)
    log = secure_rig.router_log()
    assert f"event=acl_denied user=viewer action=put key=rig/{RIG}/imu/raw" in log
    assert f"event=acl_denied user=imu action=put key=rig/{RIG}/vision/attitude" in log


def test_only_an_operator_may_reset_fusion(secure_rig: SecureRig) -> None:
    key = f"rig/{RIG}/fusion/reset"
    viewer, operator = secure_rig.open("viewer"), secure_rig.open("operator")
    state = [r.ok for r in viewer.get(f"rig/{RIG}/fusion/state", timeout=5.0) if r.ok is not None]
    assert state, "the viewer may read fusion/state"
    refused = list(viewer.get(key, timeout=2.0))
    assert not any(r.ok is not None for r in refused), "a viewer reset fusion"
    replies = [json.loads(r.ok.payload.to_bytes()) for r in operator.get(key, timeout=5.0) if r.ok is not None]
    assert replies and replies[0]["ok"] is True, replies
    wait_until(lambda: f"user=viewer action=query key={key}" in secure_rig.router_log(), 5.0,
               "the router to log the refused reset")


def test_mutual_tls_requires_a_certificate_whose_name_matches_the_user(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    init_certs(certs, identities=("imu", "viewer"), router_hosts=("127.0.0.1",))
    swapped = tmp_path / "swapped"  # the viewer's password with the imu's certificate
    shutil.copytree(certs, swapped)
    for ext in (".crt", ".key"):
        shutil.copy(certs / f"imu{ext}", swapped / f"viewer{ext}")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rigfile = tmp_path / "rig.toml"
    rigfile.write_text(f'[rig]\nname = "{RIG}"\n[zenoh.security]\ncerts = "certs"\nmtls = true\n')
    log = tmp_path / "router.log"
    router = _rig(["router", "--config", str(rigfile), "--listen", endpoint], log)
    sessions: list[zenoh.Session] = []
    try:
        wait_port(port)

        def open_as(identity: str, directory: Path) -> zenoh.Session:
            zs = with_identity(ZenohSettings(connect=(endpoint,)), identity, directory, identity)
            from dataclasses import replace

            assert zs.security is not None
            session = zenoh.open(replace(zs, security=replace(zs.security, mtls=True)).to_config(rig=RIG))
            sessions.append(session)
            return session

        honest, impostor = _Collector(), _Collector()
        open_as("viewer", certs).declare_subscriber(f"rig/{RIG}/**", honest)
        open_as("viewer", swapped).declare_subscriber(f"rig/{RIG}/**", impostor)
        pub = open_as("imu", certs).declare_publisher(f"rig/{RIG}/imu/raw")

        def sent() -> bool:
            pub.put(encode(ImuSample(t_ns=time.time_ns(), seq=0, gx_rad_s=0.0, gy_rad_s=0.0, gz_rad_s=0.0,
                                     ax_m_s2=0.0, ay_m_s2=0.0, az_m_s2=-G)))
            return bool(honest.of("/imu/raw"))

        wait_until(sent, 10.0, "the viewer with its own certificate to receive the imu")  # the control
        wait_until(lambda: "security=tls+mtls+auth+acl" in log.read_text(), 5.0, "the router's start line")
        assert not impostor.of("/imu/raw"), "a session whose certificate names another identity got data"
    finally:
        for s in sessions:
            s.close()  # type: ignore[no-untyped-call]
        stop(router)


def test_a_forged_liveliness_token_does_not_reach_other_clients(secure_rig: SecureRig) -> None:
    """Measured with zenoh 1.10.2 and the policy at the router: a viewer's ``alive/imu`` token is not forwarded
    (eclipse-zenoh/zenoh#1562 reports tokens passing a deny-all policy set on the declaring peer itself)."""
    forger, operator = secure_rig.open("viewer"), secure_rig.open("operator")
    forger.liveliness().declare_token(f"rig/{RIG}/alive/imu")

    def alive() -> set[str]:
        return {str(r.ok.key_expr) for r in operator.liveliness().get(f"rig/{RIG}/alive/**", timeout=2.0)
                if r.ok is not None}

    seen = wait_until(lambda: alive() if f"rig/{RIG}/alive/fusion" in alive() else None, 10.0,
                      "the fusion service's own token (the control)")
    assert f"rig/{RIG}/alive/imu" not in seen, seen
