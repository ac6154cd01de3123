"""vehicle_sim's config (the world is checked at load) and its typed stats."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

from dkb_common.config import ConfigError, load_config
from dkb_common.sim.vehicle_model import TrueState
from dkb_common.sim.world import load_world
from dkb_common.wire.messages import ServiceStatus, decode, encode
from dkb_common.wire.topology import SIM_TRUTH
from services.sim.autopilot_emulator import EmulatorStats
from services.sim.vehicle_sim import (
    MAV_DISTANCE_SENSOR_LASER,
    RangefinderConfig,
    VehicleSimConfig,
    emulator_config,
    executor_sonar_tables,
    range_provider,
    sim_stats,
)

WALL = """
[world]
name = "w"
bounds_min_m = [-1.0, -5.0, 0.0]
bounds_max_m = [3.2, 5.0, 3.0]

[start]
position_m = [0.0, 0.0, 0.9]
yaw_deg = 0.0

[[box]]
name = "wall"
min_m = [3.0, -5.0, 0.0]
max_m = [%s]
"""


def write_config(tmp_path: Path, world: str, **keys: object) -> Path:
    extra = "".join(f"{k} = {v}\n" for k, v in keys.items())
    path = tmp_path / "vehicle_sim.toml"
    path.write_text(f'port = 14550\nworld = "{world}"\n{extra}'
                    '[identity]\nfleet = "t"\nvehicle = "v1"\n')
    return path


@pytest.mark.parametrize(
    ("world_text", "problem"),
    [
        (None, "cannot read world file"),
        ("[world\nname = 1", "not valid TOML"),
        (WALL % "3.2, 5.0", "box"),  # two numbers
        (WALL % "2.0, 5.0, 3.0", "box"),  # max below min
    ],
)
def test_bad_world_is_a_config_error(
    tmp_path: Path, world_text: str | None, problem: str
) -> None:
    """A missing world file, a TOML error or a bad box is a ConfigError naming the config file,
    the `world` key, the world file and the problem (so `dkb run` prints one line, exit 2)."""
    world = tmp_path / "room.toml"
    if world_text is not None:
        world.write_text(world_text)
    cfg_path = write_config(tmp_path, str(world))
    with pytest.raises(ConfigError) as err:
        load_config(VehicleSimConfig, str(cfg_path), defaults=["identity.name=vehicle_sim"])
    text = str(err.value)
    assert str(cfg_path) in text and "world: " in text and str(world) in text
    assert problem in text
    assert "\n" not in text


def test_unknown_world_names_the_shipped_worlds(tmp_path: Path) -> None:
    """A world that is neither a readable file nor a shipped name: the error names the file
    and says that a world file path or one of the shipped names A, B, wall is accepted."""
    cfg_path = write_config(tmp_path, "nowhere")
    with pytest.raises(ConfigError) as err:
        load_config(VehicleSimConfig, str(cfg_path), defaults=["identity.name=vehicle_sim"])
    text = str(err.value)
    assert "world: nowhere: cannot read world file" in text
    assert "a world file path or a shipped world name: A, B, wall" in text
    assert "\n" not in text


def test_bad_world_file_does_not_list_the_shipped_worlds(tmp_path: Path) -> None:
    """A world file that exists but is bad is reported as bad, without the shipped names."""
    world = tmp_path / "room.toml"
    world.write_text("[world\nname = 1")
    with pytest.raises(ConfigError) as err:
        load_config(VehicleSimConfig, str(write_config(tmp_path, str(world))),
                    defaults=["identity.name=vehicle_sim"])
    assert "not valid TOML" in str(err.value) and "shipped" not in str(err.value)


def test_good_world_file_loads(tmp_path: Path) -> None:
    """A valid world file is accepted and gives the emulator its start pose."""
    world = tmp_path / "room.toml"
    world.write_text(WALL % "3.2, 5.0, 3.0")
    cfg = load_config(VehicleSimConfig, str(write_config(tmp_path, str(world))),
                      defaults=["identity.name=vehicle_sim"])
    emu = emulator_config(cfg, cfg.load_world())
    assert emu.initial_position_m == (0.0, 0.0, 0.9) and emu.port == 14550


def test_truth_rate_checked_against_the_topic(tmp_path: Path) -> None:
    """truth_hz below what keeps sim/truth fresh is a config error naming the key."""
    lo = SIM_TRUTH.min_rate_hz
    assert lo is not None
    with pytest.raises(ConfigError, match="truth_hz"):
        load_config(VehicleSimConfig, str(write_config(tmp_path, "B", truth_hz=lo / 2)),
                    defaults=["identity.name=vehicle_sim"])
    load_config(VehicleSimConfig, str(write_config(tmp_path, "B", truth_hz=math.ceil(lo))),
                defaults=["identity.name=vehicle_sim"])


def test_stats_from_the_emulator(tmp_path: Path) -> None:
    """The emulator's counters become typed stats that travel in a ServiceStatus."""
    cfg = load_config(VehicleSimConfig, str(write_config(tmp_path, "B", flavour='"px4"')),
                      defaults=["identity.name=vehicle_sim"])
    emu = EmulatorStats(mode="OFFBOARD", armed=True, custom_mode=6 << 16, setpoints_accepted=9,
                        setpoints_rejected=3, rejected_by_reason={"bad_frame": 1,
                                                                  "non_finite": 2},
                        bad_data=0, unknown=0, ignored=0, not_for_us=0, peer_heartbeats=1,
                        commands={}, physics_steps=10)
    st = sim_stats(cfg, load_world("B"), emu, collisions=2)
    assert (st.world, st.flavour, st.mavlink, st.mode, st.armed) == (
        "B", "px4", "udpin:127.0.0.1:14550", "OFFBOARD", True)
    assert (st.rejected_bad_frame, st.rejected_non_finite, st.rejected_wrong_mode) == (1, 2, 0)
    assert st.collisions == 2
    status = ServiceStatus(service="vehicle_sim", source="v1/vehicle_sim", seq=0, stamp_ns=1,
                           uptime_s=1.0, loops=(), inputs=(), stats=st)
    back = decode(encode(status), ServiceStatus).stats
    assert back is not None and back._to_wire() == st._to_wire()


