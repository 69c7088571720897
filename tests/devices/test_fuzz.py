"""Seeded fuzzing of every decoder and every simulator server port (issue 13).

Random, truncated and mutated input (bit flips, byte insertions and deletions, and mutations
with the C37.118 CRC recomputed so that they reach the body decoders). A decoder may only
raise its documented error type; a server must keep serving its other clients afterwards.
Bounded (a few thousand cases per decoder, a few hundred requests per port) and seeded, so
a failure reproduces.
"""

from __future__ import annotations

import asyncio
import json
import random
import struct

import can
import pytest
import yaml
from pymodbus.client import AsyncModbusTcpClient

from evdispatch import messages
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.drivers import c37118 as c
from evdispatch.drivers.evcs_can import CanFrameError, EvcsCodec
from evdispatch.drivers.modbus_map import RegisterMapError, load_map, parse_map
from evdispatch.drivers.pmu_c37118 import PmuDevice
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.bess import BessSim
from evdispatch.sim_devices.pmu import PmuSimulator
from evdispatch.sim_devices.socketcand import SocketcandServer
from tests.support.net import free_port as _free_port

SITE = load_config(CONFIG_DIR / "ell-sim.yaml")
N = 3000


def mutate(rng: random.Random, seed: bytes) -> bytes:
    """One random damage of ``seed``: truncation, bit flips, insertions, deletions, garbage."""
    b = bytearray(seed)
    kind = rng.randrange(5)
    if kind == 0:
        return bytes(b[: rng.randrange(len(b) + 1)])
    if kind == 1:
        for _ in range(rng.randint(1, 4)):
            if b:
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif kind == 2:
        for _ in range(rng.randint(1, 4)):
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
    elif kind == 3:
        for _ in range(rng.randint(1, 4)):
            if b:
                del b[rng.randrange(len(b))]
    else:
        return rng.randbytes(rng.randrange(64))
    return bytes(b)


def with_crc(rng: random.Random, frame: bytes) -> bytes:
    """A mutated frame whose FRAMESIZE and CRC are made consistent again."""
    b = bytearray(frame[:-2])
    for _ in range(rng.randint(1, 6)):
        i = rng.randrange(4, len(b))  # keep SYNC and FRAMESIZE; fixed below
        b[i] = rng.randrange(256)
    if rng.random() < 0.3:
        b = b[: rng.randrange(6, len(b) + 1)]
    b[2:4] = struct.pack(">H", len(b) + 2)
    return bytes(b) + struct.pack(">H", c.crc_ccitt(bytes(b)))


def pmu_device(port, **kw):
    return PmuDevice(id="PMU-Z", driver="pmu_c37118", host="127.0.0.1", port=port, idcode=7,
                     bus="B01", **kw)


async def pmu_frames(reader, writer, n, idcode=7):
    """Start a stream and return (cfg2 raw, [data raws])."""
    writer.write(c.encode_frame(c.CommandFrame(idcode, c.Command.SEND_CFG2)))
    writer.write(c.encode_frame(c.CommandFrame(idcode, c.Command.DATA_ON)))
    await writer.drain()
    splitter, cfg, data = c.FrameSplitter(), None, []
    while len(data) < n:
        chunk = await asyncio.wait_for(reader.read(4096), 5)
        assert chunk, "the PMU closed the stream"
        for raw in splitter.feed(chunk):
            ftype = c.peek(raw)[0]
            if ftype == c.FrameType.CFG2:
                cfg = raw
            elif ftype == c.FrameType.DATA and cfg is not None:
                data.append(raw)
    return cfg, data


@pytest.fixture(scope="module")
def pmu_seeds():
    async def grab():
        sim = PmuSimulator(pmu_device(_free_port()), SimClock(), kv=20.0)
        await sim.start()
        try:
            r, w = await asyncio.open_connection("127.0.0.1", sim.port)
            got = await pmu_frames(r, w, 3)
            w.close()
            return got
        finally:
            await sim.stop()

    return asyncio.run(grab())


# --------------------------------------------------------------------------- decoders


