"""``evdispatch plan --config FILE --date D [--out DIR] [--scenarios 5x5x3]``: the day-ahead plan.

Forecasts the scenarios of the local day from the fitted models (``config/models``), solves
the grid-aware scenario LP with LOPF iterations, evaluates the paper's three cases and writes
to ``DIR`` (default ``out/plan-<date>``):

- ``plan.csv``: slot, start_utc, start_local, p_disp_kw (the dispatch plan, > 0 = import)
- ``scenarios.csv``: per (scenario, slot) the weight, GCP p/q by the true load flow, each
  BESS p/q/SoC, each EVCS p, the extreme bus voltages and the largest branch loading
- ``evaluation.csv``: case, uee_plus_kwh, uee_minus_kwh, mae_kw, mpp_kw,
  soc_shortfall_mean_pp, soc_shortfall_max_pp (rows no_control, bess, bess_evcs)
- ``ev_service.csv``: SoC shortfall per case and 6-h departure period
- ``iterations.csv``: the LOPF iterations (objective, voltage and GCP-power mismatch)
- ``baseline.csv``: slot, bus, p_kw, q_kvar: the scenarios' weighted median of the
  uncontrollable injection per bus (the baseline of the real-time forecast)
- ``run.json``: ``"complete": true``, version and git commit, the inputs, the effective
  seed, the time zone, what the forecast is based on, stage wall times that add up to the
  total, the LP statistics with a labeled solver history, the LOPF iterations
- ``summary.txt``: the summary printed at the end
- ``gcp.png``, ``bess.png``, ``uee.png``, ``ev.png``: the paper's Figs. 6-9

In ``ev_service.csv`` the ``sessions`` column counts (session, scenario) pairs: an EV scenario
is shared by the load and PV scenarios it is combined with, so each of its sessions is counted
once per combination (their weights add up to the session's probability).

Everything is written into a temporary folder beside ``DIR`` and moved into place when
complete, so ``DIR`` holds one whole run or the previous one.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from evdispatch.controller.commands._options import date, scenario_counts, take_dash_values
from evdispatch.errors import DataError, SolverError

#: ``--method`` values (as :data:`evdispatch.controller.dayahead.lp.METHODS`, which needs numpy)
METHODS = ("auto", "monolithic", "interior")


EXIT_CODES = ("exit codes: 0 plan written; 1 no plan (LP infeasible, solver or load flow "
              "failed); 2 bad input (options, files, output folder); 130 interrupted")

#: Files of a plan folder (an existing --out holding anything else is not replaced).
OUTPUT_FILES = ("plan.csv", "scenarios.csv", "iterations.csv", "baseline.csv", "evaluation.csv",
                "ev_service.csv", "run.json", "summary.txt", "gcp.png", "bess.png", "uee.png",
                "ev.png")


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "plan",
        help="compute the day-ahead dispatch plan of a local day (CSV, PNG, evaluation)",
        description="Forecast the scenarios of a local day, solve the grid-aware scenario LP "
        "(LOPF iterations with the true load flow), evaluate no control / BESS / BESS+EVCS "
        "as in the paper's Table IV, and write the plan, scenarios, evaluation and figures. "
        "The output folder is written whole or not at all: a failed or interrupted run "
        "leaves the previous one in place.",
        epilog=EXIT_CODES,
    )
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument("--date", required=True, type=date, help="local day YYYY-MM-DD")
    parser.add_argument("--out", default=None,
                        help="output folder (default: out/plan-<date>); replaced as a whole "
                        "when it holds a previous plan")
    parser.add_argument("--scenarios", default=None, metavar="N_EVxN_LOADxN_PV",
                        help="scenario counts, three whole numbers >= 1, e.g. 5x5x3 (default: "
                        "the config's dayahead.scenarios)")
    parser.add_argument("--models", default=None, metavar="DIR",
                        help="fitted models folder (default: models/ beside the site YAML)")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="data folder, recorded in run.json (default: $EVDISPATCH_DATA or "
                        "../shared/data); the plan itself needs only the models")
    parser.add_argument("--pv-csv", default=None, metavar="CSV",
                        help="provider PV forecast instead of the built-in analog ensemble: "
                        "columns time (ISO 8601, UTC unless an offset is given), ghi_qXX "
                        "[W/m^2] and optionally temp_air_qXX [degC] for quantile levels XX "
                        "in percent, e.g. ghi_q05,ghi_q50,ghi_q95 (default: analog ensemble)")
    parser.add_argument("--seed", type=int, default=None,
                        help="random seed, >= 0 (default: derived from the date, recorded in "
                        "run.json)")
    parser.add_argument("--method", choices=METHODS, default="auto",
                        help="LP method: monolithic (HiGHS simplex on the whole LP), interior "
                        "(interior point with an exact per-scenario certificate) or auto "
                        "(monolithic below 4 scenarios; default)")
    parser.add_argument("--soc-init", default=None, metavar="ID=SOC[,ID=SOC]",
                        help="each named battery's SoC (0..1, within its SoC window) at the "
                        "start of the day instead of its resources.bess[].soc_init: the SoC "
                        "the controller expects at midnight (the HIL's consecutive days)")
    parser.add_argument("--bess-soc-terminal", default=None,
                        choices=("at_least_init", "at_least_reference", "free"),
                        help="override dayahead.bess_soc_terminal for this plan")
    parser.add_argument("--no-evaluate", action="store_true",
                        help="skip the no-control and BESS-only cases (plan only)")
    parser.add_argument("--no-figures", action="store_true", help="do not write PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no progress messages")
    parser.set_defaults(func=run)
    take_dash_values(parser)
    return parser


class _Progress:
    """Stage messages with elapsed time on stderr."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:7.1f} s] {msg}", file=sys.stderr, flush=True)


