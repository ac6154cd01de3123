"""`vehicle_sim`: the flight controller stand-in as a `dkb run` service.

An AutopilotEmulator (MAVLink on udpin 127.0.0.1:PORT, physics dkb_common/sim/vehicle_model.py)
flies in a world (dkb_common/sim/world.py); its backward ultrasonic sensor and its laser
rangefinders (by default one looking down at the floor, an altitude lidar) ray cast the world
from the true pose; the ground truth is published as SimTruth on `sim/truth`.

With `[[vehicles]]` one process hosts a fleet in one shared world: one emulator per vehicle
(its own MAVLink port and system id), all stepped in lock-step by one physics worker; every
vehicle is a body (dkb_common/sim/movers.py) that the others' rangefinders see, and each
vehicle's truth, liveliness and status go out under its own keys.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from dkb_common.config import ServiceConfig, check_chunk
from dkb_common.core.frames import Vec3, body_to_world
from dkb_common.core.rangefinder import sonar_geometry
from dkb_common.protocols.mavlink import (
    MAV_DISTANCE_SENSOR_ULTRASOUND,
    MAV_SENSOR_ROTATION_PITCH_90,
    MAV_SENSOR_ROTATION_PITCH_270,
    MAV_SENSOR_ROTATION_YAW_180,
    Flavour,
    check_flavour,
    mode_names,
)
from dkb_common.sim.autopilot import AutopilotParams, SetpointVerdict
from dkb_common.sim.movers import NO_MOVERS, Movers, Scene
from dkb_common.sim.vehicle_model import TrueState, VehicleModelParams
from dkb_common.sim.world import SHIPPED_WORLDS, Rays, World, load_world
from dkb_common.wire.messages import SimTruth
from dkb_common.wire.status import VehicleSimStats
from dkb_common.wire.topology import SIM_TRUTH
from services.runtime import Service
from services.sim.autopilot_emulator import (
    AutopilotEmulator,
    DistanceSensorConfig,
    EmulatorConfig,
    EmulatorGroup,
    EmulatorStats,
    RangeProvider,
)

INITIAL_MODE: dict[Flavour, str] = {"px4": "POSCTL", "ardupilot": "GUIDED"}
SONAR_CONE_RINGS = 2  # rings of rays inside the beam besides the axis
SONAR_CONE_AZIMUTHS = 8  # rays per ring
MAV_DISTANCE_SENSOR_LASER = 0  # MAV_DISTANCE_SENSOR
RANGEFINDER_CONE_RINGS = 1  # a narrow laser beam: the axis and one ring at its edge


def _finite_vec3(name: str, v: tuple[float, ...]) -> None:
    if len(v) != 3 or not all(math.isfinite(c) for c in v):
        raise ValueError(f"{name}: expected 3 finite numbers, got {list(v)!r}")


@dataclass(frozen=True, kw_only=True)
class RangefinderConfig:
    """One laser rangefinder (`[[rangefinder]]`), sent as DISTANCE_SENSOR type LASER.

    The defaults are a downward altitude lidar like the Benewake TFmini Plus (datasheet:
    0.1-12 m, 3.6 deg field of view, 1-1000 Hz frame rate), read at 50 Hz.
    """

    mavlink_id: int = 1  # DISTANCE_SENSOR.id (the backward sonar is 0)
    orientation: int = MAV_SENSOR_ROTATION_PITCH_270  # 25 down; 24 (PITCH_90) up
    min_m: float = 0.1
    max_m: float = 12.0
    fov_deg: float = 3.6  # full beam angle; the nearest echo inside the beam is reported
    hz: float = 50.0
    noise_m: float = 0.0  # gaussian sigma added to echoes
    offset_m: tuple[float, float, float] = (0.0, 0.0, -0.05)  # body FLU: under the frame

    def __post_init__(self) -> None:
        if not 0 <= self.mavlink_id <= 255:
            raise ValueError(f"mavlink_id: {self.mavlink_id} not in [0, 255]")
        if sonar_geometry(self.orientation) is None:
            raise ValueError(f"orientation: {self.orientation} has no supported ray direction "
                             f"(e.g. {MAV_SENSOR_ROTATION_PITCH_270} down, "
                             f"{MAV_SENSOR_ROTATION_PITCH_90} up)")
        if not 0.0 <= self.min_m < self.max_m <= 655.0:
            raise ValueError(f"max_m: need 0 <= min_m < max_m <= 655, got {self.min_m}, "
                             f"{self.max_m}")
        if not (math.isfinite(self.fov_deg) and 0.0 < self.fov_deg < 180.0):
            raise ValueError(f"fov_deg: must be in (0, 180), got {self.fov_deg!r}")
        if not (math.isfinite(self.hz) and 0.0 < self.hz <= 1000.0):
            raise ValueError(f"hz: must be in (0, 1000], got {self.hz!r}")
        if not (math.isfinite(self.noise_m) and self.noise_m >= 0.0):
            raise ValueError(f"noise_m: must be finite and >= 0, got {self.noise_m!r}")
        _finite_vec3("offset_m", self.offset_m)


@dataclass(frozen=True, kw_only=True)
class VehicleEntry:
    """One vehicle of a fleet hosted in this world (`[[vehicles]]`); None: the default."""

    name: str  # its keys: dkb/<fleet>/<name>/...
    port: int | None = None  # MAVLink UDP port; default: the top-level port + its index
    system_id: int | None = None  # 1..255; default: 1 + its index (as PX4 multi-vehicle SITL)
    # default: the top-level start_position_m / start_yaw_deg, else the world's start
    start_position_m: tuple[float, float, float] | None = None
    start_yaw_deg: float | None = None
    seed: int | None = None  # default: the top-level seed + its index

    def __post_init__(self) -> None:
        check_chunk("name", self.name)
        if self.port is not None and not 1 <= self.port <= 65535:
            raise ValueError(f"port: {self.port} not in [1, 65535]")
        if self.system_id is not None and not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id: {self.system_id} not in [1, 255]")
        if self.start_position_m is not None:
            _finite_vec3("start_position_m", self.start_position_m)
        if self.start_yaw_deg is not None and not math.isfinite(self.start_yaw_deg):
            raise ValueError(f"start_yaw_deg: non-finite {self.start_yaw_deg!r}")
        if self.seed is not None and self.seed < 0:
            raise ValueError(f"seed: {self.seed} must be >= 0")


@dataclass(frozen=True, kw_only=True)
class HostedVehicle:
    """A `[[vehicles]]` entry with every default filled in."""

    name: str
    port: int
    system_id: int
    start_position_m: tuple[float, float, float]
    start_yaw_rad: float
    seed: int


@dataclass(frozen=True, kw_only=True)
class VehicleSimConfig(ServiceConfig):
    """vehicle_sim keys (units in the names; world frame NWU, body frame FLU)."""

    # UDP port the emulated autopilot binds on host (explicit: 1..65535); with [[vehicles]]
    # only the default of their ports (vehicle i: port + i)
    port: int | None = None
    host: str = "127.0.0.1"
    flavour: str = "ardupilot"
    world: str = "B"  # a shipped world name ("A", "B", "wall") or a world file path
    start_position_m: tuple[float, float, float] | None = None  # None: the world's start
    start_yaw_deg: float | None = None  # None: the world's start yaw
    initial_mode: str | None = None  # None: GUIDED (ardupilot) or POSCTL (px4)
    initial_armed: bool = True
    setpoint_timeout_ms: int | None = None  # None: PX4 1000, ArduPilot 3000
    px4_loss_mode: str = "LOITER"  # PX4 failsafe mode on set-point loss ("" stays)
    tau_s: float = 0.25
    a_max_m_s2: float = 2.0
    yaw_tau_s: float = 0.1
    vehicle_radius_m: float = 0.3
    physics_hz: float = 200.0
    telemetry_hz: float = 50.0  # LOCAL_POSITION_NED and ATTITUDE
    truth_hz: float = 100.0
    sonar: bool = True
    sonar_mavlink_id: int = 0  # DISTANCE_SENSOR.id
    sonar_min_m: float = 0.2
    sonar_max_m: float = 4.0
    sonar_fov_deg: float = 30.0
    sonar_noise_m: float = 0.0  # gaussian sigma added to echoes
    sonar_hz: float = 20.0
    sonar_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # body FLU
    # laser rangefinders; default: one downward (the floor); () flies none
    rangefinder: tuple[RangefinderConfig, ...] = (RangefinderConfig(),)
    seed: int = 0  # noise generator seed
    vehicle_height_m: float = 0.3  # each vehicle's body to the others: centre +- half of it
    # a fleet in one world; () flies the one vehicle of [identity]
    vehicles: tuple[VehicleEntry, ...] = ()

    def __post_init__(self) -> None:
        if self.port is None and not self.vehicles:
            raise ValueError("port: required (the UDP port the autopilot binds)")
        if self.port is not None and not 1 <= self.port <= 65535:
            raise ValueError(f"port: {self.port} not in [1, 65535]")
        if not self.host:
            raise ValueError("host: must not be empty")
        flavour = check_flavour(self.flavour)
        if not self.world:
            raise ValueError("world: must name a shipped world or a file")
        self.load_world()  # a missing or bad world file is a config error, before any start
        if self.start_position_m is not None:
            _finite_vec3("start_position_m", self.start_position_m)
        if self.start_yaw_deg is not None and not math.isfinite(self.start_yaw_deg):
            raise ValueError(f"start_yaw_deg: non-finite {self.start_yaw_deg!r}")
        if self.initial_mode is not None and self.initial_mode not in mode_names(flavour):
            raise ValueError(f"initial_mode: unknown {flavour} mode {self.initial_mode!r}")
        if self.setpoint_timeout_ms is not None and self.setpoint_timeout_ms <= 0:
            raise ValueError(f"setpoint_timeout_ms: must be > 0, got {self.setpoint_timeout_ms}")
        if self.px4_loss_mode and self.px4_loss_mode not in mode_names("px4"):
            raise ValueError(f"px4_loss_mode: unknown PX4 mode {self.px4_loss_mode!r}")
        for name in ("tau_s", "yaw_tau_s", "sonar_noise_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name}: must be finite and >= 0, got {value!r}")
        for name, hi in (("a_max_m_s2", 1e3), ("vehicle_radius_m", 10.0),
                         ("vehicle_height_m", 10.0),
                         ("physics_hz", 5000.0), ("telemetry_hz", 1000.0),
                         ("truth_hz", 1000.0), ("sonar_hz", 1000.0)):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value <= hi):
                raise ValueError(f"{name}: must be in (0, {hi}], got {value!r}")
        if not 0 <= self.sonar_mavlink_id <= 255:
            raise ValueError(f"sonar_mavlink_id: {self.sonar_mavlink_id} not in [0, 255]")
        if not 0.0 <= self.sonar_min_m < self.sonar_max_m <= 655.0:
            raise ValueError(
                f"sonar_max_m: need 0 <= sonar_min_m < sonar_max_m <= 655, got "
                f"{self.sonar_min_m}, {self.sonar_max_m}"
            )
        if not (math.isfinite(self.sonar_fov_deg) and 0.0 < self.sonar_fov_deg < 180.0):
            raise ValueError(f"sonar_fov_deg: must be in (0, 180), got {self.sonar_fov_deg!r}")
        _finite_vec3("sonar_offset_m", self.sonar_offset_m)
        ids = [r.mavlink_id for r in self.rangefinder] + ([self.sonar_mavlink_id] * self.sonar)
        if len(set(ids)) != len(ids):
            raise ValueError(f"rangefinder: mavlink_id used twice (sonar_mavlink_id included) "
                             f"in {ids}")
        SIM_TRUTH.check_rate(self.truth_hz, "truth_hz")
        if self.seed < 0:
            raise ValueError(f"seed: {self.seed} must be >= 0")
        self.fleet(self.load_world())

    def fleet(self, world: World) -> tuple[HostedVehicle, ...]:
        """The `[[vehicles]]` with their defaults; ValueError naming the entry (and the other
        one, for a shared name, port or system id, or two starts in collision)."""
        out: list[HostedVehicle] = []
        for i, v in enumerate(self.vehicles):
            where = f"vehicles[{i}] ({v.name!r})"
            port = v.port if v.port is not None else (
                self.port + i if self.port is not None else None)
            if port is None:
                raise ValueError(f"{where}.port: missing (no top-level port to default from)")
            if not 1 <= port <= 65535:
                raise ValueError(f"{where}.port: default {self.port} + {i} = {port} not in "
                                 f"[1, 65535]")
            yaw_deg = v.start_yaw_deg if v.start_yaw_deg is not None else self.start_yaw_deg
            hv = HostedVehicle(
                name=v.name, port=port,
                system_id=v.system_id if v.system_id is not None else 1 + i,
                start_position_m=(v.start_position_m or self.start_position_m
                                  or world.start_position_m),
                start_yaw_rad=math.radians(yaw_deg) if yaw_deg is not None
                else world.start_yaw_rad,
                seed=v.seed if v.seed is not None else self.seed + i)
            if hv.system_id > 255:
                raise ValueError(f"{where}.system_id: default 1 + {i} > 255; give it one")
            for j, other in enumerate(out):
                for key in ("name", "port", "system_id"):
                    if getattr(other, key) == getattr(hv, key):
                        raise ValueError(f"{where}.{key}: {getattr(hv, key)!r} is also "
                                         f"vehicles[{j}] ({other.name!r})'s")
                gap = body_movers(self, (other.start_position_m,)).clearance(
                    hv.start_position_m)
                if gap < self.vehicle_radius_m:
                    raise ValueError(
                        f"{where}.start_position_m: {list(hv.start_position_m)} is {gap:.3f} m "
                        f"from vehicles[{j}] ({other.name!r})'s body at "
                        f"{list(other.start_position_m)}, closer than vehicle_radius_m "
                        f"{self.vehicle_radius_m}: they would start in collision")
            out.append(hv)
        return tuple(out)

    @property
    def checked_flavour(self) -> Flavour:
        return check_flavour(self.flavour)

    def load_world(self) -> World:
        """The world named by `world`; ValueError naming the key, the file and the problem."""
        try:
            return load_world(self.world)
        except ValueError as e:  # WorldError, or a bad value inside the file
            if isinstance(e.__cause__, OSError):  # no such file: say what else is accepted
                raise ValueError(f"world: {e} (world takes a world file path or a shipped "
                                 f"world name: {', '.join(SHIPPED_WORLDS)})") from None
            raise ValueError(f"world: {e}") from None


# --------------------------------------------------------------------------- pure parts


def sonar_cone(fov_rad: float, rings: int = SONAR_CONE_RINGS) -> npt.NDArray[np.float64]:
    """Unit directions (sensor frame, axis +x) sampling a beam of full angle fov_rad."""
    dirs = [(1.0, 0.0, 0.0)]
    for ring in range(1, rings + 1):
        theta = 0.5 * fov_rad * ring / rings
        for k in range(SONAR_CONE_AZIMUTHS):
            phi = 2.0 * math.pi * k / SONAR_CONE_AZIMUTHS
            dirs.append(
                (math.cos(theta), math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi))
            )
    return np.array(dirs, dtype=np.float64)


class Beam:
    """One rangefinder's beam: `cone_body` holds its directions in the body frame (e.g.
    pointing backwards or down), turned with the heading only (the vehicle model is level,
    no roll or pitch); the world-frame rays are made again only when the heading changes."""

    def __init__(self, cone_body: npt.NDArray[np.float64], offset_body_m: Vec3,
                 max_m: float) -> None:
        self.cone_body = cone_body
        self.offset_body_m = offset_body_m
        self.max_m = max_m
        self._yaw = math.nan  # the heading of _rays (nan: none yet)
        self._rays: Rays | None = None

    def rays(self, yaw_rad: float) -> Rays:
        """The beam's rays in the world frame at heading yaw_rad."""
        if self._rays is None or yaw_rad != self._yaw:
            c, s = math.cos(yaw_rad), math.sin(yaw_rad)
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            self._rays = Rays.of(self.cone_body @ rot.T)
            self._yaw = yaw_rad
        return self._rays

    def range(self, world: World | Scene, state: TrueState) -> float:
        """Nearest echo (m) in the beam from the true pose; inf if none within max_m."""
        yaw = state.yaw_rad
        origin = np.add(state.position_m, body_to_world(self.offset_body_m, yaw))
        return float(world.raycast(origin, self.rays(yaw), self.max_m).min())


