"""IEC 61851 in the MPC and the envelope: an AC plug's limit is 0 or at least 6 A per phase,
at most ``max_active_plugs`` plugs of a station charge at once."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evdispatch.controller.config import SiteConfig
from evdispatch.controller.realtime.envelope import SafetyEnvelope
from evdispatch.controller.realtime.estimator import exact_estimate
from evdispatch.controller.realtime.mpc import Mpc, MpcOptions
from evdispatch.controller.realtime.snapshot import Snapshot
from evdispatch.controller.realtime.types import MpcInputs, PlanView, PlugInput
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint, PlugState
from evdispatch.physics.network import build_network
from tests.realtime.test_mpc import small_cfg

T = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)
#: 6 A x 3 phases x 230 V
P_MIN_KW = 4.14


def ac_cfg(n_plugs: int = 1, max_active: int | None = None, station_kw: float = 66.0,
           phases: int | None = 3) -> SiteConfig:
    """test_mpc's feeder (one LV bus behind a stiff cable) with a load and one station of
    22-kW AC plugs, no BESS."""
    plug = {"p_max_kw": 22.0} if phases is None else {"p_max_kw": 22.0, "phases": phases}
    site = small_cfg().model_dump(mode="json", by_alias=True, exclude_none=True)
    site["resources"] = {
        "loads": [{"id": "L", "bus": "B2", "p_peak_kw": 100}],
        "evcs": [{"id": "EV", "bus": "B2", "max_active_plugs": max_active or n_plugs,
                  "p_max_kw": station_kw,
                  "plugs": [{"id": f"P{i + 1}", **plug} for i in range(n_plugs)]}]}
    return SiteConfig.model_validate(site)


def test_the_minimum_is_six_amperes_per_phase():
    cfg = ac_cfg()
    assert cfg.resources.evcs[0].plugs[0].p_min_kw == pytest.approx(P_MIN_KW)
    assert ac_cfg(phases=1).resources.evcs[0].plugs[0].p_min_kw == pytest.approx(1.38)
    assert ac_cfg(phases=None).resources.evcs[0].plugs[0].p_min_kw == 0.0


def _track_with_the_ev(cfg, want_kw: float, plugs: dict | None = None):
    """The plan wants ``want_kw`` above the 30-kW load for the slot and the EV (charging at
    ``want_kw`` already, no need of its own, departure far) is the only flexibility:
    tracking and the limit's variation penalty both ask it to stay at ``want_kw``."""
    net = build_network(cfg)
    mpc = Mpc(cfg, net, MpcOptions.from_config(cfg))
    ev_kw = want_kw if plugs is None else 0.0
    est = exact_estimate(net, np.array([0.0, 30.0 + ev_kw]), np.zeros(2), T)
    plan = PlanView(t0=T.replace(hour=0), dt_s=300.0, p_dp_kw=np.full(288, 30.0 + want_kw))
    if plugs is None:
        plugs = {"EV/P1": PlugInput(connected=True, p_kw=want_kw, limit_kw=want_kw,
                                    e_need_kwh=0.0, departure=T + dt.timedelta(hours=6))}
    return mpc.step(MpcInputs(t=T, plan=plan, e_slot_kwh=0.0, bess={}, plugs=plugs, grid=est))


@pytest.mark.parametrize(("want_kw", "limit_kw"), [
    (1.5, 0.0),        # below half the minimum: off
    (3.0, P_MIN_KW),   # above half the minimum: on at the minimum
    (10.0, None),      # above the minimum: what tracking asks (checked against the DC plug)
])
def test_a_limit_below_the_minimum_is_never_proposed(want_kw, limit_kw):
    relaxed = _track_with_the_ev(ac_cfg(phases=None), want_kw)  # DC plug: no minimum
    assert relaxed.ok
    u_dc = relaxed.limits_kw["EV"]["P1"]
    # the case is what it says: without the minimum the EV stays where it is
    assert u_dc == pytest.approx(want_kw, abs=0.05)
    d = _track_with_the_ev(ac_cfg(), want_kw)
    assert d.ok, d.detail
    u = d.limits_kw["EV"]["P1"]
    if limit_kw is None:
        assert u == pytest.approx(u_dc, abs=0.05)
    else:
        assert u == pytest.approx(limit_kw, abs=1e-6)
    # the GCP prediction follows the fixed first limit (the EV holds its power for the
    # 10-s lag of the 30-s step, then follows the new limit)
    if limit_kw is not None:
        assert d.p_gcp_kw[0] == pytest.approx(30.0 + (want_kw + 2 * limit_kw) / 3, abs=0.05)


def test_max_active_plugs_keeps_the_largest_needs():
    cfg = ac_cfg(n_plugs=3, max_active=2, station_kw=66.0)
    dep = T + dt.timedelta(seconds=1800)  # each needs its full 22 kW until it leaves
    plugs = {f"EV/P{i}": PlugInput(connected=True, p_kw=0.0, limit_kw=0.0, departure=dep,
                                   e_need_kwh=need)
             for i, need in ((1, 4.0), (2, 11.0), (3, 9.0))}
    d = _track_with_the_ev(cfg, 66.0, plugs)
    assert d.ok, d.detail
    lim = d.limits_kw["EV"]
    assert lim["P1"] == 0.0
    assert lim["P2"] > P_MIN_KW and lim["P3"] > P_MIN_KW
    assert sum(v > 0 for v in lim.values()) == 2


