"""`link_sim`: a TCP or UDP relay that impairs the traffic per direction as the link model says.

The relay sits between the base side and the vehicle side. The base side connects to (or sends
to) the relay's listening port; the relay connects to the vehicle side's `target`. Bytes from
the base side towards the target are the **uplink** (base -> vehicle), bytes coming back are
the **downlink** (vehicle -> base), as in `LinkProfile`.

Every `recv()` chunk (TCP) or datagram (UDP) is one unit: the model (`LinkModel`) decides its
fate at the relay's time (seconds since `open()`), the relay hands it to the other side at the
unit's `deliver_s`. A unit whose delivery time falls in an outage waits for its end (TCP) or
is dropped (UDP), so nothing passes either way during an outage.

Threads (all `Worker`s): one I/O thread reads every socket; one scheduler thread per direction
keeps a heap of (deliver_s, order, action) and waits on a Condition until the first is due.

`dkb run link_sim` runs one relay (`TcpLinkRelay` or `UdpLinkRelay`) with a profile from
deploy/links, `link.` keys on top of it, and its counters in the status (`LinkSimStats`).
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import selectors
import socket
import statistics
import sys
import threading
import tomllib
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from dkb_common.config import ConfigError, ServiceConfig, config_from_dict
from dkb_common.sim.link_model import Direction, Drop, LinkModel, LinkProfile, Outages
from dkb_common.wire.status import LinkDirectionStats, LinkSimStats
from services.common.clock import MONOTONIC, Clock
from services.common.lifecycle import LinkBase, Worker
from services.runtime import Service

IDLE_WAIT_S = 0.5  # longest wait of a worker with nothing due (it also wakes on close)
DELAY_WINDOW = 4096  # delays kept per direction for the median in the status
RECV_BYTES = 65536  # one TCP unit is at most this (one recv)
SEND_TIMEOUT_S = 2.0  # a peer that does not read for this long loses its connection
CONNECT_TIMEOUT_S = 2.0  # connecting to the target
Address = tuple[str, int]
Action = Callable[[], None]


@dataclass(frozen=True, kw_only=True)
class RelayStats:
    """The relay's counters: time since open, outage seconds so far, connections, and each
    direction's (the record `link_sim` puts in its status)."""

    elapsed_s: float
    outage_s: float
    connections: int  # TCP: accepted so far; UDP: 1 once the base side has sent
    connect_failures: int  # TCP: accepted connections whose target could not be reached
    uplink: LinkDirectionStats  # base -> vehicle
    downlink: LinkDirectionStats  # vehicle -> base


