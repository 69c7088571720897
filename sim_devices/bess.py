"""A simulated BESS converter behind a Modbus TCP server, on the driver's register map.

Physics (:meth:`BessSim.step`): the converter follows its P/Q set-points when enabled, ramps
at ``ramp_kw_s``, stays inside its apparent power ``s_kva`` (P priority) and the SoC window
``[soc_min, soc_max]`` of the resource; the stored energy integrates the power with a one-way
efficiency (charging stores ``eta * p``, discharging draws ``p / eta``). When the heartbeat
register has not changed for ``heartbeat_timeout_s`` of simulated time (a communication
watchdog on the one clock of the simulation, like the driver's polls that write the
heartbeat) the converter ramps to 0 kW and raises the
``heartbeat_timeout`` alarm until the heartbeat moves again; the trip also clears ``enable``,
so the converter resumes only on a fresh enable write, never by itself.

The server (:mod:`evdispatch.sim_devices.modbus_tcp`) is as strict as a converter: holding
registers only (FC3/6/16; coil and input functions get exception 01), an address outside the
map 02, a set-point beyond the rating (``|p|`` or ``|q|`` above ``s_kva``) or an ``enable``
other than 0/1 exception 03 with nothing changed, a wrong unit id 0B (logged once).

Registers are refreshed from the state on every read request, and set-points take effect
the moment their write request arrives, so the protocol adds no latency of its own.
Faults to inject: :meth:`stop` / :meth:`start` the server (a cable pulled; set-points
kept), :meth:`restart` with ``reboot=True`` (set-points lost), :meth:`set_alarm` (an alarm
that trips the converter to 0 kW).

Sign: load convention (p > 0 charges).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from pathlib import Path

from evdispatch.clock import SimClock
from evdispatch.drivers.bess_modbus.config import BessModbusDevice
from evdispatch.drivers.config import BessView, resolve_file
from evdispatch.drivers.modbus_map import RegisterMap, load_map
from evdispatch.sim_devices.modbus_tcp import (
    ILLEGAL_ADDRESS,
    ILLEGAL_VALUE,
    ModbusException,
    ModbusTcpServer,
)

log = logging.getLogger(__name__)

#: Alarms that trip the converter (hold 0 kW while set).
TRIP_ALARMS = ("overtemperature", "dc_fault", "grid_fault")


def _ramp(x: float, target: float, max_step: float) -> float:
    return x + min(max(target - x, -max_step), max_step)


class BessSim:
    """Simulated BESS converter with a Modbus TCP server.

    Parameters
    ----------
    resource : BessView
        The ``resources.bess`` entry: ``id``, ``e_kwh``, ``s_kva``, ``soc_min``, ``soc_max``,
        ``soc_init``.
    device : BessModbusDevice
        The ``devices`` entry: ``host``, ``port``, ``unit``, ``registers``,
        ``heartbeat_timeout_s``.
    clock : SimClock
    regmap : RegisterMap, optional
        Default: the device's ``registers`` file under ``config_dir``.
    config_dir : path, optional
        Folder the device's relative ``registers`` path starts from (default: the bundled
        site folder).
    efficiency : float
        One-way conversion efficiency (0..1].
    ramp_kw_s : float, optional
        Ramp rate of P and Q [kW/s] (default: ``s_kva`` per second).
    heartbeat_timeout_s : float, optional
        Watchdog [s, simulated]; default from the device config (5 s); None disables it.
    autostep_s : float, optional
        If given, :meth:`start` runs :meth:`step` every ``autostep_s`` wall seconds with the
        elapsed simulated time (otherwise the plant calls :meth:`step`).

    Attributes
    ----------
    p_kw, q_kvar : float
        Power at the converter terminals [kW], [kvar], load convention.
    soc : float
    p_set_kw, q_set_kvar : float
        Set-points last written [kW], [kvar].
    enabled : bool
    alarms : int
        Alarm bits (see the map's ``alarm_bits``).
    counters : dict
        ``reads``, ``writes``, ``setpoint_writes``, ``rejected_writes``, ``heartbeats``,
        ``heartbeat_timeouts``, ``starts``.
    """

    def __init__(
        self,
        resource: BessView,
        device: BessModbusDevice,
        clock: SimClock,
        *,
        regmap: RegisterMap | None = None,
        config_dir: str | Path | None = None,
        efficiency: float = 0.95,
        ramp_kw_s: float | None = None,
        heartbeat_timeout_s: float | None = -1.0,
        autostep_s: float | None = None,
    ):
        self.id = resource.id
        self.e_kwh = float(resource.e_kwh)
        self.s_kva = float(resource.s_kva)
        self.soc_min = float(resource.soc_min)
        self.soc_max = float(resource.soc_max)
        self.soc = float(resource.soc_init)
        if not 0 < efficiency <= 1:
            raise ValueError(f"efficiency must be in (0, 1], got {efficiency}")
        self.efficiency = float(efficiency)
        self.ramp_kw_s = float(ramp_kw_s) if ramp_kw_s is not None else self.s_kva
        if heartbeat_timeout_s is not None and heartbeat_timeout_s < 0:
            heartbeat_timeout_s = float(device.heartbeat_timeout_s)
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.host = device.host
        self.port = int(device.port)
        self.unit = int(device.unit)
        if regmap is None:
            rel = Path(device.registers)
            in_site = config_dir is not None and not rel.is_absolute()
            regmap = load_map(Path(config_dir) / rel if in_site else resolve_file(rel))
        self.map = regmap
        self.clock = clock
        self.autostep_s = autostep_s

        self.p_kw = 0.0
        self.q_kvar = 0.0
        self.p_set_kw = 0.0
        self.q_set_kvar = 0.0
        self.enabled = False
        self.alarms = 0
        self.heartbeat = 0
        self.heartbeat_at = self.clock.elapsed_s()
        self.heartbeat_lost = False
        #: Wall time (monotonic) when the last set-point write arrived.
        self.setpoint_at: float | None = None
        #: Optional ``f(p_set_kw, q_set_kvar)`` called when a set-point write arrives.
        self.on_setpoint = None
        self.counters = dict.fromkeys(
            (
                "reads",
                "writes",
                "setpoint_writes",
                "rejected_writes",
                "heartbeats",
                "heartbeat_timeouts",
                "starts",
            ),
            0,
        )
        self._server: ModbusTcpServer | None = None
        self._step_task: asyncio.Task | None = None
        self._cmd = {r.name for r in self.map.registers.values() if r.writable}
        #: address -> (register, word index inside it)
        self._layout = {
            r.address + i: (r, i) for r in self.map.registers.values() for i in range(r.count)
        }
        self._last_step = None

    # ------------------------------------------------------------------ server

    @property
    def running(self) -> bool:
        return self._server is not None

    def commands_now(self) -> dict[str, float]:
        """Engineering values of the command registers the converter holds."""
        return {
            "p_set_kw": self.p_set_kw,
            "q_set_kvar": self.q_set_kvar,
            "enable": int(self.enabled),
            "heartbeat": self.heartbeat,
        }

    @classmethod
    def for_device(cls, device: BessModbusDevice, ctx) -> BessSim:
        """The converter of a device entry (:class:`~evdispatch.sim_devices.context.SimContext`)."""
        return cls(ctx.resource(device.id), device, ctx.clock, config_dir=ctx.config_dir)

    async def start(self) -> None:
        """Start the Modbus server on ``host:port`` (and the autostep task, if configured)."""
        if self._server is not None:
            return
        server = ModbusTcpServer(self.host, self.port, self.unit, read=self._read_words,
                                 write=self._write_words, name=f"BESS sim {self.id}")
        await server.start()
        self._server = server
        self.counters["starts"] += 1
        self.heartbeat_at = self.clock.elapsed_s()
        if self.autostep_s and self._step_task is None:
            self._step_task = asyncio.create_task(self._autostep(), name=f"sim-{self.id}-step")

    async def stop(self) -> None:
        """Stop the server: the listener and every client connection close."""
        task, self._step_task = self._step_task, None
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        server, self._server = self._server, None
        if server is not None:
            await server.stop()

    async def restart(self, down_s: float = 0.0, reboot: bool = False) -> None:
        """Stop, stay down ``down_s`` wall seconds, start again.

        With ``reboot`` the converter also forgets its set-points (disabled, 0 kW), as after
        a power cycle; otherwise it is a link loss and the set-points stay.
        """
        await self.stop()
        if reboot:
            self.p_set_kw = self.q_set_kvar = 0.0
            self.enabled = False
        await asyncio.sleep(down_s)
        await self.start()

    async def power_off(self, reboot: bool = True) -> None:
        """Fault injection: close the server (connections drop, new ones are refused) until
        :meth:`start`; with ``reboot`` the converter also forgets its set-points."""
        await self.stop()
        if reboot:
            self.p_set_kw = self.q_set_kvar = 0.0
            self.enabled = False

    async def __aenter__(self) -> BessSim:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def _autostep(self) -> None:
        last = self.clock.elapsed_s()
        while True:
            await asyncio.sleep(self.autostep_s)
            now = self.clock.elapsed_s()
            self.step(now - last)
            last = now

    # ------------------------------------------------------------------ registers

    def registers_now(self) -> dict[str, float]:
        """Engineering values of the measurement registers for the current state."""
        p_ch, p_dis = self.limits()
        return {
            "p_kw": self.p_kw,
            "q_kvar": self.q_kvar,
            "soc": min(max(self.soc, 0.0), 1.0),
            "p_charge_max_kw": p_ch,
            "p_discharge_max_kw": p_dis,
            "s_max_kva": 0.0 if self.tripped else self.s_kva,
            "status": self.map.status_code(self.status),
            "alarms": self.alarms_now(),
            "heartbeat_echo": self.heartbeat,
        }

    def _words(self) -> dict[int, int]:
        """Register words of the whole map for the current state (address -> word)."""
        state = {**self.registers_now(), **self.commands_now()}
        words = {}
        for r in self.map.registers.values():
            for i, w in enumerate(r.encode(state.get(r.name, 0), self.map.word_order)):
                words[r.address + i] = w
        return words

    def _read_words(self, address: int, count: int) -> list[int]:
        """Modbus read (FC3): exception 02 unless every address is in the map."""
        if any(a not in self._layout for a in range(address, address + count)):
            raise ModbusException(ILLEGAL_ADDRESS)
        self.counters["reads"] += 1
        words = self._words()
        return [words[a] for a in range(address, address + count)]

    def _write_words(self, address: int, values: list[int]) -> None:
        """Modbus write (FC6/16): 02 for a read-only or unmapped address, 03 for a value the
        converter refuses; a refused write changes nothing."""
        span = range(address, address + len(values))
        if any(a not in self._layout or not self._layout[a][0].writable for a in span):
            self.counters["rejected_writes"] += 1
            raise ModbusException(ILLEGAL_ADDRESS)
        words = self._words()
        words.update(zip(span, values, strict=True))
        values_now = {}
        for name in self._cmd:
            r = self.map[name]
            values_now[name] = r.decode(
                [words[r.address + i] for i in range(r.count)], self.map.word_order)
        touched = {self._layout[a][0].name for a in span}
        problem = self._refuse(values_now, touched)
        if problem:
            self.counters["rejected_writes"] += 1
            log.debug("%s: write refused (exception 03): %s", self.id, problem)
            raise ModbusException(ILLEGAL_VALUE, problem)
        self.counters["writes"] += 1
        self._take_commands(values_now, address, len(values))

    def _refuse(self, values: dict[str, float], touched: set[str]) -> str | None:
        """Why the converter refuses the command values (None: accepted)."""
        for name in ("p_set_kw", "q_set_kvar"):
            if name in touched and abs(values[name]) > self.s_kva + 1e-9:
                return f"{name} = {values[name]:g} beyond the rating of {self.s_kva:g}"
        if "enable" in touched and values["enable"] not in (0, 1):
            return f"enable = {values['enable']} is not 0 or 1"
        return None

    def _take_commands(self, values: dict[str, float], address: int, count: int) -> None:
        touched = {
            r.name
            for r in self.map.registers.values()
            if r.name in self._cmd and address <= r.address < address + count
        }
        if "heartbeat" in touched and int(values["heartbeat"]) != self.heartbeat:
            self.heartbeat = int(values["heartbeat"])
            self.heartbeat_at = self.clock.elapsed_s()
            self.counters["heartbeats"] += 1
            if self.heartbeat_lost:
                log.info("%s: heartbeat back", self.id)
                self.heartbeat_lost = False
        if touched & {"p_set_kw", "q_set_kvar", "enable"}:
            self.p_set_kw = float(values["p_set_kw"])
            self.q_set_kvar = float(values["q_set_kvar"])
            self.enabled = bool(values["enable"])
            self.setpoint_at = time.monotonic()
            self.counters["setpoint_writes"] += 1
            if self.on_setpoint is not None:
                self.on_setpoint(self.p_set_kw, self.q_set_kvar)

    # ------------------------------------------------------------------ state and physics

    @property
    def tripped(self) -> bool:
        return any(self.alarms & self.map.alarm_bit(a) for a in TRIP_ALARMS)

    @property
    def status(self) -> str:
        if self.tripped:
            return "fault"
        if self.heartbeat_lost:
            return "heartbeat_timeout"
        if not self.enabled:
            return "off"
        return "running" if abs(self.p_kw) > 1e-9 or abs(self.q_kvar) > 1e-9 else "standby"

    def alarms_now(self) -> int:
        bits = self.alarms
        if self.heartbeat_lost:
            bits |= self.map.alarm_bit("heartbeat_timeout")
        if self.soc <= self.soc_min + 1e-9:
            bits |= self.map.alarm_bit("soc_low")
        if self.soc >= self.soc_max - 1e-9:
            bits |= self.map.alarm_bit("soc_high")
        return bits

    def set_alarm(self, name: str, on: bool = True) -> None:
        """Raise or clear an alarm by name (a trip alarm holds the converter at 0 kW)."""
        bit = self.map.alarm_bit(name)
        self.alarms = self.alarms | bit if on else self.alarms & ~bit

    def limits(self) -> tuple[float, float]:
        """Live ``(p_charge_max_kw, p_discharge_max_kw)`` as magnitudes [kW]."""
        if self.tripped:
            return 0.0, 0.0
        p_ch = 0.0 if self.soc >= self.soc_max - 1e-9 else self.s_kva
        p_dis = 0.0 if self.soc <= self.soc_min + 1e-9 else self.s_kva
        return p_ch, p_dis

    def target(self) -> tuple[float, float]:
        """The (P, Q) the converter heads for now, inside its limits [kW], [kvar]."""
        if not self.enabled or self.tripped or self.heartbeat_lost:
            return 0.0, 0.0
        p_ch, p_dis = self.limits()
        p = min(max(self.p_set_kw, -p_dis), p_ch)
        p = min(max(p, -self.s_kva), self.s_kva)
        q_max = math.sqrt(max(self.s_kva**2 - p * p, 0.0))
        return p, min(max(self.q_set_kvar, -q_max), q_max)

    def check_heartbeat(self) -> None:
        """Trip the heartbeat watchdog when the heartbeat has stopped."""
        if (
            self.heartbeat_timeout_s is not None
            and not self.heartbeat_lost
            and self.clock.elapsed_s() - self.heartbeat_at > self.heartbeat_timeout_s
        ):
            self.heartbeat_lost = True
            self.enabled = False  # a tripped watchdog waits for a fresh enable
            self.counters["heartbeat_timeouts"] += 1
            log.warning("%s: heartbeat lost, ramping to 0 kW (disabled)", self.id)

    def step(self, dt_s: float) -> None:
        """Advance the converter by ``dt_s`` simulated seconds [s]."""
        if dt_s <= 0:
            return
        self.check_heartbeat()
        p_t, q_t = self.target()
        dp = self.ramp_kw_s * dt_s
        p = _ramp(self.p_kw, p_t, dp)
        q = _ramp(self.q_kvar, q_t, dp)
        # Energy: stop exactly at the SoC window edge within the step.
        e = self.soc * self.e_kwh
        if p > 0:
            room = max(self.soc_max * self.e_kwh - e, 0.0)
            p = min(p, room * 3600.0 / (self.efficiency * dt_s))
            e += self.efficiency * p * dt_s / 3600.0
        elif p < 0:
            room = max(e - self.soc_min * self.e_kwh, 0.0)
            p = max(p, -room * 3600.0 * self.efficiency / dt_s)
            e += p / self.efficiency * dt_s / 3600.0
        self.p_kw, self.q_kvar = p, q
        self.soc = e / self.e_kwh
