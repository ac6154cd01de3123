"""Message dataclasses and the validating msgpack codec."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dkb_common.wire import messages as m
from dkb_common.wire.messages import SCHEMA_VERSION, DecodeError, decode, decode_any, encode
from dkb_common.wire.status import EchoStats, LoopStats

ROT_Z90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _planar() -> m.PlanarSegment:
    return m.PlanarSegment(
        rotation_body_sensor=ROT_Z90,
        offset_body_m=np.array([0.1, 0.0, 0.05]),
        coverage_rad=0.003,
        angle_min_rad=-2.35,
        angle_increment_rad=0.0044,
        ranges_m=np.array([1.0, np.inf, np.nan, 0.5], dtype=np.float32),
    )


def _grid() -> m.GridSegment:
    return m.GridSegment(
        rotation_body_sensor=np.eye(3),
        offset_body_m=np.zeros(3),
        coverage_rad=0.05,
        azimuth_min_rad=-0.5,
        azimuth_increment_rad=0.1,
        elevation_min_rad=-0.3,
        elevation_increment_rad=0.1,
        ranges_m=np.full((3, 5), 2.0, dtype=np.float32),
    )


def _rays() -> m.RaySegment:
    return m.RaySegment(
        rotation_body_sensor=np.eye(3),
        offset_body_m=np.array([-0.1, 0.0, 0.0]),
        coverage_rad=0.26,
        directions=np.array([[-1.0, 0.0, 0.0], [0.0, 0.6, 0.8]], dtype=np.float32),
        ranges_m=np.array([3.0, np.inf], dtype=np.float32),
    )


SAMPLES: dict[str, Callable[[], m.Record]] = {
    "RangeScan": lambda: m.RangeScan(
        source="uav1/laser",
        seq=7,
        stamp_ns=123_456_789,
        sensor_id="laser0",
        angle_min_rad=-2.356,
        angle_increment_rad=0.00436,
        ranges_m=np.array([0.2, 1.5, np.inf, np.nan], dtype=np.float32),
        range_max_m=4.0,
        coverage_rad=0.0022,
        mount_offset_m=np.array([0.1, 0.0, 0.05]),
        mount_rotation=ROT_Z90,
    ),
    "VehicleState": lambda: m.VehicleState(
        source="uav1/velocity_executor",
        seq=1,
        stamp_ns=10,
        position_world_m=np.array([1.0, 2.0, 1.5]),
        velocity_world_m_s=np.array([0.1, -0.2, 0.0]),
        velocity_body_m_s=np.array([0.2, 0.1, 0.0]),
        attitude_rpy_rad=np.array([0.01, -0.02, 1.5]),
        yaw_rate_rad_s=0.1,
        armed=True,
        mode="OFFBOARD",
        link_ok=True,
    ),
    "VelocitySetpoint": lambda: m.VelocitySetpoint(
        source="base/joystick",
        seq=99,
        stamp_ns=5_000,
        vehicle_stamp_ns=4_000,
        velocity_body_m_s=np.array([0.5, 0.0, -0.1]),
        yaw_rate_rad_s=0.0,
        boundary_active=True,
        boundary_stamp_ns=3_000,
        input_stamps=(("uav1/velocity_executor", 2_000), ("base/haptic", 4_900)),
    ),
    "Boundary": lambda: m.Boundary(
        source="base/boundary",
        seq=3,
        stamp_ns=1_000,
        segments=(_planar(), _grid(), _rays()),
        params={"d_sf": 0.5, "d_th": 1.5, "v_max": 1.0, "mode": "strict"},
        scan_stamps=(("laser0", 900), ("sonar0", 800)),
        state_stamp_ns=950,
        compensation_s=0.12,
    ),
    "HapticState": lambda: m.HapticState(
        source="base/joystick",
        seq=0,
        stamp_ns=0,
        position_m=np.array([0.01, 0.0, 0.0]),
        force_n=np.array([2.0, 0.0, 0.0]),
        servo_ref_m=np.array([0.0, 0.0, 0.0]),
        v_ref_m_s=np.array([0.4, 0.0, 0.0]),
        in_contact=False,
    ),
    "ServiceStatus": lambda: m.ServiceStatus(
        service="echo",
        source="uav1/echo",
        seq=2,
        stamp_ns=42,
        uptime_s=3.5,
        loops=(
            LoopStats(name="main", hz=99.8, target_hz=100.0, ticks=350, overruns=1, errors=0),
        ),
        inputs=(
            m.InputCounters(
                key="dkb/lab/uav1/state", received=5, invalid=1, dropped_stale=0, last_age_ms=3.0
            ),
            m.InputCounters(
                key="dkb/lab/uav1/scan/*", received=0, invalid=0, dropped_stale=0, last_age_ms=None
            ),
        ),
        stats=EchoStats(last_state_seq=7),
    ),
    "ClockSyncRequest": lambda: m.ClockSyncRequest(source="base/boundary", seq=4, t1_ns=100),
    "ClockSyncReply": lambda: m.ClockSyncReply(
        source="uav1/clock", seq=4, t1_ns=100, t2_ns=5_000, t3_ns=5_010
    ),
    "DKBParamsReply": lambda: m.DKBParamsReply(
        source="uav1/velocity_executor", stamp_ns=5_000,
        params={"v_max": 0.5, "d_sf": 0.6, "mode": "strict"},
    ),
    "SimTruth": lambda: m.SimTruth(
        source="sim/vehicle",
        seq=11,
        stamp_ns=77,
        position_world_m=np.array([0.0, 0.0, 1.0]),
        velocity_world_m_s=np.zeros(3),
        yaw_rad=0.3,
        clearance_m=math.inf,
        collision=False,
        cmd_velocity_world_m_s=np.array([0.0, 0.3, -0.1]),
        vehicle_clearance_m=0.45,
        vehicle_collision=False,
    ),
    "PilotCommand": lambda: m.PilotCommand(
        source="tests/fleet", seq=3, stamp_ns=5, kind="goto",
        waypoints_m=np.array([[1.0, 0.5, 0.9], [2.0, 0.5, 0.9]]), speed_m_s=0.25,
    ),
    "PilotCommandReply": lambda: m.PilotCommandReply(
        source="sim/haptic_sim", stamp_ns=6, seq=3, accepted=False,
        detail="goto: no waypoints",
    ),
}


def test_pilot_command_refuses_an_unknown_kind() -> None:
    """A PilotCommand of an unknown kind is refused, naming the field and the kinds."""
    with pytest.raises(ValueError, match=r"kind.*push, goto, release, resume"):
        m.PilotCommand(source="tests/fleet", seq=0, stamp_ns=0, kind="fly")


def _wire(msg: m.Record) -> dict[str, Any]:
    out: dict[str, Any] = msgpack.unpackb(encode(msg))
    return out


def _pack(obj: Any) -> bytes:
    out: bytes = msgpack.packb(obj, use_bin_type=True)
    return out


def _decode_error(data: bytes, cls: type[m.Record]) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data, cls)
    return str(info.value)


def test_every_message_type_has_a_sample() -> None:
    """The round-trip samples cover every registered message type."""
    assert set(SAMPLES) == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name: str) -> None:
    """encode then decode gives an equal message of the same type, arrays read-only."""
    msg = SAMPLES[name]()
    back = decode(encode(msg), type(msg))
    assert type(back) is type(msg)
    assert back == msg
    assert decode_any(encode(msg)) == msg
    for f in dataclasses.fields(back):  # type: ignore[arg-type]
        value = getattr(back, f.name)
        if isinstance(value, np.ndarray):
            assert not value.flags.writeable


def test_sim_truth_commanded_velocity_round_trip() -> None:
    """SimTruth.cmd_velocity_world_m_s travels as float64 (3,), defaults to 0, and is required."""
    msg = SAMPLES["SimTruth"]()
    assert isinstance(msg, m.SimTruth)
    back = decode(encode(msg), m.SimTruth)
    assert back.cmd_velocity_world_m_s.tolist() == [0.0, 0.3, -0.1]
    held = dataclasses.replace(msg, cmd_velocity_world_m_s=np.zeros(3))
    assert decode(encode(held), m.SimTruth) == held
    kwargs = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}
    del kwargs["cmd_velocity_world_m_s"]
    assert m.SimTruth(**kwargs).cmd_velocity_world_m_s.tolist() == [0.0, 0.0, 0.0]
    wire = _wire(msg)
    del wire["msg"]["cmd_velocity_world_m_s"]
    text = _decode_error(_pack(wire), m.SimTruth)
    assert "SimTruth.cmd_velocity_world_m_s: missing field" in text


def test_arrays_travel_as_little_endian_bytes() -> None:
    """An array field is a map of dtype, shape and raw little-endian bytes."""
    wire = _wire(SAMPLES["RangeScan"]())["msg"]["ranges_m"]
    assert wire["dtype"] == "<f4" and wire["shape"] == [4]
    assert np.frombuffer(wire["data"], "<f4")[2] == np.inf
    big_endian = np.array([1.0, 2.0], dtype=">f4")
    msg = dataclasses.replace(SAMPLES["RangeScan"](), ranges_m=big_endian)  # type: ignore[type-var]
    assert decode(encode(msg), m.RangeScan).ranges_m.tolist() == [1.0, 2.0]


def test_boundary_segments_keep_kind_and_order() -> None:
    """Boundary segments decode to the dataclass of their wire kind, in order."""
    back = decode(encode(SAMPLES["Boundary"]()), m.Boundary)
    assert [type(s) for s in back.segments] == [m.PlanarSegment, m.GridSegment, m.RaySegment]
    assert [s["kind"] for s in _wire(back)["msg"]["segments"]] == ["planar", "grid", "rays"]


def test_messages_are_frozen() -> None:
    """Messages cannot be changed after construction."""
    msg = SAMPLES["VehicleState"]()
    assert isinstance(msg, m.VehicleState)
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.seq = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        msg.position_world_m[0] = 1.0


def test_arrays_are_owned_by_the_message_and_decoded_ones_view_the_payload() -> None:
    """A message copies a writable array it is given (changing the caller's array later
    changes nothing); decoding checks the payload's arrays in place, rotations too, without
    copying them."""
    offset = np.array([0.1, 0.0, 0.05])
    msg = dataclasses.replace(SAMPLES["RangeScan"](), mount_offset_m=offset)
    assert isinstance(msg, m.RangeScan)
    offset[0] = 9.0
    assert msg.mount_offset_m[0] == pytest.approx(0.1)
    back = decode(encode(msg), m.RangeScan)
    for arr in (back.ranges_m, back.mount_offset_m, back.mount_rotation):
        assert not arr.flags.writeable and not arr.flags.owndata


# --------------------------------------------------------------------------- construction


@pytest.mark.parametrize(
    ("name", "field", "value", "text"),
    [
        ("RangeScan", "ranges_m", np.array([1.0, -np.inf], np.float32), "RangeScan.ranges_m: -inf"),
        ("RangeScan", "ranges_m", np.array([-0.5], np.float32), "RangeScan.ranges_m: negative"),
        ("RangeScan", "ranges_m", np.zeros(0, np.float32), "RangeScan.ranges_m: expected shape"),
        ("RangeScan", "ranges_m", np.array([1e39]), "RangeScan.ranges_m: value overflows"),
        ("RangeScan", "mount_rotation", np.eye(3) * 0.99, "RangeScan.mount_rotation: not ortho"),
        ("RangeScan", "mount_rotation", np.diag([1.0, 1.0, -1.0]), "mount_rotation: determinant"),
        ("RangeScan", "angle_increment_rad", 0.0, "RangeScan.angle_increment_rad: must be non"),
        ("RangeScan", "range_max_m", 0.0, "RangeScan.range_max_m: must be > 0"),
        ("RangeScan", "sensor_id", "a/b", "RangeScan.sensor_id:"),
        ("RangeScan", "seq", -1, "RangeScan.seq: -1 out of range"),
        ("RangeScan", "seq", True, "RangeScan.seq: expected int, got bool"),
        ("RangeScan", "stamp_ns", 1.0, "RangeScan.stamp_ns: expected int, got float"),
        ("VehicleState", "yaw_rate_rad_s", math.nan, "VehicleState.yaw_rate_rad_s: non-finite"),
        ("VehicleState", "position_world_m", [0.0, math.inf, 0.0], "position_world_m: non-finite"),
        ("VehicleState", "velocity_body_m_s", [0.0, 0.0], "velocity_body_m_s: expected shape (3)"),
        ("VehicleState", "velocity_body_m_s", [0.0, 0.0, 1e3], "velocity_body_m_s: value out of"),
        ("VehicleState", "armed", 1, "VehicleState.armed: expected bool, got int"),
        ("VehicleState", "mode", 3, "VehicleState.mode: expected str"),
        ("VelocitySetpoint", "input_stamps", [("a", -1)], "input_stamps[0][1]: -1 out of range"),
        ("VelocitySetpoint", "input_stamps", [("a",)], "input_stamps[0]: expected [id, stamp_ns]"),
        ("Boundary", "params", {"d_sf": math.inf}, "Boundary.params['d_sf']: non-finite"),
        ("Boundary", "params", {"d_sf": [1]}, "Boundary.params['d_sf']: expected float"),
        ("Boundary", "segments", ["x"], "Boundary.segments[0]: expected PlanarSegment"),
        ("Boundary", "compensation_s", -0.1, "Boundary.compensation_s: -0.1 out of range"),
        ("ServiceStatus", "stats", 3, "ServiceStatus.stats: expected EchoStats"),
        ("SimTruth", "clearance_m", -math.inf, "SimTruth.clearance_m: non-finite"),
        ("SimTruth", "cmd_velocity_world_m_s", [0.0, math.nan, 0.0],
         "cmd_velocity_world_m_s: non-fin"),
    ],
)
def test_constructor_rejects(name: str, field: str, value: Any, text: str) -> None:
    """Building a message with a bad field raises ValueError naming the field."""
    msg = SAMPLES[name]()
    with pytest.raises(ValueError) as info:
        dataclasses.replace(msg, **{field: value})  # type: ignore[type-var]
    assert text in str(info.value)


def test_segment_invariants() -> None:
    """Segment checks: unit directions, matching lengths, elevation within +-pi/2."""
    with pytest.raises(ValueError, match=r"RaySegment.directions: not unit"):
        dataclasses.replace(_rays(), directions=np.array([[0.5, 0, 0], [0, 1, 0]], np.float32))
    with pytest.raises(ValueError, match=r"RaySegment.ranges_m: length 1 != 2"):
        dataclasses.replace(_rays(), ranges_m=np.ones(1, np.float32))
    with pytest.raises(ValueError, match=r"GridSegment.elevation_increment_rad"):
        dataclasses.replace(_grid(), elevation_increment_rad=1.0)
    with pytest.raises(ValueError, match=r"ClockSyncReply.t3_ns: earlier"):
        m.ClockSyncReply(source="s", seq=0, t1_ns=0, t2_ns=10, t3_ns=9)


# --------------------------------------------------------------------------- decode paths


def _mutated(name: str, edit: Callable[[dict[str, Any]], None]) -> bytes:
    wire = _wire(SAMPLES[name]())
    edit(wire)
    return _pack(wire)


def _set(path: list[Any], value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(wire: dict[str, Any]) -> None:
        node: Any = wire
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value

    return edit


def _ranges(ranges: np.ndarray[Any, Any]) -> Callable[[dict[str, Any]], None]:
    """Replace a scan's ranges by others."""
    def edit(wire: dict[str, Any]) -> None:
        wire["msg"]["ranges_m"] = {"dtype": "<f4", "shape": [ranges.size], "data": ranges.tobytes()}

    return edit


