"""The message bus: an eclipse-zenoh session with the site's key space and the JSON codec.

Key space (all under the site prefix, e.g. ``ell``)::

    <prefix>/meas/<device>     measurements (BessMeasurement, EvcsMeasurement, PmuMeasurement)
    <prefix>/cmd/<device>      set-points (BessSetpoint, EvcsSetpoint) with valid_until
    <prefix>/health/<comp>     Health of a driver or controller component
    <prefix>/alive/<comp>      liveliness token of a running component (presence)
    <prefix>/plan/<yyyy-mm-dd> day-ahead dispatch plan (PlanMessage)
    <prefix>/state/grid        estimated grid state (GridState)
    <prefix>/mpc/solve         solver statistics (SolverStats)

A :class:`Bus` is a zenoh peer (or client of routers) with explicit endpoints and multicast
scouting off unless the config turns it on. Subscriber callbacks run on zenoh's threads; use
:meth:`Bus.subscribe_queue` to receive into an asyncio loop. Malformed payloads are dropped,
counted (``bus.counters["malformed"]``) and logged, never raised into the caller.
Closing the bus undeclares every subscriber and token and closes the session: no callback
runs after :meth:`Bus.close` returns.

This module imports only :mod:`evdispatch.messages` and :mod:`evdispatch.errors`.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from evdispatch.errors import EvDispatchError
from evdispatch.messages import MessageError, decode, encode

log = logging.getLogger(__name__)


class BusError(EvDispatchError):
    """The bus could not be opened or used (bad endpoint, closed session, bad key)."""


# --------------------------------------------------------------------------- keys


class keys:  # noqa: N801 - a namespace of key builders, used as ``keys.meas(...)``
    """Key expressions of the site's key space (see the module docstring)."""

    _CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")

    @classmethod
    def _check(cls, part: str, what: str) -> str:
        if not isinstance(part, str) or not cls._CHUNK.match(part):
            raise BusError(f"invalid {what} {part!r} for a bus key (letters, digits, _ . - /)")
        return part

    @classmethod
    def meas(cls, prefix: str, device: str) -> str:
        return f"{cls._check(prefix, 'prefix')}/meas/{cls._check(device, 'device id')}"

    @classmethod
    def cmd(cls, prefix: str, device: str) -> str:
        return f"{cls._check(prefix, 'prefix')}/cmd/{cls._check(device, 'device id')}"

    @classmethod
    def health(cls, prefix: str, component: str) -> str:
        return f"{cls._check(prefix, 'prefix')}/health/{cls._check(component, 'component')}"

    @classmethod
    def alive(cls, prefix: str, component: str) -> str:
        return f"{cls._check(prefix, 'prefix')}/alive/{cls._check(component, 'component')}"

    @classmethod
    def controller_alive(cls, prefix: str) -> str:
        """The daemon's liveliness token, which the drivers follow (their device heartbeats
        speak for the controller only while it is there)."""
        return cls.alive(prefix, "controller")

    @classmethod
    def plan(cls, prefix: str, day: dt.date | str) -> str:
        text = day.isoformat() if isinstance(day, dt.date) else str(day)
        if not re.match(r"^\d{4}-\d{2}-\d{2}$", text):
            raise BusError(f"invalid plan day {day!r}: expected yyyy-mm-dd")
        return f"{cls._check(prefix, 'prefix')}/plan/{text}"

    @classmethod
    def grid_state(cls, prefix: str) -> str:
        return f"{cls._check(prefix, 'prefix')}/state/grid"

    @classmethod
    def mpc_solve(cls, prefix: str) -> str:
        return f"{cls._check(prefix, 'prefix')}/mpc/solve"

    @classmethod
    def all(cls, prefix: str, family: str) -> str:
        """Wildcard over one family, e.g. ``all("ell", "meas")`` -> ``ell/meas/**``."""
        return f"{cls._check(prefix, 'prefix')}/{cls._check(family, 'family')}/**"


# --------------------------------------------------------------------------- config


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def read_credentials(path: str) -> dict[str, str]:
    """``user -> password`` of a zenoh credentials dictionary (``user:password`` lines)."""
    try:
        text = open(path, encoding="utf-8").read()  # noqa: SIM115 - read at once
    except OSError as exc:
        raise BusError(f"bus.auth.credentials_file: cannot read {path}: {exc}") from None
    users = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise BusError(f"{path}:{n}: expected 'user:password'")
        users[user] = password
    return users


