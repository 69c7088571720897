"""``evdispatch powerflow``: one load flow of a site, as a table or as JSON.

Exit codes: 0 converged, 1 the load flow did not converge (no result is printed),
2 invalid configuration or injections file.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from evdispatch.errors import DataError

if TYPE_CHECKING:  # the numerical stack is imported when the command runs
    import numpy as np

    from evdispatch.physics.network import Network

NOMINAL_HELP = (
    "Without --injections every resource is at its nominal value: loads at p_peak_kw "
    "(q_peak_kvar or 0), PV at -kwp (full output), BESS at 0, EVCS at p_max_kw."
)


def add_parser(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "powerflow",
        help="run a Newton-Raphson load flow of the site network",
        description="Run a load flow of the site network and print bus voltages, branch "
        "currents and the GCP power. " + NOMINAL_HELP + " Powers are in the load convention "
        "(positive = consumption/charging; GCP power > 0 = import). Exit status 1 if the load "
        "flow does not converge.",
    )
    parser.add_argument("--config", required=True, help="site configuration YAML")
    parser.add_argument(
        "--injections",
        metavar="CSV",
        help="CSV with columns bus,p_kw,q_kvar (load convention; rows of one bus add up; "
        "unlisted buses inject 0)",
    )
    parser.add_argument(
        "--sensitivities",
        action="store_true",
        help="also print the voltage sensitivities dV/dP, dV/dQ [pu per kW/kvar] and the GCP "
        "sensitivities dPgcp/dP, dPgcp/dQ",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)
    return parser


def read_injections(path: str | Path, net: Network) -> tuple[np.ndarray, np.ndarray]:
    """Per-bus ``p_kw``, ``q_kvar`` from a CSV with columns ``bus,p_kw,q_kvar``.

    Raises
    ------
    DataError
        Missing file or column, unknown bus, non-numeric value (all problems at once).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise DataError(f"{path}: cannot read injections file: {exc.strerror}") from None
    reader = csv.DictReader(text.splitlines())
    cols = [c.strip() for c in (reader.fieldnames or [])]
    missing = [c for c in ("bus", "p_kw", "q_kvar") if c not in cols]
    if missing:
        raise DataError(
            f"{path}: missing column(s) {', '.join(missing)} (expected header bus,p_kw,q_kvar)"
        )
    import numpy as np

    p = np.zeros(net.n_bus)
    q = np.zeros(net.n_bus)
    problems = []
    for line_no, row in enumerate(reader, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in row.items()}
        bus = row.get("bus", "")
        try:
            i = net.bus_index(bus)
        except KeyError:
            problems.append(f"{path}:{line_no}: unknown bus {bus!r}")
            continue
        for name, arr in (("p_kw", p), ("q_kvar", q)):
            raw = row.get(name, "")
            if not raw:
                problems.append(f"{path}:{line_no}: {name} is empty (write 0 for none)")
                continue
            try:
                val = float(raw)
            except ValueError:
                problems.append(f"{path}:{line_no}: {name}={raw!r} is not a number")
                continue
            if not math.isfinite(val):
                problems.append(f"{path}:{line_no}: {name}={raw!r} is not finite")
                continue
            arr[i] += val
    if problems:
        raise DataError("invalid injections file:\n  " + "\n  ".join(problems))
    return p, q


def run(args) -> int:
    from evdispatch.controller.config import load_config
    from evdispatch.controller.grid import sensitivity
    from evdispatch.physics import loadflow
    from evdispatch.physics.network import build_network, nominal_injections

    cfg = load_config(args.config)
    net = build_network(cfg)
    if args.injections:
        p_kw, q_kvar = read_injections(args.injections, net)
    else:
        p_kw, q_kvar = nominal_injections(cfg, net)
    res = loadflow.solve(net, p_kw, q_kvar)
    if not bool(res.converged):
        msg = (
            f"load flow did not converge after {int(res.iterations)} iterations "
            f"(largest power mismatch {float(res.max_mismatch_kva):.3g} kVA): no result"
        )
        if args.json:
            print(json.dumps({"converged": False, "iterations": int(res.iterations), "error": msg}))
        print(f"evdispatch powerflow: {msg}", file=sys.stderr)
        return 1
    sens = sensitivity.compute(net, res.v) if args.sensitivities else None
    if sens is not None:  # print 0, not -0
        for a in (sens.dv_dp, sens.dv_dq, sens.dpgcp_dp, sens.dpgcp_dq):
            a += 0.0
    if args.json:
        print(json.dumps(_as_json(net, res, sens), indent=1))
    else:
        print(_as_table(cfg, net, res, sens))
    return 0


