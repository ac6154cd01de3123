"""The 1 kHz loops' timing and the services' CPU, idle and during a scenario B flight.

idle: `joystick` and `haptic_sim` as processes on one in-process Zenoh router, nothing else
    (the joystick fails safe, the device holds still); both still tick at 1 kHz.
flight: a whole scenario B flight (services.flight.Flight, as `dkb sim` flies it, this process
    being `dkb sim`: router and recorder).

Each loop writes its per-tick record (start, lateness against its grid, run time) when it
ends (`DKB_LOOP_TIMING_DIR`, services/runtime.py). Period jitter is |interval between two tick
starts - period|; lateness is start - deadline; an overrun is a tick that ended past the next
deadline. CPU is utime + stime from /proc/<pid>/stat of every process (this one and its
children) between the start and the end of the measurement, in per cent of one core.
The machine's load average is printed beside the figures: on a shared machine they are noisy.

After the flight, the flight's shape without work (bench/bench_floor.py) in the same run:
`floor_cpu_pct` and `flight_to_floor`, the flight's CPU over it.

    python bench/bench_loop.py [--json] [--idle-seconds S] [--no-flight] [--no-floor]
                               [--write-docs]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import zenoh
from docs_block import DOCS, write_block

from services.flight import Flight, FlightConfig, FlightResult, allocate_ports, service_configs
from services.launch import Launcher, router_config, wait_alive
from services.runtime import TIMING_DIR_ENV

CLK_TCK = os.sysconf("SC_CLK_TCK")
SAMPLE_S = 0.25  # CPU sampling period
FLOOR_SECONDS = 20.0  # the flight's shape without work, measured after the flight
LOOPS = ("joystick.tick", "haptic_sim.tick")
T = TypeVar("T")


def cpu_s(pid: int) -> float | None:
    """utime + stime of a process in seconds (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


class CpuMeter:
    """CPU seconds of named processes from a start on, sampled until they end."""

    def __init__(self, pids: Mapping[str, int]) -> None:
        self.pids = dict(pids)
        self.first = {n: cpu_s(p) for n, p in self.pids.items()}
        self.last = dict(self.first)
        self.t0 = time.monotonic()
        self.t1 = self.t0
        self.window_ns = (time.monotonic_ns(), time.monotonic_ns())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cpu-meter", daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        for n, p in self.pids.items():
            c = cpu_s(p)
            if c is not None:
                self.last[n] = c
        self.t1 = time.monotonic()

    def _run(self) -> None:
        while not self._stop.wait(SAMPLE_S):
            self._sample()

    def stop(self) -> dict[str, float]:
        """Per cent of one core per process over the measurement, and the total."""
        self._sample()
        self.window_ns = (self.window_ns[0], time.monotonic_ns())
        self._stop.set()
        self._thread.join(timeout=5.0)
        wall = max(self.t1 - self.t0, 1e-9)
        out = {n: round(100.0 * ((self.last[n] or 0.0) - (self.first[n] or 0.0)) / wall, 1)
               for n in self.pids}
        out["total"] = round(sum(out.values()), 1)
        return out


def loop_figures(path: Path, window_ns: tuple[int, int]) -> dict[str, Any]:
    """Jitter, lateness, run time and overruns of one loop's ticks within `window_ns`."""
    with np.load(path) as z:
        start, late, tick = z["start_ns"], z["late_ns"], z["tick_ns"]
        period = int(z["period_ns"])
    keep = (start >= window_ns[0]) & (start <= window_ns[1])
    start, late, tick = start[keep], late[keep], tick[keep]
    # an overrun: the tick ended past the next deadline (as services/runtime.py counts them)
    overruns = int(np.count_nonzero(late + tick > period))
    n = int(start.size)
    if n < 2:
        return {"ticks": n}
    jitter = np.abs(np.diff(start) - period) / 1e3
    wall_s = (int(start[-1]) - int(start[0])) / 1e9

    def pcts(a: np.ndarray[Any, Any], name: str) -> dict[str, float]:
        return {f"{name}_p50": round(float(np.percentile(a, 50)), 1),
                f"{name}_p99": round(float(np.percentile(a, 99)), 1),
                f"{name}_max": round(float(a.max()), 1)}

    return {
        "ticks": n,
        "hz": round((n - 1) / wall_s, 1) if wall_s > 0 else 0.0,
        **pcts(jitter, "jitter_us"),
        **pcts(late / 1e3, "late_us"),
        **pcts(tick / 1e3, "tick_us"),
        "overrun_pct": round(100.0 * overruns / n, 2),
    }


def loops_in(timing_dir: Path, window_ns: tuple[int, int]) -> dict[str, dict[str, Any]]:
    return {name: loop_figures(timing_dir / f"{name}.npz", window_ns) for name in LOOPS
            if (timing_dir / f"{name}.npz").exists()}


def priorities(log_dir: Path) -> dict[str, str]:
    """What each 1 kHz service's log says its tick thread got from the scheduler."""
    out: dict[str, str] = {}
    for name in ("joystick", "haptic_sim"):
        log = log_dir / f"{name}.log"
        if not log.exists():
            continue
        for line in log.read_text(errors="replace").splitlines():
            if "loop tick:" in line:
                out[name] = line.split("loop tick:", 1)[1].strip()
    return out


def bench_idle(workdir: Path, seconds: float) -> dict[str, Any]:
    """joystick + haptic_sim alone for `seconds`."""
    timing = workdir / "timing"
    timing.mkdir(parents=True, exist_ok=True)
    os.environ[TIMING_DIR_ENV] = str(timing)
    ports = allocate_ports()
    cfg = FlightConfig(scenario="B", out_dir=workdir)
    configs = service_configs(cfg, ports)
    with zenoh.open(router_config(ports["router"])) as router, \
            Launcher(workdir / "services") as launcher:
        for name in ("haptic_sim", "joystick"):
            launcher.start(name, configs[name])
        wait_alive(router, cfg.fleet, cfg.vehicle, ["haptic_sim", "joystick"], timeout_s=40.0)
        meter = CpuMeter({n: p.pid for n, p in launcher.procs.items()})
        time.sleep(seconds)  # the measurement itself: the loops run meanwhile
        cpu = meter.stop()
        launcher.stop_all()
    del os.environ[TIMING_DIR_ENV]
    return {"seconds": seconds, "cpu_pct": cpu, "loops": loops_in(timing, meter.window_ns),
            "priority": priorities(workdir / "services")}


def metered_flight(cfg: FlightConfig, meter: Callable[[dict[str, int]], T]
                   ) -> tuple[FlightResult, T]:
    """Fly `cfg`, with `meter(pids)` made once every service is alive (this process, the
    flight's router and recorder, as "dkb sim")."""
    with Flight(cfg) as flight:
        flight.start()
        pids = {n: p.pid for n, p in flight.launcher.procs.items()}
        made = meter({"dkb sim": os.getpid(), **pids})
        return flight.fly_started(), made


def bench_flight(workdir: Path) -> dict[str, Any]:
    """A scenario B flight; CPU from the flight's start (every service alive) to its end."""
    timing = workdir / "timing"
    timing.mkdir(parents=True, exist_ok=True)
    os.environ[TIMING_DIR_ENV] = str(timing)
    result, meter = metered_flight(FlightConfig(scenario="B", out_dir=workdir), CpuMeter)
    cpu = meter.stop()
    del os.environ[TIMING_DIR_ENV]
    return {"completed": result.completed, "seconds": round((result.t1_ns - result.t0_ns) / 1e9, 1),
            "cpu_pct": cpu, "loops": loops_in(timing, meter.window_ns),
            "priority": priorities(workdir / "services")}


def summary(idle: dict[str, Any] | None, flight: dict[str, Any] | None,
            load: tuple[float, float, float]) -> dict[str, Any]:
    res: dict[str, Any] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, CPython "
                   f"{platform.python_version()}",
        "load_avg_1_5_15": [round(x, 2) for x in load],
    }
    for tag, part in (("idle", idle), ("flight", flight)):
        if part is None:
            continue
        js = part["loops"].get("joystick.tick", {})
        for k in ("jitter_us_p50", "jitter_us_p99", "jitter_us_max", "late_us_p99",
                  "tick_us_p50", "overrun_pct"):
            res[f"{tag}_{k}"] = js.get(k)
        res[f"{tag}_tick_p99_us"] = js.get("tick_us_p99")
        res[f"{tag}_cpu_pct"] = part["cpu_pct"]["total"]
        res[tag] = part
    return res


