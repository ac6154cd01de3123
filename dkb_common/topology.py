"""The one table of every Zenoh key: `dkb/<fleet>/<vehicle>/<topic>`, its type, rate and QoS.

QoS values are plain string enums named like zenoh's own (`Priority.REAL_TIME` ->
`zenoh.Priority.REAL_TIME`), so this module imports no zenoh. Staleness limits derive from
the declared rate: `STALE_PERIODS` periods plus `STALE_MARGIN_MS` of network jitter.
"""

from __future__ import annotations

import math
import re
import string
from dataclasses import dataclass
from enum import StrEnum

from dkb_common.messages import (
    Boundary,
    ClockSyncReply,
    ClockSyncRequest,
    HapticState,
    RangeScan,
    Record,
    ServiceStatus,
    SimTruth,
    VehicleState,
    VelocitySetpoint,
)

PREFIX = "dkb"
STALE_PERIODS = 3
STALE_MARGIN_MS = 50.0
CHUNK_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")  # one key chunk: no '/', '*', '$', '?', '#'


class Kind(StrEnum):
    PUBSUB = "pubsub"
    QUERYABLE = "queryable"
    LIVELINESS = "liveliness"


class Priority(StrEnum):
    REAL_TIME = "REAL_TIME"
    INTERACTIVE_HIGH = "INTERACTIVE_HIGH"
    INTERACTIVE_LOW = "INTERACTIVE_LOW"
    DATA_HIGH = "DATA_HIGH"
    DATA = "DATA"
    DATA_LOW = "DATA_LOW"
    BACKGROUND = "BACKGROUND"


class Congestion(StrEnum):
    DROP = "DROP"
    BLOCK = "BLOCK"


class Reliability(StrEnum):
    RELIABLE = "RELIABLE"
    BEST_EFFORT = "BEST_EFFORT"


class TopologyError(ValueError):
    """An undeclared topic, a missing or extra key part, or a bad key chunk."""


def stale_limit_ms(rate_hz: float) -> float:
    """Age beyond which data of a topic published at `rate_hz` counts as stale."""
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz: must be finite and > 0, got {rate_hz}")
    return STALE_PERIODS * 1000.0 / rate_hz + STALE_MARGIN_MS


@dataclass(frozen=True, kw_only=True)
class Topic:
    """One declared topic; `pattern` holds `{part}` placeholders for per-instance chunks."""

    name: str
    pattern: str
    msg_type: type[Record] | None
    kind: Kind
    rate_hz: float | None  # None: on demand (queries) or presence
    priority: Priority
    congestion: Congestion
    express: bool
    reliability: Reliability
    latest_value: bool  # only the newest sample matters
    description: str
    request_type: type[Record] | None = None  # payload of a query, for queryables that take one

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(f[1] for f in string.Formatter().parse(self.pattern) if f[1])

    @property
    def stale_after_ms(self) -> float | None:
        return None if self.rate_hz is None else stale_limit_ms(self.rate_hz)


def _t(
    name: str,
    pattern: str,
    msg_type: type[Record] | None,
    kind: Kind,
    rate_hz: float | None,
    priority: Priority,
    congestion: Congestion,
    express: bool,
    reliability: Reliability,
    latest_value: bool,
    description: str,
    request_type: type[Record] | None = None,
) -> Topic:
    return Topic(
        name=name,
        pattern=pattern,
        msg_type=msg_type,
        kind=kind,
        rate_hz=rate_hz,
        priority=priority,
        congestion=congestion,
        express=express,
        reliability=reliability,
        latest_value=latest_value,
        description=description,
        request_type=request_type,
    )


P, Q, L = Kind.PUBSUB, Kind.QUERYABLE, Kind.LIVELINESS
DROP, BLOCK = Congestion.DROP, Congestion.BLOCK
BE, REL = Reliability.BEST_EFFORT, Reliability.RELIABLE

# fmt: off
TOPICS: dict[str, Topic] = {t.name: t for t in (
    _t("scan", "scan/{sensor}", RangeScan, P, 35.0, Priority.INTERACTIVE_HIGH, DROP, False, BE,
       True, "one range sensor's scan (onboard sensor_publisher)"),
    _t("state", "state", VehicleState, P, 50.0, Priority.INTERACTIVE_HIGH, DROP, True, BE,
       True, "vehicle state from the autopilot (velocity_executor)"),
    _t("cmd/velocity", "cmd/velocity", VelocitySetpoint, P, 50.0, Priority.REAL_TIME, DROP,
       True, BE, True, "velocity set point to the vehicle (joystick service)"),
    _t("boundary", "boundary", Boundary, P, 35.0, Priority.INTERACTIVE_HIGH, DROP, True, BE,
       True, "the dynamic kinesthetic boundary's range field (boundary service)"),
    _t("haptic", "haptic", HapticState, P, 100.0, Priority.DATA, DROP, False, BE,
       True, "haptic device state (joystick service)"),
    _t("status", "status/{service}", ServiceStatus, Q, None, Priority.DATA_LOW, BLOCK, False,
       REL, False, "a service's health, answered on query"),
    _t("svc", "svc/{service}", None, L, None, Priority.DATA, BLOCK, False, REL,
       False, "liveliness token of a running service"),
    _t("clock", "clock", ClockSyncReply, Q, None, Priority.REAL_TIME, DROP, True, REL,
       False, "NTP-style clock exchange, queryable on the vehicle", ClockSyncRequest),
    _t("sim/truth", "sim/truth", SimTruth, P, 100.0, Priority.DATA, DROP, False, BE,
       True, "simulator ground truth (simulators, tests, reports only)"),
)}
# fmt: on


