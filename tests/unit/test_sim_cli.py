"""What `dkb sim` prints and reports: fail-safe holds, losses, --duration, the report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from dkb_common.wire.status import ClockStats, JoystickStats, ServiceStatus
from services.cli import main
from services.flight import FlightConfig, FlightResult, LostService, final_statuses
from services.sim_cli import _holds_text, _print_report, held_text, loss_line, report

LOG = Path("out/sim-B/services/joystick.log")


@pytest.mark.parametrize(
    ("reasons", "first", "episodes", "text"),
    [
        ({}, "", 0, "0"),
        ({"vehicle clock not synced": 1}, "vehicle clock not synced", 1,
         "1 (vehicle clock not synced; see out/sim-B/services/joystick.log)"),
        ({"vehicle clock not synced": 1, "boundary stale": 2}, "vehicle clock not synced", 3,
         "3 (vehicle clock not synced 1x, boundary stale 2x; the first: vehicle clock not synced;"
         " see out/sim-B/services/joystick.log)"),
    ],
)
def test_holds_name_the_real_reasons(reasons: dict[str, int], first: str, episodes: int,
                                     text: str) -> None:
    """One reason is named once; several get their episode counts and the first; the log's
    path is given as the other files' are."""
    rep: dict[str, Any] = {
        "fail_safe_reasons": reasons, "first_fail_safe": first, "fail_safe_episodes": episodes
    }
    assert _holds_text(rep, LOG) == text


def _hold(source: str, start_s: float, end_s: float) -> dict[str, Any]:
    return {"start_s": start_s, "end_s": end_s, "reason": f"{source}: why",
            "reasons": [f"{source}: why"]}


@pytest.mark.parametrize(
    ("holds", "text"),
    [
        ([], "0 times, 0.0 s in all (report: holds)"),
        ([_hold("joystick", 0.0, 0.8)], "1 time (joystick 1), 0.8 s in all (report: holds)"),
        # the start-up hold seen from both sides: two holds, the time counted once
        ([_hold("joystick", 0.0, 0.8), _hold("velocity_executor", 0.1, 0.7)],
         "2 times (joystick 1, velocity_executor 1), 0.8 s in all (report: holds)"),
        ([_hold("velocity_executor", 1.0, 1.5), _hold("joystick", 3.0, 3.2),
          _hold("velocity_executor", 5.0, 5.1)],
         "3 times (velocity_executor 2, joystick 1), 0.8 s in all (report: holds)"),
    ],
)
def test_held_line_says_who_held(holds: list[dict[str, Any]], text: str) -> None:
    """The held line counts each side's holds, so that it reads beside the joystick's fail-safe
    count, and the time held once where they overlap."""
    assert held_text(holds) == text


def test_loss_line_says_when_the_flight_ends() -> None:
    """The line printed when a service is lost names it, the time, the code and the end."""
    lost = LostService(service="boundary", t_ns=0, exit_code=-9)
    assert loss_line(lost, 11.23, FlightConfig(scenario="B")) == (
        "dkb sim: boundary lost at 11.2 s (exit code -9); the vehicle should hold; the flight"
        " goes on until it has held for 5 s, at the latest until 120 s"
    )
    assert loss_line(lost, 3.0, FlightConfig(scenario="A")).endswith("at the latest until 90 s")


def _joystick() -> ServiceStatus:
    clock = ClockStats(synced=True, offset_ms=0.0, rtt_ms=1.0, uncertainty_ms=0.5, samples=9,
                       syncs=3)
    js = JoystickStats(fail_safe="", fail_safe_episodes=1,
                       fail_safe_counts=(("vehicle clock not synced", 1),),
                       first_fail_safe="vehicle clock not synced", clock=clock,
                       tick_us_p50=None, tick_us_p99=None, tick_us_max=None, setpoints=100,
                       setpoints_withheld=0,
                       setpoint_hz=50.0, device_samples=1000, device_bad_datagrams=0,
                       device_old_datagrams=0, device_send_errors=0, device_last_error="",
                       boundary_rejected=0, boundary_seq=None, boundary_segments=None,
                       boundary_compensation_ms=None)
    return ServiceStatus(service="joystick", source="v1/joystick", seq=7, stamp_ns=1,
                         uptime_s=10.0, loops=(), inputs=(), stats=js)


def test_interrupted_flight_reports_the_polled_fail_safe(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Ctrl-C: the joystick no longer answers, its last answer of the flight gives the holds."""
    record = tmp_path / "record.msgpack"
    record.write_bytes(b"")
    result = FlightResult(
        config=FlightConfig(out_dir=tmp_path), t0_ns=0, t1_ns=10_000_000_000,
        record_path=record, entries=0, completed=False, pilot=None,
        statuses=final_statuses({}, {"joystick": _joystick()}), interrupted=True,
        logs={"joystick": tmp_path / "services" / "joystick.log"},
    )
    rep = report(result)
    assert rep["fail_safe_episodes"] == 1
    assert rep["fail_safe_reasons"] == {"vehicle clock not synced": 1}
    assert rep["first_fail_safe"] == "vehicle clock not synced"
    _print_report(rep, result, tmp_path / "flight.png", tmp_path)
    out = capsys.readouterr().out
    assert (f"  fail-safe holds    1 (vehicle clock not synced; see "
            f"{tmp_path / 'services' / 'joystick.log'})") in out.splitlines()


def test_duration_out_of_range_names_the_flag(capsys: pytest.CaptureFixture[str]) -> None:
    """--duration 5000 is a usage error naming --duration and its range in seconds."""
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--duration", "5000"])
    assert exc.value.code == 2
    assert "argument --duration: must be in (0, 3600] s, got '5000'" in capsys.readouterr().err


def test_help_gives_the_duration_range_and_limits(capsys: pytest.CaptureFixture[str]) -> None:
    """`dkb sim --help`: the range of --duration, the scenarios' limits, the end after a loss."""
    with pytest.raises(SystemExit):
        main(["sim", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "S in (0, 3600]" in text
    assert "at most 90 s for A and 120 s for B" in text
    assert "the flight ends once the vehicle has held for 5 s" in text


@pytest.mark.parametrize(("argv", "needle"), [
    (["--vehicles", "3"], "--vehicles is for --fleet"),
    (["--seed", "4"], "--seed is for --fleet"),
    (["--joystick-hz", "500"], "--joystick-hz is for --fleet"),
    (["--fleet", "convoy", "--scenario", "B"], "--scenario and --fleet"),
    (["--fleet", "convoy", "--joystick-hz", "0"], "--joystick-hz: 0.0 not in [100, 10000]"),
])
def test_fleet_flags_are_refused_where_they_mean_nothing(
        argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Fleet-only flags without --fleet, and one-vehicle flags with it, are usage errors
    naming the flag; nothing starts."""
    assert main(["sim", *argv]) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize(("flag", "value", "needle"), [
    ("--vehicles", "0", "expected an integer >= 1, got '0'"),
    ("--vehicles", "two", "expected an integer >= 1, got 'two'"),
    ("--seed", "-1", "expected an integer >= 0, got '-1'"),
])
def test_bad_fleet_counts_name_the_flag(flag: str, value: str, needle: str,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """A bad --vehicles or --seed is a usage error naming the flag and the value."""
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--fleet", "convoy", flag, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and needle in err
