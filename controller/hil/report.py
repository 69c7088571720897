"""``report.md``, ``report.html`` and the PNG plots of an ``evdispatch hil`` run (local clock
time, zone named)."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.dates as mdates  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from evdispatch.controller.hil.metrics import case_report, slot_means  # noqa: E402
from evdispatch.messages import PlanMessage  # noqa: E402

COLORS = {"no_control": "tab:gray", "bess": "tab:blue", "bess_evcs": "tab:green"}
#: Different shapes, so that cases landing on the same point stay visible.
MARKERS = {"no_control": "s", "bess": "^", "bess_evcs": "o"}
KEYS = ("mae_kw", "rmse_kw", "max_abs_kw", "energy_error_kwh", "v_min_pu", "v_max_pu",
        "max_loading_pct", "solve_ms_p50", "solve_ms_p99")


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3f}" if abs(x) < 10 else f"{x:.1f}"


def _time_axis(ax, tz) -> None:
    ax.xaxis.set_major_formatter(mdates.DateFormatter("%H:%M", tz=tz))
    ax.set_xlabel(f"local time ({tz})")
    ax.grid(alpha=0.3)


def _mark_faults(ax, faults) -> None:
    """Shade each fault's time (start to end, or to recovery) and name it at the top."""
    for i, f in enumerate(faults or ()):
        t0 = pd.Timestamp(f["start"])
        t1 = pd.Timestamp(f.get("recovered_at") or f.get("end") or f["start"])
        t1 = max(t1, t0 + pd.Timedelta(seconds=60))  # an instant fault stays visible
        ax.axvspan(t0, t1, color="tab:red", alpha=0.15, lw=0)
        ax.annotate(f"{f['kind']} {f['target'] or ''}".strip(), (t0, 1.0 - 0.06 * (i % 4)),
                    xycoords=("data", "axes fraction"), fontsize=6, color="tab:red",
                    va="top")


