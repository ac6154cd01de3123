"""One lifecycle for every link, device and simulator server, and one worker-thread helper.

`Link` is the protocol (open, close, is_open, context manager). `LinkBase` implements it for a
class that opens its resources in `_open()`, closes them in `_close()` and runs its threads as
`Worker`s made with `self.worker(name, fn)`: close sets the stop event, closes the resources
(which unblocks reads) and joins the workers with a timeout.
"""

from __future__ import annotations

import cProfile
import logging
import os
import re
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Protocol, Self

log = logging.getLogger("dkb.lifecycle")

JOIN_TIMEOUT_S = 2.0
# env: a directory each Worker thread writes a cProfile of its own CPU time to when it ends,
# as <pid>.<worker name>.prof (thread CPU time, so a sleep costs nothing; docs/benchmarks.md)
PROFILE_DIR_ENV = "DKB_PROFILE_DIR"


class Link(Protocol):
    """Anything opened and closed: a MAVLink link, a laser client, a haptic device, a server."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    @property
    def is_open(self) -> bool: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class Worker:
    """One daemon thread running `fn()` until it returns; `stop` is the event it watches."""

    def __init__(self, name: str, fn: Callable[[], None], stop: threading.Event) -> None:
        self.name = name
        self.stop_event = stop
        self._fn = fn
        self._thread: threading.Thread | None = None

    def _main(self) -> None:
        try:
            profile_dir = os.environ.get(PROFILE_DIR_ENV)
            if profile_dir:
                self._profiled(profile_dir)
            else:
                self._fn()
        except Exception:
            if not self.stop_event.is_set():
                log.exception("worker %s failed", self.name)

    def _profiled(self, profile_dir: str) -> None:
        prof = cProfile.Profile(time.thread_time_ns, 1e-9)
        prof.enable()
        try:
            self._fn()
        finally:
            prof.disable()
            safe = re.sub(r"[^A-Za-z0-9_.-]", "_", self.name)
            try:
                prof.dump_stats(os.path.join(profile_dir, f"{os.getpid()}.{safe}.prof"))
            except OSError as e:
                log.warning("worker %s: cannot write its profile: %s", self.name, e)

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError(f"worker {self.name}: already started")
        self._thread = threading.Thread(target=self._main, name=self.name, daemon=True)
        self._thread.start()

    def is_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout_s: float = JOIN_TIMEOUT_S) -> bool:
        """Wait for the thread; True if it ended (or never started)."""
        th = self._thread
        if th is None or th is threading.current_thread():
            return True
        th.join(timeout=timeout_s)
        if th.is_alive():
            log.warning("worker %s did not stop within %.1f s", self.name, timeout_s)
            return False
        return True

    def stop(self, timeout_s: float = JOIN_TIMEOUT_S) -> bool:
        self.stop_event.set()
        return self.join(timeout_s)


class LinkBase:
    """`Link` for classes that define `_open()` and `_close()` and run `Worker`s."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._workers: list[Worker] = []
        self._open_flag = False
        self._life_lock = threading.Lock()

    # -- for subclasses

    def _open(self) -> None:
        """Acquire the resources (sockets, ports); may add workers with `self.worker`."""

    def _close(self) -> None:
        """Release the resources; called after the stop event is set, before the joins."""

    def worker(self, name: str, fn: Callable[[], None]) -> Worker:
        """A worker watching this link's stop event, started by `open()`."""
        w = Worker(name, fn, self._stop)
        self._workers.append(w)
        return w

    @property
    def stopping(self) -> threading.Event:
        return self._stop

    # -- the protocol

    @property
    def is_open(self) -> bool:
        return self._open_flag

    def open(self) -> None:
        with self._life_lock:
            if self._open_flag:
                return
            self._stop.clear()
            self._workers = []
            self._open()
            self._open_flag = True
            for w in self._workers:
                w.start()

    def close(self) -> None:
        with self._life_lock:
            if not self._open_flag:
                return
            self._open_flag = False
            self._stop.set()
            try:
                self._close()
            finally:
                for w in self._workers:
                    w.join()
                self._workers = []

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
