"""The force -> MAVLink bench's definition of the set point that carries a force step."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

import pytest

MS = 1_000_000


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    try:
        return importlib.import_module("bench_latency")
    finally:
        sys.path.pop(0)


# (t ms, vx): a rise ramped by the executor, then a fall that goes out whole
SERIES = [(0, 0.0), (20, 0.0), (41, 0.00005), (60, 0.04), (80, 0.08), (100, 0.08),
          (103, 0.0), (120, 0.0)]


@pytest.mark.parametrize(
    ("t0_ms", "target", "want"),
    [
        (30, 0.2, 3),  # 41 ms moved by 5e-5 only: not yet; 60 ms carries the first ramp step
        (21, 0.2, 3),
        (90, 0.0, 6),  # the fall from 0.08: the first lower value
        (104, 0.2, None),  # nothing after it moves
        (-50, 0.2, None),  # the first move comes after the window (70 ms > 60 ms)
    ],
)
def test_first_carrying(bench: ModuleType, t0_ms: int, target: float, want: int | None) -> None:
    """The first set point at or after the step that moved from the value before it towards
    the new target by more than 1e-4 m/s, within the window."""
    series = [(t * MS, vx) for t, vx in SERIES]
    assert bench.first_carrying(series, t0_ms * MS, target, 60 * MS) == want
