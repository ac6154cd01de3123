"""`dkb sweep`: every combination of link delay, loss, outage and the protection switches,
one `dkb sim` flight each, one at a time; results.json, results.md and sweep.png."""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import itertools
import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import IO, Any, TypeVar

from dkb_common.sim.link_model import LinkProfile
from services.argtypes import out_dir_problem, seconds_up_to
from services.flight import LINK_PROFILES_DIR, MAX_DURATION_S, FlightConfig, Scenario
from services.sim_cli import on_off

T = TypeVar("T")
EXIT_USAGE = 2
EXIT_FAILED = 1  # a flight did not run to its end (it could not start, or lost a service)
EXIT_INTERRUPTED = 130
MAX_DELAY_MS = 10_000.0
# a flight's wall time beyond its own limit (start-up, stopping, report and figure)
FLIGHT_MARGIN_S = 180.0
STOP_TIMEOUT_S = 60.0  # after Ctrl-C, how long a flight may take to stop and report


def number_list(*, low: float, high: float, unit: str) -> Callable[[str], tuple[float, ...]]:
    """A type for a comma-separated list of finite numbers in [low, high]."""

    def parse(text: str) -> tuple[float, ...]:
        out: list[float] = []
        for part in text.split(","):
            try:
                v = float(part)
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"expected numbers separated by commas, got {part.strip()!r}") from None
            if not (math.isfinite(v) and low <= v <= high):
                raise argparse.ArgumentTypeError(
                    f"{part.strip()!r}: must be in [{low:g}, {high:g}] {unit}")
            out.append(v)
        return _unique(out)

    return parse


def on_off_list(text: str) -> tuple[bool, ...]:
    """A comma-separated list of on/off."""
    return _unique([on_off(part.strip()) for part in text.split(",")])


def profile_list(text: str) -> tuple[str, ...]:
    """A comma-separated list of deploy/links profiles (names or .toml files)."""
    names = [p.strip() for p in text.split(",")]
    for name in names:
        if not name:
            raise argparse.ArgumentTypeError(f"an empty profile name in {text!r}")
        problem = profile_problem(name)
        if problem is not None:
            raise argparse.ArgumentTypeError(problem)
    return _unique(names)


def _unique(values: Sequence[T]) -> tuple[T, ...]:
    return tuple(dict.fromkeys(values))


def profile_problem(name: str) -> str | None:
    """Why `name` is no usable link profile, or None."""
    try:
        FlightConfig(link=name)
    except ValueError as exc:
        return str(exc).removeprefix("link: ")
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    profiles = ", ".join(sorted(p.stem for p in LINK_PROFILES_DIR.glob("*.toml")))
    parser.add_argument("--scenario", choices=("A", "B"), default="A",
                        help="the flight of every cell (default A: attempts at a wall, three "
                             "of the six oblique)")
    parser.add_argument("--profiles", type=profile_list, default=("ideal",), metavar="P,...",
                        help=f"link profiles of deploy/links ({profiles}) or files; the "
                             f"delay, loss and outage go on top (default ideal)")
    parser.add_argument("--delays-ms", dest="delays_ms", default=(0.0, 50.0, 100.0, 200.0),
                        type=number_list(low=0.0, high=MAX_DELAY_MS, unit="ms"),
                        metavar="MS,...",
                        help="one-way delays added to the profile's base delay, each way "
                             "(default 0,50,100,200)")
    parser.add_argument("--loss-pct", dest="loss_pct", default=(0.0,),
                        type=number_list(low=0.0, high=100.0, unit="%"), metavar="PCT,...",
                        help="independent loss each way in per cent, instead of the profile's "
                             "loss (0: the profile's own; default 0)")
    parser.add_argument("--outage-s", dest="outage_s", default=(0.0,),
                        type=number_list(low=0.0, high=MAX_DURATION_S, unit="s"),
                        metavar="S,...",
                        help="an outage of S seconds (nothing passes either way) starting "
                             "--outage-at-s after the link starts (0: none; default 0)")
    parser.add_argument("--outage-at-s", dest="outage_at_s", default=20.0,
                        type=seconds_up_to(MAX_DURATION_S), metavar="S",
                        help="when the outage begins, on the link's clock (default 20)")
    parser.add_argument("--guard", type=on_off_list, default=(True, False), metavar="on,off",
                        help="the executor's onboard guard (default on,off)")
    parser.add_argument("--compensation", type=on_off_list, default=(True, False),
                        metavar="on,off", help="the boundary's latency compensation "
                                               "(default on,off)")
    parser.add_argument("--delay-limit", dest="delay_limit", type=on_off_list, default=(True,),
                        metavar="on,off",
                        help="the joystick's limits that follow the delay (default on)")
    parser.add_argument("--duration", type=seconds_up_to(MAX_DURATION_S), default=None,
                        metavar="S", help="each flight's duration (default: the scenario's "
                                          "course)")
    parser.add_argument("--out", type=Path, default=Path("out/sweep"), metavar="DIR",
                        help="results.json, results.md, sweep.png and flights/ (default "
                             "out/sweep)")
    parser.add_argument("--json", action="store_true",
                        help="print results.json's content at the end (progress on stderr)")


