"""Hokuyo SCIP 2.0: checksums, value codecs, reply framing, sensor parameters, clock mapping,
scan frames -> host-stamped scans.

The sensor side (the emulator's state machine) is in dkb_common/sim/scip_device.py.

Pure code: no sockets, no threads; time is an argument (`now_ns`). The byte formats follow
Hokuyo's "Communication Protocol Specification For SCIP2.0 Standard" (C-42-03320B) and the
UST-series specification (C-42-04076); docs/scip.md lists what is implemented.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Final

import numpy as np
import numpy.typing as npt

LF: Final = b"\n"
CR: Final = b"\r"
DATA_LINE_CHARS: Final = 64  # data blocks are cut into lines of 64 chars (sec. 3)
TIMER_BITS: Final = 24
TIMER_WRAP_MS: Final = 1 << TIMER_BITS  # sensor timer wraps every 2^24 ms
TAG_MAX_CHARS: Final = 16
TAG_CHARS: Final = frozenset(
    b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789 ._+@"
)
MAX_COMMAND_CHARS: Final = 64  # longer command lines are refused with 0D

# Error codes sent instead of a distance (UTM-30LX table 4, used by dkb's simulated UST).
CODE_NO_OBJECT: Final = 1  # no object in range -> inf
CODE_TOO_NEAR: Final = 2
CODE_MEASUREMENT_ERROR: Final = 3
NO_OBJECT_CODES: Final = (CODE_NO_OBJECT,)

REBOOT_CONFIRM_NS: Final = 1_000_000_000  # RB must come twice within 1 s
REBOOT_DELAY_NS: Final = 1_000_000_000  # the accepted RB: the sensor restarts 1 s later


class SensorState(enum.Enum):
    """A UST's state as `%ST` reports it (3 digits; 1xx, "going unstable", is not modelled)."""

    STANDBY = "000"
    BOOTING = "001"
    TIME_ADJUST = "002"
    SINGLE_SCAN = "003"  # laser on (BM)
    MULTI_SCAN = "004"  # MD/MS/ME streaming
    SLEEP = "005"  # laser and motor off (%SL)
    WAKING_UP = "006"  # the motor spins up again after sleep
    ERROR = "900"


PRINTABLE = bytes(range(0x20, 0x7F))
_ALLOWED_REPLY_BYTES = PRINTABLE + b"\n\r"


class ScipError(ValueError):
    """A SCIP byte stream, reply or command that is malformed; the message says where."""


class ScipStatusError(ScipError):
    """The sensor answered a command with an error status."""

    def __init__(self, command: str, status: str) -> None:
        super().__init__(f"command {command!r} refused with status {status!r}")
        self.command = command
        self.status = status


# ---------------------------------------------------------------------------------------------
# Checksums and value encodings (sec. 2, 3)


def checksum(data: bytes) -> bytes:
    """The one-char sum: (sum of bytes & 0x3F) + 0x30."""
    return bytes(((sum(data) & 0x3F) + 0x30,))


def encode_value(value: int, width: int) -> bytes:
    """Encode a non-negative int in `width` chars of 6 bits each (big-endian, +0x30)."""
    if width not in (2, 3, 4):
        raise ValueError(f"width must be 2, 3 or 4, got {width}")
    if not 0 <= value < 1 << (6 * width):
        raise ValueError(f"value {value} does not fit in {width} chars")
    return bytes(((value >> (6 * (width - 1 - i))) & 0x3F) + 0x30 for i in range(width))


def decode_value(chars: bytes) -> int:
    """Decode one 2/3/4-char encoded value."""
    value = 0
    for i, c in enumerate(chars):
        if not 0x30 <= c <= 0x6F:
            raise ScipError(f"char {i + 1}: byte 0x{c:02x} is not a SCIP value char ('0'..'o')")
        value = (value << 6) | (c - 0x30)
    return value


def encode_array(values: npt.ArrayLike, width: int) -> bytes:
    """Encode an int array into one block of `width`-char values; values are clipped to fit."""
    if width not in (2, 3, 4):
        raise ValueError(f"width must be 2, 3 or 4, got {width}")
    v = np.clip(np.asarray(values, dtype=np.int64).ravel(), 0, (1 << (6 * width)) - 1)
    shifts = np.arange(width - 1, -1, -1, dtype=np.int64) * 6
    chars = ((v[:, None] >> shifts[None, :]) & 0x3F) + 0x30
    return chars.astype(np.uint8).tobytes()


