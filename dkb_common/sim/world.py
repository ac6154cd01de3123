"""World geometry for simulation: boxes, vertical cylinders, a floor and a ceiling, fast ray
casting, clearances.

Frames and units: world frame NWU (x north, y west, z up), metres. Obstacles are closed
solids: a ray that starts inside or on an obstacle has range 0, a ray running exactly along a
face counts as a hit, and the clearance of a point inside an obstacle is 0. The floor and the
ceiling are unbounded horizontal planes, solid below the floor and above the ceiling. The file
format is described in docs/worlds.md.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

# Obstacles are inflated by this much for ray casting only, so that rays along a face hit and
# no 0 * inf products appear for origins exactly on a face plane.
_RAY_EPS_M = 1e-9
# Up to this many ray-box pairs (a rangefinder's beam), every axis of every pair at once.
_FUSED_MAX_PAIRS = 2_048
# Above this many ray-box pairs, one box at a time (cache-friendly) beats all boxes at once.
_DENSE_MAX_PAIRS = 40_000
_WALL_OPTIONS = ("none", "sides", "all")
SHIPPED_WORLDS = ("A", "B", "wall", "room", "lane", "B_long")


class WorldError(ValueError):
    """A world file or world definition is invalid; the message names the file and entry."""


def _vec3(value: object, what: str) -> Vec3:
    """Return a finite 3-vector as a tuple of floats, or raise ValueError naming `what`."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be 3 numbers, got {value!r}") from exc
    if arr.shape != (3,):
        raise ValueError(f"{what} must be 3 numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class Box:
    """Axis-aligned box from `min_m` to `max_m` (world frame, metres)."""

    min_m: Vec3
    max_m: Vec3
    _: KW_ONLY
    name: str = ""

    def __post_init__(self) -> None:
        lo = _vec3(self.min_m, "min_m")
        hi = _vec3(self.max_m, "max_m")
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"min_m must be < max_m on every axis, got {lo} and {hi}")
        object.__setattr__(self, "min_m", lo)
        object.__setattr__(self, "max_m", hi)


@dataclass(frozen=True, kw_only=True)
class Cylinder:
    """Vertical cylinder (a pole): axis through `center_xy_m`, from `z_min_m` to `z_max_m`."""

    center_xy_m: tuple[float, float]
    radius_m: float
    z_min_m: float
    z_max_m: float
    name: str = ""

    def __post_init__(self) -> None:
        c = np.asarray(self.center_xy_m, dtype=np.float64)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"center_xy_m must be 2 finite numbers, got {self.center_xy_m!r}")
        object.__setattr__(self, "center_xy_m", (float(c[0]), float(c[1])))
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"radius_m must be finite and > 0, got {self.radius_m!r}")
        if not (math.isfinite(self.z_min_m) and math.isfinite(self.z_max_m)):
            raise ValueError("z_min_m and z_max_m must be finite")
        if not self.z_min_m < self.z_max_m:
            raise ValueError(f"z_min_m must be < z_max_m, got {self.z_min_m} and {self.z_max_m}")


@dataclass(frozen=True, kw_only=True)
class Waypoint:
    """A point of the pilot's course; reached when within `tolerance_m` of `position_m`."""

    position_m: Vec3
    tolerance_m: float = 0.25

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _vec3(self.position_m, "position_m"))
        if not (math.isfinite(self.tolerance_m) and self.tolerance_m > 0):
            raise ValueError(f"tolerance_m must be finite and > 0, got {self.tolerance_m!r}")


@dataclass(frozen=True, kw_only=True, eq=False)
class Rays:
    """Ray directions checked and made unit once, to be cast from many origins (a beam at
    one heading, a laser's steps): `Rays.of(directions)`."""

    directions: FloatArray  # (N, 3) as given (the caller's array, not copied)
    unit: FloatArray  # (3, N) unit vectors, rows contiguous (which numpy loops like)
    inverse: FloatArray  # (3, N) 1 / unit (+-inf along an axis a ray does not move)
    down: FloatArray  # (N,) -unit[2]: each ray's speed downwards
    moving: tuple[bool, bool, bool]  # whether some ray moves along x, y, z

    @classmethod
    def of(cls, directions: ArrayLike) -> Rays:
        """Directions (N, 3), finite and non-zero, of any length."""
        d = np.asarray(directions, dtype=np.float64)
        if d.ndim == 1:
            d = d.reshape(1, -1)
        if d.ndim != 2 or d.shape[1] != 3:
            raise ValueError(f"directions must have shape (N, 3), got {d.shape}")
        dt = np.array(d.T, order="C")  # a copy, normalised in place
        x, y, z = dt
        norms = np.sqrt(x * x + y * y + z * z)
        if not (np.isfinite(norms) & (norms > 0)).all():
            raise ValueError("directions must be finite and non-zero")
        dt /= norms
        with np.errstate(divide="ignore"):
            inverse = 1.0 / dt
        moving = np.asarray(dt.any(axis=1)).tolist()
        dt.setflags(write=False)
        inverse.setflags(write=False)
        return cls(directions=d, unit=dt, inverse=inverse, down=-dt[2],
                   moving=(moving[0], moving[1], moving[2]))

    @property
    def n(self) -> int:
        return int(self.unit.shape[1])


