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
