"""`[zenoh.security]` without a network: the rig-file table, what it turns into, and the router's refusal log."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from fusion.errors import RigInputError
from services.rigfile import load_rig
from services.runtime.acl_log import DenialLog
from services.runtime.certs import init_certs
from services.runtime.security import acl_policy
from services.runtime.zenoh_config import ZenohSettings


def _rig(tmp_path: Path, security: str, zenoh: str = "") -> Path:
    p = tmp_path / "rig.toml"
    p.write_text(f"[zenoh]\n{zenoh}\n[zenoh.security]\n{security}\n")
    return p


def test_the_table_resolves_certs_next_to_the_rig_file_and_rejects_unknown_keys(tmp_path: Path) -> None:
    sec = load_rig(_rig(tmp_path, 'certs = "c"\nmtls = true')).zenoh.security
    assert sec is not None and sec.certs_dir == tmp_path / "c" and sec.mtls and sec.tls and sec.acl
    with pytest.raises(RigInputError, match=r"\[zenoh.security\]: unknown key\(s\) tsl"):
        load_rig(_rig(tmp_path, 'certs = "c"\ntsl = true'))
    with pytest.raises(RigInputError, match=r"\[zenoh.security\] tls: expected `bool`"):
        load_rig(_rig(tmp_path, 'certs = "c"\ntls = "yes"'))
    with pytest.raises(RigInputError, match="needs auth = true or mtls = true"):
        load_rig(_rig(tmp_path, 'certs = "c"\nauth = false'))
    with pytest.raises(RigInputError, match="peer"):
        load_rig(_rig(tmp_path, 'certs = "c"', zenoh='mode = "peer"'))


def test_tcp_endpoints_become_tls_and_a_client_gets_its_identity(tmp_path: Path) -> None:
    init_certs(tmp_path / "c", identities=("imu",), router_hosts=("127.0.0.1",))
    zs = load_rig(_rig(tmp_path, 'certs = "c"', zenoh='connect = ["tcp/10.0.0.1:7447"]')).zenoh
    assert zs.effective()["connect"] == ("tls/10.0.0.1:7447",)
    items = dict(ZenohSettings(connect=zs.connect, security=zs.security, identity="imu").security_items())
    assert items["transport/auth/usrpwd/user"] == "imu"
    assert items["transport/auth/usrpwd/password"] == (tmp_path / "c" / "imu.password").read_text().strip()
    assert items["transport/link/tls/root_ca_certificate"] == str(tmp_path / "c" / "ca.crt")
    with pytest.raises(RigInputError, match=r"vision.password does not exist.*rig certs init"):
        ZenohSettings(security=zs.security, identity="vision").security_items()


def _allowed(policy: dict[str, Any], user: str, message: str, key: str) -> bool:
    """Whether ``user`` may send ``message`` on exactly ``key`` (ingress), per the generated policy."""
    subjects = {s["id"] for s in policy["subjects"] if user in s.get("usernames", [])}
    rules = {r["id"]: r for r in policy["rules"]}
    ids = {r for p in policy["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    return any(message in rules[i]["messages"] and "ingress" in rules[i]["flows"]
               and any(k == key or (k.endswith("/**") and key.startswith(k[:-2])) for k in rules[i]["key_exprs"])
               for i in ids)


def test_the_policy_follows_the_service_list() -> None:
    policy = acl_policy("demo", ("sim", "imu", "fusion"))
    assert policy["default_permission"] == "deny"
    assert _allowed(policy, "imu", "put", "rig/demo/imu/raw")
    assert not _allowed(policy, "imu", "put", "rig/demo/vision/attitude")
    assert not _allowed(policy, "vision", "put", "rig/demo/vision/attitude")  # not in this rig's list
    assert _allowed(policy, "viewer", "declare_subscriber", "rig/demo/attitude/fused")
    assert not _allowed(policy, "viewer", "put", "rig/demo/attitude/fused")
    assert not _allowed(policy, "viewer", "query", "rig/demo/fusion/reset")
    assert _allowed(policy, "operator", "query", "rig/demo/fusion/reset")
    assert _allowed(policy, "fusion", "declare_queryable", "rig/demo/fusion/reset")


class _Log:
    def __init__(self) -> None:
        self.lines: list[tuple[str, dict[str, Any]]] = []

    def warning(self, event: str, **fields: Any) -> None:
        self.lines.append((event, fields))

    def log(self, level: str, event: str, **fields: Any) -> None:
        self.lines.append((event, fields))


_SUBJ = "Interface(lo)+Username(viewer)+Transport(Tls)+ab12"


def test_the_refusal_log_counts_messages_not_declarations() -> None:
    log = _Log()
    d = DenialLog(log)  # type: ignore[arg-type]
    target = "zenoh::net::routing::interceptor::access_control:"
    # a subscription's evaluation in advance: every action on its key, a delete among them
    for action in ("Put", "Delete", "Query", "Declare/Undeclare Queryable"):
        d.feed(f"2026-01-01T00:00:00Z TRACE rx-0 {target} ab12 on {_SUBJ} is unauthorized to {action} (ingress) "
               "on rig/demo/attitude/fused")
    d.flush(min_age_s=0.0)
    assert not log.lines
    # a real publication on a declared key (cached) and one without a declaration (uncached)
    for _ in range(3):
        d.feed(f"x TRACE rx-0 {target} Using cached result: ab12 is unauthorized to Put (ingress) on rig/demo/imu/raw")
    d.feed(f"x TRACE rx-0 {target} ab12 on {_SUBJ} is unauthorized to Query (ingress) on rig/demo/fusion/reset")
    d.feed(f"x TRACE rx-0 {target} ab12 on {_SUBJ} is unauthorized to Put (egress) on rig/demo/truth")  # forwarding
    d.flush(min_age_s=0.0)
    denied = [f for e, f in log.lines if e == "acl_denied"]
    assert [(f["user"], f["action"], f["key"]) for f in denied] == [
        ("viewer", "put", "rig/demo/imu/raw"), ("viewer", "query", "rig/demo/fusion/reset")]
    d.summary()
    counts = {f["key"]: f["count"] for e, f in log.lines if e == "acl_denied_count"}
    assert counts == {"rig/demo/imu/raw": 3, "rig/demo/fusion/reset": 1}
    d.feed("2026-01-01T00:00:00.1Z  WARN acc-0 ThreadId(06) zenoh_link_tls::unicast: tls handshake eof. "
           "Hint: increase the system open file limit. at /root/x/src/a.rs:12")
    assert log.lines[-1] == ("zenoh", {"message": "zenoh_link_tls::unicast: tls handshake eof."})
