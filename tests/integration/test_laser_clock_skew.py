"""laser_sim with a sensor timer 3000 ppm fast and sensor_publisher, both on a simulated
vehicle host clock: the scans' stamps follow the skew (none after its frame was read)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from dkb_common.wire.messages import RangeScan
from dkb_common.wire.status import LaserSimStats, LaserStats, SensorPublisherStats
from services.launch import free_port
from tests.conftest import Harness
from tests.integration.test_laser_services import (
    MS,
    Scans,
    laser,
    publisher_config,
    sim_config,
    true_scan_start_ns,
)

pytestmark = pytest.mark.integration

SKEW_PPM = 3000.0
# the stamp of a scan taken right after a TM map runs 3 ms/s ahead of it; a 21 ms sweep is
# used up after about 7 s: 12 s of scans show a map that does not follow the skew
RUN_SCANS = 12 * 35


def laser_of(harness: Harness) -> LaserStats | None:
    st = harness.status("sensor_publisher").stats
    assert isinstance(st, SensorPublisherStats), st
    return st.laser("front")


def test_stamps_follow_a_skewed_laser_clock(harness: Harness) -> None:
    """At 3000 ppm, over 12 s of scans: no scan stamped in the future, stamps within 2.5 ms of
    the true scan start, the skew tracked within 50 ppm."""
    port = free_port()
    host_clock = {"offset_s": 1000.0, "drift_ppm": 100.0, "epoch_ns": time.monotonic_ns()}
    scans = Scans(harness, "front")
    harness.start("laser_sim", sim_config(harness, port, clock_skew_ppm=SKEW_PPM,
                                          clock_offset_ms=5_000, host_clock=host_clock))
    target = f"tcp://127.0.0.1:{port}"
    harness.start("sensor_publisher", {**publisher_config(harness, laser("front", target)),
                                       "host_clock": host_clock})
    harness.wait_alive(["laser_sim", "sensor_publisher"])
    scans.wait(lambda items: len(items) >= RUN_SCANS, f"{RUN_SCANS} scans")
    lz = harness.wait_status(
        "sensor_publisher",
        lambda s: isinstance(s.stats, SensorPublisherStats)
        and (x := s.stats.laser("front")) is not None and x.scans >= RUN_SCANS,
        "the scans counted").stats
    assert isinstance(lz, SensorPublisherStats)
    front = lz.laser("front")
    assert front is not None
    sim = harness.status("laser_sim").stats
    assert isinstance(sim, LaserSimStats)
    msgs: list[RangeScan] = [m for m, _ in scans.since(0)]
    late = [m for m in msgs if m.stamp_ns > 2e9 + msgs[0].stamp_ns]
    err_ms = np.array([(m.stamp_ns - true_scan_start_ns(m.stamp_ns, sim.scan_boot_ns,
                                                        sim.scan_rpm)) / MS for m in late])
    print(f"\n{len(msgs)} scans at {SKEW_PPM:g} ppm: future_stamps {front.future_stamps}, "
          f"skew tracked {front.clock_skew_ppm} ppm, stamp error from 2 s on "
          f"{err_ms.min():.3f}..{err_ms.max():.3f} ms")
    assert front.future_stamps == 0
    assert np.abs(err_ms).max() <= 2.5
    assert front.clock_skew_ppm is not None
    assert abs(front.clock_skew_ppm - SKEW_PPM) <= 50.0