class _Scheduler:
    """One direction: asks the model for each unit's fate and delivers it when due."""

    def __init__(self, direction: Direction, outages: Outages, now_s: Callable[[], float],
                 stop: threading.Event) -> None:
        self._dir = direction
        self._outages = outages
        self._now_s = now_s
        self._stop = stop
        self.cond = threading.Condition()
        self._heap: list[tuple[float, int, int, Action]] = []
        self._order = itertools.count()
        self._stream_last_s = 0.0
        self._drops = dict.fromkeys(Drop, 0)
        self._units_out = 0
        self._bytes_out = 0
        self._stalled_s = 0.0
        self._queued_bytes = 0
        self._delay_min_s: float | None = None
        self._delays_s: deque[float] = deque(maxlen=DELAY_WINDOW)

    def offer(self, size: int, *, stream: bool, deliver: Action) -> float | None:
        """Hand one unit to the model and schedule `deliver` at its fate's time(s); the
        (last) delivery time, or None when dropped."""
        with self.cond:
            t = self._now_s()
            fate = self._dir.offer(t, size, stream=stream)
            self._stalled_s += fate.stalled_s
            if fate.dropped is not None:
                self._drops[fate.dropped] += 1
                self.cond.notify_all()
                return None
            last: float | None = None
            for at in fate.deliver_s:
                end = self._outages.end_of(at)
                if stream:  # in flight when an outage began: held until its end, order kept
                    at = max(at if end is None else end, self._stream_last_s)
                    self._stream_last_s = at
                elif end is not None:
                    self._drops[Drop.OUTAGE] += 1
                    continue
                self._push(at, size, deliver)
                last = at
            if last is not None:
                d = last - t
                self._delays_s.append(d)
                self._delay_min_s = d if self._delay_min_s is None else min(self._delay_min_s, d)
            self.cond.notify_all()
            return last

    def after_stream(self, at_s: float, action: Action) -> None:
        """Run `action` (no bytes) at at_s or later, after every unit already due by then."""
        with self.cond:
            self._push(max(at_s, self._now_s()), 0, action)
            self.cond.notify_all()

    def _push(self, at_s: float, size: int, action: Action) -> None:
        heapq.heappush(self._heap, (at_s, next(self._order), size, action))
        self._queued_bytes += size

    def run(self) -> None:
        while not self._stop.is_set():
            with self.cond:
                if not self._heap:
                    self.cond.wait(IDLE_WAIT_S)
                    continue
                wait_s = self._heap[0][0] - self._now_s()
                if wait_s > 0.0:
                    self.cond.wait(min(wait_s, IDLE_WAIT_S))
                    continue
                _, _, size, action = heapq.heappop(self._heap)
                self._queued_bytes -= size
                if size:  # counted as handed over before the peer can see it
                    self._units_out += 1
                    self._bytes_out += size
                self.cond.notify_all()
            action()  # outside the lock: a slow peer does not hold up offers

    def wake(self) -> None:
        with self.cond:
            self.cond.notify_all()

    def stats(self, t_s: float) -> LinkDirectionStats:
        with self.cond:
            if self._outages.end_of(t_s) is not None:
                state = "outage"
            else:
                state = "bad" if self._dir.bad_state else "up"
            return LinkDirectionStats(
                bytes_in=self._dir.bytes, units_in=self._dir.units,
                bytes_out=self._bytes_out, units_out=self._units_out,
                dropped_loss=self._drops[Drop.LOSS], dropped_queue=self._drops[Drop.QUEUE],
                dropped_outage=self._drops[Drop.OUTAGE], stalls=self._dir.stalls,
                stalled_s=self._stalled_s,
                queue_depth=sum(1 for e in self._heap if e[2]), queued_bytes=self._queued_bytes,
                delay_min_ms=None if self._delay_min_s is None else self._delay_min_s * 1e3,
                delay_p50_ms=statistics.median(self._delays_s) * 1e3 if self._delays_s else None,
                state=state,
            )


class _RelayBase(LinkBase):
    """The model, the relay's clock and the two schedulers; subclasses add sockets and I/O."""

    def __init__(self, profile: LinkProfile, listen: Address, target: Address, *,
                 clock: Clock = MONOTONIC, horizon_s: float = 3600.0) -> None:
        super().__init__()
        self.profile = profile
        self._listen_addr = listen
        self.target = target
        self._clock = clock
        self._horizon_s = horizon_s
        self._t0_ns = 0
        self.model = LinkModel(profile, horizon_s=horizon_s)
        self.uplink = _Scheduler(self.model.uplink, self.model.outages, self.now_s, self.stopping)
        self.downlink = _Scheduler(
            self.model.downlink, self.model.outages, self.now_s, self.stopping)
        self._io: Worker | None = None
        self._wake_r: socket.socket | None = None  # wakes the I/O thread's select on close
        self._wake_w: socket.socket | None = None
        self._count_lock = threading.Lock()
        self._connections = 0
        self._connect_failures = 0

    def now_s(self) -> float:
        """Seconds since the relay opened (the time of the profile's outages)."""
        return (self._clock.now_ns() - self._t0_ns) / 1e9

    @property
    def started_ns(self) -> int:
        """When the relay opened (its time 0), on its clock."""
        return self._t0_ns

    def wait_until_s(self, t_s: float) -> None:
        """Wait on the relay's clock until its time reaches t_s (or the relay closes)."""
        self._clock.wait_until_ns(self._t0_ns + round(t_s * 1e9), self.stopping)

    @property
    def address(self) -> Address:
        """The bound listening address (port 0 resolved)."""
        raise NotImplementedError

    @property
    def port(self) -> int:
        return self.address[1]

    def _start(self, name: str) -> None:
        """A fresh model (same seed, same fates), time zero now, and the three workers."""
        self.model = LinkModel(self.profile, horizon_s=self._horizon_s)
        self.uplink = _Scheduler(self.model.uplink, self.model.outages, self.now_s, self.stopping)
        self.downlink = _Scheduler(
            self.model.downlink, self.model.outages, self.now_s, self.stopping)
        self._connections = self._connect_failures = 0
        self._t0_ns = self._clock.now_ns()
        self._wake_r, self._wake_w = socket.socketpair()
        self._io = self.worker(f"{name}-io", self._run_io)
        self.worker(f"{name}-up", self.uplink.run)
        self.worker(f"{name}-down", self.downlink.run)

    def _stop_workers(self) -> None:
        """Wake every worker, wait for them, close the wake pair."""
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                self._wake_w.send(b"x")
        self.uplink.wake()
        self.downlink.wake()
        for w in list(self._workers):
            w.join()
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None

    def _selector(self) -> selectors.BaseSelector:
        """A selector that already watches the wake pair (its key's data is "wake")."""
        assert self._wake_r is not None
        sel = selectors.DefaultSelector()
        sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        return sel

    def _run_io(self) -> None:
        raise NotImplementedError

    def wait_units(self, uplink_units: int, *, timeout_s: float) -> bool:
        """Wait until the relay has read at least `uplink_units` uplink units; True if so."""
        with self.uplink.cond:
            return self.uplink.cond.wait_for(
                lambda: self.model.uplink.units >= uplink_units, timeout_s)

    def stats(self) -> RelayStats:
        t = self.now_s()
        with self._count_lock:
            conns, fails = self._connections, self._connect_failures
        return RelayStats(
            elapsed_s=t, outage_s=self.model.outages.down_s(t), connections=conns,
            connect_failures=fails, uplink=self.uplink.stats(t),
            downlink=self.downlink.stats(t),
        )


