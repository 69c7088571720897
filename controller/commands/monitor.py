"""``evdispatch monitor --config FILE [--once] [--duration S]``: live device table.

Subscribes to ``<prefix>/meas/**``, ``<prefix>/health/**`` and the liveliness tokens
``<prefix>/alive/**`` and prints one row per device of the config (plus any other component
seen on the bus): presence, validity and age of the last measurement, its main values, the
health status and detail. Refreshes every second until Ctrl-C or ``--duration``; with
``--once`` it listens for ``--duration`` seconds (default 3), prints one table and exits 1 if
a configured device has no valid measurement (0 otherwise). Ages count on the shared clock
of ``$EVDISPATCH_CLOCK`` when it is set (a simulation), else on the system clock.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import threading
import time

from evdispatch.controller.config import load_config
from evdispatch.messages import (
    BessMeasurement,
    EvcsMeasurement,
    Health,
    PmuMeasurement,
    utcnow,
)


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "monitor",
        help="print live measurements and health from the bus",
        description="Print a table of the live measurements and health of every device on "
        "the site's bus. Joins the bus like `evdispatch driver` (the config's endpoints: "
        "listens there when free, else connects; --listen/--connect override).",
    )
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument(
        "--once",
        action="store_true",
        help="listen for --duration seconds, print one table and exit "
        "(exit 1 if a configured device has no valid measurement)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (with --once: listening time, default 3)",
    )
    parser.add_argument("--listen", action="append", metavar="ENDPOINT")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT")
    parser.add_argument("--user", default="monitor",
                        help="bus user to log in as when the site's bus.auth is on "
                        "(default monitor)")
    parser.set_defaults(func=run)
    return parser


def _fmt(value, spec: str, unit: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def summarize(meas) -> str:
    """One-line summary of a measurement's values (units in the text)."""
    if meas is None:
        return ""
    if not meas.valid:
        return "INVALID"
    if isinstance(meas, BessMeasurement):
        return (
            f"P {_fmt(meas.p_kw, '.1f', ' kW')}  Q {_fmt(meas.q_kvar, '.1f', ' kvar')}  "
            f"SoC {_fmt(None if meas.soc is None else 100 * meas.soc, '.1f', ' %')}  "
            f"lim +{_fmt(meas.p_charge_max_kw, '.0f')}/-{_fmt(meas.p_discharge_max_kw, '.0f')} kW"
            f"  st {_fmt(meas.status, 'd')} al {_fmt(meas.alarms, '#x')}"
        )
    if isinstance(meas, EvcsMeasurement):
        total = sum(p.p_kw or 0.0 for p in meas.plugs)
        plugs = " ".join(
            f"{p.plug}:{p.status}"
            + (f"@{p.p_kw:.1f}" if p.p_kw else "")
            + (f"/{p.limit_kw:.0f}" if p.limit_kw is not None else "")
            for p in meas.plugs
        )
        return f"P {total:.1f} kW  {plugs}"
    if isinstance(meas, PmuMeasurement):
        ang = None if meas.v_angle_rad is None else meas.v_angle_rad * 180.0 / 3.141592653589793
        return (
            f"f {_fmt(meas.f_hz, '.3f', ' Hz')}  V {_fmt(meas.v_pu, '.4f', ' pu')} "
            f"{_fmt(ang, '.2f', ' deg')}  ROCOF {_fmt(meas.rocof_hz_s, '.3f', ' Hz/s')}"
        )
    return ""


def format_table(ids: list[str], state: dict, now: dt.datetime) -> str:
    """The monitor table: one row per id with presence, measurement and health."""
    header = ("DEVICE", "ALIVE", "AGE", "MEASUREMENT", "HEALTH", "DETAIL")
    rows = [header]
    for cid in ids:
        s = state.get(cid, {})
        meas, health, alive = s.get("meas"), s.get("health"), s.get("alive")
        age = "-" if meas is None else f"{(now - meas.ts).total_seconds():.1f}s"
        rows.append(
            (
                cid,
                {True: "yes", False: "no", None: "?"}[alive],
                age,
                summarize(meas) or "(no data)",
                health.status if health else "-",
                (health.detail if health else "")[:60],
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join(lines)


class _State:
    def __init__(self):
        self.lock = threading.Lock()
        self.data: dict[str, dict] = {}

    def put(self, cid: str, field: str, value) -> None:
        with self.lock:
            self.data.setdefault(cid, {})[field] = value

    def snapshot(self) -> dict:
        with self.lock:
            return {k: dict(v) for k, v in self.data.items()}


def run(args) -> int:
    from evdispatch.bus import component_auth, keys, open_site_bus

    cfg = load_config(args.config)
    prefix = cfg.bus.prefix
    configured = [d.id for d in cfg.devices]
    state = _State()
    tail = len(prefix) + 1

    def on_meas(key, msg):
        state.put(msg.device, "meas", msg)

    def on_health(key, msg):
        state.put(msg.component, "health", msg)

    def on_alive(key, alive):
        state.put(key[tail:].split("/", 1)[1], "alive", alive)

    duration = args.duration if args.duration is not None else (3.0 if args.once else None)
    from evdispatch.controller.commands._options import env_clock

    shared = env_clock()
    now = shared.now if shared is not None else utcnow
    auth = component_auth(cfg, args.user)
    with open_site_bus(cfg.bus, listen=args.listen, connect=args.connect, auth=auth) as bus:
        bus.subscribe(
            keys.all(prefix, "meas"),
            on_meas,
            expected=(BessMeasurement, EvcsMeasurement, PmuMeasurement),
        )
        bus.subscribe(keys.all(prefix, "health"), on_health, expected=Health)
        bus.subscribe_alive(keys.all(prefix, "alive"), on_alive)
        t_end = None if duration is None else time.monotonic() + duration
        tty = sys.stdout.isatty()
        try:
            while True:
                remaining = None if t_end is None else t_end - time.monotonic()
                if args.once:
                    time.sleep(max(remaining, 0.0))
                else:
                    time.sleep(1.0 if remaining is None else max(min(1.0, remaining), 0.0))
                snap = state.snapshot()
                ids = configured + sorted(set(snap) - set(configured))
                table = format_table(ids, snap, now())
                if args.once:
                    print(table)
                    ok = all(
                        snap.get(i, {}).get("meas") is not None and snap[i]["meas"].valid
                        for i in configured
                    )
                    return 0 if ok else 1
                if tty:
                    sys.stdout.write("\x1b[H\x1b[2J")
                stamp = now().strftime("%Y-%m-%d %H:%M:%S UTC")
                print(f"evdispatch monitor - {prefix} - {stamp}\n{table}\n", flush=True)
                if t_end is not None and time.monotonic() >= t_end:
                    return 0
        except KeyboardInterrupt:
            return 0