def access_control(prefix: str, users, *, controller: str = "controller", commanders=(),
                   drivers=()) -> dict:
    """The zenoh ``access_control`` section of a site (enforced on ingress by every peer).

    Only ``controller`` and the ``commanders`` (tools the site names) may put on
    ``<prefix>/cmd/**``. A driver may put (and declare liveliness) only on its own
    ``meas/``, ``health/`` and ``alive/`` keys; a tool that is not a driver on no ``meas/``
    key and only on its own ``health/`` and ``alive/`` keys; the controller's families
    (``plan``, ``state``, ``mpc``) are the controller's alone. A peer without valid
    credentials is refused by the user/password authentication before any message flows.

    Parameters
    ----------
    prefix : str
        The site's key prefix.
    users : iterable of str
        Every user name of the credentials dictionary.
    controller : str
    commanders : iterable of str
    drivers : iterable of str
        Device ids; a driver authenticates with its device id as user name.

    Returns
    -------
    dict
        The section, with ``default_permission: allow`` for what no rule names (queries,
        subscriptions: reading is not restricted).
    """
    users, drivers = set(users), set(drivers)
    commanders = {controller, *commanders}
    everyone = sorted(users | drivers | {controller})
    rules, subjects, policies = [], [], []
    for user in sorted(users - {controller}):
        own = {"health", "alive"} | ({"meas"} if user in drivers else set())
        denied = [f"{prefix}/{fam}/{c}" for fam in sorted(own) for c in everyone if c != user]
        denied += [f"{prefix}/{fam}/**" for fam in ("plan", "state", "mpc")]
        if user not in drivers:
            denied.append(f"{prefix}/meas/**")
        if user not in commanders:
            denied.append(f"{prefix}/cmd/**")
        rules.append({"id": f"only-own-keys-{user}", "permission": "deny", "flows": ["ingress"],
                      "messages": ["put", "delete", "liveliness_token"], "key_exprs": denied})
        subjects.append({"id": f"user-{user}", "usernames": [user]})
        policies.append({"rules": [f"only-own-keys-{user}"], "subjects": [f"user-{user}"]})
    return {"enabled": True, "default_permission": "allow", "rules": rules,
            "subjects": subjects, "policies": policies}


def site_auth(bus_cfg: Any, user: str, drivers=(), base_dir: str | None = None) -> dict | None:
    """Authentication and access control of component ``user`` from the ``bus.auth`` section.

    Returns None when ``bus.auth.enabled`` is false (the default, for loopback simulation).
    Otherwise ``{"user", "password", "dictionary_file", "access_control"}`` for
    :func:`zenoh_config`: the component logs in as ``user`` with its password from the
    credentials file (a relative path starts from ``base_dir``, the site file's folder).
    """
    auth = _get(bus_cfg, "auth", None)
    if auth is None or not _get(auth, "enabled", False):
        return None
    path = str(_get(auth, "credentials_file", "") or "")
    if not path:
        raise BusError("bus.auth.credentials_file: required when bus.auth.enabled is true")
    if base_dir is not None and not path.startswith("/"):
        path = f"{base_dir}/{path}"
    users = read_credentials(path)
    if user not in users:
        raise BusError(f"bus.auth: user {user!r} has no entry in {path}")
    controller = _get(auth, "controller", "controller") or "controller"
    return {
        "user": user,
        "password": users[user],
        "dictionary_file": path,
        "access_control": access_control(
            _get(bus_cfg, "prefix", "site"), users, controller=controller,
            commanders=_get(auth, "commanders", []) or [], drivers=drivers),
    }


def component_auth(site: Any, user: str) -> dict | None:
    """:func:`site_auth` of component ``user`` of a whole site configuration.

    ``site`` has ``bus``, ``devices`` (their ids are the drivers' user names) and
    ``resolve(path)`` (the credentials file is relative to the site file). None when
    ``bus.auth`` is off. ``evdispatch run`` logs in as ``bus.auth.controller``,
    ``evdispatch driver ID`` as ``ID``.
    """
    return site_auth(site.bus, user, [d.id for d in site.devices],
                     base_dir=str(site.resolve(".")))


