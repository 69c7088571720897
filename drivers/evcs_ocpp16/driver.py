"""The OCPP 1.6J central system of one charging station (``driver: evcs_ocpp16``).

Charge points connect to ``ws://host:port/<charge point id>`` (``wss://`` with security
profile 2); every configured connector is a plug of the station. The WebSocket server and
the OCPP-J framing come from ``websockets`` and the ``ocpp`` package (whose JSON schemas
validate every payload in and out).

Handshake: an unknown charge point id, a missing ``ocpp1.6`` subprotocol or (security
profiles 1 and 2) a wrong HTTP basic-auth password is refused with HTTP 404, 400 or 401
before the WebSocket opens.

Charger -> driver: BootNotification (accepted, heartbeat interval from the config),
Heartbeat, StatusNotification, Authorize and StartTransaction (idTag accepted when the
config's ``id_tags`` lists it or is null), StopTransaction, MeterValues
(Power.Active.Import, Energy.Active.Import.Register, Current.Import, SoC). They become one
:class:`~evdispatch.messages.EvcsMeasurement` per poll, plugs in the station's order:
``session_id`` is the OCPP transaction id, ``e_delivered_kwh`` the register minus
``meterStart``, ``limit_kw`` the TxProfile (or fail-safe TxDefaultProfile) the charger
accepted. OCPP 1.6 carries no departure time, EV capacity, target SoC nor EV power limit:
they are None, except ``departure = start of the transaction + dwell_assumed_s`` when the
config sets that dwell.

Driver -> charger, after every (re)connection: GetConfiguration (learns
``ChargingScheduleAllowedChargingRateUnit``, ``ChargeProfileMaxStackLevel``), ChangeConfiguration
of ``HeartbeatInterval``, ``MeterValueSampleInterval`` and ``MeterValuesSampledData``, a
TxDefaultProfile on connector 0 at the station's ``failsafe_limit_kw`` (stack level 0: what
the charger does when nothing else is in force), then the TxProfile of the set-point in
force on every running transaction. A set-point on ``cmd/<device>`` becomes a
SetChargingProfile TxProfile per plug with a transaction (W if the charger allows it, else A
with the charge point's phases), valid until the set-point's ``valid_until`` but at most the
station's ``failsafe_timeout_s``, so a charger whose controller and driver are gone is at its
fail-safe within that time, as a CAN station is; the driver re-sends it before the
charger's copy lapses while the set-point is in force, sends it when a transaction starts,
and clears it (ClearChargingProfile) when the set-point lapses.

A transaction the driver did not see start (it ran before a restart of the driver) is
adopted from the first MeterValues that name it, so it gets its TxProfile.

A charge point that reports only some of its connectors is served on those: a connector
whose status the driver does not know is ``unknown`` in the measurement, the driver asks for
it (TriggerMessage StatusNotification, and MeterValues for a transaction without readings)
every ``TRIGGER_EVERY_S``, and the health is ``degraded`` naming it.

A call the charger rejects ("Rejected", "NotSupported", a CallError) or leaves unanswered
within ``timeout_s`` is counted (``calls_rejected``, ``calls_error``, ``calls_timeout``),
logged with the charger's reason, and makes the health ``degraded`` for a minute. A charge
point that disconnects makes its plugs ``faulted`` with no values at once (the whole
measurement invalid when no charge point is left).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import datetime as dt
import hmac
import http
import logging
import ssl
import time
from typing import Any

from ocpp.exceptions import OCPPError
from ocpp.routing import after, on
from ocpp.v16 import ChargePoint as _OcppChargePoint
from ocpp.v16 import call, call_result
from ocpp.v16.enums import Action
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed
from websockets.headers import parse_authorization_basic

from evdispatch.drivers.base import Driver
from evdispatch.drivers.config import station_of
from evdispatch.drivers.evcs_limits import clamp_plug_limits
from evdispatch.drivers.evcs_ocpp16.codec import (
    MEASURANDS,
    STATUS,
    allowed_units,
    charging_profile,
    iso,
    kw_to_limit,
    limit_to_kw,
    parse_time,
    read_meter_values,
    wire_keys,
)
from evdispatch.errors import EvDispatchError
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint, Health, PlugState

log = logging.getLogger(__name__)

SUBPROTOCOL = "ocpp1.6"
#: Profile ids the driver uses on every connector (one TxProfile, one TxDefaultProfile).
TX_PROFILE_ID, FAILSAFE_PROFILE_ID = 1, 2
#: How long a failed call keeps the health degraded [s].
DEGRADED_S = 60.0
#: Least time between two TriggerMessages for the same connector [s, driver clock].
TRIGGER_EVERY_S = 10.0


class OcppCallError(EvDispatchError):
    """A call to a charge point was rejected, answered with a CallError, or not answered."""


@dataclasses.dataclass
class _Connector:
    """What the driver knows of one connector (one plug)."""

    plug_id: str
    p_max_kw: float
    status: str | None = None
    error_code: str = "NoError"
    transaction_id: int | None = None
    tx_start: dt.datetime | None = None
    meter_start_kwh: float | None = None
    p_kw: float | None = None
    e_register_kwh: float | None = None
    soc: float | None = None
    i_a: float | None = None
    tx_limit_kw: float | None = None       # accepted TxProfile limit in force on the charger
    tx_sent_until: dt.datetime | None = None  # when the charger's copy lapses
    failsafe_kw: float | None = None        # accepted TxDefaultProfile limit
    triggered_at: dt.datetime | None = None  # last TriggerMessage for this connector
    tx_seen_at: dt.datetime | None = None    # driver time the transaction started
    tx_metered: bool = False                 # a meter reading arrived in this transaction

    def end_session(self) -> None:
        self.transaction_id = self.tx_start = self.meter_start_kwh = self.soc = None
        self.tx_limit_kw = self.tx_sent_until = None


class _Link:
    """One configured charge point: its connectors, its connection and what it told us."""

    def __init__(self, cfg: Any, plug_max: dict[str, float]):
        self.cfg = cfg
        self.id: str = cfg.id
        self.password: str | None = cfg.password
        self.phases = int(cfg.phases)
        self.voltage_v = float(cfg.voltage_v)
        self.connectors = {int(c): _Connector(p, plug_max[p])
                           for c, p in dict(cfg.connectors).items()}
        self.cp: _CentralSide | None = None
        self.connected = False
        self.booted = False
        self.units: tuple[str, ...] = ("W", "A")
        self.max_stack_level = 8
        self.configuration: dict[str, str] = {}
        self.setup_done = asyncio.Event()
        self.setup_at: dt.datetime | None = None

    @property
    def ready(self) -> bool:
        """Connected and at least one connector's status known (the others are unknown)."""
        return self.connected and any(c.status is not None for c in self.connectors.values())

    def unknown(self) -> list[int]:
        """Connectors of a connected charge point whose status it has not sent."""
        return [cid for cid, c in self.connectors.items() if c.status is None] \
            if self.connected else []

    @property
    def unit(self) -> str:
        return "W" if "W" in self.units or not self.units else "A"

    def connector_of(self, connector_id: int) -> _Connector | None:
        return self.connectors.get(int(connector_id))


