"""Autopilot state machine for the flight-controller emulator (no I/O; time is an argument).

Models what PX4 (OFFBOARD) and ArduPilot Copter (GUIDED) do with velocity set points:
mode names and custom-mode numbers as on the real autopilots, arming, PX4's pre-streaming
rule for OFFBOARD, the set-point loss timeout, and the SET_POSITION_TARGET_LOCAL_NED fields
turned into a world NWU velocity command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Literal

from dkb_common.vehicle_model import Vec3, body_to_world, from_ned, yaw_from_ned

Flavour = Literal["px4", "ardupilot"]
FLAVOURS: tuple[Flavour, ...] = ("px4", "ardupilot")

# MAVLink constants used here (values from the common dialect).
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
TYPE_MASK_VEL_YAW_RATE = 1479  # 0x05C7: use vx, vy, vz and yaw_rate
TYPE_MASK_VEL_ONLY = 3527  # 0x0DC7: use vx, vy, vz only
SUPPORTED_FRAMES = (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)
SUPPORTED_TYPE_MASKS = (TYPE_MASK_VEL_YAW_RATE, TYPE_MASK_VEL_ONLY)

AUTOPILOT_ID: dict[Flavour, int] = {
    "px4": MAV_AUTOPILOT_PX4,
    "ardupilot": MAV_AUTOPILOT_ARDUPILOTMEGA,
}

# PX4 modes: name -> (main mode, sub mode); custom_mode = main << 16 | sub << 24.
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "TAKEOFF": (4, 2),
    "LOITER": (4, 3),  # AUTO.LOITER, shown as "Hold"
    "MISSION": (4, 4),
    "RTL": (4, 5),
    "LAND": (4, 6),
    "RTGS": (4, 7),
    "FOLLOWME": (4, 8),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
    "RATTITUDE": (8, 0),
}

# ArduCopter modes: name -> custom_mode number.
ARDUPILOT_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "AVOID_ADSB": 19,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
}

VELOCITY_MODE: dict[Flavour, str] = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
DEFAULT_MODE: dict[Flavour, str] = {"px4": "POSCTL", "ardupilot": "LOITER"}
DEFAULT_TIMEOUT_MS: dict[Flavour, int] = {"px4": 1000, "ardupilot": 3000}


def check_flavour(flavour: str) -> Flavour:
    """Return flavour as a Flavour or raise ValueError."""
    if flavour == "px4":
        return "px4"
    if flavour == "ardupilot":
        return "ardupilot"
    raise ValueError(f"flavour: expected 'px4' or 'ardupilot', got {flavour!r}")


def flavour_from_autopilot_id(autopilot: int) -> Flavour | None:
    """HEARTBEAT.autopilot -> flavour, None for anything else."""
    for name, ident in AUTOPILOT_ID.items():
        if ident == autopilot:
            return name
    return None


def mode_names(flavour: Flavour) -> tuple[str, ...]:
    """All mode names the flavour knows."""
    return tuple(PX4_MODES) if flavour == "px4" else tuple(ARDUPILOT_MODES)


def encode_custom_mode(flavour: Flavour, name: str) -> int:
    """Mode name -> HEARTBEAT/SET_MODE custom_mode; ValueError for an unknown name."""
    if flavour == "px4":
        if name not in PX4_MODES:
            raise ValueError(f"mode: unknown PX4 mode {name!r}")
        main, sub = PX4_MODES[name]
        return (main << 16) | (sub << 24)
    if name not in ARDUPILOT_MODES:
        raise ValueError(f"mode: unknown ArduPilot mode {name!r}")
    return ARDUPILOT_MODES[name]


def decode_custom_mode(flavour: Flavour, custom_mode: int) -> str | None:
    """HEARTBEAT/SET_MODE custom_mode -> mode name, None if unknown."""
    if flavour == "px4":
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        for name, (m, s) in PX4_MODES.items():
            if m == main and (m != 4 or s == sub):  # sub mode only matters in AUTO
                return name
        return None
    for name, number in ARDUPILOT_MODES.items():
        if number == custom_mode:
            return name
    return None


def decode_do_set_mode(flavour: Flavour, param2: float, param3: float) -> str | None:
    """COMMAND_LONG DO_SET_MODE params -> mode name (PX4: main, sub; ArduPilot: number)."""
    if not (math.isfinite(param2) and math.isfinite(param3)):
        return None
    if flavour == "px4":
        main, sub = int(param2), int(param3)
        if not (0 <= main <= 255 and 0 <= sub <= 255):
            return None
        return decode_custom_mode(flavour, (main << 16) | (sub << 24))
    return decode_custom_mode(flavour, int(param2))


@dataclass(frozen=True, kw_only=True)
class AutopilotParams:
    """Autopilot behaviour; setpoint_timeout_ms None means the flavour's default."""

    flavour: Flavour = "px4"
    setpoint_timeout_ms: int | None = None  # PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT
    offboard_min_rate_hz: float = 2.0  # PX4: stream rate needed before OFFBOARD
    offboard_prestream_ms: int = 1000  # PX4: for this long
    px4_loss_mode: str = "LOITER"  # PX4 failsafe on set-point loss (Hold); "" stays
    initial_mode: str | None = None  # None: POSCTL (PX4) or LOITER (ArduPilot)
    initial_armed: bool = False

    def __post_init__(self) -> None:
        flavour = check_flavour(self.flavour)
        if self.setpoint_timeout_ms is None:
            object.__setattr__(self, "setpoint_timeout_ms", DEFAULT_TIMEOUT_MS[flavour])
        elif self.setpoint_timeout_ms <= 0:
            raise ValueError(
                f"setpoint_timeout_ms: must be > 0, got {self.setpoint_timeout_ms!r}"
            )
        if not (math.isfinite(self.offboard_min_rate_hz) and self.offboard_min_rate_hz > 0):
            raise ValueError(
                f"offboard_min_rate_hz: must be finite and > 0, got {self.offboard_min_rate_hz!r}"
            )
        if self.offboard_prestream_ms < 0:
            raise ValueError(
                f"offboard_prestream_ms: must be >= 0, got {self.offboard_prestream_ms!r}"
            )
        if self.initial_mode is None:
            object.__setattr__(self, "initial_mode", DEFAULT_MODE[flavour])
        elif self.initial_mode not in mode_names(flavour):
            raise ValueError(f"initial_mode: unknown {flavour} mode {self.initial_mode!r}")
        if self.px4_loss_mode and self.px4_loss_mode not in PX4_MODES:
            raise ValueError(f"px4_loss_mode: unknown PX4 mode {self.px4_loss_mode!r}")

    @property
    def timeout_ns(self) -> int:
        """Set-point timeout in ns."""
        assert self.setpoint_timeout_ms is not None  # filled in __post_init__
        return self.setpoint_timeout_ms * 1_000_000


