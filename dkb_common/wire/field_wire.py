"""Range fields on the wire: field segments <-> Boundary segments, scans -> fields, parameters.

- `segment_to_wire` / `segment_from_wire` convert one `dkb_common.core.field.Segment` to and from
  `PlanarSegment`, `GridSegment` or `RaySegment`; `field_to_wire` / `field_from_wire` do a
  whole `RangeField`. The sensor structure, the mounting (rotation, offset; also a latency
  compensated one from `RangeField.transformed`) and the coverage travel unchanged, so the
  decoded field has the same strict-mode constraints and observes the same bearings.
- A single-beam ranger (a planar segment of one ray with angle increment 0) travels as a
  one-ray `PlanarSegment` whose increment is its beam width (2 coverage_rad), because the wire
  refuses a zero increment; a one-ray planar segment is decoded as a single beam.
- Ranges travel as float32 with every invalid reading (NaN, -inf, zero, negative) as NaN and
  +inf as "no return"; a field built from float32 ranges (every RangeScan) is exact.
- `field_from_scan(RangeScan)` is the field of one sensor's scan (a one-ray scan is a
  single-beam ranger); `params_to_wire` / `params_from_wire` carry the DKB parameters of the
  boundary service in `Boundary.params` (k1 and k2 stay with the joystick; a parameter that
  is None, `unobserved_up_m_s` by default, is left out);
  `motion_compensation` is the transform that latency compensation hands to
  `RangeField.transformed`.

Errors are ValueError naming the segment and field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

from dkb_common.core.field import RangeField, Segment
from dkb_common.core.params import MODES, UNOBSERVED_POLICIES, DKBParams
from dkb_common.wire.messages import FieldSegment, GridSegment, PlanarSegment, RangeScan, RaySegment

FloatArray = npt.NDArray[np.float64]

#: Keys of Boundary.params, with the DKBParams field each one sets.
PARAM_FIELDS: dict[str, str] = {
    "v_max_m_s": "v_max",
    "d_sf_m": "d_sf",
    "d_th_m": "d_th",
    "mode": "mode",
    "unobserved": "unobserved",
    "unobserved_speed_m_s": "unobserved_speed_m_s",
    "minima_window_rad": "minima_window_rad",
    "unobserved_margin_rad": "unobserved_margin_rad",
    "unobserved_up_m_s": "unobserved_up_m_s",
}
#: Keys that may be left out: the parameter is then None (absent: the policy's limit).
OPTIONAL_PARAMS: frozenset[str] = frozenset({"unobserved_up_m_s"})
_STR_PARAMS = {"mode": MODES, "unobserved": UNOBSERVED_POLICIES}


# --------------------------------------------------------------------------- ranges


def _wire_ranges(ranges: FloatArray) -> npt.NDArray[np.float32]:
    """float32 ranges with every invalid reading as NaN (+inf kept: no return)."""
    r = np.asarray(ranges, dtype=np.float64)
    return np.where(r > 0.0, r, np.nan).astype("<f4")


def _check_coverage(value: float, where: str) -> float:
    c = float(value)
    if not (0.0 < c < math.pi / 2):
        raise ValueError(f"{where}.coverage_rad: must be in (0, pi/2), got {value!r}")
    return c


# --------------------------------------------------------------------------- segments


def segment_to_wire(seg: Segment) -> FieldSegment:
    """The wire form of one field segment (its mounting and coverage included)."""
    rot, off, cov = seg.rotation, seg.offset, float(seg.coverage_rad)
    if seg.kind == "planar" and (seg.angle_increment_rad != 0.0 or seg.size == 1):
        inc = seg.angle_increment_rad if seg.angle_increment_rad != 0.0 else 2.0 * cov
        return PlanarSegment(
            rotation_body_sensor=rot,
            offset_body_m=off,
            coverage_rad=cov,
            angle_min_rad=float(seg.angle_min_rad),
            angle_increment_rad=float(inc),
            ranges_m=_wire_ranges(seg.ranges),
        )
    if seg.kind == "grid":
        return GridSegment(
            rotation_body_sensor=rot,
            offset_body_m=off,
            coverage_rad=cov,
            azimuth_min_rad=float(seg.angle_min_rad),
            azimuth_increment_rad=float(seg.angle_increment_rad),
            elevation_min_rad=float(seg.elevation_min_rad),
            elevation_increment_rad=float(seg.elevation_increment_rad),
            ranges_m=_wire_ranges(seg.ranges),
        )
    # loose rays (and a planar segment of several rays all on one bearing)
    return RaySegment(
        rotation_body_sensor=rot,
        offset_body_m=off,
        coverage_rad=cov,
        directions=seg.sensor_dirs.astype("<f4"),
        ranges_m=_wire_ranges(seg.ranges.reshape(-1)),
    )


def segment_from_wire(msg: FieldSegment, where: str = "segment") -> Segment:
    """The field segment of a wire segment; ValueError naming `where` and the field."""
    rot = np.asarray(msg.rotation_body_sensor, dtype=np.float64)
    off = np.asarray(msg.offset_body_m, dtype=np.float64)
    cov = _check_coverage(msg.coverage_rad, where)
    ranges = np.asarray(msg.ranges_m, dtype=np.float64)
    try:
        if isinstance(msg, PlanarSegment):
            single = ranges.size == 1
            f = RangeField.from_planar_scan(
                ranges,
                angle_min=msg.angle_min_rad,
                angle_increment=0.0 if single else msg.angle_increment_rad,
                offset=off,
                rotation=rot,
                coverage_rad=cov,
                as_columns=False,  # the wire offset is already the one the segment used
            )
            return f.segments[0]
        if isinstance(msg, GridSegment):
            f = RangeField.from_grid(
                ranges,
                azimuth_min=msg.azimuth_min_rad,
                azimuth_increment=msg.azimuth_increment_rad,
                elevation_min=msg.elevation_min_rad,
                elevation_increment=msg.elevation_increment_rad,
                offset=off,
                rotation=rot,
                coverage_rad=cov,
            )
            return f.segments[0]
    except ValueError as e:
        raise ValueError(f"{where} ({msg.KIND}): {e}") from None
    d = np.asarray(msg.directions, dtype=np.float64)
    return Segment(
        kind="rays",
        ranges=ranges,
        sensor_dirs=d / np.linalg.norm(d, axis=1)[:, None],
        rotation=rot,
        offset=off,
        coverage_rad=cov,
    )


def field_to_wire(field: RangeField) -> tuple[FieldSegment, ...]:
    """Boundary.segments for a field: one wire segment per field segment, in order."""
    return tuple(segment_to_wire(s) for s in field.segments)


def field_from_wire(segments: Sequence[FieldSegment]) -> RangeField:
    """The RangeField of Boundary.segments; ValueError naming `segments[i]` if one is unusable."""
    return RangeField(
        segments=[segment_from_wire(s, f"segments[{i}]") for i, s in enumerate(segments)]
    )


# --------------------------------------------------------------------------- scans


def field_from_scan(scan: RangeScan) -> RangeField:
    """The field of one sensor's scan, with its mounting and coverage.

    A one-ray scan is a single-beam ranger (an ultrasonic sensor: its ray covers a cone of
    coverage_rad). Readings beyond range_max_m count as no return (+inf).
    """
    ranges = np.asarray(scan.ranges_m, dtype=np.float64)
    ranges = np.where(ranges > scan.range_max_m, np.inf, ranges)  # NaN stays NaN
    where = f"RangeScan({scan.sensor_id})"
    cov = _check_coverage(scan.coverage_rad, where)
    try:
        return RangeField.from_planar_scan(
            ranges,
            angle_min=scan.angle_min_rad,
            angle_increment=0.0 if ranges.size == 1 else scan.angle_increment_rad,
            offset=scan.mount_offset_m,
            rotation=scan.mount_rotation,
            coverage_rad=cov,
        )
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


# --------------------------------------------------------------------------- parameters


def params_to_wire(params: DKBParams) -> dict[str, float | str]:
    """Boundary.params: the DKB parameters of the boundary (not k1, k2); None is left out."""
    out: dict[str, float | str] = {}
    for key, name in PARAM_FIELDS.items():
        value = getattr(params, name)
        if value is None:
            continue
        out[key] = value if isinstance(value, str) else float(value)
    return out


def params_from_wire(params: Mapping[str, float | str], *, k1: float, k2: float) -> DKBParams:
    """DKBParams from Boundary.params and the joystick's own k1, k2; ValueError naming the key."""
    missing = [k for k in PARAM_FIELDS if k not in params and k not in OPTIONAL_PARAMS]
    if missing:
        raise ValueError(f"params.{missing[0]}: missing")
    extra = sorted(k for k in params if k not in PARAM_FIELDS)
    if extra:
        raise ValueError(f"params.{extra[0]}: unexpected key")
    kwargs: dict[str, float | str] = {}
    for key, name in PARAM_FIELDS.items():
        if key not in params:
            continue  # optional: the field's default, None
        value = params[key]
        if key in _STR_PARAMS:
            if not isinstance(value, str) or value not in _STR_PARAMS[key]:
                raise ValueError(f"params.{key}: {value!r} not one of {_STR_PARAMS[key]}")
        elif isinstance(value, str):
            raise ValueError(f"params.{key}: expected a number, got str")
        kwargs[name] = value
    try:
        return DKBParams(k1=k1, k2=k2, **kwargs)  # type: ignore[arg-type]
    except ValueError as e:
        raise ValueError(f"params: {e}") from None