ScenarioValue = str | float | int | bool


@dataclass(frozen=True, kw_only=True)
class World:
    """Static obstacles plus the start pose and course of a scenario.

    `replace(world, boxes=world.boxes + (extra,))` makes a world with more obstacles (e.g.
    other vehicles); the ray-casting arrays are rebuilt in __post_init__.
    """

    name: str
    description: str = ""
    bounds_min_m: Vec3 = (-10.0, -10.0, 0.0)
    bounds_max_m: Vec3 = (10.0, 10.0, 3.0)
    boxes: tuple[Box, ...] = ()
    cylinders: tuple[Cylinder, ...] = ()
    start_position_m: Vec3 = (0.0, 0.0, 0.9)
    start_yaw_rad: float = 0.0
    waypoints: tuple[Waypoint, ...] = ()
    scenario: Mapping[str, ScenarioValue] = field(default_factory=dict)
    floor_z_m: float | None = None  # solid below this height; None: no floor
    ceiling_z_m: float | None = None  # solid above this height; None: no ceiling
    _lo: FloatArray = field(init=False, repr=False, compare=False)
    _hi: FloatArray = field(init=False, repr=False, compare=False)
    _lo_ray: FloatArray = field(init=False, repr=False, compare=False)  # inflated by _RAY_EPS_M
    _hi_ray: FloatArray = field(init=False, repr=False, compare=False)
    _cyl: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lo = _vec3(self.bounds_min_m, "bounds_min_m")
        hi = _vec3(self.bounds_max_m, "bounds_max_m")
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError("bounds_min_m must be < bounds_max_m on every axis")
        object.__setattr__(self, "bounds_min_m", lo)
        object.__setattr__(self, "bounds_max_m", hi)
        object.__setattr__(self, "start_position_m", _vec3(self.start_position_m, "start"))
        if not math.isfinite(self.start_yaw_rad):
            raise ValueError("start_yaw_rad must be finite")
        for name in ("floor_z_m", "ceiling_z_m"):
            z = getattr(self, name)
            if z is not None and not math.isfinite(z):
                raise ValueError(f"{name} must be finite or None, got {z!r}")
        if (self.floor_z_m is not None and self.ceiling_z_m is not None
                and not self.floor_z_m < self.ceiling_z_m):
            raise ValueError(f"floor_z_m must be < ceiling_z_m, got {self.floor_z_m} and "
                             f"{self.ceiling_z_m}")
        object.__setattr__(self, "boxes", tuple(self.boxes))
        object.__setattr__(self, "cylinders", tuple(self.cylinders))
        object.__setattr__(self, "waypoints", tuple(self.waypoints))
        object.__setattr__(self, "scenario", dict(self.scenario))
        b_lo = np.array([b.min_m for b in self.boxes], dtype=np.float64).reshape(-1, 3)
        b_hi = np.array([b.max_m for b in self.boxes], dtype=np.float64).reshape(-1, 3)
        cyl = np.array(
            [(c.center_xy_m[0], c.center_xy_m[1], c.radius_m, c.z_min_m, c.z_max_m)
             for c in self.cylinders],
            dtype=np.float64,
        ).reshape(-1, 5)
        object.__setattr__(self, "_lo", b_lo)
        object.__setattr__(self, "_hi", b_hi)
        object.__setattr__(self, "_lo_ray", b_lo - _RAY_EPS_M)
        object.__setattr__(self, "_hi_ray", b_hi + _RAY_EPS_M)
        object.__setattr__(self, "_cyl", cyl)

    # ------------------------------------------------------------------ ray casting

    def raycast(
        self, origins: ArrayLike, directions: ArrayLike | Rays, max_range_m: float = math.inf
    ) -> FloatArray:
        """Range (m) along each direction to the first obstacle, inf if none within max_range_m.

        `origins` is one point (3,) for all rays or one per ray (N, 3); `directions` (N, 3) need
        not be unit vectors (or `Rays` made of them once for many casts). A ray starting inside
        or on an obstacle has range 0.
        """
        rays = directions if isinstance(directions, Rays) else Rays.of(directions)
        dt = rays.unit
        o = np.asarray(origins, dtype=np.float64)
        n = dt.shape[1]
        if o.shape not in ((3,), (n, 3)):
            raise ValueError(f"origins must have shape (3,) or ({n}, 3), got {o.shape}")
        if not np.isfinite(o).all():
            raise ValueError("origins must be finite")
        if not max_range_m > 0:
            raise ValueError(f"max_range_m must be > 0, got {max_range_m!r}")
        ot = o if o.ndim == 1 else np.ascontiguousarray(o.T)
        planes = None if self.floor_z_m is None and self.ceiling_z_m is None else (
            self._ray_planes(ot[2], rays))
        ranges = None
        if len(self.boxes):
            # a box farther from the origins than the range or every ray's floor or ceiling
            # cannot be met first (a downward beam in a room skips every wall)
            reach = max_range_m if planes is None else min(max_range_m, float(planes.max()))
            if o.ndim == 1:
                ranges = self._raycast_boxes_one_origin(o, rays, reach)
            else:
                ranges = self._raycast_boxes(ot, rays, reach)
        for row in self._cyl:
            t = _ray_cylinder(ot, dt, row)
            ranges = t if ranges is None else np.minimum(ranges, t, out=ranges)
        if planes is not None:
            ranges = planes if ranges is None else np.minimum(ranges, planes, out=ranges)
        if ranges is None:
            return np.full(n, np.inf)
        ranges[ranges > max_range_m] = np.inf
        return ranges

    def _ray_planes(self, oz: FloatArray | float, rays: Rays) -> FloatArray:
        """Distance along the rays from heights oz (one, or one per ray) to the floor or
        ceiling: 0 from on or beyond a plane, inf for a ray not heading to it."""
        planes = []  # (gap to the plane, > 0 on the free side; the rays' speed towards it)
        if self.floor_z_m is not None:
            planes.append((oz - self.floor_z_m, rays.down))
        if self.ceiling_z_m is not None:
            planes.append((self.ceiling_z_m - oz, rays.unit[2]))
        out = np.full(rays.n, np.inf)
        for gap, towards in planes:
            t = np.full(rays.n, np.inf)
            np.divide(gap, towards, out=t, where=towards > 0.0)
            np.copyto(t, 0.0, where=gap <= 0.0)
            np.minimum(out, t, out=out)
        return out

    def _raycast_boxes(self, ot: FloatArray, rays: Rays, max_range_m: float) -> FloatArray:
        """The boxes' ranges from one origin per ray ot (3, N): the slab test on the boxes
        within max_range_m of the origins' bounding box."""
        o_lo, o_hi = ot.min(axis=1), ot.max(axis=1)
        lo, hi = self._lo_ray, self._hi_ray
        gap = np.maximum(np.maximum(lo - o_hi, o_lo - hi), 0.0)
        keep = np.sqrt(np.einsum("ij,ij->i", gap, gap)) <= max_range_m
        return _slab_dense(ot, rays, lo[keep], hi[keep])

    def _raycast_boxes_one_origin(
        self, o: FloatArray, rays: Rays, max_range_m: float
    ) -> FloatArray:
        n = rays.n
        lo, hi = self._lo_ray, self._hi_ray
        gap = np.maximum(np.maximum(lo - o, o - hi), 0.0)
        dist2 = np.einsum("ij,ij->i", gap, gap)
        if not dist2.all():  # on or inside a box
            return np.zeros(n)
        keep = np.sqrt(dist2) <= max_range_m
        if not keep.any():
            return np.full(n, np.inf)
        lo, hi = lo[keep], hi[keep]
        if n * lo.shape[0] <= _FUSED_MAX_PAIRS:
            return _slab_fused(o, rays, lo, hi)
        if n * lo.shape[0] <= _DENSE_MAX_PAIRS:
            return _slab_dense(np.broadcast_to(o[:, None], rays.unit.shape), rays, lo, hi)
        return _slab_per_box(o, rays, lo, hi)

    # ------------------------------------------------------------------ distances

    def clearances(self, points: ArrayLike) -> FloatArray:
        """Distance (m) from each point (M, 3) to the nearest obstacle surface, 0 inside."""
        p = _points(points)
        best = np.full(p.shape[0], np.inf)
        if len(self.boxes):
            q = np.maximum(np.maximum(self._lo[None] - p[:, None], p[:, None] - self._hi[None]), 0)
            best = np.sqrt(np.einsum("mbk,mbk->mb", q, q)).min(axis=1)
        for row in self._cyl:
            cx, cy, r, z0, z1 = row
            dr = np.maximum(np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r, 0.0)
            dz = np.maximum(np.maximum(z0 - p[:, 2], p[:, 2] - z1), 0.0)
            np.minimum(best, np.hypot(dr, dz), out=best)
        if self.floor_z_m is not None:
            np.minimum(best, np.maximum(p[:, 2] - self.floor_z_m, 0.0), out=best)
        if self.ceiling_z_m is not None:
            np.minimum(best, np.maximum(self.ceiling_z_m - p[:, 2], 0.0), out=best)
        return best

    def clearance(self, point: ArrayLike) -> float:
        """Distance (m) from one point to the nearest obstacle surface (0 inside, inf if none)."""
        p = np.asarray(point, dtype=np.float64)
        if p.shape != (3,) or len(self._cyl) or not np.isfinite(p).all():
            return float(self.clearances(p.reshape(1, 3))[0])
        # clearances' arithmetic for the one point (a truth loop's, 100 times a second); the
        # planes in floats, picking as np.minimum / np.maximum do (of equals, the second)
        best = math.inf
        if len(self.boxes):
            q = np.maximum(np.maximum(self._lo - p, p - self._hi), 0)
            best = float(np.sqrt(np.einsum("ij,ij->i", q, q).min()))
        z = float(p[2])
        gaps = []  # to the floor and the ceiling, > 0 on the free side
        if self.floor_z_m is not None:
            gaps.append(z - self.floor_z_m)
        if self.ceiling_z_m is not None:
            gaps.append(self.ceiling_z_m - z)
        for gap in gaps:
            gap = gap if gap > 0.0 else 0.0
            best = best if best < gap else gap
        return best

    def nearest_point(self, point: ArrayLike) -> FloatArray:
        """The point of the nearest obstacle closest to `point` (the point itself if inside)."""
        p = _points(np.asarray(point, dtype=np.float64).reshape(1, 3))[0]
        candidates: list[FloatArray] = []
        if len(self.boxes):
            candidates.extend(np.clip(p, self._lo, self._hi))
        for row in self._cyl:
            cx, cy, r, z0, z1 = row
            v = p[:2] - (cx, cy)
            rho = float(np.hypot(v[0], v[1]))
            xy = p[:2] if rho <= r else np.array([cx, cy]) + v * (r / rho)
            candidates.append(np.array([xy[0], xy[1], min(max(p[2], z0), z1)]))
        if self.floor_z_m is not None:
            candidates.append(np.array([p[0], p[1], min(p[2], self.floor_z_m)]))
        if self.ceiling_z_m is not None:
            candidates.append(np.array([p[0], p[1], max(p[2], self.ceiling_z_m)]))
        if not candidates:
            raise ValueError(f"world {self.name!r} has no obstacles")
        pts = np.array(candidates)
        return np.asarray(pts[np.argmin(np.linalg.norm(pts - p, axis=1))], dtype=np.float64)

    def inside_bounds(self, point: ArrayLike) -> bool:
        """True when the point lies within the world bounds (inclusive)."""
        p = np.asarray(point, dtype=np.float64)
        return bool(np.all(p >= self.bounds_min_m) and np.all(p <= self.bounds_max_m))


