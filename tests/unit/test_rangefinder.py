"""Rangefinder geometry and DISTANCE_SENSOR -> one-ray scans (dkb_common/core/rangefinder.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dkb_common.core.rangefinder import SonarConfig, find_sonar, sonar_geometry, sonar_scan
from dkb_common.protocols.mavlink import DistanceSample


@pytest.mark.parametrize(
    ("orientation", "azimuth"),
    [(0, 0.0), (2, -math.pi / 2), (4, math.pi), (6, math.pi / 2), (7, math.pi / 4),
     (12, math.pi), (24, 0.0), (25, 0.0)],
)
def test_sonar_geometry_yaw_orientations(orientation: int, azimuth: float) -> None:
    """MAV_SENSOR_ORIENTATION yaws turn clockwise (FRD); ROTATION_YAW_180 (4) looks back."""
    geometry = sonar_geometry(orientation)
    assert geometry is not None
    assert math.isclose(geometry[0], azimuth, abs_tol=1e-12)


@pytest.mark.parametrize(("orientation", "axis"), [(24, (0.0, 0.0, 1.0)), (25, (0.0, 0.0, -1.0)),
                                                   (4, (1.0, 0.0, 0.0))])
def test_sonar_geometry_pitch_rotations(orientation: int, axis: tuple[float, ...]) -> None:
    """PITCH_90 turns the sensor's forward axis up, PITCH_270 down; yaws keep it level."""
    geometry = sonar_geometry(orientation)
    assert geometry is not None
    assert geometry[1] @ np.array([1.0, 0.0, 0.0]) == pytest.approx(axis)
    assert not geometry[1].flags.writeable  # one rotation shared by every sample


@pytest.mark.parametrize("orientation", [8, 23, 26, 100, -1])
def test_sonar_geometry_unsupported(orientation: int) -> None:
    """An orientation without a defined ray direction gives None."""
    assert sonar_geometry(orientation) is None


def _sample(distance_m: float, hfov: float, *, sensor_id: int = 0,
            orientation: int = 4) -> DistanceSample:
    return DistanceSample(recv_ns=5, time_boot_ms=1, sensor_id=sensor_id, sensor_type=1,
                          orientation=orientation, distance_m=distance_m, min_distance_m=0.2,
                          max_distance_m=4.0, horizontal_fov_rad=hfov, vertical_fov_rad=hfov,
                          signal_quality=100)


@pytest.mark.parametrize(
    ("coverage", "hfov", "expected"),
    [(None, math.radians(30.0), math.radians(15.0)), (0.3, 0.0, 0.3), (None, 0.0, None)],
)
def test_sonar_scan_coverage(coverage: float | None, hfov: float, expected: float | None) -> None:
    """The beam half-width: configured, else from horizontal_fov; none at all: no scan."""
    sonar = SonarConfig(sensor_id="sonar", coverage_rad=coverage)
    scan = sonar_scan(sonar, _sample(1.5, hfov), source="v1/velocity_executor", seq=3)
    if expected is None:
        assert scan is None
        return
    assert scan is not None
    assert math.isclose(scan.coverage_rad, expected, rel_tol=1e-6)
    assert math.isclose(scan.angle_min_rad, math.pi)
    assert scan.ranges_m.shape == (1,) and math.isclose(float(scan.ranges_m[0]), 1.5, rel_tol=1e-6)
    assert scan.stamp_ns == 5 and scan.seq == 3


@pytest.mark.parametrize(("distance_m", "expected"), [(1.5, 1.5), (9.0, math.inf), (0.1, None)])
def test_sonar_scan_range(distance_m: float, expected: float | None) -> None:
    """Beyond max_distance: inf (no echo); below min_distance: NaN (invalid)."""
    scan = sonar_scan(SonarConfig(sensor_id="s"), _sample(distance_m, 0.5), source="v/x", seq=0)
    assert scan is not None
    r = float(scan.ranges_m[0])
    assert math.isnan(r) if expected is None else r == pytest.approx(expected)


def test_sonar_scan_unsupported_orientation() -> None:
    """A sample whose orientation has no ray direction gives no scan."""
    assert sonar_scan(SonarConfig(sensor_id="s"), _sample(1.0, 0.5, orientation=100),
                      source="v/x", seq=0) is None


@pytest.mark.parametrize(
    ("sensor_id", "orientation", "found"),
    [(0, 4, "back"), (1, 4, "any1"), (0, 0, None), (2, 0, None)],
)
def test_find_sonar(sensor_id: int, orientation: int, found: str | None) -> None:
    """A sample belongs to the first sonar with its id and (if configured) its orientation."""
    sonars = (SonarConfig(sensor_id="back", mavlink_id=0, orientation=4),
              SonarConfig(sensor_id="any1", mavlink_id=1))
    hit = find_sonar(sonars, _sample(1.0, 0.5, sensor_id=sensor_id, orientation=orientation))
    assert (None if hit is None else hit.sensor_id) == found


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [({"coverage_rad": 2.0}, "coverage_rad"), ({"sensor_id": "a/b"}, "sensor_id"),
     ({"mavlink_id": 256}, "mavlink_id"), ({"orientation": 100}, "orientation"),
     ({"mount_offset_m": (0.0, math.nan, 0.0)}, "mount_offset_m")],
)
def test_sonar_config_rejects_bad_values(kwargs: dict[str, object], key: str) -> None:
    """Bad sonar settings are config errors naming the key."""
    args: dict[str, object] = {"sensor_id": "sonar", **kwargs}
    with pytest.raises(ValueError, match=key):
        SonarConfig(**args)  # type: ignore[arg-type]