class _Pair:
    """One relayed TCP connection: the base side's socket and the target's."""

    def __init__(self, base: socket.socket, vehicle: socket.socket) -> None:
        self.base = base
        self.vehicle = vehicle
        self.lock = threading.Lock()
        self.closed = False
        self.eof_delivered = 0  # 2: both directions ended, the pair can be closed
        self.last_s = {"up": 0.0, "down": 0.0}  # the last delivery scheduled per direction

    def send(self, sock: socket.socket, data: bytes) -> None:
        with self.lock:
            if self.closed:
                return
            try:
                sock.sendall(data)
            except OSError:
                self._close_locked()

    def end(self, sock: socket.socket) -> None:
        """The other side ended its stream: end this one's writing; close after both."""
        with self.lock:
            if self.closed:
                return
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_WR)
            self.eof_delivered += 1
            if self.eof_delivered >= 2:
                self._close_locked()

    def abort(self) -> None:
        for s in (self.base, self.vehicle):  # unblocks a sender waiting in sendall
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        with self.lock:
            self._close_locked()

    def _close_locked(self) -> None:
        if not self.closed:
            self.closed = True
            self.base.close()
            self.vehicle.close()


class TcpLinkRelay(_RelayBase):
    """A TCP relay: every connection accepted on `listen` gets one to `target`; each recv()
    chunk is one stream unit (order kept, loss stalls, outages hold everything)."""

    def __init__(self, profile: LinkProfile, target: Address, listen: Address = ("127.0.0.1", 0),
                 *, clock: Clock = MONOTONIC, horizon_s: float = 3600.0) -> None:
        super().__init__(profile, listen, target, clock=clock, horizon_s=horizon_s)
        self._listener: socket.socket | None = None
        self._pairs: list[_Pair] = []
        self._pairs_lock = threading.Lock()

    @property
    def address(self) -> Address:
        if self._listener is None:
            raise RuntimeError("relay not open")
        host, port = self._listener.getsockname()[:2]
        return str(host), int(port)

    def _open(self) -> None:
        self._listener = socket.create_server(self._listen_addr, backlog=16)
        self._listener.setblocking(False)
        self._pairs = []
        self._start(f"link-tcp-{self.port}")

    def _close(self) -> None:
        with self._pairs_lock:
            pairs, self._pairs = self._pairs, []
        for p in pairs:
            p.abort()
        self._stop_workers()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def _run_io(self) -> None:
        assert self._listener is not None
        with self._selector() as sel:
            sel.register(self._listener, selectors.EVENT_READ, None)
            while not self.stopping.is_set():
                for key, _ in sel.select(IDLE_WAIT_S):
                    if key.data == "wake":
                        continue
                    if key.data is None:
                        self._accept(sel)
                    else:
                        pair, up = key.data
                        self._read(sel, pair, up)

    def _accept(self, sel: selectors.BaseSelector) -> None:
        assert self._listener is not None
        try:
            base, _ = self._listener.accept()
        except BlockingIOError:
            return
        try:
            vehicle = socket.create_connection(self.target, timeout=CONNECT_TIMEOUT_S)
        except OSError:
            base.close()
            with self._count_lock:
                self._connect_failures += 1
            return
        for s in (base, vehicle):
            s.settimeout(SEND_TIMEOUT_S)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for key in list(sel.get_map().values()):  # closed pairs: their fds may be reused
            if isinstance(key.data, tuple) and key.data[0].closed:
                sel.unregister(key.fileobj)
        pair = _Pair(base, vehicle)
        with self._pairs_lock:
            self._pairs = [p for p in self._pairs if not p.closed] + [pair]
        with self._count_lock:
            self._connections += 1
        sel.register(base, selectors.EVENT_READ, (pair, True))
        sel.register(vehicle, selectors.EVENT_READ, (pair, False))

    def _read(self, sel: selectors.BaseSelector, pair: _Pair, up: bool) -> None:
        src, dst = (pair.base, pair.vehicle) if up else (pair.vehicle, pair.base)
        sched, name = (self.uplink, "up") if up else (self.downlink, "down")
        try:
            data = src.recv(RECV_BYTES)
        except (BlockingIOError, TimeoutError):
            return
        except OSError:  # reset: the connection ends at once both ways
            for s in (pair.base, pair.vehicle):
                with contextlib.suppress(KeyError, ValueError):
                    sel.unregister(s)
            pair.abort()
            return
        if not data:  # end of stream: passed on after the bytes before it
            sel.unregister(src)
            sched.after_stream(pair.last_s[name], lambda: pair.end(dst))
            return
        at = sched.offer(len(data), stream=True, deliver=lambda: pair.send(dst, data))
        if at is not None:
            pair.last_s[name] = at


