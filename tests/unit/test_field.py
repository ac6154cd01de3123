"""Range fields: constructors, mounting, field of view, fusion, nearest returns, coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dkb_common import RangeField
from dkb_common.core.field import sliding_min

INC = math.radians(1.0)


def yaw(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                     [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    ("reading", "valid", "lam"),
    [(2.0, True, 2.0), (math.inf, True, math.inf), (math.nan, False, math.nan),
     (0.0, False, math.nan), (-1.0, False, math.nan), (-math.inf, False, math.nan)],
)
def test_reading_semantics(reading: float, valid: bool, lam: float) -> None:
    """inf = no return (valid, free); nan, zero, negative, -inf = invalid (unobserved)."""
    f = RangeField(np.array([[1.0, 0.0, 0.0]]), np.array([reading]))
    seg = f.segments[0]
    assert bool(seg.valid[0]) is valid
    assert (math.isnan(f.lambdas[0]) and math.isnan(lam)) or f.lambdas[0] == lam
    assert f.observes((1.0, 0.0, 0.0)) is valid


def test_mounting_rotation_backwards() -> None:
    """A scan from a sensor turned 180 degrees sees behind the vehicle."""
    f = RangeField.from_planar_scan([1.5], angle_min=0.0, angle_increment=0.0, rotation=yaw(180.0),
                                    coverage_rad=math.radians(15.0))
    assert np.allclose(f.directions[0], [-1.0, 0.0, 0.0])
    assert f.lambda_along(np.array([-1.0, 0.0, 0.0])) == pytest.approx(1.5)
    assert math.isnan(f.lambda_along(np.array([1.0, 0.0, 0.0])))


def test_mounting_offset_re_expresses_ranges_from_the_body_origin() -> None:
    """A sensor 0.2 m ahead of the centre: a return 1.0 m ahead of it is 1.2 m from the centre."""
    angles = np.radians([-10.0, 0.0, 10.0])
    r = np.array([1.0 / math.cos(angles[0]), 1.0, 1.0 / math.cos(angles[2])])
    f = RangeField.from_planar_scan(r, angle_min=-math.radians(10.0),
                                    angle_increment=math.radians(10.0), offset=[0.2, 0.0, 0.0])
    assert f.lambdas[1] == pytest.approx(1.2)
    pts = f.directions * f.lambdas[:, None]
    assert np.allclose(pts[:, 0], 1.2)  # all three returns on the wall x = 1.2
    assert np.allclose(pts[:, 1], [-math.tan(angles[2]), 0.0, math.tan(angles[2])])


def test_field_of_view_crops_the_scan() -> None:
    """fov keeps the rays inside [min, max] only."""
    f = RangeField.from_planar_scan(np.full(361, 2.0), angle_min=-math.pi, angle_increment=INC,
                                    fov=(-math.radians(90.0), math.radians(90.0)))
    assert len(f) == 181
    assert f.observes((1.0, 0.0, 0.0))
    assert not f.observes((-1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="field of view"):
        RangeField.from_planar_scan([1.0, 1.0], angle_min=0.0, angle_increment=INC, fov=(2.0, 3.0))


def test_negative_increment_is_normalised() -> None:
    """A scan given clockwise is the same field as counter-clockwise."""
    r = np.linspace(1.0, 2.0, 11)
    a = RangeField.from_planar_scan(r, angle_min=0.5, angle_increment=-0.1)
    b = RangeField.from_planar_scan(r[::-1], angle_min=-0.5, angle_increment=0.1)
    assert np.allclose(a.directions, b.directions)
    assert np.allclose(a.lambdas, b.lambdas)


def test_fusion_takes_the_nearest_where_sensors_overlap() -> None:
    """lambda along a bearing seen by two sensors is the smaller range."""
    a = RangeField(np.array([[1.0, 0.0, 0.0]]), np.array([2.0]))
    b = RangeField(np.array([[1.0, 0.0, 0.0]]), np.array([1.5]))
    f = RangeField.fuse([a, b])
    assert len(f) == 2
    assert f.lambda_along(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.5)


def test_grid_field_observes_and_finds_nearest() -> None:
    """A 3-D grid: the floor below gives one constraint straight down."""
    el = np.radians(np.arange(-60.0, 61.0, 2.0))
    az = np.radians(np.arange(0.0, 360.0, 2.0))
    floor = np.where(np.sin(el) < -1e-9, -1.0 / np.minimum(np.sin(el), -1e-9), np.inf)
    r = np.repeat(floor[:, None], az.size, axis=1)
    f = RangeField.from_grid(r, azimuth_min=0.0, azimuth_increment=math.radians(2.0),
                             elevation_min=math.radians(-60.0),
                             elevation_increment=math.radians(2.0))
    c = f.constraints(v_max=0.5, d_sf=0.6, d_th=1.0, window_rad=math.radians(10.0))
    # the nearest returns are the lowest row (-60 deg), one per window along the ring
    assert np.all(c.normals[:, 2] < -0.8)
    assert f.observes((1.0, 0.0, 0.0))
    assert not f.observes((0.0, 0.0, 1.0))


def test_transformed_moves_returns() -> None:
    """Compensating a forward motion of 0.3 m brings a wall 1 m ahead to 0.7 m."""
    f = RangeField.from_planar_scan(np.array([1.0]), angle_min=0.0, angle_increment=0.0)
    g = f.transformed(np.eye(3), [-0.3, 0.0, 0.0])
    assert g.lambdas[0] == pytest.approx(0.7)
    h = f.transformed(yaw(-90.0), [0.0, 0.0, 0.0])  # the vehicle turned left by 90 deg
    assert np.allclose(h.directions[0], [0.0, -1.0, 0.0])


@pytest.mark.parametrize("wrap", [False, True])
@pytest.mark.parametrize("w", [1, 4, 30])
def test_sliding_min_matches_naive(wrap: bool, w: int) -> None:
    """The doubling sliding minimum equals the obvious one."""
    rng = np.random.default_rng(w)
    a = rng.random((3, 50))
    got = sliding_min(a, w, wrap=wrap)
    for i in range(50):
        idx = np.arange(i - w, i + w + 1)
        idx = idx % 50 if wrap else idx[(idx >= 0) & (idx < 50)]
        assert np.allclose(got[:, i], a[:, idx].min(axis=1))


def test_quantised_wall_gives_one_constraint_at_the_middle() -> None:
    """A flat wall in millimetres is a plateau of equal ranges: its middle ray binds."""
    angles = math.radians(-135.0) + math.radians(0.25) * np.arange(1081)
    r = np.where(np.cos(angles) > 1e-6, 1.0 / np.maximum(np.cos(angles), 1e-9), np.inf)
    r = np.round(r, 3)
    r[r > 4.0] = np.inf
    f = RangeField.from_planar_scan(r, angle_min=float(angles[0]),
                                    angle_increment=math.radians(0.25))
    c = f.constraints(v_max=0.5, d_sf=0.8, d_th=1.5, window_rad=math.radians(10.0))
    assert len(c.rows) == 1
    assert abs(c.normals[0][1]) < math.sin(math.radians(0.3))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ranges": [], "angle_min": 0.0, "angle_increment": 0.1}, "empty"),
        ({"ranges": [1.0], "angle_min": math.nan, "angle_increment": 0.1}, "angle_min"),
        ({"ranges": [1.0], "angle_min": 0.0, "angle_increment": 0.1, "coverage_rad": 0.0},
         "coverage_rad"),
        ({"ranges": [1.0], "angle_min": 0.0, "angle_increment": 0.1, "rotation": np.ones((3, 3))},
         "rotation"),
        ({"ranges": [1.0], "angle_min": 0.0, "angle_increment": 0.1, "offset": [0.0, 1.0]},
         "offset"),
    ],
)
def test_bad_constructor_arguments(kwargs: dict[str, object], match: str) -> None:
    """Bad scan parameters raise ValueError naming what was wrong."""
    with pytest.raises(ValueError, match=match):
        RangeField.from_planar_scan(**kwargs)  # type: ignore[arg-type]


def test_bad_loose_rays() -> None:
    """Loose rays must be finite unit vectors with one range each."""
    with pytest.raises(ValueError, match="unit"):
        RangeField(np.array([[2.0, 0.0, 0.0]]), np.array([1.0]))
    with pytest.raises(ValueError, match="ranges"):
        RangeField(np.array([[1.0, 0.0, 0.0]]), np.array([1.0, 2.0]))


def test_laser_above_the_centre_gives_horizontal_constraints() -> None:
    """A laser 0.1 m above the centre: the wall's nearest return is level with the vehicle."""
    angles = np.radians(np.arange(-45.0, 45.25, 0.25))
    r = 1.0 / np.cos(angles)
    f = RangeField.from_planar_scan(r, angle_min=float(angles[0]),
                                    angle_increment=math.radians(0.25), offset=[0.05, 0.0, 0.1])
    c = f.constraints(v_max=0.5, d_sf=0.6, d_th=1.0, window_rad=math.radians(10.0))
    assert len(c.rows) == 1
    assert np.allclose(c.normals[0], [1.0, 0.0, 0.0], atol=1e-9)
    assert c.lambdas[0] == pytest.approx(1.05)
    points = RangeField.from_planar_scan(r, angle_min=float(angles[0]),
                                         angle_increment=math.radians(0.25),
                                         offset=[0.05, 0.0, 0.1], as_columns=False)
    tilted = points.constraints(v_max=0.5, d_sf=0.6, d_th=1.0, window_rad=math.radians(10.0))
    assert tilted.normals[0][2] == pytest.approx(0.1 / math.hypot(1.05, 0.1))


