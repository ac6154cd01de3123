"""`haptic_sim`: the admittance joystick (dkb_common.sim.haptic_model) held by a pilot model, at
1 kHz, serving the UDP haptic device protocol (services/drivers/haptic.py) on 127.0.0.1:`port`.

Each tick: take the newest servo reference from the host (held while the host is quiet, 0
after `hold_timeout_ms` of silence), ask the pilot for the force it wants, step the joystick
model and send the sample (position, measured force) to the last host heard from.

The pilot (`pilot` = constant | oblique | wall_attempts | waypoint_course, parameters in
`[pilot_params]`, the fields of dkb_common.sim.pilot's models) watches the true vehicle on
`sim/truth`, as a pilot watches the vehicle; `waypoint_course` flies the `world`'s course.
The pilot's clock starts when the host is first heard (and, for the pilots that watch the
vehicle, the truth is fresh); until then, and whenever that truth goes stale, it lets go.
Nothing is published but the status, whose `HapticSimStats` carry the pilot's progress
(`completed`, `phase`, `attempts_made`, `waypoint_index`, ...) and the device's counters.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from dkb_common.config import ServiceConfig
from dkb_common.sim.haptic_model import JoystickParams, JoystickState, initial_state, step
from dkb_common.sim.pilot import (
    ConstantPush,
    ObliquePush,
    Pilot,
    PilotObservation,
    WallAttempts,
    WaypointCourse,
    make_pilot,
)
from dkb_common.sim.world import World, load_world
from dkb_common.wire.messages import SimTruth
from dkb_common.wire.status import HapticSimStats
from dkb_common.wire.topology import SIM_EYES, SIM_TRUTH
from services.drivers.haptic import UdpDeviceEndpoint
from services.runtime import Service

FloatArray = npt.NDArray[np.float64]

#: config name -> dkb_common.sim.pilot.PILOTS name
PILOT_KINDS: dict[str, str] = {
    "constant": "constant_push",
    "oblique": "oblique_push",
    "wall_attempts": "wall_attempts",
    "waypoint_course": "waypoint_course",
}
WATCHING_PILOTS = frozenset({"wall_attempts", "waypoint_course"})  # they need sim/truth
MAX_DT_S = 0.02  # a late tick steps the model by at most this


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


@dataclass(frozen=True, kw_only=True)
class HapticSimConfig(ServiceConfig):
    """Config of the `haptic_sim` service."""

    port: int
    host: str = "127.0.0.1"
    loop_hz: float = 1000.0
    hold_timeout_ms: float = 100.0
    pilot: str = "constant"
    pilot_params: dict[str, Any] = field(default_factory=dict)
    world: str | None = None
    joystick: JoystickParams = field(default_factory=JoystickParams)
    truth_stale_ms: float = 100.0
    # where the pilot sees the vehicle: sim/truth on one router, or sim/eyes, relayed past the
    # link by `dkb sim --link` when the base side has its own router
    view: Literal["truth", "eyes"] = "truth"

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise ValueError(f"port: {self.port} not in 1..65535")
        if not (math.isfinite(self.loop_hz) and 100.0 <= self.loop_hz <= 10_000.0):
            raise ValueError(f"loop_hz: {self.loop_hz!r} not in [100, 10000]")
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
        build_pilot(self.pilot, self.pilot_params, world)  # refuses bad kinds and parameters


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
            phase="done" if done else "waiting" if t_s is None else "flying",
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


class HapticSimNode:
    """The simulated device: UDP endpoint, joystick model and pilot on one 1 kHz loop."""

    def __init__(self, cfg: HapticSimConfig, svc: Service, endpoint: UdpDeviceEndpoint) -> None:
        self.cfg = cfg
        self.svc = svc
        self.endpoint = endpoint
        self.world = _load_world(cfg.world)
        self.pilot = build_pilot(cfg.pilot, cfg.pilot_params, self.world)
        self.watching = PILOT_KINDS[cfg.pilot] in WATCHING_PILOTS
        self.state: JoystickState = initial_state(cfg.joystick)
        self.xi_ref: FloatArray = np.zeros(3)
        self.last_cmd_ns: int | None = None
        self.t0_ns: int | None = None
        self.t_s: float | None = None  # pilot time of the last tick
        self.host_quiet = True
        self.last_tick_ns: int | None = None
        self.seq = 0
        self.truth_in = svc.subscribe_latest(SIM_TRUTH if cfg.view == "truth" else SIM_EYES)
        self.loop = svc.every(cfg.loop_hz, self.tick, name="tick")
        host, port = endpoint.address
        self.device = f"udp {host}:{port}"
        svc.set_stats(self.stats)

    def stats(self) -> HapticSimStats:
        """The status record: the pilot's progress, the endpoint's counters, the force."""
        progress = pilot_progress(self.pilot, self.t_s)
        ep = self.endpoint
        return HapticSimStats(
            pilot=self.cfg.pilot,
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
        )

    def _observation(self, truth: SimTruth | None) -> PilotObservation:
        if truth is None:
            z = np.zeros(3)
            return PilotObservation(position_world_m=z, vel_world_m_s=z, yaw_rad=0.0,
                                    joystick_pos_m=self.state.pos_m)
        return PilotObservation(
            position_world_m=truth.position_world_m,
            vel_world_m_s=truth.velocity_world_m_s,
            yaw_rad=truth.yaw_rad,
            joystick_pos_m=self.state.pos_m,
        )

    def tick(self, now: int) -> None:
        cmd = self.endpoint.poll()
        if cmd is not None:
            self.xi_ref, self.last_cmd_ns = cmd.servo_ref_m, now
        host_quiet = self.last_cmd_ns is None or (
            (now - self.last_cmd_ns) / 1e6 > self.cfg.hold_timeout_ms)
        xi_ref = np.zeros(3) if host_quiet else self.xi_ref  # hold, then servo to 0
        truth = self.truth_in.fresh(self.cfg.truth_stale_ms)
        ready = self.last_cmd_ns is not None and (truth is not None or not self.watching)
        if self.t0_ns is None and ready:
            self.t0_ns = now
        force = np.zeros(3)
        t_s = None if self.t0_ns is None else (now - self.t0_ns) / 1e9
        if t_s is not None and (truth is not None or not self.watching):
            force = self.pilot.force(t_s, self._observation(truth))
        dt = 1.0 / self.cfg.loop_hz if self.last_tick_ns is None else min(
            max((now - self.last_tick_ns) / 1e9, 1e-5), MAX_DT_S)
        self.last_tick_ns = now
        self.state = step(self.state, xi_ref, force, dt, self.cfg.joystick)
        if self.endpoint.send(self.seq, now, self.state.pos_m, self.state.force_meas_n):
            self.seq += 1
        self.t_s, self.host_quiet = t_s, host_quiet


def run_haptic_sim(cfg: HapticSimConfig) -> int:
    with UdpDeviceEndpoint(cfg.host, cfg.port) as endpoint, Service(
        cfg.identity, cfg.session, host_clock=cfg.host_clock, realtime=cfg.realtime
    ) as svc:
        HapticSimNode(cfg, svc, endpoint)
        return svc.run()
