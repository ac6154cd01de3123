"""`sensor_publisher`: SCIP 2.0 laser scanners -> `RangeScan` on `scan/<sensor_id>`.

One reader worker per `[[laser]]`: open, PP, TM clock sync, MD stream; each scan is
published stamped with its measurement time (ScipScan.stamp_ns, this host's clock: the TM
map carried along the sensor timer's drift, which the client follows from the arrivals) and
the sensor's mounting. A scan stamped after it was read is counted (`future_stamps`). A lost
or stalled link is logged, counted and retried with exponential backoff; the other lasers
keep publishing. The decisions (steps, clock re-sync,
failure accounting, back-off, the RangeScan) are dkb_common/core/laser_reader.py.
"""

from __future__ import annotations

import logging
import math
import threading
import traceback
from dataclasses import dataclass

import numpy as np

from dkb_common.config import ServiceConfig, check_chunk
from dkb_common.core.frames import rotation_from_rpy_deg
from dkb_common.core.laser_reader import (
    ClockSync,
    Failure,
    ReaderState,
    classify_failure,
    fov_steps,
    on_clock_passive,
    on_clock_synced,
    on_failure,
    on_publish_error,
    on_published,
    on_stream_started,
    on_streaming,
    resync_due,
    retry_delay_s,
    to_range_scan,
)
from dkb_common.protocols.scip import ScipError
from dkb_common.wire.messages import RangeScan
from dkb_common.wire.status import LaserStats, SensorPublisherStats
from dkb_common.wire.topology import SCAN
from services.common.lifecycle import Worker
from services.common.rate import RateMeter
from services.drivers.scip_client import ScipClient
from services.runtime import Output, Service

DEFAULT_COVERAGE_RAD = math.radians(5.0)
RATE_WINDOW_SCANS = 36  # measured rate: over about one second of a 35 Hz laser
STOP_GRACE_S = 2.0  # a reader ends within its timeout_s after stop, plus this


# --------------------------------------------------------------------------- config


def _finite_vec(name: str, value: tuple[float, ...], limit: float) -> None:
    if not all(math.isfinite(v) and abs(v) <= limit for v in value):
        raise ValueError(f"{name}: {list(value)} must be finite with |values| <= {limit}")


@dataclass(frozen=True, kw_only=True)
class LaserConfig:
    """One `[[laser]]` entry: where the sensor is, how it is mounted, what to request."""

    sensor_id: str
    target: str  # "192.168.0.10[:10940]", "tcp://host:port", "/dev/ttyACM0", "serial:///dev/x"
    baud: int = 115200  # serial lines only (no effect on USB CDC-ACM)
    mount_offset_m: tuple[float, float, float] = (0.05, 0.0, 0.1)  # sensor origin, body FLU
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # sensor -> body, Z-Y-X
    coverage_rad: float = DEFAULT_COVERAGE_RAD  # angular half-width each ray covers
    fov_deg: tuple[float, float] | None = None  # crop [min, max], sensor frame, CCW, 0 = front
    cluster: int = 1  # MD cluster count: steps merged into one value (their minimum)
    reconnect_s: float = 0.5  # first wait after a failure; doubles up to reconnect_max_s
    reconnect_max_s: float = 5.0
    timeout_s: float = 1.0  # reply / scan timeout; no scan for this long = link lost
    clock_sync_samples: int = 10  # TM1 exchanges per clock sync (0 = passive mapping only)
    clock_resync_s: float = 60.0  # re-sync the sensor clock this often (0 = only on connect)

    def __post_init__(self) -> None:
        check_chunk("sensor_id", self.sensor_id)
        if not self.target.strip():
            raise ValueError("target: must not be empty")
        if not 300 <= self.baud <= 12_000_000:
            raise ValueError(f"baud: {self.baud} not in [300, 12000000]")
        _finite_vec("mount_offset_m", self.mount_offset_m, 100.0)
        _finite_vec("mount_rpy_deg", self.mount_rpy_deg, 360.0)
        if not (math.isfinite(self.coverage_rad) and 0.0 < self.coverage_rad <= math.pi):
            raise ValueError(f"coverage_rad: {self.coverage_rad} not in (0, pi]")
        if self.fov_deg is not None:
            lo, hi = self.fov_deg
            if not (math.isfinite(lo) and math.isfinite(hi) and -180.0 <= lo < hi <= 180.0):
                raise ValueError(
                    f"fov_deg: {list(self.fov_deg)} must be [min, max] with "
                    "-180 <= min < max <= 180"
                )
        if not 1 <= self.cluster <= 99:
            raise ValueError(f"cluster: {self.cluster} not in [1, 99]")
        if not (math.isfinite(self.reconnect_s) and 0.0 < self.reconnect_s <= 600.0):
            raise ValueError(f"reconnect_s: {self.reconnect_s} not in (0, 600]")
        if not (math.isfinite(self.reconnect_max_s) and
                self.reconnect_s <= self.reconnect_max_s <= 3600.0):
            raise ValueError(
                f"reconnect_max_s: {self.reconnect_max_s} not in [reconnect_s, 3600]"
            )
        if not (math.isfinite(self.timeout_s) and 0.05 <= self.timeout_s <= 60.0):
            raise ValueError(f"timeout_s: {self.timeout_s} not in [0.05, 60]")
        if not 0 <= self.clock_sync_samples <= 100:
            raise ValueError(f"clock_sync_samples: {self.clock_sync_samples} not in [0, 100]")
        if not (math.isfinite(self.clock_resync_s) and 0.0 <= self.clock_resync_s <= 86400.0):
            raise ValueError(f"clock_resync_s: {self.clock_resync_s} not in [0, 86400]")


