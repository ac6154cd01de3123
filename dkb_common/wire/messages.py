"""Message types and their validating msgpack codec.

Every message is a frozen keyword-only dataclass whose fields carry a `Spec`; the same specs
normalise and validate values in `__post_init__` and convert them to and from the wire.

Wire form: a msgpack map `{"v": SCHEMA_VERSION, "type": <class name>, "msg": {field: value}}`.
Arrays travel as `{"dtype": "<f4", "shape": [N], "data": <little-endian bytes>}`. A range field
segment (Boundary.segments) is one of three dataclasses, `PlanarSegment`, `GridSegment`,
`RaySegment`, told apart on the wire by their `kind` entry.

Conventions: body frame FLU, world frame NWU, SI units; `stamp_ns` is the source host's
monotonic clock (int ns) when the data was measured; `seq` increases per source.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from dkb_common.wire.codec import (
    F32,
    F64,
    ID,
    SOURCE,
    UNIT_VECTOR_TOL,
    Array,
    Bool,
    DecodeError,
    Float,
    Int,
    Nested,
    Record,
    Rotation,
    StampList,
    Str,
    StrMap,
    _short,
    _spec,
    _tname,
    vec3,
)
from dkb_common.wire.status import InputCounters, ServiceStatus

SCHEMA_VERSION = 2


_ANGLE = Float(-2 * math.pi, 2 * math.pi)
_INCREMENT = Float(-2 * math.pi, 2 * math.pi)
_COVERAGE = Float(0.0, math.pi)
_SPEED = Float(-100.0, 100.0)
_RATE = Float(-100.0, 100.0)  # rad/s
_STAMP = Int()
_OFFSET = vec3(-100.0, 100.0)
_DIRECTIONS = Array("<f4", (None, 3), lo=-1 - UNIT_VECTOR_TOL, hi=1 + UNIT_VECTOR_TOL)


def _nonzero(value: float, path: str) -> None:
    if value == 0.0:
        raise ValueError(f"{path}: must be non-zero")


@dataclass(frozen=True, kw_only=True, eq=False)
class RangeScan(Record):
    """One sensor's planar scan: ray i at angle_min_rad + i * angle_increment_rad (sensor frame)."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    sensor_id: str = field(metadata=_spec(ID))
    angle_min_rad: float = field(metadata=_spec(_ANGLE))
    angle_increment_rad: float = field(metadata=_spec(_INCREMENT))
    ranges_m: F32 = field(metadata=_spec(Array("<f4", (None,), ranges=True)))
    range_max_m: float = field(metadata=_spec(Float(0.0, 1e4)))
    coverage_rad: float = field(metadata=_spec(_COVERAGE))  # angular half-width each ray covers
    mount_offset_m: F64 = field(metadata=_spec(_OFFSET))  # sensor origin in the body frame
    mount_rotation: F64 = field(metadata=_spec(Rotation()))  # sensor -> body

    def _check_invariants(self, path: str) -> None:
        _nonzero(self.angle_increment_rad, f"{path}.angle_increment_rad")
        if self.range_max_m <= 0.0:
            raise ValueError(f"{path}.range_max_m: must be > 0")


@dataclass(frozen=True, kw_only=True, eq=False)
class VehicleState(Record):
    """The vehicle's estimated state (world NWU, body FLU)."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    position_world_m: F64 = field(metadata=_spec(vec3()))
    velocity_world_m_s: F64 = field(metadata=_spec(vec3(-100.0, 100.0)))
    velocity_body_m_s: F64 = field(metadata=_spec(vec3(-100.0, 100.0)))
    attitude_rpy_rad: F64 = field(metadata=_spec(vec3(-2 * math.pi, 2 * math.pi)))
    yaw_rate_rad_s: float = field(metadata=_spec(_RATE))
    armed: bool = field(metadata=_spec(Bool()))
    mode: str = field(metadata=_spec(Str(max_len=32)))
    link_ok: bool = field(metadata=_spec(Bool()))
    # the executor commands zero velocity: no fresh set point (its watchdog)
    holding: bool = field(default=False, metadata=_spec(Bool()))


@dataclass(frozen=True, kw_only=True, eq=False)
class VelocitySetpoint(Record):
    """A body-frame velocity and yaw-rate command for the vehicle."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    # the sender's estimate of the vehicle clock when the set point was made
    vehicle_stamp_ns: int = field(metadata=_spec(_STAMP))
    velocity_body_m_s: F64 = field(metadata=_spec(vec3(-100.0, 100.0)))
    yaw_rate_rad_s: float = field(metadata=_spec(_RATE))
    boundary_active: bool = field(metadata=_spec(Bool()))
    # stamp of the Boundary used (0 if none)
    boundary_stamp_ns: int = field(metadata=_spec(_STAMP))
    input_stamps: tuple[tuple[str, int], ...] = field(metadata=_spec(StampList()))
    # why the joystick holds the vehicle (a zero set point), "" when it flies
    fail_safe: str = field(default="", metadata=_spec(Str(max_len=64)))


