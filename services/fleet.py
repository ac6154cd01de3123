"""A simulated fleet: many vehicles in one shared world, each with its own real stack.

    zenoh_router (one, on loopback; multicast scouting off)
    vehicle_sim, laser_sim, haptic_sim   one process each, hosting every vehicle ("world")
    per vehicle v1..vN: velocity_executor, sensor_publisher, boundary, joystick

Over an emulated link (`FleetConfig.flight.link`) the routers are those of a real fleet:
each vehicle's own router (its onboard services its clients), one base router (every
vehicle's boundary and joystick its clients) that dials each vehicle's link_sim, which relays
to that vehicle's router; the simulators are clients of a router of their own ("world") that
nothing links to the others: they reach the stacks over MAVLink, SCIP and the device protocol
only, and the pilots watch `sim/truth` there. The fleet process joins every router with a
client session of its own (the world router over TCP, the others over Unix sockets), so it
opens no path around a link.

Every vehicle is an obstacle to every other in the simulators (its laser, its sonar, the
ground-truth clearance), so the boundary acts between vehicles as between walls. The fleet
process is a client of the router: it records each vehicle's keys into that vehicle's own
record (`OUT/<vehicle>/record.msgpack`, what one vehicle's flight records), keeps every
vehicle's newest ground truth, drives the pilots (`sim/pilot`) and ends every process it
started, also on Ctrl-C. A scenario is a file (deploy/fleets/*.toml, dkb_common/sim/
fleet_scenario.py): the world, each vehicle's start and pilot.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
import shutil
import tempfile
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zenoh

from dkb_common.flight_record import RecordWriter
from dkb_common.sim.fleet_scenario import FleetScenario, FleetVehicle, load_fleet_scenario
from dkb_common.sim.link_report import HoldTimeline
from dkb_common.sim.world import load_world
from dkb_common.wire.messages import (
    DecodeError,
    PilotCommand,
    PilotCommandReply,
    ServiceStatus,
    SimTruth,
    VehicleState,
    VelocitySetpoint,
    decode,
    encode,
)
from dkb_common.wire.status import HapticSimStats, LinkSimStats
from dkb_common.wire.topology import (
    BOUNDARY,
    CLOCK,
    CMD_VELOCITY,
    HAPTIC,
    SCAN,
    SIM_PILOT,
    SIM_TRUTH,
    STATE,
    STATUS,
    fleet_pattern,
    is_chunk,
    key,
    key_pattern,
)
from services.common.clock import MONOTONIC, Clock
from services.common.lifecycle import Worker
from services.flight import (
    DEPLOY_DIR,
    MAX_DURATION_S,
    FlightConfig,
    FlightResult,
    HoldWatch,
    LinkLayout,
    LostService,
    RttTally,
    _services,
    final_statuses,
    flight_over,
    link_configs,
    losses_in_flight,
    probe_rtt,
)
from services.launch import Launcher, free_ports, wait_alive

log = logging.getLogger("dkb.fleet")

FLEETS_DIR = DEPLOY_DIR / "fleets"
WORLD_HOST = "world"  # the simulators' own identity: they host every vehicle
SIMULATORS = ("vehicle_sim", "laser_sim", "haptic_sim")
# a fleet keeps every core busy: the GIL's switch interval at 200 us, not a base station's
# 50 us, in the processes with a device loop (crossing: 100-132 holds per vehicle at 200 us,
# 130-209 at 50 us, in two runs each; docs/benchmarks.md)
FLEET_REALTIME = {"gil_switch_us": 200.0}
ONBOARD = ("velocity_executor", "sensor_publisher")
BASE_SERVICES = ("boundary", "joystick")
VEHICLE_SERVICES = (*ONBOARD, *BASE_SERVICES)
PER_VEHICLE = (*SIMULATORS, *VEHICLE_SERVICES)  # what answers under each vehicle's keys
BASE_HOST = "router_base"  # over a link: the base station's router (identity vehicle "base")
LINK_RELAYS = ("link_sim", "link_sim_udp")  # per vehicle over a link: TCP, and UDP with tcp+udp
POLL_S = 0.5


def scenario_path(name_or_path: str) -> Path:
    """A shipped fleet scenario's file (deploy/fleets/NAME.toml), or a path to one."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in name_or_path:
        return p
    return FLEETS_DIR / f"{name_or_path}.toml"


def shipped_scenarios() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in FLEETS_DIR.glob("*.toml")))


