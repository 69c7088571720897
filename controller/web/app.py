"""The Starlette application: pages, ``/api/v1``, ``/healthz``, ``/metrics``, overrides.

:func:`create_app` takes a hub (:class:`~.hub.LiveHub` in the daemon,
:class:`~.history.StoreHub` for a store) and serves the same routes for both; the write
routes exist only with a live hub, ``read_only`` off and a token file. Every bad parameter is
a 400 with ``{"error", "field"}``; any other failure is a 500 with a one-line message (no
traceback leaves the host's log).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import datetime as dt
import functools
import hmac
import json
import logging
import os
import secrets
import stat
import threading
from importlib import resources
from pathlib import Path

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from evdispatch.controller.web.history import (
    History,
    parse_day,
    parse_float,
    parse_time,
    sessions_csv,
    timeseries_csv,
)
from evdispatch.controller.web.overrides import InputError, parse_override
from evdispatch.controller.web.state import API_VERSION, iso, plan_doc

log = logging.getLogger(__name__)

COOKIE = "evd_session"
#: Longest a browser session cookie lives [s].
COOKIE_MAX_AGE_S = 12 * 3600


#: Niceness added to the threads that run history queries: the cycle's thread comes first.
QUERY_NICE = 10


def _nice_thread(nice: int) -> None:
    """Lower this thread's priority (Linux: a thread is a task with its own niceness)."""
    with contextlib.suppress(AttributeError, OSError):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)


def static_dir() -> Path:
    return Path(str(resources.files("evdispatch.controller.web") / "static"))


# --------------------------------------------------------------------------- tokens


def read_tokens(path: Path) -> dict[str, str]:
    """``name:token`` lines of a token file (mode 0600, no group or other access).

    Raises
    ------
    PermissionError
        The file is readable by others (the token would not be a secret).
    """
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise PermissionError(f"{path}: mode {stat.S_IMODE(mode):04o}, expected 0600")
    out = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, token = line.partition(":")
        if not sep or not name.strip() or len(token.strip()) < 16:
            raise ValueError(f"{path}: expected 'name:token' lines (a token of >= 16 chars)")
        out[name.strip()] = token.strip()
    return out


def token_path(cfg, web) -> Path | None:
    """The token file: ``$CREDENTIALS_DIRECTORY/<name>`` (systemd's ``LoadCredential=``)
    when there, else ``web.token_file`` relative to the site file."""
    if web is None or not web.token_file:
        return None
    creds = os.environ.get("CREDENTIALS_DIRECTORY")
    if creds:
        p = Path(creds) / Path(web.token_file).name
        if p.exists():
            return p
    return cfg.resolve(web.token_file) if cfg is not None else Path(web.token_file)


class Auth:
    """Bearer tokens (constant-time compare) and the browser's session cookies."""

    def __init__(self, tokens: dict[str, str]):
        self.tokens = tokens
        self.sessions: dict[str, tuple[str, float]] = {}

    def name_of_token(self, token: str) -> str | None:
        found = None
        for name, secret in self.tokens.items():  # every token compared: no early exit
            if hmac.compare_digest(token.encode(), secret.encode()):
                found = name
        return found

    def new_session(self, name: str, now_s: float) -> str:
        sid = secrets.token_urlsafe(32)
        self.sessions[sid] = (name, now_s + COOKIE_MAX_AGE_S)
        return sid

    def who(self, request: Request, now_s: float) -> tuple[str | None, str]:
        """(name, how) of a request's credentials; name None when it has none or bad ones."""
        header = request.headers.get("authorization", "")
        if header.lower().startswith("bearer "):
            return self.name_of_token(header[7:].strip()), "bearer"
        sid = request.cookies.get(COOKIE)
        if sid:
            item = self.sessions.get(sid)
            if item is not None and item[1] > now_s:
                return item[0], "cookie"
        return None, "none"


def _origin_ok(request: Request) -> bool:
    """A POST from a page must come from this server's own origin (CSRF)."""
    origin = request.headers.get("origin")
    if origin is None:
        return request.headers.get("sec-fetch-site") in (None, "same-origin", "none")
    host = request.headers.get("host", "")
    return origin in (f"http://{host}", f"https://{host}")


# --------------------------------------------------------------------------- the app


def error(status: int, message: str, field: str | None = None) -> JSONResponse:
    body = {"error": message}
    if field is not None:
        body["field"] = field
    return JSONResponse(body, status_code=status)