@dataclass(frozen=True, kw_only=True, eq=False)
class PlanarSegment(Record):
    """A planar fan of rays in the sensor's x-y plane: angle_min_rad + i * angle_increment_rad."""

    KIND: ClassVar[str] = "planar"
    rotation_body_sensor: F64 = field(metadata=_spec(Rotation()))
    offset_body_m: F64 = field(metadata=_spec(_OFFSET))
    coverage_rad: float = field(metadata=_spec(_COVERAGE))
    angle_min_rad: float = field(metadata=_spec(_ANGLE))
    angle_increment_rad: float = field(metadata=_spec(_INCREMENT))
    ranges_m: F32 = field(metadata=_spec(Array("<f4", (None,), ranges=True)))

    def _check_invariants(self, path: str) -> None:
        _nonzero(self.angle_increment_rad, f"{path}.angle_increment_rad")


@dataclass(frozen=True, kw_only=True, eq=False)
class GridSegment(Record):
    """An azimuth x elevation grid of rays; ranges_m[i_elevation, j_azimuth]."""

    KIND: ClassVar[str] = "grid"
    rotation_body_sensor: F64 = field(metadata=_spec(Rotation()))
    offset_body_m: F64 = field(metadata=_spec(_OFFSET))
    coverage_rad: float = field(metadata=_spec(_COVERAGE))
    azimuth_min_rad: float = field(metadata=_spec(_ANGLE))
    azimuth_increment_rad: float = field(metadata=_spec(_INCREMENT))
    elevation_min_rad: float = field(metadata=_spec(Float(-math.pi / 2, math.pi / 2)))
    elevation_increment_rad: float = field(metadata=_spec(Float(-math.pi, math.pi)))
    ranges_m: F32 = field(metadata=_spec(Array("<f4", (None, None), ranges=True)))

    def _check_invariants(self, path: str) -> None:
        _nonzero(self.azimuth_increment_rad, f"{path}.azimuth_increment_rad")
        rows = self.ranges_m.shape[0]
        if rows > 1:
            _nonzero(self.elevation_increment_rad, f"{path}.elevation_increment_rad")
        last = self.elevation_min_rad + (rows - 1) * self.elevation_increment_rad
        if abs(last) > math.pi / 2 + 1e-9:
            raise ValueError(f"{path}.elevation_increment_rad: last row at {last} rad, beyond pi/2")


@dataclass(frozen=True, kw_only=True, eq=False)
class RaySegment(Record):
    """Rays along explicit sensor-frame unit directions."""

    KIND: ClassVar[str] = "rays"
    rotation_body_sensor: F64 = field(metadata=_spec(Rotation()))
    offset_body_m: F64 = field(metadata=_spec(_OFFSET))
    coverage_rad: float = field(metadata=_spec(_COVERAGE))
    directions: F32 = field(metadata=_spec(_DIRECTIONS))
    ranges_m: F32 = field(metadata=_spec(Array("<f4", (None,), ranges=True)))

    def _check_invariants(self, path: str) -> None:
        norms = np.linalg.norm(self.directions.astype(np.float64), axis=1)
        if float(np.max(np.abs(norms - 1.0))) > UNIT_VECTOR_TOL:
            raise ValueError(f"{path}.directions: not unit vectors within {UNIT_VECTOR_TOL}")
        if self.ranges_m.shape[0] != self.directions.shape[0]:
            raise ValueError(
                f"{path}.ranges_m: length {self.ranges_m.shape[0]} != "
                f"{self.directions.shape[0]} directions"
            )


FieldSegment = PlanarSegment | GridSegment | RaySegment
SEGMENT_TYPES: tuple[type[Record], ...] = (PlanarSegment, GridSegment, RaySegment)