@dataclass(frozen=True, kw_only=True)
class FleetConfig:
    """One simulated fleet flight. `flight` carries what every vehicle shares (d_sf, v_max,
    the vehicle model, the switches); its scenario, world and vehicle fields are not used."""

    scenario: str = "crossing"  # a deploy/fleets name or a scenario file
    vehicles: int | None = None  # the scenario's own count if None (where it allows one)
    fleet: str | None = None  # the key's fleet chunk; default the scenario's name
    out_dir: Path = Path("out/fleet")
    duration_s: float | None = None  # None: until every pilot is done, or the time limit
    joystick_hz: float = 1000.0  # each joystick's device loop (bench: 250)
    seed: int = 0  # every noise source of the simulators
    startup_timeout_s: float = 60.0
    flight: FlightConfig = field(default_factory=FlightConfig)

    def __post_init__(self) -> None:
        if self.duration_s is not None and not (0 < self.duration_s <= MAX_DURATION_S):
            raise ValueError(f"duration_s: must be in (0, {MAX_DURATION_S:g}], got "
                             f"{self.duration_s!r}")
        if not (math.isfinite(self.joystick_hz) and 100.0 <= self.joystick_hz <= 10_000.0):
            raise ValueError(f"joystick_hz: {self.joystick_hz!r} not in [100, 10000]")
        if self.fleet is not None and not is_chunk(self.fleet):
            raise ValueError(f"fleet: {self.fleet!r} is not a valid key chunk")
        if self.flight.secure:
            raise ValueError("secure: not supported with a fleet yet (mutual TLS needs a "
                             "certificate set per vehicle)")
        if self.flight.hosts != "local":
            raise ValueError(f"hosts: {self.flight.hosts!r} not supported with a fleet yet "
                             f"(a fleet's hosts are local)")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {self.seed!r}")

    def load(self) -> FleetScenario:
        """The scenario (ValueError naming the file and what is wrong)."""
        path = scenario_path(self.scenario)
        if not path.is_file():
            raise ValueError(f"fleet: no scenario {self.scenario!r} (no file {path}; known: "
                             f"{', '.join(shipped_scenarios())})")
        return load_fleet_scenario(path, vehicles=self.vehicles)

    def fleet_name(self, scenario: FleetScenario) -> str:
        return self.fleet or scenario.name

    @property
    def linked(self) -> bool:
        """Whether every vehicle flies over its own emulated link."""
        return self.flight.link is not None


AD_HOC_SPACING_M = 1.4  # between the starts of an ad-hoc fleet: apart by more than 2 d_sf
AD_HOC_LIMIT_S = 600.0
HOVER: dict[str, Any] = {"pilot": "constant", "pilot_params": {"force_n": [0.0, 0.0, 0.0]}}


def place_vehicles(world_ref: str, n: int, *, d_sf_m: float,
                   spacing_m: float = AD_HOC_SPACING_M) -> list[tuple[float, float, float]]:
    """n start positions at the world's start altitude: the world's start first, then the
    nearest free points of a 0.1 m grid at least d_sf_m + 0.2 m from every obstacle and
    spacing_m from each other; ValueError if the world has no room for n."""
    if n < 1:
        raise ValueError(f"vehicles: expected >= 1, got {n}")
    w = load_world(world_ref)
    start = np.asarray(w.start_position_m, dtype=np.float64)
    xs = np.arange(w.bounds_min_m[0] + 0.05, w.bounds_max_m[0], 0.1)
    ys = np.arange(w.bounds_min_m[1] + 0.05, w.bounds_max_m[1], 0.1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, start[2])], axis=1)
    pts = pts[w.clearances(pts) >= d_sf_m + 0.2]
    pts = pts[np.argsort(np.linalg.norm(pts - start, axis=1), kind="stable")]
    chosen = [start] if w.clearance(start) >= d_sf_m else []
    for p in pts:
        if len(chosen) >= n:
            break
        if all(np.linalg.norm(p - c) >= spacing_m for c in chosen):
            chosen.append(p)
    if len(chosen) < n:
        raise ValueError(f"vehicles: world {world_ref!r} has room for {len(chosen)} vehicles "
                         f"{spacing_m:g} m apart, not {n}")
    return [(round(float(p[0]), 3), round(float(p[1]), 3), round(float(p[2]), 3))
            for p in chosen[:n]]


def ad_hoc_scenario(*, world: str, vehicles: int,
                    pilots: str | Sequence[Mapping[str, Any]] = "hover",
                    d_sf_m: float = 0.6) -> FleetScenario:
    """A fleet made in code (the `dkb_fleet` fixture): n vehicles placed in the world, each
    with a pilot: "hover" (lets go until told: push, goto), "course" (the world's course),
    or one {"pilot": KIND, "pilot_params": {...}} per vehicle."""
    starts = place_vehicles(world, vehicles, d_sf_m=d_sf_m)
    if isinstance(pilots, str):
        if pilots not in ("hover", "course"):
            raise ValueError(f"pilots: expected hover, course or a list, got {pilots!r}")
        one: dict[str, Any] = (dict(HOVER) if pilots == "hover" else
                               {"pilot": "waypoint_course", "pilot_params": {}})
        each = [one] * vehicles
    else:
        each = [dict(p) for p in pilots]
        if len(each) != vehicles:
            raise ValueError(f"pilots: {len(each)} given for {vehicles} vehicles")
    yaw = math.degrees(load_world(world).start_yaw_rad)
    return FleetScenario(
        name="adhoc", description=f"{vehicles} vehicles in world {world}", world=world,
        time_limit_s=AD_HOC_LIMIT_S,
        vehicles=tuple(FleetVehicle(name=f"v{i + 1}", start_position_m=p, start_yaw_deg=yaw,
                                    pilot=str(pl.get("pilot", "constant")),
                                    pilot_params=dict(pl.get("pilot_params", {})))
                       for i, (p, pl) in enumerate(zip(starts, each, strict=True))))


