"""Tables of the closed loop under faults, from the folders of ``evdispatch hil`` runs.

Every figure comes from what the runs left on disk (``report.json``, ``traces.json``), so the
tables in docs/faults.md are the runs', never copied by hand. Run::

    python -m benchmarks.hil_faults --chaos out/chaos-0616 --clean out/clean-0616 \\
        --dst out/dst-0327 out/dst-1030 --mismatch out/tight-matched out/tight-mismatch \\
        --markdown docs/faults.md

- ``--chaos`` (a run with ``--faults``) against ``--clean`` (the same day without): the
  cases' tracking and plant extremes, the ratio of the MAE, and one row per fault;
- ``--dst``: whole daylight-saving days, their slots and MAE against uncontrolled;
- ``--mismatch MATCHED PERTURBED``: the same site and plan on the site file's network and on
  a perturbed one (``--plant-mismatch``): MAE ratio and every plant step outside the limits.

Each table goes into its own section of ``--markdown`` (``faults-chaos``, ``faults-list``,
``faults-dst``, ``faults-mismatch``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

from benchmarks._markdown import write_table


def _report(folder: Path) -> dict:
    path = folder / "report.json"
    if not path.exists():
        raise SystemExit(f"{path}: no report (the run has not finished)")
    return json.loads(path.read_text())


def _traces(folder: Path) -> dict:
    return json.loads((folder / "traces.json").read_text())


def _limits(config: Path | None):
    """The voltage band of the run's site (default the bundled ``ell-sim.yaml``)."""
    from evdispatch.controller.config import load_config
    from evdispatch.paths import CONFIG_DIR

    return load_config(config or CONFIG_DIR / "ell-sim.yaml").grid.limits


def violations(trace: dict, v_min: float, v_max: float, step_s: float) -> dict:
    """Plant steps outside the voltage band or above 100 % loading: how many, the worst
    excursion of each kind and the longest run [s]."""
    bad, longest, run = [], 0, 0
    for lo, hi, load in zip(trace["v_min_pu"], trace["v_max_pu"], trace["loading_pct"],
                            strict=True):
        out = lo < v_min - 1e-9 or hi > v_max + 1e-9 or load > 100.0
        bad.append(out)
        run = run + 1 if out else 0
        longest = max(longest, run)
    return {"steps": sum(bad), "longest_s": longest * step_s,
            "v_under_pu": max(0.0, v_min - min(trace["v_min_pu"])),
            "v_over_pu": max(0.0, max(trace["v_max_pu"]) - v_max),
            "overload_pct": max(0.0, max(trace["loading_pct"]) - 100.0)}


def _case_row(name: str, r: dict, v: dict) -> list:
    return [name, f"{r['mae_kw']:.2f}", f"{r['rmse_kw']:.2f}", f"{r['max_abs_kw']:.1f}",
            f"{r['v_min_pu']:.3f}..{r['v_max_pu']:.3f}", f"{r['max_loading_pct']:.1f}",
            r.get("cycles", "-"), r.get("fallbacks", "-"), v["steps"]]


CASE_HEADER = ["run", "MAE kW", "RMSE kW", "max abs kW", "V min..max pu (plant)",
               "max loading %", "cycles", "fallbacks", "plant steps outside the limits"]


def chaos_tables(chaos: Path, clean: Path, markdown: str, command: str,
                 config: Path | None = None) -> float:
    rc, rn = _report(chaos), _report(clean)
    lim = _limits(config)
    step_s = float(rc["meta"]["step_s"])
    tc, tn = _traces(chaos), _traces(clean)
    rows = [_case_row("no faults", rn["bess_evcs"],
                      violations(tn["bess_evcs"], lim.v_min_pu, lim.v_max_pu, step_s)),
            _case_row("faults", rc["bess_evcs"],
                      violations(tc["bess_evcs"], lim.v_min_pu, lim.v_max_pu, step_s))]
    if "no_control" in rn:
        rows.append(_case_row("no control", rn["no_control"],
                              violations(tn["no_control"], lim.v_min_pu, lim.v_max_pu,
                                         step_s)))
    ratio = rc["bess_evcs"]["mae_kw"] / rn["bess_evcs"]["mae_kw"]
    write_table(markdown, "The chaos day against the same day without faults", command,
                CASE_HEADER, rows, notes=[
                    f"MAE with the faults {ratio:.2f} times the same day without them "
                    "(bound 1.5)",
                    f"{rc['meta']['day']}, {rc['meta']['hours']:g} h from "
                    f"{rc['meta']['start_local'][11:16]}, step {step_s:g} s, lock-step; "
                    f"voltage band {lim.v_min_pu}..{lim.v_max_pu} pu, loading 100 %"],
                section="faults-chaos", level=3)
    tz = dt.datetime.fromisoformat(rc["meta"]["start_local"]).tzinfo
    frows = []
    for f in rc.get("faults", []):
        start = dt.datetime.fromisoformat(f["start"]).astimezone(tz)
        what = f["kind"] + (f" {f['duration_s']:g} s" if f.get("duration_s") else "")
        frows.append([what, f.get("target") or "-", f"{start:%H:%M}",
                      "-" if f["detected_s"] is None else f"{f['detected_s']:g}",
                      f.get("detected_by") or "-",
                      "-" if f["recovered_s"] is None else f"{f['recovered_s']:g}",
                      f.get("recovered_by") or "-",
                      "-" if f.get("mae_during_kw") is None else f"{f['mae_during_kw']:.2f}",
                      f.get("limit_violations", "-")])
    write_table(markdown, "Each fault of the chaos day", command,
                ["kind", "target", "local start", "detected s", "by",
                 "recovered s (after the end)", "by", "MAE during kW", "limit violations"],
                frows, notes=["detected: from the fault's start; recovered: from its end; "
                              "limit violations: plant steps outside the band or above "
                              "100 % meanwhile"],
                section="faults-list", level=3)
    return ratio


