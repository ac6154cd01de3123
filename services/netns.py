"""Two hosts on one machine: a vehicle and a base network namespace joined by a veth pair.

`NetnsPair.create()` makes `dkb-<tag>-veh` and `dkb-<tag>-base`, brings `lo` up in each and
joins them with a veth pair (`dkb<tag>b` in the base namespace with 10.231.N.1/30,
`dkb<tag>v` in the vehicle namespace with 10.231.N.2/30; N the first 10.231.N.0/29 used
neither on the host nor by another live pair). `prefix(side)` is the argv prefix that runs a
command inside a side (`ip netns exec NAME`: it execs the command, so the pid, signals and the
PR_SET_PDEATHSIG of services/launch.py carry over). The root namespace reaches neither side,
unless `create(host_link=side)` adds a second veth from the root namespace (`dkb<tag>h`,
10.231.N.5/30) to that side (`dkb<tag>r`, 10.231.N.6/30), e.g. for the `dkb sim` process's
own session; nothing routes between the host link and the other side.

Order: end every process started inside (Launcher.stop_all) before `close()`; close() kills
whatever is still inside (SIGKILL), then deletes the veth and both namespaces. Use it as
`with NetnsPair.create() as pair, Launcher(dir) as launcher:` (exits run in reverse order).

Cleanup on every way out: close() on normal exit and exceptions (KeyboardInterrupt from
Ctrl-C too; `sigterm_as_exit()` turns SIGTERM into SystemExit). For a run killed outright
(SIGKILL), each pair has an owner file `/run/dkb/netns/<tag>.json` (pid, process start time,
boot id, address block), written before the namespaces exist; every creation first removes,
with what still runs inside, each pair whose owner is gone and each `dkb-<tag>-*` namespace
without an owner file. A live owner's pair is never touched. All under a lock on the run dir.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import re
import secrets
import select
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from ipaddress import IPv4Address, IPv4Interface, IPv4Network
from pathlib import Path
from types import FrameType, TracebackType
from typing import Literal

log = logging.getLogger("dkb.netns")

Side = Literal["vehicle", "base"]
SIDES: tuple[Side, ...] = ("vehicle", "base")

RUN_DIR = Path("/run/dkb/netns")  # owner files and the lock
SUBNET_POOL = IPv4Network("10.231.0.0/16")  # one /29 per pair at 10.231.N.0
IP_TIMEOUT_S = 10.0  # one `ip` command
KILL_WAIT_S = 5.0  # for a killed process inside a namespace to be gone

_TAG_RE = re.compile(r"^[0-9a-z]{1,10}$")  # "dkb" + tag + "v" fits IFNAMSIZ (15)
_NS_RE = re.compile(r"^dkb-([0-9a-z]{1,10})-(veh|base)$")
_NS_SUFFIX: dict[Side, str] = {"vehicle": "veh", "base": "base"}


class NetnsError(RuntimeError):
    """A namespace operation failed (the message names the command and what it said)."""


# -- pure parts ------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class PairNames:
    """The names of one pair: namespaces `dkb-<tag>-veh|base`, interfaces `dkb<tag>v|b`."""

    tag: str

    def __post_init__(self) -> None:
        if not _TAG_RE.match(self.tag):
            raise ValueError(f"netns tag {self.tag!r}: want 1-10 characters of [0-9a-z]")

    def namespace(self, side: Side) -> str:
        return f"dkb-{self.tag}-{_NS_SUFFIX[side]}"

    def interface(self, side: Side) -> str:
        return f"dkb{self.tag}{_NS_SUFFIX[side][0]}"

    def namespaces(self) -> tuple[str, str]:
        return self.namespace("vehicle"), self.namespace("base")

    @property
    def host_interface(self) -> str:
        """The root namespace's end of the optional host link."""
        return f"dkb{self.tag}h"

    @property
    def host_peer_interface(self) -> str:
        """The side's end of the optional host link."""
        return f"dkb{self.tag}r"


def tag_of_namespace(name: str) -> str | None:
    """The tag of a dkb pair's namespace name, None for any other name."""
    m = _NS_RE.match(name)
    return m.group(1) if m else None


