"""Sim clocks: the config tables of both sides and the report's `clock` object."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from dkb_common.config import ServiceConfig, config_from_dict
from dkb_common.wire.messages import ServiceStatus
from dkb_common.wire.status import (
    ClockStats,
    LaserStats,
    SensorPublisherStats,
    ServiceStats,
)
from services.sim.sim_clocks import BASE_SIDE, VEHICLE_SIDE, clock_report, clock_tables
from tests.unit.test_status_cli import RECORDS


def test_tables_put_every_vehicle_process_on_one_clock() -> None:
    """Vehicle side: one [host_clock] (one epoch); laser_sim its timer; the estimators the
    truth; haptic_sim nothing; every table loads into a ServiceConfig."""
    t = clock_tables(vehicle_clock_offset_s=-1000.0, vehicle_clock_drift_ppm=100.0,
                     laser_clock_offset_ms=-5, laser_clock_skew_ppm=3000.0, epoch_ns=123)
    host = {"offset_s": -1000.0, "drift_ppm": 100.0, "epoch_ns": 123}
    assert set(t) == {*VEHICLE_SIDE, *BASE_SIDE}
    for name in VEHICLE_SIDE:
        assert t[name]["host_clock"] == host
    assert t["laser_sim"]["clock_offset_ms"] == (1 << 24) - 5
    assert t["laser_sim"]["clock_skew_ppm"] == 3000.0
    assert t["joystick"] == t["boundary"] == {"vehicle_host_clock": host}
    assert t["haptic_sim"] == {}
    ident = {"fleet": "f", "vehicle": "v", "name": "x"}
    cfg = config_from_dict(ServiceConfig, {"identity": ident, **t["joystick"]})
    assert cfg.vehicle_host_clock is not None and cfg.vehicle_host_clock.epoch_ns == 123


@pytest.mark.parametrize(("kwargs", "msg"), [
    ({"vehicle_clock_drift_ppm": 20_000.0}, "vehicle_clock_drift_ppm"),
    ({"vehicle_clock_offset_s": float("nan")}, "vehicle_clock_offset_s"),
    ({"laser_clock_skew_ppm": 10_001.0}, "laser_clock_skew_ppm"),
])
def test_bad_values_are_refused(kwargs: dict[str, float], msg: str) -> None:
    """Out-of-range values: ValueError naming the value."""
    with pytest.raises(ValueError, match=msg):
        clock_tables(**kwargs)  # type: ignore[arg-type]


def test_an_offset_before_the_clock_start_is_refused() -> None:
    """An offset that puts the vehicle clock below 0 now (taken when the test runs)."""
    with pytest.raises(ValueError, match="before 0"):
        clock_tables(vehicle_clock_offset_s=-(time.monotonic_ns() / 1e9) - 100.0)


def _status(service: str, stats: ServiceStats) -> ServiceStatus:
    return ServiceStatus(service=service, source=f"base/{service}", seq=0, stamp_ns=1,
                         uptime_s=1.0, loops=(), inputs=(), stats=stats)


def _with_clock(kind: str, *, err: float, err_max: float | None) -> ServiceStats:
    c = ClockStats(synced=True, offset_ms=1e6, rtt_ms=1.5, uncertainty_ms=2.0, samples=30,
                   syncs=30, drift_ppm=99.0, offset_error_ms=err, offset_error_max_ms=err_max)
    return dataclasses.replace(RECORDS[kind], clock=c)  # type: ignore[call-arg]


def test_report_takes_the_largest_error_and_the_last() -> None:
    """offset_error_ms: the largest maximum (kept once ready) of every status polled, of both
    estimators; offset_error_last_ms from the last statuses; the limit with the asymmetry."""
    lz = LaserStats(sensor_id="laser", connected=True, model="m", scans=1, rate_hz=35.0,
                    reconnects=0, disconnects=0, connect_failures=0, timeouts=0,
                    protocol_errors=0, publish_errors=0, clock_sync="tm", clock_rtt_ms=0.1,
                    clock_syncs=1, last_error=None, clock_skew_ppm=2999.0, future_stamps=0)
    polled = [
        _status("joystick", _with_clock("joystick", err=5.0, err_max=None)),  # start-up
        _status("boundary", _with_clock("boundary", err=0.2, err_max=1.2)),
        _status("joystick", _with_clock("joystick", err=-0.4, err_max=0.9)),
        _status("boundary", _with_clock("boundary", err=0.2, err_max=0.7)),  # restarted
        _status("sensor_publisher", SensorPublisherStats(lasers=(lz,))),
    ]
    rep = clock_report(polled, vehicle_clock_offset_s=1000.0, vehicle_clock_drift_ppm=100.0,
                       laser_clock_skew_ppm=3000.0, asymmetry_ms=20.0)
    assert rep["offset_error_ms"] == 1.2 and rep["offset_error_last_ms"] == 0.4
    assert rep["drift_estimate_ppm"] == 99.0 and rep["rtt_ms"] == 1.5
    assert rep["offset_error_limit_ms"] == 11.0 and rep["offset_error_ok"] is True
    assert rep["laser"]["skew_estimate_ppm"] == {"laser": 2999.0}
    assert rep["laser"]["future_stamps"] == {"laser": 0}
    empty = clock_report([], vehicle_clock_offset_s=0.0, vehicle_clock_drift_ppm=0.0)
    assert empty["offset_error_ms"] is None and empty["services"] == {}
    assert np.isfinite(rep["offset_s"])
