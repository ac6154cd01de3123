"""Network namespaces (services/netns.py) on this host: isolation, removal on every way out,
and services started under a namespace prefix by the launcher. Skipped, with the reason,
where namespaces cannot be made (not root, not Linux, no `ip`)."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.launch import Launcher
from services.netns import (
    RUN_DIR,
    NetnsError,
    NetnsPair,
    PairNames,
    Side,
    _wait_gone,
    list_namespaces,
    namespace_pids,
    netns_unavailable_reason,
    sweep_stale,
)
from tests.conftest import TIMEOUT_S

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "dkb-vehicle-server"


@pytest.fixture(scope="module", autouse=True)
def _need_netns() -> None:
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)


@pytest.fixture
def pair() -> Iterator[NetnsPair]:
    with NetnsPair.create() as p:
        yield p


# -- helpers ---------------------------------------------------------------------------------

SERVER = textwrap.dedent(f"""
    import socket, sys
    srv = socket.socket()
    srv.bind((sys.argv[1], 0))
    srv.listen()
    print(srv.getsockname()[1], flush=True)
    while True:
        conn, _ = srv.accept()
        conn.sendall(b"{TOKEN}")
        conn.close()
""")

CLIENT = textwrap.dedent("""
    import socket, sys
    try:
        with socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=2.0) as s:
            print("ok:" + s.recv(100).decode())
    except OSError as exc:
        print("err:" + type(exc).__name__)
""")

# stands in for the venv's python under Launcher: reports its pid, its parent-death signal
# and its network namespace over a Unix socket, then waits for a signal
FAKE_SERVICE = textwrap.dedent("""
    import ctypes, os, signal, socket, sys, tomllib
    cfg = sys.argv[sys.argv.index("--config") + 1]
    with open(cfg, "rb") as fh:
        probe = tomllib.load(fh)["probe"]
    sig = ctypes.c_int(0)
    ctypes.CDLL(None).prctl(2, ctypes.byref(sig))  # PR_GET_PDEATHSIG
    with socket.socket(socket.AF_UNIX) as s:
        s.connect(probe)
        s.sendall(f"{os.getpid()} {sig.value} {os.readlink('/proc/self/ns/net')}".encode())
    while True:
        signal.pause()
""")


def fake_python(tmp_path: Path) -> str:
    path = tmp_path / "fake-python"
    path.write_text(f"#!{sys.executable}\n{FAKE_SERVICE}")
    path.chmod(0o755)
    return str(path)


def probe_socket(tmp_path: Path) -> socket.socket:
    path = tmp_path / "probe.sock"
    assert len(str(path)) < 100, f"Unix socket path too long: {path}"
    srv = socket.socket(socket.AF_UNIX)
    srv.bind(str(path))
    srv.listen()
    srv.settimeout(TIMEOUT_S)
    return srv


def read_report(srv: socket.socket) -> tuple[int, int, str]:
    """One fake service's report: pid, parent-death signal, network namespace."""
    conn, _ = srv.accept()
    with conn:
        conn.settimeout(TIMEOUT_S)
        chunks = []
        while chunk := conn.recv(200):
            chunks.append(chunk)
    pid, sig, ns = b"".join(chunks).decode().split()
    return int(pid), int(sig), ns


def ns_link(namespace: str) -> str:
    """What /proc/PID/ns/net of a process inside `namespace` reads."""
    return f"net:[{os.stat(f'/run/netns/{namespace}').st_ino}]"


def read_line(proc: subprocess.Popen[str]) -> str:
    """The next stdout line of `proc`, waiting at most TIMEOUT_S."""
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], TIMEOUT_S)
    assert ready, f"no output from pid {proc.pid} within {TIMEOUT_S} s"
    line = proc.stdout.readline()
    assert line, f"pid {proc.pid} closed its output (exit {proc.poll()})"
    return line.strip()


