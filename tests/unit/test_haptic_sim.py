"""haptic_sim's pilot progress (what its typed stats report) for every pilot kind, its
[[vehicles]] (many devices and pilots in one loop) and its pilot commands."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import numpy as np
import pytest

from dkb_common.config import ConfigError, config_from_dict
from dkb_common.sim.haptic_model import Vec3
from dkb_common.sim.pilot import (
    ConstantPush,
    PilotObservation,
    WallAttempts,
    WallAttemptsConfig,
    WaypointCourse,
    WaypointCourseConfig,
)
from dkb_common.wire.messages import (
    PilotCommand,
    PilotCommandReply,
    ServiceStatus,
    SimTruth,
    decode,
    encode,
)
from dkb_common.wire.status import HapticSimStats
from dkb_common.wire.topology import SIM_PILOT, SIM_TRUTH
from services.common.clock import FakeClock
from services.drivers.haptic import HapticCommand, UdpDeviceEndpoint
from services.runtime import Service
from services.sim.haptic_sim import (
    MAX_DT_S,
    HapticSimConfig,
    HapticSimNode,
    PilotProgress,
    pilot_progress,
    tick_dt_s,
)


def test_constant_push_progress() -> None:
    """Waiting before start_s, pushing until stop_s, then released and completed."""
    p = ConstantPush(force_n=(1.0, 0.0, 0.0), start_s=1.0, stop_s=3.0)
    assert pilot_progress(p, None) == PilotProgress(phase="waiting", completed=False)
    assert pilot_progress(p, 2.0) == PilotProgress(phase="push", completed=False)
    assert pilot_progress(p, 3.5) == PilotProgress(phase="released", completed=True,
                                                   completion_time_s=3.0)


@pytest.mark.parametrize(
    ("t_s", "phase", "made", "completed"),
    [
        (None, "waiting", 0, False),
        (1.0, "hover", 0, False),
        (2.5, "push", 1, False),  # hover 2 s, then attempt 1 pushes for 1 s
        (6.5, "push", 2, False),  # period 4 s: attempt 2
        (10.5, "done", 2, True),
    ],
)
def test_wall_attempts_progress(t_s: float | None, phase: str, made: int,
                                completed: bool) -> None:
    """Attempts made and the phase follow the pilot's schedule; done after the last."""
    cfg = WallAttemptsConfig(angles_deg=(0.0, 20.0), hover_s=2.0, push_s=1.0, release_s=1.0,
                             back_s=1.0, settle_s=1.0)
    got = pilot_progress(WallAttempts(cfg), t_s)
    assert (got.phase, got.attempts_made, got.attempts, got.completed) == (
        phase, made, 2, completed)
    assert got.completion_time_s == (cfg.duration_s if completed else None)


def test_waypoint_course_progress() -> None:
    """The waypoint index counts reached waypoints; completed with its time at the last one."""
    course = WaypointCourse(WaypointCourseConfig(), [[1.0, 0.0, 1.0]], [0.3])
    assert pilot_progress(course, None) == PilotProgress(
        phase="waiting", completed=False, waypoint_index=0, waypoints=1)
    assert pilot_progress(course, 0.5).phase == "flying"
    at_goal = PilotObservation(position_world_m=np.array([1.0, 0.0, 1.0]),
                               vel_world_m_s=np.zeros(3), yaw_rad=0.0,
                               joystick_pos_m=np.zeros(3))
    course.force(4.0, at_goal)
    got = pilot_progress(course, 4.0)
    assert (got.phase, got.completed, got.waypoint_index) == ("done", True, 1)
    assert got.completion_time_s == pytest.approx(4.0)