class UdpLinkRelay(_RelayBase):
    """A UDP relay for one base-side peer (the last address that sent to `listen`) and one
    target: datagrams are dropped, delayed, reordered and duplicated as the model says."""

    def __init__(self, profile: LinkProfile, target: Address, listen: Address = ("127.0.0.1", 0),
                 *, clock: Clock = MONOTONIC, horizon_s: float = 3600.0) -> None:
        super().__init__(profile, listen, target, clock=clock, horizon_s=horizon_s)
        self._base_sock: socket.socket | None = None
        self._vehicle_sock: socket.socket | None = None
        self._peer: Address | None = None

    @property
    def address(self) -> Address:
        if self._base_sock is None:
            raise RuntimeError("relay not open")
        host, port = self._base_sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def peer(self) -> Address | None:
        """The base-side peer downlink datagrams go to (None before it has sent)."""
        return self._peer

    def _open(self) -> None:
        self._peer = None
        self._base_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._base_sock.bind(self._listen_addr)
            self._vehicle_sock.connect(self.target)
        except OSError:
            self._base_sock.close()
            self._vehicle_sock.close()
            raise
        for s in (self._base_sock, self._vehicle_sock):
            s.setblocking(False)
        self._start(f"link-udp-{self.port}")

    def _close(self) -> None:
        self._stop_workers()
        for s in (self._base_sock, self._vehicle_sock):
            if s is not None:
                s.close()
        self._base_sock = self._vehicle_sock = None

    def _run_io(self) -> None:
        base, vehicle = self._base_sock, self._vehicle_sock
        assert base is not None and vehicle is not None
        with self._selector() as sel:
            sel.register(base, selectors.EVENT_READ, True)
            sel.register(vehicle, selectors.EVENT_READ, False)
            while not self.stopping.is_set():
                for key, _ in sel.select(IDLE_WAIT_S):
                    if key.data != "wake":
                        self._read(base, vehicle, up=bool(key.data))

    def _read(self, base: socket.socket, vehicle: socket.socket, *, up: bool) -> None:
        try:
            if up:
                data, addr = base.recvfrom(RECV_BYTES)
            else:
                data = vehicle.recv(RECV_BYTES)
        except OSError:  # nothing there, or the target's port refused an earlier datagram
            return
        if up:
            if self._peer is None:
                with self._count_lock:
                    self._connections = 1
            self._peer = (str(addr[0]), int(addr[1]))
            self.uplink.offer(len(data), stream=False, deliver=lambda: _send(vehicle, data))
            return
        peer = self._peer
        if peer is not None:
            self.downlink.offer(
                len(data), stream=False, deliver=lambda: _send(base, data, peer))