def create_app(hub, *, read_only: bool = True, tokens: dict[str, str] | None = None,
               metrics=None, query_nice: int = 0) -> Starlette:
    """The web application of one hub.

    Parameters
    ----------
    hub : LiveHub or StoreHub
    read_only : bool
        No write routes (always so for a store).
    tokens : dict of str to str, optional
        ``name -> token`` of the write routes; none: no write routes.
    metrics : Metrics, optional
        The ``/metrics`` collector (one is made when prometheus_client is there).
    query_nice : int
        Niceness added to the history-query thread (the daemon: :data:`QUERY_NICE`).
    """
    history = History(hub.store, hub.cfg)
    writes = (not read_only) and bool(tokens) and hub.overrides is not None
    auth = Auth(tokens or {})
    if metrics is None:
        from evdispatch.controller.web.metrics import Metrics

        metrics = Metrics()
    hub.metrics = metrics
    # History queries run in one low-priority thread: a client asking for days of data
    # waits for them, the cycle does not (SQLite releases the GIL while it works).
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="web-query",
                                                 initializer=_nice_thread,
                                                 initargs=(query_nice,))

    async def in_pool(fn, *args):
        return await asyncio.get_running_loop().run_in_executor(
            pool, functools.partial(fn, *args))

    def q(request: Request, name: str) -> str | None:
        return request.query_params.get(name)

    async def page(request: Request) -> Response:
        name = "history.html" if request.url.path.startswith("/history") else "index.html"
        html = (static_dir() / name).read_text(encoding="utf-8")
        return Response(html, media_type="text/html; charset=utf-8",
                        headers={"Cache-Control": "no-cache"})

    async def healthz(request: Request) -> Response:
        if hub.source == "store":
            return JSONResponse({"status": "ok", "source": "store"})
        age = hub.last_cycle_age_s()
        period = hub.cfg.realtime.period_s
        ok = age is not None and age <= 2.0 * period
        body = {"status": "ok" if ok else "stale", "source": "daemon",
                "last_cycle_age_s": age, "period_s": period}
        return JSONResponse(body, status_code=200 if ok else 503)

    async def metrics_route(request: Request) -> Response:
        body, ctype = metrics.render(hub)
        return Response(body, media_type=ctype)

    async def state(request: Request) -> Response:
        return JSONResponse(hub.state())

    async def stream(request: Request) -> Response:
        client = hub.subscribe()
        keepalive_s = getattr(client, "keepalive_s", 15.0)

        async def events():
            try:
                yield b"retry: 1000\n\n"
                while True:
                    try:
                        item = await asyncio.wait_for(client.queue.get(), keepalive_s)
                    except TimeoutError:
                        yield b": keepalive\n\n"
                        continue
                    if item is None:
                        return
                    yield item
            finally:
                hub.unsubscribe(client)

        return StreamingResponse(events(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache",
                                          "X-Accel-Buffering": "no"})

    async def plan(request: Request) -> Response:
        day = parse_day("day", q(request, "day"))
        if day is None:
            p = await in_pool(history.plan_at, hub.now())
            day = hub.now().astimezone(history.tz).date()
        else:
            p = await in_pool(hub.store.plan, day)
        if p is None:
            return error(404, f"no plan for {day}", "day")
        return JSONResponse({"v": API_VERSION, **plan_doc(p)})

    async def plan_days(request: Request) -> Response:
        days = await in_pool(hub.store.plan_days)
        span = await in_pool(hub.store.time_range)
        return JSONResponse({
            "v": API_VERSION, "days": [d.isoformat() for d in days],
            "data_from": None if span is None else iso(dt.datetime.fromtimestamp(span[0], dt.UTC)),
            "data_to": None if span is None else iso(dt.datetime.fromtimestamp(span[1], dt.UTC)),
        })

    async def timeseries(request: Request) -> Response:
        text = q(request, "series")
        t0 = parse_time("from", q(request, "from"))
        t1 = parse_time("to", q(request, "to"))
        step = parse_float("step", q(request, "step"), 1.0, 86400.0)
        fmt = _format(q(request, "format"))

        def query() -> bytes:  # in the pool: the reads, their range and the encoding
            series = history.parse_series(text)
            doc = history.timeseries(series, *history.range_of(t0, t1), step)
            if fmt == "csv":
                return timeseries_csv(doc).encode()
            return _encode({"v": API_VERSION, **doc})

        body = await in_pool(query)
        if fmt == "csv":
            return _csv(body, "timeseries")
        return Response(body, media_type="application/json")

    async def sessions(request: Request) -> Response:
        t0 = parse_time("from", q(request, "from"))
        t1 = parse_time("to", q(request, "to"))
        fmt = _format(q(request, "format"))
        if t0 is None or t1 is None:
            t0, t1 = await in_pool(history.range_of, t0, t1)
        elif t1 <= t0:
            raise InputError("to", "must be after from")
        rows = await in_pool(history.sessions, t0, t1)
        if fmt == "csv":
            return _csv(sessions_csv(rows), "ev-sessions")
        return JSONResponse({"v": API_VERSION, "from": iso(t0), "to": iso(t1),
                             "sessions": rows})

    async def events(request: Request) -> Response:
        since = parse_time("since", q(request, "since"))
        limit = parse_float("limit", q(request, "limit"), 1, 5000)
        kind, component = q(request, "kind"), q(request, "component")
        for name, v in (("kind", kind), ("component", component)):
            if v is not None and len(v) > 64:
                raise InputError(name, "at most 64 characters")
        rows = await in_pool(history.events, since, kind or None, component or None,
                                       int(limit or 500))
        return JSONResponse({"v": API_VERSION, "events": rows})

    async def devices(request: Request) -> Response:
        doc = hub.state()
        return JSONResponse({"v": API_VERSION, "ts": doc["ts"],
                             "stale_after_s": doc["stale_after_s"], "devices": doc["devices"]})

    async def overrides_get(request: Request) -> Response:
        docs = hub.overrides.docs() if hub.overrides is not None else []
        return JSONResponse({"v": API_VERSION, "writable": writes, "overrides": docs})

    def _writer(request: Request) -> str | JSONResponse:
        if not _origin_ok(request):
            return error(403, "cross-origin write refused", "origin")
        name, how = auth.who(request, dt.datetime.now(dt.UTC).timestamp())
        if name is None:
            return error(401, "a valid bearer token or session cookie is needed",
                         "authorization")
        return name

    async def login(request: Request) -> Response:
        if not _origin_ok(request):
            return error(403, "cross-origin write refused", "origin")
        body = await _json(request)
        token = body.get("token") if isinstance(body, dict) else None
        if not isinstance(token, str):
            raise InputError("token", "expected the token as text")
        name = auth.name_of_token(token)
        if name is None:
            return error(401, "unknown token", "token")
        sid = auth.new_session(name, dt.datetime.now(dt.UTC).timestamp())
        resp = JSONResponse({"name": name, "max_age_s": COOKIE_MAX_AGE_S})
        resp.set_cookie(COOKIE, sid, max_age=COOKIE_MAX_AGE_S, httponly=True,
                        samesite="strict", path="/")
        return resp

    async def overrides_post(request: Request) -> Response:
        who = _writer(request)
        if isinstance(who, JSONResponse):
            return who
        fields = parse_override(hub.cfg, await _json(request))
        ov = hub.overrides.add(fields, who)
        hub.apply_now()
        if ov.id not in hub.overrides.active:  # mode auto: nothing stays active
            return JSONResponse({"v": API_VERSION, "override": None}, status_code=200)
        return JSONResponse({"v": API_VERSION, "override": ov.doc(hub.now())},
                            status_code=201)

    async def overrides_delete(request: Request) -> Response:
        who = _writer(request)
        if isinstance(who, JSONResponse):
            return who
        try:
            oid = int(request.path_params["oid"])
        except ValueError:
            raise InputError("id", "expected an override number") from None
        ov = hub.overrides.end(oid, who)
        if ov is None:
            return error(404, f"no active override {oid}", "id")
        return JSONResponse({"v": API_VERSION, "ended": ov.doc(hub.now())})

    routes = [
        Route("/", page),
        Route("/history", page),
        Route("/healthz", healthz),
        Route("/metrics", metrics_route),
        Route("/api/v1/state", state),
        Route("/api/v1/stream", stream),
        Route("/api/v1/plan", plan),
        Route("/api/v1/plan/days", plan_days),
        Route("/api/v1/timeseries", timeseries),
        Route("/api/v1/ev/sessions", sessions),
        Route("/api/v1/events", events),
        Route("/api/v1/devices", devices),
        Route("/api/v1/overrides", overrides_get, methods=["GET"]),
        Mount("/static", StaticFiles(directory=str(static_dir())), name="static"),
    ]
    if writes:
        routes += [
            Route("/api/v1/login", login, methods=["POST"]),
            Route("/api/v1/overrides", overrides_post, methods=["POST"]),
            Route("/api/v1/overrides/{oid}", overrides_delete, methods=["DELETE"]),
        ]

    async def on_input_error(request: Request, exc: InputError) -> Response:
        return error(400, exc.message, exc.field)

    async def on_http(request: Request, exc: HTTPException) -> Response:
        return error(exc.status_code, str(exc.detail))

    async def on_any(request: Request, exc: Exception) -> Response:
        log.error("web: %s %s failed: %s: %s", request.method, request.url.path,
                  type(exc).__name__, exc)
        return error(500, "internal error (see the daemon's log)")

    app = Starlette(routes=routes, exception_handlers={
        InputError: on_input_error, HTTPException: on_http, Exception: on_any})
    app.state.query_pool = pool
    return app


def _format(text: str | None) -> str:
    if text in (None, "", "json"):
        return "json"
    if text == "csv":
        return "csv"
    raise InputError("format", "expected json or csv")


async def _json(request: Request):
    try:
        return await request.json()
    except ValueError:
        raise InputError("body", "not valid JSON") from None


def _encode(doc: dict) -> bytes:
    """JSON as Starlette's JSONResponse writes it (for bodies encoded off the loop)."""
    return json.dumps(doc, ensure_ascii=False, allow_nan=False, indent=None,
                      separators=(",", ":")).encode("utf-8")


def _csv(text: str | bytes, name: str) -> Response:
    return Response(text, media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="{name}.csv"'})