def process_name(vehicle: str, service: str) -> str:
    """A vehicle's own process in the launcher: `v1.joystick`."""
    return f"{vehicle}.{service}"


# a vehicle's link ports (keys of flight.link_configs' ports), suffixed `.<vehicle>` here
LINK_PORTS = {"router_vehicle": "tcp", "router_vehicle_wifi": "tcp", "link": "tcp"}
LINK_PORTS_UDP = {"router_vehicle_wifi_udp": "udp", "link_udp": "udp"}


def port_kinds(names: tuple[str, ...], *, linked: bool = False,
               udp: bool = False) -> dict[str, str]:
    """Every port a fleet needs: "router" (the world's, or the one router without a link),
    each vehicle's simulated devices and, over a link, its router and relays."""
    kinds = {"router": "tcp"}
    if linked:
        kinds["router_base"] = "tcp"
    for v in names:
        kinds |= {f"mavlink.{v}": "udp", f"scip.{v}": "tcp", f"haptic.{v}": "udp"}
        if linked:
            kinds |= {f"{k}.{v}": t for k, t in
                      (LINK_PORTS | (LINK_PORTS_UDP if udp else {})).items()}
    return kinds


def _ports(names: tuple[str, ...], *, linked: bool = False,
           udp: bool = False) -> dict[str, int]:
    return free_ports(port_kinds(names, linked=linked, udp=udp))


def vehicle_flight(cfg: FleetConfig, scenario: FleetScenario, vehicle: str) -> FlightConfig:
    """The FlightConfig of one vehicle of the fleet (its report reads it); over a link, the
    profile with the vehicle's own seed (the profile's + the vehicle's index)."""
    fc = dataclasses.replace(cfg.flight, fleet=cfg.fleet_name(scenario), vehicle=vehicle,
                             world=scenario.world, out_dir=cfg.out_dir / vehicle,
                             duration_s=cfg.duration_s)
    profile = cfg.flight.link_profile()
    if profile is None:
        return fc
    index = [v.name for v in scenario.vehicles].index(vehicle)
    return dataclasses.replace(fc, link_set=(*fc.link_set, f"seed={profile.seed + index}"))


def vehicle_link_ports(ports: Mapping[str, int], vehicle: str) -> dict[str, int]:
    """One vehicle's ports under the names flight.link_configs reads."""
    out = {k: ports[f"{k}.{vehicle}"] for k in (*LINK_PORTS, *LINK_PORTS_UDP)
           if f"{k}.{vehicle}" in ports}
    return {**out, "router_base": ports["router_base"]}


def sock_layout(sock_dir: Path, vehicle: str) -> LinkLayout:
    """Where the fleet process joins a vehicle's router (SOCK/<vehicle>/vehicle.sock)."""
    return LinkLayout(sock_dir=sock_dir / vehicle)


def base_sock(sock_dir: Path) -> str:
    """Where the fleet process joins the base router."""
    return LinkLayout(sock_dir=sock_dir).sock("base")


