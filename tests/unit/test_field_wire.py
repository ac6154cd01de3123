"""Range fields to and from Boundary segments, scans to fields, parameters, compensation."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from dkb_common import RangeField
from dkb_common.core.params import DKBParams
from dkb_common.wire.field_wire import (
    field_from_scan,
    field_from_wire,
    field_to_wire,
    motion_compensation,
    params_from_wire,
    params_to_wire,
    rot_z,
    segment_from_wire,
)
from dkb_common.wire.messages import (
    Boundary,
    GridSegment,
    PlanarSegment,
    RangeScan,
    RaySegment,
    decode,
    encode,
)

FloatArray = npt.NDArray[np.float64]
PARAMS = DKBParams(k1=0.1, k2=0.1, v_max=0.5, d_sf=0.6, d_th=1.0)
WINDOW = math.radians(10.0)
ANGLE_MIN = math.radians(-135.0)
INC = math.radians(0.25)


def _f32(a: npt.ArrayLike) -> FloatArray:
    """Ranges as a RangeScan carries them (float32), widened again."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _wall_ranges(distance_m: float, n: int = 1081, normal_deg: float = 10.0) -> FloatArray:
    angles = ANGLE_MIN + INC * np.arange(n)
    c = np.cos(angles - math.radians(normal_deg))
    r = np.where(c > 1e-3, distance_m / np.where(c > 1e-3, c, 1.0), np.inf)
    r[r > 4.0] = np.inf
    r[100:110] = np.nan  # dropouts: unobserved rays
    r[200] = 0.0
    return _f32(r)


def _mount(yaw_deg: float = 5.0, pitch_deg: float = 2.0) -> FloatArray:
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    out: FloatArray = rot_z(y) @ ry
    return out