def test_c37118_decoders_raise_only_their_error(pmu_seeds):
    cfg_raw, data_raws = pmu_seeds
    codec = c.DataCodec(c.decode_frame(cfg_raw))
    cmd_raw = c.encode_frame(c.CommandFrame(7, c.Command.DATA_ON))
    seeds = [cfg_raw, cmd_raw, *data_raws]
    rng = random.Random(13)
    decoded = 0
    for i in range(N):
        seed = seeds[i % len(seeds)]
        buf = with_crc(rng, seed) if i % 2 else mutate(rng, seed)
        for decode in (lambda b: c.decode_frame(b), lambda b: c.decode_frame(b, codec),
                       codec.decode):
            try:
                decode(buf)
                decoded += 1
            except c.C37118Error:
                pass
    assert decoded > 0, "some CRC-consistent mutations must decode (the fuzz reaches bodies)"


def test_c37118_splitter_recovers_after_garbage(pmu_seeds):
    cfg_raw, data_raws = pmu_seeds
    rng = random.Random(14)
    for _ in range(300):
        sp = c.FrameSplitter()
        junk = b"".join(mutate(rng, rng.choice(data_raws)) for _ in range(rng.randint(1, 5)))
        good = data_raws[0]
        # garbage, then the good frame twice: at least the last one must come out whole
        stream = junk + good + good
        out = []
        pos = 0
        while pos < len(stream):
            step = rng.randint(1, 40)
            out += sp.feed(stream[pos : pos + step])
            pos += step
        assert out and out[-1] == good
        assert all(isinstance(e, c.C37118Error) for e in sp.errors)


def test_can_codec_raises_only_can_frame_error():
    codec = EvcsCodec(node_id=0)
    ids = [m.frame_id for m in codec.db.messages] + [0x7FF, 0x000]
    rng = random.Random(15)
    for _ in range(N):
        arb = rng.choice(ids)
        data = rng.randbytes(rng.choice([0, 1, 7, 8, 8, 8, 9]))
        try:
            codec.decode(arb, data)
        except CanFrameError:
            pass
        try:
            codec.decode_message(can.Message(arbitration_id=arb, data=data[:8],
                                             is_extended_id=rng.random() < 0.1))
        except CanFrameError:
            pass


def test_modbus_map_decoding_raises_only_register_map_error():
    regmap = load_map(SITE.resolve(SITE.device("BESS1").registers))
    rng = random.Random(16)
    for _ in range(N):
        start = rng.randrange(0, 130)
        words = [rng.choice([0, 0xFFFF, 0x8000, rng.randrange(1 << 16)])
                 for _ in range(rng.randrange(0, 20))]
        names = None if rng.random() < 0.5 else rng.sample(list(regmap.registers), 2)
        try:
            out = regmap.decode_block(start, words, names)
        except RegisterMapError:
            continue
        assert all(isinstance(v, (int, float)) for v in out.values())
    # and the map files themselves: random damage of a valid map's YAML data
    raw = yaml.safe_load(SITE.resolve(SITE.device("BESS1").registers).read_text())
    junk = [None, -1, 70000, "int16", ["int16"], {"a": 1}, 1.5, True, ""]
    for _ in range(500):
        data = json.loads(json.dumps(raw))
        node = data
        path = []
        while isinstance(node, (dict, list)) and node and rng.random() < 0.8:
            k = rng.choice(list(node)) if isinstance(node, dict) else rng.randrange(len(node))
            path.append(k)
            if not isinstance(node[k], (dict, list)):
                break
            node = node[k]
        if isinstance(node, dict) and node:
            node[rng.choice(list(node))] = rng.choice(junk)
        elif isinstance(node, list) and node:
            node[rng.randrange(len(node))] = rng.choice(junk)
        try:
            parse_map(data)
        except RegisterMapError:
            pass


def test_bus_messages_raise_only_message_error():
    now = messages.utcnow()
    samples = [
        messages.BessSetpoint(device="B", p_kw=1.0, valid_until=now),
        messages.EvcsSetpoint(device="E", limits_kw={"P": 3.0}, valid_until=now),
        messages.BessMeasurement(device="B", valid=False, ts=now),
        messages.Health(component="B", status="ok", ts=now),
    ]
    rng = random.Random(17)
    junk = [None, -1, 1e309, "x", [], {}, True, "2020-13-45T00:00:00Z", 2**70]
    for i in range(N):
        raw = messages.encode(samples[i % len(samples)])
        if i % 2:
            payload = mutate(rng, raw)
        else:
            obj = json.loads(raw)
            obj[rng.choice(list(obj))] = rng.choice(junk)
            payload = json.dumps(obj).encode()
        try:
            messages.decode(payload)
        except messages.MessageError:
            pass


