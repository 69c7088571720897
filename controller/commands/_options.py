"""Argument types shared by the commands (argparse ``type=`` callables, standard library only)."""

from __future__ import annotations

import argparse
import datetime as _dt
import re


def counts(text: str) -> tuple[int, int, int]:
    """``N_EVxN_LOADxN_PV`` (e.g. ``5x5x3``) as three integers."""
    m = re.fullmatch(r"\s*(\d+)\s*x\s*(\d+)\s*x\s*(\d+)\s*", text or "")
    if not m:
        raise argparse.ArgumentTypeError(f"expected N_EVxN_LOADxN_PV like 5x5x3, got {text!r}")
    return int(m.group(1)), int(m.group(2)), int(m.group(3))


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
