"""vehicle_sim's rangefinders over real loopback MAVLink: the downward laser reads the floor
of the world and the executor's mapping turns it into a one-ray scan looking down."""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from dkb_common.config import ServiceIdentity
from dkb_common.core.rangefinder import SonarConfig, find_sonar, sonar_scan
from dkb_common.protocols.mavlink import DistanceSample
from services.drivers.mavlink_link import MavlinkLink
from services.sim.autopilot_emulator import AutopilotEmulator
from services.sim.vehicle_sim import (
    MAV_DISTANCE_SENSOR_LASER,
    VehicleSimConfig,
    emulator_config,
    executor_sonar_tables,
    range_provider,
)
from tests.conftest import wait_for

pytestmark = pytest.mark.integration


@pytest.fixture
def link() -> Iterator[tuple[MavlinkLink, threading.Condition, VehicleSimConfig]]:
    """An emulator in world B hovering at (3.45, 2.4, 0.7) with vehicle_sim's sensors, and a
    link to it; both closed at teardown."""
    cfg = VehicleSimConfig(port=14550, start_position_m=(3.45, 2.4, 0.7),
                           identity=ServiceIdentity(fleet="t", vehicle="v1", name="vehicle_sim"))
    world = cfg.load_world()
    emu_cfg = dataclasses.replace(emulator_config(cfg, world), port=0)  # the OS picks
    cond = threading.Condition()

    def notify(*_: object) -> None:
        with cond:
            cond.notify_all()

    emu = AutopilotEmulator(emu_cfg, range_provider=range_provider(cfg, world))
    with emu, MavlinkLink(emu.companion_url, source_system=1) as mav:
        mav.add_listener(notify)
        yield mav, cond, cfg


def test_downward_laser_reads_the_floor_as_a_ray_down(
    link: tuple[MavlinkLink, threading.Condition, VehicleSimConfig],
) -> None:
    """DISTANCE_SENSOR id 1 arrives as a LASER facing PITCH_270 with 0.65 m (0.7 m altitude,
    5 cm mount); mapped by the executor's entry it is a one-ray scan whose ray points along
    -z in the body frame and ends 0.7 m below the vehicle's centre."""
    mav, cond, cfg = link
    wait_for(cond, lambda: mav.distance(1) is not None and mav.distance(0) is not None,
             "both DISTANCE_SENSOR ids")
    d = mav.distance(1)
    assert isinstance(d, DistanceSample)
    assert (d.orientation, d.sensor_type) == (25, MAV_DISTANCE_SENSOR_LASER)
    assert d.range_m == pytest.approx(0.65, abs=0.005)  # centimetre resolution
    assert (d.min_distance_m, d.max_distance_m) == pytest.approx((0.1, 12.0))
    sonars = tuple(SonarConfig(**{**t, "mount_offset_m": tuple(t["mount_offset_m"])})
                   for t in executor_sonar_tables(cfg))
    entry = find_sonar(sonars, d)
    assert entry is not None and entry.sensor_id == "range_down"
    scan = sonar_scan(entry, d, source="v1/velocity_executor", seq=0)
    assert scan is not None
    ray = scan.mount_rotation @ np.array([math.cos(scan.angle_min_rad),
                                          math.sin(scan.angle_min_rad), 0.0])
    np.testing.assert_allclose(ray, [0.0, 0.0, -1.0], atol=1e-12)
    end = scan.mount_offset_m + float(scan.ranges_m[0]) * ray
    assert end[2] == pytest.approx(-0.7, abs=0.005)
