"""What a flight over an emulated link reports of it: the holds (when the vehicle was held and
why), the link's outages on the flight's time axis, round trips and set-point ages as
percentiles. Pure: times in, figures out."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class Hold:
    """One hold: from `start_ns` to `end_ns` (None: still holding), why it began, and every
    reason seen while it lasted, in order."""

    start_ns: int
    end_ns: int | None
    reason: str
    reasons: tuple[str, ...]

    def as_report(self, source: str, *, t0_ns: int, t1_ns: int) -> dict[str, object]:
        """Seconds since t0 (a hold running at t0 starts at 0, one still running ends at t1),
        the reasons prefixed by `source`."""
        end = t1_ns if self.end_ns is None else self.end_ns
        return {"start_s": round(max(0, self.start_ns - t0_ns) / 1e9, 3),
                "end_s": round((end - t0_ns) / 1e9, 3),
                "reason": f"{source}: {self.reason}",
                "reasons": [f"{source}: {r}" for r in self.reasons]}


@dataclass(frozen=True, kw_only=True)
class HoldTimeline:
    """Holds of one source from its observations, each `(t_ns, reason)` with reason "" when
    it is not holding. Observations must come in time order; an equal reason extends a hold."""

    source: str
    holds: tuple[Hold, ...] = ()
    open_hold: Hold | None = None

    def observe(self, t_ns: int, reason: str) -> HoldTimeline:
        cur = self.open_hold
        if not reason:
            if cur is None:
                return self
            closed = Hold(start_ns=cur.start_ns, end_ns=t_ns, reason=cur.reason,
                          reasons=cur.reasons)
            return HoldTimeline(source=self.source, holds=(*self.holds, closed))
        if cur is None:
            return HoldTimeline(source=self.source, holds=self.holds,
                                open_hold=Hold(start_ns=t_ns, end_ns=None, reason=reason,
                                               reasons=(reason,)))
        if reason in cur.reasons:
            return self
        return HoldTimeline(source=self.source, holds=self.holds,
                            open_hold=Hold(start_ns=cur.start_ns, end_ns=None,
                                           reason=cur.reason, reasons=(*cur.reasons, reason)))

    def all(self) -> tuple[Hold, ...]:
        return self.holds if self.open_hold is None else (*self.holds, self.open_hold)


def holds_report(timelines: Iterable[HoldTimeline], *, t0_ns: int,
                 t1_ns: int) -> list[dict[str, object]]:
    """Every hold of every source, as `{start_s, end_s, reason, reasons}` on the flight's time
    (seconds since t0), the reason prefixed by its source, sorted by start."""
    out: list[tuple[int, dict[str, object]]] = []
    for tl in timelines:
        for h in tl.all():
            if h.end_ns is not None and h.end_ns <= t0_ns:
                continue  # ended before the flight began (no service was up yet)
            out.append((h.start_ns, h.as_report(tl.source, t0_ns=t0_ns, t1_ns=t1_ns)))
    return [e for _, e in sorted(out, key=lambda x: x[0])]


def merged_spans(spans: Iterable[tuple[float, float]]) -> list[tuple[float, float]]:
    """The spans in order, overlapping ones merged into one."""
    out: list[tuple[float, float]] = []
    for a, b in sorted(spans):
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def union_s(spans: Iterable[tuple[float, float]]) -> float:
    """Seconds covered by at least one of the spans (overlaps counted once)."""
    return sum(b - a for a, b in merged_spans(spans))


def outages_in_flight(spans_s: Sequence[tuple[float, float]], *, epoch_ns: int, t0_ns: int,
                      t1_ns: int) -> list[tuple[float, float]]:
    """The link's outage spans (seconds from the link's `epoch_ns`) that overlap the flight,
    clipped to it, as (start_s, end_s) since t0."""
    end_s = (t1_ns - t0_ns) / 1e9
    shift_s = (epoch_ns - t0_ns) / 1e9
    out = []
    for a, b in spans_s:
        s, e = max(0.0, a + shift_s), min(end_s, b + shift_s)
        if e > s:
            out.append((round(s, 3), round(e, 3)))
    return out


@dataclass(frozen=True, kw_only=True)
class Percentiles:
    """p50, p99 and max of a sample in ms; None each when there is no sample."""

    n: int
    p50_ms: float | None = None
    p99_ms: float | None = None
    max_ms: float | None = None

    @staticmethod
    def of_ns(values_ns: Sequence[float]) -> Percentiles:
        v = np.asarray([x for x in values_ns if math.isfinite(x)], dtype=np.float64) / 1e6
        if v.size == 0:
            return Percentiles(n=0)
        return Percentiles(n=int(v.size), p50_ms=round(float(np.percentile(v, 50)), 2),
                           p99_ms=round(float(np.percentile(v, 99)), 2),
                           max_ms=round(float(v.max()), 2))

    def as_report(self) -> dict[str, float | int | None]:
        return {"n": self.n, "p50_ms": self.p50_ms, "p99_ms": self.p99_ms, "max_ms": self.max_ms}


def loss_pct(*, units_in: int, lost: int) -> float | None:
    """Lost units as a percentage of those offered (None when nothing was offered)."""
    return None if units_in <= 0 else round(100.0 * lost / units_in, 2)
