"""The README's Quick start is a contract: two command lines, the second of which CI runs."""

from __future__ import annotations

import re

from evdispatch.paths import REPO_ROOT


def quick_start_lines() -> list[str]:
    text = (REPO_ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1]
    block = re.search(r"```(?:bash|sh)?\n(.*?)```", section, re.S)
    assert block, "README: no fenced block under '## Quick start'"
    return [ln for ln in block.group(1).splitlines() if ln.strip()]


def test_quick_start_has_exactly_two_commands():
    lines = quick_start_lines()
    assert len(lines) == 2, lines


def test_ci_runs_the_readme_test_command():
    ci = (REPO_ROOT / ".ci" / "run").read_text()
    assert quick_start_lines()[1] in ci.splitlines()


def test_readme_commands_use_shipped_config():
    first = quick_start_lines()[0]
    config = re.search(r"--config (\S+)", first).group(1)
    assert (REPO_ROOT / config).exists()