@pytest.mark.parametrize("wrap", [False, True])
@pytest.mark.parametrize("w", [1, 5, 8, 9, 30, 70])
def test_sliding_min_across_rows_matches_naive(wrap: bool, w: int) -> None:
    """Along axis 0 (shifted copies for short windows, doubling otherwise) and wider than the
    array, the sliding minimum equals the obvious one."""
    rng = np.random.default_rng(w)
    a = rng.random((40, 7))
    got = sliding_min(a, w, axis=0, wrap=wrap)
    for i in range(40):
        idx = np.arange(i - w, i + w + 1)
        idx = idx % 40 if wrap else idx[(idx >= 0) & (idx < 40)]
        assert np.array_equal(got[i], a[idx].min(axis=0))
    flat = sliding_min(a.T, w, wrap=wrap)
    assert np.array_equal(flat, got.T)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    ("rotation", "ok"),
    [
        (_rot_z(0.3), True),
        (np.diag([1.0, -1.0, -1.0]), True),  # upside down: a proper rotation
        (np.diag([1.0 + 5e-6, 1.0, 1.0]), True),  # within allclose's rtol on the diagonal
        (np.diag([1.0 + 1e-5, 1.0, 1.0]), False),
        (_rot_z(0.3) + np.array([[0.0, 1e-7, 0.0], [0.0] * 3, [0.0] * 3]), True),
        (_rot_z(0.3) + np.array([[0.0, 2e-6, 0.0], [0.0] * 3, [0.0] * 3]), False),
        (np.diag([1.0, 1.0, -1.0]), False),  # a reflection
        (np.array([[1.0, 0.0, 0.0], [0.0, math.nan, 0.0], [0.0, 0.0, 1.0]]), False),
        (np.full((3, 3), math.inf), False),
    ],
)
def test_mount_rotation_check_is_numpys_allclose_rule(rotation: np.ndarray, ok: bool) -> None:
    """The plain-float rotation check accepts what np.allclose(R R^T, I, atol=1e-6) with a
    non-negative determinant accepts, and nothing else (a reflection, a nan, an inf)."""
    with np.errstate(invalid="ignore"):
        want = bool(np.all(np.isfinite(rotation))
                    and np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
                    and np.linalg.det(rotation) >= 0)
    assert want is ok
    if ok:
        f = RangeField.from_planar_scan([1.0], angle_min=0.0, angle_increment=0.1,
                                        rotation=rotation)
        assert np.array_equal(f.segments[0].rotation, rotation)
    else:
        with pytest.raises(ValueError, match="rotation"):
            RangeField.from_planar_scan([1.0], angle_min=0.0, angle_increment=0.1,
                                        rotation=rotation)


