"""The ``evdispatch`` command line: a thin argparse root.

Each command lives in its own module ``evdispatch.controller.commands.<module>`` with
``add_parser(subparsers)`` and ``run(args) -> int``. Only the module of the command being run
is imported (the top-level ``--help`` and ``--version`` import none), so a command module
keeps its heavy imports inside ``run``. The command modules are the composition roots: the
only places where drivers, simulators and the controller are wired together.

Exit codes are decided here, once, from the typed errors of :mod:`evdispatch.errors`:
0 done; 1 no result (:class:`~evdispatch.errors.SolverError`,
:class:`~evdispatch.errors.ConvergenceError`, or a command's own "nothing to show");
2 bad input (any other :class:`~evdispatch.errors.EvDispatchError`, an unreadable or
unwritable path, a bad option); 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from evdispatch import __version__

#: Command name -> (module under ``evdispatch.controller.commands``, one-line help), in the
#: order ``--help`` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "init": ("init", "write an editable copy of a bundled site (YAML, maps, models)"),
    "check-config": ("check_config", "validate a site configuration file"),
    "powerflow": ("powerflow", "run a Newton-Raphson load flow of the site network"),
    "train": ("train", "fit the EV, load and PV forecast models of a site"),
    "forecast": ("forecast", "write the day-ahead scenarios of a local day (CSV and PNG)"),
    "plan": ("plan", "compute the day-ahead dispatch plan of a local day (CSV, PNG, evaluation)"),
    "sim": ("sim", "run the site's device simulators (BESS, EVCS, PMU, plant) on loopback"),
    "driver": ("driver", "run one device driver as its own process"),
    "monitor": ("monitor", "print live measurements and health from the bus"),
    "validate-forecast": ("validate_forecast", "held-out check of the EV, load and PV forecast "
                          "models against the data"),
    "run": ("run", "run the edge controller daemon (drivers, plan, 30-s MPC, store, systemd)"),
    "hil": ("hil", "closed-loop day: simulators, drivers and the controller in lock-step"),
    "web": ("web", "serve the live and history pages read-only from a store (no daemon)"),
}

EXIT_OK, EXIT_NO_RESULT, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130

EPILOG = (
    "exit codes: 0 done, 1 no result (infeasible plan, unconverged load flow, ...), "
    "2 bad input (configuration, data file, option), 130 interrupted. "
    "'evdispatch COMMAND --help' lists a command's options."
)


def _add_common(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """``-v``/``-q``, accepted before and after the command (the command's copy does not
    overwrite the top-level value when it is not given there)."""
    options = (
        (("-v", "--verbose"), dict(action="count", default=0,
                                   help="more log output (-vv for debug)")),
        (("-q", "--quiet"), dict(action="store_true", default=False,
                                 help="only errors on stderr")),
    )
    for flags, kwargs in options:
        if not top:
            kwargs["default"] = argparse.SUPPRESS
        try:
            parser.add_argument(*flags, **kwargs)
        except argparse.ArgumentError:
            pass  # the command defines this option itself


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; the full options only of ``command`` (whose module is imported)."""
    parser = argparse.ArgumentParser(
        prog="evdispatch",
        description="Grid-aware dispatch of distribution networks with EV chargers and "
        "batteries: day-ahead plans, device drivers, simulators.",
        epilog=EPILOG,
    )
    parser.add_argument("--version", action="version", version=f"evdispatch {__version__}")
    _add_common(parser, top=True)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        if name == command:
            module = importlib.import_module(f"evdispatch.controller.commands.{module_name}")
            cmd_parser = module.add_parser(sub)
            if cmd_parser.epilog is None:
                cmd_parser.epilog = EPILOG.split(". 'evdispatch")[0] + "."
            _add_common(cmd_parser, top=False)
        else:
            sub.add_parser(name, help=help_text)
    return parser


def exit_code(exc: BaseException) -> int:
    """The exit code of an error that ended a command."""
    from evdispatch.errors import ConvergenceError, SolverError

    if isinstance(exc, (SolverError, ConvergenceError)):
        return EXIT_NO_RESULT
    return EXIT_BAD_INPUT


def _command_of(argv: list[str]) -> str | None:
    """The first argument that names a command (options come only as flags before it)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("evdispatch: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(argv: list[str]) -> int:
    from evdispatch.errors import EvDispatchError

    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT
    level = logging.ERROR if args.quiet else (
        logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except EvDispatchError as exc:
        print(f"evdispatch {args.command}: error: {exc}", file=sys.stderr)
        return exit_code(exc)
    except (FileNotFoundError, PermissionError, NotADirectoryError, IsADirectoryError) as exc:
        print(f"evdispatch {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ModuleNotFoundError as exc:
        extra = extra_of(exc.name)
        if extra is None:
            raise
        print(f"evdispatch {args.command}: error: needs {exc.name}, which the '{extra}' extra "
              f"installs: pip install \"evdispatch[{extra}]\"", file=sys.stderr)
        return EXIT_BAD_INPUT


#: Top-level module -> the extra that installs it (pyproject.toml's optional dependencies).
EXTRAS = {
    **dict.fromkeys(("numpy", "scipy", "pandas", "sklearn", "pvlib", "highspy", "piqp", "osqp",
                     "matplotlib", "tqdm", "threadpoolctl"), "plan"),
    **dict.fromkeys(("pymodbus", "can", "cantools", "ocpp", "websockets"), "edge"),
}


def extra_of(module: str | None) -> str | None:
    """The extra that installs ``module`` (a dotted name's top level), or None."""
    return EXTRAS.get((module or "").split(".")[0])


if __name__ == "__main__":
    sys.exit(main())
