"""`dkb certs` and services.certs: names, subjectAltNames, the CA's signature, file modes,
no overwriting; the rendered and shipped secure router configs."""

from __future__ import annotations

import ipaddress
import json
import os
import stat
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.certs import CertError, Deployment, plan_deployment, write_deployment
from services.cli import main
from services.secure import (
    BASE_ROUTER,
    CENTRAL_ROUTER,
    VEHICLE_ROUTER,
    access_control,
    render_router_config,
    secure_sessions,
)


def cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def cn(c: x509.Certificate) -> str:
    return str(c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def sans(c: x509.Certificate) -> set[str]:
    ext = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return {*ext.get_values_for_type(x509.DNSName),
            *(str(ip) for ip in ext.get_values_for_type(x509.IPAddress))}


@pytest.fixture
def plan(tmp_path: Path) -> Deployment:
    p = plan_deployment(tmp_path / "certs", fleet="lab", vehicle="uav1", base="gs",
                        vehicle_hosts=["192.168.1.20", "uav1.local"])
    write_deployment(p)
    return p


def test_common_names_and_subject_alt_names(plan: Deployment) -> None:
    """CN V.F.dkb and NAME.F.dkb; SANs: loopback always, plus the given hosts (IPs as IPs)."""
    v, b = cert(plan.vehicle.cert), cert(plan.base.cert)
    assert (cn(v), cn(b)) == ("uav1.lab.dkb", "gs.lab.dkb")
    assert sans(v) == {"localhost", "127.0.0.1", "192.168.1.20", "uav1.local"}
    assert sans(b) == {"localhost", "127.0.0.1"}
    ips = v.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("192.168.1.20") in ips.get_values_for_type(x509.IPAddress)


def test_signed_by_the_ca(plan: Deployment, tmp_path: Path) -> None:
    """Each host certificate is issued by the CA (signature checked), is no CA itself and
    serves as TLS server and client; another CA did not sign it."""
    ca = cert(plan.ca_cert)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for h in plan.hosts:
        c = cert(h.cert)
        c.verify_directly_issued_by(ca)  # raises if the signature does not verify
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
    other = plan_deployment(tmp_path / "other", fleet="lab", vehicle="uav1")
    write_deployment(other)
    with pytest.raises(InvalidSignature):
        cert(plan.vehicle.cert).verify_directly_issued_by(cert(other.ca_cert))


def test_key_files_are_private(tmp_path: Path) -> None:
    """Keys are 0600 and certificates 0644 whatever the umask, also when --force rewrites."""
    p = plan_deployment(tmp_path / "c", fleet="f", vehicle="v")
    old = os.umask(0)
    try:
        write_deployment(p)
        p.vehicle.key.chmod(0o644)
        write_deployment(p, force=True)
    finally:
        os.umask(old)
    for h in p.hosts:
        assert stat.S_IMODE(h.key.stat().st_mode) == 0o600
        assert stat.S_IMODE(h.cert.stat().st_mode) == 0o644
    assert stat.S_IMODE(p.ca_key.stat().st_mode) == 0o600


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    """An existing file is named and nothing is written; --force overwrites."""
    p = plan_deployment(tmp_path / "c", fleet="f", vehicle="v")
    p.ca_cert.parent.mkdir()
    p.vehicle.key.write_text("keep me")
    with pytest.raises(CertError, match=r"c: v-key\.pem already exists \(--force overwrites\)"):
        write_deployment(p)
    assert p.vehicle.key.read_text() == "keep me"
    assert not p.ca_cert.exists() and not p.base.cert.exists()
    write_deployment(p, force=True)
    assert p.vehicle.key.read_text().startswith("-----BEGIN PRIVATE KEY-----")


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"fleet": "la.b"}, "fleet: 'la.b' is not a name"),
    ({"vehicle": ""}, "vehicle: '' is not a name"),
    ({"base": "v"}, "base: 'v' is also the vehicle's name"),
    ({"vehicle_hosts": ["bad host"]}, "vehicle-host: host 'bad host': neither"),
    ({"base_hosts": ["-x.example"]}, "base-host: host '-x.example'"),
])
def test_bad_arguments(tmp_path: Path, kwargs: dict[str, Any], message: str) -> None:
    """Each bad argument is refused with its name."""
    args: dict[str, Any] = {"fleet": "f", "vehicle": "v", **kwargs}
    with pytest.raises(CertError, match="^" + message.replace("(", r"\(")):
        plan_deployment(tmp_path, **args)


# --------------------------------------------------------------------------- the command


