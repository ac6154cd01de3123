"""The sensor publisher's decisions for one laser, as pure functions of (state, event, now).

A reader runs one connection (a session) at a time: open, PP, TM clock sync, MD stream. Here:
which steps to request, when to re-sync the sensor clock, how a failure is counted, how long
to wait before the next attempt, how scan times follow the sensor clock's drift
(`LaserClock`), and how a scan becomes a RangeScan. The service
(services/onboard/sensor_publisher.py) moves the bytes and calls these.

Drift. A TM exchange maps the sensor timer to the host clock at one instant; a sensor timer
that runs 3000 ppm fast moves 3 ms a second away from that map, and a re-sync stops the
stream. Like the URG driver, which follows the offset with every scan, `LaserClock` follows
it from the arrivals: the receive time minus the timer is the offset plus the scan's delay
(sweep and transfer, constant) plus jitter (never negative), so its lower envelope (the least
value per `bucket_ms` of sensor time) runs along the offset. A least-squares line through the
envelope gives offset and rate at once; the TM map gives the delay, once: stamp = envelope at
the scan's timer minus the delay. Without a TM map (passive) the delay counts as 0, as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum

import numpy as np
import numpy.typing as npt

from dkb_common.core.timesync import Line, fit_line
from dkb_common.protocols.scip import ClockMap, ScipError, ScipScan, SensorParams
from dkb_common.wire.messages import RangeScan

F64 = npt.NDArray[np.float64]
MAX_ERROR_CHARS = 200
LINE_BUCKETS = 3  # complete envelope buckets a line is fitted through
SETTLED_BUCKETS = 6  # complete envelope buckets before a TM map's delay is final


class Failure(Enum):
    """Why a session ended."""

    STALLED = "stalled"  # a streaming link sent no scan within the timeout
    PROTOCOL = "protocol"  # the sensor refused a command or sent a malformed reply
    IO = "io"  # the link could not be opened, or broke
    UNEXPECTED = "unexpected"  # anything else: a bug or an odd sensor


class ClockSync(Enum):
    """How scan times are mapped to the host clock."""

    NONE = "none"  # not yet streaming
    PASSIVE = "passive"  # from scan arrivals (no TM exchange, or the sensor refused it)
    TM = "tm"  # from TM1 exchanges (minimum round trip)


@dataclass(frozen=True, kw_only=True)
class ReaderState:
    """One laser's link state and counters."""

    connected: bool = False
    model: str | None = None  # PP MODL of the last sensor streamed from
    streamed: bool = False  # this session published a scan
    failures: int = 0  # sessions ended since the last one that published (back-off exponent)
    connects: int = 0  # sessions that reached streaming
    connect_failures: int = 0  # sessions that failed before streaming
    disconnects: int = 0  # streaming sessions that failed
    timeouts: int = 0  # streaming sessions ended by a stalled link
    protocol_errors: int = 0  # refused commands, malformed replies, unexpected failures
    clock_sync: ClockSync = ClockSync.NONE
    clock_rtt_ns: int | None = None  # round trip of the last TM map
    clock_syncs: int = 0
    stream_started_ns: int | None = None  # when the stream last (re)started after a sync
    scans: int = 0
    publish_errors: int = 0
    future_stamps: int = 0  # scans stamped later than they were read
    last_error: str | None = None

    @property
    def reconnects(self) -> int:
        return max(0, self.connects - 1)


# --------------------------------------------------------------------------- requests


def fov_steps(params: SensorParams, fov_deg: tuple[float, float] | None) -> tuple[int, int]:
    """The MD start and end steps for a field-of-view crop (sensor frame, degrees)."""
    if fov_deg is None:
        return params.amin, params.amax
    start = params.step_of_angle(math.radians(fov_deg[0]))
    end = params.step_of_angle(math.radians(fov_deg[1]))
    if end <= start:
        raise ValueError(
            f"fov_deg {list(fov_deg)} leaves no steps of {params.model} "
            f"(it measures {math.degrees(params.angle_of_step(params.amin)):.2f}.."
            f"{math.degrees(params.angle_of_step(params.amax)):.2f} deg)"
        )
    return start, end


