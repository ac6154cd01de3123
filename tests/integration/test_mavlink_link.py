"""MavlinkLink <-> AutopilotEmulator over real loopback UDP, PX4 and ArduPilot flavours."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from dkb_common.core.frames import Vec3
from dkb_common.protocols.mavlink import LinkSample
from dkb_common.sim.autopilot import AutopilotParams
from dkb_common.sim.vehicle_model import TrueState, VehicleModelParams
from services.drivers.mavlink_link import MavlinkLink, load_mavutil
from services.sim.autopilot_emulator import AutopilotEmulator, EmulatorConfig
from tests.conftest import TIMEOUT_S, wait_for

pytestmark = pytest.mark.integration

FLAVOURS = ["px4", "ardupilot"]
VELOCITY_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}


@dataclass
class Rig:
    """One emulator, one link, and a condition notified on every physics step and sample."""

    emu: AutopilotEmulator
    link: MavlinkLink
    cond: threading.Condition
    flavour: str
    range_m: list[float | None] = field(default_factory=lambda: [1.5])

    def wait(self, pred: Callable[[], bool], what: str) -> None:
        """Until `pred` holds (woken by every physics step and sample)."""
        wait_for(self.cond, pred, what)


class Streamer:
    """Streams a body-frame velocity set point at 20 Hz on its own thread."""

    def __init__(self, link: MavlinkLink, v_body: Vec3, yaw_rate: float = 0.0) -> None:
        self.link, self.v_body, self.yaw_rate = link, v_body, yaw_rate
        self.stopped = threading.Event()
        self.last_send_ns = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            self.link.send_velocity(self.v_body, self.yaw_rate)
            self.last_send_ns = time.monotonic_ns()
            if self.stopped.wait(0.05):  # 20 Hz pacing
                return

    def stop(self) -> None:
        self.stopped.set()
        self.thread.join(timeout=2.0)


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    """Factory for rigs; every emulator, link and streamer is closed at teardown."""
    closers: list[Callable[[], None]] = []

    def make(flavour: str, *, yaw_rad: float = 0.0, **ap_kwargs: Any) -> Rig:
        cond = threading.Condition()
        range_m: list[float | None] = [1.5]

        def notify(*_: object) -> None:
            with cond:
                cond.notify_all()

        cfg = EmulatorConfig(
            autopilot=AutopilotParams(flavour=flavour, **ap_kwargs),  # type: ignore[arg-type]
            vehicle=VehicleModelParams(tau_s=0.05, a_max_m_s2=20.0, yaw_tau_s=0.02),
            initial_position_m=(1.0, 2.0, 1.5),
            initial_yaw_rad=yaw_rad,
        )
        emu = AutopilotEmulator(cfg, range_provider=lambda _ds, _s: range_m[0], on_step=notify)
        emu.open()
        closers.append(emu.close)
        link = MavlinkLink(emu.companion_url, source_system=1)
        link.add_listener(notify)
        link.open()
        closers.append(link.close)
        link.wait_autopilot(TIMEOUT_S)
        return Rig(emu=emu, link=link, cond=cond, flavour=flavour, range_m=range_m)

    try:
        yield make
    finally:
        for close in reversed(closers):
            close()


@pytest.fixture
def streamers() -> Iterator[list[Streamer]]:
    """Streamers started by a test, stopped at teardown."""
    started: list[Streamer] = []
    try:
        yield started
    finally:
        for s in started:
            s.stop()


def engage(rig: Rig, streamers: list[Streamer], v_body: Vec3, yaw_rate: float = 0.0) -> Streamer:
    """Arm, start streaming, and switch to the velocity mode (after the pre-stream on PX4)."""
    assert rig.link.arm()
    s = Streamer(rig.link, v_body, yaw_rate)
    streamers.append(s)
    if rig.flavour == "px4":
        # pre-stream long enough for the rule (prestream 300 ms in these rigs)
        rig.wait(lambda: rig.emu.stats().setpoints_accepted >= 8, "eight set points")
    assert rig.link.set_mode(VELOCITY_MODE[rig.flavour])
    assert rig.link.wait_mode(VELOCITY_MODE[rig.flavour], TIMEOUT_S)
    return s


def moved(rig: Rig) -> Vec3:
    p = rig.emu.truth().position_m
    return (p[0] - 1.0, p[1] - 2.0, p[2] - 1.5)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_heartbeat_exchange(make_rig: Callable[..., Rig], flavour: str) -> None:
    """Both sides see each other's HEARTBEAT; the link detects the flavour and mode."""
    rig = make_rig(flavour)
    info = rig.link.autopilot
    assert info is not None
    assert info.flavour == flavour
    assert info.system_id == 1 and info.component_id == 1
    assert info.vehicle_type == 2  # QUADROTOR
    assert info.mode == ("POSCTL" if flavour == "px4" else "LOITER")
    assert not info.armed
    assert not rig.link.link_lost()
    assert rig.emu.stats().peer_heartbeats >= 1


