#!/usr/bin/env python3
"""Generate the certificates of a SpbTrack deployment: a CA, the Zenoh router's and one per service.

The router listens on TLS with mutual TLS: every client shows a certificate signed by the same CA, and the router's
access-control rules (``deploy/zenoh/router.json5``) grant each certificate common name (``<service>-<site>``, e.g.
``ingestor-hq``) only the keys of its service. Run once per building, keep ``ca-key.pem`` offline, and hand each
container only its own certificate and key::

    python deploy/certs/make-certs.py --site hq --out deploy/certs/out \\
        --router-dns zenoh-router --router-dns localhost --router-ip 127.0.0.1

Files written to ``--out`` (PEM): ``ca.pem`` and ``ca-key.pem``, ``router.pem`` and ``router-key.pem``,
``<service>-<site>.pem`` and ``<service>-<site>-key.pem`` for each service. Existing files are kept unless
``--force``. Private keys are written with mode 0600 unless ``--key-mode`` says otherwise.

To renew or add certificates without replacing the CA (every existing certificate stays valid), issue from the
kept CA, e.g. a new tracker certificate::

    python deploy/certs/make-certs.py --site hq --out deploy/certs/out --ca-dir deploy/certs/out \
        --no-router --service tracker --force

Needs the ``cryptography`` package (in the project's ``dev`` extras).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

#: Services that connect to the router, each with its own certificate.
SERVICES: tuple[str, ...] = ("ingestor", "detector", "tracker", "counting", "dashboard", "mqtt")

PrivateKey = ec.EllipticCurvePrivateKey


@dataclass(frozen=True)
class Issued:
    """A private key and the certificate issued for it."""

    key: PrivateKey
    cert: x509.Certificate

    def write(self, out_dir: Path, name: str, key_mode: int = 0o600, force: bool = False) -> tuple[Path, Path]:
        """Write ``<name>.pem`` and ``<name>-key.pem`` (PKCS#8) to ``out_dir``; returns both paths.

        Raises:
            FileExistsError: when a file exists and ``force`` is false.
        """
        cert_path = out_dir / f"{name}.pem"
        key_path = out_dir / f"{name}-key.pem"
        for path in (cert_path, key_path):
            if path.exists() and not force:
                raise FileExistsError(f"{path} exists (use --force to replace it)")
        cert_path.write_bytes(self.cert.public_bytes(serialization.Encoding.PEM))
        key_bytes = self.key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        # Create the key file with its final mode so it is never readable by others, even briefly.
        if key_path.exists():
            key_path.unlink()
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, key_mode)
        with os.fdopen(fd, "wb") as f:
            f.write(key_bytes)
        os.chmod(key_path, key_mode)
        return cert_path, key_path


def common_name(service: str, site: str) -> str:
    """The certificate common name of a service at a site, as the router's access control expects it."""
    return f"{service}-{site}"


def _new_key() -> PrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _validity(valid_days: int) -> tuple[dt.datetime, dt.datetime]:
    if valid_days < 1:
        raise ValueError(f"valid_days must be >= 1, got {valid_days}")
    start = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)  # tolerate small clock skew
    return start, start + dt.timedelta(days=valid_days)


def make_ca(name: str = "SpbTrack CA", valid_days: int = 3650) -> Issued:
    """A self-signed certificate authority (ECDSA P-256)."""
    key = _new_key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    start, end = _validity(valid_days)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Issued(key, cert)


def issue(
    ca: Issued,
    name: str,
    *,
    server: bool,
    dns_names: Sequence[str] = (),
    ip_addresses: Sequence[str] = (),
    valid_days: int = 825,
) -> Issued:
    """A leaf certificate signed by ``ca`` with common name ``name``.

    Args:
        ca: the issuing authority.
        name: subject common name (the identity the router's access control matches for clients).
        server: True for a router (server and client authentication: routers of linked buildings connect to
            each other; needs ``dns_names`` or ``ip_addresses``), False for a service (client authentication).
        dns_names: DNS subject alternative names the router is reached by.
        ip_addresses: IP subject alternative names the router is reached by.
        valid_days: validity from now, days.

    Raises:
        ValueError: for a server certificate without any alternative name, or a bad IP address.
    """
    sans: list[x509.GeneralName] = [x509.DNSName(d) for d in dns_names]
    sans += [x509.IPAddress(ipaddress.ip_address(a)) for a in ip_addresses]
    if server and not sans:
        raise ValueError("a server certificate needs at least one DNS name or IP address")
    key = _new_key()
    start, end = _validity(valid_days)
    # A router also authenticates as a client when it connects to another building's router (mutual TLS).
    usages = (
        [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        if server
        else [ExtendedKeyUsageOID.CLIENT_AUTH]
    )
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca.cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
    )
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return Issued(key, builder.sign(ca.key, hashes.SHA256()))


