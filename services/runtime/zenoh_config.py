"""Zenoh session settings of every attitude-rig process (README: Zenoh topics), from defaults, a ``[zenoh]`` TOML table,
a zenoh JSON5 file and command-line flags.

Default network: a router (``rig router``, or the one ``rig up`` / ``rig demo`` start) listening on
``tcp/127.0.0.1:7447``; every service opens a *client* session connected to it, multicast scouting off.
For several machines, run the router on the rig PC with ``--listen tcp/0.0.0.0:7447`` and give every other
process ``--connect tcp/<rig-pc>:7447``; ``--mode peer`` makes a process a peer (it still connects to the
listed endpoints); ``--zenoh-config FILE`` loads a complete zenoh JSON5 configuration (e.g. TLS:
``tls/...`` endpoints and ``transport/link/tls`` certificates) to which explicit flags are then applied.

This module only builds :class:`zenoh.Config` objects; it never opens a session (so it is safe to import
before a fork).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import zenoh

from fusion.errors import RigInputError
from services.runtime.security import SecuritySettings

__all__ = [
    "DEFAULT_ENDPOINT",
    "MODES",
    "ZenohSettings",
    "router_settings",
    "zenoh_settings_from_table",
]

DEFAULT_ENDPOINT: Final = "tcp/127.0.0.1:7447"
MODES: Final = ("client", "peer", "router")
_ENDPOINT_RE: Final = re.compile(r"^[a-z0-9]+/\S+$")
_TABLE_KEYS: Final = frozenset({"mode", "connect", "listen", "config", "multicast_scouting", "security"})


def _check_endpoints(endpoints: Sequence[str], what: str) -> tuple[str, ...]:
    out = tuple(endpoints)
    for ep in out:
        if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
            raise RigInputError(f"zenoh {what} endpoint {ep!r}: expected '<proto>/<address>', e.g. {DEFAULT_ENDPOINT}")
    return out


@dataclass(frozen=True)
class ZenohSettings:
    """How one process joins the zenoh network.

    ``None`` means "not given": the value from ``config_file`` if one is set, else the rig default
    (client, connect ``tcp/127.0.0.1:7447``, no listen, multicast scouting off).
    """

    mode: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    config_file: Path | None = None
    multicast_scouting: bool | None = None
    security: SecuritySettings | None = None
    """``[zenoh.security]`` (TLS, credentials, access control); None: an open network."""
    identity: str | None = None
    """Who this process is on a secured network (its user name and certificate)."""

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise RigInputError(f"zenoh mode {self.mode!r}: expected one of {', '.join(MODES)}")
        if self.security is not None and self.mode == "peer":
            raise RigInputError("zenoh mode 'peer' with [zenoh.security]: every process must be a client of the "
                                "router, which enforces the rules (peers connected directly bypass them)")
        if self.connect is not None:
            object.__setattr__(self, "connect", _check_endpoints(self.connect, "connect"))
        if self.listen is not None:
            object.__setattr__(self, "listen", _check_endpoints(self.listen, "listen"))
        if self.config_file is not None:
            path = Path(self.config_file)
            if not path.is_file():
                raise RigInputError(f"zenoh config file {str(path)!r} does not exist")
            object.__setattr__(self, "config_file", path)

    def merged(self, override: ZenohSettings) -> ZenohSettings:
        """These settings with every field that ``override`` gives replacing ours."""
        changes = {k: getattr(override, k)
                   for k in ("mode", "connect", "listen", "config_file", "multicast_scouting", "security", "identity")}
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def effective(self) -> dict[str, Any]:
        """The values that will be applied on top of the config file (or the zenoh defaults)."""
        file_given = self.config_file is not None
        mode = self.mode if self.mode is not None else (None if file_given and self.security is None else "client")
        connect = self.connect
        if connect is None and not file_given and mode != "router":
            connect = (DEFAULT_ENDPOINT,)
        listen = self.listen
        if listen is None and not file_given and mode == "router":
            listen = (DEFAULT_ENDPOINT,)
        scouting = self.multicast_scouting
        if scouting is None and (not file_given or self.security is not None):
            scouting = False
        if self.security is not None:
            connect = tuple(self.security.endpoint(ep) for ep in connect) if connect is not None else None
            listen = tuple(self.security.endpoint(ep) for ep in listen) if listen is not None else None
        return {"mode": mode, "connect": connect, "listen": listen, "multicast_scouting": scouting}

    def to_config(self, *, rig: str = "demo", services: Sequence[str] = ()) -> zenoh.Config:
        """A fresh :class:`zenoh.Config` (config file first, then explicit settings, then defaults).

        With security, a router gets the TLS listener, the user dictionary and the access policy of rig ``rig``
        running ``services``; any other process its identity's credentials."""
        if self.config_file is not None:
            try:
                conf = zenoh.Config.from_file(str(self.config_file))
            except Exception as exc:  # zenoh raises its own ZError subclasses for bad JSON5 / keys
                raise RigInputError(f"zenoh config file {str(self.config_file)!r}: {exc}") from None
        else:
            conf = zenoh.Config()
        eff = self.effective()
        try:
            if eff["mode"] is not None:
                conf.insert_json5("mode", json.dumps(eff["mode"]))
            if eff["connect"] is not None:
                conf.insert_json5("connect/endpoints", json.dumps(list(eff["connect"])))
            if eff["listen"] is not None:
                conf.insert_json5("listen/endpoints", json.dumps(list(eff["listen"])))
            if eff["multicast_scouting"] is not None:
                conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(eff["multicast_scouting"])))
        except Exception as exc:  # zenoh.ZError: a value zenoh refuses
            raise RigInputError(f"zenoh settings {eff}: {exc}") from None
        for key, value in self.security_items(rig=rig, services=services):
            try:
                conf.insert_json5(key, json.dumps(value))
            except Exception as exc:  # zenoh.ZError
                raise RigInputError(f"[zenoh.security] {key} = {value!r}: {exc}") from None
        return conf

    def security_items(self, *, rig: str = "demo", services: Sequence[str] = ()) -> list[tuple[str, Any]]:
        """The (zenoh config key, value) pairs that security adds (none for an open network)."""
        sec = self.security
        if sec is None:
            return []
        if self.mode == "router":
            return [("scouting/gossip/enabled", False), *sec.router_items(rig, services)]
        if not self.identity:
            raise RigInputError("[zenoh.security]: this process has no identity (set RIG_IDENTITY or "
                                "[zenoh.security] identity)")
        return [("scouting/gossip/enabled", False), *sec.client_items(self.identity)]

    def describe(self) -> str:
        """One line for logs."""
        eff = self.effective()
        parts = [f"mode={eff['mode'] or 'file'}"]
        if eff["connect"]:
            parts.append("connect=" + ",".join(eff["connect"]))
        if eff["listen"]:
            parts.append("listen=" + ",".join(eff["listen"]))
        if self.config_file is not None:
            parts.append(f"config={self.config_file}")
        if self.security is not None:
            sec = self.security
            on = [n for n, v in (("tls", sec.tls), ("mtls", sec.mtls), ("auth", sec.auth), ("acl", sec.acl)) if v]
            parts.append("security=" + "+".join(on or ["none"]))
            if self.identity and self.mode != "router":
                parts.append(f"identity={self.identity}")
        return " ".join(parts)

    def to_args(self) -> list[str]:
        """Command-line flags reproducing these settings (for child processes)."""
        args: list[str] = []
        if self.mode is not None:
            args += ["--mode", self.mode]
        for ep in self.connect or ():
            args += ["--connect", ep]
        for ep in self.listen or ():
            args += ["--listen", ep]
        if self.config_file is not None:
            args += ["--zenoh-config", str(self.config_file)]
        return args