@dataclass(frozen=True, kw_only=True, eq=False)
class Boundary(Record):
    """The range field the boundary was computed from, with its parameters and input stamps."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    segments: tuple[FieldSegment, ...] = field(metadata=_spec(Nested(SEGMENT_TYPES, max_len=64)))
    params: Mapping[str, float | str] = field(metadata=_spec(StrMap(numbers=True)))
    scan_stamps: tuple[tuple[str, int], ...] = field(metadata=_spec(StampList()))
    state_stamp_ns: int = field(metadata=_spec(_STAMP))
    # latency compensation interval applied (t_a - t_s)
    compensation_s: float = field(metadata=_spec(Float(0.0, 60.0)))


@dataclass(frozen=True, kw_only=True, eq=False)
class HapticState(Record):
    """The haptic device: end effector, pilot force, servo reference and velocity set point."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    position_m: F64 = field(metadata=_spec(vec3(-10.0, 10.0)))
    force_n: F64 = field(metadata=_spec(vec3(-1e4, 1e4)))
    servo_ref_m: F64 = field(metadata=_spec(vec3(-10.0, 10.0)))
    v_ref_m_s: F64 = field(metadata=_spec(vec3(-100.0, 100.0)))
    in_contact: bool = field(metadata=_spec(Bool()))


@dataclass(frozen=True, kw_only=True, eq=False)
class ClockSyncRequest(Record):
    """Client side of an NTP-style exchange; t1_ns is the client clock at sending."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))
    t1_ns: int = field(metadata=_spec(_STAMP))


@dataclass(frozen=True, kw_only=True, eq=False)
class ClockSyncReply(Record):
    """Server reply: t2_ns when the request was received, t3_ns when the reply was sent."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))  # the request's seq, echoed
    t1_ns: int = field(metadata=_spec(_STAMP))
    t2_ns: int = field(metadata=_spec(_STAMP))
    t3_ns: int = field(metadata=_spec(_STAMP))

    def _check_invariants(self, path: str) -> None:
        if self.t3_ns < self.t2_ns:
            raise ValueError(f"{path}.t3_ns: earlier than t2_ns")


@dataclass(frozen=True, kw_only=True, eq=False)
class DKBParamsReply(Record):
    """The velocity executor's [dkb] table as its guard uses it (`params_to_wire`), served on
    `dkb_params` for the boundary's start check."""

    source: str = field(metadata=_spec(SOURCE))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    params: Mapping[str, float | str] = field(metadata=_spec(StrMap(numbers=True)))


@dataclass(frozen=True, kw_only=True, eq=False)
class SimTruth(Record):
    """Simulator ground truth (only simulators, tests and reports read it)."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    position_world_m: F64 = field(metadata=_spec(vec3()))
    velocity_world_m_s: F64 = field(metadata=_spec(vec3(-100.0, 100.0)))
    yaw_rad: float = field(metadata=_spec(_ANGLE))
    # +inf: no obstacle in the world
    clearance_m: float = field(metadata=_spec(Float(0.0, math.inf, allow_inf=True)))
    collision: bool = field(metadata=_spec(Bool()))
    # the velocity the emulated autopilot commands now (zero when holding)
    cmd_velocity_world_m_s: F64 = field(
        default_factory=lambda: np.zeros(3), metadata=_spec(vec3(-100.0, 100.0))
    )
    # a fleet in one world: from the centre to the nearest other vehicle's body (+inf
    # alone), and whether a body overlaps this one (the vehicle's radius)
    vehicle_clearance_m: float = field(
        default=math.inf, metadata=_spec(Float(0.0, math.inf, allow_inf=True))
    )
    vehicle_collision: bool = field(default=False, metadata=_spec(Bool()))


PILOT_COMMANDS = ("push", "goto", "release", "resume")


@dataclass(frozen=True, kw_only=True, eq=False)
class PilotCommand(Record):
    """What a simulated pilot does next (the `sim/pilot` queryable of haptic_sim): `push`
    holds `force_n` on the device, `goto` flies `waypoints_m` at `speed_m_s`, `release`
    lets go, `resume` returns to the pilot's own course."""

    source: str = field(metadata=_spec(SOURCE))
    seq: int = field(metadata=_spec(Int()))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    kind: str = field(metadata=_spec(Str(choices=PILOT_COMMANDS)))
    force_n: F64 = field(default_factory=lambda: np.zeros(3),
                         metadata=_spec(vec3(-100.0, 100.0)))
    waypoints_m: F64 = field(default_factory=lambda: np.zeros((0, 3)),
                             metadata=_spec(Array("<f8", (None, 3), min_len=0, lo=-1e4, hi=1e4)))
    speed_m_s: float = field(default=0.3, metadata=_spec(Float(0.0, 10.0)))


