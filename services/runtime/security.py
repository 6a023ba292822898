"""``[zenoh.security]``: TLS, user/password authentication and an access-control policy for the rig network.

Everything is enforced by the rig's zenoh router; every process is a *client* of it (a peer connected to
another peer directly would bypass the router's rules, so security refuses peer mode). From one
certificate directory (``rig certs init DIR``, see :mod:`services.runtime.certs`):

- **TLS** (``tls``): the router listens only on ``tls/`` endpoints (every ``tcp/`` endpoint of the rig is
  used as ``tls/``; no other protocol is accepted) with ``router.crt``; clients verify it against ``ca.crt``
  and check that the address they connect to is one the router's certificate names. ``mtls``: the router
  also demands a client certificate signed by the CA (``NAME.crt``/``NAME.key``), and the access policy then
  requires its common name to match the user name.
- **Authentication** (``auth``): each process presents its identity's user name and ``NAME.password``; the
  router checks them against ``users.txt``. A session without valid credentials is refused.
- **Access control** (``acl``): default deny; generated from the rig's service list (:func:`acl_policy`).
  Every identity may subscribe to ``rig/<rig>/**`` and query ``fusion/state``; each service may publish only
  its own keys (sim: truth, clock; imu: imu/raw; vision: vision/attitude; fusion: attitude/fused, and it
  serves ``fusion/state`` / ``fusion/reset``) and its health; viewers publish nothing; only operators may
  query ``fusion/reset``.

Zenoh's limits (README, "Securing the rig network"): rules apply per session at the router (two processes
inside one session, or peers talking directly, are not separated); a refused publication is dropped
silently at the router (the publisher is not told); liveliness tokens are reported to pass a deny-all
policy (eclipse-zenoh/zenoh#1562, with the policy on the declaring peer; at the router a forged token was
not forwarded in our test), so "alive" means "connected with valid credentials", not "allowed".
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import ssl
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from fusion.errors import RigInputError

__all__ = [
    "CERTS_ENV",
    "IDENTITY_ENV",
    "SECURITY_KEYS",
    "SecuritySettings",
    "acl_policy",
    "security_from_table",
    "tls_preflight",
]

IDENTITY_ENV: Final = "RIG_IDENTITY"
"""Environment variable naming this process's identity (``rig up`` sets it for every child)."""
CERTS_ENV: Final = "RIG_CERTS"
"""Environment variable: a certificate directory; turns security on with the defaults (as ``--certs``)."""
SECURITY_KEYS: Final = ("certs", "tls", "mtls", "auth", "acl", "identity", "viewers", "operators", "log_denied")

