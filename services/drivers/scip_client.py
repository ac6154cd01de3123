"""SCIP 2.0 client driver for Hokuyo laser scanners over TCP or a serial line.

`ScipClient` and its transports are `Link`s: `open()` (or `with`) connects and brings the
sensor to idle, `close()` stops a stream and disconnects. Scan times follow the sensor timer's
drift from the arrivals (`dkb_common.core.laser_reader.LaserClock`), anchored by TM syncs.
"""

from __future__ import annotations

import socket
from dataclasses import replace
from typing import Any, Protocol

from dkb_common.core.laser_reader import LaserClock, laser_clock_stamp, laser_clock_synced
from dkb_common.protocols.scip import (
    ClockMap,
    ClockSample,
    FrameSplitter,
    ScipError,
    ScipReply,
    ScipScan,
    ScipStatusError,
    SensorClock,
    SensorParams,
    StreamRequest,
    decode_scan,
    decode_value,
    estimate_clock,
    parse_kv_lines,
    parse_reply,
)
from services.common.clock import MONOTONIC, Clock
from services.common.lifecycle import Link, LinkBase

DEFAULT_TCP_PORT = 10940


class Transport(Link, Protocol):
    """A byte pipe to the sensor."""

    def write(self, data: bytes) -> None: ...

    def read(self, timeout_s: float) -> bytes:
        """Some bytes, or b'' after `timeout_s` without any; raises ConnectionError on EOF."""
        ...

    def reset_input(self) -> None: ...


class TcpTransport(LinkBase):
    """TCP, as on UST and UTM-30LX-EW models (port 10940)."""

    def __init__(self, host: str, port: int, timeout_s: float) -> None:
        super().__init__()
        self.host = host
        self.port = port
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None

    def _open(self) -> None:
        self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _io(self) -> socket.socket:
        if self._sock is None:
            raise ConnectionError("transport not open")
        return self._sock

    def write(self, data: bytes) -> None:
        self._io().sendall(data)

    def read(self, timeout_s: float) -> bytes:
        sock = self._io()
        sock.settimeout(max(timeout_s, 1e-4))
        try:
            data = sock.recv(65536)
        except TimeoutError:
            return b""
        if not data:
            raise ConnectionError("sensor closed the connection")
        return data

    def reset_input(self) -> None:
        pass  # stale data is drained by reading replies up to the expected echo


class SerialTransport(LinkBase):
    """USB CDC-ACM or RS-232C (8N1), as on URG-04LX and UTM-30LX."""

    def __init__(self, path: str, baudrate: int, timeout_s: float) -> None:
        super().__init__()
        self.path = path
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self._ser: Any = None  # serial.Serial, imported on open

    def _open(self) -> None:
        import serial  # pyserial; imported here so TCP users do not need it loaded

        self._ser = serial.Serial(self.path, baudrate=self.baudrate, timeout=self.timeout_s)

    def _close(self) -> None:
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    def _io(self) -> Any:
        if self._ser is None:
            raise ConnectionError("transport not open")
        return self._ser

    def write(self, data: bytes) -> None:
        ser = self._io()
        ser.write(data)
        ser.flush()

    def read(self, timeout_s: float) -> bytes:
        ser = self._io()
        ser.timeout = max(timeout_s, 1e-4)
        data: bytes = ser.read(max(1, ser.in_waiting))
        return data

    def reset_input(self) -> None:
        self._io().reset_input_buffer()


def _parse_target(target: str) -> tuple[str, str, int]:
    """'tcp://host:port', 'host[:port]', 'serial:///dev/x' or '/dev/x' -> (kind, where, port)."""
    if target.startswith("serial://"):
        return "serial", target[len("serial://") :], 0
    if target.startswith("/") or target.upper().startswith("COM"):
        return "serial", target, 0
    rest = target.removeprefix("tcp://")
    host, sep, port = rest.rpartition(":")
    if sep and port.isdigit() and "]" not in port:
        return "tcp", host.strip("[]"), int(port)
    return "tcp", rest.strip("[]"), DEFAULT_TCP_PORT


def make_transport(target: str, *, baudrate: int, timeout_s: float) -> Transport:
    """The (unopened) transport of a target string."""
    kind, where, port = _parse_target(target)
    if kind == "tcp":
        return TcpTransport(where, port, timeout_s)
    return SerialTransport(where, baudrate, timeout_s)


