"""PNG figures of a dispatch plan, after the paper's Figs. 6-9 (matplotlib, Agg backend).

Scenario sets are drawn as bands of probability-weighted quantiles (5-95 % light, 25-75 %
dark) with the weighted median, never as one line per scenario. Time is local clock time of
the site, with the zone named; on daylight-saving days the axis has 23 or 25 hours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLORS = {"no_control": "0.45", "bess": "tab:green", "bess_evcs": "tab:red"}
LABELS = {"no_control": "no control", "bess": "BESS", "bess_evcs": "BESS + EVCS"}
PERIODS = ("00-06h", "06-12h", "12-18h", "18-24h")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def weighted_quantiles(y: np.ndarray, w: np.ndarray, qs) -> np.ndarray:
    """Quantiles ``qs`` of the scenarios ``y`` (S, ...) with probabilities ``w`` (S,):
    (len(qs), ...). The empirical distribution puts each scenario's weight at its value
    (the midpoint rule, so equal weights give the usual median)."""
    y = np.asarray(y, float)
    w = np.asarray(w, float) / np.sum(w)
    order = np.argsort(y, axis=0, kind="stable")
    ys = np.take_along_axis(y, order, axis=0)
    ws = w[order] if y.ndim > 1 else w[order]
    cw = np.cumsum(ws, axis=0) - 0.5 * ws
    flat_y = ys.reshape(ys.shape[0], -1)
    flat_c = cw.reshape(cw.shape[0], -1)
    out = np.empty((len(qs), flat_y.shape[1]))
    for j in range(flat_y.shape[1]):
        out[:, j] = np.interp(qs, flat_c[:, j], flat_y[:, j])
    return out.reshape((len(qs), *y.shape[1:]))


class _Clock:
    """The plan's slots on a local clock-time axis (matplotlib dates, ticks in zone ``tz``)."""

    def __init__(self, plan, tz):
        import matplotlib.dates as mdates
        import pandas as pd

        self.tz = str(tz)
        edges = plan.times.append(pd.DatetimeIndex([plan.times[-1]
                                                    + pd.Timedelta(seconds=plan.dt_s)]))
        self.x = mdates.date2num(edges.tz_convert("UTC").to_pydatetime())  # (T + 1,) slot edges
        self.x_end = self.x[1:]  # the end of each slot (SoC, cumulative energy)
        local = plan.times[0].tz_convert(self.tz)
        self.day = f"{local:%Y-%m-%d}"
        self.hours = (edges[-1] - edges[0]).total_seconds() / 3600
        # the full local hours of the axis, once: fixed ticks (a tz-aware HourLocator
        # recomputes its rrule at every draw, most of the figures' time); sampled every 15 min
        # so that zones offset by 30 or 45 min from UTC get their own whole hours
        quarters = pd.date_range(edges[0].floor("15min"), edges[-1], freq="15min")
        hours = quarters[quarters >= edges[0]].tz_convert(self.tz)
        hours = hours[hours.minute == 0]
        self.hour_x = mdates.date2num(hours.tz_convert("UTC").to_pydatetime())
        major = hours.hour % 3 == 0
        self.major_x = self.hour_x[major]
        self.major_labels = [f"{t:%H:%M}" for t in hours[major]]

    def axis(self, ax, label: bool = True) -> None:
        from matplotlib.ticker import FixedFormatter, FixedLocator

        ax.xaxis.set_major_locator(FixedLocator(self.major_x))
        ax.xaxis.set_minor_locator(FixedLocator(self.hour_x))
        ax.xaxis.set_major_formatter(FixedFormatter(self.major_labels))
        ax.set_xlim(self.x[0], self.x[-1])
        if label:
            dst = "" if abs(self.hours - 24) < 1e-6 else (
                f", {self.hours:.0f} h (daylight-saving change)")
            ax.set_xlabel(f"local time ({self.tz}), {self.day}{dst}")

    def step(self, y: np.ndarray) -> np.ndarray:
        """Per-slot values (..., T) -> (..., T + 1) for ``drawstyle='steps-post'``."""
        y = np.asarray(y, float)
        return np.concatenate([y, y[..., -1:]], axis=-1)