def write(out, cfg, plan, traces, report, meta) -> None:
    """Write report.md and the plots into ``out``."""
    tz = cfg.tz
    faults = report.get("faults") if isinstance(report.get("faults"), list) else None
    # GCP power against the plan
    fig, ax = plt.subplots(figsize=(11, 4.5))
    t0 = pd.Timestamp(plan.t0)
    tp = [t0 + pd.Timedelta(seconds=k * plan.dt_s) for k in range(len(plan.p_dp_kw) + 1)]
    t_lo, t_hi = min(tr.t[0] for tr in traces.values()), max(tr.t[-1] for tr in traces.values())
    ax.step(tp, [*plan.p_dp_kw, plan.p_dp_kw[-1]], where="post", color="k", lw=1.6,
            label="dispatch plan (5-min)")
    for case, tr in traces.items():
        starts, meas, _ = slot_means(tr, plan)
        ax.step(list(starts) + [starts[-1] + pd.Timedelta(seconds=plan.dt_s)] if len(starts)
                else [], [*meas, meas[-1]] if len(meas) else [], where="post",
                color=COLORS[case], lw=1.0, label=f"GCP 5-min mean, {case}")
    ax.set_xlim(t_lo, t_hi)
    _mark_faults(ax, faults)
    ax.set_ylabel("GCP active power, import > 0 [kW]")
    ax.set_title(f"{meta['site']} {meta['day']}: GCP power against the plan")
    _time_axis(ax, tz)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(out / "gcp_vs_plan.png", dpi=110)
    plt.close(fig)
    # tracking error per slot
    fig, ax = plt.subplots(figsize=(11, 4))
    for case, tr in traces.items():
        starts, meas, ref = slot_means(tr, plan)
        ax.plot(starts, meas - ref, ".-", ms=3, lw=0.8, color=COLORS[case],
                label=f"{case} (MAE {_fmt(report[case]['mae_kw'])} kW)")
    ax.axhline(0, color="k", lw=0.6)
    _mark_faults(ax, faults)
    ax.set_ylabel("5-min mean GCP power - plan [kW]")
    ax.set_title("Tracking error of the plan's 5-min energy (as mean power)")
    _time_axis(ax, tz)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "tracking_error.png", dpi=110)
    plt.close(fig)
    # BESS SoC
    fig, ax = plt.subplots(figsize=(11, 4))
    for case, tr in traces.items():
        for i, (bid, soc) in enumerate(sorted(tr.soc.items())):
            ax.plot(tr.t, soc, color=COLORS[case], ls=("-", "--", ":")[i % 3], lw=1.0,
                    label=f"{bid}, {case}")
    for b in cfg.resources.bess:
        ax.axhline(b.soc_min, color="r", lw=0.5, ls=":")
        ax.axhline(b.soc_max, color="r", lw=0.5, ls=":")
    ax.set_ylabel("BESS state of charge [-]")
    ax.set_title("BESS SoC (red dotted: SoC window)")
    _time_axis(ax, tz)
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(out / "bess_soc.png", dpi=110)
    plt.close(fig)
    # EV SoC at departure against target
    fig, ax = plt.subplots(figsize=(7, 6))
    for case, tr in traces.items():
        if not tr.evs:
            continue
        tgt = np.array([e["soc_target"] for e in tr.evs])
        dep = np.array([e["soc_departure"] for e in tr.evs])
        ok = np.array([e["long_enough"] for e in tr.evs])
        mk = MARKERS[case]
        if ok.any():
            ax.scatter(tgt[ok], dep[ok], color=COLORS[case], marker=mk, s=30, alpha=0.7,
                       label=f"{case}")
        if (~ok).any():
            ax.scatter(tgt[~ok], dep[~ok], facecolors="none", edgecolors=COLORS[case],
                       marker=mk, s=30, label=f"{case} (too short a stay)")
    ax.plot([0, 1], [0, 1], "k", lw=0.8)
    ax.plot([0, 1], [-0.05, 0.95], "k:", lw=0.8, label="target - 5 pp")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("EV target SoC [-]")
    ax.set_ylabel("EV SoC at departure [-]")
    ax.set_title("Departed EVs: SoC at departure against target\n(hollow: stay shorter "
                 "than 1.5x its charging time + 5 min)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "ev_soc_departure.png", dpi=110)
    plt.close(fig)
    # solver times
    fig, ax = plt.subplots(figsize=(8, 4))
    data = {c: tr.solve_ms for c, tr in traces.items() if tr.solve_ms}
    for case, ms in data.items():
        ax.hist(ms, bins=40, alpha=0.6, color=COLORS[case], label=f"{case} (p50 "
                f"{np.percentile(ms, 50):.0f} ms, p99 {np.percentile(ms, 99):.0f} ms)")
    ax.set_xlabel("cycle solve time (estimate + forecast + MPC), wall clock [ms]")
    ax.set_ylabel("cycles")
    ax.set_title("Controller solve time per 30-s cycle")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "solve_ms.png", dpi=110)
    plt.close(fig)
    # report.md
    lines = [f"# HIL run: {meta['site']}, {meta['day']}", "",
             f"Local start {meta['start_local']}, {meta['hours']} h, "
             + ("lock-step" if meta.get("speed", "max") == "max" else
                f"speed {meta['speed']:g}x, every part its own process")
             + f" (plant step {meta['step_s']} s, controller period {meta['period_s']} s). "
             f"EV sessions replayed: "
             + "; ".join(f"{k}: {v} ({meta['ev_sessions'][k]} sessions)"
                         for k, v in meta["ev_replay"].items()) + ".", "",
             "| case | " + " | ".join(KEYS) + " | EVs departed | EVs missing target > 5 pp "
             "(long stays) |",
             "|---" * (len(KEYS) + 3) + "|"]
    cases = {c: r for c, r in report.items() if c in traces}
    for case, r in cases.items():
        miss = [m for m in r["ev_long_enough_miss_pp"] if m > 5]
        lines.append(f"| {case} | " + " | ".join(_fmt(r[k]) for k in KEYS)
                     + f" | {len(r['ev_target_miss_pp'])} | {len(miss)} of "
                     f"{len(r['ev_long_enough_miss_pp'])} |")
    if "no_control" in report and "bess_evcs" in report and report["no_control"]["mae_kw"]:
        ratio = report["bess_evcs"]["mae_kw"] / report["no_control"]["mae_kw"]
        lines += ["", f"Tracking MAE with BESS + EVCS = {100 * ratio:.1f} % of the "
                  "uncontrolled MAE."]
    if faults:
        lines += ["", "Faults (bess_evcs case; detected from the start, recovered from the end "
                  "of each fault, seconds of simulated time):", "",
                  "| kind | target | start | detected s | recovered s | fallback | "
                  "MAE during kW | limit violations |", "|---|---|---|---|---|---|---|---|"]
        for f in faults:
            lines.append(f"| {f['kind']} | {f['target'] or ''} | "
                         f"{pd.Timestamp(f['start']).tz_convert(tz):%H:%M:%S} | "
                         f"{_fmt(f['detected_s'])} | {_fmt(f['recovered_s'])} | "
                         f"{'; '.join(f['fallback'])} | {_fmt(f['mae_during_kw'])} | "
                         f"{f['limit_violations']} |")
    if meta.get("plant_mismatch"):
        pm = meta["plant_mismatch"]
        lines += ["", f"Plant network perturbed within +-{pm['pct']:g} % (seed {pm['seed']}); "
                  "the controller kept the site file's model (factors in report.json meta)."]
    lines += ["", "Tracking: 5-min mean GCP power of the plant against the plan's slot power "
              "(energy error = sum of |slot energy error|). Voltages and loading: plant truth "
              "at every step. Plots: gcp_vs_plan.png, tracking_error.png, bess_soc.png, "
              "ev_soc_departure.png, solve_ms.png."]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    write_html(out, meta, report, lines)


