"""`dkb sim`: a full simulated teleoperation flight, every service its own process."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dkb_common.flight_record import (
    decode_entries,
    hold_after_s,
    read_record,
    series,
    summarize,
)
from dkb_common.sim.link_report import (
    Percentiles,
    holds_report,
    loss_pct,
    outages_in_flight,
    union_s,
)
from dkb_common.wire.messages import ServiceStatus, VelocitySetpoint
from dkb_common.wire.status import ExecutorStats, JoystickStats
from services.argtypes import finite_float, out_dir_problem, seconds_up_to
from services.fleet_cli import fleet_help, run_sim
from services.flight import (
    HOLD_SEEN_S,
    LINK_PROFILES_DIR,
    MAX_DURATION_S,
    SCENARIO_LIMIT_S,
    Flight,
    FlightConfig,
    FlightResult,
    LostService,
)
from services.netns import netns_unavailable_reason, sigterm_as_exit
from services.sim.sim_clocks import clock_report
from services.status_cli import plain


def on_off(text: str) -> bool:
    """`on` or `off` as a bool, or a usage error naming the value."""
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return text == "on"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=("A", "B"), default=None,
                        help="A: repeated attempts at a wall; B: course through a room (default)")
    fleet = parser.add_argument_group("fleets (many vehicles in one world, docs/fleets.md)")
    fleet.add_argument("--fleet", default=None, metavar="SCENARIO", help=fleet_help())
    fleet.add_argument("--vehicles", type=vehicle_count, default=None, metavar="N",
                       help="with --fleet: how many vehicles, where the scenario allows a "
                            "count (convoy); default the scenario's own")
    fleet.add_argument("--seed", type=seed_value, default=0, metavar="SEED",
                       help="with --fleet: the seed of every noise source (default 0)")
    fleet.add_argument("--joystick-hz", dest="joystick_hz", type=finite_float,
                       default=FLEET_JOYSTICK_HZ, metavar="HZ",
                       help=f"with --fleet: each joystick's device loop and its simulated "
                            f"device, in [100, 10000] (default {FLEET_JOYSTICK_HZ:g}: a 1 kHz "
                            f"loop costs about a quarter of a core per vehicle)")
    parser.add_argument("--mode", choices=("strict", "paper"), default="strict",
                        help="boundary formulation (default strict)")
    limits = " and ".join(f"{t:g} s for {sc}" for sc, t in SCENARIO_LIMIT_S.items())
    parser.add_argument("--duration", type=seconds_up_to(MAX_DURATION_S), default=None,
                        metavar="S",
                        help=f"fly for S seconds, S in (0, {MAX_DURATION_S:g}] (default: until "
                             f"the pilot has flown the scenario's course, at most {limits}); "
                             f"after a service is lost, the flight ends once the vehicle has "
                             f"held for {HOLD_SEEN_S:g} s")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="directory for record, report and plots (default out/sim-<scenario>)")
    parser.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot",
                        help="autopilot the vehicle simulator emulates (default ardupilot)")
    parser.add_argument("--head-on", action="store_true",
                        help="scenario A only: every attempt straight at the wall")
    profiles = ", ".join(sorted(p.stem for p in LINK_PROFILES_DIR.glob("*.toml")))
    parser.add_argument("--link", default=None, metavar="PROFILE",
                        help=f"fly the two sides over an emulated link, each side with its own "
                             f"Zenoh router: a profile of deploy/links ({profiles}) or a file")
    parser.add_argument("--link-set", dest="link_set", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="override a key of the link profile (VALUE as in TOML, e.g. "
                             "uplink.delay_ms=30 or 'outages.scheduled=[[10, 5]]'); repeatable")
    parser.add_argument("--link-transport", choices=("tcp", "tcp+udp"), default="tcp",
                        help="the links between the two routers: tcp (default), one TCP link "
                             "(a loss stalls everything behind it); tcp+udp adds a best-effort "
                             "UDP link (see docs/network.md for what each gives)")
    parser.add_argument("--secure", action="store_true",
                        help="mutual TLS with access control on both routers and the link "
                             "(the shipped *-router-tls.json5; certificates made in OUT/certs); "
                             "implies --link ideal unless --link is given")
    parser.add_argument("--hosts", choices=("local", "netns"), default="local",
                        help="netns: each side in its own Linux network namespace on a veth "
                             "pair, the link emulator on the path (needs root; implies --link "
                             "ideal unless --link is given); default local (loopback)")
    clocks = parser.add_argument_group("clocks (sim only: the vehicle as a separate host)")
    clocks.add_argument("--vehicle-clock-offset-s", type=finite_float, default=0.0, metavar="S",
                        help="the vehicle side's monotonic clock runs S seconds ahead of the "
                             "base station's (negative: behind); default 0")
    clocks.add_argument("--vehicle-clock-drift-ppm", type=finite_float, default=0.0,
                        metavar="P", help="and gains P ppm on it (|P| <= 10000); default 0")
    clocks.add_argument("--laser-clock-offset-ms", type=int, default=0, metavar="MS",
                        help="the laser's own timer (SCIP stamps) at start-up; default 0")
    clocks.add_argument("--laser-clock-skew-ppm", type=finite_float, default=0.0, metavar="P",
                        help="the laser timer's rate error (|P| <= 10000); default 0")
    switches = parser.add_argument_group("switches (for comparisons, as `dkb sweep` flies them)")
    switches.add_argument("--guard", type=on_off, default=True, metavar="on|off",
                          help="the velocity executor's onboard guard (default on)")
    switches.add_argument("--compensation", type=on_off, default=True, metavar="on|off",
                          help="the boundary's latency compensation (default on)")
    switches.add_argument("--delay-limit", dest="delay_limit", type=on_off, default=True,
                          metavar="on|off",
                          help="the joystick's limits that follow the measured delay "
                               "(default on)")
    parser.add_argument("--view", action="store_true",
                        help="show the flight live in the Rerun web viewer (dkb view) and "
                             "print its URL; served on 127.0.0.1")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING"])


FLEET_JOYSTICK_HZ = 250.0  # a fleet's device loops (one vehicle's joystick runs at 1 kHz)
EXIT_FAILED = 1  # the flight could not start, or a service was lost on the way
EXIT_INTERRUPTED = 130


def _fail_safe(statuses: dict[str, ServiceStatus]) -> dict[str, Any]:
    """The joystick's fail-safe holds: how many, the reasons (episodes each), the first."""
    st = statuses.get("joystick")
    js = st.stats if st is not None else None
    if not isinstance(js, JoystickStats):
        return {"fail_safe_episodes": None, "fail_safe_reasons": None, "first_fail_safe": None}
    return {
        "fail_safe_episodes": js.fail_safe_episodes,
        "fail_safe_reasons": dict(js.fail_safe_counts),
        "first_fail_safe": js.first_fail_safe or None,
    }


