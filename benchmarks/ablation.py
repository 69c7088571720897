"""Ablation: which of our departures from the paper's formulation cost its Table IV figures.

Plans each day with the paper's formulation (``dayahead.profile: paper``), with our defaults
(``evdispatch``) and with each departure alone toggled from our defaults, in one run, on the
same scenarios per day (the forecast does not depend on the formulation), and reports the
paper's Table IV reductions of BESS + EVCS against no control (UEE-, UEE+, MAE, MPP), the EV
shortfall mean with control (and without, once per day), and how far each battery's SoC ends
from its start (the terminal constraint's business).

The scenarios are those of ``evdispatch plan --config config/ell.yaml --date D`` (the seed
derived from the date), so the ``evdispatch`` rows are the README's plan of that day.

Run: ``nice -n 5 python -m benchmarks.ablation [--days 2016-06-16,2016-06-26,...]
[--scenarios 5x5x3] [--variants paper,evdispatch,...] [--markdown docs/validation.md]``
(``--markdown`` replaces the ablation's sections of that file, the rest of it is kept).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import time

import numpy as np

#: Day 1 and Day 2 of the paper, a Tuesday and a Saturday of June 2016.
DAYS = ("2016-06-16", "2016-06-26", "2016-06-21", "2016-06-11")

#: The paper's Table IV, no control and BESS + EVCS: UEE- [kWh], UEE+ [kWh], MAE, MPP [kW].
#: Its text's reductions (Day 1 77 / 95 / 96 / 77 %, Day 2 75 / 90 / 92 / 71 %) are not the
#: table's own ratios (Day 1 74 / 92 / 95 / 71 %, Day 2 78 / 95 / 96 / 78 %: about the text's
#: figures with the days swapped); the table is compared here, through :func:`reductions`.
PAPER_TABLE_IV = {
    "2016-06-16": ({"uee_minus_kwh": -400, "uee_plus_kwh": 1748, "mae_kw": 230.7,
                    "mpp_kw": 287.2},
                   {"uee_minus_kwh": -103, "uee_plus_kwh": 143, "mae_kw": 12.6, "mpp_kw": 82}),
    "2016-06-26": ({"uee_minus_kwh": -407, "uee_plus_kwh": 1959, "mae_kw": 211.5,
                    "mpp_kw": 286.3},
                   {"uee_minus_kwh": -89, "uee_plus_kwh": 89, "mae_kw": 7.7, "mpp_kw": 63.4}),
}
#: The reductions the paper's text states for its two days [%]: UEE-, UEE+, MAE, MPP.
PAPER_TEXT = {"2016-06-16": (77, 95, 96, 77), "2016-06-26": (75, 90, 92, 71)}

#: The Table IV metrics, in the table's order.
KEYS = ("uee_minus_kwh", "uee_plus_kwh", "mae_kw", "mpp_kw")

#: Variant name -> (dayahead settings that differ from config/ell.yaml, what it is).
VARIANTS = {
    "paper": ({"profile": "paper"}, "the paper's equations as written (every setting below)"),
    "evdispatch": ({}, "our defaults (the shipped site)"),
    "free terminal SoC": ({"bess_soc_terminal": "free"},
                          "ours without the BESS terminal row SoC_T >= SoC_0"),
    "terminal SoC >= 0.5": ({"bess_soc_terminal": "at_least_reference",
                             "bess_soc_reference": 0.5},
                            "ours with the terminal row at a fixed 0.5, not the day's start "
                            "(the same as ours on a day that starts at 0.5)"),
    "SoC shortfall": ({"ev_shortfall_cost": "soc"},
                      "ours, EV shortfall priced 3600/dt per unit of SoC (no E)"),
    "shortfall / L_i": ({"ev_shortfall_per_plug": True},
                        "ours, EV shortfall divided by the station's plug count"),
    "EV terms / S": ({"ev_cost_over_scenarios": True},
                           "ours, EV terms divided by the scenario count S = |Omega|"),
    "uniform weights": ({"scenario_weights": "uniform"},
                        "ours, scenarios weighted equally (plain sums over Omega)"),
    "no BESS q cost": ({"bess_q_cost": False}, "ours without weights.bess_q"),
    "alpha_bess = 1": ({"weights": {"bess": 1.0}},
                       "ours with a BESS usage weight equal to alpha_disp (a sensitivity; "
                       "the paper gives no alpha values)"),
    "paper + our terminal": ({"profile": "paper", "bess_soc_terminal": "at_least_init"},
                             "the paper's, with our terminal row"),
    "paper + energy shortfall": ({"profile": "paper", "ev_shortfall_cost": "energy",
                                  "ev_shortfall_per_plug": False,
                                  "ev_cost_over_scenarios": False},
                                 "the paper's, with our EV shortfall scaling (kWh per slot)"),
}
#: The paper's formulation with larger EV weights: its EV terms as written are about
#: E L_i |Omega| times weaker than ours, so which alpha_evcs would give its figures? As
#: written, the EV terms' weight falls with the scenario count (1/|Omega|); without that
#: factor the same alpha means the same at any scenario count.
VARIANTS.update({
    f"paper with alpha_evcs = {a:g}": ({"profile": "paper", "weights": {"evcs": float(a)}},
                                       f"the paper's equations with weights.evcs = {a:g}")
    for a in (100, 1000, 3000, 10000, 30000)})
VARIANTS.update({
    f"paper without 1/S and alpha_evcs = {a:g}": (
        {"profile": "paper", "ev_cost_over_scenarios": False, "weights": {"evcs": float(a)}},
        f"the paper's equations without the EV terms' 1/S, weights.evcs = {a:g}")
    for a in (40, 120, 400)})
VARIANTS.update({
    f"paper without 1/S and alpha_evcs = {a:g} + our terminal": (
        {"profile": "paper", "ev_cost_over_scenarios": False, "weights": {"evcs": float(a)},
         "bess_soc_terminal": "at_least_init"},
        "the same with our terminal row SoC_T >= SoC_0")
    for a in (40, 120)})
DEFAULT_VARIANTS = ("paper", "evdispatch", "free terminal SoC", "SoC shortfall",
                    "shortfall / L_i", "EV terms / S", "uniform weights", "no BESS q cost",
                    "alpha_bess = 1")


def variant_config(cfg, settings: dict, soc_init: dict | None = None):
    """``cfg`` with its ``dayahead`` section updated by ``settings`` (``weights`` merged),
    validated again so that a bad variant fails as a config would; ``soc_init``: BESS id ->
    the SoC each battery starts the day at (the chained days of :func:`chain`)."""
    from evdispatch.controller.config import SiteConfig

    raw = cfg.model_dump(by_alias=True)
    for b in raw["resources"]["bess"]:
        if soc_init and b["id"] in soc_init:
            b["soc_init"] = float(soc_init[b["id"]])
    da = raw["dayahead"]
    for k, v in settings.items():
        if isinstance(v, dict):
            da[k] = {**da[k], **v}
        else:
            da[k] = v
    out = SiteConfig.model_validate(raw)
    out._path = cfg.path
    return out


def _shortfall_mean(tab) -> float:
    if tab.empty:
        return 0.0
    w = tab["weight"].to_numpy()
    return float((w * tab["shortfall_pp"].to_numpy()).sum() / w.sum())


def reductions(base: dict, new: dict) -> dict:
    """Reduction [%] of |UEE-|, |UEE+|, MAE, MPP of ``new`` against ``base`` (tracking
    metrics as :func:`~evdispatch.controller.dayahead.evaluate.tracking_metrics`)."""
    return {k: 100.0 * (1.0 - abs(new[k]) / abs(base[k])) if base[k] else float("nan")
            for k in KEYS}


def no_control(cfg, scen, net) -> dict:
    """The paper's no-control case on ``scen``: its metrics and EV shortfall mean [pp]."""
    from evdispatch.controller.dayahead.evaluate import (
        shortfall_table,
        tracking_metrics,
        uncontrolled_injections,
    )
    from evdispatch.controller.dayahead.plan import scenario_windows
    from evdispatch.physics import loadflow

    p_unc, _p_st, recs = uncontrolled_injections(cfg, net, scen, scenario_windows(cfg, scen))
    lf = loadflow.solve(net, p_unc, scen.q_kvar)
    p_disp = scen.weights @ lf.p_gcp_kw
    tab = shortfall_table(recs, scen.weights, scen.times, cfg.tz)
    return {"metrics": tracking_metrics(lf.p_gcp_kw, p_disp, scen.dt_s),
            "shortfall_mean_pp": _shortfall_mean(tab)}


