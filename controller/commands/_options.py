"""Argument types shared by the commands (argparse ``type=`` callables, standard library only)."""

from __future__ import annotations

import argparse
import datetime as _dt
import re


def scenario_counts(text) -> tuple[int, int, int]:
    """``--scenarios N_EVxN_LOADxN_PV`` as three integers >= 1 (a tuple is checked as it is).

    Raises DataError naming the option, the value and what is expected.
    """
    from evdispatch.errors import DataError

    if isinstance(text, str):
        m = re.fullmatch(r"\s*(\d+)\s*x\s*(\d+)\s*x\s*(\d+)\s*", text)
        got = text
        parts = tuple(int(g) for g in m.groups()) if m else None
    else:
        got = "x".join(str(n) for n in text)
        parts = tuple(text) if len(text) == 3 and all(isinstance(n, int) for n in text) else None
    if parts is None or min(parts) < 1:
        raise DataError(f"--scenarios: expected N_EVxN_LOADxN_PV, three whole numbers each at "
                        f"least 1 (e.g. 5x5x3), got {got!r}")
    return parts


def take_dash_values(parser: argparse.ArgumentParser) -> None:
    """Let ``parser`` read a value starting with "-" and a digit (``-1x5x3``) as a value.

    argparse otherwise takes it for an unknown option ("expected one argument"), and the
    command could not name the option and the bad value itself.
    """
    parser._negative_number_matcher = re.compile(r"^-\d")


def date(text: str) -> _dt.date:
    """A local day ``YYYY-MM-DD``."""
    try:
        return _dt.date.fromisoformat(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a date YYYY-MM-DD, got {text!r}") from exc


def env_clock():
    """The shared simulation clock of ``$EVDISPATCH_CLOCK``, or None when it is unset.

    Raises
    ------
    ConfigError
        The variable's value is not ``START,EPOCH,SPEED`` (one line naming it).
    """
    from evdispatch.clock import CLOCK_ENV, clock_from_env
    from evdispatch.errors import ConfigError

    try:
        return clock_from_env()
    except ValueError as exc:
        raise ConfigError([f"${CLOCK_ENV}: {exc}"]) from None