@dataclass(frozen=True, kw_only=True)
class SensorPublisherConfig(ServiceConfig):
    """The `sensor_publisher` service: a `[[laser]]` array, one reader worker each."""

    laser: tuple[LaserConfig, ...]

    def __post_init__(self) -> None:
        if not self.laser:
            raise ValueError("laser: at least one [[laser]] entry is needed")
        ids = [lz.sensor_id for lz in self.laser]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"laser: sensor_id {dup[0]!r} appears more than once")


# --------------------------------------------------------------------------- reader


class LaserReader:
    """One laser's worker: connect, sync, stream, publish; reconnect with backoff on loss."""

    def __init__(
        self,
        cfg: LaserConfig,
        output: Output[RangeScan],
        *,
        source: str,
        svc: Service,
    ) -> None:
        self.cfg = cfg
        self.output = output
        self.source = source
        self._svc = svc
        self._stop = svc.stop_event
        self.log = logging.getLogger(f"{svc.log.name}.{cfg.sensor_id}")
        self.rotation = rotation_from_rpy_deg(cfg.mount_rpy_deg)
        self.offset = np.array(cfg.mount_offset_m, dtype=np.float64)
        self.state = ReaderState()  # replaced (never mutated) by the worker only
        self.rate = RateMeter(RATE_WINDOW_SCANS)  # a new one per session
        self.skew_ppm: float | None = None  # the sensor timer's, as the client tracks it
        self._client: ScipClient | None = None
        self._client_errors_done = 0  # bad frames counted by clients already closed
        self._lock = threading.Lock()
        self.worker = Worker(f"laser:{cfg.sensor_id}", self.run, svc.stop_event)

    # -- status

    def frame_errors(self) -> int:
        with self._lock:
            live = self._client.errors if self._client is not None else 0
            return self._client_errors_done + live

    def stats(self) -> LaserStats:
        st = self.state
        return LaserStats(
            sensor_id=self.cfg.sensor_id,
            connected=st.connected,
            model=st.model,
            scans=st.scans,
            rate_hz=self.rate.hz(),
            reconnects=st.reconnects,
            disconnects=st.disconnects,
            connect_failures=st.connect_failures,
            timeouts=st.timeouts,
            protocol_errors=st.protocol_errors + self.frame_errors(),
            publish_errors=st.publish_errors,
            clock_sync=st.clock_sync.value,
            clock_rtt_ms=None if st.clock_rtt_ns is None else st.clock_rtt_ns / 1e6,
            clock_syncs=st.clock_syncs,
            last_error=st.last_error,
            clock_skew_ppm=self.skew_ppm,
            future_stamps=st.future_stamps,
        )

    # -- the worker

    def run(self) -> None:
        """Until stop: one connection at a time; every failure ends it and backs off."""
        cfg = self.cfg
        while not self._stop.is_set():
            try:
                self._session()
            except Exception as e:  # every failure of one laser ends its connection only
                if not self._stop.is_set():
                    self._note_failure(e)
            finally:
                self._close()
            if self._stop.is_set():
                break
            self._stop.wait(
                retry_delay_s(self.state, base_s=cfg.reconnect_s, max_s=cfg.reconnect_max_s)
            )

    def _note_failure(self, e: Exception) -> None:
        was_connected = self.state.connected
        failure = classify_failure(e, connected=was_connected)
        error = f"{type(e).__name__}: {e}"
        self.state = on_failure(self.state, failure, error)
        sid = self.cfg.sensor_id
        if failure is Failure.UNEXPECTED:
            self.log.error("%s: unexpected failure:\n%s", sid, traceback.format_exc())
        if was_connected:
            self.log.warning("%s: link to %s lost (%s); reconnecting", sid, self.cfg.target, error)
        else:
            self._svc.warn.warning(
                f"connect:{sid}", f"{sid}: cannot use {self.cfg.target}: {error}",
                self._svc.clock.now_ns(),
            )

    def _close(self) -> None:
        with self._lock:
            client, self._client = self._client, None
            if client is not None:
                self._client_errors_done += client.errors
        if client is not None:
            client.close()
        self.rate = RateMeter(RATE_WINDOW_SCANS)

    def _sync(self, client: ScipClient) -> None:
        if self.cfg.clock_sync_samples == 0:
            self.state = on_clock_passive(self.state, refused=False)
            return
        try:
            cm = client.sync_clock(samples=self.cfg.clock_sync_samples)
        except ScipError as e:  # sensors without TM: map clocks passively from scan arrivals
            self.state = on_clock_passive(self.state, refused=True)
            self.log.warning("%s: clock sync refused (%s); using arrival times",
                             self.cfg.sensor_id, e)
            return
        self.state = on_clock_synced(self.state, cm.rtt_ns)

    def _clock_text(self) -> str:
        st = self.state
        if st.clock_sync is ClockSync.TM and st.clock_rtt_ns is not None:
            return f"tm rtt_ms={st.clock_rtt_ns / 1e6:.3f}"
        return st.clock_sync.value

    def _session(self) -> None:
        """One connection, streaming until stop; raises when it fails."""
        cfg = self.cfg
        clock = self._svc.clock
        client = ScipClient(cfg.target, baudrate=cfg.baud, timeout_s=cfg.timeout_s, clock=clock)
        with self._lock:
            self._client = client
        client.open()
        params = client.params()
        start, end = fov_steps(params, cfg.fov_deg)
        self._sync(client)
        client.start_stream(start, end, cfg.cluster)
        self.state = on_streaming(self.state, params.model)
        reconnects = self.state.reconnects
        self.log.info(
            "%s: streaming %s at %s, steps %d..%d cluster %d, %s%s", cfg.sensor_id,
            params.model, cfg.target, start, end, cfg.cluster, self._clock_text(),
            f" (reconnect {reconnects})" if reconnects else "",
        )
        range_max_m = params.dmax_mm / 1000.0
        self.state = on_stream_started(self.state, clock.now_ns())
        while not self._stop.is_set():
            if resync_due(self.state, clock.now_ns(), resync_s=cfg.clock_resync_s,
                          samples=cfg.clock_sync_samples):
                client.stop()
                self._sync(client)
                client.start_stream(start, end, cfg.cluster)
                self.state = on_stream_started(self.state, clock.now_ns())
            scan = client.read_scan(timeout_s=cfg.timeout_s)
            msg = to_range_scan(
                scan, source=self.source, seq=self.output.next_seq(), sensor_id=cfg.sensor_id,
                range_max_m=range_max_m, coverage_rad=cfg.coverage_rad,
                mount_offset_m=self.offset, mount_rotation=self.rotation,
            )
            if self._stop.is_set():
                break  # the session may be closing
            try:
                self.output.put(msg)
            except Exception as e:  # Zenoh refused; the sensor link itself is fine
                self.state = on_publish_error(self.state)
                self._svc.warn.warning(f"put:{cfg.sensor_id}",
                                       f"{cfg.sensor_id}: publish failed: {e}",
                                       clock.now_ns())
                continue
            self.state = on_published(self.state, stamp_ns=scan.stamp_ns,
                                      receive_ns=scan.receive_ns)
            self.skew_ppm = client.skew_ppm
            self.rate.mark(scan.stamp_ns)


# --------------------------------------------------------------------------- service


def run_sensor_publisher(cfg: SensorPublisherConfig) -> int:
    with Service(cfg.identity, cfg.session, host_clock=cfg.host_clock) as svc:
        readers = [
            LaserReader(
                lz,
                svc.publisher(SCAN, sensor=lz.sensor_id),
                source=f"{svc.source}/{lz.sensor_id}",  # one source (and seq) per sensor
                svc=svc,
            )
            for lz in cfg.laser
        ]
        svc.set_stats(lambda: SensorPublisherStats(lasers=tuple(r.stats() for r in readers)))
        for r in readers:
            r.worker.start()
        try:
            return svc.run()
        finally:
            svc.stop_event.set()
            for r in readers:
                r.worker.join(timeout_s=r.cfg.timeout_s + STOP_GRACE_S)