def rangefinder_cone(rf: RangefinderConfig) -> npt.NDArray[np.float64]:
    """The beam's unit directions in the body frame, axis along the sensor's orientation."""
    geometry = sonar_geometry(rf.orientation)
    assert geometry is not None  # checked by RangefinderConfig
    az, rotation = geometry
    c, s = math.cos(az), math.sin(az)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    cone = sonar_cone(math.radians(rf.fov_deg), RANGEFINDER_CONE_RINGS)
    return np.asarray(cone @ (rotation @ rz).T, dtype=np.float64)


def rangefinder_sensor(rf: RangefinderConfig) -> DistanceSensorConfig:
    """The DISTANCE_SENSOR the emulator sends for a laser rangefinder."""
    fov = math.radians(rf.fov_deg)
    return DistanceSensorConfig(
        sensor_id=rf.mavlink_id, orientation=rf.orientation,
        sensor_type=MAV_DISTANCE_SENSOR_LASER, min_distance_m=rf.min_m, max_distance_m=rf.max_m,
        horizontal_fov_rad=fov, vertical_fov_rad=fov, rate_hz=rf.hz,
    )


RANGEFINDER_NAMES = {MAV_SENSOR_ROTATION_PITCH_270: "down", MAV_SENSOR_ROTATION_PITCH_90: "up"}


