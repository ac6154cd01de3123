"""`velocity_executor`: the onboard owner of the MAVLink link to the flight controller.

Set points from `cmd/velocity` are judged by the deadman (dkb_common/core/deadman.py); the deadman's
tick output (zero velocity once no fresh set point came within watchdog_ms) is streamed as
SET_POSITION_TARGET_LOCAL_NED at stream_hz. The executor engages the velocity mode (ArduPilot
GUIDED at once, PX4 OFFBOARD after a pre-stream; dkb_common/core/engage.py), arms if configured,
publishes VehicleState on `state` (dkb_common/core/telemetry.py), each DISTANCE_SENSOR as a
one-ray RangeScan on `scan/<sensor_id>` (dkb_common/core/rangefinder.py), and serves `clock`.

The onboard guard (dkb_common/core/guard.py, `guard = true` by default) limits every output by
the boundary's rule on this vehicle's fresh scans: `scan/*` of its own side and the
rangefinder scans it makes itself, fed straight in. The executor serves its `[dkb]` table on
`dkb_params` for the boundary's start check.

The parts below each do one job and take their link, clock and outputs as arguments, so the
unit tests drive them in one process with a fake link; `run_velocity_executor` wires them to
a Service.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import zenoh

from dkb_common.config import ServiceConfig
from dkb_common.core.boundary_fusion import NO_SCANS, HeldScans, held_scan, keep_scan
from dkb_common.core.deadman import (
    Accepted,
    DeadmanParams,
    DeadmanState,
    SetpointLimits,
    Verdict,
    admit,
    limit_speed,
    rise_cap_m_s,
    safe_output,
    setpoint_from_msg,
    tick,
)
from dkb_common.core.dkb_table import DKBTable
from dkb_common.core.engage import (
    CONFIG_FLAVOURS,
    EngageParams,
    EngageState,
    Request,
    StreamState,
    after_send,
    engage_result,
    engage_step,
)
from dkb_common.core.frames import Vec3
from dkb_common.core.guard import NO_VIEW, GuardView, guard, guard_view, strict_params
from dkb_common.core.rangefinder import SonarConfig, find_sonar, sonar_scan
from dkb_common.core.telemetry import TelemetryState, link_ok, telemetry_step, vehicle_state
from dkb_common.protocols.mavlink import DistanceSample, LinkSample
from dkb_common.wire.messages import (
    DKBParamsReply,
    InputCounters,
    RangeScan,
    Record,
    VehicleState,
    VelocitySetpoint,
)
from dkb_common.wire.status import ExecutorStats
from dkb_common.wire.topology import CMD_VELOCITY, DKB_PARAMS, SCAN, STATE
from services.common.clock import Clock
from services.drivers.mavlink_link import AutopilotLink, MavlinkLink
from services.runtime import RateLimitedLog, Service

NOTE_CUT_M_S = 0.1  # a guard cut this large is logged (rate-limited) with the scans behind it
ENGAGE_HZ = 2.0  # engage loop; each mode/arm request waits up to COMMAND_TIMEOUT_S
COMMAND_TIMEOUT_S = 0.4
URL_PREFIXES = ("udpout:", "udpin:", "tcp:", "/dev/")


@dataclass(frozen=True, kw_only=True)
class VelocityExecutorConfig(ServiceConfig):
    """velocity_executor keys (units in the names)."""

    mavlink_url: str = "udpout:127.0.0.1:14550"  # or udpin:/tcp:HOST:PORT, or /dev/ttyACM0
    baud: int = 921600  # serial links only
    flavour: str = "auto"  # "auto": from the HEARTBEAT; or "px4" / "ardupilot"
    stream_hz: float = 50.0  # SET_POSITION_TARGET_LOCAL_NED rate, >= 20
    watchdog_ms: int = 200  # no fresh set point this long -> zero velocity (hold)
    max_age_ms: int = 300  # a set point whose vehicle_stamp_ns is older is dropped
    max_future_ms: int = 50  # a stamp further ahead is a clock-offset error: dropped
    source_forget_ms: int = 2000  # a source silent this long may restart its seq
    max_speed_m_s: float = 3.0  # set points faster than this are dropped (over_limit)
    max_yaw_rate_rad_s: float = 2.0  # likewise for |yaw rate|
    # the commanded speed rises at most this fast, the vehicle's own acceleration (after a
    # hold it ramps up from zero); a lower speed goes out at once. 0: no limit
    max_accel_m_s2: float = 2.0
    # the set points may reach the autopilot up to this much later than the one before them
    # (a busy onboard computer, its UDP stack): rises are spread so that no window of one
    # stream period at the autopilot sees more than max_accel_m_s2 * period (a sustained rise
    # then runs at max_accel * period / (period + late); rise_cap_m_s)
    setpoint_late_ms: float = 10.0
    arm: bool = False  # arm the vehicle when it is disarmed
    engage_mode: bool = True  # switch to GUIDED (ArduPilot) / OFFBOARD (PX4)
    reengage: bool = True  # engage again when the vehicle leaves the mode (e.g. a failsafe)
    px4_prestream_ms: int = 1200  # stream this long before asking PX4 for OFFBOARD
    engage_retry_ms: int = 1000  # wait between mode or arm requests
    state_hz: float = 50.0  # VehicleState publishing (each new LOCAL_POSITION_NED once)
    link_timeout_ms: int = 3000  # no HEARTBEAT or LOCAL_POSITION_NED this long: link lost
    sonar: tuple[SonarConfig, ...] = field(
        default_factory=lambda: (SonarConfig(sensor_id="sonar"),)
    )
    # the onboard guard: every set point limited by the boundary's rule on the newest onboard
    # scans before it goes out; false: off (for comparisons only)
    guard: bool = True
    # the DKB parameters: the same [dkb] table as the boundary's (checked by it at start)
    dkb: DKBTable = field(default_factory=DKBTable)

    def __post_init__(self) -> None:
        url = self.mavlink_url
        if not (url.startswith(URL_PREFIXES) or url.upper().startswith("COM")):
            raise ValueError(f"mavlink_url: expected udpout:HOST:PORT, udpin:HOST:PORT, "
                             f"tcp:HOST:PORT or a serial device like /dev/ttyACM0, got {url!r}")
        if not 1200 <= self.baud <= 10_000_000:
            raise ValueError(f"baud: {self.baud} not in [1200, 10000000]")
        if self.flavour not in CONFIG_FLAVOURS:
            raise ValueError(f"flavour: {self.flavour!r} not one of auto, px4, ardupilot")
        if not (math.isfinite(self.stream_hz) and 20.0 <= self.stream_hz <= 500.0):
            raise ValueError(f"stream_hz: {self.stream_hz} not in [20, 500]")
        if not (math.isfinite(self.state_hz) and 0.0 < self.state_hz <= 500.0):
            raise ValueError(f"state_hz: {self.state_hz} not in (0, 500]")
        STATE.check_rate(self.state_hz, "state_hz")
        if self.watchdog_ms * self.stream_hz <= 1000.0:
            raise ValueError(f"watchdog_ms: {self.watchdog_ms} must exceed one stream period")
        self.limits()  # validates max_speed_m_s, max_yaw_rate_rad_s
        if not (math.isfinite(self.max_accel_m_s2) and 0.0 <= self.max_accel_m_s2 <= 100.0):
            raise ValueError(f"max_accel_m_s2: {self.max_accel_m_s2!r} not in [0, 100]")
        if not (math.isfinite(self.setpoint_late_ms) and 0.0 <= self.setpoint_late_ms <= 1000.0):
            raise ValueError(f"setpoint_late_ms: {self.setpoint_late_ms!r} not in [0, 1000]")
        for name in ("px4_prestream_ms", "engage_retry_ms", "link_timeout_ms"):
            value = getattr(self, name)
            if value <= 0:
                raise ValueError(f"{name}: must be > 0, got {value}")
        self.deadman_params()  # validates watchdog_ms, max_age_ms, ...
        self.engage_params()
        ids = [s.sensor_id for s in self.sonar]
        if len(set(ids)) != len(ids):
            raise ValueError(f"sonar: sensor_id used twice in {ids}")

    def deadman_params(self) -> DeadmanParams:
        return DeadmanParams(
            watchdog_ms=self.watchdog_ms,
            max_age_ms=self.max_age_ms,
            max_future_ms=self.max_future_ms,
            source_forget_ms=self.source_forget_ms,
        )

    def limits(self) -> SetpointLimits:
        return SetpointLimits(
            max_speed_m_s=self.max_speed_m_s, max_yaw_rate_rad_s=self.max_yaw_rate_rad_s
        )

    def engage_params(self) -> EngageParams:
        return EngageParams(
            flavour=self.flavour,
            engage_mode=self.engage_mode,
            reengage=self.reengage,
            arm=self.arm,
            px4_prestream_ms=self.px4_prestream_ms,
            retry_ms=self.engage_retry_ms,
        )


# --------------------------------------------------------------------------- the parts

M_contra = TypeVar("M_contra", bound=Record, contravariant=True)


class Sink(Protocol[M_contra]):
    """Where a part puts its messages: a runtime `Output`, or a test's list."""

    def next_seq(self) -> int: ...

    def put(self, msg: M_contra) -> None: ...