# --------------------------------------------------------------------------- server ports


def test_bess_modbus_port_survives_garbage(arun, free_port):
    async def main():
        dev = SITE.device("BESS1").model_copy(update={"port": free_port()})
        sim = BessSim(SITE.resource("BESS1"), dev, SimClock(), heartbeat_timeout_s=None)
        await sim.start()
        good = AsyncModbusTcpClient("127.0.0.1", port=sim.port, timeout=2, retries=0)
        await good.connect()
        rng = random.Random(18)
        req = struct.pack(">HHHBBHH", 1, 0, 6, dev.unit, 3, 0, 10)
        wreq = struct.pack(">HHHBBHHB", 2, 0, 9, dev.unit, 16, 100, 1, 2) + b"\x00\x05"
        try:
            for round_ in range(40):
                r, w = await asyncio.open_connection("127.0.0.1", sim.port)
                for _ in range(10):
                    w.write(mutate(rng, rng.choice([req, wreq, req + wreq])))
                await w.drain()
                await asyncio.sleep(0)
                w.close()
                rr = await good.read_holding_registers(0, count=10, device_id=dev.unit)
                assert not rr.isError(), f"round {round_}: {rr}"
        finally:
            good.close()
            await sim.stop()

    arun(main(), timeout=60)


def test_socketcand_port_survives_garbage(arun):
    async def main():
        ch = "vcfuzz" + str(random.Random(19).randrange(1 << 30))
        rng = random.Random(19)
        cmds = [b"< open " + ch.encode() + b" >", b"< rawmode >",
                b"< send 123 8 01 02 03 04 05 06 07 08 >", b"< send 7FF 0 >"]
        async with SocketcandServer(port=0) as srv:
            local = can.Bus(interface="virtual", channel=ch)
            good = await asyncio.to_thread(
                can.Bus, interface="socketcand", channel=ch, host="127.0.0.1", port=srv.port)
            try:
                for round_ in range(30):
                    r, w = await asyncio.open_connection("127.0.0.1", srv.port)
                    w.write(b"".join(mutate(rng, rng.choice(cmds)) for _ in range(20)))
                    await w.drain()
                    w.close()
                    local.send(can.Message(arbitration_id=0x100 + round_, data=b"\x01\x02",
                                           is_extended_id=False))
                    m = await asyncio.to_thread(good.recv, 3.0)
                    while m is not None and m.arbitration_id != 0x100 + round_:
                        m = await asyncio.to_thread(good.recv, 3.0)
                    assert m is not None, f"round {round_}: the good client got nothing"
            finally:
                good.shutdown()
                local.shutdown()

    arun(main(), timeout=90)


def test_pmu_port_survives_garbage(arun, free_port, pmu_seeds):
    async def main():
        cfg_raw, data_raws = pmu_seeds
        sim = PmuSimulator(pmu_device(free_port()), SimClock(), kv=20.0)
        await sim.start()
        rng = random.Random(20)
        seeds = [c.encode_frame(c.CommandFrame(7, cmd)) for cmd in c.Command] + [cfg_raw]
        try:
            r, w = await asyncio.open_connection("127.0.0.1", sim.port)
            await pmu_frames(r, w, 2)
            for _ in range(30):
                r2, w2 = await asyncio.open_connection("127.0.0.1", sim.port)
                for _ in range(10):
                    seed = rng.choice(seeds)
                    w2.write(with_crc(rng, seed) if rng.random() < 0.5 else mutate(rng, seed))
                await w2.drain()
                w2.close()
            # the first client's stream goes on
            splitter, n = c.FrameSplitter(), 0
            while n < 5:
                chunk = await asyncio.wait_for(r.read(4096), 5)
                assert chunk, "the PMU closed the good client's stream"
                n += sum(c.peek(f)[0] == c.FrameType.DATA for f in splitter.feed(chunk))
            w.close()
        finally:
            await sim.stop()

    arun(main(), timeout=60)
