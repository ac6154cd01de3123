"""The vehicle state the executor publishes from the autopilot's telemetry, and link health.

The link is ok while both the HEARTBEAT and LOCAL_POSITION_NED are younger than the timeout.
Each new LOCAL_POSITION_NED is published once; while the link is lost the last state is
repeated (same stamp, `link_ok` false) every `LINK_LOST_REPEAT_MS`. Pure: time is an argument.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from dkb_common.core.frames import world_to_body
from dkb_common.protocols.mavlink import AttitudeSample, AutopilotInfo, LocalPositionSample
from dkb_common.wire.messages import VehicleState

_MS = 1_000_000
LINK_LOST_REPEAT_MS = 1000  # while the link is lost, the last state is repeated this often


class LinkState(StrEnum):
    WAITING = "waiting"  # nothing heard yet
    OK = "ok"
    LOST = "lost"


def link_ok(
    info: AutopilotInfo | None, lp: LocalPositionSample | None, now_ns: int, timeout_ms: int
) -> bool:
    """True while the last HEARTBEAT and LOCAL_POSITION_NED are both within timeout_ms."""
    limit = timeout_ms * _MS
    return (
        info is not None
        and now_ns - info.recv_ns <= limit
        and lp is not None
        and now_ns - lp.recv_ns <= limit
    )


def next_link_state(was: LinkState, ok: bool) -> LinkState:
    """OK while ok; once it was ok, LOST when not; WAITING until the first ok."""
    if ok:
        return LinkState.OK
    return LinkState.WAITING if was is LinkState.WAITING else LinkState.LOST


@dataclass(frozen=True, kw_only=True)
class TelemetryState:
    """Link health and what was last published."""

    link: LinkState = LinkState.WAITING
    link_ok: bool = False
    last_stamp_ns: int | None = None  # recv_ns of the LOCAL_POSITION_NED last published
    last_repeat_ns: int = 0  # when the last state was last repeated while lost


def telemetry_step(
    state: TelemetryState,
    info: AutopilotInfo | None,
    lp: LocalPositionSample | None,
    att: AttitudeSample | None,
    now_ns: int,
    timeout_ms: int,
) -> tuple[TelemetryState, bool]:
    """The next state and whether to publish a VehicleState of (lp, att) now."""
    ok = link_ok(info, lp, now_ns, timeout_ms)
    link = next_link_state(state.link, ok)
    if link is not state.link or ok != state.link_ok:
        state = replace(state, link=link, link_ok=ok)
    if lp is None or att is None:
        return state, False
    if lp.recv_ns == state.last_stamp_ns:
        # nothing new; while lost, repeat the last state (same stamp) saying so
        if ok or now_ns - state.last_repeat_ns < LINK_LOST_REPEAT_MS * _MS:
            return state, False
        state = replace(state, last_repeat_ns=now_ns)
    return replace(state, last_stamp_ns=lp.recv_ns), True


def vehicle_state(
    lp: LocalPositionSample,
    att: AttitudeSample,
    info: AutopilotInfo | None,
    *,
    link_ok: bool,
    source: str,
    seq: int,
    holding: bool = False,
) -> VehicleState:
    """VehicleState from the link's latest samples, stamped when LOCAL_POSITION_NED arrived."""
    v = lp.velocity_nwu_m_s
    mode = "" if info is None else (info.mode or f"custom:{info.custom_mode}")
    return VehicleState(
        source=source,
        seq=seq,
        stamp_ns=max(0, lp.recv_ns),
        position_world_m=np.array(lp.position_nwu_m),
        velocity_world_m_s=np.array(v),
        velocity_body_m_s=np.array(world_to_body(v, att.yaw_rad)),
        attitude_rpy_rad=np.array([att.roll_rad, att.pitch_rad, att.yaw_rad]),
        yaw_rate_rad_s=att.yaw_rate_rad_s,
        armed=False if info is None else info.armed,
        mode=mode[:32],
        link_ok=link_ok,
        holding=holding,
    )
