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


def run(args) -> int:
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    print(f"{args.file}: OK — {cfg.summary()}")
    return 0