def fleet_configs(cfg: FleetConfig, scenario: FleetScenario, ports: Mapping[str, int],
                  sock_dir: Path = Path("/tmp")) -> dict[str, dict[str, Any]]:
    """Every process's config: the router, the three world hosts, each vehicle's services;
    over a link also each vehicle's router and relay and the base router (the Unix sockets
    the fleet process joins them on in `sock_dir`)."""
    load_world(scenario.world)  # a bad world stops here, before any process starts
    fleet = cfg.fleet_name(scenario)
    router = ports["router"]

    def session(port: int = router) -> dict[str, Any]:
        return {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"],
                "multicast_scouting": False}

    def service_session(name: str, vehicle: str) -> dict[str, Any]:
        """Without a link every process is a client of the one router; over one, an onboard
        service of its vehicle's router, a base service of the base router."""
        if not cfg.linked or name in SIMULATORS:
            return session()
        if name in ONBOARD:
            return session(ports[f"router_vehicle.{vehicle}"])
        return session(ports["router_base"])

    out: dict[str, dict[str, Any]] = {
        "router": {"identity": {"fleet": fleet, "vehicle": WORLD_HOST, "name": "router"},
                   "session": {"mode": "router", "listen": [f"tcp/127.0.0.1:{router}"],
                               "multicast_scouting": False}},
    }
    hosted: dict[str, list[dict[str, Any]]] = {s: [] for s in SIMULATORS}
    sims: dict[str, dict[str, Any]] = {}
    base_router: dict[str, Any] = {}
    dials: list[str] = []  # the base router dials every vehicle's relay
    for i, v in enumerate(scenario.vehicles):
        fc = vehicle_flight(cfg, scenario, v.name)
        vports = {"mavlink": ports[f"mavlink.{v.name}"], "scip": ports[f"scip.{v.name}"],
                  "haptic": ports[f"haptic.{v.name}"], "router": router}

        def base(name: str, vehicle: str = v.name) -> dict[str, Any]:
            return {"identity": {"fleet": fleet, "vehicle": vehicle},
                    "session": service_session(name, vehicle)}

        params: dict[str, Any] = dict(v.pilot_params)
        if v.pilot in ("waypoint_course", "wall_attempts"):  # the pilots that aim a speed
            params = {"k1_m_s_per_n": fc.k1, **params}
        # the seed moves every pilot's hand tilt (the one noise source of the default sims)
        params["tilt_seed"] = int(params.get("tilt_seed", i)) + cfg.seed
        pilot = {"pilot": v.pilot, "pilot_params": params}
        services = _services(fc, vports, base, scenario.world, pilot, False)
        if cfg.linked:
            links = link_configs(fc, vehicle_link_ports(ports, v.name),
                                 sock_layout(sock_dir, v.name))
            out[process_name(v.name, "router_vehicle")] = links["router_vehicle"]
            for relay in LINK_RELAYS:
                if relay in links:
                    out[process_name(v.name, relay)] = links[relay]
            base_router = links["router_base"]
            dials.extend(base_router["session"]["connect"])
        for s in VEHICLE_SERVICES:
            out[process_name(v.name, s)] = services[s]
        out[process_name(v.name, "joystick")]["loop_hz"] = cfg.joystick_hz
        out[process_name(v.name, "joystick")]["realtime"] = FLEET_REALTIME
        if i == 0:  # the world hosts: the first vehicle's configs without its own keys
            for s in SIMULATORS:
                sims[s] = {**services[s], "identity": {"fleet": fleet, "vehicle": WORLD_HOST},
                           "session": session()}
                sims[s].pop("port", None)
        hosted["vehicle_sim"].append({
            "name": v.name, "port": vports["mavlink"], "system_id": i + 1,
            "start_position_m": list(v.start_position_m), "start_yaw_deg": v.start_yaw_deg,
            "seed": cfg.seed + i})
        hosted["laser_sim"].append({"name": v.name, "port": vports["scip"],
                                    "seed": cfg.seed + i})
        hosted["haptic_sim"].append({"name": v.name, "port": vports["haptic"], **pilot})
    for s in SIMULATORS:
        out[s] = {**sims[s], "vehicles": hosted[s]}
        if s != "haptic_sim":
            out[s]["seed"] = cfg.seed
        else:
            out[s].pop("pilot", None)
            out[s].pop("pilot_params", None)
            out[s]["loop_hz"] = cfg.joystick_hz  # the devices at their hosts' rate
            out[s]["realtime"] = FLEET_REALTIME
    if cfg.linked:
        out[BASE_HOST] = {
            "identity": {"fleet": fleet, "vehicle": "base", "name": BASE_HOST},
            "session": {**base_router["session"], "connect": dials,
                        "listen": [f"tcp/127.0.0.1:{ports['router_base']}",
                                   base_sock(sock_dir)]}}
    return out


@dataclass
class VehicleWatch:
    """What the fleet process keeps of one vehicle while it flies."""

    name: str
    record_path: Path
    fh: IO[bytes]
    writer: RecordWriter
    truth: SimTruth | None = None
    truth_ns: int | None = None
    hold: HoldWatch = field(default_factory=HoldWatch)
    holds: dict[str, HoldTimeline] = field(default_factory=lambda: {
        "joystick": HoldTimeline(source="joystick"),
        "velocity_executor": HoldTimeline(source="velocity_executor")})
    pilot: HapticSimStats | None = None
    rtt: RttTally = field(default_factory=RttTally)  # clock exchanges base -> vehicle


@dataclass
class FleetResult:
    config: FleetConfig
    scenario: FleetScenario
    fleet: str
    t0_ns: int
    t1_ns: int
    vehicles: dict[str, FlightResult]  # each vehicle's flight, as one vehicle's report reads it
    completed: bool
    interrupted: bool = False
    lost: tuple[LostService, ...] = ()
    logs: dict[str, Path] = field(default_factory=dict)
    world_statuses: dict[str, ServiceStatus] = field(default_factory=dict)
    configs: dict[str, dict[str, Any]] = field(default_factory=dict)  # every process's