@dataclass(frozen=True, kw_only=True)
class PositionTargetLocalNed:
    """The SET_POSITION_TARGET_LOCAL_NED fields a velocity set point uses."""

    coordinate_frame: int
    type_mask: int
    vx: float
    vy: float
    vz: float
    yaw_rate: float


class SetpointVerdict(Enum):
    """What the autopilot did with one set point."""

    ACCEPTED = "accepted"
    BAD_FRAME = "bad_frame"
    BAD_TYPE_MASK = "bad_type_mask"
    NON_FINITE = "non_finite"
    WRONG_MODE = "wrong_mode"  # ArduPilot ignores velocity targets outside GUIDED


def check_position_target(sp: PositionTargetLocalNed) -> SetpointVerdict:
    """Validate frame, type mask and numbers of a set point (mode not considered)."""
    if sp.coordinate_frame not in SUPPORTED_FRAMES:
        return SetpointVerdict.BAD_FRAME
    if sp.type_mask not in SUPPORTED_TYPE_MASKS:
        return SetpointVerdict.BAD_TYPE_MASK
    values = (sp.vx, sp.vy, sp.vz, sp.yaw_rate)
    if not all(math.isfinite(v) for v in values):
        return SetpointVerdict.NON_FINITE
    return SetpointVerdict.ACCEPTED


def position_target_to_world(sp: PositionTargetLocalNed, yaw_rad: float) -> tuple[Vec3, float]:
    """A valid velocity set point -> (world NWU velocity, our yaw rate).

    LOCAL_NED: NED -> NWU. BODY_NED / BODY_OFFSET_NED: FRD rotated by the current heading
    (both autopilots rotate body velocities by yaw only, at receipt).
    """
    v = from_ned((sp.vx, sp.vy, sp.vz))
    if sp.coordinate_frame != MAV_FRAME_LOCAL_NED:
        v = body_to_world(v, yaw_rad)
    yaw_rate = yaw_from_ned(sp.yaw_rate) if sp.type_mask == TYPE_MASK_VEL_YAW_RATE else 0.0
    return v, yaw_rate


@dataclass(frozen=True, kw_only=True)
class ModeResult:
    """Outcome of a mode request."""

    accepted: bool
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class VelocityCommand:
    """What the velocity controller is asked to do now."""

    v_world_m_s: Vec3
    yaw_rate_rad_s: float
    active: bool  # False: holding (zero velocity)