def run_in(pair: NetnsPair, side: Side, code: str, *args: str) -> str:
    done = subprocess.run([*pair.prefix(side), sys.executable, "-c", code, *args],
                          capture_output=True, text=True, timeout=TIMEOUT_S, check=True)
    return done.stdout.strip()


def connect_here(host: str, port: int) -> str:
    try:
        with socket.create_connection((host, port), timeout=2.0) as s:
            return "ok:" + s.recv(100).decode(errors="replace")
    except OSError as exc:
        return "err:" + type(exc).__name__


def link_exists(ifname: str, namespace: str | None = None) -> bool:
    where = ["-n", namespace] if namespace else []
    done = subprocess.run(["ip", *where, "link", "show", ifname], capture_output=True)
    return done.returncode == 0


def pair_gone(names: PairNames) -> bool:
    left = set(names.namespaces()) & set(list_namespaces())
    ifnames = [names.interface("vehicle"), names.interface("base"), names.host_interface]
    return (not left and not (RUN_DIR / f"{names.tag}.json").exists()
            and not any(link_exists(i) for i in ifnames))


def end(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=TIMEOUT_S)


# -- isolation -------------------------------------------------------------------------------


@pytest.mark.parametrize("bind", ["veth", "any"])
def test_vehicle_server_reachable_only_over_the_veth(pair: NetnsPair, bind: str) -> None:
    """A TCP server in the vehicle namespace answers the base namespace at the vehicle's
    veth address, and is not on the root namespace's or the base namespace's loopback."""
    veh = pair.address("vehicle")
    host = veh if bind == "veth" else "0.0.0.0"
    server = subprocess.Popen([*pair.prefix("vehicle"), sys.executable, "-c", SERVER, host],
                              stdout=subprocess.PIPE, text=True)
    try:
        port = int(read_line(server))
        assert server.pid in namespace_pids(pair.namespace("vehicle"))
        assert run_in(pair, "base", CLIENT, veh, str(port)) == f"ok:{TOKEN}"
        assert run_in(pair, "base", CLIENT, "127.0.0.1", str(port)) == "err:ConnectionRefusedError"
        assert connect_here("127.0.0.1", port) != f"ok:{TOKEN}"
        if bind == "any":  # it is on a loopback: the vehicle's own
            assert run_in(pair, "vehicle", CLIENT, "127.0.0.1", str(port)) == f"ok:{TOKEN}"
    finally:
        end(server)


def test_pair_layout(pair: NetnsPair) -> None:
    """Each side has lo up and its veth end with its address; the root namespace has
    neither end; a second pair gets another subnet."""
    for side in ("vehicle", "base"):
        ns, ifname = pair.namespace(side), pair.interface(side)
        out = subprocess.run(["ip", "-n", ns, "-o", "-4", "addr", "show"], capture_output=True,
                             text=True, check=True).stdout
        assert f"inet {pair.address(side)}/30" in out and ifname in out
        assert "inet 127.0.0.1/8" in out  # lo is up
        assert not link_exists(ifname)
    assert pair.address("base").endswith(".1") and pair.address("vehicle").endswith(".2")
    with NetnsPair.create() as other:
        assert other.subnet != pair.subnet
        assert other.names.tag != pair.names.tag


def test_host_link_joins_the_root_namespace_to_one_side() -> None:
    """With host_link="base", a server in the root namespace on the host link's address is
    reached from the base side and not from the vehicle side; close() removes that veth too."""
    with NetnsPair.create(host_link="base") as pair:
        names = pair.names
        assert link_exists(names.host_interface)
        assert link_exists(names.host_peer_interface, pair.namespace("base"))
        server = subprocess.Popen([sys.executable, "-c", SERVER, pair.host_address()],
                                  stdout=subprocess.PIPE, text=True)
        try:
            port = str(read_line(server))
            assert run_in(pair, "base", CLIENT, pair.host_address(), port) == f"ok:{TOKEN}"
            assert run_in(pair, "vehicle", CLIENT, pair.host_address(), port).startswith("err:")
        finally:
            end(server)
    assert pair_gone(names)


