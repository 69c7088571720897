"""BESS converter over Modbus TCP (pymodbus asyncio client), driven by a register map.

Each poll writes the heartbeat register (an incrementing counter) and reads the measurement
and command blocks of the map (``config/registers/bess.yaml``). A set-point is written on
arrival -- P, Q and enable in one request -- and read back; a mismatch is a failed write.
Set-points are clamped to the live limits the converter reports (charge / discharge power,
apparent power circle with P priority) and to the SoC window of the resource when the site
config is known. When the set-point in force expires the driver writes 0 kW / 0 kvar; the
converter itself falls back to 0 kW when the heartbeat stops.

Sign: load convention (p > 0 charges), the same on the wire as on the bus.
"""

from __future__ import annotations

import logging
import math

from pymodbus.client import AsyncModbusTcpClient

from evdispatch.bus import Bus
from evdispatch.drivers.base import Driver
from evdispatch.drivers.bess_modbus.config import COMMANDS, REQUIRED, BessModbusDevice
from evdispatch.drivers.config import SiteView
from evdispatch.drivers.modbus_map import RegisterMap, load_map
from evdispatch.messages import BessMeasurement, BessSetpoint

log = logging.getLogger(__name__)


class ModbusIOError(ConnectionError):
    """A Modbus request failed (exception response, timeout or lost connection)."""


class WriteVerifyError(ModbusIOError):
    """The read-back of a write does not match what was written."""


def clamp_pq(p_kw, q_kvar, p_charge_max_kw, p_discharge_max_kw, s_max_kva):
    """Limit a (P, Q) request to the converter's live limits, P first.

    Parameters
    ----------
    p_kw, q_kvar : float
        Requested power, load convention [kW], [kvar].
    p_charge_max_kw, p_discharge_max_kw : float
        Limits as magnitudes (>= 0) [kW].
    s_max_kva : float
        Apparent power available [kVA].

    Returns
    -------
    (float, float)
        ``p`` inside ``[-p_discharge_max_kw, p_charge_max_kw]`` and ``|p| <= s_max``; ``q``
        reduced (sign kept) so that ``p^2 + q^2 <= s_max^2``.
    """
    p = min(max(p_kw, -p_discharge_max_kw), p_charge_max_kw)
    s = max(s_max_kva, 0.0)
    p = min(max(p, -s), s)
    q_max = math.sqrt(max(s * s - p * p, 0.0))
    q = min(max(q_kvar, -q_max), q_max)
    return p, q


