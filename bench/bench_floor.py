"""What the shape of a scenario B flight costs with no work in it: the floor under bench_loop's
`flight_cpu_pct`.

Eight processes, as a flight has them: `dkb sim` (the Zenoh router and a subscriber to every
key, as its recorder), vehicle_sim, laser_sim, haptic_sim, sensor_publisher,
velocity_executor, boundary and joystick, each with a Zenoh peer session on that router (the
flight's sessions). Each publishes the flight's topics at the flight's rates with payloads of
the flight's sizes (opaque bytes: no message is made or decoded) to the same subscribers,
whose callbacks do nothing but count. Besides Zenoh:

- the haptic device's UDP exchange at 1 kHz both ways, joystick and haptic_sim each on the
  services' own `Loop` (absolute deadlines, the spin, SCHED_FIFO for the tick thread where
  allowed), reading with the same non-blocking drain;
- MAVLink-sized datagrams: the vehicle's telemetry and rangefinders to the executor, its set
  points (the 50 Hz stream and those on change) back;
- a laser frame's bytes over TCP at the UST-10LX's 40 Hz, each published by
  sensor_publisher as a scan;
- the boundary service publishing a boundary per laser scan, the joystick and the boundary
  asking the executor's clock queryable every 200 ms.

Rates and sizes are those of a scenario B flight's record (`RATES`, `SIZES`: dkb sim's
record.mcap, every key's messages per second and mean payload). CPU is measured as
bench_loop measures it (utime + stime of every process over the window, % of one core).

    python bench/bench_floor.py [--vehicles 1,2,4] [--device-hz 1000,250] [--seconds S]
                                [--json] [--write-docs]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import platform
import selectors
import socket
import threading
import time
from collections.abc import Callable
from multiprocessing.synchronize import Event as MpEvent
from typing import Any

import zenoh
from bench_loop import CpuMeter
from docs_block import DOCS, write_block

from services.argtypes import number_list, seconds_up_to
from services.common.clock import MONOTONIC
from services.launch import free_ports, router_config
from services.runtime import LOOPBACK_LISTEN, Loop, RateLimitedLog, log

FLEET = "dkb/floor"
# messages per second of a scenario B flight (its record), by key below dkb/<fleet>/<vehicle>
RATES = {"sim/truth": 100.0, "haptic": 100.0, "cmd/velocity": 72.0, "state": 50.0,
         "scan/range_down": 50.0, "scan/laser": 40.0, "boundary": 40.0, "scan/sonar": 20.0}
SIZES = {"sim/truth": 376, "haptic": 323, "cmd/velocity": 345, "state": 412,
         "scan/range_down": 411, "scan/laser": 4734, "boundary": 5597, "scan/sonar": 405}
SCIP_FRAME = 6700  # an ME reply of 1081 steps with intensities, in bytes
MAVLINK = 60  # a MAVLink 2 telemetry or set-point datagram, about
HAPTIC_DATAGRAM = 64  # a device sample or command
CLOCK_HZ = 5.0  # each vehicle-clock client's exchanges
WORLD = ("vehicle_sim", "laser_sim", "haptic_sim")  # one process each, hosting every vehicle
PER_VEHICLE = ("sensor_publisher", "velocity_executor", "boundary", "joystick")


def k(vehicle: str, name: str) -> str:
    return f"{FLEET}/{vehicle}/{name}"


class Role:
    """One process: a peer session on the router, its loops and its counters."""

    def __init__(self, name: str, router_port: int, stop: threading.Event) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{router_port}"]')
        conf.insert_json5("listen/endpoints", f'["{LOOPBACK_LISTEN}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.name = name
        self.session = zenoh.open(conf)
        self.stop = stop
        self.received = 0
        self.loops: list[Loop] = []
        self.threads: list[threading.Thread] = []
        self.decls: list[Any] = []

    def count(self, _sample: Any) -> None:
        self.received += 1

    def sub(self, vehicle: str, *names: str, fn: Callable[[Any], None] | None = None) -> None:
        for n in names:
            self.decls.append(self.session.declare_subscriber(k(vehicle, n), fn or self.count))

    def pub(self, vehicle: str, name: str) -> Callable[[], None]:
        p = self.session.declare_publisher(k(vehicle, name))
        self.decls.append(p)
        payload, stop = bytes(SIZES[name]), self.stop

        def put() -> None:
            try:
                p.put(payload)
            except zenoh.ZError:
                if not stop.is_set():  # a callback still running as the session closes
                    raise
        return put

    def every(self, hz: float, fn: Callable[[int], None], name: str) -> None:
        self.loops.append(Loop(hz, fn, clock=MONOTONIC, stop=self.stop, name=name,
                               warn=RateLimitedLog(log)))

    def thread(self, fn: Callable[[], None]) -> None:
        self.threads.append(threading.Thread(target=fn, daemon=True))

    def run(self) -> dict[str, tuple[float, float]]:
        """Run until stopped; each loop's (achieved rate / its rate, overruns %)."""
        for lp in self.loops:
            self.threads.append(threading.Thread(target=lp.run, daemon=True))
        t0 = time.monotonic()
        for t in self.threads:
            t.start()
        self.stop.wait()
        wall = time.monotonic() - t0
        for t in self.threads:
            t.join(timeout=2.0)
        self.session.close()  # type: ignore[no-untyped-call]
        return {f"{self.name}.{lp.name}": (lp.ticks / (wall * lp.hz),
                                           100.0 * lp.overruns / max(lp.ticks, 1))
                for lp in self.loops}


