"""Sim only: the clocks of a simulated flight's two hosts and the laser, as config tables, and
the report's `clock` object from the services' statuses.

`clock_tables` gives, per service, the tables to merge into its config: the vehicle side's
`[host_clock]` (one `epoch_ns` for all, so they read one vehicle clock), laser_sim's timer
offset and skew, and the base side's `[vehicle_host_clock]` (the truth its status compares
the offset estimate with). `clock_report` reads the estimate's error from their statuses.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

from dkb_common.config import HostClockConfig
from dkb_common.protocols.scip import TIMER_WRAP_MS
from dkb_common.wire.messages import ServiceStatus
from dkb_common.wire.status import BoundaryStats, JoystickStats, SensorPublisherStats

VEHICLE_SIDE = ("vehicle_sim", "laser_sim", "sensor_publisher", "velocity_executor")
ESTIMATORS = ("boundary", "joystick")  # base-side services that estimate the vehicle clock
BASE_SIDE = (*ESTIMATORS, "haptic_sim")
BASE_ERROR_MS = 1.0  # the tolerance: 1 ms + half the delay asymmetry


def clock_tables(
    *,
    vehicle_clock_offset_s: float = 0.0,
    vehicle_clock_drift_ppm: float = 0.0,
    laser_clock_offset_ms: int = 0,
    laser_clock_skew_ppm: float = 0.0,
    epoch_ns: int | None = None,
) -> dict[str, dict[str, Any]]:
    """Service name -> tables to merge into its config (every service of both sides).

    `epoch_ns` (default: now) is the monotonic instant the vehicle clock's drift counts
    from. ValueError naming the value if it is out of range or would make the vehicle clock
    read below 0.
    """
    epoch = time.monotonic_ns() if epoch_ns is None else epoch_ns
    try:
        host = HostClockConfig(offset_s=vehicle_clock_offset_s,
                               drift_ppm=vehicle_clock_drift_ppm, epoch_ns=epoch)
    except ValueError as e:
        raise ValueError(f"vehicle_clock_{e}") from None
    if time.monotonic_ns() + vehicle_clock_offset_s * 1e9 < 0:
        raise ValueError(f"vehicle_clock_offset_s: {vehicle_clock_offset_s:g} puts the vehicle "
                         f"clock before 0 (this machine's monotonic clock is at "
                         f"{time.monotonic_ns() / 1e9:.0f} s)")
    if not -10_000.0 <= laser_clock_skew_ppm <= 10_000.0:
        raise ValueError(f"laser_clock_skew_ppm: {laser_clock_skew_ppm!r} not in "
                         "[-10000, 10000]")
    table = {"offset_s": host.offset_s, "drift_ppm": host.drift_ppm, "epoch_ns": host.epoch_ns}
    out: dict[str, dict[str, Any]] = {name: {"host_clock": dict(table)} for name in VEHICLE_SIDE}
    out["laser_sim"].update(clock_offset_ms=laser_clock_offset_ms % TIMER_WRAP_MS,
                            clock_skew_ppm=float(laser_clock_skew_ppm))
    for name in BASE_SIDE:
        out[name] = {}
    for name in ESTIMATORS:
        out[name]["vehicle_host_clock"] = dict(table)
    return out


def clock_report(
    statuses: Iterable[ServiceStatus],
    *,
    vehicle_clock_offset_s: float,
    vehicle_clock_drift_ppm: float,
    laser_clock_offset_ms: int = 0,
    laser_clock_skew_ppm: float = 0.0,
    asymmetry_ms: float | None = None,
) -> dict[str, Any]:
    """The report's `clock` object from statuses polled over the flight (in time order).

    offset_error_ms: the largest |estimate - truth| after the start-up exchanges, over the
    estimating services and every status given (each keeps its own maximum, so the last
    status of each suffices unless it restarted), or the last |error| if larger;
    offset_error_last_ms: the largest |error| of the last statuses. With `asymmetry_ms` (the
    link's uplink minus downlink delay) also the limit, 1 ms + half of it, and whether it held.
    """
    last: dict[str, ServiceStatus] = {}
    maxes: list[float] = []
    for st in statuses:
        last[st.service] = st
        if st.service in ESTIMATORS and isinstance(st.stats, BoundaryStats | JoystickStats):
            m = st.stats.clock.offset_error_max_ms
            if m is not None:
                maxes.append(m)
    per: dict[str, dict[str, Any]] = {}
    for name in ESTIMATORS:
        s = last.get(name)
        stats = s.stats if s is not None else None
        if not isinstance(stats, BoundaryStats | JoystickStats):
            continue
        c = stats.clock
        per[name] = {
            "synced": c.synced,
            "syncs": c.syncs,
            "offset_error_ms": _r(c.offset_error_ms),
            "offset_error_max_ms": _r(c.offset_error_max_ms),
            "drift_ppm": _r(c.drift_ppm),
            "rtt_ms": _r(c.rtt_ms),
            "uncertainty_ms": _r(c.uncertainty_ms),
        }
    lasts = [abs(v["offset_error_ms"]) for v in per.values() if v["offset_error_ms"] is not None]
    js = per.get("joystick") or next(iter(per.values()), None)
    out: dict[str, Any] = {
        "offset_s": vehicle_clock_offset_s,
        "drift_ppm": vehicle_clock_drift_ppm,
        "offset_error_ms": _r(max(maxes + lasts)) if maxes or lasts else None,
        "offset_error_last_ms": _r(max(lasts)) if lasts else None,
        "drift_estimate_ppm": None if js is None else js["drift_ppm"],
        "rtt_ms": None if js is None else js["rtt_ms"],
        "services": per,
        "laser": _laser(last.get("sensor_publisher"), laser_clock_offset_ms,
                        laser_clock_skew_ppm),
    }
    if asymmetry_ms is not None:
        limit = BASE_ERROR_MS + abs(asymmetry_ms) / 2.0
        out["offset_error_limit_ms"] = limit
        out["offset_error_ok"] = out["offset_error_ms"] is not None and (
            out["offset_error_ms"] <= limit)
    return out


def _laser(st: ServiceStatus | None, offset_ms: int, skew_ppm: float) -> dict[str, Any]:
    stats = st.stats if st is not None else None
    lasers = stats.lasers if isinstance(stats, SensorPublisherStats) else ()
    return {
        "offset_ms": offset_ms,
        "skew_ppm": skew_ppm,
        "skew_estimate_ppm": {lz.sensor_id: _r(lz.clock_skew_ppm) for lz in lasers},
        "future_stamps": {lz.sensor_id: lz.future_stamps for lz in lasers},
    }


def _r(x: float | None) -> float | None:
    return None if x is None else round(x, 4)
