"""State estimator against the true load flow of the ELL network (the plant's physics)."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest

from evdispatch.controller.realtime.estimator import (
    EstimatorOptions,
    GridEstimator,
    pseudo_injections,
    zero_injection_buses,
)
from evdispatch.messages import GridState, Phasor, PmuMeasurement, decode, encode
from evdispatch.physics import loadflow
from evdispatch.sim_devices.plant import Plant, PlantState

T0 = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)
DEVICES = {"BESS1": (50.0, 10.0), "BESS2": (-10.0, 0.0), "EVCS1": (100.0, 0.0),
           "EVCS2": (20.0, 0.0)}
UNC = {"L1-ELLA": (15.0, 3.0), "L2-ELLB": (4.0, 1.0), "PV1": (-10.0, 0.0),
       "PV2": (-12.0, 0.0), "PV3": (-9.0, 0.0)}
PMU_BUSES = ("B01", "B02", "B03", "B04")


def _truth(cfg, net):
    p = np.zeros(net.n_bus)
    q = np.zeros(net.n_bus)
    for rid, (pk, qk) in {**DEVICES, **UNC}.items():
        k = net.resource_bus[rid]
        p[k] += pk
        q[k] += qk
    res = loadflow.solve(net, p, q)
    assert res.all_converged
    state = PlantState(t=T0, bus_ids=list(net.bus_ids), v=res.v, p_kw=p, q_kvar=q,
                       p_gcp_kw=float(res.p_gcp_kw), q_gcp_kvar=float(res.q_gcp_kvar),
                       losses_kw=float(res.losses_kw), i_a=res.i_a, converged=True, parts_kw={})
    return state, p, q


def _pmus(cfg, net, state, rng=None, sigma_v=0.0, sigma_i_frac=0.0, with_current=True):
    """PMU messages as the plant would stream them (volts and amps, the plant's currents)."""
    plant = Plant(cfg, clock=None, net=net)
    out = {}
    for bus in PMU_BUSES:
        k = net.bus_index(bus)
        v = complex(state.v[k])
        if rng is not None:
            v += sigma_v * complex(rng.standard_normal(), rng.standard_normal())
        v_base = net.bus_kv[k] * 1e3 / math.sqrt(3.0)
        phasors = [Phasor(name="V1", mag=abs(v) * v_base, angle_rad=float(np.angle(v)))]
        if with_current:
            i_c = plant.gcp_current_a(state) if k == net.slack else \
                plant.branch_current_a(state, bus)
            if rng is not None:
                i_c += sigma_i_frac * abs(i_c) * complex(rng.standard_normal(),
                                                         rng.standard_normal())
            phasors.append(Phasor(name="I1", mag=abs(i_c), angle_rad=float(np.angle(i_c))))
        out[bus] = PmuMeasurement(device=f"PMU-{bus}", valid=True, bus=bus, measured_at=T0,
                                  f_hz=50.0, v_pu=abs(v), v_angle_rad=float(np.angle(v)),
                                  phasors=phasors)
    return out


def _pseudo(cfg, net, unc_error_frac=0.0, rng=None):
    p_unc = np.zeros(net.n_bus)
    q_unc = np.zeros(net.n_bus)
    for rid, (pk, qk) in UNC.items():
        err = 1.0 + (unc_error_frac * rng.standard_normal() if rng is not None else 0.0)
        p_unc[net.resource_bus[rid]] += pk * err
        q_unc[net.resource_bus[rid]] += qk * err
    return pseudo_injections(cfg, net, DEVICES, p_unc, q_unc, pmu_buses=PMU_BUSES)


def _with_phasor(msg: PmuMeasurement, name: str, factor: complex) -> PmuMeasurement:
    phasors = []
    for ph in msg.phasors:
        if ph.name == name:
            z = ph.mag * np.exp(1j * ph.angle_rad) * factor
            ph = Phasor(name=name, mag=abs(z), angle_rad=float(np.angle(z)))
        phasors.append(ph)
    upd = {"phasors": phasors}
    if name == "V1":
        z = msg.v_pu * np.exp(1j * msg.v_angle_rad) * factor
        upd.update(v_pu=abs(z), v_angle_rad=float(np.angle(z)))
    return msg.model_copy(update=upd)


def test_exact_measurements_give_the_load_flow(ell_cfg, ell_net):
    state, p, q = _truth(ell_cfg, ell_net)
    est = GridEstimator(ell_cfg, ell_net).estimate(_pmus(ell_cfg, ell_net, state),
                                                   _pseudo(ell_cfg, ell_net))
    assert est.valid and est.observable and est.removed == ()
    assert np.max(np.abs(est.v - state.v)) < 1e-6
    assert est.p_gcp_kw == pytest.approx(state.p_gcp_kw, abs=0.01)
    assert est.q_gcp_kvar == pytest.approx(state.q_gcp_kvar, abs=0.01)
    pq = ell_net.pq
    assert np.max(np.abs(est.p_kw[pq] - p[pq])) < 0.05
    assert np.max(np.abs(est.i_a - state.i_a)) < 0.05
    assert est.residual < 1e-6
    assert est.dof > 0


def test_noisy_measurements_stay_within_their_accuracy(ell_cfg, ell_net):
    rng = np.random.default_rng(7)
    state, _, _ = _truth(ell_cfg, ell_net)
    o = EstimatorOptions()
    errs, chi = [], []
    estimator = GridEstimator(ell_cfg, ell_net, o)
    for _ in range(20):
        pmu = _pmus(ell_cfg, ell_net, state, rng, sigma_v=o.sigma_v_pu,
                    sigma_i_frac=o.sigma_i_frac)
        est = estimator.estimate(pmu, _pseudo(ell_cfg, ell_net, 0.1, rng))
        assert est.valid and est.removed == ()
        errs.append(est.p_gcp_kw - state.p_gcp_kw)
        assert np.max(np.abs(est.v - state.v)) < 4 * o.sigma_v_pu
        chi.append(est.residual / est.dof)
    # the GCP current at 2e-3 of ~170 kW: about 0.5 kW per component
    assert np.sqrt(np.mean(np.square(errs))) < 2.0
    assert 0.2 < np.mean(chi) < 3.0


@pytest.mark.parametrize(("bus", "channel", "factor"), [
    ("B03", "V1", 1.03),
    ("B02", "I1", 1.0 + 0.15j),
    ("B01", "I1", 0.8),
])
def test_one_gross_error_is_identified_and_removed(ell_cfg, ell_net, bus, channel, factor):
    state, _, _ = _truth(ell_cfg, ell_net)
    pmu = _pmus(ell_cfg, ell_net, state)
    pmu[bus] = _with_phasor(pmu[bus], channel, factor)
    est = GridEstimator(ell_cfg, ell_net).estimate(pmu, _pseudo(ell_cfg, ell_net))
    expected = f"PMU-{bus}:{'V' if channel == 'V1' else channel}"
    assert est.removed == (expected,)
    # not averaged in: once removed, the estimate is the truth again
    assert np.max(np.abs(est.v - state.v)) < 1e-5
    assert est.p_gcp_kw == pytest.approx(state.p_gcp_kw, abs=0.1)


def test_without_bad_data_removal_the_error_is_smeared(ell_cfg, ell_net):
    state, _, _ = _truth(ell_cfg, ell_net)
    pmu = _pmus(ell_cfg, ell_net, state)
    pmu["B03"] = _with_phasor(pmu["B03"], "V1", 1.03)
    est = GridEstimator(ell_cfg, ell_net, EstimatorOptions(max_removals=0)).estimate(
        pmu, _pseudo(ell_cfg, ell_net))
    assert est.removed == ()
    assert np.max(np.abs(est.v - state.v)) > 1e-3


def test_not_observable_without_voltage_or_pseudo(ell_cfg, ell_net):
    state, _, _ = _truth(ell_cfg, ell_net)
    estimator = GridEstimator(ell_cfg, ell_net)
    # PMU voltages only, no currents and no pseudo-measurements: the feeders are unknown
    est = estimator.estimate(_pmus(ell_cfg, ell_net, state, with_current=False), {})
    assert not est.observable and not est.valid
    assert "not observable" in est.detail
    msg = est.to_message(seq=3)
    assert isinstance(msg, GridState) and msg.valid is False and msg.observable is False
    # with the pseudo-measurements the same PMUs suffice
    est = estimator.estimate(_pmus(ell_cfg, ell_net, state, with_current=False),
                             _pseudo(ell_cfg, ell_net))
    assert est.observable and est.valid
    assert np.max(np.abs(est.v - state.v)) < 1e-5


def test_state_grid_message_round_trips(ell_cfg, ell_net):
    state, _, _ = _truth(ell_cfg, ell_net)
    pmu = _pmus(ell_cfg, ell_net, state)
    pmu["B03"] = _with_phasor(pmu["B03"], "V1", 1.03)
    est = GridEstimator(ell_cfg, ell_net).estimate(pmu, _pseudo(ell_cfg, ell_net))
    msg = decode(encode(est.to_message(seq=5)), GridState)
    assert msg.valid and msg.bus_ids == list(ell_net.bus_ids)
    assert msg.v_pu == pytest.approx(list(np.abs(state.v)), abs=1e-5)
    assert msg.p_gcp_kw == pytest.approx(state.p_gcp_kw, abs=0.1)
    assert msg.removed == ["PMU-B03:V"]
    assert msg.measured_at == T0 and msg.dof == est.dof


def test_pseudo_injections_sum_devices_and_forecast(ell_cfg, ell_net):
    ps = _pseudo(ell_cfg, ell_net)
    assert set(ps) == {"B06", "B07", "B08", "B09", "B10", "B11", "B12"}
    assert ps["B06"].p_kw == pytest.approx(100.0)
    assert ps["B07"].p_kw == pytest.approx(-10.0)
    # a stale device counts 0 with its rating as uncertainty
    stale = pseudo_injections(ell_cfg, ell_net, {**DEVICES, "BESS1": None})
    assert stale["B12"].p_kw == 0.0 and stale["B12"].sigma_kva >= 150.0
    zero = [ell_net.bus_ids[k] for k in zero_injection_buses(ell_net)]
    assert zero == ["B04", "B05"]
