"""PNG figures of a dispatch plan, after the paper's Figs. 6-9 (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLORS = {"no_control": "0.45", "bess": "tab:green", "bess_evcs": "tab:red"}
LABELS = {"no_control": "no control", "bess": "BESS", "bess_evcs": "BESS + EVCS"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _hours(plan, tz):
    local = plan.times.tz_convert(tz)
    return (local - local[0].normalize()).total_seconds().to_numpy() / 3600.0


def _scenario_lines(ax, x, y, color=None, lw=0.6, alpha=0.5):
    for row in np.atleast_2d(y):
        ax.step(x, row, where="post", lw=lw, alpha=alpha, color=color)


def write_all(out: Path, plan, ev, tz) -> list[Path]:
    """Write gcp.png, bess.png and, with an evaluation, uee.png and ev.png; return the paths."""
    out = Path(out)
    paths = [gcp_figure(out / "gcp.png", plan, ev, tz), bess_figure(out / "bess.png", plan, tz)]
    if ev is not None:
        paths.append(uee_figure(out / "uee.png", ev, plan, tz))
        paths.append(ev_figure(out / "ev.png", ev, plan, tz))
    return paths


def gcp_figure(path: Path, plan, ev, tz) -> Path:
    """GCP power of every scenario without control (with its plan) and with BESS + EVCS."""
    plt = _plt()
    h = _hours(plan, tz)
    n = 2 if ev is not None else 1
    fig, axes = plt.subplots(n, 1, figsize=(10, 3.2 * n), sharex=True, squeeze=False)
    axes = axes[:, 0]
    k = 0
    if ev is not None:
        c = ev.cases["no_control"]
        _scenario_lines(axes[0], h, c.p_gcp_kw)
        axes[0].step(h, c.p_disp_kw, where="post", color="k", lw=1.5, label="plan (scenario mean)")
        axes[0].set_title("(a) GCP power without control (BESS idle, EVs at full power)")
        axes[0].legend(loc="upper right")
        k = 1
    ax = axes[k]
    lo, hi = plan.p_gcp_kw.min(0), plan.p_gcp_kw.max(0)
    ax.fill_between(h, lo, hi, step="post", color="0.8", label="scenario envelope")
    _scenario_lines(ax, h, plan.p_gcp_kw)
    ax.step(h, plan.p_disp_kw, where="post", color="k", lw=1.5, label="dispatch plan")
    ax.set_title(f"({'ab'[k]}) GCP power with BESS + EVCS control (true load flow)")
    ax.legend(loc="upper right")
    for a in axes:
        a.set_ylabel("P GCP [kW] (> 0 import)")
        a.grid(alpha=0.3)
    axes[-1].set_xlabel(f"local time [h] ({plan.times[0].tz_convert(tz):%Y-%m-%d})")
    axes[-1].set_xlim(0, h[-1] + plan.dt_s / 3600)
    return _save(plt, fig, path)


def bess_figure(path: Path, plan, tz) -> Path:
    """Power and SoC of every battery in every scenario."""
    plt = _plt()
    h = _hours(plan, tz)
    ids = list(plan.p_bess_kw)
    n = max(len(ids), 1)
    fig, axes = plt.subplots(2, n, figsize=(5.5 * n, 6), sharex=True, squeeze=False)
    for j, b in enumerate(ids):
        _scenario_lines(axes[0, j], h, plan.p_bess_kw[b])
        axes[0, j].set_title(f"{b} power (> 0 charging)")
        axes[0, j].set_ylabel("P [kW]")
        h_end = np.concatenate([[0.0], h + plan.dt_s / 3600])
        soc_init = plan.meta.get("bess_soc_init", {}).get(b, np.nan)
        socs = np.concatenate([np.full((plan.soc_bess[b].shape[0], 1), soc_init),
                               plan.soc_bess[b]], axis=1)
        for row in socs:
            axes[1, j].plot(h_end, 100 * row, lw=0.6, alpha=0.5)
        axes[1, j].set_ylabel("SoC [%]")
        axes[1, j].set_xlabel("local time [h]")
        for a in axes[:, j]:
            a.grid(alpha=0.3)
    return _save(plt, fig, path)


def uee_figure(path: Path, ev, plan, tz) -> Path:
    """Cumulative UEE+ and UEE- over the day for the three cases (the paper's Fig. 7)."""
    from evdispatch.controller.dayahead.evaluate import CASES, uee_curves

    plt = _plt()
    h = _hours(plan, tz) + plan.dt_s / 3600
    fig, ax = plt.subplots(figsize=(10, 4))
    for name in CASES:
        c = ev.cases[name]
        up, dn = uee_curves(c.p_gcp_kw, c.p_disp_kw, ev.dt_s)
        ax.plot(h, up, color=COLORS[name], lw=1.8, label=f"{LABELS[name]}: UEE+ {up[-1]:.0f} kWh")
        ax.plot(h, dn, color=COLORS[name], lw=1.8, ls="--",
                label=f"{LABELS[name]}: UEE- {dn[-1]:.0f} kWh")
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("local time [h]")
    ax.set_ylabel("cumulative uncovered energy [kWh]")
    ax.set_title("Uncovered energy error (worst case over the scenarios)")
    ax.legend(ncol=3, fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    return _save(plt, fig, path)


def ev_figure(path: Path, ev, plan, tz) -> Path:
    """EV SoC shortfall at departure per 6-h period (boxplots) and EVCS power per station."""
    plt = _plt()
    periods = ["00-06h", "06-12h", "12-18h", "18-24h"]
    h = _hours(plan, tz)
    stations = list(plan.p_evcs_kw)
    fig, axes = plt.subplots(1, 1 + len(stations), figsize=(5 * (1 + len(stations)), 4),
                             squeeze=False)
    ax = axes[0, 0]
    data, pos, cols = [], [], []
    for i, per in enumerate(periods):
        for k, name in enumerate(("no_control", "bess_evcs")):
            tab = ev.cases[name].ev
            sel = tab[tab.departure_period == per]["shortfall_pp"].to_numpy()
            data.append(sel if sel.size else np.zeros(1))
            pos.append(3 * i + k)
            cols.append(COLORS[name])
    bp = ax.boxplot(data, positions=pos, widths=0.8, patch_artist=True, showfliers=True)
    for patch, c in zip(bp["boxes"], cols, strict=True):
        patch.set_facecolor(c)
        patch.set_alpha(0.6)
    ax.set_xticks([3 * i + 0.5 for i in range(4)], periods)
    ax.set_ylabel("target SoC - SoC at departure [pp]")
    ax.set_title("EV service (grey: uncontrolled, red: controlled)")
    ax.grid(alpha=0.3)
    for j, st in enumerate(stations):
        a = axes[0, 1 + j]
        unc = ev.cases["no_control"].extra["p_evcs_kw"][st]
        a.fill_between(h, unc.min(0), unc.max(0), step="post", color="0.75",
                       label="uncontrolled (envelope)")
        _scenario_lines(a, h, plan.p_evcs_kw[st], lw=0.5, alpha=0.4)
        a.set_title(f"{st} power with control")
        a.set_xlabel("local time [h]")
        a.set_ylabel("P [kW]")
        a.legend(loc="upper right", fontsize=8)
        a.grid(alpha=0.3)
    return _save(plt, fig, path)
