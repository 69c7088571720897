"""``evdispatch plan`` as a user meets it: bad inputs, the atomic output folder, run.json."""

from __future__ import annotations

import json

import pytest

from evdispatch.controller.cli import main
from evdispatch.controller.commands import plan as plan_cmd
from evdispatch.paths import CONFIG_DIR

ELL = CONFIG_DIR / "ell.yaml"


def _plan(*extra, date="2016-06-16"):
    return main(["plan", "--config", str(ELL), "--date", date, "--quiet", *extra])


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("counts", ["0x0x0", "1x0x1", "0x5x3", "-1x5x3", "5x-1x3", "0",
                                    "2.5x5x3", "5x5", "5x5x3x1", "fivex5x3", ""])
def test_scenario_counts_that_are_not_three_whole_numbers_from_one_are_refused(
        counts, tmp_path, capsys):
    """One line naming the option, the value and the expectation (no argparse usage block,
    no "expected one argument" for a value that starts with a minus), exit 2."""
    assert _plan("--scenarios", counts, "--out", str(tmp_path / "o")) == 2
    _one_line_error(capsys, "--scenarios", repr(counts), "N_EVxN_LOADxN_PV", "at least 1")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("counts", ["-1x5x3", "0", "5x5"])
def test_forecast_refuses_the_same_scenario_counts(counts, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["forecast", "--config", str(ELL), "--date", "2016-06-16", "--out", str(out),
                 "--scenarios", counts]) == 2
    _one_line_error(capsys, "--scenarios", repr(counts), "N_EVxN_LOADxN_PV", "at least 1")
    assert not out.exists()


def test_negative_seed_is_refused(tmp_path, capsys):
    assert _plan("--seed", "-5", "--out", str(tmp_path / "o")) == 2
    _one_line_error(capsys, "--seed", "-5")


def test_pv_csv_with_text_where_a_number_belongs(tmp_path, capsys):
    bad = tmp_path / "pv.csv"
    bad.write_text("time,ghi_q50\n2016-06-16T00:00Z,abc\n2016-06-16T01:00Z,3\n")
    assert _plan("--pv-csv", str(bad), "--out", str(tmp_path / "o")) == 2
    _one_line_error(capsys, "--pv-csv", "abc")


def test_out_below_a_regular_file(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    assert _plan("--out", str(f / "x")) == 2
    _one_line_error(capsys, "--out", "is a file")
    assert _plan("--out", str(f)) == 2
    _one_line_error(capsys, "--out", "not a folder")


def test_out_where_nothing_can_be_written(capsys):
    assert _plan("--out", "/proc/x") == 2
    _one_line_error(capsys, "--out /proc/x", "cannot write")


def test_out_holding_other_files_is_not_replaced(tmp_path, capsys):
    out = tmp_path / "home"
    out.mkdir()
    (out / "thesis.tex").write_text("mine")
    assert _plan("--out", str(out)) == 2
    _one_line_error(capsys, "--out", "thesis.tex")
    assert (out / "thesis.tex").read_text() == "mine"


def test_missing_models_folder(tmp_path, capsys):
    assert _plan("--models", str(tmp_path / "none"), "--out", str(tmp_path / "o")) == 2
    _one_line_error(capsys, "--models", "not a folder")


@pytest.mark.parametrize("stage", ["forecast", "plan"])
def test_a_failed_or_interrupted_run_leaves_the_previous_output(tmp_path, monkeypatch, stage):
    """A Ctrl-C (or any error) after the work started leaves --out exactly as it was, and no
    temporary folder beside it."""
    out = tmp_path / "plan"
    out.mkdir()
    before = {"plan.csv": "previous plan\n", "run.json": '{"complete": true}'}
    for k, v in before.items():
        (out / k).write_text(v)

    def interrupt(*_a, **_k):
        raise KeyboardInterrupt

    if stage == "forecast":
        monkeypatch.setattr("evdispatch.controller.forecast.scenarios.build_scenarios", interrupt)
    else:
        monkeypatch.setattr("evdispatch.controller.dayahead.plan.make_plan", interrupt)
    with pytest.raises(KeyboardInterrupt):
        plan_cmd.run(plan_cmd_args(out))
    assert {p.name: p.read_text() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan"]


def plan_cmd_args(out, **kw):
    import argparse

    from evdispatch.controller.commands._options import date

    base = dict(config=str(ELL), date=date("2016-06-16"), out=str(out), scenarios=(1, 1, 1),
                models=None, data=None, pv_csv=None, seed=None, method="monolithic",
                no_evaluate=True, no_figures=True, quiet=True, soc_init=None,
                bess_soc_terminal=None)
    return argparse.Namespace(**{**base, **kw})


def test_a_complete_run_replaces_the_whole_folder_and_records_itself(tmp_path, capsys):
    """A second run into the same folder leaves none of the first run's files (here the
    evaluation and figures of a run with them, replaced by one without), and run.json
    records what is needed to reproduce it, with stage times that add up to the total."""
    out = tmp_path / "plan"
    out.mkdir()
    for name in ("evaluation.csv", "ev_service.csv", "gcp.png", "run.json"):
        (out / name).write_text("old")
    assert _plan("--scenarios", "1x1x1", "--out", str(out), "--method", "monolithic",
                 "--no-evaluate", "--no-figures") == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["baseline.csv", "iterations.csv", "plan.csv", "run.json", "scenarios.csv", "summary.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan"]
    info = json.loads((out / "run.json").read_text())
    assert info["complete"] is True
    assert info["seed"] == 736131 and info["seed_source"] == "date ordinal"  # 2016-06-16
    assert info["time_zone"] == "Europe/Zurich" and info["version"]
    assert info["inputs"]["scenarios"] == "1x1x1" and info["inputs"]["method"] == "monolithic"
    # the formulation it was planned with: the shipped site's, our defaults
    assert info["formulation"]["profile"] == "evdispatch"
    assert info["formulation"]["bess_soc_terminal"] == "at_least_init"
    wall = dict(info["wall_s"])
    total = wall.pop("total")
    assert set(wall) == {"inputs", "forecast", "plan", "tables"}
    assert sum(wall.values()) == pytest.approx(total, abs=0.01)
    assert sum(info["plan_wall_s"].values()) == pytest.approx(wall["plan"], abs=0.01)
    assert "summer" not in info["based_on"] and "'mon-thu'" in info["based_on"]
    assert "dispatch plan 2016-06-16" in capsys.readouterr().out


def test_a_date_outside_the_models_days_says_what_the_plan_is_based_on():
    from evdispatch.controller.config import load_config

    cfg = load_config(ELL)
    from evdispatch.controller.commands._options import date

    text, outside = plan_cmd.basis(cfg, date("2030-06-16"), cfg.models_dir, None)
    assert outside and "'sun'" in text and "2016-06-01..2016-06-30" in text
    text, outside = plan_cmd.basis(cfg, date("2016-06-16"), cfg.models_dir, None)
    assert not outside and "'mon-thu'" in text


def test_help_states_defaults_and_exit_codes(capsys):
    with pytest.raises(SystemExit):
        main(["plan", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for s in ("exit codes:", "130 interrupted", "default: out/plan-<date>",
              "default: models/ beside the site YAML", "--data", "ghi_qXX",
              "default: derived from the date"):
        assert s in text, s