def controlled(cfg, scen, net) -> dict:
    """The BESS + EVCS plan of ``cfg``'s formulation on ``scen``: metrics, EV shortfall mean
    [pp], each battery's end-of-day SoC minus its start [pp] (weighted mean, min), LOPF
    iterations, wall time."""
    from evdispatch.controller.dayahead.evaluate import shortfall_table, tracking_metrics
    from evdispatch.controller.dayahead.plan import make_plan

    t0 = time.perf_counter()
    plan = make_plan(cfg, scen, net=net)
    wall = time.perf_counter() - t0
    tab = shortfall_table(plan.ev, scen.weights, scen.times, cfg.tz)
    soc0 = {b.id: b.soc_init for b in cfg.resources.bess}
    ends = {b: 100.0 * (plan.soc_bess[b][:, -1] - soc0[b]) for b in plan.soc_bess}
    return {"metrics": tracking_metrics(plan.p_gcp_kw, plan.p_disp_kw, scen.dt_s),
            "shortfall_mean_pp": _shortfall_mean(tab),
            "soc_end_pp": {b: (float(scen.weights @ e), float(e.min())) for b, e in ends.items()},
            "objective": plan.stats.get("objective"), "lopf_iterations": len(plan.iterations),
            "wall_s": wall}


def run(days, spec, variants, say=print, site: str = "ell.yaml") -> list[dict]:
    """Every (day, variant): one record (see :func:`controlled`), with the day's no-control
    figures; a variant whose plan fails is recorded with its error and the run goes on.
    ``site``: a bundled site file (config/) or a path."""
    from evdispatch.controller.config import load_config
    from evdispatch.controller.dayahead.lp.scenario import start_worker_server
    from evdispatch.controller.forecast.scenarios import build_scenarios
    from evdispatch.paths import CONFIG_DIR
    from evdispatch.physics.network import build_network

    cfg = load_config(CONFIG_DIR / site if (CONFIG_DIR / site).exists() else site)
    net = build_network(cfg)
    start_worker_server()
    n_ev, n_load, n_pv = spec
    out = []
    for day in days:
        scen = build_scenarios(cfg, dt.date.fromisoformat(day), n_ev, n_load, n_pv)
        base = no_control(cfg, scen, net)
        say(f"{day}: {scen.n_scenarios} scenarios; no control MAE "
            f"{base['metrics']['mae_kw']:.1f} kW, EV shortfall {base['shortfall_mean_pp']:.2f} pp")
        for name in variants:
            rec = {"day": day, "variant": name, "site": cfg.path.name,
                   "scenarios": scen.n_scenarios,
                   "spec": list(spec), "no_control": base}
            try:
                rec.update(controlled(variant_config(cfg, VARIANTS[name][0]), scen, net))
                rec["reductions_pct"] = reductions(base["metrics"], rec["metrics"])
                r = rec["reductions_pct"]
                say(f"{day} {name:>24}: UEE- {r['uee_minus_kwh']:.0f} % UEE+ "
                    f"{r['uee_plus_kwh']:.0f} % MAE {r['mae_kw']:.0f} % MPP {r['mpp_kw']:.0f} "
                    f"%, EV shortfall {rec['shortfall_mean_pp']:.2f} pp, "
                    f"{rec['wall_s']:.0f} s")
            except Exception as exc:  # noqa: BLE001 - one failed variant is a figure too
                rec["error"] = f"{type(exc).__name__}: {exc}"
                say(f"{day} {name:>24}: failed ({rec['error']})")
            out.append(rec)
    return out