@dataclass(frozen=True, kw_only=True)
class SweepPoint:
    """The settings of one flight of the sweep."""

    profile: str
    delay_ms: float
    loss_pct: float
    outage_s: float
    guard: bool
    compensation: bool
    delay_limit: bool

    def settings(self) -> dict[str, Any]:
        return {"profile": self.profile, "delay_ms": self.delay_ms, "loss_pct": self.loss_pct,
                "outage_s": self.outage_s, "guard": self.guard,
                "compensation": self.compensation, "delay_limit": self.delay_limit}

    def label(self) -> str:
        """The settings in one line, as the progress line shows them."""
        def sw(on: bool) -> str:
            return "on" if on else "off"
        return (f"{self.profile} delay {self.delay_ms:g} ms loss {self.loss_pct:g} % "
                f"outage {self.outage_s:g} s guard {sw(self.guard)} compensation "
                f"{sw(self.compensation)} delay-limit {sw(self.delay_limit)}")

    def slug(self) -> str:
        """A directory name for the flight."""
        flags = "".join("gcl"[i] if on else "-" for i, on in
                        enumerate((self.guard, self.compensation, self.delay_limit)))
        return (f"{Path(self.profile).stem}-d{self.delay_ms:g}-l{self.loss_pct:g}"
                f"-o{self.outage_s:g}-{flags}")

    def link_set(self, profile: LinkProfile, *, outage_at_s: float) -> tuple[str, ...]:
        """The `--link-set` overrides that put this point's delay, loss and outage on the
        profile."""
        out = [f"{d}.delay_ms={getattr(profile, d).delay_ms + self.delay_ms:g}"
               for d in ("uplink", "downlink")]
        if self.loss_pct > 0:
            for d in ("uplink", "downlink"):
                out += [f"{d}.loss.p_enter_bad=0", f"{d}.loss.loss_good={self.loss_pct / 100:g}"]
        if self.outage_s > 0:
            out.append(f"outages.scheduled=[[{outage_at_s:g}, {self.outage_s:g}]]")
        return tuple(out)


def grid(args: argparse.Namespace) -> list[SweepPoint]:
    """Every combination of the flags' values, the delay varying fastest."""
    return [SweepPoint(profile=p, loss_pct=loss, outage_s=o, guard=g, compensation=c,
                       delay_limit=lim, delay_ms=d)
            for p, loss, o, g, c, lim, d in itertools.product(
                args.profiles, args.loss_pct, args.outage_s, args.guard, args.compensation,
                args.delay_limit, args.delays_ms)]


# FlightConfig fields -> the sweep's flags, for error messages
FLAGS = {"guard": "--guard", "compensation": "--compensation", "delay_limit": "--delay-limit",
         "link": "--profiles", "duration_s": "--duration"}


@dataclass(frozen=True, kw_only=True)
class Planned:
    """One flight of the sweep: its settings, config and `dkb sim` arguments."""

    index: int
    point: SweepPoint
    config: FlightConfig
    argv: tuple[str, ...]