def test_haptic_sim_stats_round_trip() -> None:
    """HapticSimStats travel inside a ServiceStatus and decode to the same record."""
    stats = HapticSimStats(
        pilot="waypoint_course", pilot_t_s=12.5, phase="flying", completed=False,
        completion_time_s=None, waypoint_index=3, waypoints=6, attempts_made=None,
        attempts=None, device="udp 127.0.0.1:9000", host="127.0.0.1:40000", host_quiet=False,
        commands=100, bad_datagrams=1, old_datagrams=0, samples_sent=120, send_errors=0,
        force_n=np.array([1.0, -2.0, 0.0]),
    )
    st = ServiceStatus(service="haptic_sim", source="v1/haptic_sim", seq=0, stamp_ns=1,
                       uptime_s=1.0, loops=(), inputs=(), stats=stats)
    back = decode(encode(st), ServiceStatus)
    assert isinstance(back.stats, HapticSimStats) and back.stats == stats


# ---------------------------------------------------------------------- fleets: many devices


def _cfg(**extra: Any) -> HapticSimConfig:
    data: dict[str, Any] = {"identity": {"fleet": "t", "vehicle": "world", "name": "haptic_sim"},
                            "pilot_params": {"force_n": [1.0, 0.0, 0.0]}, **extra}
    return config_from_dict(HapticSimConfig, data, where="haptic_sim.toml")


TWO = [{"name": "v1", "port": 47001},
       {"name": "v2", "port": 47002, "pilot": "constant",
        "pilot_params": {"force_n": [0.0, 0.0, 0.0]}}]


def test_vehicles_config() -> None:
    """[[vehicles]]: one device per entry on its own port, its pilot or the service's own."""
    cfg = _cfg(vehicles=TWO, pilot="oblique", pilot_params={"angle_deg": 10.0})
    assert cfg.port is None
    assert cfg.devices() == (("v1", 47001, "oblique", {"angle_deg": 10.0}),
                             ("v2", 47002, "constant", {"force_n": [0.0, 0.0, 0.0]}))
    one = _cfg(port=47000)
    assert one.devices() == (("world", 47000, "constant", {"force_n": [1.0, 0.0, 0.0]}),)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({}, "port: missing key \\(needed without \\[\\[vehicles\\]\\]\\)"),
        ({"port": 47000, "vehicles": TWO}, "port: 47000 not used with \\[\\[vehicles\\]\\]"),
        ({"vehicles": [TWO[0], {**TWO[1], "name": "v1"}]}, "vehicles\\[1\\].name: 'v1' twice"),
        ({"vehicles": [TWO[0], {**TWO[1], "name": "world"}]},
         "vehicles\\[1\\].name: 'world' is the service's own identity.vehicle"),
        ({"vehicles": [TWO[0], {**TWO[1], "port": 47001}]},
         "vehicles\\[1\\].port: 47001 taken by another vehicle"),
        ({"vehicles": [TWO[0], {**TWO[1], "port": 0}]}, "vehicles\\[1\\].port: 0 not in"),
        ({"vehicles": [TWO[0], {**TWO[1], "name": "v/2"}]}, "vehicles\\[1\\].name: 'v/2'"),
        ({"vehicles": [TWO[0], {**TWO[1], "pilot_params": {"force": 1}}]},
         "vehicles\\[1\\].pilot_params: pilot 'constant_push': bad parameters"),
        ({"vehicles": [TWO[0], {**TWO[1], "pilot": "lazy"}]},
         "vehicles\\[1\\].pilot: 'lazy' not one of"),
    ],
)
def test_vehicles_config_errors(extra: dict[str, Any], message: str) -> None:
    """A bad [[vehicles]] entry is one error naming the file, the entry and the key."""
    with pytest.raises(ConfigError, match=f"haptic_sim.toml: {message}"):
        _cfg(**extra)