class Fleet:
    """Runs a fleet; use as a context manager so every process is always ended."""

    def __init__(self, cfg: FleetConfig, *, clock: Clock = MONOTONIC,
                 scenario: FleetScenario | None = None) -> None:
        """`scenario` flies a scenario made in code instead of cfg's file."""
        self.cfg = cfg
        self.clock = clock
        self.scenario = scenario or cfg.load()
        self.fleet = cfg.fleet_name(self.scenario)
        self.names = tuple(v.name for v in self.scenario.vehicles)
        self.out_dir = Path(cfg.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.linked = cfg.linked
        self.ports = _ports(self.names, linked=self.linked,
                            udp=cfg.flight.link_transport == "tcp+udp")
        # short and private: a Unix socket path has at most 107 bytes
        self._sock_dir = Path(tempfile.mkdtemp(prefix="dkb-fleet-")) if self.linked else None
        try:
            if self._sock_dir is not None:
                for v in self.names:
                    (self._sock_dir / v).mkdir()
            self.configs = fleet_configs(cfg, self.scenario, self.ports,
                                         self._sock_dir or Path("/tmp"))
        except BaseException:
            self._remove_sock_dir()
            raise
        self.launcher = Launcher(self.out_dir / "services", clock=clock)
        self._lock = threading.Lock()
        self._truth_changed = threading.Condition()  # notified on each ground truth
        self._truths_seen = 0
        self.watch: dict[str, VehicleWatch] = {}
        for v in self.names:
            (self.out_dir / v).mkdir(parents=True, exist_ok=True)
            path = self.out_dir / v / "record.msgpack"
            fh = path.open("wb")
            self.watch[v] = VehicleWatch(name=v, record_path=path, fh=fh,
                                         writer=RecordWriter(fh))
        self._session: zenoh.Session | None = None  # the world router (the one router)
        self._sessions: dict[str, zenoh.Session] = {}  # over a link: "base", each vehicle
        self._subs: list[Any] = []
        self._pilot_seq = 0
        self._probe_stop = threading.Event()
        self._probes: list[Worker] = []
        self.exit_codes: dict[str, int | None] = {}

    # -- lifecycle -------------------------------------------------------------------------

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End every process, the sessions and the records (idempotent)."""
        self._probe_stop.set()
        for probe in self._probes:
            probe.join()
        self._probes = []
        codes = self.launcher.stop_all()
        self.exit_codes = {**self.exit_codes, **codes}
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        for sess in self._sessions.values():
            sess.close()  # type: ignore[no-untyped-call]
        self._sessions = {}
        if self._session is not None:
            self._session.close()  # type: ignore[no-untyped-call]
            self._session = None
        with self._lock:
            for w in self.watch.values():
                if not w.fh.closed:
                    w.fh.close()
        self._remove_sock_dir()

    def _remove_sock_dir(self) -> None:
        if self._sock_dir is not None:
            shutil.rmtree(self._sock_dir, ignore_errors=True)
            self._sock_dir = None

    @property
    def session(self) -> zenoh.Session:
        """The fleet process's session on the world router (without a link: the router)."""
        if self._session is None:
            raise RuntimeError("fleet not started")
        return self._session

    def session_of(self, vehicle: str, service: str) -> zenoh.Session:
        """The session on the router `service` of `vehicle` is a client of: the world
        router's for the simulators, the vehicle's own for its onboard services and router,
        the base router's for its base services and relays."""
        if not self.linked or service in SIMULATORS or vehicle == WORLD_HOST:
            return self.session
        side = vehicle if service in (*ONBOARD, "router_vehicle") else "base"
        if side not in self._sessions:
            raise RuntimeError("fleet not started")
        return self._sessions[side]

    def services_of(self, vehicle: str) -> tuple[str, ...]:
        """What answers under a vehicle's keys: the seven, over a link also its router and
        relays."""
        if not self.linked:
            return PER_VEHICLE
        return (*PER_VEHICLE, *(s for s in ("router_vehicle", *LINK_RELAYS)
                                if process_name(vehicle, s) in self.configs))

    def _check_processes(self) -> None:
        dead = self.launcher.dead()
        if dead:
            p = dead[0]
            raise RuntimeError(
                f"service {p.name} exited with code {p.popen.returncode}:\n{p.log_tail()}")

    def _start(self, name: str) -> None:
        service = name.split(".", 1)[1] if "." in name else name
        if service in ("router", BASE_HOST, "router_vehicle"):
            service = "zenoh_router"
        elif service in LINK_RELAYS:
            service = "link_sim"
        self.launcher.start(service, self.configs[name], name=name)

    @staticmethod
    def _client(endpoint: str, timeout_s: float) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/timeout_ms", str(int(timeout_s * 1e3)))
        return zenoh.open(conf)

    def start(self) -> None:
        """Start the router (over a link: the world's, each vehicle's, the base's, then the
        relays), join it, then the world hosts and each vehicle's services, and wait until
        every vehicle answers for all seven (and its router and relays)."""
        timeout_s = self.cfg.startup_timeout_s
        self._start("router")
        if self.linked:
            for v in self.names:
                self._start(process_name(v, "router_vehicle"))
            self._start(BASE_HOST)  # dials each relay until it listens
        try:
            self._session = self._client(f"tcp/127.0.0.1:{self.ports['router']}", timeout_s)
            if self.linked:
                assert self._sock_dir is not None
                self._sessions["base"] = self._client(base_sock(self._sock_dir), timeout_s)
                for v in self.names:
                    self._sessions[v] = self._client(
                        sock_layout(self._sock_dir, v).sock("vehicle"), timeout_s)
        except zenoh.ZError as e:
            self._check_processes()
            raise RuntimeError(f"cannot join the fleet's routers: {e}") from None
        self._subs.append(self._session.declare_subscriber(
            fleet_pattern(self.fleet), self._on_sample))
        if self.linked:
            self._join_links()
        for name in SIMULATORS:
            self._start(name)
        for v in self.names:
            for s in VEHICLE_SERVICES:
                self._start(process_name(v, s))
        deadline = self.clock.now_ns() + int(timeout_s * 1e9)
        for v in self.names:
            by_session: dict[int, tuple[zenoh.Session, list[str]]] = {}
            for s in self.services_of(v):
                sess = self.session_of(v, s)
                by_session.setdefault(id(sess), (sess, []))[1].append(s)
            for sess, services in by_session.values():
                remaining_s = max(1.0, (deadline - self.clock.now_ns()) / 1e9)
                wait_alive(sess, self.fleet, v, services, timeout_s=remaining_s,
                           check=self._check_processes, clock=self.clock)
        for v in self.names:
            probe = Worker(f"rtt-probe-{v}", functools.partial(self._probe_rtt, v),
                           self._probe_stop)
            probe.start()
            self._probes.append(probe)

    def _join_links(self) -> None:
        """Over a link: record each vehicle's scans, state and set points as its own router
        sees them, its boundary and haptic as the base router does; the joystick's holds from
        the set points as they leave the base, the executor's from the state at the vehicle;
        then start the relays."""
        base = self._sessions["base"]
        for v in self.names:
            veh = self._sessions[v]
            f = self.fleet
            self._subs += [
                veh.declare_subscriber(key_pattern(SCAN, f, v, sensor="*"), self._on_sample),
                veh.declare_subscriber(key(STATE, f, v), self._on_sample),
                veh.declare_subscriber(key(CMD_VELOCITY, f, v),  # as they reach the vehicle
                                       lambda s: self._on_sample(s, holds=False)),
                base.declare_subscriber(key(BOUNDARY, f, v), self._on_sample),
                base.declare_subscriber(key(HAPTIC, f, v), self._on_sample),
                base.declare_subscriber(key(CMD_VELOCITY, f, v),  # as they leave the base
                                        lambda s: self._on_sample(s, record=False)),
            ]
        for v in self.names:
            for relay in LINK_RELAYS:  # clients of the base router
                if process_name(v, relay) in self.configs:
                    self._start(process_name(v, relay))

    # -- what arrives ----------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample, *, record: bool = True,
                   holds: bool = True) -> None:
        """Record a vehicle's sample (`record`) and watch its truth, set points and state
        (`holds`: the set points' fail-safe reasons)."""
        k = str(sample.key_expr)
        parts = k.split("/", 3)
        w = self.watch.get(parts[2]) if len(parts) == 4 else None
        if w is None:
            return  # the world hosts' own keys (status) are not a vehicle's
        now, payload, topic = self.clock.now_ns(), sample.payload.to_bytes(), parts[3]
        msg: Any = None
        with contextlib.suppress(DecodeError):  # garbage is recorded, not watched
            if topic == SIM_TRUTH.pattern:
                msg = decode(payload, SimTruth)
            elif topic == CMD_VELOCITY.pattern:
                msg = decode(payload, VelocitySetpoint)
            elif topic == STATE.pattern:
                msg = decode(payload, VehicleState)
        with self._lock:
            if record and not w.fh.closed:
                w.writer.write(now, k, payload)
            if isinstance(msg, SimTruth):
                w.truth, w.truth_ns = msg, now
                w.hold = w.hold.seen(now, moving=any(
                    x != 0.0 for x in msg.cmd_velocity_world_m_s))
            elif isinstance(msg, VelocitySetpoint) and holds:
                w.holds["joystick"] = w.holds["joystick"].observe(now, msg.fail_safe)
            elif isinstance(msg, VehicleState):
                tl = w.holds["velocity_executor"]
                w.holds["velocity_executor"] = tl.observe(
                    now, "no fresh set point" if msg.holding else "")
        if isinstance(msg, SimTruth):
            with self._truth_changed:
                self._truths_seen += 1
                self._truth_changed.notify_all()

    # -- what the fleet asks ---------------------------------------------------------------

    def truth(self, vehicle: str) -> SimTruth | None:
        """The vehicle's newest ground truth (None before the first)."""
        with self._lock:
            return self.watch[vehicle].truth

    def wait_truth(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until `predicate()` holds, tried again on each new ground truth; False on
        timeout."""
        deadline = self.clock.now_ns() + int(timeout_s * 1e9)
        while True:
            with self._truth_changed:
                seen = self._truths_seen
            if predicate():
                return True
            remaining = (deadline - self.clock.now_ns()) / 1e9
            if remaining <= 0:
                return False
            with self._truth_changed:  # no truth lost between the try and the wait
                if self._truths_seen == seen:
                    self._truth_changed.wait(timeout=min(remaining, 0.5))

    def status(self, vehicle: str, service: str, timeout_s: float = 2.0) -> ServiceStatus | None:
        """A vehicle's service's status (a world host answers for each vehicle it hosts),
        asked on the router the service is a client of."""
        k = key(STATUS, self.fleet, vehicle, service=service)
        for reply in self.session_of(vehicle, service).get(k, timeout=timeout_s):
            if reply.ok is not None:
                try:
                    return decode(reply.ok.payload.to_bytes(), ServiceStatus)
                except DecodeError:
                    return None
        return None

    def statuses(self, vehicle: str, timeout_s: float = 2.0) -> dict[str, ServiceStatus]:
        """Every service of a vehicle that answers, by service name (one query; over a link
        one per service, all at once, each on the router the service is a client of)."""
        if self.linked:
            queries = [self.session_of(vehicle, s).get(
                key(STATUS, self.fleet, vehicle, service=s), timeout=timeout_s)
                for s in self.services_of(vehicle)]
        else:
            # every queryable that matches, not the best one: each service answers for itself
            queries = [self.session.get(key_pattern(STATUS, self.fleet, vehicle, service="*"),
                                        timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                                        consolidation=zenoh.ConsolidationMode.NONE)]
        out: dict[str, ServiceStatus] = {}
        for replies in queries:
            for reply in replies:
                if reply.ok is None:
                    continue
                with contextlib.suppress(DecodeError):
                    st = decode(reply.ok.payload.to_bytes(), ServiceStatus)
                    out[st.service] = st
        return out

    def link_stats(self, vehicle: str,
                   timeout_s: float = 1.0) -> dict[str, tuple[int, LinkSimStats]]:
        """A vehicle's relays' counters and when they were read (the fleet's clock), as
        FlightResult.link has them; {} without a link."""
        out: dict[str, tuple[int, LinkSimStats]] = {}
        for relay in LINK_RELAYS:
            if process_name(vehicle, relay) not in self.configs:
                continue
            st = self.status(vehicle, relay, timeout_s=timeout_s)
            if st is not None and isinstance(st.stats, LinkSimStats):
                out[relay] = (self.clock.now_ns(), st.stats)
        return out

    def _probe_rtt(self, vehicle: str) -> None:
        """The vehicle's round trip base -> vehicle (over a link: its link), as one
        vehicle's flight probes it."""
        probe_rtt(self.session_of(vehicle, "joystick"), key(CLOCK, self.fleet, vehicle),
                  source="sim/fleet", clock=self.clock, stop=self._probe_stop,
                  note=self.watch[vehicle].rtt.note)

    def pilot(self, vehicle: str, timeout_s: float = 1.0) -> HapticSimStats | None:
        st = self.status(vehicle, "haptic_sim", timeout_s=timeout_s)
        stats = None if st is None else st.stats
        return stats if isinstance(stats, HapticSimStats) else None

    def command_pilot(self, vehicle: str, kind: str, *, force_n: Any = (0.0, 0.0, 0.0),
                      waypoints_m: Any = (), speed_m_s: float = 0.3,
                      timeout_s: float = 2.0) -> PilotCommandReply:
        """Drive a vehicle's pilot (push, goto, release, resume); ValueError if refused or
        not answered, with haptic_sim's reason."""
        with self._lock:
            seq = self._pilot_seq
            self._pilot_seq += 1
        wps = np.asarray(waypoints_m, dtype=np.float64).reshape(-1, 3)
        cmd = PilotCommand(source="sim/fleet", seq=seq, stamp_ns=max(0, self.clock.now_ns()),
                           kind=kind, force_n=np.asarray(force_n, dtype=np.float64),
                           waypoints_m=wps, speed_m_s=speed_m_s)
        k = key(SIM_PILOT, self.fleet, vehicle)
        for reply in self.session.get(k, payload=encode(cmd), timeout=timeout_s):
            if reply.ok is None:
                why = "error" if reply.err is None else reply.err.payload.to_string()
                raise ValueError(f"{vehicle}: {kind}: {why}")
            rep = decode(reply.ok.payload.to_bytes(), PilotCommandReply)
            if not rep.accepted:
                raise ValueError(f"{vehicle}: {kind} refused: {rep.detail}")
            return rep
        raise ValueError(f"{vehicle}: {kind}: haptic_sim did not answer on {k}")

    def lost(self) -> tuple[LostService, ...]:
        return tuple(LostService(service=p.name, t_ns=p.exit_ns, exit_code=p.exit_code)
                     for p in self.launcher.lost() if p.exit_ns is not None)

    # -- a whole flight --------------------------------------------------------------------

    def time_limit_s(self) -> float:
        return self.cfg.duration_s if self.cfg.duration_s is not None \
            else self.scenario.time_limit_s

    def fly(self, stop: threading.Event | None = None,
            on_loss: Callable[[LostService, float], None] | None = None) -> FleetResult:
        """Start, fly until every pilot is done or the time limit, stop; records kept."""
        self.start()
        return self.fly_started(stop, on_loss)

    def fly_started(self, stop: threading.Event | None = None,
                    on_loss: Callable[[LostService, float], None] | None = None) -> FleetResult:
        stop = stop or threading.Event()
        t0 = self.clock.now_ns()
        noticed: set[str] = set()
        interrupted = False
        try:
            while not stop.is_set():
                lost = self.lost()
                for x in lost:
                    if x.service not in noticed:
                        noticed.add(x.service)
                        if on_loss is not None:
                            on_loss(x, (x.t_ns - t0) / 1e9)
                for v in self.names:
                    p = self.pilot(v)
                    with self._lock:
                        self.watch[v].pilot = p or self.watch[v].pilot
                with self._lock:
                    done = all(w.pilot is not None and w.pilot.completed
                               for w in self.watch.values())
                    held = [w.hold.held_s(lost[0].t_ns) for w in self.watch.values()] \
                        if lost else None
                if flight_over(elapsed_s=(self.clock.now_ns() - t0) / 1e9,
                               limit_s=self.time_limit_s(), pilot_done=done,
                               fixed_duration=self.cfg.duration_s is not None,
                               held_after_loss_s=min(held) if held else None):
                    break
                stop.wait(POLL_S)
        except KeyboardInterrupt:
            interrupted = True
        t1 = self.clock.now_ns()
        self._probe_stop.set()
        lost_names = {p.name for p in self.launcher.lost()}
        answered = {v: self.statuses(v, timeout_s=1.5) for v in self.names}
        links = {v: self.link_stats(v) for v in self.names}
        world = {s: st for s in SIMULATORS if s not in lost_names
                 and (st := self.status(WORLD_HOST, s, timeout_s=1.0)) is not None}
        self.close()
        lost_all = losses_in_flight(self.lost(), t1_ns=t1, interrupted=interrupted)
        flights: dict[str, FlightResult] = {}
        for v in self.names:
            w = self.watch[v]
            fc = vehicle_flight(self.cfg, self.scenario, v)
            mine = {s: st for s, st in answered[v].items()
                    if process_name(v, s) not in lost_names}
            rtts, rtt_lost = w.rtt.snapshot()
            flights[v] = FlightResult(
                config=fc, t0_ns=t0, t1_ns=t1, record_path=w.record_path,
                entries=w.writer.count, completed=w.pilot is not None and w.pilot.completed,
                pilot=w.pilot, statuses=final_statuses(mine, {}), interrupted=interrupted,
                exit_codes={n: c for n, c in self.exit_codes.items()
                            if n.startswith(f"{v}.") or n in SIMULATORS},
                lost=tuple(x for x in lost_all
                           if x.service.startswith(f"{v}.") or x.service in SIMULATORS),
                logs={n: p.log_path for n, p in self.launcher.procs.items()
                      if n.startswith(f"{v}.") or n in SIMULATORS},
                holds=tuple(w.holds.values()), rtts_ns=rtts, rtt_lost=rtt_lost, link=links[v],
                link_profile=fc.link_profile())
        return FleetResult(
            config=self.cfg, scenario=self.scenario, fleet=self.fleet, t0_ns=t0, t1_ns=t1,
            vehicles=flights, completed=all(f.completed for f in flights.values()),
            interrupted=interrupted, lost=lost_all,
            logs={n: p.log_path for n, p in self.launcher.procs.items()},
            world_statuses=world, configs=self.configs)
