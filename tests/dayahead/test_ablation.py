"""The ablation script's pieces (benchmarks/ablation.py): its variants are valid configs that
differ from the shipped site only as named, its reductions are Table IV's ratios, its tables
say which runs failed, and its sections replace their earlier run in a shared document."""

from __future__ import annotations

import pytest

from benchmarks import ablation
from benchmarks._markdown import write_table
from evdispatch.controller.config import load_config
from evdispatch.paths import CONFIG_DIR

ELL = CONFIG_DIR / "ell.yaml"


def test_variants_change_only_what_they_name():
    cfg = load_config(ELL)
    same = ablation.variant_config(cfg, ablation.VARIANTS["evdispatch"][0])
    assert same.dayahead == cfg.dayahead and same.resources == cfg.resources
    paper = ablation.variant_config(cfg, ablation.VARIANTS["paper"][0]).dayahead
    assert paper.formulation.bess_soc_terminal == "free"
    assert paper.formulation.ev_shortfall_cost == "soc"
    assert paper.weights == cfg.dayahead.weights  # the paper gives no alpha values
    heavy = ablation.variant_config(cfg, ablation.VARIANTS["alpha_bess = 1"][0]).dayahead
    assert heavy.weights.bess == 1.0
    assert heavy.weights.bess_q == cfg.dayahead.weights.bess_q == 0.001
    assert heavy.formulation == cfg.dayahead.formulation
    alone = ablation.variant_config(cfg, ablation.VARIANTS["uniform weights"][0]).dayahead
    diff = {k for k, v in alone.formulation.model_dump().items()
            if v != cfg.dayahead.formulation.model_dump()[k]}
    assert diff == {"scenario_weights"}
    with pytest.raises(Exception, match="bess_soc_terminal"):
        ablation.variant_config(cfg, {"bess_soc_terminal": "maybe"})


def test_reductions_of_the_papers_own_table():
    """Table IV's Day 1 ratios: 1 - 103/400, 1 - 143/1748, 1 - 12.6/230.7, 1 - 82/287.2."""
    base, ctl = ablation.PAPER_TABLE_IV["2016-06-16"]
    red = ablation.reductions(base, ctl)
    assert red == pytest.approx({"uee_minus_kwh": 74.25, "uee_plus_kwh": 91.819,
                                 "mae_kw": 94.538, "mpp_kw": 71.448}, abs=1e-3)
    # Day 2's own ratios are about what the text says of Day 1 (77 / 95 / 96 / 77)
    red2 = ablation.reductions(*ablation.PAPER_TABLE_IV["2016-06-26"])
    assert [round(red2[k]) for k in ablation.KEYS] == [78, 95, 96, 78]


def _record(day, variant, mae_kw, short, error=None):
    base = {"metrics": {"uee_minus_kwh": -100.0, "uee_plus_kwh": 200.0, "mae_kw": 100.0,
                        "mpp_kw": 200.0}, "shortfall_mean_pp": 1.0}
    rec = {"day": day, "variant": variant, "scenarios": 4, "spec": [2, 2, 1],
           "no_control": base}
    if error:
        rec["error"] = error
        return rec
    m = {"uee_minus_kwh": -50.0, "uee_plus_kwh": 20.0, "mae_kw": mae_kw, "mpp_kw": 150.0}
    rec.update(metrics=m, shortfall_mean_pp=short, reductions_pct=ablation.reductions(
        base["metrics"], m), soc_end_pp={"BESS1": (-1.0, -40.0)})
    return rec


def test_tables_show_the_paper_failures_and_means(tmp_path):
    recs = [_record("2016-06-16", "evdispatch", 40.0, 3.0),
            _record("2016-06-21", "evdispatch", 20.0, 5.0),
            _record("2016-06-16", "paper", 0.0, 30.0),
            _record("2016-06-21", "paper", 0.0, 0.0, error="SolverError: infeasible")]
    rows = ablation.table_rows(recs)
    assert rows[0][:6] == ["2016-06-16", "**paper, Table IV**", "74 %", "92 %", "95 %", "71 %"]
    assert rows[1][:6] == ["2016-06-16", "paper, its text", "77 %", "95 %", "96 %", "77 %"]
    ours = [r for r in rows if r[1] == "evdispatch"]
    assert ours[0][2:8] == ["50 %", "90 %", "60 %", "25 %", "3.00 / 1.00", "40.0"]
    assert ours[0][8] == "BESS1 -1.0 / -40.0"
    assert any(r[1] == "paper" and r[2] == "failed" and "infeasible" in r[6] for r in rows)
    mean = {r[0]: r for r in ablation.mean_rows(recs, ["evdispatch", "paper"])}
    assert mean["evdispatch"][3] == "70 %"  # MAE: 60 % and 80 %
    assert mean["evdispatch"][5] == "4.00 / 1.00"
    assert mean["paper"][6] == "1 (1 failed)"


