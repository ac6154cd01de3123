"""`dkb sim`: a full simulated teleoperation flight, every service its own process."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from dkb_common.flight_record import decode_entries, read_record, series, summarize
from services.argtypes import positive_float
from services.flight import Flight, FlightConfig, FlightResult


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=("A", "B"), default="B",
                        help="A: repeated attempts at a wall; B: course through a room (default)")
    parser.add_argument("--mode", choices=("strict", "paper"), default="strict",
                        help="boundary formulation (default strict)")
    parser.add_argument("--duration", type=positive_float, default=None, metavar="S",
                        help="fly for S seconds (default: until the pilot is done)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="directory for record, report and plots (default out/sim-<scenario>)")
    parser.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot",
                        help="autopilot the vehicle simulator emulates (default ardupilot)")
    parser.add_argument("--head-on", action="store_true",
                        help="scenario A only: every attempt straight at the wall")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING"])


def report(result: FlightResult) -> dict[str, Any]:
    """The flight's figures from its record."""
    cfg = result.config
    messages, bad = decode_entries(read_record(result.record_path))
    s = series(messages, t0_ns=result.t0_ns, k1=cfg.k1)
    joystick = result.statuses.get("joystick")
    episodes = joystick.notes.get("fail_safe_episodes", "") if joystick else ""
    out: dict[str, Any] = {
        "scenario": cfg.scenario,
        "mode": cfg.mode,
        "world": cfg.world_name(),
        "flavour": cfg.flavour,
        **summarize(s, d_sf_m=cfg.d_sf_m, vehicle_radius_m=cfg.vehicle_radius_m),
        "duration_s": round((result.t1_ns - result.t0_ns) / 1e9, 2),
        "completed": result.completed,
        # times the joystick held the vehicle (no fresh boundary, state or device; includes
        # the start, before the first boundary): services/joystick.log says why
        "fail_safe_episodes": int(episodes) if episodes.isdigit() else None,
        "interrupted": result.interrupted,
        "pilot": result.pilot_notes,
        "messages_recorded": result.entries,
        "messages_invalid": bad,
        "record": str(result.record_path),
    }
    return out


def run(args: argparse.Namespace) -> int:
    from services.plots import plot_flight

    logging.basicConfig(stream=sys.stderr, level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out_dir: Path = args.out or Path("out") / f"sim-{args.scenario}"
    try:
        cfg = FlightConfig(scenario=args.scenario, mode=args.mode, duration_s=args.duration,
                           out_dir=out_dir, flavour=args.flavour, head_on_only=args.head_on)
    except ValueError as exc:
        print(f"dkb sim: {exc}", file=sys.stderr)
        return 2
    if not args.json:
        print(f"dkb sim: scenario {cfg.scenario}, {cfg.mode} mode, starting 7 services ...",
              flush=True)
    try:
        with Flight(cfg) as flight:
            result = flight.fly()
    except (RuntimeError, TimeoutError) as exc:
        print(f"dkb sim: flight failed: {exc}", file=sys.stderr)
        return 1
    rep = report(result)
    messages, _ = decode_entries(read_record(result.record_path))
    png = out_dir / "flight.png"
    plot_flight(series(messages, t0_ns=result.t0_ns, k1=cfg.k1), cfg, png)
    rep["png"] = str(png)
    (out_dir / "report.json").write_text(json.dumps(rep, indent=2) + "\n")
    if args.json:
        print(json.dumps(rep))
    else:
        if result.interrupted:
            print("  interrupted        (Ctrl-C): the services were stopped, the record kept")
        print(f"  completed          {rep['completed']} in {rep['duration_s']} s")
        print(f"  collisions         {rep['collisions']}")
        print(f"  min clearance      {rep['min_clearance_m']} m (d_sf {cfg.d_sf_m} m, "
              f"vehicle radius {cfg.vehicle_radius_m} m)")
        print(f"  boundary active    {rep['boundary_active_s']} s")
        print(f"  set points         {rep['setpoints']} at {rep['setpoint_rate_hz']} Hz")
        print(f"  fail-safe holds    {rep['fail_safe_episodes']} (the first: waiting for the "
              "first boundary; see services/joystick.log)")
        print(f"  wrote {png}, {out_dir / 'report.json'} and {result.record_path}")
    return 130 if result.interrupted else 0