def _loading_pct(net: Network, res) -> np.ndarray:
    return 100.0 * res.i_a / net.ampacity_a


def _as_json(net: Network, res, sens) -> dict:
    ids = net.bus_ids
    out = {
        "converged": True,
        "iterations": int(res.iterations),
        "v_pu": {b: float(x) for b, x in zip(ids, res.v_pu, strict=True)},
        "angle_deg": {b: float(x) for b, x in zip(ids, res.angle_deg, strict=True)},
        "i_a": {b: float(x) for b, x in zip(net.branch_ids, res.i_a, strict=True)},
        "loading_pct": {
            b: float(x) for b, x in zip(net.branch_ids, _loading_pct(net, res), strict=True)
        },
        "p_gcp_kw": float(res.p_gcp_kw),
        "q_gcp_kvar": float(res.q_gcp_kvar),
        "losses_kw": float(res.losses_kw),
    }
    if sens is not None:

        def mat(a):
            return {
                bi: {bl: float(a[i, j]) for j, bl in enumerate(ids)} for i, bi in enumerate(ids)
            }

        out["dv_dp"] = mat(sens.dv_dp)
        out["dv_dq"] = mat(sens.dv_dq)
        out["dpgcp_dp"] = {b: float(x) for b, x in zip(ids, sens.dpgcp_dp, strict=True)}
        out["dpgcp_dq"] = {b: float(x) for b, x in zip(ids, sens.dpgcp_dq, strict=True)}
    return out


def _as_table(cfg, net: Network, res, sens) -> str:
    lim = cfg.grid.limits
    lines = [f"Load flow converged in {int(res.iterations)} iterations."]
    lines.append("")
    lines.append(f"{'bus':<10} {'kV':>7} {'v_pu':>8} {'angle_deg':>10}")
    for i, b in enumerate(net.bus_ids):
        v = float(res.v_pu[i])
        flag = ""
        if v < lim.v_min_pu:
            flag = f"  < v_min {lim.v_min_pu}"
        elif v > lim.v_max_pu:
            flag = f"  > v_max {lim.v_max_pu}"
        lines.append(
            f"{b:<10} {net.bus_kv[i]:>7.3f} {v:>8.4f} {float(res.angle_deg[i]):>10.3f}{flag}"
        )
    lines.append("")
    lines.append(f"{'branch':<10} {'from':<6} {'to':<6} {'i_a':>9} {'limit_a':>9} {'loading_%':>9}")
    load = _loading_pct(net, res)
    for k, br in enumerate(net.branch_ids):
        flag = "  OVER LIMIT" if load[k] > 100.0 else ""
        lines.append(
            f"{br:<10} {net.bus_ids[net.branch_from[k]]:<6} {net.bus_ids[net.branch_to[k]]:<6} "
            f"{float(res.i_a[k]):>9.2f} {float(net.ampacity_a[k]):>9.1f} {load[k]:>9.1f}{flag}"
        )
    lines.append("")
    s_kva = math.hypot(float(res.p_gcp_kw), float(res.q_gcp_kvar))
    flag = "  OVER LIMIT" if s_kva > lim.gcp_s_max_kva else ""
    lines.append(
        f"GCP ({net.bus_ids[net.slack]}): p_gcp_kw = {float(res.p_gcp_kw):.3f}, "
        f"q_gcp_kvar = {float(res.q_gcp_kvar):.3f}, |s| = {s_kva:.3f} kVA "
        f"(limit {lim.gcp_s_max_kva}){flag}; losses_kw = {float(res.losses_kw):.3f}"
    )
    if sens is not None:
        for name, a in (("dV/dP [pu/kW]", sens.dv_dp), ("dV/dQ [pu/kvar]", sens.dv_dq)):
            lines.append("")
            lines.append(f"{name}: row = bus whose voltage changes, column = bus of the load")
            lines.append(f"{'':<8}" + "".join(f"{b:>11}" for b in net.bus_ids))
            for i, b in enumerate(net.bus_ids):
                lines.append(f"{b:<8}" + "".join(f"{a[i, j]:>11.3e}" for j in range(net.n_bus)))
        lines.append("")
        lines.append(f"{'bus':<10} {'dPgcp/dP':>10} {'dPgcp/dQ':>10}")
        for i, b in enumerate(net.bus_ids):
            lines.append(f"{b:<10} {sens.dpgcp_dp[i]:>10.5f} {sens.dpgcp_dq[i]:>10.5f}")
    return "\n".join(lines)
