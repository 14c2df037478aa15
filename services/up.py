"""`magstep router` (the loopback rendezvous, or a site's router) and `magstep up` (everything)."""

from __future__ import annotations

import argparse

from common import bus
from services.runtime import Service


def run_router(args: argparse.Namespace) -> int:
    """A zenoh router inside a magstep service (liveliness and status like any other)."""
    conf = bus.make_config(
        mode=args.mode or "router",
        listen=args.listen,
        connect=args.connect,
        config_file=args.zenoh_config,
    )
    service = Service("router", args, config=conf)
    with service:
        service.log.info("routing listen=%s", conf.get_json("listen/endpoints"))
        service.wait()
    return 0


def register(commands: argparse._SubParsersAction, reports: argparse._SubParsersAction) -> None:
    """`magstep router`."""
    p = commands.add_parser("router", help="run a zenoh router (default on tcp/127.0.0.1:7447)")
    bus.add_bus_arguments(p)
    p.add_argument("--instance", default=None, help="instance name (default HOST-PID)")
    p.set_defaults(func=run_router)
