"""Rangefinders reported by the autopilot (DISTANCE_SENSOR) as one-ray range scans.

A single-beam ranger is a one-ray RangeScan whose coverage is half its beam width; its bearing
and mounting come from MAV_SENSOR_ORIENTATION (`sonar_geometry`). Pure: the receive time is
the sample's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dkb_common.protocols.mavlink import (
    MAV_SENSOR_ROTATION_NONE,
    MAV_SENSOR_ROTATION_PITCH_90,
    MAV_SENSOR_ROTATION_PITCH_180,
    MAV_SENSOR_ROTATION_PITCH_270,
    MAV_SENSOR_ROTATION_YAW_315,
    DistanceSample,
)
from dkb_common.wire.messages import RangeScan
from dkb_common.wire.topology import chunk_error

F64 = npt.NDArray[np.float64]


def _rot_y(theta: float) -> F64:
    c, s = math.cos(theta), math.sin(theta)
    return _frozen(np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]))


def _frozen(a: F64) -> F64:
    a.setflags(write=False)
    return a


# the mountings, made once: every sample of a sensor shares its (read-only) rotation
_LEVEL = _frozen(np.eye(3))
_UP = _rot_y(-math.pi / 2.0)  # x -> +z
_DOWN = _rot_y(math.pi / 2.0)  # x -> -z


def sonar_geometry(orientation: int) -> tuple[float, F64] | None:
    """MAV_SENSOR_ORIENTATION -> (azimuth in the body FLU plane, sensor -> body rotation).

    The ray is rotation @ (cos az, sin az, 0). Yaw orientations turn clockwise (FRD), so
    ROTATION_YAW_90 (right) is -pi/2 and ROTATION_YAW_180 is pi. None: no defined direction.
    The rotation is read-only.
    """
    if MAV_SENSOR_ROTATION_NONE <= orientation <= MAV_SENSOR_ROTATION_YAW_315:
        az = -orientation * math.pi / 4.0
        return (az + 2.0 * math.pi if az <= -math.pi else az), _LEVEL
    if orientation == MAV_SENSOR_ROTATION_PITCH_180:
        return math.pi, _LEVEL
    if orientation == MAV_SENSOR_ROTATION_PITCH_90:
        return 0.0, _UP
    if orientation == MAV_SENSOR_ROTATION_PITCH_270:
        return 0.0, _DOWN
    return None


@dataclass(frozen=True, kw_only=True)
class SonarConfig:
    """One DISTANCE_SENSOR published as a one-ray RangeScan on scan/<sensor_id>."""

    sensor_id: str  # key chunk of the scan topic
    mavlink_id: int = 0  # DISTANCE_SENSOR.id
    orientation: int | None = None  # MAV_SENSOR_ORIENTATION to match; None: any
    mount_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # body FLU
    # half the beam width; None: from DISTANCE_SENSOR.horizontal_fov (many autopilots send 0)
    coverage_rad: float | None = None

    def __post_init__(self) -> None:
        if self.coverage_rad is not None and not (0.0 < self.coverage_rad < math.pi / 2):
            raise ValueError(f"coverage_rad: {self.coverage_rad} not in (0, pi/2)")
        err = chunk_error(self.sensor_id)
        if err is not None:
            raise ValueError(f"sensor_id: {err}")
        if not 0 <= self.mavlink_id <= 255:
            raise ValueError(f"mavlink_id: {self.mavlink_id} not in [0, 255]")
        if self.orientation is not None and sonar_geometry(self.orientation) is None:
            raise ValueError(f"orientation: {self.orientation} has no supported ray direction")
        if len(self.mount_offset_m) != 3 or not all(
                math.isfinite(v) and abs(v) <= 100.0 for v in self.mount_offset_m):
            raise ValueError(f"mount_offset_m: expected 3 finite numbers within 100 m, got "
                             f"{list(self.mount_offset_m)!r}")


def find_sonar(sonars: tuple[SonarConfig, ...], sample: DistanceSample) -> SonarConfig | None:
    """The configured sonar a DISTANCE_SENSOR sample belongs to, if any."""
    for s in sonars:
        if s.mavlink_id == sample.sensor_id and s.orientation in (None, sample.orientation):
            return s
    return None


def sonar_scan(
    sonar: SonarConfig, sample: DistanceSample, *, source: str, seq: int
) -> RangeScan | None:
    """A DISTANCE_SENSOR sample as a one-ray RangeScan (no echo: inf; below min: NaN).

    Stamped with the receive time (the executor's clock); None for an unsupported orientation.
    """
    geometry = sonar_geometry(sample.orientation)
    if geometry is None or not sample.max_distance_m > 0.0:
        return None
    azimuth, rotation = geometry
    r = sample.range_m
    hfov = min(max(sample.horizontal_fov_rad, 0.0), 2.0 * math.pi)
    if sonar.coverage_rad is not None:
        hfov = 2.0 * sonar.coverage_rad
    if not 0.0 < hfov / 2.0 < math.pi / 2:
        return None  # no usable beam width: configure coverage_rad
    return RangeScan(
        source=source,
        seq=seq,
        stamp_ns=sample.recv_ns,
        sensor_id=sonar.sensor_id,
        angle_min_rad=azimuth,
        angle_increment_rad=hfov if hfov > 0.0 else 1.0,  # one ray: any non-zero step
        ranges_m=np.array([math.nan if r is None else r], dtype=np.float32),
        range_max_m=sample.max_distance_m,
        coverage_rad=hfov / 2.0,
        mount_offset_m=np.array(sonar.mount_offset_m, dtype=np.float64),
        mount_rotation=rotation,
    )