def decode_array(block: bytes, width: int) -> npt.NDArray[np.int64]:
    """Decode a concatenated block of `width`-char values (vectorised)."""
    if width not in (2, 3, 4):
        raise ValueError(f"width must be 2, 3 or 4, got {width}")
    if len(block) % width:
        raise ScipError(f"data block of {len(block)} chars is not a multiple of {width}")
    raw = np.frombuffer(block, dtype=np.uint8)
    bad = np.flatnonzero((raw < 0x30) | (raw > 0x6F))
    if bad.size:
        i = int(bad[0])
        raise ScipError(f"data char {i + 1}: byte 0x{raw[i]:02x} is not a SCIP value char")
    digits = (raw.astype(np.int64) - 0x30).reshape(-1, width)
    shifts = np.arange(width - 1, -1, -1, dtype=np.int64) * 6
    out: npt.NDArray[np.int64] = (digits << shifts[None, :]).sum(axis=1)
    return out


# ---------------------------------------------------------------------------------------------
# Line and frame builders (sec. 2)


def status_line(status: str) -> bytes:
    """`00` -> b'00P\\n'."""
    s = status.encode("ascii")
    if len(s) != 2:
        raise ValueError(f"status must be 2 chars, got {status!r}")
    return s + checksum(s) + LF


def sum_line(content: bytes) -> bytes:
    """A payload line: content, its sum, LF."""
    return content + checksum(content) + LF


def kv_line(key: str, value: str) -> bytes:
    """A VV/PP/II line `KEY:VALUE;S`; the sum covers `KEY:VALUE` only."""
    kv = f"{key}:{value}".encode("ascii")
    return kv + b";" + checksum(kv) + LF


def data_lines(block: bytes) -> bytes:
    """Cut a data block into 64-char lines, each with its sum and LF."""
    full = len(block) // DATA_LINE_CHARS
    tail = block[full * DATA_LINE_CHARS :]
    if full < 2:  # a short block: not worth the arrays
        return b"".join(sum_line(block[i : i + DATA_LINE_CHARS])
                        for i in range(0, len(block), DATA_LINE_CHARS))
    # the full lines at once (a scan is some 50 of them): their sums in one reduction
    lines = np.frombuffer(block, dtype=np.uint8, count=full * DATA_LINE_CHARS).reshape(
        full, DATA_LINE_CHARS)
    out = np.empty((full, DATA_LINE_CHARS + 2), dtype=np.uint8)
    out[:, :DATA_LINE_CHARS] = lines
    out[:, DATA_LINE_CHARS] = (lines.sum(axis=1, dtype=np.int64) & 0x3F) + 0x30
    out[:, DATA_LINE_CHARS + 1] = LF[0]
    return out.tobytes() + (sum_line(tail) if tail else b"")


def build_reply(echo: bytes, status: str, body: bytes = b"") -> bytes:
    """Echo LF, status line, body (payload lines, already summed), empty line."""
    return echo + LF + status_line(status) + body + LF


@dataclass(frozen=True, kw_only=True)
class ScipReply:
    """One parsed reply or scan frame; payload lines are stripped of their sums."""

    echo: str
    status: str
    lines: tuple[bytes, ...]

    def data_block(self, first_line: int = 0) -> bytes:
        """Payload lines from `first_line` on, concatenated (values may straddle lines)."""
        return b"".join(self.lines[first_line:])


def _locate(data: bytes, index: int) -> tuple[int, int]:
    """1-based (line, char) of byte `index` in `data`."""
    line = data.count(LF, 0, index) + 1
    start = data.rfind(LF, 0, index) + 1
    return line, index - start + 1


def _strip_sum(line: bytes, line_no: int) -> bytes:
    """Verify a payload line's sum; accept `KEY:VALUE;S` (sum without ';') and plain data+sum."""
    if len(line) < 2:
        raise ScipError(f"line {line_no}: {len(line)} char(s), too short for data plus sum")
    got = line[-1:]
    if checksum(line[:-1]) == got:
        return line[:-1]
    if line[-2:-1] == b";" and checksum(line[:-2]) == got:
        return line[:-2]
    raise ScipError(
        f"line {line_no}, char {len(line)}: checksum mismatch: expected "
        f"{checksum(line[:-1]).decode()!r}, got {got.decode('latin-1')!r}"
    )