class FakeEndpoint:
    """A UdpDeviceEndpoint stand-in: commands queued by the test, samples kept."""

    def __init__(self, port: int) -> None:
        self.address = ("127.0.0.1", port)
        self.peer: tuple[str, int] | None = None
        self.commands = self.bad_datagrams = self.old_datagrams = 0
        self.samples_sent = self.send_errors = 0
        self.inbox: list[HapticCommand] = []
        self.sent: list[tuple[Vec3, Vec3]] = []

    def poll(self) -> HapticCommand | None:
        if not self.inbox:
            return None
        self.peer = ("127.0.0.1", 40000)
        self.commands += 1
        return self.inbox.pop(0)

    def send(self, seq: int, t_ns: int, pos: Vec3, force: Vec3) -> bool:
        if self.peer is None:
            return False
        self.sent.append((pos, force))
        self.samples_sent += 1
        return True


class FakeInput:
    def __init__(self) -> None:
        self.msg: SimTruth | None = None

    def fresh(self, max_age_ms: float | None = None) -> SimTruth | None:
        return self.msg


class FakeService:
    """What HapticSimNode asks of its Service, recorded."""

    def __init__(self) -> None:
        self.source = "world/haptic_sim"
        self.clock = FakeClock(0)
        self.truth: dict[str, FakeInput] = {}
        self.hosted: dict[str, Callable[[], Any]] = {}
        self.own_stats: Callable[[], Any] | None = None
        self.pilot: dict[str, Callable[[bytes | None], PilotCommandReply]] = {}

    def subscribe_latest(self, t: Any, *, vehicle: str) -> FakeInput:
        assert t is SIM_TRUTH
        return self.truth.setdefault(vehicle, FakeInput())

    def every(self, hz: float, fn: Callable[[int], None], name: str) -> None:
        assert name == "tick"

    def host(self, vehicle: str, stats: Callable[[], Any]) -> None:
        self.hosted[vehicle] = stats

    def set_stats(self, fn: Callable[[], Any]) -> None:
        self.own_stats = fn

    def queryable(self, t: Any, handler: Callable[[bytes | None], PilotCommandReply],
                  *, vehicle: str) -> None:
        assert t is SIM_PILOT
        self.pilot[vehicle] = handler


def _truth(x: float, y: float) -> SimTruth:
    return SimTruth(source="world/vehicle_sim", seq=0, stamp_ns=1,
                    position_world_m=np.array([x, y, 0.9]), velocity_world_m_s=np.zeros(3),
                    yaw_rad=0.0, clearance_m=1.0, collision=False)


def _node(cfg: HapticSimConfig) -> tuple[HapticSimNode, FakeService, dict[str, FakeEndpoint]]:
    svc = FakeService()
    eps = {v: FakeEndpoint(port) for v, port, _, _ in cfg.devices()}
    node = HapticSimNode(cfg, cast(Service, svc), cast(dict[str, UdpDeviceEndpoint], eps))
    return node, svc, eps


def _hello(eps: dict[str, FakeEndpoint], *names: str) -> None:
    for n in names:
        eps[n].inbox.append(HapticCommand(seq=0, stamp_ns=0, servo_ref_m=(0.0, 0.0, 0.0)))


def _run(node: HapticSimNode, t0_ns: int, seconds: float, hz: float = 1000.0) -> int:
    n = round(seconds * hz)
    for i in range(n):
        node.tick(t0_ns + round(i * 1e9 / hz))
    return t0_ns + round(n * 1e9 / hz)


def _command(kind: str, seq: int = 1, **kw: Any) -> bytes:
    # waypoints_m needs one row on the wire whatever the kind
    kw.setdefault("waypoints_m", np.array([[1.0, 1.0, 0.9]]))
    return encode(PilotCommand(source="tests", seq=seq, stamp_ns=1, kind=kind, **kw))


