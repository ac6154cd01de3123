"""`[session.tls]`: loading, Zenoh's TLS keys it sets, and files named when missing."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from dkb_common.config import (
    ConfigError,
    ServiceConfig,
    SessionConfig,
    TlsConfig,
    config_from_dict,
)
from services.runtime import SessionError, zenoh_config


@pytest.fixture
def files(tmp_path: Path) -> dict[str, str]:
    out = {}
    for name in ("root_ca_certificate", "certificate", "private_key"):
        p = tmp_path / f"{name}.pem"
        p.write_text("-----BEGIN CERTIFICATE-----\n")  # only existence is checked here
        out[name] = str(p)
    return out


def tls_get(conf: Any, k: str) -> Any:
    return json.loads(conf.get_json(f"transport/link/tls/{k}"))


def test_tls_table_sets_mutual_tls(files: dict[str, str]) -> None:
    """The one certificate and key serve listening and connecting; mTLS and name checks on."""
    s = config_from_dict(SessionConfig, {"mode": "client", "connect": ["tls/localhost:7446"],
                                         "tls": files})
    conf = zenoh_config(s)
    assert tls_get(conf, "root_ca_certificate") == files["root_ca_certificate"]
    for side in ("listen", "connect"):
        assert tls_get(conf, f"{side}_certificate") == files["certificate"]
        assert tls_get(conf, f"{side}_private_key") == files["private_key"]
    assert tls_get(conf, "enable_mtls") is True
    assert tls_get(conf, "verify_name_on_connect") is True


def test_tls_table_over_a_zenoh_file(files: dict[str, str]) -> None:
    """The table replaces the paths a shipped secure config names (/etc/dkb/tls/...)."""
    shipped = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "base-router-tls.json5"
    s = SessionConfig(zenoh_config_file=str(shipped), tls=TlsConfig(**files))
    conf = zenoh_config(s)
    assert tls_get(conf, "connect_certificate") == files["certificate"]
    assert json.loads(conf.get_json("access_control/enabled")) is True


@pytest.mark.parametrize("missing", ["root_ca_certificate", "certificate", "private_key"])
def test_missing_file_is_named(files: dict[str, str], tmp_path: Path, missing: str) -> None:
    """A TLS file that does not exist: SessionError naming the key and the path."""
    gone = str(tmp_path / "gone.pem")
    s = SessionConfig(mode="client", connect=("tls/localhost:1",),
                      tls=TlsConfig(**{**files, missing: gone}))
    with pytest.raises(SessionError, match=f"^session.tls.{missing}: {gone}: no such file$"):
        zenoh_config(s)


def test_missing_file_of_a_zenoh_file_is_named() -> None:
    """Without the table, the Zenoh file's own TLS paths are checked, naming file and key."""
    shipped = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "client-tls.json5"
    with pytest.raises(SessionError, match=(
            rf"^session.zenoh_config_file: {shipped}: transport/link/tls/root_ca_certificate: "
            r"/etc/dkb/tls/ca.pem: no such file$")):
        zenoh_config(SessionConfig(zenoh_config_file=str(shipped)))


@pytest.mark.parametrize(("session", "message"), [
    ({"mode": "client", "connect": ["tls/h:1"]},
     "session.tls: 'tls/h:1' needs [session.tls] (CA, certificate, key)"),
    ({"tls": {"root_ca_certificate": "a", "certificate": " ", "private_key": "c"}},
     "session.tls.certificate: empty path"),
    ({"tls": {"root_ca_certificate": "a", "certificate": "b"}},
     "session.tls.private_key: missing key"),
    ({"tls": {"root_ca_certificate": "a", "certificate": "b", "private_key": "c", "ca": "d"}},
     "session.tls.ca: unknown key"),
])
def test_bad_tls_table(session: dict[str, Any], message: str) -> None:
    """A bad [session.tls] names the key."""
    data = {"identity": {"fleet": "f", "vehicle": "v", "name": "n"}, "session": session}
    with pytest.raises(ConfigError) as e:
        config_from_dict(ServiceConfig, data, where="f.toml")
    assert str(e.value).startswith(f"f.toml: {message}"), str(e.value)
