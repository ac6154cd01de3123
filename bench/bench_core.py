"""Benchmark of the DKB core: one joystick tick and one field build.

tick: command_velocity + servo_reference, strict mode, on a 1081-ray scan (the Hokuyo at
0.25 deg over 270 deg) of a corridor with a box, obstacles inside d_sf + d_th; the pushes
point all round, so the unobserved blend acts on those into the rear blind sector.
field build: a 16 x 1800 = 28,800-ray 3-D field (a VLP-16 at 0.2 deg) in a cluttered room,
built from ranges and prepared (constraints and the observed arcs) for one parameter set.

    python bench/bench_core.py [--json] [--ticks N] [--write-docs]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time

import numpy as np
import numpy.typing as npt
from docs_block import DOCS, write_block

from dkb_common import DKBParams, RangeField, command_velocity, servo_reference

FloatArray = npt.NDArray[np.float64]
PARAMS = DKBParams(k1=0.05, k2=0.1, v_max=0.5, d_sf=0.6, d_th=1.0)


def _planes_range(dirs: FloatArray, planes: list[tuple[FloatArray, float]]) -> FloatArray:
    """Range from the origin along each direction to the nearest of the planes <p, m> = d."""
    out = np.full(dirs.shape[0], np.inf)
    for m, d in planes:
        rate = dirs @ m
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(rate > 1e-12, d / rate, np.inf)
        out = np.minimum(out, t)
    return out


def _box_range(dirs: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Slab-method range from the origin to an axis-aligned box outside it."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = lo / dirs, hi / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf)


def corridor_scan() -> RangeField:
    angles = math.radians(-135.0) + math.radians(0.25) * np.arange(1081)
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    walls = [
        (np.array([0.0, 1.0, 0.0]), 0.9),  # left wall
        (np.array([0.0, -1.0, 0.0]), 1.1),  # right wall
        (np.array([1.0, 0.0, 0.0]), 2.5),  # end wall
    ]
    r = np.minimum(
        _planes_range(dirs, walls),
        _box_range(dirs, np.array([1.0, -0.5, -1.0]), np.array([1.4, -0.1, 1.0])),
    )
    r[r > 4.0] = np.inf
    inc = float(angles[1] - angles[0])
    return RangeField.from_planar_scan(r, angle_min=float(angles[0]), angle_increment=inc)


def room_grid_ranges() -> tuple[FloatArray, dict[str, float]]:
    az = np.radians(0.2) * np.arange(1800)
    el = np.radians(-15.0 + 2.0 * np.arange(16))
    ce = np.cos(el)[:, None]
    dirs = np.stack(
        [
            (ce * np.cos(az)[None, :]).ravel(),
            (ce * np.sin(az)[None, :]).ravel(),
            np.broadcast_to(np.sin(el)[:, None], (16, 1800)).ravel(),
        ],
        axis=1,
    )
    room = [(np.array(m, dtype=np.float64), d) for m, d in [
        ((1, 0, 0), 2.4), ((-1, 0, 0), 2.4), ((0, 1, 0), 1.3), ((0, -1, 0), 3.5),
        ((0, 0, 1), 0.9), ((0, 0, -1), 0.9),
    ]]
    r = _planes_range(dirs, room)
    for lo, hi in [((0.8, 0.4, -0.9), (1.2, 0.8, 0.9)), ((-1.5, -1.0, -0.9), (-1.1, -0.6, 0.3))]:
        r = np.minimum(r, _box_range(dirs, np.array(lo, float), np.array(hi, float)))
    meta = {
        "azimuth_min": 0.0,
        "azimuth_increment": float(np.radians(0.2)),
        "elevation_min": float(np.radians(-15.0)),
        "elevation_increment": float(np.radians(2.0)),
    }
    return r.reshape(16, 1800), meta


def bench_tick(n_ticks: int) -> dict[str, float]:
    field = corridor_scan()
    cons = field.constraints(v_max=PARAMS.v_max, d_sf=PARAMS.d_sf, d_th=PARAMS.d_th,
                             window_rad=PARAMS.minima_window_rad)
    rng = np.random.default_rng(7)
    forces = rng.normal(size=(n_ticks, 3)) * 6.0
    forces[:, 2] *= 0.05
    vels = rng.normal(size=(n_ticks, 3)) * 0.25
    vels[:, 2] = 0.0
    for i in range(200):  # warm up
        command_velocity(forces[i], field, PARAMS)
        servo_reference(vels[i], field, PARAMS)
    samples = np.empty(n_ticks)
    clock = time.perf_counter_ns
    for i in range(n_ticks):
        t0 = clock()
        command_velocity(forces[i], field, PARAMS)
        servo_reference(vels[i], field, PARAMS)
        samples[i] = clock() - t0
    us = samples / 1e3
    return {
        "tick_p50_us": round(float(np.percentile(us, 50)), 2),
        "tick_p99_us": round(float(np.percentile(us, 99)), 2),
        "tick_max_us": round(float(us.max()), 2),
        "tick_constraints": len(cons.rows),
        "tick_rays": len(field),
    }


def bench_field_build(repeats: int = 50) -> dict[str, float]:
    ranges, meta = room_grid_ranges()
    times = []
    n_cons = 0
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        f = RangeField.from_grid(ranges, **meta)
        cons = f.constraints(v_max=PARAMS.v_max, d_sf=PARAMS.d_sf, d_th=PARAMS.d_th,
                             window_rad=PARAMS.minima_window_rad)
        times.append(time.perf_counter_ns() - t0)
        n_cons = len(cons.rows)
    ms = np.array(times) / 1e6
    scan = corridor_scan_ranges_build(repeats)
    return {
        "field_build_ms_28800": round(float(np.median(ms)), 3),
        "field_build_ms_28800_p90": round(float(np.percentile(ms, 90)), 3),
        "field_28800_constraints": n_cons,
        **scan,
    }


def corridor_scan_ranges_build(repeats: int) -> dict[str, float]:
    f = corridor_scan()
    seg = f.segments[0]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        g = RangeField.from_planar_scan(seg.ranges, angle_min=seg.angle_min_rad,
                                        angle_increment=seg.angle_increment_rad)
        g.constraints(v_max=PARAMS.v_max, d_sf=PARAMS.d_sf, d_th=PARAMS.d_th,
                      window_rad=PARAMS.minima_window_rad)
        times.append(time.perf_counter_ns() - t0)
    return {"field_build_ms_1081": round(float(np.median(times)) / 1e6, 3)}


def write_docs(results: dict[str, object]) -> None:
    write_block("bench_core", "DKB core", [
        f"Measured by `python bench/bench_core.py --write-docs` on {results['machine']}:",
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| joystick tick p50 (strict, 1081 rays, {results['tick_constraints']} constraints)"
        f" | {results['tick_p50_us']} us | |",
        f"| joystick tick p99 | {results['tick_p99_us']} us | <= 20 us |",
        f"| 28,800-ray field built and prepared (median) | {results['field_build_ms_28800']} ms"
        " | <= 1.0 ms |",
        f"| 1081-ray scan built and prepared (median) | {results['field_build_ms_1081']} ms"
        " | |",
    ])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--ticks", type=int, default=20000, help="ticks to time (default 20000)")
    ap.add_argument("--write-docs", action="store_true", help=f"record the figures in {DOCS.name}")
    args = ap.parse_args()
    if args.ticks < 100:
        ap.error("--ticks must be >= 100")
    results: dict[str, object] = {
        **bench_tick(args.ticks),
        **bench_field_build(),
        "machine": f"{platform.machine()}, {platform.python_implementation()} "
        f"{platform.python_version()}, numpy {np.__version__}",
    }
    if args.write_docs:
        write_docs(results)
    if args.json:
        print(json.dumps(results))
    else:
        for k, v in results.items():
            print(f"{k:28s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