class _Stages:
    """Contiguous stage times: each :meth:`lap` closes the stage running since the last one,
    so the stages add up to the total wall time."""

    def __init__(self):
        self.t0 = self.t = time.perf_counter()
        self.s = {}

    def lap(self, name: str) -> float:
        now = time.perf_counter()
        self.s[name] = self.s.get(name, 0.0) + now - self.t
        self.t = now
        return self.s[name]

    @property
    def total_s(self) -> float:
        return self.t - self.t0


def check_inputs(args):
    """Every option and file checked before any work: (config, output folder, PV source).

    Raises ConfigError or DataError (exit 2) naming the option, the value and what is
    expected.
    """
    from evdispatch.controller.config import load_config

    if args.scenarios is not None:
        args.scenarios = scenario_counts(args.scenarios)
    if args.seed is not None and args.seed < 0:
        raise DataError(f"--seed: expected an integer >= 0, got {args.seed}")
    cfg = with_overrides(load_config(args.config), args.soc_init, args.bess_soc_terminal)
    models = Path(args.models) if args.models else cfg.models_dir
    if not models.is_dir():
        raise DataError(f"--models: not a folder: {models}")
    pv_source = None
    if args.pv_csv is not None:
        from evdispatch.controller.forecast.pv import CsvForecastSource

        try:
            pv_source = CsvForecastSource(args.pv_csv)
        except (ValueError, TypeError) as exc:
            raise DataError(f"--pv-csv {args.pv_csv}: not numeric where a number is expected "
                            f"(ghi_qXX [W/m^2], temp_air_qXX [degC]): {exc}") from None
    out = _output_folder(Path(args.out or f"out/plan-{args.date}"))
    return cfg, models, out, pv_source


def parse_soc_init(text: str, cfg) -> dict[str, float]:
    """``ID=SOC,ID=SOC`` -> {battery id: SoC}; DataError naming the bad item."""
    windows = {b.id: (b.soc_min, b.soc_max) for b in cfg.resources.bess}
    out: dict[str, float] = {}
    for item in (x.strip() for x in text.split(",") if x.strip()):
        bid, sep, value = item.partition("=")
        if not sep or bid not in windows:
            raise DataError(f"--soc-init {item!r}: expected ID=SOC with ID one of "
                            f"{', '.join(windows) or 'no battery'}")
        try:
            soc = float(value)
        except ValueError:
            raise DataError(f"--soc-init {item!r}: SoC is not a number") from None
        lo, hi = windows[bid]
        if not lo <= soc <= hi:
            raise DataError(f"--soc-init {item!r}: SoC outside {bid}'s window {lo}..{hi}")
        out[bid] = soc
    if not out:
        raise DataError("--soc-init: no ID=SOC given")
    return out


