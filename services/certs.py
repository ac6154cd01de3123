"""Certificates for a deployment over mutual TLS: one CA per fleet, one certificate per host.

The vehicle's common name is `<vehicle>.<fleet>.dkb`, the base station's `<base>.<fleet>.dkb`
(the names the shipped access control in deploy/zenoh/ matches); each certificate's
subjectAltNames are the addresses its host is reached at, which Zenoh checks on connect.
Keys are ECDSA P-256 in PKCS#8 PEM, written with mode 0600.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

DEFAULT_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1")
DEFAULT_BASE = "base"
CA_DAYS = 3650
LEAF_DAYS = 825
# where each host keeps its files (deploy/zenoh/*-tls.json5 name these paths)
HOST_DIR = "/etc/dkb/tls"
HOST_CA, HOST_CERT, HOST_KEY = "ca.pem", "host.pem", "host-key.pem"

_NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_DNS_RE = re.compile(r"(?=.{1,253}\Z)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                     r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")


class CertError(ValueError):
    """An argument that cannot make a certificate, or a file that may not be written."""


def common_name(name: str, fleet: str) -> str:
    """The certificate common name of host `name` in `fleet`: `name.fleet.dkb`."""
    return f"{name}.{fleet}.dkb"


def check_name(what: str, value: str) -> None:
    """CertError naming `what` unless `value` is a fleet, vehicle or base name for a CN."""
    if not _NAME_RE.fullmatch(value):
        raise CertError(f"{what}: {value!r} is not a name of 1-64 letters, digits, '_' or '-'")


def san_entry(host: str) -> x509.GeneralName:
    """A subjectAltName for `host`: an IP address if it is one, else a DNS name."""
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        pass
    if not _DNS_RE.fullmatch(host):
        raise CertError(f"host {host!r}: neither an IP address nor a DNS name")
    return x509.DNSName(host)


@dataclass(frozen=True, kw_only=True)
class Issued:
    """A key and its certificate."""

    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def make_ca(fleet: str, *, days: int = CA_DAYS) -> Issued:
    """A self-signed CA for `fleet` (signs certificates, nothing else)."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, "dkb"),
        x509.NameAttribute(NameOID.COMMON_NAME, f"dkb fleet {fleet} CA"),
    ])
    now = _now()
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=False, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .sign(key, hashes.SHA256())
    )
    return Issued(key=key, cert=cert)


def make_host(ca: Issued, cn: str, hosts: Sequence[str], *, days: int = LEAF_DAYS) -> Issued:
    """A certificate for `cn` signed by `ca`, for TLS servers and clients, valid for `hosts`."""
    if not hosts:
        raise CertError(f"{cn}: at least one host address is needed")
    sans = [san_entry(h) for h in hosts]
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    ca_ski = ca.cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "dkb"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]))
        .issuer_name(ca.cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                       critical=False)
        .sign(ca.key, hashes.SHA256())
    )
    return Issued(key=key, cert=cert)


# --------------------------------------------------------------------------- a deployment


@dataclass(frozen=True, kw_only=True)
class HostFiles:
    """One host's certificate and key in the output directory, and its names."""

    role: str  # "vehicle", "base station" or "router"
    name: str
    cn: str
    hosts: tuple[str, ...]
    cert: Path
    key: Path


@dataclass(frozen=True, kw_only=True)
class Deployment:
    """What `write_deployment` wrote: the CA and one certificate per host."""

    fleet: str
    ca_cert: Path
    ca_key: Path
    hosts: tuple[HostFiles, ...]

    def host(self, role: str) -> HostFiles:
        """The files of the host with `role`; KeyError if none was made."""
        for h in self.hosts:
            if h.role == role:
                return h
        raise KeyError(role)

    def files(self) -> list[Path]:
        """Every file `write_deployment` writes."""
        return [self.ca_cert, self.ca_key] + [p for h in self.hosts for p in (h.cert, h.key)]

    @property
    def vehicle(self) -> HostFiles:
        return self.host("vehicle")

    @property
    def base(self) -> HostFiles:
        return self.host("base station")


def with_loopback(hosts: Sequence[str]) -> tuple[str, ...]:
    """`hosts` after localhost and 127.0.0.1 (each host's own services connect on loopback)."""
    return tuple(dict.fromkeys((*DEFAULT_HOSTS, *hosts)))