def router_config(site: Any, listen=("tcp/0.0.0.0:7447",)) -> dict:
    """Configuration of a zenoh router for a site whose components run on several hosts.

    Components in ``mode: client`` connect to the router; with ``bus.auth`` on, the router
    checks every client's user/password against the site's credentials file and enforces the
    site's access-control list (:func:`access_control`) on what it routes, so a client that
    may not command cannot have a ``cmd`` put delivered anywhere. Serialized as JSON it is a
    valid ``zenohd -c FILE`` configuration, or opens a router in a Python process
    (``zenoh.open(zenoh.Config.from_json5(json.dumps(router_config(site))))``).

    Parameters
    ----------
    site : SiteConfig
        ``bus``, ``devices`` and ``resolve`` as for :func:`component_auth`.
    listen : sequence of str
        Endpoints the router listens on.
    """
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    auth = _get(site.bus, "auth", None)
    if auth is not None and _get(auth, "enabled", False):
        # the router only accepts links: it needs the dictionary, not a login of its own
        full = component_auth(site, _get(auth, "controller", "controller") or "controller")
        conf["transport"] = {"auth": {"usrpwd": {"dictionary_file": full["dictionary_file"]}}}
        conf["access_control"] = full["access_control"]
    return conf


def zenoh_config(zcfg: Any, auth: Mapping | None = None) -> zenoh.Config:
    """Build a :class:`zenoh.Config` from the ``bus.zenoh`` section (model or mapping).

    Parameters
    ----------
    zcfg : object or mapping
        With ``mode`` ("peer" | "client"), ``listen`` and ``connect`` (lists of zenoh
        endpoints such as ``tcp/127.0.0.1:7447``) and ``multicast`` (bool, default False).
    auth : mapping, optional
        From :func:`site_auth`: zenoh user/password authentication and access control.
    """
    mode = _get(zcfg, "mode", "peer") or "peer"
    if mode not in ("peer", "client"):
        raise BusError(f"bus.zenoh.mode must be 'peer' or 'client', got {mode!r}")
    listen = list(_get(zcfg, "listen", []) or [])
    connect = list(_get(zcfg, "connect", []) or [])
    conf: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": bool(_get(zcfg, "multicast", False))}},
        "connect": {
            "endpoints": connect,
            # Reconnect to a peer that is down quickly at first, then back off.
            "retry": {"period_init_ms": 100, "period_max_ms": 2000, "period_increase_factor": 2},
        },
    }
    if mode == "peer":
        conf["listen"] = {"endpoints": listen}
    if auth is not None:
        conf["transport"] = {"auth": {"usrpwd": {
            "user": auth["user"], "password": auth["password"],
            "dictionary_file": auth["dictionary_file"]}}}
        conf["access_control"] = auth["access_control"]
        # usrpwd authenticates the side that dials, so the ACL knows a remote only on links
        # it accepted: no gossip links, every link is one dialled to a configured endpoint.
        conf["scouting"]["gossip"] = {"enabled": False}
    try:
        return zenoh.Config.from_json5(json.dumps(conf))
    except zenoh.ZError as exc:
        raise BusError(f"invalid zenoh configuration {conf}: {exc}") from None


def joining_config(bus_cfg: Any, listen=None, connect=None) -> dict:
    """Bus settings for a process that joins a running site (a driver or monitor process).

    The site config's ``listen`` endpoints belong to the first process (daemon, simulator or
    driver); another process on the same host cannot listen there too. So a joining process
    connects to the configured ``connect`` and ``listen`` endpoints (``0.0.0.0``/``[::]``
    become loopback) and listens on an ephemeral port of the same interface: zenoh peers do
    not forward for each other, and gossip can only link two joiners into the full mesh if
    each listens somewhere. ``listen``/``connect`` override.

    Returns
    -------
    dict
        ``{"prefix": ..., "zenoh": {...}}`` for :meth:`Bus.open`.
    """
    z = _get(bus_cfg, "zenoh", {}) or {}
    if connect is None:
        connect = []
        for ep in list(_get(z, "connect", []) or []) + list(_get(z, "listen", []) or []):
            ep = ep.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")
            if ep not in connect:
                connect.append(ep)
    if listen is None:
        listen = []
        for ep in _get(z, "listen", []) or []:
            ephemeral = re.sub(r":\d+$", ":0", ep)
            if ephemeral not in listen:
                listen.append(ephemeral)
    return {
        "prefix": _get(bus_cfg, "prefix", "site"),
        "zenoh": {
            "mode": _get(z, "mode", "peer"),
            "listen": list(listen),
            "connect": list(connect),
            "multicast": bool(_get(z, "multicast", False)),
        },
    }


