"""The one static table of services: name (as in `dkb run NAME`) -> module, config class and
run function. A service's module is imported only when that service is asked for, so an
onboard computer never imports the simulators."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from dkb_common.config import ServiceConfig


@dataclass(frozen=True, kw_only=True)
class ServiceEntry:
    name: str
    module: str
    config_class: str
    run_function: str

    def load(self) -> tuple[type[ServiceConfig], Callable[[Any], int]]:
        """The config class and run function, importing the module."""
        mod = importlib.import_module(self.module)
        config_cls = getattr(mod, self.config_class)
        run_fn = getattr(mod, self.run_function)
        if not (isinstance(config_cls, type) and issubclass(config_cls, ServiceConfig)):
            raise TypeError(f"{self.module}.{self.config_class}: not a ServiceConfig")
        return config_cls, run_fn


def _e(name: str, module: str, config_class: str, run_function: str) -> ServiceEntry:
    return ServiceEntry(
        name=name, module=module, config_class=config_class, run_function=run_function
    )


SERVICES: dict[str, ServiceEntry] = {
    e.name: e
    for e in (
        _e("sensor_publisher", "services.onboard.sensor_publisher", "SensorPublisherConfig",
           "run_sensor_publisher"),
        _e("velocity_executor", "services.onboard.velocity_executor", "VelocityExecutorConfig",
           "run_velocity_executor"),
        _e("boundary", "services.base.boundary_service", "BoundaryConfig", "run_boundary"),
        _e("joystick", "services.base.joystick", "JoystickConfig", "run_joystick"),
        _e("vehicle_sim", "services.sim.vehicle_sim", "VehicleSimConfig", "run_vehicle_sim"),
        _e("laser_sim", "services.sim.laser_sim", "LaserSimConfig", "run_laser_sim"),
        _e("haptic_sim", "services.sim.haptic_sim", "HapticSimConfig", "run_haptic_sim"),
        _e("link_sim", "services.sim.link_sim", "LinkSimConfig", "run_link_sim"),
        _e("echo", "services.echo", "EchoConfig", "run_echo"),
        _e("zenoh_router", "services.zenoh_router", "ZenohRouterConfig", "run_zenoh_router"),
    )
}
