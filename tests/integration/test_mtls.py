"""Mutual TLS and access control with the shipped secure configs (deploy/zenoh/*-tls.json5 and
router.json5), each router a `dkb run zenoh_router` process on loopback.

The routers load the shipped files as they are; only the endpoints and the certificate paths
come from the test's `[session]` (certificates made here with services.certs). Clients are
Zenoh sessions in the test process. What must not arrive is checked against a barrier: once a
probe has shown the path open, the same subscriber gets every one of ROUNDS allowed samples,
each sent after a forbidden one.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from dkb_common.config import SessionConfig, TlsConfig
from dkb_common.wire.topology import CLOCK, CMD_VELOCITY, SCAN, STATE, STATUS, SVC, key
from services.certs import (
    Deployment,
    load_ca,
    make_host,
    plan_deployment,
    write_deployment,
    write_issued,
)
from services.launch import Launcher, free_port
from services.runtime import zenoh_config
from services.secure import BASE_ROUTER, CENTRAL_ROUTER, VEHICLE_ROUTER
from tests.conftest import QUERY_TIMEOUT_S, TIMEOUT_S, check_alive, wait_for

pytestmark = pytest.mark.integration

FLEET, VEHICLE = "lab", "v1"  # the names the shipped files carry
ROUNDS = 20
REFUSED_TIMEOUT_MS = 2000  # how long a refused client keeps trying before open() fails

CMD = key(CMD_VELOCITY, FLEET, VEHICLE)
STATE_KEY = key(STATE, FLEET, VEHICLE)
SCAN_KEY = key(SCAN, FLEET, VEHICLE, sensor="laser0")
CLOCK_KEY = key(CLOCK, FLEET, VEHICLE)


@dataclass(frozen=True)
class Certs:
    plan: Deployment
    other_ca: Deployment  # the same names, from another CA
    stranger: tuple[Path, Path]  # (cert, key) of the right CA with an unknown name

    def tls(self, role: str) -> TlsConfig:
        h = self.plan.host(role)
        return TlsConfig(root_ca_certificate=str(self.plan.ca_cert), certificate=str(h.cert),
                         private_key=str(h.key))


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    root = tmp_path_factory.mktemp("certs")
    plan = plan_deployment(root / "fleet", fleet=FLEET, vehicle=VEHICLE,
                           router_hosts=["localhost"])
    write_deployment(plan)
    other = plan_deployment(root / "other", fleet=FLEET, vehicle=VEHICLE)
    write_deployment(other)
    stranger = (root / "fleet" / "mallory.pem", root / "fleet" / "mallory-key.pem")
    write_issued(make_host(load_ca(plan), f"mallory.{FLEET}.dkb", ["localhost"]), *stranger)
    return Certs(plan=plan, other_ca=other, stranger=stranger)


def client(endpoint: str, tls: TlsConfig | None, *, root_ca: str | None = None,
           timeout_ms: int = int(TIMEOUT_S * 1000)) -> zenoh.Session:
    """A client session; open() waits for its router up to `timeout_ms`, then raises."""
    if tls is not None:
        conf = zenoh_config(SessionConfig(mode="client", connect=(endpoint,),
                                          multicast_scouting=False, tls=tls))
    else:  # built by hand: SessionConfig refuses a tls/ endpoint without [session.tls]
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if root_ca is not None:  # trusts the router, shows no certificate
            conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(root_ca))
    conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    conf.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(conf)


def stranger_tls(c: Certs) -> TlsConfig:
    return TlsConfig(root_ca_certificate=str(c.plan.ca_cert), certificate=str(c.stranger[0]),
                     private_key=str(c.stranger[1]))


def other_ca_tls(c: Certs) -> TlsConfig:
    """The other CA's base certificate, trusting the fleet's CA (the router refuses it)."""
    h = c.other_ca.base
    return TlsConfig(root_ca_certificate=str(c.plan.ca_cert), certificate=str(h.cert),
                     private_key=str(h.key))


@dataclass
class Inbox:
    """Payloads received on one key, with a condition to wait on."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    payloads: list[bytes] = field(default_factory=list)

    def on_sample(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.payloads.append(sample.payload.to_bytes())
            self.cond.notify_all()

    def count(self, prefix: bytes) -> int:
        with self.cond:
            return sum(p.startswith(prefix) for p in self.payloads)


def subscribe(session: zenoh.Session, k: str, keep: list[Any]) -> Inbox:
    inbox = Inbox()
    keep.append(session.declare_subscriber(k, inbox.on_sample))
    return inbox


def wait_seen(inbox: Inbox, prefix: bytes, n: int, what: str, check: Any = None) -> None:
    wait_for(inbox.cond, lambda: inbox.count(prefix) >= n, what, check=check)


def wait_path(sender: zenoh.Session, k: str, inbox: Inbox, what: str, check: Any) -> None:
    """Until a probe put by `sender` reaches `inbox`: the subscription is known all the way
    (a sample put before that may be dropped on the way, allowed or not)."""
    deadline = time.monotonic() + TIMEOUT_S
    with inbox.cond:
        while inbox.count(b"probe") == 0:
            if time.monotonic() > deadline:
                raise AssertionError(f"{what}: no probe arrived within {TIMEOUT_S} s")
            check()
            sender.put(k, b"probe")
            inbox.cond.wait(timeout=0.1)  # wakes on the sample; else probes again


def answered(session: zenoh.Session, k: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(k, timeout=QUERY_TIMEOUT_S)
            if r.ok is not None]


@dataclass
class Side:
    """A vehicle router and a base router as deployed, and one client of each."""

    launcher: Launcher
    vehicle_local: str
    vehicle_wifi: str
    base_local: str
    executor: zenoh.Session  # a vehicle-side service (the vehicle's certificate, loopback)
    station: zenoh.Session  # a base-side service (the base's certificate)
    clock_queries: list[bytes]
    keep: list[Any]

    def check(self) -> None:
        check_alive(self.launcher)


def router_config(name: str, session: dict[str, Any]) -> dict[str, Any]:
    return {"identity": {"fleet": FLEET, "vehicle": VEHICLE, "name": name},
            "session": {"mode": "router", "lease_ms": 2000, **session}}


def tls_table(t: TlsConfig) -> dict[str, str]:
    return {"root_ca_certificate": t.root_ca_certificate, "certificate": t.certificate,
            "private_key": t.private_key}


@pytest.fixture(scope="module")
def side(certs: Certs, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Side]:
    vl, vw, bl = (f"tls/127.0.0.1:{free_port()}" for _ in range(3))
    with Launcher(tmp_path_factory.mktemp("run")) as launcher:
        launcher.start("zenoh_router", router_config("router_vehicle", {
            "zenoh_config_file": str(VEHICLE_ROUTER), "listen": [vl, vw],
            "tls": tls_table(certs.tls("vehicle"))}), name="router_vehicle")
        launcher.start("zenoh_router", router_config("router_base", {
            "zenoh_config_file": str(BASE_ROUTER), "listen": [bl],
            "connect": [vw.replace("127.0.0.1", "localhost")],
            "tls": tls_table(certs.tls("base station"))}), name="router_base")
        keep: list[Any] = []
        queries: list[bytes] = []
        executor = client(vl.replace("127.0.0.1", "localhost"), certs.tls("vehicle"))
        station = client(bl, certs.tls("base station"))

        def on_clock(q: zenoh.Query) -> None:
            queries.append(bytes(q.payload.to_bytes()) if q.payload is not None else b"")
            q.reply(q.key_expr, b"tick")

        keep.append(executor.declare_queryable(CLOCK_KEY, on_clock))
        keep.append(executor.liveliness().declare_token(key(SVC, FLEET, VEHICLE,
                                                            service="velocity_executor")))
        s = Side(launcher=launcher, vehicle_local=vl, vehicle_wifi=vw, base_local=bl,
                 executor=executor, station=station, clock_queries=queries, keep=keep)
        # the two routers are linked once the executor's token reaches the base side
        tokens = Inbox()
        keep.append(station.liveliness().declare_subscriber(
            key(SVC, FLEET, VEHICLE, service="velocity_executor"), tokens.on_sample,
            history=True))
        wait_for(tokens.cond, lambda: bool(tokens.payloads),
                 "the executor's token at the base station", check=s.check)
        try:
            yield s
        finally:
            keep.clear()
            executor.close()  # type: ignore[no-untyped-call]
            station.close()  # type: ignore[no-untyped-call]


# --------------------------------------------------------------------------- who may connect


@pytest.mark.parametrize("listener", ["vehicle_local", "vehicle_wifi", "base_local"])
def test_no_certificate_cannot_connect(certs: Certs, side: Side, listener: str) -> None:
    """A client that shows no certificate (trusting the CA), or speaks plain TCP, gets no
    session with either router."""
    ep = getattr(side, listener).replace("127.0.0.1", "localhost")
    with pytest.raises(zenoh.ZError):
        client(ep, None, root_ca=str(certs.plan.ca_cert), timeout_ms=REFUSED_TIMEOUT_MS)
    with pytest.raises(zenoh.ZError):
        client(ep.replace("tls/localhost", "tcp/127.0.0.1"), None,
               timeout_ms=REFUSED_TIMEOUT_MS)
    side.check()


@pytest.mark.parametrize("listener", ["vehicle_local", "vehicle_wifi", "base_local"])
def test_certificate_of_another_ca_is_refused(certs: Certs, side: Side, listener: str) -> None:
    """A certificate with the right name from another CA is refused; the fleet's opens."""
    ep = getattr(side, listener).replace("127.0.0.1", "localhost")
    with pytest.raises(zenoh.ZError):
        client(ep, other_ca_tls(certs), timeout_ms=REFUSED_TIMEOUT_MS)
    role = "base station" if listener != "vehicle_local" else "vehicle"
    client(ep, certs.tls(role)).close()  # type: ignore[no-untyped-call]
    side.check()


# --------------------------------------------------------------------------- what may pass


def test_unknown_name_reaches_nobody(certs: Certs, side: Side) -> None:
    """A certificate of the fleet's CA with an unknown name connects, but nothing it puts
    reaches a subscriber on either side, its queries get no answer and it receives nothing."""
    keep: list[Any] = []
    cmd_in = subscribe(side.executor, CMD, keep)
    state_in = subscribe(side.station, STATE_KEY, keep)
    scan_in = subscribe(side.station, SCAN_KEY, keep)
    wait_path(side.station, CMD, cmd_in, "set points", side.check)
    wait_path(side.executor, STATE_KEY, state_in, "state", side.check)
    wait_path(side.executor, SCAN_KEY, scan_in, "scans", side.check)
    n_queries = len(side.clock_queries)
    for listener in ("vehicle_wifi", "vehicle_local", "base_local"):
        ep = getattr(side, listener).replace("127.0.0.1", "localhost")
        with client(ep, stranger_tls(certs)) as mallory:
            heard = subscribe(mallory, STATE_KEY, keep)
            assert answered(mallory, CLOCK_KEY) == [], listener
            for i in range(ROUNDS):
                for k in (CMD, STATE_KEY, SCAN_KEY):
                    mallory.put(k, b"mallory %d" % i)
                side.station.put(CMD, b"base %s %d" % (listener.encode(), i))
                side.executor.put(STATE_KEY, b"vehicle %s %d" % (listener.encode(), i))
            wait_seen(cmd_in, b"base " + listener.encode(), ROUNDS, "the base's set points",
                      check=side.check)
            wait_seen(state_in, b"vehicle " + listener.encode(), ROUNDS,
                      "the vehicle's state", check=side.check)
            assert heard.count(b"vehicle") == 0, f"{listener}: the stranger received state"
    for inbox in (cmd_in, state_in, scan_in):
        assert inbox.count(b"mallory") == 0
    assert len(side.clock_queries) == n_queries  # no query of the stranger reached the clock


def test_vehicle_certificate_cannot_command(certs: Certs, side: Side) -> None:
    """cmd/velocity put with the vehicle's own certificate, on either listener of the vehicle
    router, never reaches the vehicle side; the base's set points sent after it do."""
    keep: list[Any] = []
    cmd_in = subscribe(side.executor, CMD, keep)
    wait_path(side.station, CMD, cmd_in, "set points", side.check)
    for listener in ("vehicle_local", "vehicle_wifi"):
        ep = getattr(side, listener).replace("127.0.0.1", "localhost")
        with client(ep, certs.tls("vehicle")) as rogue:
            for i in range(ROUNDS):
                rogue.put(CMD, b"rogue %d" % i)
                side.station.put(CMD, b"base %s %d" % (listener.encode(), i))
            wait_seen(cmd_in, b"base " + listener.encode(), ROUNDS, "the base's set points",
                      check=side.check)
    assert cmd_in.count(b"rogue") == 0


def test_paired_base_commands_and_syncs(side: Side) -> None:
    """The paired base's set points reach the vehicle side, its clock query is answered, and
    the vehicle's state and scans reach it."""
    keep: list[Any] = []
    cmd_in = subscribe(side.executor, CMD, keep)
    state_in = subscribe(side.station, STATE_KEY, keep)
    scan_in = subscribe(side.station, SCAN_KEY, keep)
    wait_path(side.station, CMD, cmd_in, "set points", side.check)
    wait_path(side.executor, STATE_KEY, state_in, "state", side.check)
    wait_path(side.executor, SCAN_KEY, scan_in, "scans", side.check)
    for i in range(ROUNDS):
        side.station.put(CMD, b"paired %d" % i)
        side.executor.put(STATE_KEY, b"paired %d" % i)
        side.executor.put(SCAN_KEY, b"paired %d" % i)
    for inbox, what in ((cmd_in, "set points"), (state_in, "state"), (scan_in, "scans")):
        wait_seen(inbox, b"paired", ROUNDS, what, check=side.check)
    assert answered(side.station, CLOCK_KEY) == [b"tick"]


def test_dkb_status_through_both_routers(certs: Certs, side: Side, tmp_path: Path) -> None:
    """`dkb status` at the base station (its client config with [session.tls]) lists the
    vehicle's router, answered across the TLS link."""
    cfg = tmp_path / "status.toml"
    t = certs.tls("base station")
    cfg.write_text(
        f'[identity]\nfleet = "{FLEET}"\nvehicle = "{VEHICLE}"\nname = "tool"\n'
        f'[session]\nmode = "client"\nconnect = ["{side.base_local}"]\n'
        f"multicast_scouting = false\n"
        f'[session.tls]\nroot_ca_certificate = "{t.root_ca_certificate}"\n'
        f'certificate = "{t.certificate}"\nprivate_key = "{t.private_key}"\n')
    out = subprocess.run([sys.executable, "-m", "services.cli", "status", "--config", str(cfg),
                          "--json"], capture_output=True, text=True, timeout=TIMEOUT_S)
    assert out.returncode == 0, out.stderr
    services = json.loads(out.stdout)["services"]
    assert {"router_vehicle", "router_base", "velocity_executor"} <= set(services), out.stdout
    # the vehicle router's status answered across the link: it has the base router
    assert services["router_vehicle"]["stats"]["routers"] == 1, out.stdout


# --------------------------------------------------------------------------- central router


def test_central_router_keeps_each_identity_to_its_keys(certs: Certs, tmp_path: Path) -> None:
    """deploy/zenoh/router.json5: the vehicle's certificate cannot put cmd/velocity, the
    base's can and its clock query is answered, an unknown name reaches nobody, and there
    is no plain-TCP listener."""
    ep = f"tls/localhost:{free_port()}"
    with Launcher(tmp_path / "run") as launcher:
        launcher.start("zenoh_router", router_config("router", {
            "zenoh_config_file": str(CENTRAL_ROUTER), "listen": [ep.replace("localhost",
                                                                            "127.0.0.1")],
            "tls": tls_table(certs.tls("router"))}))

        def check() -> None:
            check_alive(launcher)

        keep: list[Any] = []
        with client(ep, certs.tls("vehicle")) as executor, \
                client(ep, certs.tls("vehicle")) as rogue, \
                client(ep, certs.tls("base station")) as station, \
                client(ep, stranger_tls(certs)) as mallory:
            keep.append(executor.declare_queryable(CLOCK_KEY,
                                                   lambda q: q.reply(q.key_expr, b"tick")))
            cmd_in = subscribe(executor, CMD, keep)
            state_in = subscribe(station, STATE_KEY, keep)
            wait_path(station, CMD, cmd_in, "set points", check)
            wait_path(executor, STATE_KEY, state_in, "state", check)
            for i in range(ROUNDS):
                rogue.put(CMD, b"rogue %d" % i)
                mallory.put(CMD, b"mallory %d" % i)
                mallory.put(STATE_KEY, b"mallory %d" % i)
                station.put(CMD, b"base %d" % i)
                executor.put(STATE_KEY, b"vehicle %d" % i)
            wait_seen(cmd_in, b"base", ROUNDS, "the base's set points", check=check)
            wait_seen(state_in, b"vehicle", ROUNDS, "the vehicle's state", check=check)
            assert cmd_in.count(b"rogue") == 0 and cmd_in.count(b"mallory") == 0
            assert state_in.count(b"mallory") == 0
            assert answered(station, CLOCK_KEY) == [b"tick"]
            assert answered(mallory, CLOCK_KEY) == []
            # the router routes as soon as its session is open, its status queryable comes
            # once its service has started: wait for it
            wait_for(threading.Condition(),
                     lambda: answered(station, key(STATUS, FLEET, VEHICLE, service="router")) != [],
                     "the router's status reply to the base", check=check)
        with pytest.raises(zenoh.ZError):
            client(ep.replace("tls/localhost", "tcp/127.0.0.1"), None,
                   timeout_ms=REFUSED_TIMEOUT_MS)
        check()