def _delete(path: list[Any]) -> Callable[[dict[str, Any]], None]:
    def edit(wire: dict[str, Any]) -> None:
        node: Any = wire
        for p in path[:-1]:
            node = node[p]
        del node[path[-1]]

    return edit


F8_ZEROS = {"dtype": "<f8", "shape": [3], "data": bytes(24)}

DECODE_CASES: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    ("RangeScan", _set(["v"], 1), "RangeScan: schema version 1, expected 2"),
    ("RangeScan", _set(["v"], True), "RangeScan: schema version True"),
    ("RangeScan", _set(["type"], "VehicleState"), "message type 'VehicleState', expected Range"),
    ("RangeScan", _set(["extra"], 1), "RangeScan: expected envelope map"),
    ("RangeScan", _set(["msg"], [1, 2]), "RangeScan: expected map, got list"),
    ("RangeScan", _delete(["msg", "seq"]), "RangeScan.seq: missing field"),
    ("RangeScan", _set(["msg", "bogus"], 1), "RangeScan.bogus: unexpected field"),
    ("RangeScan", _set(["msg", "seq"], "7"), "RangeScan.seq: expected int, got str"),
    ("RangeScan", _set(["msg", "seq"], 2**64 - 1), "RangeScan.seq: 18446744073709551615 out of"),
    ("RangeScan", _set(["msg", "ranges_m"], [1.0, 2.0]), "RangeScan.ranges_m: expected float32 ar"),
    ("RangeScan", _set(["msg", "ranges_m", "dtype"], "<f8"), "ranges_m: expected float32 array"),
    ("RangeScan", _set(["msg", "ranges_m", "dtype"], ">f4"), "ranges_m: expected float32 array"),
    ("RangeScan", _set(["msg", "ranges_m", "shape"], [2, 2]), "ranges_m: expected shape (N)"),
    ("RangeScan", _set(["msg", "ranges_m", "shape"], [5]), "ranges_m: expected float32 array, d"),
    ("RangeScan", _set(["msg", "ranges_m", "shape"], [-1]), "ranges_m: expected float32 array, b"),
    ("RangeScan", _set(["msg", "ranges_m", "shape"], [2**40]), "ranges_m: 1099511627776 elements"),
    ("RangeScan", _set(["msg", "ranges_m", "data"], "abcd"), "ranges_m: expected float32 array"),
    (
        "RangeScan",
        _set(["msg", "ranges_m", "data"], np.array([1, -np.inf, 1, 1], "<f4").tobytes()),
        "RangeScan.ranges_m: -inf range",
    ),
    (
        "RangeScan",
        _set(["msg", "ranges_m", "data"], np.array([1, -0.5, np.nan, -0.25], "<f4").tobytes()),
        "RangeScan.ranges_m: negative range -0.5",
    ),
    # a laser's many rays are checked with numpy, a rangefinder's few with floats: both refuse
    (
        "RangeScan",
        _ranges(np.array([1.0] * 30 + [-np.inf], "<f4")),
        "RangeScan.ranges_m: -inf range",
    ),
    (
        "RangeScan",
        _ranges(np.array([1.0] * 30 + [np.nan, -0.5, -0.25], "<f4")),
        "RangeScan.ranges_m: negative range -0.5",
    ),
    (
        "RangeScan",
        _set(
            ["msg", "mount_rotation", "data"], np.eye(3).T.astype("<f8").tobytes()[:-8] + bytes(8)
        ),
        "RangeScan.mount_rotation: not orthonormal",
    ),
    ("RangeScan", _set(["msg", "mount_offset_m", "shape"], [1, 3]), "mount_offset_m: expected sha"),
    ("RangeScan", _set(["msg", "range_max_m"], float("nan")), "RangeScan.range_max_m: non-finite"),
    ("RangeScan", _set(["msg", "coverage_rad"], 4.0), "RangeScan.coverage_rad: 4.0 out of range"),
    ("RangeScan", _set(["msg", "sensor_id"], b"laser0"), "RangeScan.sensor_id: expected str, got"),
    ("RangeScan", _set(["msg", "sensor_id"], "x" * 300), "RangeScan.sensor_id: longer than"),
    ("VehicleState", _set(["msg", "armed"], 0), "VehicleState.armed: expected bool, got int"),
    ("VehicleState", _set(["msg", "yaw_rate_rad_s"], None), "yaw_rate_rad_s: expected float, got"),
    (
        "VehicleState",
        _set(["msg", "position_world_m", "data"], np.array([0, np.nan, 0], "<f8").tobytes()),
        "VehicleState.position_world_m: non-finite",
    ),
    # a fixed small shape (a 3-vector, a rotation) is decoded on a fast path: its edges
    ("VehicleState", _set(["msg", "velocity_body_m_s", "shape"], [3.0]), "velocity_body_m_s: exp"),
    ("VehicleState", _set(["msg", "velocity_body_m_s", "shape"], [True]), "velocity_body_m_s: exp"),
    ("VehicleState", _set(["msg", "velocity_body_m_s", "dtype"], "<f4"), "velocity_body_m_s: exp"),
    ("VehicleState", _set(["msg", "velocity_body_m_s", "data"], bytes(16)), "velocity_body_m_s: e"),
    (
        "VehicleState",
        _set(["msg", "velocity_body_m_s", "data"], np.array([0, 101.0, 0], "<f8").tobytes()),
        "VehicleState.velocity_body_m_s: value out of range [-100.0, 100.0]",
    ),
    ("RangeScan", _set(["msg", "mount_rotation", "shape"], [3, 3.0]), "mount_rotation: expected"),
    ("VelocitySetpoint", _set(["msg", "input_stamps"], [["a"]]), "input_stamps[0]: expected [id"),
    ("VelocitySetpoint", _set(["msg", "input_stamps"], {"a": 1}), "input_stamps: expected list"),
    ("VelocitySetpoint", _set(["msg", "input_stamps"], [["a b", 1]]), "input_stamps[0][0]: 'a b"),
    ("VelocitySetpoint", _set(["msg", "input_stamps"], [["a", True]]), "input_stamps[0][1]: expec"),
    ("VelocitySetpoint", _set(["msg", "input_stamps"], [["a", -1]]), "input_stamps[0][1]: -1 out"),
    ("VelocitySetpoint", _set(["msg", "input_stamps"], [[3, 1]]), "input_stamps[0][0]: expected s"),
    ("Boundary", _set(["msg", "segments", 0, "kind"], "cone"), "segments[0].kind: expected one of"),
    ("Boundary", _delete(["msg", "segments", 1, "kind"]), "segments[1].kind: expected one of"),
    ("Boundary", _set(["msg", "segments", 1, "extra"], 0), "segments[1].extra: unexpected field"),
    ("Boundary", _delete(["msg", "segments", 2, "directions"]), "segments[2].directions: missing"),
    ("Boundary", _set(["msg", "segments", 0, "offset_body_m"], F8_ZEROS | {"shape": [2]}), "seg"),
    ("Boundary", _set(["msg", "segments"], [1]), "Boundary.segments[0]: expected map"),
    ("Boundary", _set(["msg", "params"], {"k1": True}), "Boundary.params['k1']: expected float"),
    ("Boundary", _set(["msg", "params"], [1]), "Boundary.params: expected map"),
    ("ServiceStatus", _set(["msg", "inputs", 0, "received"], -3), "inputs[0].received: -3 out"),
    ("ServiceStatus", _set(["msg", "inputs", 1, "last_age_ms"], "x"), "inputs[1].last_age_ms:"),
    ("ServiceStatus", _set(["msg", "notes"], {"a": "b"}), "ServiceStatus.notes: unexpected field"),
    ("ServiceStatus", _set(["msg", "stats", "kind"], "nope"), "ServiceStatus.stats.kind: expected"),
    ("ServiceStatus", _set(["msg", "stats", "last_state_seq"], -1), "stats.last_state_seq: -1"),
    ("ServiceStatus", _set(["msg", "loops", 0, "hz"], "x"), "ServiceStatus.loops[0].hz: expected"),
    ("ClockSyncReply", _set(["msg", "t3_ns"], 1), "ClockSyncReply.t3_ns: earlier than t2_ns"),
    ("SimTruth", _set(["msg", "clearance_m"], -1.0), "SimTruth.clearance_m: -1.0 out of range"),
]