def executor_sonar_tables(cfg: VehicleSimConfig) -> list[dict[str, Any]]:
    """The velocity executor's `[[sonar]]` entries for the rangefinders this vehicle flies.

    One per DISTANCE_SENSOR: the backward sonar as scan/sonar, each laser rangefinder as
    scan/range_<down|up|id>, with the sensor's id, orientation and mount offset.
    """
    tables: list[dict[str, Any]] = []
    if cfg.sonar:
        tables.append({"sensor_id": "sonar", "mavlink_id": cfg.sonar_mavlink_id,
                       "orientation": MAV_SENSOR_ROTATION_YAW_180,
                       "mount_offset_m": list(cfg.sonar_offset_m)})
    for rf in cfg.rangefinder:
        name = RANGEFINDER_NAMES.get(rf.orientation, str(rf.mavlink_id))
        tables.append({"sensor_id": f"range_{name}", "mavlink_id": rf.mavlink_id,
                       "orientation": rf.orientation, "mount_offset_m": list(rf.offset_m)})
    return tables


def emulator_config(
    cfg: VehicleSimConfig, world: World, vehicle: HostedVehicle | None = None
) -> EmulatorConfig:
    """The emulator's config from the service's keys and the world's start pose (or a hosted
    vehicle's port, system id and start)."""
    flavour = cfg.checked_flavour
    position = cfg.start_position_m or world.start_position_m
    yaw = math.radians(cfg.start_yaw_deg) if cfg.start_yaw_deg is not None else world.start_yaw_rad
    port = cfg.port
    system_id = 1
    if vehicle is not None:
        position, yaw = vehicle.start_position_m, vehicle.start_yaw_rad
        port, system_id = vehicle.port, vehicle.system_id
    assert port is not None  # checked by VehicleSimConfig
    sonar = (
        DistanceSensorConfig(
            sensor_id=cfg.sonar_mavlink_id,
            orientation=MAV_SENSOR_ROTATION_YAW_180,
            sensor_type=MAV_DISTANCE_SENSOR_ULTRASOUND,
            min_distance_m=cfg.sonar_min_m,
            max_distance_m=cfg.sonar_max_m,
            horizontal_fov_rad=math.radians(cfg.sonar_fov_deg),
            vertical_fov_rad=math.radians(cfg.sonar_fov_deg),
            rate_hz=cfg.sonar_hz,
        )
        if cfg.sonar
        else None
    )
    sensors = ((sonar,) if sonar is not None else ()) + tuple(
        rangefinder_sensor(rf) for rf in cfg.rangefinder)
    return EmulatorConfig(
        autopilot=AutopilotParams(
            flavour=flavour,
            setpoint_timeout_ms=cfg.setpoint_timeout_ms,
            px4_loss_mode=cfg.px4_loss_mode,
            initial_mode=cfg.initial_mode or INITIAL_MODE[flavour],
            initial_armed=cfg.initial_armed,
        ),
        vehicle=VehicleModelParams(tau_s=cfg.tau_s, a_max_m_s2=cfg.a_max_m_s2,
                                   yaw_tau_s=cfg.yaw_tau_s),
        distance_sensors=sensors,
        host=cfg.host,
        port=port,
        system_id=system_id,
        physics_rate_hz=cfg.physics_hz,
        telemetry_rate_hz=cfg.telemetry_hz,
        initial_position_m=(float(position[0]), float(position[1]), float(position[2])),
        initial_yaw_rad=yaw,
    )


