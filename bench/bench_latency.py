"""End-to-end latency across the real service processes, beside a bare Zenoh round trip.

force -> MAVLink: the bench plays the haptic device (UDP device protocol) and the flight
    controller (pymavlink, udpin); `joystick` and `velocity_executor` run as processes. The
    pilot force steps between 0 and 2 N every 60-140 ms (uniformly, so the steps do not lock to
    the 50 Hz stream). t0: the first device sample with the new force leaves the bench; t1: the
    first SET_POSITION_TARGET_LOCAL_NED that carries the step arrives, i.e. the first whose vx
    has moved from the value before the step towards the new one by more than 1e-4 m/s (the
    executor ramps a rise at max_accel_m_s2, so that set point holds only the first part of a
    rise; a fall goes out whole). Latency = t1 - t0, split by the set point that carried it
    (seen on cmd/velocity on the vehicle side) into device -> joystick tick (its stamp), tick ->
    vehicle side, vehicle side -> MAVLink. With --link PROFILE the same is measured with the
    joystick on the base router and the executor on the vehicle router, meeting only through
    `link_sim` (the layout of `dkb sim --link`).
laser -> boundary: the bench plays the laser (SCIP 2.0 server); `sensor_publisher` and
    `boundary` run as processes. A scan frame leaves the laser at t0; the Boundary computed from
    it reaches the bench at t1.
zenoh: a bare put/echo round trip between the bench and a separate process on the same router
    (with a link: the echo on the vehicle router, the bench on the base router).

    python bench/bench_latency.py [--json] [--seconds S] [--force-seconds S] [--link PROFILE]
                                  [--write-docs]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

os.environ.setdefault("MAVLINK20", "1")
from docs_block import DOCS, write_block
from pymavlink import mavutil

from dkb_common.core.field import RangeField
from dkb_common.core.params import DKBParams
from dkb_common.core.timesync import make_reply
from dkb_common.protocols.scip import DKB_SIM_LASER
from dkb_common.wire.field_wire import field_to_wire, params_to_wire
from dkb_common.wire.messages import (
    Boundary,
    ClockSyncRequest,
    RangeScan,
    VehicleState,
    VelocitySetpoint,
    decode,
    encode,
)
from dkb_common.wire.topology import SCAN, key
from services.flight import FlightConfig, LinkLayout, link_configs
from services.launch import Launcher, free_port, free_ports, router_config, wait_alive
from services.sim.scip_server import ScipServer

FLEET, VEHICLE = "bench", "v1"
DEVICE_OUT = struct.Struct("<4sIq3d3d")  # device -> host
DEVICE_IN = struct.Struct("<4sIq3d")  # host -> device
K1 = 0.1
FORCE_N = 2.0  # a step of 0.2 m/s, inside any v_max the delay limit leaves on loopback
STEP_MS = (60.0, 140.0)  # force steps this far apart, uniformly (not locked to the 50 Hz stream)
CARRY_EPS_M_S = 1e-4  # a set point "carries" a step once vx moved this much towards it

ECHO = """
import sys, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", '["tcp/127.0.0.1:%d"]')
conf.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(conf) as s:
    pub = s.declare_publisher("bench/pong", express=True)
    sub = s.declare_subscriber("bench/ping", lambda x: pub.put(x.payload))
    print("ready", flush=True)
    sys.stdin.read()