def with_overrides(cfg, soc_init: str | None, terminal: str | None):
    """``cfg`` with the batteries' start SoC and the terminal setting of the options."""
    if soc_init is None and terminal is None:
        return cfg
    update = {}
    if soc_init is not None:
        socs = parse_soc_init(soc_init, cfg)
        bess = [b.model_copy(update={"soc_init": socs[b.id]}) if b.id in socs else b
                for b in cfg.resources.bess]
        update["resources"] = cfg.resources.model_copy(update={"bess": bess})
    if terminal is not None:
        update["dayahead"] = cfg.dayahead.model_copy(update={"bess_soc_terminal": terminal})
    new = cfg.model_copy(update=update)
    new._path = cfg.path  # the site's relative paths stay relative to its file
    return new


def _output_folder(out: Path) -> Path:
    """``out`` if it can be (re)placed by a plan folder; DataError otherwise."""
    for up in out.parents:
        if up.exists() and not up.is_dir():
            raise DataError(f"--out {out}: {up} is a file, not a folder")
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out}: exists and is not a folder")
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if p.name not in OUTPUT_FILES)
        if other:
            raise DataError(f"--out {out}: holds files that are not a plan's ({', '.join(other[:3])}"
                            f"{', ...' if len(other) > 3 else ''}); choose an empty or new folder")
    return out


def _temp_folder(out: Path) -> Path:
    """A new folder beside ``out`` (same file system, so the final move is a rename)."""
    import tempfile

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    except OSError as exc:
        raise DataError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None


def _move_into_place(tmp: Path, out: Path) -> None:
    """Replace ``out`` (if any) by the complete folder ``tmp``."""
    import shutil

    old = None
    if out.exists():
        old = tmp.with_name(tmp.name.replace(".tmp", ".old"))
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def basis(cfg, day, models: Path, pv_csv) -> tuple[str, bool]:
    """What a plan of ``day`` is based on, and whether the day lies outside the PV model's
    days (the load and EV models are per day type and hold for any date)."""
    from evdispatch.controller.forecast.load import day_type

    dtp = day_type(day)
    if pv_csv is not None or not cfg.resources.pv:
        return f"the '{dtp}' load and EV models; PV from {pv_csv or 'no plant'}", False
    try:
        days = json.loads((models / "pv-analog.json").read_text())["days"]
    except (OSError, ValueError, KeyError):
        return f"the '{dtp}' load and EV models and the PV analog model in {models}", False
    first, last = min(days), max(days)
    outside = not first <= str(day) <= last
    where = "outside" if outside else "among"
    return (f"the '{dtp}' load and EV models; PV from the clear-sky indices of the PV "
            f"model's {len(days)} days ({first}..{last}, {day} {where} them) applied to the "
            f"sun of {day}"), outside


def run(args) -> int:
    stages = _Stages()
    say = _Progress(args.quiet)
    cfg, models, out, pv_source = check_inputs(args)
    note, outside = basis(cfg, args.date, models, args.pv_csv)
    if outside:
        print(f"evdispatch plan: note: {args.date} lies outside the PV model's days; the plan "
              f"is based on {note}", file=sys.stderr)
    tmp = _temp_folder(out)
    try:
        _plan_into(tmp, args, cfg, models, pv_source, note, stages, say)
        _move_into_place(tmp, out)
    finally:
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    _print_summary(out)
    return 0