@dataclass(frozen=True, kw_only=True)
class Reporting:
    """How the parts log: the service's logger, its rate-limited warnings and stop event."""

    log: logging.Logger
    warn: RateLimitedLog
    stopping: threading.Event


class SetpointIntake:
    """cmd/velocity -> the deadman (`admit`): the last accepted set point and the drop counts."""

    def __init__(self, cfg: VelocityExecutorConfig, rep: Reporting) -> None:
        self._params = cfg.deadman_params()
        self._limits = cfg.limits()
        self._rep = rep
        self._lock = threading.Lock()
        self._state = DeadmanState()
        self.accepted = 0
        self.dropped: dict[Verdict, int] = {
            v: 0 for v in Verdict if v is not Verdict.ACCEPT
        }

    def offer(self, msg: VelocitySetpoint, now_ns: int) -> bool:
        """Judge one decoded set point received at now_ns; True if accepted."""
        with self._lock:
            self._state, verdict = admit(
                self._state, setpoint_from_msg(msg), now_ns, self._params, self._limits
            )
            if verdict is Verdict.ACCEPT:
                self.accepted += 1
            else:
                self.dropped[verdict] += 1
        if verdict is not Verdict.ACCEPT:
            reason = verdict.value
            self._rep.warn.warning(f"drop:{reason}", f"set point from {msg.source} seq "
                                   f"{msg.seq} dropped: {reason}", now_ns)
        return verdict is Verdict.ACCEPT

    def last(self) -> Accepted | None:
        with self._lock:
            return self._state.last


