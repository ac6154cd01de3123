"""Flight-controller stand-in: speaks MAVLink like PX4 or ArduPilot over a UDP port.

The physics (vehicle_model.step) runs in fixed steps of simulated time against an injected
clock: its worker wakes when a message is due, and the steps up to now are made whenever the
state is read or a message changes the command, so each step sees the set point of its own
time. The state machine (dkb_common.sim.autopilot) decides what the vehicle is commanded to do.
A `Link` (open, close, context manager) like the MAVLink link it talks to. Several emulators
in one world run `stepped`: an `EmulatorGroup` steps them all from one worker, in lock-step.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from dkb_common.core.frames import Vec3, to_ned, yaw_to_ned
from dkb_common.protocols.mavlink import (
    AUTOPILOT_ID,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_DISTANCE_SENSOR_ULTRASOUND,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    MAV_SENSOR_ROTATION_YAW_180,
    MAV_STATE_ACTIVE,
    MAV_STATE_STANDBY,
    MAV_TYPE_QUADROTOR,
    MSG_ID_SET_MODE,
    decode_do_set_mode,
)
from dkb_common.sim.autopilot import (
    HOLD,
    Autopilot,
    AutopilotParams,
    PositionTargetLocalNed,
    SetpointVerdict,
    VelocityCommand,
)
from dkb_common.sim.vehicle_model import TrueState, VehicleModelParams, step, tilt_from_accel
from services.common.clock import MONOTONIC, Clock
from services.common.lifecycle import LinkBase
from services.drivers.mavlink_link import MavlinkPort, load_mavutil

log = logging.getLogger(__name__)

# Without a group the physics catches up whenever its state is read or changed, so its
# worker need not wake per step: it waits for the next message due, or this long at most
# (well within the 1 s gap that is taken for a clock jump).
CATCH_UP_MAX_NS = 250_000_000

# the range (m) one rangefinder reads from the true state; None: no reading this cycle
RangeProvider = Callable[["DistanceSensorConfig", TrueState], float | None]
StepHook = Callable[[int, TrueState], None]


@dataclass(frozen=True, kw_only=True)
class DistanceSensorConfig:
    """One rangefinder reported as DISTANCE_SENSOR (defaults: the backward ultrasonic).

    `sensor_type` is MAV_DISTANCE_SENSOR (0 laser, 1 ultrasound); `orientation` is
    MAV_SENSOR_ORIENTATION (4 backwards, 25 PITCH_270 downwards, 24 PITCH_90 upwards).
    """

    sensor_id: int = 0
    orientation: int = MAV_SENSOR_ROTATION_YAW_180
    sensor_type: int = MAV_DISTANCE_SENSOR_ULTRASOUND
    min_distance_m: float = 0.2
    max_distance_m: float = 4.0
    horizontal_fov_rad: float = 0.52
    vertical_fov_rad: float = 0.52
    rate_hz: float = 20.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_distance_m < self.max_distance_m <= 655.0:
            raise ValueError(
                f"min_distance_m/max_distance_m: need 0 <= min < max <= 655, got "
                f"{self.min_distance_m!r}, {self.max_distance_m!r}"
            )
        for name in ("horizontal_fov_rad", "vertical_fov_rad", "rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}: must be finite and > 0, got {value!r}")
        if not 0 <= self.sensor_id <= 255:
            raise ValueError(f"sensor_id: must be 0..255, got {self.sensor_id!r}")


@dataclass(frozen=True, kw_only=True)
class EmulatorConfig:
    """Autopilot emulator: behaviour, rates, vehicle model, initial pose and UDP port."""

    autopilot: AutopilotParams = field(default_factory=AutopilotParams)
    vehicle: VehicleModelParams = field(default_factory=VehicleModelParams)
    # each sends DISTANCE_SENSOR at its own rate; () sends none
    distance_sensors: tuple[DistanceSensorConfig, ...] = (DistanceSensorConfig(),)
    system_id: int = 1
    component_id: int = 1
    host: str = "127.0.0.1"
    port: int = 0  # 0: chosen by the OS, see AutopilotEmulator.port
    physics_rate_hz: float = 200.0
    telemetry_rate_hz: float = 50.0  # LOCAL_POSITION_NED and ATTITUDE
    heartbeat_rate_hz: float = 1.0
    initial_position_m: Vec3 = (0.0, 0.0, 1.0)  # world NWU, hovering
    initial_yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("physics_rate_hz", "telemetry_rate_hz", "heartbeat_rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}: must be finite and > 0, got {value!r}")
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id: must be 1..255, got {self.system_id!r}")
        if not 0 <= self.component_id <= 255:
            raise ValueError(f"component_id: must be 0..255, got {self.component_id!r}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port: must be 0..65535, got {self.port!r}")
        ids = [ds.sensor_id for ds in self.distance_sensors]
        if len(set(ids)) != len(ids):
            raise ValueError(f"distance_sensors: sensor_id used twice in {ids}")
        # validates the pose (ValueError names the field)
        TrueState(position_m=self.initial_position_m, yaw_rad=self.initial_yaw_rad)

    @property
    def flavour(self) -> str:
        """'px4' or 'ardupilot'."""
        return self.autopilot.flavour


@dataclass(frozen=True, kw_only=True)
class EmulatorStats:
    """Snapshot of the emulator's state and counters."""

    mode: str
    armed: bool
    custom_mode: int
    setpoints_accepted: int
    setpoints_rejected: int
    rejected_by_reason: dict[str, int]
    bad_data: int
    unknown: int
    ignored: int
    not_for_us: int
    peer_heartbeats: int
    commands: dict[int, int]  # command id -> count
    physics_steps: int