def link_report(result: FlightResult,
                messages: list[tuple[int, str, Any]]) -> dict[str, Any] | None:
    """The link a flight flew over: profile, round trips of the flight's own clock exchanges
    (base -> vehicle), loss, outages on the flight's time, bytes each way, and how old the set
    points were when they reached the vehicle side."""
    cfg = result.config
    ages = [t - m.stamp_ns for t, k, m in messages if isinstance(m, VelocitySetpoint)
            and t >= result.t0_ns]
    out: dict[str, Any] = {
        "profile": None if result.link_profile is None else result.link_profile.name,
        "rtt": {**Percentiles.of_ns(result.rtts_ns).as_report(), "lost": result.rtt_lost},
        "setpoint_age_at_vehicle": Percentiles.of_ns(ages).as_report(),
    }
    if cfg.link is None:
        return out
    model = result.link_model()
    if "link_sim" not in result.link or model is None:
        return {**out, "loss_pct": None, "outages": None, "outage_s": None, "bytes": None}
    read_ns, tcp = result.link["link_sim"]
    # the link's time 0 on the flight's clock: link_sim runs on the flight's host, on its
    # monotonic clock (without the stamp: from the elapsed time it answered, a little late)
    epoch_ns = tcp.started_ns or read_ns - int(tcp.elapsed_s * 1e9)
    spans = outages_in_flight(model.outages.spans, epoch_ns=epoch_ns, t0_ns=result.t0_ns,
                              t1_ns=result.t1_ns)
    relays = [st for _, st in result.link.values()]
    # TCP loses no bytes: a loss event stalls the stream; UDP drops the datagram (both
    # counted per relayed unit: a recv() chunk or a datagram)
    loss = {st.transport: {
        "uplink": loss_pct(units_in=st.uplink.units_in,
                           lost=st.uplink.dropped_loss + st.uplink.stalls),
        "downlink": loss_pct(units_in=st.downlink.units_in,
                             lost=st.downlink.dropped_loss + st.downlink.stalls)}
        for st in relays}
    return {
        **out,
        "transport": cfg.link_transport,
        "loss_pct": loss,
        "outages": [list(x) for x in spans],
        "outage_s": round(sum(e - s for s, e in spans), 3),
        "bytes": {"uplink": sum(st.uplink.bytes_out for st in relays),
                  "downlink": sum(st.downlink.bytes_out for st in relays)},
        "bytes_per_transport": {st.transport: {"uplink": st.uplink.bytes_out,
                                               "downlink": st.downlink.bytes_out}
                                for st in relays},
        # the one-way delay the relayed units had (TCP: a unit waits for the one before it)
        "one_way_ms": {st.transport: {
            d: {"min": _r2(getattr(st, d).delay_min_ms), "p50": _r2(getattr(st, d).delay_p50_ms)}
            for d in ("uplink", "downlink")} for st in relays},
    }