class OnboardGuard:
    """The onboard guard: the newest scans of this vehicle (scan/* and the executor's own
    rangefinders) and the limit of each output by `guard` (dkb_common/core/guard.py)."""

    def __init__(self, cfg: VelocityExecutorConfig, source: str, rep: Reporting) -> None:
        self.on = cfg.guard
        # made once: a field keeps the constraints of the params object last asked for
        self.params = strict_params(cfg.dkb.params())
        self.stale_ms = SCAN.stale_ms()  # the scan topic's fresh limit
        self._source = source
        self._rep = rep
        self._lock = threading.Lock()
        self._held: HeldScans = NO_SCANS
        self._view: GuardView = NO_VIEW
        self.cuts = 0
        self.cut_sum_m_s = 0.0
        self.cut_max_m_s = 0.0
        self.blocked = 0
        self.unusable = 0
        self.scan_age_ms: float | None = None
        self.blocking = False

    def on_scan(self, scan: RangeScan, key: str, now_ns: int) -> None:
        """A scan from scan/* (Zenoh thread); the executor's own come through `feed`."""
        if scan.source == self._source:
            return  # one of ours, already fed
        sensor = key.rsplit("/", 1)[-1]
        if scan.sensor_id != sensor:
            self.unusable += 1
            self._rep.warn.warning(f"guard:{sensor}", f"{key}: sensor_id {scan.sensor_id!r} "
                                   "does not match", now_ns)
            return
        self.feed(scan, now_ns)

    def feed(self, scan: RangeScan, now_ns: int) -> None:
        """Hold a scan and build the field of the fresh ones (once per new scan)."""
        if not self.on:
            return
        try:  # the same readings as the held scan's keep its field
            h = held_scan(scan, self._held.get(scan.sensor_id))
        except ValueError as e:
            self.unusable += 1
            self._rep.warn.warning(f"guard:{scan.sensor_id}", f"unusable scan: {e}", now_ns)
            return
        with self._lock:
            self._held, kept = keep_scan(self._held, h)
            if kept:
                self._view = guard_view(self._held, now_ns, self.stale_ms, self.params,
                                        self._view)

    def apply(self, v: Vec3, r: float, now_ns: int) -> tuple[Vec3, float]:
        """The output limited by the guard (unchanged when off): (velocity, yaw rate)."""
        if not self.on:
            return v, r
        with self._lock:
            self._view = view = guard_view(self._held, now_ns, self.stale_ms, self.params,
                                           self._view)
        oldest = view.oldest_stamp_ns
        self.scan_age_ms = None if oldest is None else max(0.0, (now_ns - oldest) / 1e6)
        res = guard(v, view.field, self.params)
        if res.blocked != self.blocking:
            if res.blocked:
                self._rep.log.warning("guard: no fresh scan: holding")
            else:
                self._rep.log.info("guard: fresh scans again")
            self.blocking = res.blocked
        if res.blocked:
            if v != (0.0, 0.0, 0.0):
                self.blocked += 1
            return res.velocity_m_s, 0.0
        if res.reason is not None:
            self.cuts += 1
            self.cut_sum_m_s += res.cut_m_s
            self.cut_max_m_s = max(self.cut_max_m_s, res.cut_m_s)
            if res.cut_m_s >= NOTE_CUT_M_S:
                ages = ", ".join(f"{sensor} {(now_ns - stamp) / 1e6:.0f} ms"
                                 for sensor, stamp in view.scans)
                self._rep.warn.warning("guard:cut", f"guard cut {res.cut_m_s:.2f} m/s "
                                       f"(scans: {ages})", now_ns)
        return res.velocity_m_s, r


