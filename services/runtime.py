"""The service runtime: one Zenoh session, typed publishers and subscribers from the topology
table, fixed-rate loops on an injectable clock, a liveliness token, the status queryable and
clean shutdown on SIGINT/SIGTERM.

Incoming samples are decoded on Zenoh's thread; a DecodeError is counted, logged (rate
limited) and the sample dropped. Loops run on their own threads and check `stop_event`.
"""

from __future__ import annotations

import ctypes
import gc
import json
import logging
import os
import re
import signal
import sys
import threading
import traceback
from array import array
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, Generic, TypeVar

import numpy as np
import zenoh

from dkb_common.config import (
    ConfigError,
    HostClockConfig,
    RealtimeConfig,
    ServiceIdentity,
    SessionConfig,
)
from dkb_common.core.timesync import OffsetEstimator, make_reply
from dkb_common.wire import topology
from dkb_common.wire.messages import (
    ClockSyncReply,
    ClockSyncRequest,
    DecodeError,
    InputCounters,
    Record,
    ServiceStatus,
    decode,
    encode,
)
from dkb_common.wire.status import LoopStats, ServiceStats
from dkb_common.wire.topology import CLOCK, STATUS, SVC, Topic
from services.common.clock import MONOTONIC, Clock, host_clock
from services.common.lifecycle import Worker
from services.common.rate import RateMeter

M = TypeVar("M", bound=Record)
log = logging.getLogger("dkb.runtime")

ENCODING = "application/msgpack"


# --------------------------------------------------------------------------- session


LOOPBACK_LISTEN = "tcp/127.0.0.1:0"


class SessionError(Exception):
    """A Zenoh config that cannot be built or a session that cannot be opened (one line)."""


