"""Argument checks shared by the dkb subcommands: durations and output directories."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import pytest

from services.argtypes import finite_float, number_list, out_dir_problem, seconds_up_to
from services.cli import main


def test_seconds_up_to() -> None:
    """A time in (0, max] passes; above the range or not positive is an error with the range."""
    parse = seconds_up_to(3600.0)
    assert parse("3600") == 3600.0
    with pytest.raises(argparse.ArgumentTypeError, match=r"must be in \(0, 3600\] s"):
        parse("5000")
    with pytest.raises(argparse.ArgumentTypeError, match="> 0"):
        parse("0")


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "abc", ""])
def test_finite_float_refuses(text: str) -> None:
    """A non-finite or non-numeric value is a usage error naming it."""
    with pytest.raises(argparse.ArgumentTypeError, match=repr(text).replace("'", "'")):
        finite_float(text)


def test_finite_float_passes_negatives() -> None:
    """Any finite number passes, negative ones too (a clock behind)."""
    assert finite_float("-1000") == -1000.0


def test_out_dir_problem(tmp_path: Path) -> None:
    """A new nested directory is made; a file, or a path under one, is named as the reason."""
    assert out_dir_problem(tmp_path / "a" / "b") is None
    assert (tmp_path / "a" / "b").is_dir()
    assert out_dir_problem(tmp_path) is None  # already there, writable
    (tmp_path / "afile").write_text("")
    assert out_dir_problem(tmp_path / "afile") == "exists and is not a directory"
    assert out_dir_problem(tmp_path / "afile" / "sub") == (
        "cannot create the directory: Not a directory"
    )


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc is Linux's")
def test_out_dir_problem_on_proc() -> None:
    """/proc/nope cannot be made and /proc cannot be written, whoever runs the test."""
    assert out_dir_problem(Path("/proc/nope")) == (
        "cannot create the directory: No such file or directory"
    )
    problem = out_dir_problem(Path("/proc"))
    assert problem is not None and problem.startswith("cannot write in the directory: ")


@pytest.mark.parametrize(
    ("where", "reason"),
    [("afile", "exists and is not a directory"),
     ("afile/sub", "cannot create the directory: Not a directory")],
)
@pytest.mark.parametrize("command", [["sim"], ["paper", "--d-th", "1.0"]])
def test_an_unusable_out_dir_is_refused_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: list[str], where: str,
    reason: str,
) -> None:
    """`dkb sim` / `dkb paper` --out on a regular file: one line naming the flag and why,
    exit 2, nothing started or printed on stdout."""
    (tmp_path / "afile").write_text("")
    out = tmp_path / where
    assert main([*command, "--out", str(out)]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert cap.err == f"dkb {command[0]}: --out {out}: {reason}\n"


@pytest.mark.parametrize(("kind", "text", "result", "error"), [
    (int, "1,2,4", [1, 2, 4], None),
    (int, "0", None, "each must be in [1, 16], got '0'"),
    (int, "1,x", None, "expected integers separated by commas, got '1,x'"),
    (float, "1000,250", [1000.0, 250.0], None),
    (float, "50", None, "each must be in [100, 10000] Hz, got '50'"),
    (float, "nan", None, "each must be in [100, 10000] Hz, got 'nan'"),
    (float, "", None, "expected numbers separated by commas, got ''"),
])
def test_number_list(kind: type[int] | type[float], text: str, result: list[float] | None,
                     error: str | None) -> None:
    """Numbers separated by commas, each in range; an error names the value."""
    lo, hi, unit = (1, 16, "") if kind is int else (100.0, 10_000.0, "Hz")
    parse = number_list(kind, lo, hi, unit)
    if error is None:
        assert parse(text) == result
    else:
        with pytest.raises(argparse.ArgumentTypeError, match=re.escape(error)):
            parse(text)
