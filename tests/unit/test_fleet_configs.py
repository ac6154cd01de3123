"""The configs of a fleet over an emulated link: which process connects where.

A two-vehicle fleet over `wifi-good`: each vehicle's onboard services are clients of its own
router, its base services of the one base router, which dials each vehicle's relay only; the
simulators are clients of the world router, which connects nowhere; no process of one vehicle
has an endpoint of another's router; multicast scouting is off in every session as Zenoh
reads it. No process is started.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from dkb_common.config import ServiceConfig, SessionConfig, config_from_dict
from services.cli import main
from services.fleet import (
    BASE_HOST,
    FLEET_REALTIME,
    SIMULATORS,
    FleetConfig,
    fleet_configs,
    port_kinds,
    vehicle_flight,
)
from services.flight import FlightConfig
from services.runtime import zenoh_config

SOCK = Path("/tmp/dkb-fleet-test")


def _configs(link_transport: str = "tcp", link_set: tuple[str, ...] = ()
             ) -> tuple[FleetConfig, dict[str, int], dict[str, dict[str, Any]]]:
    cfg = FleetConfig(scenario="swap", flight=FlightConfig(
        link="wifi-good", link_set=link_set, link_transport=link_transport))  # type: ignore[arg-type]
    scenario = cfg.load()
    names = tuple(v.name for v in scenario.vehicles)
    kinds = port_kinds(names, linked=True, udp=link_transport == "tcp+udp")
    ports = {k: 20000 + i for i, k in enumerate(kinds)}  # distinct, never bound here
    return cfg, ports, fleet_configs(cfg, scenario, ports, SOCK)


def _endpoints(session: dict[str, Any]) -> tuple[list[str], list[str]]:
    return list(session.get("connect", [])), list(session.get("listen", []))


def _port(endpoint: str) -> int | None:
    m = re.search(r":(\d+)(\?|$)", endpoint)
    return None if m is None else int(m.group(1))


def test_two_vehicles_over_a_link_have_the_processes_of_a_real_fleet() -> None:
    """The world router, one base router, and per vehicle its router, its relay and its four
    services; each identity names its vehicle (the base router: "base")."""
    _, _, configs = _configs()
    per_vehicle = {"router_vehicle", "link_sim", "velocity_executor", "sensor_publisher",
                   "boundary", "joystick"}
    assert set(configs) == {"router", BASE_HOST, *SIMULATORS,
                            *(f"{v}.{s}" for v in ("v1", "v2") for s in per_vehicle)}
    for name, c in configs.items():
        vehicle = name.split(".")[0] if "." in name else None
        expected = vehicle or {"router": "world", BASE_HOST: "base"}.get(name, "world")
        assert c["identity"]["vehicle"] == expected, name


def test_each_process_connects_to_its_own_router_only() -> None:
    """Onboard services dial their vehicle's router, base services the base router, the
    simulators the world router; each relay is a client of the base router, relays to its
    own vehicle's WiFi listener and is what the base router dials; the world router and the
    vehicle routers dial nothing."""
    _, ports, configs = _configs()
    client = {name: [_port(e) for e in _endpoints(c["session"])[0]]
              for name, c in configs.items()}
    for v in ("v1", "v2"):
        for s in ("velocity_executor", "sensor_publisher"):
            assert client[f"{v}.{s}"] == [ports[f"router_vehicle.{v}"]], (v, s)
        for s in ("boundary", "joystick", "link_sim"):
            assert client[f"{v}.{s}"] == [ports["router_base"]], (v, s)
        relay = configs[f"{v}.link_sim"]
        assert relay["target"] == f"127.0.0.1:{ports[f'router_vehicle_wifi.{v}']}"
        assert relay["listen"] == f"127.0.0.1:{ports[f'link.{v}']}"
        assert client[f"{v}.router_vehicle"] == []
        listen = _endpoints(configs[f"{v}.router_vehicle"]["session"])[1]
        assert f"tcp/127.0.0.1:{ports[f'router_vehicle_wifi.{v}']}" in listen
        assert f"unixsock-stream/{SOCK / v / 'vehicle.sock'}" in listen
    for s in SIMULATORS:
        assert client[s] == [ports["router"]], s
    assert client["router"] == []
    assert sorted(client[BASE_HOST]) == sorted(ports[f"link.{v}"] for v in ("v1", "v2"))


def test_no_process_of_one_vehicle_reaches_another_vehicles_router() -> None:
    """Every endpoint of v1's processes (and of its relay's target) is one of v1's or the
    base's, never one of v2's, and the other way round; nothing but the simulators reaches
    the world router."""
    _, ports, configs = _configs(link_transport="tcp+udp")
    own = {v: {p for k, p in ports.items() if k.endswith(f".{v}")} for v in ("v1", "v2")}
    for v, other in (("v1", "v2"), ("v2", "v1")):
        for name, c in configs.items():
            if not name.startswith(f"{v}."):
                continue
            connect, listen = _endpoints(c["session"])
            used = {_port(e) for e in (*connect, *listen)}
            used |= {_port(c[k]) for k in ("target", "listen") if isinstance(c.get(k), str)}
            assert not used & own[other], (name, used & own[other])
            assert ports["router"] not in used, name
    assert {"v1.link_sim_udp", "v2.link_sim_udp"} <= set(configs)


def test_multicast_scouting_is_off_in_every_session() -> None:
    """Every process's session, as Zenoh reads it (a router's shipped JSON5 file with the
    fleet's endpoints on top), has multicast scouting off; the routers also gossip nothing."""
    _, _, configs = _configs(link_transport="tcp+udp")
    for name, c in configs.items():
        conf = zenoh_config(config_from_dict(SessionConfig, c["session"], name))
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, name
        if "router" in name and "zenoh_config_file" in c["session"]:
            assert json.loads(conf.get_json("scouting/gossip/enabled")) is False, name