def _r2(x: float | None) -> float | None:
    return None if x is None else round(x, 2)


def measured_asymmetry_ms(result: FlightResult) -> float | None:
    """Uplink minus downlink least one-way delay the TCP relay measured (what the clock
    exchanges, carried on it, could not see); the profile's figure without those counters."""
    got = result.link.get("link_sim")
    if got is not None:
        up, down = got[1].uplink.delay_min_ms, got[1].downlink.delay_min_ms
        if up is not None and down is not None:
            return up - down
    return result.config.link_asymmetry_ms()


# FlightConfig fields -> the flags that set them, for error messages
FLAGS = {"link_set": "--link-set", "link": "--link", "secure": "--secure", "hosts": "--hosts",
         "head_on_only": "--head-on", "duration_s": "--duration", "link_transport":
         "--link-transport", "vehicle_clock_offset_s": "--vehicle-clock-offset-s",
         "vehicle_clock_drift_ppm": "--vehicle-clock-drift-ppm", "laser_clock_offset_ms":
         "--laser-clock-offset-ms", "laser_clock_skew_ppm": "--laser-clock-skew-ppm",
         "guard": "--guard", "compensation": "--compensation", "delay_limit": "--delay-limit",
         # FleetConfig's
         "joystick_hz": "--joystick-hz", "vehicles": "--vehicles", "seed": "--seed"}


def flag_text(message: str) -> str:
    """A FlightConfig error as the user typed it: its field named by its flag."""
    name, sep, rest = message.partition(":")
    return f"{FLAGS[name]}:{rest}" if sep and name in FLAGS else message


def _setpoints_at_vehicle(statuses: dict[str, ServiceStatus]) -> dict[str, int] | None:
    """What the executor did with the set points that reached it (None: it did not answer)."""
    st = statuses.get("velocity_executor")
    ex = st.stats if st is not None else None
    if not isinstance(ex, ExecutorStats):
        return None
    return {"accepted": ex.setpoints_accepted, "dropped_stale": ex.dropped_stale,
            "dropped_future": ex.dropped_future, "dropped_out_of_order": ex.dropped_out_of_order,
            "dropped_invalid": ex.dropped_invalid, "dropped_non_finite": ex.dropped_non_finite,
            "dropped_over_limit": ex.dropped_over_limit, "reordered": ex.setpoints_reordered}


def guard_cuts(statuses: dict[str, ServiceStatus]) -> dict[str, Any] | None:
    """The onboard guard's cuts as the executor last answered: outputs slowed, the mean and
    largest cut of the speed, outputs held for want of a fresh scan (None: no answer)."""
    st = statuses.get("velocity_executor")
    ex = st.stats if st is not None else None
    if not isinstance(ex, ExecutorStats):
        return None
    return {"on": ex.guard, "cuts": ex.guard_cuts, "cut_mean_m_s": ex.guard_cut_mean_m_s,
            "cut_max_m_s": ex.guard_cut_max_m_s, "blocked": ex.guard_blocked,
            "scans_unusable": ex.guard_scans_unusable}