PLOTS = (("gcp_vs_plan", "GCP power against the plan"),
         ("tracking_error", "Tracking error per slot"), ("bess_soc", "BESS state of charge"),
         ("ev_soc_departure", "EV SoC at departure against target"),
         ("solve_ms", "Controller solve time"))


def write_html(out, meta, report, md_lines) -> None:
    """``report.html``: one self-contained page (the plots inline as data URIs, the table of
    ``report.md``, the whole ``report.json``), readable from disk with no server."""
    import base64
    import html
    import json

    def cells(line: str) -> list[str]:
        return [c.strip() for c in line.strip().strip("|").split("|")]

    table = [ln for ln in md_lines if ln.startswith("|")]
    head, body = cells(table[0]), [cells(ln) for ln in table[2:]]
    rows = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                   for r in body)
    text = [html.escape(ln) for ln in md_lines if ln and not ln.startswith(("|", "#"))]
    figs = []
    for name, title in PLOTS:
        png = out / f"{name}.png"
        if png.exists():
            data = base64.b64encode(png.read_bytes()).decode()
            figs.append(f'<figure><img alt="{html.escape(title)}" '
                        f'src="data:image/png;base64,{data}"><figcaption>'
                        f"{html.escape(title)}</figcaption></figure>")
    title = html.escape(f"HIL run: {meta['site']}, {meta['day']}")
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ font: 14px/1.45 system-ui, sans-serif; margin: 24px; color: #1d2330; }}
table {{ border-collapse: collapse; font-variant-numeric: tabular-nums; }}
th, td {{ border: 1px solid #d9dde3; padding: 3px 7px; text-align: right; }}
th:first-child, td:first-child {{ text-align: left; }}
th {{ background: #f3f4f6; font-weight: 600; }}
figure {{ margin: 18px 0; }} img {{ max-width: 100%; }}
figcaption {{ color: #6b7280; }} pre {{ background: #f6f7f9; padding: 8px; overflow: auto; }}
</style></head><body>
<h1>{title}</h1>
<p>{text[0] if text else ""}</p>
<table><thead><tr>{"".join(f"<th>{html.escape(h)}</th>" for h in head)}</tr></thead>
<tbody>{rows}</tbody></table>
{"".join(f"<p>{t}</p>" for t in text[1:])}
{"".join(figs)}
<details><summary>report.json</summary><pre>{html.escape(json.dumps(report, indent=1), quote=False)}</pre>
</details>
</body></html>
"""
    (out / "report.html").write_text(page, encoding="utf-8")


def write_outputs(out: Path, cfg, plan: PlanMessage, traces: dict, meta: dict) -> dict:
    """``report.json``, ``traces.json``, ``report.md`` and the plots of ``traces`` (case ->
    :class:`CaseTrace`) into ``out``; returns the report (case -> metrics)."""
    from evdispatch.controller.hil.faults import fault_metrics

    report = {case: case_report(tr, plan) for case, tr in traces.items()}
    for case, tr in traces.items():
        if "faults" in tr.extra:
            report[case]["faults"] = [{**f, **fault_metrics(f, tr, plan, cfg.grid.limits)}
                                      for f in tr.extra["faults"]]
    controlled = [c for c in ("bess_evcs", "bess") if "faults" in report.get(c, {})]
    top = {"faults": report[controlled[0]]["faults"]} if controlled else {}
    (out / "report.json").write_text(json.dumps({**report, **top, "meta": meta}, indent=1,
                                                default=str))
    (out / "traces.json").write_text(json.dumps({c: tr.to_json() for c, tr in traces.items()}))
    write(out, cfg, plan, traces, {**report, **top}, meta)
    return report
