"""Which calls cost what: one scenario B flight with every service's threads profiled.

Each Worker thread (every loop, the laser reader, the boundary publisher, the MAVLink reader)
runs under cProfile with its own thread CPU time as the timer (`DKB_PROFILE_DIR`,
services/common/lifecycle.py), so a sleep costs nothing and the figures are CPU, not wall
time. Zenoh's own threads and its subscriber callbacks are not profiled; the CPU of every
thread of every process, by /proc, says how much they take. cProfile adds a fixed cost per
Python call, so the profile's total is above the unprofiled CPU: read it for the ranking.

    python bench/profile_flight.py [--top N] [--process NAME] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import pstats
import re
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

from bench_loop import metered_flight

from services.common.lifecycle import PROFILE_DIR_ENV
from services.flight import FlightConfig

CLK_TCK = os.sysconf("SC_CLK_TCK")


def thread_cpu(pids: dict[str, int]) -> dict[tuple[str, int, str], float]:
    """CPU seconds so far of every thread of the named processes."""
    out: dict[tuple[str, int, str], float] = {}
    for name, pid in pids.items():
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                with open(f"/proc/{pid}/task/{tid}/stat") as fh:
                    st = fh.read()
            except OSError:
                continue
            comm = st[st.index("(") + 1:st.rindex(")")]
            f = st.rsplit(")", 1)[1].split()
            out[(name, int(tid), comm)] = (int(f[11]) + int(f[12])) / CLK_TCK
    return out


class ThreadMeter:
    """Per-thread CPU of the flight's processes, sampled until they end (threads come and go)."""

    def __init__(self, pids: dict[str, int]) -> None:
        self.pids = pids
        self.first = thread_cpu(pids)
        self.last = dict(self.first)
        self.t0 = self.t1 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            self.last.update(thread_cpu(self.pids))
            self.t1 = time.monotonic()

    def stop(self) -> dict[str, dict[str, float]]:
        self._stop.set()
        self._thread.join(timeout=5.0)
        wall = max(self.t1 - self.t0, 1e-9)
        per: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        for (name, _tid, comm), c in self.last.items():
            group = re.sub(r"-\d+$", "", comm)  # Zenoh's rx-0, rx-1, ... together
            per[name][group] += 100.0 * (c - self.first.get((name, _tid, comm), 0.0)) / wall
        return {n: dict(v) for n, v in per.items()}


def report(profile_dir: Path, names: dict[int, str], top: int, only: str | None) -> None:
    by_proc: dict[str, list[Path]] = defaultdict(list)
    for p in sorted(profile_dir.glob("*.prof")):
        pid = int(p.name.split(".", 1)[0])
        by_proc[names.get(pid, str(pid))].append(p)
    for proc, files in sorted(by_proc.items()):
        if only is not None and proc != only:
            continue
        for f in files:
            st = pstats.Stats(str(f))
            if st.total_tt < 0.05:  # type: ignore[attr-defined]
                continue
            thread = f.name.split(".", 1)[1].removesuffix(".prof")
            print(f"\n== {proc} / {thread}: {st.total_tt:.2f} s CPU profiled"  # type: ignore[attr-defined]
                  f" (with cProfile's own cost)")
            st.sort_stats("tottime").print_stats(top)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--top", type=int, default=15, help="functions per thread (by own time)")
    ap.add_argument("--process", help="only this process's profiles (e.g. joystick)")
    ap.add_argument("--keep", type=Path, help="keep the .prof files in this directory")
    args = ap.parse_args()
    if not 1 <= args.top <= 500:
        ap.error(f"--top: {args.top} not in [1, 500]")
    with tempfile.TemporaryDirectory(prefix="dkb-profile-") as tmp:
        profile_dir = args.keep or Path(tmp) / "profiles"
        profile_dir.mkdir(parents=True, exist_ok=True)
        os.environ[PROFILE_DIR_ENV] = str(profile_dir)
        result, meter = metered_flight(FlightConfig(scenario="B", out_dir=Path(tmp) / "flight"),
                                       ThreadMeter)
        cpu = meter.stop()
        del os.environ[PROFILE_DIR_ENV]
        print(f"scenario B, completed {result.completed}; CPU by process and thread, % of one "
              "core (profiled: above the unprofiled figures):")
        for name, threads in sorted(cpu.items(), key=lambda kv: -sum(kv[1].values())):
            parts = ", ".join(f"{t} {v:.1f}" for t, v in sorted(threads.items(),
                                                                key=lambda kv: -kv[1]) if v >= 0.5)
            print(f"  {name:18s} {sum(threads.values()):5.1f}   {parts}")
        names = {pid: n for n, pid in meter.pids.items()}
        report(profile_dir, names, args.top, args.process)
    return 0


if __name__ == "__main__":
    sys.exit(main())
