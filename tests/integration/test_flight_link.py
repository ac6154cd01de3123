"""Flights over an emulated link: each side on its own Zenoh router, meeting only through
link_sim. During an outage nothing of either side reaches the other (Zenoh opens no path
around the link); once it ends, the sides find each other again and fly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import pytest
import zenoh

from dkb_common.wire.status import ExecutorStats, LinkSimStats
from dkb_common.wire.topology import PREFIX, parse_key
from services.flight import Flight, FlightConfig
from services.netns import netns_unavailable_reason
from services.sim_cli import report
from tests.conftest import TIMEOUT_S

pytestmark = pytest.mark.integration

OUTAGE_S = 25.0  # from the link's start: the whole start-up and the first seconds of flight
VEHICLE_ORIGIN = {"scan", "state", "sim/truth"}  # published on the vehicle side
BASE_ORIGIN = {"cmd/velocity", "boundary", "haptic", "sim/eyes"}  # published on the base side
LOCAL_SAMPLES = 100  # of each side's own traffic: both sides are up and busy


class SideWatch:
    """Counts the samples of every key one side's router delivers, per topic name."""

    def __init__(self, session: zenoh.Session, fleet: str, own: str, other: set[str]) -> None:
        self.counts: Counter[str] = Counter()
        self.cond = threading.Condition()
        self._own, self._other = own, other
        self.sub = session.declare_subscriber(f"{PREFIX}/{fleet}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        name = parse_key(str(sample.key_expr)).topic.name
        with self.cond:
            self.counts[name] += 1
            self.cond.notify_all()

    def crossed(self) -> int:
        with self.cond:
            return sum(n for t, n in self.counts.items() if t in self._other)

    def wait(self, what: str, pred: object, timeout_s: float) -> None:
        with self.cond:
            if not self.cond.wait_for(pred, timeout=timeout_s):  # type: ignore[arg-type]
                raise AssertionError(f"{what} within {timeout_s} s: {dict(self.counts)}")


def _link(flight: Flight) -> LinkSimStats:
    got = flight.link_stats(timeout_s=2.0)
    assert got is not None, "link_sim did not answer"
    return got[1]


def test_during_an_outage_nothing_crosses_and_after_it_the_sides_meet(tmp_path: Path) -> None:
    """With the link down no sample of any key, no liveliness token and no clock reply of one
    side reaches the other; when it comes back the set points reach the vehicle."""
    cfg = FlightConfig(scenario="B", out_dir=tmp_path, duration_s=60.0, link="ideal",
                       link_set=(f"outages.scheduled=[[0.0, {OUTAGE_S}]]",))
    with Flight(cfg) as flight:
        flight.start()  # each side waits only for its own services: it starts in the outage
        veh = SideWatch(flight.session_of("vehicle_sim"), cfg.fleet, "vehicle", BASE_ORIGIN)
        base = SideWatch(flight.session_of("joystick"), cfg.fleet, "base", VEHICLE_ORIGIN)
        veh.wait("vehicle state on the vehicle side",
                 lambda: veh.counts["state"] >= LOCAL_SAMPLES, TIMEOUT_S)
        base.wait("haptic state on the base side",
                  lambda: base.counts["haptic"] >= LOCAL_SAMPLES, TIMEOUT_S)
        tokens = [str(r.ok.key_expr) for r in flight.session_of("joystick").liveliness().get(
            f"{PREFIX}/{cfg.fleet}/{cfg.vehicle}/svc/*", timeout=2.0) if r.ok is not None]
        link = _link(flight)
        assert link.elapsed_s < OUTAGE_S, "the outage ended before the check: a slow start-up"
        assert veh.crossed() == 0, dict(veh.counts)
        assert base.crossed() == 0, dict(base.counts)
        assert not any(t.endswith(("/velocity_executor", "/sensor_publisher", "/vehicle_sim",
                                   "/laser_sim", "/router_vehicle")) for t in tokens), tokens
        assert link.uplink.bytes_out == 0 and link.downlink.bytes_out == 0, link
        executor = flight.status("velocity_executor")
        assert executor is not None and isinstance(executor.stats, ExecutorStats)
        assert executor.stats.setpoints_accepted == 0
        assert executor.stats.holding
        # after the outage: the base router dials through again and set points arrive
        veh.wait("set points at the vehicle after the outage",
                 lambda: veh.counts["cmd/velocity"] >= LOCAL_SAMPLES, OUTAGE_S + TIMEOUT_S)
        base.wait("vehicle state at the base after the outage",
                  lambda: base.counts["state"] >= LOCAL_SAMPLES, TIMEOUT_S)
        veh.sub.undeclare()
        base.sub.undeclare()


NETNS_REASON = netns_unavailable_reason()
VEHICLE_PROCS = ("router_vehicle", "vehicle_sim", "laser_sim", "velocity_executor",
                 "sensor_publisher")
BASE_PROCS = ("router_base", "link_sim", "boundary", "joystick", "haptic_sim")
needs_netns = pytest.mark.skipif(NETNS_REASON is not None, reason=str(NETNS_REASON))


def _net_ns(pid: int) -> str:
    return os.readlink(f"/proc/{pid}/ns/net")


@needs_netns
def test_netns_flight_runs_each_side_in_its_own_namespace(tmp_path: Path) -> None:
    """--hosts netns: the vehicle side and the base side run in two namespaces (neither the
    host's), set points cross the veth through the emulator, and every namespace is gone
    after the flight."""
    cfg = FlightConfig(scenario="B", out_dir=tmp_path, duration_s=8.0, link="ideal",
                       hosts="netns")
    with Flight(cfg) as flight:
        assert flight.netns is not None
        names = flight.netns.namespace("vehicle"), flight.netns.namespace("base")
        flight.start()
        procs = flight.launcher.procs
        own = _net_ns(os.getpid())
        vehicle_ns = {_net_ns(procs[n].pid) for n in VEHICLE_PROCS}
        base_ns = {_net_ns(procs[n].pid) for n in BASE_PROCS}
        assert len(vehicle_ns) == 1 and len(base_ns) == 1, (vehicle_ns, base_ns)
        assert own not in vehicle_ns | base_ns and vehicle_ns != base_ns
        result = flight.fly_started()
    assert not result.lost, result.lost
    rep = report(result)
    assert rep["collisions"] == 0 and rep["hosts"] == "netns"
    assert rep["link"]["setpoint_age_at_vehicle"]["n"] > 100  # set points reached the vehicle
    assert rep["link"]["rtt"]["n"] > 5
    left = set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True,
                              check=True).stdout.split())
    assert not set(names) & left, left
    assert all(not p.alive() for p in procs.values())


