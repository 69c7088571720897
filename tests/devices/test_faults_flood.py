"""A flood on the socketcand port must not stall the other simulated devices of the process.

As under ``evdispatch sim``, a BESS converter (Modbus TCP), a charging station on a CAN
channel and the socketcand server bridging it share one event loop. A raw TCP client pours
``< send >`` commands into the socketcand port as fast as TCP takes them, while a plain
pymodbus client in another thread (standing for a driver in its own process) reads the
converter and a python-can socketcand client (the station's driver) exchanges frames with
the charger. Each must keep being served within its own timeout: a Modbus read within 1 s (a
BESS driver's ``timeout_s``), the charger's acknowledgement of a charging limit within 2 s. Without the
server's pacing, the notifier callbacks of every flooded frame pile up in the loop and the
Modbus reads time out.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
import uuid

import can
from pymodbus.client import ModbusTcpClient

from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.drivers.evcs_can.codec import ChargingLimitFrame, EvcsCodec, StationStatusFrame
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.bess import BessSim
from evdispatch.sim_devices.evcs import EvcsSimulator
from evdispatch.sim_devices.socketcand import SocketcandServer

#: Commands poured into the socketcand port (as fast as TCP takes them) during WINDOW_S.
N_FLOOD = 60_000
WINDOW_S = 3.0


def _flood(port: int, channel: str, stop: threading.Event, sent: list[int]) -> None:
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.settimeout(5.0)
        s.recv(64)
        s.sendall(f"< open {channel} >".encode())
        s.recv(64)
        s.sendall(b"< rawmode >")
        s.recv(64)
        s.settimeout(0.2)
        chunk = b"< send 123 8 01 02 03 04 05 06 07 08 >" * 500
        while sent[0] < N_FLOOD and not stop.is_set():
            try:
                s.sendall(chunk)  # blocks while the server is not reading (back-pressure)
            except TimeoutError:
                continue
            sent[0] += 500
        stop.wait(30)  # hold the connection: closing with unread input would reset it


def _modbus_reads(port: int, stop: threading.Event, out: dict) -> None:
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=0)
    try:
        assert client.connect()
        while not stop.is_set():
            try:
                rr = client.read_holding_registers(0, count=10, device_id=1)
                out["ok" if not rr.isError() else "failed"] += 1
            except Exception as exc:  # a timeout: the converter did not answer in 1 s
                out["failed"] += 1
                out["errors"].append(repr(exc))
                client.close()
                client.connect()
            time.sleep(0.02)
    finally:
        client.close()


def test_socketcand_flood_leaves_modbus_and_the_charger_served(arun, free_port):
    site = load_config(CONFIG_DIR / "ell-sim.yaml")
    channel, flood_channel = f"vc{uuid.uuid4().hex[:8]}", f"vf{uuid.uuid4().hex[:8]}"
    server = SocketcandServer(port=0)
    dev = site.device("BESS1").model_copy(update={"port": free_port()})
    bess = BessSim(site.resource("BESS1"), dev, SimClock(), autostep_s=0.05,
                   heartbeat_timeout_s=None)
    evcs_dev = site.device("EVCS1").model_copy(update={"channel": channel})
    station = EvcsSimulator(site.resource("EVCS1"), evcs_dev, SimClock(), [], server=server,
                            autostep_s=0.1)
    # a second station on the flooded channel: every flooded frame reaches a real CAN node
    flooded = EvcsSimulator(site.resource("EVCS2"), site.device("EVCS2").model_copy(
        update={"channel": flood_channel}), SimClock(), [], server=server, autostep_s=0.1)
    codec = EvcsCodec(site.resolve(evcs_dev.dbc), node_id=evcs_dev.node_id)
    stop = threading.Event()
    sent, reads = [0], {"ok": 0, "failed": 0, "errors": []}
    answers: list[float] = []  # [s] from a limit sent to its acknowledgement
    unanswered: list[int] = []  # request ids not acknowledged within 2 s

    async def charger_answers(driver: can.BusABC) -> None:
        """A charging limit every 0.2 s; each must be acknowledged (StationStatus echoing its
        request id) within 2 s."""
        request = 0
        while not stop.is_set():
            request = request % 255 + 1
            t0 = time.monotonic()
            arb_id, data = codec.encode(ChargingLimitFrame(plug_idx=0, limit_kw=50.0 + request % 7,
                                                           valid_for_s=60.0,
                                                           request_id=request))
            await asyncio.to_thread(driver.send, can.Message(arbitration_id=arb_id, data=data,
                                                             is_extended_id=False))
            while True:
                left = 2.0 - (time.monotonic() - t0)
                if left <= 0:
                    unanswered.append(request)
                    break
                msg = await asyncio.to_thread(driver.recv, left)
                frame = codec.decode_message(msg) if msg is not None else None
                if isinstance(frame, StationStatusFrame) and frame.last_request_id == request:
                    answers.append(time.monotonic() - t0)
                    break
            await asyncio.sleep(0.2)

    async def main():
        await server.start()
        await bess.start()
        await station.start()
        await flooded.start()
        driver = await asyncio.to_thread(can.Bus, interface="socketcand", channel=channel,
                                         host="127.0.0.1", port=server.port)
        threads = [threading.Thread(target=_flood, args=(server.port, flood_channel, stop,
                                                         sent)),
                   threading.Thread(target=_modbus_reads, args=(bess.port, stop, reads))]
        charger = asyncio.create_task(charger_answers(driver))
        try:
            for t in threads:
                t.start()
            await asyncio.sleep(WINDOW_S)
        finally:
            stop.set()
            await asyncio.gather(charger, return_exceptions=True)
            for t in threads:
                await asyncio.to_thread(t.join, 10)
            await asyncio.to_thread(driver.shutdown)
            await flooded.stop()
            await station.stop()
            await bess.stop()
            await server.stop()
        await charger  # re-raise its assertion, if any

    arun(main(), timeout=60)
    assert server.counters["frames_in"] > 1000, server.counters  # the flood did arrive
    assert reads["failed"] == 0, (reads["failed"], reads["ok"], reads["errors"][:3])
    assert not unanswered, (unanswered, answers)
    assert reads["ok"] >= 10 and len(answers) >= 3, (reads, answers)
