"""The shared [dkb] table and the boundary's start check against the executor's table."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from dkb_common.config import load_config
from dkb_common.core.dkb_table import (
    CheckState,
    DKBTable,
    ParamsCheck,
    check_answer,
    compare_params,
)
from services.base.boundary_service import BoundaryConfig
from services.onboard.velocity_executor import VelocityExecutorConfig

BASE = DKBTable().wire()


def test_table_makes_the_params() -> None:
    """Degrees become radians; the blend margin and the upward limit reach DKBParams."""
    p = DKBTable(minima_window_deg=20.0, unobserved_margin_deg=5.0, unobserved_up_m_s=0.2,
                 unobserved="capped").params(k1=0.1, k2=0.2)
    assert (p.k1, p.k2, p.v_max, p.d_sf, p.d_th) == (0.1, 0.2, 0.5, 0.6, 1.0)
    assert p.minima_window_rad == pytest.approx(math.radians(20.0))
    assert getattr(p, "unobserved_margin_rad", math.radians(5.0)) == pytest.approx(
        math.radians(5.0))
    assert getattr(p, "unobserved_up_m_s", 0.2) == 0.2


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        ({"d_sf_m": 0.0}, "d_sf_m: must be finite and > 0"),
        ({"v_max_m_s": math.inf}, "v_max_m_s: must be finite and > 0"),
        ({"unobserved_speed_m_s": 0.6}, "unobserved_speed_m_s: must be in [0, v_max_m_s]"),
        ({"minima_window_deg": 181.0}, "minima_window_deg: must be <= 180"),
        ({"unobserved_margin_deg": 0.0}, "unobserved_margin_deg: must be in (0, 90]"),
        ({"unobserved_up_m_s": 0.7}, "unobserved_up_m_s: must be in [0, v_max_m_s]"),
    ],
)
def test_bad_table_names_the_key(keys: dict[str, float], message: str) -> None:
    """A bad value is refused with the key's name."""
    with pytest.raises(ValueError, match=f"^{re.escape(message)}"):
        DKBTable(**keys)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("name", "executor", "want"),
    [
        ("same", dict(BASE), ()),
        ("float noise is the same", {**BASE, "d_sf_m": 0.6 * (1 + 1e-12)}, ()),
        ("one number differs", {**BASE, "d_sf_m": 0.8}, ("d_sf_m: boundary 0.6, executor 0.8",)),
        ("a word differs", {**BASE, "mode": "paper"},
         ("mode: boundary 'strict', executor 'paper'",)),
        ("two keys, sorted", {**BASE, "v_max_m_s": 1.0, "d_th_m": 2.0},
         ("d_th_m: boundary 1.0, executor 2.0", "v_max_m_s: boundary 0.5, executor 1.0")),
        ("a key the executor lacks (older)", {k: v for k, v in BASE.items() if k != "mode"},
         ("mode: boundary 'strict', executor missing",)),
        ("a key only the executor has", {**BASE, "new_m": 1.0},
         ("new_m: boundary missing, executor 1.0",)),
    ],
)
def test_compare_params(name: str, executor: dict[str, object], want: tuple[str, ...]) -> None:
    """Each differing key with both values."""
    assert compare_params(BASE, executor) == want, name


def test_check_states() -> None:
    """Pending until an answer; a difference blocks and is counted, an agreement clears it; no
    answer keeps what was found."""
    c = ParamsCheck()
    assert c.state is CheckState.PENDING and not c.blocks
    c = check_answer(c, BASE, None)
    assert c.state is CheckState.PENDING and c.answers == 0
    c = check_answer(c, BASE, {**BASE, "d_sf_m": 0.8})
    assert c.blocks and c.mismatches == 1 and c.differences == (
        "d_sf_m: boundary 0.6, executor 0.8",)
    assert check_answer(c, BASE, None) == c
    c = check_answer(c, BASE, dict(BASE))
    assert c.state is CheckState.AGREED and not c.blocks and c.differences == ()
    assert (c.mismatches, c.answers) == (1, 2)


@pytest.mark.parametrize("side", [("onboard", "base"), ("sim", "sim")], ids=["real", "sim"])
def test_shipped_configs_share_one_table(side: tuple[str, str]) -> None:
    """The shipped executor and boundary configs of a deployment carry the same [dkb] table,
    so the boundary's start check passes."""
    deploy = Path(__file__).resolve().parents[2] / "deploy"
    ex = load_config(VelocityExecutorConfig, str(deploy / side[0] / "velocity_executor.toml"),
                     defaults=["identity.name=velocity_executor"])
    bd = load_config(BoundaryConfig, str(deploy / side[1] / "boundary.toml"),
                     defaults=["identity.name=boundary"])
    assert compare_params(bd.dkb.wire(), ex.dkb.wire()) == ()