def test_close_removes_namespaces_and_veth() -> None:
    """close() removes both namespaces, the veth and the owner file, kills what was left
    inside, and may be called again."""
    pair = NetnsPair.create()
    names = pair.names
    assert set(names.namespaces()) <= set(list_namespaces())
    assert link_exists(names.interface("base"), names.namespace("base"))
    assert (RUN_DIR / f"{names.tag}.json").exists()
    left = subprocess.Popen([*pair.prefix("vehicle"), sys.executable, "-c", SERVER, "0.0.0.0"],
                            stdout=subprocess.PIPE, text=True)
    try:
        read_line(left)
        pair.close()
        assert left.wait(timeout=TIMEOUT_S) == -signal.SIGKILL
        assert pair_gone(names)
        pair.close()
        assert pair.closed
    finally:
        end(left)
        pair.close()


def dkb_state() -> tuple[set[str], set[str]]:
    """The dkb namespaces and owner files there are now."""
    return ({n for n in list_namespaces() if n.startswith("dkb-")},
            {p.name for p in RUN_DIR.glob("*.json")})


def test_failed_creation_leaves_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """A step of creation that fails removes what the earlier steps made, the file too."""
    before = dkb_state()
    real = NetnsPair._build

    def build_then_fail(self: NetnsPair) -> None:
        real(self)
        assert set(self.names.namespaces()) <= set(list_namespaces())
        raise NetnsError("the last step failed")

    monkeypatch.setattr(NetnsPair, "_build", build_then_fail)
    with pytest.raises(NetnsError, match="the last step failed"):
        NetnsPair.create()
    assert dkb_state() == before