def router_settings(listen: Sequence[str] | None = None, config_file: Path | None = None) -> ZenohSettings:
    """Settings of the rig router: mode router, listening on ``listen`` (default ``tcp/127.0.0.1:7447``)."""
    if listen is None and config_file is None:
        listen = (DEFAULT_ENDPOINT,)
    return ZenohSettings(
        mode="router", connect=(), listen=tuple(listen) if listen is not None else None, config_file=config_file
    )


def zenoh_settings_from_table(
    table: Mapping[str, Any], where: str = "[zenoh]", security: SecuritySettings | None = None
) -> ZenohSettings:
    """Parse a ``[zenoh]`` TOML table: ``mode``, ``connect`` (list), ``listen`` (list), ``config`` (path),
    ``multicast_scouting`` (bool); ``[zenoh.security]`` comes parsed (``security``). Unknown keys are rejected."""
    unknown = sorted(set(table) - _TABLE_KEYS)
    if unknown:
        raise RigInputError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(_TABLE_KEYS))}")
    for key in ("connect", "listen"):
        if key in table and not (isinstance(table[key], list) and all(isinstance(e, str) for e in table[key])):
            raise RigInputError(f"{where} {key} = {table[key]!r}: expected a list of endpoint strings")
    if "mode" in table and not isinstance(table["mode"], str):
        raise RigInputError(f"{where} mode = {table['mode']!r}: expected a string")
    if "multicast_scouting" in table and not isinstance(table["multicast_scouting"], bool):
        raise RigInputError(f"{where} multicast_scouting = {table['multicast_scouting']!r}: expected true/false")
    if "config" in table and not isinstance(table["config"], str):
        raise RigInputError(f"{where} config = {table['config']!r}: expected a path string")
    return ZenohSettings(
        mode=table.get("mode"),
        connect=tuple(table["connect"]) if "connect" in table else None,
        listen=tuple(table["listen"]) if "listen" in table else None,
        config_file=Path(table["config"]) if "config" in table else None,
        multicast_scouting=table.get("multicast_scouting"),
        security=security,
    )