@pytest.mark.parametrize(("name", "edit", "text"), DECODE_CASES)
def test_decode_rejects(name: str, edit: Callable[[dict[str, Any]], None], text: str) -> None:
    """Each kind of bad input raises DecodeError whose text names the field path."""
    assert text in _decode_error(_mutated(name, edit), m.MESSAGE_TYPES[name])


@pytest.mark.parametrize(
    ("data", "text"),
    [
        (b"", "RangeScan: invalid msgpack"),
        (b"\xc1", "RangeScan: invalid msgpack"),
        (_pack({"v": SCHEMA_VERSION, "type": "RangeScan", "msg": {}}) + b"\x00", "invalid msgpack"),
        (_pack([1, 2, 3]), "RangeScan: expected envelope map"),
        (_pack({1: 2}), "RangeScan: invalid msgpack"),
        (b"\x91" * 5000 + b"\x00", "RangeScan: invalid msgpack"),
        (_pack({"v": SCHEMA_VERSION, "type": "RangeScan", "msg": msgpack.ExtType(5, b"x")}),
         "expected map"),
    ],
)
def test_decode_rejects_bad_msgpack(data: bytes, text: str) -> None:
    """Malformed, trailing, deeply nested or non-map msgpack raises DecodeError."""
    assert text in _decode_error(data, m.RangeScan)