def _every_nth(rate_hz: float, loop_hz: float) -> Callable[[], bool]:
    """True on the ticks of a loop at loop_hz that a stream at rate_hz falls on."""
    acc = [0.0]

    def due() -> bool:
        acc[0] += rate_hz / loop_hz
        if acc[0] >= 1.0:
            acc[0] -= 1.0
            return True
        return False
    return due


def _recv_all(r: Role, socks: list[socket.socket], on: Callable[[int, bytes, Any], None]
              ) -> Callable[[], None]:
    """A reader thread's body: every datagram of `socks` to on(index, data, address)."""
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, i)

    def run() -> None:
        while not r.stop.is_set():
            for key, _ in sel.select(timeout=0.5):
                s = socks[key.data]
                try:
                    while True:
                        data, addr = s.recvfrom(2048)
                        on(key.data, data, addr)
                except (BlockingIOError, ConnectionRefusedError):
                    pass
    return run


def vehicle_sim(r: Role, ports: Ports, vehicles: list[str], _hz: float) -> None:
    truths = [r.pub(v, "sim/truth") for v in vehicles]

    def truth(_now: int) -> None:
        for t in truths:
            t()

    r.every(RATES["sim/truth"], truth, "truth")
    socks = []
    for i in range(len(vehicles)):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", ports["mavlink"][i]))
        socks.append(s)
    peers: dict[int, Any] = {}
    sonar = _every_nth(RATES["scan/sonar"], RATES["state"])
    datagram = bytes(MAVLINK)

    def telemetry(_now: int) -> None:  # attitude, local position, the downward rangefinder
        with_sonar = sonar()
        for i, addr in list(peers.items()):
            for kind in (b"a", b"p", b"d") + ((b"s",) if with_sonar else ()):
                socks[i].sendto(kind + datagram, addr)

    def on_setpoint(i: int, _data: bytes, addr: Any) -> None:
        peers[i] = addr
        r.received += 1

    r.every(RATES["state"], telemetry, "telemetry")
    r.thread(_recv_all(r, socks, on_setpoint))


def laser_sim(r: Role, ports: Ports, vehicles: list[str], _hz: float) -> None:
    for v in vehicles:
        r.sub(v, "sim/truth")
    servers = [socket.create_server(("127.0.0.1", p)) for p in ports["scip"]]
    frame = bytes(SCIP_FRAME)
    conns: dict[int, socket.socket] = {}

    def accept() -> None:
        for s in servers:
            s.settimeout(0.5)
        while not r.stop.is_set() and len(conns) < len(servers):
            for i, s in enumerate(servers):
                if i in conns:
                    continue
                try:
                    conns[i] = s.accept()[0]
                except TimeoutError:
                    continue

    def send(_now: int) -> None:
        for c in list(conns.values()):
            c.sendall(frame)

    r.thread(accept)
    r.every(RATES["scan/laser"], send, "laser")


