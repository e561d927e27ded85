"""``sightline certs [-o DIR]``: a development CA and one certificate per role for mutual TLS.

Writes ``ca.pem`` (+ ``ca-key.pem``) and, per role (robot, control, edge, router), ``<role>.pem`` and
``<role>-key.pem``. A role's certificate has common name ``sightline-<role>``: the Zenoh access control
in deploy/tls/ matches subjects by that name (``cert_common_names``), so the name IS the permission.
Each certificate is valid for both TLS server and client use (every service listens and connects) and
carries subject alternative names: ``<role>``, ``<role>.local``, ``localhost``, ``127.0.0.1`` and any
``--san ROLE=NAME`` given (host names or IP addresses of the real machines).

Development only: the CA key sits next to the certificates. For a real site keep ``ca-key.pem``
offline and copy to each machine only ``ca.pem`` and that machine's own pair.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from common.errors import InvalidArgumentError
from common.resources import project_dir

ROLES = ("robot", "control", "edge", "router")
CN_PREFIX = "sightline-"


@dataclass(frozen=True)
class RoleCert:
    """Paths of one role's certificate and private key (PEM)."""

    role: str
    common_name: str
    cert: Path
    key: Path


@dataclass(frozen=True)
class CertSet:
    """Everything ``create_certs`` wrote."""

    directory: Path
    ca_cert: Path
    ca_key: Path
    roles: dict[str, RoleCert]


def common_name(role: str) -> str:
    return CN_PREFIX + role


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    path.chmod(0o600)


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _san_entries(names: Sequence[str]):
    from cryptography import x509

    out = []
    for name in dict.fromkeys(names):  # ordered, unique
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            out.append(x509.DNSName(name))
    return out


def create_certs(
    directory: str | Path,
    roles: Sequence[str] = ROLES,
    extra_names: Mapping[str, Sequence[str]] | None = None,
    days: int = 365,
    extra_roles: Sequence[str] = (),
) -> CertSet:
    """Create a CA and per-role certificates under ``directory``; returns their paths.

    ``extra_roles`` adds certificates signed by the same CA for names outside ROLES (tests use one to
    show that a valid certificate with an unknown name gets no permissions).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    extra_names = dict(extra_names or {})
    for role in extra_names:
        if role not in roles:
            raise InvalidArgumentError("san", f"unknown role {role!r}; roles are {', '.join(roles)}")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)  # tolerate small clock skew between hosts
    until = now + dt.timedelta(days=days)

    ca_key = _key()
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "sightline-dev-ca")])
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now)
        .not_valid_after(until)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    ca_cert_path, ca_key_path = out / "ca.pem", out / "ca-key.pem"
    _write_cert(ca_cert_path, ca_cert)
    _write_key(ca_key_path, ca_key)

    written: dict[str, RoleCert] = {}
    for role in (*roles, *extra_roles):
        key = _key()
        cn = common_name(role)
        names = [role, f"{role}.local", cn, "localhost", "127.0.0.1", *extra_names.get(role, ())]
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now)
            .not_valid_after(until)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.KeyUsage(True, False, True, False, False, False, False, False, False), critical=True
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.SubjectAlternativeName(_san_entries(names)), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
            )
            .sign(ca_key, hashes.SHA256())
        )
        cert_path, key_path = out / f"{role}.pem", out / f"{role}-key.pem"
        _write_cert(cert_path, cert)
        _write_key(key_path, key)
        written[role] = RoleCert(role, cn, cert_path, key_path)
    return CertSet(out, ca_cert_path, ca_key_path, written)


DEPLOY_TLS_DIR = project_dir("deploy") / "tls"
INSTALLED_CERT_DIR = "/etc/sightline/certs/"


def tls_profile(
    profile_role: str,
    cert_dir: str | Path,
    out_path: str | Path,
    cert_role: str | None = None,
    source_dir: str | Path = DEPLOY_TLS_DIR,
) -> Path:
    """Write deploy/tls/<profile_role>.json5 with its certificate paths pointing into ``cert_dir``.

    ``cert_role`` (default: the profile's role) picks whose certificate the profile presents: a test
    can run the control profile with the edge's certificate and see the access control refuse it.
    """
    src = Path(source_dir) / f"{profile_role}.json5"
    if not src.is_file():
        raise InvalidArgumentError("profile_role", f"no TLS profile {src}")
    text = src.read_text()
    cert_role = cert_role or profile_role
    text = text.replace(f"{INSTALLED_CERT_DIR}{profile_role}.pem", f"{INSTALLED_CERT_DIR}{cert_role}.pem")
    text = text.replace(
        f"{INSTALLED_CERT_DIR}{profile_role}-key.pem", f"{INSTALLED_CERT_DIR}{cert_role}-key.pem"
    )
    text = text.replace(INSTALLED_CERT_DIR, str(Path(cert_dir).resolve()) + "/")
    out = Path(out_path)
    out.write_text(text)
    return out


def _parse_sans(items: Sequence[str]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for item in items:
        role, sep, name = item.partition("=")
        if not sep or not name:
            raise InvalidArgumentError("san", f"expected ROLE=NAME, got {item!r}")
        out.setdefault(role, []).append(name)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "-o", "--output", default="certs", metavar="DIR", help="output directory (default ./certs)"
    )
    parser.add_argument(
        "--san",
        action="append",
        default=[],
        metavar="ROLE=NAME",
        help="extra host name or IP for a role's certificate, e.g. --san robot=192.168.1.20 (repeatable)",
    )
    parser.add_argument("--days", type=int, default=365, help="validity [days]")


def run(args: argparse.Namespace) -> int:
    certs = create_certs(args.output, extra_names=_parse_sans(args.san), days=args.days)
    print(f"CA: {certs.ca_cert} (key {certs.ca_key}: keep it off the robot network)")
    for rc in certs.roles.values():
        print(f"{rc.role:8s} CN={rc.common_name:18s} {rc.cert}  {rc.key}")
    return 0