class Autopilot:
    """Mode, arming and set-point handling of one emulated flight controller."""

    def __init__(self, params: AutopilotParams) -> None:
        self.params = params
        self.flavour: Flavour = params.flavour
        assert params.initial_mode is not None
        self.mode: str = params.initial_mode
        self.armed: bool = params.initial_armed
        self.accepted_setpoints = 0
        self.rejected_setpoints = 0
        self.rejected_by_reason: dict[SetpointVerdict, int] = {}
        self._sp_v: Vec3 = (0.0, 0.0, 0.0)
        self._sp_r = 0.0
        self._last_sp_ns: int | None = None
        self._stream_start_ns: int | None = None

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode of the current mode."""
        return encode_custom_mode(self.flavour, self.mode)

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode: custom mode enabled, plus the armed flag."""
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return flags | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)

    def _fresh(self, now_ns: int) -> bool:
        return self._last_sp_ns is not None and now_ns - self._last_sp_ns <= self.params.timeout_ns

    def streaming_ok(self, now_ns: int) -> bool:
        """PX4 rule: set points streamed above offboard_min_rate_hz for offboard_prestream_ms."""
        if self._last_sp_ns is None or self._stream_start_ns is None:
            return False
        max_gap_ns = int(1e9 / self.params.offboard_min_rate_hz)
        if now_ns - self._last_sp_ns >= max_gap_ns:
            return False
        return now_ns - self._stream_start_ns >= self.params.offboard_prestream_ms * 1_000_000

    def request_mode(self, name: str, now_ns: int) -> ModeResult:
        """Switch mode if the autopilot would; PX4 refuses OFFBOARD without a set-point stream."""
        if name not in mode_names(self.flavour):
            return ModeResult(accepted=False, reason=f"unknown mode {name!r}")
        if self.flavour == "px4" and name == "OFFBOARD" and not self.streaming_ok(now_ns):
            return ModeResult(accepted=False, reason="no offboard set-point stream")
        if self.flavour == "ardupilot" and name == "GUIDED" and name != self.mode:
            # a fresh entry into GUIDED starts from hold, not from an old set point
            self._last_sp_ns = None
        self.mode = name
        return ModeResult(accepted=True)

    def request_mode_number(self, custom_mode: int, now_ns: int) -> ModeResult:
        """SET_MODE with a custom_mode number."""
        name = decode_custom_mode(self.flavour, custom_mode)
        if name is None:
            return ModeResult(accepted=False, reason=f"unknown custom_mode {custom_mode}")
        return self.request_mode(name, now_ns)

    def set_armed(self, armed: bool, now_ns: int) -> bool:
        """Arm or disarm; the emulator has no pre-arm checks, so this always succeeds."""
        del now_ns
        self.armed = armed
        return True

    def on_position_target(
        self, sp: PositionTargetLocalNed, yaw_rad: float, now_ns: int
    ) -> SetpointVerdict:
        """Take one SET_POSITION_TARGET_LOCAL_NED received at now_ns."""
        verdict = check_position_target(sp)
        accepted = verdict is SetpointVerdict.ACCEPTED
        if accepted and self.flavour == "ardupilot" and self.mode != "GUIDED":
            verdict = SetpointVerdict.WRONG_MODE
        if verdict is not SetpointVerdict.ACCEPTED:
            self.rejected_setpoints += 1
            self.rejected_by_reason[verdict] = self.rejected_by_reason.get(verdict, 0) + 1
            return verdict
        self.accepted_setpoints += 1
        max_gap_ns = int(1e9 / self.params.offboard_min_rate_hz)
        if self._last_sp_ns is None or now_ns - self._last_sp_ns >= max_gap_ns:
            self._stream_start_ns = now_ns
        self._last_sp_ns = now_ns
        self._sp_v, self._sp_r = position_target_to_world(sp, yaw_rad)
        return verdict

    def tick(self, now_ns: int) -> VelocityCommand:
        """Apply the set-point timeout and return the velocity command for now_ns."""
        in_velocity_mode = self.mode == VELOCITY_MODE[self.flavour]
        fresh = self._fresh(now_ns)
        if in_velocity_mode and not fresh and self.flavour == "px4" and self.params.px4_loss_mode:
            # PX4 offboard loss failsafe (COM_OBL_RC_ACT): leave OFFBOARD
            self.mode = self.params.px4_loss_mode
            in_velocity_mode = False
        if self.armed and in_velocity_mode and fresh:
            return VelocityCommand(v_world_m_s=self._sp_v, yaw_rate_rad_s=self._sp_r, active=True)
        return VelocityCommand(v_world_m_s=(0.0, 0.0, 0.0), yaw_rate_rad_s=0.0, active=False)