def parse_reply(data: bytes) -> ScipReply:
    """Parse one complete reply (echo, status, payload lines, empty line); verify every sum."""
    if not data:
        raise ScipError("empty reply")
    bad = data.translate(None, _ALLOWED_REPLY_BYTES)
    if bad:
        i = data.index(bad[0])
        line, char = _locate(data, i)
        raise ScipError(f"line {line}, char {char}: byte 0x{bad[0]:02x} is not printable ASCII")
    data = data.replace(b"\r\n", LF).replace(CR, LF)
    if not data.endswith(b"\n\n"):
        raise ScipError("truncated reply: it does not end with an empty line")
    lines = data[:-2].split(LF)
    for n, ln in enumerate(lines, start=1):
        if not ln:
            what = " (echo)" if n == 1 else ""
            raise ScipError(f"line {n}{what}: empty line inside a reply")
    if len(lines) < 2:
        raise ScipError("truncated reply: line 2 (status) missing")
    st = lines[1]
    if len(st) == 3:
        if checksum(st[:2]) != st[2:]:
            raise ScipError(
                f"line 2 (status), char 3: checksum mismatch: expected "
                f"{checksum(st[:2]).decode()!r}, got {st[2:].decode()!r}"
            )
        status = st[:2].decode("ascii")
    elif len(st) == 1:  # SCIP1.1-style one-char status (e.g. the answer to SCIP2.0)
        status = st.decode("ascii")
    else:
        raise ScipError(f"line 2 (status): expected 2 chars plus sum, got {len(st)} chars")
    payload = tuple(_strip_sum(ln, n) for n, ln in enumerate(lines[2:], start=3))
    return ScipReply(echo=lines[0].decode("ascii"), status=status, lines=payload)


def parse_kv_lines(lines: Iterable[bytes]) -> dict[str, str]:
    """`KEY:VALUE` payload lines (sums stripped) -> dict; a trailing ';' is dropped."""
    out: dict[str, str] = {}
    for n, ln in enumerate(lines, start=3):
        text = ln.decode("ascii")
        if text.endswith(";"):
            text = text[:-1]
        key, sep, value = text.partition(":")
        if not sep or not key:
            raise ScipError(f"line {n}: {text!r} is not KEY:VALUE")
        out[key] = value
    return out