# --------------------------------------------------------------------------- compensation


def rot_z(angle_rad: float) -> FloatArray:
    """Rotation by angle_rad about +z (counter-clockwise seen from above)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def motion_compensation(
    velocity_body_m_s: npt.ArrayLike, yaw_rate_rad_s: float, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """(rotation, offset) for RangeField.transformed after dt_s of constant body motion.

    The vehicle flies at body velocity v while turning at yaw rate w; after T = dt_s it has
    moved by dx = integral_0^T Rz(w t) v dt (in the body frame at the start) and turned by
    R = Rz(w T). Points of the old body frame are then seen at R^T p - R^T dx.
    """
    v = np.asarray(velocity_body_m_s, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"velocity_body_m_s: expected a finite 3-vector, got {v!r}")
    w, t = float(yaw_rate_rad_s), float(dt_s)
    if not (math.isfinite(w) and math.isfinite(t)) or t < 0.0:
        raise ValueError(f"yaw_rate_rad_s, dt_s: must be finite with dt_s >= 0, got {w}, {t}")
    a = w * t
    if abs(a) < 1e-6:  # series of sin(a)/w and (1 - cos(a))/w
        s_w, c_w = t, a * t / 2.0
    else:
        s_w, c_w = math.sin(a) / w, (1.0 - math.cos(a)) / w
    dx = np.array([s_w * v[0] - c_w * v[1], c_w * v[0] + s_w * v[1], t * v[2]])
    rt = rot_z(-a)
    return rt, -(rt @ dx)