def open_site_bus(bus_cfg: Any, listen=None, connect=None, auth: Mapping | None = None) -> Bus:
    """Open the bus for a stand-alone process (``evdispatch driver``, ``monitor``).

    With explicit ``listen``/``connect`` endpoints, exactly those. Otherwise the process
    takes the site's configured ``listen`` endpoints when they are free (it is the first
    process of the site on this host, so others can reach it there) and else joins the
    process that holds them (:func:`joining_config`). ``auth``: see :func:`site_auth`.
    """
    if listen is not None or connect is not None:
        return Bus.open(joining_config(bus_cfg, listen=listen, connect=connect), auth)
    z = _get(bus_cfg, "zenoh", {}) or {}
    if _get(z, "mode", "peer") == "peer" and _get(z, "listen", []):
        try:
            return Bus.open(bus_cfg, auth)
        except BusError as exc:
            log.info("site endpoints taken (%s): joining the process that holds them", exc)
    return Bus.open(joining_config(bus_cfg), auth)


# --------------------------------------------------------------------------- bus


class Subscription:
    """A declared subscriber; ``close()`` undeclares it. ``received``/``malformed`` count."""

    def __init__(self, bus: Bus, key_expr: str):
        self.bus = bus
        self.key_expr = key_expr
        self.received = 0
        self.malformed = 0
        self._zsub = None
        self._closed = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._zsub is not None:
            try:
                self._zsub.undeclare()
            except zenoh.ZError:  # already gone with the session
                pass
        self.bus._forget(self)


class QueueSubscription(Subscription):
    """A subscription delivering ``(key, message)`` tuples into an asyncio queue.

    ``overflow`` counts messages dropped because the queue was full (oldest dropped first).
    """

    def __init__(self, bus: Bus, key_expr: str, loop: asyncio.AbstractEventLoop, maxsize: int):
        super().__init__(bus, key_expr)
        self.loop = loop
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=maxsize)
        self.overflow = 0

    def _put(self, item) -> None:  # runs in the loop thread
        if self._closed:
            return
        if self.queue.full():
            self.queue.get_nowait()
            self.overflow += 1
        self.queue.put_nowait(item)

    async def get(self):
        """Next ``(key, message)``."""
        return await self.queue.get()


