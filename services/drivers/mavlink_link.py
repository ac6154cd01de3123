"""Companion-computer side of the MAVLink link to a PX4 or ArduPilot flight controller.

Telemetry is converted to dkb frames on arrival (world NWU, body FLU, yaw CCW about +z);
velocity commands are body FLU and leave as SET_POSITION_TARGET_LOCAL_NED in the body frame
the detected autopilot expects (PX4 BODY_NED = 8, ArduPilot BODY_OFFSET_NED = 9).
`AutopilotLink` is what the velocity executor uses of a link; `MavlinkLink` implements it.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, Protocol

from dkb_common.core.frames import Vec3
from dkb_common.protocols.mavlink import (
    MAV_AUTOPILOT_INVALID,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_RESULT_ACCEPTED,
    MAV_STATE_ACTIVE,
    MAV_TYPE_ONBOARD_CONTROLLER,
    AttitudeSample,
    AutopilotInfo,
    DistanceSample,
    Flavour,
    LinkSample,
    LocalPositionSample,
    attitude_from_msg,
    autopilot_from_heartbeat,
    distance_from_msg,
    local_position_from_msg,
    mode_command_params,
    velocity_setpoint_fields,
)
from services.common.clock import MONOTONIC, Clock
from services.common.lifecycle import Link, LinkBase

log = logging.getLogger(__name__)
RX_WAIT_S = 0.1  # the receive thread's longest wait for the port


def load_mavutil() -> ModuleType:
    """Import pymavlink.mavutil speaking MAVLink 2 (MAVLINK20=1 must precede the import)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        # imported earlier without MAVLINK20: reload the dialect as MAVLink 2
        mavutil.set_dialect("common")
    module: ModuleType = mavutil
    return module


def next_message(conn: Any) -> Any:
    """The next message (or BAD_DATA) on a pymavlink connection, None when none is complete.

    mavutil's recv_msg without its post_message: the per-system store of every message (two
    copies of each DISTANCE_SENSOR, keyed by its instance) and the loss counts, which this
    link does not use.
    """
    data = conn.recv(conn.mav.bytes_needed())
    if data and conn.first_byte:
        conn.auto_mavlink_version(data)
    return conn.mav.parse_char(data)


# ---------------------------------------------------------------- the link


@dataclass
class LinkStats:
    """Counters of what the receive thread saw."""

    received: dict[str, int] = field(default_factory=dict)
    malformed: int = 0  # parser BAD_DATA (CRC, framing) and messages with bad field values
    unknown: int = 0  # message ids this dialect does not know
    ignored: int = 0  # valid messages this link does not use
    heartbeats_sent: int = 0
    setpoints_sent: int = 0


def _check_url(url: str) -> None:
    if url.startswith(("udpout:", "udpin:", "tcp:", "/dev/")) or url.upper().startswith("COM"):
        return
    raise ValueError(f"url: expected udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a serial "
                     f"device such as /dev/ttyACM0, got {url!r}")


class AutopilotLink(Link, Protocol):
    """What the velocity executor uses of a MAVLink link (MavlinkLink, or a test's fake)."""

    @property
    def autopilot(self) -> AutopilotInfo | None: ...

    def local_position(self) -> LocalPositionSample | None: ...

    def attitude(self) -> AttitudeSample | None: ...

    def add_listener(self, fn: Callable[[LinkSample], None]) -> None: ...

    def stats(self) -> LinkStats: ...

    def send_velocity(self, v_body_flu_m_s: Vec3, yaw_rate_rad_s: float) -> None: ...

    def set_mode(self, name: str, timeout_s: float = 1.0) -> bool: ...

    def arm(self, timeout_s: float = 1.0) -> bool: ...


class MavlinkPort(LinkBase):
    """A pymavlink connection as a Link: `_conn` opened by the subclass's `_open`, closed under
    the send lock; `_mav()` is the encoder of the open port."""

    def __init__(self, name: str) -> None:
        super().__init__()
        self._port_name = name
        self._conn: Any = None
        self._send_lock = threading.Lock()

    def _close(self) -> None:
        """Close the port (the workers see the stop event and end)."""
        with self._send_lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    def _mav(self) -> Any:
        """The MAVLink encoder of the open port (call under the send lock)."""
        conn = self._conn
        if conn is None:
            raise OSError(f"MAVLink port {self._port_name} is not open")
        return conn.mav