def delay_limit(statuses: dict[str, ServiceStatus]) -> dict[str, Any] | None:
    """The joystick's limits that follow the delay as it last answered: the lowest v_max it
    flew with and the largest data age behind it (None: no answer)."""
    st = statuses.get("joystick")
    js = st.stats if st is not None else None
    if not isinstance(js, JoystickStats):
        return None
    return {"on": js.delay_limit, "v_max_min_m_s": js.v_max_min_m_s,
            "age_max_ms": js.delay_age_max_ms}


def report(result: FlightResult) -> dict[str, Any]:
    """The flight's figures from its record."""
    cfg = result.config
    messages, bad = decode_entries(read_record(result.record_path))
    s = series(messages, t0_ns=result.t0_ns, k1=cfg.k1)
    end_s = (result.t1_ns - result.t0_ns) / 1e9
    lost = [{"service": x.service, "t_s": round((x.t_ns - result.t0_ns) / 1e9, 3),
             "exit_code": x.exit_code} for x in result.lost]
    first = result.lost[0] if result.lost else None
    hold_s = None if first is None else hold_after_s(s, (first.t_ns - result.t0_ns) / 1e9, end_s)
    out: dict[str, Any] = {
        "scenario": cfg.scenario,
        "mode": cfg.mode,
        "world": cfg.world_name(),
        "flavour": cfg.flavour,
        "hosts": cfg.hosts,
        "secure": cfg.secure,
        # what the flight flew with (--guard, --compensation, --delay-limit)
        "switches": {"guard": cfg.guard, "compensation": cfg.compensation,
                     "delay_limit": cfg.delay_limit},
        **summarize(s, d_sf_m=cfg.d_sf_m, vehicle_radius_m=cfg.vehicle_radius_m),
        "duration_s": round(end_s, 2),
        "completed": result.completed,
        # times the joystick held the vehicle (no clock sync, boundary, state or device yet,
        # or no longer), the reason that began each and the first: services/joystick.log
        **_fail_safe(result.statuses),
        # services that died mid-flight, and how long after the first loss the autopilot was
        # commanded zero velocity for the rest of the flight (None: it was not)
        "services_lost": lost,
        "hold_after_loss_ms": None if hold_s is None else round(hold_s * 1e3, 1),
        "interrupted": result.interrupted,
        # every time the vehicle was held: the joystick failed safe (zero set points), or the
        # executor had no fresh set point (its watchdog); seconds since the flight start
        "holds": holds_report(result.holds, t0_ns=result.t0_ns, t1_ns=result.t1_ns),
        "link": link_report(result, messages),
        "setpoints_at_vehicle": _setpoints_at_vehicle(result.statuses),
        # the onboard guard (velocity_executor) and the joystick's delay limit
        "guard_cuts": guard_cuts(result.statuses),
        "delay_limit": delay_limit(result.statuses),
        # the base side's estimate of the vehicle clock against the truth the sim knows
        "clock": clock_report(
            [*result.clock_polls, *result.statuses.values()],
            vehicle_clock_offset_s=cfg.vehicle_clock_offset_s,
            vehicle_clock_drift_ppm=cfg.vehicle_clock_drift_ppm,
            laser_clock_offset_ms=cfg.laser_clock_offset_ms,
            laser_clock_skew_ppm=cfg.laser_clock_skew_ppm,
            asymmetry_ms=measured_asymmetry_ms(result)),
        "pilot": None if result.pilot is None else plain(result.pilot),
        "messages_recorded": result.entries,
        "messages_invalid": bad,
        "record": str(result.record_path),
    }
    return out


