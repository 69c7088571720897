"""``evdispatch powerflow``: table, JSON, injections CSV, sensitivities, non-convergence."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evdispatch.controller.cli import main
from evdispatch.controller.grid import sensitivity
from evdispatch.paths import CONFIG_DIR
from evdispatch.physics.loadflow import solve
from evdispatch.physics.network import nominal_injections

ELL = str(CONFIG_DIR / "ell.yaml")


def _json(capsys, *argv):
    code = main(["powerflow", "--config", ELL, "--json", *argv])
    return code, json.loads(capsys.readouterr().out)


def test_json_nominal_matches_library(capsys, ell_cfg, ell_net):
    code, out = _json(capsys)
    assert code == 0
    assert out["converged"] is True
    p, q = nominal_injections(ell_cfg, ell_net)
    res = solve(ell_net, p, q)
    assert list(out["v_pu"]) == ell_net.bus_ids
    assert list(out["i_a"]) == ell_net.branch_ids
    for i, b in enumerate(ell_net.bus_ids):
        assert out["v_pu"][b] == pytest.approx(res.v_pu[i], abs=1e-12)
        assert out["angle_deg"][b] == pytest.approx(res.angle_deg[i], abs=1e-9)
    for k, br in enumerate(ell_net.branch_ids):
        assert out["loading_pct"][br] == pytest.approx(100 * res.i_a[k] / ell_net.ampacity_a[k])
    assert out["p_gcp_kw"] == pytest.approx(float(res.p_gcp_kw))
    assert out["q_gcp_kvar"] == pytest.approx(float(res.q_gcp_kvar))
    assert out["losses_kw"] == pytest.approx(float(res.losses_kw))
    assert "dv_dp" not in out
    # nominal: loads at peak, PV at -kwp, EVCS at p_max -> the import is their sum + losses
    assert out["p_gcp_kw"] == pytest.approx(20 + 5 - 13 - 16 - 13.2 + 172.5 + 44 + out["losses_kw"])


def test_json_sensitivities(capsys, ell_cfg, ell_net):
    code, out = _json(capsys, "--sensitivities")
    assert code == 0
    p, q = nominal_injections(ell_cfg, ell_net)
    s = sensitivity.compute(ell_net, solve(ell_net, p, q).v)
    b06 = ell_net.bus_index("B06")
    assert set(out["dv_dp"]) == set(ell_net.bus_ids)
    assert out["dv_dp"]["B06"]["B06"] == pytest.approx(s.dv_dp[b06, b06])
    assert out["dv_dq"]["B05"]["B06"] == pytest.approx(s.dv_dq[ell_net.bus_index("B05"), b06])
    assert out["dpgcp_dp"]["B06"] == pytest.approx(s.dpgcp_dp[b06])
    assert out["dpgcp_dq"]["B06"] == pytest.approx(s.dpgcp_dq[b06])
    assert out["dv_dp"]["B06"]["B01"] == 0.0


def test_injections_csv(tmp_path, capsys, ell_net):
    csv = tmp_path / "inj.csv"
    csv.write_text("bus,p_kw,q_kvar\nB06,100,10\nB06,50,0\nB12,-80,5\n")
    code, out = _json(capsys, "--injections", str(csv))
    assert code == 0
    p = np.zeros(ell_net.n_bus)
    q = np.zeros(ell_net.n_bus)
    p[ell_net.bus_index("B06")], q[ell_net.bus_index("B06")] = 150, 10
    p[ell_net.bus_index("B12")], q[ell_net.bus_index("B12")] = -80, 5
    res = solve(ell_net, p, q)
    assert out["p_gcp_kw"] == pytest.approx(float(res.p_gcp_kw))
    assert out["v_pu"]["B12"] == pytest.approx(res.v_pu[ell_net.bus_index("B12")])


def test_bad_injections_file_exit_2(tmp_path, capsys):
    csv = tmp_path / "bad.csv"
    csv.write_text("bus,p_kw,q_kvar\nB99,1,0\nB02,abc,0\n")
    code = main(["powerflow", "--config", ELL, "--injections", str(csv)])
    assert code == 2
    err = capsys.readouterr().err
    assert "unknown bus 'B99'" in err and "p_kw='abc' is not a number" in err
    csv.write_text("bus,p\nB02,1\n")
    assert main(["powerflow", "--config", ELL, "--injections", str(csv)]) == 2
    assert "missing column(s) p_kw, q_kvar" in capsys.readouterr().err
    csv.write_text("bus,p_kw,q_kvar\nB05,,0\n")  # an empty cell is not a zero
    assert main(["powerflow", "--config", ELL, "--injections", str(csv)]) == 2
    assert "p_kw is empty" in capsys.readouterr().err


@pytest.mark.parametrize("as_json", [False, True])
def test_non_convergence_exit_1_without_result(tmp_path, capsys, as_json):
    csv = tmp_path / "huge.csv"
    csv.write_text("bus,p_kw,q_kvar\nB06,9000,0\n")
    argv = ["powerflow", "--config", ELL, "--injections", str(csv)] + (
        ["--json"] if as_json else []
    )
    assert main(argv) == 1
    cap = capsys.readouterr()
    assert "did not converge" in cap.err
    if as_json:
        out = json.loads(cap.out)
        assert out["converged"] is False and "v_pu" not in out
    else:
        assert cap.out == ""


def test_table_marks_over_limits(tmp_path, capsys):
    csv = tmp_path / "over.csv"
    csv.write_text("bus,p_kw,q_kvar\nB06,700,0\n")  # > 560 A in the EVCS1 cable, V < 0.95
    assert main(["powerflow", "--config", ELL, "--injections", str(csv), "--sensitivities"]) == 0
    out = capsys.readouterr().out
    assert "converged" in out
    row = next(line for line in out.splitlines() if line.startswith("L05-06"))
    assert "OVER LIMIT" in row
    assert "< v_min" in next(line for line in out.splitlines() if line.startswith("B06"))
    assert "dV/dP [pu/kW]" in out and "dPgcp/dP" in out
    assert "-0.000e+00" not in out


def test_table_nominal(capsys):
    assert main(["powerflow", "--config", ELL]) == 0
    out = capsys.readouterr().out
    assert "GCP (B01): p_gcp_kw = " in out
    assert "OVER LIMIT" not in out