def _band(ax, clock: _Clock, y, w, color, label: str, median_label: str | None = None,
          edges: bool = False, lw: float = 1.3):
    """Weighted 5-95 % and 25-75 % bands and the weighted median of the scenarios ``y``."""
    q = weighted_quantiles(y, w, [0.05, 0.25, 0.5, 0.75, 0.95])
    x, kw = (clock.x_end, {}) if edges else (clock.x, {"step": "post"})
    qq = q if edges else clock.step(q)
    ax.fill_between(x, qq[0], qq[4], color=color, alpha=0.18, lw=0, label=f"{label} 5-95 %", **kw)
    ax.fill_between(x, qq[1], qq[3], color=color, alpha=0.35, lw=0, label=f"{label} 25-75 %",
                    **kw)
    ax.plot(x, qq[2], color=color, lw=lw, drawstyle="default" if edges else "steps-post",
            label=median_label or f"{label} median")


def write_all(out: Path, plan, ev, tz) -> list[Path]:
    """Write gcp.png, bess.png and, with an evaluation, uee.png and ev.png; return the paths."""
    out = Path(out)
    paths = [gcp_figure(out / "gcp.png", plan, ev, tz), bess_figure(out / "bess.png", plan, tz)]
    if ev is not None:
        paths.append(uee_figure(out / "uee.png", ev, plan, tz))
        paths.append(ev_figure(out / "ev.png", ev, plan, tz))
    return paths


def gcp_figure(path: Path, plan, ev, tz) -> Path:
    """Write :func:`make_gcp_figure` to ``path``."""
    return _save(_plt(), make_gcp_figure(plan, ev, tz), path)


def make_gcp_figure(plan, ev, tz):
    """(a) GCP power without control, (b) with BESS + EVCS control against the dispatch plan
    (the paper's Fig. 6a-b)."""
    plt = _plt()
    clock = _Clock(plan, tz)
    n = 2 if ev is not None else 1
    fig, axes = plt.subplots(n, 1, figsize=(10, 3.4 * n), sharex=True, squeeze=False,
                             layout="constrained")
    axes = axes[:, 0]
    w = plan.weights
    if ev is not None:
        c = ev.cases["no_control"]
        _band(axes[0], clock, c.p_gcp_kw, w, COLORS["no_control"], "scenarios")
        axes[0].set_title("(a) GCP power without control (BESS idle, EVs at full power on "
                          "arrival)", loc="left", fontsize=10)
    ax = axes[-1]
    _band(ax, clock, plan.p_gcp_kw, w, COLORS["bess_evcs"], "scenarios", lw=3.0)
    ax.plot(clock.x, clock.step(plan.p_disp_kw), color="k", lw=1.0, drawstyle="steps-post",
            label="dispatch plan")
    ax.set_title(f"({'ab'[n - 1]}) GCP power with BESS + EVCS control (true load flow) and "
                 "the dispatch plan", loc="left", fontsize=10)
    for a in axes:
        a.set_ylabel("GCP active power [kW]\n(> 0 import)")
        a.grid(alpha=0.3)
        a.axhline(0, color="k", lw=0.5)
        a.legend(loc="upper left", fontsize=8, ncol=2)
        clock.axis(a, label=a is axes[-1])
    fig.suptitle(f"Day-ahead dispatch at the GCP, {clock.day} ({plan.n_scenarios} scenarios, "
                 f"bands by probability)", fontsize=11)
    return fig


def bess_figure(path: Path, plan, tz) -> Path:
    """Write :func:`make_bess_figure` to ``path``."""
    return _save(_plt(), make_bess_figure(plan, tz), path)


def make_bess_figure(plan, tz):
    """Each battery's active and reactive power and SoC with its window (the paper's
    Fig. 6c-d)."""
    plt = _plt()
    clock = _Clock(plan, tz)
    ids = list(plan.p_bess_kw)
    n = max(len(ids), 1)
    fig, axes = plt.subplots(3, n, figsize=(max(5.6 * n, 10), 8), sharex=True, squeeze=False,
                             layout="constrained")
    w = plan.weights
    window = plan.meta.get("bess_soc_window", {})
    for j, b in enumerate(ids):
        a_p, a_q, a_s = axes[:, j]
        _band(a_p, clock, plan.p_bess_kw[b], w, "tab:blue", "scenarios")
        a_p.set_title(f"{b}", fontsize=10)
        a_p.set_ylabel("active power [kW]\n(> 0 charging)")
        _band(a_q, clock, plan.q_bess_kvar[b], w, "tab:purple", "scenarios")
        a_q.set_ylabel("reactive power [kvar]\n(> 0 consuming)")
        soc0 = plan.meta.get("bess_soc_init", {}).get(b, np.nan)
        _band(a_s, clock, 100 * plan.soc_bess[b], w, "tab:orange", "scenarios", edges=True)
        a_s.plot([clock.x[0]], [100 * soc0], "ko", ms=4, label=f"initial SoC {100 * soc0:.0f} %")
        if b in window:
            lo, hi = window[b]
            a_s.axhspan(100 * lo, 100 * hi, color="tab:green", alpha=0.07, lw=0)
            for v in (lo, hi):
                a_s.axhline(100 * v, color="tab:green", ls="--", lw=1)
            a_s.plot([], [], color="tab:green", ls="--", lw=1,
                     label=f"SoC window {100 * lo:.0f}-{100 * hi:.0f} %")
            a_s.set_ylim(max(0, 100 * lo - 8), min(100, 100 * hi + 8))
        a_s.set_ylabel("SoC [%] (end of slot)")
        for a in axes[:, j]:
            a.grid(alpha=0.3)
            a.legend(loc="upper left", fontsize=7, ncol=2)
            clock.axis(a, label=a is a_s)
    fig.suptitle(f"Battery schedules of the dispatch plan, {clock.day} ({plan.n_scenarios} "
                 "scenarios, bands by probability)", fontsize=11)
    return fig