def _points(points: ArrayLike) -> FloatArray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points must be finite")
    return p


def _flat_axes(ot: FloatArray, rays: Rays, lo: FloatArray,
               hi: FloatArray) -> tuple[list[int], FloatArray, FloatArray]:
    """The axes the slab test needs, and the boxes it needs them for (origins ot (3, N)).

    Along an axis no ray moves (a level laser's z) the slab test only asks whether a ray's
    origin lies strictly within a box's extent: a box that holds every origin so drops the
    axis, a box that holds none can be met by no ray. Where some box holds some origins
    only (or one on its face) the axis stays, as the full test decides those exactly.
    """
    axes = [0, 1, 2]
    for k in range(3):
        if rays.moving[k]:
            continue
        o_min, o_max = float(ot[k].min()), float(ot[k].max())
        inside = (lo[:, k] < o_min) & (o_max < hi[:, k])
        if (inside | (o_max < lo[:, k]) | (hi[:, k] < o_min)).all():
            axes.remove(k)
            lo, hi = lo[inside], hi[inside]
    return axes, lo, hi


def _slab_fused(o: FloatArray, rays: Rays, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Slab method from one origin o (3,) outside every box, every axis of every ray and box
    at once (a beam's few pairs). Entry distances (N,), _slab_dense's: along an axis no ray
    moves, the planes lie at +-inf and decide as dropping the axis does."""
    with np.errstate(invalid="ignore", over="ignore"):
        inv = rays.inverse[:, :, None]
        t1 = (lo.T - o[:, None])[:, None, :] * inv  # (3, N, B)
        t2 = (hi.T - o[:, None])[:, None, :] * inv
        tn = np.minimum(t1, t2).max(axis=0)
        tf = np.maximum(t1, t2, out=t1).min(axis=0)
        hit = (tn <= tf) & (tf >= 0.0)
        return np.asarray(np.where(hit, np.maximum(tn, 0.0), np.inf).min(axis=1),
                          dtype=np.float64)


def _slab_narrow(tn: FloatArray | None, tf: FloatArray | None, t1: FloatArray,
                 t2: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The slab method's entry and exit distances (tn, tf) narrowed by one axis's planes at
    t1 and t2 (in place, t1 included; None before the first axis)."""
    if tn is None or tf is None:
        return np.minimum(t1, t2), np.maximum(t1, t2, out=t1)
    np.maximum(tn, np.minimum(t1, t2), out=tn)
    np.minimum(tf, np.maximum(t1, t2, out=t1), out=tf)
    return tn, tf


def _slab_dense(ot: FloatArray, rays: Rays, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Slab method for every (box, ray) pair, one axis at a time over (B, N) arrays whose rows
    are contiguous; origins ot (3, N), one per ray. Entry distances (N,)."""
    n = rays.n
    axes, lo, hi = _flat_axes(ot, rays, lo, hi)
    if not lo.shape[0]:
        return np.full(n, np.inf)
    lo_t, hi_t = lo.T[:, :, None], hi.T[:, :, None]  # (3, B, 1)
    tn: FloatArray | None = None
    tf: FloatArray | None = None
    inv = rays.inverse
    with np.errstate(invalid="ignore", over="ignore"):
        for k in axes:
            t1 = lo_t[k] - ot[k]
            t1 *= inv[k]
            t2 = hi_t[k] - ot[k]
            t2 *= inv[k]
            tn, tf = _slab_narrow(tn, tf, t1, t2)
    assert tn is not None and tf is not None
    # Origin inside a box: tn < 0 <= tf, range 0.
    hit = (tn <= tf) & (tf >= 0.0)
    return np.asarray(np.where(hit, np.maximum(tn, 0.0, out=tn), np.inf).min(axis=0),
                      dtype=np.float64)


def _slab_per_box(o: FloatArray, rays: Rays, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Slab method one box at a time over all rays; o (3,) lies outside every box."""
    n = rays.n
    best = np.full(n, np.inf)
    tn = np.empty(n)
    tf = np.empty(n)
    t1 = np.empty(n)
    t2 = np.empty(n)
    t3 = np.empty(n)
    inv = rays.inverse
    with np.errstate(invalid="ignore", over="ignore"):
        a_lo = lo - o
        a_hi = hi - o
        for b in range(lo.shape[0]):
            for k in range(3):
                np.multiply(inv[k], a_lo[b, k], out=t1)
                np.multiply(inv[k], a_hi[b, k], out=t2)
                if k == 0:
                    np.minimum(t1, t2, out=tn)
                    # Entry no earlier than the origin: boxes behind then fail tn <= tf.
                    np.maximum(tn, 0.0, out=tn)
                    np.maximum(t1, t2, out=tf)
                else:
                    np.minimum(t1, t2, out=t3)
                    np.maximum(tn, t3, out=tn)
                    np.maximum(t1, t2, out=t3)
                    np.minimum(tf, t3, out=tf)
            np.minimum(best, np.where(tn <= tf, tn, np.inf), out=best)
    return best


def _ray_cylinder(o: FloatArray, d: FloatArray, row: FloatArray) -> FloatArray:
    """Entry distance of rays dt (3, N) from o (3,) or (3, N) into one vertical cylinder.

    `row` is (cx, cy, r, z0, z1); the result is inf where a ray misses.
    """
    cx, cy, r, z0, z1 = (float(v) for v in row)
    r_c = r + _RAY_EPS_M
    z0c, z1c = z0 - _RAY_EPS_M, z1 + _RAY_EPS_M
    ox = o[0] - cx
    oy = o[1] - cy
    oz = o[2]
    dx, dy, dz = d[0], d[1], d[2]
    best = np.full(d.shape[1], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - r_c * r_c
        disc = b * b - a * c
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        z_side = oz + t_side * dz
        side_ok = (c > 0) & (a > 0) & (disc >= 0) & (t_side >= 0) & (z_side >= z0c) & (
            z_side <= z1c
        )
        np.copyto(best, t_side, where=side_ok & (t_side < best))
        for zc in (z0c, z1c):
            t_cap = (zc - oz) / dz
            hx = ox + t_cap * dx
            hy = oy + t_cap * dy
            cap_ok = (t_cap >= 0) & (hx * hx + hy * hy <= r_c * r_c)
            np.copyto(best, t_cap, where=cap_ok & (t_cap < best))
        inside = (c <= 0) & (oz >= z0c) & (oz <= z1c)
        best = np.where(inside, 0.0, best)
    return np.asarray(best, dtype=np.float64)


def room_walls(
    bounds_min_m: Sequence[float],
    bounds_max_m: Sequence[float],
    *,
    thickness_m: float = 0.1,
    which: str = "sides",
) -> tuple[Box, ...]:
    """Walls just outside the bounds: 'sides' (4 vertical walls), 'all' (+ floor, ceiling)."""
    if which not in _WALL_OPTIONS:
        raise ValueError(f"walls must be one of {_WALL_OPTIONS}, got {which!r}")
    if not (math.isfinite(thickness_m) and thickness_m > 0):
        raise ValueError(f"wall_thickness_m must be finite and > 0, got {thickness_m!r}")
    if which == "none":
        return ()
    (x0, y0, z0), (x1, y1, z1), t = bounds_min_m, bounds_max_m, thickness_m
    walls = [
        Box((x1, y0 - t, z0), (x1 + t, y1 + t, z1), name="wall_north"),
        Box((x0 - t, y0 - t, z0), (x0, y1 + t, z1), name="wall_south"),
        Box((x0, y1, z0), (x1, y1 + t, z1), name="wall_west"),
        Box((x0, y0 - t, z0), (x1, y0, z1), name="wall_east"),
    ]
    if which == "all":
        walls.append(Box((x0 - t, y0 - t, z0 - t), (x1 + t, y1 + t, z0), name="floor"))
        walls.append(Box((x0 - t, y0 - t, z1), (x1 + t, y1 + t, z1 + t), name="ceiling"))
    return tuple(walls)


# ---------------------------------------------------------------------- file format

_TOP_KEYS = {"world", "box", "cylinder", "start", "waypoint", "scenario"}
_WORLD_KEYS = {"name", "description", "bounds_min_m", "bounds_max_m", "walls", "wall_thickness_m",
               "floor", "ceiling"}
_BOX_KEYS = {"name", "min_m", "max_m"}
_CYL_KEYS = {"name", "center_xy_m", "radius_m", "z_min_m", "z_max_m"}
_START_KEYS = {"position_m", "yaw_deg"}
_WAYPOINT_KEYS = {"position_m", "tolerance_m"}


def _table(doc: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    value = doc.get(key)
    if not isinstance(value, dict):
        raise ValueError(f"[{key}] table is missing or not a table")
    return value


def _check_keys(entry: Mapping[str, Any], allowed: set[str], required: set[str]) -> None:
    unknown = sorted(set(entry) - allowed)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    missing = sorted(required - set(entry))
    if missing:
        raise ValueError(f"missing key(s) {missing}")


def _number(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{what} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return float(value)


def _array_of_tables(doc: Mapping[str, Any], key: str) -> list[Mapping[str, Any]]:
    value = doc.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise ValueError(f"'{key}' must be an array of tables ([[{key}]])")
    return value


def world_from_dict(doc: Mapping[str, Any], source: str = "<dict>") -> World:
    """Build and validate a World from a parsed world document; errors name source and entry."""
    where = source

    def fail(entry: str, exc: Exception) -> WorldError:
        return WorldError(f"{where}: {entry}: {exc}")

    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise WorldError(f"{where}: unknown table(s) {unknown}; allowed: {sorted(_TOP_KEYS)}")
    try:
        w = _table(doc, "world")
        _check_keys(w, _WORLD_KEYS, {"name", "bounds_min_m", "bounds_max_m"})
        name = w["name"]
        if not isinstance(name, str) or not name:
            raise ValueError("name must be a non-empty string")
        description = w.get("description", "")
        if not isinstance(description, str):
            raise ValueError("description must be a string")
        b_lo = _vec3(w["bounds_min_m"], "bounds_min_m")
        b_hi = _vec3(w["bounds_max_m"], "bounds_max_m")
        if not all(a < b for a, b in zip(b_lo, b_hi, strict=True)):
            raise ValueError("bounds_min_m must be < bounds_max_m on every axis")
        walls_opt = w.get("walls", "none")
        thickness = _number(w.get("wall_thickness_m", 0.1), "wall_thickness_m")
        walls = room_walls(b_lo, b_hi, thickness_m=thickness, which=walls_opt)
        planes: dict[str, bool] = {}
        for key in ("floor", "ceiling"):
            on = w.get(key, False)
            if not isinstance(on, bool):
                raise ValueError(f"{key} must be true or false, got {on!r}")
            planes[key] = on
        if walls_opt == "all" and (planes["floor"] or planes["ceiling"]):
            raise ValueError('walls = "all" already has a floor and a ceiling: drop floor and '
                             'ceiling, or use walls = "sides"')
    except ValueError as exc:
        raise fail("[world]", exc) from exc

    boxes: list[Box] = []
    names: set[str] = {b.name for b in walls}
    try:
        box_entries = _array_of_tables(doc, "box")
        cyl_entries = _array_of_tables(doc, "cylinder")
        wp_entries = _array_of_tables(doc, "waypoint")
    except ValueError as exc:
        raise WorldError(f"{where}: {exc}") from exc
    for i, e in enumerate(box_entries):
        label = f"box[{i}]" + (f" ({e['name']!r})" if isinstance(e.get("name"), str) else "")
        try:
            _check_keys(e, _BOX_KEYS, {"min_m", "max_m"})
            bname = e.get("name", f"box{i}")
            if not isinstance(bname, str) or not bname:
                raise ValueError("name must be a non-empty string")
            if bname in names:
                raise ValueError(f"duplicate name {bname!r}")
            names.add(bname)
            boxes.append(Box(_vec3(e["min_m"], "min_m"), _vec3(e["max_m"], "max_m"), name=bname))
        except ValueError as exc:
            raise fail(label, exc) from exc
    cylinders: list[Cylinder] = []
    for i, e in enumerate(cyl_entries):
        label = f"cylinder[{i}]" + (f" ({e['name']!r})" if isinstance(e.get("name"), str) else "")
        try:
            _check_keys(e, _CYL_KEYS, {"center_xy_m", "radius_m", "z_min_m", "z_max_m"})
            cname = e.get("name", f"cylinder{i}")
            if not isinstance(cname, str) or not cname:
                raise ValueError("name must be a non-empty string")
            if cname in names:
                raise ValueError(f"duplicate name {cname!r}")
            names.add(cname)
            cylinders.append(
                Cylinder(
                    center_xy_m=e["center_xy_m"],
                    radius_m=_number(e["radius_m"], "radius_m"),
                    z_min_m=_number(e["z_min_m"], "z_min_m"),
                    z_max_m=_number(e["z_max_m"], "z_max_m"),
                    name=cname,
                )
            )
        except ValueError as exc:
            raise fail(label, exc) from exc

    try:
        s = _table(doc, "start")
        _check_keys(s, _START_KEYS, {"position_m"})
        start = _vec3(s["position_m"], "position_m")
        yaw_rad = math.radians(_number(s.get("yaw_deg", 0.0), "yaw_deg"))
    except ValueError as exc:
        raise fail("[start]", exc) from exc
    waypoints: list[Waypoint] = []
    for i, e in enumerate(wp_entries):
        try:
            _check_keys(e, _WAYPOINT_KEYS, {"position_m"})
            tol = _number(e.get("tolerance_m", 0.25), "tolerance_m")
            waypoints.append(Waypoint(position_m=_vec3(e["position_m"], "position_m"),
                                      tolerance_m=tol))
        except ValueError as exc:
            raise fail(f"waypoint[{i}]", exc) from exc
    scenario = doc.get("scenario", {})
    if not isinstance(scenario, dict):
        raise WorldError(f"{where}: [scenario] must be a table")
    for k, v in scenario.items():
        if not isinstance(v, str | int | float | bool):
            raise WorldError(f"{where}: [scenario] {k}: values must be strings, numbers or bools")

    world = World(
        name=name,
        description=description,
        bounds_min_m=b_lo,
        bounds_max_m=b_hi,
        boxes=tuple(walls) + tuple(boxes),
        cylinders=tuple(cylinders),
        start_position_m=start,
        start_yaw_rad=yaw_rad,
        waypoints=tuple(waypoints),
        scenario=scenario,
        floor_z_m=b_lo[2] if planes["floor"] else None,
        ceiling_z_m=b_hi[2] if planes["ceiling"] else None,
    )
    for label, point in [("[start]", start)] + [
        (f"waypoint[{i}]", wp.position_m) for i, wp in enumerate(waypoints)
    ]:
        if not world.inside_bounds(point):
            raise WorldError(f"{where}: {label}: position_m {point} is outside the bounds")
        if world.clearance(point) <= 0.0:
            raise WorldError(f"{where}: {label}: position_m {point} is inside an obstacle")
    return world


def shipped_world_path(name: str) -> Path:
    """Path of a shipped world file ('A', 'B' or 'wall')."""
    if name not in SHIPPED_WORLDS:
        raise WorldError(f"unknown shipped world {name!r}; known: {list(SHIPPED_WORLDS)}")
    try:
        base = Path(str(importlib.resources.files("dkb_common.sim")))
    except (NotADirectoryError, TypeError):
        # dkb_common as a namespace package under an editable install has no single directory.
        base = Path(__file__).resolve().parent
    return base / "worlds" / f"{name}.toml"


def load_world(path_or_name: str | Path) -> World:
    """Load a world file, or a shipped world by name ('A', 'B', 'wall')."""
    if isinstance(path_or_name, str) and path_or_name in SHIPPED_WORLDS:
        path = shipped_world_path(path_or_name)
    else:
        path = Path(path_or_name)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise WorldError(f"{path}: cannot read world file: {exc}") from exc
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(f"{path}: not valid TOML: {exc}") from exc
    return world_from_dict(doc, source=str(path))


def random_clutter(
    rng: np.random.Generator,
    n_boxes: int,
    bounds: tuple[Sequence[float], Sequence[float]],
    *,
    size_min_m: float = 0.2,
    size_max_m: float = 1.0,
    keep_clear: Sequence[ArrayLike] = (),
    clear_radius_m: float = 0.8,
    full_height: bool = False,
    walls: str = "none",
    max_tries: int = 10_000,
) -> World:
    """A world of `n_boxes` random boxes inside `bounds` that keep `keep_clear` points free.

    Each box is kept only if every keep_clear point has at least clear_radius_m clearance from
    it; the first keep_clear point (or the bounds centre) is the start. `full_height` makes the
    boxes span the bounds vertically (pillars).
    """
    if n_boxes < 0:
        raise ValueError(f"n_boxes must be >= 0, got {n_boxes}")
    if not 0 < size_min_m <= size_max_m:
        raise ValueError("need 0 < size_min_m <= size_max_m")
    lo = np.asarray(_vec3(bounds[0], "bounds[0]"))
    hi = np.asarray(_vec3(bounds[1], "bounds[1]"))
    clear = np.array([_vec3(p, "keep_clear point") for p in keep_clear]).reshape(-1, 3)
    boxes: list[Box] = []
    tries = 0
    while len(boxes) < n_boxes:
        tries += 1
        if tries > max_tries:
            raise ValueError(f"could not place {n_boxes} boxes in {max_tries} tries")
        size = rng.uniform(size_min_m, size_max_m, 3)
        size = np.minimum(size, hi - lo)
        b_lo = rng.uniform(lo, hi - size)
        b_hi = b_lo + size
        if full_height:
            b_lo[2], b_hi[2] = lo[2], hi[2]
        if clear.size:
            q = np.maximum(np.maximum(b_lo - clear, clear - b_hi), 0.0)
            if np.min(np.linalg.norm(q, axis=1)) < clear_radius_m:
                continue
        boxes.append(Box(tuple(b_lo), tuple(b_hi), name=f"clutter{len(boxes)}"))
    start = tuple(clear[0]) if clear.size else tuple((lo + hi) / 2)
    wall_boxes = room_walls(tuple(lo), tuple(hi), which=walls)
    return World(
        name="clutter",
        description=f"{n_boxes} random boxes",
        bounds_min_m=tuple(lo),
        bounds_max_m=tuple(hi),
        boxes=wall_boxes + tuple(boxes),
        start_position_m=start,
    )


def with_obstacles(
    world: World, *, boxes: Sequence[Box] = (), cylinders: Sequence[Cylinder] = ()
) -> World:
    """A copy of `world` with extra obstacles (e.g. the other vehicles of a fleet)."""
    return dataclasses.replace(
        world, boxes=world.boxes + tuple(boxes), cylinders=world.cylinders + tuple(cylinders)
    )