def chain(days, spec, variants, say=print, site: str = "ell.yaml") -> list[dict]:
    """Consecutive days planned one after the other per variant, each day starting from the
    SoC that the previous day's plan expects at midnight (the probability-weighted mean of its
    scenarios' end SoC), so that a day's figures include what the day before left it.

    A day-ahead chain, not the closed loop: the SoC carried over is the plan's expectation,
    never a realized one. One record per (variant, day) as :func:`run`'s, with ``soc_start``
    (BESS id -> SoC at the day's first midnight)."""
    from evdispatch.controller.config import load_config
    from evdispatch.controller.dayahead.lp.scenario import start_worker_server
    from evdispatch.controller.forecast.scenarios import build_scenarios
    from evdispatch.paths import CONFIG_DIR
    from evdispatch.physics.network import build_network

    cfg = load_config(CONFIG_DIR / site if (CONFIG_DIR / site).exists() else site)
    net = build_network(cfg)
    start_worker_server()
    scen_of, base_of = {}, {}
    for day in days:  # the forecast and the no-control case do not depend on the SoC
        scen_of[day] = build_scenarios(cfg, dt.date.fromisoformat(day), *spec)
        base_of[day] = no_control(cfg, scen_of[day], net)
    window = {b.id: (b.soc_min, b.soc_max) for b in cfg.resources.bess}
    out = []
    for name in variants:
        soc = {b.id: b.soc_init for b in cfg.resources.bess}
        for day in days:
            scen = scen_of[day]
            rec = {"day": day, "variant": name, "site": cfg.path.name,
                   "scenarios": scen.n_scenarios, "spec": list(spec),
                   "no_control": base_of[day], "soc_start": dict(soc)}
            try:
                rec.update(controlled(variant_config(cfg, VARIANTS[name][0], soc), scen, net))
            except Exception as exc:  # noqa: BLE001 - the chain stops, the record says why
                rec["error"] = f"{type(exc).__name__}: {exc}"
                say(f"{name} {day}: failed ({rec['error']}); the chain stops")
                out.append(rec)
                break
            rec["reductions_pct"] = reductions(base_of[day]["metrics"], rec["metrics"])
            # the expected end SoC [pp from the start] back to a fraction, in the SoC window
            soc = {b: float(np.clip(soc[b] + rec["soc_end_pp"][b][0] / 100.0, *window[b]))
                   for b in soc}
            r = rec["reductions_pct"]
            say(f"{name} {day}: start SoC "
                + " ".join(f"{b} {v:.2f}" for b, v in rec["soc_start"].items())
                + f"; UEE- {r['uee_minus_kwh']:.0f} % MAE {r['mae_kw']:.0f} % MPP "
                f"{r['mpp_kw']:.0f} %, EV shortfall {rec['shortfall_mean_pp']:.2f} pp")
            out.append(rec)
    return out