def body_movers(cfg: VehicleSimConfig, centres_m: Any) -> Movers:
    """Vehicles' bodies at their centres (M, 3): vehicle_radius_m, vehicle_height_m tall."""
    return Movers.of(centres_m, radius_m=cfg.vehicle_radius_m,
                     half_height_m=0.5 * cfg.vehicle_height_m)


def range_provider(
    cfg: VehicleSimConfig,
    world: World,
    *,
    seed: int | None = None,
    others: Callable[[], Movers] | None = None,
) -> RangeProvider:
    """What each DISTANCE_SENSOR reads: its beam ray cast in the world from the true pose,
    and at `others()` (the other vehicles' bodies now) when given."""
    cone = -sonar_cone(math.radians(cfg.sonar_fov_deg))  # axis -x: backwards
    rng = np.random.default_rng(cfg.seed if seed is None else seed)
    # DISTANCE_SENSOR.id -> (beam, noise sigma)
    beams = {cfg.sonar_mavlink_id: (Beam(cone, cfg.sonar_offset_m, cfg.sonar_max_m),
                                    cfg.sonar_noise_m)}
    for rf in cfg.rangefinder:
        beams[rf.mavlink_id] = (Beam(rangefinder_cone(rf), rf.offset_m, rf.max_m), rf.noise_m)

    def read(ds: DistanceSensorConfig, state: TrueState) -> float | None:
        beam, noise_m = beams[ds.sensor_id]
        scene: World | Scene = world if others is None else Scene(world=world, movers=others())
        d = beam.range(scene, state)
        if math.isfinite(d) and noise_m > 0.0:
            d = max(0.0, d + float(rng.normal(0.0, noise_m)))
        return d

    return read


