"""Benchmark tables for docs/: each script's ``--markdown FILE`` writes its own table, so the
figures in the documentation are the ones a run printed, never copied by hand."""

from __future__ import annotations

import datetime as dt
import os
import platform
from pathlib import Path


def write_table(path: str | Path, title: str, command: str, header: list[str],
                rows: list[list], notes: list[str] = (), append: bool = False) -> Path:
    """Write one markdown section: title, how it was made, the table, notes (``append``:
    after the sections already in the file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    lines = [
        f"## {title}",
        "",
        f"Written by `{command}` on {dt.date.today().isoformat()} "
        f"({os.cpu_count()} cores{_cpu_model()}, {platform.python_implementation()} "
        f"{platform.python_version()}, load average {load:.1f} at the end of the run).",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    text = "\n".join(lines) + "\n"
    if append and path.exists():
        text = path.read_text() + "\n" + text
    path.write_text(text)
    return path


def _cpu_model() -> str:
    """", <CPU model>" from /proc/cpuinfo (Linux), or "" (machines of one kind can differ
    by a factor of two in speed, so a table says which CPU it was measured on)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return ", " + line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""
