"""`dkb sweep` end to end: a two-flight sweep at a short duration writes its results, and
Ctrl-C ends the flight in progress, keeps the results so far and leaves no process behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tests.conftest import TIMEOUT_S

pytestmark = pytest.mark.integration

DURATION_S = 3.0  # each flight's: start-up is most of it
# a flight's start-up, its seconds and its stop, twice, on a busy machine
SWEEP_TIMEOUT_S = 240.0


def _sweep(out: Path, *argv: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "sweep", "--scenario", "A", "--guard", "on",
         "--compensation", "on", "--duration", f"{DURATION_S:g}", "--out", str(out), *argv],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _processes_naming(text: str) -> list[str]:
    """The live processes whose command line holds `text`: pid and command line."""
    found = []
    for pid in (p for p in os.listdir("/proc") if p.isdigit()):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if text.encode() in cmdline:
            words = cmdline.decode(errors="replace").split("\0")
            found.append(f"{pid}: {' '.join(words)}")
    return found


def test_a_two_flight_sweep_writes_its_results(tmp_path: Path) -> None:
    """Delays 0 and 100 ms: exit 0, two rows with settings and figures in results.json (also
    printed with --json), a two-row table and the figure; the delay reached the link."""
    out = tmp_path / "sweep"
    proc = _sweep(out, "--delays-ms", "0,100", "--json")
    try:
        stdout, stderr = proc.communicate(timeout=SWEEP_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    rows = json.loads((out / "results.json").read_text())
    assert json.loads(stdout) == rows
    assert [(r["index"], r["delay_ms"], r["guard"], r["compensation"]) for r in rows] == [
        (1, 0.0, True, True), (2, 100.0, True, True)]
    for r in rows:
        assert r["exit_code"] == 0 and r["collisions"] == 0
        assert isinstance(r["min_clearance_m"], float) and r["d_sf_m"] == 0.6
        assert isinstance(r["holds"], int) and r["setpoint_max_jump_m_s_per_20ms"] is not None
    assert "[2/2] 0 collisions" in stderr
    rep = json.loads(Path(rows[1]["report"]).read_text())
    assert rep["link"]["one_way_ms"]["tcp"]["uplink"]["min"] >= 100.0
    assert len((out / "results.md").read_text().splitlines()) == 4
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not _processes_naming(str(tmp_path))


def test_ctrl_c_ends_the_flight_and_keeps_the_results(tmp_path: Path) -> None:
    """SIGINT during the first of two flights: exit 130, one interrupted row in results.json,
    the second flight never started, and no process of the sweep left."""
    out = tmp_path / "sweep"
    proc = _sweep(out, "--delays-ms", "0,100")
    started = threading.Event()

    def read_progress() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("[1/2] ideal"):
                started.set()

    reader = threading.Thread(target=read_progress, daemon=True)
    reader.start()
    try:
        assert started.wait(TIMEOUT_S), "the first flight did not start"
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=SWEEP_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=TIMEOUT_S)
    assert proc.returncode == 130
    rows = json.loads((out / "results.json").read_text())
    assert [(r["index"], r["interrupted"]) for r in rows] == [(1, True)]
    assert not list((out / "flights").glob("002-*"))
    assert not _processes_naming(str(tmp_path))