class VelocityStream:
    """The deadman's tick output to the autopilot, from the stream loop and on each accept."""

    def __init__(
        self, cfg: VelocityExecutorConfig, intake: SetpointIntake, link: AutopilotLink,
        rep: Reporting, onboard_guard: OnboardGuard | None = None,
    ) -> None:
        self._params = cfg.deadman_params()
        self._guard = onboard_guard
        self._watchdog_ms = cfg.watchdog_ms
        self._intake = intake
        self._link = link
        self._rep = rep
        self._lock = threading.Lock()  # one send at a time, in order
        self.state = StreamState()
        self.holding = True
        self.holds = 0  # fresh -> hold transitions (watchdog trips)
        self._a_max = cfg.max_accel_m_s2
        # rises are limited within every window of one stream period (rise_cap_m_s)
        self._window_ns = round(1e9 / cfg.stream_hz)
        self._late_ns = round(cfg.setpoint_late_ms * 1e6)
        self._sent: deque[tuple[int, float]] = deque(maxlen=64)  # (when, speed) sent
        self.rise_limited = 0  # outputs whose speed rise was cut to max_accel_m_s2

    def send(self, now_ns: int) -> None:
        with self._lock:
            v, r, held = safe_output(tick(self._intake.last(), now_ns, self._params))
            if self._guard is not None:
                v, r = self._guard.apply(v, r, now_ns)
            limited = limit_speed(v, rise_cap_m_s(self._sent, now_ns, self._a_max,
                                                  self._window_ns, self._late_ns))
            self.rise_limited += limited != v
            v = limited
            if held != self.holding:
                if held:
                    self.holds += 1
                    self._rep.log.info("no fresh set point within %d ms: holding",
                                       self._watchdog_ms)
                else:
                    self._rep.log.info("set points fresh: streaming them")
                self.holding = held
            if self._link.autopilot is None:
                return
            self._sent.append((now_ns, math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])))
            try:
                self._link.send_velocity(v, r)
            except (OSError, RuntimeError, ValueError) as e:
                self.state = after_send(self.state, now_ns, ok=False)
                self._rep.warn.warning("send", f"set point send failed: {e}", now_ns)
                return
            self.state = after_send(self.state, now_ns, ok=True)


class StateReporter:
    """Link health and VehicleState on `state`, from the state loop."""

    def __init__(
        self, cfg: VelocityExecutorConfig, link: AutopilotLink, out: Sink[VehicleState],
        source: str, rep: Reporting, holding: Callable[[], bool] = lambda: False,
    ) -> None:
        self._timeout_ms = cfg.link_timeout_ms
        self._holding = holding
        self._url = cfg.mavlink_url
        self._link = link
        self._out = out
        self._source = source
        self._rep = rep
        self.state = TelemetryState()

    def publish(self, now_ns: int) -> None:
        info, lp, att = self._link.autopilot, self._link.local_position(), self._link.attitude()
        was = self.state.link
        self.state, due = telemetry_step(self.state, info, lp, att, now_ns, self._timeout_ms)
        if self.state.link is not was:
            log = self._rep.log.info if self.state.link_ok else self._rep.log.warning
            log("MAVLink link %s (%s)", self.state.link.value, self._url)
        if due and lp is not None and att is not None:
            self._out.put(vehicle_state(lp, att, info, link_ok=self.state.link_ok,
                                        source=self._source, seq=self._out.next_seq(),
                                        holding=self._holding()))