def _print_report(rep: dict[str, Any], result: FlightResult, png: Path, out_dir: Path) -> None:
    cfg = result.config
    joystick_log = result.logs.get("joystick", out_dir / "services" / "joystick.log")
    if result.interrupted:
        print("  interrupted        (Ctrl-C): the services were stopped, the record kept")
    print(f"  completed          {rep['completed']} in {rep['duration_s']} s")
    print(f"  collisions         {rep['collisions']}")
    print(f"  min clearance      {rep['min_clearance_m']} m (d_sf {cfg.d_sf_m} m, "
          f"vehicle radius {cfg.vehicle_radius_m} m)")
    print(f"  boundary active    {rep['boundary_active_s']} s")
    print(f"  set points         {rep['setpoints']} at {rep['setpoint_rate_hz']} Hz")
    print(f"  set point steps    speed rise up to {rep['setpoint_max_rise_m_s_per_20ms']} m/s, "
          f"change up to {rep['setpoint_max_jump_m_s_per_20ms']} m/s within 20 ms (autopilot "
          f"command)")
    print(f"  fail-safe holds    {_holds_text(rep, joystick_log)}")
    print(f"  held               {held_text(rep['holds'])}")
    link = rep["link"]
    if link is not None:
        print(f"  link               {_link_text(link)}")
    sp = rep["setpoints_at_vehicle"]
    if sp is not None:
        print(f"  at the vehicle     {sp['accepted']} set points accepted, dropped: "
              f"{sp['dropped_stale']} stale, {sp['dropped_future']} from the future, "
              f"{sp['dropped_out_of_order']} out of order")
    g = rep["guard_cuts"]
    if g is not None:
        print("  onboard guard      " + (
            "off" if not g["on"] else
            f"{g['cuts']} outputs slowed (mean {_m_s(g['cut_mean_m_s'])}, largest "
            f"{_m_s(g['cut_max_m_s'])}), {g['blocked']} held for want of a fresh scan"))
    d = rep["delay_limit"]
    if d is not None:
        print("  delay limit        " + (
            "off" if not d["on"] else
            f"v_max down to {_m_s(d['v_max_min_m_s'])} (data {_ms(d['age_max_ms'])} old at "
            "the most when applied)"))
    c = rep["clock"]
    limit = c.get("offset_error_limit_ms")
    over = "" if limit is None else (" within" if c.get("offset_error_ok") else " OVER")
    print(f"  vehicle clock      {c['offset_s']:g} s, {c['drift_ppm']:g} ppm: estimate off by "
          f"at most {c['offset_error_ms']} ms after start-up"
          + ("" if limit is None else f" ({over.strip()} the limit {limit:.2f} ms: 1 ms + half "
                                      f"the measured delay asymmetry)")
          + (", drift not estimated yet (it needs 10 s of exchanges)"
             if c["drift_estimate_ppm"] is None else
             f", drift estimated {c['drift_estimate_ppm']:.1f} ppm"))
    for x in rep["services_lost"]:
        print(f"  service lost       {x['service']} at {x['t_s']} s (exit code {x['exit_code']})")
    if rep["services_lost"]:
        hold = rep["hold_after_loss_ms"]
        print("  hold after loss    " + ("never commanded zero velocity" if hold is None else
                                         f"zero velocity commanded {hold} ms after the loss"))
    mcap = rep.get("record_mcap")
    print(f"  wrote {png}, {out_dir / 'report.json'}, {result.record_path}"
          + ("" if mcap is None else f" and {mcap} (dkb plot / replay, Foxglove)"))


def _m_s(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f} m/s"


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f} ms"


def held_text(holds: list[dict[str, Any]]) -> str:
    """The report's holds in one line: how many, by whom (each source's reasons are prefixed
    with it: the joystick's fail safe and the executor's hold often overlap), and the time
    the vehicle held in all, overlaps counted once."""
    n = len(holds)
    text = f"{n} time{'' if n == 1 else 's'}"
    by: dict[str, int] = {}
    for h in holds:
        source = str(h["reason"]).split(":", 1)[0]
        by[source] = by.get(source, 0) + 1
    if by:
        text += " (" + ", ".join(f"{src} {k}" for src, k in by.items()) + ")"
    held = union_s((h["start_s"], h["end_s"]) for h in holds)
    return f"{text}, {held:.1f} s in all (report: holds)"


