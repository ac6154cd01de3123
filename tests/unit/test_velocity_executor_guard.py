"""The executor's onboard guard in one process: scans in, the set points the autopilot gets,
the guard's counters and the `dkb_params` answer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dkb_common.core.dkb_table import DKBTable, compare_params
from dkb_common.core.field import DEFAULT_COVERAGE_RAD
from dkb_common.wire.messages import DKBParamsReply, RangeScan, decode, encode
from tests.unit.test_velocity_executor import MS, STEP_MS, Rig, engaged_rig, rigs  # noqa: F401

ANGLES = np.radians(np.arange(-135.0, 135.25, 0.25))


def wall_scan(rig: Rig, distance_m: float, *, seq: int = 0) -> RangeScan:
    """A 270-degree laser scan, stamped now, of a flat wall `distance_m` ahead."""
    c = np.cos(ANGLES)
    ranges = np.where(c > 1e-3, distance_m / np.maximum(c, 1e-3), np.inf)
    return RangeScan(
        source="v1/sensor_publisher", seq=seq, stamp_ns=rig.now_ns(), sensor_id="laser",
        angle_min_rad=float(ANGLES[0]), angle_increment_rad=math.radians(0.25),
        ranges_m=np.minimum(ranges, 30.0).astype(np.float32), range_max_m=29.0,
        coverage_rad=DEFAULT_COVERAGE_RAD, mount_offset_m=np.zeros(3),
        mount_rotation=np.eye(3),
    )


def fly(rig: Rig, v: tuple[float, float, float], steps: int, wall_m: float | None) -> None:
    """`steps` stream periods with a fresh set point (and a fresh scan, if wall_m) each."""
    for i in range(steps):
        if wall_m is not None:
            rig.ex.on_scan(wall_scan(rig, wall_m, seq=i), "dkb/t/v1/scan/laser")
        rig.send(v)
        rig.run(STEP_MS)


def test_guard_cuts_to_the_admissible_speed(rigs: list[Rig]) -> None:  # noqa: F811
    """A wall 0.7 m ahead (d_sf 0.6, d_th 1.0, v_max 0.5): 0.5 m/s forward goes out as at most
    b = 0.05 m/s; the cuts are counted with their size."""
    rig = engaged_rig(rigs, guard=True, max_accel_m_s2=0.0)
    n = len(rig.link.sent)
    fly(rig, (0.5, 0.0, 0.0), 10, wall_m=0.7)
    out = [v for _, v, _ in rig.link.sent[n:]]
    assert out and max(v[0] for v in out) <= 0.05 + 1e-6
    assert out[-1][0] == pytest.approx(0.05, abs=1e-4)
    st = rig.ex.stats()
    assert st.guard and st.guard_cuts >= 10 and st.guard_blocked == 0
    assert st.guard_cut_max_m_s == pytest.approx(0.45, abs=1e-4)
    assert st.guard_cut_mean_m_s == pytest.approx(0.45, abs=1e-4)
    assert st.guard_scan_age_ms is not None and st.guard_scan_age_ms <= STEP_MS


def test_guard_off_sends_the_set_point(rigs: list[Rig]) -> None:  # noqa: F811
    """guard = false: the same flight sends 0.5 m/s and counts nothing."""
    rig = engaged_rig(rigs, guard=False, max_accel_m_s2=0.0)
    fly(rig, (0.5, 0.0, 0.0), 5, wall_m=0.7)
    assert rig.link.sent[-1][1][0] == pytest.approx(0.5)
    st = rig.ex.stats()
    assert not st.guard and st.guard_cuts == 0 and st.guard_scan_age_ms is None


def test_no_fresh_scan_blocks(rigs: list[Rig]) -> None:  # noqa: F811
    """Without any scan, and again once the last scan is older than the scan topic's limit,
    the autopilot is told zero; each such output is counted as blocked."""
    rig = engaged_rig(rigs, guard=True, max_accel_m_s2=0.0)
    fly(rig, (0.3, 0.0, 0.0), 3, wall_m=None)
    assert all(v == (0.0, 0.0, 0.0) for _, v, _ in rig.link.sent[-3:])
    blocked = rig.ex.stats().guard_blocked
    assert blocked >= 3
    fly(rig, (0.3, 0.0, 0.0), 1, wall_m=5.0)
    assert rig.link.sent[-1][1][0] == pytest.approx(0.3)
    fly(rig, (0.3, 0.0, 0.0), 12, wall_m=None)  # 240 ms: the scan (200 ms limit) goes stale
    assert rig.link.sent[-1][1] == (0.0, 0.0, 0.0)
    st = rig.ex.stats()
    assert st.guard_blocked > blocked and st.guard_scan_age_ms is None


def test_own_rangefinder_feeds_the_guard(rigs: list[Rig]) -> None:  # noqa: F811
    """The rear sonar's DISTANCE_SENSOR goes straight into the guard: 0.7 m behind limits a
    backward set point; no laser at all, so only the sonar's cone is seen."""
    rig = engaged_rig(rigs, guard=True, max_accel_m_s2=0.0)
    for _ in range(3):
        rig.link.distance(0.7)
        rig.send((-0.5, 0.0, 0.0))
        rig.run(STEP_MS)
    assert rig.link.sent[-1][1][0] == pytest.approx(-0.05, abs=1e-3)
    assert rig.scans["sonar_back"].msgs  # still published for the boundary


def test_own_scans_back_from_zenoh_are_ignored(rigs: list[Rig]) -> None:  # noqa: F811
    """A scan of the executor's own source arriving on scan/* is not held twice."""
    rig = engaged_rig(rigs, guard=True)
    rig.link.distance(0.7)
    own = rig.scans["sonar_back"].msgs[-1]
    rig.ex.on_scan(own, "dkb/t/v1/scan/sonar_back")
    rig.ex.on_scan(wall_scan(rig, 1.0), "dkb/t/v1/scan/wrong")  # key and sensor_id differ
    assert rig.ex.stats().guard_scans_unusable == 1


def test_dkb_params_answer_is_the_table(rigs: list[Rig]) -> None:  # noqa: F811
    """`dkb_params` answers the executor's [dkb] table as it travels; it round-trips."""
    table = DKBTable(d_sf_m=0.8, d_th_m=1.5)
    rig = engaged_rig(rigs, dkb=table)
    answer = decode(encode(rig.ex.dkb_params(None)), DKBParamsReply)
    assert dict(answer.params) == table.wire()
    assert compare_params(DKBTable().wire(), answer.params) == (
        "d_sf_m: boundary 0.6, executor 0.8", "d_th_m: boundary 1.0, executor 1.5")