class SonarRelay:
    """Each mapped DISTANCE_SENSOR as a one-ray scan on scan/<sensor_id> (link receive thread)."""

    def __init__(
        self, sonars: tuple[SonarConfig, ...], outs: Mapping[str, Sink[RangeScan]], source: str,
        rep: Reporting, feed: Callable[[RangeScan, int], None] | None = None,
    ) -> None:
        self._feed = feed
        self._sonars = sonars
        self._outs = outs
        self._source = source
        self._rep = rep
        self.published = 0
        self.unmapped = 0
        self.unsupported = 0

    def on_sample(self, sample: LinkSample) -> None:
        if not isinstance(sample, DistanceSample):
            return
        sonar = find_sonar(self._sonars, sample)
        if sonar is None:
            self.unmapped += 1
            return
        out = self._outs[sonar.sensor_id]
        scan = sonar_scan(sonar, sample, source=self._source, seq=out.next_seq())
        if scan is None:
            self.unsupported += 1
            self._rep.warn.warning("sonar", f"DISTANCE_SENSOR {sample.sensor_id}: orientation "
                                   f"{sample.orientation} unsupported", sample.recv_ns)
            return
        if self._feed is not None:
            self._feed(scan, sample.recv_ns)  # the guard: straight in, no link
        if self._rep.stopping.is_set():
            return  # shutting down: the publishers are going away
        try:
            out.put(scan)
        except zenoh.ZError:
            if not self._rep.stopping.is_set():
                raise
            return
        self.published += 1


class Engager:
    """Mode and arm requests (`engage_step`), from the engage loop; requests block on the ack."""

    def __init__(
        self, cfg: VelocityExecutorConfig, link: AutopilotLink, stream: VelocityStream,
        rep: Reporting,
    ) -> None:
        self._params = cfg.engage_params()
        self._timeout_ms = cfg.link_timeout_ms
        self._link = link
        self._stream = stream
        self._rep = rep
        self.state = EngageState()

    def engage(self, now_ns: int) -> None:
        info = self._link.autopilot
        ok = link_ok(info, self._link.local_position(), now_ns, self._timeout_ms)
        self.state, action = engage_step(
            self.state, info, link_ok=ok, stream_since_ns=self._stream.state.since_ns,
            now_ns=now_ns, params=self._params,
        )
        if self.state.flavour_mismatch:
            self._rep.warn.warning("flavour", self.state.note, now_ns)
        if action is None:
            return
        if action.request is Request.SET_MODE:
            ok = self._link.set_mode(action.mode, timeout_s=COMMAND_TIMEOUT_S)
            if ok:
                self._rep.log.info("%s accepted by the autopilot", action.mode)
            else:
                self._rep.warn.warning("mode", f"{action.mode} refused by the autopilot", now_ns)
        else:
            ok = self._link.arm(timeout_s=COMMAND_TIMEOUT_S)
            if ok:
                self._rep.log.info("armed")
            else:
                self._rep.warn.warning("arm", "arming refused by the autopilot", now_ns)
        self.state = engage_result(self.state, action, ok)


# --------------------------------------------------------------------------- the executor


