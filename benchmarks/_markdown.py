"""Benchmark tables for docs/: each script's ``--markdown FILE`` writes its own table, so the
figures in the documentation are the ones a run printed, never copied by hand."""

from __future__ import annotations

import datetime as dt
import os
import platform
from pathlib import Path


def write_table(path: str | Path, title: str, command: str, header: list[str],
                rows: list[list], notes: list[str] = (), append: bool = False,
                section: str | None = None, level: int = 2) -> Path:
    """Write one markdown section: title, how it was made, the table, notes (``append``:
    after the sections already in the file).

    ``section``: a key; the table replaces the block between ``<!-- section:KEY -->`` and
    ``<!-- /section:KEY -->`` of a document that other text shares (docs/validation.md), or
    is appended to it in such a block when absent, so a rerun never duplicates it.
    ``level``: the heading level of the title.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    lines = [
        f"{'#' * level} {title}",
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
    if section is not None:
        return _replace_section(path, section, text)
    if append and path.exists():
        text = path.read_text() + "\n" + text
    path.write_text(text)
    return path


def _replace_section(path: Path, key: str, text: str) -> Path:
    """Put ``text`` between the markers of ``key`` in the file at ``path`` (see
    :func:`write_table`)."""
    begin, end = f"<!-- section:{key} -->", f"<!-- /section:{key} -->"
    block = f"{begin}\n{text}{end}\n"
    old = path.read_text() if path.exists() else ""
    i, j = old.find(begin), old.find(end)
    if i >= 0 and j > i:
        rest = old[j + len(end):].lstrip("\n")
        new = old[:i] + block + ("\n" + rest if rest else "")
    else:
        new = old + ("\n" if old and not old.endswith("\n\n") else "") + block
    path.write_text(new)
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