def choose_block(used: Iterable[IPv4Network], pool: IPv4Network = SUBNET_POOL) -> IPv4Network:
    """The first /29 at `pool`'s x.y.N.0 (N = 0, 1, ...) that overlaps no network in `used`."""
    taken = list(used)
    step = 256 if pool.prefixlen <= 24 else 8
    start = int(pool.network_address)
    for off in range(0, pool.num_addresses, step):
        net = IPv4Network((start + off, 29))
        if not any(net.overlaps(u) for u in taken):
            return net
    raise NetnsError(f"no free /29 left in {pool} (all {pool.num_addresses // step} in use)")


@dataclass(frozen=True, kw_only=True)
class BlockAddresses:
    """A pair's addresses: the two sides on one /30, the optional host link on the next."""

    base: IPv4Interface  # .1/30
    vehicle: IPv4Interface  # .2/30
    host: IPv4Interface  # .5/30, the root namespace's end of the host link
    host_peer: IPv4Interface  # .6/30, the side's end of the host link

    def side(self, side: Side) -> IPv4Interface:
        return self.base if side == "base" else self.vehicle


def block_addresses(block: IPv4Network) -> BlockAddresses:
    """Split a /29 into the side-to-side /30 and the host link's /30."""
    if block.prefixlen != 29:
        raise ValueError(f"netns address block {block}: want a /29")
    a = int(block.network_address)
    return BlockAddresses(base=IPv4Interface((a + 1, 30)), vehicle=IPv4Interface((a + 2, 30)),
                          host=IPv4Interface((a + 5, 30)), host_peer=IPv4Interface((a + 6, 30)))


def parse_netns_list(text: str) -> list[str]:
    """Namespace names from `ip netns list` ("name" or "name (id: N)" per line)."""
    return [line.split()[0] for line in text.splitlines() if line.strip()]


def parse_ipv4_networks(text: str) -> list[IPv4Network]:
    """The networks of every `inet A.B.C.D/L` in `ip -o -4 addr` output."""
    return [IPv4Interface(m).network for m in re.findall(r"\binet (\d+\.\d+\.\d+\.\d+/\d+)", text)]


def parse_proc_start_ticks(stat: str, where: str) -> int:
    """Field 22 (starttime, clock ticks after boot) of a /proc/PID/stat line."""
    _, paren, rest = stat.rpartition(")")  # the command name may hold spaces and ')'
    fields = rest.split()
    if not paren or len(fields) < 20 or not fields[19].isdigit():
        raise ValueError(f"{where}: not a /proc/PID/stat line: {stat[:80]!r}")
    return int(fields[19])


@dataclass(frozen=True, kw_only=True)
class Owner:
    """The process that owns a pair: pid and start time (ticks after boot) of that boot."""

    pid: int
    start_ticks: int
    boot_id: str
    block: IPv4Network  # the pair's addresses


def format_owner(owner: Owner) -> str:
    return json.dumps({"pid": owner.pid, "start_ticks": owner.start_ticks,
                       "boot_id": owner.boot_id, "block": str(owner.block)}) + "\n"


def parse_owner(text: str, where: str) -> Owner:
    """An owner file's contents; ValueError naming `where` and the field when malformed."""
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{where}: want a JSON object, got {type(obj).__name__}")
    for name, least in (("pid", 1), ("start_ticks", 0)):
        v = obj.get(name)
        if not isinstance(v, int) or isinstance(v, bool) or v < least:
            raise ValueError(f"{where}: {name} must be an integer >= {least}, got {v!r}")
    boot_id = obj.get("boot_id")
    if not isinstance(boot_id, str) or not boot_id:
        raise ValueError(f"{where}: boot_id must be a non-empty string, got {boot_id!r}")
    try:
        block = IPv4Network(obj.get("block"))
    except (ValueError, TypeError):
        got = obj.get("block")
        raise ValueError(f"{where}: block must be an IPv4 network, got {got!r}") from None
    return Owner(pid=obj["pid"], start_ticks=obj["start_ticks"], boot_id=boot_id, block=block)