def test_ctrl_c_while_creating_waits_then_removes(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C during creation lets the steps finish, then removes the pair and raises
    KeyboardInterrupt: nothing is left half made."""
    before = dkb_state()
    real = NetnsPair._build
    finished: list[str] = []

    def build_interrupted(self: NetnsPair) -> None:
        signal.raise_signal(signal.SIGINT)
        real(self)
        finished.append(self.names.tag)

    monkeypatch.setattr(NetnsPair, "_build", build_interrupted)
    # Ctrl-C as an interactive Python has it (a shell's background job starts with SIGINT
    # ignored, and then nothing is to be raised)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            NetnsPair.create()
    finally:
        signal.signal(signal.SIGINT, old)
    assert finished, "the signal cut creation short"
    assert pair_gone(PairNames(tag=finished[0]))
    assert dkb_state() == before


# -- the launcher's prefix -------------------------------------------------------------------


def test_launcher_prefix_runs_the_service_inside(pair: NetnsPair, tmp_path: Path) -> None:
    """Under `prefix`, the service runs in the namespace with the pid the launcher holds and
    PR_SET_PDEATHSIG still set (ip netns exec execs); stop and kill reach it."""
    srv = probe_socket(tmp_path)
    with Launcher(tmp_path / "run", python=fake_python(tmp_path)) as lch:
        a = lch.start("probe", {"probe": srv.getsockname()}, name="a",
                      prefix=pair.prefix("vehicle"))
        pid, sig, ns = read_report(srv)
        assert (pid, sig, ns) == (a.pid, signal.SIGTERM, ns_link(pair.namespace("vehicle")))
        assert a.pid in namespace_pids(pair.namespace("vehicle"))
        b = lch.start("probe", {"probe": srv.getsockname()}, name="b",
                      prefix=pair.prefix("base"))
        pid, sig, ns = read_report(srv)
        assert (pid, ns) == (b.pid, ns_link(pair.namespace("base")))
        assert lch.stop("a") == -signal.SIGTERM
        lch.kill("b")
        assert b.popen.returncode == -signal.SIGKILL
        assert not namespace_pids(pair.namespace("vehicle"))
        assert not namespace_pids(pair.namespace("base"))
    srv.close()


# -- every way out ---------------------------------------------------------------------------

HOLDER = textwrap.dedent("""
    import json, signal, subprocess, sys
    from pathlib import Path
    from services.launch import Launcher
    from services.netns import NetnsPair, sigterm_as_exit
    fake, sock, workdir, how = sys.argv[1:5]
    signal.signal(signal.SIGINT, signal.default_int_handler)  # also when started ignoring it
    with sigterm_as_exit(), NetnsPair.create() as pair, \\
            Launcher(Path(workdir), python=fake) as lch:
        svc = lch.start("probe", {"probe": sock}, prefix=pair.prefix("vehicle"))
        info = {"tag": pair.names.tag, "service": svc.pid}
        if how == "kill":  # one that outlives us: no parent-death signal, SIGTERM ignored
            stay = subprocess.Popen(
                [*pair.prefix("base"), sys.executable, "-c",
                 "import signal; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                 "print('up', flush=True); signal.pause()"],
                stdout=subprocess.PIPE, text=True, start_new_session=True)
            stay.stdout.readline()
            info["stays"] = stay.pid
        print(json.dumps(info), flush=True)
        while True:
            signal.pause()
""")


def start_holder(tmp_path: Path, how: str) -> tuple[subprocess.Popen[str], socket.socket]:
    srv = probe_socket(tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, fake_python(tmp_path), srv.getsockname(),
         str(tmp_path / "run"), how],
        stdout=subprocess.PIPE, text=True, cwd=ROOT)
    return holder, srv


def test_sigkilled_owner_pair_is_removed_by_the_next_creation(tmp_path: Path) -> None:
    """A run killed outright leaves its pair (its services end by PR_SET_PDEATHSIG); a sweep
    leaves it while its owner lives; the next creation removes it and kills what still ran
    inside."""
    holder, srv = start_holder(tmp_path, "kill")
    stays = 0
    try:
        svc_pid, _, _ = read_report(srv)
        info = json.loads(read_line(holder))
        names, stays = PairNames(tag=info["tag"]), info["stays"]
        assert info["service"] == svc_pid
        assert info["tag"] not in sweep_stale()  # a live owner's pair is never touched
        assert set(names.namespaces()) <= set(list_namespaces())

        holder.send_signal(signal.SIGKILL)
        assert holder.wait(timeout=TIMEOUT_S) == -signal.SIGKILL
        assert _wait_gone(svc_pid, TIMEOUT_S), "the service outlived its killed parent"
        assert set(names.namespaces()) <= set(list_namespaces())  # left behind
        assert (RUN_DIR / f"{names.tag}.json").exists()
        assert stays in namespace_pids(names.namespace("base"))

        with NetnsPair.create() as fresh:
            assert fresh.names.tag != names.tag
            assert pair_gone(names)
            assert _wait_gone(stays, TIMEOUT_S), "what ran inside the left pair was not killed"
    finally:
        end(holder)
        srv.close()
        sweep_stale()
        if stays and not _wait_gone(stays, 0):
            os.kill(stays, signal.SIGKILL)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_to_owner_removes_its_pair(tmp_path: Path, signum: int) -> None:
    """SIGTERM (through sigterm_as_exit) or SIGINT (Ctrl-C) of a process holding a pair ends
    its services, then removes the pair, before it exits."""
    holder, srv = start_holder(tmp_path, "signal")
    try:
        svc_pid, _, _ = read_report(srv)
        info = json.loads(read_line(holder))
        names = PairNames(tag=info["tag"])
        assert set(names.namespaces()) <= set(list_namespaces())
        holder.send_signal(signum)
        code = holder.wait(timeout=TIMEOUT_S)
        assert code == (128 + signal.SIGTERM if signum == signal.SIGTERM else -signal.SIGINT)
        assert pair_gone(names)
        assert _wait_gone(svc_pid, 0)
    finally:
        end(holder)
        srv.close()
        sweep_stale()