def plan_deployment(
    out: Path, *, fleet: str, vehicle: str, base: str = DEFAULT_BASE,
    vehicle_hosts: Sequence[str] = (), base_hosts: Sequence[str] = (),
    router_hosts: Sequence[str] = (),
) -> Deployment:
    """The files a deployment gets in `out` (nothing written); CertError for bad arguments.

    Each certificate is valid for localhost, 127.0.0.1 and its `*_hosts` (the addresses the
    other side dials); `router_hosts` adds a central router's certificate.
    """
    check_name("fleet", fleet)
    check_name("vehicle", vehicle)
    check_name("base", base)
    if base == vehicle:
        raise CertError(f"base: {base!r} is also the vehicle's name; the two need their own")
    if "router" in (vehicle, base) and router_hosts:
        raise CertError("router: a vehicle or base named 'router' clashes with --router-host")
    for what, hosts in (("vehicle-host", vehicle_hosts), ("base-host", base_hosts),
                        ("router-host", router_hosts)):
        for h in hosts:
            try:
                san_entry(h)
            except CertError as e:
                raise CertError(f"{what}: {e}") from None
    roles = [("vehicle", vehicle, with_loopback(vehicle_hosts)),
             ("base station", base, with_loopback(base_hosts))]
    if router_hosts:
        roles.append(("router", "router", with_loopback(router_hosts)))
    return Deployment(
        fleet=fleet, ca_cert=out / "ca.pem", ca_key=out / "ca-key.pem",
        hosts=tuple(
            HostFiles(role=role, name=name, cn=common_name(name, fleet), hosts=hosts,
                      cert=out / f"{name}.pem", key=out / f"{name}-key.pem")
            for role, name, hosts in roles
        ),
    )


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _write(path: Path, data: bytes, mode: int, force: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    fd = os.open(path, flags, mode)
    try:
        os.fchmod(fd, mode)  # also when an existing file is overwritten, and whatever the umask
        os.write(fd, data)
    finally:
        os.close(fd)


def refuse_existing(paths: Sequence[Path]) -> None:
    """CertError naming every one of `paths` that exists."""
    existing = [p for p in paths if p.exists() or p.is_symlink()]
    if not existing:
        return
    dirs = {p.parent for p in existing}
    names = [p.name for p in existing] if len(dirs) == 1 else [str(p) for p in existing]
    where = f"{dirs.pop()}: " if len(dirs) == 1 else ""
    raise CertError(f"{where}{', '.join(names)} already exist{'s' if len(names) == 1 else ''} "
                    "(--force overwrites)")


def write_deployment(plan: Deployment, *, force: bool = False, days: int = LEAF_DAYS) -> None:
    """Make the CA and every host's certificate of `plan` and write them.

    CertError, before anything is written, if a file exists (unless `force`) or the
    directory cannot be made.
    """
    if days < 1:
        raise CertError(f"days: {days} must be at least 1")
    out = plan.ca_cert.parent
    if not force:
        refuse_existing(plan.files())
    try:
        out.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError as e:
        raise CertError(f"{out}: cannot create ({e.strerror or e})") from None
    ca = make_ca(plan.fleet, days=max(CA_DAYS, days))
    issued = [(h, make_host(ca, h.cn, h.hosts, days=days)) for h in plan.hosts]
    try:
        write_issued(ca, plan.ca_cert, plan.ca_key, force=force)
        for h, leaf in issued:
            write_issued(leaf, h.cert, h.key, force=force)
    except OSError as e:
        raise CertError(f"{e.filename}: cannot write ({e.strerror or e})") from None


def where_to_copy(plan: Deployment) -> list[str]:
    """Lines saying which file goes to which host and path."""
    lines = [f"fleet {plan.fleet}: CA {plan.ca_cert}"]
    for h in plan.hosts:
        lines.append(f"{h.role} {h.name} (CN {h.cn}, valid for {', '.join(h.hosts)}):")
        for src, dst, note in ((plan.ca_cert, HOST_CA, ""), (h.cert, HOST_CERT, ""),
                               (h.key, HOST_KEY, "  (mode 0600, owner dkb)")):
            lines.append(f"  {src} -> {HOST_DIR}/{dst}{note}")
    lines.append(f"{plan.ca_key} stays here, offline: it signs new certificates; "
                 "no host needs it.")
    return lines


def load_ca(plan: Deployment) -> Issued:
    """The CA that `write_deployment` wrote for `plan` (to sign more certificates)."""
    key = serialization.load_pem_private_key(plan.ca_key.read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertError(f"{plan.ca_key}: not an EC private key")
    return Issued(key=key, cert=x509.load_pem_x509_certificate(plan.ca_cert.read_bytes()))


def write_issued(issued: Issued, cert: Path, key: Path, *, force: bool = False) -> None:
    """Write a certificate (0644) and its key (0600); FileExistsError unless `force`."""
    _write(key, _key_pem(issued.key), 0o600, force)
    _write(cert, issued.cert.public_bytes(serialization.Encoding.PEM), 0o644, force)
