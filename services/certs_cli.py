"""`dkb certs`: a fleet's CA, the certificates of a vehicle and its base station, and the
secure routers' configs for their names; prints which file goes to which host and path."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.certs import (
    DEFAULT_BASE,
    LEAF_DAYS,
    CertError,
    Deployment,
    plan_deployment,
    refuse_existing,
    where_to_copy,
    write_deployment,
)

EXIT_USAGE = 2
INSTALLED_ROUTER_CONFIG = "/etc/dkb/zenoh-router.json5"  # zenoh_config_file of zenoh_router


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (`dkb certs: ...`), exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"dkb certs: {message}", file=sys.stderr)
        sys.exit(EXIT_USAGE)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.__class__ = _Parser  # one-line usage errors for this subcommand
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="directory for the files (made if missing, mode 0700)")
    parser.add_argument("--fleet", required=True, metavar="F", help="the fleet (as [identity])")
    parser.add_argument("--vehicle", required=True, metavar="V",
                        help="the vehicle (as [identity]); its certificate's CN is V.F.dkb")
    parser.add_argument("--base", default=DEFAULT_BASE, metavar="NAME",
                        help=f"the base station; CN NAME.F.dkb (default {DEFAULT_BASE})")
    parser.add_argument("--vehicle-host", nargs="+", default=[], metavar="ADDR",
                        help="addresses the base station dials the vehicle at (its WiFi "
                             "address); localhost and 127.0.0.1 are always included")
    parser.add_argument("--base-host", nargs="+", default=[], metavar="ADDR",
                        help="addresses of the base station (beyond localhost, 127.0.0.1)")
    parser.add_argument("--router-host", nargs="+", default=[], metavar="ADDR",
                        help="also a certificate for a central router at these addresses "
                             "(deploy/zenoh/router.json5)")
    parser.add_argument("--days", type=int, default=LEAF_DAYS, metavar="N",
                        help=f"validity of the host certificates in days (default {LEAF_DAYS})")
    parser.add_argument("--force", action="store_true", help="overwrite existing files")


def _configs(plan: Deployment) -> dict[str, tuple[Path, Path]]:
    """Role -> (shipped template, rendered file in the output directory)."""
    from services.secure import BASE_ROUTER, CENTRAL_ROUTER, VEHICLE_ROUTER

    out = plan.ca_cert.parent
    roles = {"vehicle": (VEHICLE_ROUTER, out / "vehicle-router.json5"),
             "base station": (BASE_ROUTER, out / "base-router.json5")}
    if any(h.role == "router" for h in plan.hosts):
        roles["router"] = (CENTRAL_ROUTER, out / "router.json5")
    return roles


def run(args: argparse.Namespace) -> int:
    from services.secure import render_router_config

    try:
        plan = plan_deployment(args.out, fleet=args.fleet, vehicle=args.vehicle, base=args.base,
                               vehicle_hosts=args.vehicle_host, base_hosts=args.base_host,
                               router_hosts=args.router_host)
        configs = _configs(plan)
        if not args.force:
            refuse_existing([*plan.files(), *(p for _, p in configs.values())])
        write_deployment(plan, force=args.force, days=args.days)
    except CertError as e:
        print(f"dkb certs: {e}", file=sys.stderr)
        return EXIT_USAGE
    for template, rendered in configs.values():
        render_router_config(template, rendered, fleet=plan.fleet, vehicle=plan.vehicle.name,
                             base=plan.base.name)
    print(f"dkb certs: wrote {len(plan.hosts)} certificates, their CA and "
          f"{len(configs)} router configs to {args.out}")
    for line in where_to_copy(plan):
        print(f"  {line}")
    print("  router configs (the shipped deploy/zenoh files with these names; their endpoints "
          "as shipped):")
    for role, (template, rendered) in configs.items():
        print(f"    {rendered} -> {INSTALLED_ROUTER_CONFIG} on the {role}  (from {template.name})")
    return 0
