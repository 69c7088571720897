"""Leave-one-site-out evidence for the EV models chosen by each site's own data.

Sites: every EV history of the data folder that can honestly stand for a station of its
own: the DESL level-3 station, and the Caltech garage split by its four periods (each the
EVSE groups of a bundled campus station; the 2021 window, with a different fleet and
stays, as a 2-plug station), plus the shipped EVCS2 history (both 2019 windows).

Per site, the outer check of ``evdispatch validate-forecast`` (20 % of the days held out,
split seeds 0-4, KS at 5 %) of three models:

- ``own``: the model chosen by the site's training days alone (inner folds,
  :mod:`evdispatch.controller.forecast.ev_select`), as ``train`` and ``validate-forecast`` do;
- ``transfer``: one setting for every site, tuned without the held-out site: the candidate
  with the smallest sum, over the other sites that share no data with it, of its inner-fold
  criterion relative to that site's best (from each other site's whole history);
- ``fixed``: the former hand-chosen model (multivariate, default transforms, one-SE
  marginal orders, minimum joint orders, counts of the day-type group).

The procedure itself (candidates, folds, criterion) has no setting fitted to any site.
The tables go into docs/forecasting.md between section markers:

    python -m benchmarks.forecast_sites [--seeds 0,1,2,3,4] [--sites desl,...] [--workers 2]
        [--markdown docs/forecasting.md]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks._markdown import write_table
from evdispatch.controller.config import EvHistorySource
from evdispatch.controller.forecast import validate
from evdispatch.controller.forecast.ev import fit_ev_model
from evdispatch.controller.forecast.ev_select import FitChoice
from evdispatch.controller.forecast.ev_sources import read_history
from evdispatch.paths import data_dir as default_data_dir

ROOT = Path(__file__).resolve().parents[1]
ACN = "data:acn-caltech-sessions"


@dataclass(frozen=True)
class Site:
    """An EV history standing for one station: its source, its plugs, the data it uses."""

    name: str
    history: object
    plugs: int
    data: tuple[str, ...]
    note: str


def _acn(window: str) -> EvHistorySource:
    return EvHistorySource(format="acn", path=ACN, windows=[window])


SITES: tuple[Site, ...] = (
    Site("desl", "desl-level3", 2, ("desl",), "DESL level 3 (EVCS1, DC1/2)"),
    Site("caltech-2019-summer", _acn("2019-05-01_2019-08-31"), 4, ("acn-2019a",),
         "Caltech 2019-05..08, 4 plugs (AC01)"),
    Site("caltech-2019-autumn", _acn("2019-09-01_2019-12-31"), 4, ("acn-2019b",),
         "Caltech 2019-09..12, 4 plugs (AC02)"),
    Site("caltech-2020", _acn("2020-02-01_2020-05-31"), 4, ("acn-2020",),
         "Caltech 2020-02..05 (lockdown), 4 plugs (AC03)"),
    Site("caltech-2021", _acn("2021-05-01_2021-08-31"), 2, ("acn-2021",),
         "Caltech 2021-05..08, 2 plugs"),
    Site("caltech-2019", "acn-caltech", 2, ("acn-2019a", "acn-2019b"),
         "Caltech both 2019 windows, 2 plugs (EVCS2)"),
)
SHORT = {"arrival_h": "arr", "departure_h": "dep", "stay_h": "stay", "e_need_kwh": "energy",
         "sessions_per_day": "count"}


def _history(site: Site, data: Path):
    return read_history(site.history, data, site.plugs)


def _full_fit(site: Site, data: Path) -> dict:
    """The site's own choice on its whole history and every candidate's criterion."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        m = fit_ev_model(_history(site, data), site.name, seed=0)
    return {"choice": m.meta["choice"], "criteria": m.meta["choice_criteria"],
            "train_s": m.meta["train_s"]}


def _split(site: Site, data: Path, mode: str, fixed, seed: int, holdout: float):
    """Model and data-floor p-values of one outer split (as ``validate-forecast``)."""
    from threadpoolctl import threadpool_limits

    hist = _history(site, data)
    train_days, test_days = validate.split_days(hist.days, holdout, seed)
    train, test = hist.subset(train_days), hist.subset(test_days)
    kw = {} if fixed is None else {"fixed_choice": fixed[0], "fixed_counts": fixed[1]}
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):
        model = fit_ev_model(train, site.name, seed=0, **kw)
    p_model, p_floor = validate.ev_split_pvalues(model, train, test,
                                                 np.random.default_rng(seed))
    return {"p": p_model, "floor": p_floor, "choice": model.meta["choice"],
            "fit_s": time.perf_counter() - t0}


def _key(row: dict) -> tuple:
    return (row["variant"], tuple(sorted(row["transforms"].items())), row["marginal_se"],
            row["joint_se"])


def transfer_choice(site: Site, full: dict[str, dict]) -> tuple[FitChoice, str] | None:
    """The candidate best on the other sites that share no data with ``site``."""
    others = [s for s in SITES if s.name in full and s.name != site.name
              and not set(s.data) & set(site.data)]
    if not others:
        return None
    rel: dict[tuple, float] = {}
    crel: dict[str, float] = {}
    for s in others:
        rows = [r for r in full[s.name]["criteria"] if "variant" in r]
        best = min(r["criterion"] for r in rows)
        for r in rows:
            rel[_key(r)] = rel.get(_key(r), 0.0) + r["criterion"] / best
        crow = [r for r in full[s.name]["criteria"] if "counts" in r and "variant" not in r]
        cbest = min(r["criterion"] for r in crow)
        for r in crow:
            crel[r["counts"]] = crel.get(r["counts"], 0.0) + r["criterion"] / max(cbest, 1e-9)
    variant, trans, mse, jse = min(rel, key=lambda k: rel[k])
    return FitChoice(variant, trans, mse, jse), min(crel, key=lambda k: crel[k])