# what each service publishes (suffixes under rig/<rig>/) and serves; health/<service> is added for all
SERVICE_PUBLISHES: Final[Mapping[str, tuple[str, ...]]] = {
    "sim": ("truth", "clock"),
    "imu": ("imu/raw",),
    "vision": ("vision/attitude",),
    "fusion": ("attitude/fused",),
}
SERVICE_SERVES: Final[Mapping[str, tuple[str, ...]]] = {"fusion": ("fusion/state", "fusion/reset")}
_ALL_MESSAGES: Final = ("put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                        "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


def _identity_ok(name: str) -> bool:
    return bool(name) and all(c.isalnum() or c in "-_" for c in name)


@dataclass(frozen=True)
class SecuritySettings:
    """The ``[zenoh.security]`` table (paths resolved). See the module docstring for what each switch does."""

    certs_dir: Path
    tls: bool = True
    mtls: bool = False
    auth: bool = True
    acl: bool = True
    identity: str | None = None
    """This process's identity (default: the service name; ``viewer`` for tools such as ``rig listen``)."""
    viewers: tuple[str, ...] = ("viewer",)
    operators: tuple[str, ...] = ("operator",)
    log_denied: bool = True
    """The router logs refused publications and queries (``acl_denied``; costs the router some CPU)."""

    def __post_init__(self) -> None:
        for name in (*self.viewers, *self.operators, *([self.identity] if self.identity else [])):
            if not _identity_ok(name):
                raise RigInputError(f"[zenoh.security] identity {name!r}: letters, digits, '-' and '_' only")
        if self.acl and not (self.auth or self.mtls):
            raise RigInputError("[zenoh.security] acl = true needs auth = true or mtls = true: the router must "
                                "know who a session is to apply per-service rules")
        if self.mtls and not self.tls:
            raise RigInputError("[zenoh.security] mtls = true needs tls = true")

    # ------------------------------------------------------------------ files
    def path(self, name: str) -> Path:
        return self.certs_dir / name

    def _need(self, name: str) -> str:
        p = self.path(name)
        if not p.is_file():
            raise RigInputError(f"[zenoh.security] {p} does not exist (make the directory with "
                                f"`rig certs init {self.certs_dir}`, or copy that file here)")
        return str(p)

    def password(self, identity: str) -> str:
        """The password of ``identity`` (``NAME.password``)."""
        text = Path(self._need(f"{identity}.password")).read_text(encoding="utf-8").strip()
        if not text or ":" in text:
            raise RigInputError(f"{self.path(identity + '.password')}: expected one line without ':'")
        return text

    # ------------------------------------------------------------------ endpoints
    def endpoint(self, endpoint: str) -> str:
        """``endpoint`` as this rig uses it: ``tcp/`` becomes ``tls/`` when TLS is on."""
        if self.tls and endpoint.startswith("tcp/"):
            return "tls/" + endpoint[4:]
        if self.tls and not endpoint.startswith("tls/"):
            raise RigInputError(f"endpoint {endpoint!r}: [zenoh.security] tls = true accepts tcp/ or tls/ endpoints")
        return endpoint

    # ------------------------------------------------------------------ zenoh configuration
    def client_items(self, identity: str) -> list[tuple[str, Any]]:
        """(zenoh config key, value) pairs of a client session of ``identity``."""
        items: list[tuple[str, Any]] = []
        if self.tls:
            items.append(("transport/link/tls/root_ca_certificate", self._need("ca.crt")))
            if self.mtls:
                items += [("transport/link/tls/enable_mtls", True),  # a client presents its certificate only then
                          ("transport/link/tls/connect_private_key", self._need(f"{identity}.key")),
                          ("transport/link/tls/connect_certificate", self._need(f"{identity}.crt"))]
        if self.auth:
            items += [("transport/auth/usrpwd/user", identity),
                      ("transport/auth/usrpwd/password", self.password(identity))]
        return items

    def router_items(self, rig: str, services: Sequence[str]) -> list[tuple[str, Any]]:
        """(zenoh config key, value) pairs of the rig router (listeners, credentials, access policy)."""
        items: list[tuple[str, Any]] = []
        if self.tls:
            items += [("transport/link/protocols", ["tls"]),
                      ("transport/link/tls/root_ca_certificate", self._need("ca.crt")),
                      ("transport/link/tls/listen_private_key", self._need("router.key")),
                      ("transport/link/tls/listen_certificate", self._need("router.crt")),
                      ("transport/link/tls/enable_mtls", self.mtls)]
        if self.auth:
            items.append(("transport/auth/usrpwd/dictionary_file", self._need("users.txt")))
        if self.acl:
            items.append(("access_control", acl_policy(rig, services, viewers=self.viewers,
                                                       operators=self.operators, by_username=self.auth,
                                                       by_cert=self.mtls)))
        return items


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str], keys: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": list(messages), "flows": list(flows), "permission": "allow",
            "key_exprs": list(keys)}


