"""The `[dkb]` table: the one set of DKB parameters (eq. 5-7) that the boundary service hands to
the joystick and the velocity executor's guard applies onboard, and the start check that the
two services of a vehicle hold the same table (`compare_params`, `ParamsCheck`).

Both configs carry the same `[dkb]` table; the executor serves its table on `dkb_params`
(`params_to_wire` in `Boundary.params`) and the boundary compares it with its own at start and
whenever the executor comes back.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

from dkb_common.core.params import DKBParams
from dkb_common.wire.field_wire import params_to_wire


def _positive(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name}: expected a number, got {type(value).__name__}")
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name}: must be finite and > 0, got {value!r}")


_PARAM_NAMES = frozenset(f.name for f in dataclasses.fields(DKBParams))


@dataclass(frozen=True, kw_only=True)
class DKBTable:
    """The shared DKB parameters (eq. 5-7), as the `[dkb]` table of a config."""

    v_max_m_s: float = 0.5
    d_sf_m: float = 0.6
    d_th_m: float = 1.0
    mode: Literal["strict", "paper"] = "strict"
    unobserved: Literal["blocked", "capped", "free"] = "blocked"
    unobserved_speed_m_s: float = 0.1
    minima_window_deg: float = 10.0
    # the bearing margin over which the unobserved policy blends in at a sector's edge
    unobserved_margin_deg: float = 10.0
    # upward speed allowed where no sensor looks up; None: the unobserved policy's
    unobserved_up_m_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("v_max_m_s", "d_sf_m", "d_th_m", "minima_window_deg"):
            _positive(name, getattr(self, name))
        s = self.unobserved_speed_m_s
        if not (math.isfinite(s) and 0.0 <= s <= self.v_max_m_s):
            raise ValueError(f"unobserved_speed_m_s: must be in [0, v_max_m_s], got {s!r}")
        if self.minima_window_deg > 180.0:
            raise ValueError(
                f"minima_window_deg: must be <= 180, got {self.minima_window_deg!r}")
        m = self.unobserved_margin_deg
        if not (math.isfinite(m) and 0.0 < m <= 90.0):
            raise ValueError(f"unobserved_margin_deg: must be in (0, 90], got {m!r}")
        up = self.unobserved_up_m_s
        if up is not None and not (math.isfinite(up) and 0.0 <= up <= self.v_max_m_s):
            raise ValueError(f"unobserved_up_m_s: must be in [0, v_max_m_s], got {up!r}")
        self.params()  # the combination must make valid DKBParams

    def params(self, *, k1: float = 1.0, k2: float = 1.0) -> DKBParams:
        """The DKBParams of this table with the given k1, k2."""
        extra: dict[str, float | None] = {}
        # fields the core may not have (older params.py): passed only where it has them
        if "unobserved_margin_rad" in _PARAM_NAMES:
            extra["unobserved_margin_rad"] = math.radians(self.unobserved_margin_deg)
        if "unobserved_up_m_s" in _PARAM_NAMES:
            extra["unobserved_up_m_s"] = self.unobserved_up_m_s
        return DKBParams(
            k1=k1,
            k2=k2,
            v_max=self.v_max_m_s,
            d_sf=self.d_sf_m,
            d_th=self.d_th_m,
            mode=self.mode,
            unobserved=self.unobserved,
            unobserved_speed_m_s=self.unobserved_speed_m_s,
            minima_window_rad=math.radians(self.minima_window_deg),
            **extra,  # type: ignore[arg-type]
        )

    def wire(self) -> dict[str, float | str]:
        """The table as it travels (`params_to_wire`: Boundary.params, `dkb_params`)."""
        return params_to_wire(self.params())


# --------------------------------------------------------------------------- the start check


def _text(value: object) -> str:
    return "unset" if value is None else repr(value)


def compare_params(
    boundary: Mapping[str, object], executor: Mapping[str, object]
) -> tuple[str, ...]:
    """Each key whose value differs between the two wire tables, with both values.

    Numbers are compared to a relative 1e-9 (they travel as float64); a key only one side
    has differs too (its value on the other side is `missing`).
    """
    out: list[str] = []
    for key in sorted(set(boundary) | set(executor)):
        if key not in boundary or key not in executor:
            mine = _text(boundary[key]) if key in boundary else "missing"
            theirs = _text(executor[key]) if key in executor else "missing"
            out.append(f"{key}: boundary {mine}, executor {theirs}")
            continue
        a, b = boundary[key], executor[key]
        if _same(a, b):
            continue
        out.append(f"{key}: boundary {_text(a)}, executor {_text(b)}")
    return tuple(out)


def _same(a: object, b: object) -> bool:
    numbers = (int, float)
    if (isinstance(a, numbers) and isinstance(b, numbers)
            and not isinstance(a, bool) and not isinstance(b, bool)):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)
    return type(a) is type(b) and a == b


class CheckState(StrEnum):
    """Where the start check of the two tables stands."""

    PENDING = "pending"  # the executor has not answered (not up yet, or an older vehicle)
    AGREED = "agreed"
    DIFFERENT = "different"  # no boundary is published until the tables agree


@dataclass(frozen=True, kw_only=True)
class ParamsCheck:
    """The check's state: what the last answer said, and how often the tables differed."""

    state: CheckState = CheckState.PENDING
    differences: tuple[str, ...] = ()  # of the last answer that differed
    mismatches: int = 0  # answers that differed
    answers: int = 0  # answers compared

    @property
    def blocks(self) -> bool:
        """True while no boundary may be published (the tables differ)."""
        return self.state is CheckState.DIFFERENT


def check_answer(
    check: ParamsCheck, boundary: Mapping[str, object], executor: Mapping[str, object] | None
) -> ParamsCheck:
    """The check after one query: `executor` None means no (valid) answer came.

    No answer keeps an agreement or a difference already found (the executor may be busy);
    before any answer the check stays pending.
    """
    if executor is None:
        return check
    diff = compare_params(boundary, executor)
    if diff:
        return dataclasses.replace(check, state=CheckState.DIFFERENT, differences=diff,
                                   mismatches=check.mismatches + 1, answers=check.answers + 1)
    return dataclasses.replace(check, state=CheckState.AGREED, differences=(),
                               answers=check.answers + 1)
