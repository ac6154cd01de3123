"""`laser_sim`: a simulated SCIP 2.0 laser (DKB_SIM_LASER) that ray casts a world.

It serves the SCIP protocol on TCP (or a pseudo-terminal), so `sensor_publisher` reads it
through the same driver as a real Hokuyo. Each scan is cast from the latest true pose on
`sim/truth` (the world's start pose until one arrives), moved along the true velocity to
the time of each step, with the laser's mounting, optional gaussian range noise and dropouts.

With `[[vehicles]]` one process serves a laser per vehicle of a fleet (each on its own TCP
port), each cast from its vehicle's truth, and every other vehicle whose truth it hears on
`dkb/<fleet>/*/sim/truth` is a body in its world, moved like its own pose to each step's time.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dkb_common.config import ServiceConfig, check_chunk
from dkb_common.core.frames import rotation_from_rpy_deg
from dkb_common.protocols.scip import (
    CODE_MEASUREMENT_ERROR,
    DKB_SIM_LASER,
    SensorParams,
    m_to_mm_codes,
)
from dkb_common.sim.movers import Movers, Scene
from dkb_common.sim.scip_device import ScipDevice
from dkb_common.sim.world import Rays, World, WorldError, load_world
from dkb_common.wire.messages import SimTruth
from dkb_common.wire.status import LaserSimStats
from dkb_common.wire.topology import SIM_TRUTH, parse_key
from services.runtime import Service
from services.sim.scip_server import ScipPtyServer, ScipServer

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


# --------------------------------------------------------------------------- pure scene


@dataclass(frozen=True, kw_only=True, eq=False)
class Pose:
    """Vehicle pose in the world (NWU, level); stamp None = static (no extrapolation)."""

    position_world_m: F64
    velocity_world_m_s: F64
    yaw_rad: float
    stamp_ns: int | None


def start_pose(world: World) -> Pose:
    """The world's start pose, at rest."""
    return Pose(
        position_world_m=np.array(world.start_position_m, dtype=np.float64),
        velocity_world_m_s=np.zeros(3),
        yaw_rad=float(world.start_yaw_rad),
        stamp_ns=None,
    )


def pose_of_truth(msg: SimTruth) -> Pose:
    return Pose(
        position_world_m=np.asarray(msg.position_world_m, dtype=np.float64),
        velocity_world_m_s=np.asarray(msg.velocity_world_m_s, dtype=np.float64),
        yaw_rad=float(msg.yaw_rad),
        stamp_ns=msg.stamp_ns,
    )