class Bus:
    """A zenoh session speaking the evdispatch message codec.

    Use :meth:`Bus.open` (also a context manager). ``counters`` holds ``published``,
    ``received``, ``malformed`` and ``callback_errors``.
    """

    def __init__(self, session: zenoh.Session, prefix: str):
        self._session = session
        self.prefix = keys._check(prefix, "prefix")
        self.counters = {"published": 0, "received": 0, "malformed": 0, "callback_errors": 0}
        self._lock = threading.Lock()
        self._subs: list[Subscription] = []
        self._tokens: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------------------

    @classmethod
    def open(cls, bus_cfg: Any, auth: Mapping | None = None) -> Bus:
        """Open a session from the ``bus`` config section (model or mapping).

        Parameters
        ----------
        bus_cfg : object or mapping
            ``prefix`` (str) and ``zenoh`` (see :func:`zenoh_config`).
        auth : mapping, optional
            Credentials and access control of this component (:func:`site_auth`).

        Raises
        ------
        BusError
            The endpoints are invalid or (in client mode) no router is reachable.
        """
        prefix = keys._check(_get(bus_cfg, "prefix", "site"), "prefix")
        conf = zenoh_config(_get(bus_cfg, "zenoh", {}) or {}, auth)
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise BusError(f"cannot open the zenoh session: {exc}") from None
        return cls(session, prefix)

    def close(self) -> None:
        """Undeclare every subscriber and token, then close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for sub in list(self._subs):
            sub.close()
        for token in self._tokens:
            try:
                token.undeclare()
            except zenoh.ZError:
                pass
        self._tokens.clear()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self._publishers.clear()
        self._session.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] = self.counters.get(name, 0) + n

    def _forget(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("the bus is closed")

    # -- publish -----------------------------------------------------------------------------

    def publish(self, key: str, msg) -> None:
        """Encode a message and put it on ``key``.

        Express (not batched: lowest latency) and with blocking congestion control: under
        load the sender waits for queue space rather than silently dropping a message (the
        default DROP policy lost set-points on a busy host).
        """
        self.publish_raw(key, encode(msg))

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Put raw bytes on ``key`` (tools and tests; normal code uses :meth:`publish`)."""
        pub = self._publisher(key)
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            raise BusError(f"cannot publish on {key!r}: {exc}") from None
        self._count("published")

    def _publisher(self, key: str):
        self._check_open()
        with self._lock:
            pub = self._publishers.get(key)
        if pub is None:
            try:
                pub = self._session.declare_publisher(
                    key,
                    encoding="application/json",
                    express=True,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            except zenoh.ZError as exc:
                raise BusError(f"cannot publish on {key!r}: {exc}") from None
            with self._lock:
                if len(self._publishers) >= 1024:  # bound the cache (keys are few in practice)
                    self._publishers.pop(next(iter(self._publishers))).undeclare()
                self._publishers[key] = pub
        return pub

    def has_subscribers(self, key: str) -> bool:
        """Whether a subscriber anywhere on the bus (this session included) matches ``key``."""
        return bool(self._publisher(key).matching_status.matching)

    def wait_subscribers(self, key: str, timeout_s: float = 5.0) -> bool:
        """Block until :meth:`has_subscribers` (subscriptions propagate asynchronously)."""
        deadline = time.monotonic() + timeout_s
        while not self.has_subscribers(key):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    async def await_subscribers(self, key: str, timeout_s: float = 5.0) -> bool:
        """:meth:`wait_subscribers` for asyncio code (does not block the loop)."""
        deadline = time.monotonic() + timeout_s
        while not self.has_subscribers(key):
            if time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.005)
        return True

    # -- subscribe ---------------------------------------------------------------------------

    def _declare(self, sub: Subscription, deliver: Callable[[str, Any], None], expected) -> None:
        def handler(sample: zenoh.Sample) -> None:
            if sub._closed or self._closed:
                return
            key = str(sample.key_expr)
            try:
                msg = decode(sample.payload.to_bytes(), expected)
            except MessageError as exc:
                sub.malformed += 1
                self._count("malformed")
                log.warning("dropped malformed message on %s: %s", key, exc)
                return
            sub.received += 1
            self._count("received")
            try:
                deliver(key, msg)
            except Exception:  # a consumer's bug must not kill zenoh's thread
                self._count("callback_errors")
                log.exception("subscriber callback for %s failed", key)

        self._check_open()
        try:
            sub._zsub = self._session.declare_subscriber(sub.key_expr, handler)
        except zenoh.ZError as exc:
            raise BusError(f"cannot subscribe to {sub.key_expr!r}: {exc}") from None
        with self._lock:
            self._subs.append(sub)

    def subscribe(
        self, key_expr: str, callback: Callable[[str, Any], None], expected=None
    ) -> Subscription:
        """Call ``callback(key, message)`` for every valid message matching ``key_expr``.

        Parameters
        ----------
        key_expr : str
            Zenoh key expression (wildcards ``*`` and ``**`` allowed).
        callback : callable
            Runs on a zenoh thread; keep it short and thread-safe.
        expected : type or tuple of types, optional
            Message classes accepted; others count as malformed.
        """
        sub = Subscription(self, key_expr)
        self._declare(sub, callback, expected)
        return sub

    def subscribe_queue(
        self, key_expr: str, expected=None, maxsize: int = 1000
    ) -> QueueSubscription:
        """Like :meth:`subscribe`, delivering into an asyncio queue of the running loop."""
        loop = asyncio.get_running_loop()
        sub = QueueSubscription(self, key_expr, loop, maxsize)

        def deliver(key, msg):
            try:
                loop.call_soon_threadsafe(sub._put, (key, msg))
            except RuntimeError:  # loop already closed: the consumer is gone
                pass

        self._declare(sub, deliver, expected)
        return sub

    # -- liveliness --------------------------------------------------------------------------

    def declare_token(self, key: str):
        """Declare a liveliness token on ``key`` (undeclared on close or session loss)."""
        self._check_open()
        try:
            token = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise BusError(f"cannot declare liveliness token {key!r}: {exc}") from None
        self._tokens.append(token)
        return token

    def subscribe_alive(
        self, key_expr: str, callback: Callable[[str, bool], None], history: bool = True
    ) -> Subscription:
        """Call ``callback(key, alive)`` when a liveliness token appears (True) or goes (False).

        With ``history`` the tokens already present are reported at once.
        """
        self._check_open()
        sub = Subscription(self, key_expr)

        def handler(sample: zenoh.Sample) -> None:
            if sub._closed or self._closed:
                return
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self._count("callback_errors")
                log.exception("liveliness callback for %s failed", key_expr)

        try:
            sub._zsub = self._session.liveliness().declare_subscriber(
                key_expr, handler, history=history
            )
        except zenoh.ZError as exc:
            raise BusError(f"cannot subscribe to liveliness {key_expr!r}: {exc}") from None
        with self._lock:
            self._subs.append(sub)
        return sub


# --------------------------------------------------------------------------- in memory