def chain_rows(records: list[dict]) -> list[list[str]]:
    """Per (variant, day) of a chain: the SoC it started from, the reductions, EV service."""
    rows = []
    for r in records:
        start = "; ".join(f"{b} {v:.2f}" for b, v in r["soc_start"].items())
        if "error" in r:
            rows.append([r["variant"], r["day"], start, "failed", "", "", "", r["error"][:80]])
            continue
        red = r["reductions_pct"]
        rows.append([r["variant"], r["day"], start, *(_pct(red[k]) for k in KEYS),
                     f"{r['shortfall_mean_pp']:.2f} / {r['no_control']['shortfall_mean_pp']:.2f}"])
    return rows


def table_iv(sites, days, spec, say=print) -> list[dict]:
    """The paper's three cases (no control, BESS, BESS + EVCS) of each (site, day), as
    ``evdispatch plan`` evaluates them: one record per case with its metrics and EV shortfall
    mean and max [pp]."""
    from evdispatch.controller.config import load_config
    from evdispatch.controller.dayahead.evaluate import evaluate
    from evdispatch.controller.dayahead.lp.scenario import start_worker_server
    from evdispatch.controller.dayahead.plan import make_plan
    from evdispatch.controller.forecast.scenarios import build_scenarios
    from evdispatch.paths import CONFIG_DIR
    from evdispatch.physics.network import build_network

    start_worker_server()
    out = []
    for site in sites:
        cfg = load_config(CONFIG_DIR / site if (CONFIG_DIR / site).exists() else site)
        net = build_network(cfg)
        for day in days:
            scen = build_scenarios(cfg, dt.date.fromisoformat(day), *spec)
            plan = make_plan(cfg, scen, net=net)
            ev = evaluate(cfg, scen, plan, net=net)
            for row in ev.table().to_dict("records"):
                out.append({"site": cfg.path.name, "day": day, "scenarios": scen.n_scenarios,
                            **row})
            red = ev.reductions_pct()
            say(f"{cfg.path.name} {day}: BESS + EVCS reductions UEE- {red['uee_minus_kwh']:.0f} "
                f"% UEE+ {red['uee_plus_kwh']:.0f} % MAE {red['mae_kw']:.0f} % MPP "
                f"{red['mpp_kw']:.0f} %")
    return out