@needs_netns
def test_sigterm_of_dkb_sim_removes_its_namespaces(tmp_path: Path) -> None:
    """SIGTERM to `dkb sim --hosts netns` ends the flight as Ctrl-C does: it exits 130 and
    leaves no namespace and no process behind."""
    before = set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True,
                                check=True).stdout.split())
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "sim", "--hosts", "netns", "--duration", "60",
         "--out", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # the start line: the namespaces exist from here
        assert "network namespace" in line, line
        # the flight is up once the recorder, which joins both sides, has written samples
        record, ticker = tmp_path / "record.msgpack", threading.Event()
        for _ in range(int(TIMEOUT_S * 20)):
            if record.exists() and record.stat().st_size > 10_000:
                break
            ticker.wait(0.1)
        else:
            raise AssertionError("no flight recorded within the timeout")
        proc.send_signal(signal.SIGTERM)
        got, _ = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, got
    after = set(subprocess.run(["ip", "netns", "list"], capture_output=True, text=True,
                               check=True).stdout.split())
    assert {n for n in after - before if n.startswith("dkb-")} == set(), after


def test_secure_flight_the_paired_base_flies(tmp_path: Path) -> None:
    """--secure: both routers on mutual TLS with the shipped access control, the link through
    the emulator; the paired base station's set points reach the vehicle and it flies."""
    cfg = FlightConfig(scenario="B", out_dir=tmp_path, duration_s=8.0, link="ideal", secure=True)
    with Flight(cfg) as flight:
        result = flight.fly()
        sessions = [c["session"] for c in flight.configs.values()]
    assert not result.lost, result.lost
    rep = report(result)
    assert rep["secure"] is True and rep["collisions"] == 0
    assert rep["setpoints_at_vehicle"]["accepted"] > 100, rep["setpoints_at_vehicle"]
    assert rep["link"]["rtt"]["n"] > 5  # the clock queries cross too
    # every session of the flight is on TLS: no plain TCP endpoint anywhere
    endpoints = [ep for s in sessions for ep in (*s.get("listen", ()), *s.get("connect", ()))]
    assert endpoints and all(ep.startswith("tls/") for ep in endpoints), endpoints
    assert (tmp_path / "certs" / "ca.pem").is_file()