class FrameSplitter:
    """Cut a received byte stream into frames at empty lines (the resync point)."""

    def __init__(self, *, max_frame_bytes: int = 65536) -> None:
        self._buf = bytearray()
        self._max = max_frame_bytes
        self.dropped_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes; return the complete frames (each ending in two LFs) now available."""
        if CR in data or (self._buf.endswith(CR) and data):
            self._buf += data
            text = bytes(self._buf).replace(b"\r\n", LF)
            keep_cr = text.endswith(CR)  # a CR LF may be split across reads
            text = text.replace(CR, LF)
            if keep_cr:
                text = text[:-1] + CR
            self._buf = bytearray(text)
        else:
            self._buf += data
        frames: list[bytes] = []
        while True:
            start = 0
            while start < len(self._buf) and self._buf[start] == 0x0A:
                start += 1  # empty lines between frames carry nothing
            end = self._buf.find(b"\n\n", start)
            if end < 0:
                del self._buf[:start]
                break
            frames.append(bytes(self._buf[start : end + 2]))
            del self._buf[: end + 2]
        if len(self._buf) > self._max:
            self.dropped_bytes += len(self._buf)
            self._buf.clear()
        return frames

    def clear(self) -> None:
        """Drop buffered partial data."""
        self._buf.clear()


# ---------------------------------------------------------------------------------------------
# Sensor parameters and geometry (sec. 6)

_PP_KEYS: Final = ("MODL", "DMIN", "DMAX", "ARES", "AMIN", "AMAX", "AFRT", "SCAN")


@dataclass(frozen=True, kw_only=True)
class SensorParams:
    """The PP parameters of a scanner: range limits in mm, step geometry, motor speed."""

    model: str
    dmin_mm: int
    dmax_mm: int
    ares: int  # steps per full turn
    amin: int  # first measured step
    amax: int  # last measured step
    afrt: int  # step pointing to the front
    scan_rpm: int

    def __post_init__(self) -> None:
        if not self.model or not self.model.isascii() or not self.model.isprintable():
            raise ValueError(f"model must be non-empty printable ASCII, got {self.model!r}")
        for name in ("dmin_mm", "dmax_mm", "ares", "amin", "amax", "afrt", "scan_rpm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be a non-negative int, got {v!r}")
        if self.dmax_mm <= self.dmin_mm:
            raise ValueError(f"dmax_mm {self.dmax_mm} must exceed dmin_mm {self.dmin_mm}")
        if self.ares == 0:
            raise ValueError("ares must be positive")
        if not self.amin <= self.amax:
            raise ValueError(f"amin {self.amin} must not exceed amax {self.amax}")
        if not self.amin <= self.afrt <= self.amax:
            raise ValueError(f"afrt {self.afrt} must lie in amin..amax")
        if self.scan_rpm == 0:
            raise ValueError("scan_rpm must be positive")

    @property
    def n_steps(self) -> int:
        """Steps 0..AMAX (the emulator's scan source covers all of them)."""
        return self.amax + 1

    @property
    def angle_increment_rad(self) -> float:
        return 2.0 * math.pi / self.ares

    def scan_period_ns(self) -> float:
        """60/SCAN s in ns (float; use `scan_start_ns` for exact scan times)."""
        return 60e9 / self.scan_rpm

    def angle_of_step(self, step: float) -> float:
        """(s - AFRT) * 2 pi / ARES: counter-clockwise from above, 0 = front."""
        return (step - self.afrt) * 2.0 * math.pi / self.ares

    def step_angles_rad(self, start: int, end: int, cluster: int = 1) -> npt.NDArray[np.float64]:
        """Angles of data index i = step start + i*cluster, for a start..end request."""
        c = max(1, cluster)
        steps = np.arange(start, end + 1, c, dtype=np.float64)
        out: npt.NDArray[np.float64] = (steps - self.afrt) * (2.0 * math.pi / self.ares)
        return out

    def step_of_angle(self, angle_rad: float) -> int:
        """Nearest step to an angle, clipped to AMIN..AMAX."""
        s = round(angle_rad * self.ares / (2.0 * math.pi)) + self.afrt
        return int(min(max(s, self.amin), self.amax))

    def pp_items(self) -> list[tuple[str, str]]:
        """(key, value) pairs in PP order."""
        vals = (self.model, self.dmin_mm, self.dmax_mm, self.ares, self.amin, self.amax,
                self.afrt, self.scan_rpm)
        return [(k, str(v)) for k, v in zip(_PP_KEYS, vals, strict=True)]

    def to_pp_text(self) -> str:
        """The eight PP payload lines `KEY:VALUE;S`, LF-terminated."""
        return b"".join(kv_line(k, v) for k, v in self.pp_items()).decode("ascii")

    @classmethod
    def from_pp(cls, items: Mapping[str, str]) -> SensorParams:
        """Build from PP key/value pairs; unknown keys are ignored, MODL is optional."""
        missing = [k for k in _PP_KEYS[1:] if k not in items]
        if missing:
            raise ScipError(f"PP reply lacks {', '.join(missing)}")
        ints: dict[str, int] = {}
        for key, name in zip(_PP_KEYS[1:], ("dmin_mm", "dmax_mm", "ares", "amin", "amax",
                                             "afrt", "scan_rpm"), strict=True):
            text = items[key].strip()
            if not text.isdigit():
                raise ScipError(f"PP {key}: {items[key]!r} is not a non-negative integer")
            ints[name] = int(text)
        try:
            return cls(model=items.get("MODL", "unknown") or "unknown", **ints)
        except ValueError as e:
            raise ScipError(f"PP values inconsistent: {e}") from e

    @classmethod
    def from_pp_text(cls, text: str) -> SensorParams:
        """Parse PP lines `KEY:VALUE;S` (sum verified) or plain `KEY:VALUE`."""
        items: dict[str, str] = {}
        for n, raw in enumerate(text.splitlines(), start=1):
            line = raw.encode("ascii", errors="replace")
            if not line:
                continue
            if len(line) >= 2 and line[-2:-1] == b";":
                if checksum(line[:-2]) != line[-1:]:
                    raise ScipError(f"PP line {n}: checksum mismatch in {raw!r}")
                line = line[:-2]
            items.update(parse_kv_lines([line]))
        return cls.from_pp(items)

    def scan_start_ns(self, boot_ns: int, k: int) -> int:
        """Exact start time (step 0) of scan number k since boot."""
        return boot_ns + (k * 60_000_000_000) // self.scan_rpm


# dkb's simulated laser: UST-style, 270 deg at 0.25 deg, 4 m, 35 Hz (the paper's Hokuyo).
DKB_SIM_LASER: Final = SensorParams(
    model="UST-10LX-DKB-SIM", dmin_mm=20, dmax_mm=4000, ares=1440, amin=0, amax=1080,
    afrt=540, scan_rpm=2100,
)
# UTM-30LX-EW (fact sheet sec. 6), 40 Hz.
UTM_30LX_EW: Final = SensorParams(
    model="UTM-30LX-EW", dmin_mm=23, dmax_mm=60000, ares=1440, amin=0, amax=1080, afrt=540,
    scan_rpm=2400,
)


def mm_to_m(
    values_mm: npt.ArrayLike,
    *,
    dmin_mm: int,
    dmax_mm: int,
    no_object_codes: Sequence[int] = NO_OBJECT_CODES,
) -> npt.NDArray[np.float64]:
    """Distances in mm -> metres: >= DMAX or a no-object code -> inf, other < DMIN -> nan."""
    mm = np.asarray(values_mm, dtype=np.int64)
    out = mm.astype(np.float64) / 1000.0
    out[mm < dmin_mm] = np.nan
    out[(mm >= dmax_mm) | np.isin(mm, np.asarray(no_object_codes, dtype=np.int64))] = np.inf
    return out


def m_to_mm_codes(
    ranges_m: npt.ArrayLike, *, dmin_mm: int, dmax_mm: int
) -> npt.NDArray[np.int64]:
    """Metres -> what the sensor sends: inf/beyond DMAX -> 1, too near -> 2, nan/negative -> 3."""
    r = np.asarray(ranges_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(r)
        r_mm = r * 1000.0
        mm = np.where(finite, np.round(r_mm), 0.0)
        out = np.clip(mm, 0, 1 << 24).astype(np.int64)
        out[r_mm >= dmax_mm] = CODE_NO_OBJECT  # +inf included
        out[finite & (r >= 0) & (mm < dmin_mm)] = CODE_TOO_NEAR
        out[np.isnan(r) | (r < 0)] = CODE_MEASUREMENT_ERROR
    return out


def cluster_min(values: npt.NDArray[np.int64], cluster: int, dmin_mm: int) -> npt.NDArray[np.int64]:
    """Group `cluster` steps: the minimum valid (>= DMIN) value, else the smallest code."""
    c = max(1, cluster)
    if c == 1:
        return values
    n = -(-values.size // c)
    padded = np.full(n * c, -1, dtype=np.int64)
    padded[: values.size] = values
    groups = padded.reshape(n, c)
    big = np.iinfo(np.int64).max
    valid = np.where(groups >= dmin_mm, groups, big).min(axis=1)
    codes = np.where((groups >= 0) & (groups < dmin_mm), groups, big).min(axis=1)
    out: npt.NDArray[np.int64] = np.where(valid < big, valid, codes)
    return out


def cluster_argmin(
    values: npt.NDArray[np.int64], cluster: int, dmin_mm: int
) -> npt.NDArray[np.int64]:
    """Index of the value `cluster_min` picks in each group (its intensity goes with it)."""
    c = max(1, cluster)
    if c == 1:
        return np.arange(values.size, dtype=np.int64)
    n = -(-values.size // c)
    big = np.iinfo(np.int64).max // 4
    # a valid range beats every code, the smallest code beats the rest, padding loses
    keys = np.full(n * c, 3 * big, dtype=np.int64)
    v = values.astype(np.int64)
    keys[: v.size] = np.where(v >= dmin_mm, v, np.where(v >= 0, big + v, 2 * big))
    out: npt.NDArray[np.int64] = np.argmin(keys.reshape(n, c), axis=1) + np.arange(n) * c
    return out


# ---------------------------------------------------------------------------------------------
# Commands (sec. 4) and clock mapping (sec. 5)


@dataclass(frozen=True, kw_only=True)
class StreamRequest:
    """An MD/MS/ME (or GD/GS/GE) request as it appears on the wire."""

    command: str  # "MD", "MS", "ME", "GD", "GS", "GE"
    start_step: int
    end_step: int
    cluster: int
    interval: int = 0
    count: int = 0  # MD/MS: scans requested (0 = until QT) or, in frames, scans remaining
    tag: str = ""

    @property
    def width(self) -> int:
        return 2 if self.command[1] == "S" else 3

    @property
    def with_intensity(self) -> bool:
        """ME/GE: each step sends its range, then its intensity (3 chars each)."""
        return self.command[1] == "E"

    @property
    def n_values(self) -> int:
        """Steps (or cluster groups) in the reply; ME/GE send two values for each."""
        return -(-(self.end_step - self.start_step + 1) // max(1, self.cluster))

    def line(self) -> str:
        """The command line without terminator."""
        s = f"{self.command}{self.start_step:04d}{self.end_step:04d}{self.cluster:02d}"
        if self.command[0] == "M":
            s += f"{self.interval:01d}{self.count:02d}"
        return s + (f";{self.tag}" if self.tag else "")

    def prefix(self) -> str:
        """The part of the echo that does not change between scan frames."""
        return self.line()[:13] if self.command[0] == "M" else self.line()[:12]


def parse_stream_echo(echo: str) -> StreamRequest:
    """Parse an MD/MS/ME/GD/GS/GE echo line (e.g. `MD0044072501003;tag`)."""
    body, _, tag = echo.partition(";")
    cmd = body[:2]
    n = 13 if cmd in ("MD", "MS", "ME") else 10 if cmd in ("GD", "GS", "GE") else -1
    if n < 0:
        raise ScipError(f"echo {echo!r} is not an MD/MS/ME/GD/GS/GE command")
    args = body[2:]
    if len(args) != n or not args.isdigit():
        raise ScipError(f"echo {echo!r}: expected {n} digits after {cmd}")
    return StreamRequest(
        command=cmd, start_step=int(args[0:4]), end_step=int(args[4:8]),
        cluster=int(args[8:10]),
        interval=int(args[10:11]) if n == 13 else 0,
        count=int(args[11:13]) if n == 13 else 0, tag=tag,
    )


def unwrap_timer(previous_ms: int | None, raw_ms: int) -> int:
    """Unwrap a 24-bit sensor time against the previous unwrapped value (nearest wrap)."""
    if previous_ms is None:
        return raw_ms
    delta = (raw_ms - previous_ms) % TIMER_WRAP_MS
    if delta >= TIMER_WRAP_MS // 2:
        delta -= TIMER_WRAP_MS
    return previous_ms + delta


@dataclass(frozen=True, kw_only=True)
class ClockSample:
    """One TM1 exchange: host time before sending, sensor timer, host time after reading."""

    send_ns: int
    sensor_ms: int
    receive_ns: int

    @property
    def rtt_ns(self) -> int:
        return self.receive_ns - self.send_ns


@dataclass(frozen=True, kw_only=True)
class ClockMap:
    """Sensor ms (unwrapped) -> host ns: host = host_ref_ns + (sensor - sensor_ref_ms) ms."""

    sensor_ref_ms: int
    host_ref_ns: int
    rtt_ns: int

    def host_ns(self, sensor_ms_unwrapped: float) -> int:
        return self.host_ref_ns + round((sensor_ms_unwrapped - self.sensor_ref_ms) * 1_000_000)


def estimate_clock(samples: Sequence[ClockSample]) -> ClockMap:
    """Minimum-RTT sample: the timer was read at the midpoint; +0.5 ms centres its 1 ms tick."""
    if not samples:
        raise ValueError("samples must not be empty")
    best = min(samples, key=lambda s: s.rtt_ns)
    mid = best.send_ns + best.rtt_ns // 2
    return ClockMap(sensor_ref_ms=best.sensor_ms, host_ref_ns=mid - 500_000, rtt_ns=best.rtt_ns)


# ---------------------------------------------------------------------------------------------
# Scan frames -> host-stamped scans


@dataclass(frozen=True, kw_only=True)
class SensorClock:
    """Maps scan times (24-bit sensor ms) to the host clock: by the TM map, or passively.

    Without a TM map the offset is the smallest `receive - sensor time` seen so far, which is
    late by about the sweep and transfer time.
    """

    clock_map: ClockMap | None = None
    last_sensor_ms: int | None = None  # unwrapped sensor time of the last scan (or TM reference)
    passive_offset_ns: int | None = None  # host - sensor time, without a TM map

    @classmethod
    def synced(cls, clock_map: ClockMap) -> SensorClock:
        """The clock right after a TM exchange: its map, unwrapping from its reference."""
        return cls(clock_map=clock_map, last_sensor_ms=clock_map.sensor_ref_ms)

    def stamp(self, raw_ms: int, receive_ns: int) -> tuple[int, SensorClock]:
        """Host time of a scan's timer value `raw_ms` read at `receive_ns`, and the next clock."""
        unwrapped = unwrap_timer(self.last_sensor_ms, raw_ms)
        if self.clock_map is not None:
            # +0.5 ms: the middle of the timer's 1 ms tick
            return (self.clock_map.host_ns(unwrapped + 0.5),
                    replace(self, last_sensor_ms=unwrapped))
        off = receive_ns - unwrapped * 1_000_000
        if self.passive_offset_ns is not None:
            off = min(off, self.passive_offset_ns)
        return (off + unwrapped * 1_000_000,
                replace(self, last_sensor_ms=unwrapped, passive_offset_ns=off))


@dataclass(frozen=True, kw_only=True, eq=False)  # holds an array: compare fields explicitly
class ScipScan:
    """One scan: host-clock measurement time (step 0), geometry, ranges in metres."""

    stamp_ns: int  # measurement time of step 0 on the host clock
    sensor_time_ms: int  # 24-bit sensor timer as sent
    receive_ns: int  # host time the frame was read
    angle_min_rad: float
    angle_increment_rad: float
    ranges_m: npt.NDArray[np.float64]  # inf = no return within range, nan = invalid reading
    start_step: int
    cluster: int
    remaining: int  # the frame's remaining-scan count (0 for an unbounded stream)
    intensities: npt.NDArray[np.int64] | None = None  # ME/GE: the sensor's value per range


def decode_scan(
    reply: ScipReply,
    req: StreamRequest,
    params: SensorParams,
    *,
    receive_ns: int,
    clock: SensorClock,
) -> tuple[ScipScan, SensorClock]:
    """A scan frame (status 99) of stream `req` -> the scan and the next sensor clock.

    ME frames also give `intensities` (ranges and intensities alternate in the data block).

    Raises ScipError for a frame that does not belong to `req` or is malformed; the clock
    is then unchanged.
    """
    echo = parse_stream_echo(reply.echo)
    if echo.tag != req.tag:
        raise ScipError(f"frame tag {echo.tag!r} differs from {req.tag!r}")
    if not reply.lines or len(reply.lines[0]) != 4:
        raise ScipError("line 3 (time stamp): expected 4 chars")
    raw_ms = decode_value(reply.lines[0])
    values = decode_array(reply.data_block(1), req.width)
    per_step = 2 if req.with_intensity else 1
    if values.size != per_step * req.n_values:
        raise ScipError(f"frame holds {values.size} values, expected {per_step * req.n_values}")
    intensities: npt.NDArray[np.int64] | None = None
    if req.with_intensity:
        mm, intensities = values[0::2], values[1::2].copy()
        intensities.flags.writeable = False
    else:
        mm = values
    stamp_ns, clock = clock.stamp(raw_ms, receive_ns)
    ranges = mm_to_m(mm, dmin_mm=params.dmin_mm, dmax_mm=params.dmax_mm)
    ranges.flags.writeable = False
    c = max(1, req.cluster)
    scan = ScipScan(
        stamp_ns=stamp_ns, sensor_time_ms=raw_ms, receive_ns=receive_ns,
        angle_min_rad=params.angle_of_step(req.start_step),
        angle_increment_rad=c * 2.0 * math.pi / params.ares,
        ranges_m=ranges, start_step=req.start_step, cluster=c, remaining=echo.count,
        intensities=intensities,
    )
    return scan, clock