def test_command_prints_what_goes_where(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`dkb certs` writes the files and says which goes to which host and path."""
    out = tmp_path / "c"
    assert main(["certs", "--out", str(out), "--fleet", "lab", "--vehicle", "v1",
                 "--vehicle-host", "192.168.1.20"]) == 0
    text = capsys.readouterr().out
    assert f"{out}/v1-key.pem -> /etc/dkb/tls/host-key.pem" in text
    assert f"{out}/base.pem -> /etc/dkb/tls/host.pem" in text
    assert f"{out}/ca.pem -> /etc/dkb/tls/ca.pem" in text
    assert f"{out}/vehicle-router.json5 -> /etc/dkb/zenoh-router.json5 on the vehicle" in text
    assert "ca-key.pem stays here" in text
    assert sans(cert(out / "v1.pem")) >= {"192.168.1.20"}


@pytest.mark.parametrize(("argv", "message"), [
    (["--fleet", "f", "--vehicle", "v"], "dkb certs: the following arguments are required: --out"),
    (["--out", "D", "--fleet", "f.g", "--vehicle", "v"], "dkb certs: fleet: 'f.g' is not"),
    (["--out", "D", "--fleet", "f", "--vehicle", "v", "--days", "0"],
     "dkb certs: days: 0 must be at least 1"),
])
def test_command_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                               argv: list[str], message: str) -> None:
    """A bad argument: one line on stderr, exit 2, nothing written."""
    argv = [str(tmp_path / "D") if a == "D" else a for a in argv]
    try:
        code = main(["certs", *argv])
    except SystemExit as e:
        code = int(e.code or 0)
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith(message) and err.count("\n") == 1, err
    assert not (tmp_path / "D").exists()


def test_command_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A second run into the same directory is refused with exit 2, --force overwrites."""
    argv = ["certs", "--out", str(tmp_path), "--fleet", "f", "--vehicle", "v"]
    assert main(argv) == 0
    before = (tmp_path / "v.pem").read_bytes()
    assert main(argv) == 2
    assert "already exist" in capsys.readouterr().err
    assert (tmp_path / "v.pem").read_bytes() == before
    assert main([*argv, "--force"]) == 0
    assert (tmp_path / "v.pem").read_bytes() != before


# --------------------------------------------------------------------------- secure configs

SECURE = [VEHICLE_ROUTER, BASE_ROUTER, CENTRAL_ROUTER]


def _get(conf: zenoh.Config, k: str) -> Any:
    return json.loads(conf.get_json(k))


@pytest.mark.parametrize("path", SECURE, ids=lambda p: p.name)
def test_secure_configs_listen_only_on_tls(path: Path) -> None:
    """No plain-TCP (or any non-TLS) endpoint, mutual TLS on, access control deny by default."""
    conf = zenoh.Config.from_file(str(path))
    for k in ("listen/endpoints", "connect/endpoints"):
        for ep in _get(conf, k) or []:
            assert ep.startswith("tls/"), f"{path.name}: {ep}"
    assert _get(conf, "transport/link/tls/enable_mtls") is True
    acl = _get(conf, "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert _get(conf, "scouting/gossip/enabled") is False


def _allowed(acl: dict[str, Any], cert_cn: str, message: str, flow: str) -> set[str]:
    """The keys a certificate name may send (ingress) or be sent (egress) as `message`."""
    subjects = {s["id"] for s in acl["subjects"] if cert_cn in (s.get("cert_common_names") or [])}
    rules = {r["id"]: r for r in acl["rules"]}
    keys: set[str] = set()
    for p in acl["policies"]:
        if subjects & set(p["subjects"]):
            for rid in p["rules"]:
                r = rules[rid]
                if message in r["messages"] and flow in r["flows"]:
                    assert r["permission"] == "allow"
                    keys.update(r["key_exprs"])
    return keys


# (file, certificate name) -> the keys it may put; None: that name has no subject there
PUTS: dict[tuple[str, str], set[str] | None] = {
    ("vehicle-router-tls.json5", "v1.lab.dkb"): {"state", "scan/**"},
    ("vehicle-router-tls.json5", "base.lab.dkb"): {"cmd/velocity"},
    ("base-router-tls.json5", "v1.lab.dkb"): {"state", "scan/**"},
    ("base-router-tls.json5", "base.lab.dkb"): {"cmd/velocity", "boundary", "haptic"},
    ("router.json5", "v1.lab.dkb"): {"state", "scan/**"},
    ("router.json5", "base.lab.dkb"): {"cmd/velocity", "boundary", "haptic"},
}


@pytest.mark.parametrize(("where", "expected"), list(PUTS.items()), ids=lambda x: str(x))
def test_each_identity_puts_only_its_keys(where: tuple[str, str], expected: set[str]) -> None:
    """The vehicle puts state and scans, never cmd/velocity; the base station its set points
    (and, locally, the boundary and haptic state)."""
    name, cert_cn = where
    acl = _get(zenoh.Config.from_file(str(VEHICLE_ROUTER.parent / name)), "access_control")
    keys = _allowed(acl, cert_cn, "put", "ingress")
    assert keys == {f"dkb/lab/v1/{k}" for k in expected}


CLOCK_STATUS = {"dkb/lab/v1/clock", "dkb/lab/v1/dkb_params", "dkb/lab/v1/status/**"}


@pytest.mark.parametrize("path", SECURE, ids=lambda p: p.name)
def test_vehicle_serves_clock_and_base_queries_it(path: Path) -> None:
    """The base station queries only clock, dkb_params and status; the vehicle answers them, queries
    nothing of the base and is sent the set points."""
    acl = _get(zenoh.Config.from_file(str(path)), "access_control")
    assert _allowed(acl, "base.lab.dkb", "query", "ingress") == CLOCK_STATUS
    if path == VEHICLE_ROUTER:  # its own services, on loopback: `dkb status` only
        assert _allowed(acl, "v1.lab.dkb", "query", "ingress") == {"dkb/lab/v1/status/**"}
    else:
        assert _allowed(acl, "v1.lab.dkb", "query", "ingress") == set()
        assert _allowed(acl, "v1.lab.dkb", "reply", "ingress") == CLOCK_STATUS
        assert _allowed(acl, "v1.lab.dkb", "put", "egress") == {"dkb/lab/v1/cmd/velocity"}


def test_render_for_other_names(tmp_path: Path) -> None:
    """A rendered config carries only the given names' keys and certificate names; with
    `sim` the simulators' keys are added to the local puts; Zenoh loads it."""
    for template in SECURE:
        out = render_router_config(template, tmp_path / f"{template.stem}.json", fleet="f2",
                                   vehicle="uav7", base="gs")
        conf = zenoh.Config.from_file(str(out))
        text = json.dumps(_get(conf, "access_control"))
        assert "lab" not in text and "v1" not in text, template.name
        assert "dkb/f2/uav7/state" in text and "uav7.f2.dkb" in text and "gs.f2.dkb" in text
    acl = access_control(VEHICLE_ROUTER, fleet="f2", vehicle="uav7", base="gs", sim=True)
    assert "dkb/f2/uav7/sim/truth" in _allowed(acl, "uav7.f2.dkb", "put", "ingress")
    acl = access_control(BASE_ROUTER, fleet="f2", vehicle="uav7", base="gs", sim=True)
    assert "dkb/f2/uav7/sim/eyes" in _allowed(acl, "gs.f2.dkb", "put", "ingress")


def test_secure_sessions_tables(plan: Deployment, tmp_path: Path) -> None:
    """The four [session] tables of a secure flight: routers on the rendered files, clients of
    their own side's router, every one with its side's certificate."""
    s = secure_sessions(plan, tmp_path, vehicle_local="tls/127.0.0.1:7001",
                        vehicle_wifi="tls/127.0.0.1:7002", base_local="tls/127.0.0.1:7003",
                        base_dial="tls/localhost:7004")
    assert s.vehicle_router["listen"] == ["tls/127.0.0.1:7001", "tls/127.0.0.1:7002"]
    assert s.base_router["connect"] == ["tls/localhost:7004"]
    assert s.vehicle_client["connect"] == ["tls/127.0.0.1:7001"]
    assert s.base_client["connect"] == ["tls/127.0.0.1:7003"]
    assert s.vehicle_client["tls"]["certificate"] == str(plan.vehicle.cert)
    assert s.base_router["tls"]["private_key"] == str(plan.base.key)
    acl = _get(zenoh.Config.from_file(s.vehicle_router["zenoh_config_file"]), "access_control")
    assert "dkb/lab/uav1/sim/truth" in _allowed(acl, "uav1.lab.dkb", "put", "ingress")
    with pytest.raises(ValueError, match="base_dial: 'tcp/x:1' is not a tls/HOST:PORT"):
        secure_sessions(plan, tmp_path, vehicle_local="tls/a:1", vehicle_wifi="tls/a:2",
                        base_local="tls/a:3", base_dial="tcp/x:1")