def test_decode_any_rejects_unknown_type() -> None:
    """decode_any names an unknown message type."""
    with pytest.raises(DecodeError, match="unknown type 'Nope'"):
        decode_any(_pack({"v": SCHEMA_VERSION, "type": "Nope", "msg": {}}))


def test_encode_refuses_non_messages() -> None:
    """encode only takes registered message types (not nested records)."""
    with pytest.raises(TypeError):
        encode(_planar())


def test_error_text_is_bounded() -> None:
    """A huge hostile value does not end up whole in the error text."""
    text = _decode_error(_mutated("RangeScan", _set(["type"], "x" * 100_000)), m.RangeScan)
    assert len(text) < 200


# --------------------------------------------------------------------------- fuzz

msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=64),
    lambda children: (
        st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=12), children, max_size=6)
    ),
    max_leaves=30,
)

FIELD_NAMES = sorted(
    {
        f.name
        for cls in (*m.MESSAGE_TYPES.values(), *m.SEGMENT_TYPES)
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
    }
    | {"kind", "dtype", "shape", "data"}
)

# envelopes with the right version and type and a body of plausible-looking keys
envelopes = st.builds(
    lambda name, body: {"v": SCHEMA_VERSION, "type": name, "msg": body},
    st.sampled_from(sorted(m.MESSAGE_TYPES)),
    st.dictionaries(st.sampled_from(FIELD_NAMES), msgpack_values, max_size=12),
)