def test_scans_of_one_geometry_share_their_read_only_ray_directions() -> None:
    """A sensor's scans share one (n, 3) array of ray directions, made once and read-only."""
    a = RangeField.from_planar_scan(np.full(1081, 2.0), angle_min=-2.356, angle_increment=0.0044)
    b = RangeField.from_planar_scan(np.full(1081, 3.0), angle_min=-2.356, angle_increment=0.0044)
    c = RangeField.from_planar_scan(np.full(1080, 3.0), angle_min=-2.356, angle_increment=0.0044)
    assert a.segments[0].sensor_dirs is b.segments[0].sensor_dirs
    assert c.segments[0].sensor_dirs is not a.segments[0].sensor_dirs
    assert not a.segments[0].sensor_dirs.flags.writeable
    angles = -2.356 + 0.0044 * np.arange(1081)
    assert np.array_equal(a.segments[0].sensor_dirs[:, 0], np.cos(angles))


@pytest.mark.parametrize(
    ("rotation", "coverage_rad"),
    [
        (np.eye(3), 0.2),
        (_rot_z(2.5), 0.05),  # a beam to one side
        (np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]), 0.05),  # straight down
        (np.array([[math.cos(0.1), 0.0, -math.sin(0.1)], [0.0, 1.0, 0.0],
                   [math.sin(0.1), 0.0, math.cos(0.1)]]), 0.2),  # tilted up by less than c
    ],
)
def test_a_single_beams_arcs_are_those_of_its_cone(rotation: np.ndarray,
                                                   coverage_rad: float) -> None:
    """A single-beam ranger's observed horizontal arc is its azimuth +- the half width its
    cone has at elevation 0 (none when the cone misses the horizontal plane)."""
    f = RangeField.from_planar_scan([1.5], angle_min=0.0, angle_increment=0.0,
                                    rotation=rotation, coverage_rad=coverage_rad)
    cov = f.coverage()
    d = rotation @ np.array([1.0, 0.0, 0.0])
    cos_el = math.hypot(d[0], d[1])
    if cos_el <= math.cos(coverage_rad):
        assert cov.arc_lo == ()
        return
    az, half = math.atan2(d[1], d[0]), math.acos(min(1.0, math.cos(coverage_rad) / cos_el))
    if az - half < 0.0 < az + half:  # the arc across azimuth 0 starts below 0
        want = (az - half, az + half)
    else:
        lo = (az - half) % (2 * math.pi)
        want = (lo, lo + 2 * half)
    got = (cov.arc_lo[0], cov.arc_hi[0])
    assert got == pytest.approx(want, abs=1e-12)
    # the bearing of the beam is observed, one just outside the arc is not
    assert f.observes(np.array([math.cos(az), math.sin(az), 0.0]))
    out = az + half + 1e-3
    assert not f.observes(np.array([math.cos(out), math.sin(out), 0.0]))


