"""Consecutive HIL days (``evdispatch hil --days N``): the batteries' SoC carried over midnight.

Each local day is a lock-step day of :mod:`.lockstep` whose twin starts its batteries at the
SoC the day before ended with, and whose plan was made the evening before, as the daemon
makes it at ``dayahead.run_at``, from the SoC the controller then expects at midnight: the
SoC measured at ``run_at`` plus the energy the day's plan still schedules for each battery
until midnight. A day's uncontrolled case does not depend on the plan or on the batteries
(they stay idle), so it runs once per day and is judged against each variant's plan.

Several variants of ``dayahead.bess_soc_terminal`` run over the same days, each one its own
chain of days (in parallel worker processes). An EV connected at midnight is not carried
over: each day's chargers start empty, as its replayed sessions do.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import datetime as dt
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from evdispatch.controller.forecast.ev_data import day_type
from evdispatch.controller.hil.day import plan_of_day
from evdispatch.controller.hil.lockstep import run_case
from evdispatch.controller.hil.metrics import case_report
from evdispatch.controller.hil.realization import Realization, prepare
from evdispatch.controller.hil.trace import CaseTrace
from evdispatch.messages import PlanMessage

#: The terminal settings a week compares (``dayahead.bess_soc_terminal``).
TERMINALS = ("at_least_init", "free", "at_least_reference")

#: A battery within this SoC of its window's edge at midnight started the day empty / full.
EDGE_SOC = 0.01


def with_soc(cfg, soc: dict[str, float]):
    """``cfg`` with each named battery's ``soc_init`` set (the twin's start of the day)."""
    bess = [b.model_copy(update={"soc_init": float(soc[b.id])}) if b.id in soc else b
            for b in cfg.resources.bess]
    new = cfg.model_copy(update={"resources": cfg.resources.model_copy(update={"bess": bess})})
    new._path = cfg.path  # relative paths of the site stay relative to its file
    return new


def expected_midnight_soc(cfg, trace: CaseTrace, plan: PlanMessage) -> dict[str, float]:
    """The SoC each battery is expected to have at the end of ``plan``'s day, as known at
    ``dayahead.run_at``: measured then (or at the trace's end, if earlier), plus the plan's
    expected schedule from that instant to the day's end, clipped to the SoC window."""
    t = np.array([x.timestamp() for x in trace.t])
    run_at = dt.datetime.combine(plan.day, cfg.dayahead.run_at_time, tzinfo=cfg.tz)
    at_s = min(run_at.timestamp(), float(t[-1]))
    k = int(np.searchsorted(t, at_s + 1e-6)) - 1  # the last sample at or before
    slot_s = plan.t0.timestamp() + plan.dt_s * np.arange(len(plan.p_dp_kw))
    # share of each slot still ahead of the instant (the one it falls in counts partly)
    ahead = np.clip((slot_s + plan.dt_s - at_s) / plan.dt_s, 0.0, 1.0)
    out = {}
    for b in cfg.resources.bess:
        soc = float(trace.soc[b.id][max(k, 0)])
        p_kw = np.asarray(plan.p_bess_kw.get(b.id, np.zeros(len(ahead))), dtype=float)
        e_kwh = float(np.sum(p_kw * ahead) * plan.dt_s / 3600.0)
        out[b.id] = float(np.clip(soc + e_kwh / float(b.e_kwh), b.soc_min, b.soc_max))
    return out


def edge_of(cfg, soc: dict[str, float]) -> dict[str, str]:
    """``empty`` / ``full`` for each battery at its window's edge (others left out)."""
    out = {}
    for b in cfg.resources.bess:
        if soc[b.id] <= b.soc_min + EDGE_SOC:
            out[b.id] = "empty"
        elif soc[b.id] >= b.soc_max - EDGE_SOC:
            out[b.id] = "full"
    return out


@dataclasses.dataclass
class DayInputs:
    """What a week's day shares between its variants: realization and uncontrolled trace."""

    day: dt.date
    real: Realization
    no_control: CaseTrace


def _case(cfg, case, plan, real, t0, t1, db: Path, step_s) -> CaseTrace:
    for f in db.parent.glob(f"{db.name}*"):
        f.unlink()  # a store of an earlier run would hold its plans and set-points
    return asyncio.run(run_case(cfg, case, plan, real, t0, t1, db, step_s=step_s))


def day_window(cfg, day: dt.date, start: dt.time, hours: float) -> tuple[dt.datetime,
                                                                          dt.datetime]:
    """UTC start and end of ``hours`` from local ``start`` of ``day``."""
    t0 = dt.datetime.combine(day, start, tzinfo=cfg.tz).astimezone(dt.UTC)
    return t0, t0 + dt.timedelta(hours=hours)


def run_chain(config_path: Path, cfg, inputs: Sequence[DayInputs], out: Path, *,
              terminal: str | None, start: dt.time = dt.time(0, 0), hours: float = 24.0,
              step_s: float = 5.0, plan_fn: Callable = plan_of_day,
              progress=print) -> list[dict]:
    """One variant over consecutive days: each day planned from the expected midnight SoC,
    its twin started at the SoC the day before ended with. Returns one record per day."""
    true_soc = {b.id: float(b.soc_init) for b in cfg.resources.bess}
    expected = dict(true_soc)
    records = []
    for d in inputs:
        folder = out / d.day.isoformat()
        folder.mkdir(parents=True, exist_ok=True)
        plan = plan_fn(config_path, cfg, d.day, d.real.models_dir, folder / "plan",
                       soc_init=expected, bess_soc_terminal=terminal)
        t0, t1 = day_window(cfg, d.day, start, hours)
        done = _finished(folder, true_soc, expected)
        if done is not None:  # this day of an interrupted run, from the same start: read back
            rec, trace = done
            records.append(rec)
            true_soc = rec["soc_end"]
            expected = expected_midnight_soc(cfg, trace, plan)
            continue
        trace = _case(with_soc(cfg, true_soc), "bess_evcs", plan, d.real, t0, t1,
                      folder / "bess_evcs.db", step_s)
        ctl, unc = case_report(trace, plan), case_report(d.no_control, plan)
        end = {b: float(v[-1]) for b, v in trace.soc.items()}
        rec = {"day": d.day.isoformat(), "terminal": terminal or cfg.dayahead.formulation
               .bess_soc_terminal, "soc_start": true_soc, "soc_planned_from": expected,
               "soc_end": end, "start_edge": edge_of(cfg, true_soc),
               "mae_kw": ctl["mae_kw"], "mae_no_control_kw": unc["mae_kw"],
               "mae_ratio": (ctl["mae_kw"] / unc["mae_kw"]) if unc["mae_kw"] else None,
               "ev_long_enough": len(ctl["ev_long_enough_miss_pp"]),
               "ev_misses": sum(m > 5.0 for m in ctl["ev_long_enough_miss_pp"]),
               "ev_misses_no_control": sum(m > 5.0 for m in unc["ev_long_enough_miss_pp"]),
               "v_min_pu": ctl["v_min_pu"], "v_max_pu": ctl["v_max_pu"],
               "max_loading_pct": ctl["max_loading_pct"], "fallbacks": ctl["fallbacks"],
               "barrier_timeouts": ctl["barrier_timeouts"], "wall_s": ctl["wall_s"],
               "ev_replay": d.real.replayed}
        (folder / "day.json").write_text(json.dumps(rec, indent=1))
        (folder / "trace.json").write_text(json.dumps(trace.to_json()))
        progress(f"{rec['terminal']} {d.day}: MAE {ctl['mae_kw']:.2f} kW "
                 f"({100 * (rec['mae_ratio'] or 0):.1f} % of uncontrolled), SoC "
                 + ", ".join(f"{b} {true_soc[b]:.2f}->{end[b]:.2f}" for b in end))
        records.append(rec)
        true_soc = end
        expected = expected_midnight_soc(cfg, trace, plan)
    return records


def _finished(folder: Path, soc: dict, expected: dict) -> tuple[dict, CaseTrace] | None:
    """The record and trace of a day finished before from the same SoC, else None."""
    try:
        rec = json.loads((folder / "day.json").read_text())
        data = json.loads((folder / "trace.json").read_text())
    except (OSError, ValueError):
        return None
    same = all(abs(rec["soc_start"].get(b, -1.0) - v) < 1e-9 for b, v in soc.items()) and \
        all(abs(rec["soc_planned_from"].get(b, -1.0) - v) < 1e-9 for b, v in expected.items())
    if not same:
        return None
    trace = CaseTrace("bess_evcs")
    trace.take_json(data)
    return rec, trace


def _chain_worker(config_path, cfg, inputs, out, terminal, start, hours, step_s):
    """:func:`run_chain` in a worker process (module level: a spawned process imports it)."""
    import functools

    return run_chain(config_path, cfg, inputs, out, terminal=terminal, start=start,
                     hours=hours, step_s=step_s, progress=functools.partial(print, flush=True))


def summarize(cfg, records: list[dict]) -> dict:
    """The week's figures of one variant: median and worst daily MAE ratio, EV misses, the
    SoC at every midnight, the days a battery started empty or full."""
    ratios = [r["mae_ratio"] for r in records if r["mae_ratio"] is not None]
    return {"days": len(records),
            "mae_ratio_median": float(np.median(ratios)) if ratios else None,
            "mae_ratio_worst": float(max(ratios)) if ratios else None,
            "mae_ratio_week": (sum(r["mae_kw"] for r in records)
                               / sum(r["mae_no_control_kw"] for r in records)) if records else None,
            "ev_misses": sum(r["ev_misses"] for r in records),
            "ev_long_enough": sum(r["ev_long_enough"] for r in records),
            "ev_misses_no_control": sum(r["ev_misses_no_control"] for r in records),
            "soc_midnight": {b.id: [r["soc_start"][b.id] for r in records]
                             + ([records[-1]["soc_end"][b.id]] if records else [])
                             for b in cfg.resources.bess},
            "days_started_empty": sum("empty" in r["start_edge"].values() for r in records),
            "days_started_full": sum("full" in r["start_edge"].values() for r in records)}


def run_week(config_path: Path, cfg, first: dt.date, n_days: int, out: Path, data_dir: Path,
             *, terminals: Sequence[str | None] = (None,), start: dt.time = dt.time(0, 0),
             hours: float = 24.0, step_s: float = 5.0, workers: int | None = None,
             prepare_fn: Callable = prepare, plan_fn: Callable = plan_of_day,
             progress=print) -> dict:
    """``n_days`` consecutive local days from ``first``, one chain per terminal setting
    (None: the site's), into ``out``; writes and returns ``week.json``'s object.

    ``workers`` > 1 runs the chains in that many worker processes (one per chain, at most
    one per CPU by default); ``prepare_fn``/``plan_fn`` stand in for :func:`prepare` and
    :func:`plan_of_day` (tests)."""
    if n_days < 1:
        raise ValueError(f"n_days must be >= 1, got {n_days}")
    out.mkdir(parents=True, exist_ok=True)
    days = [first + dt.timedelta(days=k) for k in range(n_days)]
    inputs = []
    for day in days:
        shared = out / "days" / day.isoformat()
        shared.mkdir(parents=True, exist_ok=True)
        # days of one day type replay the same held-out EV day: one refit serves them all
        real = prepare_fn(cfg, day, out / "days" / f"ev-{day_type(day)}", data_dir, progress)
        t0, t1 = day_window(cfg, day, start, hours)
        cached = shared / "no_control.json"
        trace = CaseTrace("no_control")
        if cached.exists():  # the uncontrolled day depends on the realization only
            trace.take_json(json.loads(cached.read_text()))
        else:
            progress(f"{day}: no_control")
            trace = _case(cfg, "no_control", None, real, t0, t1, shared / "no_control.db",
                          step_s)
            cached.write_text(json.dumps(trace.to_json()))
        inputs.append(DayInputs(day, real, trace))
    names = [t or cfg.dayahead.formulation.bess_soc_terminal for t in terminals]
    if workers is None:
        workers = min(len(terminals), os.cpu_count() or 1)
    chains: dict[str, list[dict]] = {}
    if workers <= 1 or len(terminals) == 1:
        for name, term in zip(names, terminals, strict=True):
            chains[name] = run_chain(config_path, cfg, inputs, out / name, terminal=term,
                                     start=start, hours=hours, step_s=step_s, plan_fn=plan_fn,
                                     progress=progress)
    else:
        from evdispatch.controller.dayahead.lp.scenario import worker_context

        with concurrent.futures.ProcessPoolExecutor(min(workers, len(terminals)),
                                                    mp_context=worker_context(),
                                                    max_tasks_per_child=1) as pool:
            futs = {pool.submit(_chain_worker, config_path, cfg, inputs, out / name, term,
                                start, hours, step_s): name
                    for name, term in zip(names, terminals, strict=True)}
            for fut in concurrent.futures.as_completed(futs):
                chains[futs[fut]] = fut.result()
    week = {"site": cfg.site.id, "first_day": first.isoformat(), "days": n_days,
            "start_local": start.isoformat(), "hours": hours, "step_s": step_s,
            "variants": {n: {"days": chains[n], "week": summarize(cfg, chains[n])}
                         for n in names}}
    (out / "week.json").write_text(json.dumps(week, indent=1))
    (out / "week.md").write_text(week_markdown(week) + "\n")
    return week


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def week_markdown(week: dict) -> str:
    """The week's tables: per day and variant, then the week per variant."""
    lines = ["| variant | day | MAE kW (uncontrolled) | MAE ratio | EV misses > 5 pp "
             "(long stays) | SoC at start of day | started empty/full |",
             "|---|---|---|---|---|---|---|"]
    for name, v in week["variants"].items():
        for r in v["days"]:
            soc = ", ".join(f"{b} {s:.2f}" for b, s in r["soc_start"].items())
            edge = ", ".join(f"{b} {e}" for b, e in r["start_edge"].items()) or "-"
            lines.append(f"| {name} | {r['day']} | {r['mae_kw']:.2f} "
                         f"({r['mae_no_control_kw']:.1f}) | {_pct(r['mae_ratio'])} | "
                         f"{r['ev_misses']} of {r['ev_long_enough']} | {soc} | {edge} |")
    lines += ["", "| variant | median daily MAE ratio | worst day | week MAE ratio | EV misses "
              "(uncontrolled) | SoC at every midnight | days started empty / full |",
              "|---|---|---|---|---|---|---|"]
    for name, v in week["variants"].items():
        w = v["week"]
        soc = "; ".join(f"{b} " + " ".join(f"{s:.2f}" for s in vals)
                        for b, vals in w["soc_midnight"].items())
        lines.append(f"| {name} | {_pct(w['mae_ratio_median'])} | {_pct(w['mae_ratio_worst'])}"
                     f" | {_pct(w['mae_ratio_week'])} | {w['ev_misses']} of "
                     f"{w['ev_long_enough']} ({w['ev_misses_no_control']}) | {soc} | "
                     f"{w['days_started_empty']} / {w['days_started_full']} |")
    return "\n".join(lines)
