"""A scripted HIL window shared by the lock-step tests: the uncontrolled case first, then
the controlled cases against a reference the uncontrolled site misses by a known square
wave (so the tests need no day-ahead plan of their own)."""

from __future__ import annotations

import asyncio
import datetime as dt

import numpy as np

from evdispatch.messages import PlanMessage


def scripted_window(cfg, day: dt.date, t0_local: dt.datetime, minutes: int, wave_kw: float,
                    half_period_slots: int, out, data_dir):
    """Run ``no_control``, then ``bess`` and ``bess_evcs`` over ``minutes`` from
    ``t0_local``; the plan is the uncontrolled 5-min means plus ``+-wave_kw`` alternating
    every ``half_period_slots`` slots, with one slot more for the cycle at the window's end.

    Returns ``(real, plan, traces, report)``.
    """
    from evdispatch.controller.hil.lockstep import run_case
    from evdispatch.controller.hil.metrics import case_report, slot_means
    from evdispatch.controller.hil.realization import prepare

    real = prepare(cfg, day, out, data_dir, lambda *_: None, refit=False)
    t0 = t0_local.astimezone(dt.UTC)
    t1 = t0 + dt.timedelta(minutes=minutes)
    n = minutes // 5 + 1
    flat = PlanMessage(site=cfg.site.id, day=day, t0=t0, dt_s=300.0, p_dp_kw=[0.0] * n)

    async def run(case, plan):
        return await run_case(cfg, case, plan, real, t0, t1, out / f"{case}.db")

    traces = {"no_control": asyncio.run(run("no_control", flat))}
    _, p_free, _ = slot_means(traces["no_control"], flat)
    p_free = np.append(p_free, p_free[-1:])[:n]
    wave = wave_kw * np.where(np.arange(n) % (2 * half_period_slots) < half_period_slots,
                              1.0, -1.0)
    plan = PlanMessage(site=cfg.site.id, day=day, t0=t0, dt_s=300.0,
                       p_dp_kw=[float(x) for x in p_free + wave])
    for case in ("bess", "bess_evcs"):
        traces[case] = asyncio.run(run(case, plan))
    report = {c: case_report(tr, plan) for c, tr in traces.items()}
    return real, plan, traces, report
