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

    def as_report(self, *, t0_ns: int, t1_ns: int) -> dict[str, object]:
        end = t1_ns if self.end_ns is None else self.end_ns
        return {"start_s": round((self.start_ns - t0_ns) / 1e9, 3),
                "end_s": round((end - t0_ns) / 1e9, 3),
                "reason": self.reason,
                "reasons": list(self.reasons)}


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
            entry = h.as_report(t0_ns=t0_ns, t1_ns=t1_ns)
            entry["start_s"] = max(0.0, float(entry["start_s"]))  # type: ignore[arg-type]
            entry["reason"] = f"{tl.source}: {h.reason}"
            entry["reasons"] = [f"{tl.source}: {r}" for r in h.reasons]
            out.append((h.start_ns, entry))
    return [e for _, e in sorted(out, key=lambda x: x[0])]


def union_s(spans: Iterable[tuple[float, float]]) -> float:
    """Seconds covered by at least one of the spans (overlaps counted once)."""
    total, end = 0.0, -math.inf
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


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