CASE_NAMES = {"no_control": "no control", "bess": "BESS", "bess_evcs": "BESS + EVCS"}


def table_iv_rows(records: list[dict]) -> list[list[str]]:
    """Per (site, day): the three cases with the paper's figures beside ours (ours / paper),
    and the reduction of BESS + EVCS against no control."""
    rows = []
    paper_bess = {"2016-06-16": {"uee_minus_kwh": -537, "uee_plus_kwh": 959, "mae_kw": 169,
                                 "mpp_kw": 226},
                  "2016-06-26": {"uee_minus_kwh": -502, "uee_plus_kwh": 881, "mae_kw": 163,
                                 "mpp_kw": 210}}
    for site, day in dict.fromkeys((r["site"], r["day"]) for r in records):
        these = {r["case"]: r for r in records if (r["site"], r["day"]) == (site, day)}
        paper = None
        if day in PAPER_TABLE_IV:
            base, ctl = PAPER_TABLE_IV[day]
            paper = {"no_control": base, "bess": paper_bess[day], "bess_evcs": ctl}
        for case, r in these.items():
            cells = []
            for k in KEYS:
                ours = f"{r[k]:.0f}" if k.startswith("uee") else f"{r[k]:.1f}"
                cells.append(ours + (f" / {paper[case][k]:g}" if paper else ""))
            rows.append([site, day, CASE_NAMES[case], *cells,
                         f"{r['soc_shortfall_mean_pp']:.2f} / {r['soc_shortfall_max_pp']:.1f}"])
        red = reductions(these["no_control"], these["bess_evcs"])
        pred = reductions(*PAPER_TABLE_IV[day]) if paper else None
        rows.append([site, day, "reduction, BESS + EVCS",
                     *(_pct(red[k]) + (f" / {_pct(pred[k])}" if pred else "") for k in KEYS),
                     ""])
    return rows


def _pct(x: float) -> str:
    return "" if not np.isfinite(x) else f"{x:.0f} %"


def table_rows(records: list[dict]) -> list[list[str]]:
    """The per-day table: the paper's Table IV row where it has one, then every variant."""
    rows = []
    for day in dict.fromkeys(r["day"] for r in records):
        if day in PAPER_TABLE_IV:
            base, ctl = PAPER_TABLE_IV[day]
            red = reductions(base, ctl)
            rows.append([day, "**paper, Table IV**", *(_pct(red[k]) for k in KEYS),
                         "\"similar\" (Fig. 9)", f"{ctl['mae_kw']:.1f}", ""])
            rows.append([day, "paper, its text", *(f"{x} %" for x in PAPER_TEXT[day]), "", "",
                         ""])
        for r in (x for x in records if x["day"] == day):
            nc = r["no_control"]["shortfall_mean_pp"]
            if "error" in r:
                rows.append([day, r["variant"], "failed", "", "", "", r["error"][:80], "", ""])
                continue
            red = r["reductions_pct"]
            ends = "; ".join(f"{b} {m:+.1f} / {lo:+.1f}" for b, (m, lo) in r["soc_end_pp"].items())
            rows.append([day, r["variant"], *(_pct(red[k]) for k in KEYS),
                f"{r['shortfall_mean_pp']:.2f} / {nc:.2f}",
                f"{r['metrics']['mae_kw']:.1f}", ends])
    return rows


