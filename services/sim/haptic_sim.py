"""`haptic_sim`: the admittance joystick (dkb_common.sim.haptic_model) held by a pilot model, at
1 kHz, serving the UDP haptic device protocol (services/drivers/haptic.py) on 127.0.0.1:`port`.

Each tick: take the newest servo reference from the host (held while the host is quiet, 0
after `hold_timeout_ms` of silence), take the force the pilot wants (the pilot decides it
`pilot_hz` times a second, as a hand does not change its intent at 1 kHz, and holds it
between; a pilot newly in charge decides at once), step the joystick model and send the
sample (position, measured force) to the last host heard from.

The pilot (`pilot` = constant | oblique | wall_attempts | waypoint_course, parameters in
`[pilot_params]`, the fields of dkb_common.sim.pilot's models) watches the true vehicle on
`sim/truth`, as a pilot watches the vehicle; `waypoint_course` flies the `world`'s course.
The pilot's clock starts when the host is first heard (and, for the pilots that watch the
vehicle, the truth is fresh); until then, and whenever that truth goes stale, it lets go.
Nothing is published but the status, whose `HapticSimStats` carry the pilot's progress
(`completed`, `phase`, `attempts_made`, `waypoint_index`, ...) and the device's counters.

The `sim/pilot` queryable takes PilotCommands: `push` holds a force on the handle, `goto`
flies waypoints as the waypoint pilot does (then hovers), `release` lets go, `resume` gives
the configured pilot back. A bad command is refused with the reason and changes nothing.

With `[[vehicles]]` (name, port, optionally pilot and pilot_params) one haptic_sim hosts a
device and a pilot per vehicle of a fleet, all stepped in the one loop: each vehicle's
device on its own UDP port, its status and `sim/pilot` under its own keys
(`dkb/<fleet>/<name>/...`), its pilot watching its own vehicle and seeing the others (for
steering aside and for a convoy's leader). The pilots' clocks start together, once every
device's host is heard (and, for the pilots that watch, every vehicle's truth is fresh).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from dkb_common.config import ServiceConfig
from dkb_common.sim.haptic_model import (
    ZERO3,
    JoystickParams,
    JoystickState,
    Vec3,
    initial_state,
    step,
    vec3,
)
from dkb_common.sim.pilot import (
    CONFIG_PILOTS,
    ConstantPush,
    ObliquePush,
    OtherVehicle,
    Pilot,
    PilotObservation,
    WallAttempts,
    WaypointCourse,
    WaypointCourseConfig,
    command_pilot,
    make_pilot,
    pilot_command_error,
)
from dkb_common.sim.world import World, load_world
from dkb_common.wire.codec import ID_RE
from dkb_common.wire.messages import DecodeError, PilotCommand, PilotCommandReply, SimTruth, decode
from dkb_common.wire.status import HapticSimStats
from dkb_common.wire.topology import SIM_EYES, SIM_PILOT, SIM_TRUTH
from services.drivers.haptic import UdpDeviceEndpoint
from services.runtime import Input, Service

#: config name -> dkb_common.sim.pilot.PILOTS name
PILOT_KINDS: dict[str, str] = CONFIG_PILOTS
WATCHING_PILOTS = frozenset({"wall_attempts", "waypoint_course"})  # they need sim/truth
MAX_DT_S = 0.02  # a late tick steps the model by at most this
_DUE_EPS_S = 1e-6  # a tick this close to the pilot's due time counts as due


def tick_dt_s(elapsed_s: float) -> float:
    """The model's step for a tick `elapsed_s` after the last: at least 10 us, a late tick at
    most MAX_DT_S (comparisons: cheaper than min and max at 1 kHz)."""
    return 1e-5 if elapsed_s < 1e-5 else MAX_DT_S if elapsed_s > MAX_DT_S else elapsed_s


def _load_world(name: str | None) -> World | None:
    return None if name is None else load_world(name)


def build_pilot(kind: str, params: Mapping[str, Any], world: World | None) -> Pilot:
    """The pilot model of a config name; ValueError naming the problem."""
    if kind not in PILOT_KINDS:
        raise ValueError(f"pilot: {kind!r} not one of {', '.join(PILOT_KINDS)}")
    try:
        return make_pilot(PILOT_KINDS[kind], params, world)
    except ValueError as e:
        raise ValueError(f"pilot_params: {e}") from None


def _check_port(port: int, what: str) -> None:
    if not 0 < port < 65536:
        raise ValueError(f"{what}: {port} not in 1..65535")


@dataclass(frozen=True, kw_only=True)
class HostedVehicle:
    """One `[[vehicles]]` entry: a vehicle of the fleet whose device and pilot this
    haptic_sim hosts (pilot and pilot_params default to the service's own)."""

    name: str
    port: int
    pilot: str | None = None
    pilot_params: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if not ID_RE.fullmatch(self.name):
            raise ValueError(f"name: {self.name!r} is not a vehicle name ({ID_RE.pattern})")
        _check_port(self.port, "port")


@dataclass(frozen=True, kw_only=True)
class HapticSimConfig(ServiceConfig):
    """Config of the `haptic_sim` service."""

    port: int | None = None  # required without [[vehicles]]
    host: str = "127.0.0.1"
    loop_hz: float = 1000.0
    # how often the pilot decides its force (held between): a hand does not change its
    # intent at the device's rate; at least loop_hz steps the pilot every tick
    pilot_hz: float = 100.0
    hold_timeout_ms: float = 100.0
    pilot: str = "constant"
    pilot_params: dict[str, Any] = field(default_factory=dict)
    world: str | None = None
    joystick: JoystickParams = field(default_factory=JoystickParams)
    truth_stale_ms: float = 100.0
    # where the pilot sees the vehicle: sim/truth on one router, or sim/eyes, relayed past the
    # link by `dkb sim --link` when the base side has its own router
    view: Literal["truth", "eyes"] = "truth"
    # a fleet: one device and pilot per vehicle, hosted by this one process
    vehicles: tuple[HostedVehicle, ...] = ()

    def __post_init__(self) -> None:
        if self.vehicles:
            if self.port is not None:
                raise ValueError(f"port: {self.port} not used with [[vehicles]] (each has its "
                                 f"own port)")
        elif self.port is None:
            raise ValueError("port: missing key (needed without [[vehicles]])")
        else:
            _check_port(self.port, "port")
        if not (math.isfinite(self.loop_hz) and 100.0 <= self.loop_hz <= 10_000.0):
            raise ValueError(f"loop_hz: {self.loop_hz!r} not in [100, 10000]")
        if not (math.isfinite(self.pilot_hz) and 1.0 <= self.pilot_hz <= 10_000.0):
            raise ValueError(f"pilot_hz: {self.pilot_hz!r} not in [1, 10000]")
        if self.view not in ("truth", "eyes"):
            raise ValueError(f"view: {self.view!r} not one of truth, eyes")
        for name in ("hold_timeout_ms", "truth_stale_ms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 1.0 <= v <= 10_000.0):
                raise ValueError(f"{name}: {v!r} not in [1, 10000]")
        try:
            world = _load_world(self.world)
        except ValueError as e:
            raise ValueError(f"world: {e}") from None
        if not self.vehicles:  # with them, each entry's pilot is checked (the defaults in it)
            build_pilot(self.pilot, self.pilot_params, world)  # refuses bad kinds and parameters
        names: set[str] = set()
        ports: set[int] = set()
        for i, v in enumerate(self.vehicles):
            where = f"vehicles[{i}]"
            if v.name in names or v.name == self.identity.vehicle:
                raise ValueError(f"{where}.name: {v.name!r} "
                                 + ("twice" if v.name in names else "is the service's own "
                                    "identity.vehicle (the world host's name)"))
            if v.port in ports:
                raise ValueError(f"{where}.port: {v.port} taken by another vehicle")
            names.add(v.name)
            ports.add(v.port)
            try:
                build_pilot(*self.vehicle_pilot(v), world)
            except ValueError as e:
                raise ValueError(f"{where}.{e}") from None

    def vehicle_pilot(self, v: HostedVehicle) -> tuple[str, dict[str, Any]]:
        """A hosted vehicle's pilot kind and parameters (the service's own by default)."""
        return (self.pilot if v.pilot is None else v.pilot,
                self.pilot_params if v.pilot_params is None else v.pilot_params)

    def devices(self) -> tuple[tuple[str, int, str, dict[str, Any]], ...]:
        """(vehicle, port, pilot, pilot_params) of every device this haptic_sim serves."""
        if not self.vehicles:
            assert self.port is not None  # __post_init__
            return ((self.identity.vehicle, self.port, self.pilot, self.pilot_params),)
        return tuple((v.name, v.port, *self.vehicle_pilot(v)) for v in self.vehicles)


@dataclass(frozen=True, kw_only=True)
class PilotProgress:
    """How far a pilot has got at pilot time `t_s` (None: not begun)."""

    phase: str
    completed: bool
    completion_time_s: float | None = None
    waypoint_index: int | None = None
    waypoints: int | None = None
    attempts_made: int | None = None
    attempts: int | None = None


def pilot_progress(pilot: Pilot, t_s: float | None) -> PilotProgress:
    """The progress of `pilot` at pilot time t_s."""
    t = -1.0 if t_s is None else t_s
    if isinstance(pilot, WaypointCourse):
        done = pilot.completed
        return PilotProgress(
            phase="done" if done else "waiting" if t_s is None or (not pilot.started and (
                pilot.start.leader is not None or t < pilot.start.start_s)) else "flying",
            completed=done, completion_time_s=pilot.completion_time_s,
            waypoint_index=pilot.index, waypoints=len(pilot.waypoints_m),
        )
    if isinstance(pilot, WallAttempts):
        n, end_s = len(pilot.cfg.angles_deg), pilot.cfg.duration_s
        phase, i = pilot.phase(t) if t >= 0 else ("waiting", -1)
        done = t >= end_s
        return PilotProgress(
            phase=phase, completed=done, completion_time_s=end_s if done else None,
            attempts_made=n if phase == "done" else i + 1, attempts=n,
        )
    if isinstance(pilot, ConstantPush | ObliquePush):
        done = t >= pilot.stop_s
        return PilotProgress(
            phase="waiting" if t < pilot.start_s else "push" if t < pilot.stop_s else "released",
            completed=done, completion_time_s=pilot.stop_s if done else None,
        )
    return PilotProgress(phase="waiting" if t_s is None else "flying", completed=False)


def command_progress(kind: str, pilot: Pilot, t_s: float | None) -> PilotProgress:
    """The progress of a commanded pilot: pushing, released, or flying its goto."""
    if kind == "goto" and isinstance(pilot, WaypointCourse):
        p = pilot_progress(pilot, t_s)
        return dataclasses.replace(p, phase="done" if p.completed else "goto")
    return PilotProgress(phase="push" if kind == "push" else "released", completed=False)


class Device:
    """One hosted device: its UDP endpoint, joystick model, configured pilot, the pilot a
    command put in charge (if any) and the truth of its vehicle."""

    def __init__(self, *, vehicle: str, endpoint: UdpDeviceEndpoint, pilot_kind: str,
                 pilot_params: Mapping[str, Any], world: World | None,
                 joystick: JoystickParams, truth_in: Input[SimTruth]) -> None:
        self.vehicle = vehicle
        self.endpoint = endpoint
        self.pilot_kind = pilot_kind
        self.pilot_params = dict(pilot_params)
        self.world = world
        self.pilot = build_pilot(pilot_kind, pilot_params, world)
        self.watching = PILOT_KINDS[pilot_kind] in WATCHING_PILOTS
        # (kind, pilot) of the last accepted command other than resume; set on Zenoh's thread,
        # read by the tick: one attribute, replaced whole
        self.command: tuple[str, Pilot] | None = None
        self.commands_accepted = 0
        self.commands_refused = 0
        self.joystick = joystick
        self.state: JoystickState = initial_state(joystick)
        self.xi_ref: Vec3 = ZERO3
        self.last_cmd_ns: int | None = None
        self.t_s: float | None = None  # pilot time of the last tick
        self.host_quiet = True
        self.seq = 0
        self.truth_in = truth_in
        self.truth: SimTruth | None = None  # fresh truth of this tick
        self._seen: tuple[SimTruth | None, OtherVehicle | None] = (None, None)
        # the pilot's last force, which pilot gave it and the pilot time it is due again
        self.force_n: Vec3 = ZERO3
        self.force_of: Pilot | None = None
        self.force_due_s = 0.0
        host, port = endpoint.address
        self.device = f"udp {host}:{port}"

    def active(self) -> tuple[str | None, Pilot]:
        """The command kind in charge (None: the configured pilot) and its pilot."""
        cmd = self.command
        return (None, self.pilot) if cmd is None else cmd

    def needs_truth(self) -> bool:
        kind, _ = self.active()
        return self.watching if kind is None else kind == "goto"

    def as_other(self) -> OtherVehicle | None:
        """This vehicle as the other pilots see it (made once per truth message)."""
        truth = self.truth
        seen, other = self._seen
        if truth is not seen:
            other = None if truth is None else OtherVehicle(
                name=self.vehicle, position_world_m=truth.position_world_m,
                vel_world_m_s=truth.velocity_world_m_s)
            self._seen = (truth, other)
        return other

    def course_config(self) -> WaypointCourseConfig:
        """How this device's pilot flies a `goto`: as its waypoint pilot, or with the
        defaults and its k1."""
        if isinstance(self.pilot, WaypointCourse):
            return self.pilot.cfg
        k1 = self.pilot_params.get("k1_m_s_per_n")
        return WaypointCourseConfig() if k1 is None else WaypointCourseConfig(k1_m_s_per_n=k1)

    def take(self, cmd: PilotCommand) -> str | None:
        """Put a command in charge; the reason if it is refused (nothing changes then)."""
        reason = pilot_command_error(cmd.kind, cmd.force_n, cmd.waypoints_m, cmd.speed_m_s)
        pilot: Pilot | None = None
        if reason is None:
            try:
                pilot = command_pilot(cmd.kind, force_n=cmd.force_n, waypoints_m=cmd.waypoints_m,
                                      speed_m_s=cmd.speed_m_s, course=self.course_config())
            except ValueError as e:
                reason = str(e)
        if reason is not None:
            self.commands_refused += 1
            return reason
        self.command = None if pilot is None else (cmd.kind, pilot)
        self.commands_accepted += 1
        return None

    def stats(self) -> HapticSimStats:
        """The status record: the pilot's progress, the endpoint's counters, the force."""
        kind, pilot = self.active()
        progress = (pilot_progress(pilot, self.t_s) if kind is None
                    else command_progress(kind, pilot, self.t_s))
        ep = self.endpoint
        return HapticSimStats(
            pilot=self.pilot_kind,
            pilot_t_s=None if self.t_s is None else max(0.0, self.t_s),
            phase=progress.phase,
            completed=progress.completed,
            completion_time_s=progress.completion_time_s,
            waypoint_index=progress.waypoint_index,
            waypoints=progress.waypoints,
            attempts_made=progress.attempts_made,
            attempts=progress.attempts,
            device=self.device,
            host=None if ep.peer is None else f"{ep.peer[0]}:{ep.peer[1]}",
            host_quiet=self.host_quiet,
            commands=ep.commands,
            bad_datagrams=ep.bad_datagrams,
            old_datagrams=ep.old_datagrams,
            samples_sent=ep.samples_sent,
            send_errors=ep.send_errors,
            force_n=np.array(self.state.force_meas_n, dtype=np.float64),
            pilot_commands=self.commands_accepted,
            pilot_commands_refused=self.commands_refused,
            command=kind,
        )

    def observation(self, others: tuple[OtherVehicle, ...]) -> PilotObservation:
        truth = self.truth
        if truth is None:
            z = np.zeros(3)
            return PilotObservation.trusted(position_world_m=z, vel_world_m_s=z, yaw_rad=0.0,
                                            joystick_pos_m=np.array(self.state.pos_m),
                                            others=others)
        # a decoded SimTruth and the model's state are checked already
        return PilotObservation.trusted(
            position_world_m=truth.position_world_m,
            vel_world_m_s=truth.velocity_world_m_s,
            yaw_rad=truth.yaw_rad,
            joystick_pos_m=np.array(self.state.pos_m),
            others=others,
        )


def pilot_reply(device: Device, payload: bytes | None, *, source: str,
                now_ns: int) -> PilotCommandReply:
    """The answer to one `sim/pilot` query: the command taken, or refused with the reason."""
    try:
        if payload is None:
            raise DecodeError("sim/pilot: query without a PilotCommand payload")
        cmd = decode(payload, PilotCommand)
    except DecodeError as e:
        device.commands_refused += 1
        return PilotCommandReply(source=source, stamp_ns=max(0, now_ns), seq=0,
                                 accepted=False, detail=str(e)[:200])
    reason = device.take(cmd)
    detail = (reason or f"{device.vehicle}: {cmd.kind}")[:200]
    return PilotCommandReply(source=source, stamp_ns=max(0, now_ns), seq=cmd.seq,
                             accepted=reason is None, detail=detail)


class HapticSimNode:
    """The simulated devices: per device a UDP endpoint, joystick model and pilot, all on one
    `loop_hz` loop."""

    def __init__(self, cfg: HapticSimConfig, svc: Service,
                 endpoints: Mapping[str, UdpDeviceEndpoint]) -> None:
        self.cfg = cfg
        self.svc = svc
        self.world = _load_world(cfg.world)
        topic = SIM_TRUTH if cfg.view == "truth" else SIM_EYES
        self.devices: list[Device] = []
        for vehicle, _port, kind, params in cfg.devices():
            self.devices.append(Device(
                vehicle=vehicle, endpoint=endpoints[vehicle], pilot_kind=kind,
                pilot_params=params, world=self.world, joystick=cfg.joystick,
                truth_in=svc.subscribe_latest(topic, vehicle=vehicle)))
        self.fleet = bool(cfg.vehicles)
        self.t0_ns: int | None = None
        self.last_tick_ns: int | None = None
        self.loop = svc.every(cfg.loop_hz, self.tick, name="tick")
        for d in self.devices:
            if self.fleet:
                svc.host(d.vehicle, d.stats)
            else:
                svc.set_stats(d.stats)
            svc.queryable(SIM_PILOT, self._handler(d), vehicle=d.vehicle)

    def _handler(self, device: Device) -> Callable[[bytes | None], PilotCommandReply]:
        def handle(payload: bytes | None) -> PilotCommandReply:
            return pilot_reply(device, payload, source=self.svc.source,
                               now_ns=self.svc.clock.now_ns())
        return handle

    # single-vehicle views (tests and tools read these)
    @property
    def pilot(self) -> Pilot:
        return self.devices[0].pilot

    def stats(self) -> HapticSimStats:
        return self.devices[0].stats()

    def tick(self, now: int) -> None:
        cfg = self.cfg
        devices = self.devices
        for d in devices:
            cmd = d.endpoint.poll()
            if cmd is not None:
                d.xi_ref, d.last_cmd_ns = cmd.servo_ref_m, now
            d.host_quiet = d.last_cmd_ns is None or (
                (now - d.last_cmd_ns) / 1e6 > cfg.hold_timeout_ms)
            d.truth = d.truth_in.fresh(cfg.truth_stale_ms)
        if self.t0_ns is None and all(
                d.last_cmd_ns is not None and (d.truth is not None or not d.needs_truth())
                for d in devices):
            self.t0_ns = now  # every pilot's clock starts now
        t_s = None if self.t0_ns is None else (now - self.t0_ns) / 1e9
        dt = 1.0 / cfg.loop_hz if self.last_tick_ns is None else tick_dt_s(
            (now - self.last_tick_ns) / 1e9)
        self.last_tick_ns = now
        period_s = 1.0 / cfg.pilot_hz
        seen: list[OtherVehicle | None] | None = None  # the others, made when a pilot looks
        for i, d in enumerate(devices):
            pilot = d.active()[1]
            if t_s is not None and (d.truth is not None or not d.needs_truth()):
                # a new pilot in charge answers at once; else it decides again when due
                if pilot is not d.force_of or t_s >= d.force_due_s - _DUE_EPS_S:
                    if seen is None:
                        seen = [o.as_other() for o in devices] if len(devices) > 1 else []
                    others = tuple(o for j, o in enumerate(seen) if j != i and o is not None)
                    d.force_n = vec3(pilot.force(t_s, d.observation(others)), "pilot_force_n")
                    due = d.force_due_s + period_s
                    d.force_due_s = due if pilot is d.force_of and due > t_s else t_s + period_s
                    d.force_of = pilot
            else:
                d.force_n, d.force_of = ZERO3, None  # let go
            xi_ref = ZERO3 if d.host_quiet else d.xi_ref  # hold, then servo to 0
            d.state = step(d.state, xi_ref, d.force_n, dt, d.joystick)
            if d.endpoint.send(d.seq, now, d.state.pos_m, d.state.force_meas_n):
                d.seq += 1
            d.t_s = t_s


def run_haptic_sim(cfg: HapticSimConfig) -> int:
    with contextlib.ExitStack() as stack:
        endpoints = {vehicle: stack.enter_context(UdpDeviceEndpoint(cfg.host, port))
                     for vehicle, port, _, _ in cfg.devices()}
        svc = stack.enter_context(Service(cfg.identity, cfg.session, host_clock=cfg.host_clock,
                                          realtime=cfg.realtime))
        HapticSimNode(cfg, svc, endpoints)
        return svc.run()
