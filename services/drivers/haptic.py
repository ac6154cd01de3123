"""The haptic device interface, and its UDP implementation (haptic_sim, or a hardware bridge).

`HapticDevice` is what the joystick service drives: a `Link` (open, close, is_open, a
context manager) with `read()` -> the newest `HapticSample` (or None before the first),
`command(servo_ref_m)` -> the reference actually applied, and `counters()`. A driver for a real
device (USB HID, a vendor SDK such as a Falcon's or an Omega's) implements the same protocol
and is registered under its own `device.kind` in the joystick service; nothing else changes.

UDP protocol, fixed little-endian structs (like a USB HID report), one per datagram:

    device -> host  <4sIq3d3d>  b"DKBH", seq (u32), t_ns (device clock), position_m, force_n
    host -> device  <4sIq3d>    b"DKBC", seq (u32), t_ns (host clock), xi_ref_m

The device answers the last address it heard from; it holds the last reference while the
host is quiet and servos to 0 after 100 ms of silence. Bad or short datagrams are counted
and dropped on both sides (`HapticDecodeError` says what was wrong).
"""

from __future__ import annotations

import math
import select
import socket
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
import numpy.typing as npt

from services.common.clock import MONOTONIC, Clock
from services.common.lifecycle import Link, LinkBase

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

SAMPLE_MAGIC = b"DKBH"
COMMAND_MAGIC = b"DKBC"
SAMPLE_STRUCT = struct.Struct("<4sIq3d3d")  # 64 bytes
COMMAND_STRUCT = struct.Struct("<4sIq3d")  # 40 bytes
MAX_POSITION_M = 10.0
MAX_FORCE_N = 1e4
MAX_DATAGRAM = 2048  # read buffer: longer datagrams are bad anyway
MAX_DRAIN = 256  # datagrams handled per read(), so a flood cannot stall the caller
SEQ_MOD = 1 << 32


class HapticDecodeError(ValueError):
    """A datagram that is not a valid sample or command; the text says what is wrong."""


class HapticSample(NamedTuple):
    """One device report: end-effector position and measured pilot force (device axes = FLU).
    A NamedTuple, as HapticCommand (the host reads one a millisecond); it holds arrays, so
    compare fields, not samples."""

    seq: int
    stamp_ns: int  # the device's clock
    position_m: FloatArray  # (3,)
    force_n: FloatArray  # (3,)
    received_ns: int  # the host's clock when it arrived


class HapticCommand(NamedTuple):
    """One host command: the servo reference xi_ref (eq. 6). A NamedTuple: the device takes
    one a millisecond, and a frozen dataclass costs more to make than the decoding."""

    seq: int
    stamp_ns: int  # the host's clock
    servo_ref_m: Vec3


@dataclass(frozen=True, kw_only=True)
class HapticCounters:
    """What a host-side driver counted since it was made."""

    samples: int  # valid samples taken as the newest
    bad_datagrams: int  # not a valid sample
    old_datagrams: int  # older than the newest (reordered or repeated)
    send_errors: int  # commands that could not be sent (and failed receives)
    commands_sent: int
    last_error: str  # "" if none


class HapticDevice(Link, Protocol):
    """What the joystick service needs of a haptic device."""

    def read(self) -> HapticSample | None:
        """The newest sample received so far (None before the first)."""
        ...

    def command(self, servo_ref_m: FloatArray) -> FloatArray:
        """Send the servo reference; returns the reference actually applied."""
        ...

    def counters(self) -> HapticCounters: ...


# --------------------------------------------------------------------------- codec


def _within(values: Vec3, name: str, limit: float) -> Vec3:
    """The 3 values if each is within +-limit (so finite); else the first that is not."""
    x, y, z = values
    if -limit <= x <= limit and -limit <= y <= limit and -limit <= z <= limit:
        return values
    bad = next(v for v in values if not -limit <= v <= limit)
    if not math.isfinite(bad):
        raise HapticDecodeError(f"{name}: non-finite value {bad}")
    raise HapticDecodeError(f"{name}: {bad} beyond +-{limit}")


def _check_out(value: npt.ArrayLike | Vec3, name: str) -> Vec3:
    """`value` as 3 finite floats for the wire; ValueError naming it if it is not."""
    # the 1 kHz paths, without numpy's reductions: a float64 3-vector (the joystick's xi_ref),
    # a tuple of 3 floats (haptic_sim's model state); a nan or inf anywhere makes the sum so
    if isinstance(value, np.ndarray) and value.shape == (3,) and value.dtype == np.float64:
        x, y, z = value.tolist()
        if math.isfinite(x + y + z):
            return x, y, z
    elif isinstance(value, tuple) and len(value) == 3:
        x, y, z = value
        if (type(x) is float and type(y) is float and type(z) is float
                and math.isfinite(x + y + z)):
            return x, y, z
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite 3-vector, got {value!r}")
    x, y, z = a.tolist()
    return x, y, z


