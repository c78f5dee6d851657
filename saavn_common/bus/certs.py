"""``saavn certs``: a throwaway certificate authority and one key/certificate per bus role.

Layout of the output directory (what ``--certs DIR`` reads)::

    ca.crt                      the CA certificate every party trusts (the CA's key is not kept)
    <role>.crt, <role>.key      per role: router, learner, sim_worker, evaluator, operator (keys mode 0600)

Each leaf certificate's common name is its role: the router's access-control list maps common names to what a
role may put, subscribe to, query or serve (``acl.py``). The router's certificate also names the hosts clients
dial (``localhost``, ``router`` for compose, 127.0.0.1, ::1 and ``--hosts``): zenoh checks the name on connect.
The CA key is thrown away once the leaves are signed, so nobody (including whoever holds the directory) can
mint another identity for this run: a new set means a new CA, trusted by nobody until distributed.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from ..atomic import atomic_write_bytes
from ..errors import ConfigError, UserError
from .keys import is_valid_id

ROLES = ("router", "learner", "sim_worker", "evaluator", "operator")
CA_FILE = "ca.crt"
DEFAULT_HOSTS = ("localhost", "router", "127.0.0.1", "::1")


@dataclass(frozen=True)
class RoleFiles:
    """The three PEM files one party needs."""

    ca: Path
    """the CA certificate (trust anchor for the peer's certificate)."""
    cert: Path
    """this role's certificate (common name = role)."""
    key: Path
    """this role's private key (mode 0600)."""
    role: str
    """router, learner, sim_worker, evaluator or operator."""


def role_files(directory: str | os.PathLike, role: str) -> RoleFiles:
    """The files of ``role`` in a ``saavn certs`` directory; UserError (one line) when one is missing."""
    if role not in ROLES:
        raise ConfigError(f"unknown bus role {role!r} (one of {', '.join(ROLES)})")
    d = Path(directory)
    files = RoleFiles(ca=d / CA_FILE, cert=d / f"{role}.crt", key=d / f"{role}.key", role=role)
    missing = [p.name for p in (files.ca, files.cert, files.key) if not p.is_file()]
    if missing:
        raise ConfigError(f"certificates directory {d} lacks {', '.join(missing)} for role {role}; "
                        f"make one with `saavn certs --out {d}`")
    return files


def _san(hosts: Iterable[str]):
    from cryptography import x509
    names, seen = [], set()
    for h in hosts:
        h = h.strip()
        if not h or h in seen:
            continue
        seen.add(h)
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if any(c in h for c in "/: *") or h.startswith("."):
                raise UserError(f"--hosts entry {h!r} is neither a host name nor an IP address") from None
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _key_usage(**on: bool):
    from cryptography import x509
    names = ("digital_signature", "content_commitment", "key_encipherment", "data_encipherment", "key_agreement",
             "key_cert_sign", "crl_sign", "encipher_only", "decipher_only")
    return x509.KeyUsage(**{n: on.get(n, False) for n in names})


def _ca(now: dt.datetime, until: dt.datetime):
    """A throwaway self-signed CA (EC P-256) → (key, certificate)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "saavn run CA"),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "saavn")])
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now).not_valid_after(until)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_key_usage(key_cert_sign=True, crl_sign=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _leaf(common_name: str, ca_key, ca, san, now: dt.datetime, until: dt.datetime):
    """One identity signed by the CA (CN = its role) → (key, certificate). Every leaf names the hosts: a router is
    what clients verify, but any role may listen (peer setups)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name),
                                     x509.NameAttribute(NameOID.ORGANIZATION_NAME, "saavn")]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now).not_valid_after(until)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_key_usage(digital_signature=True), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
            .add_extension(san, critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def make_certs(out: str | os.PathLike, hosts: Sequence[str] = (), days: int = 365,
               overwrite: bool = False, extra_common_names: Sequence[str] = ()) -> Path:
    """Write ``ca.crt`` and ``<role>.crt``/``<role>.key`` for every role into ``out``; returns ``out``.

    ``extra_common_names``: more leaves of the same CA (``<name>.crt``/``.key``, CN = name), e.g. one identity per
    worker of a fixed fleet for a per-id access-control rule (see acl.py on what the shipped list can bind).

    Refuses (UserError) to replace an existing set unless ``overwrite``: certificates already handed to remote
    workers would silently stop working.
    """
    from cryptography.hazmat.primitives import serialization

    if days < 1:
        raise UserError("--days must be >= 1")
    for name in extra_common_names:
        if name in ROLES or name == "ca" or not is_valid_id(name):
            raise UserError(f"extra certificate name {name!r} must be a new [A-Za-z0-9][A-Za-z0-9_.-]* name")
    d = Path(out)
    if (d / CA_FILE).exists() and not overwrite:
        raise UserError(f"{d / CA_FILE} already exists; pass --force to replace the whole set (certificates "
                        f"handed out before stop working) or choose another --out")
    san = _san([*DEFAULT_HOSTS, *hosts])  # before anything is written: a bad --hosts leaves no directory behind
    try:
        d.mkdir(parents=True, exist_ok=True)
        os.chmod(d, 0o700)
    except OSError as exc:
        raise UserError(f"cannot create certificates directory {d}: {exc.strerror}") from None

    now = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=5)  # tolerate a little clock skew
    until = now + dt.timedelta(days=days)
    ca_key, ca = _ca(now, until)
    pem = serialization.Encoding.PEM
    try:
        for role in (*ROLES, *extra_common_names):
            key, cert = _leaf(role, ca_key, ca, san, now, until)
            atomic_write_bytes(d / f"{role}.key", key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                                 serialization.NoEncryption()), perms=0o600)
            atomic_write_bytes(d / f"{role}.crt", cert.public_bytes(pem), perms=0o644)
        atomic_write_bytes(d / CA_FILE, ca.public_bytes(pem), perms=0o644)  # last: its presence marks a complete set
    except OSError as exc:
        raise UserError(f"cannot write certificates into {d}: {exc.strerror}") from None
    return d