def _bearings(n: int = 600, seed: int = 3) -> FloatArray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[: n // 2, 2] *= 0.02  # many near the scan plane, where coverage is decided
    out: FloatArray = d / np.linalg.norm(d, axis=1)[:, None]
    return out


def _assert_same(a: RangeField, b: RangeField, *, exact: bool = True) -> None:
    """Same constraints and the same observed bearings."""
    ca = a.constraints(v_max=0.5, d_sf=0.6, d_th=1.0, window_rad=WINDOW)
    cb = b.constraints(v_max=0.5, d_sf=0.6, d_th=1.0, window_rad=WINDOW)
    assert ca.normals.shape == cb.normals.shape and ca.normals.shape[0] > 0
    tol = 0.0 if exact else 1e-6
    np.testing.assert_allclose(cb.normals, ca.normals, atol=tol, rtol=0)
    np.testing.assert_allclose(cb.bounds, ca.bounds, atol=tol, rtol=0)
    seen_a = [a.observes(e) for e in _bearings()]
    seen_b = [b.observes(e) for e in _bearings()]
    assert seen_a == seen_b
    assert 0 < sum(seen_a) < len(seen_a)
    np.testing.assert_array_equal(np.isnan(a.lambdas), np.isnan(b.lambdas))


def _via_message(field: RangeField) -> RangeField:
    """Field -> Boundary -> bytes -> Boundary -> field."""
    msg = Boundary(
        source="v1/boundary",
        seq=0,
        stamp_ns=1,
        segments=field_to_wire(field),
        params=params_to_wire(PARAMS),
        scan_stamps=(("laser", 1),),
        state_stamp_ns=0,
        compensation_s=0.0,
    )
    return field_from_wire(decode(encode(msg), Boundary).segments)


def _laser() -> RangeField:
    return RangeField.from_planar_scan(
        _wall_ranges(0.9),
        angle_min=ANGLE_MIN,
        angle_increment=INC,
        offset=(0.05, 0.0, 0.1),
        rotation=_mount(),
        coverage_rad=math.radians(4.0),
    )


def _sonar(r: float = 0.8) -> RangeField:
    return RangeField.from_planar_scan(
        _f32([r]), angle_min=math.pi, angle_increment=0.0, offset=(-0.1, 0.0, 0.0),
        coverage_rad=math.radians(15.0),
    )


def _grid() -> RangeField:
    el = np.radians(np.arange(-30.0, 31.0, 2.0))
    az = np.radians(np.arange(-180.0, 180.0, 2.0))
    # floor 0.7 m below and a wall 1.1 m ahead
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    dx = ce * np.cos(az)[None, :]
    with np.errstate(divide="ignore"):
        r_wall = np.where(dx > 1e-3, 1.1 / np.where(dx > 1e-3, dx, 1.0), np.inf)
        r_floor = np.where(se < -1e-3, 0.7 / np.where(se < -1e-3, -se, 1.0), np.inf)
    r = np.minimum(r_wall, np.broadcast_to(r_floor, r_wall.shape)).copy()
    r[r > 5.0] = np.inf
    r[3, 40:50] = np.nan
    return RangeField.from_grid(
        _f32(r), azimuth_min=float(az[0]), azimuth_increment=math.radians(2.0),
        elevation_min=float(el[0]), elevation_increment=math.radians(2.0),
        offset=(0.0, 0.0, 0.05), rotation=rot_z(0.3), coverage_rad=math.radians(3.0),
    )


def test_planar_round_trip_is_exact() -> None:
    """A mounted 1081-ray laser with dropouts: same constraints and coverage after the wire."""
    f = _laser()
    _assert_same(f, _via_message(f))


def test_single_beam_round_trip() -> None:
    """A single-beam ranger travels as a one-ray planar segment and comes back as one."""
    f = _sonar()
    (wire,) = field_to_wire(f)
    assert isinstance(wire, PlanarSegment) and wire.ranges_m.shape == (1,)
    assert wire.angle_increment_rad == pytest.approx(2 * math.radians(15.0))
    back = _via_message(f)
    assert back.segments[0].angle_increment_rad == 0.0
    _assert_same(f, back)
    assert back.observes(np.array([-1.0, 0.0, 0.0]))
    assert not back.observes(np.array([1.0, 0.0, 0.0]))


def test_grid_round_trip_is_exact() -> None:
    """A 3-D grid with a floor and a wall: same constraints and coverage after the wire."""
    f = _grid()
    (wire,) = field_to_wire(f)
    assert isinstance(wire, GridSegment) and wire.ranges_m.shape == f.segments[0].ranges.shape
    _assert_same(f, _via_message(f))


def test_rays_round_trip() -> None:
    """Loose rays travel as float32 directions: constraints agree within float32 precision."""
    rng = np.random.default_rng(5)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    r = _f32(rng.uniform(0.7, 3.0, size=300))
    f = RangeField(d, r, coverage_rad=math.radians(8.0))
    (wire,) = field_to_wire(f)
    assert isinstance(wire, RaySegment)
    _assert_same(f, _via_message(f), exact=False)


def test_fused_and_compensated_round_trip() -> None:
    """Laser plus sonar, moved by latency compensation: the transformed field survives the wire."""
    f = RangeField.fuse([_laser(), _sonar()])
    rot, off = motion_compensation((0.3, 0.1, 0.0), 0.4, 0.08)
    moved = f.transformed(rot, off)
    wire = field_to_wire(moved)
    assert [w.KIND for w in wire] == ["planar", "planar"]
    # the laser's offset out of its scan plane is dropped: its returns are columns (as_columns)
    o, n = np.array([0.05, 0.0, 0.1]), _mount()[:, 2]
    np.testing.assert_allclose(wire[0].offset_body_m, rot @ (o - (o @ n) * n) + off)
    back = _via_message(moved)
    _assert_same(moved, back)
    # flying forward brought the wall ahead closer and the obstacle behind farther
    def lam(field: RangeField, i: int, bearing: tuple[float, float, float]) -> float:
        return RangeField(segments=[field.segments[i]]).lambda_along(np.array(bearing))

    assert lam(back, 0, (1.0, 0.0, 0.0)) < lam(f, 0, (1.0, 0.0, 0.0))
    assert lam(back, 1, (-1.0, 0.0, 0.0)) > lam(f, 1, (-1.0, 0.0, 0.0))


def test_invalid_readings_travel_as_nan() -> None:
    """Zero and negative ranges become NaN on the wire (the codec refuses negatives)."""
    f = RangeField.from_planar_scan(
        np.array([1.0, 0.0, -2.0, np.inf, -np.inf]), angle_min=0.0, angle_increment=0.1
    )
    (wire,) = field_to_wire(f)
    assert np.isnan(wire.ranges_m[1:3]).all() and np.isnan(wire.ranges_m[4])
    assert wire.ranges_m[3] == np.inf and wire.ranges_m[0] == 1.0


def _planar_wire(**kw: object) -> PlanarSegment:
    args: dict[str, object] = {
        "rotation_body_sensor": np.eye(3),
        "offset_body_m": np.zeros(3),
        "coverage_rad": 0.1,
        "angle_min_rad": 0.0,
        "angle_increment_rad": 0.1,
        "ranges_m": np.ones(4, dtype=np.float32),
    }
    args.update(kw)
    return PlanarSegment(**args)  # type: ignore[arg-type]


def test_unusable_segments_name_the_segment() -> None:
    """Coverage beyond pi/2 or a negative grid increment is refused, naming segments[i]."""
    with pytest.raises(ValueError, match=r"segments\[1\]\.coverage_rad"):
        field_from_wire([_planar_wire(), _planar_wire(coverage_rad=2.0)])
    grid = GridSegment(
        rotation_body_sensor=np.eye(3), offset_body_m=np.zeros(3), coverage_rad=0.1,
        azimuth_min_rad=0.0, azimuth_increment_rad=-0.1, elevation_min_rad=0.0,
        elevation_increment_rad=0.1, ranges_m=np.ones((2, 3), dtype=np.float32),
    )
    with pytest.raises(ValueError, match=r"segments\[0\] \(grid\).*increment"):
        field_from_wire([grid])


def test_negative_planar_increment_is_reversed() -> None:
    """A scan going clockwise decodes to the same rays going counter-clockwise."""
    seg = segment_from_wire(
        _planar_wire(angle_min_rad=0.3, angle_increment_rad=-0.1,
                     ranges_m=np.array([1, 2, 3, 4], dtype=np.float32))
    )
    assert seg.angle_increment_rad == pytest.approx(0.1)
    assert seg.angle_min_rad == pytest.approx(0.0)
    np.testing.assert_array_equal(seg.ranges, [4, 3, 2, 1])


def _scan(ranges: list[float], **kw: object) -> RangeScan:
    args: dict[str, object] = {
        "source": "v1/sensors",
        "seq": 0,
        "stamp_ns": 10,
        "sensor_id": "laser",
        "angle_min_rad": -0.1,
        "angle_increment_rad": 0.1,
        "ranges_m": np.array(ranges, dtype=np.float32),
        "range_max_m": 4.0,
        "coverage_rad": math.radians(5.0),
        "mount_offset_m": np.array([0.05, 0.0, 0.1]),
        "mount_rotation": np.eye(3),
    }
    args.update(kw)
    return RangeScan(**args)  # type: ignore[arg-type]


def test_field_from_scan() -> None:
    """A scan's field has its mounting; readings beyond range_max count as no return."""
    f = field_from_scan(_scan([1.0, 5.0, float("nan")]))
    seg = f.segments[0]
    assert seg.kind == "planar" and seg.angle_increment_rad == pytest.approx(0.1)
    np.testing.assert_allclose(seg.offset, [0.05, 0.0, 0.0])  # in the scan plane (as_columns)
    assert seg.ranges[1] == np.inf and np.isnan(seg.ranges[2])
    d = np.array([math.cos(seg.angle_min_rad), math.sin(seg.angle_min_rad), 0.0])
    assert f.lambdas[0] == pytest.approx(float(np.linalg.norm([0.05, 0.0, 0.0] + 1.0 * d)))


def test_one_ray_scan_is_single_beam() -> None:
    """A one-ray scan (a sonar) is a single-beam ranger covering a cone of coverage_rad."""
    yaw180 = rot_z(math.pi)
    f = field_from_scan(
        _scan([0.9], sensor_id="sonar", angle_min_rad=0.0, coverage_rad=math.radians(15.0),
              mount_rotation=yaw180, mount_offset_m=np.zeros(3))
    )
    assert f.segments[0].angle_increment_rad == 0.0
    assert f.observes(np.array([-1.0, 0.0, 0.0]))
    assert f.observes(np.array([-math.cos(0.2), math.sin(0.2), 0.0]))
    assert not f.observes(np.array([-math.cos(0.3), math.sin(0.3), 0.0]))
    assert f.lambda_along(np.array([-1.0, 0.0, 0.0])) == pytest.approx(0.9)


def test_scan_with_too_wide_coverage() -> None:
    """A scan whose coverage is not below pi/2 is refused, naming the sensor."""
    with pytest.raises(ValueError, match=r"RangeScan\(laser\)\.coverage_rad"):
        field_from_scan(_scan([1.0], coverage_rad=2.0))


def test_params_round_trip_and_errors() -> None:
    """Boundary.params carries every DKB parameter but k1, k2; bad maps name the key."""
    p = DKBParams(k1=0.2, k2=0.3, v_max=0.7, d_sf=0.5, d_th=1.2, mode="paper",
                  unobserved="capped", unobserved_speed_m_s=0.2, minima_window_rad=0.3)
    wire = params_to_wire(p)
    assert "k1" not in wire and wire["d_sf_m"] == 0.5
    assert params_from_wire(wire, k1=0.2, k2=0.3) == p
    with pytest.raises(ValueError, match=r"params\.d_th_m: missing"):
        params_from_wire({k: v for k, v in wire.items() if k != "d_th_m"}, k1=1, k2=1)
    with pytest.raises(ValueError, match=r"params\.mode"):
        params_from_wire({**wire, "mode": "loose"}, k1=1, k2=1)
    with pytest.raises(ValueError, match=r"params\.v_max_m_s: expected a number"):
        params_from_wire({**wire, "v_max_m_s": "fast"}, k1=1, k2=1)
    with pytest.raises(ValueError, match=r"params\.bogus: unexpected"):
        params_from_wire({**wire, "bogus": 1.0}, k1=1, k2=1)
    with pytest.raises(ValueError, match=r"params: DKBParams\.d_sf"):
        params_from_wire({**wire, "d_sf_m": -1.0}, k1=1, k2=1)


def test_params_unobserved_keys_on_the_wire() -> None:
    """unobserved_margin_rad always travels; unobserved_up_m_s only when set (absent: None)."""
    base = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.6, d_th=1.0)
    wire = params_to_wire(base)
    assert wire["unobserved_margin_rad"] == pytest.approx(math.radians(10.0))
    assert "unobserved_up_m_s" not in wire
    assert params_from_wire(wire, k1=1.0, k2=1.0).unobserved_up_m_s is None
    capped = DKBParams(k1=1.0, k2=1.0, v_max=0.5, d_sf=0.6, d_th=1.0,
                       unobserved_margin_rad=0.2, unobserved_up_m_s=0.25)
    wire = params_to_wire(capped)
    assert wire["unobserved_up_m_s"] == 0.25 and wire["unobserved_margin_rad"] == 0.2
    assert params_from_wire(wire, k1=1.0, k2=1.0) == capped
    with pytest.raises(ValueError, match=r"params: DKBParams\.unobserved_up_m_s"):
        params_from_wire({**wire, "unobserved_up_m_s": 0.9}, k1=1, k2=1)
    with pytest.raises(ValueError, match=r"params\.unobserved_margin_rad: missing"):
        params_from_wire({k: v for k, v in wire.items() if k != "unobserved_margin_rad"},
                         k1=1, k2=1)


