"""``evdispatch run --config FILE``: the edge controller daemon (see ``controller/daemon.py``).

Runs until SIGTERM or SIGINT (safe set-points, then exit 0 within 5 s); SIGHUP reloads the
configuration. Under systemd (``config/evdispatch.service``, ``Type=notify``) it reports
READY, WATCHDOG, STATUS and STOPPING on ``$NOTIFY_SOCKET``. In a multi-process simulation
``$EVDISPATCH_CLOCK`` gives the shared clock (it replaces ``--speed``/``--start``).
"""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "run",
        help="run the edge controller daemon (drivers, plan, 30-s MPC, store, systemd)",
        description="Run the real-time controller of the site: drivers in-process or "
        "attached, today's plan from the store (or computed in a separate process), the "
        "MPC cycle with its safety envelope and fallback, the SQLite store, sd_notify.",
    )
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument("--db", default=None, metavar="FILE",
                        help="store (default: realtime.db_path, else evdispatch.db in "
                        "$STATE_DIRECTORY, else in ~/.local/state/evdispatch)")
    parser.add_argument("--attach", action="store_true",
                        help="do not start drivers: attach to drivers running as their own "
                        "processes (overrides realtime.drivers)")
    parser.add_argument("--no-planner", action="store_true",
                        help="never compute plans (use only those in the store)")
    parser.add_argument("--no-mpc", action="store_true",
                        help="no optimizer: every cycle takes the BESS fallback")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="clock speed, simulated seconds per second (simulations only; "
                        "default 1 = real time)")
    parser.add_argument("--start", default=None, metavar="ISO",
                        help="clock start, aware ISO time (simulations only; default now)")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    import asyncio

    from evdispatch import drivers
    from evdispatch.clock import SimClock
    from evdispatch.controller.commands._options import env_clock
    from evdispatch.controller.config import load_config
    from evdispatch.controller.daemon import Daemon
    from evdispatch.controller.store import default_db_path
    from evdispatch.errors import ConfigError

    cfg = load_config(args.config)
    if not args.speed > 0:
        raise ConfigError([f"--speed must be > 0, got {args.speed}"])
    if args.attach:
        cfg = cfg.model_copy(update={"realtime": cfg.realtime.model_copy(
            update={"drivers": "attach"})})
        cfg._path = Path(args.config).resolve()
    start = None
    if args.start is not None:
        try:
            start = dt.datetime.fromisoformat(args.start)
        except ValueError:
            raise ConfigError([f"--start: not an ISO time: {args.start!r}"]) from None
        if start.tzinfo is None:
            raise ConfigError([f"--start: needs a UTC offset, got {args.start!r}"])
    db = Path(args.db) if args.db else default_db_path(cfg)
    factory = None if args.no_mpc else _mpc_factory()

    shared = env_clock()

    async def main() -> int:
        clock = shared or SimClock(speed=args.speed, start=start)
        daemon = Daemon(cfg, clock, db, compute_plans=not args.no_planner,
                        controller_factory=factory, driver_factory=drivers.create)
        return await daemon.run()

    return asyncio.run(main())


def _mpc_factory():
    """The MPC with the state estimator (imported here: numpy, scipy, osqp)."""
    from evdispatch.controller.realtime.mpc_adapter import mpc_controller

    return mpc_controller