# --------------------------------------------------------------------------- service


def sim_stats(
    cfg: VehicleSimConfig, world: World, st: EmulatorStats, collisions: int, *,
    port: int | None = None, vehicle_collisions: int = 0,
) -> VehicleSimStats:
    """The status record from the emulator's counters (a hosted vehicle's `port`)."""
    rejected = st.rejected_by_reason
    return VehicleSimStats(
        world=world.name,
        flavour=cfg.checked_flavour,
        mavlink=f"udpin:{cfg.host}:{cfg.port if port is None else port}",
        mode=st.mode,
        armed=st.armed,
        setpoints_accepted=st.setpoints_accepted,
        setpoints_rejected=st.setpoints_rejected,
        rejected_bad_frame=rejected.get(SetpointVerdict.BAD_FRAME.value, 0),
        rejected_bad_type_mask=rejected.get(SetpointVerdict.BAD_TYPE_MASK.value, 0),
        rejected_non_finite=rejected.get(SetpointVerdict.NON_FINITE.value, 0),
        rejected_wrong_mode=rejected.get(SetpointVerdict.WRONG_MODE.value, 0),
        collisions=collisions,
        vehicle_collisions=vehicle_collisions,
    )


def run_vehicle_sim(cfg: VehicleSimConfig) -> int:
    if cfg.vehicles:
        return run_fleet(cfg)
    world = cfg.load_world()
    emu_cfg = emulator_config(cfg, world)
    sonar_range = range_provider(cfg, world)
    with Service(cfg.identity, cfg.session, host_clock=cfg.host_clock) as svc:
        emu = AutopilotEmulator(emu_cfg, clock=svc.clock, range_provider=sonar_range)
        truth_out = svc.publisher(SIM_TRUTH)
        collisions = [0, 0]  # episodes, and 1 while in collision (truth thread only writes)

        def publish_truth(_now_ns: int) -> None:
            t_ns, state = emu.truth_stamped()
            cmd = emu.command()
            clearance = world.clearance(state.position_m)
            collision = clearance < cfg.vehicle_radius_m
            if collision and not collisions[1]:
                collisions[0] += 1
                svc.log.warning("collision at %s (clearance %.3f m)", state.position_m, clearance)
            collisions[1] = int(collision)
            truth_out.put(
                SimTruth(
                    source=svc.source,
                    seq=truth_out.next_seq(),
                    stamp_ns=max(0, t_ns),
                    position_world_m=np.array(state.position_m),
                    velocity_world_m_s=np.array(state.velocity_m_s),
                    yaw_rad=state.yaw_rad,
                    clearance_m=clearance,
                    collision=collision,
                    cmd_velocity_world_m_s=np.array(cmd.v_world_m_s),
                )
            )

        svc.every(cfg.truth_hz, publish_truth, name="truth")
        svc.set_stats(lambda: sim_stats(cfg, world, emu.stats(), collisions[0]))
        emu.open()
        svc.log.info("autopilot emulator (%s) on udpin:%s:%d in world %s",
                     cfg.flavour, cfg.host, emu.port, world.name)
        try:
            return svc.run()
        finally:
            emu.close()