class _CentralSide(_OcppChargePoint):
    """The ocpp handlers of one connection (central-system role)."""

    def __init__(self, link: _Link, driver: EvcsOcpp16Driver, connection):
        super().__init__(link.id, connection, response_timeout=driver.call_timeout_s)
        self.link = link
        self.driver = driver

    @on(Action.boot_notification)
    def on_boot(self, charge_point_vendor, charge_point_model, **_):
        self.driver.counters["boots"] += 1
        log.info("%s: %s booted (%s %s)", self.driver.device_id, self.link.id,
                 charge_point_vendor, charge_point_model)
        return call_result.BootNotification(current_time=iso(self.driver.now()),
                                            interval=self.driver.heartbeat_s, status="Accepted")

    @after(Action.boot_notification)
    def after_boot(self, **_):
        self.link.booted = True
        self.driver.start_setup(self.link)

    @on(Action.heartbeat)
    def on_heartbeat(self, **_):
        return call_result.Heartbeat(current_time=iso(self.driver.now()))

    @on(Action.status_notification)
    def on_status(self, connector_id, error_code, status, **_):
        conn = self.link.connector_of(connector_id)
        if conn is not None:
            conn.status, conn.error_code = status, error_code
        return call_result.StatusNotification()

    @on(Action.authorize)
    def on_authorize(self, id_tag, **_):
        return call_result.Authorize(id_tag_info={"status": self.driver.id_tag_status(id_tag)})

    @on(Action.start_transaction)
    def on_start(self, connector_id, id_tag, meter_start, timestamp, **_):
        status = self.driver.id_tag_status(id_tag)
        tx_id = self.driver.next_transaction_id()
        conn = self.link.connector_of(connector_id)
        if conn is not None and status == "Accepted":
            conn.end_session()
            conn.transaction_id = tx_id
            conn.tx_start = parse_time(timestamp)
            conn.meter_start_kwh = meter_start / 1000.0
            conn.tx_seen_at, conn.tx_metered = self.driver.now(), False
            self.driver.counters["transactions_started"] += 1
        return call_result.StartTransaction(transaction_id=tx_id, id_tag_info={"status": status})

    @after(Action.start_transaction)
    def after_start(self, **_):
        self.driver.wake_sync()  # the set-point in force goes to the new transaction

    @on(Action.stop_transaction)
    def on_stop(self, meter_stop, timestamp, transaction_id, **_):
        for conn in self.link.connectors.values():
            if conn.transaction_id == transaction_id:
                conn.e_register_kwh = meter_stop / 1000.0
                conn.end_session()
                self.driver.counters["transactions_stopped"] += 1
        return call_result.StopTransaction(id_tag_info={"status": "Accepted"})

    @on(Action.meter_values)
    def on_meter_values(self, connector_id, meter_value, transaction_id=None, **_):
        conn = self.link.connector_of(connector_id)
        if conn is not None and transaction_id is not None and conn.transaction_id is None:
            # a transaction started before this driver ran (a restart): adopt it, so that it
            # gets its TxProfile; its meterStart is unknown, so is its delivered energy
            conn.transaction_id, conn.tx_seen_at = int(transaction_id), self.driver.now()
            self.driver.counters["transactions_adopted"] += 1
            self.driver.wake_sync()
        if conn is not None:
            # the library gives snake_case keys; the codec reads the wire's camelCase
            values = read_meter_values(wire_keys(meter_value), self.link.voltage_v, self.link.phases)
            for key, value in values.items():
                setattr(conn, key, value)
            conn.tx_metered = conn.tx_metered or (conn.transaction_id is not None
                                                  and "p_kw" in values)
            self.driver.counters["meter_values"] += 1
        return call_result.MeterValues()