def test_px4_refuses_offboard_without_prestream(
    make_rig: Callable[..., Rig], streamers: list[Streamer]
) -> None:
    """PX4 denies OFFBOARD with no set-point stream and accepts it after 1 s of streaming."""
    rig = make_rig("px4")  # default rule: > 2 Hz for 1000 ms
    assert rig.link.arm()
    assert not rig.link.set_mode("OFFBOARD")
    assert rig.emu.stats().mode == "POSCTL"
    t0 = time.monotonic_ns()
    streamers.append(Streamer(rig.link, (0.0, 0.0, 0.0)))
    rig.wait(lambda: time.monotonic_ns() - t0 > 1_150_000_000, "1.15 s of streaming")
    assert rig.link.set_mode("OFFBOARD")
    assert rig.link.wait_mode("OFFBOARD", TIMEOUT_S)


def test_ardupilot_accepts_guided_at_once(make_rig: Callable[..., Rig]) -> None:
    """ArduPilot switches to GUIDED (custom mode 4) without any pre-streaming."""
    rig = make_rig("ardupilot")
    assert rig.link.set_mode("GUIDED")
    assert rig.link.wait_mode("GUIDED", TIMEOUT_S)
    assert rig.emu.stats().custom_mode == 4


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_body_velocity_moves_vehicle_right_way(
    make_rig: Callable[..., Rig], streamers: list[Streamer], flavour: str
) -> None:
    """Facing west, body forward/left/up moves the vehicle west/south/up in NWU."""
    rig = make_rig(flavour, yaw_rad=math.pi / 2, offboard_prestream_ms=300)
    engage(rig, streamers, (0.5, 0.3, 0.2))
    rig.wait(lambda: math.hypot(*moved(rig)) > 0.3, "a 0.3 m move")
    d = moved(rig)
    assert d[0] < 0.0 and d[1] > 0.0 and d[2] > 0.0
    expected = (-0.3, 0.5, 0.2)  # Rz(90 deg) (0.5, 0.3, 0.2)
    cos = sum(a * b for a, b in zip(d, expected, strict=True)) / (
        math.hypot(*d) * math.hypot(*expected)
    )
    assert cos > 0.99
    # the link reports the same motion in NWU
    rig.wait(lambda: (lp := rig.link.local_position()) is not None and lp.position_nwu_m[1] > 2.2,
             "the link's position past y = 2.2 m")
    lp = rig.link.local_position()
    assert lp is not None
    assert lp.velocity_nwu_m_s[1] > 0.0 and lp.velocity_nwu_m_s[0] < 0.0
    assert lp.velocity_nwu_m_s[2] > 0.0


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_yaw_rate_sign(
    make_rig: Callable[..., Rig], streamers: list[Streamer], flavour: str
) -> None:
    """A positive (CCW) yaw rate increases yaw; ATTITUDE via the link agrees with the truth."""
    rig = make_rig(flavour, offboard_prestream_ms=300)
    engage(rig, streamers, (0.0, 0.0, 0.0), yaw_rate=0.8)
    rig.wait(lambda: rig.emu.truth().yaw_rad > 0.3, "yaw past 0.3 rad")
    rig.wait(lambda: (att := rig.link.attitude()) is not None and att.yaw_rad > 0.3,
             "the link's yaw past 0.3 rad")
    att = rig.link.attitude()
    assert att is not None and att.yaw_rate_rad_s > 0.0
    assert abs(att.yaw_rad - rig.emu.truth().yaw_rad) < 0.1


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_setpoint_timeout_stops_vehicle(
    make_rig: Callable[..., Rig], streamers: list[Streamer], flavour: str
) -> None:
    """When set points stop, the vehicle stops after the timeout (PX4 also leaves OFFBOARD)."""
    rig = make_rig(flavour, setpoint_timeout_ms=300, offboard_prestream_ms=300)
    s = engage(rig, streamers, (0.6, 0.0, 0.0))
    rig.wait(lambda: rig.emu.truth().velocity_m_s[0] > 0.55, "speed above 0.55 m/s")
    s.stop()
    stop_ns = s.last_send_ns
    rig.wait(lambda: math.hypot(*rig.emu.truth().velocity_m_s) < 0.01, "the vehicle stopped")
    assert time.monotonic_ns() - stop_ns >= 300_000_000
    if flavour == "px4":
        assert rig.link.wait_mode("LOITER", TIMEOUT_S)
    else:
        assert rig.emu.stats().mode == "GUIDED"
    x_stopped = rig.emu.truth().position_m[0]
    n = rig.emu.stats().physics_steps
    rig.wait(lambda: rig.emu.stats().physics_steps > n + 40, "40 more physics steps")
    assert rig.emu.truth().position_m[0] == pytest.approx(x_stopped, abs=1e-3)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_distance_sensor_backward(make_rig: Callable[..., Rig], flavour: str) -> None:
    """DISTANCE_SENSOR arrives facing backwards (ROTATION_YAW_180) with range and FOV."""
    rig = make_rig(flavour)
    rig.wait(lambda: (d := rig.link.distance()) is not None and d.distance_m == 1.5,
             "a 1.5 m distance")
    d = rig.link.distance()
    assert d is not None
    assert d.orientation == 4  # MAV_SENSOR_ROTATION_YAW_180
    assert d.range_m == pytest.approx(1.5)
    assert d.min_distance_m == pytest.approx(0.2) and d.max_distance_m == pytest.approx(4.0)
    assert d.horizontal_fov_rad > 0.0 and d.vertical_fov_rad > 0.0
    rig.range_m[0] = math.inf  # no echo
    rig.wait(lambda: (d := rig.link.distance()) is not None and d.range_m == math.inf,
             "no echo")