class VelocityExecutor:
    """The parts wired to one link; the service (or a test) calls the methods from its loops."""

    def __init__(
        self,
        cfg: VelocityExecutorConfig,
        link: AutopilotLink,
        *,
        clock: Clock,
        source: str,
        state_out: Sink[VehicleState],
        scan_outs: Mapping[str, Sink[RangeScan]],
        rep: Reporting,
    ) -> None:
        self.cfg = cfg
        self.link = link
        self._clock = clock
        self.intake = SetpointIntake(cfg, rep)
        self.guard = OnboardGuard(cfg, source, rep)
        self.velocity = VelocityStream(cfg, self.intake, link, rep, self.guard)
        self.state = StateReporter(cfg, link, state_out, source, rep,
                                   holding=lambda: self.velocity.holding)
        self.sonar = SonarRelay(cfg.sonar, scan_outs, source, rep, feed=self.guard.feed)
        self._source = source
        self.engager = Engager(cfg, link, self.velocity, rep)
        link.add_listener(self.sonar.on_sample)

    def on_setpoint(self, msg: VelocitySetpoint, _key: str = "") -> None:
        """A decoded set point (Zenoh thread): forwarded at once when accepted."""
        now = self._clock.now_ns()
        if self.intake.offer(msg, now):
            self.velocity.send(now)  # the stream loop keeps the autopilot fed

    def on_scan(self, scan: RangeScan, key: str) -> None:
        """A scan of this vehicle from scan/* (Zenoh thread), for the guard."""
        self.guard.on_scan(scan, key, self._clock.now_ns())

    def dkb_params(self, _payload: bytes | None = None) -> DKBParamsReply:
        """The answer on `dkb_params`: this executor's [dkb] table."""
        return DKBParamsReply(source=self._source, stamp_ns=max(0, self._clock.now_ns()),
                              params=self.cfg.dkb.wire())

    def stream(self, now_ns: int) -> None:
        self.velocity.send(now_ns)

    def publish_state(self, now_ns: int) -> None:
        self.state.publish(now_ns)

    def engage(self, now_ns: int) -> None:
        self.engager.engage(now_ns)

    def stats(self, setpoints: InputCounters | None = None) -> ExecutorStats:
        """The status record; `setpoints`: the cmd/velocity input's counters (decode drops)."""
        info = self.link.autopilot
        intake, dropped = self.intake, dict(self.intake.dropped)
        stream, eng = self.velocity.state, self.engager.state
        g = self.guard
        return ExecutorStats(
            setpoints_accepted=intake.accepted,
            setpoints_reordered=0 if setpoints is None else setpoints.dropped_stale,
            dropped_invalid=0 if setpoints is None else setpoints.invalid,
            dropped_non_finite=dropped[Verdict.NON_FINITE],
            dropped_stale=dropped[Verdict.STALE],
            dropped_future=dropped[Verdict.FUTURE],
            dropped_out_of_order=dropped[Verdict.OUT_OF_ORDER],
            dropped_over_limit=dropped[Verdict.OVER_LIMIT],
            stream_sent=stream.sent,
            stream_send_errors=stream.send_errors,
            holding=self.velocity.holding,
            rise_limited=self.velocity.rise_limited,
            holds=self.velocity.holds,
            link=self.state.state.link.value,
            link_malformed=self.link.stats().malformed,
            autopilot=None if info is None else info.flavour,
            mode=None if info is None else (info.mode or str(info.custom_mode)),
            armed=None if info is None else info.armed,
            engage=eng.note,
            mode_accepted=eng.mode_accepted,
            arms=eng.arms,
            requests_refused=eng.refused,
            sonar_published=self.sonar.published,
            sonar_unmapped=self.sonar.unmapped,
            sonar_unsupported=self.sonar.unsupported,
            guard=g.on,
            guard_cuts=g.cuts,
            guard_cut_mean_m_s=g.cut_sum_m_s / g.cuts if g.cuts else 0.0,
            guard_cut_max_m_s=g.cut_max_m_s,
            guard_blocked=g.blocked,
            guard_scan_age_ms=g.scan_age_ms,
            guard_scans_unusable=g.unusable,
        )


def run_velocity_executor(cfg: VelocityExecutorConfig) -> int:
    with Service(cfg.identity, cfg.session, host_clock=cfg.host_clock) as svc:
        link = MavlinkLink(
            cfg.mavlink_url,
            baud=cfg.baud,
            clock=svc.clock,
            link_lost_after_s=cfg.link_timeout_ms / 1000.0,
        )
        ex = VelocityExecutor(
            cfg, link, clock=svc.clock, source=svc.source,
            state_out=svc.publisher(STATE),
            scan_outs={s.sensor_id: svc.publisher(SCAN, sensor=s.sensor_id) for s in cfg.sonar},
            rep=Reporting(log=svc.log, warn=svc.warn, stopping=svc.stop_event),
        )
        setpoints = svc.subscribe(CMD_VELOCITY, ex.on_setpoint)
        if cfg.guard:
            # every sensor of this vehicle on its side, but its own rangefinders' (fed directly)
            svc.subscribe(SCAN, ex.on_scan, remote_only=True)
        svc.queryable(DKB_PARAMS, ex.dkb_params)
        svc.set_stats(lambda: ex.stats(setpoints.counters()))
        svc.every(cfg.stream_hz, ex.stream, name="stream")
        svc.every(cfg.state_hz, ex.publish_state, name="state")
        svc.every(ENGAGE_HZ, ex.engage, name="engage")
        svc.serve_clock()
        try:
            link.open()
        except OSError as e:
            svc.log.error("cannot open MAVLink link %s: %s", cfg.mavlink_url, e)
            return 1
        svc.log.info("MAVLink on %s (flavour %s), streaming at %.0f Hz", cfg.mavlink_url,
                     cfg.flavour, cfg.stream_hz)
        try:
            return svc.run()
        finally:
            link.close()