# -- the host --------------------------------------------------------------------------------


def _ip_path() -> str | None:
    return shutil.which("ip") or shutil.which("ip", path="/usr/sbin:/sbin:/usr/bin:/bin")


def _ip(*args: str) -> str:
    """Run `ip ARGS`; its stdout, or NetnsError with what it said."""
    exe = _ip_path()
    if exe is None:
        raise NetnsError("iproute2's `ip` not found on PATH")
    try:
        done = subprocess.run([exe, *args], capture_output=True, text=True,
                              timeout=IP_TIMEOUT_S, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise NetnsError(f"`ip {' '.join(args)}` did not finish in {IP_TIMEOUT_S} s") from None
    if done.returncode != 0:
        said = " ".join(done.stderr.split()) or f"exit code {done.returncode}"
        raise NetnsError(f"`ip {' '.join(args)}` failed: {said}")
    return done.stdout


def _try_ip(*args: str) -> bool:
    try:
        _ip(*args)
    except NetnsError as exc:
        log.debug("%s", exc)
        return False
    return True


def list_namespaces() -> list[str]:
    return parse_netns_list(_ip("netns", "list"))


def namespace_pids(namespace: str) -> list[int]:
    """Pids of the processes in `namespace` (none if it does not exist)."""
    try:
        out = _ip("netns", "pids", namespace)
    except NetnsError:
        return []
    return [int(w) for w in out.split() if w.isdigit()]


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or "unknown"
    except OSError:
        return "unknown"


def process_start_ticks(pid: int) -> int | None:
    """The start time of process `pid` (ticks after boot), None if there is none."""
    path = f"/proc/{pid}/stat"
    try:
        return parse_proc_start_ticks(Path(path).read_text(), path)
    except (OSError, ValueError):
        return None


def owner_alive(owner: Owner) -> bool:
    """The owner still runs: same boot, and its pid's process started when it did."""
    return owner.boot_id == _boot_id() and process_start_ticks(owner.pid) == owner.start_ticks


def _this_owner(block: IPv4Network) -> Owner:
    pid = os.getpid()
    ticks = process_start_ticks(pid)
    if ticks is None:
        raise NetnsError(f"cannot read /proc/{pid}/stat (no /proc?)")
    return Owner(pid=pid, start_ticks=ticks, boot_id=_boot_id(), block=block)


def _wait_gone(pid: int, timeout_s: float) -> bool:
    """Until process `pid` has exited (a zombie counts), at most `timeout_s`."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        readable, _, _ = select.select([fd], [], [], timeout_s)
        return bool(readable)
    finally:
        os.close(fd)


def _kill_inside(namespace: str) -> list[int]:
    """SIGKILL every process in `namespace` and wait until each is gone; the pids killed."""
    killed: list[int] = []
    for _ in range(5):  # a process may fork while we kill: look again
        pids = [p for p in namespace_pids(namespace) if p != os.getpid()]
        if not pids:
            return killed
        for p in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
        for p in pids:
            if not _wait_gone(p, KILL_WAIT_S):
                log.warning("netns %s: pid %d still there %.0f s after SIGKILL",
                            namespace, p, KILL_WAIT_S)
        killed += pids
    left = namespace_pids(namespace)
    if left:
        log.warning("netns %s: processes still inside after killing: %s", namespace, left)
    return killed


def _remove_pair(names: PairNames, *, reason: str) -> None:
    """Kill what runs inside, delete the veth and both namespaces; each step may find nothing."""
    existing = set(list_namespaces())
    for ns in names.namespaces():
        if ns in existing:
            killed = _kill_inside(ns)
            if killed:
                log.warning("netns %s (%s): killed %d process(es) left inside: %s",
                            ns, reason, len(killed), killed)
    _try_ip("link", "del", names.host_interface)  # the host link, if any: gone with its peer
    if names.namespace("base") in existing:
        _try_ip("-n", names.namespace("base"), "link", "del", names.interface("base"))
    for ns in names.namespaces():
        if ns in existing:
            _ip("netns", "del", ns)
    (RUN_DIR / f"{names.tag}.json").unlink(missing_ok=True)


@contextlib.contextmanager
def _locked() -> Iterator[None]:
    """The run dir's lock (serialises creation, sweeping and removal across processes)."""
    RUN_DIR.mkdir(parents=True, exist_ok=True)
    fd = os.open(RUN_DIR / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM wait until the block is done (main thread only), then are raised."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []

    def note(signum: int, frame: FrameType | None) -> None:
        got.append(signum)

    old = {s: signal.signal(s, note) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        for signum in dict.fromkeys(got):
            signal.raise_signal(signum)


def _owners() -> dict[str, Owner | None]:
    """Every owner file by tag; None for one that cannot be read (it is logged)."""
    out: dict[str, Owner | None] = {}
    for path in sorted(RUN_DIR.glob("*.json")):
        tag = path.stem
        try:
            out[tag] = parse_owner(path.read_text(), str(path))
        except (OSError, ValueError) as exc:
            log.warning("netns owner file unreadable, its pair counts as abandoned: %s", exc)
            out[tag] = None
    return out


def _sweep_locked() -> list[str]:
    for tmp in RUN_DIR.glob(".*.tmp"):  # written under the lock: one found now is stale
        tmp.unlink(missing_ok=True)
    namespaces = list_namespaces()  # before the owner files: a new pair's file comes first
    owners = _owners()
    stale = {t for t, o in owners.items() if o is None or not owner_alive(o)}
    stale |= {t for ns in namespaces if (t := tag_of_namespace(ns)) and t not in owners}
    for tag in sorted(stale):
        try:
            names = PairNames(tag=tag)
        except ValueError:
            log.warning("netns: %s names no pair; removing the file", RUN_DIR / f"{tag}.json")
            (RUN_DIR / f"{tag}.json").unlink(missing_ok=True)
            continue
        log.warning("netns: removing pair %s left by a run that is gone", tag)
        _remove_pair(names, reason="owner gone")
    return sorted(stale)


def sweep_stale() -> list[str]:
    """Remove every pair whose owner is gone (and what still runs inside); the tags removed."""
    with _locked():
        return _sweep_locked()


# -- the pair --------------------------------------------------------------------------------


class NetnsPair:
    """A vehicle and a base namespace joined by a veth pair; `close()` removes it all."""

    def __init__(self, names: PairNames, block: IPv4Network, host_link: Side | None) -> None:
        self.names = names
        self.block = block  # 10.231.N.0/29
        self.subnet = IPv4Network((block.network_address, 30))  # the sides' veth
        self.host_link = host_link
        self._addrs = block_addresses(block)
        self._ip = _ip_path() or "ip"
        self._closed = False
        self._lock = threading.Lock()

    @classmethod
    def create(cls, *, host_link: Side | None = None) -> NetnsPair:
        """Sweep what dead runs left, then make a new pair (NetnsError if that fails);
        `host_link` also joins the root namespace to that side."""
        if host_link is not None and host_link not in SIDES:
            raise ValueError(f"netns host_link {host_link!r}: want one of {', '.join(SIDES)}")
        pair: NetnsPair | None = None
        try:
            with _signals_deferred(), _locked():
                _sweep_locked()
                existing = set(list_namespaces())
                owners = _owners()
                used = parse_ipv4_networks(_ip("-o", "-4", "addr", "show"))
                used += [o.block for o in owners.values() if o is not None]
                block = choose_block(used)
                while True:
                    names = PairNames(tag=secrets.token_hex(4))
                    if names.tag not in owners and not set(names.namespaces()) & existing:
                        break
                tmp = RUN_DIR / f".{names.tag}.tmp"
                tmp.write_text(format_owner(_this_owner(block)))
                os.replace(tmp, RUN_DIR / f"{names.tag}.json")  # before the namespaces exist
                pair = cls(names, block, host_link)
                pair._build()
        except BaseException:  # a failed step, or Ctrl-C / SIGTERM raised once the lock is free
            if pair is not None:
                pair.close()
            raise
        log.info("netns pair %s: %s %s, %s %s", names.tag,
                 names.namespace("base"), pair.address("base"),
                 names.namespace("vehicle"), pair.address("vehicle"))
        return pair

    def _build(self) -> None:
        n = self.names
        veh, base = n.namespace("vehicle"), n.namespace("base")
        _ip("netns", "add", veh)
        _ip("netns", "add", base)
        # made inside the namespaces at once: the veth never shows in the root namespace
        _ip("link", "add", n.interface("base"), "netns", base, "type", "veth",
            "peer", "name", n.interface("vehicle"), "netns", veh)
        for side in SIDES:
            ns, ifname = n.namespace(side), n.interface(side)
            _ip("-n", ns, "addr", "add", str(self._addrs.side(side)), "dev", ifname)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", ifname, "up")
        if self.host_link is not None:
            ns, peer = n.namespace(self.host_link), n.host_peer_interface
            _ip("link", "add", n.host_interface, "type", "veth", "peer", "name", peer, "netns", ns)
            _ip("addr", "add", str(self._addrs.host), "dev", n.host_interface)
            _ip("-n", ns, "addr", "add", str(self._addrs.host_peer), "dev", peer)
            _ip("link", "set", n.host_interface, "up")
            _ip("-n", ns, "link", "set", peer, "up")

    def namespace(self, side: Side) -> str:
        return self.names.namespace(side)

    def interface(self, side: Side) -> str:
        return self.names.interface(side)

    def address(self, side: Side) -> str:
        """The side's address on the veth (e.g. "10.231.0.2" for the vehicle)."""
        return str(self._addrs.side(side).ip)

    def addresses(self) -> dict[Side, IPv4Address]:
        return {s: self._addrs.side(s).ip for s in SIDES}

    def host_address(self) -> str:
        """The root namespace's address on the host link (10.231.N.5)."""
        self._need_host_link()
        return str(self._addrs.host.ip)

    def host_peer_address(self) -> str:
        """The `host_link` side's address on the host link (10.231.N.6): what the root
        namespace connects to."""
        self._need_host_link()
        return str(self._addrs.host_peer.ip)

    def _need_host_link(self) -> None:
        if self.host_link is None:
            raise NetnsError(f"netns pair {self.names.tag} has no host link "
                             "(create it with host_link='base' or 'vehicle')")

    def prefix(self, side: Side) -> tuple[str, ...]:
        """The argv prefix that runs a command inside `side` (it execs: the pid is kept)."""
        if side not in SIDES:
            raise ValueError(f"netns side {side!r}: want one of {', '.join(SIDES)}")
        return (self._ip, "netns", "exec", self.names.namespace(side))

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Kill what still runs inside, delete the veth and both namespaces (idempotent)."""
        with self._lock:
            if self._closed:
                return
            with _signals_deferred(), _locked():
                _remove_pair(self.names, reason="closed with processes inside")
            self._closed = True

    def __enter__(self) -> NetnsPair:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def netns_unavailable_reason() -> str | None:
    """One line saying why network namespaces cannot be used here, None when they can."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return f"network namespaces need root (running as uid {os.geteuid()})"
    if _ip_path() is None:
        return "network namespaces need iproute2's `ip` (not found on PATH)"
    try:
        with NetnsPair.create():
            pass
    except (NetnsError, OSError) as exc:
        return "cannot create network namespaces: " + " ".join(str(exc).split())
    return None


@contextlib.contextmanager
def sigterm_as_exit(
    make_exc: Callable[[], BaseException] = lambda: SystemExit(128 + signal.SIGTERM),
    signals: Iterable[int] = (signal.SIGTERM, signal.SIGHUP),
) -> Iterator[None]:
    """Within the block (main thread), SIGTERM and SIGHUP raise `make_exc()` (default
    SystemExit(143); pass KeyboardInterrupt to end as Ctrl-C does), so `with` blocks clean up."""

    def raise_it(signum: int, frame: FrameType | None) -> None:
        raise make_exc()

    old = {s: signal.signal(s, raise_it) for s in signals}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