_RUST_WHERE = re.compile(r"\s+at /\S+\.rs:\d+\.?")
_QUOTED_MSG = re.compile(r'(?:msg|message): "((?:[^"\\]|\\.)*)"')
_LOCATION = re.compile(r"line: (\d+), column: (\d+)")


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error as one short line: the message without Rust source locations."""
    text = _RUST_WHERE.sub("", str(exc))
    m = _QUOTED_MSG.search(text)
    if m is not None:
        where = _LOCATION.search(text, m.end())
        text = m.group(1).replace('\\"', '"')
        text = _RUST_WHERE.sub("", text)
        if where is not None:
            text += f" (line {where.group(1)}, column {where.group(2)})"
    return " ".join(text.split())


def zenoh_config(cfg: SessionConfig) -> zenoh.Config:
    """The zenoh.Config for `cfg`: explicit endpoints, multicast scouting as configured.

    SessionError (naming the Zenoh file, if any) when the file or a value is refused.
    """
    where = (f"session.zenoh_config_file: {cfg.zenoh_config_file}" if cfg.zenoh_config_file
             else "session")
    try:
        return _zenoh_config(cfg)
    except zenoh.ZError as e:
        raise SessionError(f"{where}: {zenoh_error_text(e)}") from None


def _zenoh_config(cfg: SessionConfig) -> zenoh.Config:
    conf = (
        zenoh.Config.from_file(cfg.zenoh_config_file) if cfg.zenoh_config_file else zenoh.Config()
    )
    from_file = cfg.zenoh_config_file is not None
    if cfg.mode is not None or not from_file:
        conf.insert_json5("mode", json.dumps(cfg.mode or "peer"))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    elif not from_file and cfg.mode in (None, "peer"):
        # Zenoh's own default listens on every interface; without explicit endpoints a dkb
        # peer only accepts connections from this host
        conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_LISTEN]))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.multicast_scouting is not None or not from_file:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    if cfg.lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(cfg.lease_ms))
    if cfg.tls is not None:
        for key, field_name in TLS_KEYS.items():
            conf.insert_json5(f"{TLS_PREFIX}/{key}", json.dumps(getattr(cfg.tls, field_name)))
        conf.insert_json5(f"{TLS_PREFIX}/enable_mtls", "true")
        conf.insert_json5(f"{TLS_PREFIX}/verify_name_on_connect",
                          json.dumps(cfg.tls.verify_name_on_connect))
    _check_tls_files(conf, cfg)
    return conf


TLS_PREFIX = "transport/link/tls"
# Zenoh's TLS path keys -> the [session.tls] field that sets them
TLS_KEYS = {
    "root_ca_certificate": "root_ca_certificate",
    "listen_certificate": "certificate",
    "listen_private_key": "private_key",
    "connect_certificate": "certificate",
    "connect_private_key": "private_key",
}


def _check_tls_files(conf: zenoh.Config, cfg: SessionConfig) -> None:
    """SessionError naming the key and the path of a TLS file that cannot be read."""
    for key, field_name in TLS_KEYS.items():
        path = json.loads(conf.get_json(f"{TLS_PREFIX}/{key}"))
        if not isinstance(path, str):
            continue
        if cfg.tls is not None:
            where = f"session.tls.{field_name}"
        else:
            where = f"session.zenoh_config_file: {cfg.zenoh_config_file}: {TLS_PREFIX}/{key}"
        if not os.path.isfile(path):
            raise SessionError(f"{where}: {path}: no such file")
        if not os.access(path, os.R_OK):
            raise SessionError(f"{where}: {path}: not readable by this user")


def probe_config(cfg: SessionConfig) -> zenoh.Config:
    """The Zenoh config of a tool that talks to running services with `cfg` (`dkb status`).

    It connects where `cfg` connects but never listens on a service's port: a client stays a
    client (no listener), anything else is a peer listening on an ephemeral loopback port.
    """
    conf = zenoh_config(cfg)
    client = json.loads(conf.get_json("mode")) == "client"
    if not client:
        conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps([] if client else [LOOPBACK_LISTEN]))
    return conf


def open_session(cfg: SessionConfig | zenoh.Config) -> zenoh.Session:
    """A Zenoh session; SessionError naming the problem if Zenoh refuses the config."""
    conf = cfg if isinstance(cfg, zenoh.Config) else zenoh_config(cfg)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise SessionError(f"cannot open the Zenoh session: {zenoh_error_text(e)}") from None


def publisher_qos(t: Topic[Any]) -> dict[str, Any]:
    """declare_publisher keyword arguments for a topic's QoS."""
    return {
        "priority": getattr(zenoh.Priority, t.priority.value),
        "congestion_control": getattr(zenoh.CongestionControl, t.congestion.value),
        "express": t.express,
        "reliability": getattr(zenoh.Reliability, t.reliability.value),
        "encoding": zenoh.Encoding(ENCODING),
    }


# --------------------------------------------------------------------------- logging