def plan(args: argparse.Namespace, out_dir: Path) -> list[Planned]:
    """Every flight's config and `dkb sim` arguments; ValueError naming the flag if one is
    bad (before any flight)."""
    scenario: Scenario = args.scenario
    out: list[Planned] = []
    for i, point in enumerate(grid(args), start=1):
        base = FlightConfig(link=point.profile).link_profile()
        assert base is not None
        link_set = point.link_set(base, outage_at_s=args.outage_at_s)
        flight_dir = out_dir / "flights" / f"{i:03d}-{point.slug()}"
        try:
            cfg = FlightConfig(scenario=scenario, duration_s=args.duration, out_dir=flight_dir,
                               link=point.profile, link_set=link_set, guard=point.guard,
                               compensation=point.compensation, delay_limit=point.delay_limit)
        except ValueError as exc:
            name, sep, rest = str(exc).partition(":")
            flag = FLAGS.get(name) if sep else None
            raise ValueError(f"{flag}:{rest}" if flag else
                             f"flight {i} ({point.label()}): {exc}") from None
        argv = ["sim", "--scenario", scenario, "--out", str(flight_dir),
                "--link", point.profile, "--guard", _on(point.guard), "--compensation",
                _on(point.compensation), "--delay-limit", _on(point.delay_limit)]
        for kv in link_set:
            argv += ["--link-set", kv]
        if args.duration is not None:
            argv += ["--duration", f"{args.duration:g}"]
        argv.append("--json")
        out.append(Planned(index=i, point=point, config=cfg, argv=tuple(argv)))
    return out


def _on(on: bool) -> str:
    return "on" if on else "off"


def guard_cuts(rep: Mapping[str, Any]) -> Any:
    """The onboard guard's cuts as the report gives them (None if it gives none)."""
    for key in ("guard_cuts", "guard"):
        if key in rep and rep[key] is not None:
            return rep[key]
    at_vehicle = rep.get("setpoints_at_vehicle") or {}
    found = {k: v for k, v in at_vehicle.items() if "guard" in k}
    return found or None


def result_row(p: Planned, rep: Mapping[str, Any] | None, *, exit_code: int | None,
               wall_s: float, interrupted: bool) -> dict[str, Any]:
    """One flight's object in results.json: its settings and its report's figures."""
    rep = rep or {}
    holds = rep.get("holds")
    link = rep.get("link") or {}
    age = link.get("setpoint_age_at_vehicle") or {}
    return {
        "index": p.index,
        "scenario": p.config.scenario,
        **p.point.settings(),
        "collisions": rep.get("collisions"),
        "min_clearance_m": rep.get("min_clearance_m"),
        "d_sf_m": rep.get("d_sf_m", p.config.d_sf_m),
        "vehicle_radius_m": rep.get("vehicle_radius_m", p.config.vehicle_radius_m),
        "holds": None if holds is None else len(holds),
        "held_s": None if holds is None else
        round(sum(h["end_s"] - h["start_s"] for h in holds), 3),
        "guard_cuts": guard_cuts(rep),
        "setpoint_max_rise_m_s_per_20ms": rep.get("setpoint_max_rise_m_s_per_20ms"),
        "setpoint_max_jump_m_s_per_20ms": rep.get("setpoint_max_jump_m_s_per_20ms"),
        "setpoint_age_p99_ms": age.get("p99_ms"),
        "completed": rep.get("completed", False),
        "interrupted": interrupted,
        "exit_code": exit_code,
        "wall_s": round(wall_s, 1),
        "report": None if not rep else str(p.config.out_dir / "report.json"),
    }


def outcome(row: Mapping[str, Any]) -> str:
    """A flight's result in a few words, for its progress line."""
    stopped = ", interrupted (Ctrl-C)" if row["interrupted"] else ""
    if row["min_clearance_m"] is None:
        return f"no report (exit code {row['exit_code']}){stopped}"
    text = (f"{row['collisions']} collisions, min clearance {row['min_clearance_m']} m "
            f"(d_sf {row['d_sf_m']} m), {row['holds']} holds, "
            f"{'completed' if row['completed'] else 'not completed'}")
    code = "" if row["exit_code"] == 0 else f", exit code {row['exit_code']}"
    return f"{text}{code}{stopped}"


