"""``saavn certs``: a CA and one certificate per role, keys 0600, chains that verify, one line for bad input."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from saavn_common.bus.certs import ROLES, role_files
from saavn_common.bus.security import child_bus_args, operator_bus_config, prepare_run_certs
from saavn_common.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def saavn(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.app.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))


def test_saavn_certs_writes_a_verifiable_set_with_private_keys(tmp_path):
    out = tmp_path / "c"
    r = saavn("certs", "--out", str(out), "--hosts", "gpu1.lan,10.0.0.5", "--hosts", "w.example")
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate((out / "ca.crt").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert sorted(p.name for p in out.iterdir()) == sorted(["ca.crt", *(f"{r}.{x}" for r in ROLES
                                                                        for x in ("crt", "key"))])
    for role in ROLES:
        f = role_files(out, role)
        assert stat.S_IMODE(f.key.stat().st_mode) == 0o600, role
        cert = x509.load_pem_x509_certificate(f.cert.read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        cert.verify_directly_issued_by(ca)  # raises unless signed by this CA
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    router = x509.load_pem_x509_certificate((out / "router.crt").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "router", "gpu1.lan", "w.example"} <= set(san.get_values_for_type(x509.DNSName))
    assert {"127.0.0.1", "10.0.0.5"} <= {str(a) for a in san.get_values_for_type(x509.IPAddress)}
    assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey)
    assert not list(out.glob("*ca*.key")) and not list(out.glob(".*"))  # CA key thrown away, no temp left
    # a second run does not replace a set others may hold; --force does
    before = (out / "ca.crt").read_bytes()
    r = saavn("certs", "--out", str(out))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--force" in r.stderr, r.stderr
    assert (out / "ca.crt").read_bytes() == before
    assert saavn("certs", "--out", str(out), "--force").returncode == 0
    assert (out / "ca.crt").read_bytes() != before


@pytest.mark.parametrize("args, msg", [(["--hosts", "a/b"], "neither a host name"),
                                       (["--days", "0"], "--days must be >= 1")])
def test_saavn_certs_bad_input_is_one_line(tmp_path, args, msg):
    r = saavn("certs", "--out", str(tmp_path / "c"), *args)
    assert r.returncode == 2 and msg in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "c").exists()


def test_prepare_run_certs_makes_once_and_reuses(tmp_path):
    d = prepare_run_certs(tmp_path)
    assert d == tmp_path / "certs" and role_files(d, "operator").key.is_file()
    ca = (d / "ca.crt").read_bytes()
    assert prepare_run_certs(tmp_path) == d and (d / "ca.crt").read_bytes() == ca  # a resumed run keeps its CA
    (d / "learner.key").unlink()  # an incomplete set (killed mid-write) is made again
    assert prepare_run_certs(tmp_path) == d and (d / "learner.key").is_file() and (d / "ca.crt").read_bytes() != ca
    assert child_bus_args(d) == ["--certs", str(d)] and child_bus_args(None, insecure=True) == ["--insecure"]
    cfg = operator_bus_config("tcp/127.0.0.1:1", d)
    assert cfg.secure and cfg.role == "operator" and cfg.endpoints("connect") == ["tls/127.0.0.1:1"]
    assert not operator_bus_config("tcp/127.0.0.1:1", None, insecure=True).secure
    with pytest.raises(ConfigError, match="unknown bus role"):
        role_files(d, "admin")