def write_docs(res: dict[str, Any]) -> None:
    rows = ["| figure | idle | flight | target (flight) |", "|---|---|---|---|"]

    def cell(tag: str, k: str) -> str:
        v = res.get(f"{tag}_{k}")
        return "" if v is None else f"{v:g}"

    for k, label, target in (
            ("jitter_us_p50", "joystick period jitter p50 (us)", ""),
            ("jitter_us_p99", "joystick period jitter p99 (us)", ""),
            ("jitter_us_max", "joystick period jitter max (us)", ""),
            ("overrun_pct", "joystick overruns (% of ticks)", "<= 1"),
            ("tick_us_p50", "joystick tick p50 (us)", ""),
            ("tick_p99_us", "joystick tick p99 (us)", "<= 500"),
            ("cpu_pct", "CPU, % of one core (idle: the two processes)", "<= 50")):
        rows.append(f"| {label} | {cell('idle', k)} | {cell('flight', k)} | {target} |")
    lines = [f"Measured by `python bench/bench_loop.py --write-docs` on {res['machine']}, "
             f"load average {res['load_avg_1_5_15']} at the start (a shared machine: the "
             "figures move with it):", "", *rows]
    flight = res.get("flight")
    if flight is not None:
        per = ", ".join(f"{n} {v:g}" for n, v in flight["cpu_pct"].items() if n != "total")
        hs = flight["loops"].get("haptic_sim.tick", {})
        prio = ", ".join(f"{k} {v}" for k, v in flight["priority"].items())
        lines += ["", f"Flight CPU by process (% of one core): {per}.",
                  f"haptic_sim's tick during the flight: overruns {hs.get('overrun_pct')} %, "
                  f"jitter p99 {hs.get('jitter_us_p99')} us, tick p99 {hs.get('tick_us_p99')} "
                  f"us. Tick threads: {prio}."]
    if "floor_cpu_pct" in res:
        lines += ["", f"The same flight's shape with no work in it (bench/bench_floor.py, "
                      f"measured after the flight): {res['floor_cpu_pct']:g} % of one core; the "
                      f"flight took {res['flight_to_floor']:g} times that (the target of 50 % "
                      f"is {50.0 / res['floor_cpu_pct']:.2f} times it)."]
    write_block("bench_loop", "The 1 kHz loop and the services' CPU", lines, DOCS)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--idle-seconds", type=float, default=10.0, help="idle measuring time")
    ap.add_argument("--no-flight", action="store_true", help="idle only")
    ap.add_argument("--no-floor", action="store_true",
                    help="skip the flight's shape without work (bench_floor.py)")
    ap.add_argument("--write-docs", action="store_true", help=f"write the figures into {DOCS}")
    args = ap.parse_args()
    if not 1.0 <= args.idle_seconds <= 600.0:
        ap.error(f"--idle-seconds: {args.idle_seconds} not in [1, 600]")
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        idle = bench_idle(Path(tmp) / "idle", args.idle_seconds)
        flight = None if args.no_flight else bench_flight(Path(tmp) / "flight")
    res = summary(idle, flight, load)
    if flight is not None and not args.no_floor:
        from bench_floor import measure  # it reads this module's CpuMeter
        floor = measure(FLOOR_SECONDS)
        res["floor_cpu_pct"] = floor["cpu_pct"]["total"]
        res["flight_to_floor"] = round(res["flight_cpu_pct"] / res["floor_cpu_pct"], 2)
        res["floor"] = floor
    res["load_avg_1_5_15_end"] = [round(x, 2) for x in os.getloadavg()]
    if args.json:
        print(json.dumps(res))
    else:
        print(json.dumps(res, indent=2))
    if args.write_docs:
        write_docs(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
