"""Flights over each link profile: round trips, set-point age at the vehicle, holds, and how
long each side takes to notice a link outage and to fly again after it.

Each flight is `dkb sim --scenario B --link PROFILE --json` with two outages scheduled on top
of the profile's own (a short one, under the 2 s Zenoh lease, and a long one, over it):

    python bench/bench_link.py [--profiles ideal,wifi-good,...] [--duration S] [--write-docs]

notice (vehicle): outage start -> the executor holds (no fresh set point);
notice (base):    outage start -> the joystick fails safe (state or boundary stale);
recover:          outage end -> that hold ends (set points reach the vehicle again / the
                  joystick flies again). `--write-docs` puts the table in docs/network.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from docs_block import write_block

from dkb_common.sim.link_report import merged_spans, union_s

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "network.md"
PROFILES = ("ideal", "wifi-good", "wifi-busy", "wifi-edge", "lte")
SHORT, LONG = (12.0, 1.0), (20.0, 5.0)  # [start_s, length_s] from the link's start


def fly(profile: str, duration_s: float, transport: str, out: Path) -> dict[str, Any]:
    outages = f"outages.scheduled=[[{SHORT[0]}, {SHORT[1]}], [{LONG[0]}, {LONG[1]}]]"
    cmd = [sys.executable, "-m", "services.cli", "sim", "--scenario", "B", "--duration",
           str(duration_s), "--link", profile, "--link-set", outages, "--link-transport",
           transport, "--out", str(out), "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    rep: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return rep


def held_spans(holds: list[dict[str, Any]], source: str) -> list[tuple[float, float]]:
    """The times `source` held, overlapping holds merged."""
    return merged_spans((h["start_s"], h["end_s"]) for h in holds
                        if h["reason"].startswith(source + ":"))


def notice_recover_ms(spans: list[tuple[float, float]], s: float,
                      e: float) -> tuple[int | None, int | None]:
    """For an outage [s, e]: from s until the source holds (0 if it already held), and from e
    until that hold ends; None if it did not hold during the outage."""
    inside = [(a, b) for a, b in spans if a < e and b > s]
    if not inside:
        return None, None
    a, _ = inside[0]
    _, b = inside[-1]
    return round(max(0.0, a - s) * 1e3), round((b - e) * 1e3)


def outage_figures(rep: dict[str, Any]) -> list[dict[str, Any]]:
    """Per outage in the flight: how long each side took to notice it and to recover."""
    out = []
    for s, e in rep["link"]["outages"] or []:
        row: dict[str, Any] = {"start_s": s, "length_s": round(e - s, 2)}
        for side, source in (("vehicle", "velocity_executor"), ("base", "joystick")):
            notice, recover = notice_recover_ms(held_spans(rep["holds"], source), s, e)
            row[f"notice_{side}_ms"], row[f"recover_{side}_ms"] = notice, recover
        out.append(row)
    return out


def summary(profile: str, transport: str, rep: dict[str, Any]) -> dict[str, Any]:
    link = rep["link"]
    return {
        "profile": profile,
        "transport": transport,
        "rtt_p50_ms": link["rtt"]["p50_ms"],
        "rtt_p99_ms": link["rtt"]["p99_ms"],
        "rtt_lost": link["rtt"]["lost"],
        "rtt_n": link["rtt"]["n"],
        "age_p50_ms": link["setpoint_age_at_vehicle"]["p50_ms"],
        "age_p99_ms": link["setpoint_age_at_vehicle"]["p99_ms"],
        "setpoints_at_vehicle": link["setpoint_age_at_vehicle"]["n"],
        "holds": len(rep["holds"]),
        "held_s": round(union_s((h["start_s"], h["end_s"]) for h in rep["holds"]), 1),
        "collisions": rep["collisions"],
        "min_clearance_m": rep["min_clearance_m"],
        "duration_s": rep["duration_s"],
        "outages": outage_figures(rep),
    }


def _ms(v: object) -> str:
    return "-" if v is None else f"{v}"


def write_docs(rows: list[dict[str, Any]], machine: str, duration_s: float) -> None:
    lines = [
        f"Measured by `python bench/bench_link.py --write-docs` on {machine}: scenario B for "
        f"{duration_s:g} s per profile, both sides on loopback, outages of {SHORT[1]:g} s and "
        f"{LONG[1]:g} s added at {SHORT[0]:g} s and {LONG[0]:g} s of the link's time "
        "(for `wifi-edge` in place of its own). RTT: the flight's clock exchanges, base to "
        "vehicle; lost: no answer within 1 s. The percentiles include the outages: the set "
        "points held up in an outage arrive at its end, that old.",
        "",
        "| profile | link | RTT p50 / p99 (lost) | set-point age p50 / p99 | set points | holds "
        "(s held) | min clearance | collisions |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| `{r['profile']}` | {r['transport']} | {_ms(r['rtt_p50_ms'])} / "
            f"{_ms(r['rtt_p99_ms'])} ms ({r['rtt_lost']} of {r['rtt_n'] + r['rtt_lost']}) | "
            f"{_ms(r['age_p50_ms'])} / {_ms(r['age_p99_ms'])} ms | {r['setpoints_at_vehicle']}"
            f" | {r['holds']} ({r['held_s']} s) | {r['min_clearance_m']} m | {r['collisions']} |")
    lines += [
        "",
        "Outages: how long after an outage began each side held, and how long after it ended "
        "it flew again (vehicle: the executor's hold, no fresh set point; base: the joystick's "
        "fail-safe).",
        "",
        "| profile | link | outage | notice vehicle / base | recover vehicle / base |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        for o in r["outages"]:
            lines.append(
                f"| `{r['profile']}` | {r['transport']} | {o['length_s']} s at {o['start_s']} s"
                f" | {_ms(o['notice_vehicle_ms'])} / {_ms(o['notice_base_ms'])} ms | "
                f"{_ms(o['recover_vehicle_ms'])} / {_ms(o['recover_base_ms'])} ms |")
    write_block("bench_link", "Measured over each profile", lines, path=DOC)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--profiles", default=",".join(PROFILES),
                    help="comma-separated deploy/links profiles")
    ap.add_argument("--transports", default="tcp", help="comma-separated: tcp, tcp+udp")
    ap.add_argument("--duration", type=float, default=35.0, help="seconds per flight")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--write-docs", action="store_true", help=f"record the figures in {DOC.name}")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="dkb-bench-link-") as tmp:
        for transport in args.transports.split(","):
            for profile in args.profiles.split(","):
                rep = fly(profile, args.duration, transport, Path(tmp) / f"{profile}-{transport}")
                row = summary(profile, transport, rep)
                rows.append(row)
                if not args.json:
                    print(json.dumps(row), flush=True)
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    if args.json:
        print(json.dumps({"machine": machine, "rows": rows}))
    if args.write_docs:
        write_docs(rows, machine, args.duration)
    return 0


if __name__ == "__main__":
    sys.exit(main())
