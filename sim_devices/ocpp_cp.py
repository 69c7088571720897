"""OCPP 1.6J charge points of one station, on the EV-session physics of the CAN station.

:class:`OcppStationSim` runs the station's plugs with
:class:`~evdispatch.sim_devices.ev_session.StationPhysics` (the same model as the CAN
simulator) and, for every ``charge_points`` entry of the ``evcs_ocpp16`` device, one
WebSocket client to the central system at ``ws://host:port/<id>`` (``wss://`` and basic auth
per the security profile). Each charge point behaves as a charger does:

- on power-up: BootNotification, then a StatusNotification per connector; Heartbeat every
  ``HeartbeatInterval``; reconnects with capped exponential back-off (wall clock) and, after
  a reconnection, sends its StatusNotifications again (no new boot); transaction messages
  that arise while offline are queued and sent in order on reconnection;
- an EV plugs in: Authorize, StartTransaction (idTag of the session, else ``id_tag``), then
  MeterValues every ``MeterValueSampleInterval`` (simulated clock; Power.Active.Import,
  Energy.Active.Import.Register, Current.Import, SoC) and at the start and end of a
  transaction; the EV leaves: StopTransaction;
- smart charging as OCPP 1.6 section 3.13: profiles per connector (connector 0 = every
  connector), a TxProfile of the running transaction over a TxDefaultProfile (connector's
  own over connector 0's), the highest valid stack level first; validity from ``validFrom``
  / ``validTo`` and the schedule's start and ``duration`` on the simulated clock; limits in
  W or in A with ``numberPhases`` (at most the charge point's phases); below 6 A per phase
  the connector suspends (0 kW); with no valid profile the ``failsafe_kw`` (default: the
  plug rating) applies. TxProfiles end with their transaction.

Fault injection for tests: ``reject`` (actions answered "Rejected"), ``silent`` (actions
never answered), ``password`` (a wrong one), :meth:`drop` (close the connections),
``quiet_status`` / ``quiet_meter`` (connector ids whose StatusNotification / MeterValues
the charger sends only when a TriggerMessage asks for them).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import datetime as dt
import logging
import ssl
from pathlib import Path
from typing import Any

from ocpp.routing import on
from ocpp.v16 import ChargePoint as _OcppChargePoint
from ocpp.v16 import call, call_result
from ocpp.v16.enums import Action
from websockets.asyncio.client import connect
from websockets.headers import build_authorization_basic

from evdispatch.drivers.evcs_ocpp16.codec import (
    iso,
    limit_to_kw,
    parse_time,
    schedule_limit,
    wire_keys,
)
from evdispatch.sim_devices.ev_session import PlugSim, StationPhysics

log = logging.getLogger(__name__)


def _get(obj: Any, name: str, default: Any = None) -> Any:
    """A field of a config entry given as a pydantic model or a dict."""
    return obj.get(name, default) if isinstance(obj, dict) else getattr(obj, name, default)

#: OCPP status of the physics' plug status.
_OCPP_STATUS = {"available": "Available", "preparing": "Preparing", "charging": "Charging",
                "suspended": "SuspendedEV", "faulted": "Faulted"}


@dataclasses.dataclass
class _Conn:
    """One connector of a simulated charge point."""

    connector_id: int
    plug: PlugSim
    transaction_id: int | None = None
    tx_start: dt.datetime | None = None
    register_wh: float = 0.0          # energy register at the start of the session [Wh]
    authorized: bool = True
    sent_status: str | None = None
    triggered: bool = False           # a TriggerMessage asked for its status
    session_key: int | None = None    # physics session id the transaction belongs to


class _ChargerSide(_OcppChargePoint):
    """ocpp handlers of one simulated charge point (calls from the central system)."""

    def __init__(self, cp: _SimChargePoint, connection):
        super().__init__(cp.id, connection, response_timeout=cp.sim.call_timeout_s)
        self.cp = cp

    def _blocked(self, action: str) -> bool:
        return action in self.cp.sim.reject

    @on(Action.set_charging_profile, skip_schema_validation=False)
    def on_set_profile(self, connector_id, cs_charging_profiles, **_):
        status = self.cp.set_profile(connector_id, wire_keys(cs_charging_profiles))
        if self._blocked("SetChargingProfile"):
            status = "Rejected"
        return call_result.SetChargingProfile(status=status)

    @on(Action.clear_charging_profile)
    def on_clear_profile(self, id=None, connector_id=None, charging_profile_purpose=None,
                         stack_level=None, **_):
        n = self.cp.clear_profiles(id, connector_id, charging_profile_purpose, stack_level)
        return call_result.ClearChargingProfile(status="Accepted" if n else "Unknown")

    @on(Action.change_configuration)
    def on_change_configuration(self, key, value, **_):
        return call_result.ChangeConfiguration(status=self.cp.change_configuration(key, value))

    @on(Action.get_configuration)
    def on_get_configuration(self, key=None, **_):
        known, unknown = self.cp.get_configuration(key)
        return call_result.GetConfiguration(configuration_key=known, unknown_key=unknown or None)

    @on(Action.trigger_message)
    def on_trigger(self, requested_message, connector_id=None, **_):
        return call_result.TriggerMessage(status=self.cp.trigger(requested_message, connector_id))



class _SimChargePoint:
    """One charge point: configuration keys, installed profiles, connectors, the client."""

    def __init__(self, sim: OcppStationSim, cfg: Any):
        self.sim = sim
        self.id = _get(cfg, "id")
        self.password = _get(cfg, "password")
        self.phases = int(_get(cfg, "phases", 3) or 3)
        self.voltage_v = float(_get(cfg, "voltage_v", 230.0) or 230.0)
        plugs = {p.plug_id: p for p in sim.plugs}
        self.conns = {int(c): _Conn(int(c), plugs[p]) for c, p in dict(_get(cfg, "connectors")).items()}
        self.config = {
            "HeartbeatInterval": "60", "MeterValueSampleInterval": "10",
            "MeterValuesSampledData": "Energy.Active.Import.Register",
            "ChargingScheduleAllowedChargingRateUnit": sim.rate_units,
            "ChargeProfileMaxStackLevel": str(sim.max_stack_level),
            "ChargingScheduleMaxPeriods": "24", "MaxChargingProfilesInstalled": "10",
            "NumberOfConnectors": str(len(self.conns)),
        }
        self.read_only = {"ChargingScheduleAllowedChargingRateUnit", "ChargeProfileMaxStackLevel",
                          "ChargingScheduleMaxPeriods", "MaxChargingProfilesInstalled",
                          "NumberOfConnectors"}
        # installed profiles: (connector id, profile, received at)
        self.profiles: list[tuple[int, dict, dt.datetime]] = []
        self.ocpp: _ChargerSide | None = None
        self.connected = asyncio.Event()
        self.booted = False
        self.outbox: list[tuple[str, int]] = []   # ("start" | "stop", connector id), in order
        self.stop_data: dict[int, tuple[int, float, dt.datetime]] = {}
        self.meter_now: set[int] = set()  # connectors whose MeterValues a trigger asked for
        self.wake = asyncio.Event()
        self.connection = None

    # ------------------------------------------------------------------ profiles

    def set_profile(self, connector_id: int, profile: dict) -> str:
        purpose = profile["chargingProfilePurpose"]
        unit = profile["chargingSchedule"]["chargingRateUnit"]
        allowed = {"Current": "A", "Power": "W"}
        units = {allowed.get(u.strip(), u.strip()) for u in self.sim.rate_units.split(",")}
        if connector_id != 0 and connector_id not in self.conns:
            return "Rejected"
        if profile["stackLevel"] > self.sim.max_stack_level or unit not in units:
            return "Rejected"
        if purpose == "TxProfile":
            conn = self.conns.get(connector_id)
            if conn is None or conn.transaction_id is None or \
                    profile.get("transactionId", conn.transaction_id) != conn.transaction_id:
                return "Rejected"
        if purpose == "ChargePointMaxProfile" and connector_id != 0:
            return "Rejected"
        self.profiles = [
            (c, p, t) for c, p, t in self.profiles
            if p["chargingProfileId"] != profile["chargingProfileId"]
            and not (c == connector_id and p["stackLevel"] == profile["stackLevel"]
                     and p["chargingProfilePurpose"] == purpose)
        ]
        now = self.sim.clock.now()
        self.profiles.append((connector_id, profile, now))
        self.sim.counters["profiles_installed"] += 1
        if purpose == "TxProfile":
            self.sim.counters["tx_profiles_installed"] += 1
            self._limit_accepted(self.conns[connector_id], profile, now)
        for cb in list(self.sim.on_profile):
            cb(self.id, connector_id, profile)
        return "Accepted"

    def _limit_accepted(self, conn: _Conn, profile: dict, now: dt.datetime) -> None:
        """A TxProfile is the plug's limit: keep it on the plug (``limit_kw``, ``limit_until``)
        as the CAN station does, and tell the ``on_limit`` callbacks."""
        got = schedule_limit(profile, now, conn.tx_start, now)
        if got is None:
            return
        plug = conn.plug
        plug.limit_kw = min(self._to_kw(*got), plug.p_max_kw)
        plug.limit_until = parse_time(profile["validTo"]) if "validTo" in profile else None
        for cb in list(self.sim.on_limit):
            cb(plug.plug_id, plug.limit_kw)

    def clear_profiles(self, pid=None, connector_id=None, purpose=None, stack_level=None) -> int:
        keep = []
        for c, p, t in self.profiles:
            match = (p["chargingProfileId"] == pid) if pid is not None else (
                (connector_id is None or c == connector_id)
                and (purpose is None or p["chargingProfilePurpose"] == purpose)
                and (stack_level is None or p["stackLevel"] == stack_level))
            if not match:
                keep.append((c, p, t))
        n = len(self.profiles) - len(keep)
        self.profiles = keep
        self.sim.counters["profiles_cleared"] += n
        return n

    def limit_kw(self, conn: _Conn, now: dt.datetime) -> float | None:
        """The power limit of the profiles on a connector now [kW], None without one."""
        def best(purpose: str, connector_ids: tuple[int, ...]):
            for cid in connector_ids:  # the connector's own before connector 0's
                cands = [(p, t) for c, p, t in self.profiles
                         if c == cid and p["chargingProfilePurpose"] == purpose]
                for p, t in sorted(cands, key=lambda x: -x[0]["stackLevel"]):
                    got = schedule_limit(p, now, conn.tx_start, t)
                    if got is not None:
                        return got
            return None

        got = None
        if conn.transaction_id is not None:
            got = best("TxProfile", (conn.connector_id,))
        if got is None:
            got = best("TxDefaultProfile", (conn.connector_id, 0))
        limits = []
        if got is not None:
            limits.append(self._to_kw(*got))
        cp_max = best("ChargePointMaxProfile", (0,))
        if cp_max is not None:
            limits.append(self._to_kw(*cp_max))
        return min(limits) if limits else None

    def _to_kw(self, limit: float, unit: str, n_phases: int | None) -> float:
        phases = min(n_phases or self.phases, self.phases)
        return limit_to_kw(limit, unit, phases, self.voltage_v)

    # ------------------------------------------------------------------ triggers

    def trigger(self, requested: str, connector_id: int | None) -> str:
        """TriggerMessage: StatusNotification and MeterValues of one connector (or all)."""
        if "TriggerMessage" in self.sim.reject:
            return "Rejected"
        if requested not in ("StatusNotification", "MeterValues"):
            return "NotImplemented"
        if connector_id is not None and connector_id not in self.conns:
            return "Rejected"
        conns = [self.conns[connector_id]] if connector_id is not None else \
            list(self.conns.values())
        for conn in conns:
            if requested == "StatusNotification":
                conn.triggered, conn.sent_status = True, None
            else:
                self.meter_now.add(conn.connector_id)
        self.sim.counters["triggers"] += 1
        self.wake.set()
        return "Accepted"

    # ------------------------------------------------------------------ configuration

    def change_configuration(self, key: str, value: str) -> str:
        if "ChangeConfiguration" in self.sim.reject:
            return "Rejected"
        if key not in self.config:
            return "NotSupported"
        if key in self.read_only:
            return "Rejected"
        if key in ("HeartbeatInterval", "MeterValueSampleInterval"):
            try:
                if int(value) < 1:
                    return "Rejected"
            except ValueError:
                return "Rejected"
        self.config[key] = value
        self.wake.set()
        return "Accepted"

    def get_configuration(self, keys):
        wanted = list(self.config) if not keys else keys
        known = [{"key": k, "readonly": k in self.read_only, "value": self.config[k]}
                 for k in wanted if k in self.config]
        return known, [k for k in wanted if k not in self.config]

    # ------------------------------------------------------------------ client

    def url(self) -> str:
        dev = self.sim.device
        scheme = "wss" if self.sim.security_profile == 2 else "ws"
        return f"{scheme}://{_get(dev, 'host') or '127.0.0.1'}:{int(_get(dev, 'port'))}/{self.id}"

    async def run(self) -> None:
        """Connect, serve, and reconnect with back-off, until cancelled."""
        backoff = self.sim.backoff_initial_s
        while True:
            headers = {}
            password = self.sim.password.get(self.id, self.password)
            if self.sim.security_profile in (1, 2) and password is not None:
                headers["Authorization"] = build_authorization_basic(self.id, password)
            try:
                async with connect(self.url(), subprotocols=["ocpp1.6"],
                                   additional_headers=headers, ssl=self.sim.ssl_context(),
                                   open_timeout=5, proxy=None) as ws:
                    backoff = self.sim.backoff_initial_s
                    self.sim.counters["connects"] += 1
                    await self._session(ws)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # refused handshake, connection lost, bad answer
                self.sim.counters["connect_errors"] += 1
                log.info("%s: %s: %s; retry in %.3g s", self.id, type(exc).__name__, exc,
                         backoff)
            finally:
                self.ocpp = self.connection = None
                self.connected.clear()
            await asyncio.sleep(backoff)
            backoff = min(2.0 * backoff, self.sim.backoff_max_s)

    async def _session(self, ws) -> None:
        self.connection = ws
        cp = _ChargerSide(self, ws)
        self.ocpp = cp
        server = asyncio.create_task(self._serve(cp), name=f"{self.id}-serve")
        try:
            if not self.booted:
                res = await cp.call(call.BootNotification(charge_point_model="evdispatch-sim",
                                                          charge_point_vendor="evdispatch"))
                with contextlib.suppress(Exception):
                    self.config["HeartbeatInterval"] = str(int(res.interval))
                self.booted = True
            for conn in self.conns.values():
                conn.sent_status = None
            self.connected.set()
            tasks = [asyncio.create_task(self._events(cp)),
                     asyncio.create_task(self._meter_loop(cp)),
                     asyncio.create_task(self._heartbeat_loop(cp))]
            try:
                done, _ = await asyncio.wait([server, *tasks],
                                             return_when=asyncio.FIRST_COMPLETED)
                for t in done:
                    if t.exception() is not None:
                        raise t.exception()
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
        finally:
            server.cancel()
            await asyncio.gather(server, return_exceptions=True)

    async def _serve(self, cp: _ChargerSide) -> None:
        while True:
            raw = await cp._connection.recv()
            action = _action_of(raw)
            if action in self.sim.silent:
                continue  # fault injection: never answered
            await cp.route_message(raw)

    async def _heartbeat_loop(self, cp: _ChargerSide) -> None:
        while True:
            await asyncio.sleep(max(1.0, float(self.config["HeartbeatInterval"])))
            await cp.call(call.Heartbeat())

    async def _meter_loop(self, cp: _ChargerSide) -> None:
        clock = self.sim.clock
        due = clock.elapsed_s()
        while True:
            # a fixed grid of sample instants: a slow send does not shift the next one
            due += max(1.0, float(self.config["MeterValueSampleInterval"]))
            await clock.sleep(max(0.0, due - clock.elapsed_s()))
            for conn in self.conns.values():
                await self._meter(cp, conn, "Sample.Periodic")

    async def _meter(self, cp: _ChargerSide, conn: _Conn, context: str) -> None:
        if context != "Trigger" and conn.connector_id in self.sim.quiet_meter:
            return
        p = conn.plug
        now = self.sim.clock.now()
        i_a = p.p_kw * 1000.0 / (self.phases * self.voltage_v)
        values = [
            {"value": f"{p.p_kw * 1000.0:.1f}", "measurand": "Power.Active.Import",
             "unit": "W", "context": context},
            {"value": f"{self.register_wh(conn):.1f}",
             "measurand": "Energy.Active.Import.Register", "unit": "Wh", "context": context},
            {"value": f"{i_a:.2f}", "measurand": "Current.Import", "unit": "A",
             "context": context},
        ]
        if p.soc is not None and conn.transaction_id is not None:
            values.append({"value": f"{100.0 * p.soc:.1f}", "measurand": "SoC",
                           "unit": "Percent", "location": "EV", "context": context})
        await cp.call(call.MeterValues(connector_id=conn.connector_id,
                                       transaction_id=conn.transaction_id,
                                       meter_value=[{"timestamp": iso(now),
                                                     "sampledValue": values}]))
        self.sim.counters["meter_values"] += 1

    def register_wh(self, conn: _Conn) -> float:
        live = conn.plug.e_delivered_kwh * 1000.0 if conn.plug.session is not None else 0.0
        return conn.register_wh + live

    async def _events(self, cp: _ChargerSide) -> None:
        """Transactions queued by the physics, then status changes, on every wake."""
        while True:
            while self.outbox:
                kind, cid = self.outbox[0]
                conn = self.conns[cid]
                if kind == "start":
                    await self._start(cp, conn)
                else:
                    await self._stop(cp, conn)
                self.outbox.pop(0)
            while self.meter_now:
                await self._meter(cp, self.conns[self.meter_now.pop()], "Trigger")
            for conn in self.conns.values():
                if conn.connector_id in self.sim.quiet_status and not conn.triggered:
                    continue  # a charger that does not report this connector by itself
                status = _OCPP_STATUS[conn.plug.status]
                if conn.plug.session is not None and not conn.authorized:
                    status = "SuspendedEVSE"
                elif status == "SuspendedEV" and self.limit_kw(conn, self.sim.clock.now()) == 0:
                    status = "SuspendedEVSE"
                if status != conn.sent_status:
                    await cp.call(call.StatusNotification(connector_id=conn.connector_id,
                                                          error_code="NoError", status=status,
                                                          timestamp=iso(self.sim.clock.now())))
                    conn.sent_status = status
            self.wake.clear()
            await self.wake.wait()

    async def _start(self, cp: _ChargerSide, conn: _Conn) -> None:
        s = conn.plug.session
        if s is None or conn.plug.session_id != conn.session_key:
            return  # the EV left before the charger was online
        tag = getattr(s, "id_tag", None) or self.sim.id_tag
        res = await cp.call(call.Authorize(id_tag=tag))
        if res.id_tag_info["status"] != "Accepted":
            conn.authorized = False
            return
        res = await cp.call(call.StartTransaction(
            connector_id=conn.connector_id, id_tag=tag, meter_start=int(conn.register_wh),
            timestamp=iso(conn.tx_start or self.sim.clock.now())))
        if res.id_tag_info["status"] != "Accepted":
            conn.authorized = False
            return
        conn.transaction_id = res.transaction_id
        self.sim.counters["transactions"] += 1
        await self._meter(cp, conn, "Transaction.Begin")

    async def _stop(self, cp: _ChargerSide, conn: _Conn) -> None:
        data = self.stop_data.pop(conn.connector_id, None)
        tx_id = conn.transaction_id
        conn.transaction_id = conn.tx_start = None
        conn.authorized = True
        if data is None or tx_id is None:
            return
        _key, meter_stop_wh, t = data
        await cp.call(call.StopTransaction(meter_stop=int(meter_stop_wh), timestamp=iso(t),
                                           transaction_id=tx_id, reason="EVDisconnected"))
        await self._meter(cp, conn, "Transaction.End")


def _action_of(raw: str) -> str | None:
    import json

    with contextlib.suppress(Exception):
        msg = json.loads(raw)
        if msg[0] == 2:
            return msg[2]
    return None


class OcppStationSim(StationPhysics):
    """A charging station whose charge points speak OCPP 1.6J to the central system.

    Parameters
    ----------
    station : Evcs
        The resource config (``id``, ``p_max_kw``, ``max_active_plugs``, ``plugs``).
    device : EvcsOcpp16Device
        ``host``/``port`` of the central system, ``security_profile``, ``tls_cert`` (the CA
        the simulator trusts for ``wss://``; default: the server's own, self-signed),
        ``charge_points``.
    clock : evdispatch.clock.SimClock
    sessions : iterable, optional
        EV visits (``EvSession``-like or dicts).
    config_dir : str or Path, optional
        Folder the device's relative file names are resolved against.
    rate_units : str
        ``ChargingScheduleAllowedChargingRateUnit``: "Current", "Power" or "Current,Power".
    max_stack_level : int
        ``ChargeProfileMaxStackLevel``.
    failsafe_kw : float, optional
        Limit with no valid profile [kW] (default: the plug rating).
    id_tag : str
        idTag of a session without its own ``id_tag``.
    backoff_initial_s, backoff_max_s : float
        Reconnection back-off [s, wall clock].
    call_timeout_s : float
        Wait for the central system's answers [s].
    preparing_s, taper_band : float
        Session physics (see :class:`StationPhysics`).
    autostep_s : float, optional
        Also step the physics every ``autostep_s`` simulated seconds (without a plant).

    Attributes
    ----------
    charge_points : dict of str to _SimChargePoint
    reject, silent : set of str
        OCPP actions answered "Rejected" / never answered (fault injection).
    password : dict of str to str
        Passwords replacing the configured ones (fault injection).
    """

    def __init__(self, station, device, clock, sessions=(), *, config_dir=None,
                 rate_units: str = "Current,Power", max_stack_level: int = 8,
                 failsafe_kw: float | None = None, id_tag: str = "EVSIM",
                 backoff_initial_s: float = 0.1, backoff_max_s: float = 5.0,
                 call_timeout_s: float = 5.0, preparing_s: float = 2.0, taper_band: float = 0.2,
                 autostep_s: float | None = None):
        super().__init__(station, clock, sessions, preparing_s=preparing_s, taper_band=taper_band)
        self.device = device
        self.q_kvar = 0.0
        self.security_profile = int(_get(device, "security_profile", 0) or 0)
        self.config_dir = Path(config_dir) if config_dir is not None else None
        self.rate_units = rate_units
        self.max_stack_level = int(max_stack_level)
        self.failsafe_kw = failsafe_kw
        self.id_tag = id_tag
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self.call_timeout_s = float(call_timeout_s)
        self.autostep_s = autostep_s
        self.reject: set[str] = set()
        self.silent: set[str] = set()
        self.quiet_status: set[int] = set()
        self.quiet_meter: set[int] = set()
        self.password: dict[str, str] = {}
        #: Callbacks ``f(charge point id, connector id, profile)`` run when a profile is accepted.
        self.on_profile: list = []
        #: Callbacks ``f(plug_id, limit_kw)`` run when a TxProfile (a plug's limit) is accepted,
        #: as the CAN station's.
        self.on_limit: list = []
        self.counters.update(dict.fromkeys(
            ("connects", "connect_errors", "transactions", "meter_values", "profiles_installed",
             "profiles_cleared", "tx_profiles_installed", "triggers"), 0))
        self.charge_points = {_get(c, "id"): _SimChargePoint(self, c)
                              for c in _get(device, "charge_points")}
        self._conn_of = {conn.plug.plug_id: (cp, conn) for cp in self.charge_points.values()
                         for conn in cp.conns.values()}
        self._tasks: list[asyncio.Task] = []

    def ssl_context(self) -> ssl.SSLContext | None:
        if self.security_profile != 2:
            return None
        cert = Path(_get(self.device, "tls_cert"))
        if not cert.is_absolute():
            from evdispatch.paths import CONFIG_DIR

            cert = (self.config_dir or CONFIG_DIR) / cert
        ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(cert))
        return ctx

    # ------------------------------------------------------------------ lifecycle

    @classmethod
    def for_device(cls, device, ctx) -> OcppStationSim:
        """The charge points of an ``evcs_ocpp16`` device entry
        (:class:`~evdispatch.sim_devices.context.SimContext`)."""
        return cls(ctx.resource(device.id), device, ctx.clock, ctx.visits(device.id),
                   config_dir=ctx.config_dir)

    async def start(self) -> None:
        """Power the charge points up: each connects (and keeps reconnecting)."""
        if self._tasks:
            return
        for cp in self.charge_points.values():
            self._tasks.append(asyncio.create_task(cp.run(), name=f"{cp.id}-sim"))
        if self.autostep_s:
            self._tasks.append(asyncio.create_task(self._step_loop(), name=f"{self.id}-step"))

    async def stop(self) -> None:
        tasks, self._tasks = self._tasks, []
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    async def __aenter__(self):
        await self.start()
        return self

    async def __aexit__(self, *exc):
        await self.stop()

    async def power_off(self, reboot: bool = True) -> None:
        """Fault injection: every charge point disconnects and stays away until
        :meth:`power_on`; with ``reboot`` they stop charging, forget their profiles and
        boot again (BootNotification) when back."""
        await self.stop()
        if reboot:
            self.powered = False
            for cp in self.charge_points.values():
                cp.profiles = []
                cp.booted = False

    async def power_on(self) -> None:
        """Back after :meth:`power_off`: charging, and connecting again."""
        self.powered = True
        await self.start()

    async def drop(self) -> None:
        """Close every connection (the charge points reconnect after their back-off)."""
        for cp in self.charge_points.values():
            if cp.connection is not None:
                await cp.connection.close()

    async def wait_connected(self) -> None:
        await asyncio.gather(*(cp.connected.wait() for cp in self.charge_points.values()))

    async def _step_loop(self) -> None:
        last = self.clock.elapsed_s()
        while True:
            await self.clock.sleep(self.autostep_s)
            now = self.clock.elapsed_s()
            self.step(now - last)
            last = now

    # ------------------------------------------------------------------ physics hooks

    def limit_in_force(self, plug: PlugSim) -> float:
        """The charge point's profiles at this instant (else the fail-safe, else the rating)."""
        cp, conn = self._conn_of[plug.plug_id]
        if plug.session is not None and not conn.authorized:
            return 0.0
        limit = cp.limit_kw(conn, self.clock.now())
        if limit is None:
            limit = plug.p_max_kw if self.failsafe_kw is None else self.failsafe_kw
        return min(limit, plug.p_max_kw)

    def _departures(self, now: dt.datetime) -> None:
        for plug in self.plugs:
            if plug.session is not None and now >= plug.session.departure:
                cp, conn = self._conn_of[plug.plug_id]
                meter_stop = conn.register_wh + plug.e_delivered_kwh * 1000.0
                conn.register_wh = meter_stop
                cp.stop_data[conn.connector_id] = (plug.session_id, meter_stop, now)
                # the transaction's profiles end with it
                cp.profiles = [(c, p, t) for c, p, t in cp.profiles
                               if not (c == conn.connector_id
                                       and p["chargingProfilePurpose"] == "TxProfile")]
                cp.outbox.append(("stop", conn.connector_id))
        super()._departures(now)

    def _arrivals(self, now: dt.datetime) -> None:
        before = {p.plug_id: p.session_id for p in self.plugs}
        super()._arrivals(now)
        for plug in self.plugs:
            if plug.session is not None and plug.session_id != before[plug.plug_id]:
                cp, conn = self._conn_of[plug.plug_id]
                conn.session_key, conn.tx_start, conn.authorized = plug.session_id, now, True
                cp.outbox.append(("start", conn.connector_id))

    def kick(self) -> None:
        for cp in self.charge_points.values():
            cp.wake.set()