def test_each_link_has_its_own_seed_and_vehicle() -> None:
    """Each relay flies the same profile with its own seed (the profile's + the vehicle's
    index, also on top of --link-set seed=...), under its vehicle's identity, and each
    vehicle's FlightConfig (what its report reads) has that same profile and seed."""
    for link_set, seed0 in (((), 1), (("seed=7", "uplink.delay_ms=2.0"), 7)):
        cfg, _, configs = _configs(link_set=link_set)
        scenario = cfg.load()
        for i, v in enumerate(("v1", "v2")):
            relay = configs[f"{v}.link_sim"]
            assert relay["identity"] == {"fleet": "swap", "vehicle": v, "name": "link_sim"}
            assert relay["link"]["seed"] == seed0 + i
            assert Path(relay["profile"]).name == "wifi-good.toml"
            profile = vehicle_flight(cfg, scenario, v).link_profile()
            assert profile is not None and profile.seed == seed0 + i
            if link_set:
                assert relay["link"]["uplink"]["delay_ms"] == 2.0
                assert profile.uplink.delay_ms == 2.0


def test_without_a_link_every_process_is_a_client_of_the_one_router() -> None:
    """No link: one router, no relays, every session dials it (as before links)."""
    cfg = FleetConfig(scenario="swap")
    scenario = cfg.load()
    kinds = port_kinds(("v1", "v2"))
    ports = {k: 21000 + i for i, k in enumerate(kinds)}
    configs = fleet_configs(cfg, scenario, ports)
    assert not any("link_sim" in n or "router_" in n for n in configs)
    for name, c in configs.items():
        if name != "router":
            assert c["session"]["connect"] == [f"tcp/127.0.0.1:{ports['router']}"], name


def test_a_fleets_device_loops_keep_the_longer_gil_switch_interval() -> None:
    """Every process with a device loop (each joystick, the devices' host) takes the fleet's
    GIL switch interval as its config reads it; the others keep the default."""
    cfg = FleetConfig(scenario="swap")
    scenario = cfg.load()
    ports = {k: 22000 + i for i, k in enumerate(port_kinds(("v1", "v2")))}
    configs = fleet_configs(cfg, scenario, ports)
    fast = sorted(n for n in configs if n.endswith("joystick") or n == "haptic_sim")
    assert fast == ["haptic_sim", "v1.joystick", "v2.joystick"]
    for name, c in configs.items():
        if name == "router":
            continue
        table = {"identity": {"fleet": "f", "vehicle": "v", "name": "x"},
                 **({"realtime": c["realtime"]} if "realtime" in c else {})}
        rt = config_from_dict(ServiceConfig, table, name).realtime
        expected = FLEET_REALTIME["gil_switch_us"] if name in fast else 50.0
        assert rt.gil_switch_us == expected, name


@pytest.mark.parametrize(("flight", "needle"), [
    ({"link": "ideal", "secure": True}, "secure: not supported with a fleet yet"),
    ({"link": "ideal", "hosts": "netns"}, "hosts: 'netns' not supported with a fleet yet"),
    ({"link": "no-such-profile"}, "link: no profile 'no-such-profile'"),
])
def test_what_a_fleet_does_not_fly_is_refused_naming_it(flight: dict[str, Any],
                                                        needle: str) -> None:
    """Mutual TLS and network namespaces are refused for a fleet, naming the key; a missing
    profile names the profile."""
    with pytest.raises(ValueError, match=re.escape(needle)):
        FleetConfig(scenario="swap", flight=FlightConfig(**flight))


@pytest.mark.parametrize(("argv", "needle"), [
    (["--hosts", "netns"], "--hosts is not supported with --fleet yet"),
    (["--secure"], "--secure is not supported with --fleet yet"),
    (["--head-on"], "--head-on is not for --fleet"),
    (["--link", "no-such-profile"], "--link: no profile 'no-such-profile'"),
])
def test_dkb_sim_fleet_refuses_what_it_does_not_fly(argv: list[str], needle: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """`dkb sim --fleet` with --hosts netns, --secure or --head-on, or an unknown --link, is
    a usage error naming the flag; nothing starts."""
    assert main(["sim", "--fleet", "swap", *argv]) == 2
    assert needle in capsys.readouterr().err