def acl_policy(
    rig: str,
    services: Sequence[str],
    *,
    viewers: Sequence[str] = ("viewer",),
    operators: Sequence[str] = ("operator",),
    by_username: bool = True,
    by_cert: bool = False,
) -> dict[str, Any]:
    """The router's ``access_control`` table for rig ``rig`` running ``services`` (default deny).

    Flows are seen from the router: *ingress* is what a session sends to the router, *egress* what the router
    forwards to it. Subjects match the user name (``by_username``) and/or the client certificate's common name
    (``by_cert``); with both, a session must match both."""
    prefix = f"rig/{rig}"
    rules = [
        # every identity: subscribe to the rig's keys and receive what it subscribed to, see liveliness
        _rule("read", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], ["ingress"],
              [f"{prefix}/**"]),
        # who subscribes and who serves is forwarded too: a client publisher sends only while it knows of a
        # matching subscriber
        _rule("receive", ["put", "delete", "reply", "liveliness_token", "declare_subscriber", "declare_queryable",
                          "declare_liveliness_subscriber"], ["egress"], [f"{prefix}/**"]),
        _rule("query-state", ["query"], ["ingress"], [f"{prefix}/fusion/state"]),
        _rule("operate", ["query"], ["ingress"], [f"{prefix}/fusion/reset"]),
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def subject(name: str) -> str:
        sub: dict[str, Any] = {"id": f"id-{name}"}
        if by_username:
            sub["usernames"] = [name]
        if by_cert:
            sub["cert_common_names"] = [name]
        subjects.append(sub)
        return str(sub["id"])

    for name in services:
        keys = [f"{prefix}/{k}" for k in SERVICE_PUBLISHES.get(name, ())] + [f"{prefix}/health/{name}"]
        rules.append(_rule(f"publish-{name}", ["put"], ["ingress"], keys))
        rules.append(_rule(f"alive-{name}", ["liveliness_token"], ["ingress"],
                           [f"{prefix}/alive/{name}", f"{prefix}/alive/{name}/*"]))
        mine = [f"publish-{name}", f"alive-{name}", "read", "receive", "query-state"]
        served = [f"{prefix}/{k}" for k in SERVICE_SERVES.get(name, ())]
        if served:
            rules.append(_rule(f"serve-{name}", ["declare_queryable", "reply"], ["ingress"], served))
            rules.append(_rule(f"queries-{name}", ["query"], ["egress"], served))
            mine += [f"serve-{name}", f"queries-{name}"]
        policies.append({"id": f"policy-{name}", "rules": mine, "subjects": [subject(name)]})
    for name in viewers:
        if name not in services:
            policies.append({"id": f"policy-{name}", "rules": ["read", "receive", "query-state"],
                             "subjects": [subject(name)]})
    for name in operators:
        if name not in services and name not in viewers:
            policies.append({"id": f"policy-{name}", "rules": ["read", "receive", "query-state", "operate"],
                             "subjects": [subject(name)]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def security_from_table(table: Mapping[str, Any], base: Path, where: str) -> SecuritySettings:
    """``[zenoh.security]`` (types already checked by the rig-file schema) → settings; ``certs`` relative to
    ``base`` (the rig file's directory)."""
    unknown = sorted(set(table) - set(SECURITY_KEYS))
    if unknown:
        raise RigInputError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(SECURITY_KEYS)}")
    if "certs" not in table:
        raise RigInputError(f"{where}: certs = \"DIR\" is required (a directory from `rig certs init DIR`)")
    certs = Path(str(table["certs"]))
    kwargs = {k: table[k] for k in SECURITY_KEYS if k in table and k != "certs"}
    for k in ("viewers", "operators"):
        if k in kwargs:
            kwargs[k] = tuple(kwargs[k])
    return SecuritySettings(certs_dir=certs if certs.is_absolute() else base / certs, **kwargs)


def security_from_env() -> SecuritySettings | None:
    """Security with the defaults from ``RIG_CERTS`` (None when unset)."""
    certs = os.environ.get(CERTS_ENV, "").strip()
    return SecuritySettings(certs_dir=Path(certs)) if certs else None


_HOSTPORT: Final = re.compile(r"^(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:]+)):(?P<port>\d+)$")


def tls_preflight(endpoint: str, security: SecuritySettings, identity: str, timeout_s: float = 3.0) -> bool:
    """Check a ``tls/HOST:PORT`` endpoint with Python's TLS before zenoh tries it, to turn a certificate
    problem into one clear :class:`RigInputError` (zenoh retries such failures and words them in Rust's terms).
    Returns True when the router answered and the TLS handshake passed; False when it is not (yet)
    reachable (not an error here: the caller's retry handles it) or the endpoint is not ``tls/``."""
    if not endpoint.startswith("tls/"):
        return False
    m = _HOSTPORT.match(endpoint[4:].split("#", 1)[0].split("?", 1)[0])
    if m is None:
        return False
    host = m["v6"] or m["host"]
    port = int(m["port"])
    ca = security.path("ca.crt")
    ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(ca))
    if security.mtls:
        ctx.load_cert_chain(str(security.path(f"{identity}.crt")), str(security.path(f"{identity}.key")))
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as raw, \
                ctx.wrap_socket(raw, server_hostname=host) as tls:
            tls.do_handshake()
            # with mutual TLS the server's verdict on our certificate arrives after the handshake
            tls.settimeout(0.2)
            with contextlib.suppress(TimeoutError, ssl.SSLWantReadError):
                tls.recv(1)
    except ssl.SSLCertVerificationError as exc:
        raise RigInputError(
            f"TLS to the router at {endpoint} failed: its certificate is not accepted with {ca} "
            f"({exc.verify_message}); is this the CA of that rig (`rig certs init`), and does the router's "
            f"certificate name {host!r} (`rig certs init --host {host}`)?"
        ) from None
    except ssl.SSLError as exc:
        reason = exc.reason or str(exc)
        if "CERTIFICATE" in str(reason).upper() or "ALERT" in str(reason).upper():
            raise RigInputError(
                f"TLS to the router at {endpoint} failed: the router refused this client's certificate "
                f"({reason}); mutual TLS needs {identity}.crt signed by the rig's CA"
            ) from None
        raise RigInputError(f"TLS to the router at {endpoint} failed: {reason}") from None
    except (OSError, ValueError):
        return False  # not reachable (yet): zenoh's own attempt and the retry loop report it
    return True


def config_json(value: Any) -> str:
    """A value as the JSON text ``zenoh.Config.insert_json5`` takes."""
    return json.dumps(value)
