"""Link health and VehicleState publishing from telemetry (dkb_common/core/telemetry.py)."""

from __future__ import annotations

import math

import pytest

from dkb_common.core.telemetry import (
    LinkState,
    TelemetryState,
    link_ok,
    next_link_state,
    telemetry_step,
    vehicle_state,
)
from dkb_common.protocols.mavlink import AttitudeSample, AutopilotInfo, LocalPositionSample

MS = 1_000_000
TIMEOUT_MS = 3000


def hb(recv_ms: int, mode: str | None = "GUIDED", armed: bool = True) -> AutopilotInfo:
    return AutopilotInfo(flavour="ardupilot", system_id=1, component_id=1, vehicle_type=2,
                         base_mode=0, custom_mode=4, mode=mode, armed=armed, system_status=4,
                         recv_ns=recv_ms * MS)


def lp(recv_ms: int) -> LocalPositionSample:
    return LocalPositionSample(recv_ns=recv_ms * MS, time_boot_ms=recv_ms,
                               position_nwu_m=(1.0, 2.0, 3.0), velocity_nwu_m_s=(0.0, 0.5, 0.0))


def att(recv_ms: int, yaw_rad: float = math.pi / 2) -> AttitudeSample:
    return AttitudeSample(recv_ns=recv_ms * MS, time_boot_ms=recv_ms, roll_rad=0.01,
                          pitch_rad=0.02, yaw_rad=yaw_rad, roll_rate_rad_s=0.0,
                          pitch_rate_rad_s=0.0, yaw_rate_rad_s=0.3)


@pytest.mark.parametrize(
    ("info", "pos", "now_ms", "ok"),
    [
        (None, lp(0), 0, False),
        (hb(0), None, 0, False),
        (hb(0), lp(0), 3000, True),  # at the limit
        (hb(0), lp(100), 3001, False),  # HEARTBEAT too old
        (hb(100), lp(0), 3001, False),  # LOCAL_POSITION_NED too old
    ],
)
def test_link_ok(
    info: AutopilotInfo | None, pos: LocalPositionSample | None, now_ms: int, ok: bool
) -> None:
    """The link is ok while both HEARTBEAT and LOCAL_POSITION_NED are within the timeout."""
    assert link_ok(info, pos, now_ms * MS, TIMEOUT_MS) is ok


@pytest.mark.parametrize(
    ("was", "ok", "now"),
    [(LinkState.WAITING, False, LinkState.WAITING), (LinkState.WAITING, True, LinkState.OK),
     (LinkState.OK, False, LinkState.LOST), (LinkState.LOST, True, LinkState.OK),
     (LinkState.LOST, False, LinkState.LOST)],
)
def test_next_link_state(was: LinkState, ok: bool, now: LinkState) -> None:
    """Waiting until the first good link; lost only after it was ok."""
    assert next_link_state(was, ok) is now


def test_each_sample_once_and_repeats_while_lost() -> None:
    """A new LOCAL_POSITION_NED is published once; while lost the last one repeats every 1 s."""
    s = TelemetryState()
    s, due = telemetry_step(s, hb(0), None, None, 0, TIMEOUT_MS)
    assert not due and s.link is LinkState.WAITING
    script = [  # (now, sample time, due, link)
        (1000, 1000, True, LinkState.OK),
        (1020, 1000, False, LinkState.OK),  # nothing new
        (1040, 1040, True, LinkState.OK),
        (4041, 1040, True, LinkState.LOST),  # lost: repeated at once (last repeat at 0)
        (4500, 1040, False, LinkState.LOST),
        (5040, 1040, False, LinkState.LOST),
        (5041, 1040, True, LinkState.LOST),  # a second after the last repeat
    ]
    for now_ms, sample_ms, want_due, link in script:
        s, due = telemetry_step(s, hb(1000), lp(sample_ms), att(sample_ms), now_ms * MS,
                                TIMEOUT_MS)
        assert (due, s.link) == (want_due, link), now_ms
        assert s.link_ok is (link is LinkState.OK)


def test_a_step_with_nothing_new_keeps_the_state() -> None:
    """The link unchanged and no new sample: the same state object (no copy per tick)."""
    s, _ = telemetry_step(TelemetryState(), hb(1000), lp(1000), att(1000), 1000 * MS, TIMEOUT_MS)
    again, due = telemetry_step(s, hb(1000), lp(1000), att(1000), 1020 * MS, TIMEOUT_MS)
    assert again is s and not due


def test_vehicle_state_frames() -> None:
    """World NWU velocity turned into the body frame by the yaw; mode and arming from HEARTBEAT."""
    msg = vehicle_state(lp(5), att(5), hb(4), link_ok=True, source="v1/velocity_executor", seq=9)
    assert msg.stamp_ns == 5 * MS and msg.seq == 9
    assert list(msg.position_world_m) == [1.0, 2.0, 3.0]
    assert msg.velocity_body_m_s == pytest.approx([0.5, 0.0, 0.0], abs=1e-12)  # facing west
    assert list(msg.attitude_rpy_rad) == pytest.approx([0.01, 0.02, math.pi / 2])
    assert (msg.mode, msg.armed, msg.link_ok, msg.yaw_rate_rad_s) == ("GUIDED", True, True, 0.3)
    unknown = vehicle_state(lp(5), att(5), hb(4, mode=None), link_ok=False, source="v/x", seq=0)
    assert unknown.mode == "custom:4" and not unknown.link_ok
    nothing = vehicle_state(lp(5), att(5), None, link_ok=False, source="v/x", seq=0)
    assert nothing.mode == "" and not nothing.armed
