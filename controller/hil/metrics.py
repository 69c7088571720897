"""The figures of a HIL case against its plan: tracking per plan slot, EV service, limits."""

from __future__ import annotations

import numpy as np
import pandas as pd

from evdispatch.controller.hil.trace import CaseTrace
from evdispatch.messages import PlanMessage


def slot_means(trace: CaseTrace, plan: PlanMessage) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean GCP power of each plan slot fully covered by the trace and the plan's power
    there: (slot start times, measured [kW], plan [kW])."""
    t = pd.DatetimeIndex(trace.t)
    p = np.asarray(trace.p_gcp_kw)
    # Each sample ends a step: it holds over the step before it (the plant's own step).
    s = pd.Series(p[1:], index=t[1:])
    t0 = pd.Timestamp(plan.t0)
    slot = ((s.index - t0).total_seconds() - 1e-6) // plan.dt_s
    g = s.groupby(slot.astype(int))
    n_full = int(round(plan.dt_s / max((t[1] - t[0]).total_seconds(), 1e-9)))
    means = g.mean()[g.size() == n_full]
    idx = means.index.to_numpy()
    idx = idx[(idx >= 0) & (idx < len(plan.p_dp_kw))]
    starts = np.array([t0 + pd.Timedelta(seconds=float(k * plan.dt_s)) for k in idx])
    return starts, means.loc[idx].to_numpy(), np.asarray(plan.p_dp_kw)[idx]


def case_report(trace: CaseTrace, plan: PlanMessage) -> dict:
    """The ``report.json`` object of one case."""
    _, meas, ref = slot_means(trace, plan)
    err = meas - ref
    solve = np.asarray(trace.solve_ms, dtype=float)
    out = {
        "mae_kw": float(np.mean(np.abs(err))) if err.size else None,
        "rmse_kw": float(np.sqrt(np.mean(err ** 2))) if err.size else None,
        "max_abs_kw": float(np.max(np.abs(err))) if err.size else None,
        "energy_error_kwh": float(np.sum(np.abs(err)) * plan.dt_s / 3600.0),
        "ev_target_miss_pp": [round(e["miss_pp"], 3) for e in trace.evs],
        "v_min_pu": float(min(trace.v_min_pu)),
        "v_max_pu": float(max(trace.v_max_pu)),
        "max_loading_pct": float(max(trace.loading_pct)),
        "solve_ms_p50": float(np.percentile(solve, 50)) if solve.size else None,
        "solve_ms_p99": float(np.percentile(solve, 99)) if solve.size else None,
        "slots": int(err.size),
        "cycles": trace.cycles,
        "fallbacks": trace.fallbacks,
        "barrier_timeouts": trace.barrier_timeouts,
        "ev_start_delay_min": [e.get("start_delay_min") for e in trace.evs],
        "ev_long_enough_miss_pp": [round(e["miss_pp"], 3) for e in trace.evs
                                   if e["long_enough"]],
        "wall_s": round(trace.wall_s, 1),
    }
    counters = trace.extra.get("counters")
    if counters:  # separate processes: what the devices saw of the controller's timing
        for name in ("limits_expired", "failsafe_trips", "heartbeat_timeouts"):
            out[name] = int(sum(c.get(name, 0) for c in counters.values()))
    return out
