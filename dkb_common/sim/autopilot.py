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

from dkb_common.core.frames import Vec3, body_to_world, from_ned, yaw_from_ned
from dkb_common.protocols.mavlink import (
    DEFAULT_MODE,
    DEFAULT_TIMEOUT_MS,
    MAV_FRAME_LOCAL_NED,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    PX4_MODES,
    SUPPORTED_FRAMES,
    SUPPORTED_TYPE_MASKS,
    TYPE_MASK_VEL_YAW_RATE,
    VELOCITY_MODE,
    Flavour,
    check_flavour,
    decode_custom_mode,
    encode_custom_mode,
    mode_names,
)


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


HOLD = VelocityCommand(v_world_m_s=(0.0, 0.0, 0.0), yaw_rate_rad_s=0.0, active=False)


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
        # the newest accepted set point as the command it gives (tick runs at the physics rate)
        self._sp = VelocityCommand(v_world_m_s=(0.0, 0.0, 0.0), yaw_rate_rad_s=0.0, active=True)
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
        v, yaw_rate = position_target_to_world(sp, yaw_rad)
        self._sp = VelocityCommand(v_world_m_s=v, yaw_rate_rad_s=yaw_rate, active=True)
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
            return self._sp
        return HOLD