def test_one_loop_steps_every_device_and_the_clocks_start_together() -> None:
    """Two hosted devices: each answers status under its own vehicle, both are stepped by one
    tick, and the pilots' clock starts once both hosts are heard."""
    node, svc, eps = _node(_cfg(vehicles=TWO, pilot="constant",
                                pilot_params={"force_n": [2.0, 0.0, 0.0]}))
    assert set(svc.hosted) == {"v1", "v2"} and svc.own_stats is None
    assert set(svc.pilot) == {"v1", "v2"}
    _hello(eps, "v1")
    t = _run(node, 0, 0.2)
    assert node.t0_ns is None and svc.hosted["v1"]().pilot_t_s is None  # v2's host not heard
    _hello(eps, "v2")
    t = _run(node, t, 1.0)
    st1, st2 = svc.hosted["v1"](), svc.hosted["v2"]()
    assert st1.pilot_t_s == st2.pilot_t_s and st1.pilot_t_s == pytest.approx(1.0, abs=0.01)
    assert st1.force_n[0] == pytest.approx(2.0, abs=0.05)  # the service's own pilot
    assert abs(st2.force_n[0]) < 1e-6  # v2's own: no force
    assert len(eps["v1"].sent) >= 1000 and len(eps["v2"].sent) == 1000
    assert st1.device == "udp 127.0.0.1:47001" and st2.device == "udp 127.0.0.1:47002"


def test_push_on_one_vehicle_leaves_the_other() -> None:
    """push on v2 holds its force on v2's device only; release lets go; resume gives the
    configured pilot back; a bad command is refused with the reason, counted, and changes
    nothing."""
    node, svc, eps = _node(_cfg(vehicles=TWO, pilot="constant",
                                pilot_params={"force_n": [0.0, 0.0, 0.0]}))
    _hello(eps, "v1", "v2")
    t = _run(node, 0, 0.1)
    rep = svc.pilot["v2"](_command("push", force_n=np.array([0.0, -3.0, 0.0])))
    assert rep.accepted and rep.seq == 1 and rep.detail == "v2: push"
    t = _run(node, t, 1.5)
    v1, v2 = svc.hosted["v1"](), svc.hosted["v2"]()
    np.testing.assert_allclose(v2.force_n, [0.0, -3.0, 0.0], atol=0.05)
    assert v2.phase == "push" and np.abs(v1.force_n).max() < 1e-6
    np.testing.assert_allclose(eps["v2"].sent[-1][1], v2.force_n)  # what the host reads
    for bad, reason in ((_command("goto", seq=2, waypoints_m=np.array([[1.0, 1.0, 0.9]]),
                                  speed_m_s=0.0), "goto: speed_m_s must be"),
                        (b"\x93junk", "PilotCommand"),
                        (None, "without a PilotCommand")):
        rep = svc.pilot["v2"](bad)
        assert not rep.accepted and reason in rep.detail
    dev = node.devices[1]
    assert (dev.commands_accepted, dev.commands_refused) == (1, 3)
    t = _run(node, t, 0.2)
    np.testing.assert_allclose(svc.hosted["v2"]().force_n, [0.0, -3.0, 0.0], atol=0.05)
    assert svc.pilot["v2"](_command("release", seq=3)).accepted
    t = _run(node, t, 1.5)
    assert np.abs(svc.hosted["v2"]().force_n).max() < 0.05
    assert svc.hosted["v2"]().phase == "released"
    assert svc.pilot["v2"](_command("resume", seq=4)).accepted
    assert node.devices[1].command is None
    assert svc.hosted["v2"]().phase == pilot_progress(node.devices[1].pilot, 1.0).phase