def _plan_into(tmp: Path, args, cfg, models, pv_source, note, stages, say) -> None:
    import contextlib

    from evdispatch.controller.dayahead.evaluate import BessOnlyCase, evaluate
    from evdispatch.controller.dayahead.lp.scenario import start_worker_server
    from evdispatch.controller.dayahead.plan import make_plan, plan_meta
    from evdispatch.controller.forecast.scenarios import build_scenarios
    from evdispatch.physics.network import build_network

    n_ev, n_load, n_pv = args.scenarios or (None, None, None)
    seed = args.seed if args.seed is not None else args.date.toordinal()
    start_worker_server()  # the LP workers' server imports the solver during the forecast
    stages.lap("inputs")
    say(f"forecast: scenarios of {args.date} ({cfg.site.id})")
    scen = build_scenarios(cfg, args.date, n_ev, n_load, n_pv, models_dir=models,
                           rng=args.seed, forecast_source=pv_source)
    stages.lap("forecast")
    ne, nl, npv = scen.shape
    say(f"forecast: {scen.n_scenarios} scenarios ({ne} EV x {nl} load x {npv} PV), "
        f"{len(scen.times)} slots")
    net = build_network(cfg)
    with contextlib.ExitStack() as stack:
        # the evaluation's BESS-only plan is independent of the plan: solved beside it
        beside = None if args.no_evaluate else stack.enter_context(
            BessOnlyCase(cfg, scen, plan_meta(cfg, scen), method=args.method))
        try:
            plan = make_plan(cfg, scen, net=net, method=args.method, progress=say)
            stages.lap("plan")
            ev = None
            if not args.no_evaluate:
                ev = evaluate(cfg, scen, plan, net=net, method=args.method, progress=say,
                              bess_only=beside)
                stages.lap("evaluation")
        except SolverError as exc:
            fam = f" (constraint family: {exc.family})" if exc.family else ""
            raise SolverError(f"no plan for {args.date}: {exc}{fam}", family=exc.family,
                              status=exc.status) from None
    write_outputs(tmp, cfg, scen, plan, ev)
    stages.lap("tables")
    if not args.no_figures:
        say("figures")
        from evdispatch.controller.dayahead import figures

        figures.write_all(tmp, plan, ev, cfg.tz)
        stages.lap("figures")
    info = run_record(args, cfg, models, scen, plan, ev, seed, note, stages)
    from evdispatch.controller.serialize import jsonable

    (tmp / "run.json").write_text(json.dumps(jsonable(info), indent=2))
    (tmp / "summary.txt").write_text(summary_text(plan, ev))


