"""Start dkb services as separate processes on this host and end them all (sim and tests).

Each service runs as `python -m services.cli run <service> --config FILE` with its config
written as TOML into a work directory and its stderr logged next to it. Children get
PR_SET_PDEATHSIG on Linux, so they end with their parent even if it is killed outright.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import tomli_w
import zenoh

from dkb_common.wire.topology import SVC, key, key_pattern
from services.common.clock import MONOTONIC, Clock
from services.common.lifecycle import Worker

log = logging.getLogger("dkb.launch")

_PR_SET_PDEATHSIG = 1


def free_port(kind: str = "tcp", host: str = "127.0.0.1") -> int:
    """A port the OS reports free on `host` (bound and released; fine for loopback tests)."""
    stype = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, stype) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def free_ports(kinds: Mapping[str, str], host: str = "127.0.0.1") -> dict[str, int]:
    """A distinct free port per name (kind "tcp" or "udp"), every socket held until all are
    chosen: a port released too soon can come back from the next bind."""
    socks: list[socket.socket] = []
    ports: dict[str, int] = {}
    try:
        for name, kind in kinds.items():
            s = socket.socket(socket.AF_INET,
                              socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM)
            socks.append(s)
            s.bind((host, 0))
            ports[name] = s.getsockname()[1]
    finally:
        for s in socks:
            s.close()
    return ports


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


@dataclass
class ServiceProcess:
    """One running service; `exit_ns` (launcher clock) and `exit_code` once it has ended."""

    name: str
    service: str
    popen: subprocess.Popen[bytes]
    config_path: Path
    log_path: Path
    started_ns: int
    exit_ns: int | None = None
    exit_code: int | None = None
    stopped: bool = False  # the launcher ended it (stop, stop_all), so it was not lost

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def lost(self) -> bool:
        """It ended without the launcher ending it (a crash, or a kill from outside)."""
        return self.exit_ns is not None and not self.stopped

    def log_tail(self, lines: int = 20) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class Launcher:
    """Starts services as processes and guarantees they are all ended on exit.

    A `Worker` per process waits for it to end and notes when (on `clock`) and how.
    """

    def __init__(self, workdir: Path, *, python: str = sys.executable,
                 clock: Clock = MONOTONIC) -> None:
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.python = python
        self.clock = clock
        self.procs: dict[str, ServiceProcess] = {}
        self._waiters: list[Worker] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()

    def write_config(self, name: str, config: Mapping[str, Any]) -> Path:
        path = self.workdir / f"{name}.toml"
        path.write_bytes(tomli_w.dumps(dict(config)).encode())
        return path

    def start(
        self,
        service: str,
        config: Mapping[str, Any],
        *,
        name: str | None = None,
        extra_args: Iterable[str] = (),
        prefix: Sequence[str] = (),
    ) -> ServiceProcess:
        """Start `dkb run service` with `config`; `name` (default: service) names its files.

        `prefix` runs it under a command that execs it, e.g. `NetnsPair.prefix(side)`
        (`ip netns exec NS`): the pid stays the service's, so PR_SET_PDEATHSIG, stop and kill
        reach the service itself. A prefix that forks instead would break all three.
        """
        name = name or service
        cfg_path = self.write_config(name, config)
        log_path = self.workdir / f"{name}.log"
        cmd = [*prefix, self.python, "-m", "services.cli", "run", service,
               "--config", str(cfg_path), *extra_args]
        with log_path.open("wb") as log_fh:
            popen = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=log_fh,
                stderr=subprocess.STDOUT,
                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        proc = ServiceProcess(name, service, popen, cfg_path, log_path, self.clock.now_ns())
        waiter = Worker(f"wait:{name}", lambda: self._wait_exit(proc), self._stop)
        with self._lock:
            self.procs[name] = proc
            self._waiters.append(waiter)
        waiter.start()
        log.debug("started %s (pid %d)", name, popen.pid)
        return proc

    def _wait_exit(self, proc: ServiceProcess) -> None:
        code = proc.popen.wait()
        now = self.clock.now_ns()
        proc.exit_code = code
        proc.exit_ns = now  # last: `lost()` reads it first
        if not proc.stopped:
            log.info("%s exited with code %d", proc.name, code)

    def stop(self, name: str, *, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL after timeout_s; returns the exit code."""
        proc = self.procs.get(name)
        if proc is None or not proc.alive():
            return proc.popen.poll() if proc else None
        proc.stopped = True
        proc.popen.send_signal(signal.SIGTERM)
        try:
            return proc.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.1f s: killing it", name, timeout_s)
            proc.popen.kill()
            return proc.popen.wait(timeout=timeout_s)

    def kill(self, name: str) -> None:
        """SIGKILL at once (a crashed or powered-off host: the process counts as lost)."""
        proc = self.procs[name]
        if proc.alive():
            proc.popen.kill()
        proc.popen.wait(timeout=5.0)

    def stop_all(self, *, timeout_s: float = 5.0) -> dict[str, int | None]:
        """End every process: SIGTERM to all, wait, SIGKILL what is left."""
        with self._lock:
            procs = list(self.procs.values())
            waiters = list(self._waiters)
        for p in procs:
            if p.alive():
                p.stopped = True
                p.popen.send_signal(signal.SIGTERM)
        deadline = self.clock.now_ns() + int(timeout_s * 1e9)
        codes: dict[str, int | None] = {}
        for p in procs:
            try:
                remaining_s = max(0.0, (deadline - self.clock.now_ns()) / 1e9)
                codes[p.name] = p.popen.wait(timeout=remaining_s)
            except subprocess.TimeoutExpired:
                p.popen.kill()
                codes[p.name] = p.popen.wait(timeout=5.0)
        self._stop.set()
        for w in waiters:
            w.join()
        return codes

    def dead(self) -> list[ServiceProcess]:
        """Processes that exited (unexpectedly, if the caller did not stop them)."""
        return [p for p in self.procs.values() if not p.alive()]

    def lost(self) -> list[ServiceProcess]:
        """Processes that ended without the launcher ending them, in the order they ended."""
        with self._lock:
            procs = list(self.procs.values())
        lost = [p for p in procs if p.lost()]
        return sorted(lost, key=lambda p: p.exit_ns or 0)

    def __enter__(self) -> Launcher:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop_all()


def router_config(port: int, host: str = "127.0.0.1") -> zenoh.Config:
    """An in-process Zenoh router on loopback, multicast scouting off."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["tcp/{host}:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def wait_alive(
    session: zenoh.Session,
    fleet: str,
    vehicle: str,
    services: Iterable[str],
    *,
    timeout_s: float,
    check: Callable[[], None] | None = None,
    clock: Clock = MONOTONIC,
) -> None:
    """Block until every service's liveliness token is seen; `check` may raise to give up early."""
    wanted = {key(SVC, fleet, vehicle, service=s) for s in services}
    seen: set[str] = set()
    cond = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with cond:
                seen.add(str(sample.key_expr))
                cond.notify_all()

    sub = session.liveliness().declare_subscriber(
        key_pattern(SVC, fleet, vehicle, service="*"), on_token, history=True
    )
    deadline = clock.now_ns() + int(timeout_s * 1e9)
    try:
        with cond:
            while not wanted <= seen:
                if check is not None:
                    check()
                remaining = (deadline - clock.now_ns()) / 1e9
                if remaining <= 0:
                    missing = ", ".join(sorted(wanted - seen))
                    raise TimeoutError(f"services not alive after {timeout_s} s: {missing}")
                cond.wait(timeout=min(remaining, 0.2))
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