class BessModbusDriver(Driver):
    """Driver of a BESS converter on Modbus TCP.

    Parameters
    ----------
    device_cfg : BessModbusDevice
        ``host``, ``port``, ``unit``, ``registers`` (map file relative to the site config),
        ``poll_s``, ``timeout_s``.
    bus : evdispatch.bus.Bus
    site_cfg : SiteView, optional
        For the register map's folder and the SoC window of the ``resources.bess`` entry of
        the same id (without it, set-points are not limited by SoC).
    regmap : RegisterMap, optional
        The register map, instead of reading ``registers``.
    **kwargs
        Passed to :class:`evdispatch.drivers.base.Driver`.
    """

    kind = "bess_modbus"
    measurement_type = BessMeasurement
    setpoint_type = BessSetpoint

    def __init__(
        self,
        device_cfg: BessModbusDevice,
        bus: Bus,
        *,
        site_cfg: SiteView | None = None,
        regmap: RegisterMap | None = None,
        **kwargs,
    ):
        super().__init__(device_cfg, bus, site_cfg=site_cfg, **kwargs)
        self.host = device_cfg.host
        self.port = device_cfg.port
        self.unit = device_cfg.unit
        self.map = regmap or load_map(self.resolve(device_cfg.registers))
        self.map.require(REQUIRED)
        self._blocks = self.map.blocks([n for n in self.map.registers if n != "heartbeat"])
        self.soc_window = self._soc_window(site_cfg)
        self.heartbeat = 0
        self.readback: dict[str, float] = {}
        self.client: AsyncModbusTcpClient | None = None

    def _soc_window(self, site_cfg: SiteView | None) -> tuple[float, float] | None:
        for res in site_cfg.resources.bess if site_cfg is not None else ():
            if res.id == self.device_id:
                return float(res.soc_min), float(res.soc_max)
        return None

    # -- the four lifecycle coroutines --------------------------------------------------

    async def connect(self) -> None:
        await self.close()
        # No pymodbus auto-reconnect: the base class owns reconnection and its backoff.
        client = AsyncModbusTcpClient(
            self.host, port=self.port, timeout=self.timeout_s, retries=0, reconnect_delay=0
        )
        self.client = client
        if not await client.connect():
            raise ModbusIOError(f"cannot connect to {self.host}:{self.port}")

    async def read(self) -> BessMeasurement:
        if self.controller_alive is not False:  # the watchdog trips once the controller is gone
            self.heartbeat = (self.heartbeat + 1) & 0xFFFF
            await self._write({"heartbeat": self.heartbeat})
        values: dict[str, float] = {}
        for start, count in self._blocks:
            values.update(self.map.decode_block(start, await self._read(start, count)))
        self.readback = values
        return BessMeasurement(
            device=self.device_id,
            valid=True,
            ts=self.now(),
            p_kw=values["p_kw"],
            q_kvar=values["q_kvar"],
            soc=min(max(values["soc"], 0.0), 1.0),
            p_charge_max_kw=values["p_charge_max_kw"],
            p_discharge_max_kw=values["p_discharge_max_kw"],
            s_max_kva=values["s_max_kva"],
            enabled=bool(values["enable"]),
            status=int(values["status"]),
            alarms=int(values["alarms"]),
        )

    async def write(self, setpoint: BessSetpoint) -> None:
        await self._write_verified(setpoint.p_kw, setpoint.q_kvar)

    async def close(self) -> None:
        client, self.client = self.client, None
        if client is not None:
            client.close()

    # -- hooks ----------------------------------------------------------------------------

    def clamp(self, setpoint: BessSetpoint) -> BessSetpoint | None:
        last = self.last
        if last is None or not last.valid:
            return None  # no live limits: never write blind
        p, q = clamp_pq(
            setpoint.p_kw,
            setpoint.q_kvar,
            last.p_charge_max_kw,
            last.p_discharge_max_kw,
            last.s_max_kva,
        )
        if self.soc_window is not None and last.soc is not None:
            soc_min, soc_max = self.soc_window
            if last.soc >= soc_max:
                p = min(p, 0.0)
            if last.soc <= soc_min:
                p = max(p, 0.0)
        if (p, q) == (setpoint.p_kw, setpoint.q_kvar):
            return setpoint
        return setpoint.model_copy(update={"p_kw": p, "q_kvar": q})

    async def on_expired(self, setpoint: BessSetpoint) -> None:
        await self._write_verified(0.0, 0.0)

    def holds(self, meas: BessMeasurement, setpoint: BessSetpoint) -> bool | None:
        """Whether the command registers just read hold ``setpoint`` and enable = 1.

        Compared as register words, so the map's resolution cannot make a false mismatch.
        """
        back = self.readback
        if not all(n in back for n in COMMANDS):
            return None
        want = {"p_set_kw": setpoint.p_kw, "q_set_kvar": setpoint.q_kvar, "enable": 1}
        return self.map.encode_block(want) == self.map.encode_block(
            {n: back[n] for n in COMMANDS}
        )

    # -- Modbus requests ------------------------------------------------------------------

    async def _write_verified(self, p_kw: float, q_kvar: float) -> None:
        values = {"p_set_kw": p_kw, "q_set_kvar": q_kvar, "enable": 1}
        start, words = self.map.encode_block(values)
        await self._write(values)
        back = await self._read(start, len(words))
        if list(back) != words:
            raise WriteVerifyError(
                f"read-back of {', '.join(values)} gave {self.map.decode_block(start, back)}"
            )

    async def _read(self, start: int, count: int) -> list[int]:
        if self.client is None or not self.client.connected:
            raise ModbusIOError("not connected")
        rr = await self.client.read_holding_registers(start, count=count, device_id=self.unit)
        if rr.isError():
            raise ModbusIOError(f"read {start}+{count}: {rr}")
        return list(rr.registers)

    async def _write(self, values: dict[str, float]) -> None:
        if self.client is None or not self.client.connected:
            raise ModbusIOError("not connected")
        start, words = self.map.encode_block(values)
        rr = await self.client.write_registers(start, words, device_id=self.unit)
        if rr.isError():
            raise ModbusIOError(f"write {start}+{len(words)}: {rr}")


DRIVER = BessModbusDriver