def haptic_sim(r: Role, ports: Ports, vehicles: list[str], hz: float) -> None:
    socks = []
    for i, v in enumerate(vehicles):
        r.sub(v, "sim/truth")
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", ports["haptic"][i]))
        s.setblocking(False)
        socks.append(s)
    sample = bytes(HAPTIC_DATAGRAM)
    peers: dict[int, Any] = {}

    def tick(_now: int) -> None:
        for i, s in enumerate(socks):
            while True:
                try:
                    _data, addr = s.recvfrom(2048)
                except BlockingIOError:
                    break
                peers[i] = addr
            if i in peers:
                s.sendto(sample, peers[i])

    r.every(hz, tick, "tick")


def sensor_publisher(r: Role, ports: Ports, vehicles: list[str], _hz: float) -> None:
    (v,), i = vehicles, int(vehicles[0][1:]) - 1
    scan = r.pub(v, "scan/laser")

    def read() -> None:
        while not r.stop.is_set():
            try:
                s = socket.create_connection(("127.0.0.1", ports["scip"][i]), timeout=0.5)
                break
            except OSError:
                r.stop.wait(0.05)
        else:
            return
        s.settimeout(0.5)
        got = 0
        while not r.stop.is_set():
            try:
                data = s.recv(65536)
            except TimeoutError:
                continue
            if not data:
                return
            got += len(data)
            while got >= SCIP_FRAME:  # a whole frame: one scan
                got -= SCIP_FRAME
                scan()

    r.thread(read)


def velocity_executor(r: Role, ports: Ports, vehicles: list[str], _hz: float) -> None:
    (v,), i = vehicles, int(vehicles[0][1:]) - 1
    outs = {b"p": r.pub(v, "state"), b"d": r.pub(v, "scan/range_down"),
            b"s": r.pub(v, "scan/sonar")}
    r.sub(v, "scan/laser")
    mav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav.connect(("127.0.0.1", ports["mavlink"][i]))
    setpoint = bytes(MAVLINK)
    lock = threading.Lock()

    def send_setpoint() -> None:
        with lock, contextlib.suppress(ConnectionRefusedError):  # not bound yet
            mav.send(setpoint)

    def on_cmd(_sample: Any) -> None:  # a set point: forwarded at once
        r.received += 1
        send_setpoint()

    def on_telemetry(_i: int, data: bytes, _addr: Any) -> None:  # the MAVLink reader
        r.received += 1
        out = outs.get(data[:1])
        if out is not None:
            out()

    r.sub(v, "cmd/velocity", fn=on_cmd)
    r.decls.append(r.session.declare_queryable(k(v, "clock"),
                                               lambda q: q.reply(q.key_expr, bytes(48))))
    r.every(RATES["state"], lambda _now: send_setpoint(), "stream")
    r.thread(_recv_all(r, [mav], on_telemetry))


def _clock_client(r: Role, vehicle: str) -> None:
    def ask(_now: int) -> None:
        for reply in r.session.get(k(vehicle, "clock"), timeout=0.5):
            r.received += reply.ok is not None

    r.every(CLOCK_HZ, ask, "clock")


def boundary(r: Role, ports: Ports, vehicles: list[str], _hz: float) -> None:
    (v,) = vehicles
    out = r.pub(v, "boundary")
    r.sub(v, "state", "scan/range_down", "scan/sonar")

    def on_scan(_sample: Any) -> None:
        r.received += 1
        out()

    r.sub(v, "scan/laser", fn=on_scan)
    _clock_client(r, v)