def resync_due(state: ReaderState, now_ns: int, *, resync_s: float, samples: int) -> bool:
    """Whether to stop the stream and re-sync the sensor clock (`resync_s` 0: never)."""
    if resync_s <= 0 or samples <= 0 or state.stream_started_ns is None:
        return False
    return now_ns - state.stream_started_ns > resync_s * 1e9


# --------------------------------------------------------------------------- events


def on_clock_synced(state: ReaderState, rtt_ns: int) -> ReaderState:
    """A TM exchange gave a clock map."""
    return replace(state, clock_sync=ClockSync.TM, clock_rtt_ns=rtt_ns,
                   clock_syncs=state.clock_syncs + 1)


def on_clock_passive(state: ReaderState, *, refused: bool) -> ReaderState:
    """Scan times mapped from arrivals: no TM asked for, or the sensor `refused` it."""
    return replace(state, clock_sync=ClockSync.PASSIVE, clock_rtt_ns=None,
                   protocol_errors=state.protocol_errors + refused)


def on_streaming(state: ReaderState, model: str) -> ReaderState:
    """The session's first stream is running."""
    return replace(state, connected=True, model=model, connects=state.connects + 1)


def on_stream_started(state: ReaderState, now_ns: int) -> ReaderState:
    """The stream (re)started after a clock sync; the re-sync period counts from here."""
    return replace(state, stream_started_ns=now_ns)


def on_published(state: ReaderState, *, stamp_ns: int = 0, receive_ns: int = 0) -> ReaderState:
    """A scan went out; one stamped after it was read (`receive_ns`) is counted."""
    return replace(state, scans=state.scans + 1, streamed=True,
                   future_stamps=state.future_stamps + (stamp_ns > receive_ns))


def on_publish_error(state: ReaderState) -> ReaderState:
    return replace(state, publish_errors=state.publish_errors + 1)


def classify_failure(e: BaseException, *, connected: bool) -> Failure:
    """What ended a session (`connected`: it was streaming)."""
    if isinstance(e, TimeoutError) and connected:
        return Failure.STALLED
    if isinstance(e, ScipError):
        return Failure.PROTOCOL
    if isinstance(e, OSError):  # refused, reset, closed, or a timeout before streaming
        return Failure.IO
    return Failure.UNEXPECTED


def on_failure(state: ReaderState, failure: Failure, error: str) -> ReaderState:
    """The session ended with `failure`; the next one waits `retry_delay_s`."""
    was = state.connected
    return replace(
        state,
        connected=False,
        streamed=False,
        failures=1 if state.streamed else state.failures + 1,
        disconnects=state.disconnects + was,
        connect_failures=state.connect_failures + (not was),
        timeouts=state.timeouts + (failure is Failure.STALLED),
        protocol_errors=state.protocol_errors
        + (failure in (Failure.PROTOCOL, Failure.UNEXPECTED)),
        last_error=error[:MAX_ERROR_CHARS],
    )


def backoff_s(failures: int, base_s: float, max_s: float) -> float:
    """Wait before reconnect attempt number `failures` (1, 2, ...): base * 2^(n-1), capped."""
    return float(min(max_s, base_s * 2.0 ** min(max(failures - 1, 0), 30)))


def retry_delay_s(state: ReaderState, *, base_s: float, max_s: float) -> float:
    """The wait before the next session."""
    return backoff_s(state.failures, base_s, max_s)


# --------------------------------------------------------------------------- sensor clock


@dataclass(frozen=True, kw_only=True)
class LaserClock:
    """The sensor timer's map to the host clock, following its drift from scan arrivals.

    `envelope`: per bucket of `bucket_ms` sensor time, the (timer ms, least receive - timer
    ns) seen, the last `buckets` of them; `delay_ns`: receive minus measurement, from the
    TM map (None: passive, or not known yet); `anchor`: a TM map whose delay is still to be
    found (once the envelope has a line).
    """

    bucket_ms: int = 500
    buckets: int = 60  # 30 s of sensor time
    envelope: tuple[tuple[int, int], ...] = ()
    delay_ns: int | None = None
    anchor: ClockMap | None = None
    line: Line | None = None  # envelope line: receive - timer (ns) against timer (ms)

    def __post_init__(self) -> None:
        if self.bucket_ms < 1:
            raise ValueError(f"bucket_ms: must be >= 1, got {self.bucket_ms}")
        if self.buckets < 2:
            raise ValueError(f"buckets: must be >= 2, got {self.buckets}")

    @property
    def skew_ppm(self) -> float | None:
        """How much faster the sensor timer runs than the host clock (None: not known)."""
        if self.line is None:
            return None
        return (1e6 / (1e6 + self.line.slope) - 1.0) * 1e6


