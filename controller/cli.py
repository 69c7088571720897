"""The ``evdispatch`` command line: a thin argparse root.

Each subcommand lives in its own module ``evdispatch.controller.commands.<name>`` with
``add_parser(subparsers)``; the module's ``run(args)`` returns the exit code. These modules
are the composition roots: the only places where drivers, simulators and the controller are
wired together.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from evdispatch import __version__
from evdispatch.errors import EvDispatchError

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS = (
    "check_config",
    "powerflow",
    "train",
    "forecast",
    "plan",
    "sim",
    "driver",
    "monitor",
    "validate_forecast",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="evdispatch",
        description="Grid-aware dispatch of distribution networks with EV chargers and batteries.",
    )
    parser.add_argument("--version", action="version", version=f"evdispatch {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"evdispatch.controller.commands.{name}")
        except ModuleNotFoundError as exc:
            # Only a command whose own module is absent is left out; a missing dependency
            # inside an existing command is a real error and propagates.
            if exc.name == f"evdispatch.controller.commands.{name}":
                continue
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except EvDispatchError as exc:
        print(f"evdispatch {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