@dataclass(frozen=True, kw_only=True, eq=False)
class PilotCommandReply(Record):
    """haptic_sim's answer to a PilotCommand: taken or not, and why."""

    source: str = field(metadata=_spec(SOURCE))
    stamp_ns: int = field(metadata=_spec(_STAMP))
    seq: int = field(metadata=_spec(Int()))  # the command's
    accepted: bool = field(metadata=_spec(Bool()))
    detail: str = field(default="", metadata=_spec(Str(max_len=200)))


Message = (
    RangeScan
    | VehicleState
    | VelocitySetpoint
    | Boundary
    | HapticState
    | ServiceStatus
    | ClockSyncRequest
    | ClockSyncReply
    | SimTruth
    | PilotCommand
    | PilotCommandReply
)
MESSAGE_TYPES: dict[str, type[Record]] = {
    c.__name__: c
    for c in (
        RangeScan,
        VehicleState,
        VelocitySetpoint,
        Boundary,
        HapticState,
        ServiceStatus,
        ClockSyncRequest,
        ClockSyncReply,
        DKBParamsReply,
        SimTruth,
        PilotCommand,
        PilotCommandReply,
    )
}

M = TypeVar("M", bound=Record)


# --------------------------------------------------------------------------- codec


def encode(msg: Record) -> bytes:
    """The msgpack bytes of a message (one of MESSAGE_TYPES)."""
    name = type(msg).__name__
    if MESSAGE_TYPES.get(name) is not type(msg):
        raise TypeError(f"not a message type: {name}")
    out: bytes = msgpack.packb(
        {"v": SCHEMA_VERSION, "type": name, "msg": msg._to_wire()}, use_bin_type=True
    )
    return out


def _unpack(data: bytes, what: str) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"{what}: expected bytes, got {_tname(data)}")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises several unrelated types on malformed input
        raise DecodeError(f"{what}: invalid msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict) or set(obj) != {"v", "type", "msg"}:
        raise DecodeError(f"{what}: expected envelope map with keys v, type, msg")
    v = obj["v"]
    if isinstance(v, bool) or not isinstance(v, int) or v != SCHEMA_VERSION:
        raise DecodeError(f"{what}: schema version {_short(v)}, expected {SCHEMA_VERSION}")
    return obj


def decode(data: bytes, expected_type: type[M]) -> M:
    """Decode and validate bytes as `expected_type`; anything wrong raises DecodeError."""
    name = expected_type.__name__
    obj = _unpack(data, name)
    if obj["type"] != name:
        raise DecodeError(f"{name}: message type {_short(obj['type'])}, expected {name}")
    return _from_envelope(obj, expected_type)


def _from_envelope(obj: dict[str, Any], expected_type: type[M]) -> M:
    try:
        return expected_type._from_wire(obj["msg"], expected_type.__name__)
    except DecodeError:
        raise
    except (ValueError, TypeError, OverflowError) as e:
        raise DecodeError(str(e)) from None


def decode_any(data: bytes) -> Record:
    """Decode bytes as whichever message type they name."""
    obj = _unpack(data, "message")
    name = obj["type"]
    if not isinstance(name, str) or name not in MESSAGE_TYPES:
        raise DecodeError(f"message: unknown type {_short(name)}")
    return _from_envelope(obj, MESSAGE_TYPES[name])


def replace(msg: M, **changes: Any) -> M:
    """A copy of `msg` with some fields changed (validated again)."""
    return dataclasses.replace(msg, **changes)  # type: ignore[type-var]


__all__ = [
    "MESSAGE_TYPES",
    "SCHEMA_VERSION",
    "SEGMENT_TYPES",
    "Boundary",
    "ClockSyncReply",
    "ClockSyncRequest",
    "DKBParamsReply",
    "DecodeError",
    "FieldSegment",
    "GridSegment",
    "HapticState",
    "InputCounters",
    "Message",
    "PlanarSegment",
    "RangeScan",
    "RaySegment",
    "Record",
    "ServiceStatus",
    "SimTruth",
    "VehicleState",
    "VelocitySetpoint",
    "decode",
    "decode_any",
    "encode",
    "replace",
]