def _rz(yaw_rad: float) -> F64:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class LaserScene:
    """Ray casts one laser's scans in a world; pure (time and pose are arguments)."""

    def __init__(
        self,
        world: World,
        params: SensorParams,
        *,
        mount_offset_m: npt.ArrayLike,
        mount_rotation: npt.ArrayLike,
        range_noise_m: float = 0.0,
        dropout_prob: float = 0.0,
        rng: np.random.Generator | None = None,
        max_extrapolation_s: float = 0.1,
    ) -> None:
        self.world = world
        self.params = params
        self.offset_body = np.asarray(mount_offset_m, dtype=np.float64).reshape(3)
        rot = np.asarray(mount_rotation, dtype=np.float64).reshape(3, 3)
        steps = np.arange(params.n_steps, dtype=np.float64)
        angles = (steps - params.afrt) * params.angle_increment_rad
        dirs_sensor = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        self.dirs_body = dirs_sensor @ rot.T  # sensor -> body
        # time of each step after step 0: the mirror turns at SCAN rpm
        self.step_dt_ns = steps * (params.scan_period_ns() / params.ares)
        self.range_noise_m = range_noise_m
        self.dropout_prob = dropout_prob
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.max_extrapolation_s = max_extrapolation_s
        self.max_range_m = params.dmax_mm / 1000.0
        self._step_dt_int_ns = self.step_dt_ns.astype(np.int64)
        self._heading: tuple[float, F64, Rays] | None = None  # (yaw, Rz, the steps' rays)

    def _turned(self, yaw_rad: float) -> tuple[F64, Rays]:
        """Rz and the steps' rays in the world frame at heading yaw_rad (made again only when
        the heading changes)."""
        if self._heading is None or self._heading[0] != yaw_rad:
            rz = _rz(yaw_rad)
            self._heading = (yaw_rad, rz, Rays.of(self.dirs_body @ rz.T))
        return self._heading[1], self._heading[2]

    def ranges_m(self, t_ns: int, pose: Pose, others: Movers | None = None) -> F64:
        """Ranges of the scan whose step 0 is at `t_ns` (inf: nothing within DMAX, nan: dropout);
        `others` (other vehicles) are met where they were at each step's time."""
        rz, dirs = self._turned(pose.yaw_rad)
        origin = pose.position_world_m + rz @ self.offset_body
        v = pose.velocity_world_m_s
        if pose.stamp_ns is None or not v.any():
            origins: F64 = origin
        else:  # where the sensor was when each step was measured (yaw held)
            lim = self.max_extrapolation_s
            dt = np.clip((t_ns - pose.stamp_ns + self.step_dt_ns) / 1e9, -lim, lim)
            origins = origin[None, :] + dt[:, None] * v[None, :]
        if others is None or not len(others):
            r = self.world.raycast(origins, dirs, max_range_m=self.max_range_m)
        else:
            r = Scene(world=self.world, movers=others).raycast(
                origins, dirs, self.max_range_m,
                ray_stamps_ns=t_ns + self._step_dt_int_ns)
        if self.range_noise_m > 0.0:
            finite = np.isfinite(r)
            r[finite] += self.rng.normal(0.0, self.range_noise_m, int(finite.sum()))
        if self.dropout_prob > 0.0:
            r[self.rng.random(r.size) < self.dropout_prob] = np.nan
        return r

    def codes(self, t_ns: int, pose: Pose, others: Movers | None = None) -> I64:
        """What the sensor sends for steps 0..AMAX: mm, or error codes (1 none, 2 near, 3 error)."""
        p = self.params
        return m_to_mm_codes(self.ranges_m(t_ns, pose, others), dmin_mm=p.dmin_mm,
                             dmax_mm=p.dmax_mm)


def other_vehicles(
    truths: dict[str, SimTruth], own: str, *, radius_m: float, height_m: float,
    max_extrapolation_s: float,
) -> Movers | None:
    """The bodies of every vehicle in `truths` but `own` (None if there is none)."""
    msgs = [m for name, m in truths.items() if name != own]
    if not msgs:
        return None
    return Movers.of(
        np.array([m.position_world_m for m in msgs]), radius_m=radius_m,
        half_height_m=0.5 * height_m,
        velocities_m_s=np.array([m.velocity_world_m_s for m in msgs]),
        stamps_ns=np.array([m.stamp_ns for m in msgs], dtype=np.int64),
        max_extrapolation_s=max_extrapolation_s)


# --------------------------------------------------------------------------- config


@dataclass(frozen=True, kw_only=True)
class LaserVehicleEntry:
    """One vehicle's laser in a fleet (`[[vehicles]]`); None: the default."""

    name: str  # the vehicle: its truth is read from, its status answered on its keys
    port: int | None = None  # TCP port; default: the top-level port + its index (0 stays 0)
    seed: int | None = None  # default: the top-level seed + its index

    def __post_init__(self) -> None:
        check_chunk("name", self.name)
        if self.port is not None and not 0 <= self.port <= 65535:
            raise ValueError(f"port: {self.port} not in [0, 65535]")
        if self.seed is not None and not 0 <= self.seed < 2**63:
            raise ValueError(f"seed: {self.seed} must be a non-negative int")


@dataclass(frozen=True, kw_only=True)
class HostedLaser:
    """A `[[vehicles]]` entry with its defaults filled in."""

    name: str
    port: int  # 0: the OS picks
    seed: int