def uee_figure(path: Path, ev, plan, tz) -> Path:
    """Write :func:`make_uee_figure` to ``path``."""
    return _save(_plt(), make_uee_figure(ev, plan, tz), path)


def make_uee_figure(ev, plan, tz):
    """Cumulative UEE+ and UEE- over the day for the three cases (the paper's Fig. 7)."""
    from evdispatch.controller.dayahead.evaluate import CASES, uee_curves

    plt = _plt()
    clock = _Clock(plan, tz)
    fig, ax = plt.subplots(figsize=(10, 4.2), layout="constrained")
    for name in CASES:
        c = ev.cases[name]
        up, dn = uee_curves(c.p_gcp_kw, c.p_disp_kw, ev.dt_s)
        ax.plot(clock.x_end, up, color=COLORS[name], lw=1.8,
                label=f"{LABELS[name]}: UEE+ {up[-1]:.0f} kWh")
        ax.plot(clock.x_end, dn, color=COLORS[name], lw=1.8, ls="--",
                label=f"{LABELS[name]}: UEE- {dn[-1]:.0f} kWh")
    ax.axhline(0, color="k", lw=0.6)
    clock.axis(ax)
    ax.set_ylabel("cumulative uncovered energy [kWh]")
    ax.set_title(f"Uncovered energy error (worst case over the scenarios), {clock.day}",
                 fontsize=11)
    ax.legend(ncol=3, fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    return fig


def _weighted_box(x: np.ndarray, w: np.ndarray) -> dict | None:
    """Box-plot statistics of ``x`` weighted by ``w``: quartiles, median, 5-95 % whiskers."""
    if x.size == 0:
        return None
    q = weighted_quantiles(x, w, [0.05, 0.25, 0.5, 0.75, 0.95])
    mean = float(np.sum(w * x) / np.sum(w))
    return {"whislo": q[0], "q1": q[1], "med": q[2], "q3": q[3], "whishi": q[4],
            "mean": mean, "fliers": []}


def ev_figure(path: Path, ev, plan, tz) -> Path:
    """Write :func:`make_ev_figure` to ``path``."""
    return _save(_plt(), make_ev_figure(ev, plan, tz), path)


def representative_scenario(weights: np.ndarray) -> int:
    """The scenario whose EV SoC trajectories the EV figure draws: the most probable one
    (the first of equals)."""
    return int(np.argmax(np.asarray(weights, float)))


def ev_soc_trajectory(rec: dict, dt_s: float) -> np.ndarray:
    """SoC (k1 - k0 + 1,) of one EV record at its slot edges, from arrival to departure:
    ``soc_arrival`` plus its charged energy over the EV's capacity (load convention)."""
    e = np.concatenate([[0.0], np.cumsum(np.asarray(rec["p_kw"], float))]) * dt_s / 3600.0
    return rec["soc_arrival"] + e / rec["e_kwh"]


def _ev_soc_panel(ax, clock: _Clock, plan, ev, st: str, s: int) -> None:
    """One thin line per EV of station ``st`` in scenario ``s``: its SoC with control (solid)
    and without (dashed, grey), the target at departure as a tick."""
    styles = (("no_control", ev.cases["no_control"].extra.get("ev"), "--", 0.9),
              ("bess_evcs", plan.ev, "-", 1.1))
    n_ev = 0
    for name, records, ls, lw in styles:
        for r in (records[s] if records is not None else []):
            if r["station"] != st or "p_kw" not in r:
                continue
            soc = 100 * ev_soc_trajectory(r, plan.dt_s)
            ax.plot(clock.x[r["k0"]:r["k1"] + 1], soc, color=COLORS[name], ls=ls, lw=lw,
                    alpha=0.85)
            if name == "bess_evcs":
                n_ev += 1
                ax.plot([clock.x[r["k1"]]], [100 * r["soc_target"]], marker="_", ms=9,
                        mew=2, color="k")
    for name, _records, ls, lw in styles:
        ax.plot([], [], color=COLORS[name], ls=ls, lw=lw, label=LABELS[name])
    ax.plot([], [], ls="", marker="_", ms=9, mew=2, color="k", label="target SoC at departure")
    ax.set_title(f"{st}: SoC of each EV ({n_ev}), most probable scenario {s} "
                 f"(p = {plan.weights[s]:.2f})", fontsize=10)
    ax.set_ylabel("EV SoC [%]")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=7, ncol=3)
    clock.axis(ax)