COLUMNS = (("#", "index"), ("profile", "profile"), ("delay ms", "delay_ms"),
           ("loss %", "loss_pct"), ("outage s", "outage_s"), ("guard", "guard"),
           ("compensation", "compensation"), ("delay limit", "delay_limit"),
           ("collisions", "collisions"), ("min clearance m", "min_clearance_m"),
           ("d_sf m", "d_sf_m"), ("holds", "holds"), ("guard cuts", "guard_cuts"),
           ("rise m/s per 20 ms", "setpoint_max_rise_m_s_per_20ms"),
           ("jump m/s per 20 ms", "setpoint_max_jump_m_s_per_20ms"),
           ("completed", "completed"))


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_cell(x)}" for k, x in v.items())
    return str(v)


def _guard_cell(v: Any) -> str:
    """The guard's cuts in a table cell: how many, and the largest."""
    if isinstance(v, dict) and "cuts" in v:
        top = v.get("cut_max_m_s")
        return f"{v['cuts']}" + ("" if not v["cuts"] or top is None else f" (max {top:.3g} m/s)")
    return _cell(v)


def _column_cell(key: str, v: Any) -> str:
    if key == "completed":
        return "yes" if v else "no"
    return _guard_cell(v) if key == "guard_cuts" else _cell(v)


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """results.md: one row per flight."""
    lines = ["| " + " | ".join(h for h, _ in COLUMNS) + " |",
             "|" + "|".join("---" for _ in COLUMNS) + "|"]
    for r in rows:
        cells = [_column_cell(k, r[k]) for _, k in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_results(rows: Sequence[Mapping[str, Any]], out_dir: Path) -> None:
    """results.json, results.md and sweep.png from the flights so far."""
    from services.plots import plot_sweep

    (out_dir / "results.json").write_text(json.dumps(list(rows), indent=2) + "\n")
    (out_dir / "results.md").write_text(markdown_table(rows))
    plot_sweep(rows, out_dir / "sweep.png")


class StopRequest:
    """Ctrl-C (SIGINT), SIGTERM or SIGHUP: a flag, and the flight in progress gets one
    SIGINT (it stops its services and reports). No exception is raised in the sweep, so no
    signal can leave a process it started unaccounted for."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self) -> None:
        self.requested = False
        self.proc: subprocess.Popen[bytes] | None = None
        self._told: subprocess.Popen[bytes] | None = None

    def handle(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True
        self.forward()

    def forward(self) -> None:
        """SIGINT to the flight in progress, once (a second one could cut its cleanup)."""
        proc = self.proc
        if self.requested and proc is not None and self._told is not proc:
            self._told = proc
            proc.send_signal(signal.SIGINT)  # nothing if it has ended

    @contextlib.contextmanager
    def installed(self) -> Iterator[StopRequest]:
        """The handler for SIGINT (also where it was ignored, as in a background job),
        SIGTERM and SIGHUP within the block."""
        old = {s: signal.signal(s, self.handle) for s in self.SIGNALS}
        try:
            yield self
        finally:
            for s, h in old.items():
                signal.signal(s, h if h is not None else signal.SIG_DFL)


def _child_setup() -> None:  # in the child between fork and exec
    # the flight stops on SIGINT (the sweep forwards it) even where the sweep was started
    # with SIGINT ignored
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass(frozen=True, kw_only=True)
class Flown:
    exit_code: int | None
    interrupted: bool
    wall_s: float


def fly(p: Planned, stop: StopRequest, *, stop_timeout_s: float = STOP_TIMEOUT_S) -> Flown:
    """One flight as a `dkb sim` process in its own session (Ctrl-C reaches only the sweep,
    which passes it on once); the process is always ended: after a stop request or past its
    time limit SIGINT, then SIGTERM, then SIGKILL, `stop_timeout_s` apart."""
    limit_s = p.config.time_limit_s() + p.config.startup_timeout_s + FLIGHT_MARGIN_S
    start = time.monotonic()
    p.config.out_dir.mkdir(parents=True, exist_ok=True)
    (p.config.out_dir / "report.json").unlink(missing_ok=True)
    with (open(p.config.out_dir / "sim.stdout", "wb") as out,
          open(p.config.out_dir / "sim.stderr", "wb") as err):
        proc = _start(p.argv, out, err)
        stop.proc = proc
        try:
            stop.forward()  # if asked while it started
            code = _wait(proc, stop, start_s=start, limit_s=limit_s,
                         stop_timeout_s=stop_timeout_s, err=err)
        finally:
            stop.proc = None
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return Flown(exit_code=code, interrupted=stop.requested, wall_s=time.monotonic() - start)


def _wait(proc: subprocess.Popen[bytes], stop: StopRequest, *, start_s: float, limit_s: float,
          stop_timeout_s: float, err: IO[bytes]) -> int | None:
    """The flight's exit code (None: it was stopped past its time limit)."""
    escalation = iter((signal.SIGTERM, signal.SIGKILL))
    over = False
    while True:
        asked = stop.requested
        wait_s = stop_timeout_s if asked or over else max(
            0.0, min(stop_timeout_s, start_s + limit_s - time.monotonic()))
        try:
            code = proc.wait(timeout=wait_s)
            return None if over else code
        except subprocess.TimeoutExpired:
            pass
        if over or asked:  # it had stop_timeout_s to stop
            proc.send_signal(next(escalation, signal.SIGKILL))
        elif time.monotonic() >= start_s + limit_s:
            err.write(f"dkb sweep: flight over {limit_s:g} s, stopped\n".encode())
            err.flush()
            over = True
            proc.send_signal(signal.SIGINT)


def _start(argv: Sequence[str], out: IO[bytes], err: IO[bytes]) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "services.cli", *argv], stdout=out,
                            stderr=err, stdin=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=_child_setup)


