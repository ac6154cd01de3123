"""Parameters of the dynamic kinesthetic boundary (paper eq. 5-7)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

Mode = Literal["strict", "paper"]
Unobserved = Literal["blocked", "capped", "free"]

MODES: tuple[str, ...] = ("strict", "paper")
UNOBSERVED_POLICIES: tuple[str, ...] = ("blocked", "capped", "free")


def _positive(name: str, value: float) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise ValueError(f"DKBParams.{name}: expected a number, got {type(value).__name__}")
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"DKBParams.{name}: must be finite and > 0, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class DKBParams:
    """DKB parameters; every length in metres, speed in m/s.

    k1: force -> velocity set point scale (eq. 2), (m/s)/N.
    k2: vehicle velocity -> joystick position scale (eq. 2), m/(m/s).
    v_max: maximum speed (eq. 5).
    d_sf: safety distance, includes the vehicle radius (eq. 5).
    d_th: threshold distance: the boundary acts within d_sf + d_th (eq. 5).
    mode: "paper" = eq. 5-7 verbatim; "strict" = projection onto the admissible set C.
    unobserved: what bearings no sensor observes allow. "blocked" (default): no motion into
        them; "capped": at most `unobserved_speed_m_s` into them; "free": treated as clear.
    unobserved_speed_m_s: speed allowed into unobserved bearings under "capped".
    unobserved_margin_rad: the horizontal part of a velocity passes in full only deeper than
        this inside the observed azimuths; towards the edge of an unobserved sector it blends
        linearly into the policy's limit (docs/boundary.md, "Unobserved bearings").
    unobserved_up_m_s: climb speed allowed when nothing observes straight up; None: the
        policy's limit, as every other unobserved direction.
    minima_window_rad: angular radius within which a ray must be the nearest return to give a
        constraint in strict mode (one constraint per locally nearest obstacle point).
    """

    k1: float
    k2: float
    v_max: float
    d_sf: float
    d_th: float
    mode: Mode = "strict"
    unobserved: Unobserved = "blocked"
    unobserved_speed_m_s: float = 0.1
    minima_window_rad: float = math.radians(10.0)
    unobserved_margin_rad: float = math.radians(10.0)
    unobserved_up_m_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "v_max", "d_sf", "d_th", "minima_window_rad",
                     "unobserved_margin_rad"):
            _positive(name, getattr(self, name))
        if self.mode not in MODES:
            raise ValueError(f"DKBParams.mode: expected one of {MODES}, got {self.mode!r}")
        if self.unobserved not in UNOBSERVED_POLICIES:
            raise ValueError(
                f"DKBParams.unobserved: expected one of {UNOBSERVED_POLICIES}, "
                f"got {self.unobserved!r}"
            )
        s = self.unobserved_speed_m_s
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or s < 0:
            raise ValueError(f"DKBParams.unobserved_speed_m_s: must be finite and >= 0, got {s!r}")
        if s > self.v_max:
            raise ValueError(
                f"DKBParams.unobserved_speed_m_s: {s!r} exceeds v_max {self.v_max!r}"
            )
        if self.unobserved_margin_rad > math.pi / 2:
            raise ValueError(
                "DKBParams.unobserved_margin_rad: must be <= pi/2, "
                f"got {self.unobserved_margin_rad!r}"
            )
        up = self.unobserved_up_m_s
        if up is not None:
            if isinstance(up, bool) or not isinstance(up, (int, float)) or not math.isfinite(up):
                raise ValueError(
                    f"DKBParams.unobserved_up_m_s: expected None or a number, got {up!r}"
                )
            if not 0.0 <= up <= self.v_max:
                raise ValueError(
                    f"DKBParams.unobserved_up_m_s: must be in [0, v_max {self.v_max!r}], got {up!r}"
                )
        if self.minima_window_rad > math.pi:
            raise ValueError(
                f"DKBParams.minima_window_rad: must be <= pi, got {self.minima_window_rad!r}"
            )

    @property
    def binding_range_m(self) -> float:
        """Returns with lambda below this can bind; the others are implied by |v| <= v_max."""
        return self.d_sf + self.d_th

    @cached_property
    def unobserved_limit_m_s(self) -> float:
        """Speed allowed into an unobserved bearing under the configured policy."""
        if self.unobserved == "blocked":
            return 0.0
        if self.unobserved == "capped":
            return self.unobserved_speed_m_s
        return math.inf

    @cached_property
    def unobserved_up_limit_m_s(self) -> float:
        """Climb speed allowed when nothing observes straight up."""
        if self.unobserved_up_m_s is None:
            return self.unobserved_limit_m_s
        return float(self.unobserved_up_m_s)

    def speed_limit(self, lambda_m: float) -> float:
        """beta / k2 of eq. 5: the speed allowed towards a return at range lambda_m."""
        return min(self.v_max * (lambda_m - self.d_sf) / self.d_th, self.v_max)