class ScipClient(LinkBase):
    """Client for a SCIP 2.0 sensor: parameters, clock sync, MD streaming with resync."""

    def __init__(
        self,
        target: str,
        *,
        baudrate: int = 115200,
        timeout_s: float = 1.0,
        clock: Clock = MONOTONIC,
    ) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        super().__init__()
        self.target = target
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.clock = clock
        self.errors = 0  # frames dropped for bad checksums, garbage or wrong format
        self.sensor_params: SensorParams | None = None
        self._sensor_clock = SensorClock()
        self._laser_clock = LaserClock()
        self._transport: Transport | None = None
        self._splitter = FrameSplitter()
        self._frames: list[tuple[bytes, int]] = []
        self._stream: StreamRequest | None = None

    @property
    def skew_ppm(self) -> float | None:
        """The sensor timer's rate against the host clock, as tracked (None: not yet)."""
        return self._laser_clock.skew_ppm

    @property
    def clock_map(self) -> ClockMap | None:
        """The TM map of the last `sync_clock`, None before (scan times mapped passively)."""
        return self._sensor_clock.clock_map

    # -- lifecycle ---------------------------------------------------------------------------

    def _open(self) -> None:
        """Open the transport and bring the sensor to a known idle state (QT, drained)."""
        transport = make_transport(self.target, baudrate=self.baudrate, timeout_s=self.timeout_s)
        transport.open()
        self._transport = transport
        try:
            transport.reset_input()
            try:
                self._command("QT")
            except ScipStatusError as e:
                if e.status != "0E":
                    raise
                self._command("TM2")  # left in time-adjust mode by an earlier client
                self._command("QT")
        except BaseException:
            self._drop_transport()
            raise

    def _close(self) -> None:
        """Stop a running stream (best effort) and close the transport."""
        if self._transport is None:
            return
        try:
            if self._stream is not None:
                self.stop()
        except (ScipError, OSError, TimeoutError):
            pass  # closing anyway
        finally:
            self._drop_transport()

    def _drop_transport(self) -> None:
        transport, self._transport = self._transport, None
        self._stream = None
        self._splitter.clear()
        self._frames.clear()
        if transport is not None:
            transport.close()

    # -- frame I/O ---------------------------------------------------------------------------

    def _io(self) -> Transport:
        if self._transport is None:
            raise ConnectionError("not connected; call open() first")
        return self._transport

    def _send(self, line: str) -> None:
        self._io().write(line.encode("ascii") + b"\n")

    def _next_frame(self, deadline_ns: int) -> tuple[ScipReply, int] | None:
        """The next well-formed frame and its receive time; bad frames are counted and skipped."""
        while True:
            while self._frames:
                raw, t = self._frames.pop(0)
                try:
                    return parse_reply(raw), t
                except ScipError:
                    self.errors += 1  # resync: the next frame starts after this empty line
            remaining_s = (deadline_ns - self.clock.now_ns()) / 1e9
            if remaining_s <= 0:
                return None
            data = self._io().read(remaining_s)
            if data:
                t = self.clock.now_ns()
                dropped = self._splitter.dropped_bytes
                self._frames.extend((f, t) for f in self._splitter.feed(data))
                if self._splitter.dropped_bytes != dropped:
                    self.errors += 1

    def _command(self, line: str, timeout_s: float | None = None) -> ScipReply:
        """Send one command; skip other frames until its echo; raise on an error status."""
        self._send(line)
        deadline = self.clock.now_ns() + round((timeout_s or self.timeout_s) * 1e9)
        while True:
            got = self._next_frame(deadline)
            if got is None:
                raise TimeoutError(f"no reply to {line!r} within {timeout_s or self.timeout_s} s")
            reply, _ = got
            if reply.echo != line:
                continue  # a scan frame of a stream, or a stale reply
            if reply.status not in ("00", "02") or (reply.status == "02" and line != "BM"):
                raise ScipStatusError(line, reply.status)
            return reply

    # -- commands ----------------------------------------------------------------------------

    def version(self) -> dict[str, str]:
        """VV: VEND, PROD, FIRM, PROT, SERI."""
        return parse_kv_lines(self._command("VV").lines)

    def params(self) -> SensorParams:
        """PP, parsed and cached in `sensor_params`."""
        self.sensor_params = SensorParams.from_pp(parse_kv_lines(self._command("PP").lines))
        return self.sensor_params

    def state(self) -> dict[str, str]:
        """II: MODL, LASR, SCSP, MESM, SBPS, TIME, STAT."""
        return parse_kv_lines(self._command("II").lines)

    def laser_on(self) -> None:
        """BM (status 02 'already on' is accepted)."""
        self._command("BM")

    def sync_clock(self, samples: int = 10) -> ClockMap:
        """TM0, `samples` x TM1, TM2: map sensor ms to host ns with the minimum-RTT sample."""
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        if self._stream is not None:
            raise ScipError("sync_clock needs an idle sensor; call stop() first")
        taken: list[ClockSample] = []
        self._command("TM0")
        try:
            for _ in range(samples):
                t0 = self.clock.now_ns()
                reply = self._command("TM1")
                t1 = self.clock.now_ns()
                if len(reply.lines) != 1 or len(reply.lines[0]) != 4:
                    raise ScipError(f"TM1 reply line 3: expected 4 timer chars, {reply.lines!r}")
                taken.append(ClockSample(send_ns=t0, sensor_ms=decode_value(reply.lines[0]),
                                         receive_ns=t1))
        finally:
            self._command("TM2")
        clock_map = estimate_clock(taken)
        self._sensor_clock = SensorClock.synced(clock_map)
        self._laser_clock = laser_clock_synced(self._laser_clock, clock_map)
        return clock_map

    def start_stream(
        self,
        start_step: int | None = None,
        end_step: int | None = None,
        cluster: int = 1,
        *,
        interval: int = 0,
        count: int = 0,
        two_char: bool = False,
        tag: str = "",
    ) -> StreamRequest:
        """MD (or MS with `two_char`) over start..end steps; defaults AMIN..AMAX, unbounded."""
        p = self.sensor_params or self.params()
        req = StreamRequest(
            command="MS" if two_char else "MD",
            start_step=p.amin if start_step is None else start_step,
            end_step=p.amax if end_step is None else end_step,
            cluster=cluster, interval=interval, count=count, tag=tag,
        )
        if not 0 <= req.start_step <= req.end_step <= p.amax:
            raise ValueError(f"steps {req.start_step}..{req.end_step} not within 0..{p.amax}")
        if not 0 <= cluster <= 99 or not 0 <= interval <= 9 or not 0 <= count <= 99:
            raise ValueError("cluster 0..99, interval 0..9 and count 0..99 are required")
        if self._stream is not None:
            self.stop()  # a second MD while streaming is not reliable on every sensor
        self._command(req.line())
        self._stream = req
        return req

    def read_scan(self, timeout_s: float | None = None) -> ScipScan:
        """The next scan frame of the running stream; bad frames are counted and skipped."""
        req = self._stream
        p = self.sensor_params
        if req is None or p is None:
            raise ScipError("no stream running; call start_stream() first")
        deadline = self.clock.now_ns() + round((timeout_s or self.timeout_s) * 1e9)
        while True:
            got = self._next_frame(deadline)
            if got is None:
                raise TimeoutError(f"no scan within {timeout_s or self.timeout_s} s")
            reply, receive_ns = got
            if not reply.echo.startswith(req.prefix()):
                continue  # another command's reply
            if reply.status == "00":
                continue  # a late ack
            if reply.status == "0M":
                self.errors += 1  # unstable; the sensor keeps streaming
                continue
            if reply.status != "99":
                self._stream = None
                raise ScipStatusError(req.line(), reply.status)
            try:
                scan, self._sensor_clock = decode_scan(
                    reply, req, p, receive_ns=receive_ns, clock=self._sensor_clock
                )
            except ScipError:
                self.errors += 1
                continue
            unwrapped = self._sensor_clock.last_sensor_ms
            assert unwrapped is not None  # set by every stamp
            stamp_ns, self._laser_clock = laser_clock_stamp(
                self._laser_clock, unwrapped, receive_ns, mapped_ns=scan.stamp_ns)
            scan = replace(scan, stamp_ns=stamp_ns)
            if req.count and scan.remaining == 0:
                self._stream = None  # the sensor is idle after the last requested scan
            return scan

    def stop(self) -> None:
        """QT; scan frames still arriving before the QT reply are discarded."""
        self._stream = None
        self._command("QT")

    @property
    def streaming(self) -> bool:
        return self._stream is not None