def mean_rows(records: list[dict], variants) -> list[list[str]]:
    """Per variant, the mean over the days of each reduction and of the EV shortfall."""
    rows = []
    for name in variants:
        rs = [r for r in records if r["variant"] == name and "error" not in r]
        n_fail = sum(1 for r in records if r["variant"] == name and "error" in r)
        if not rs:
            rows.append([name, "failed", "", "", "", "", str(n_fail)])
            continue
        mean = {k: float(np.mean([r["reductions_pct"][k] for r in rs])) for k in KEYS}
        short = float(np.mean([r["shortfall_mean_pp"] for r in rs]))
        base = float(np.mean([r["no_control"]["shortfall_mean_pp"] for r in rs]))
        rows.append([name, *(_pct(mean[k]) for k in mean), f"{short:.2f} / {base:.2f}",
                     f"{len(rs)}" + (f" ({n_fail} failed)" if n_fail else "")])
    return rows


def write_markdown(path: str, records: list[dict], args, variants) -> None:
    from benchmarks._markdown import write_table

    n = records[0]["scenarios"] if records else 0
    site = records[0].get("site", "ell.yaml") if records else "ell.yaml"
    key = "" if site == "ell.yaml" else "-" + site.removesuffix(".yaml")
    command = (f"nice -n 5 python -m benchmarks.ablation --config {site} "
               + (f"--section {args.section} " if args.section != "ablation" else "")
               + f"--days {','.join(args.days)} "
               f"--scenarios {args.scenarios} --variants '{','.join(variants)}'")
    legend = [f"`{name}`: {VARIANTS[name][1]} (`dayahead: {json.dumps(VARIANTS[name][0])}`)"
              for name in variants]
    label = "" if args.section == "ablation" else f" ({args.section})"
    write_table(path, f"Ablation on {site}{label}: the paper's formulation and each departure, "
                f"{n} scenarios",
                command,
                ["day", "formulation", "UEE- red.", "UEE+ red.", "MAE red.", "MPP red.",
                 "EV shortfall mean with / without control [pp]", "MAE with control [kW]",
                 "BESS SoC end - start, weighted mean / min [pp]"],
                table_rows(records),
                notes=["reductions of BESS + EVCS against no control on the plan's own "
                       "scenarios (the paper's Table IV); the same scenarios for every "
                       "formulation of a day", *legend],
                section=args.section + key, level=3)
    write_table(path, f"Ablation on {site}{label}: mean over the days", command,
                ["formulation", "UEE- red.", "UEE+ red.", "MAE red.", "MPP red.",
                 "EV shortfall mean with / without control [pp]", "days"],
                mean_rows(records, variants), section=args.section + "-mean" + key, level=3)


def _table_iv_main(args, spec) -> int:
    from benchmarks._markdown import write_table

    sites = [x.strip() for x in args.table_iv.split(",") if x.strip()]
    if args.from_json:
        with open(args.from_json) as f:
            records = json.load(f)
    else:
        records = table_iv(sites, args.days, spec, say=lambda m: print(m, flush=True))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1, default=float)
    if args.markdown:
        n = records[0]["scenarios"] if records else 0
        command = (f"nice -n 5 python -m benchmarks.ablation --table-iv {args.table_iv} "
                   f"--days {','.join(args.days)} --scenarios {args.scenarios}")
        write_table(args.markdown, f"Table IV on the default and the large ELL, {n} scenarios",
                    command, ["site", "day", "case", "UEE-", "UEE+", "MAE", "MPP",
                              "EV shortfall mean / max [pp]"],
                    table_iv_rows(records),
                    notes=["ours / paper; UEE in kWh, MAE and MPP in kW; our defaults "
                           "(`dayahead.profile: evdispatch`), evaluated as `evdispatch plan` "
                           "does"], section="table-iv-sites", level=3)
    return 0


def _chain_main(args, spec, variants) -> int:
    from benchmarks._markdown import write_table

    if args.from_json:
        with open(args.from_json) as f:
            records = json.load(f)
        variants = list(dict.fromkeys(r["variant"] for r in records))
        args.days = list(dict.fromkeys(r["day"] for r in records))
    else:
        records = chain(args.days, spec, variants, say=lambda m: print(m, flush=True),
                        site=args.config)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1, default=float)
    if args.markdown:
        n = records[0]["scenarios"] if records else 0
        command = (f"nice -n 5 python -m benchmarks.ablation --chain --config {args.config} "
                   f"--days {','.join(args.days)} --scenarios {args.scenarios} "
                   f"--variants '{','.join(variants)}'")
        write_table(args.markdown, f"Consecutive days, each from the SoC the day before left, "
                    f"{n} scenarios", command,
                    ["formulation", "day", "SoC at its first midnight", "UEE- red.", "UEE+ red.",
                     "MAE red.", "MPP red.", "EV shortfall mean with / without control [pp]"],
                    chain_rows(records), section="chain", level=3,
                    notes=["a day-ahead chain, not the closed loop: each day starts from the "
                           "probability-weighted mean of the previous plan's end SoC",
                           *mean_rows_notes(records, variants)])
    return 0


