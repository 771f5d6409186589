"""``deploy/certs/make-certs.py`` run as users run it: files, names, usages, key modes, no silent overwrite."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import load_pem_private_key
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

REPO_ROOT = Path(__file__).resolve().parents[2]
SCRIPT = REPO_ROOT / "deploy" / "certs" / "make-certs.py"
SERVICES = ("ingestor", "detector", "tracker", "counting", "dashboard", "mqtt")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


def load(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def cn(cert: x509.Certificate) -> str:
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def test_writes_a_ca_a_router_and_one_certificate_per_service(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    res = run("--site", "north", "--out", str(out), "--router-dns", "zenoh-router", "--router-ip", "127.0.0.1")
    assert res.returncode == 0, res.stderr
    ca = load(out / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    router = load(out / "router.pem")
    assert cn(router) == "router-north"
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert sans.get_values_for_type(x509.DNSName) == ["zenoh-router"]
    assert [str(a) for a in sans.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    router_usages = router.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    # Server for its clients, client when it links to another building's router.
    assert set(router_usages) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    for svc in SERVICES:
        cert = load(out / f"{svc}-north.pem")
        assert cn(cert) == f"{svc}-north"
        assert cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)
        usages = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in usages and ExtendedKeyUsageOID.SERVER_AUTH not in usages
        assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
        key_path = out / f"{svc}-north-key.pem"
        assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
        key = load_pem_private_key(key_path.read_bytes(), password=None)
        public = cert.public_key()
        assert isinstance(key, ec.EllipticCurvePrivateKey) and isinstance(public, ec.EllipticCurvePublicKey)
        assert key.public_key().public_numbers() == public.public_numbers()


def test_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    args = ("--site", "hq", "--out", str(tmp_path), "--router-ip", "127.0.0.1", "--service", "tracker")
    assert run(*args).returncode == 0
    before = (tmp_path / "ca.pem").read_bytes()
    res = run(*args)
    assert res.returncode == 1
    assert "exists" in res.stderr
    assert (tmp_path / "ca.pem").read_bytes() == before
    assert run(*args, "--force").returncode == 0
    assert (tmp_path / "ca.pem").read_bytes() != before


def test_a_router_certificate_needs_a_name(tmp_path: Path) -> None:
    res = run("--site", "hq", "--out", str(tmp_path))
    assert res.returncode == 2
    assert "--router-dns or --router-ip" in res.stderr
    assert not (tmp_path / "ca.pem").exists()


def test_renews_one_certificate_from_the_kept_ca(tmp_path: Path) -> None:
    """--ca-dir issues from the existing CA: the CA and the other certificates stay, the renewed one chains to it."""
    out = str(tmp_path)
    assert run("--site", "hq", "--out", out, "--router-ip", "127.0.0.1").returncode == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    res = run("--site", "hq", "--out", out, "--ca-dir", out, "--no-router", "--service", "tracker", "--force")
    assert res.returncode == 0, res.stderr
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    changed = {name for name in before if before[name] != after[name]}
    assert changed == {"tracker-hq.pem", "tracker-hq-key.pem"}
    load(tmp_path / "tracker-hq.pem").verify_directly_issued_by(load(tmp_path / "ca.pem"))


def test_a_missing_or_mismatched_ca_is_a_clear_error(tmp_path: Path) -> None:
    res = run("--site", "hq", "--out", str(tmp_path / "o"), "--ca-dir", str(tmp_path / "nope"), "--no-router")
    assert res.returncode == 1 and "cannot load the CA" in res.stderr
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        assert run("--site", "hq", "--out", str(d), "--router-ip", "127.0.0.1").returncode == 0
    (a / "ca-key.pem").write_bytes((b / "ca-key.pem").read_bytes())
    res = run("--site", "hq", "--out", str(tmp_path / "o"), "--ca-dir", str(a), "--no-router")
    assert res.returncode == 1 and "does not belong to" in res.stderr