def topic(name: str) -> Topic:
    """The declared topic `name`; TopologyError if there is none."""
    try:
        return TOPICS[name]
    except KeyError:
        known = ", ".join(sorted(TOPICS))
        raise TopologyError(f"undeclared topic {name!r} (declared: {known})") from None


def _chunk(value: str, what: str, wildcard: bool) -> str:
    if wildcard and value in ("*", "**"):
        return value
    if not isinstance(value, str) or not CHUNK_RE.fullmatch(value):
        raise TopologyError(f"{what}: {value!r} is not a valid key chunk ({CHUNK_RE.pattern})")
    return value


def _build(name: str, fleet: str, vehicle: str, parts: dict[str, str], wildcard: bool) -> str:
    t = topic(name)
    extra = sorted(set(parts) - set(t.parts))
    if extra:
        raise TopologyError(f"topic {name!r} has no part {extra[0]!r} (parts: {t.parts})")
    missing = [p for p in t.parts if p not in parts]
    if missing and not wildcard:
        raise TopologyError(f"topic {name!r} needs part {missing[0]!r}")
    values = {p: _chunk(parts.get(p, "*"), f"{name}.{p}", wildcard) for p in t.parts}
    f = _chunk(fleet, "fleet", wildcard)
    v = _chunk(vehicle, "vehicle", wildcard)
    return f"{PREFIX}/{f}/{v}/{t.pattern.format(**values)}"


def key(topic_name: str, fleet: str, vehicle: str, **parts: str) -> str:
    """The concrete key of a declared topic, e.g. key("scan", "lab", "uav1", sensor="laser0")."""
    return _build(topic_name, fleet, vehicle, parts, wildcard=False)


def key_pattern(topic_name: str, fleet: str = "*", vehicle: str = "*", **parts: str) -> str:
    """A key expression for subscribing; omitted parts become `*` (`*`/`**` allowed)."""
    return _build(topic_name, fleet, vehicle, parts, wildcard=True)


def vehicle_pattern(fleet: str, vehicle: str) -> str:
    """Every key of one vehicle (what a flight recorder subscribes to)."""
    return f"{PREFIX}/{_chunk(fleet, 'fleet', True)}/{_chunk(vehicle, 'vehicle', True)}/**"


@dataclass(frozen=True, kw_only=True)
class ParsedKey:
    topic: Topic
    fleet: str
    vehicle: str
    parts: dict[str, str]


def parse_key(k: str) -> ParsedKey:
    """The topic, fleet, vehicle and parts of a concrete key; TopologyError if undeclared."""
    chunks = str(k).split("/")
    if len(chunks) < 4 or chunks[0] != PREFIX:
        raise TopologyError(f"{k!r}: not a key of the form {PREFIX}/<fleet>/<vehicle>/<topic>")
    fleet, vehicle, rest = chunks[1], chunks[2], chunks[3:]
    for t in TOPICS.values():
        pat = t.pattern.split("/")
        if len(pat) != len(rest):
            continue
        parts: dict[str, str] = {}
        for p, c in zip(pat, rest, strict=True):
            if p.startswith("{"):
                parts[p[1:-1]] = c
            elif p != c:
                break
        else:
            key(t.name, fleet, vehicle, **parts)  # validates the chunks
            return ParsedKey(topic=t, fleet=fleet, vehicle=vehicle, parts=parts)
    raise TopologyError(f"{k!r}: no declared topic matches")


def table_markdown() -> str:
    """The topology table as Markdown (for docs/messages.md)."""
    rows = [
        "| key (`dkb/<fleet>/<vehicle>/...`) | type | kind | rate Hz | stale ms | priority "
        "| congestion | express | reliability | latest |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in TOPICS.values():
        stale = t.stale_after_ms
        rows.append(
            f"| `{t.pattern.replace('{', '<').replace('}', '>')}` "
            f"| {t.msg_type.__name__ if t.msg_type else '-'} | {t.kind} "
            f"| {t.rate_hz if t.rate_hz is not None else '-'} "
            f"| {f'{stale:.0f}' if stale is not None else '-'} | {t.priority} | {t.congestion} "
            f"| {'yes' if t.express else 'no'} | {t.reliability} "
            f"| {'yes' if t.latest_value else 'no'} |"
        )
    return "\n".join(rows)