def _raw_sender(port: int) -> tuple[socket.socket, Any]:
    """A plain UDP socket and a MAVLink 2 encoder for hand-made packets."""
    mavutil = load_mavutil()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    mav = mavutil.mavlink.MAVLink(None, srcSystem=42, srcComponent=191)
    return sock, mav


def _unknown_msg_frame() -> bytes:
    """A well-framed MAVLink 2 packet with a message id no dialect here knows."""
    mavutil = load_mavutil()
    msgid = 0xABCDE
    header = bytes([0xFD, 2, 0, 0, 0, 42, 191, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
    payload = b"\x01\x02"
    crc = mavutil.mavlink.x25crc(header[1:] + payload).crc
    return header + payload + bytes([crc & 0xFF, crc >> 8])


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_emulator_counts_and_ignores_bad_setpoints(
    make_rig: Callable[..., Rig], flavour: str
) -> None:
    """Unsupported frames/type masks, NaN and garbage are counted; the vehicle does not move."""
    rig = make_rig(flavour, initial_armed=True)
    if flavour == "ardupilot":
        assert rig.link.set_mode("GUIDED")
    sock, mav = _raw_sender(rig.emu.port)
    dest = ("127.0.0.1", rig.emu.port)
    try:
        def target(frame: int, mask: int, vx: float) -> bytes:
            msg = mav.set_position_target_local_ned_encode(
                0, 1, 1, frame, mask, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0)
            return bytes(msg.pack(mav))

        for packet in (
            target(7, 1479, 1.0),  # MAV_FRAME_LOCAL_ENU: not supported
            target(8, 0, 1.0),  # position + velocity + acceleration
            target(9, 3576, 1.0),  # position only
            target(8, 1479, math.nan),
            b"garbage-not-mavlink",  # no start marker
            _unknown_msg_frame(),
        ):
            sock.sendto(packet, dest)

        def counted() -> bool:
            st = rig.emu.stats()
            return st.setpoints_rejected >= 4 and st.bad_data >= 1 and st.unknown >= 1
        rig.wait(counted, "the bad set points counted")
        st = rig.emu.stats()
        assert st.bad_data == 1 and st.unknown == 1
        assert st.rejected_by_reason == {"bad_frame": 1, "bad_type_mask": 2, "non_finite": 1}
        assert st.setpoints_accepted == 0
        assert rig.emu.truth().velocity_m_s == (0.0, 0.0, 0.0)
    finally:
        sock.close()


def test_link_counts_malformed_and_unknown() -> None:
    """The link counts garbage, unknown ids and non-finite telemetry, and keeps no bad value."""
    mavutil = load_mavutil()
    got = threading.Event()

    def on_sample(s: LinkSample) -> None:
        got.set()

    with MavlinkLink("udpin:127.0.0.1:0") as link:
        link.add_listener(on_sample)
        addr = link.local_address
        assert addr is not None
        sock, mav = _raw_sender(addr[1])
        try:
            nan_pos = mav.local_position_ned_encode(1, math.nan, 0, 0, 0, 0, 0).pack(mav)
            sentinel = mav.heartbeat_encode(
                2, mavutil.mavlink.MAV_AUTOPILOT_PX4, 1, 3 << 16, 3).pack(mav)
            for packet in (b"junk-junk", _unknown_msg_frame(), nan_pos, sentinel):
                sock.sendto(bytes(packet), addr)
            assert got.wait(TIMEOUT_S)
        finally:
            sock.close()
        st = link.stats()
        assert st.malformed == 2  # garbage + NaN position
        assert st.unknown == 1
        assert link.local_position() is None
        assert link.flavour == "px4"


def test_send_velocity_rejects_bad_input(make_rig: Callable[..., Rig]) -> None:
    """Non-finite velocities are refused before they reach the wire."""
    rig = make_rig("px4")
    with pytest.raises(ValueError, match="velocity set point"):
        rig.link.send_velocity((math.nan, 0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="url"):
        MavlinkLink("udp:127.0.0.1:1")


def test_link_and_emulator_lifecycle() -> None:
    """open() twice is one open, close() is idempotent, and a closed link refuses to send."""
    with AutopilotEmulator(EmulatorConfig()) as emu:
        assert emu.is_open
        emu.open()
        link = MavlinkLink(emu.companion_url)
        with link:
            assert link.is_open
            link.wait_autopilot(TIMEOUT_S)
            link.send_velocity((0.0, 0.0, 0.0), 0.0)
        assert not link.is_open
        link.close()
        with pytest.raises(OSError, match="not open"):
            link.send_velocity((0.0, 0.0, 0.0), 0.0)
    assert not emu.is_open
    with pytest.raises(RuntimeError, match="not open"):
        _ = emu.port


def test_truth_hook_and_initial_pose(make_rig: Callable[..., Rig]) -> None:
    """The emulator starts at its initial pose and calls the step hook at the physics rate."""
    rig = make_rig("ardupilot", yaw_rad=0.5)
    s: TrueState = rig.emu.truth()
    assert s.position_m == (1.0, 2.0, 1.5) and s.yaw_rad == 0.5
    n = rig.emu.stats().physics_steps
    rig.wait(lambda: rig.emu.stats().physics_steps >= n + 20, "20 more physics steps")
