"""`dkb sweep`: its grid, the link overrides of each cell, its checks before any flight, its
results and figure, and the flight switches it drives in `dkb sim`."""

from __future__ import annotations

import argparse
import io
import json
import signal
from pathlib import Path
from typing import Any

import pytest

import services.flight as flight
from services.cli import build_parser, main
from services.flight import FlightConfig, service_configs
from services.sweep_cli import (
    Flown,
    Planned,
    StopRequest,
    SweepPoint,
    guard_cuts,
    markdown_table,
    plan,
    result_row,
    run_sweep,
)

PORTS = {name: 20000 + i for i, name in enumerate(flight.PORTS)}


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["sweep", *argv])


def _point(**kw: Any) -> SweepPoint:
    base: dict[str, Any] = {"profile": "ideal", "delay_ms": 0.0, "loss_pct": 0.0,
                            "outage_s": 0.0, "guard": True, "compensation": True,
                            "delay_limit": True}
    return SweepPoint(**{**base, **kw})


@pytest.fixture
def every_switch(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every service config has every switch's key (as once the services have them)."""
    keys = frozenset(k for _, k in flight.SWITCHES.values())
    monkeypatch.setattr(flight, "config_keys", lambda service: keys)


def test_grid_is_every_combination_delay_fastest(every_switch: None, tmp_path: Path) -> None:
    """Two delays x guard on,off x compensation on,off: 8 flights, the delay varying fastest."""
    flights = plan(_args("--delays-ms", "0,100", "--guard", "on,off",
                         "--compensation", "on,off", "--duration", "3"), tmp_path)
    assert [p.index for p in flights] == list(range(1, 9))
    assert [(p.point.guard, p.point.compensation, p.point.delay_ms) for p in flights[:4]] == [
        (True, True, 0.0), (True, True, 100.0), (True, False, 0.0), (True, False, 100.0)]
    assert len({p.config.out_dir for p in flights}) == 8
    argv = flights[7].argv
    assert (argv[0], argv[-1]) == ("sim", "--json")
    flags = dict(zip(argv[1:-1:2], argv[2:-1:2], strict=True))
    assert flags["--scenario"] == "A" and flags["--link"] == "ideal"
    assert (flags["--guard"], flags["--compensation"]) == ("off", "off")
    assert flags["--link-set"] == "downlink.delay_ms=100"
    assert flags["--duration"] == "3"


def test_repeated_values_fly_once(every_switch: None, tmp_path: Path) -> None:
    """`--delays-ms 50,50 --guard on,on` is one flight."""
    assert len(plan(_args("--delays-ms", "50,50", "--guard", "on,on", "--compensation", "on"),
                    tmp_path)) == 1


@pytest.mark.parametrize("point, profile, expected", [
    (_point(delay_ms=50.0), "ideal", ("uplink.delay_ms=50", "downlink.delay_ms=50")),
    (_point(delay_ms=50.0), "wifi-good", ("uplink.delay_ms=51", "downlink.delay_ms=51")),
    (_point(loss_pct=5.0), "ideal",
     ("uplink.delay_ms=0", "downlink.delay_ms=0", "uplink.loss.p_enter_bad=0",
      "uplink.loss.loss_good=0.05", "downlink.loss.p_enter_bad=0",
      "downlink.loss.loss_good=0.05")),
    (_point(outage_s=2.0), "ideal",
     ("uplink.delay_ms=0", "downlink.delay_ms=0", "outages.scheduled=[[20, 2]]")),
])
def test_link_overrides_of_a_cell(point: SweepPoint, profile: str,
                                  expected: tuple[str, ...]) -> None:
    """The delay adds to the profile's base delay each way; loss replaces the profile's;
    an outage is scheduled at --outage-at-s; the profile accepts every override."""
    base = FlightConfig(link=profile).link_profile()
    assert base is not None
    got = point.link_set(base, outage_at_s=20.0)
    assert got == expected
    lp = FlightConfig(link=profile, link_set=got).link_profile()
    assert lp is not None
    assert lp.uplink.delay_ms == base.uplink.delay_ms + point.delay_ms
    if point.loss_pct:
        assert lp.downlink.loss.mean_loss == pytest.approx(point.loss_pct / 100)


@pytest.mark.parametrize("argv, flag, words", [
    (["--profiles", "ideal,nope"], "--profiles", "no profile 'nope'"),
    (["--delays-ms", "0,-5"], "--delays-ms", "'-5': must be in [0, 10000] ms"),
    (["--delays-ms", "0,,5"], "--delays-ms", "expected numbers separated by commas"),
    (["--loss-pct", "120"], "--loss-pct", "'120': must be in [0, 100] %"),
    (["--outage-s", "nan"], "--outage-s", "must be in [0, 3600] s"),
    (["--guard", "on,maybe"], "--guard", "expected on or off, got 'maybe'"),
    (["--compensation", "yes"], "--compensation", "expected on or off, got 'yes'"),
    (["--duration", "0"], "--duration", "must be finite and > 0"),
])
def test_bad_values_name_the_flag(argv: list[str], flag: str, words: str, tmp_path: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    """A bad value is a usage error (exit 2) naming its flag, before any flight."""
    with pytest.raises(SystemExit) as exc:
        main(["sweep", *argv, "--out", str(tmp_path / "sweep")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}: " in err and words in err
    assert not (tmp_path / "sweep").exists()


def test_a_switch_the_service_lacks_is_refused_naming_the_flag(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """--guard off while the executor has no guard switch: exit 2 naming --guard, no flight."""
    monkeypatch.setattr(flight, "config_keys", lambda service: frozenset())
    code = main(["sweep", "--guard", "off", "--compensation", "on", "--delays-ms", "0",
                 "--out", str(tmp_path / "sweep")])
    assert code == 2
    assert ("dkb sweep: --guard: cannot be off: velocity_executor's config has no 'guard'"
            in capsys.readouterr().err)
    assert not (tmp_path / "sweep").exists()


def test_switches_reach_the_service_configs(every_switch: None, tmp_path: Path) -> None:
    """guard, compensation and delay_limit off reach the executor, boundary and joystick."""
    cfg = FlightConfig(scenario="A", out_dir=tmp_path, guard=False, compensation=False,
                       delay_limit=False)
    configs = service_configs(cfg, PORTS)
    assert configs["velocity_executor"]["guard"] is False
    assert configs["boundary"]["compensate"] is False
    assert configs["joystick"]["delay_limit"] is False


def test_compensation_off_reaches_the_boundary(tmp_path: Path) -> None:
    """The boundary's `compensate` follows the flight's compensation (it has the key today)."""
    on = service_configs(FlightConfig(out_dir=tmp_path), PORTS)
    off = service_configs(FlightConfig(out_dir=tmp_path, compensation=False), PORTS)
    assert on["boundary"]["compensate"] is True
    assert off["boundary"]["compensate"] is False


def test_sim_flags_set_the_switches() -> None:
    """`dkb sim --guard off --compensation off --delay-limit off` parses to False each."""
    args = build_parser().parse_args(["sim", "--guard", "off", "--compensation", "off",
                                      "--delay-limit", "off"])
    assert (args.guard, args.compensation, args.delay_limit) == (False, False, False)
    args = build_parser().parse_args(["sim"])
    assert (args.guard, args.compensation, args.delay_limit) == (True, True, True)


def _report(**kw: Any) -> dict[str, Any]:
    return {"collisions": 0, "min_clearance_m": 0.61, "d_sf_m": 0.6, "vehicle_radius_m": 0.3,
            "holds": [{"start_s": 0.0, "end_s": 0.5, "reason": "x"},
                      {"start_s": 3.0, "end_s": 3.25, "reason": "y"}],
            "setpoint_max_rise_m_s_per_20ms": 0.05, "setpoint_max_jump_m_s_per_20ms": 0.1,
            "completed": True, "link": {"setpoint_age_at_vehicle": {"p99_ms": 104.2}},
            "setpoints_at_vehicle": {"accepted": 10}, **kw}


@pytest.mark.parametrize("rep, expected", [
    (_report(), None),
    (_report(guard_cuts={"cut": 3, "max_cut_m_s": 0.2}), {"cut": 3, "max_cut_m_s": 0.2}),
    (_report(guard={"cuts": 4}), {"cuts": 4}),
    (_report(setpoints_at_vehicle={"accepted": 1, "guard_cut": 2}), {"guard_cut": 2}),
])
def test_guard_cuts_are_read_where_the_report_has_them(rep: dict[str, Any],
                                                       expected: Any) -> None:
    """guard_cuts (or guard, or the executor's guard counters), None when absent."""
    assert guard_cuts(rep) == expected


def _planned(tmp_path: Path, index: int, **kw: Any) -> Planned:
    point = _point(**kw)
    return Planned(index=index, point=point, argv=(),
                   config=FlightConfig(scenario="A", out_dir=tmp_path / f"f{index}"))


def test_result_row_has_settings_and_figures(tmp_path: Path) -> None:
    """A flight's row: its settings, collisions, clearance, holds, rise/jump, exit code."""
    row = result_row(_planned(tmp_path, 1, delay_ms=50.0), _report(), exit_code=0,
                     wall_s=70.04, interrupted=False)
    assert row["delay_ms"] == 50.0 and row["guard"] is True and row["profile"] == "ideal"
    assert (row["collisions"], row["min_clearance_m"], row["d_sf_m"]) == (0, 0.61, 0.6)
    assert (row["holds"], row["held_s"]) == (2, 0.75)
    assert row["guard_cuts"] is None
    assert row["setpoint_max_rise_m_s_per_20ms"] == 0.05
    assert row["setpoint_age_p99_ms"] == 104.2
    assert (row["completed"], row["exit_code"], row["wall_s"]) == (True, 0, 70.0)


def test_a_flight_without_report_is_a_row_of_nulls(tmp_path: Path) -> None:
    """No report (interrupted while starting): the settings and null figures."""
    row = result_row(_planned(tmp_path, 2), None, exit_code=130, wall_s=3.0, interrupted=True)
    assert row["min_clearance_m"] is None and row["collisions"] is None
    assert row["holds"] is None and row["completed"] is False and row["interrupted"] is True
    assert row["d_sf_m"] == 0.6


def test_markdown_table_has_a_row_per_flight(tmp_path: Path) -> None:
    """results.md: header, separator and one row per flight, on/off and - for none."""
    rows = [result_row(_planned(tmp_path, i, guard=i == 1), _report(), exit_code=0,
                       wall_s=1.0, interrupted=False) for i in (1, 2)]
    lines = markdown_table(rows).splitlines()
    assert len(lines) == 4
    assert lines[0].startswith("| # | profile | delay ms |")
    assert lines[2].startswith("| 1 | ideal | 0 | 0 | 0 | on | on | on | 0 | 0.61 | 0.6 | 2 | - |")
    assert lines[3].startswith("| 2 | ideal | 0 | 0 | 0 | off |")


def test_sweep_stops_after_ctrl_c_and_keeps_the_results(tmp_path: Path) -> None:
    """The flight Ctrl-C interrupts is the last; results.json and results.md hold it."""
    flights = [_planned(tmp_path, i, delay_ms=d) for i, d in ((1, 0.0), (2, 100.0), (3, 200.0))]
    flown: list[int] = []

    def fake_fly(p: Planned, stop: StopRequest) -> Flown:
        flown.append(p.index)
        p.config.out_dir.mkdir(parents=True)
        rep = _report(collisions=1 if p.index == 2 else 0, completed=p.index != 2)
        (p.config.out_dir / "report.json").write_text(json.dumps(rep))
        if p.index == 2:
            stop.handle(signal.SIGINT, None)  # Ctrl-C during the second flight
        return Flown(exit_code=130 if stop.requested else 0, interrupted=stop.requested,
                     wall_s=1.0)

    progress = io.StringIO()
    rows: list[dict[str, Any]] = []
    assert run_sweep(flights, tmp_path, rows, progress=progress, stop=StopRequest(),
                     fly_one=fake_fly) is True
    assert flown == [1, 2]
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved == rows and [r["index"] for r in saved] == [1, 2]
    assert saved[1]["interrupted"] is True and saved[1]["collisions"] == 1
    assert len((tmp_path / "results.md").read_text().splitlines()) == 4
    assert (tmp_path / "sweep.png").stat().st_size > 0
    lines = progress.getvalue().splitlines()
    assert lines[0] == ("[1/3] ideal delay 0 ms loss 0 % outage 0 s guard on compensation on "
                        "delay-limit on ...")
    assert lines[1] == ("[1/3] 0 collisions, min clearance 0.61 m (d_sf 0.6 m), 2 holds, "
                        "completed in 1.0 s")
    assert lines[3].startswith("[2/3] 1 collisions") and lines[3].endswith(
        "not completed, exit code 130, interrupted (Ctrl-C) in 1.0 s")


def test_the_report_names_the_switches_flown(tmp_path: Path) -> None:
    """`dkb sim`'s report says which of guard, compensation and delay limit were on."""
    from services.flight import FlightResult
    from services.sim_cli import report

    record = tmp_path / "record.msgpack"
    record.write_bytes(b"")
    result = FlightResult(config=FlightConfig(out_dir=tmp_path, compensation=False), t0_ns=0,
                          t1_ns=1_000_000_000, record_path=record, entries=0, completed=False,
                          pilot=None)
    assert report(result)["switches"] == {"guard": True, "compensation": False,
                                          "delay_limit": True}


def test_the_table_gives_the_guard_cuts_and_the_largest(tmp_path: Path) -> None:
    """A guard_cuts object of the report shows as its count and largest cut."""
    cuts = {"on": True, "cuts": 12, "cut_mean_m_s": 0.05, "cut_max_m_s": 0.21, "blocked": 0,
            "scans_unusable": 0}
    row = result_row(_planned(tmp_path, 1), _report(guard_cuts=cuts), exit_code=0, wall_s=1.0,
                     interrupted=False)
    assert row["guard_cuts"] == cuts
    assert "| 12 (max 0.21 m/s) |" in markdown_table([row])
    assert markdown_table([row]).splitlines()[2].endswith("| yes |")


def test_the_report_gives_the_guard_cuts_the_executor_counted() -> None:
    """`dkb sim`'s report: guard_cuts from the executor's last status, None without one."""
    from dkb_common.wire.messages import ServiceStatus
    from dkb_common.wire.status import ExecutorStats
    from services.sim_cli import guard_cuts as report_guard_cuts
    from tests.unit.test_status_cli import RECORDS

    ex = RECORDS["velocity_executor"]
    assert isinstance(ex, ExecutorStats)
    st = ServiceStatus(service="velocity_executor", source="v1/velocity_executor", seq=1,
                       stamp_ns=1, uptime_s=1.0, loops=(), inputs=(), stats=ex)
    got = report_guard_cuts({"velocity_executor": st})
    assert got is not None and got["cuts"] == ex.guard_cuts
    assert got["cut_max_m_s"] == ex.guard_cut_max_m_s
    assert report_guard_cuts({}) is None
