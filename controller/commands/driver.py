"""``evdispatch driver ID --config FILE``: run one device driver as its own process.

The driver (any kind, from the registry) joins the site's bus, polls its device, publishes
``<prefix>/meas/ID`` and ``<prefix>/health/ID``, holds the liveliness token
``<prefix>/alive/ID`` and applies set-points from ``<prefix>/cmd/ID`` until SIGINT or
SIGTERM, then closes the device link and the bus and exits 0.

In a simulation the driver runs on the shared clock of ``$EVDISPATCH_CLOCK``
(:func:`evdispatch.clock.clock_from_env`): set-point validity, message times, polls and
heartbeats then follow simulated time, as the simulators' do.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal

from evdispatch.controller.config import load_config
from evdispatch.errors import ConfigError

log = logging.getLogger(__name__)


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "driver",
        help="run one device driver as its own process",
        description="Run the driver of device ID (from the site config) until SIGINT/SIGTERM. "
        "The process listens on the config's bus endpoints when they are free and otherwise "
        "connects to the process holding them (daemon, another driver); --listen/--connect "
        "set the endpoints explicitly.",
    )
    parser.add_argument("device", metavar="ID", help="device id from the config's devices")
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to (repeatable; replaces the config's)",
    )
    parser.add_argument(
        "--poll-s", type=float, default=None, help="override the device's poll period [s]"
    )
    parser.set_defaults(func=run)
    return parser


async def _serve(cfg, dev, listen, connect, clock=None) -> int:
    from evdispatch import drivers
    from evdispatch.bus import component_auth, open_site_bus

    loop = asyncio.get_running_loop()
    auth = component_auth(cfg, dev.id)
    with open_site_bus(cfg.bus, listen=listen, connect=connect, auth=auth) as bus:
        on_clock = {} if clock is None else {"now": clock.now, "sleep": clock.sleep}
        drv = drivers.create(dev, bus, site_cfg=cfg, **on_clock)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, drv.stop)
        log.info("driver %s (%s) running on prefix %s", dev.id, dev.driver, bus.prefix)
        try:
            await drv.run()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        log.info("driver %s stopped: %s", dev.id, drv.counters)
    return 0


def run(args) -> int:
    cfg = load_config(args.config)
    try:
        dev = cfg.device(args.device)
    except KeyError as exc:
        raise ConfigError([str(exc.args[0]) if exc.args else str(exc)], args.config) from None
    if args.poll_s is not None:
        if not args.poll_s > 0:
            raise ConfigError([f"--poll-s must be > 0, got {args.poll_s}"])
        # A PMU has no poll of its own: its period is that of publication.
        field = "publish_hz" if "publish_hz" in type(dev).model_fields else "poll_s"
        value = 1.0 / args.poll_s if field == "publish_hz" else args.poll_s
        dev = dev.model_copy(update={field: value})
    from evdispatch.controller.commands._options import env_clock

    return asyncio.run(_serve(cfg, dev, args.listen, args.connect, env_clock()))