# --------------------------------------------------------------------------- a fleet


def vehicle_clearances(cfg: VehicleSimConfig, positions_m: Any) -> npt.NDArray[np.float64]:
    """Each vehicle's centre to the nearest other vehicle's body (N,); inf alone."""
    p = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
    each = body_movers(cfg, p).clearances_each(p)
    np.fill_diagonal(each, np.inf)
    return np.asarray(each.min(axis=1) if p.shape[0] else np.zeros(0), dtype=np.float64)


class FleetBodies:
    """Every hosted vehicle's body, refreshed by the physics worker after each step of all;
    `others(i)` is what vehicle i's rangefinders see besides the world (built when read)."""

    def __init__(self, cfg: VehicleSimConfig, n: int) -> None:
        self._cfg = cfg
        self._positions: Any = np.zeros((0, 3))
        self._all: Movers | None = NO_MOVERS
        self._others: list[Movers | None] = [None] * n

    def refresh(self, positions_m: Any) -> None:
        self._positions = positions_m
        self._all = None
        self._others = [None] * len(self._others)

    def others(self, i: int) -> Movers:
        got = self._others[i]
        if got is None:
            if self._all is None:
                self._all = body_movers(self._cfg, self._positions)
            got = self._all.without(i) if len(self._all) > 1 else NO_MOVERS
            self._others[i] = got
        return got