def _rotation(roll: float, pitch: float, yaw_rad: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw_rad), math.sin(yaw_rad))
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@pytest.mark.parametrize("reading", [0.8, 3.0, math.inf, math.nan, 0.0, -1.0])
@pytest.mark.parametrize(("offset", "rpy"), [
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((-0.2, 0.05, 0.0), (0.0, 0.0, math.pi)),  # a rear sonar
    ((0.0, 0.0, -0.1), (0.0, math.pi / 2, 0.0)),  # a downward rangefinder
    ((0.1, -0.3, 0.2), (0.3, -0.4, 1.1)),
])
def test_a_single_beam_is_the_general_segment_with_one_ray(
        reading: float, offset: tuple[float, float, float],
        rpy: tuple[float, float, float]) -> None:
    """A one-ray segment is computed on plain floats: the same valid flag, lambda, bearing
    and coverage as the numpy path gives the same ray in a segment of two."""
    rot, c = _rotation(*rpy), math.radians(15.0)
    one = RangeField.from_planar_scan([reading], angle_min=0.2, angle_increment=0.0,
                                      offset=offset, rotation=rot, coverage_rad=c,
                                      as_columns=False).segments[0]
    two = RangeField.from_planar_scan([reading, reading], angle_min=0.2, angle_increment=0.0,
                                      offset=offset, rotation=rot, coverage_rad=c,
                                      as_columns=False).segments[0]
    assert one.valid.tolist() == two.valid[:1].tolist()
    np.testing.assert_allclose(one.lambdas, two.lambdas[:1], rtol=1e-12, equal_nan=True)
    np.testing.assert_allclose(one.directions_at(np.array([0])), two.directions_at(np.array([0])),
                               rtol=1e-12, atol=1e-15)
    for az in np.linspace(-math.pi, math.pi, 73):
        for el in (-1.4, -0.5, 0.0, 0.5, 1.4):
            eta = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
            assert one.observes(eta) is two.observes(eta)
