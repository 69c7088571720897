"""uvicorn in the daemon's own event loop, without uvicorn's signal handlers.

``uvicorn.Server.serve()`` wraps itself in ``capture_signals()``, which replaces the
SIGINT/SIGTERM handlers of the main thread (and re-raises the signal when it ends): the
daemon owns SIGTERM/SIGINT/SIGHUP, so :class:`QuietServer` turns that off. The listening
socket is bound here, before uvicorn starts, so a port in use is an error the daemon logs
(uvicorn itself would ``sys.exit``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket

log = logging.getLogger(__name__)


def parse_listen(listen: str) -> tuple[str, int]:
    """``host:port`` (``[v6]:port``) -> (host, port)."""
    host, _, port = listen.rpartition(":")
    return host.strip("[]"), int(port)


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket (port 0: an ephemeral one)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(128)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


class WebServer:
    """One uvicorn server of an ASGI app on an already bound socket, as a task of this loop.

    Parameters
    ----------
    app : ASGI application
    host, port : str, int
        Where to listen (port 0: ephemeral; :attr:`port` tells which after :meth:`start`).
    """

    def __init__(self, app, host: str = "127.0.0.1", port: int = 8080):
        import uvicorn

        class QuietServer(uvicorn.Server):
            @contextlib.contextmanager
            def capture_signals(self):  # the daemon keeps its own handlers
                yield

            def install_signal_handlers(self) -> None:  # uvicorn < 0.29
                pass

        self.config = uvicorn.Config(app, log_level="warning", lifespan="off",
                                     access_log=False, timeout_graceful_shutdown=0.5,
                                     timeout_keep_alive=5)
        self.server = QuietServer(self.config)
        self.host, self.port = host, int(port)
        self.sock: socket.socket | None = None
        self.task: asyncio.Task | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    async def start(self) -> None:
        """Bind (raises OSError when the port is taken) and serve in the background."""
        self.sock = bind(self.host, self.port)
        self.port = self.sock.getsockname()[1]
        self.task = asyncio.create_task(self.server.serve(sockets=[self.sock]),
                                        name="web-server")
        for _ in range(200):  # until it accepts (a few loop turns)
            if self.server.started or self.task.done():
                break
            await asyncio.sleep(0.01)
        if self.task.done():
            self.task.result()  # raises the startup error

    async def stop(self, timeout_s: float = 1.0) -> None:
        if self.task is None:
            return
        self.server.should_exit = True
        try:
            await asyncio.wait_for(asyncio.shield(self.task), timeout_s)
        except (TimeoutError, Exception):
            self.server.force_exit = True
            self.task.cancel()
            await asyncio.gather(self.task, return_exceptions=True)
        if self.sock is not None:
            self.sock.close()
        pool = getattr(getattr(self.config.app, "state", None), "query_pool", None)
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


class DaemonWeb:
    """The web side of a running daemon: its :class:`~.hub.LiveHub` and server."""

    def __init__(self, hub, server: WebServer):
        self.hub = hub
        self.server = server

    def after_cycle(self, res) -> None:
        """The daemon's hook after every cycle (never raises, never waits)."""
        self.hub.after_cycle(res)

    async def stop(self) -> None:
        await self.hub.stop()
        await self.server.stop()


async def start_web(daemon, listen: str | None = None) -> DaemonWeb | None:
    """Serve the page of ``daemon`` on ``web.listen``; None when off or impossible (logged).

    Nothing here may stop the daemon: without the ``[web]`` extra, with a port in use or an
    unreadable token file it runs on without its page (or without the write routes).
    """
    web = daemon.cfg.web
    if web is None:
        return None
    try:
        from evdispatch.controller.web.app import QUERY_NICE, create_app, read_tokens, token_path
        from evdispatch.controller.web.hub import LiveHub
    except ImportError as exc:
        log.warning("web: no page (%s); install evdispatch[web]", exc)
        return None
    tokens = None
    path = token_path(daemon.cfg, web)
    if path is not None and not web.read_only:
        try:
            tokens = read_tokens(path)
        except (OSError, ValueError) as exc:
            log.error("web: no write routes: %s", exc)
    hub = LiveHub(daemon, client_queue=web.client_queue)
    app = create_app(hub, read_only=web.read_only, tokens=tokens, query_nice=QUERY_NICE)
    host, port = parse_listen(listen or web.listen)
    server = WebServer(app, host, port)
    try:
        await server.start()
    except OSError as exc:
        log.error("web: cannot listen on %s:%s: %s (the daemon runs without its page)",
                  host, port, exc)
        return None
    hub.start()
    log.info("web: the live page is on %s/", server.url)
    return DaemonWeb(hub, server)
