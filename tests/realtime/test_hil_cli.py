"""``evdispatch hil`` refuses bad arguments with one line and exit code 2 (no run starts)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from evdispatch.paths import CONFIG_DIR


@pytest.mark.parametrize(("extra", "says"), [
    (["--cases", "no_control,bogus"], "--cases"),
    (["--speed", "0"], "--speed"),
    (["--speed", "fast"], "--speed"),
    (["--speed", "60", "--startup-s", "0"], "--startup-s"),
    (["--hours", "0"], "--hours"),
    (["--workers", "0"], "--workers"),
])
def test_bad_arguments_exit_2(tmp_path, extra, says):
    out = subprocess.run(
        [sys.executable, "-m", "evdispatch", "hil", "--config", str(CONFIG_DIR / "ell-sim.yaml"),
         "--date", "2016-06-16", "--out", str(tmp_path / "o"), *extra],
        capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert says in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "o").exists()