class MavlinkLink(MavlinkPort):
    """MAVLink connection from the companion computer to one flight controller."""

    def __init__(
        self,
        url: str,
        *,
        baud: int = 921600,
        source_system: int = 1,
        source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        clock: Clock = MONOTONIC,
        target_system: int | None = None,
        heartbeat_period_s: float = 1.0,
        link_lost_after_s: float = 5.0,
    ) -> None:
        _check_url(url)
        if not 1 <= source_system <= 255:
            raise ValueError(f"source_system: must be 1..255, got {source_system}")
        if not 0 <= source_component <= 255:
            raise ValueError(f"source_component: must be 0..255, got {source_component}")
        if not (heartbeat_period_s > 0 and link_lost_after_s > 0):
            raise ValueError("heartbeat_period_s and link_lost_after_s: must be > 0")
        super().__init__(url)
        self.url = url
        self.baud = baud
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.heartbeat_period_s = heartbeat_period_s
        self.link_lost_after_ns = int(link_lost_after_s * 1e9)
        self._clock = clock
        self._start_ns = clock.now_ns()
        self._cond = threading.Condition()
        self._listeners: list[Callable[[LinkSample], None]] = []
        self._stats = LinkStats()
        self._autopilot: AutopilotInfo | None = None
        self._local_position: LocalPositionSample | None = None
        self._attitude: AttitudeSample | None = None
        self._distance: dict[int, DistanceSample] = {}
        self._acks: dict[int, int] = {}

    # -- lifecycle (open() / close() / context manager from LinkBase)

    def _open(self) -> None:
        """Open the port and send a first HEARTBEAT; open() then starts the two workers."""
        mavutil = load_mavutil()
        self._conn = mavutil.mavlink_connection(
            self.url,
            baud=self.baud,
            source_system=self.source_system,
            source_component=self.source_component,
            autoreconnect=True,
        )
        try:
            self._send_heartbeat()
        except OSError:
            self._conn.close()
            self._conn = None
            raise
        self.worker("mavlink-rx", self._rx_loop)
        self.worker("mavlink-hb", self._hb_loop)


    @property
    def local_address(self) -> tuple[str, int] | None:
        """Local (host, port) of a UDP link, None otherwise."""
        port = getattr(self._conn, "port", None)
        if port is None or not hasattr(port, "getsockname"):
            return None
        host, number = port.getsockname()[:2]
        return str(host), int(number)

    # -- state

    def add_listener(self, fn: Callable[[LinkSample], None]) -> None:
        """Call fn (on the receive thread) with every new sample; keep fn short."""
        with self._cond:
            self._listeners.append(fn)

    @property
    def autopilot(self) -> AutopilotInfo | None:
        """Latest autopilot HEARTBEAT, None before the first."""
        with self._cond:
            return self._autopilot

    @property
    def flavour(self) -> Flavour | None:
        """'px4' or 'ardupilot' from the HEARTBEAT's autopilot field."""
        info = self.autopilot
        return None if info is None else info.flavour

    def local_position(self) -> LocalPositionSample | None:
        """Latest LOCAL_POSITION_NED (world NWU)."""
        with self._cond:
            return self._local_position

    def attitude(self) -> AttitudeSample | None:
        """Latest ATTITUDE (FLU/NWU)."""
        with self._cond:
            return self._attitude

    def distance(self, sensor_id: int | None = None) -> DistanceSample | None:
        """Latest DISTANCE_SENSOR of sensor_id, or of any sensor if None."""
        with self._cond:
            if sensor_id is not None:
                return self._distance.get(sensor_id)
            if not self._distance:
                return None
            return max(self._distance.values(), key=lambda s: s.recv_ns)

    def stats(self) -> LinkStats:
        """A copy of the counters."""
        with self._cond:
            s = self._stats
            return LinkStats(received=dict(s.received), malformed=s.malformed, unknown=s.unknown,
                             ignored=s.ignored, heartbeats_sent=s.heartbeats_sent,
                             setpoints_sent=s.setpoints_sent)

    def link_lost(self) -> bool:
        """True before the first autopilot HEARTBEAT or when none came for link_lost_after_s."""
        info = self.autopilot
        return info is None or self._clock.now_ns() - info.recv_ns > self.link_lost_after_ns

    def wait_autopilot(self, timeout_s: float) -> AutopilotInfo:
        """Block until an autopilot HEARTBEAT has arrived; TimeoutError otherwise."""
        with self._cond:
            ok = self._cond.wait_for(lambda: self._autopilot is not None, timeout=timeout_s)
            if not ok or self._autopilot is None:
                raise TimeoutError(f"no autopilot heartbeat on {self.url} within {timeout_s} s")
            return self._autopilot

    def wait_mode(self, name: str, timeout_s: float) -> bool:
        """Block until a HEARTBEAT reports mode `name`."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._autopilot is not None and self._autopilot.mode == name,
                timeout=timeout_s,
            )

    # -- commands

    def _target(self) -> AutopilotInfo:
        info = self.autopilot
        if info is None:
            raise RuntimeError("no autopilot heartbeat yet: call wait_autopilot() first")
        return info

    def _command_long(self, command: int, params: tuple[float, ...], timeout_s: float) -> bool:
        info = self._target()
        p = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
        with self._cond:
            self._acks.pop(command, None)
        with self._send_lock:
            self._mav().command_long_send(
                info.system_id, info.component_id, command, 0, *p
            )
        with self._cond:
            self._cond.wait_for(lambda: command in self._acks, timeout=timeout_s)
            result = self._acks.pop(command, None)
        return result == MAV_RESULT_ACCEPTED

    def set_mode(self, name: str, timeout_s: float = 1.0) -> bool:
        """Ask for a mode by name (GUIDED on ArduPilot, OFFBOARD on PX4); True if acknowledged.

        PX4 refuses OFFBOARD unless set points already stream above 2 Hz: start the
        stream (send_velocity) at least a second before calling this.
        """
        info = self._target()
        return self._command_long(
            MAV_CMD_DO_SET_MODE, mode_command_params(info.flavour, name), timeout_s
        )

    def arm(self, timeout_s: float = 1.0) -> bool:
        """Arm the motors; True if acknowledged."""
        return self._command_long(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s)

    def disarm(self, timeout_s: float = 1.0) -> bool:
        """Disarm the motors; True if acknowledged."""
        return self._command_long(MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), timeout_s)

    def send_velocity(self, v_body_flu_m_s: Vec3, yaw_rate_rad_s: float) -> None:
        """Send a body FLU velocity and yaw rate (CCW +) as SET_POSITION_TARGET_LOCAL_NED."""
        info = self._target()
        frame, mask, v, r = velocity_setpoint_fields(info.flavour, v_body_flu_m_s, yaw_rate_rad_s)
        with self._send_lock:
            self._mav().set_position_target_local_ned_send(
                self._time_boot_ms(), info.system_id, info.component_id, frame, mask,
                0.0, 0.0, 0.0, v[0], v[1], v[2], 0.0, 0.0, 0.0, 0.0, r,
            )
        with self._cond:
            self._stats.setpoints_sent += 1

    # -- threads

    def _time_boot_ms(self) -> int:
        return ((self._clock.now_ns() - self._start_ns) // 1_000_000) & 0xFFFFFFFF

    def _send_heartbeat(self) -> None:
        with self._send_lock:
            self._mav().heartbeat_send(
                MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
            )
        with self._cond:
            self._stats.heartbeats_sent += 1

    def _hb_loop(self) -> None:
        while not self.stopping.wait(self.heartbeat_period_s):
            try:
                self._send_heartbeat()
            except OSError as e:
                if not self.stopping.is_set():
                    log.warning("heartbeat send failed on %s: %s", self.url, e)

    def _rx_loop(self) -> None:
        conn = self._conn
        while not self.stopping.is_set():
            try:
                msg = next_message(conn)
                if msg is None:  # wait for the port, at most RX_WAIT_S to see the stop event
                    conn.select(RX_WAIT_S)
                    continue
            except (OSError, ValueError) as e:
                if self.stopping.is_set():
                    return  # the port was closed under the read
                log.warning("receive failed on %s: %s", self.url, e)
                with self._cond:
                    self._stats.malformed += 1
                self.stopping.wait(0.1)
                continue
            self._handle(msg)

    def _handle(self, msg: Any) -> None:
        recv_ns = self._clock.now_ns()
        kind = msg.get_type()
        sample: LinkSample | None = None
        try:
            if kind == "BAD_DATA":
                with self._cond:
                    self._stats.malformed += 1
                return
            if kind.startswith("UNKNOWN_"):
                with self._cond:
                    self._stats.unknown += 1
                return
            src = int(msg.get_srcSystem())
            if self.target_system is not None and src != self.target_system:
                with self._cond:
                    self._stats.ignored += 1
                return
            if kind == "HEARTBEAT":
                sample = autopilot_from_heartbeat(msg, recv_ns)
            elif kind == "LOCAL_POSITION_NED":
                sample = local_position_from_msg(msg, recv_ns)
            elif kind == "ATTITUDE":
                sample = attitude_from_msg(msg, recv_ns)
            elif kind == "DISTANCE_SENSOR":
                sample = distance_from_msg(msg, recv_ns)
            elif kind == "COMMAND_ACK":
                with self._cond:
                    self._acks[int(msg.command)] = int(msg.result)
                    self._stats.received[kind] = self._stats.received.get(kind, 0) + 1
                    self._cond.notify_all()
                return
        except (ValueError, AttributeError, TypeError) as e:
            log.warning("dropped malformed %s: %s", kind, e)
            with self._cond:
                self._stats.malformed += 1
            return
        with self._cond:
            if sample is None:
                self._stats.ignored += 1
                return
            self._stats.received[kind] = self._stats.received.get(kind, 0) + 1
            if isinstance(sample, AutopilotInfo):
                self._autopilot = sample
            elif isinstance(sample, LocalPositionSample):
                self._local_position = sample
            elif isinstance(sample, AttitudeSample):
                self._attitude = sample
            else:
                self._distance[sample.sensor_id] = sample
            listeners = list(self._listeners)
            self._cond.notify_all()
        for fn in listeners:
            try:
                fn(sample)
            except Exception:
                log.exception("link listener failed on %s", kind)
