"""One rate meter: the rate of the last `window` events, from their stamps."""

from __future__ import annotations

from collections import deque


class RateMeter:
    """Events per second over the last `window` stamps (ns); 0.0 before two events.

    One thread marks (a loop, at up to 1 kHz: no lock, a deque append is atomic); any
    thread may read."""

    def __init__(self, window: int = 64) -> None:
        if window < 2:
            raise ValueError(f"window: must be >= 2, got {window}")
        self._stamps: deque[int] = deque(maxlen=window)
        self.count = 0

    def mark(self, t_ns: int) -> None:
        self._stamps.append(t_ns)
        self.count += 1

    def hz(self) -> float:
        stamps = tuple(self._stamps)  # one C call: a concurrent mark cannot tear it
        if len(stamps) < 2:
            return 0.0
        first, last = stamps[0], stamps[-1]
        return 0.0 if last <= first else (len(stamps) - 1) * 1e9 / (last - first)