def load_ca(ca_dir: Path) -> Issued:
    """The authority kept in ``ca_dir`` (``ca.pem`` and ``ca-key.pem``), to issue more certificates from it.

    Raises:
        ValueError: when the files are missing, unreadable, not a CA, or the key does not match.
    """
    try:
        cert = x509.load_pem_x509_certificate((ca_dir / "ca.pem").read_bytes())
        key = serialization.load_pem_private_key((ca_dir / "ca-key.pem").read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot load the CA from {ca_dir} (ca.pem, ca-key.pem): {exc}") from exc
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{ca_dir / 'ca-key.pem'} is not an EC private key")
    if key.public_key().public_numbers() != cert.public_key().public_numbers():  # type: ignore[union-attr]
        raise ValueError(f"{ca_dir / 'ca-key.pem'} does not belong to {ca_dir / 'ca.pem'}")
    if not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca:
        raise ValueError(f"{ca_dir / 'ca.pem'} is not a CA certificate")
    return Issued(key, cert)


def generate(
    out_dir: Path,
    site: str,
    router_dns: Sequence[str],
    router_ips: Sequence[str],
    services: Sequence[str] = SERVICES,
    valid_days: int = 825,
    key_mode: int = 0o600,
    force: bool = False,
    ca: Issued | None = None,
    router: bool = True,
) -> dict[str, tuple[Path, Path]]:
    """Write a CA, a router certificate and one client certificate per service to ``out_dir``.

    Args:
        ca: issue from this existing authority (see :func:`load_ca`) instead of a new one; its files are not
            written, except ``ca.pem`` when ``out_dir`` has none.
        router: also issue the router's certificate.

    Returns:
        ``{"ca": (cert, key), "router": (cert, key), "<service>-<site>": (cert, key), ...}`` (``ca`` only for a
        new authority, ``router`` only when issued).
    """
    names = [*(["ca"] if ca is None else []), *(["router"] if router else [])]
    names += [common_name(svc, site) for svc in services]
    if not force:
        # Check everything first: never leave a half-replaced set (a new CA with old leaf certificates).
        existing = [p for n in names for p in (out_dir / f"{n}.pem", out_dir / f"{n}-key.pem") if p.exists()]
        if existing:
            raise FileExistsError(f"{existing[0]} exists (use --force to replace the set)")
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, tuple[Path, Path]] = {}
    if ca is None:
        ca = make_ca(f"SpbTrack CA {site}")
        written["ca"] = ca.write(out_dir, "ca", key_mode, force)
    elif not (out_dir / "ca.pem").exists():
        (out_dir / "ca.pem").write_bytes(ca.cert.public_bytes(serialization.Encoding.PEM))
    if router:
        issued = issue(
            ca, f"router-{site}", server=True, dns_names=router_dns, ip_addresses=router_ips, valid_days=valid_days
        )
        written["router"] = issued.write(out_dir, "router", key_mode, force)
    for service in services:
        name = common_name(service, site)
        written[name] = issue(ca, name, server=False, valid_days=valid_days).write(out_dir, name, key_mode, force)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", required=True, help="site id the certificates are for (e.g. hq)")
    parser.add_argument("--out", type=Path, required=True, help="folder to write the PEM files to")
    parser.add_argument(
        "--router-dns", action="append", default=[], help="DNS name clients use to reach the router (repeatable)"
    )
    parser.add_argument(
        "--router-ip", action="append", default=[], help="IP address clients use to reach the router (repeatable)"
    )
    parser.add_argument(
        "--service", action="append", choices=SERVICES, help="only these services (repeatable; default: all)"
    )
    parser.add_argument(
        "--ca-dir", type=Path, help="issue from the CA in this folder (ca.pem, ca-key.pem) instead of a new one"
    )
    parser.add_argument("--no-router", action="store_true", help="do not issue the router's certificate")
    parser.add_argument("--valid-days", type=int, default=825, help="validity of the leaf certificates, days")
    parser.add_argument(
        "--key-mode", type=lambda s: int(s, 8), default=0o600, help="octal file mode of the private keys (0600)"
    )
    parser.add_argument("--force", action="store_true", help="replace existing files")
    args = parser.parse_args(argv)
    if not args.no_router and not args.router_dns and not args.router_ip:
        parser.error("give at least one --router-dns or --router-ip (or --no-router)")
    try:
        ca = load_ca(args.ca_dir) if args.ca_dir is not None else None
        written = generate(
            args.out,
            args.site,
            args.router_dns,
            args.router_ip,
            services=args.service or SERVICES,
            valid_days=args.valid_days,
            key_mode=args.key_mode,
            force=args.force,
            ca=ca,
            router=not args.no_router,
        )
    except (FileExistsError, ValueError) as exc:
        print(f"make-certs: {exc}", file=sys.stderr)
        return 1
    for name, (cert, key) in written.items():
        print(f"{name}: {cert} {key}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