# ------------------------------------------------------------------ the envelope's guarantee


def _snapshot(cfg, status: dict[str, str]) -> Snapshot:
    st_cfg = cfg.resources.evcs[0]
    meas = EvcsMeasurement(device=st_cfg.id, valid=True, plugs=[
        PlugState(plug=p.id, status=status.get(p.id, "charging")) for p in st_cfg.plugs])
    return Snapshot(t=T, bess={}, evcs={st_cfg.id: meas}, pmu={}, excluded={},
                    p_gcp_kw=None)


@settings(max_examples=300, deadline=None)
@given(values=st.lists(st.one_of(st.floats(-5, 30), st.floats(0, 6), st.just(float("nan"))),
                       min_size=4, max_size=4),
       max_active=st.integers(1, 4), station_kw=st.floats(1.0, 100.0),
       phases=st.lists(st.sampled_from([None, 1, 2, 3]), min_size=4, max_size=4),
       faulted=st.lists(st.booleans(), min_size=4, max_size=4))
def test_no_limit_between_zero_and_the_minimum_reaches_a_device(values, max_active,
                                                                station_kw, phases, faulted):
    plugs = [{"id": f"P{i + 1}", "p_max_kw": 22.0} | ({} if ph is None else {"phases": ph})
             for i, ph in enumerate(phases)]
    cfg = SiteConfig.model_validate({
        **ac_cfg().model_dump(mode="json", by_alias=True, exclude_none=True),
        "resources": {"evcs": [{"id": "EV", "bus": "B2", "max_active_plugs": max_active,
                                "p_max_kw": station_kw, "plugs": plugs}]}})
    sent = []
    env = SafetyEnvelope(cfg, lambda key, msg: sent.append(msg), lambda: T, 60.0, "t")
    status = {f"P{i + 1}": "faulted" for i, f in enumerate(faulted) if f}
    env.send({}, {"EV": {f"P{i + 1}": v for i, v in enumerate(values)}}, _snapshot(cfg, status))
    (sp,) = sent
    assert isinstance(sp, EvcsSetpoint)
    station = cfg.resources.evcs[0]
    on = 0
    for p in station.plugs:
        v = sp.limits_kw[p.id]
        assert v == 0.0 or p.p_min_kw - 1e-9 <= v <= p.p_max_kw + 1e-9, (p.id, v)
        on += v > 0
        if status.get(p.id) == "faulted":
            assert v == 0.0
    assert on <= max_active
    assert sum(sp.limits_kw.values()) <= station_kw + 1e-9


def _little_need(rounding: str, soc: float = 0.5):
    """test_mpc's feeder (load, 100-kWh battery, one 22-kW three-phase AC plug); the plan
    is the load alone, and an EV that needs 2 kWh over a 6-h stay is plugged in: its fair
    share over the hour's horizon is 0.33 kWh, far below the 4.14-kW minimum."""
    from tests.realtime.test_mpc import small_cfg

    site = small_cfg().model_dump(mode="json", by_alias=True, exclude_none=True)
    site["resources"]["evcs"][0]["plugs"][0]["phases"] = 3
    cfg = SiteConfig.model_validate(site)
    assert cfg.resources.evcs[0].plugs[0].p_min_kw == pytest.approx(P_MIN_KW)
    net = build_network(cfg)
    mpc = Mpc(cfg, net, MpcOptions.from_config(cfg, iec_rounding=rounding))
    est = exact_estimate(net, np.array([0.0, 30.0]), np.zeros(2), T)
    plan = PlanView(t0=T.replace(hour=0), dt_s=300.0, p_dp_kw=np.full(288, 30.0))
    plugs = {"EV/P1": PlugInput(connected=True, p_kw=0.0, limit_kw=0.0, e_need_kwh=2.0,
                                departure=T + dt.timedelta(hours=6))}
    from evdispatch.controller.realtime.types import BessInput

    return mpc.step(MpcInputs(t=T, plan=plan, e_slot_kwh=0.0,
                              bess={"BESS": BessInput(soc=soc)}, plugs=plugs, grid=est))


def test_energy_aware_rounding_charges_a_small_need_at_the_minimum_now():
    """``nearest`` leaves the EV off (its share rounds to 0); ``energy`` switches it on at
    the minimum and the battery discharges the difference, so the GCP still tracks."""
    off = _little_need("nearest")
    on = _little_need("energy")
    assert off.ok and on.ok
    assert off.limits_kw["EV"]["P1"] == 0.0
    assert on.limits_kw["EV"]["P1"] == pytest.approx(P_MIN_KW, abs=1e-6)
    # the battery takes the EV's draw (in the first step less than the minimum: for the
    # charger's lag the EV keeps its metered 0 kW), and the slot still meets the plan
    d_bess = on.bess["BESS"][0] - off.bess["BESS"][0]
    assert -P_MIN_KW - 1e-6 <= d_bess < -1.0
    assert abs(on.e_slot_pred_kwh - on.e_slot_plan_kwh) < 0.05
    assert not on.stats.softened


def test_energy_aware_rounding_waits_when_the_battery_cannot_take_it():
    """An empty battery (at its SoC floor) cannot discharge the difference: the EV waits."""
    d = _little_need("energy", soc=0.1)
    assert d.ok and d.limits_kw["EV"]["P1"] == 0.0