class EvcsOcpp16Driver(Driver):
    """OCPP 1.6J central system of one station (see the module docstring).

    Parameters
    ----------
    device_cfg : EvcsOcpp16Device
        ``host``/``port`` to listen on, ``security_profile``, ``tls_cert``/``tls_key``,
        ``charge_points`` (id, password, connectors -> plugs, phases, voltage_v),
        ``id_tags``, ``heartbeat_s``, ``meter_interval_s``, ``dwell_assumed_s``, ``poll_s``,
        ``timeout_s``.
    bus : evdispatch.bus.Bus
    site_cfg : SiteConfig
        Gives the station (``resources.evcs`` of the same id: plugs, ``failsafe_limit_kw``,
        ``failsafe_timeout_s``) and resolves ``tls_*``.
    station : Evcs, optional
        The station resource, instead of looking it up in ``site_cfg``.
    **kwargs
        Passed to :class:`evdispatch.drivers.base.Driver`.

    Notes
    -----
    Counters added to the base ones: ``handshakes``, ``handshakes_refused``,
    ``disconnects``, ``boots``, ``meter_values``, ``transactions_started``,
    ``transactions_stopped``, ``calls``, ``calls_rejected``, ``calls_error``,
    ``calls_timeout``, ``profiles_accepted``, ``profiles_cleared``.
    """

    kind = "evcs_ocpp16"
    measurement_type = EvcsMeasurement
    setpoint_type = EvcsSetpoint

    def __init__(self, device_cfg, bus, *, site_cfg=None, station=None, **kwargs):
        # the server is always up: "connecting" is waiting for a charger, retried every poll
        kwargs.setdefault("backoff_max_s", float(device_cfg.poll_s))
        super().__init__(device_cfg, bus, site_cfg=site_cfg, **kwargs)
        if station is None:
            if site_cfg is None:
                raise EvDispatchError(f"{self.device_id}: needs site_cfg or station")
            station = station_of(site_cfg, self.device_id)
        self.station = station
        self.host = device_cfg.host
        self.port = int(device_cfg.port)
        self.security_profile = int(device_cfg.security_profile)
        tags = device_cfg.id_tags
        self.id_tags = None if tags is None else set(tags)
        self.heartbeat_s = int(device_cfg.heartbeat_s)
        self.meter_interval_s = int(device_cfg.meter_interval_s)
        #: TxDefaultProfile limit and longest TxProfile validity: the station's fail-safe.
        self.failsafe_kw = float(getattr(station, "failsafe_limit_kw", 0.0))
        self.profile_s = float(getattr(station, "failsafe_timeout_s", 30.0))
        dwell = device_cfg.dwell_assumed_s
        self.dwell = None if dwell is None else dt.timedelta(seconds=float(dwell))
        self.call_timeout_s = 0.8 * self.timeout_s
        self._plug_max = {p.id: float(p.p_max_kw) for p in station.plugs}
        self.links = {c.id: _Link(c, self._plug_max)
                      for c in device_cfg.charge_points}
        self._by_plug = {conn.plug_id: (link, cid) for link in self.links.values()
                         for cid, conn in link.connectors.items()}
        self.counters.update(dict.fromkeys(
            ("handshakes", "handshakes_refused", "disconnects", "boots", "meter_values",
             "transactions_started", "transactions_stopped", "calls", "calls_rejected",
             "calls_error", "calls_timeout", "profiles_accepted", "profiles_cleared",
             "triggers_sent", "transactions_adopted"), 0))
        self.last_call_failure: str = ""
        self._failure_mono = -1e9
        self._tx_id = int(time.time()) % 1_000_000 * 1000  # distinct across driver restarts
        self._server = None
        self._tasks: set[asyncio.Task] = set()
        self._sync_wake: asyncio.Event | None = None
        self._any_ready: asyncio.Event | None = None

    # ------------------------------------------------------------------ server

    def _ssl_context(self) -> ssl.SSLContext | None:
        if self.security_profile != 2:
            return None
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        ctx.load_cert_chain(self.resolve(self.device_cfg.tls_cert),
                            self.resolve(self.device_cfg.tls_key))
        return ctx

    def _process_request(self, connection, request):
        """Refuse at the handshake: unknown id (404), no ocpp1.6 (400), bad password (401)."""
        cp_id = request.path.split("?", 1)[0].rstrip("/").rsplit("/", 1)[-1]
        link = self.links.get(cp_id)
        offered = ",".join(request.headers.get_all("Sec-WebSocket-Protocol"))
        if link is None:
            return self._refuse(connection, http.HTTPStatus.NOT_FOUND,
                                f"unknown charge point {cp_id!r}")
        if SUBPROTOCOL not in [p.strip() for p in offered.split(",")]:
            return self._refuse(connection, http.HTTPStatus.BAD_REQUEST,
                                f"{cp_id}: subprotocol {SUBPROTOCOL} not offered")
        if self.security_profile in (1, 2):
            try:
                user, password = parse_authorization_basic(request.headers["Authorization"])
            except Exception:
                user, password = None, None
            if not (user == cp_id and link.password is not None
                    and hmac.compare_digest(password.encode(), link.password.encode())):
                resp = self._refuse(connection, http.HTTPStatus.UNAUTHORIZED,
                                    f"{cp_id}: wrong or missing basic-auth credentials")
                resp.headers["WWW-Authenticate"] = 'Basic realm="ocpp"'
                return resp
        return None

    def _refuse(self, connection, status, reason: str):
        self.counters["handshakes_refused"] += 1
        log.warning("%s: handshake refused: %s", self.device_id, reason)
        return connection.respond(status, reason + "\n")

    async def _handler(self, connection) -> None:
        cp_id = connection.request.path.split("?", 1)[0].rstrip("/").rsplit("/", 1)[-1]
        link = self.links[cp_id]
        if link.cp is not None:  # a second connection replaces the first (charger rebooted)
            with contextlib.suppress(Exception):
                await link.cp._connection.close()
        self.counters["handshakes"] += 1
        cp = _CentralSide(link, self, connection)
        link.cp, link.connected, link.booted = cp, True, False
        link.setup_done = asyncio.Event()
        setup = asyncio.create_task(self._setup_when_talking(link), name=f"{cp_id}-setup")
        try:
            await cp.start()
        except ConnectionClosed:
            pass
        finally:
            setup.cancel()
            if link.cp is cp:
                link.cp, link.connected = None, False
                for conn in link.connectors.values():
                    conn.status = None
                self.counters["disconnects"] += 1
                if not any(lk.connected for lk in self.links.values()):
                    self._any_ready.clear()
                log.warning("%s: charge point %s disconnected", self.device_id, cp_id)
                self._publish_now()

    def _publish_now(self) -> None:
        """Publish the measurement at once (a charge point went away)."""
        try:
            meas = self._measurement()
        except Exception as exc:
            self.detail = f"{exc}"
            self._publish_invalid("invalid")
            return
        self._publish(meas)

    async def connect(self) -> None:
        if self._server is None:
            self._sync_wake = asyncio.Event()
            self._any_ready = asyncio.Event()
            self._server = await serve(self._handler, self.host, self.port,
                                       subprotocols=[SUBPROTOCOL],
                                       process_request=self._process_request,
                                       ssl=self._ssl_context(), ping_interval=20,
                                       ping_timeout=20)
            self._spawn(self._sync_loop(), "profile-sync")
        await self._any_ready.wait()

    async def close(self) -> None:
        """The server stays up while the driver runs: chargers reconnect to it."""

    async def run(self) -> None:
        try:
            await super().run()
        finally:
            await self._shutdown()

    async def _shutdown(self) -> None:
        tasks, self._tasks = list(self._tasks), set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        server, self._server = self._server, None
        if server is not None:
            server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(server.wait_closed(), 2.0)

    def _spawn(self, coro, name: str) -> asyncio.Task:
        task = asyncio.create_task(coro, name=f"{self.device_id}-{name}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # ------------------------------------------------------------------ calls

    async def _call(self, link: _Link, payload, accept=("Accepted",)):
        """One call; raises OcppCallError (counted, logged) unless the charger accepts."""
        action = type(payload).__name__
        cp = link.cp
        if cp is None:
            raise OcppCallError(f"{link.id}: not connected ({action})")
        self.counters["calls"] += 1
        try:
            result = await cp.call(payload, suppress=False)
        except TimeoutError:
            self._failed("calls_timeout", f"{link.id} {action}: no answer in "
                                          f"{self.call_timeout_s:.3g} s")
        except OCPPError as exc:
            self._failed("calls_error", f"{link.id} {action}: CallError {exc.code}: "
                                        f"{exc.description} {exc.details or ''}".rstrip())
        status = getattr(result, "status", None)
        if accept and status is not None and str(status) not in accept:
            self._failed("calls_rejected", f"{link.id} {action}: {status}")
        return result

    def _failed(self, counter: str, reason: str):
        self.counters[counter] += 1
        self.last_call_failure = reason
        self._failure_mono = time.monotonic()
        log.warning("%s: %s", self.device_id, reason)
        raise OcppCallError(reason)

    def health(self) -> Health:
        h = super().health()
        if h.status != "ok":
            return h
        if time.monotonic() - self._failure_mono < DEGRADED_S:
            return h.model_copy(update={"status": "degraded",
                                        "detail": f"call failed: {self.last_call_failure}"})
        unknown = [f"{link.id} connector {cid}" for link in self.links.values()
                   for cid in link.unknown()]
        if unknown:
            return h.model_copy(update={"status": "degraded", "detail": (
                f"status not reported, asked by TriggerMessage: {', '.join(unknown)}")})
        return h

    # ------------------------------------------------------------------ set-up, profiles

    def start_setup(self, link: _Link) -> None:
        """Run the set-up of a charge point after its BootNotification was answered."""
        self._spawn(self._setup(link), f"{link.id}-boot")

    async def _setup_when_talking(self, link: _Link) -> None:
        """A charge point that reconnects without booting is set up after its first
        StatusNotification; one that boots, after its BootNotification."""
        while not link.booted and not any(c.status for c in link.connectors.values()):
            await asyncio.sleep(0.02)
        if not link.booted:
            await self._setup(link)

    async def _setup(self, link: _Link) -> None:
        if link.setup_done.is_set():
            return
        link.setup_done.set()
        link.setup_at = self.now()
        with contextlib.suppress(OcppCallError):
            conf = await self._call(link, call.GetConfiguration(), accept=())
            link.configuration = {k["key"]: k.get("value", "")
                                  for k in (conf.configuration_key or [])}
        units = allowed_units(link.configuration.get("ChargingScheduleAllowedChargingRateUnit"))
        link.units = units or ("W", "A")
        with contextlib.suppress(ValueError):
            link.max_stack_level = int(link.configuration.get("ChargeProfileMaxStackLevel", 8))
        for key, value in (("HeartbeatInterval", self.heartbeat_s),
                           ("MeterValueSampleInterval", self.meter_interval_s),
                           ("MeterValuesSampledData", ",".join(MEASURANDS))):
            with contextlib.suppress(OcppCallError):
                await self._call(link, call.ChangeConfiguration(key=key, value=str(value)),
                                 accept=("Accepted", "RebootRequired"))
        await self._send_failsafe(link)
        for conn in link.connectors.values():
            conn.tx_sent_until = None  # the charger may have lost its profiles
        self._any_ready.set()
        self.wake_sync()

    async def _send_failsafe(self, link: _Link) -> None:
        # connector 0: one limit for every connector
        p_kw = min(min(self.failsafe_kw, c.p_max_kw) for c in link.connectors.values())
        unit = link.unit
        profile = charging_profile(FAILSAFE_PROFILE_ID, "TxDefaultProfile", 0,
                                   kw_to_limit(p_kw, unit, link.phases, link.voltage_v), unit,
                                   self.now(), phases=link.phases if unit == "A" else None)
        try:
            await self._call(link, call.SetChargingProfile(connector_id=0,
                                                           cs_charging_profiles=profile))
        except OcppCallError:
            return
        self.counters["profiles_accepted"] += 1
        for conn in link.connectors.values():
            conn.failsafe_kw = p_kw

    async def _send_tx(self, link: _Link, conn_id: int, limit_kw: float,
                       valid_until: dt.datetime) -> None:
        conn = link.connectors[conn_id]
        now = self.now()
        until = min(valid_until, now + dt.timedelta(seconds=self.profile_s))
        unit = link.unit
        limit = kw_to_limit(limit_kw, unit, link.phases, link.voltage_v)
        profile = charging_profile(TX_PROFILE_ID, "TxProfile", min(1, link.max_stack_level),
                                   limit, unit, now, valid_to=until,
                                   transaction_id=conn.transaction_id,
                                   phases=link.phases if unit == "A" else None)
        await self._call(link, call.SetChargingProfile(connector_id=conn_id,
                                                       cs_charging_profiles=profile))
        self.counters["profiles_accepted"] += 1
        conn.tx_sent_until = until
        conn.tx_limit_kw = (limit / 1000.0 if unit == "W"
                            else limit_to_kw(limit, unit, link.phases, link.voltage_v))

    def wake_sync(self) -> None:
        if self._sync_wake is not None:
            self._sync_wake.set()

    def _due(self) -> list[tuple[_Link, int, float, dt.datetime]]:
        """TxProfiles to (re-)send: the set-point in force on each running transaction whose
        profile was never sent, or lapses within the re-send margin."""
        sp = self.active
        now = self.now()
        if sp is None or sp.valid_until <= now:
            return []
        margin = dt.timedelta(seconds=max(2.0 * self.poll_s, 0.5 * self.profile_s))
        out = []
        for plug, limit_kw in sp.limits_kw.items():
            link, cid = self._by_plug[plug]
            conn = link.connectors[cid]
            if not (link.connected and link.setup_done.is_set()
                    and conn.transaction_id is not None):
                continue
            sent = conn.tx_sent_until
            if sent is None or (sent < sp.valid_until and sent - now <= margin):
                out.append((link, cid, limit_kw, sp.valid_until))
        return out

    async def _sync_loop(self) -> None:
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._sync_wake.wait(), self.poll_s)
            self._sync_wake.clear()
            if self._due():
                await self._write_locked(self._resend_due, "TxProfile (re-)send")
            for link, cid, what in self._triggers_due():
                self._spawn(self._trigger(link, cid, what), f"{link.id}-trigger-{cid}")

    def _triggers_due(self) -> list[tuple[_Link, int, str]]:
        """TriggerMessages to send: the status of a connector not reported within
        TRIGGER_EVERY_S of the set-up, the meter of a transaction without readings for two
        sample intervals; at most one per connector every TRIGGER_EVERY_S."""
        now = self.now()
        every = dt.timedelta(seconds=TRIGGER_EVERY_S)
        meter_wait = dt.timedelta(seconds=2.0 * self.meter_interval_s)
        out = []
        for link in self.links.values():
            if not (link.connected and link.setup_done.is_set() and link.setup_at is not None
                    and now - link.setup_at >= every):
                continue
            for cid, conn in link.connectors.items():
                if conn.triggered_at is not None and now - conn.triggered_at < every:
                    continue
                if conn.status is None:
                    out.append((link, cid, "StatusNotification"))
                elif (conn.transaction_id is not None and not conn.tx_metered
                      and conn.tx_seen_at is not None and now - conn.tx_seen_at >= meter_wait):
                    out.append((link, cid, "MeterValues"))
                else:
                    continue
                conn.triggered_at = now
        return out

    async def _trigger(self, link: _Link, cid: int, what: str) -> None:
        with contextlib.suppress(OcppCallError):
            await self._call(link, call.TriggerMessage(requested_message=what,
                                                       connector_id=cid))
            self.counters["triggers_sent"] += 1

    async def _resend_due(self) -> None:
        # under the I/O lock: what is due is decided after a concurrent write has finished
        for link, cid, limit_kw, until in self._due():
            await self._send_tx(link, cid, limit_kw, until)

    # ------------------------------------------------------------------ Driver surface

    def id_tag_status(self, id_tag: str) -> str:
        return "Accepted" if self.id_tags is None or id_tag in self.id_tags else "Invalid"

    def next_transaction_id(self) -> int:
        self._tx_id = self._tx_id % 2_000_000_000 + 1
        return self._tx_id

    def _measurement(self) -> EvcsMeasurement:
        if not any(link.ready for link in self.links.values()):
            down = ", ".join(i for i, lk in self.links.items() if not lk.ready)
            raise ConnectionError(f"no charge point connected and reporting (down: {down})")
        plugs = []
        for p in self.station.plugs:
            link, cid = self._by_plug[p.id]
            conn = link.connectors[cid]
            if not link.connected:
                plugs.append(PlugState(plug=p.id, status="faulted"))
                continue
            if conn.status is None:  # asked for by TriggerMessage; served once reported
                plugs.append(PlugState(plug=p.id, status="unknown"))
                continue
            tx = conn.transaction_id is not None
            e = (None if not tx or conn.e_register_kwh is None or conn.meter_start_kwh is None
                 else max(conn.e_register_kwh - conn.meter_start_kwh, 0.0))
            limit = conn.tx_limit_kw if conn.tx_limit_kw is not None else conn.failsafe_kw
            plugs.append(PlugState(
                plug=p.id,
                status=STATUS.get(conn.status, "faulted"),
                session_id=str(conn.transaction_id) if tx else None,
                soc=conn.soc if tx else None,
                departure=(conn.tx_start + self.dwell if tx and self.dwell and conn.tx_start
                           else None),
                p_kw=conn.p_kw,
                e_delivered_kwh=e,
                limit_kw=None if limit is None else round(limit, 3),
            ))
        return EvcsMeasurement(device=self.device_id, valid=True, ts=self.now(), plugs=plugs)

    async def read(self) -> EvcsMeasurement:
        return self._measurement()

    def clamp(self, setpoint):
        """Keep the plugs of this station, each limit in [0, plug p_max_kw]; None if none."""
        return clamp_plug_limits(setpoint, self._plug_max, self.device_id)

    async def write(self, setpoint) -> None:
        """One TxProfile per plug with a running transaction (the others get theirs when
        their transaction starts); raises when a charger did not accept."""
        jobs = []
        for plug, limit_kw in setpoint.limits_kw.items():
            link, cid = self._by_plug[plug]
            conn = link.connectors[cid]
            if link.connected and conn.transaction_id is not None:
                jobs.append(self._send_tx(link, cid, limit_kw, setpoint.valid_until))
        results = await asyncio.gather(*jobs, return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        if errors:
            raise errors[0]

    async def on_controller_lost(self) -> None:
        """The controller is gone: its TxProfiles out at once, so that every charge point is
        on its TxDefaultProfile (the station's fail-safe) without waiting for their end."""
        await self.expire_now()

    async def on_expired(self, setpoint) -> None:
        """Clear the lapsed TxProfiles: the chargers fall back to the fail-safe default."""
        for plug in setpoint.limits_kw:
            if plug not in self._by_plug:
                continue
            link, cid = self._by_plug[plug]
            conn = link.connectors[cid]
            conn.tx_limit_kw = conn.tx_sent_until = None
            if link.connected:
                with contextlib.suppress(OcppCallError):
                    await self._call(link, call.ClearChargingProfile(id=TX_PROFILE_ID,
                                                                     connector_id=cid),
                                     accept=("Accepted", "Unknown"))
                    self.counters["profiles_cleared"] += 1


DRIVER = EvcsOcpp16Driver
