"""A PMU speaking IEEE C37.118.2 over TCP: the stand-in for the ELL's phasor measurement units.

The simulator is an asyncio TCP server (one stream, NUM_PMU = 1, IDCODE from the device
config) that answers command frames -- turn data off/on, send CFG-1/CFG-2 (both answered with
the CFG-2 layout), send header -- and, for every client that turned transmission on, streams
``data_rate`` data frames per second of WALL-CLOCK time (with ``per_step`` on a manual,
lock-step clock: one frame per clock advance and one at DATA_ON, since the state changes only
when the plant steps and the frames in between would repeat it). Each frame carries the state set last
by :meth:`PmuSimulator.set_state` (the plant calls it after each load flow): the bus voltage
phasor ``V1`` [V, phase-to-neutral RMS, positive sequence] and optionally a current phasor
``I1`` [A], the frequency [Hz] and ROCOF [Hz/s]. Time tags (SOC/FRACSEC, TIME_BASE 1e6) come
from the shared :class:`~evdispatch.clock.SimClock`, so an accelerated simulation streams
50 frames/s whose time tags advance ``speed`` times faster.

For fault tests :meth:`PmuSimulator.inject` corrupts the next frames sent (bad CRC, truncated,
wrong length field, garbage bytes, false SYNC).

The codec is the driver's own (:mod:`evdispatch.drivers.c37118`), so both sides of the wire share one
definition of the frames.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections import deque

from evdispatch.clock import SimClock
from evdispatch.drivers import c37118 as c
from evdispatch.drivers.pmu_c37118.config import PmuDevice

log = logging.getLogger(__name__)

#: Fault kinds accepted by :meth:`PmuSimulator.inject`.
FAULTS = ("crc", "truncate", "length", "garbage", "false_sync")


class PmuSimulator:
    """C37.118.2 PMU server streaming the phasors of one bus.

    Parameters
    ----------
    device_cfg : PmuDevice
        The ``pmu_c37118`` device entry: ``id``, ``host``, ``port``, ``idcode``, ``bus``.
    clock : SimClock
        Source of the frames' time tags.
    kv : float
        Nominal line-to-line voltage of the bus [kV] (PHUNIT scaling and the 1 pu level).
    f_nom_hz : float
        Nominal frequency, 50 or 60 [Hz].
    data_rate : int
        Data frames per second of wall time.
    current_name : str, optional
        Name of a current channel to stream (e.g. ``"I1"``); none by default.
    polar, phasor_float, freq_float : bool
        FORMAT of the stream (default: polar float32 phasors and frequency).
    host, port : optional
        Override the address of the device config (tests use free ports).
    per_step : bool
        Lock-step (needs a manual clock): one data frame per clock advance and one at
        DATA_ON, instead of ``data_rate`` per wall second.

    Attributes
    ----------
    v_pu, v_angle_rad : float
        Voltage phasor streamed now [pu], [rad].
    i_a, i_angle_rad : float
        Current phasor streamed now [A], [rad] (if ``current_name``).
    f_hz, rocof_hz_s : float
        Frequency [Hz] and ROCOF [Hz/s] streamed now.
    stat : int
        STAT word of the frames.
    p_kw, q_kvar : float
        Power the device draws from the grid (0: a PMU is a measurement).
    counters : dict of str to int
        ``frames_sent``, ``clients``, ``commands``, ``bad_frames``, ``dropped_slow``...
    """

    p_kw = 0.0
    q_kvar = 0.0

    def __init__(
        self,
        device_cfg: PmuDevice,
        clock: SimClock,
        *,
        kv: float,
        f_nom_hz: float = 50.0,
        data_rate: int = 50,
        current_name: str | None = None,
        polar: bool = True,
        phasor_float: bool = True,
        freq_float: bool = True,
        host: str | None = None,
        port: int | None = None,
        per_step: bool = False,
    ):
        if per_step and not clock.manual:
            raise ValueError("PmuSimulator(per_step=True) needs a manual clock")
        self.per_step = bool(per_step)
        self.device_id = device_cfg.id
        self.idcode = device_cfg.idcode
        self.bus_id = device_cfg.bus
        self.host = host or device_cfg.host
        self.port = int(port if port is not None else device_cfg.port)
        self.clock = clock
        self.kv = float(kv)
        self.v_base_v = self.kv * 1e3 / math.sqrt(3.0)
        self.f_nom_hz = float(f_nom_hz)
        self.data_rate = int(data_rate)
        self.v_pu, self.v_angle_rad = 1.0, 0.0
        self.i_a, self.i_angle_rad = 0.0, 0.0
        self.f_hz, self.rocof_hz_s = self.f_nom_hz, 0.0
        self.stat = 0
        self.current_name = current_name
        self.config = self._make_config(polar, phasor_float, freq_float, cfgcnt=0)
        self.codec = c.DataCodec(self.config)
        self.counters = dict.fromkeys(
            ("frames_sent", "clients", "commands", "bad_frames", "dropped_slow", "faults_sent",
             "unknown_commands", "encode_errors"), 0)
        self._faults: deque[str] = deque()
        #: Fault injection: no data frames while True (the connection stays open).
        self.silent = False
        #: Fault injection: per channel ("v", "i") the error added to its magnitude [%].
        self.gross_error_pct: dict[str, float] = {}
        self._slot: int | None = None
        self._encode_failing = False
        self._server: asyncio.AbstractServer | None = None
        self._tx_task: asyncio.Task | None = None
        self._clients: dict[asyncio.StreamWriter, dict] = {}
        self._client_tasks: set[asyncio.Task] = set()

    def _make_config(self, polar: bool, phasor_float: bool, freq_float: bool,
                     cfgcnt: int) -> c.ConfigFrame:
        # integer formats: 1.5 pu of the bus base fits in 16 bits (15 bits and a sign in
        # rectangular coordinates); currents up to 6.5 kA (3.2 kA rectangular)
        full = 65535 if polar else 32767
        v_scale = max(1, math.ceil(1.5 * self.v_base_v / full * 1e5))
        phasors = [c.PhasorChannel("V1", False, v_scale)]
        if self.current_name:
            phasors.append(c.PhasorChannel(self.current_name, True, 10000))
        return c.ConfigFrame(
            idcode=self.idcode,
            pmus=(c.PmuConfig(
                station=self.device_id[:16], idcode=self.idcode, phasors=tuple(phasors),
                polar=polar, phasor_float=phasor_float, analog_float=True,
                freq_float=freq_float, f_nom_hz=self.f_nom_hz, cfgcnt=cfgcnt,
            ),),
            time_base=1_000_000,
            data_rate=self.data_rate,
        )

    def reconfigure(self, *, polar: bool | None = None, phasor_float: bool | None = None,
                    freq_float: bool | None = None) -> None:
        """Change the stream's data format now (CFGCNT + 1), as a PMU reconfigured by its
        operator: the data frames that follow use the new layout; clients must ask for the
        new configuration frame."""
        p = self.config.pmus[0]
        self.config = self._make_config(
            p.polar if polar is None else polar,
            p.phasor_float if phasor_float is None else phasor_float,
            p.freq_float if freq_float is None else freq_float,
            cfgcnt=(p.cfgcnt + 1) & 0xFFFF)
        self.codec = c.DataCodec(self.config)

    # ------------------------------------------------------------------ state

    def set_state(self, v_pu: float, v_angle_rad: float, f_hz: float | None = None,
                  rocof_hz_s: float | None = None, i_a: float | None = None,
                  i_angle_rad: float | None = None) -> None:
        """Set the phasors streamed from now on.

        Parameters
        ----------
        v_pu, v_angle_rad : float
            Bus voltage magnitude [pu] and angle [rad].
        f_hz, rocof_hz_s : float, optional
            Frequency [Hz] and ROCOF [Hz/s] (unchanged if None).
        i_a, i_angle_rad : float, optional
            Current magnitude [A] and angle [rad] (unchanged if None).
        """
        self.v_pu, self.v_angle_rad = float(v_pu), float(v_angle_rad)
        if f_hz is not None:
            self.f_hz = float(f_hz)
        if rocof_hz_s is not None:
            self.rocof_hz_s = float(rocof_hz_s)
        if i_a is not None:
            self.i_a = float(i_a)
        if i_angle_rad is not None:
            self.i_angle_rad = float(i_angle_rad)

    def step(self, dt_s: float) -> None:
        """Advance the device physics by ``dt_s`` [s] (a PMU has none; for uniformity)."""

    def inject(self, kind: str, n: int = 1) -> None:
        """Corrupt the next ``n`` data frames sent: one of :data:`FAULTS`."""
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r} (expected one of {', '.join(FAULTS)})")
        self._faults.extend([kind] * n)

    @property
    def clients(self) -> int:
        """Number of connected clients."""
        return len(self._clients)

    @property
    def streaming_clients(self) -> int:
        """Number of clients with data transmission on."""
        return sum(1 for s in self._clients.values() if s["tx"])

    def next_slot(self) -> int:
        """Index of the next report slot (time tag = slot / data_rate [s]).

        Slots are counted, not derived from the send time: each frame takes the slot after
        the previous one, so no two frames share a time tag however the sends jitter. The
        count jumps forward only when the clock is a whole slot or more ahead (an
        accelerated clock, or frames not sent while the loop was busy).
        """
        now_slot = math.floor(self.clock.now().timestamp() * self.data_rate + 1e-6)
        self._slot = now_slot if self._slot is None else max(self._slot + 1, now_slot)
        return self._slot

    def data_frame(self) -> bytes:
        """Bytes of the data frame for the current state in the next report slot (time tags
        on the grid of the reporting rate, as a PMU reports at multiples of 1 / data_rate)."""
        slot = self.next_slot()
        soc, frac = divmod(slot, self.data_rate)
        frac = frac * self.config.time_base // self.data_rate
        err = self.gross_error_pct
        phasors = [(self.v_pu * self.v_base_v * (1.0 + err.get("v", 0.0) / 100.0),
                    self.v_angle_rad)]
        if len(self.config.pmus[0].phasors) > 1:
            phasors.append((self.i_a * (1.0 + err.get("i", 0.0) / 100.0), self.i_angle_rad))
        data = c.PmuData(self.stat, tuple(phasors), self.f_hz, self.rocof_hz_s, polar=True)
        return self.codec.encode(c.DataFrame(self.idcode, soc, frac, (data,)))

    def _config_bytes(self, cfg_type: int = c.FrameType.CFG2) -> bytes:
        t = self.clock.now().timestamp()
        soc, frac = c.split_time(t, self.config.time_base)
        cfg = c.ConfigFrame(self.config.idcode, self.config.pmus, self.config.time_base,
                            self.config.data_rate, soc, frac, 0, cfg_type)
        return c.encode_frame(cfg)

    # ------------------------------------------------------------------ server

    @classmethod
    def for_device(cls, device: PmuDevice, ctx) -> PmuSimulator:
        """The PMU of a device entry; the one at the slack bus also streams the GCP current
        (:class:`~evdispatch.sim_devices.context.SimContext`)."""
        site = ctx.site
        kv = next(b.kv for b in site.grid.buses if b.id == device.bus)
        return cls(device, ctx.clock, kv=kv, f_nom_hz=site.grid.f_hz,
                   current_name="I1" if device.bus == site.slack_bus.id else None,
                   per_step=ctx.clock.manual)

    async def start(self) -> None:
        """Listen on ``host:port`` and start streaming."""
        if self._server is not None:
            return
        self._server = await asyncio.start_server(self._serve, self.host, self.port)
        if self.port == 0:
            self.port = self._server.sockets[0].getsockname()[1]
        self._tx_task = asyncio.create_task(self._transmit(), name=f"{self.device_id}-sim-tx")
        log.info("PMU %s (IDCODE %d) listening on %s:%d", self.device_id, self.idcode,
                 self.host, self.port)

    async def stop(self) -> None:
        """Close the server and every client connection."""
        server, self._server = self._server, None
        if server is not None:
            server.close()
        if self._tx_task is not None:
            self._tx_task.cancel()
            await asyncio.gather(self._tx_task, return_exceptions=True)
            self._tx_task = None
        for w in list(self._clients):
            w.close()
        for t in list(self._client_tasks):
            t.cancel()
        await asyncio.gather(*self._client_tasks, return_exceptions=True)
        if server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(server.wait_closed(), 2.0)

    async def __aenter__(self) -> PmuSimulator:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._client_tasks.add(task)
        self._clients[writer] = {"tx": False}
        self.counters["clients"] += 1
        splitter = c.FrameSplitter(max_frame_bytes=4096)
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    break
                frames = splitter.feed(data)
                self.counters["bad_frames"] += len(splitter.errors)
                for raw in frames:
                    self._handle(raw, writer)
                await writer.drain()
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            self._clients.pop(writer, None)
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)
            self._client_tasks.discard(task)

    def _handle(self, raw: bytes, writer: asyncio.StreamWriter) -> None:
        try:
            frame = c.decode_frame(raw)
        except c.C37118Error as exc:
            self.counters["bad_frames"] += 1
            log.debug("PMU %s: bad frame from client: %s", self.device_id, exc)
            return
        if not isinstance(frame, c.CommandFrame) or frame.idcode != self.idcode:
            self.counters["unknown_commands"] += 1
            return
        self.counters["commands"] += 1
        state = self._clients.get(writer)
        if state is None:
            return
        cmd = frame.command
        if cmd == c.Command.DATA_OFF:
            state["tx"] = False
        elif cmd == c.Command.DATA_ON:
            state["tx"] = True
            if self.per_step:  # lock-step: the current state at once, not at the next step
                self._send_data([writer])
        elif cmd in (c.Command.SEND_CFG2, c.Command.SEND_CFG1):
            ftype = c.FrameType.CFG2 if cmd == c.Command.SEND_CFG2 else c.FrameType.CFG1
            writer.write(self._config_bytes(ftype))
        elif cmd == c.Command.SEND_HDR:
            t = self.clock.now().timestamp()
            soc, frac = c.split_time(t, self.config.time_base)
            writer.write(c.encode_frame(c.HeaderFrame(
                self.idcode, f"evdispatch simulated PMU {self.device_id} at bus {self.bus_id}",
                soc, frac)))
        else:
            self.counters["unknown_commands"] += 1

    def _corrupt(self, frame: bytes, kind: str) -> bytes:
        if kind == "crc":
            return frame[:-1] + bytes([frame[-1] ^ 0xFF])
        if kind == "truncate":
            return frame[: len(frame) // 2]
        if kind == "length":  # a wrong FRAMESIZE with a consistent CRC
            body = frame[:2] + (len(frame) + 4).to_bytes(2, "big") + frame[4:-2]
            return body + c.crc_ccitt(body).to_bytes(2, "big")
        if kind == "garbage":
            return bytes(range(1, 40))
        return b"\xaa\x01\xff\xf0" + frame  # false SYNC announcing a huge frame

    async def _transmit(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.data_rate
        next_t = loop.time()
        while True:
            if self.per_step:
                # A manual clock wakes this sleep at its next advance: one frame per step.
                await self.clock.sleep(period)
            else:
                next_t += period
                delay = next_t - loop.time()
                if delay < -period:  # far behind (loop was busy): do not burst
                    next_t = loop.time()
                    delay = 0.0
                await asyncio.sleep(max(0.0, delay))
            targets = [w for w, s in self._clients.items() if s["tx"]]
            if targets:
                self._send_data(targets)

    def _send_data(self, targets: list) -> None:
        """Encode one data frame of the current state and write it to ``targets``."""
        if self.silent:
            return
        try:
            frame = self.data_frame()
        except c.EncodeError as exc:
            if not self._encode_failing:
                log.warning("PMU %s: cannot encode the state: %s", self.device_id, exc)
            self._encode_failing = True
            self.counters["encode_errors"] += 1
            return
        self._encode_failing = False
        if self._faults:
            frame = self._corrupt(frame, self._faults.popleft())
            self.counters["faults_sent"] += 1
        for w in targets:
            if w.is_closing():
                continue
            if w.transport.get_write_buffer_size() > 65536:  # slow client: drop frames
                self.counters["dropped_slow"] += 1
                continue
            w.write(frame)
        self.counters["frames_sent"] += 1
