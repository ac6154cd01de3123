"""The built-in `zenoh_router` service: a Zenoh router (its session in router mode) with a
liveliness token and a status, so each side of a deployment can run its router as `dkb run`.

The vehicle's onboard computer and the base station each run one; their own services connect
to it as clients, and the base station's router connects to the vehicle's over the WiFi link
(`deploy/zenoh/`, docs/network.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from dkb_common.config import ServiceConfig
from dkb_common.wire.status import ZenohRouterStats
from services.runtime import Service


@dataclass(frozen=True, kw_only=True)
class ZenohRouterConfig(ServiceConfig):
    """A router: `[session]` with mode = "router", its listen and connect endpoints."""

    def __post_init__(self) -> None:
        if self.session.mode != "router" and self.session.zenoh_config_file is None:
            raise ValueError('session.mode: a zenoh_router needs mode = "router"')


def run_zenoh_router(cfg: ZenohRouterConfig) -> int:
    with Service(cfg.identity, cfg.session) as svc:
        info = svc.session.info

        def stats() -> ZenohRouterStats:
            return ZenohRouterStats(zid=str(info.zid()), routers=len(list(info.routers_zid())),
                                    peers=len(list(info.peers_zid())))

        svc.set_stats(stats)
        return svc.run()