def laser_clock_synced(lc: LaserClock, clock_map: ClockMap) -> LaserClock:
    """A TM exchange gave `clock_map`: its delay is found from the envelope (now or later)."""
    return _resolve(replace(lc, anchor=clock_map))


def _resolve(lc: LaserClock) -> LaserClock:
    """Find the delay of a pending TM map from the line; final once the line is made of
    SETTLED_BUCKETS complete buckets (before, found again from each new line)."""
    if lc.anchor is None or lc.line is None:
        return lc
    # the envelope at the TM reference, minus the host time TM gives it: the scan delay
    x = lc.anchor.sensor_ref_ms
    delay = round(lc.line.at(x) + x * 1e6 - lc.anchor.host_ref_ns)
    settled = len(lc.envelope) - 1 >= SETTLED_BUCKETS
    return replace(lc, delay_ns=delay, anchor=None if settled else lc.anchor)


def laser_clock_stamp(
    lc: LaserClock, sensor_ms: int, receive_ns: int, *, mapped_ns: int
) -> tuple[int, LaserClock]:
    """Host time of the scan at unwrapped timer `sensor_ms`, read at `receive_ns`, and the next
    clock; `mapped_ns` is the TM (or passive) map's stamp, used until the envelope has a line."""
    residual = receive_ns - sensor_ms * 1_000_000
    env = lc.envelope
    if env and env[-1][0] <= sensor_ms and sensor_ms // lc.bucket_ms == env[-1][0] // lc.bucket_ms:
        # the current bucket: the complete ones, and so the line, stay as they are
        if residual < env[-1][1]:
            lc = replace(lc, envelope=(*env[:-1], (sensor_ms, residual)))
    else:
        if env and sensor_ms < env[-1][0]:
            env = ()  # the timer went back: another sensor, or it restarted
        env = (*env, (sensor_ms, residual))[-lc.buckets:]
        done = env[:-1]  # complete buckets only: the current one's least may still fall
        line = (fit_line([(float(x), float(r)) for x, r in done])
                if len(done) >= LINE_BUCKETS else None)
        lc = _resolve(replace(lc, envelope=env, line=line))
    line = lc.line
    if line is None or (lc.anchor is not None and lc.delay_ns is None):
        return mapped_ns, lc
    # +0.5 ms: the middle of the timer's 1 ms tick, as the TM map's stamps (passive: none)
    if lc.delay_ns is None:  # passive: the envelope itself, moved under every bucket's least
        below = max(line.at(x) - r for x, r in lc.envelope[:-1])
        return min(receive_ns, round(line.at(sensor_ms) - below) + sensor_ms * 1_000_000), lc
    x = sensor_ms + 0.5
    return round(line.at(x) + x * 1e6) - lc.delay_ns, lc


# --------------------------------------------------------------------------- to the wire


def to_range_scan(
    scan: ScipScan,
    *,
    source: str,
    seq: int,
    sensor_id: str,
    range_max_m: float,
    coverage_rad: float,
    mount_offset_m: F64,
    mount_rotation: F64,
) -> RangeScan:
    """The wire message of one scan (ranges float32: inf = no return, nan = invalid)."""
    return RangeScan(
        source=source,
        seq=seq,
        stamp_ns=scan.stamp_ns,
        sensor_id=sensor_id,
        angle_min_rad=scan.angle_min_rad,
        angle_increment_rad=scan.angle_increment_rad,
        ranges_m=scan.ranges_m.astype(np.float32),
        range_max_m=range_max_m,
        coverage_rad=coverage_rad,
        mount_offset_m=mount_offset_m,
        mount_rotation=mount_rotation,
    )