def _only_decode_errors(data: bytes) -> None:
    for cls in m.MESSAGE_TYPES.values():
        with contextlib.suppress(DecodeError):
            decode(data, cls)
    with contextlib.suppress(DecodeError):
        decode_any(data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=256))
def test_fuzz_arbitrary_bytes(data: bytes) -> None:
    """Arbitrary bytes raise nothing but DecodeError."""
    _only_decode_errors(data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msgpack_values | envelopes)
def test_fuzz_arbitrary_msgpack(obj: Any) -> None:
    """Arbitrary msgpack objects, also envelopes with field-like keys, raise only DecodeError."""
    _only_decode_errors(_pack(obj))


@st.composite
def _mutated_sample(draw: st.DrawFn) -> bytes:
    name = draw(st.sampled_from(sorted(SAMPLES)))
    wire = _wire(SAMPLES[name]())
    body = wire["msg"]
    key = draw(st.sampled_from(sorted(body)))
    body[key] = draw(msgpack_values)
    return _pack(wire)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_mutated_sample())
def test_fuzz_one_field_replaced(data: bytes) -> None:
    """A valid message with one field replaced by anything decodes or raises DecodeError."""
    _only_decode_errors(data)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.floats(width=32, allow_nan=True, allow_infinity=True).filter(
            lambda x: not (math.isinf(x) and x < 0) and not (math.isfinite(x) and x < 0)
        ),
        min_size=1,
        max_size=50,
    ),
    st.integers(min_value=0, max_value=2**63 - 1),
)
def test_fuzz_valid_scans_round_trip(ranges: list[float], stamp: int) -> None:
    """Any valid range array (with +inf and NaN) and stamp survives a round trip."""
    msg = dataclasses.replace(  # type: ignore[type-var]
        SAMPLES["RangeScan"](), ranges_m=np.array(ranges, np.float32), stamp_ns=stamp
    )
    assert decode(encode(msg), m.RangeScan) == msg