"""


def pct(xs: list[float], q: float) -> float:
    return round(float(np.percentile(np.array(xs), q)), 3) if xs else math.nan


def bench_zenoh(session: zenoh.Session, router_port: int, n: int) -> list[float]:
    """Round trips (ms) of a 300-byte payload to a separate echo process."""
    proc = subprocess.Popen([sys.executable, "-c", ECHO % router_port], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        got = threading.Event()
        sub = session.declare_subscriber("bench/pong", lambda _s: got.set())
        pub = session.declare_publisher("bench/ping", express=True)
        payload = os.urandom(300)
        rtts: list[float] = []
        for _ in range(20):  # until the route exists
            got.clear()
            pub.put(payload)
            if got.wait(0.5):
                break
        for _ in range(n):
            got.clear()
            t0 = time.perf_counter_ns()
            pub.put(payload)
            if got.wait(1.0):
                rtts.append((time.perf_counter_ns() - t0) / 1e6)
            time.sleep(0.005)
        sub.undeclare()  # type: ignore[no-untyped-call]
        pub.undeclare()  # type: ignore[no-untyped-call]
        return rtts
    finally:
        if proc.stdin:
            proc.stdin.close()
        proc.wait(timeout=10)


def _session_cfg(router_port: int) -> dict[str, Any]:
    return {"mode": "peer", "connect": [f"tcp/127.0.0.1:{router_port}"],
            "listen": [f"tcp/127.0.0.1:{free_port()}"], "multicast_scouting": False}


def _ident() -> dict[str, str]:
    return {"fleet": FLEET, "vehicle": VEHICLE}


def _free_boundary(seq: int, now_ns: int) -> Boundary:
    """A boundary with nothing in range ahead (the joystick then passes the force through)."""
    segments, params = _FREE_PARTS
    return Boundary(source=f"{VEHICLE}/bench", seq=seq, stamp_ns=now_ns, segments=segments,
                    params=params, scan_stamps=(("laser", now_ns),), state_stamp_ns=now_ns,
                    compensation_s=0.0)


def _free_parts() -> tuple[Any, Any]:
    """The free boundary's segments and parameters, made once (the publisher thread then
    holds the interpreter only to encode)."""
    angles = np.radians(np.arange(-180.0, 180.0, 1.0))
    field = RangeField.from_planar_scan(np.full(angles.size, np.inf), angle_min=float(angles[0]),
                                        angle_increment=math.radians(1.0),
                                        coverage_rad=math.radians(30.0))
    return field_to_wire(field), params_to_wire(DKBParams(k1=K1, k2=0.1, v_max=0.5, d_sf=0.6,
                                                          d_th=1.0, unobserved="free"))


_FREE_PARTS = _free_parts()


@dataclass(frozen=True, kw_only=True)
class Sides:
    """Where the force path's processes and the bench's own sessions connect: one router on
    loopback, or a router per side with the link emulator between them."""

    base_session: dict[str, Any]  # the joystick's
    vehicle_session: dict[str, Any]  # the executor's
    base: zenoh.Session  # the bench on the base side: publishes the boundary, sees liveliness
    vehicle: zenoh.Session  # the bench on the vehicle side: sees set points as they arrive


@dataclass(frozen=True, kw_only=True)
class ForceStep:
    """One force step and where its first set point carrying the change was seen (ns, the
    host's monotonic clock, which every process on it shares)."""

    sent_ns: int  # the first device sample with the new force leaves the bench
    tick_ns: int | None  # that set point's stamp: the joystick tick that made it
    vehicle_ns: int | None  # it arrived on the vehicle side (Zenoh)
    mavlink_ns: int | None  # the autopilot received the first SET_POSITION_TARGET carrying it


BENCH_SWITCH_INTERVAL_S = 0.0002
HARDWARE_FIFO_PRIORITY = 20  # the bench's device and autopilot threads: above the services'
_priority_notes: list[str] = []


def _as_hardware() -> None:
    """SCHED_FIFO for this thread where the OS allows it: the device and the autopilot the
    bench plays are separate hardware, not subject to this host's load; refused, it says so."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HARDWARE_FIFO_PRIORITY))
    except (AttributeError, OSError) as e:
        note = f"bench threads at normal priority (SCHED_FIFO refused: {e})"
        if note not in _priority_notes:
            _priority_notes.append(note)
            print(f"bench_latency: {note}", file=sys.stderr)


def first_carrying(series: list[tuple[int, float]], t0_ns: int, target: float,
                   window_ns: int) -> int | None:
    """Index of the first (t, vx) at or after t0 whose vx moved from the last value before t0
    towards `target` by more than CARRY_EPS_M_S: the first set point carrying the step. The
    executor ramps a rise at max_accel_m_s2, so that set point may hold only part of it; a
    fall goes out whole. None if none within window_ns."""
    before = 0.0
    i = 0
    while i < len(series) and series[i][0] < t0_ns:
        before = series[i][1]
        i += 1
    sign = 1.0 if target > before else -1.0
    for j in range(i, len(series)):
        t, vx = series[j]
        if t - t0_ns > window_ns:
            return None
        if (vx - before) * sign > CARRY_EPS_M_S:
            return j
    return None


def bench_force_to_mavlink(sides: Sides, workdir: Path, seconds: float,
                           seed: int = 1) -> list[ForceStep]:
    """Pilot force steps at the device -> the first MAVLink set point carrying each, with the
    joystick tick that made it and its arrival on the vehicle side."""
    dev = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dev.bind(("127.0.0.1", 0))
    dev.setblocking(False)
    dev_port = dev.getsockname()[1]
    mav_port = free_port("udp")
    fc = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mav_port}", source_system=1,
                                    source_component=1)
    stop = threading.Event()
    measuring = threading.Event()
    rng = np.random.default_rng(seed)
    step_t: list[tuple[int, float]] = []  # (t0, new force)
    arrivals: list[tuple[int, float]] = []  # MAVLink: (t, vx body)
    setpoints: list[tuple[int, int, float]] = []  # Zenoh, vehicle side: (t, stamp, vx)
    host_addr: list[Any] = []

    def device() -> None:  # 1 kHz, like the real joystick's USB reports
        _as_hardware()
        seq = 0
        force = 0.0
        next_t = time.monotonic_ns()
        next_step = next_t + STEP_MS[1] * 1_000_000
        while not stop.is_set():
            try:
                while True:
                    data, addr = dev.recvfrom(64)
                    if len(data) == DEVICE_IN.size:
                        host_addr[:] = [addr]
            except (BlockingIOError, InterruptedError):
                pass
            now = time.monotonic_ns()
            stepped = now >= next_step
            if stepped:
                force = 0.0 if force else FORCE_N
                next_step = now + int(rng.uniform(*STEP_MS) * 1e6)
            if host_addr:
                t0 = time.monotonic_ns()
                dev.sendto(DEVICE_OUT.pack(b"DKBH", seq, t0, 0, 0, 0, force, 0, 0), host_addr[0])
                seq += 1
                if stepped and measuring.is_set():
                    step_t.append((t0, force))
            next_t += 1_000_000
            time.sleep(max(0.0, (next_t - time.monotonic_ns()) / 1e9))

    def autopilot() -> None:  # HEARTBEAT at 2 Hz, telemetry at 50 Hz like a flight controller
        _as_hardware()
        last_hb = last_tel = 0
        while not stop.is_set():
            m = fc.recv_match(blocking=True, timeout=0.005)
            now = time.monotonic_ns()
            if m is not None and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                arrivals.append((now, float(m.vx)))
            elif m is not None and m.get_type() == "COMMAND_LONG":
                fc.mav.command_ack_send(m.command, 0)
            try:
                if now - last_hb > 500_000_000 and fc.address is not None:
                    fc.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR,
                                          mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                          mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                                          | mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 4,
                                          mavutil.mavlink.MAV_STATE_ACTIVE)
                    last_hb = now
                if now - last_tel > 20_000_000 and fc.address is not None:
                    boot_ms = now // 1_000_000 % 2**32
                    fc.mav.local_position_ned_send(boot_ms, 0, 0, -1, 0, 0, 0)
                    fc.mav.attitude_send(boot_ms, 0, 0, 0, 0, 0, 0)
                    last_tel = now
            except OSError:
                pass

    def boundary_side() -> None:  # the boundary the joystick needs, at 35 Hz, from the base
        pub_b = sides.base.declare_publisher(key("boundary", FLEET, VEHICLE))
        seq = 0
        while not stop.is_set():
            pub_b.put(encode(_free_boundary(seq, time.monotonic_ns())))
            seq += 1
            stop.wait(1 / 35)
        pub_b.undeclare()  # type: ignore[no-untyped-call]

    def onboard_scans() -> None:  # what the executor's onboard guard limits by: free space
        pub_s = sides.vehicle.declare_publisher(key(SCAN, FLEET, VEHICLE, sensor="laser"))
        free = np.full(1081, np.inf)
        seq = 0
        while not stop.is_set():
            pub_s.put(encode(RangeScan(
                source=f"{VEHICLE}/bench/laser", seq=seq, stamp_ns=time.monotonic_ns(),
                sensor_id="laser", angle_min_rad=math.radians(-135.0),
                angle_increment_rad=math.radians(0.25), ranges_m=free, range_max_m=4.0,
                coverage_rad=math.radians(5.0), mount_offset_m=np.zeros(3),
                mount_rotation=np.eye(3))))
            seq += 1
            stop.wait(1 / 35)
        pub_s.undeclare()  # type: ignore[no-untyped-call]

    def on_setpoint(sample: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        try:
            sp = decode(sample.payload.to_bytes(), VelocitySetpoint)
        except ValueError:
            return
        setpoints.append((t, sp.stamp_ns, float(sp.velocity_body_m_s[0])))

    sub = sides.vehicle.declare_subscriber(key("cmd/velocity", FLEET, VEHICLE), on_setpoint)
    threads = [threading.Thread(target=f, daemon=True)
               for f in (device, autopilot, boundary_side, onboard_scans)]
    for t in threads:
        t.start()
    with Launcher(workdir / "force") as launcher:
        launcher.start("velocity_executor", {
            "identity": _ident(), "session": sides.vehicle_session,
            "mavlink_url": f"udpout:127.0.0.1:{mav_port}", "flavour": "ardupilot"})
        launcher.start("joystick", {
            "identity": _ident(), "session": sides.base_session, "k1": K1, "k2": 0.1,
            "device": {"kind": "udp", "host": "127.0.0.1", "port": dev_port}})
        wait_alive(sides.base, FLEET, VEHICLE, ["velocity_executor", "joystick"], timeout_s=30)
        time.sleep(3.0)  # clock sync and mode engagement
        measuring.set()
        time.sleep(seconds)
        measuring.clear()
        time.sleep(0.5)  # the last step's set points
    stop.set()
    for t in threads:
        t.join(timeout=2)
    sub.undeclare()  # type: ignore[no-untyped-call]
    dev.close()
    fc.close()
    mav = list(arrivals)
    zsp = [(t, vx) for t, _stamp, vx in setpoints]
    stamps = [stamp for _t, stamp, _vx in setpoints]
    window = 300_000_000
    out = []
    for t0, f in step_t:
        target = K1 * f
        i = first_carrying(mav, t0, target, window)
        j = first_carrying(zsp, t0, target, window)
        out.append(ForceStep(sent_ns=t0, tick_ns=None if j is None else stamps[j],
                             vehicle_ns=None if j is None else zsp[j][0],
                             mavlink_ns=None if i is None else mav[i][0]))
    return out


def force_figures(steps: list[ForceStep], prefix: str = "") -> dict[str, Any]:
    """p50 / p99 of the whole path and of its stages (ms), and the sample counts."""
    def ms(a: int | None, b: int | None) -> float | None:
        return None if a is None or b is None else (b - a) / 1e6

    whole = [v for s in steps if (v := ms(s.sent_ns, s.mavlink_ns)) is not None]
    res: dict[str, Any] = {
        f"{prefix}force_to_mavlink_p50_ms": pct(whole, 50),
        f"{prefix}force_to_mavlink_p99_ms": pct(whole, 99),
        f"{prefix}force_samples": len(whole),
        f"{prefix}force_steps_missed": len(steps) - len(whole),
    }
    for name, a, b in (("device_to_tick", "sent_ns", "tick_ns"),
                       ("tick_to_vehicle", "tick_ns", "vehicle_ns"),
                       ("vehicle_to_mavlink", "vehicle_ns", "mavlink_ns")):
        xs = [v for s in steps if (v := ms(getattr(s, a), getattr(s, b))) is not None]
        res[f"{prefix}{name}_p50_ms"] = pct(xs, 50)
        res[f"{prefix}{name}_p99_ms"] = pct(xs, 99)
    return res


def bench_laser_to_boundary(session: zenoh.Session, router_port: int, workdir: Path,
                            seconds: float) -> list[float]:
    """A laser frame leaving the sensor -> the Boundary made from it at the bench (ms)."""
    p = DKB_SIM_LASER
    steps = p.amax + 1
    angles = np.array([p.angle_of_step(s) for s in range(steps)])
    wall_mm = np.where(np.cos(angles) > 0.3, 1500.0 / np.maximum(np.cos(angles), 1e-6), 1)
    wall_mm = np.where(wall_mm >= p.dmax_mm, 1, wall_mm).astype(np.int64)
    sent: list[int] = []

    def frame_filter(frame: bytes) -> bytes:
        if b"\n99b\n" in frame[:40]:
            sent.append(time.monotonic_ns())
        return frame

    received: list[tuple[int, int]] = []  # (t receive, laser stamp)

    def on_boundary(sample: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        try:
            b = decode(sample.payload.to_bytes(), Boundary)
        except ValueError:
            return
        for sensor, stamp in b.scan_stamps:
            if sensor == "laser":
                received.append((t, stamp))

    stop = threading.Event()

    def vehicle_side() -> None:
        pub = session.declare_publisher(key("state", FLEET, VEHICLE))
        q = session.declare_queryable(
            key("clock", FLEET, VEHICLE),
            lambda query: query.reply(query.key_expr, encode(make_reply(
                decode(query.payload.to_bytes(), ClockSyncRequest), source=f"{VEHICLE}/bench",
                t2_ns=time.monotonic_ns(), t3_ns=time.monotonic_ns()))) if query.payload else None,
        )
        seq = 0
        while not stop.is_set():
            now = time.monotonic_ns()
            pub.put(encode(VehicleState(
                source=f"{VEHICLE}/bench", seq=seq, stamp_ns=now,
                position_world_m=np.zeros(3), velocity_world_m_s=np.zeros(3),
                velocity_body_m_s=np.zeros(3), attitude_rpy_rad=np.zeros(3), yaw_rate_rad_s=0.0,
                armed=True, mode="GUIDED", link_ok=True)))
            seq += 1
            stop.wait(0.02)
        pub.undeclare()  # type: ignore[no-untyped-call]
        q.undeclare()  # type: ignore[no-untyped-call]

    sub = session.declare_subscriber(key("boundary", FLEET, VEHICLE), on_boundary)
    th = threading.Thread(target=vehicle_side, daemon=True)
    th.start()
    with ScipServer(lambda _now: wall_mm, p, frame_filter=frame_filter) as laser, \
            Launcher(workdir / "laser") as launcher:
        launcher.start("sensor_publisher", {
            "identity": _ident(), "session": _session_cfg(router_port),
            "laser": [{"sensor_id": "laser", "target": f"tcp://127.0.0.1:{laser.port}"}]})
        launcher.start("boundary", {"identity": _ident(), "session": _session_cfg(router_port)})
        wait_alive(session, FLEET, VEHICLE, ["sensor_publisher", "boundary"], timeout_s=30)
        time.sleep(2.0)
        sent.clear()
        received.clear()
        time.sleep(seconds)
    stop.set()
    th.join(timeout=2)
    sub.undeclare()  # type: ignore[no-untyped-call]
    # each boundary names the scan it used by the scan's measurement stamp; the frame that
    # carried it is the last one sent before the boundary came back
    lat = []
    frames = np.array(sent, dtype=np.int64)
    period = 1e9 / (p.scan_rpm / 60.0)
    for t, _stamp in received:
        i = int(np.searchsorted(frames, t)) - 1
        if i >= 0 and t - frames[i] < 3 * period:
            lat.append((t - frames[i]) / 1e6)
    return lat


def write_docs(res: dict[str, Any], links: list[str]) -> None:
    lines = [
        f"Measured by `python bench/bench_latency.py --write-docs"
        f"{''.join(f' --link {p}' for p in links)}` on {res['machine']} (load average "
        f"{res['load_1m']} as it ended), every service a separate process on loopback through "
        "one Zenoh router:",
        "",
        "| path | p50 | p99 | p50 / Zenoh RTT p50 |",
        "|---|---|---|---|",
        f"| bare Zenoh round trip (300 B) | {res['zenoh_rtt_p50_ms']} ms | "
        f"{res['zenoh_rtt_p99_ms']} ms | 1 |",
        f"| pilot force -> MAVLink set point | {res['force_to_mavlink_p50_ms']} ms | "
        f"{res['force_to_mavlink_p99_ms']} ms | {res['force_ratio_p50']} |",
        f"| &nbsp; device sample -> joystick tick | {res['device_to_tick_p50_ms']} ms | "
        f"{res['device_to_tick_p99_ms']} ms | |",
        f"| &nbsp; tick -> set point at the vehicle | {res['tick_to_vehicle_p50_ms']} ms | "
        f"{res['tick_to_vehicle_p99_ms']} ms | |",
        f"| &nbsp; at the vehicle -> MAVLink | {res['vehicle_to_mavlink_p50_ms']} ms | "
        f"{res['vehicle_to_mavlink_p99_ms']} ms | |",
        f"| laser frame -> boundary | {res['laser_to_boundary_p50_ms']} ms | "
        f"{res['laser_to_boundary_p99_ms']} ms | {res['laser_ratio_p50']} |",
        "",
        f"Samples: {res['zenoh_samples']} round trips, {res['force_samples']} force steps "
        f"({res['force_steps_missed']} without a carrying set point), "
        f"{res['laser_samples']} boundaries.",
    ]
    for profile in links:
        t = profile.replace("-", "_") + "_"
        lines += [
            "",
            f"Over the `{profile}` link (joystick on the base router, executor on the vehicle "
            "router, the two meeting only through `link_sim`, as `dkb sim --link` flies):",
            "",
            "| path | p50 | p99 |",
            "|---|---|---|",
            f"| Zenoh round trip through the link | {res[t + 'zenoh_rtt_p50_ms']} ms | "
            f"{res[t + 'zenoh_rtt_p99_ms']} ms |",
            f"| pilot force -> MAVLink set point | {res[t + 'force_to_mavlink_p50_ms']} ms | "
            f"{res[t + 'force_to_mavlink_p99_ms']} ms |",
            f"| &nbsp; device sample -> joystick tick | {res[t + 'device_to_tick_p50_ms']} ms "
            f"| {res[t + 'device_to_tick_p99_ms']} ms |",
            f"| &nbsp; tick -> set point at the vehicle | {res[t + 'tick_to_vehicle_p50_ms']} "
            f"ms | {res[t + 'tick_to_vehicle_p99_ms']} ms |",
            f"| &nbsp; at the vehicle -> MAVLink | {res[t + 'vehicle_to_mavlink_p50_ms']} ms | "
            f"{res[t + 'vehicle_to_mavlink_p99_ms']} ms |",
            "",
            f"Samples: {res[t + 'zenoh_samples']} round trips, {res[t + 'force_samples']} force "
            f"steps ({res[t + 'force_steps_missed']} without a carrying set point).",
        ]
    write_block("bench_latency", "Latency across the services", lines)


def _client_config(port: int) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _wait_listening(port: int, timeout_s: float = 30.0) -> None:
    """Until something accepts TCP connections on the loopback port (a router started)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"nothing listens on 127.0.0.1:{port} after {timeout_s} s") from None
            time.sleep(0.05)