def dst_table(folders: list[Path], markdown: str, command: str,
              config: Path | None = None) -> None:
    rows = []
    lim = _limits(config)
    for folder in folders:
        r = _report(folder)
        step_s = float(r["meta"]["step_s"])
        v = violations(_traces(folder)["bess_evcs"], lim.v_min_pu, lim.v_max_pu, step_s)
        ratio = r["bess_evcs"]["mae_kw"] / r["no_control"]["mae_kw"]
        rows.append([r["meta"]["day"], r["bess_evcs"]["slots"], f"{r['meta']['hours']:g}",
                     f"{r['bess_evcs']['mae_kw']:.2f} ({r['no_control']['mae_kw']:.1f})",
                     f"{100 * ratio:.1f} %", r["bess_evcs"]["cycles"],
                     r["bess_evcs"]["fallbacks"],
                     sum(m > 5.0 for m in r["bess_evcs"]["ev_long_enough_miss_pp"]),
                     v["steps"]])
    write_table(markdown, "The daylight-saving days, closed loop", command,
                ["day", "slots tracked", "hours", "MAE kW (uncontrolled)", "MAE ratio",
                 "cycles", "fallbacks", "long-stay EVs > 5 pp short",
                 "plant steps outside the limits"],
                rows, notes=["the whole local day, lock-step, the daemon's switch to the "
                             "day's plan at local midnight included (target: MAE ratio at "
                             "most 20 %)"],
                section="faults-dst", level=3)


def mismatch_table(matched: Path, perturbed: Path, markdown: str, command: str,
                   config: Path | None = None, section: str = "faults-mismatch") -> float:
    rm, rp = _report(matched), _report(perturbed)
    lim = _limits(config)
    step_s = float(rm["meta"]["step_s"])
    rows = []
    for name, r, folder in (("the site file's network", rm, matched),
                            ("perturbed", rp, perturbed)):
        v = violations(_traces(folder)["bess_evcs"], lim.v_min_pu, lim.v_max_pu, step_s)
        pct = r["meta"].get("plant_mismatch", {}).get("pct")
        rows.append([name + (f" +-{pct:g} %" if pct else ""),
                     f"{r['bess_evcs']['mae_kw']:.2f}", f"{r['no_control']['mae_kw']:.1f}",
                     f"{r['bess_evcs']['v_min_pu']:.4f}..{r['bess_evcs']['v_max_pu']:.4f}",
                     f"{r['bess_evcs']['max_loading_pct']:.1f}", v["steps"],
                     f"{1000 * v['v_under_pu']:.1f}", f"{v['longest_s']:g}"])
    ratio = rp["bess_evcs"]["mae_kw"] / rm["bess_evcs"]["mae_kw"]
    write_table(markdown, f"A plant that is not the model, band {lim.v_min_pu}..{lim.v_max_pu} pu",
                command,
                ["plant", "MAE kW", "uncontrolled MAE kW", "V min..max pu (plant)",
                 "max loading %", "plant steps outside the limits",
                 "worst undervoltage [1e-3 pu]", "longest excursion s"],
                rows, notes=[f"MAE on the perturbed plant {ratio:.2f} times the matched "
                             "plant's (bound 1.2)",
                             f"voltage band {lim.v_min_pu}..{lim.v_max_pu} pu; the same plan "
                             "for both runs"],
                section=section, level=3)
    return ratio


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.hil_faults")
    ap.add_argument("--chaos", type=Path, help="folder of a `hil --faults` run")
    ap.add_argument("--clean", type=Path, help="the same day without faults")
    ap.add_argument("--dst", type=Path, nargs="*", default=[], help="whole-day runs")
    ap.add_argument("--mismatch", type=Path, nargs=2, metavar=("MATCHED", "PERTURBED"))
    ap.add_argument("--config", type=Path, default=None,
                    help="site of the chaos and DST runs (default config/ell-sim.yaml)")
    ap.add_argument("--mismatch-config", type=Path, default=None,
                    help="site of the mismatch runs (default --config)")
    ap.add_argument("--mismatch-section", default="faults-mismatch",
                    help="the section of --markdown the mismatch table goes into")
    ap.add_argument("--markdown", default="docs/faults.md")
    args = ap.parse_args(argv)
    if (args.chaos is None) != (args.clean is None):
        ap.error("--chaos and --clean go together")
    command = "python -m benchmarks.hil_faults " + " ".join(sys.argv[1:] if argv is None
                                                            else argv)
    if args.chaos:
        ratio = chaos_tables(args.chaos, args.clean, args.markdown, command, args.config)
        print(f"chaos / clean MAE: {ratio:.2f}")
    if args.dst:
        dst_table(args.dst, args.markdown, command, args.config)
    if args.mismatch:
        ratio = mismatch_table(*args.mismatch, args.markdown, command,
                               args.mismatch_config or args.config, args.mismatch_section)
        print(f"perturbed / matched MAE: {ratio:.2f}")
    print(f"wrote {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