UP = "[[rangefinder]]\nmavlink_id = 1\n[[rangefinder]]\nmavlink_id = 2\norientation = 24\n"


def sim_config(tmp_path: Path, tail: str = "", **keys: object) -> VehicleSimConfig:
    path = write_config(tmp_path, "B", **keys)
    path.write_text(path.read_text() + tail)
    return load_config(VehicleSimConfig, str(path), defaults=["identity.name=vehicle_sim"])


def test_downward_laser_by_default(tmp_path: Path) -> None:
    """By default the vehicle flies the backward sonar (id 0) and a downward laser (id 1,
    PITCH_270, type LASER, 0.1-12 m, 3.6 deg, 50 Hz); the emulator sends both."""
    emu = emulator_config(cfg := sim_config(tmp_path), cfg.load_world())
    sonar, down = emu.distance_sensors
    assert (sonar.sensor_id, sonar.orientation) == (0, 4)
    assert (down.sensor_id, down.orientation, down.sensor_type) == (
        1, 25, MAV_DISTANCE_SENSOR_LASER)
    assert (down.min_distance_m, down.max_distance_m, down.rate_hz) == (0.1, 12.0, 50.0)
    assert math.degrees(down.horizontal_fov_rad) == pytest.approx(3.6)


def test_rangefinders_read_floor_and_ceiling(tmp_path: Path) -> None:
    """In world B at 0.7 m the downward laser (5 cm under the frame) reads 0.65 m to the
    floor and an upward one 1.1 m - 0.05 m to the ceiling; the sonar sees the wall behind."""
    cfg = sim_config(tmp_path, UP.replace("orientation = 24", "orientation = 24\n"
                                          "offset_m = [0.0, 0.0, 0.05]"))
    world = cfg.load_world()
    read = range_provider(cfg, world)
    sensors = {ds.sensor_id: ds for ds in emulator_config(cfg, world).distance_sensors}
    state = TrueState(position_m=(3.45, 2.4, 0.7), yaw_rad=0.0)
    assert read(sensors[1], state) == pytest.approx(0.65)
    assert read(sensors[2], state) == pytest.approx(1.05)
    assert read(sensors[0], TrueState(position_m=(1.0, 0.95, 0.9))) == pytest.approx(1.0)


def test_executor_sonar_tables_match_the_sensors(tmp_path: Path) -> None:
    """The executor's [[sonar]] entries name each sensor's id, orientation and offset, and
    the shipped deploy/sim/velocity_executor.toml holds the same ones."""
    from dkb_common.core.rangefinder import SonarConfig  # the executor's entry type
    tables = executor_sonar_tables(sim_config(tmp_path, UP))
    assert [(t["sensor_id"], t["mavlink_id"], t["orientation"]) for t in tables] == [
        ("sonar", 0, 4), ("range_down", 1, 25), ("range_up", 2, 24)]
    for t in tables:
        SonarConfig(**{**t, "mount_offset_m": tuple(t["mount_offset_m"])})
    deploy = Path(__file__).resolve().parents[2] / "deploy" / "sim"
    shipped = tomllib.loads((deploy / "velocity_executor.toml").read_text())["sonar"]
    assert shipped == executor_sonar_tables(sim_config(tmp_path))


@pytest.mark.parametrize(
    ("tail", "problem"),
    [("[[rangefinder]]\norientation = 99\n", "orientation: 99 has no supported ray"),
     ("[[rangefinder]]\nmavlink_id = 0\n", "mavlink_id used twice"),
     ("[[rangefinder]]\nfov_deg = 0.0\n", "fov_deg"),
     ("[[rangefinder]]\nmin_m = 5.0\nmax_m = 1.0\n", "max_m")],
)
def test_bad_rangefinder_is_a_config_error(tmp_path: Path, tail: str, problem: str) -> None:
    """A rangefinder without a ray direction, a shared id or a bad range is refused by name."""
    with pytest.raises(ConfigError, match="rangefinder") as err:
        sim_config(tmp_path, tail)
    assert problem in str(err.value)


def test_rangefinder_defaults_are_the_lidar() -> None:
    """The defaults are the datasheet figures of the altitude lidar (TFmini Plus) at 50 Hz."""
    rf = RangefinderConfig()
    assert (rf.orientation, rf.min_m, rf.max_m, rf.fov_deg, rf.hz) == (25, 0.1, 12.0, 3.6, 50.0)


def test_emulator_refuses_two_sensors_with_one_id() -> None:
    """Two DISTANCE_SENSOR streams with one id could not be told apart: refused by name."""
    from services.sim.autopilot_emulator import DistanceSensorConfig, EmulatorConfig
    with pytest.raises(ValueError, match="distance_sensors: sensor_id used twice"):
        EmulatorConfig(distance_sensors=(DistanceSensorConfig(), DistanceSensorConfig()))
