"""Scans of convex obstacles given as intersections of half-spaces {p : <p, m> >= d}."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from dkb_common import RangeField

FloatArray = npt.NDArray[np.float64]
Obstacle = Sequence[tuple[Sequence[float], float]]  # [(outward-from-vehicle normal m, d), ...]

ANGLE_MIN = math.radians(-135.0)
INCREMENT = math.radians(0.25)
RAYS = 1081


def wall(normal_deg: float, distance_m: float) -> Obstacle:
    """An infinite flat wall whose nearest point is `distance_m` away at bearing `normal_deg`."""
    a = math.radians(normal_deg)
    return [((math.cos(a), math.sin(a), 0.0), distance_m)]


def cast(obstacles: Sequence[Obstacle], origin: FloatArray, dirs: FloatArray) -> FloatArray:
    """Range along each direction from `origin` to the first obstacle (inf if none)."""
    best = np.full(dirs.shape[0], np.inf)
    for obs in obstacles:
        t_in = np.zeros(dirs.shape[0])
        t_out = np.full(dirs.shape[0], np.inf)
        for m, d in obs:
            mm = np.asarray(m, dtype=np.float64)
            slack = d - float(origin @ mm)  # > 0: origin outside this half-space
            rate = dirs @ mm
            with np.errstate(divide="ignore", invalid="ignore"):
                t = slack / rate
            entering = rate > 0
            t_in = np.where(entering, np.maximum(t_in, t), t_in)
            leaving = rate < 0
            t_out = np.where(leaving, np.minimum(t_out, t), t_out)
            never = (rate == 0) & (slack > 0)
            t_in = np.where(never, np.inf, t_in)
        hit = np.where(t_in <= t_out, t_in, np.inf)
        best = np.minimum(best, hit)
    return best


def planar_scan(
    obstacles: Sequence[Obstacle],
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    range_max_m: float = 4.0,
) -> RangeField:
    """The paper's Hokuyo (270 deg, 0.25 deg) at `origin`, looking along +x."""
    angles = ANGLE_MIN + INCREMENT * np.arange(RAYS)
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros(RAYS)], axis=1)
    r = cast(obstacles, np.asarray(origin, dtype=np.float64), dirs)
    r[r > range_max_m] = np.inf
    return RangeField.from_planar_scan(r, angle_min=ANGLE_MIN, angle_increment=INCREMENT)