def key_matches(key_expr: str, key: str) -> bool:
    """Whether zenoh key expression ``key_expr`` (``*`` one chunk, ``**`` any number of
    chunks, none included) matches the concrete ``key``."""
    want, have = key_expr.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(want):
            return j == len(have)
        if want[i] == "**":
            return any(match(i + 1, k) for k in range(j, len(have) + 1))
        return j < len(have) and want[i] in ("*", have[j]) and match(i + 1, j + 1)

    return match(0, 0)


class MemoryBus:
    """The :class:`Bus` interface within one process: every message encoded and decoded by
    the same codec, delivered at once in the publisher's thread, no network.

    For the controller's own logic where the transport is not under test (the cycle, the
    envelope, the daemon's bookkeeping): it makes such tests deterministic on a manual
    clock. Liveliness tokens are kept as a set of keys; :meth:`subscribe_alive` reports
    the tokens present at subscription and each later declaration.
    """

    def __init__(self, prefix: str = "site"):
        self.prefix = keys._check(prefix, "prefix")
        self.counters = {"published": 0, "received": 0, "malformed": 0, "callback_errors": 0}
        self._lock = threading.Lock()
        self._subs: list[tuple[Subscription, Callable[[str, Any], None], Any]] = []
        self._alive_subs: list[tuple[Subscription, Callable[[str, bool], None]]] = []
        self._tokens: set[str] = set()
        self._closed = False

    def __enter__(self) -> MemoryBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        self._closed = True
        with self._lock:
            self._subs.clear()
            self._alive_subs.clear()

    def _forget(self, sub: Subscription) -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s[0] is not sub]
            self._alive_subs = [s for s in self._alive_subs if s[0] is not sub]

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("the bus is closed")

    def publish(self, key: str, msg) -> None:
        self.publish_raw(key, encode(msg))

    def publish_raw(self, key: str, payload: bytes) -> None:
        self._check_open()
        self.counters["published"] += 1
        with self._lock:
            targets = [s for s in self._subs if key_matches(s[0].key_expr, key)]
        for sub, deliver, expected in targets:
            if sub._closed:
                continue
            try:
                msg = decode(payload, expected)
            except MessageError as exc:
                sub.malformed += 1
                self.counters["malformed"] += 1
                log.warning("dropped malformed message on %s: %s", key, exc)
                continue
            sub.received += 1
            self.counters["received"] += 1
            try:
                deliver(key, msg)
            except Exception:  # a consumer's bug must not reach the publisher
                self.counters["callback_errors"] += 1
                log.exception("subscriber callback for %s failed", key)

    def has_subscribers(self, key: str) -> bool:
        with self._lock:
            return any(key_matches(s[0].key_expr, key) for s in self._subs)

    def wait_subscribers(self, key: str, timeout_s: float = 5.0) -> bool:
        return self.has_subscribers(key)

    async def await_subscribers(self, key: str, timeout_s: float = 5.0) -> bool:
        return self.has_subscribers(key)

    def subscribe(self, key_expr: str, callback: Callable[[str, Any], None],
                  expected=None) -> Subscription:
        self._check_open()
        sub = Subscription(self, key_expr)  # type: ignore[arg-type]
        with self._lock:
            self._subs.append((sub, callback, expected))
        return sub

    def subscribe_queue(self, key_expr: str, expected=None, maxsize: int = 1000
                        ) -> QueueSubscription:
        loop = asyncio.get_running_loop()
        sub = QueueSubscription(self, key_expr, loop, maxsize)  # type: ignore[arg-type]

        def deliver(key, msg):
            try:
                loop.call_soon_threadsafe(sub._put, (key, msg))
            except RuntimeError:  # loop already closed: the consumer is gone
                pass

        with self._lock:
            self._subs.append((sub, deliver, expected))
        return sub

    def declare_token(self, key: str) -> str:
        self._check_open()
        with self._lock:
            self._tokens.add(key)
            targets = [s for s in self._alive_subs if key_matches(s[0].key_expr, key)]
        for _, cb in targets:
            cb(key, True)
        return key

    def subscribe_alive(self, key_expr: str, callback: Callable[[str, bool], None],
                        history: bool = True) -> Subscription:
        self._check_open()
        sub = Subscription(self, key_expr)  # type: ignore[arg-type]
        with self._lock:
            self._alive_subs.append((sub, callback))
            present = [k for k in self._tokens if key_matches(key_expr, k)]
        for k in present if history else ():
            callback(k, True)
        return sub
