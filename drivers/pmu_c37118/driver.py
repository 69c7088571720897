"""PMU driver: an IEEE C37.118.2 TCP client publishing synchrophasors on the bus.

On :meth:`PmuDriver.connect` the driver opens the TCP stream, sends "turn off transmission"
and "send CFG-2", waits for the configuration frame (data frames still in flight are
skipped), compiles a :class:`~evdispatch.drivers.c37118.DataCodec` from it and sends "turn on
transmission". A background task then receives the stream: a
:class:`~evdispatch.drivers.c37118.FrameSplitter` cuts it into frames, resynchronising on the SYNC byte;
every bad frame (bad CRC, truncated, wrong length field, undecodable) is counted in the
driver's ``counters`` and skipped, never raised out of the driver. A configuration frame
received later replaces the codec (the PMU's configuration changed); the driver asks for one
when STAT bit 10 announces a change or when data frames stop matching the configuration's
size.

The base lifecycle (:class:`evdispatch.drivers.base.Driver`) polls :meth:`PmuDriver.read` at
``1 / publish_hz``: each read returns the newest data frame as a
:class:`~evdispatch.messages.PmuMeasurement` (decimation by taking the latest frame; the
PMU's own filter has already band-limited it). A read fails -- invalid measurement, then
reconnection with backoff -- when no new frame arrives within ``timeout_s`` or the stream
closed.

Measurement: ``v_pu`` / ``v_angle_rad`` from the first voltage phasor of the PMU block whose
IDCODE is the device's (else the first block), with 1 pu = the bus's nominal line-to-line
voltage / sqrt(3) (PMUs report phase-to-neutral RMS phasors); ``phasors`` lists every phasor
of the block in engineering units. A frame whose STAT reports a data error, or whose values
are not finite (the standard's NaN for missing data), gives ``valid=False``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time

from evdispatch.bus import Bus
from evdispatch.drivers import c37118 as c
from evdispatch.drivers.base import Driver
from evdispatch.drivers.config import SiteView
from evdispatch.drivers.pmu_c37118.config import PmuDevice
from evdispatch.messages import Phasor, PmuMeasurement

log = logging.getLogger(__name__)

#: Counters this driver adds to the base ones.
PMU_COUNTERS = ("frames", "data_frames", "bad_frames", "bad_crc", "bad_length",
                "unknown_type", "skipped_bytes", "decode_errors", "cfg_frames",
                "cfg_requests", "stat_errors", "not_finite")


def bus_base_v(site_cfg: SiteView | None, bus_id: str | None) -> float | None:
    """Phase-to-neutral base voltage of a bus [V] from the site config, or None."""
    for b in site_cfg.grid.buses if site_cfg is not None else ():
        if b.id == bus_id:
            return float(b.kv) * 1e3 / math.sqrt(3.0)
    return None


class PmuDriver(Driver):
    """C37.118.2 client for one PMU stream (device entry ``driver: pmu_c37118``).

    Parameters
    ----------
    device_cfg : PmuDevice
        ``id``, ``host``, ``port``, ``idcode``, ``bus``, ``publish_hz`` (default 10),
        ``timeout_s``.
    bus : evdispatch.bus.Bus
    site_cfg : SiteView, optional
        For the bus's nominal voltage (``v_pu``); without it ``v_pu`` is None.
    v_base_v : float, optional
        Phase-to-neutral base voltage [V], overriding the site config.
    **kwargs
        Passed to :class:`evdispatch.drivers.base.Driver` (``now``, backoff, health period).

    Attributes
    ----------
    config : ConfigFrame or None
        The stream's configuration as last received.
    """

    kind = "pmu_c37118"
    measurement_type = PmuMeasurement
    setpoint_type = None  # a PMU takes no set-points; anything on its cmd key is rejected

    def __init__(self, device_cfg: PmuDevice, bus: Bus, *, site_cfg: SiteView | None = None,
                 v_base_v: float | None = None, **kwargs):
        super().__init__(device_cfg, bus, site_cfg=site_cfg, **kwargs)
        self.host = device_cfg.host
        self.port = device_cfg.port
        self.idcode = device_cfg.idcode
        self.bus_id = device_cfg.bus
        self.publish_hz = device_cfg.publish_hz
        self.v_base_v = v_base_v if v_base_v is not None else bus_base_v(site_cfg, self.bus_id)
        self.counters.update(dict.fromkeys(PMU_COUNTERS, 0))
        self.config: c.ConfigFrame | None = None
        self._codec: c.DataCodec | None = None
        self._block = 0
        self._v_index: int | None = None
        self._splitter = c.FrameSplitter()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._rx_task: asyncio.Task | None = None
        self._rx_error: BaseException | None = None
        self._latest: c.DataFrame | None = None
        self._latest_n = 0
        self._read_n = 0
        self._new_frame: asyncio.Event | None = None
        self._cfg_requested_at = -1e9

    # ------------------------------------------------------------------ helpers

    def _send(self, command: int) -> None:
        soc, frac = c.split_time(self.now().timestamp(), 1_000_000)
        self._writer.write(c.encode_command(self.idcode, command, soc, frac))

    def _count_splitter(self, errors_before: dict[str, int]) -> None:
        sc = self._splitter.counters
        for k in ("bad_crc", "bad_length", "unknown_type", "skipped_bytes"):
            self.counters[k] += sc[k] - errors_before[k]
        n_bad = len(self._splitter.errors)
        if n_bad:
            self.counters["bad_frames"] += n_bad
            log.debug("%s: %d bad frame(s) skipped: %s", self.device_id, n_bad,
                      self._splitter.errors[-1])

    def _feed(self, data: bytes) -> list[bytes]:
        before = dict(self._splitter.counters)
        frames = self._splitter.feed(data)
        self._count_splitter(before)
        if self._splitter.counters["bad_length"] > before["bad_length"] and self._codec:
            # data frames of another size than the configuration: the PMU may have been
            # reconfigured; ask for its configuration again (at most once a second)
            self._request_config(min_interval_s=1.0)
        self.counters["frames"] += len(frames)
        return frames

    def _use_config(self, cfg: c.ConfigFrame) -> None:
        if cfg.idcode != self.idcode:
            raise c.ConfigMismatchError(
                f"{self.device_id}: configuration frame of IDCODE {cfg.idcode}, "
                f"expected {self.idcode}")
        codec = c.DataCodec(cfg)
        block = next((i for i, p in enumerate(cfg.pmus) if p.idcode == self.idcode), 0)
        v_index = next((i for i, ch in enumerate(cfg.pmus[block].phasors)
                        if not ch.is_current), None)
        self.config, self._codec, self._block, self._v_index = cfg, codec, block, v_index
        self._splitter.expected_sizes[c.FrameType.DATA] = codec.frame_size

    # ------------------------------------------------------------------ Driver surface

    async def connect(self) -> None:
        self._new_frame = asyncio.Event()
        self._rx_error = None
        self._splitter = c.FrameSplitter()
        self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        self._send(c.Command.DATA_OFF)
        self._send(c.Command.SEND_CFG2)
        await self._writer.drain()
        cfg = None
        while cfg is None:
            data = await self._reader.read(65536)
            if not data:
                raise ConnectionResetError(f"{self.device_id}: PMU closed the stream before "
                                           "sending its configuration")
            for raw in self._feed(data):
                if c.peek(raw)[0] == c.FrameType.CFG2:
                    cfg = c.decode_frame(raw)
        self.counters["cfg_frames"] += 1
        self._use_config(cfg)
        self._send(c.Command.DATA_ON)
        await self._writer.drain()
        self._rx_task = asyncio.create_task(self._receive(), name=f"{self.device_id}-rx")

    async def _receive(self) -> None:
        try:
            while True:
                data = await self._reader.read(65536)
                if not data:
                    raise ConnectionResetError(f"{self.device_id}: PMU closed the stream")
                for raw in self._feed(data):
                    self._on_frame(raw)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # the stream is gone: the next read() reports it
            self._rx_error = exc
            self._new_frame.set()

    def _on_frame(self, raw: bytes) -> None:
        ftype = c.peek(raw)[0]
        try:
            if ftype == c.FrameType.DATA:
                frame = self._codec.decode(raw)
            elif ftype in (c.FrameType.CFG2, c.FrameType.CFG1):
                cfg = c.decode_frame(raw)
                self.counters["cfg_frames"] += 1
                self._use_config(cfg)
                return
            else:
                return  # header or command frames: nothing to publish
        except c.C37118Error as exc:
            self.counters["decode_errors"] += 1
            self.counters["bad_frames"] += 1
            log.debug("%s: undecodable frame skipped: %s", self.device_id, exc)
            return
        self.counters["data_frames"] += 1
        self._latest = frame
        self._latest_n += 1
        self._new_frame.set()
        stat = frame.pmus[self._block].stat
        if stat & 0x0400:  # STAT bit 10: the configuration changes (changed) soon
            self._request_config(min_interval_s=5.0)

    def _request_config(self, min_interval_s: float) -> None:
        now = time.monotonic()
        if now - self._cfg_requested_at < min_interval_s or self._writer is None:
            return
        self._cfg_requested_at = now
        self.counters["cfg_requests"] += 1
        with contextlib.suppress(Exception):
            self._send(c.Command.SEND_CFG2)

    async def read(self) -> PmuMeasurement:
        while self._latest_n == self._read_n:
            if self._rx_error is not None:
                raise self._rx_error
            self._new_frame.clear()
            await self._new_frame.wait()
        if self._rx_error is not None and self._latest_n == self._read_n:
            raise self._rx_error
        self._read_n = self._latest_n
        return self.measurement(self._latest)

    def measurement(self, frame: c.DataFrame) -> PmuMeasurement:
        """The bus message of one decoded data frame (pure; uses the current config)."""
        d = frame.pmus[self._block]
        pcfg = self.config.pmus[self._block]
        now = self.now()
        if c.decode_stat(d.stat)["data_error"] != 0:
            self.counters["stat_errors"] += 1
            return PmuMeasurement(device=self.device_id, valid=False, bus=self.bus_id,
                                  idcode=self.idcode, ts=now)
        polar = d.phasors_polar()
        values = [d.freq_hz, d.rocof_hz_s, *(x for mp in polar for x in mp)]
        if not all(math.isfinite(x) for x in values):
            self.counters["not_finite"] += 1
            return PmuMeasurement(device=self.device_id, valid=False, bus=self.bus_id,
                                  idcode=self.idcode, ts=now)
        v_pu = v_ang = None
        if self._v_index is not None:
            mag, v_ang = polar[self._v_index]
            if self.v_base_v:
                v_pu = mag / self.v_base_v
        return PmuMeasurement(
            device=self.device_id, valid=True, bus=self.bus_id, idcode=self.idcode,
            measured_at=c.frame_datetime(frame.soc, frame.fracsec, self.config.time_base),
            f_hz=d.freq_hz, rocof_hz_s=d.rocof_hz_s, v_pu=v_pu, v_angle_rad=v_ang,
            phasors=[Phasor(name=ch.name, mag=m, angle_rad=a)
                     for ch, (m, a) in zip(pcfg.phasors, polar, strict=True)],
            ts=now,
        )

    def invalid_measurement(self) -> PmuMeasurement:
        return PmuMeasurement(device=self.device_id, valid=False, bus=self.bus_id,
                              idcode=self.idcode, ts=self.now())

    async def write(self, setpoint) -> None:
        raise NotImplementedError("a PMU takes no set-points")

    async def handle_setpoint(self, sp) -> None:
        self.counters["setpoints_received"] += 1
        self.counters["setpoints_rejected"] += 1
        log.warning("%s: a PMU takes no set-points; %s dropped", self.device_id,
                    type(sp).__name__)

    async def close(self) -> None:
        task, self._rx_task = self._rx_task, None
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        writer, self._writer = self._writer, None
        self._reader = None
        if writer is not None:
            with contextlib.suppress(Exception):
                if not writer.is_closing():
                    self._writer = writer
                    self._send(c.Command.DATA_OFF)
                    self._writer = None
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)
        self._splitter.reset()


DRIVER = PmuDriver
