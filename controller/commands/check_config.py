"""``evdispatch check-config FILE``: validate a site configuration and summarize it."""

from __future__ import annotations

import argparse
import sys

from evdispatch.controller.config import load_config
from evdispatch.errors import ConfigError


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

    The drivers read these files at start; each family's device model checks them here with
    the driver's own loaders (:meth:`~evdispatch.drivers.config.DeviceModel.file_problems`),
    which turns a driver crash into a configuration error. Neither pymodbus nor python-can
    is needed; a DBC is checked when cantools is installed (the ``edge`` extra) and skipped
    with a warning otherwise, so a host without it still validates its site.
    """
    problems = []
    for i, dev in enumerate(cfg.devices):
        for field, text in dev.file_problems(cfg.resolve):
            text = text.replace("\n", "\n  ")
            problems.append(f"devices[{i}] ({dev.id}).{field}: {text}")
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
