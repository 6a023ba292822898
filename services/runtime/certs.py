"""``rig certs init DIR``: a lab certificate authority and one identity per rig process.

The directory holds, for the CA and for every identity NAME (``router``, each service, ``viewer``, ``operator``):

    ca.crt, ca.key              the lab CA (self-signed, ECDSA P-256); ca.key never leaves the rig PC
    NAME.crt, NAME.key          a certificate signed by the CA, common name NAME (the router's also carries
                                the host names / addresses clients connect to, as subject alternative names)
    NAME.password               NAME's zenoh password (random, 24 bytes, URL-safe base64)
    users.txt                   the router's user/password dictionary (``user:password`` per line)

Keys and passwords are written with mode 0600. An existing file is never overwritten (``force`` replaces
all of them); identities missing from an existing directory are added, signed by its CA.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fusion.errors import RigInputError

__all__ = [
    "CA_NAME",
    "DEFAULT_IDENTITIES",
    "USERS_FILE",
    "CertsReport",
    "default_router_hosts",
    "init_certs",
]

CA_NAME: Final = "ca"
USERS_FILE: Final = "users.txt"
DEFAULT_IDENTITIES: Final = ("router", "sim", "imu", "vision", "fusion", "viewer", "operator")
VALID_DAYS: Final = 825
"""Lifetime of every certificate, days (the longest that common TLS clients accept for a leaf)."""


@dataclass(frozen=True)
class CertsReport:
    """What :func:`init_certs` wrote (paths) and kept."""

    directory: Path
    written: tuple[Path, ...]
    kept: tuple[Path, ...]


def default_router_hosts() -> tuple[str, ...]:
    """Names the router's certificate carries when none are given: localhost, 127.0.0.1, ::1, this host's name."""
    return ("localhost", "127.0.0.1", "::1", socket.gethostname())


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _load_ca(directory: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key_path, crt_path = directory / f"{CA_NAME}.key", directory / f"{CA_NAME}.crt"
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        cert = x509.load_pem_x509_certificate(crt_path.read_bytes())
    except (ValueError, TypeError) as exc:
        raise RigInputError(f"{directory}: cannot read the lab CA ({key_path.name}, {crt_path.name}): {exc}") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise RigInputError(f"{key_path}: not an EC private key")
    return key, cert


def _new_ca(now: dt.datetime) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "attitude-rig lab CA")])
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _leaf(name: str, hosts: Sequence[str], ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate,
          now: dt.datetime) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        # every certificate names its identity as a DNS name too: TLS libraries check names only there
        .add_extension(_san([name, *hosts]), critical=False)
    )
    return key, builder.sign(ca_key, hashes.SHA256())


def _check_identity(name: str) -> None:
    if not name or not all(c.isalnum() or c in "-_" for c in name) or name in (CA_NAME, "users"):
        raise RigInputError(f"identity {name!r}: letters, digits, '-' and '_' only (and not 'ca' or 'users')")


def init_certs(
    directory: Path,
    *,
    identities: Sequence[str] = DEFAULT_IDENTITIES,
    router_hosts: Sequence[str] | None = None,
    force: bool = False,
) -> CertsReport:
    """Make (or complete) a lab CA and identities in ``directory``; see the module docstring for the files.

    ``router_hosts``: host names and IP addresses clients use to reach the router (default
    :func:`default_router_hosts`); a client checks that the address it connects to is among them.
    """
    for name in identities:
        _check_identity(name)
    if "router" not in identities:
        identities = ("router", *identities)
    hosts = tuple(router_hosts) if router_hosts else default_router_hosts()
    if directory.exists() and not directory.is_dir():
        raise RigInputError(f"{directory}: exists and is not a directory")
    directory.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    written: list[Path] = []
    kept: list[Path] = []
    ca_key_path, ca_crt_path = directory / f"{CA_NAME}.key", directory / f"{CA_NAME}.crt"
    if force or not (ca_key_path.exists() and ca_crt_path.exists()):
        ca_key, ca_cert = _new_ca(now)
        _write_private(ca_key_path, _key_pem(ca_key))
        ca_crt_path.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
        written += [ca_crt_path, ca_key_path]
        force = True  # every identity must be signed by the new CA
    else:
        ca_key, ca_cert = _load_ca(directory)
        kept += [ca_crt_path, ca_key_path]
    passwords: dict[str, str] = {}
    for name in identities:
        crt, key, pwd = (directory / f"{name}{ext}" for ext in (".crt", ".key", ".password"))
        if force or not (crt.exists() and key.exists()):
            leaf_key, leaf_cert = _leaf(name, hosts if name == "router" else (), ca_key, ca_cert, now)
            _write_private(key, _key_pem(leaf_key))
            crt.write_bytes(leaf_cert.public_bytes(serialization.Encoding.PEM))
            written += [crt, key]
        else:
            kept += [crt, key]
        if name == "router":
            continue  # the router authenticates others; it presents no password itself
        if force or not pwd.exists():
            _write_private(pwd, (secrets.token_urlsafe(24) + "\n").encode())
            written.append(pwd)
        else:
            kept.append(pwd)
        passwords[name] = pwd.read_text(encoding="utf-8").strip()
    users = directory / USERS_FILE
    existing: dict[str, str] = {}
    if users.exists() and not force:
        for line in users.read_text(encoding="utf-8").splitlines():
            user, sep, password = line.partition(":")
            if sep:
                existing[user] = password
    existing.update(passwords)
    _write_private(users, "".join(f"{u}:{p}\n" for u, p in sorted(existing.items())).encode())
    written.append(users)
    return CertsReport(directory=directory, written=tuple(written), kept=tuple(kept))
