"""``evdispatch web --db FILE [--config FILE] [--listen HOST:PORT]``: the pages of a store.

Serves the live and history pages and the read-only ``/api/v1`` from a store without a
daemon (a finished HIL run, a copied database): "now" is the newest row of the store, and
there are no write routes. Runs until Ctrl-C.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "web",
        help="serve the live and history pages read-only from a store (no daemon)",
        description="Serve the operator's pages and the read-only JSON API of a store file "
        "(a finished HIL run or a copied database) on loopback.",
    )
    parser.add_argument("--db", required=True, metavar="FILE", help="the store (SQLite)")
    parser.add_argument("--config", default=None,
                        help="site configuration YAML (device names, limits, time zone); "
                        "without it they come from the store")
    parser.add_argument("--listen", default="127.0.0.1:8080", metavar="HOST:PORT",
                        help="where to serve (default 127.0.0.1:8080; port 0: any free one)")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    import asyncio

    from evdispatch.errors import ConfigError

    db = Path(args.db)
    if not db.is_file():
        raise FileNotFoundError(f"no store {db}")
    try:
        from evdispatch.controller.web.app import create_app
        from evdispatch.controller.web.history import StoreHub
        from evdispatch.controller.web.server import WebServer, parse_listen
    except ImportError as exc:
        raise ConfigError([f"the web pages need evdispatch[web] ({exc})"]) from None
    from evdispatch.controller.config import load_config
    from evdispatch.controller.store import Store

    cfg = load_config(args.config) if args.config else None
    try:
        host, port = parse_listen(args.listen)
    except ValueError:
        raise ConfigError([f"--listen: expected HOST:PORT, got {args.listen!r}"]) from None

    async def main() -> int:
        store = Store(db, retention_days=1e6)  # a reader: never prune an old run's rows
        hub = StoreHub(store, cfg)
        server = WebServer(create_app(hub, read_only=True), host, port)
        await server.start()
        print(f"serving {db} read-only on {server.url}/", flush=True)
        try:
            await server.task
        finally:
            await hub.stop()
            await server.stop()
            store.close()
        return 0

    return asyncio.run(main())