def _git_commit() -> str | None:
    """The commit of the checkout this package runs from (None when installed)."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        res = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return (res.stdout.strip() or None) if res.returncode == 0 else None


def run_record(args, cfg, models, scen, plan, ev, seed, note, stages) -> dict:
    """The content of ``run.json``: enough to reproduce the run and to see where time went."""
    from evdispatch import __version__
    from evdispatch.controller.dayahead.lp import HISTORY_FIELDS
    from evdispatch.paths import data_dir

    total = stages.total_s
    detail = {k: round(v, 3) for k, v in plan.timings_s.items()}
    detail["other"] = round(stages.s["plan"] - sum(plan.timings_s.values()), 3)
    lp_stats = dict(plan.stats)
    lp_stats["history"] = [dict(zip(HISTORY_FIELDS, h, strict=True))
                           for h in lp_stats.get("history", [])]
    info = {
        "complete": True,
        "version": __version__, "git_commit": _git_commit(),
        "site": cfg.site.id, "time_zone": str(cfg.tz),
        "inputs": {"config": str(Path(args.config).resolve()), "date": str(args.date),
                   "scenarios": args.scenarios and "x".join(map(str, args.scenarios)),
                   "models": str(Path(models).resolve()),
                   "data": str(Path(args.data).resolve() if args.data else data_dir()),
                   "pv_csv": args.pv_csv and str(Path(args.pv_csv).resolve()),
                   "seed": args.seed, "method": args.method,
                   "evaluate": not args.no_evaluate, "figures": not args.no_figures,
                   "soc_init": args.soc_init, "bess_soc_terminal": args.bess_soc_terminal},
        # the batteries' SoC the day starts from (the site's, or --soc-init's)
        "bess_soc_init": {b.id: b.soc_init for b in cfg.resources.bess},
        "seed": seed, "seed_source": "--seed" if args.seed is not None else "date ordinal",
        "based_on": note,
        "scenarios": {"ev": scen.shape[0], "load": scen.shape[1], "pv": scen.shape[2],
                      "total": scen.n_scenarios},
        "slots": len(scen.times), "dt_s": scen.dt_s,
        "pv_source": "csv" if args.pv_csv else "analog-ensemble",
        # the LP's formulation (dayahead.profile and the settings that override it)
        "formulation": {"profile": plan.meta.get("profile"),
                        **(plan.meta.get("formulation") or {})},
        "wall_s": {"total": round(total, 3), **{k: round(v, 3) for k, v in stages.s.items()}},
        "plan_wall_s": detail,
        "evaluation_wall_s": {k: round(v, 3) for k, v in ev.timings_s.items()} if ev else None,
        "lp": lp_stats, "lopf_iterations": plan.iterations,
        "true_loadflow": {
            "v_min_pu": float(plan.v_min_pu.min()), "v_max_pu": float(plan.v_max_pu.max()),
            "loading_max_pct": float(plan.loading_max_pct.max())},
    }
    if ev is not None:
        info["evaluation_lp"] = {"bess": {**ev.cases["bess"].plan.stats, "history": [
            dict(zip(HISTORY_FIELDS, h, strict=True))
            for h in ev.cases["bess"].plan.stats.get("history", [])]}}
        info["reductions_pct"] = {"bess_evcs": ev.reductions_pct("bess_evcs"),
                                  "bess": ev.reductions_pct("bess")}
    return info


def write_outputs(out: Path, cfg, scen, plan, ev) -> list[Path]:
    """The CSV tables of a plan (and of its evaluation) in ``out``."""
    import pandas as pd

    paths = []
    p = out / "plan.csv"
    plan.plan_frame().to_csv(p, index=False)
    paths.append(p)
    p = out / "scenarios.csv"
    plan.scenario_frame().to_csv(p, index=False)
    paths.append(p)
    p = out / "iterations.csv"
    pd.DataFrame(plan.iterations).to_csv(p, index=False)
    paths.append(p)
    p = out / "baseline.csv"
    baseline_frame(scen).to_csv(p, index=False)
    paths.append(p)
    if ev is not None:
        p = out / "evaluation.csv"
        ev.table().round(4).to_csv(p, index=False)
        paths.append(p)
        p = out / "ev_service.csv"
        ev.shortfall_by_period().round(4).to_csv(p, index=False)
        paths.append(p)
    return paths


def baseline_frame(scen):
    """``baseline.csv``: per slot and bus with uncontrollable resources, the scenarios'
    weighted median of their injection (the real-time forecast's day-ahead baseline)."""
    import numpy as np
    import pandas as pd

    from evdispatch.controller.realtime.shortterm import baseline_from_scenarios

    base = baseline_from_scenarios(scen)
    used = [j for j in range(len(scen.bus_ids))
            if np.any(np.asarray(scen.p_kw)[:, :, j]) or np.any(np.asarray(scen.q_kvar)[:, :, j])]
    n = base.p_kw.shape[0]
    return pd.DataFrame({
        "slot": np.repeat(np.arange(n), len(used)),
        "bus": [scen.bus_ids[j] for _ in range(n) for j in used],
        "p_kw": base.p_kw[:, used].reshape(-1).round(4),
        "q_kvar": base.q_kvar[:, used].reshape(-1).round(4)})


def summary_text(plan, ev) -> str:
    """The plan's summary as printed at the end of the run."""
    lines = [
        f"dispatch plan {plan.meta.get('day')}: {plan.n_slots} slots, {plan.n_scenarios} "
        f"scenarios, {len(plan.iterations)} LOPF iterations, LP objective "
        f"{plan.iterations[-1]['objective']:.4f}",
        f"  p_disp: min {plan.p_disp_kw.min():.1f} kW, max {plan.p_disp_kw.max():.1f} kW, "
        f"energy {plan.p_disp_kw.sum() * plan.dt_s / 3600:.1f} kWh; true load flow: v in "
        f"[{plan.v_min_pu.min():.4f}, {plan.v_max_pu.max():.4f}] pu, max loading "
        f"{plan.loading_max_pct.max():.1f} %",
    ]
    if ev is not None:
        tab = ev.table()
        lines += ["", f"{'case':<11} {'UEE+ kWh':>9} {'UEE- kWh':>9} {'MAE kW':>8} "
                      f"{'MPP kW':>8} {'EV short mean pp':>17} {'max pp':>7}"]
        for _, r in tab.iterrows():
            lines.append(f"{r['case']:<11} {r.uee_plus_kwh:9.1f} {r.uee_minus_kwh:9.1f} "
                         f"{r.mae_kw:8.1f} {r.mpp_kw:8.1f} {r.soc_shortfall_mean_pp:17.2f} "
                         f"{r.soc_shortfall_max_pp:7.2f}")
        red = ev.reductions_pct()
        lines.append("reduction vs no control (BESS+EVCS): UEE+ {:.0f} %, UEE- {:.0f} %, MAE "
                     "{:.0f} %, MPP {:.0f} %".format(red["uee_plus_kwh"], red["uee_minus_kwh"],
                                                     red["mae_kw"], red["mpp_kw"]))
    return "\n".join(lines) + "\n"


def _print_summary(out: Path) -> None:
    print((out / "summary.txt").read_text(), end="")
    print()
    for name in OUTPUT_FILES:
        if (out / name).exists():
            print(f"  {out / name}")