@dataclass(frozen=True, kw_only=True)
class LaserSimConfig(ServiceConfig):
    """The `laser_sim` service."""

    port: int | None = None  # TCP port to serve (required unless pty); 0 = OS-assigned
    host: str = "127.0.0.1"
    pty: bool = False  # serve a pseudo-terminal instead of TCP (its path is logged)
    world: str = "A"  # shipped world name (A, B, wall) or a world file path
    mount_offset_m: tuple[float, float, float] = (0.05, 0.0, 0.1)  # body FLU
    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # sensor -> body, Z-Y-X
    range_noise_m: float = 0.0  # gaussian sigma on every return
    dropout_prob: float = 0.0  # per-beam probability of an error code
    seed: int = 0
    clock_offset_ms: int = 0  # sensor timer at boot
    clock_skew_ppm: float = 0.0  # sensor timer rate error
    max_extrapolation_s: float = 0.1  # the truth pose is moved along its velocity at most this far
    vehicle_radius_m: float = 0.3  # other vehicles' bodies: vertical cylinders this wide
    vehicle_height_m: float = 0.3  # and this tall (centre +- half)
    # a fleet: one laser per vehicle; () serves the one vehicle of [identity]
    vehicles: tuple[LaserVehicleEntry, ...] = ()

    def __post_init__(self) -> None:
        if self.pty:
            if self.port is not None:
                raise ValueError("port: not used with pty = true; remove one of them")
            if self.vehicles:
                raise ValueError("pty: one pseudo-terminal per process; [[vehicles]] serve TCP")
        elif self.port is None and not self.vehicles:
            raise ValueError("port: required (the TCP port to serve) unless pty = true")
        elif self.port is not None and not 0 <= self.port <= 65535:
            raise ValueError(f"port: {self.port} not in [0, 65535]")
        if not self.host.strip():
            raise ValueError("host: must not be empty")
        try:
            load_world(self.world)
        except WorldError as e:
            raise ValueError(f"world: {e}") from None
        for name, limit in (("mount_offset_m", 100.0), ("mount_rpy_deg", 360.0)):
            vec = getattr(self, name)
            if not all(math.isfinite(x) and abs(x) <= limit for x in vec):
                raise ValueError(f"{name}: {list(vec)} must be finite with |values| <= {limit}")
        if not (math.isfinite(self.range_noise_m) and 0.0 <= self.range_noise_m <= 1.0):
            raise ValueError(f"range_noise_m: {self.range_noise_m} not in [0, 1]")
        if not (math.isfinite(self.dropout_prob) and 0.0 <= self.dropout_prob <= 1.0):
            raise ValueError(f"dropout_prob: {self.dropout_prob} not in [0, 1]")
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"seed: {self.seed} must be a non-negative int")
        if not 0 <= self.clock_offset_ms < 1 << 24:
            raise ValueError(f"clock_offset_ms: {self.clock_offset_ms} not in [0, 2^24)")
        if not (math.isfinite(self.clock_skew_ppm) and abs(self.clock_skew_ppm) <= 10_000.0):
            raise ValueError(f"clock_skew_ppm: {self.clock_skew_ppm} not in [-10000, 10000]")
        if not (math.isfinite(self.max_extrapolation_s) and
                0.0 <= self.max_extrapolation_s <= 10.0):
            raise ValueError(f"max_extrapolation_s: {self.max_extrapolation_s} not in [0, 10]")
        for name in ("vehicle_radius_m", "vehicle_height_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value <= 10.0):
                raise ValueError(f"{name}: must be in (0, 10], got {value!r}")
        self.fleet()

    def fleet(self) -> tuple[HostedLaser, ...]:
        """The `[[vehicles]]` with their defaults; ValueError naming the entry (and the other
        one, for a shared name or port)."""
        out: list[HostedLaser] = []
        for i, v in enumerate(self.vehicles):
            where = f"vehicles[{i}] ({v.name!r})"
            port = v.port if v.port is not None else (
                self.port + i if self.port else 0 if self.port == 0 else None)
            if port is None:
                raise ValueError(f"{where}.port: missing (no top-level port to default from)")
            if port > 65535:
                raise ValueError(f"{where}.port: default {self.port} + {i} = {port} > 65535")
            hl = HostedLaser(name=v.name, port=port,
                             seed=v.seed if v.seed is not None else self.seed + i)
            for j, other in enumerate(out):
                if other.name == hl.name or (hl.port and other.port == hl.port):
                    key = "name" if other.name == hl.name else "port"
                    raise ValueError(f"{where}.{key}: {getattr(hl, key)!r} is also "
                                     f"vehicles[{j}] ({other.name!r})'s")
            out.append(hl)
        return tuple(out)


# --------------------------------------------------------------------------- service


@dataclass(kw_only=True)
class _SourceCounts:
    """What the scan source did (written by the server's worker only)."""

    scans: int = 0
    from_truth: int = 0
    errors: int = 0


def run_laser_sim(cfg: LaserSimConfig) -> int:
    if cfg.vehicles:
        return run_fleet(cfg)
    world = load_world(cfg.world)
    params = DKB_SIM_LASER
    scene = LaserScene(
        world, params,
        mount_offset_m=cfg.mount_offset_m,
        mount_rotation=rotation_from_rpy_deg(cfg.mount_rpy_deg),
        range_noise_m=cfg.range_noise_m,
        dropout_prob=cfg.dropout_prob,
        rng=np.random.default_rng(cfg.seed),
        max_extrapolation_s=cfg.max_extrapolation_s,
    )
    rest = start_pose(world)
    with Service(cfg.identity, cfg.session, host_clock=cfg.host_clock) as svc:
        truth = svc.subscribe_latest(SIM_TRUTH)
        counts = _SourceCounts()

        def scan_source(t_ns: int) -> I64:
            msg = truth.latest()
            try:
                codes = scene.codes(t_ns, rest if msg is None else pose_of_truth(msg))
            except Exception as e:  # never let a bad pose stop the server's worker
                counts.errors += 1
                svc.warn.warning("scan_source", f"ray casting failed: {e}", svc.clock.now_ns())
                return np.full(params.n_steps, CODE_MEASUREMENT_ERROR, dtype=np.int64)
            counts.scans += 1
            counts.from_truth += msg is not None
            return codes

        def device() -> ScipDevice:
            return ScipDevice(
                params=params, scan_source=scan_source, boot_ns=svc.clock.now_ns(),
                clock_offset_ms=cfg.clock_offset_ms, clock_skew_ppm=cfg.clock_skew_ppm,
            )

        server: ScipServer | ScipPtyServer
        if cfg.pty:
            server = ScipPtyServer(device, clock=svc.clock)
        else:
            assert cfg.port is not None
            server = ScipServer(device, host=cfg.host, port=cfg.port, clock=svc.clock)
        try:
            server.open()
        except OSError as e:
            svc.log.error("cannot serve the laser: %s", e)
            return 1
        endpoint = server.path if isinstance(server, ScipPtyServer) else (
            f"tcp://{cfg.host}:{server.port}")
        svc.log.info("serving %s (SCIP 2.0) on %s, world %s", params.model, endpoint, world.name)
        assert server.device is not None
        dev = server.device

        def stats() -> LaserSimStats:
            return LaserSimStats(
                endpoint=endpoint,
                model=params.model,
                world=world.name,
                scan_boot_ns=dev.boot_ns,
                scan_rpm=params.scan_rpm,
                scans=counts.scans,
                scans_from_truth=counts.from_truth,
                source_errors=counts.errors,
                pose="start" if truth.latest() is None else "truth",
                clients_served=server.clients_served,
                streaming=dev.streaming,
            )

        svc.set_stats(stats)
        try:
            return svc.run()
        finally:
            server.close()


def run_fleet(cfg: LaserSimConfig) -> int:
    """A laser per `[[vehicles]]` entry, each seeing the world and every other vehicle."""
    world = load_world(cfg.world)
    params = DKB_SIM_LASER
    rest = start_pose(world)
    fleet = cfg.fleet()
    with Service(cfg.identity, cfg.session, host_clock=cfg.host_clock) as svc:
        lock = threading.Lock()
        truths: dict[str, SimTruth] = {}  # every vehicle's newest truth, by vehicle name

        names: dict[str, str] = {}  # key -> vehicle, parsed once per key (100 Hz x N)

        def on_truth(msg: SimTruth, key: str) -> None:
            name = names.get(key)
            if name is None:
                name = names[key] = parse_key(key).vehicle
            with lock:
                old = truths.get(name)
                if old is None or msg.stamp_ns >= old.stamp_ns:
                    truths[name] = msg

        svc.subscribe(SIM_TRUTH, on_truth, vehicle="*")
        servers: list[ScipServer] = []
        counts = [_SourceCounts() for _ in fleet]

        def scan_source_of(i: int, scene: LaserScene) -> Callable[[int], I64]:
            name = fleet[i].name

            def scan_source(t_ns: int) -> I64:
                with lock:
                    own = truths.get(name)
                    seen = dict(truths)
                try:
                    others = other_vehicles(
                        seen, name, radius_m=cfg.vehicle_radius_m,
                        height_m=cfg.vehicle_height_m,
                        max_extrapolation_s=cfg.max_extrapolation_s)
                    codes = scene.codes(t_ns, rest if own is None else pose_of_truth(own),
                                        others)
                except Exception as e:  # never let a bad pose stop the server's worker
                    counts[i].errors += 1
                    svc.warn.warning(f"scan_source/{name}", f"{name}: ray casting failed: {e}",
                                     svc.clock.now_ns())
                    return np.full(params.n_steps, CODE_MEASUREMENT_ERROR, dtype=np.int64)
                counts[i].scans += 1
                counts[i].from_truth += own is not None
                return codes

            return scan_source

        def device_of(source: Callable[[int], I64]) -> Callable[[], ScipDevice]:
            def device() -> ScipDevice:
                return ScipDevice(
                    params=params, scan_source=source, boot_ns=svc.clock.now_ns(),
                    clock_offset_ms=cfg.clock_offset_ms, clock_skew_ppm=cfg.clock_skew_ppm,
                )
            return device

        def stats_of(i: int, server: ScipServer, endpoint: str) -> Callable[[], LaserSimStats]:
            name = fleet[i].name

            def stats() -> LaserSimStats:
                dev = server.device
                assert dev is not None
                with lock:
                    pose = "truth" if name in truths else "start"
                return LaserSimStats(
                    endpoint=endpoint, model=params.model, world=world.name,
                    scan_boot_ns=dev.boot_ns, scan_rpm=params.scan_rpm,
                    scans=counts[i].scans, scans_from_truth=counts[i].from_truth,
                    source_errors=counts[i].errors, pose=pose,
                    clients_served=server.clients_served, streaming=dev.streaming,
                )

            return stats

        try:
            for i, hl in enumerate(fleet):
                scene = LaserScene(
                    world, params,
                    mount_offset_m=cfg.mount_offset_m,
                    mount_rotation=rotation_from_rpy_deg(cfg.mount_rpy_deg),
                    range_noise_m=cfg.range_noise_m,
                    dropout_prob=cfg.dropout_prob,
                    rng=np.random.default_rng(hl.seed),
                    max_extrapolation_s=cfg.max_extrapolation_s,
                )
                server = ScipServer(device_of(scan_source_of(i, scene)), host=cfg.host,
                                    port=hl.port, clock=svc.clock)
                try:
                    server.open()
                except OSError as e:
                    svc.log.error("%s: cannot serve the laser on port %d: %s", hl.name, hl.port,
                                  e)
                    return 1
                servers.append(server)
                endpoint = f"tcp://{cfg.host}:{server.port}"
                svc.log.info("%s: serving %s (SCIP 2.0) on %s, world %s", hl.name,
                             params.model, endpoint, world.name)
                if hl.name == cfg.identity.vehicle:
                    svc.set_stats(stats_of(i, server, endpoint))
                else:
                    svc.host(hl.name, stats_of(i, server, endpoint))
            return svc.run()
        finally:
            for server in servers:
                server.close()
