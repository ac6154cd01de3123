"""Range fields: rays (bearing eta_i, range lambda_i) in the body frame, fused from sensors.

A field is a list of segments, one per sensor. Each segment keeps its sensor's structure
(a planar scan, an azimuth-elevation grid, or loose rays) so that the locally nearest
returns and the observed bearings can be found without searching all pairs of rays.

Ranges: +inf = no return within range (free); any other non-finite value, zero or a
negative value is an invalid reading, so that ray is unobserved.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np
import numpy.typing as npt

from dkb_common.core.params import DKBParams

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

SegmentKind = Literal["planar", "grid", "rays"]

#: Angular half-width a planar or grid ray covers when the caller gives none.
DEFAULT_COVERAGE_RAD = math.radians(5.0)
_TWO_PI = 2.0 * math.pi


_ORTHO_ATOL = 1e-6  # |R R^T - I| within np.allclose(atol=1e-6), its rtol 1e-5 on the diagonal
_ORTHO_RTOL = 1e-5


def _as_rotation(rotation: npt.ArrayLike | None, where: str) -> FloatArray:
    if rotation is None:
        return np.eye(3)
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"{where}: rotation must be a finite 3x3 matrix")
    # nine plain floats: numpy's per-call cost would be most of the work on a 3x3 matrix
    a, b, c, d, e, f, g, h, i = r.ravel().tolist()
    if not math.isfinite(a + b + c + d + e + f + g + h + i) and not all(
            math.isfinite(x) for x in (a, b, c, d, e, f, g, h, i)):
        raise ValueError(f"{where}: rotation must be a finite 3x3 matrix")
    rows = ((a, b, c), (d, e, f), (g, h, i))
    for j in range(3):
        for k in range(j, 3):
            p, q = rows[j], rows[k]
            dot = p[0] * q[0] + p[1] * q[1] + p[2] * q[2]
            want = 1.0 if j == k else 0.0
            if not abs(dot - want) <= _ORTHO_ATOL + _ORTHO_RTOL * want:
                raise ValueError(f"{where}: rotation must be a proper orthonormal matrix")
    if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0.0:
        raise ValueError(f"{where}: rotation must be a proper orthonormal matrix")
    return r


def _as_offset(offset: npt.ArrayLike | None, where: str) -> FloatArray:
    if offset is None:
        return np.zeros(3)
    o = np.asarray(offset, dtype=np.float64)
    if o.shape != (3,) or not all(math.isfinite(x) for x in o.tolist()):
        raise ValueError(f"{where}: offset must be a finite 3-vector (metres)")
    return o


def _check_angle(name: str, value: float, where: str) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{where}: {name} must be finite, got {value!r}")
    return v


def _check_coverage(coverage_rad: float, where: str) -> float:
    c = float(coverage_rad)
    if not math.isfinite(c) or c <= 0.0 or c >= math.pi / 2:
        raise ValueError(f"{where}: coverage_rad must be in (0, pi/2), got {coverage_rad!r}")
    return c


_DIRS_CACHE_MAX = 32  # planar ray directions kept, per (angle_min, increment, rays)
_dirs_cache: dict[tuple[float, float, int], FloatArray] = {}


def _planar_dirs(a0: float, inc: float, n: int) -> FloatArray:
    """(n, 3) unit vectors at a0 + i * inc in the x-y plane, read-only; made once per scan
    geometry (a sensor's every scan shares them)."""
    key = (a0, inc, n)
    dirs = _dirs_cache.get(key)
    if dirs is None:
        angles = a0 + inc * np.arange(n)
        dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        dirs.setflags(write=False)
        if len(_dirs_cache) >= _DIRS_CACHE_MAX:
            _dirs_cache.clear()  # many geometries: start again (one call, thread-safe)
        _dirs_cache[key] = dirs
    return dirs


_SHIFTS_MAX = 8  # windows up to this half width across rows: shifted copies, no padding


def _pad_along(arr: FloatArray, ax: int, w: int, wrap: bool) -> FloatArray:
    """arr with w entries added at both ends of axis `ax`: +inf, or the other end if `wrap`."""
    n = arr.shape[ax]
    if wrap and n > 1:
        if w <= n:
            head = np.take(arr, np.arange(n - w, n), axis=ax)
            tail = np.take(arr, np.arange(w), axis=ax)
            return np.concatenate([head, arr, tail], axis=ax)
        wrapped: FloatArray = np.take(arr, np.arange(-w, n + w) % n, axis=ax)  # more than once
        return wrapped
    shape = list(arr.shape)
    shape[ax] = n + 2 * w
    padded = np.full(shape, np.inf)
    padded[(slice(None),) * ax + (slice(w, w + n),)] = arr
    return padded


def sliding_min(
    a: FloatArray, half_width: int, *, axis: int = -1, wrap: bool = False
) -> FloatArray:
    """Minimum over the window [i - half_width, i + half_width] along `axis`.

    Outside the array the window sees +inf, or the other end of the array when `wrap`.
    Doubling: log2(window) vectorised passes over one contiguous padded array.
    """
    arr = np.asarray(a, dtype=np.float64)
    ax = axis % arr.ndim
    n = arr.shape[ax]
    w = int(half_width)
    if w <= 0 or n == 0:
        return arr.copy()
    length = 2 * w + 1
    if ax != arr.ndim - 1 and not wrap and w <= _SHIFTS_MAX:
        # a short window across rows: the minimum with each shifted copy, in place
        out: FloatArray = arr.copy()
        pre = (slice(None),) * ax
        for d in range(1, min(w, n - 1) + 1):
            head, tail = (*pre, slice(d, None)), (*pre, slice(None, -d))
            np.minimum(out[head], arr[tail], out=out[head])
            np.minimum(out[tail], arr[head], out=out[tail])
        return out
    padded = _pad_along(arr, ax, w, wrap)
    # the passes ping-pong between two buffers: fresh large arrays cost page faults
    spare = np.empty_like(padded)
    if ax == arr.ndim - 1:
        # along the flat array: a window never reads past its own row (row length n + 2w)
        m, o = padded.reshape(-1), spare.reshape(-1)
        size, span = m.size, 1
        while 2 * span <= length:  # m[i] = min(flat[i : i + 2 span])
            np.minimum(m[: size - span], m[span:size], out=o[: size - span])
            m, o, size, span = o, m, size - span, span * 2
        m[size:] = np.inf
        rows, free = m.reshape(padded.shape), o.reshape(padded.shape)
        return np.minimum(rows[..., :n], rows[..., length - span : length - span + n],
                          out=free[..., :n])
    pre = (slice(None),) * ax
    m, o = padded, spare
    size, span = padded.shape[ax], 1
    while 2 * span <= length:  # the same along axis `ax`: slices of whole rows
        np.minimum(m[(*pre, slice(0, size - span))], m[(*pre, slice(span, size))],
                   out=o[(*pre, slice(0, size - span))])
        m, o, size, span = o, m, size - span, span * 2
    along: FloatArray = np.minimum(
        m[(*pre, slice(0, n))], m[(*pre, slice(length - span, length - span + n))]
    )
    return along


def _run_middles(mask: BoolArray, values: FloatArray) -> BoolArray:
    """Keep only the middle element of each run of equal `values` where `mask` holds (last axis)."""
    out = np.zeros(mask.shape, dtype=bool)
    if mask.size == 0:
        return out
    cols = mask.shape[-1]
    idx = np.flatnonzero(mask)  # row-major: a run is consecutive indices in one row
    if idx.size == 0:
        return out
    v = values.reshape(-1)[idx]
    same = np.zeros(idx.size, dtype=bool)
    same[1:] = (idx[1:] == idx[:-1] + 1) & (idx[1:] % cols != 0) & (v[1:] == v[:-1])
    starts = np.flatnonzero(~same)
    lengths = np.diff(np.append(starts, idx.size))
    out.reshape(-1)[idx[starts + (lengths - 1) // 2]] = True
    return out


@dataclass(frozen=True, eq=False)
class Segment:
    """One sensor's rays. Build with the RangeField constructors, not directly."""

    kind: SegmentKind
    ranges: FloatArray  # sensor ranges, shape (n,) or (rows, cols) for a grid
    # (N, 3) unit vectors in the sensor frame; a grid may give (0, 3): they follow from its
    # angles, and only the rays asked for are computed (`sensor_dirs_at`)
    sensor_dirs: FloatArray
    rotation: FloatArray  # sensor -> body
    offset: FloatArray  # sensor origin in the body frame, metres
    coverage_rad: float
    angle_min_rad: float = 0.0  # planar: first ray; grid: first azimuth
    angle_increment_rad: float = 0.0  # planar: between rays; grid: between azimuths
    elevation_min_rad: float = 0.0  # grid only
    elevation_increment_rad: float = 0.0  # grid only
    # derived, body frame
    valid: BoolArray = field(init=False)
    lambdas: FloatArray = field(init=False)  # (N,) lambda_i; inf = free, nan = invalid
    _rt: tuple[tuple[float, ...], ...] = field(init=False)  # body -> sensor rotation rows
    _cos_c: float = field(init=False)
    _sin_c: float = field(init=False)
    # (window_rad, below_m) -> the nearest returns' body directions and lambdas: a segment is
    # immutable, so a fused field built again from the same segments reuses them
    _nearest: dict[tuple[float, float], tuple[FloatArray, FloatArray]] = field(
        init=False, default_factory=dict, repr=False)
    # its horizontal arcs, whether it sees straight up and down, whether any ray is valid
    _coverage: list[tuple[FloatArray, FloatArray, bool, bool, bool]] = field(
        init=False, default_factory=list, repr=False)

    def __post_init__(self) -> None:
        flat = self.ranges.reshape(-1)
        if flat.size == 1 and self.sensor_dirs.shape[0] == 1:
            self._one_ray(float(flat[0]))  # a single-beam ranger: plain floats
        else:
            self._rays(flat)
        object.__setattr__(self, "_cos_c", math.cos(self.coverage_rad))
        object.__setattr__(self, "_sin_c", math.sin(self.coverage_rad))
        rt = tuple(tuple(row) for row in self.rotation.T.tolist())
        object.__setattr__(self, "_rt", rt)

    def _one_ray(self, r: float) -> None:
        """valid and lambdas of one ray, as _rays computes them."""
        ok = r > 0.0  # rejects nan, -inf, zero, negative; keeps +inf
        ox, oy, oz = self.offset.tolist()
        if not ok:
            lam = math.nan
        elif r == math.inf or (ox == 0.0 and oy == 0.0 and oz == 0.0):
            lam = r
        else:  # lambda = |o + r d_body|, with d_body . o = d_sensor . (R^T o)
            (sx, sy, sz), = self.sensor_dirs.tolist()
            (r0, r1, r2) = self.rotation.tolist()
            od = (sx * (r0[0] * ox + r1[0] * oy + r2[0] * oz)
                  + sy * (r0[1] * ox + r1[1] * oy + r2[1] * oz)
                  + sz * (r0[2] * ox + r1[2] * oy + r2[2] * oz))
            lam = math.sqrt(max(r * r + 2.0 * r * od + (ox * ox + oy * oy + oz * oz), 0.0))
        object.__setattr__(self, "valid", np.array([ok]))
        object.__setattr__(self, "lambdas", np.array([lam]))

    def _rays(self, flat: FloatArray) -> None:
        """valid and lambdas of every ray."""
        valid = flat > 0.0  # rejects nan, -inf, zero, negative; keeps +inf
        if self.offset.any():
            free_or_bad = np.where(valid, np.inf, np.nan)
            finite = valid & (flat < np.inf)
            # lambda = |o + r d_body|, with d_body . o = d_sensor . (R^T o)
            od = self.sensor_dirs_at(np.arange(flat.size)) @ (self.rotation.T @ self.offset)
            r0 = np.where(finite, flat, 0.0)
            o2 = float(self.offset @ self.offset)
            lam = np.sqrt(np.maximum(r0 * r0 + 2.0 * r0 * od + o2, 0.0))
            lambdas = np.where(finite, lam, free_or_bad)
        else:  # the range itself: finite, +inf (free), or nan (invalid)
            lambdas = np.where(valid, flat, np.nan)
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "lambdas", lambdas)

    def sensor_dirs_at(self, idx: npt.NDArray[np.int64]) -> FloatArray:
        """Sensor-frame unit vectors of the rays `idx`."""
        if self.kind != "grid" or self.sensor_dirs.shape[0] == self.ranges.size:
            return self.sensor_dirs[idx]
        cols = self.ranges.shape[1]
        el = self.elevation_min_rad + self.elevation_increment_rad * (idx // cols)
        az = self.angle_min_rad + self.angle_increment_rad * (idx % cols)
        ce = np.cos(el)
        return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=-1)

    def directions_at(self, idx: npt.NDArray[np.int64]) -> FloatArray:
        """Body-frame bearings eta_i of the rays `idx` (towards the return where there is one)."""
        if idx.size == 1 and self.lambdas.size == 1 and self.sensor_dirs.shape[0] == 1:
            return self._one_direction()[None, :]
        d = self.sensor_dirs_at(idx) @ self.rotation.T
        if not self.offset.any():
            return d
        r = self.ranges.reshape(-1)[idx]
        lam = self.lambdas[idx]
        ok = np.isfinite(lam) & (lam > 1e-9)
        pts = self.offset + np.where(ok, r, 0.0)[:, None] * d
        return np.where(ok[:, None], pts / np.where(ok, lam, 1.0)[:, None], d)

    def _one_direction(self) -> FloatArray:
        """directions_at([0]) of a single-beam ranger, on plain floats."""
        (sx, sy, sz), = self.sensor_dirs.tolist()
        (r0, r1, r2) = self.rotation.tolist()
        dx = r0[0] * sx + r0[1] * sy + r0[2] * sz
        dy = r1[0] * sx + r1[1] * sy + r1[2] * sz
        dz = r2[0] * sx + r2[1] * sy + r2[2] * sz
        ox, oy, oz = self.offset.tolist()
        lam = float(self.lambdas[0])
        if (ox == 0.0 and oy == 0.0 and oz == 0.0) or not (math.isfinite(lam) and lam > 1e-9):
            return np.array([dx, dy, dz])
        r = float(self.ranges.reshape(-1)[0])
        return np.array([(ox + r * dx) / lam, (oy + r * dy) / lam, (oz + r * dz) / lam])

    @cached_property
    def directions(self) -> FloatArray:
        """(N, 3) body-frame bearings eta_i."""
        return self.directions_at(np.arange(self.size))

    @cached_property
    def _cum_list(self) -> list[int]:
        """Prefix counts of valid rays (planar and loose rays; a grid slices its mask)."""
        if self.kind == "grid":
            return []
        counts: list[int] = np.concatenate([[0], np.cumsum(self.valid)]).tolist()
        return counts

    @cached_property
    def _valid_grid(self) -> BoolArray:
        return self.valid.reshape(self.ranges.shape)

    def prepare_coverage(self) -> None:
        """Build the coverage tables now rather than on the first query."""
        _ = self._cum_list

    @property
    def size(self) -> int:
        return int(self.lambdas.shape[0])

    @property
    def wraps(self) -> bool:
        """True when the segment's azimuths close a full circle."""
        if self.kind not in ("planar", "grid"):
            return False
        n = self.ranges.shape[-1]
        return bool(n > 1 and abs(n * self.angle_increment_rad) >= _TWO_PI - 1e-9)

    def transformed(self, rotation: FloatArray, offset: FloatArray) -> Segment:
        """This segment seen from a frame where body points p map to rotation @ p + offset."""
        return Segment(
            kind=self.kind,
            ranges=self.ranges,
            sensor_dirs=self.sensor_dirs,
            rotation=rotation @ self.rotation,
            offset=rotation @ self.offset + offset,
            coverage_rad=self.coverage_rad,
            angle_min_rad=self.angle_min_rad,
            angle_increment_rad=self.angle_increment_rad,
            elevation_min_rad=self.elevation_min_rad,
            elevation_increment_rad=self.elevation_increment_rad,
        )

    # -- nearest returns -------------------------------------------------------------------

    def nearest_returns(self, window_rad: float, below_m: float) -> tuple[FloatArray, FloatArray]:
        """Body directions and lambdas of `local_minima` (computed once per segment)."""
        key = (window_rad, below_m)
        hit = self._nearest.get(key)
        if hit is None:
            idx = self.local_minima(window_rad, below_m)
            hit = (self.directions_at(idx), self.lambdas[idx])
            self._nearest[key] = hit
        return hit

    def coverage_parts(self) -> tuple[FloatArray, FloatArray, bool, bool, bool]:
        """(arc_lo, arc_hi, up, down, any valid) of this segment (computed once)."""
        if not self._coverage:
            lo, hi = _horizontal_arcs(self)
            self._coverage.append((lo, hi, self.observes((0.0, 0.0, 1.0)),
                                   self.observes((0.0, 0.0, -1.0)), bool(self.valid.any())))
        return self._coverage[0]

    def local_minima(self, window_rad: float, below_m: float) -> npt.NDArray[np.int64]:
        """Indices of rays that are the nearest return within `window_rad` and below `below_m`."""
        lam = np.where(self.valid, self.lambdas, np.inf)
        cand = lam < below_m
        if not cand.any():
            return np.zeros(0, dtype=np.int64)
        if lam.size == 1:  # a single-beam ranger: its one return is its nearest
            return np.zeros(1, dtype=np.int64)
        if self.kind == "planar" and self.angle_increment_rad != 0.0:
            w = math.ceil(window_rad / abs(self.angle_increment_rad))
            wmin = sliding_min(lam, w, wrap=self.wraps)
            mask = cand & (lam == wmin)
            return np.flatnonzero(_run_middles(mask, lam))
        if self.kind == "grid":
            grid = lam.reshape(self.ranges.shape)
            wa = math.ceil(window_rad / abs(self.angle_increment_rad))
            we = math.ceil(window_rad / abs(self.elevation_increment_rad))
            wmin = sliding_min(sliding_min(grid, wa, axis=1, wrap=self.wraps), we, axis=0)
            mask = cand.reshape(grid.shape) & (grid == wmin)
            return np.flatnonzero(_run_middles(mask, grid))
        # loose rays: compare candidates pairwise; ties go to the lower index
        idx = np.flatnonzero(cand)
        d = self.directions[idx]
        lv = lam[idx]
        cos_w = math.cos(window_rad)
        keep = np.ones(idx.size, dtype=bool)
        for start in range(0, idx.size, 512):
            stop = min(start + 512, idx.size)
            near = (d[start:stop] @ d.T) >= cos_w
            lower = lv[None, :] < lv[start:stop, None]
            tie = (lv[None, :] == lv[start:stop, None]) & (
                np.arange(idx.size)[None, :] < np.arange(start, stop)[:, None]
            )
            keep[start:stop] = ~np.any(near & (lower | tie), axis=1)
        return idx[keep]

    # -- observed bearings -----------------------------------------------------------------

    def _valid_between(self, lo: int, hi: int) -> bool:
        n = self.size
        lo, hi = max(lo, 0), min(hi, n - 1)
        return hi >= lo and self._cum_list[hi + 1] - self._cum_list[lo] > 0

    def _grid_valid_between(self, r0: int, r1: int, c0: int, c1: int) -> bool:
        rows, cols = self.ranges.shape
        r0, r1 = max(r0, 0), min(r1, rows - 1)
        c0, c1 = max(c0, 0), min(c1, cols - 1)
        if r1 < r0 or c1 < c0:
            return False
        return bool(self._valid_grid[r0 : r1 + 1, c0 : c1 + 1].any())

    def observes(self, eta_body: Sequence[float] | FloatArray) -> bool:
        """True if some valid ray of this segment lies within coverage_rad of the bearing."""
        ex, ey, ez = float(eta_body[0]), float(eta_body[1]), float(eta_body[2])
        r0, r1, r2 = self._rt
        sx = r0[0] * ex + r0[1] * ey + r0[2] * ez
        sy = r1[0] * ex + r1[1] * ey + r1[2] * ez
        sz = r2[0] * ex + r2[1] * ey + r2[2] * ez
        c = self.coverage_rad
        if self.kind == "rays" or (self.kind == "planar" and self.angle_increment_rad == 0.0):
            if self.lambdas.size == 1:  # a single beam: plain floats
                if not self.valid[0]:
                    return False
                (dx, dy, dz), = self.sensor_dirs.tolist()
                return bool(dx * sx + dy * sy + dz * sz >= self._cos_c)
            dots = self.sensor_dirs[self.valid] @ np.array([sx, sy, sz])
            return bool(dots.size) and float(dots.max()) >= self._cos_c
        if self.kind == "planar":
            if abs(sz) > self._sin_c:
                return False
            half = math.acos(min(1.0, self._cos_c / math.sqrt(max(1.0 - sz * sz, 1e-24))))
            inc = self.angle_increment_rad
            rel = (math.atan2(sy, sx) - self.angle_min_rad) % _TWO_PI  # in [0, 2 pi)
            if self._valid_between(
                math.ceil((rel - half) / inc - 1e-9), math.floor((rel + half) / inc + 1e-9)
            ):
                return True
            if rel + half > math.pi:  # the window may reach rays below angle_min
                rel -= _TWO_PI
                return self._valid_between(
                    math.ceil((rel - half) / inc - 1e-9), math.floor((rel + half) / inc + 1e-9)
                )
            return False
        el = math.asin(max(-1.0, min(1.0, sz)))
        az = math.atan2(sy, sx)
        # grid: rows are elevations, columns azimuths; a box of +-c around the bearing
        ei = self.elevation_increment_rad
        row_lo = math.ceil((el - c - self.elevation_min_rad) / ei - 1e-9)
        row_hi = math.floor((el + c - self.elevation_min_rad) / ei + 1e-9)
        half = c / max(math.cos(el), 1e-3)
        inc = self.angle_increment_rad
        for k in (-1, 0, 1):
            a = az + k * _TWO_PI
            c0 = math.ceil((a - half - self.angle_min_rad) / inc - 1e-9)
            c1 = math.floor((a + half - self.angle_min_rad) / inc + 1e-9)
            if self._grid_valid_between(row_lo, row_hi, c0, c1):
                return True
        return False

    def nearest_lambda(self, eta_body: FloatArray) -> float:
        """Range of the valid ray nearest to the bearing (nan if no valid ray)."""
        if not self.valid.any():
            return math.nan
        dots = np.where(self.valid, self.directions @ eta_body, -np.inf)
        i = int(np.argmax(dots))
        return float(self.lambdas[i])


def _merge_arcs(lo: FloatArray, hi: FloatArray) -> list[tuple[float, float]]:
    """Union of azimuth arcs [lo_i, hi_i] (radians, any turn) as sorted disjoint arcs in
    [0, 2 pi), an arc across azimuth 0 given with a negative start; [(0, 2 pi)] for all round."""
    if lo.size == 0:
        return []
    if float(np.max(hi - lo)) >= _TWO_PI:
        return [(0.0, _TWO_PI)]
    shift = np.floor(lo / _TWO_PI) * _TWO_PI
    pieces: list[tuple[float, float]] = []
    for a, b in zip((lo - shift).tolist(), (hi - shift).tolist(), strict=True):  # a in [0, 2 pi)
        if b > _TWO_PI:  # split an arc across 2 pi
            pieces += [(a, _TWO_PI), (0.0, b - _TWO_PI)]
        else:
            pieces.append((a, b))
    pieces.sort()
    arcs = [pieces[0]]
    for a, b in pieces[1:]:
        last_a, last_b = arcs[-1]
        if a <= last_b:
            if b > last_b:
                arcs[-1] = (last_a, b)
        else:
            arcs.append((a, b))
    if len(arcs) == 1 and arcs[0][0] <= 0.0 and arcs[0][1] >= _TWO_PI:
        return [(0.0, _TWO_PI)]
    if len(arcs) > 1 and arcs[0][0] <= 0.0 and arcs[-1][1] >= _TWO_PI:
        arcs[0] = (arcs[-1][0] - _TWO_PI, arcs[0][1])  # one arc across azimuth 0
        arcs.pop()
    return arcs


def _uniform_arcs(
    cols: npt.NDArray[np.int64], az0: float, inc: float, sign: float, c: float
) -> tuple[FloatArray, FloatArray]:
    """Arcs of rays at body azimuths az0 + sign * inc * k (k in `cols`, sorted), each +-c wide."""
    if cols.size == 0:
        return np.zeros(0), np.zeros(0)
    gap = np.flatnonzero(np.diff(cols) * inc > 2.0 * c)  # ray arcs that do not touch
    first = cols[np.concatenate([[0], gap + 1])]
    last = cols[np.concatenate([gap, [cols.size - 1]])]
    a, b = az0 + sign * inc * first, az0 + sign * inc * last
    return np.minimum(a, b) - c, np.maximum(a, b) + c


def _horizontal_arcs(seg: Segment) -> tuple[FloatArray, FloatArray]:
    """Body azimuth arcs (lo, hi) that the segment observes at elevation 0."""
    rot, c = seg.rotation, seg.coverage_rad
    empty = np.zeros(0)
    if not seg.valid.any():
        return empty, empty
    upright = abs(abs(float(rot[2, 2])) - 1.0) < 1e-9  # sensor z along body +-z
    yaw = math.atan2(float(rot[1, 0]), float(rot[0, 0]))
    sign = 1.0 if float(rot[2, 2]) > 0.0 else -1.0
    if seg.kind == "planar" and seg.angle_increment_rad != 0.0 and upright:
        # observes() at elevation 0 takes each valid ray's +-c
        return _uniform_arcs(np.flatnonzero(seg.valid), yaw + sign * seg.angle_min_rad,
                             seg.angle_increment_rad, sign, c)
    beam = seg.kind == "rays" or (seg.kind == "planar" and seg.angle_increment_rad == 0.0)
    if beam and seg.size == 1:  # a single-beam ranger (its one ray is valid): plain floats
        sx, sy, sz = seg.sensor_dirs[0].tolist()
        r0, r1 = rot[0].tolist(), rot[1].tolist()
        dx = r0[0] * sx + r0[1] * sy + r0[2] * sz
        dy = r1[0] * sx + r1[1] * sy + r1[2] * sz
        cos_el1 = math.hypot(dx, dy)
        if not cos_el1 > math.cos(c):  # not within c of the horizontal plane
            return empty, empty
        az1 = math.atan2(dy, dx)
        half1 = math.acos(min(1.0, math.cos(c) / cos_el1))
        return np.array([az1 - half1]), np.array([az1 + half1])
    if beam:
        d = seg.sensor_dirs[seg.valid] @ rot.T
        cos_el = np.hypot(d[:, 0], d[:, 1])
        near = cos_el > math.cos(c)  # within c of the horizontal plane
        if not np.any(near):
            return empty, empty
        az = np.arctan2(d[near, 1], d[near, 0])
        half = np.arccos(np.minimum(1.0, math.cos(c) / cos_el[near]))
        return az - half, az + half
    if seg.kind == "grid" and sign > 0.0 and upright:
        e0, ei = seg.elevation_min_rad, seg.elevation_increment_rad
        rows = seg.ranges.shape[0]
        r0 = max(math.ceil((-c - e0) / ei - 1e-9), 0)
        r1 = min(math.floor((c - e0) / ei + 1e-9), rows - 1)
        if r1 < r0:
            return empty, empty
        cols = np.flatnonzero(np.any(seg.valid.reshape(seg.ranges.shape)[r0 : r1 + 1], axis=0))
        return _uniform_arcs(cols, yaw + seg.angle_min_rad, seg.angle_increment_rad, 1.0, c)
    # any other mounting: sample the segment's own coverage test every 0.25 deg
    step = math.radians(0.25)
    az = step * np.arange(round(_TWO_PI / step))
    seen = np.array([seg.observes((math.cos(a), math.sin(a), 0.0)) for a in az])
    return az[seen] - step / 2, az[seen] + step / 2


@dataclass(frozen=True, eq=False)
class Coverage:
    """What a field observes, prepared for the tick: horizontal arcs and the vertical axis.

    `arc_lo`/`arc_hi`: sorted disjoint azimuth arcs (radians) observed at elevation 0, in
    [0, 2 pi) but for one arc across azimuth 0, which starts below 0. `up`, `down`: whether
    the bearings +z and -z are observed; `blind`: no valid ray at all (an empty field).
    """

    arc_lo: tuple[float, ...]
    arc_hi: tuple[float, ...]
    up: bool
    down: bool
    blind: bool = False
    all_round: bool = field(init=False)  # every horizontal bearing observed

    def __post_init__(self) -> None:
        full = len(self.arc_lo) == 1 and self.arc_hi[0] - self.arc_lo[0] >= _TWO_PI
        object.__setattr__(self, "all_round", full)

    def narrowest_half_width_rad(self) -> float:
        """Half the width of the narrowest observed arc (inf if none or all round)."""
        if not self.arc_lo or self.all_round:
            return math.inf
        return min(0.5 * (b - a) for a, b in zip(self.arc_lo, self.arc_hi, strict=True))

    def weight(self, azimuth_rad: float, margin_rad: float) -> float:
        """w in [0, 1]: 0 outside the observed arcs, 1 deeper than the margin inside one.

        The margin of an arc narrower than two margins is its half width, so a narrow beam
        passes in full at its centre. Continuous, with slope at most 1 / margin.
        """
        lo, hi = self.arc_lo, self.arc_hi
        if not lo:
            return 0.0
        if self.all_round:
            return 1.0
        x = azimuth_rad % _TWO_PI
        i = bisect_right(lo, x) - 1
        if i < 0 or x > hi[i]:
            if lo[0] < 0.0 and x - _TWO_PI >= lo[0]:
                i, x = 0, x - _TWO_PI  # inside the arc across azimuth 0
            else:
                return 0.0
        a, b = lo[i], hi[i]
        half = 0.5 * (b - a)
        m = margin_rad if margin_rad < half else half  # comparisons: min() costs more here
        if m <= 0.0:
            return 0.0
        w, w_hi = (x - a) / m, (b - x) / m
        if w_hi < w:
            w = w_hi
        return 1.0 if w > 1.0 else w


@dataclass(frozen=True, eq=False)
class Constraints:
    """Strict-mode half-spaces <v, n_j> <= b_j, prepared for one field and one parameter set."""

    normals: FloatArray  # (m, 3)
    lambdas: FloatArray  # (m,)
    bounds: FloatArray  # (m,) b_j = v_max (lambda_j - d_sf) / d_th
    rows: tuple[tuple[float, float, float, float], ...]  # (nx, ny, nz, b) as floats for the tick
    # the same with every b_j < 0 raised to 0: C+, which always holds v = 0
    rows_nonneg: tuple[tuple[float, float, float, float], ...]


class RangeField:
    """Rays (eta_i, lambda_i) in the body frame, fused from one or more sensors."""

    __slots__ = ("_cache", "_coverage", "_last", "segments")

    def __init__(
        self,
        directions: npt.ArrayLike | None = None,
        ranges: npt.ArrayLike | None = None,
        *,
        coverage_rad: float = DEFAULT_COVERAGE_RAD,
        segments: Sequence[Segment] | None = None,
    ) -> None:
        """Loose rays: `directions` (N, 3) unit vectors in the body frame, `ranges` (N,) metres."""
        self._cache: dict[tuple[float, float, float, float], Constraints] = {}
        self._coverage: Coverage | None = None
        self._last: tuple[object, Constraints] | None = None  # (params, their constraints)
        if segments is not None:
            if directions is not None or ranges is not None:
                raise ValueError("RangeField: give either rays or segments, not both")
            self.segments: tuple[Segment, ...] = tuple(segments)
            return
        if directions is None or ranges is None:
            raise ValueError("RangeField: directions and ranges are required")
        d = np.asarray(directions, dtype=np.float64)
        r = np.asarray(ranges, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3:
            raise ValueError(f"RangeField.directions: expected shape (N, 3), got {d.shape}")
        if r.shape != (d.shape[0],):
            raise ValueError(f"RangeField.ranges: expected shape ({d.shape[0]},), got {r.shape}")
        if not np.all(np.isfinite(d)):
            raise ValueError("RangeField.directions: must be finite")
        norms = np.linalg.norm(d, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            raise ValueError("RangeField.directions: rows must be unit vectors")
        seg = Segment(
            kind="rays",
            ranges=r.copy(),
            sensor_dirs=d / norms[:, None],
            rotation=np.eye(3),
            offset=np.zeros(3),
            coverage_rad=_check_coverage(coverage_rad, "RangeField"),
        )
        self.segments = (seg,) if r.size else ()

    # -- constructors ----------------------------------------------------------------------

    @classmethod
    def from_planar_scan(
        cls,
        ranges: npt.ArrayLike,
        *,
        angle_min: float,
        angle_increment: float,
        offset: npt.ArrayLike | None = None,
        rotation: npt.ArrayLike | None = None,
        fov: tuple[float, float] | None = None,
        coverage_rad: float = DEFAULT_COVERAGE_RAD,
        as_columns: bool = True,
    ) -> RangeField:
        """A planar scan: ray i at angle_min + i * angle_increment (ccw, in the sensor's x-y plane).

        `offset` and `rotation` give the sensor's mounting in the body frame; `fov` keeps only
        rays whose sensor angle lies in [fov[0], fov[1]] (the rest are not part of the field).
        `as_columns`: a planar scan sees one slice of the world; each return is taken as an
        edge perpendicular to the scan plane (the 2-D assumption of PX4's and ArduPilot's
        collision prevention), so ranges and bearings are measured in the plane through the
        body origin. A laser mounted above the centre then gives horizontal constraints, not
        ones tilted towards the slice, and the in-plane range is never longer than the 3-D one.
        """
        where = "RangeField.from_planar_scan"
        r = np.asarray(ranges, dtype=np.float64).reshape(-1)
        if r.size == 0:
            raise ValueError(f"{where}: ranges must not be empty")
        a0 = _check_angle("angle_min", angle_min, where)
        inc = _check_angle("angle_increment", angle_increment, where)
        if inc < 0.0:
            r, a0, inc = r[::-1].copy(), a0 + inc * (r.size - 1), -inc
        if fov is not None:
            lo, hi = (_check_angle("fov", x, where) for x in fov)
            if hi < lo:
                raise ValueError(f"{where}: fov must be (min, max) with min <= max")
            angles = a0 + inc * np.arange(r.size)
            keep = np.flatnonzero((angles >= lo - 1e-12) & (angles <= hi + 1e-12))
            if keep.size == 0:
                raise ValueError(f"{where}: no ray lies inside the field of view {fov}")
            r = r[keep[0] : keep[-1] + 1]
            a0 = float(angles[keep[0]])
        dirs = _planar_dirs(a0, inc, r.size)
        rot = _as_rotation(rotation, where)
        off = _as_offset(offset, where)
        if as_columns:
            normal = rot[:, 2]  # the scan plane's normal in the body frame
            off = off - float(off @ normal) * normal
        seg = Segment(
            kind="planar",
            ranges=r.copy(),
            sensor_dirs=dirs,
            rotation=rot,
            offset=off,
            coverage_rad=_check_coverage(coverage_rad, where),
            angle_min_rad=a0,
            angle_increment_rad=inc,
        )
        return cls(segments=(seg,))

    @classmethod
    def from_grid(
        cls,
        ranges: npt.ArrayLike,
        *,
        azimuth_min: float,
        azimuth_increment: float,
        elevation_min: float,
        elevation_increment: float,
        offset: npt.ArrayLike | None = None,
        rotation: npt.ArrayLike | None = None,
        coverage_rad: float = DEFAULT_COVERAGE_RAD,
    ) -> RangeField:
        """An azimuth-elevation grid (3-D lidar, depth image): ranges[elevation, azimuth]."""
        where = "RangeField.from_grid"
        r = np.asarray(ranges, dtype=np.float64)
        if r.ndim != 2 or r.size == 0:
            raise ValueError(f"{where}: ranges must be a non-empty 2-D array (rows, cols)")
        a0 = _check_angle("azimuth_min", azimuth_min, where)
        ai = _check_angle("azimuth_increment", azimuth_increment, where)
        e0 = _check_angle("elevation_min", elevation_min, where)
        ei = _check_angle("elevation_increment", elevation_increment, where)
        if ai <= 0.0 or ei <= 0.0:
            raise ValueError(f"{where}: azimuth_increment and elevation_increment must be > 0")
        elev = e0 + ei * np.arange(r.shape[0])
        if elev[0] < -math.pi / 2 - 1e-9 or elev[-1] > math.pi / 2 + 1e-9:
            raise ValueError(f"{where}: elevations must lie within [-pi/2, pi/2]")
        dirs = np.zeros((0, 3))  # from the angles, ray by ray when asked (sensor_dirs_at)
        seg = Segment(
            kind="grid",
            ranges=r.copy(),
            sensor_dirs=dirs,
            rotation=_as_rotation(rotation, where),
            offset=_as_offset(offset, where),
            coverage_rad=_check_coverage(coverage_rad, where),
            angle_min_rad=a0,
            angle_increment_rad=ai,
            elevation_min_rad=e0,
            elevation_increment_rad=ei,
        )
        return cls(segments=(seg,))

    @classmethod
    def fuse(cls, fields: Iterable[RangeField]) -> RangeField:
        """One field holding the rays of all `fields` (each keeps its own structure)."""
        segs: list[Segment] = []
        for f in fields:
            segs.extend(f.segments)
        return cls(segments=segs)

    @classmethod
    def empty(cls) -> RangeField:
        """A field with no rays: every bearing is unobserved."""
        return cls(segments=())

    def transformed(self, rotation: npt.ArrayLike, offset: npt.ArrayLike) -> RangeField:
        """The same returns in a frame where old body points p become rotation @ p + offset.

        Latency compensation uses it: a scan taken before the vehicle moved by dx and turned by
        R is seen from the new pose with rotation R^T and offset -R^T dx.
        """
        rot = _as_rotation(rotation, "RangeField.transformed")
        off = _as_offset(offset, "RangeField.transformed")
        return RangeField(segments=[s.transformed(rot, off) for s in self.segments])

    # -- queries ---------------------------------------------------------------------------

    def __len__(self) -> int:
        return sum(s.size for s in self.segments)

    @property
    def directions(self) -> FloatArray:
        """(N, 3) body-frame bearings of all rays."""
        if not self.segments:
            return np.zeros((0, 3))
        return np.concatenate([s.directions for s in self.segments])

    @property
    def lambdas(self) -> FloatArray:
        """(N,) body-frame ranges of all rays (inf = free, nan = invalid)."""
        if not self.segments:
            return np.zeros(0)
        return np.concatenate([s.lambdas for s in self.segments])

    def observes(self, eta: Sequence[float] | FloatArray) -> bool:
        """True if a valid ray of some sensor covers the unit bearing `eta`."""
        for s in self.segments:
            if s.observes(eta):
                return True
        return False

    def lambda_along(self, eta: FloatArray) -> float:
        """lambda(theta, phi) of the paper: the nearest ray's range; nan if unobserved.

        Where sensors overlap, the smallest of their ranges is taken.
        """
        best = math.nan
        for s in self.segments:
            if s.observes(eta):
                lam = s.nearest_lambda(eta)
                if math.isnan(best) or lam < best:
                    best = lam
        return best

    def coverage(self) -> Coverage:
        """The observed horizontal arcs and vertical axis, computed once per field."""
        cov = self._coverage
        if cov is None:
            parts = [seg.coverage_parts() for seg in self.segments]
            arcs = (_merge_arcs(np.concatenate([p[0] for p in parts]),
                                np.concatenate([p[1] for p in parts])) if parts else [])
            cov = Coverage(
                arc_lo=tuple(a for a, _ in arcs),
                arc_hi=tuple(b for _, b in arcs),
                up=any(p[2] for p in parts),
                down=any(p[3] for p in parts),
                blind=not any(p[4] for p in parts),
            )
            self._coverage = cov
        return cov

    def min_range(self) -> float:
        """Smallest valid range in the field (inf if none)."""
        lam = self.lambdas
        ok = lam[~np.isnan(lam)]
        return float(ok.min()) if ok.size else math.inf

    def constraints_for(self, params: DKBParams) -> Constraints:
        """constraints() for a parameter set; the last one asked for is kept for the tick."""
        last = self._last
        if last is not None and last[0] is params:
            return last[1]
        cons = self.constraints(
            v_max=params.v_max, d_sf=params.d_sf, d_th=params.d_th,
            window_rad=params.minima_window_rad,
        )
        self._last = (params, cons)
        return cons

    def constraints(
        self, *, v_max: float, d_sf: float, d_th: float, window_rad: float
    ) -> Constraints:
        """Strict-mode constraints: one per locally nearest return with lambda < d_sf + d_th."""
        key = (v_max, d_sf, d_th, window_rad)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        below = d_sf + d_th  # farther returns are implied by |v| <= v_max
        normals, lambdas = [], []
        for s in self.segments:
            dirs, lam_s = s.nearest_returns(window_rad, below)
            normals.append(dirs)
            lambdas.append(lam_s)
        n = np.concatenate(normals) if normals else np.zeros((0, 3))
        lam = np.concatenate(lambdas) if lambdas else np.zeros(0)
        b = v_max * (lam - d_sf) / d_th
        rows = tuple(
            (x, y, z, bb) for (x, y, z), bb in zip(n.tolist(), b.tolist(), strict=True)
        )
        rows_nonneg = tuple((x, y, z, bb if bb > 0.0 else 0.0) for x, y, z, bb in rows)
        prepared = Constraints(
            normals=n, lambdas=lam, bounds=b, rows=rows, rows_nonneg=rows_nonneg
        )
        self.coverage()
        self._cache[key] = prepared
        return prepared
