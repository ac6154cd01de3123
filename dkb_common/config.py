"""Config loading: TOML tables onto nested frozen dataclasses, `--set a.b=VALUE` overrides.

Supported field types: bool, int, float (an int is accepted), str, Literal[...], X | None,
tuple[X, ...] (a TOML array), dict[str, X] (a TOML table), and nested dataclasses (tables).
A config dataclass validates itself in `__post_init__`, raising ValueError whose text starts
with the field name (`"lease_ms: must be > 0"`); the loader prefixes the table path and file.

A service's config class subclasses `ServiceConfig` (tables `[identity]` and `[session]`, the
sim-only `[host_clock]` and `[vehicle_host_clock]`, plus their own keys);
services/registry.py maps each service name to its config class.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

from dkb_common.wire.topology import chunk_error, is_chunk

C = TypeVar("C")


class ConfigError(ValueError):
    """A config file, key or value that cannot be used; the text names file and key path."""


# --------------------------------------------------------------------------- common tables


def check_chunk(name: str, value: str) -> None:
    """ValueError naming `name` unless `value` is a valid key chunk (topology's one rule)."""
    err = chunk_error(value)
    if err is not None:
        raise ValueError(f"{name}: {err}")


@dataclass(frozen=True, kw_only=True)
class ServiceIdentity:
    """Who a service is: its keys live under dkb/<fleet>/<vehicle>/, its token is svc/<name>."""

    fleet: str
    vehicle: str
    name: str

    def __post_init__(self) -> None:
        for f in ("fleet", "vehicle", "name"):
            check_chunk(f, getattr(self, f))

    @property
    def source(self) -> str:
        """The `source` id this service writes into its messages."""
        return f"{self.vehicle}/{self.name}"


_ENDPOINT_RE = re.compile(r"[a-z0-9-]+/\S+")


@dataclass(frozen=True, kw_only=True)
class TlsConfig:
    """Mutual TLS: the fleet's CA and this host's certificate and key (PEM file paths).

    The one certificate serves both ways: presented when listening and when connecting.
    The files are checked when the session is built (services/runtime.py), not here.
    """

    root_ca_certificate: str
    certificate: str
    private_key: str
    verify_name_on_connect: bool = True  # the server's subjectAltNames must match its address

    def __post_init__(self) -> None:
        for name in ("root_ca_certificate", "certificate", "private_key"):
            if not getattr(self, name).strip():
                raise ValueError(f"{name}: empty path")


@dataclass(frozen=True, kw_only=True)
class SessionConfig:
    """How a service opens its Zenoh session.

    Without `zenoh_config_file`: a peer, multicast scouting off, Zenoh's lease (10 s).
    With it, the file's values stand except for the keys given here (None = keep the file's).
    `[session.tls]` sets the file's TLS paths and turns on mutual TLS.
    """

    mode: Literal["peer", "client", "router"] | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool | None = None
    lease_ms: int | None = None
    zenoh_config_file: str | None = None  # a Zenoh JSON5 file to start from
    tls: TlsConfig | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode: {self.mode!r} not one of peer, client, router")
        for name in ("listen", "connect"):
            for i, ep in enumerate(getattr(self, name)):
                if not _ENDPOINT_RE.fullmatch(ep):
                    raise ValueError(f"{name}[{i}]: {ep!r} is not an endpoint like tcp/HOST:PORT")
        if self.mode == "client" and not self.connect and self.zenoh_config_file is None:
            raise ValueError("connect: client mode needs at least one router endpoint")
        if self.lease_ms is not None and not 100 <= self.lease_ms <= 600_000:
            raise ValueError(f"lease_ms: {self.lease_ms} not in [100, 600000]")
        tls_eps = [ep for ep in self.listen + self.connect if ep.startswith("tls/")]
        if tls_eps and self.tls is None and self.zenoh_config_file is None:
            raise ValueError(f"tls: {tls_eps[0]!r} needs [session.tls] (CA, certificate, key)")


MAX_HOST_CLOCK_OFFSET_S = 1e6  # about 11.6 days
MAX_HOST_CLOCK_DRIFT_PPM = 10_000.0


@dataclass(frozen=True, kw_only=True)
class HostClockConfig:
    """Sim only: the monotonic clock of a simulated separate host, from this machine's.

    host_ns = mono_ns + offset_s * 1e9 + (mono_ns - epoch_ns) * drift_ppm * 1e-6; every
    process of one simulated host gets the same table (the same `epoch_ns`, a monotonic
    instant of this machine), so they all read one host clock. A real host leaves it out.
    """

    offset_s: float = 0.0
    drift_ppm: float = 0.0
    epoch_ns: int = 0

    def __post_init__(self) -> None:
        lim = MAX_HOST_CLOCK_OFFSET_S
        if not (math.isfinite(self.offset_s) and abs(self.offset_s) <= lim):
            raise ValueError(f"offset_s: {self.offset_s!r} not in [-{lim:g}, {lim:g}]")
        dlim = MAX_HOST_CLOCK_DRIFT_PPM
        if not (math.isfinite(self.drift_ppm) and abs(self.drift_ppm) <= dlim):
            raise ValueError(f"drift_ppm: {self.drift_ppm!r} not in [-{dlim:g}, {dlim:g}]")
        if not 0 <= self.epoch_ns < 2**63:
            raise ValueError(f"epoch_ns: {self.epoch_ns} must be an int >= 0")


@dataclass(frozen=True, kw_only=True)
class RealtimeConfig:
    """How a service's fast loops (at >= `min_hz`, the 1 kHz ticks) are scheduled.

    `policy` "auto" asks for SCHED_FIFO at `fifo_priority` for each fast loop's thread only,
    and where that is refused a nice value of `nice`; "fifo" and "nice" ask for one only;
    "off" leaves the scheduler alone. A refusal is logged once and the loop runs anyway.
    With `nice_other_threads` (auto, nice) the process's other threads get `nice` too: the
    tick waits for whichever of them holds the GIL. A fast loop wakes `spin_us` before each
    deadline and spins the rest. In a process with a fast loop the GIL's switch interval is
    `gil_switch_us` (CPython's default is 5 ms): a thread holding the GIL hands it to the
    waiting tick within that. Short suits free cores (a base station, one simulated flight);
    where every core is busy (a simulated fleet) the extra switches cost more than they give
    (docs/benchmarks.md).
    """

    policy: Literal["auto", "fifo", "nice", "off"] = "auto"
    fifo_priority: int = 10  # low: above every normal thread, below the kernel's own
    nice: int = -10
    nice_other_threads: bool = False  # see docs/benchmarks.md: other services share the cores
    spin_us: float = 30.0
    min_hz: float = 200.0
    gil_switch_us: float = 50.0

    def __post_init__(self) -> None:
        if self.policy not in ("auto", "fifo", "nice", "off"):
            raise ValueError(f"policy: {self.policy!r} not one of auto, fifo, nice, off")
        if not 1 <= self.fifo_priority <= 99:
            raise ValueError(f"fifo_priority: {self.fifo_priority} not in [1, 99]")
        if not -20 <= self.nice <= 19:
            raise ValueError(f"nice: {self.nice} not in [-20, 19]")
        if not (math.isfinite(self.spin_us) and 0.0 <= self.spin_us <= 1000.0):
            raise ValueError(f"spin_us: {self.spin_us!r} not in [0, 1000]")
        if not (math.isfinite(self.min_hz) and self.min_hz > 0):
            raise ValueError(f"min_hz: {self.min_hz!r} must be finite and > 0")
        if not (math.isfinite(self.gil_switch_us) and 10.0 <= self.gil_switch_us <= 5000.0):
            raise ValueError(f"gil_switch_us: {self.gil_switch_us!r} not in [10, 5000]")


@dataclass(frozen=True, kw_only=True)
class ServiceConfig:
    """Base of every service's config: identity and session, then the service's own keys.

    `[host_clock]` (sim only) makes the service read a simulated host's clock; a base-station
    service given `[vehicle_host_clock]` (sim only: the vehicle side's `[host_clock]`) shows
    its vehicle clock estimate's error against it in its status. `[realtime]` schedules its
    fast loops (RealtimeConfig).
    """

    identity: ServiceIdentity
    session: SessionConfig = field(default_factory=SessionConfig)
    host_clock: HostClockConfig | None = None
    vehicle_host_clock: HostClockConfig | None = None
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)