def _check_alive(launcher: Launcher) -> None:
    """Give up at once, with its log, when a process of the bench has exited."""
    dead = launcher.dead()
    if dead:
        raise RuntimeError(f"{dead[0].name} exited:\n{dead[0].log_tail(20)}")


def _client(port: int) -> dict[str, Any]:
    return {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}


def bench_loopback(work: Path, seconds: float, force_seconds: float) -> dict[str, Any]:
    """Every service a peer of one router on loopback (the bench's own session)."""
    router_port = free_port()
    with zenoh.open(router_config(router_port)) as session:
        rtt = bench_zenoh(session, router_port, 500)
        force = bench_force_to_mavlink(Sides(base_session=_session_cfg(router_port),
                                             vehicle_session=_session_cfg(router_port),
                                             base=session, vehicle=session),
                                       work, force_seconds)
        laser = bench_laser_to_boundary(session, router_port, work, seconds)
    return {"zenoh_rtt_p50_ms": pct(rtt, 50), "zenoh_rtt_p99_ms": pct(rtt, 99),
            **force_figures(force),
            "laser_to_boundary_p50_ms": pct(laser, 50), "laser_to_boundary_p99_ms": pct(laser, 99),
            "zenoh_samples": len(rtt), "laser_samples": len(laser)}