def read_report(p: Planned) -> dict[str, Any] | None:
    """The flight's report.json (None if it wrote none)."""
    path = p.config.out_dir / "report.json"
    try:
        rep: dict[str, Any] = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rep


def run_sweep(flights: Sequence[Planned], out_dir: Path, rows: list[dict[str, Any]], *,
              progress: IO[str], stop: StopRequest,
              fly_one: Callable[[Planned, StopRequest], Flown] = fly) -> bool:
    """Fly each planned flight in turn, appending its row to `rows` and writing the results
    after each; after a stop request no further flight starts (the interrupted flight's row
    kept). Returns whether it was interrupted."""
    for p in flights:
        if stop.requested:
            return True
        print(f"[{p.index}/{len(flights)}] {p.point.label()} ...", file=progress, flush=True)
        flown = fly_one(p, stop)
        row = result_row(p, read_report(p), exit_code=flown.exit_code, wall_s=flown.wall_s,
                         interrupted=flown.interrupted)
        rows.append(row)
        write_results(rows, out_dir)
        print(f"[{p.index}/{len(flights)}] {outcome(row)} in {flown.wall_s:.1f} s",
              file=progress, flush=True)
    return stop.requested


def run(args: argparse.Namespace) -> int:
    out_dir: Path = args.out
    try:
        flights = plan(args, out_dir)
    except ValueError as exc:
        print(f"dkb sweep: {exc}", file=sys.stderr)
        return EXIT_USAGE
    problem = out_dir_problem(out_dir)
    if problem is not None:
        print(f"dkb sweep: --out {out_dir}: {problem}", file=sys.stderr)
        return EXIT_USAGE
    progress = sys.stderr if args.json else sys.stdout
    print(f"dkb sweep: scenario {args.scenario}, {len(flights)} flights, one at a time, "
          f"into {out_dir}", file=progress, flush=True)
    rows: list[dict[str, Any]] = []
    with StopRequest().installed() as stop:
        interrupted = run_sweep(flights, out_dir, rows, progress=progress, stop=stop)
        if not rows:
            write_results(rows, out_dir)
    print(f"dkb sweep: {len(rows)} of {len(flights)} flights"
          f"{' (interrupted)' if interrupted else ''}; wrote {out_dir / 'results.json'}, "
          f"{out_dir / 'results.md'} and {out_dir / 'sweep.png'}", file=progress, flush=True)
    if args.json:
        print(json.dumps(rows))
    if interrupted:
        return EXIT_INTERRUPTED
    return 0 if all(r["exit_code"] == 0 for r in rows) else EXIT_FAILED

