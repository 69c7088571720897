"""``evdispatch hil``: a closed-loop day of the controller against the simulated site.

Argument parsing and file output only; the run is wired in
:mod:`evdispatch.controller.hil.lockstep` (a composition root: simulators, drivers and
the daemon in lock-step on one simulated clock) and, for ``--speed N``, in
:mod:`evdispatch.controller.hil.processes` (every part its own process on one shared
clock).
"""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path


def _date(text: str) -> dt.date:
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a date YYYY-MM-DD: {text!r}") from None


def _speed(text: str) -> float | None:
    """``max`` (None: lock-step) or simulated seconds per wall second (> 0)."""
    if text.strip().lower() == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'max' or a number > 0, got {text!r}") \
            from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected 'max' or a number > 0, got {text!r}")
    return value


def _hhmm(text: str) -> dt.time:
    try:
        return dt.time.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a local time HH:MM: {text!r}") from None


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "hil", help="closed-loop day: simulators, drivers and the controller (lock-step, or "
        "accelerated in separate processes)",
        description="Run local day D of the site against its simulators with the plan made "
        "before the day, load/PV of D from the data and EV sessions replayed from a held-out "
        "day, for the cases no_control, bess and bess_evcs; write report.json, report.md "
        "and PNG plots.")
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument("--date", required=True, type=_date, help="local day YYYY-MM-DD")
    parser.add_argument("--speed", default=None, type=_speed,
                        help="'max' (default): lock-step in one process, results independent "
                        "of machine load; N: simulated seconds per wall second, the "
                        "simulators, each driver and the daemon as separate processes on "
                        "one shared clock")
    parser.add_argument("--startup-s", type=float, default=60.0,
                        help="with --speed N: longest wait [s, wall clock] for the processes "
                        "to be ready before the clock runs (default 60)")
    parser.add_argument("--cases", default=None,
                        help="comma-separated cases (default all three; with --ev-days "
                        "no_control,bess_evcs; --days runs those two)")
    parser.add_argument("--start", type=_hhmm, default=dt.time(0, 0),
                        help="local start time HH:MM (default 00:00)")
    parser.add_argument("--hours", type=float, default=None,
                        help="duration [h] (default: to the end of the local day, 23 or 25 h "
                        "on a daylight-saving day)")
    parser.add_argument("--step-s", type=float, default=5.0,
                        help="plant step [s simulated], divides realtime.period_s (default 5)")
    parser.add_argument("--workers", type=int, default=None,
                        help="lock-step: cases run at once in this many processes (default: "
                        "one per case, at most one per CPU; 1: one after another)")
    parser.add_argument("--faults", default=None,
                        help="fault schedule YAML (timed device, link, PMU and controller "
                        "faults; with --speed N only controller_kill: a real SIGKILL of the "
                        "daemon, restarted by a supervisor), measured per fault in report.json")
    parser.add_argument("--plant-mismatch", type=float, default=None, metavar="PCT",
                        help="the plant's line R and X, transformer impedances and loads' "
                        "reactive power perturbed within +-PCT %% (the controller keeps the "
                        "site file's model)")
    parser.add_argument("--mismatch-seed", type=int, default=0,
                        help="seed of --plant-mismatch (default 0)")
    parser.add_argument("--days", type=int, default=None, metavar="N",
                        help="N consecutive local days from --date (lock-step, cases "
                        "no_control and bess_evcs): each battery's SoC carried over midnight, "
                        "each day planned the evening before from the SoC expected at "
                        "midnight; writes week.json and week.md")
    parser.add_argument("--terminal", default=None, metavar="T[,T]",
                        help="with --days: the dayahead.bess_soc_terminal settings to compare, "
                        "each its own chain of days (default: the site's); one of "
                        "at_least_init, free, at_least_reference")
    parser.add_argument("--ev-days", type=int, default=None, metavar="N",
                        help="run --date N times, each with other held-out EV days of its day "
                        "type drawn by --seed (quiet to busy) and the EV models refitted "
                        "without them; writes ev-days.json and ev-days.md (the distribution)")
    parser.add_argument("--seed", type=int, default=0,
                        help="with --ev-days: the draw's seed, >= 0 (default 0)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    from evdispatch.controller.config import load_config
    from evdispatch.controller.hil.day import CASES, run_hil
    from evdispatch.errors import ConfigError
    from evdispatch.paths import data_dir

    cfg = load_config(args.config)
    given = args.cases if args.cases is not None else (
        "no_control,bess_evcs" if args.ev_days is not None else ",".join(CASES))
    cases = [c.strip() for c in given.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad or not cases:
        raise ConfigError([f"--cases: unknown {bad or 'none given'}; expected some of "
                           f"{','.join(CASES)}"])
    if not args.startup_s > 0:
        raise ConfigError([f"--startup-s must be > 0, got {args.startup_s}"])
    if args.workers is not None and args.workers < 1:
        raise ConfigError([f"--workers must be >= 1, got {args.workers}"])
    if args.hours is None:
        from evdispatch.controller.hil.day import hours_left_of_day

        args.hours = hours_left_of_day(cfg.tz, args.date, args.start)
    elif not 0 < args.hours <= 25:
        raise ConfigError([f"--hours must be in (0, 25], got {args.hours}"])
    faults = None
    if args.faults is not None:
        from evdispatch.controller.hil.faults import load_faults

        faults = load_faults(args.faults, cfg)
    if args.speed is not None:
        from evdispatch.controller.hil.processes import SPEED_FAULT_KINDS

        problems = ["--plant-mismatch runs in lock-step only (--speed max)"] \
            if args.plant_mismatch else []
        for i, f in enumerate(faults.faults if faults is not None else []):
            if f.kind not in SPEED_FAULT_KINDS:
                problems.append(f"faults[{i}].kind: {f.kind} is injected in lock-step only "
                                f"(--speed max); at --speed N: "
                                f"{', '.join(SPEED_FAULT_KINDS)}")
        if problems:
            raise ConfigError(problems, args.faults if faults is not None else None)
    if args.plant_mismatch is not None and not 0 <= args.plant_mismatch < 100:
        raise ConfigError([f"--plant-mismatch must be in [0, 100), got {args.plant_mismatch}"])
    if (args.days is not None or args.ev_days is not None) and (
            faults is not None or args.plant_mismatch is not None):
        raise ConfigError(["--faults and --plant-mismatch run on one day, not with --days or "
                           "--ev-days"])
    if args.days is not None or args.ev_days is not None:
        return _run_many(args, cfg, cases)
    if args.terminal is not None:
        raise ConfigError(["--terminal: only with --days"])
    report = run_hil(Path(args.config).resolve(), cfg, args.date, Path(args.out), data_dir(),
                     cases=cases, start=args.start, hours=args.hours, step_s=args.step_s,
                     speed=args.speed, startup_s=args.startup_s, workers=args.workers,
                     faults=faults, plant_mismatch_pct=args.plant_mismatch,
                     mismatch_seed=args.mismatch_seed)
    for case, r in report.items():
        for f in r.get("faults", []):
            print(f"  {case}: {f['kind']} {f['target'] or ''}: detected {f['detected_s']} s, "
                  f"recovered {f['recovered_s']} s, MAE during {f['mae_during_kw']} kW, "
                  f"limit violations {f['limit_violations']}")
        print(f"{case}: MAE {r['mae_kw']:.2f} kW, RMSE {r['rmse_kw']:.2f} kW, "
              f"V {r['v_min_pu']:.4f}..{r['v_max_pu']:.4f} pu, "
              f"loading {r['max_loading_pct']:.1f} %, EVs {len(r['ev_target_miss_pp'])}")
    print(f"wrote {Path(args.out) / 'report.json'} and report.md, plots")
    return 0


#: Longest --days and --ev-days (each day or EV day costs minutes of CPU).
MAX_DAYS, MAX_EV_DAYS = 31, 100


def _run_many(args, cfg, cases) -> int:
    """``--days`` (consecutive days) or ``--ev-days`` (many EV days of one day)."""
    from evdispatch.controller.hil.week import TERMINALS
    from evdispatch.errors import ConfigError
    from evdispatch.paths import data_dir

    problems = []
    if args.days is not None and args.ev_days is not None:
        problems.append("--days and --ev-days: give one of them")
    if args.speed is not None:
        problems.append("--days / --ev-days run lock-step only: leave out --speed")
    if args.days is not None and not 1 <= args.days <= MAX_DAYS:
        problems.append(f"--days must be in 1..{MAX_DAYS}, got {args.days}")
    if args.ev_days is not None and not 1 <= args.ev_days <= MAX_EV_DAYS:
        problems.append(f"--ev-days must be in 1..{MAX_EV_DAYS}, got {args.ev_days}")
    if args.seed < 0:
        problems.append(f"--seed must be >= 0, got {args.seed}")
    terminals = [None]
    if args.terminal is not None:
        terminals = [t.strip() for t in args.terminal.split(",") if t.strip()]
        bad = [t for t in terminals if t not in TERMINALS]
        if args.days is None:
            problems.append("--terminal: only with --days")
        elif bad or not terminals:
            problems.append(f"--terminal: unknown {bad or 'none given'}; expected some of "
                            f"{','.join(TERMINALS)}")
    if args.ev_days is not None and not {"no_control", "bess_evcs"} <= set(cases):
        problems.append("--ev-days: --cases must include no_control and bess_evcs (the ratio)")
    if problems:
        raise ConfigError(problems)
    config_path, out = Path(args.config).resolve(), Path(args.out)
    if args.days is not None:
        from evdispatch.controller.hil.week import run_week

        week = run_week(config_path, cfg, args.date, args.days, out, data_dir(),
                        terminals=terminals, start=args.start, hours=args.hours,
                        step_s=args.step_s, workers=args.workers)
        for name, v in week["variants"].items():
            w = v["week"]
            print(f"{name}: median daily MAE ratio {100 * w['mae_ratio_median']:.1f} %, "
                  f"EV misses {w['ev_misses']} of {w['ev_long_enough']}, days started "
                  f"empty {w['days_started_empty']}, full {w['days_started_full']}")
        print(f"wrote {out / 'week.json'} and week.md")
        return 0
    from evdispatch.controller.hil.many import run_ev_days

    res = run_ev_days(config_path, cfg, args.date, args.ev_days, args.seed, out, data_dir(),
                      cases=cases, start=args.start, hours=args.hours, step_s=args.step_s,
                      workers=args.workers)
    d = res["distribution"]
    print(f"MAE ratio over {d['runs']} EV days: median {100 * d['mae_ratio_median']:.1f} %, "
          f"p90 {100 * d['mae_ratio_p90']:.1f} %, worst {100 * d['mae_ratio_worst']:.1f} %; "
          f"EV misses {d['ev_misses']} of {d['ev_long_enough']}; "
          f"{'a limit violated' if d['limits_violated'] else 'no limit violated'}")
    print(f"wrote {out / 'ev-days.json'} and ev-days.md")
    return 0