def joystick(r: Role, ports: Ports, vehicles: list[str], hz: float) -> None:
    (v,), i = vehicles, int(vehicles[0][1:]) - 1
    r.sub(v, "boundary", "state")
    cmd, haptic = r.pub(v, "cmd/velocity"), r.pub(v, "haptic")
    dev = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dev.connect(("127.0.0.1", ports["haptic"][i]))
    dev.setblocking(False)
    command = bytes(HAPTIC_DATAGRAM)
    sp, hp = _every_nth(RATES["cmd/velocity"], hz), _every_nth(RATES["haptic"], hz)

    def tick(_now: int) -> None:
        while True:
            try:
                dev.recv(2048)
            except (BlockingIOError, ConnectionRefusedError):
                break
            r.received += 1
        dev.send(command)
        if sp():
            cmd()
        if hp():
            haptic()

    r.every(hz, tick, "tick")
    _clock_client(r, v)


Ports = dict[str, list[int]]
SETUPS: dict[str, Callable[[Role, Ports, list[str], float], None]] = {
    "vehicle_sim": vehicle_sim, "laser_sim": laser_sim, "haptic_sim": haptic_sim,
    "sensor_publisher": sensor_publisher, "velocity_executor": velocity_executor,
    "boundary": boundary, "joystick": joystick,
}


def role_main(role: str, vehicles: list[str], ports: Ports, hz: float, ready: Any,
              stop_mp: MpEvent) -> None:
    stop = threading.Event()
    r = Role(role if role in WORLD else f"{role}:{vehicles[0]}", ports["router"][0], stop)
    SETUPS[role](r, ports, vehicles, hz)

    def relay_stop() -> None:
        stop_mp.wait()
        stop.set()

    threading.Thread(target=relay_stop, daemon=True).start()
    ready.put(role)
    ready.put(r.run())


def measure(seconds: float, vehicles: int = 1, device_hz: float = 1000.0) -> dict[str, Any]:
    """The CPU of the shape of a flight (vehicles = 1) or a fleet of `vehicles`."""
    names = [f"v{i + 1}" for i in range(vehicles)]
    kinds = {"router": "tcp"} | {f"{kind}{i}": proto for i in range(vehicles) for kind, proto in
                                 (("scip", "tcp"), ("mavlink", "udp"), ("haptic", "udp"))}
    flat = free_ports(kinds)
    ports: Ports = {"router": [flat["router"]]} | {
        kind: [flat[f"{kind}{i}"] for i in range(vehicles)]
        for kind in ("scip", "mavlink", "haptic")}
    plan = [(role, names) for role in WORLD] + [
        (role, [v]) for v in names for role in PER_VEHICLE]
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Queue(), ctx.Event()
    received = [0]
    with zenoh.open(router_config(ports["router"][0])) as router:
        rec = router.declare_subscriber(f"{FLEET}/**",  # the recorder's
                                        lambda _s: received.__setitem__(0, received[0] + 1))
        procs = {f"{role}" if vehicles == 1 or role in WORLD else f"{role}:{vs[0]}":
                 ctx.Process(target=role_main, args=(role, vs, ports, device_hz, ready, stop))
                 for role, vs in plan}
        try:
            for p in procs.values():
                p.start()
            for _ in procs:
                ready.get(timeout=120.0)
            time.sleep(2.0)  # every peer linked, every loop at its rate
            meter = CpuMeter({"dkb sim": os.getpid(), **{n: p.pid for n, p in procs.items()
                                                        if p.pid is not None}})
            n0 = received[0]
            time.sleep(seconds)  # the measurement: the processes run meanwhile
            cpu = meter.stop()
            rate = (received[0] - n0) / seconds
            stop.set()
            loops: dict[str, tuple[float, float]] = {}
            for _ in procs:
                loops.update(ready.get(timeout=30.0))
        finally:
            stop.set()
            for p in procs.values():
                p.join(timeout=10.0)
                if p.is_alive():
                    p.kill()
                    p.join()
        rec.undeclare()  # type: ignore[no-untyped-call]
    worst = min(loops, key=lambda n: loops[n][0])
    return {"vehicles": vehicles, "device_hz": device_hz, "seconds": seconds, "cpu_pct": cpu,
            "recorded_msgs_per_s": round(rate, 1),
            "realtime_factor": round(loops[worst][0], 3), "worst_loop": worst,
            "overruns_max_pct": round(max(o for _, o in loops.values()), 2),
            "slowest_loops": {n: [round(f, 3), round(o, 2)] for n, (f, o) in
                              sorted(loops.items(), key=lambda x: x[1][0])[:5]},
            # the loops whose ticks do not wait on a reply (a clock exchange does)
            "slowest_timed_loop": min(((n, round(f, 3)) for n, (f, _) in loops.items()
                                       if not n.endswith(".clock")), key=lambda x: x[1])}