@dataclass(kw_only=True)
class _Episodes:
    """One vehicle's collision episodes (the truth loop only writes)."""

    world: int = 0
    vehicles: int = 0
    in_world: bool = False
    in_vehicle: bool = False


def run_fleet(cfg: VehicleSimConfig) -> int:
    """Every `[[vehicles]]` entry in one world, stepped by one physics worker."""
    world = cfg.load_world()
    fleet = cfg.fleet(world)
    bodies = FleetBodies(cfg, len(fleet))
    with Service(cfg.identity, cfg.session, host_clock=cfg.host_clock) as svc:
        emus = [
            AutopilotEmulator(
                emulator_config(cfg, world, hv), clock=svc.clock, stepped=True,
                range_provider=range_provider(
                    cfg, world, seed=hv.seed,
                    others=functools.partial(bodies.others, i)))
            for i, hv in enumerate(fleet)
        ]
        group = EmulatorGroup(
            emus, physics_rate_hz=cfg.physics_hz, clock=svc.clock,
            between=lambda _now: bodies.refresh([e.truth().position_m for e in emus]))
        outs = [svc.publisher(SIM_TRUTH, vehicle=hv.name) for hv in fleet]
        episodes = [_Episodes() for _ in fleet]
        lock = threading.Lock()  # the truth loop's counters against status replies

        def publish_truths(_now_ns: int) -> None:
            snaps = [(e.truth_stamped(), e.command()) for e in emus]
            pos = np.array([s.position_m for (_, s), _ in snaps])
            near = vehicle_clearances(cfg, pos)
            clearances = world.clearances(pos).tolist()  # every vehicle's in one call
            for i, (hv, ((t_ns, state), cmd)) in enumerate(zip(fleet, snaps, strict=True)):
                clearance = clearances[i]
                collision = clearance < cfg.vehicle_radius_m
                v_collision = bool(near[i] < cfg.vehicle_radius_m)
                ep = episodes[i]
                with lock:
                    if collision and not ep.in_world:
                        ep.world += 1
                        svc.log.warning("%s: collision at %s (clearance %.3f m)", hv.name,
                                        state.position_m, clearance)
                    if v_collision and not ep.in_vehicle:
                        ep.vehicles += 1
                        svc.log.warning("%s: collision with another vehicle at %s (%.3f m "
                                        "from its body)", hv.name, state.position_m, near[i])
                    ep.in_world, ep.in_vehicle = collision, v_collision
                out = outs[i]
                out.put(SimTruth(
                    source=f"{hv.name}/{cfg.identity.name}",
                    seq=out.next_seq(),
                    stamp_ns=max(0, t_ns),
                    position_world_m=np.array(state.position_m),
                    velocity_world_m_s=np.array(state.velocity_m_s),
                    yaw_rad=state.yaw_rad,
                    clearance_m=clearance,
                    collision=collision,
                    cmd_velocity_world_m_s=np.array(cmd.v_world_m_s),
                    vehicle_clearance_m=float(near[i]),
                    vehicle_collision=v_collision,
                ))

        def stats_of(i: int) -> Callable[[], VehicleSimStats]:
            def stats() -> VehicleSimStats:
                with lock:
                    world_eps, vehicle_eps = episodes[i].world, episodes[i].vehicles
                return sim_stats(cfg, world, emus[i].stats(), world_eps, port=fleet[i].port,
                                 vehicle_collisions=vehicle_eps)
            return stats

        svc.every(cfg.truth_hz, publish_truths, name="truth")
        for i, hv in enumerate(fleet):
            if hv.name == cfg.identity.vehicle:
                svc.set_stats(stats_of(i))
            else:
                svc.host(hv.name, stats_of(i))
        group.open()
        for hv, emu in zip(fleet, emus, strict=True):
            svc.log.info("%s: autopilot emulator (%s, system id %d) on udpin:%s:%d in world %s",
                         hv.name, cfg.flavour, hv.system_id, cfg.host, emu.port, world.name)
        try:
            return svc.run()
        finally:
            group.close()