def _fields(data: bytes, st: struct.Struct, magic: bytes, what: str) -> tuple[Any, ...]:
    """The struct's fields of a datagram whose length, magic and t_ns are right."""
    if len(data) != st.size:
        raise HapticDecodeError(f"{what}: length {len(data)}, expected {st.size}")
    fields = st.unpack(data)
    if fields[0] != magic:
        raise HapticDecodeError(f"{what}: magic {fields[0]!r}, expected {magic!r}")
    if fields[2] < 0:
        raise HapticDecodeError(f"{what}: negative t_ns {fields[2]}")
    return fields


def encode_sample(
    seq: int, stamp_ns: int, position_m: npt.ArrayLike | Vec3, force_n: npt.ArrayLike | Vec3
) -> bytes:
    """A device -> host datagram; ValueError on non-finite values."""
    p = _check_out(position_m, "position_m")
    f = _check_out(force_n, "force_n")
    return SAMPLE_STRUCT.pack(SAMPLE_MAGIC, seq % SEQ_MOD, stamp_ns, *p, *f)


def decode_sample(data: bytes, received_ns: int) -> HapticSample:
    """A device -> host datagram as a HapticSample; HapticDecodeError if it is not one."""
    _, seq, t_ns, *rest = _fields(bytes(data), SAMPLE_STRUCT, SAMPLE_MAGIC, "sample")
    position = _within((rest[0], rest[1], rest[2]), "sample.position_m", MAX_POSITION_M)
    force = _within((rest[3], rest[4], rest[5]), "sample.force_n", MAX_FORCE_N)
    return HapticSample(seq=seq, stamp_ns=t_ns, position_m=np.array(position),
                        force_n=np.array(force), received_ns=received_ns)


def encode_command(seq: int, stamp_ns: int, servo_ref_m: npt.ArrayLike | Vec3) -> bytes:
    """A host -> device datagram; ValueError on non-finite values."""
    r = _check_out(servo_ref_m, "servo_ref_m")
    return COMMAND_STRUCT.pack(COMMAND_MAGIC, seq % SEQ_MOD, stamp_ns, *r)


def decode_command(data: bytes) -> HapticCommand:
    """A host -> device datagram as a HapticCommand; HapticDecodeError if it is not one."""
    _, seq, t_ns, x, y, z = _fields(bytes(data), COMMAND_STRUCT, COMMAND_MAGIC, "command")
    return HapticCommand(seq=seq, stamp_ns=t_ns,
                         servo_ref_m=_within((x, y, z), "command.servo_ref_m", MAX_POSITION_M))


def seq_newer(a: int, b: int) -> bool:
    """True if u32 sequence number a comes after b (serial-number arithmetic, RFC 1982)."""
    d = (a - b) % SEQ_MOD
    return 0 < d < SEQ_MOD // 2


def _queued_poller(sock: socket.socket) -> select.poll:
    """A poll object that says whether `sock` has a datagram (or an error) queued."""
    poller = select.poll()
    poller.register(sock, select.POLLIN)
    return poller


# --------------------------------------------------------------------------- UDP host side


