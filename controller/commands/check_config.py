"""``evdispatch check-config FILE``: validate a site configuration and summarize it."""

from __future__ import annotations

import argparse
import sys

from evdispatch.controller.config import load_config
from evdispatch.errors import ConfigError, EvDispatchError


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "check-config",
        help="validate a site configuration file",
        description="Validate a site YAML file. Prints every problem (YAML path, value, what "
        "was expected) and exits 2, or prints a one-line summary and exits 0.",
    )
    parser.add_argument("file", help="site configuration YAML")
    parser.set_defaults(func=run)
    return parser


def device_file_problems(cfg) -> list[str]:
    """Problems of the files the devices name (register maps, CAN database), each prefixed
    with the device's YAML path, e.g. ``devices[0] (BESS1).registers: ...``.

    The drivers read these files at start; checking them here with the drivers' own loaders
    turns a driver crash into a configuration error. Neither pymodbus nor python-can is
    needed; a DBC is checked when cantools is installed (the ``edge`` extra) and skipped
    with a warning otherwise, so a host without it still validates its site.
    """
    from evdispatch.drivers.bess_modbus.config import REQUIRED
    from evdispatch.drivers.modbus_map import RegisterMapError, load_map

    problems = []
    for i, dev in enumerate(cfg.devices):
        where = f"devices[{i}] ({dev.id})"
        try:
            if dev.driver == "bess_modbus":
                load_map(cfg.resolve(dev.registers)).require(REQUIRED)
            elif dev.driver == "evcs_can":
                try:
                    from evdispatch.drivers.evcs_can.codec import EvcsCodec
                except ImportError as exc:
                    print(f"warning: {where}.dbc not checked ({exc})", file=sys.stderr)
                    continue
                EvcsCodec(cfg.resolve(dev.dbc))
        except (RegisterMapError, EvDispatchError, KeyError) as exc:  # KeyError: a DBC signal missing
            field = "registers" if dev.driver == "bess_modbus" else "dbc"
            text = str(exc).replace("\n", "\n  ")
            problems.append(f"{where}.{field}: {text}")
    return problems


def run(args) -> int:
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    problems = device_file_problems(cfg)
    if problems:
        print(str(ConfigError(problems, args.file)), file=sys.stderr)
        return 2
    print(f"{args.file}: OK — {cfg.summary()}")
    return 0