def test_goto_flies_then_hovers_done() -> None:
    """goto makes the pilot fly to the waypoints as the waypoint pilot does (it needs the
    truth) and reports done when there; the status carries its progress."""
    node, svc, eps = _node(_cfg(port=47000, pilot="constant",
                                pilot_params={"force_n": [0.0, 0.0, 0.0]}))
    assert svc.own_stats is not None and set(svc.pilot) == {"world"}
    _hello(eps, "world")
    t = _run(node, 0, 0.1)
    rep = svc.pilot["world"](_command("goto", waypoints_m=np.array([[3.0, 0.0, 0.9]]),
                                      speed_m_s=0.2))
    assert rep.accepted
    t = _run(node, t, 0.5)  # no truth: the goto pilot lets go
    assert np.abs(svc.own_stats().force_n).max() < 0.05
    svc.truth["world"].msg = _truth(0.0, 0.0)
    t = _run(node, t, 2.0)
    st = svc.own_stats()
    assert st.phase == "goto" and not st.completed and (st.waypoint_index, st.waypoints) == (0, 1)
    assert st.force_n[0] == pytest.approx(0.2 / 0.1, rel=0.1)  # k1 f = the goto's speed
    svc.truth["world"].msg = _truth(2.9, 0.0)
    t = _run(node, t, 1.0)
    st = svc.own_stats()
    assert st.phase == "done" and st.completed


def test_pilots_see_the_other_vehicles() -> None:
    """Each hosted pilot sees every other vehicle's truth (a convoy follower sets off when
    its leader is gap_m ahead)."""
    follower = {"waypoints_m": [[4.0, 0.95, 0.9]], "leader": "v1", "gap_m": 1.8}
    cfg = _cfg(vehicles=[{"name": "v1", "port": 47001, "pilot": "constant",
                          "pilot_params": {"force_n": [0.0, 0.0, 0.0]}},
                         {"name": "v2", "port": 47002, "pilot": "waypoint_course",
                          "pilot_params": follower}])
    node, svc, eps = _node(cfg)
    _hello(eps, "v1", "v2")
    svc.truth["v1"].msg = _truth(1.25, 0.95)
    svc.truth["v2"].msg = _truth(0.0, 0.95)
    t = _run(node, 0, 0.5)
    assert svc.hosted["v2"]().phase == "waiting"
    svc.truth["v1"].msg = _truth(1.9, 0.95)
    t = _run(node, t, 0.5)
    assert svc.hosted["v2"]().phase == "flying"


class CountingPilot:
    """A pilot that counts its calls and pushes with its call count (N along x)."""

    def __init__(self) -> None:
        self.calls = 0

    def force(self, t_s: float, obs: PilotObservation) -> np.ndarray:
        self.calls += 1
        return np.array([float(self.calls), 0.0, 0.0])


@pytest.mark.parametrize(("pilot_hz", "calls"), [(100.0, 100), (1000.0, 1000), (5000.0, 1000)])
def test_pilot_decides_at_pilot_hz_and_holds_between(pilot_hz: float, calls: int) -> None:
    """The pilot is asked for its force pilot_hz times a second (every tick at or above
    loop_hz), the device holds that force between, and a pilot newly put in charge (a
    command) is asked at once."""
    node, svc, eps = _node(_cfg(port=47000, pilot_hz=pilot_hz))
    pilot = CountingPilot()
    node.devices[0].pilot = pilot
    _hello(eps, "world")
    t = _run(node, 0, 1.0)
    assert pilot.calls == calls
    assert node.devices[0].force_n[0] == calls  # the last force given, held
    assert svc.pilot["world"](_command("push", force_n=np.array([0.0, 2.0, 0.0]))).accepted
    node.tick(t)
    assert node.devices[0].force_n == (0.0, 2.0, 0.0)


def test_tick_dt_is_the_time_since_the_last_tick_within_bounds() -> None:
    """The model steps by the time since the last tick: at least 10 us, at most MAX_DT_S."""
    assert tick_dt_s(0.001) == 0.001
    assert tick_dt_s(0.0) == 1e-5 and tick_dt_s(-0.5) == 1e-5
    assert tick_dt_s(0.5) == MAX_DT_S and tick_dt_s(MAX_DT_S) == MAX_DT_S


def test_pilot_hz_checked() -> None:
    """A pilot_hz out of range is refused naming the key and the value."""
    with pytest.raises(ConfigError, match=r"pilot_hz: 0\.5 not in"):
        _cfg(port=47000, pilot_hz=0.5)
