"""A HIL day: its realizations, its plan made the evening before, the cases, the report."""

from __future__ import annotations

import asyncio
import datetime as dt
from pathlib import Path

from evdispatch.controller.dayahead.process import run_planner
from evdispatch.controller.dayahead.result import plan_from_outputs
from evdispatch.controller.hil.lockstep import CASES, run_cases
from evdispatch.controller.hil.processes import run_case_procs
from evdispatch.controller.hil.realization import prepare
from evdispatch.controller.hil.report import write_outputs
from evdispatch.messages import PlanMessage


def plan_of_day(config_path: Path, cfg, day: dt.date, models_dir: Path, out: Path, *,
                soc_init: dict[str, float] | None = None,
                bess_soc_terminal: str | None = None) -> PlanMessage:
    """The plan of ``day`` by the daemon's planner process with ``models_dir`` (read back
    from ``out`` when a run before left it there), from the batteries' ``soc_init`` and
    with ``bess_soc_terminal`` when given (else the site's)."""
    if (out / "plan.csv").exists():
        return plan_from_outputs(out, cfg, day)
    return asyncio.run(run_planner(config_path, cfg, day, out=out, models_dir=models_dir,
                                   soc_init=soc_init, bess_soc_terminal=bess_soc_terminal))


def hours_left_of_day(tz, day: dt.date, start: dt.time = dt.time(0, 0)) -> float:
    """Hours from local ``start`` of ``day`` to the next local midnight (23 or 25 on the
    daylight-saving days, when the whole day is run)."""
    t0 = dt.datetime.combine(day, start, tzinfo=tz).astimezone(dt.UTC)
    t1 = dt.datetime.combine(day + dt.timedelta(days=1), dt.time(0, 0),
                             tzinfo=tz).astimezone(dt.UTC)
    return (t1 - t0).total_seconds() / 3600.0


def run_hil(config_path: Path, cfg, day: dt.date, out: Path, data_dir: Path, *,
            cases=CASES, start: dt.time = dt.time(0, 0), hours: float = 24.0,
            step_s: float = 5.0, speed: float | None = None, startup_s: float = 60.0,
            workers: int | None = None, replay: dict | None = None, progress=print,
            faults=None, plant_mismatch_pct: float | None = None,
            mismatch_seed: int = 0) -> dict:
    """Prepare day ``day``, run ``cases`` over ``hours`` from local ``start`` and write
    ``report.json``, ``report.md``, ``traces.json`` and the PNG plots into ``out``.

    ``speed`` None: lock-step (:func:`run_case`), the cases in ``workers`` processes at once
    (:func:`run_cases`); a number: accelerated real time, every part its own process, one
    case after another (:func:`~evdispatch.controller.hil.processes.run_case_procs`,
    ``startup_s``: longest wait [s, wall] for the children to be ready). ``replay``: station
    id -> history day to replay instead of the typical one (:func:`prepare`).

    ``faults``: a :class:`~evdispatch.controller.hil.faults.FaultSchedule` (at ``speed`` N
    only ``controller_kill``: a real SIGKILL of the daemon process and its restart);
    ``plant_mismatch_pct``: the plant's lines, transformers and loads' reactive power
    perturbed within +-PCT % (``mismatch_seed``), the controller keeping the site's model."""
    out.mkdir(parents=True, exist_ok=True)
    real = prepare(cfg, day, out, data_dir, progress, replay=replay)
    progress(f"planning {day} with the refitted models (child process)")
    plan = plan_of_day(config_path, cfg, day, real.models_dir, out / "plan")
    t0 = dt.datetime.combine(day, start, tzinfo=cfg.tz).astimezone(dt.UTC)
    t1 = t0 + dt.timedelta(hours=hours)
    for case in cases:
        for f in out.glob(f"{case}.db*"):
            f.unlink()
    plant_net = None
    if plant_mismatch_pct:
        from evdispatch.sim_devices.plant import perturbed_network

        plant_net = perturbed_network(cfg, plant_mismatch_pct, mismatch_seed)
    if plant_net is not None and speed is not None:
        raise ValueError("--plant-mismatch runs in lock-step only (--speed max)")
    if speed is None:
        traces = run_cases(cfg, cases, plan, real, t0, t1, out, step_s=step_s,
                           workers=workers, progress=progress, faults=faults,
                           plant_net=plant_net)
    else:
        traces = {}
        for case in cases:
            traces[case] = run_case_procs(cfg, case, plan, real, t0, t1, out / case,
                                          speed=speed, step_s=step_s, startup_s=startup_s,
                                          progress=progress,
                                          faults=faults if case != "no_control" else None)
            progress(f"{case}: done in {traces[case].wall_s:.0f} s")
    meta = {"site": cfg.site.id, "day": day.isoformat(), "timezone": str(cfg.tz),
            "start_local": t0.astimezone(cfg.tz).isoformat(), "hours": hours,
            "step_s": step_s, "period_s": cfg.realtime.period_s,
            "speed": "max" if speed is None else speed,
            "ev_replay": real.replayed,
            "ev_sessions": {k: len(v) for k, v in real.sessions.items()}}
    if plant_net is not None:
        meta["plant_mismatch"] = plant_net.factors
    if faults is not None:
        meta["faults"] = [f.model_dump(mode="json") for f in faults.faults]
    return write_outputs(out, cfg, plan, traces, meta)