class UdpHapticDevice(LinkBase):
    """The host end of the UDP device protocol (implements HapticDevice).

    `open()` connects the socket to (host, port), so only the device's datagrams are received,
    and sends a zero reference so the device learns our address. `read()` drains what has
    arrived and keeps the newest valid sample, stamped with `clock`; older or reordered
    samples are ignored; bad datagrams are counted in `bad_datagrams` (`last_error` says why).
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        workspace_m: Sequence[float] = (0.06, 0.06, 0.06),
        clock: Clock = MONOTONIC,
    ) -> None:
        super().__init__()
        if not 0 < port < 65536:
            raise ValueError(f"port: {port} not in 1..65535")
        ws = np.asarray(workspace_m, dtype=np.float64)
        if ws.shape != (3,) or not np.all(np.isfinite(ws) & (ws > 0)):
            raise ValueError(f"workspace_m: expected 3 finite numbers > 0, got {workspace_m!r}")
        self.host, self.port = host, port
        self.workspace_m = ws
        self._ws: tuple[float, float, float] = (float(ws[0]), float(ws[1]), float(ws[2]))
        self.clock = clock
        self._sock: socket.socket | None = None
        self._latest: HapticSample | None = None
        self._seq = 0
        self.samples = 0
        self.bad_datagrams = 0
        self.old_datagrams = 0
        self.send_errors = 0
        self.commands_sent = 0
        self.last_error = ""

    # lifecycle

    def _open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.connect((self.host, self.port))
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._queued = _queued_poller(sock)
        self.command(np.zeros(3))

    def _close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    # data

    def counters(self) -> HapticCounters:
        return HapticCounters(
            samples=self.samples,
            bad_datagrams=self.bad_datagrams,
            old_datagrams=self.old_datagrams,
            send_errors=self.send_errors,
            commands_sent=self.commands_sent,
            last_error=self.last_error,
        )

    def offer_datagram(self, data: bytes, received_ns: int) -> HapticSample | None:
        """Handle one datagram (what read() does with each); the sample if it is the newest."""
        try:
            s = decode_sample(data, received_ns)
        except HapticDecodeError as e:
            self.bad_datagrams += 1
            self.last_error = str(e)
            return None
        if self._latest is not None and not seq_newer(s.seq, self._latest.seq):
            self.old_datagrams += 1
            return None
        self._latest = s
        self.samples += 1
        return s

    def read(self) -> HapticSample | None:
        sock = self._sock
        if sock is None:
            raise RuntimeError("UdpHapticDevice.read: not open")
        for _ in range(MAX_DRAIN):
            try:
                data = sock.recv(MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError as e:  # ICMP port unreachable while the device is not up
                self.send_errors += 1
                self.last_error = f"recv: {e}"
                break
            self.offer_datagram(data, self.clock.now_ns())
            if not self._queued.poll(0):  # drained: cheaper than a recvfrom raising
                break
        return self._latest

    def command(self, servo_ref_m: FloatArray) -> FloatArray:
        sock = self._sock
        if sock is None:
            raise RuntimeError("UdpHapticDevice.command: not open")
        x, y, z = _check_out(servo_ref_m, "servo_ref_m")
        wx, wy, wz = self._ws
        # clipped to the workspace (comparisons: cheaper than min and max at 1 kHz)
        x = -wx if x < -wx else wx if x > wx else x
        y = -wy if y < -wy else wy if y > wy else y
        z = -wz if z < -wz else wz if z > wz else z
        applied = np.array((x, y, z))
        data = COMMAND_STRUCT.pack(COMMAND_MAGIC, self._seq, self.clock.now_ns(), x, y, z)
        self._seq = (self._seq + 1) % SEQ_MOD
        try:
            sock.send(data)
            self.commands_sent += 1
        except OSError as e:  # refused (device not up) or buffer full: the next tick retries
            self.send_errors += 1
            self.last_error = f"send: {e}"
        return applied


# --------------------------------------------------------------------------- UDP device side


class UdpDeviceEndpoint(LinkBase):
    """The device end of the UDP protocol (haptic_sim): newest command in, samples out.

    Bound on construction, so a port in use fails there, before anything else starts (a
    `with` block or `open()` after that changes nothing); `close()` unbinds, `open()` binds
    again. Samples go to the address the last valid command came from.
    """

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        self.host, self.port = host, port
        self._sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None
        self._last: HapticCommand | None = None
        self.commands = 0
        self.bad_datagrams = 0
        self.old_datagrams = 0
        self.send_errors = 0
        self.samples_sent = 0
        self.last_error = ""
        self.open()

    def _open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind((self.host, self.port))
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._queued = _queued_poller(sock)
        self.peer, self._last = None, None

    def _close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _socket(self, what: str) -> socket.socket:
        sock = self._sock
        if sock is None:
            raise RuntimeError(f"UdpDeviceEndpoint.{what}: not open")
        return sock

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._socket("address").getsockname()[:2]
        return str(host), int(port)

    def offer_datagram(self, data: bytes, addr: tuple[str, int]) -> HapticCommand | None:
        """Handle one datagram; the command if it is valid and newer than the last one."""
        try:
            cmd = decode_command(data)
        except HapticDecodeError as e:
            self.bad_datagrams += 1
            self.last_error = str(e)
            return None
        if addr != self.peer:  # a (re)started host: its sequence starts afresh
            self.peer, self._last = addr, None
        if self._last is not None and not seq_newer(cmd.seq, self._last.seq):
            self.old_datagrams += 1
            return None
        self._last = cmd
        self.commands += 1
        return cmd

    def poll(self) -> HapticCommand | None:
        """Drain the socket; the newest valid command received now (None if none arrived)."""
        sock = self._socket("poll")
        newest: HapticCommand | None = None
        for _ in range(MAX_DRAIN):
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError as e:
                self.send_errors += 1
                self.last_error = f"recv: {e}"
                break
            cmd = self.offer_datagram(data, addr)  # AF_INET: (host, port) already
            if cmd is not None:
                newest = cmd
            if not self._queued.poll(0):  # drained: cheaper than a recvfrom raising
                break
        return newest

    def send(self, seq: int, stamp_ns: int, position_m: npt.ArrayLike | Vec3,
             force_n: npt.ArrayLike | Vec3) -> bool:
        """Send a sample to the last host heard from; False if there is none or it failed."""
        sock = self._socket("send")
        if self.peer is None:
            return False
        try:
            sock.sendto(encode_sample(seq, stamp_ns, position_m, force_n), self.peer)
        except OSError as e:
            self.send_errors += 1
            self.last_error = f"send: {e}"
            return False
        self.samples_sent += 1
        return True