def mean_rows_notes(records: list[dict], variants) -> list[str]:
    """One line per variant: the mean reductions and EV shortfall over the chain's days."""
    out = []
    for row in mean_rows(records, variants):
        if row[1] == "failed":
            out.append(f"`{row[0]}`: failed")
            continue
        out.append(f"`{row[0]}`, mean over {row[6]} days: UEE- {row[1]}, UEE+ {row[2]}, MAE "
                   f"{row[3]}, MPP {row[4]}, EV shortfall {row[5]} pp")
    return out


def _spec_of(records: list[dict]) -> tuple:
    """The scenario counts recorded with a run (None, None, None for older records)."""
    spec = records[0].get("spec") if records else None
    return tuple(spec) if spec else (None, None, None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="ell.yaml",
                    help="site: a bundled file (ell.yaml, ell-large.yaml) or a path")
    ap.add_argument("--days", default=",".join(DAYS))
    ap.add_argument("--scenarios", default="5x5x3", help="N_EVxN_LOADxN_PV (default 5x5x3)")
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                    help=f"comma-separated, of: {', '.join(VARIANTS)}")
    ap.add_argument("--markdown", default=None, metavar="FILE",
                    help="replace the ablation's sections of FILE (e.g. docs/validation.md)")
    ap.add_argument("--section", default="ablation",
                    help="the key of --markdown's sections (KEY and KEY-mean, the site's name "
                         "appended unless it is ell.yaml), so that runs with other variants "
                         "keep their own tables")
    ap.add_argument("--json", default=None, metavar="FILE", help="write the records as JSON")
    ap.add_argument("--table-iv", default=None, metavar="SITES",
                    help="instead: the paper's three cases with our defaults on each of these "
                         "comma-separated sites (e.g. ell.yaml,ell-large.yaml) and --days")
    ap.add_argument("--chain", action="store_true",
                    help="instead: plan --days one after the other per variant, each from the "
                         "SoC the previous day's plan expects at midnight")
    ap.add_argument("--from-json", default=None, metavar="FILE",
                    help="no run: write --markdown from the records of an earlier --json")
    args = ap.parse_args(argv)
    args.days = [d.strip() for d in args.days.split(",") if d.strip()]
    try:
        for d in args.days:
            dt.date.fromisoformat(d)
        spec = tuple(int(x) for x in args.scenarios.split("x"))
        if len(spec) != 3 or min(spec) < 1:
            raise ValueError
    except ValueError:
        ap.error(f"--days must be YYYY-MM-DD and --scenarios like 5x5x3 (got {args.days}, "
                 f"{args.scenarios})")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        ap.error(f"--variants: unknown {', '.join(unknown) or '(none)'} (expected some of "
                 f"{', '.join(VARIANTS)})")
    if args.table_iv:
        return _table_iv_main(args, spec)
    if args.chain:
        return _chain_main(args, spec, variants)
    if args.from_json:
        with open(args.from_json) as f:
            records = json.load(f)
        args.days = list(dict.fromkeys(r["day"] for r in records))
        variants = list(dict.fromkeys(r["variant"] for r in records))
        n_ev, n_load, n_pv = _spec_of(records)
        args.scenarios = args.scenarios if n_ev is None else f"{n_ev}x{n_load}x{n_pv}"
    else:
        records = run(args.days, spec, variants, say=lambda m: print(m, flush=True),
                      site=args.config)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=1, default=float)
    if args.markdown:
        write_markdown(args.markdown, records, args, variants)
    return 0


if __name__ == "__main__":
    sys.exit(main())