class AutopilotEmulator(MavlinkPort):
    """PX4 or ArduPilot stand-in at its MAVLink interface, with ground truth on the side."""

    def __init__(
        self,
        config: EmulatorConfig,
        *,
        clock: Clock = MONOTONIC,
        range_provider: RangeProvider | None = None,
        on_step: StepHook | None = None,
        stepped: bool = False,
    ) -> None:
        """`stepped`: no physics worker of its own; an EmulatorGroup calls `advance` and
        `send_due` (open() still binds the port and starts the receive worker)."""
        super().__init__(f"udpin:{config.host}:{config.port}")
        self._stepped = stepped
        self.config = config
        self._clock = clock
        self._range_provider = range_provider
        self._on_step = on_step
        self._catching_up = False  # open and not stepped: see _catch_up
        self._lock = threading.Lock()
        self._autopilot = Autopilot(config.autopilot)
        self._command: VelocityCommand = HOLD
        self._state = TrueState(
            position_m=config.initial_position_m, yaw_rad=config.initial_yaw_rad
        )
        self._dt_ns = round(1e9 / config.physics_rate_hz)
        self._dt_s = self._dt_ns / 1e9
        # the periods of the heartbeat, the telemetry and each rangefinder
        self._hb_ns = round(1e9 / config.heartbeat_rate_hz)
        self._tel_ns = round(1e9 / config.telemetry_rate_hz)
        self._ds_ns = [round(1e9 / ds.rate_hz) for ds in config.distance_sensors]
        self._boot_ns = clock.now_ns()
        self._sim_ns = self._boot_ns
        self._steps = 0
        self._bad_data = 0
        self._unknown = 0
        self._ignored = 0
        self._not_for_us = 0
        self._peer_heartbeats = 0
        self._peers: set[tuple[int, int]] = set()
        self._commands: dict[int, int] = {}
        # when each periodic message is due next (the physics thread only)
        self._next_hb = self._next_tel = 0
        self._next_ds = [0] * len(config.distance_sensors)

    # -- lifecycle (open() / close() / context manager from LinkBase)

    def _open(self) -> None:
        """Bind the UDP port; open() then starts the receive and physics workers."""
        mavutil = load_mavutil()
        self._conn = mavutil.mavlink_connection(
            f"udpin:{self.config.host}:{self.config.port}",
            source_system=self.config.system_id,
            source_component=self.config.component_id,
        )
        self.align(self._clock.now_ns())
        self._catching_up = not self._stepped
        self.worker("ap-emu-rx", self._rx_loop)
        if not self._stepped:
            self.worker("ap-emu-sim", self._sim_loop)

    def align(self, now_ns: int) -> None:
        """Start the physics and the message schedule at now_ns (a group aligns its members)."""
        with self._lock:
            self._sim_ns = now_ns
        self._next_hb = self._next_tel = now_ns
        self._next_ds = [now_ns] * len(self.config.distance_sensors)

    @property
    def port(self) -> int:
        """The bound UDP port (after open())."""
        if self._conn is None:
            raise RuntimeError("emulator not open")
        return int(self._conn.port.getsockname()[1])

    @property
    def companion_url(self) -> str:
        """The URL a companion (MavlinkLink) connects with."""
        return f"udpout:{self.config.host}:{self.port}"

    # -- ground truth and status

    def truth(self) -> TrueState:
        """The true vehicle state (world NWU)."""
        return self.truth_stamped()[1]

    def command(self) -> VelocityCommand:
        """The velocity the autopilot commanded in the last physics step (zero when holding)."""
        now = self._clock.now_ns()
        with self._lock:
            done = self._catch_up(now)
            command = self._command
        self._stepped_hook(done)
        return command

    def truth_stamped(self) -> tuple[int, TrueState]:
        """(simulation time ns on the emulator's clock, true state)."""
        now = self._clock.now_ns()
        with self._lock:
            done = self._catch_up(now)
            stamped = self._sim_ns, self._state
        self._stepped_hook(done)
        return stamped

    def stats(self) -> EmulatorStats:
        """Current mode, arming and counters."""
        with self._lock:
            ap = self._autopilot
            return EmulatorStats(
                mode=ap.mode,
                armed=ap.armed,
                custom_mode=ap.custom_mode,
                setpoints_accepted=ap.accepted_setpoints,
                setpoints_rejected=ap.rejected_setpoints,
                rejected_by_reason={k.value: v for k, v in ap.rejected_by_reason.items()},
                bad_data=self._bad_data,
                unknown=self._unknown,
                ignored=self._ignored,
                not_for_us=self._not_for_us,
                peer_heartbeats=self._peer_heartbeats,
                commands=dict(self._commands),
                physics_steps=self._steps,
            )

    # -- physics and telemetry

    def _advance(self, now_ns: int) -> list[tuple[int, TrueState]]:
        """Run fixed-dt physics steps up to now_ns (under the lock)."""
        done: list[tuple[int, TrueState]] = []
        dt_ns, dt_s, params = self._dt_ns, self._dt_s, self.config.vehicle
        if now_ns - self._sim_ns > 1_000_000_000:
            # the clock jumped (paused process): skip ahead rather than replay
            self._sim_ns = now_ns - dt_ns
        while self._sim_ns + dt_ns <= now_ns:
            self._sim_ns += dt_ns
            cmd = self._autopilot.tick(self._sim_ns)
            self._command = cmd
            self._state = step(self._state, cmd.v_world_m_s, cmd.yaw_rate_rad_s, dt_s, params)
            self._steps += 1
            done.append((self._sim_ns, self._state))
        return done

    def _catch_up(self, now_ns: int) -> list[tuple[int, TrueState]]:
        """Open and not stepped, the physics steps up to now_ns before its state is read or a
        message changes what the autopilot commands (under the lock): each step sees the
        set point, mode and arming of its own time, as with a worker stepping at the rate."""
        if not self._catching_up or self.stopping.is_set():
            return []
        return self._advance(now_ns)

    def _stepped_hook(self, done: list[tuple[int, TrueState]]) -> None:
        """The on_step hook for each step done (outside the lock)."""
        if self._on_step is not None:
            for t_ns, s in done:
                self._on_step(t_ns, s)

    def advance(self, now_ns: int) -> TrueState:
        """Physics up to now_ns (the on_step hook sees each step); the state then."""
        with self._lock:
            done = self._advance(now_ns)
            state = self._state
        self._stepped_hook(done)
        return state

    def send_due(self, now_ns: int) -> None:
        """Send the heartbeat, telemetry and rangefinder readings that are due at now_ns."""
        beat = now_ns >= self._next_hb
        with self._lock:
            state = self._state
            mode = (self._autopilot.base_mode, self._autopilot.custom_mode,
                    self._autopilot.armed) if beat else None
        try:
            if mode is not None:
                self._next_hb = max(self._next_hb + self._hb_ns, now_ns)
                self._send_heartbeat(*mode)
            if now_ns >= self._next_tel:
                self._next_tel = max(self._next_tel + self._tel_ns, now_ns)
                self._send_telemetry(now_ns, state)
            for k, ds in enumerate(self.config.distance_sensors):
                if now_ns >= self._next_ds[k]:
                    self._next_ds[k] = max(self._next_ds[k] + self._ds_ns[k], now_ns)
                    self._send_distance(now_ns, state, ds)
        except OSError as e:
            if not self.stopping.is_set():  # else the port was closed under the send
                log.warning("emulator send failed: %s", e)

    def _sim_loop(self) -> None:
        while not self.stopping.is_set():
            now = self._clock.now_ns()
            self.advance(now)
            self.send_due(now)
            due = min(self._next_hb, self._next_tel, *self._next_ds)
            self._clock.wait_until_ns(min(due, self._clock.now_ns() + CATCH_UP_MAX_NS),
                                      self.stopping)

    def _boot_ms(self, now_ns: int) -> int:
        return ((now_ns - self._boot_ns) // 1_000_000) & 0xFFFFFFFF

    def _send_heartbeat(self, base_mode: int, custom_mode: int, armed: bool) -> None:
        status = MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY
        with self._send_lock:
            self._mav().heartbeat_send(
                MAV_TYPE_QUADROTOR, AUTOPILOT_ID[self._autopilot.flavour], base_mode,
                custom_mode, status,
            )

    def _send_telemetry(self, now_ns: int, s: TrueState) -> None:
        p, v = to_ned(s.position_m), to_ned(s.velocity_m_s)
        roll, pitch, _ = tilt_from_accel(s.accel_m_s2, s.yaw_rad)
        t_ms = self._boot_ms(now_ns)
        with self._send_lock:
            self._mav().local_position_ned_send(t_ms, p[0], p[1], p[2], v[0], v[1], v[2])
            # FLU -> FRD: roll kept, pitch and yaw (and their rates) negated
            self._mav().attitude_send(
                t_ms, roll, -pitch, yaw_to_ned(s.yaw_rad), 0.0, 0.0, yaw_to_ned(s.yaw_rate_rad_s)
            )

    def _send_distance(self, now_ns: int, s: TrueState, ds: DistanceSensorConfig) -> None:
        if self._range_provider is None:
            return
        d_m = self._range_provider(ds, s)
        if d_m is None or math.isnan(d_m):
            return  # no reading this cycle
        max_cm = round(ds.max_distance_m * 100)
        # beyond max_distance (or inf) is reported as max + 1 cm: nothing within range
        cur_cm = max_cm + 1 if d_m > ds.max_distance_m else max(0, round(d_m * 100))
        quality = 100 if cur_cm <= max_cm else 0
        with self._send_lock:
            self._mav().distance_sensor_send(
                self._boot_ms(now_ns), round(ds.min_distance_m * 100), max_cm, cur_cm,
                ds.sensor_type, ds.sensor_id, ds.orientation, 255,
                ds.horizontal_fov_rad, ds.vertical_fov_rad, (1.0, 0.0, 0.0, 0.0), quality,
            )

    # -- receive

    def _rx_loop(self) -> None:
        conn = self._conn
        while not self.stopping.is_set():
            try:
                # the next message, else wait for a datagram (what recv_match does, without
                # its per-message filters and clock reads)
                msg = conn.recv_msg()
                if msg is None:
                    conn.select(0.1)
                    continue
            except (OSError, ValueError) as e:
                if self.stopping.is_set():
                    return  # the port was closed under the read
                log.warning("emulator receive failed: %s", e)
                with self._lock:
                    self._bad_data += 1
                continue
            self._handle(msg)

    def _for_us(self, msg: Any) -> bool:
        target = int(getattr(msg, "target_system", 0))
        return target in (0, self.config.system_id)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            with self._lock:
                self._bad_data += 1
            return
        if kind.startswith("UNKNOWN_"):
            with self._lock:
                self._unknown += 1
            return
        if kind == "HEARTBEAT":
            peer = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
            with self._lock:
                self._peer_heartbeats += 1
                first = peer not in self._peers
                self._peers.add(peer)
                mode = (self._autopilot.base_mode, self._autopilot.custom_mode,
                        self._autopilot.armed)
            if first:
                # answer a new peer at once instead of at the next 1 Hz beat
                self._send_heartbeat(*mode)
            return
        if kind not in ("SET_POSITION_TARGET_LOCAL_NED", "SET_MODE", "COMMAND_LONG"):
            with self._lock:
                self._ignored += 1
            return
        if not self._for_us(msg):
            with self._lock:
                self._not_for_us += 1
            return
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_position_target(msg)
        elif kind == "SET_MODE":
            self._on_set_mode(msg)
        else:
            self._on_command_long(msg)

    def _on_position_target(self, msg: Any) -> None:
        sp = PositionTargetLocalNed(
            coordinate_frame=int(msg.coordinate_frame),
            type_mask=int(msg.type_mask),
            vx=float(msg.vx),
            vy=float(msg.vy),
            vz=float(msg.vz),
            yaw_rate=float(msg.yaw_rate),
        )
        now = self._clock.now_ns()
        with self._lock:
            done = self._catch_up(now)
            verdict = self._autopilot.on_position_target(sp, self._state.yaw_rad, now)
        self._stepped_hook(done)
        if verdict is not SetpointVerdict.ACCEPTED:
            log.debug("set point rejected: %s (frame %d, mask %d)", verdict.value,
                      sp.coordinate_frame, sp.type_mask)

    def _on_set_mode(self, msg: Any) -> None:
        now = self._clock.now_ns()
        with self._lock:
            done = self._catch_up(now)
            result = self._autopilot.request_mode_number(int(msg.custom_mode), now)
        self._stepped_hook(done)
        self._ack(MSG_ID_SET_MODE, MAV_RESULT_ACCEPTED if result.accepted else MAV_RESULT_DENIED,
                  msg)

    def _on_command_long(self, msg: Any) -> None:
        command = int(msg.command)
        now = self._clock.now_ns()
        with self._lock:
            done = self._catch_up(now)
            self._commands[command] = self._commands.get(command, 0) + 1
            ap = self._autopilot
            if command == MAV_CMD_DO_SET_MODE:
                name = decode_do_set_mode(ap.flavour, float(msg.param2), float(msg.param3))
                if name is None:
                    result = MAV_RESULT_DENIED
                else:
                    ok = ap.request_mode(name, now).accepted
                    result = MAV_RESULT_ACCEPTED if ok else MAV_RESULT_TEMPORARILY_REJECTED
            elif command == MAV_CMD_COMPONENT_ARM_DISARM:
                p1 = float(msg.param1)
                if p1 in (0.0, 1.0):
                    ap.set_armed(p1 == 1.0, now)
                    result = MAV_RESULT_ACCEPTED
                else:
                    result = MAV_RESULT_DENIED
            else:
                result = MAV_RESULT_UNSUPPORTED
        self._stepped_hook(done)
        self._ack(command, result, msg)

    def _ack(self, command: int, result: int, msg: Any) -> None:
        try:
            with self._send_lock:
                self._mav().command_ack_send(
                    command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                )
        except OSError as e:
            if not self.stopping.is_set():
                log.warning("emulator ack failed: %s", e)


class EmulatorGroup(LinkBase):
    """Stepped emulators of one world on one physics worker, in lock-step: each period every
    member advances to the same time, then `between(now_ns)` runs (the world sees everyone's
    new state), then each sends what is due. Opening the group opens every member."""

    def __init__(
        self,
        members: Sequence[AutopilotEmulator],
        *,
        physics_rate_hz: float,
        clock: Clock = MONOTONIC,
        between: Callable[[int], None] | None = None,
    ) -> None:
        super().__init__()
        if not (math.isfinite(physics_rate_hz) and physics_rate_hz > 0.0):
            raise ValueError(f"physics_rate_hz: must be finite and > 0, got {physics_rate_hz!r}")
        self.members = tuple(members)
        self._dt_ns = round(1e9 / physics_rate_hz)
        self._clock = clock
        self._between = between
        self.ticks = 0

    def _open(self) -> None:
        opened: list[AutopilotEmulator] = []
        try:
            for emu in self.members:
                emu.open()
                opened.append(emu)
        except Exception:
            for emu in opened:
                emu.close()
            raise
        now = self._clock.now_ns()
        for emu in self.members:
            emu.align(now)
        self.worker("ap-emu-group", self._run)

    def close(self) -> None:
        """Stop the physics worker, then close every member."""
        super().close()
        for emu in self.members:
            emu.close()

    def _run(self) -> None:
        while not self.stopping.is_set():
            now = self._clock.now_ns()
            for emu in self.members:
                emu.advance(now)
            if self._between is not None:
                self._between(now)
            for emu in self.members:
                emu.send_due(now)
            self.ticks += 1
            self._clock.wait_until_ns(self._clock.now_ns() + self._dt_ns, self.stopping)
