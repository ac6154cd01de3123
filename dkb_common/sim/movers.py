"""Moving bodies in a world: the vehicles of a fleet as vertical cylinders.

Each body is a closed vertical cylinder around its centre (world NWU, metres): `radius_m`
around the vertical axis through the centre, `half_height_m` above and below it. Ray casts
and clearances are vectorised over rays and bodies; `Scene` adds them to a static `World`
(the nearer of the two counts). Conventions as dkb_common/sim/world.py: a ray that starts
inside or on a body has range 0, the clearance of a point inside a body is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dkb_common.sim.world import Rays, World

FloatArray = NDArray[np.float64]

_RAY_EPS_M = 1e-9  # bodies inflated by this much for ray casting only, as in world.py
_ALL_PAIRS_MAX = 512  # up to this many ray-body pairs, every pair gets the exact test


def _per_body(value: ArrayLike, m: int, what: str) -> FloatArray:
    """A positive finite scalar or (M,) array as an (M,) array, or ValueError naming `what`."""
    arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (m,)) if np.ndim(value) == 0 \
        else np.asarray(value, dtype=np.float64)
    if arr.shape != (m,):
        raise ValueError(f"{what} must be one number or {m}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr) & (arr > 0.0)):
        raise ValueError(f"{what} must be finite and > 0, got {arr.tolist()}")
    return np.ascontiguousarray(arr)


@dataclass(frozen=True, kw_only=True, eq=False)
class Movers:
    """M vertical cylinders at `centres_m` (M, 3), seen at `stamps_ns` moving at
    `velocities_m_s`: a ray measured at time t meets body j at centre + v (t - stamp), the
    time difference clipped to +-`max_extrapolation_s`.

    Build with `Movers.of(...)`, which checks and broadcasts.
    """

    centres_m: FloatArray  # (M, 3)
    radius_m: FloatArray  # (M,)
    half_height_m: FloatArray  # (M,)
    velocities_m_s: FloatArray  # (M, 3); zero for bodies at rest
    stamps_ns: NDArray[np.int64]  # (M,) when each centre was true
    max_extrapolation_s: float = 0.1

    @classmethod
    def of(
        cls,
        centres_m: ArrayLike,
        *,
        radius_m: ArrayLike,
        half_height_m: ArrayLike,
        velocities_m_s: ArrayLike | None = None,
        stamps_ns: ArrayLike | None = None,
        max_extrapolation_s: float = 0.1,
    ) -> Movers:
        """Checked bodies; `radius_m` and `half_height_m` are one number or one per body."""
        c = np.asarray(centres_m, dtype=np.float64).reshape(-1, 3) if np.size(centres_m) \
            else np.zeros((0, 3))
        if not np.all(np.isfinite(c)):
            raise ValueError("centres_m must be finite")
        m = c.shape[0]
        v = np.zeros((m, 3)) if velocities_m_s is None else np.asarray(
            velocities_m_s, dtype=np.float64).reshape(-1, 3)
        if v.shape != (m, 3) or not np.all(np.isfinite(v)):
            raise ValueError(f"velocities_m_s must be ({m}, 3) finite numbers, got {v.shape}")
        st = np.zeros(m, dtype=np.int64) if stamps_ns is None else np.asarray(
            stamps_ns, dtype=np.int64).reshape(-1)
        if st.shape != (m,):
            raise ValueError(f"stamps_ns must be {m} integers, got shape {st.shape}")
        if not (math.isfinite(max_extrapolation_s) and max_extrapolation_s >= 0.0):
            raise ValueError(f"max_extrapolation_s must be finite and >= 0, got "
                             f"{max_extrapolation_s!r}")
        return cls(centres_m=c, radius_m=_per_body(radius_m, m, "radius_m"),
                   half_height_m=_per_body(half_height_m, m, "half_height_m"),
                   velocities_m_s=v, stamps_ns=st, max_extrapolation_s=max_extrapolation_s)

    def __len__(self) -> int:
        return int(self.centres_m.shape[0])

    def without(self, index: int) -> Movers:
        """The same bodies but body `index` (a vehicle does not see itself)."""
        keep = np.arange(len(self)) != index
        return Movers(centres_m=self.centres_m[keep], radius_m=self.radius_m[keep],
                      half_height_m=self.half_height_m[keep],
                      velocities_m_s=self.velocities_m_s[keep], stamps_ns=self.stamps_ns[keep],
                      max_extrapolation_s=self.max_extrapolation_s)

    # ------------------------------------------------------------------ ray casting

    def raycast(
        self,
        origins: ArrayLike,
        directions: ArrayLike | Rays,
        max_range_m: float = math.inf,
        *,
        ray_stamps_ns: ArrayLike | None = None,
    ) -> FloatArray:
        """Range (m) along each direction to the first body, inf if none within max_range_m.

        `origins` (3,) or (N, 3), `directions` (N, 3) non-zero (or `Rays` made of them).
        Without `ray_stamps_ns` (N,) the bodies stand at their centres; with it each ray
        meets them where they were when it was measured (see the class).
        """
        if isinstance(directions, Rays):
            d, u = directions.directions, directions.unit.T
        else:
            d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
            x, y, z = np.ascontiguousarray(d.T)  # rows are contiguous
            norms = np.sqrt(x * x + y * y + z * z)
            if not (np.isfinite(norms).all() and (norms > 0).all()):
                raise ValueError("directions must be finite and non-zero")
            u = d / norms[:, None]  # the unit directions, as Rays.of makes them
        n = d.shape[0]
        o = np.asarray(origins, dtype=np.float64)
        if o.shape not in ((3,), (n, 3)) or not np.all(np.isfinite(o)):
            raise ValueError(f"origins must be finite, shape (3,) or ({n}, 3), got {o.shape}")
        if not max_range_m > 0:
            raise ValueError(f"max_range_m must be > 0, got {max_range_m!r}")
        out = np.full(n, np.inf)
        if not len(self) or not n:
            return out
        t_ray = None if ray_stamps_ns is None else np.asarray(ray_stamps_ns, dtype=np.int64)
        if t_ray is not None and t_ray.shape != (n,):
            raise ValueError(f"ray_stamps_ns must have shape ({n},), got {t_ray.shape}")
        o2 = o.reshape(-1, 3)
        lim = self.max_extrapolation_s
        if n * len(self) <= _ALL_PAIRS_MAX:  # few pairs: every one gets the exact test
            if t_ray is None and o.ndim == 1 and not self._spheres_met(o, u, max_range_m):
                return out  # a beam (a rangefinder's cone) that passes every body by
            rel = o2[None, :, :] - self.centres_m[:, None, :]  # (M, N or 1, 3)
            if t_ray is not None:
                dt_s = np.clip((t_ray[None, :] - self.stamps_ns[:, None]) / 1e9, -lim, lim)
                rel = rel - dt_s[:, :, None] * self.velocities_m_s[:, None, :]
            t = _entry(rel[..., 0], rel[..., 1], rel[..., 2], u[None, :, 0], u[None, :, 1],
                       u[None, :, 2], (self.radius_m + _RAY_EPS_M)[:, None],
                       (self.half_height_m + _RAY_EPS_M)[:, None])
            np.min(t, axis=0, out=out)
            out[out > max_range_m] = np.inf
            return out
        ot = np.ascontiguousarray(o2.T)  # (3, N or 1): a reduction along rows is fast
        lo, hi = ot.min(axis=1), ot.max(axis=1)
        mid = 0.5 * (lo + hi)
        # how far a ray's origin and a body's centre may be from mid and the centre
        margin = np.full(len(self), 0.5 * float(np.linalg.norm(hi - lo)))
        if t_ray is not None:
            far_s = np.maximum(np.abs(int(t_ray.min()) - self.stamps_ns),
                               np.abs(int(t_ray.max()) - self.stamps_ns)) / 1e9
            margin += np.minimum(far_s, lim) * np.linalg.norm(self.velocities_m_s, axis=1)
        gap = self.clearances_each(mid)[0] - margin
        keep = np.flatnonzero(gap <= max_range_m) if math.isfinite(max_range_m) \
            else np.arange(len(self))
        if not keep.size:
            return out
        c = self.centres_m[keep]
        r = self.radius_m[keep] + _RAY_EPS_M
        # only a ray whose horizontal line passes within r (+ margin) of a body's axis,
        # not behind it, can meet it (vertical rays always pass): the exact test runs on
        # those pairs only
        dxy = np.ascontiguousarray(d[:, :2].T)  # (2, N)
        hn = np.sqrt(dxy[0] * dxy[0] + dxy[1] * dxy[1])
        hn[hn == 0.0] = np.inf
        w = c[:, :2] - mid[:2]  # (K, 2): mid to each axis
        k = w.shape[0]
        # rows 0..K-1: how far along each ray; K..2K-1: signed distance of the axis
        proj = np.concatenate([w, w[:, ::-1] * (-1.0, 1.0)]) @ (dxy / hn)
        reach = (r + margin[keep])[:, None]
        flat = np.flatnonzero((np.abs(proj[k:]) <= reach) & (proj[:k] >= -reach))
        if not flat.size:
            return out
        kk, nn = np.divmod(flat, n)
        bk = keep[kk]
        op = o2[nn] if o2.shape[0] == n else o2
        rel = op - self.centres_m[bk]
        if t_ray is not None:
            dt_s = np.clip((t_ray[nn] - self.stamps_ns[bk]) / 1e9, -lim, lim)
            rel -= dt_s[:, None] * self.velocities_m_s[bk]
        du = u[nn]
        t = _entry(rel[:, 0], rel[:, 1], rel[:, 2], du[:, 0], du[:, 1], du[:, 2], r[kk],
                   self.half_height_m[bk] + _RAY_EPS_M)
        np.minimum.at(out, nn, t)
        out[out > max_range_m] = np.inf
        return out

    def _spheres_met(self, o: FloatArray, u: FloatArray, max_range_m: float) -> bool:
        """Whether some unit ray u (N, 3) from the one origin o passes through some body's
        bounding sphere within max_range_m (a cheap test before the exact one; generous by
        1 mm for rounding)."""
        rel = self.centres_m - o  # (M, 3)
        big = np.sqrt(self.radius_m * self.radius_m + self.half_height_m * self.half_height_m)
        big = big + 1e-3
        along = rel @ u.T  # (M, N): how far along each ray the centre lies
        off2 = np.einsum("ij,ij->i", rel, rel)[:, None] - along * along  # squared miss distance
        met = (off2 <= (big * big)[:, None]) & (along >= -big[:, None]) & (
            along - big[:, None] <= max_range_m)
        return bool(met.any())

    # ------------------------------------------------------------------ distances

    def clearances_each(self, points: ArrayLike) -> FloatArray:
        """Exact distance (P, M) from each point to each body's surface, 0 inside."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rel = p[:, None, :] - self.centres_m[None, :, :]
        dr = np.maximum(np.hypot(rel[..., 0], rel[..., 1]) - self.radius_m[None, :], 0.0)
        dz = np.maximum(np.abs(rel[..., 2]) - self.half_height_m[None, :], 0.0)
        return np.asarray(np.hypot(dr, dz), dtype=np.float64)

    def clearances(self, points: ArrayLike) -> FloatArray:
        """Distance (P,) from each point to the nearest body, 0 inside, inf without bodies."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not len(self):
            return np.full(p.shape[0], np.inf)
        return np.asarray(self.clearances_each(p).min(axis=1), dtype=np.float64)

    def clearance(self, point: ArrayLike) -> float:
        """Distance (m) from one point to the nearest body (0 inside, inf without bodies)."""
        return float(self.clearances(point)[0])


def _entry(
    ox: FloatArray, oy: FloatArray, oz: FloatArray,
    dx: FloatArray, dy: FloatArray, dz: FloatArray, r: FloatArray, h: FloatArray,
) -> FloatArray:
    """Entry distance of unit rays from o (relative to the body's centre) into cylinders of
    radius r and half height h (arrays of one shape, or that broadcast to one); inf where a
    ray misses, 0 from inside."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        cc = ox * ox + oy * oy - r * r
        disc = b * b - a * cc
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        side = (cc > 0) & (disc >= 0) & (t >= 0) & (np.abs(oz + t * dz) <= h)
        best = np.where(side, t, np.inf)
        above = np.abs(oz) > h
        if np.any(above):  # from above (below) a body, a ray can enter through its top (bottom)
            tc = (np.where(oz > 0, h, -h) - oz) / dz
            hx = ox + tc * dx
            hy = oy + tc * dy
            cap = above & (tc >= 0) & (hx * hx + hy * hy <= r * r)
            np.copyto(best, tc, where=cap & (tc < best))
        np.copyto(best, 0.0, where=(cc <= 0) & ~above)
    return np.asarray(best, dtype=np.float64)


NO_MOVERS = Movers.of(np.zeros((0, 3)), radius_m=(), half_height_m=())


@dataclass(frozen=True, kw_only=True, eq=False)
class Scene:
    """A static world and the bodies moving in it: casts and clearances see both."""

    world: World
    movers: Movers = NO_MOVERS

    def raycast(
        self,
        origins: ArrayLike,
        directions: ArrayLike | Rays,
        max_range_m: float = math.inf,
        *,
        ray_stamps_ns: ArrayLike | None = None,
    ) -> FloatArray:
        """The nearer of the world's and the bodies' ranges (see Movers.raycast)."""
        r = self.world.raycast(origins, directions, max_range_m)
        if len(self.movers):
            np.minimum(r, self.movers.raycast(origins, directions, max_range_m,
                                              ray_stamps_ns=ray_stamps_ns), out=r)
        return r

    def clearances(self, points: ArrayLike) -> FloatArray:
        """Distance to the nearest surface, world or body (0 inside)."""
        c = self.world.clearances(points)
        if len(self.movers):
            np.minimum(c, self.movers.clearances(points), out=c)
        return c

    def clearance(self, point: ArrayLike) -> float:
        return float(self.clearances(np.asarray(point, dtype=np.float64).reshape(1, 3))[0])
