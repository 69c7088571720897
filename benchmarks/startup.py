"""Start-up of ``evdispatch sim``: time until every device port accepts and until ``ready``.

Runs ``evdispatch sim`` on a copy of the bundled ``ell-sim.yaml`` site with free ports (the
simulated day 2016-06-16 from 12:00 local, with data) as a fresh process, three times each:

- ``cold``: an empty day cache (the day's profiles computed: SimBench, Payerne, pvlib; the EV
  sessions sampled), what the first simulation of a day costs;
- ``warm``: the day already in the cache (every later start of that day);
- peer ``pymodbus``: a bare Python process that imports pymodbus and opens one Modbus TCP
  server (the floor of any Python device simulator), and ``import evdispatch`` alone.

Each line gives the median over the runs of the wall time from process start to all eight
ports accepting a TCP connection and to the ``ready`` line; ``ratio`` is warm ready over the
peer's ready. Run from the repository root: ``python -m benchmarks.startup [--repeat 3]``
(``EVDISPATCH_DATA`` must point to the data folder). ``--markdown FILE`` writes the table.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from evdispatch.paths import CONFIG_DIR

SIM_ARGS = ["--date", "2016-06-16", "--start", "12:00", "--duration", "0.3"]

PEER = """
import asyncio, sys
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

async def main():
    device = SimDevice(id=1, simdata=[SimData(0, values=[0] * 200, datatype=DataType.REGISTERS)])
    server = ModbusTcpServer(device, address=("127.0.0.1", int(sys.argv[1])))
    task = asyncio.create_task(server.serve_forever())
    while not server.is_active():
        await asyncio.sleep(0.001)
    print("ready", flush=True)
    await asyncio.sleep(0.3)
    await server.shutdown()
    await asyncio.gather(task, return_exceptions=True)

asyncio.run(main())
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def site_copy(root: Path) -> tuple[Path, list[int]]:
    """The bundled site folder copied under ``root``, with a site on free ports."""
    site = root / "site"
    shutil.copytree(CONFIG_DIR, site, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    raw = yaml.safe_load((site / "ell-sim.yaml").read_text())
    # devices sharing an endpoint (the CAN stations' socketcand) keep sharing it
    shared: dict = {}
    for dev in raw["devices"]:
        dev["port"] = shared.setdefault((dev.get("host"), dev["port"]), free_port())
    ports = set(shared.values())
    raw["bus"]["zenoh"]["listen"] = [f"tcp/127.0.0.1:{free_port()}"]
    path = site / "bench.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path, sorted(ports)


def _accepts(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.05)
        return s.connect_ex(("127.0.0.1", port)) == 0


def timed_start(cmd: list[str], ports: list[int], env: dict) -> tuple[float, float]:
    """(s until every port accepts, s until the output says ``ready``) of one fresh
    process, which is then left to finish on its own."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=env)
    ready: list[float] = []
    out: list[str] = []

    def read():
        for line in proc.stdout:
            if not ready and "ready" in line:
                ready.append(time.perf_counter() - t0)
            out.append(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    t_ports, pending = None, set(ports)
    try:
        while not ready or t_ports is None:
            pending = {p for p in pending if not _accepts(p)}
            if not pending and t_ports is None:
                t_ports = time.perf_counter() - t0
            if proc.poll() is not None and not ready:
                reader.join(5)
                raise RuntimeError(f"{cmd[2:4]} exited with {proc.returncode}: {''.join(out)}")
            if time.perf_counter() - t0 > 120:
                raise RuntimeError(f"{cmd[2:4]}: not ready within 120 s")
            time.sleep(0.005)
    finally:
        if proc.wait(60) is None:
            proc.kill()
        reader.join(5)
    return t_ports, ready[0]


def median_pair(runs):
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--markdown", metavar="FILE")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        cfg, ports = site_copy(root)
        sim = [sys.executable, "-m", "evdispatch", "sim", "--config", str(cfg), *SIM_ARGS]
        env = dict(os.environ)
        cold = []
        for k in range(args.repeat):
            env["EVDISPATCH_CACHE"] = str(root / f"cold{k}")
            cold.append(timed_start(sim, ports, env))
        env["EVDISPATCH_CACHE"] = str(root / "warm")
        timed_start(sim, ports, env)  # fills the cache
        warm = [timed_start(sim, ports, env) for _ in range(args.repeat)]
        port = free_port()
        peer = [timed_start([sys.executable, "-c", PEER, str(port)], [port], env)
                for _ in range(args.repeat)]
        bare = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import evdispatch"], check=True)
            bare.append(time.perf_counter() - t0)
    (cp, cr), (wp, wr), (pp, pr) = median_pair(cold), median_pair(warm), median_pair(peer)
    n = args.repeat
    print(f"startup cold (empty day cache): ports open {cp:.2f} s, ready {cr:.2f} s "
          f"(median of {n})")
    print(f"startup warm (day cached): ports open {wp:.2f} s, ready {wr:.2f} s (median of {n})")
    print(f"peer pymodbus server process: port open {pp:.2f} s, ready {pr:.2f} s; "
          f"python -c 'import evdispatch' {statistics.median(bare):.2f} s")
    print(f"ratio warm ready / pymodbus server ready: {wr / pr:.1f}x; "
          f"cold / warm: {cr / wr:.1f}x; load average {os.getloadavg()[0]:.1f}")
    rows = [["cold (empty day cache)", f"{cp:.2f}", f"{cr:.2f}"],
            ["warm (day cached)", f"{wp:.2f}", f"{wr:.2f}"],
            ["peer: bare pymodbus server process", f"{pp:.2f}", f"{pr:.2f}"],
            ["`python -c 'import evdispatch'`", "", f"{statistics.median(bare):.2f}"]]
    if args.markdown:
        from benchmarks._markdown import write_table

        write_table(args.markdown, "Simulator start-up", "python -m benchmarks.startup",
                    ["run", "ports open [s]", "ready [s]"], rows,
                    [f"median of {n} fresh processes each; `evdispatch sim` on the ELL "
                     "site (8 devices), day 2016-06-16 with data",
                     f"warm ready / peer ready {wr / pr:.1f}x"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
