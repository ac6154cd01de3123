"""argparse value types and argument checks shared by the dkb subcommands."""

from __future__ import annotations

import argparse
import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def positive_float(text: str) -> float:
    """A finite number > 0, or a usage error naming the value."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be finite and > 0, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """A finite number, or a usage error naming the value."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def seconds_up_to(max_s: float) -> Callable[[str], float]:
    """A type for a time in seconds in (0, max_s]; argparse names the flag in its error."""

    def parse(text: str) -> float:
        value = positive_float(text)
        if value > max_s:
            raise argparse.ArgumentTypeError(f"must be in (0, {max_s:g}] s, got {text!r}")
        return value

    return parse


def number_list(kind: type[int] | type[float], lo: float, hi: float, unit: str = ""
                ) -> Callable[[str], list[Any]]:
    """A type for numbers separated by commas (`kind` int or float), each in [lo, hi]."""
    what = "integers" if kind is int else "numbers"
    span = f"[{lo:g}, {hi:g}]{' ' + unit if unit else ''}"

    def parse(text: str) -> list[Any]:
        try:
            values = [kind(x) for x in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {what} separated by commas, got {text!r}") from None
        if not all(lo <= v <= hi for v in values):  # a nan fails too
            raise argparse.ArgumentTypeError(f"each must be in {span}, got {text!r}")
        return values

    return parse


def out_dir_problem(path: Path) -> str | None:
    """Create the output directory `path` if need be and write a file in it: why it cannot
    be used, or None if it can."""
    if path.exists() and not path.is_dir():
        return "exists and is not a directory"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create the directory: {exc.strerror or exc}"
    try:
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        return f"cannot write in the directory: {exc.strerror or exc}"
    return None