def _holds_text(rep: dict[str, Any], log: Path) -> str:
    """"1 (vehicle clock not synced; see LOG)", or the episodes per reason and the first."""
    reasons: dict[str, int] = rep["fail_safe_reasons"] or {}
    first = rep["first_fail_safe"]
    text = str(rep["fail_safe_episodes"])
    if not first:
        return text
    if len(reasons) == 1:
        why = first
    else:
        why = ", ".join(f"{r} {n}x" for r, n in reasons.items()) + f"; the first: {first}"
    return f"{text} ({why}; see {log})"


def _link_text(link: dict[str, Any]) -> str:
    """The link in one line: RTT, set-point age, and with an emulated link its loss,
    outages and bytes."""
    rtt, age = link["rtt"], link["setpoint_age_at_vehicle"]
    text = (f"RTT p50 {rtt['p50_ms']} / p99 {rtt['p99_ms']} ms ({rtt['lost']} of "
            f"{rtt['n'] + rtt['lost']} exchanges lost); set point age at the vehicle p50 "
            f"{age['p50_ms']} / p99 {age['p99_ms']} ms")
    if link["profile"] is None:
        return text
    b = link.get("bytes") or {}
    loss = "; ".join(f"{tr} loss up {x['uplink']} % / down {x['downlink']} %"
                     for tr, x in (link.get("loss_pct") or {}).items())
    return (f"{link['profile']} over {link.get('transport')}: {text}; {loss}; "
            f"{len(link.get('outages') or [])} outages, {link.get('outage_s')} s; "
            f"{b.get('uplink')} B up, {b.get('downlink')} B down")


def loss_line(lost: LostService, t_s: float, cfg: FlightConfig) -> str:
    """What `dkb sim` prints on stderr when it notices a lost service."""
    return (f"dkb sim: {lost.service} lost at {t_s:.1f} s (exit code {lost.exit_code}); "
            f"the vehicle should hold; the flight goes on until it has held for "
            f"{HOLD_SEEN_S:g} s, at the latest until {cfg.time_limit_s():g} s")


@contextlib.contextmanager
def live_view(on: bool, session: Any, fleet: str, vehicles: list[str], *, world: str,
              d_sf_m: float, k1: float, quiet: bool,
              truth_session: Any = None) -> Iterator[None]:
    """With `on`, the flight in the Rerun web viewer for as long as the block runs; its URL
    on stderr (stdout stays the report's)."""
    if not on:
        yield
        return
    from dkb_common.sim.world import load_world
    from services.view import LiveView

    view = LiveView(session, fleet, vehicles, load_world(world), d_sf_m=d_sf_m,
                    pilot_gain_m_s_per_n=k1, truth_session=truth_session)
    try:
        view.start()
        print(f"dkb sim: live view at {view.url}", file=sys.stderr, flush=True)
        yield
    finally:
        view.close()
        shown = ", ".join(f"{k} {n}" for k, n in sorted(view.counts().items())) or "nothing"
        print(f"dkb sim: the live view showed {shown}", file=sys.stderr, flush=True)


def write_mcap(result: FlightResult, rep: dict[str, Any],
               configs: dict[str, dict[str, Any]]) -> Path:
    """The flight's record as MCAP beside the msgpack one (raw and Foxglove channels per key,
    the configs, the world, the link and the report as metadata): written after the flight,
    so that recording costs the flight nothing."""
    from services.mcap_record import convert_record, flight_metadata

    cfg = result.config
    mcap = result.record_path.with_suffix(".mcap")
    md = flight_metadata(cfg, t0_ns=result.t0_ns, t1_ns=result.t1_ns, configs=configs,
                         world=cfg.world_name(), link_profile=cfg.link)
    md["report"] = {"json": json.dumps(rep)}
    convert_record(result.record_path, mcap, metadata=md)
    return mcap


def vehicle_count(text: str) -> int:
    """--vehicles: an integer >= 1, or a usage error naming the value."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return n


def seed_value(text: str) -> int:
    """--seed: an integer >= 0, or a usage error naming the value."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return n


