"""The shipped secure Zenoh configs (deploy/zenoh/*-tls.json5, router.json5) for any fleet,
vehicle and base station, and the `[session]` tables of a flight over mutual TLS.

The shipped files name fleet "lab", vehicle "v1" and base "base"; `render_router_config`
writes one with other names (its access control's keys and certificate names replaced, the
rest as shipped), and `secure_sessions` gives the two routers and their clients of a
two-router flight on loopback or in network namespaces.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from dkb_common.wire.topology import SIM_EYES, SIM_TRUTH, Topic, key, vehicle_pattern
from services.certs import Deployment, common_name

ZENOH_DIR = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
VEHICLE_ROUTER = ZENOH_DIR / "vehicle-router-tls.json5"
BASE_ROUTER = ZENOH_DIR / "base-router-tls.json5"
CENTRAL_ROUTER = ZENOH_DIR / "router.json5"
CLIENT = ZENOH_DIR / "client-tls.json5"

SHIPPED_FLEET, SHIPPED_VEHICLE, SHIPPED_BASE = "lab", "v1", "base"
# the rules that get the simulators' keys with `sim=True`: who puts them on which side
SIM_PUTS: dict[str, Topic[Any]] = {"onboard-puts": SIM_TRUTH, "station-puts": SIM_EYES}


class SecureConfigError(ValueError):
    """A shipped config that does not have the shape this module rewrites."""


def _keys_of(fleet: str, vehicle: str) -> str:
    """The start of every key of one vehicle, `dkb/<fleet>/<vehicle>/`."""
    return vehicle_pattern(fleet, vehicle).removesuffix("**")


def _rename(text: str, fleet: str, vehicle: str, base: str) -> str:
    prefix = _keys_of(SHIPPED_FLEET, SHIPPED_VEHICLE)
    if text.startswith(prefix):
        return _keys_of(fleet, vehicle) + text[len(prefix):]
    names = {common_name(SHIPPED_VEHICLE, SHIPPED_FLEET): common_name(vehicle, fleet),
             common_name(SHIPPED_BASE, SHIPPED_FLEET): common_name(base, fleet)}
    return names.get(text, text)


def access_control(template: Path, *, fleet: str, vehicle: str, base: str,
                   sim: bool = False) -> dict[str, Any]:
    """The access control of a shipped file with its names replaced (and the simulators'
    keys added to the local services' puts with `sim`)."""
    acl: dict[str, Any] = json.loads(
        zenoh.Config.from_file(str(template)).get_json("access_control"))
    for rule in acl["rules"]:
        rule["key_exprs"] = [_rename(k, fleet, vehicle, base) for k in rule["key_exprs"]]
    for subject in acl["subjects"]:
        if subject.get("cert_common_names"):
            subject["cert_common_names"] = [_rename(n, fleet, vehicle, base)
                                            for n in subject["cert_common_names"]]
    if sim:
        rules = {r["id"]: r for r in acl["rules"]}
        added = [rid for rid in SIM_PUTS if rid in rules]
        if not added:
            raise SecureConfigError(f"{template}: none of the rules {sorted(SIM_PUTS)}")
        for rid in added:
            rules[rid]["key_exprs"].append(key(SIM_PUTS[rid], fleet, vehicle))
    leftover = [k for r in acl["rules"] for k in r["key_exprs"]
                if not k.startswith(_keys_of(fleet, vehicle))]
    if leftover:
        raise SecureConfigError(f"{template}: keys outside dkb/<fleet>/<vehicle>/: {leftover}")
    return acl


def render_router_config(template: Path, out: Path, *, fleet: str, vehicle: str,
                         base: str = SHIPPED_BASE, sim: bool = False) -> Path:
    """Write the shipped router config `template` for these names to `out`; `out`.

    Without `sim`: the shipped JSON5 text, comments and all, with its keys and certificate
    names replaced (for a person to read and edit), checked to give the same access control
    as the parsed file with the names replaced. With `sim`: JSON, the simulators' keys added.
    """
    acl = access_control(template, fleet=fleet, vehicle=vehicle, base=base, sim=sim)
    if not sim:
        text = template.read_text()
        for old, new in ((f'"{_keys_of(SHIPPED_FLEET, SHIPPED_VEHICLE)}',
                          f'"{_keys_of(fleet, vehicle)}'),
                         (f'"{common_name(SHIPPED_VEHICLE, SHIPPED_FLEET)}"',
                          f'"{common_name(vehicle, fleet)}"'),
                         (f'"{common_name(SHIPPED_BASE, SHIPPED_FLEET)}"',
                          f'"{common_name(base, fleet)}"')):
            text = text.replace(old, new)
        got = json.loads(zenoh.Config.from_json5(text).get_json("access_control"))
        if got != acl:
            raise SecureConfigError(f"{template}: names not replaced the same way in its text")
        out.write_text(text)
        return out
    conf = zenoh.Config.from_file(str(template))
    conf.insert_json5("access_control", json.dumps(acl))
    out.write_text(str(conf) + "\n")
    return out


def tls_table(plan: Deployment, role: str) -> dict[str, str]:
    """`[session.tls]` of the host with `role` ("vehicle", "base station", "router")."""
    h = plan.host(role)
    return {"root_ca_certificate": str(plan.ca_cert), "certificate": str(h.cert),
            "private_key": str(h.key)}


@dataclass(frozen=True, kw_only=True)
class SecureSessions:
    """The `[session]` tables (as for TOML) of a two-router flight over mutual TLS."""

    vehicle_router: dict[str, Any]
    base_router: dict[str, Any]
    vehicle_client: dict[str, Any]  # every vehicle-side service (and tool)
    base_client: dict[str, Any]  # every base-side service (and tool)


def secure_sessions(
    plan: Deployment, out_dir: Path, *, vehicle_local: str, vehicle_wifi: str, base_local: str,
    base_dial: str, sim: bool = True,
) -> SecureSessions:
    """The sessions of a flight over the shipped two-router configs with mutual TLS.

    `plan`: the certificates (`services.certs`, written); the vehicle certificate's hosts
    must hold the host of `base_dial`. Endpoints "tls/HOST:PORT": `vehicle_local` and
    `base_local` each router's loopback listener (its side's clients connect there),
    `vehicle_wifi` the vehicle router's listener for the base station, `base_dial` what the
    base router connects to (the link emulator, or `vehicle_wifi` itself). The routers'
    rendered configs go to `out_dir`; `sim` lets the simulators' keys through locally.
    """
    for name, ep in (("vehicle_local", vehicle_local), ("vehicle_wifi", vehicle_wifi),
                     ("base_local", base_local), ("base_dial", base_dial)):
        if not ep.startswith("tls/"):
            raise ValueError(f"{name}: {ep!r} is not a tls/HOST:PORT endpoint")
    fleet, vehicle, base = plan.fleet, plan.vehicle.name, plan.base.name
    vfile = render_router_config(VEHICLE_ROUTER, out_dir / "vehicle-router.json", fleet=fleet,
                                 vehicle=vehicle, base=base, sim=sim)
    bfile = render_router_config(BASE_ROUTER, out_dir / "base-router.json", fleet=fleet,
                                 vehicle=vehicle, base=base, sim=sim)
    vtls, btls = tls_table(plan, "vehicle"), tls_table(plan, "base station")

    def client(ep: str, tls: dict[str, str]) -> dict[str, Any]:
        return {"mode": "client", "connect": [ep], "multicast_scouting": False, "tls": tls}

    return SecureSessions(
        vehicle_router={"mode": "router", "zenoh_config_file": str(vfile),
                        "listen": [vehicle_local, vehicle_wifi], "tls": vtls},
        base_router={"mode": "router", "zenoh_config_file": str(bfile),
                     "listen": [base_local], "connect": [base_dial], "tls": btls},
        vehicle_client=client(vehicle_local, vtls),
        base_client=client(base_local, btls),
    )