class RateLimitedLog:
    """At most one log line per `interval_s` and key; the next line says how many were held."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._logger = logger
        self._interval_ns = int(interval_s * 1e9)
        self._last: dict[str, int] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, text: str, now_ns: int) -> bool:
        with self._lock:
            last = self._last.get(key)
            if last is not None and now_ns - last < self._interval_ns:
                self._held[key] = self._held.get(key, 0) + 1
                return False
            held = self._held.pop(key, 0)
            self._last[key] = now_ns
        more = f" ({held} more since last report)" if held else ""
        self._logger.warning("%s%s", text, more)
        return True


# --------------------------------------------------------------------------- inputs / outputs


class Input(Generic[M]):
    """A subscribed key: decodes samples, counts them and keeps the newest valid message.

    A message from the same source with an older `stamp_ns` than the one held is dropped as
    out of order (counted in dropped_stale), unless the held one is itself stale.
    """

    def __init__(
        self,
        key: str,
        msg_type: type[M],
        clock: Clock,
        stale_after_ms: float | None,
        warn: RateLimitedLog,
        callback: Callable[[M, str], None] | None = None,
    ) -> None:
        self.key = key
        self.msg_type = msg_type
        self.stale_after_ms = stale_after_ms
        self._clock = clock
        self._warn = warn
        self._callback = callback
        self._lock = threading.Lock()
        self._latest: M | None = None
        self._latest_rx_ns = 0
        self._stale_counted = False
        self.received = 0
        self.invalid = 0
        self.dropped_stale = 0

    def offer(self, data: bytes, key: str | None = None) -> M | None:
        """Handle one payload (as the Zenoh callback does); the decoded message or None."""
        now = self._clock.now_ns()
        with self._lock:
            self.received += 1
        try:
            msg = decode(data, self.msg_type)
        except DecodeError as e:
            with self._lock:
                self.invalid += 1
            self._warn.warning(self.key, f"{self.key}: dropped invalid message: {e}", now)
            return None
        with self._lock:
            held = self._latest
            if (
                held is not None
                and getattr(held, "source", None) == getattr(msg, "source", None)
                and getattr(msg, "stamp_ns", 0) < getattr(held, "stamp_ns", 0)
                and not self._is_stale(now)
            ):
                self.dropped_stale += 1
                return None
            self._latest, self._latest_rx_ns, self._stale_counted = msg, now, False
        if self._callback is not None:
            try:
                self._callback(msg, key or self.key)
            except Exception:  # a bug in one handler must not kill Zenoh's thread
                self._warn.warning(
                    f"{self.key}#cb", f"{self.key}: handler failed:\n{traceback.format_exc()}", now
                )
        return msg

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.offer(sample.payload.to_bytes(), str(sample.key_expr))

    def _is_stale(self, now_ns: int, limit_ms: float | None = None) -> bool:
        limit = self.stale_after_ms if limit_ms is None else limit_ms
        return limit is not None and (now_ns - self._latest_rx_ns) / 1e6 > limit

    def latest(self) -> M | None:
        """The newest valid message, however old."""
        with self._lock:
            return self._latest

    def fresh(self, max_age_ms: float | None = None) -> M | None:
        """The newest message if it arrived within `max_age_ms` (default: the topic's limit).

        A message that went stale is counted once in dropped_stale.
        """
        now = self._clock.now_ns()
        with self._lock:
            if self._latest is None:
                return None
            if self._is_stale(now, max_age_ms):
                if not self._stale_counted:
                    self.dropped_stale += 1
                    self._stale_counted = True
                return None
            return self._latest

    def age_ms(self) -> float | None:
        """Milliseconds since the newest valid message arrived (local clock)."""
        with self._lock:
            if self._latest is None:
                return None
            return max(0.0, (self._clock.now_ns() - self._latest_rx_ns) / 1e6)

    def counters(self) -> InputCounters:
        age = self.age_ms()
        with self._lock:
            return InputCounters(
                key=self.key,
                received=self.received,
                invalid=self.invalid,
                dropped_stale=self.dropped_stale,
                last_age_ms=age,
            )


class Output(Generic[M]):
    """A declared publisher of one topic's message type."""

    def __init__(self, key: str, msg_type: type[M], publisher: zenoh.Publisher) -> None:
        self.key = key
        self.msg_type = msg_type
        self._publisher = publisher
        self._seq = 0
        self.sent = 0

    def next_seq(self) -> int:
        """The next per-publisher sequence number (0, 1, 2, ...)."""
        s = self._seq
        self._seq += 1
        return s

    def put(self, msg: M) -> None:
        if type(msg) is not self.msg_type:
            raise TypeError(
                f"{self.key}: expected {self.msg_type.__name__}, got {type(msg).__name__}"
            )
        self._publisher.put(encode(msg))
        self.sent += 1


# --------------------------------------------------------------------------- loops


class Loop:
    """Calls `fn(now_ns)` at `hz` on an absolute grid (deadline k * period from the start); a
    call that runs past its slot counts as one overrun and the missed ticks are skipped (no
    burst to catch up). A fast loop (`realtime.min_hz`) asks for a real-time priority for its
    own thread and meets its deadlines with a short spin (`realtime.spin_us`)."""

    def __init__(
        self,
        hz: float,
        fn: Callable[[int], None],
        *,
        clock: Clock,
        stop: threading.Event,
        name: str,
        warn: RateLimitedLog,
        realtime: RealtimeConfig | None = None,
        timing_path: Path | None = None,
    ) -> None:
        if not 0.0 < hz <= 100_000.0:
            raise ValueError(f"hz: {hz} not in (0, 100000]")
        self.hz = hz
        self.name = name
        self.period_ns = round(1e9 / hz)
        self._fn = fn
        self._clock = clock
        self._stop = stop
        self._warn = warn
        self._rate = RateMeter()
        rt = realtime or RealtimeConfig()
        self.fast = hz >= rt.min_hz
        self._realtime = rt if self.fast else None
        self._spin_ns = round(rt.spin_us * 1e3) if self.fast else 0
        self._timing_path = timing_path
        self._late: deque[int] = deque(maxlen=TIMING_WINDOW)  # start - deadline, ns
        self._dur: deque[int] = deque(maxlen=TIMING_WINDOW)  # fn's run time, ns
        self._record: tuple[array[int], array[int], array[int]] | None = (
            (array("q"), array("q"), array("q")) if timing_path is not None else None)
        self.priority = "normal"  # what the scheduler granted this loop's thread
        self.ticks = 0
        self.overruns = 0
        self.errors = 0

    def measured_hz(self) -> float:
        return self._rate.hz()

    def stats(self) -> LoopStats:
        return LoopStats(
            name=self.name,
            hz=self.measured_hz(),
            target_hz=self.hz,
            ticks=self.ticks,
            overruns=self.overruns,
            errors=self.errors,
        )

    def timing(self) -> LoopTiming | None:
        """Start lateness and run time over the last TIMING_WINDOW ticks (None before one)."""
        late, dur = list(self._late), list(self._dur)
        if not late or not dur:
            return None
        lp, dp = _percentiles_us(late), _percentiles_us(dur)
        return LoopTiming(late_us_p50=lp[0], late_us_p99=lp[1], late_us_max=lp[2],
                          tick_us_p50=dp[0], tick_us_p99=dp[1], tick_us_max=dp[2],
                          priority=self.priority)

    def run(self) -> None:
        if self._realtime is not None:
            self.priority = set_thread_priority(self._realtime, self.name, log)
        clock, period, spin = self._clock, self.period_ns, self._spin_ns
        next_ns = clock.now_ns()
        while not self._stop.is_set():
            now = clock.now_ns()
            self._rate.mark(now)
            self.ticks += 1
            try:
                self._fn(now)
            except Exception:  # logged and counted; the loop keeps its rate
                self.errors += 1
                self._warn.warning(
                    f"loop:{self.name}",
                    f"loop {self.name} failed:\n{traceback.format_exc()}",
                    clock.now_ns(),
                )
            after = clock.now_ns()
            self._late.append(now - next_ns)
            self._dur.append(after - now)
            if self._record is not None:
                for a, v in zip(self._record, (now, now - next_ns, after - now), strict=True):
                    a.append(v)
            next_ns += period
            if after > next_ns:
                self.overruns += 1
                next_ns += ((after - next_ns) // period + 1) * period
            clock.wait_until_ns(next_ns, self._stop, spin)
        self._write_timing()

    def _write_timing(self) -> None:
        """The whole run's per-tick record as .npz (only with a timing path)."""
        if self._record is None or self._timing_path is None:
            return
        start, late, dur = (np.frombuffer(a, dtype=np.int64) for a in self._record)
        try:
            np.savez(self._timing_path, start_ns=start, late_ns=late, tick_ns=dur,
                     period_ns=np.int64(self.period_ns), overruns=np.int64(self.overruns))
        except OSError as e:
            log.warning("loop %s: cannot write %s: %s", self.name, self._timing_path, e)


TIMING_WINDOW = 1000  # ticks in the lateness and run-time percentiles
# env: a directory each loop writes its whole run's per-tick timing to (bench/bench_loop.py)
TIMING_DIR_ENV = "DKB_LOOP_TIMING_DIR"
PR_SET_TIMERSLACK = 29
TIMER_SLACK_NS = 1000  # a fast loop's sleeps end within this of their time (default 50 us)


@dataclass(frozen=True, kw_only=True)
class LoopTiming:
    """A loop's recent timing: start lateness against its grid and the call's run time."""

    late_us_p50: float
    late_us_p99: float
    late_us_max: float
    tick_us_p50: float
    tick_us_p99: float
    tick_us_max: float
    priority: str


def _percentiles_us(values_ns: list[int]) -> tuple[float, float, float]:
    a = np.asarray(values_ns, dtype=np.float64) / 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def _set_timer_slack(slack_ns: int) -> None:
    """This thread's timer slack (Linux prctl; nothing elsewhere or where refused)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def set_thread_priority(rt: RealtimeConfig, name: str, logger: logging.Logger) -> str:
    """Ask for the calling thread's real-time priority as `rt` says; what was granted.

    Only this thread: SCHED_FIFO on Linux acts per thread, and the process's other threads
    (Zenoh's callbacks, status) keep normal priority. A refusal is one log line, no error.
    """
    _set_timer_slack(TIMER_SLACK_NS)
    if rt.policy == "off":
        return "normal"
    refused: list[str] = []
    if rt.policy in ("auto", "fifo"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.fifo_priority))
            logger.info("loop %s: SCHED_FIFO priority %d for its thread", name, rt.fifo_priority)
            return f"fifo {rt.fifo_priority}"
        except (OSError, AttributeError) as e:
            refused.append(f"SCHED_FIFO {rt.fifo_priority} refused ({_os_reason(e)})")
    if rt.policy in ("auto", "nice"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), rt.nice)
            granted = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
            logger.info("loop %s: %snice %d for its thread", name,
                        "; ".join(refused) + "; " if refused else "", granted)
            return f"nice {granted}"
        except (OSError, AttributeError) as e:
            refused.append(f"nice {rt.nice} refused ({_os_reason(e)})")
    logger.info("loop %s: %s; running at normal priority (realtime.policy %s)", name,
                "; ".join(refused), rt.policy)
    return "normal"


def nice_threads(nice: int, logger: logging.Logger) -> int:
    """Give every thread of this process (Zenoh's, the callbacks') the nice value `nice`;
    how many took it. A thread holding the GIL the tick waits for is then less often
    preempted by other processes; CFS still shares by weight, and these threads only use
    what their work needs. Threads made later inherit it from their maker."""
    done, reason = 0, ""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError as e:
        tids, reason = [], _os_reason(e)
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
            done += 1
        except OSError as e:  # EACCES without CAP_SYS_NICE, ESRCH for a thread that ended
            reason = _os_reason(e)
    if done:
        logger.info("nice %d for %d threads of this process", nice, done)
    else:
        logger.info("nice %d refused (%s); threads at normal priority", nice, reason or "none")
    return done


def _os_reason(e: BaseException) -> str:
    return e.strerror if isinstance(e, OSError) and e.strerror else str(e)


# --------------------------------------------------------------------------- service


def service_clock(cfg: HostClockConfig | None) -> Clock:
    """The clock a service reads: this host's, or (sim only) a simulated host's."""
    if cfg is None:
        return MONOTONIC
    try:
        return host_clock(offset_s=cfg.offset_s, drift_ppm=cfg.drift_ppm, epoch_ns=cfg.epoch_ns)
    except ValueError as e:
        raise ConfigError(f"host_clock.{e}") from None


class Service:
    """One service process: `publisher`, `subscribe_latest`, `subscribe`, `every`, `run`."""

    def __init__(
        self,
        identity: ServiceIdentity,
        session_config: SessionConfig,
        *,
        clock: Clock | None = None,
        session: zenoh.Session | None = None,
        host_clock: HostClockConfig | None = None,
        realtime: RealtimeConfig | None = None,
    ) -> None:
        """`clock` (tests) wins; else the simulated host's `host_clock`; else MONOTONIC.
        `realtime` schedules the fast loops (default: RealtimeConfig())."""
        self.identity = identity
        self.realtime = realtime or RealtimeConfig()
        self.session_config = session_config
        self.clock: Clock = clock or service_clock(host_clock)
        self.stop_event = threading.Event()
        self.log = logging.getLogger(f"dkb.{identity.name}")
        self.warn = RateLimitedLog(self.log)
        self._stats_fn: Callable[[], ServiceStats] | None = None
        # vehicles a simulator hosts besides its own identity: name -> their stats
        self._hosted: dict[str, Callable[[], ServiceStats | None]] = {}
        self._started = False
        self._session = session
        self._owns_session = session is None
        self._inputs: list[Input[Any]] = []
        self._loops: list[Loop] = []
        self._declared: list[Any] = []  # keeps Zenoh entities alive
        self._started_ns = self.clock.now_ns()
        self._status_seq = 0
        self._clock_seq = 0
        self._lock = threading.Lock()

    # ---- session and keys

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            self._session = open_session(self.session_config)
        return self._session

    @property
    def source(self) -> str:
        return self.identity.source

    def key(self, t: Topic[Any], *, vehicle: str | None = None, **parts: str) -> str:
        return topology.key(t, self.identity.fleet, vehicle or self.identity.vehicle, **parts)

    @staticmethod
    def _pubsub(t: Topic[M]) -> type[M]:
        if t.kind is not topology.Kind.PUBSUB or t.msg_type is None:
            raise ValueError(f"topic {t.name!r} is a {t.kind}, not pub/sub")
        return t.msg_type

    # ---- pub/sub

    def publisher(
        self,
        t: Topic[M],
        *,
        vehicle: str | None = None,
        **parts: str,
    ) -> Output[M]:
        """A publisher of the topic's message type, with the QoS of the table."""
        msg_type = self._pubsub(t)
        k = self.key(t, vehicle=vehicle, **parts)
        pub = self.session.declare_publisher(k, **publisher_qos(t))
        self._declared.append(pub)
        return Output(k, msg_type, pub)

    def subscribe_latest(
        self, t: Topic[M], *, vehicle: str | None = None, **parts: str
    ) -> Input[M]:
        """A latest-value subscription to one concrete key (a topic declared latest-value)."""
        msg_type = self._pubsub(t)
        if not t.latest_value:
            raise ValueError(f"topic {t.name!r} is not latest-value: subscribe to every message")
        k = self.key(t, vehicle=vehicle, **parts)
        return self._subscribe(k, msg_type, t.stale_after_ms, None)

    def subscribe(
        self,
        t: Topic[M],
        callback: Callable[[M, str], None],
        *,
        vehicle: str | None = None,
        remote_only: bool = False,
        **parts: str,
    ) -> Input[M]:
        """Every valid message, `callback(msg, key)` on Zenoh's thread (keep it short).

        Omitted parts match any chunk (e.g. every sensor's scan). `remote_only`: not what
        this process publishes itself (it has it already, undecoded).
        """
        msg_type = self._pubsub(t)
        k = topology.key_pattern(
            t, self.identity.fleet, vehicle or self.identity.vehicle, **parts
        )
        return self._subscribe(k, msg_type, t.stale_after_ms, callback, remote_only)

    def _subscribe(
        self,
        k: str,
        msg_type: type[M],
        stale_ms: float | None,
        callback: Callable[[M, str], None] | None,
        remote_only: bool = False,
    ) -> Input[M]:
        inp = Input(k, msg_type, self.clock, stale_ms, self.warn, callback)
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        sub = self.session.declare_subscriber(k, inp._on_sample, allowed_origin=origin)
        self._declared.append(sub)
        self._inputs.append(inp)
        return inp

    # ---- queries

    @staticmethod
    def _queryable(t: Topic[M]) -> type[M]:
        if t.kind is not topology.Kind.QUERYABLE or t.msg_type is None:
            raise ValueError(f"topic {t.name!r} is a {t.kind}, not a queryable")
        return t.msg_type

    def queryable(
        self,
        t: Topic[M],
        handler: Callable[[bytes | None], M],
        **parts: str,
    ) -> None:
        """Answer queries on a declared queryable topic with `handler(payload)`'s message."""
        self._queryable(t)
        k = self.key(t, **parts)

        def on_query(q: zenoh.Query) -> None:
            try:
                payload = q.payload.to_bytes() if q.payload is not None else None
                reply = handler(payload)
                q.reply(q.key_expr, encode(reply), encoding=zenoh.Encoding(ENCODING))
            except Exception as e:  # a bad query gets an error reply, never a crash
                self.warn.warning(k, f"{k}: query failed: {e}", self.clock.now_ns())
                q.reply_err(str(e)[:200])

        self._declared.append(self.session.declare_queryable(k, on_query))

    def query(
        self,
        t: Topic[M],
        *,
        payload: Record | None = None,
        timeout_s: float = 1.0,
        vehicle: str | None = None,
        **parts: str,
    ) -> list[M]:
        """Query a declared queryable; the valid replies (invalid ones are logged, skipped)."""
        reply_type = self._queryable(t)
        k = self.key(t, vehicle=vehicle, **parts)
        body = encode(payload) if payload is not None else None
        out: list[M] = []
        for r in self.session.get(k, payload=body, timeout=timeout_s):
            if r.ok is None:
                continue
            try:
                out.append(decode(r.ok.payload.to_bytes(), reply_type))
            except DecodeError as e:
                self.warn.warning(f"{k}?", f"{k}: invalid reply: {e}", self.clock.now_ns())
        return out

    def serve_clock(self) -> None:
        """Answer ClockSyncRequests on `clock` (run it on the vehicle)."""

        def handle(payload: bytes | None) -> ClockSyncReply:
            t2 = self.clock.now_ns()
            if payload is None:
                raise DecodeError("clock: query without ClockSyncRequest payload")
            req = decode(payload, ClockSyncRequest)
            return make_reply(req, source=self.source, t2_ns=t2, t3_ns=self.clock.now_ns())

        self.queryable(CLOCK, handle)

    def sync_clock(
        self, estimator: OffsetEstimator, *, vehicle: str | None = None, timeout_s: float = 0.5
    ) -> bool:
        """One NTP-style exchange with the vehicle's clock queryable; True if a sample was added."""
        with self._lock:
            seq = self._clock_seq
            self._clock_seq += 1
        req = ClockSyncRequest(source=self.source, seq=seq, t1_ns=self.clock.now_ns())
        k = self.key(CLOCK, vehicle=vehicle)
        for r in self.session.get(k, payload=encode(req), timeout=timeout_s):
            t4 = self.clock.now_ns()
            if r.ok is None:
                continue
            try:
                reply = decode(r.ok.payload.to_bytes(), ClockSyncReply)
            except DecodeError as e:
                self.warn.warning(f"{k}?", f"{k}: invalid reply: {e}", t4)
                continue
            return estimator.add_reply(req, reply, t4)
        return False

    # ---- loops and status

    def every(self, hz: float, fn: Callable[[int], None], name: str | None = None) -> Loop:
        """Run `fn(now_ns)` at `hz` once `run()` starts."""
        name = name or f"loop{len(self._loops)}"
        timing_dir = os.environ.get(TIMING_DIR_ENV)
        loop = Loop(
            hz,
            fn,
            clock=self.clock,
            stop=self.stop_event,
            name=name,
            warn=self.warn,
            realtime=self.realtime,
            timing_path=(Path(timing_dir) / f"{self.identity.name}.{name}.npz"
                         if timing_dir else None),
        )
        self._loops.append(loop)
        return loop

    def set_stats(self, fn: Callable[[], ServiceStats]) -> None:
        """`fn()` makes this service's stats record for each status reply."""
        self._stats_fn = fn

    def host(self, vehicle: str, stats: Callable[[], ServiceStats | None]) -> None:
        """Stand in for this service on another vehicle of the fleet (a simulator hosting
        several vehicles): its liveliness token and status queryable under that vehicle's
        keys, answered with `stats()`; declared at start (or now, if started)."""
        if not vehicle or "/" in vehicle or "*" in vehicle:
            raise ValueError(f"host: not a vehicle name: {vehicle!r}")
        self._hosted[vehicle] = stats
        if self._started:
            self._declare_presence(vehicle)

    def hosted(self) -> tuple[str, ...]:
        """The vehicles this service stands in for besides its own (see `host`)."""
        return tuple(self._hosted)

    def status(self, vehicle: str | None = None) -> ServiceStatus:
        """This service's status; with a hosted `vehicle`, with that vehicle's stats."""
        now = self.clock.now_ns()
        with self._lock:
            seq = self._status_seq
            self._status_seq += 1
        return ServiceStatus(
            service=self.identity.name,
            source=self.source,
            seq=seq,
            stamp_ns=max(0, now),
            uptime_s=max(0.0, (now - self._started_ns) / 1e9),
            loops=tuple(lp.stats() for lp in self._loops),
            inputs=tuple(i.counters() for i in self._inputs),
            stats=(self._hosted[vehicle]() if vehicle is not None
                   else self._stats_fn() if self._stats_fn is not None else None),
        )

    # ---- lifecycle

    def _declare_presence(self, vehicle: str | None) -> str:
        """The liveliness token and status queryable, for this service's own vehicle or a
        hosted one; returns the token's key."""
        token_key = self.key(SVC, vehicle=vehicle, service=self.identity.name)
        self._declared.append(self.session.liveliness().declare_token(token_key))
        k = self.key(STATUS, vehicle=vehicle, service=self.identity.name)

        def on_query(q: zenoh.Query) -> None:
            try:
                q.reply(q.key_expr, encode(self.status(vehicle)),
                        encoding=zenoh.Encoding(ENCODING))
            except Exception as e:  # a bad query gets an error reply, never a crash
                self.warn.warning(k, f"{k}: query failed: {e}", self.clock.now_ns())
                q.reply_err(str(e)[:200])

        self._declared.append(self.session.declare_queryable(k, on_query))
        return token_key

    def start(self) -> None:
        """Declare the liveliness token and the status queryable (also for every hosted
        vehicle)."""
        token_key = self._declare_presence(None)
        self._started = True
        for vehicle in self._hosted:
            self._declare_presence(vehicle)
        self.log.info("started %s as %s%s", self.identity.name, token_key,
                      f" hosting {', '.join(self._hosted)}" if self._hosted else "")

    def stop(self) -> None:
        self.stop_event.set()

    def run(self) -> int:
        """Start, run every loop on its own thread until stop (or SIGINT/SIGTERM), close."""
        old: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():

            def on_signal(signum: int, _frame: FrameType | None) -> None:
                self.log.info("signal %d: stopping", signum)
                self.stop_event.set()

            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, on_signal)
        workers = [
            Worker(f"{self.identity.name}:{lp.name}", lp.run, self.stop_event)
            for lp in self._loops
        ]
        switch_s = sys.getswitchinterval()
        if any(lp.fast for lp in self._loops) and self.realtime.policy != "off":
            sys.setswitchinterval(self.realtime.gil_switch_us / 1e6)
            if self.realtime.nice_other_threads and self.realtime.policy in ("auto", "nice"):
                nice_threads(self.realtime.nice, self.log)
        try:
            self.start()
            if any(lp.fast for lp in self._loops):
                # what exists now (modules, worlds, numpy) lives as long as the process: out
                # of the collector's way, a full collection takes microseconds, not ~6-9 ms
                gc.freeze()
            for w in workers:
                w.start()
            while not self.stop_event.wait(0.5):
                if workers and not any(w.is_alive() for w in workers):
                    break
        finally:
            for w in workers:
                w.stop()
            self.close()
            for signum, handler in old.items():
                signal.signal(signum, handler)
            sys.setswitchinterval(switch_s)
        return 0

    def close(self) -> None:
        self.stop_event.set()
        for obj in reversed(self._declared):
            undeclare = getattr(obj, "undeclare", None)
            if undeclare is not None:
                try:
                    undeclare()
                except Exception as e:  # closing must go on whatever one entity does
                    self.log.debug("undeclare failed: %s", e)
        self._declared.clear()
        if self._session is not None and self._owns_session:
            self._session.close()  # type: ignore[no-untyped-call]
            self._session = None

    def __enter__(self) -> Service:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
