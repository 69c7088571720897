"""``evdispatch hil`` refuses bad arguments with one line and exit code 2 (no run starts)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from evdispatch.paths import CONFIG_DIR


def _refused(command: str, site: str, out_dir, extra: list[str], says: str) -> None:
    """``evdispatch COMMAND`` on a bundled site exits 2 with ``says`` and no traceback."""
    out = subprocess.run(
        [sys.executable, "-m", "evdispatch", command, "--config", str(CONFIG_DIR / site),
         "--date", "2016-06-16", "--out", str(out_dir), *extra],
        capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert says in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize(("extra", "says"), [
    (["--cases", "no_control,bogus"], "--cases"),
    (["--speed", "0"], "--speed"),
    (["--speed", "fast"], "--speed"),
    (["--speed", "60", "--startup-s", "0"], "--startup-s"),
    (["--hours", "0"], "--hours"),
    (["--workers", "0"], "--workers"),
    (["--days", "0"], "--days"),
    (["--ev-days", "0"], "--ev-days"),
    (["--days", "2", "--ev-days", "2"], "--days and --ev-days"),
    (["--days", "2", "--speed", "60"], "lock-step only"),
    (["--days", "2", "--terminal", "at_least_init,bogus"], "--terminal"),
    (["--terminal", "free"], "--terminal: only with --days"),
    (["--ev-days", "3", "--seed", "-1"], "--seed"),
    (["--ev-days", "3", "--cases", "no_control"], "--cases must include"),
])
def test_bad_arguments_exit_2(tmp_path, extra, says):
    _refused("hil", "ell-sim.yaml", tmp_path / "o", extra, says)
    assert not (tmp_path / "o").exists()


def test_faults_the_separate_processes_cannot_inject_are_refused_at_speed_n(tmp_path):
    """At ``--speed N`` only the kill of the daemon process is injected; a schedule with a
    device fault is refused with the fault's YAML path, before anything runs."""
    sched = tmp_path / "f.yaml"
    sched.write_text('faults:\n  - {kind: controller_kill, at: "10:00", duration_s: 60}\n'
                     '  - {kind: link_down, target: BESS1, at: "11:00", duration_s: 60}\n')
    _refused("hil", "ell-sim.yaml", tmp_path / "o", ["--speed", "10", "--faults", str(sched)],
             "faults[1].kind: link_down is injected in lock-step only")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("extra", "says"), [
    (["--soc-init", "BESS1=0.95"], "window"),
    (["--soc-init", "NOPE=0.5"], "ID=SOC"),
    (["--soc-init", "BESS1=half"], "not a number"),
])
def test_plan_refuses_a_bad_start_soc(tmp_path, extra, says):
    _refused("plan", "ell.yaml", tmp_path / "o", extra, says)


def test_plan_options_reach_the_planner_child():
    import datetime as dt
    from pathlib import Path

    from evdispatch.controller.dayahead.process import planner_argv

    argv = planner_argv(Path("s.yaml"), dt.date(2016, 6, 16), Path("o"),
                        soc_init={"BESS1": 0.25, "BESS2": 0.5}, bess_soc_terminal="free")
    assert argv[argv.index("--soc-init") + 1] == "BESS1=0.250000,BESS2=0.500000"
    assert argv[argv.index("--bess-soc-terminal") + 1] == "free"


def test_plan_overrides_give_the_start_soc_and_terminal_setting(ell_cfg):
    from evdispatch.controller.commands.plan import with_overrides

    new = with_overrides(ell_cfg, "BESS1=0.3", "free")
    assert {b.id: b.soc_init for b in new.resources.bess}["BESS1"] == 0.3
    assert new.dayahead.formulation.bess_soc_terminal == "free"
    assert new.path == ell_cfg.path
    assert with_overrides(ell_cfg, None, None) is ell_cfg


def test_a_whole_day_is_the_local_day_also_across_a_clock_change(ell_cfg):
    """Without ``--hours`` a run covers its local day to the next local midnight: 23 h on
    2016-03-27 and 25 h on 2016-10-30 in Zurich (a fixed 24 h ran an hour into the next
    day, whose plan the run does not make: 120 fallback cycles), 12 h from noon."""
    import datetime as dt

    from evdispatch.controller.hil.day import hours_left_of_day

    assert hours_left_of_day(ell_cfg.tz, dt.date(2016, 3, 27)) == 23.0
    assert hours_left_of_day(ell_cfg.tz, dt.date(2016, 10, 30)) == 25.0
    assert hours_left_of_day(ell_cfg.tz, dt.date(2016, 6, 16), dt.time(12, 0)) == 12.0