def make_ev_figure(ev, plan, tz):
    """Per station: charging power with and without control, each EV's SoC in the most
    probable scenario, and the SoC shortfall at departure per 6-h period as weighted box
    plots (the paper's Fig. 8)."""
    plt = _plt()
    clock = _Clock(plan, tz)
    stations = list(plan.p_evcs_kw)
    n = max(len(stations), 1)
    fig, axes = plt.subplots(3, n, figsize=(max(6 * n, 10), 10.5), squeeze=False,
                             layout="constrained")
    w = plan.weights
    s_rep = representative_scenario(w)
    for j, st in enumerate(stations):
        a_p, a_soc, a_b = axes[:, j]
        _ev_soc_panel(a_soc, clock, plan, ev, st, s_rep)
        unc = ev.cases["no_control"].extra["p_evcs_kw"][st]
        _band(a_p, clock, unc, w, COLORS["no_control"], "no control")
        _band(a_p, clock, plan.p_evcs_kw[st], w, COLORS["bess_evcs"], "BESS + EVCS")
        a_p.set_title(f"{st}: charging power", fontsize=10)
        a_p.set_ylabel("station power [kW]")
        a_p.grid(alpha=0.3)
        a_p.legend(loc="upper left", fontsize=7, ncol=2)
        clock.axis(a_p)
        stats, pos, cols = [], [], []
        for i, per in enumerate(PERIODS):
            for k, name in enumerate(("no_control", "bess_evcs")):
                tab = ev.cases[name].ev
                sel = tab[(tab.departure_period == per) & (tab.station == st)]
                box = _weighted_box(sel.shortfall_pp.to_numpy(), sel.weight.to_numpy())
                if box is None:
                    continue
                box["label"] = ""
                stats.append(box)
                pos.append(3 * i + k)
                cols.append(COLORS[name])
        if stats:
            bp = a_b.bxp(stats, positions=pos, widths=0.8, patch_artist=True, showmeans=True,
                         meanprops={"marker": "D", "markerfacecolor": "w",
                                    "markeredgecolor": "k", "markersize": 5},
                         medianprops={"color": "k", "lw": 1})
            for patch, c in zip(bp["boxes"], cols, strict=True):
                patch.set_facecolor(c)
                patch.set_edgecolor(c)
                patch.set_linewidth(5)  # a box of zero height stays visible as a coloured bar
                patch.set_alpha(0.8)
        a_b.set_xticks([3 * i + 0.5 for i in range(len(PERIODS))],
                       [f"{p[:2]}:00-{p[3:5]}:00" for p in PERIODS])
        a_b.set_xlim(-1, 3 * len(PERIODS) - 1)
        a_b.set_xlabel("departure (local time)")
        a_b.set_ylabel("target SoC - SoC at departure [pp]")
        a_b.set_ylim(-0.5, max(a_b.get_ylim()[1], 5.0))
        a_b.set_title(f"{st}: SoC shortfall at departure", fontsize=10)
        for name in ("no_control", "bess_evcs"):
            a_b.bar([np.nan], [np.nan], color=COLORS[name], alpha=0.7, label=LABELS[name])
        a_b.legend(loc="upper left", fontsize=8)
        a_b.grid(alpha=0.3)
    fig.suptitle(f"EV charging with and without control, {clock.day} ({plan.n_scenarios} "
                 "scenarios; bands and boxes by probability: box 25-75 %, whiskers 5-95 %, "
                 "line median, diamond mean)", fontsize=10)
    return fig
