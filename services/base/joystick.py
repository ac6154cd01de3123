"""`joystick` service: the admittance loop of the haptic device at 1 kHz (paper eq. 2, 6, 7).

Every tick: read the pilot force f from the device, v_ref = command_velocity(f, field, params)
(eq. 7, or the strict projection), xi_ref = servo_reference(v_vehicle, field, params) (eq. 6,
the god-object) from the latest vehicle velocity, and command xi_ref to the device. At the
set-point rate (the `cmd/velocity` topic's) the latest v_ref goes out as a VelocitySetpoint
(stamped with the estimated vehicle clock); at `haptic_hz` a HapticState on `haptic`. The tick
itself is `dkb_common.core.joystick_step.step`; this module moves the bytes.

The tick stays light: a new Boundary is decoded, turned into a RangeField and its strict
constraints prepared in the subscriber callback, once per boundary; every tick reuses it.

Fail safe: with the boundary missing or stale (receipt older than the boundary topic's stale
limit, or its newest scan older than the scan and boundary limits together on the vehicle
clock), the state stale, no vehicle clock estimate, or a silent device, the tick uses
RangeField.empty() with unobserved bearings blocked: v_ref = 0 and xi_ref = 0, and the set
points say `boundary_active=False` (a hold is not the boundary limiting). The reason is logged
when a hold begins and when it clears, each change of reason within a hold (rate-limited) in
between, and shown in the status (`JoystickStats.fail_safe`, "" when flying).

Limits that follow the delay (`delay_limit`, on by default): v_max shrinks so that the distance
covered during the data's age at the vehicle (oldest fused scan, clock uncertainty, half the
clock exchanges' round trip, one set-point period, `tracking_lag_ms`) stays within
`delay_margin_m` (docs/boundary.md); the status shows the v_max in use and that age.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from dkb_common.config import ServiceConfig
from dkb_common.core.joystick_step import (
    ZERO3,
    Change,
    FailSafeHistory,
    FloatArray,
    HeldBoundary,
    StepInput,
    StepOutput,
    StepParams,
    fail_safe_line,
    fail_safe_text,
    in_contact,
    note_reason,
    prepare_boundary,
    setpoint_due,
    step,
)
from dkb_common.wire.messages import Boundary, HapticState, VehicleState, VelocitySetpoint
from dkb_common.wire.status import JoystickStats
from dkb_common.wire.topology import BOUNDARY, CMD_VELOCITY, HAPTIC, SCAN, STATE
from services.common.clock import Clock
from services.common.rate import RateMeter
from services.common.vehicle_clock import STARTUP_SYNCS, VehicleClock
from services.drivers.haptic import HapticDevice, UdpHapticDevice
from services.runtime import Service, service_clock

SETPOINT_HZ = CMD_VELOCITY.hz()  # the one set-point rate


@dataclass(frozen=True, kw_only=True)
class DeviceConfig:
    """Which haptic device driver to use and where it is."""

    kind: Literal["udp"] = "udp"
    host: str = "127.0.0.1"
    port: int
    workspace_m: tuple[float, float, float] = (0.06, 0.06, 0.06)
    stale_ms: float = 20.0  # no sample this long: the force counts as unknown (fail safe)

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise ValueError(f"port: {self.port} not in 1..65535")
        if not self.host:
            raise ValueError("host: must not be empty")
        if not all(math.isfinite(w) and w > 0 for w in self.workspace_m):
            raise ValueError(f"workspace_m: must be 3 numbers > 0, got {self.workspace_m!r}")
        if not (math.isfinite(self.stale_ms) and 1.0 <= self.stale_ms <= 1000.0):
            raise ValueError(f"stale_ms: {self.stale_ms!r} not in [1, 1000]")


DEVICE_KINDS: dict[str, Callable[[DeviceConfig, Clock], HapticDevice]] = {
    "udp": lambda c, clock: UdpHapticDevice(c.host, c.port, workspace_m=c.workspace_m,
                                            clock=clock),
}


@dataclass(frozen=True, kw_only=True)
class JoystickConfig(ServiceConfig):
    """Config of the `joystick` service."""

    k1: float = 0.1  # (m/s)/N, eq. 2
    k2: float = 0.1  # m/(m/s), eq. 2
    loop_hz: float = 1000.0
    haptic_hz: float = 100.0
    device: DeviceConfig
    clock_sync_period_s: float = 0.2
    # besides the steady cmd/velocity stream: a set point as soon as v_ref has moved this much
    # since the last one sent, those on change at most this often (0 turns it off)
    on_change_threshold_m_s: float = 0.01
    on_change_max_hz: float = 250.0
    # limits that follow the delay: v_max <= delay_margin_m / (the data's age at the vehicle)
    delay_limit: bool = True
    delay_margin_m: float = 0.1
    tracking_lag_ms: float = 250.0  # the vehicle's velocity time constant (vehicle_sim tau_s)
    # the longest one-way delay of the link to the vehicle: data this much older than the
    # topics' limits still flies (slower, by the delay limit) instead of failing safe
    max_link_delay_ms: float = 250.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.loop_hz) and 100.0 <= self.loop_hz <= 10_000.0):
            raise ValueError(f"loop_hz: {self.loop_hz!r} not in [100, 10000]")
        if not (math.isfinite(self.haptic_hz) and 0 < self.haptic_hz <= self.loop_hz):
            raise ValueError(f"haptic_hz: {self.haptic_hz!r} not in (0, loop_hz]")
        HAPTIC.check_rate(self.haptic_hz, "haptic_hz")
        if not (math.isfinite(self.clock_sync_period_s) and 0.05 <= self.clock_sync_period_s
                <= 60.0):
            raise ValueError(f"clock_sync_period_s: {self.clock_sync_period_s!r} not in [0.05, 60]")
        if not (math.isfinite(self.on_change_threshold_m_s) and self.on_change_threshold_m_s >= 0):
            raise ValueError(f"on_change_threshold_m_s: {self.on_change_threshold_m_s!r} must be "
                             "finite and >= 0")
        if not (math.isfinite(self.on_change_max_hz)
                and (self.on_change_max_hz == 0 or SETPOINT_HZ <= self.on_change_max_hz
                     <= self.loop_hz)):
            raise ValueError(f"on_change_max_hz: {self.on_change_max_hz!r} not 0 or in "
                             f"[{SETPOINT_HZ:g}, loop_hz]")
        if not (math.isfinite(self.delay_margin_m) and 0.0 < self.delay_margin_m <= 10.0):
            raise ValueError(f"delay_margin_m: {self.delay_margin_m!r} not in (0, 10]")
        if not (math.isfinite(self.max_link_delay_ms) and 0.0 <= self.max_link_delay_ms
                <= 5000.0):
            raise ValueError(f"max_link_delay_ms: {self.max_link_delay_ms!r} not in [0, 5000]")
        if not (math.isfinite(self.tracking_lag_ms) and 0.0 <= self.tracking_lag_ms <= 10_000.0):
            raise ValueError(f"tracking_lag_ms: {self.tracking_lag_ms!r} not in [0, 10000]")

    def step_params(self) -> StepParams:
        return StepParams(
            k1=self.k1,
            k2=self.k2,
            boundary_stale_ms=BOUNDARY.stale_ms(),
            scan_stale_ms=SCAN.stale_ms(),
            state_stale_ms=STATE.stale_ms(),
            device_stale_ms=self.device.stale_ms,
            startup_syncs=STARTUP_SYNCS,
            delay_margin_m=self.delay_margin_m if self.delay_limit else None,
            tracking_lag_ms=self.tracking_lag_ms,
            setpoint_hold_ms=1e3 / SETPOINT_HZ,
            link_delay_ms=self.max_link_delay_ms,
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class _Current:
    """The boundary in use: its message (for the stamps it carries) and its prepared field."""

    msg: Boundary
    held: HeldBoundary


class JoystickNode:
    """The service: device loop, set points, haptic state, boundary and state inputs."""

    def __init__(self, cfg: JoystickConfig, svc: Service, device: HapticDevice) -> None:
        self.cfg = cfg
        self.svc = svc
        self.device = device
        self.params = cfg.step_params()
        self._current: _Current | None = None
        self._rejected = 0
        self._history = FailSafeHistory()
        self._sp_period_ns = round(1e9 / SETPOINT_HZ)
        self._hp_period_ns = round(1e9 / cfg.haptic_hz)
        self._next_sp_ns = 0
        self._next_hp_ns = 0
        self._last_v: FloatArray | None = None  # the v_ref last sent
        self._last_change_ns: int | None = None  # when the last one on change was sent
        self._on_change = 0  # set points sent on change, between the stream's
        self._min_change_ns = (round(1e9 / cfg.on_change_max_hz) if cfg.on_change_max_hz > 0
                               else None)
        # what the last tick computed (read by the set-point and haptic outputs)
        self._out: StepOutput | None = None
        self._position_m: FloatArray = ZERO3
        self._xi_applied: FloatArray = ZERO3
        self._flying_on: _Current | None = None  # the boundary flown on; None failing safe
        self._state: VehicleState | None = None
        self._withheld = 0  # set-point periods before the vehicle clock was known
        self._sp_rate = RateMeter()
        self._age_max_ms: float | None = None  # flying, since start
        self._v_max_min: float | None = None
        self.cmd_out = svc.publisher(CMD_VELOCITY)
        self.haptic_out = svc.publisher(HAPTIC)
        self.state_in = svc.subscribe_latest(STATE)
        self.boundary_in = svc.subscribe(BOUNDARY, self._on_boundary)
        self.loop = svc.every(cfg.loop_hz, self.tick, name="tick")
        truth = cfg.vehicle_host_clock  # sim only: the estimate's error in the status
        self.vehicle_clock = VehicleClock(
            svc, cfg.clock_sync_period_s,
            truth=None if truth is None else service_clock(truth))
        svc.set_stats(self.stats)

    # boundary (Zenoh's thread): decode once, prepare once

    def _on_boundary(self, msg: Boundary, key: str) -> None:
        now = self.svc.clock.now_ns()
        try:
            held = prepare_boundary(msg, now, k1=self.cfg.k1, k2=self.cfg.k2)
        except ValueError as e:
            self._rejected += 1
            self.svc.warn.warning("boundary", f"{key}: unusable boundary: {e}", now)
            return
        self._current = _Current(msg=msg, held=held)

    # the 1 kHz tick

    def tick(self, now: int) -> None:
        sample = self.device.read()
        cur = self._current
        state = self.state_in.fresh()
        vc = self.vehicle_clock
        out = step(StepInput.at(
            now,
            force_n=sample.force_n if sample is not None else None,
            sample_rx_ns=sample.received_ns if sample is not None else None,
            boundary=cur.held if cur is not None else None,
            velocity_body_m_s=state.velocity_body_m_s if state is not None else None,
            state_stamp_ns=state.stamp_ns if state is not None else None,
            estimate=vc.estimate,
            clock_syncs=vc.syncs,
            rtt_ms=vc.rtt_ns() / 1e6,
        ), self.params)
        self._xi_applied = self.device.command(out.xi_ref_m)
        self._out, self._state = out, state
        self._position_m = sample.position_m if sample is not None else ZERO3
        self._flying_on = None if out.fail is not None else cur
        if out.fail is not self._history.current:
            self._note(out, now)
        if out.age_ms is not None:
            self._age_max_ms = max(out.age_ms, self._age_max_ms or 0.0)
        if out.v_max_m_s is not None:
            self._v_max_min = min(out.v_max_m_s, self._v_max_min or math.inf)
        due, changed = self._setpoint_due(now, out)
        if due:
            if not changed:
                self._next_sp_ns = max(self._next_sp_ns + self._sp_period_ns, now)
            if self._publish_setpoint(now) and changed:
                self._on_change += 1
                self._last_change_ns = now
        if now >= self._next_hp_ns:
            self._next_hp_ns = max(self._next_hp_ns + self._hp_period_ns, now)
            self._publish_haptic(now)

    def _note(self, out: StepOutput, now: int) -> None:
        was = self._history.current
        self._history, change = note_reason(self._history, out.fail)
        line = fail_safe_line(change, was, out.fail)
        if line is None:
            return
        if change is Change.CHANGED:  # may flap at the tick rate: per pair of reasons
            self.svc.warn.warning(f"fail safe: {was} -> {out.fail}", line, now)
        elif change is Change.STARTED:
            self.svc.log.warning("%s", line)
        else:
            self.svc.log.info("%s", line)

    # outputs

    def _setpoint_due(self, now: int, out: StepOutput) -> tuple[bool, bool]:
        if self._min_change_ns is None:
            return now >= self._next_sp_ns, False
        return setpoint_due(now, next_periodic_ns=self._next_sp_ns,
                            last_change_ns=self._last_change_ns, last_sent_v=self._last_v,
                            v_ref=out.v_ref_m_s, threshold_m_s=self.cfg.on_change_threshold_m_s,
                            min_interval_ns=self._min_change_ns)

    def _publish_setpoint(self, now: int) -> bool:
        """Send the set point of the last tick; False when withheld (no vehicle clock yet)."""
        est = self.vehicle_clock.estimate
        if est is None:
            # no set point before the vehicle clock is known: its vehicle_stamp_ns would be a
            # base-clock time, which the executor can only drop; the vehicle holds meanwhile
            self._withheld += 1
            return False
        out, cur, state = self._out, self._flying_on, self._state
        stamps: list[tuple[str, int]] = []
        b_stamp = 0
        if cur is not None:
            stamps.extend(cur.msg.scan_stamps)
            b_stamp = cur.msg.stamp_ns
        if state is not None:
            stamps.append((state.source, state.stamp_ns))
        msg = VelocitySetpoint(
            source=self.svc.source,
            seq=self.cmd_out.next_seq(),
            stamp_ns=now,
            vehicle_stamp_ns=max(0, est.to_remote_ns(now)),
            velocity_body_m_s=out.v_ref_m_s if out is not None else ZERO3,
            yaw_rate_rad_s=0.0,
            boundary_active=out is not None and out.active,
            boundary_stamp_ns=b_stamp,
            fail_safe=fail_safe_text(out),
            input_stamps=tuple(stamps),
        )
        self.cmd_out.put(msg)
        self._sp_rate.mark(now)
        self._last_v = msg.velocity_body_m_s  # validated, read-only
        return True

    def _publish_haptic(self, now: int) -> None:
        out = self._out
        self.haptic_out.put(HapticState(
            source=self.svc.source,
            seq=self.haptic_out.next_seq(),
            stamp_ns=now,
            position_m=self._position_m,
            force_n=out.force_n if out is not None else ZERO3,
            servo_ref_m=self._xi_applied,
            v_ref_m_s=out.v_ref_m_s if out is not None else ZERO3,
            in_contact=out is not None and in_contact(out.xi_ref_m, out.xi_free_m),
        ))

    # status

    def stats(self) -> JoystickStats:
        h = self._history
        timing = self.loop.timing()  # the loop keeps the run times of its last 1000 ticks
        tick_us = None if timing is None else (timing.tick_us_p50, timing.tick_us_p99,
                                               timing.tick_us_max)
        dev = self.device.counters()
        cur = self._current
        out = self._out
        return JoystickStats(
            fail_safe=h.current.value if h.current is not None else "",
            fail_safe_episodes=h.episodes,
            fail_safe_counts=h.counts,
            first_fail_safe=h.first.value if h.first is not None else "",
            clock=self.vehicle_clock.stats(),
            tick_us_p50=tick_us[0] if tick_us is not None else None,
            tick_us_p99=tick_us[1] if tick_us is not None else None,
            tick_us_max=tick_us[2] if tick_us is not None else None,
            setpoints=self._sp_rate.count,
            setpoints_withheld=self._withheld,
            setpoints_on_change=self._on_change,
            setpoint_hz=self._sp_rate.hz(),
            device_samples=dev.samples,
            device_bad_datagrams=dev.bad_datagrams,
            device_old_datagrams=dev.old_datagrams,
            device_send_errors=dev.send_errors,
            device_last_error=dev.last_error[:1024],
            boundary_rejected=self._rejected,
            boundary_seq=cur.msg.seq if cur is not None else None,
            boundary_segments=len(cur.msg.segments) if cur is not None else None,
            boundary_compensation_ms=cur.msg.compensation_s * 1e3 if cur is not None else None,
            delay_limit=self.cfg.delay_limit,
            v_max_m_s=out.v_max_m_s if out is not None else None,
            v_max_min_m_s=self._v_max_min,
            delay_age_ms=out.age_ms if out is not None else None,
            delay_age_max_ms=self._age_max_ms,
        )

    def run(self) -> int:
        with self.device:
            return self.svc.run()


def run_joystick(cfg: JoystickConfig) -> int:
    with Service(cfg.identity, cfg.session, host_clock=cfg.host_clock,
                 realtime=cfg.realtime) as svc:
        device = DEVICE_KINDS[cfg.device.kind](cfg.device, svc.clock)
        return JoystickNode(cfg, svc, device).run()
