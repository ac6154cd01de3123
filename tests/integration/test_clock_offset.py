"""velocity_executor on a simulated vehicle host clock (+-1000 s, 100 ppm) and the base side's
joystick and boundary: the offset estimate's error against the true offset within 1 ms on
loopback, the drift tracked, and no set point dropped as stale or future."""

from __future__ import annotations

import time
from typing import Any

import pytest

from dkb_common.wire.messages import ServiceStatus
from dkb_common.wire.status import BoundaryStats, ClockStats, ExecutorStats, JoystickStats
from services.base.joystick import JoystickConfig
from services.common.vehicle_clock import STARTUP_SYNCS
from services.launch import free_port
from services.sim.sim_clocks import clock_report, clock_tables
from tests.conftest import Harness

pytestmark = pytest.mark.integration

DRIFT_PPM = 100.0
# exchanges after the start-up: past the 10 s the estimator fits the drift over
RUN_SYNCS = int(14.0 / JoystickConfig.clock_sync_period_s)


def _clock(st: ServiceStatus) -> ClockStats:
    assert isinstance(st.stats, JoystickStats | BoundaryStats), st.stats
    return st.stats.clock


def _merge(cfg: dict[str, Any], tables: dict[str, Any]) -> dict[str, Any]:
    return {**cfg, **tables}


@pytest.mark.parametrize("offset_s", [1000.0, -1000.0])
def test_offset_estimate_tracks_a_drifting_vehicle_clock(harness: Harness,
                                                         offset_s: float) -> None:
    """Estimate error <= 1 ms over the run (both estimators), drift within 50 ppm, every set
    point the executor got accepted."""
    tables = clock_tables(vehicle_clock_offset_s=offset_s, vehicle_clock_drift_ppm=DRIFT_PPM,
                          epoch_ns=time.monotonic_ns())
    harness.start("velocity_executor", _merge(harness.config(
        mavlink_url=f"udpout:127.0.0.1:{free_port('udp')}", flavour="px4"),
        tables["velocity_executor"]))
    harness.start("joystick", _merge(harness.config(device={
        "kind": "udp", "host": "127.0.0.1", "port": free_port("udp")}), tables["joystick"]))
    harness.start("boundary", _merge(harness.config(), tables["boundary"]))
    harness.wait_alive(["velocity_executor", "joystick", "boundary"])
    js = harness.wait_status("joystick", lambda s: _clock(s).syncs >= STARTUP_SYNCS + RUN_SYNCS,
                             f"{RUN_SYNCS} exchanges after start-up", timeout_s=60.0)
    bd = harness.wait_status("boundary", lambda s: _clock(s).syncs >= STARTUP_SYNCS + RUN_SYNCS,
                             f"{RUN_SYNCS} exchanges after start-up", timeout_s=30.0)
    ex = harness.status("velocity_executor").stats
    assert isinstance(ex, ExecutorStats)
    rep = clock_report([js, bd], vehicle_clock_offset_s=offset_s,
                       vehicle_clock_drift_ppm=DRIFT_PPM, asymmetry_ms=0.0)
    print(f"\nvehicle clock {offset_s:+g} s, {DRIFT_PPM:g} ppm: {rep}; executor accepted "
          f"{ex.setpoints_accepted}, stale {ex.dropped_stale}, future {ex.dropped_future}")
    for st in (js, bd):
        c = _clock(st)
        assert c.offset_ms is not None and abs(c.offset_ms - offset_s * 1e3) < 100.0
        assert c.offset_error_max_ms is not None and c.offset_error_max_ms <= 1.0
        assert c.offset_error_ms is not None and abs(c.offset_error_ms) <= 1.0
        assert c.drift_ppm is not None and abs(c.drift_ppm - DRIFT_PPM) <= 50.0
    assert rep["offset_error_ok"] is True
    assert ex.setpoints_accepted > 0
    assert ex.dropped_stale == 0 and ex.dropped_future == 0