# --------------------------------------------------------------------------- loading


def parse_override(text: str) -> tuple[list[str], Any]:
    """`a.b=VALUE` -> (["a", "b"], value); VALUE is a TOML value if it parses, else a string."""
    k, sep, raw = text.partition("=")
    path = k.strip().split(".")
    if not sep or not all(is_chunk(p) for p in path):
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE with KEY like a.b.c")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return path, value


def _set_path(data: dict[str, Any], path: list[str], value: Any, where: str) -> None:
    node = data
    for i, p in enumerate(path[:-1]):
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{where}: {'.'.join(path[: i + 1])} is not a table")
        node = nxt
    node[path[-1]] = value


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, path: str) -> Any:
    """`value` (from TOML) as type `tp`; ValueError naming `path` if it does not fit."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ValueError(f"{path}: expected a table, got {type(value).__name__}")
        return _build(tp, value, path)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, path)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if len(errors) == 1 else f"{path}: expected {_type_name(tp)}")
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{path}: {value!r} not one of {', '.join(map(str, args))}")
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise ValueError(f"{path}: expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"{path}: expected {len(args)} elements, got {len(value)}")
        return tuple(
            _convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin in (dict, Mapping):
        if not isinstance(value, dict):
            raise ValueError(f"{path}: expected a table, got {type(value).__name__}")
        return {k: _convert(args[1], v, f"{path}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{path}: expected bool, got {type(value).__name__}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{path}: expected int, got {type(value).__name__}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{path}: expected float, got {type(value).__name__}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{path}: expected str, got {type(value).__name__}")
        return value
    if tp is Any:
        return value
    raise TypeError(f"{path}: unsupported config field type {_type_name(tp)}")


def _build(cls: type[C], data: Mapping[str, Any], prefix: str) -> C:
    hints = typing.get_type_hints(cls)
    flds = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    dot = f"{prefix}." if prefix else ""
    for k in data:
        if k not in flds:
            raise ValueError(f"{dot}{k}: unknown key (known: {', '.join(sorted(flds))})")
    kwargs: dict[str, Any] = {}
    for name, f in flds.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], f"{dot}{name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ValueError(f"{dot}{name}: missing key")
    try:
        return cls(**kwargs)
    except ValueError as e:  # __post_init__ names the field; add the table path
        raise ValueError(f"{dot}{e}") from None


def config_from_dict(cls: type[C], data: Mapping[str, Any], where: str = "<config>") -> C:
    """Build `cls` from already parsed TOML data; ConfigError prefixed with `where`."""
    try:
        return _build(cls, data, "")
    except ValueError as e:
        raise ConfigError(f"{where}: {e}") from None


def load_config(
    cls: type[C],
    path: str | None,
    overrides: Sequence[str] = (),
    *,
    defaults: Sequence[str] = (),
) -> C:
    """Load TOML `path` (or nothing) into `cls`; `defaults` fill absent keys, `overrides` win."""
    data, where = _read_toml(path)
    return _load(cls, data, where, overrides, defaults)


def load_common(path: str, overrides: Sequence[str] = (), *, name: str) -> ServiceConfig:
    """The [identity] and [session] of any service's config file (its other tables ignored)."""
    data, where = _read_toml(path)
    common: dict[str, Any] = {k: data[k] for k in ("identity", "session") if k in data}
    return _load(ServiceConfig, common, where, overrides, [f"identity.name={name}"])


def _read_toml(path: str | None) -> tuple[dict[str, Any], str]:
    data: dict[str, Any] = {}
    where = str(path) if path is not None else "<no file>"
    if path is not None:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as e:
            raise ConfigError(f"{where}: cannot read ({e.strerror or e})") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{where}: invalid TOML ({e})") from None
    return data, where


def _load(
    cls: type[C],
    data: dict[str, Any],
    where: str,
    overrides: Sequence[str],
    defaults: Sequence[str],
) -> C:
    for text in defaults:
        keys, value = parse_override(text)
        node: Any = data
        for k in keys[:-1]:
            node = node.get(k, {}) if isinstance(node, dict) else {}
        if not (isinstance(node, dict) and keys[-1] in node):
            _set_path(data, keys, value, where)
    for text in overrides:
        keys, value = parse_override(text)
        _set_path(data, keys, value, f"--set {text}")
    try:
        return _build(cls, data, "")
    except ValueError as e:
        src = where if not overrides else f"{where} (with --set {' '.join(overrides)})"
        raise ConfigError(f"{src}: {e}") from None