def run(args: argparse.Namespace) -> int:
    from services.plots import plot_flight

    if args.fleet is not None:
        if args.scenario is not None:
            print("dkb sim: --scenario and --fleet: a fleet's scenario is its file",
                  file=sys.stderr)
            return 2
        logging.basicConfig(stream=sys.stderr, level=args.log_level,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        return run_sim(args)
    for flag, default in (("vehicles", None), ("seed", 0), ("joystick_hz", FLEET_JOYSTICK_HZ)):
        if getattr(args, flag) != default:
            print(f"dkb sim: --{flag.replace('_', '-')} is for --fleet", file=sys.stderr)
            return 2
    args.scenario = args.scenario or "B"

    logging.basicConfig(stream=sys.stderr, level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out_dir: Path = args.out or Path("out") / f"sim-{args.scenario}"
    if args.hosts == "netns":
        reason = netns_unavailable_reason()
        if reason is not None:
            print(f"dkb sim: --hosts netns: {reason}", file=sys.stderr)
            return 2
    link = args.link or ("ideal" if args.hosts == "netns" or args.secure else None)
    try:
        cfg = FlightConfig(scenario=args.scenario, mode=args.mode, duration_s=args.duration,
                           out_dir=out_dir, flavour=args.flavour, head_on_only=args.head_on,
                           link=link, link_set=tuple(args.link_set), hosts=args.hosts,
                           link_transport=args.link_transport, secure=args.secure,
                           vehicle_clock_offset_s=args.vehicle_clock_offset_s,
                           vehicle_clock_drift_ppm=args.vehicle_clock_drift_ppm,
                           laser_clock_offset_ms=args.laser_clock_offset_ms,
                           laser_clock_skew_ppm=args.laser_clock_skew_ppm,
                           guard=args.guard, compensation=args.compensation,
                           delay_limit=args.delay_limit)
    except ValueError as exc:
        print(f"dkb sim: {flag_text(str(exc))}", file=sys.stderr)
        return 2
    problem = out_dir_problem(out_dir)
    if problem is not None:
        print(f"dkb sim: --out {out_dir}: {problem}", file=sys.stderr)
        return 2
    if not args.json:
        over = "" if cfg.link is None else f" over link {cfg.link} (2 routers and link_sim)"
        if cfg.hosts == "netns":
            over += ", each side in its own network namespace"
        if cfg.secure:
            over += ", mutual TLS"
        print(f"dkb sim: scenario {cfg.scenario}, {cfg.mode} mode, starting 7 services{over} ...",
              flush=True)

    def on_loss(lost: LostService, t_s: float) -> None:
        print(loss_line(lost, t_s, cfg), file=sys.stderr, flush=True)

    try:
        # SIGTERM ends the flight as Ctrl-C does: every process and namespace is removed
        with sigterm_as_exit(KeyboardInterrupt), Flight(cfg) as flight:
            flight.start()
            with live_view(args.view, flight.session, cfg.fleet, [cfg.vehicle],
                           world=cfg.world_name(), d_sf_m=cfg.d_sf_m, k1=cfg.k1,
                           quiet=args.json):
                result = flight.fly_started(on_loss=on_loss)
    except (RuntimeError, TimeoutError) as exc:
        print(f"dkb sim: flight failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:  # while starting (in flight, the flight ends and reports)
        print("dkb sim: interrupted (Ctrl-C): the services were stopped, no report",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    rep = report(result)
    messages, _ = decode_entries(read_record(result.record_path))
    png = out_dir / "flight.png"
    losses = [(x["t_s"], f"{x['service']} lost") for x in rep["services_lost"]]
    link = rep["link"] or {}
    plot_flight(series(messages, t0_ns=result.t0_ns, k1=cfg.k1), cfg, png, events=losses,
                holds=[(h["start_s"], h["end_s"]) for h in rep["holds"]],
                outages=[(a, b) for a, b in link.get("outages") or []])
    rep["png"] = str(png)
    rep["record_mcap"] = str(write_mcap(result, rep, flight.configs))
    (out_dir / "report.json").write_text(json.dumps(rep, indent=2) + "\n")
    if args.json:
        print(json.dumps(rep))
    else:
        _print_report(rep, result, png, out_dir)
    if result.interrupted:
        return EXIT_INTERRUPTED
    if result.lost:
        names = ", ".join(x.service for x in result.lost)
        print(f"dkb sim: service lost mid-flight: {names}", file=sys.stderr)
        return EXIT_FAILED
    return 0
