"""World geometry: ray casting, clearances, the file format and the shipped worlds."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dkb_common.sim.world import (
    Box,
    Cylinder,
    World,
    WorldError,
    load_world,
    random_clutter,
    room_walls,
    with_obstacles,
)

WALL = World(name="w", boxes=(Box((3.0, -5.0, 0.0), (3.2, 5.0, 3.0), name="wall"),))
CUBE = World(name="c", boxes=(Box((1.0, 1.0, 1.0), (2.0, 2.0, 2.0)),))


def unit(a_deg: float) -> list[float]:
    a = math.radians(a_deg)
    return [math.cos(a), math.sin(a), 0.0]


def march(world: World, o: np.ndarray, d: np.ndarray, max_range: float) -> float:
    """Independent reference: sphere tracing with the exact clearance."""
    d = d / np.linalg.norm(d)
    t = 0.0
    for _ in range(20_000):
        c = world.clearance(o + t * d)
        if c < 1e-9:
            return t
        t += c
        if t > max_range:
            return math.inf
    return t


def test_wall_ranges_match_cosine_law() -> None:
    """A flat wall 3 m ahead is at 3/cos(angle) along each in-plane ray."""
    angles = np.linspace(-80, 80, 33)
    d = np.array([unit(a) for a in angles])
    r = WALL.raycast([0.0, 0.0, 0.9], d, 100.0)
    expected = 3.0 / np.cos(np.radians(angles))
    expected[np.abs(expected * np.sin(np.radians(angles))) > 5.0] = np.inf
    np.testing.assert_allclose(r, expected, rtol=0, atol=1e-7)


def test_rays_away_and_beyond_max_range_are_inf() -> None:
    """Rays pointing away, or whose hit is past max_range, return inf."""
    r = WALL.raycast([0.0, 0.0, 0.9], [[-1, 0, 0], [0, 1, 0], [1, 0, 0]], 2.9)
    assert np.all(np.isinf(r))
    assert WALL.raycast([0.0, 0.0, 0.9], [[1, 0, 0]], 3.0)[0] == pytest.approx(3.0)


def test_box_faces_edges_corners_from_outside() -> None:
    """A cube is hit on a face, on an edge and exactly on a corner at the analytic range."""
    o = np.zeros(3)
    corner = np.array([1.0, 1.0, 1.0])
    r = CUBE.raycast(o, np.array([corner, [1.0, 1.0, 1.5], [1.5, 1.0, 1.5]]))
    np.testing.assert_allclose(r[0], math.sqrt(3), atol=1e-7)
    np.testing.assert_allclose(r[1], math.hypot(1.0, 1.0, 1.5), atol=1e-7)
    np.testing.assert_allclose(r[2], math.hypot(1.5, 1.0, 1.5), atol=1e-7)  # y face


def test_grazing_rays_along_a_face_hit_and_parallel_outside_miss() -> None:
    """Rays exactly in a face plane count as hits (closed box); just outside, they miss."""
    r = CUBE.raycast([0.0, 1.0, 1.5], [[1, 0, 0]])
    assert r[0] == pytest.approx(1.0)
    r = CUBE.raycast([0.0, 2.0, 2.0], [[1, 0, 0]])  # along an edge
    assert r[0] == pytest.approx(1.0)
    r = CUBE.raycast([0.0, 0.999, 1.5], [[1, 0, 0]])
    assert math.isinf(r[0])


def test_origin_inside_or_on_a_box_gives_zero() -> None:
    """A ray starting inside or on the surface of a box has range 0."""
    d = np.array([unit(a) for a in range(0, 360, 45)])
    assert np.all(CUBE.raycast([1.5, 1.5, 1.5], d) == 0.0)
    assert np.all(CUBE.raycast([1.0, 1.5, 1.5], d) == 0.0)


def test_room_from_inside_sees_every_wall() -> None:
    """From inside a room of walls, the four axis rays see the four walls."""
    w = World(name="room", bounds_min_m=(0, 0, 0), bounds_max_m=(4, 3, 2),
              boxes=room_walls((0, 0, 0), (4, 3, 2), which="all"))
    r = w.raycast([1.0, 1.0, 0.5], [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1],
                                    [0, 0, -1]])
    np.testing.assert_allclose(r, [3.0, 1.0, 2.0, 1.0, 1.5, 0.5], atol=1e-7)


def test_directions_need_not_be_unit_and_per_ray_origins() -> None:
    """Ranges are distances whatever the direction length; per-ray origins match one origin."""
    d = np.array([[2.0, 0.0, 0.0], [0.5, 0.5, 0.0]])
    r1 = WALL.raycast([0.0, 0.0, 1.0], d)
    np.testing.assert_allclose(r1, [3.0, 3.0 * math.sqrt(2)], atol=1e-7)
    r2 = WALL.raycast(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]), d)
    np.testing.assert_allclose(r1, r2)


def test_bad_raycast_input_is_rejected() -> None:
    """Zero, non-finite or wrongly shaped input raises ValueError."""
    with pytest.raises(ValueError, match="directions"):
        WALL.raycast([0, 0, 0], [[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="directions"):
        WALL.raycast([0, 0, 0], [[math.nan, 0.0, 0.0]])
    with pytest.raises(ValueError, match="origins"):
        WALL.raycast([0, 0], [[1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="max_range"):
        WALL.raycast([0, 0, 0], [[1.0, 0.0, 0.0]], 0.0)


def test_cylinder_side_cap_and_inside() -> None:
    """A pole is hit on its side at d - r, on its top cap from above, and 0 from inside."""
    w = World(name="p", cylinders=(Cylinder(center_xy_m=(2.0, 0.0), radius_m=0.5, z_min_m=0.0,
                                            z_max_m=2.0),))
    r = w.raycast([0.0, 0.0, 1.0], np.array([[1, 0, 0], [1, 0, 0.5], [0, 1, 0]], dtype=float))
    assert r[0] == pytest.approx(1.5)
    assert r[1] == pytest.approx(1.5 * math.hypot(1, 0.5))
    assert math.isinf(r[2])
    assert w.raycast([2.2, 0.0, 3.0], [[0, 0, -1]])[0] == pytest.approx(1.0)
    assert w.raycast([2.0, 0.2, 1.0], [[1, 0, 0]])[0] == 0.0
    assert w.clearance([0.0, 0.0, 1.0]) == pytest.approx(1.5)
    assert w.clearance([2.0, 0.0, 3.0]) == pytest.approx(1.0)
    np.testing.assert_allclose(w.nearest_point([0.0, 0.0, 1.0]), [1.5, 0.0, 1.0], atol=1e-12)


def test_clearance_is_exact_for_face_edge_corner_and_inside() -> None:
    """Clearance is the Euclidean distance to the nearest face, edge or corner; 0 inside."""
    assert CUBE.clearance([0.5, 1.5, 1.5]) == pytest.approx(0.5)
    assert CUBE.clearance([0.0, 0.0, 1.5]) == pytest.approx(math.sqrt(2))
    assert CUBE.clearance([0.0, 0.0, 0.0]) == pytest.approx(math.sqrt(3))
    assert CUBE.clearance([1.5, 1.5, 1.5]) == 0.0
    np.testing.assert_allclose(CUBE.nearest_point([0.0, 0.0, 1.5]), [1.0, 1.0, 1.5])
    p = np.array([3.0, -1.0, 2.5])
    q = CUBE.nearest_point(p)
    assert np.linalg.norm(p - q) == pytest.approx(CUBE.clearance(p))
    assert math.isinf(World(name="empty").clearance([0, 0, 0]))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_raycast_agrees_with_sphere_tracing_in_clutter(seed: int) -> None:
    """In random clutter, ray ranges match sphere tracing on the exact clearance."""
    rng = np.random.default_rng(seed)
    o = np.array([2.5, 2.5, 1.0])
    w = random_clutter(rng, 12, ((0, 0, 0), (5, 5, 2)), keep_clear=[o], clear_radius_m=0.3,
                       walls="all")
    d = rng.normal(size=(40, 3))
    r = w.raycast(o, d, 10.0)
    for i in range(len(d)):
        ref = march(w, o, d[i], 10.0)
        assert r[i] == pytest.approx(ref, abs=1e-6), (i, d[i])


def test_blocked_and_per_box_paths_agree() -> None:
    """The many-ray path gives the same ranges as the few-ray path."""
    rng = np.random.default_rng(3)
    o = np.array([2.5, 2.5, 1.0])
    w = random_clutter(rng, 20, ((0, 0, 0), (5, 5, 2)), keep_clear=[o], walls="sides")
    d = rng.normal(size=(20_000, 3))
    many = w.raycast(o, d, 8.0)
    few = np.concatenate([w.raycast(o, d[i : i + 100], 8.0) for i in range(0, len(d), 100)])
    np.testing.assert_allclose(many, few, atol=1e-9)
    per_ray = w.raycast(np.tile(o, (len(d), 1)), d, 8.0)
    np.testing.assert_allclose(many, per_ray, atol=1e-9)


def test_level_rays_skip_the_flat_axis_exactly() -> None:
    """Level rays (a laser's) from per-ray origins below, inside, on the faces of and above a
    box give, each height alone (the flat axis skipped), what all heights cast together (the
    full slab test) give, and what sphere tracing gives off the faces."""
    heights = [0.5, 1.0 - 1e-7, 1.0, 1.5, 2.0, 2.0 + 1e-7, 2.5]
    angles = np.linspace(-40.0, 40.0, 81)
    d = np.array([unit(a) for a in angles])
    for world in (CUBE, load_world("B_long")):
        alone, mixed_o = [], []
        for z in heights:
            o = np.column_stack([np.linspace(0.0, 0.01, len(d)), np.full(len(d), 1.5),
                                 np.full(len(d), z)])
            alone.append(world.raycast(o, d, 30.0))
            mixed_o.append(o)
            if world is CUBE and z in (0.5, 1.5, 2.5):
                ref = [march(world, o[i], d[i], 30.0) for i in range(0, len(d), 10)]
                np.testing.assert_allclose(alone[-1][::10], ref, atol=1e-6)
        together = world.raycast(np.concatenate(mixed_o), np.tile(d, (len(heights), 1)), 30.0)
        np.testing.assert_array_equal(np.concatenate(alone), together)
    assert np.isfinite(alone[3]).any()  # the room's walls are met at the laser's height


def test_beams_that_meet_the_floor_first_skip_far_boxes_exactly() -> None:
    """From one origin, boxes farther than every ray's floor or ceiling are skipped: the
    ranges (downward, upward, level and random beams) are those of the same rays cast from
    per-ray origins, where every box is tested."""
    world = load_world("B_long")
    rng = np.random.default_rng(5)
    beams = [np.array([[0.0, 0.0, -1.0]]) + rng.normal(0.0, 0.03, (17, 3)),
             np.array([[0.0, 0.0, 1.0]]) + rng.normal(0.0, 0.03, (17, 3)),
             np.array([unit(a) for a in range(0, 360, 10)]), rng.normal(size=(40, 3))]
    for o in (np.array(world.start_position_m, dtype=np.float64), np.array([1.45, 0.3, 0.2]),
              np.array([4.5, 4.5, 1.0])):
        for d in beams:
            for max_m in (0.5, 4.0, 12.0):
                one = world.raycast(o, d, max_m)
                per_ray = world.raycast(np.tile(o, (len(d), 1)), d, max_m)
                np.testing.assert_allclose(one, per_ray, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_per_ray_origins_agree_with_each_ray_alone(seed: int) -> None:
    """Rays from spread origins (a moving laser's: the side test keeps only the pairs that
    can meet) give each ray's range cast alone from its own origin."""
    rng = np.random.default_rng(seed)
    o = np.array([2.5, 2.5, 1.0])
    w = random_clutter(rng, 15, ((0, 0, 0), (5, 5, 2)), keep_clear=[o], clear_radius_m=0.4,
                       walls="all")
    d = rng.normal(size=(300, 3))
    d[::3, 2] = 0.0  # level rays among them
    origins = o + np.linspace(0.0, 0.05, len(d))[:, None] * rng.normal(size=3)
    together = w.raycast(origins, d, 8.0)
    alone = [w.raycast(origins[i], d[i : i + 1], 8.0)[0] for i in range(len(d))]
    np.testing.assert_allclose(together, alone, atol=1e-9)


def test_random_clutter_keeps_points_clear() -> None:
    """random_clutter leaves every keep_clear point at least clear_radius_m free."""
    pts = [(1.0, 1.0, 1.0), (4.0, 4.0, 1.0)]
    w = random_clutter(np.random.default_rng(0), 15, ((0, 0, 0), (5, 5, 2)), keep_clear=pts,
                       clear_radius_m=0.7)
    assert len(w.boxes) == 15
    assert all(w.clearance(p) >= 0.7 - 1e-12 for p in pts)


def test_with_obstacles_adds_boxes() -> None:
    """with_obstacles returns a world whose rays see the added obstacle."""
    w = with_obstacles(WALL, boxes=[Box((1.0, -0.5, 0.0), (1.5, 0.5, 2.0))])
    assert w.raycast([0.0, 0.0, 0.9], [[1, 0, 0]])[0] == pytest.approx(1.0)
    assert WALL.raycast([0.0, 0.0, 0.9], [[1, 0, 0]])[0] == pytest.approx(3.0)


# ---------------------------------------------------------------------- file format

GOOD = """
[world]
name = "t"
bounds_min_m = [0, 0, 0]
bounds_max_m = [4, 4, 2]
walls = "sides"

[start]
position_m = [1, 1, 1]

[[box]]
name = "b"
min_m = [2, 2, 0]
max_m = [3, 3, 2]

[[cylinder]]
name = "pole"
center_xy_m = [1, 3]
radius_m = 0.1
z_min_m = 0
z_max_m = 2

[[waypoint]]
position_m = [3.5, 1, 1]

[scenario]
d_sf_m = 0.5
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "w.toml"
    p.write_text(text)
    return p


def test_good_file_loads(tmp_path: Path) -> None:
    """A valid file loads with walls, boxes, cylinders, start, waypoints and hints."""
    w = load_world(write(tmp_path, GOOD))
    assert [b.name for b in w.boxes][-1] == "b" and len(w.boxes) == 5
    assert w.cylinders[0].name == "pole"
    assert w.waypoints[0].position_m == (3.5, 1.0, 1.0)
    assert w.scenario == {"d_sf_m": 0.5}


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("max_m = [3, 3, 2]", "max_m = [1, 3, 2]", r"box\[0\] \('b'\): min_m must be < max_m"),
        ("max_m = [3, 3, 2]", "max_m = [3, 3]", r"box\[0\].*max_m must be 3 numbers"),
        ("min_m = [2, 2, 0]", 'min_m = [2, 2, 0]\ncolour = "red"', r"box\[0\].*unknown key"),
        ("radius_m = 0.1", "radius_m = -0.1", r"cylinder\[0\].*radius_m"),
        ('walls = "sides"', 'walls = "some"', r"\[world\].*walls must be one of"),
        ("position_m = [1, 1, 1]", "position_m = [2.5, 2.5, 1]", r"\[start\].*inside an obstacle"),
        ("position_m = [3.5, 1, 1]", "position_m = [9, 1, 1]", r"waypoint\[0\].*outside"),
        ("[scenario]", "[scenery]", r"unknown table"),
        ('name = "pole"', 'name = "b"', r"cylinder\[0\].*duplicate name"),
        ("position_m = [1, 1, 1]", 'position_m = [1, 1, "x"]', r"\[start\].*3 numbers"),
        ("bounds_max_m = [4, 4, 2]", "bounds_max_m = [4, 4, nan]", r"\[world\].*finite"),
    ],
)
def test_file_errors_name_file_and_entry(tmp_path: Path, old: str, new: str, message: str) -> None:
    """Each kind of bad entry raises WorldError naming the file and the entry."""
    assert old in GOOD
    p = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(WorldError, match=message) as info:
        load_world(p)
    assert str(p) in str(info.value)


def test_missing_tables_and_bad_toml(tmp_path: Path) -> None:
    """Missing [world] or [start], broken TOML and missing files raise WorldError."""
    with pytest.raises(WorldError, match=r"\[world\]"):
        load_world(write(tmp_path, "[start]\nposition_m = [0, 0, 0]\n"))
    with pytest.raises(WorldError, match=r"\[start\]"):
        load_world(write(tmp_path, GOOD.replace("[start]\nposition_m = [1, 1, 1]\n", "")))
    with pytest.raises(WorldError, match="not valid TOML"):
        load_world(write(tmp_path, "[world\n"))
    with pytest.raises(WorldError, match="cannot read"):
        load_world(tmp_path / "absent.toml")
    assert isinstance(WorldError("x"), ValueError)


# ---------------------------------------------------------------------- shipped worlds


@pytest.mark.parametrize("name", ["A", "B", "wall"])
def test_shipped_worlds_load_with_free_start(name: str) -> None:
    """Each shipped world loads by name and its start is in free space."""
    w = load_world(name)
    assert w.name == name
    assert w.clearance(w.start_position_m) > 0.5


def test_wall_world_is_the_papers_setup() -> None:
    """wall: the wall is 3 m straight ahead of the start (lambda(0) = 3 m)."""
    w = load_world("wall")
    assert w.raycast(w.start_position_m, [[1, 0, 0]])[0] == pytest.approx(3.0)
    assert math.isinf(w.raycast(w.start_position_m, [[-1, 0, 0]], 50.0)[0])


def test_scenario_a_hover_distance_and_free_behind() -> None:
    """A: the wall is 1.5-2 m ahead at 0.9 m altitude and nothing is behind."""
    w = load_world("A")
    s = np.array(w.start_position_m)
    assert s[2] == pytest.approx(0.9)
    assert 1.5 <= w.raycast(s, [[1, 0, 0]])[0] <= 2.0
    d = np.array([unit(a) for a in np.linspace(100, 260, 50)])
    assert np.all(np.isinf(w.raycast(s, d, 20.0)))


def test_scenario_b_room_and_corridor_widths() -> None:
    """B: 4.8 x 4.8 x 1.8 m room; lanes 1.9 m and the passage past the crate 2.0 m wide."""
    w = load_world("B")
    assert w.bounds_min_m == (0.0, 0.0, 0.0) and w.bounds_max_m == (4.8, 4.8, 1.8)
    y = np.array([[0, 1, 0], [0, -1, 0]])
    x = np.array([[1, 0, 0], [-1, 0, 0]])
    for p in ([1.0, 0.95, 0.9], [2.0, 0.5, 0.9]):  # east lane
        assert w.raycast(p, y).sum() == pytest.approx(1.9)
    for p in ([1.0, 3.85, 0.9], [0.5, 4.5, 0.9]):  # west lane
        assert w.raycast(p, y).sum() == pytest.approx(1.9)
    for p in ([3.0, 2.4, 0.9], [3.5, 2.0, 0.9]):  # passage between inner_cap and crate_north
        assert w.raycast(p, x).sum() == pytest.approx(2.0)
    up_down = w.raycast([3.0, 2.4, 0.9], [[0, 0, 1], [0, 0, -1]])  # ceiling and floor
    np.testing.assert_allclose(up_down, [0.9, 0.9])


def test_scenario_b_course_is_in_free_space() -> None:
    """B: every waypoint and every straight leg between them keeps >= 0.7 m clearance (floor
    and ceiling included); one waypoint past the crate is at 0.7 m, the others at 0.9 m."""
    w = load_world("B")
    pts = [np.array(w.start_position_m)] + [np.array(p.position_m) for p in w.waypoints]
    assert len(w.waypoints) >= 5
    assert sorted(round(float(p[2]), 3) for p in pts)[:2] == [0.7, 0.9]
    low = [p for p in pts if p[2] < 0.85]
    assert len(low) == 1 and low[0][0] > 2.2 and 1.9 < low[0][1] < 2.9  # beside the crate
    for a, b in itertools.pairwise(pts):
        leg = a + np.linspace(0, 1, 200)[:, None] * (b - a)
        assert w.clearances(leg).min() >= 0.7 - 1e-9
    # The course goes through both lanes and the passage.
    ys = [p[1] for p in pts]
    assert min(ys) < 1.9 and max(ys) > 2.9 and any(1.9 < y < 2.9 and p[0] > 2.2
                                                   for y, p in zip(ys, pts, strict=True))


def floor_room(floor_z_m: float | None = None, ceiling_z_m: float | None = None) -> World:
    return World(name="r", bounds_min_m=(0, 0, 0), bounds_max_m=(4, 4, 1.8),
                 floor_z_m=floor_z_m, ceiling_z_m=ceiling_z_m)


def test_floor_and_ceiling_bound_rays_and_clearance() -> None:
    """A floor and a ceiling are planes: rays down and up end on them, clearance counts both
    (0.9 m to each at 0.9 m in a 1.8 m room), a point below the floor has clearance 0."""
    w = floor_room(floor_z_m=0.0, ceiling_z_m=1.8)
    d = np.array([[0, 0, -1], [0, 0, 1], [1, 0, -1], [1, 0, 0]], dtype=float)
    r = w.raycast([2.0, 2.0, 0.9], d)
    np.testing.assert_allclose(r[:3], [0.9, 0.9, 0.9 * math.sqrt(2)])
    assert math.isinf(r[3])  # level rays never meet the planes
    assert w.clearance([2.0, 2.0, 0.9]) == pytest.approx(0.9)
    assert w.clearance([2.0, 2.0, 0.7]) == pytest.approx(0.7)
    assert w.clearance([2.0, 2.0, 1.5]) == pytest.approx(0.3)
    assert w.clearance([2.0, 2.0, -0.1]) == 0.0
    assert w.raycast([2.0, 2.0, -0.1], [[1, 0, 0]])[0] == 0.0  # inside the floor
    np.testing.assert_allclose(w.nearest_point([1.0, 1.0, 0.4]), [1.0, 1.0, 0.0])
    per_ray = w.raycast(np.array([[1, 1, 0.5], [1, 1, 1.0]]), [[0, 0, -1], [0, 0, 1]])
    np.testing.assert_allclose(per_ray, [0.5, 0.8])
    assert w.raycast([2.0, 2.0, 0.9], [[0, 0, -1]], max_range_m=0.5)[0] == math.inf


def test_without_floor_clearance_ignores_the_ground() -> None:
    """No floor or ceiling: nothing below or above counts (the default of World)."""
    w = floor_room()
    assert math.isinf(w.clearance([2.0, 2.0, 0.1]))
    assert math.isinf(w.raycast([2.0, 2.0, 0.9], [[0, 0, -1]])[0])


def test_floor_and_ceiling_validate() -> None:
    """A ceiling at or below the floor, or a non-finite height, is an error naming it."""
    with pytest.raises(ValueError, match="floor_z_m must be < ceiling_z_m"):
        floor_room(floor_z_m=1.0, ceiling_z_m=1.0)
    with pytest.raises(ValueError, match="ceiling_z_m"):
        floor_room(ceiling_z_m=math.inf)


@pytest.mark.parametrize(
    ("line", "message"),
    [("floor = 1", r"\[world\].*floor must be true or false"),
     ('walls = "all"\nfloor = true', r"\[world\].*walls = \"all\" already has a floor")],
)
def test_floor_keys_in_files(tmp_path: Path, line: str, message: str) -> None:
    """`floor` and `ceiling` are booleans, and not given twice with walls = "all"."""
    path = tmp_path / "w.toml"
    path.write_text('[world]\nname = "w"\nbounds_min_m = [0, 0, 0]\nbounds_max_m = [4, 4, 2]\n'
                    f'{line}\n[start]\nposition_m = [2, 2, 1]\n')
    with pytest.raises(WorldError, match=message):
        load_world(path)


def test_shipped_worlds_have_a_floor() -> None:
    """A and B count the floor, B also its ceiling; wall (the paper's plane) has neither."""
    assert (load_world("A").floor_z_m, load_world("A").ceiling_z_m) == (0.0, None)
    assert (load_world("B").floor_z_m, load_world("B").ceiling_z_m) == (0.0, 1.8)
    assert (load_world("wall").floor_z_m, load_world("wall").ceiling_z_m) == (None, None)
    b = load_world("B")
    assert b.clearance([3.45, 2.4, 0.9]) == pytest.approx(0.75)  # the crate, not the floor
    assert b.clearance([3.45, 2.4, 0.7]) == pytest.approx(0.7)  # the floor


def test_raycast_leaves_the_directions_as_given() -> None:
    """A single ray's direction (a (1, 3) array, whose transpose is contiguous) is not
    normalised in place: the same call twice gives the same range."""
    world = World(name="w", boxes=(Box((2.0, -1.0, 0.0), (3.0, 1.0, 2.0)),), floor_z_m=0.0)
    d = np.array([[1.0, 0.3, -0.2]])
    first = world.raycast((0.0, 0.0, 1.0), d, 10.0)
    assert d.tolist() == [[1.0, 0.3, -0.2]]
    assert np.array_equal(world.raycast((0.0, 0.0, 1.0), d, 10.0), first)