def test_motion_compensation_translation() -> None:
    """Flying at v for T moves a wall ahead closer by v T."""
    rot, off = motion_compensation((0.5, 0.0, 0.0), 0.0, 0.1)
    np.testing.assert_allclose(rot, np.eye(3))
    np.testing.assert_allclose(off, [-0.05, 0.0, 0.0])
    f = RangeField.from_planar_scan(np.array([1.0]), angle_min=0.0, angle_increment=0.0)
    assert f.transformed(rot, off).lambdas[0] == pytest.approx(0.95)


@pytest.mark.parametrize(("v", "w", "t"), [((0.4, -0.2, 0.1), 1.5, 0.3), ((0.3, 0, 0), 1e-9, 0.2)])
def test_motion_compensation_arc(v: tuple[float, float, float], w: float, t: float) -> None:
    """The offset and rotation match a numerically integrated turn at constant body velocity."""
    rot, off = motion_compensation(v, w, t)
    n = 20000
    dt = t / n
    p, yaw = np.zeros(3), 0.0
    for _ in range(n):  # midpoint rule
        p += rot_z(yaw + w * dt / 2) @ np.asarray(v) * dt
        yaw += w * dt
    np.testing.assert_allclose(rot, rot_z(yaw).T, atol=1e-9)
    np.testing.assert_allclose(off, -(rot_z(yaw).T @ p), atol=1e-9)


def test_motion_compensation_rejects_bad_input() -> None:
    """Non-finite velocity or a negative interval is refused."""
    with pytest.raises(ValueError, match="velocity_body_m_s"):
        motion_compensation((math.nan, 0, 0), 0.0, 0.1)
    with pytest.raises(ValueError, match="dt_s"):
        motion_compensation((0, 0, 0), 0.0, -0.1)
