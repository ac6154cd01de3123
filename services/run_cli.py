"""`dkb run <service> --config FILE [--set KEY=VALUE ...]`: load a service's config and run it.

A service registers itself with `dkb_common.config.register_service` in its module; that module
is listed in SERVICE_MODULES so it is imported only when its service is asked for.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from dkb_common.config import (
    ConfigError,
    ServiceConfig,
    ServiceEntry,
    load_config,
    register_service,
    registered_services,
)
from dkb_common.messages import VehicleState
from services.runtime import Service

EXIT_USAGE = 2

# service name -> module that registers it (imported on demand)
SERVICE_MODULES: dict[str, str] = {
    "echo": "services.run_cli",
    "sensor_publisher": "services.onboard.sensor_publisher",
    "velocity_executor": "services.onboard.velocity_executor",
    "boundary": "services.base.boundary_service",
    "joystick": "services.base.joystick",
    "vehicle_sim": "services.sim.vehicle_sim",
    "laser_sim": "services.sim.laser_sim",
    "haptic_sim": "services.sim.haptic_sim",
}


# --------------------------------------------------------------------------- echo


@dataclass(frozen=True, kw_only=True)
class EchoConfig(ServiceConfig):
    """The built-in `echo` service: answers status, counts what arrives on `state`."""

    loop_hz: float = 10.0

    def __post_init__(self) -> None:
        if not 0.0 < self.loop_hz <= 1000.0:
            raise ValueError(f"loop_hz: {self.loop_hz} not in (0, 1000]")


def run_echo(cfg: EchoConfig) -> int:
    with Service(cfg.identity, cfg.session) as svc:
        state = svc.subscribe_latest("state", VehicleState)

        def tick(_now_ns: int) -> None:
            msg = state.latest()
            if msg is not None:
                svc.notes["state.seq"] = str(msg.seq)

        svc.every(cfg.loop_hz, tick, name="main")
        return svc.run()


register_service("echo", EchoConfig, run_echo)


# --------------------------------------------------------------------------- command


def known_services() -> list[str]:
    return sorted(set(SERVICE_MODULES) | set(registered_services()))


def resolve(name: str) -> ServiceEntry:
    """The registered service `name`, importing its module if needed; KeyError if unknown."""
    entry = registered_services().get(name)
    if entry is None and name in SERVICE_MODULES:
        importlib.import_module(SERVICE_MODULES[name])
        entry = registered_services().get(name)
    if entry is None:
        raise KeyError(name)
    return entry


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("service", help="one of: " + ", ".join(known_services()))
    parser.add_argument("--config", required=True, metavar="FILE", help="TOML config file")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key (VALUE is TOML, else a string); repeatable",
    )
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING"])


def run(args: argparse.Namespace) -> int:
    try:
        entry = resolve(args.service)
    except KeyError:
        print(
            f"dkb run: unknown service {args.service!r} (known: {', '.join(known_services())})",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        cfg = load_config(
            entry.config_cls,
            args.config,
            args.overrides,
            defaults=[f"identity.name={entry.name}"],
        )
    except ConfigError as e:
        print(f"dkb run {entry.name}: {e}", file=sys.stderr)
        return EXIT_USAGE
    logging.basicConfig(
        stream=sys.stderr,
        level=args.log_level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return entry.run_fn(cfg)


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry point (the `dkb` command registers `add_arguments`/`run` itself)."""
    parser = argparse.ArgumentParser(prog="dkb run", description="Run one dkb service.")
    add_arguments(parser)
    return run(parser.parse_args(argv))