def _send(sock: socket.socket, data: bytes, to: Address | None = None) -> None:
    """Send one datagram; a full buffer or a refused port loses it, as UDP does."""
    with contextlib.suppress(OSError):
        if to is None:
            sock.send(data)
        else:
            sock.sendto(data, to)


# --------------------------------------------------------------------------- service

EXIT_USAGE = 2  # as `dkb run` for a config it cannot use


def parse_address(text: str, name: str) -> Address:
    """`HOST:PORT` -> (host, port); ValueError naming `name` otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{name}: {text!r} is not HOST:PORT")
    return host.strip("[]"), int(port)


@dataclass(frozen=True, kw_only=True)
class LinkSimConfig(ServiceConfig):
    """`link_sim`: relay `listen` (the base side's end) to `target` (the vehicle side's)."""

    profile: str  # a link profile file, e.g. deploy/links/wifi-busy.toml
    target: str  # HOST:PORT of the vehicle side
    listen: str = "127.0.0.1:0"  # HOST:PORT; port 0: OS-assigned (logged, and in the status)
    transport: Literal["tcp", "udp"] = "tcp"
    # keys of the profile replaced, as tables or `--set link.uplink.delay_ms=30`
    link: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.transport not in ("tcp", "udp"):
            raise ValueError(f"transport: {self.transport!r} not one of tcp, udp")
        parse_address(self.target, "target")
        parse_address(self.listen, "listen")


def _merged(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        old = out.get(k)
        out[k] = _merged(old, v) if isinstance(old, dict) and isinstance(v, dict) else v
    return out


def link_profile(cfg: LinkSimConfig) -> LinkProfile:
    """The config's profile file with its `link` keys on top; ConfigError names the file."""
    where = cfg.profile if not cfg.link else f"{cfg.profile} (with link keys {cfg.link})"
    try:
        with open(cfg.profile, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as e:
        raise ConfigError(f"{cfg.profile}: cannot read ({e.strerror or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{cfg.profile}: invalid TOML ({e})") from None
    return config_from_dict(LinkProfile, _merged(data, cfg.link), where)


def run_link_sim(cfg: LinkSimConfig) -> int:
    try:
        profile = link_profile(cfg)
    except ConfigError as e:
        print(f"dkb run {cfg.identity.name}: {e}", file=sys.stderr)
        return EXIT_USAGE
    target = parse_address(cfg.target, "target")
    listen = parse_address(cfg.listen, "listen")
    with Service(cfg.identity, cfg.session) as svc:
        relay_cls = TcpLinkRelay if cfg.transport == "tcp" else UdpLinkRelay
        relay: _RelayBase = relay_cls(profile, target, listen, clock=svc.clock)
        try:
            relay.open()
        except OSError as e:
            svc.log.error("cannot relay %s %s -> %s: %s", cfg.transport, cfg.listen, cfg.target, e)
            return 1
        host, port = relay.address
        bound = f"{host}:{port}"
        svc.log.info("relaying %s %s -> %s over link %r", cfg.transport, bound, cfg.target,
                     profile.name)

        def stats() -> LinkSimStats:
            s = relay.stats()
            return LinkSimStats(
                profile=profile.name, transport=cfg.transport, listen=bound, target=cfg.target,
                elapsed_s=max(0.0, s.elapsed_s), outage_s=s.outage_s,
                connections=s.connections, connect_failures=s.connect_failures,
                uplink=s.uplink, downlink=s.downlink, started_ns=relay.started_ns,
            )

        svc.set_stats(stats)
        try:
            return svc.run()
        finally:
            relay.close()