def test_section_replaces_its_earlier_run_and_keeps_the_rest(tmp_path):
    doc = tmp_path / "validation.md"
    doc.write_text("# Validation\n\nBefore.\n")
    write_table(doc, "T", "cmd", ["a"], [["1"]], section="ablation", level=3)
    doc.write_text(doc.read_text() + "\nAfter.\n")
    write_table(doc, "T", "cmd", ["a"], [["2"]], section="ablation", level=3)
    text = doc.read_text()
    assert text.count("<!-- section:ablation -->") == 1
    assert "| 2 |" in text and "| 1 |" not in text
    assert text.startswith("# Validation\n\nBefore.\n") and text.rstrip().endswith("After.")
    assert "### T" in text


def test_large_site_differs_only_in_the_level3_station():
    """config/ell-large.yaml is ELL with EVCS1 at its two CCS plugs' sum (the paper's
    Table I), so its uncontrolled GCP power can reach the paper's 287 kW."""
    ell, large = load_config(ELL), load_config(CONFIG_DIR / "ell-large.yaml")
    assert large.grid == ell.grid and large.dayahead == ell.dayahead
    assert large.resources.bess == ell.resources.bess
    assert large.resources.loads == ell.resources.loads and large.resources.pv == ell.resources.pv
    e1, l1 = ell.resources.evcs[0], large.resources.evcs[0]
    assert (e1.p_max_kw, l1.p_max_kw) == (172.5, 300.0)
    assert l1.p_max_kw == sum(p.p_max_kw for p in l1.plugs)
    assert l1.model_copy(update={"p_max_kw": e1.p_max_kw}) == e1
    assert large.resources.evcs[1] == ell.resources.evcs[1]


def test_table_iv_rows_put_the_paper_beside_ours():
    def case(name, scale):
        return {"site": "ell.yaml", "day": "2016-06-16", "scenarios": 4, "case": name,
                "uee_minus_kwh": -400.0 * scale, "uee_plus_kwh": 1000.0 * scale,
                "mae_kw": 200.0 * scale, "mpp_kw": 250.0 * scale,
                "soc_shortfall_mean_pp": 1.5, "soc_shortfall_max_pp": 40.0}

    rows = ablation.table_iv_rows([case("no_control", 1.0), case("bess", 0.8),
                                   case("bess_evcs", 0.25)])
    assert rows[0][:7] == ["ell.yaml", "2016-06-16", "no control", "-400 / -400",
                           "1000 / 1748", "200.0 / 230.7", "250.0 / 287.2"]
    assert rows[1][3] == "-320 / -537"
    assert rows[3][2:7] == ["reduction, BESS + EVCS", "75 % / 74 %", "75 % / 92 %",
                            "75 % / 95 %", "75 % / 71 %"]


def test_chained_day_starts_from_the_given_soc():
    cfg = load_config(ELL)
    day2 = ablation.variant_config(cfg, {}, soc_init={"BESS1": 0.73})
    soc = {b.id: b.soc_init for b in day2.resources.bess}
    assert soc == {"BESS1": 0.73, "BESS2": 0.5}
    assert day2.dayahead == cfg.dayahead and day2.grid == cfg.grid
    rec = _record("2016-06-14", "evdispatch", 40.0, 3.0)
    rec["soc_start"] = soc
    failed = dict(_record("2016-06-15", "evdispatch", 0, 0, error="SolverError: x"),
                  soc_start=soc)
    rows = ablation.chain_rows([rec, failed])
    assert rows[0][:4] == ["evdispatch", "2016-06-14", "BESS1 0.73; BESS2 0.50", "50 %"]
    assert rows[1][3] == "failed" and "SolverError" in rows[1][7]