def _label(choice: dict) -> str:
    t = choice["transforms"]
    parts = [choice["variant"],
             f"stay {t.get('stay_h', 'log')}", f"arrival {t.get('arrival_h', 'identity')}",
             f"marg {'1se' if choice['marginal_se'] else 'min'}",
             f"joint {'1se' if choice['joint_se'] else 'min'}", f"counts {choice['counts']}"]
    return ", ".join(parts)


def _fixed_label(fixed) -> str:
    c, counts = fixed
    return _label({**c.to_dict(), "counts": counts})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--holdout", type=float, default=0.2)
    ap.add_argument("--sites", default=",".join(s.name for s in SITES))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--data", default=None)
    ap.add_argument("--markdown", metavar="FILE", help="write the tables into FILE's sections")
    ap.add_argument("--json", metavar="FILE", help="also write the raw results to FILE")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    data = Path(args.data) if args.data else default_data_dir()
    sites = [s for s in SITES if s.name in args.sites.split(",")]
    n = len(seeds)
    t0 = time.perf_counter()
    ctx = mp.get_context("forkserver")
    with cf.ProcessPoolExecutor(args.workers, mp_context=ctx) as ex:
        futs = {s.name: ex.submit(_full_fit, s, data) for s in sites}
        full = {k: f.result() for k, f in futs.items()}
        for k, v in full.items():
            print(f"[{time.perf_counter() - t0:.0f} s] {k}: {_label(v['choice'])}",
                  file=sys.stderr, flush=True)
        modes = {}
        for s in sites:
            modes[(s.name, "own")] = None
            modes[(s.name, "fixed")] = (FitChoice(), "group")
            tr = transfer_choice(s, full)
            if tr is not None:
                modes[(s.name, "transfer")] = tr
        jobs = {(name, mode, seed): ex.submit(_split, next(s for s in sites if s.name == name),
                                              data, mode, fixed, seed, args.holdout)
                for (name, mode), fixed in modes.items() for seed in seeds}
        res = {}
        for i, (k, f) in enumerate(jobs.items()):
            res[k] = f.result()
            print(f"[{time.perf_counter() - t0:.0f} s] {i + 1}/{len(jobs)} {k}",
                  file=sys.stderr, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"full": full, "splits": [[*k, v] for k, v in res.items()]}, indent=1,
            default=float))
    feats = list(validate.EV_CHECKED)

    def passed(name, mode, key="p"):
        return {f: sum(res[(name, mode, sd)][key][f] >= validate.ALPHA for sd in seeds)
                for f in feats}

    loso_rows, ks_rows, ok_all = [], [], True
    for s in sites:
        floor = passed(s.name, "own", "floor")
        own = passed(s.name, "own")
        ok = all(own[f] >= floor[f] - 1 for f in feats)
        ok_all &= ok

        def cell(p):
            return " ".join(f"{p[f]}" for f in feats)

        tr = modes.get((s.name, "transfer"))
        loso_rows.append([
            s.name, _label(full[s.name]["choice"]),
            _fixed_label(tr) if tr else "- (no disjoint site)",
            cell(floor), cell(own), cell(passed(s.name, "transfer")) if tr else "-",
            cell(passed(s.name, "fixed")), "yes" if ok else "**no**"])
        for f in feats:
            ks_rows.append([
                s.name, f, f"{own[f]}/{n}",
                " ".join(f"{res[(s.name, 'own', sd)]['p'][f]:.3f}" for sd in seeds),
                f"{floor[f]}/{n}",
                " ".join(f"{res[(s.name, 'own', sd)]['floor'][f]:.3f}" for sd in seeds)])
    fit_s = [r["fit_s"] for k, r in res.items() if k[1] == "own"]
    fixed_s = [r["fit_s"] for k, r in res.items() if k[1] == "fixed"]
    order = " ".join(SHORT[f] for f in feats)
    header = ["held-out site", "own choice (whole history)", "transfer choice (other sites)",
              f"data floor ({order})", "own", "transfer", "fixed", "own >= floor - 1"]
    notes = [
        f"Seeds passed of {n} per feature ({order}); outer split: {args.holdout:.0%} of the days "
        f"held out, seeds {args.seeds}, KS at 5 % (the check of `validate-forecast`).",
        "own: chosen on inner folds of each split's training days; transfer: the candidate "
        "best on the other sites sharing no data with the held-out one (the 2019 sites "
        "overlap caltech-2019), from their whole histories; fixed: the former hand-chosen model.",
        f"Fit time per split (median): own {np.median(fit_s):.1f} s, fixed "
        f"{np.median(fixed_s):.1f} s; whole run {time.perf_counter() - t0:.0f} s.",
    ] + [f"{s.name}: {s.note}." for s in sites]
    cmd = "python -m benchmarks.forecast_sites" + (
        f" --seeds {args.seeds}" if args.seeds != "0,1,2,3,4" else "")
    if args.markdown:
        write_table(args.markdown, "Leave-one-site-out: the choice by each site's own data",
                    cmd + f" --markdown {args.markdown}", header, loso_rows, notes,
                    section="forecast-sites-loso", level=3)
        write_table(args.markdown, "Held-out KS per site and feature (own choice)",
                    cmd + f" --markdown {args.markdown}",
                    ["site", "feature", "passed", "KS p per seed", "data floor passed",
                     "data floor p per seed"], ks_rows, [], section="forecast-sites-ks",
                    level=3)
    print(" | ".join(header))
    for r in loso_rows:
        print(" | ".join(str(c) for c in r))
    print()
    for r in ks_rows:
        print(" | ".join(str(c) for c in r))
    for note in notes:
        print("-", note)
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