def docs_lines(res: dict[str, Any]) -> list[str]:
    load = ", ".join(f"{x:g}" for x in res["load_avg_1_5_15"])
    lines = [f"Measured by `python bench/bench_floor.py --vehicles "
             f"{','.join(str(v) for v in res['vehicles'])} --device-hz "
             f"{','.join(f'{h:g}' for h in res['device_hz'])} --write-docs` on {res['machine']}, "
             f"load average {load} at the start, {res['seconds']:g} s per run:", "",
             "| vehicles | device loops (Hz) | CPU, % of one core | real-time factor (worst loop) "
             "| besides the clock exchanges | overruns max % | messages/s at the recorder |",
             "|---|---|---|---|---|---|---|"]
    for run in res["runs"]:
        lines.append(f"| {run['vehicles']} | {run['device_hz']:g} | {run['cpu_pct']['total']} "
                     f"| {run['realtime_factor']} ({run['worst_loop']}) "
                     f"| {run['slowest_timed_loop'][1]} ({run['slowest_timed_loop'][0]}) "
                     f"| {run['overruns_max_pct']} | {run['recorded_msgs_per_s']} |")
    one = next((r for r in res["runs"] if r["vehicles"] == 1), None)
    if one is not None:
        per = ", ".join(f"{n} {v}" for n, v in one["cpu_pct"].items() if n != "total")
        lines += ["", f"One vehicle, {one['device_hz']:g} Hz, by process (% of one core): {per}."]
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=number_list(int, 1, 16), default=[1],
                    help="vehicle counts, e.g. 1,2,4 (default 1: a flight)")
    ap.add_argument("--device-hz", type=number_list(float, 100.0, 10_000.0, "Hz"),
                    default=[1000.0],
                    help="the joysticks' and devices' loop rates, e.g. 1000,250 (default 1000)")
    ap.add_argument("--seconds", type=seconds_up_to(600.0), default=20.0,
                    help="per run, up to 600 (default 20)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--write-docs", action="store_true",
                    help="write the figures into docs/benchmarks.md")
    args = ap.parse_args(argv)
    load = os.getloadavg()
    runs = []
    for hz in args.device_hz:
        for n in args.vehicles:
            run = measure(args.seconds, n, hz)
            runs.append(run)
            if not args.json:
                print(f"{n} vehicle(s), device loops at {hz:g} Hz: {run['cpu_pct']['total']} % "
                      f"of one core, real-time factor {run['realtime_factor']} "
                      f"({run['worst_loop']}), overruns up to {run['overruns_max_pct']} %, "
                      f"{run['recorded_msgs_per_s']} messages/s at the recorder", flush=True)
                if run["realtime_factor"] < 0.99:
                    print("  slowest loops (rate factor, overruns %): " + ", ".join(
                        f"{n} {f} {o}" for n, (f, o) in run["slowest_loops"].items()))
                    print("  slowest besides the clock exchanges: {} {}".format(
                        *run["slowest_timed_loop"]))
                if n == 1:
                    for name, v in run["cpu_pct"].items():
                        if name != "total":
                            print(f"  {name:18s} {v:5.1f} %")
    res = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, CPython "
                      f"{platform.python_version()}",
           "load_avg_1_5_15": [round(x, 2) for x in load], "seconds": args.seconds,
           "vehicles": args.vehicles, "device_hz": args.device_hz, "runs": runs}
    if args.json:
        print(json.dumps(res, indent=2))
    if args.write_docs:
        write_block("bench_floor", "The floor: the shape with no work", docs_lines(res), DOCS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