def bench_linked(profile: str, work: Path, force_seconds: float) -> dict[str, Any]:
    """The force path with the joystick on the base side's router and the executor on the
    vehicle's, the two routers meeting only through link_sim (as `dkb sim --link` flies)."""
    ports = free_ports({"router_vehicle": "tcp", "router_vehicle_wifi": "tcp",
                        "router_base": "tcp", "link": "tcp"})
    flight = FlightConfig(link=profile, fleet=FLEET, vehicle=VEHICLE)
    flight.link_profile()  # a missing profile stops here
    configs = link_configs(flight, ports, LinkLayout(sock_dir=work))
    tag = profile.replace("-", "_") + "_"
    with Launcher(work / "link") as launcher:
        for name in ("router_vehicle", "router_base"):
            launcher.start("zenoh_router", configs[name], name=name)
        _wait_listening(ports["router_base"])
        _wait_listening(ports["router_vehicle"])
        launcher.start("link_sim", configs["link_sim"], name="link_sim")  # a base-router client
        with zenoh.open(_client_config(ports["router_base"])) as base, \
                zenoh.open(_client_config(ports["router_vehicle"])) as vehicle:
            wait_alive(base, FLEET, VEHICLE, ["router_vehicle", "link_sim"], timeout_s=60,
                       check=lambda: _check_alive(launcher))
            rtt = bench_zenoh(base, ports["router_vehicle"], 500)
            force = bench_force_to_mavlink(Sides(
                base_session=_client(ports["router_base"]),
                vehicle_session=_client(ports["router_vehicle"]), base=base, vehicle=vehicle),
                work, force_seconds)
    return {f"{tag}zenoh_rtt_p50_ms": pct(rtt, 50), f"{tag}zenoh_rtt_p99_ms": pct(rtt, 99),
            f"{tag}zenoh_samples": len(rtt), **force_figures(force, tag)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--seconds", type=float, default=10.0, help="measuring time of the laser path")
    ap.add_argument("--force-seconds", type=float, default=35.0,
                    help="measuring time of the force path (a step every 60-140 ms)")
    ap.add_argument("--link", action="append", default=[], metavar="PROFILE",
                    help="also measure the force path over this deploy/links profile "
                         "(repeatable), e.g. wifi-good")
    ap.add_argument("--write-docs", action="store_true", help=f"record the figures in {DOCS.name}")
    args = ap.parse_args()
    # the bench's threads stand for separate devices: hand the interpreter over quickly
    sys.setswitchinterval(BENCH_SWITCH_INTERVAL_S)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        res: dict[str, Any] = bench_loopback(work, args.seconds, args.force_seconds)
        for profile in args.link:
            res.update(bench_linked(profile, work / profile, args.force_seconds))
    res["machine"] = f"{platform.machine()}, CPython {platform.python_version()}"
    res["load_1m"] = round(os.getloadavg()[0], 2)  # the host's load as the run ended
    base = res["zenoh_rtt_p50_ms"]
    res["force_ratio_p50"] = round(res["force_to_mavlink_p50_ms"] / base, 1) if base else None
    res["laser_ratio_p50"] = round(res["laser_to_boundary_p50_ms"] / base, 1) if base else None
    if args.write_docs:
        write_docs(res, args.link)
    print(json.dumps(res) if args.json else "\n".join(f"{k:36s} {v}" for k, v in res.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
