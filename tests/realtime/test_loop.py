"""The real-time cycle's logic on an in-memory bus and a manual clock: snapshot freshness,
fallback, envelope, events, statistics (the transport has its own tests over zenoh)."""

from __future__ import annotations

import datetime as dt
import math
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evdispatch.bus import MemoryBus, keys
from evdispatch.clock import SimClock
from evdispatch.controller.config import parse_config
from evdispatch.controller.realtime.control import (
    CycleInputs,
    Decision,
    FallbackController,
    stats,
)
from evdispatch.controller.realtime.envelope import clamp_bess, clamp_evcs
from evdispatch.controller.realtime.loop import Cycle
from evdispatch.controller.realtime.snapshot import (
    GcpMeter,
    MeasurementCache,
    Snapshot,
    gcp_power_kw,
)
from evdispatch.messages import (
    BessMeasurement,
    BessSetpoint,
    EvcsMeasurement,
    GridState,
    Phasor,
    PlanMessage,
    PlugState,
    PmuMeasurement,
    SolverStats,
)
from tests.support.sites import site_dict

T0 = dt.datetime(2016, 6, 16, 10, 0, tzinfo=dt.UTC)


def bess_meas(t, soc=0.5, p_kw=0.0, **kw):
    return BessMeasurement(device="BESS1", valid=True, p_kw=p_kw, q_kvar=0.0, soc=soc,
                           p_charge_max_kw=kw.get("ch", 50.0),
                           p_discharge_max_kw=kw.get("dis", 50.0), s_max_kva=50.0,
                           enabled=True, ts=t)


def pmu_meas(t, p_kw, q_kvar=0.0):
    """A GCP PMU frame whose V and I phasors give ``p_kw + j q_kvar`` (import > 0)."""
    v_ln = 20e3 / math.sqrt(3)
    s = complex(p_kw, q_kvar) * 1e3
    i = (s / (3 * v_ln)).conjugate()
    return PmuMeasurement(device="PMU-B01", valid=True, bus="B01", measured_at=t, ts=t,
                          f_hz=50.0, v_pu=1.0, v_angle_rad=0.0,
                          phasors=[Phasor(name="V1", mag=v_ln, angle_rad=0.0),
                                   Phasor(name="I1", mag=abs(i),
                                          angle_rad=math.atan2(i.imag, i.real))])


def plan_for(t0, p_kw=100.0, n=12):
    return PlanMessage(site="t", day=t0.date(), t0=t0, dt_s=300, p_dp_kw=[p_kw] * n)


class Rig:
    """A cycle on an in-memory bus (the codec, no network) and a manual clock: what the
    test publishes is in the cycle's cache when ``publish`` returns, and what the cycle
    publishes is in ``got`` when the cycle returns."""

    def __init__(self, cfg, clock, controller=None, timeout_s=5.0, observer=None):
        self.bus = MemoryBus(cfg.bus.prefix)
        self.cfg, self.clock = cfg, clock
        self.cache = MeasurementCache(cfg, clock.now, 300.0)
        self.bus.subscribe(keys.all(self.bus.prefix, "meas"), self.cache.put)
        self.got: list = []
        for family in ("cmd", "mpc", "state"):
            self.bus.subscribe(keys.all(self.bus.prefix, family), self._on)
        self.cycle = Cycle(cfg, self.bus, self.cache, clock.now, controller,
                           observer=observer, solve_timeout_s=timeout_s)

    def _on(self, key, msg):
        self.got.append(msg)

    def publish(self, msg):
        self.bus.publish(keys.meas(self.bus.prefix, msg.device), msg)

    def received(self, cls):
        return [m for m in self.got if isinstance(m, cls)]

    def close(self):
        self.bus.close()
        self.cycle.close()


@pytest.fixture
def rig():
    made = []

    def make(controller=None, timeout_s=5.0, observer=None, **rt):
        cfg = parse_config(site_dict(**rt))
        clock = SimClock(speed=None, start=T0)
        r = Rig(cfg, clock, controller, timeout_s, observer)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def test_stale_device_is_excluded_then_reinstated(rig, arun):
    r = rig()
    r.cycle.plan = plan_for(T0)
    r.publish(bess_meas(r.clock.now()))
    r.publish(pmu_meas(r.clock.now(), 80.0))
    res = arun(r.cycle.run_once())
    assert "BESS1" in res.snapshot.bess and "BESS1" not in res.snapshot.excluded
    assert [sp.device for sp in res.setpoints] == ["BESS1"]

    # 6 s later (stale_after_s = 5) only the PMU has sent again: BESS1 is out, nothing is
    # written to it, and the exclusion is an event with its reason.
    r.clock.advance(6.0)
    r.publish(pmu_meas(r.clock.now(), 80.0))
    res = arun(r.cycle.run_once())
    assert "BESS1" not in res.snapshot.bess
    assert res.snapshot.excluded["BESS1"].startswith("stale (6.0 s")
    assert res.setpoints == []
    assert [(e.kind, e.component) for e in res.events if e.kind != "fallback"] == [
        ("excluded", "BESS1")]

    # Fresh again: back in, written again, and said so.
    r.publish(bess_meas(r.clock.now()))
    res = arun(r.cycle.run_once())
    assert "BESS1" in res.snapshot.bess
    assert [sp.device for sp in res.setpoints] == ["BESS1"]
    assert ("reinstated", "BESS1") in [(e.kind, e.component) for e in res.events]


def test_invalid_measurement_excludes_the_device(rig, arun):
    r = rig()
    r.publish(BessMeasurement(device="BESS1", valid=False, ts=r.clock.now()))
    res = arun(r.cycle.run_once())
    assert res.snapshot.excluded["BESS1"].startswith("invalid")
    assert res.setpoints == []


class _Raises:
    name = "mpc"

    def solve(self, inputs):
        raise RuntimeError("OSQP exploded")


class _Infeasible:
    name = "mpc"

    def solve(self, inputs):
        return Decision(status="primal infeasible")


class _Slow:
    name = "mpc"

    def __init__(self):
        self.release = threading.Event()

    def solve(self, inputs):
        self.release.wait(10.0)
        return Decision({"BESS1": (40.0, 0.0)})


class _Fixed:
    name = "mpc"

    def __init__(self, p_kw):
        self.p_kw = p_kw

    def solve(self, inputs):
        return Decision({"BESS1": (self.p_kw, 0.0)}, stats=stats("fixed", iterations=3))


def _prime(r, p_gcp_kw=80.0, soc=0.5):
    """A plan of 100 kW; samples over the first 60 s of the slot at ``p_gcp_kw``."""
    r.cycle.plan = plan_for(T0)
    for _ in range(16):
        r.publish(pmu_meas(r.clock.now(), p_gcp_kw))
        r.clock.advance(4.0)
    r.publish(pmu_meas(r.clock.now(), p_gcp_kw))
    r.publish(bess_meas(r.clock.now(), soc=soc))


@pytest.mark.parametrize("controller, why", [
    (_Raises(), "solve failed: RuntimeError: OSQP exploded"),
    (_Infeasible(), "solver status primal infeasible"),
])
def test_failed_solve_takes_the_fallback_and_says_so(rig, arun, controller, why):
    r = rig(controller)
    _prime(r)
    res = arun(r.cycle.run_once())
    assert res.fallback_reason == why
    assert res.controller == "fallback"
    assert [(e.kind, e.reason) for e in res.events if e.kind == "fallback"] == [
        ("fallback", why)]
    # The fallback's set-point by hand: 64 s of 80 kW -> 1.4222 kWh of the slot's 8.3333;
    # 236 s left: the GCP must average 105.42 kW, so the BESS (the only one) adds 25.42 kW.
    e_slot = 80.0 * 64 / 3600
    p_need = (100.0 * 300 / 3600 - e_slot) * 3600 / 236
    (sp,) = res.setpoints
    assert sp.p_kw == pytest.approx(p_need - 80.0, abs=1e-6)
    (msg,) = r.received(SolverStats)
    assert msg.fallback is True and msg.detail == why and msg.status == "fallback"
    assert res.stats == msg  # the daemon records what was published


def test_late_solve_takes_the_fallback_then_the_solver_is_busy(rig, arun):
    slow = _Slow()
    r = rig(slow, timeout_s=0.05)
    _prime(r)
    try:
        res = arun(r.cycle.run_once())
        assert res.fallback_reason == "solve late (> 0.05 s)"
        res = arun(r.cycle.run_once())
        assert res.fallback_reason == "solver still busy with an earlier cycle"
    finally:
        slow.release.set()


def test_mpc_decision_goes_out_clamped_with_validity(rig, arun):
    r = rig(_Fixed(500.0))
    _prime(r, soc=0.5)
    res = arun(r.cycle.run_once())
    assert res.fallback_reason is None and res.controller == "mpc"
    (sp,) = res.setpoints
    assert sp.p_kw == pytest.approx(50.0)  # live charge limit
    assert sp.valid_until == r.clock.now() + dt.timedelta(seconds=60)
    clamps = [e for e in res.events if e.kind == "clamp"]
    assert len(clamps) == 1 and clamps[0].reason.startswith("live charge limit")
    (got,) = r.received(BessSetpoint)
    assert got.p_kw == pytest.approx(50.0)
    (msg,) = r.received(SolverStats)
    assert msg.fallback is False and msg.solver == "fixed" and msg.iterations == 3


def test_no_plan_holds_the_gcp_with_the_bess_only(rig, arun):
    r = rig(_Fixed(10.0))
    # The previous slot averaged 60 kW; the GCP is now at 75 kW: the BESS discharges 15 kW.
    start = r.clock.now()
    while r.clock.now() < start + dt.timedelta(seconds=330):
        r.publish(pmu_meas(r.clock.now(), 60.0))
        r.clock.advance(5.0)
    r.publish(pmu_meas(r.clock.now(), 75.0))
    r.publish(bess_meas(r.clock.now()))
    res = arun(r.cycle.run_once())
    assert res.fallback_reason.startswith("no dispatch plan for today")
    assert res.inputs.p_ref_kw == pytest.approx(60.0)
    # 30 s of this slot at 60 kW -> 0.5 kWh of 5 kWh, 270 s left: 60 kW needed.
    p_need = (60.0 * 300 / 3600 - 60.0 * 30 / 3600) * 3600 / 270
    (sp,) = res.setpoints
    assert sp.p_kw == pytest.approx(p_need - 75.0, abs=1e-6)


# --------------------------------------------------------------------------- pure parts


def test_fallback_rule_shares_the_error_by_rating():
    cfg = parse_config(site_dict())
    cfg.resources.bess.append(cfg.resources.bess[0].model_copy(update={"id": "BESS2",
                                                                       "s_kva": 25.0}))
    fb = FallbackController(cfg, gain=1.0)
    snap = Snapshot(T0, {"BESS1": bess_meas(T0), "BESS2": bess_meas(T0)}, {}, {}, {},
                    p_gcp_kw=80.0)
    inputs = CycleInputs(snap, None, 0, 100.0, 5.0, 180.0, 30.0,
                         {"BESS1": 10.0, "BESS2": -2.0})
    d = fb.solve(inputs)
    err = (100.0 * 300 / 3600 - 5.0) * 3600 / 180 - 80.0  # -13.333 kW
    assert d.bess_kw["BESS1"][0] == pytest.approx(10.0 + err * 50 / 75)
    assert d.bess_kw["BESS2"][0] == pytest.approx(-2.0 + err * 25 / 75)
    assert d.evcs_kw == {}  # EVs keep their last limits until they lapse


def test_gcp_power_from_phasors_and_meter_across_a_slot_boundary():
    p, q = gcp_power_kw(pmu_meas(T0, 123.0, -45.0))
    assert (p, q) == (pytest.approx(123.0), pytest.approx(-45.0))
    m = GcpMeter(300.0, max_gap_s=5.0)
    t = T0 + dt.timedelta(seconds=290)
    for k in range(5):  # 290, 294, 298, 302, 306 s at 36 kW
        m.add(t + dt.timedelta(seconds=4 * k), 36.0)
    slot = m.grid.index(T0)
    assert m.energy_kwh(slot)[0] == pytest.approx(36.0 * 10 / 3600)
    assert m.energy_kwh(slot + 1) == (pytest.approx(36.0 * 6 / 3600), pytest.approx(6.0))
    m.add(t + dt.timedelta(seconds=40), 36.0)  # a 24-s gap: not integrated
    assert m.energy_kwh(slot + 1)[1] == pytest.approx(6.0)


_F = st.floats(allow_nan=True, allow_infinity=True, width=32)
_CFG = parse_config(site_dict())


@settings(max_examples=300, deadline=None)
@given(p=_F, q=_F, soc=st.floats(0.0, 1.0), ch=st.floats(0.0, 80.0), dis=st.floats(0.0, 80.0),
       s_live=st.floats(0.0, 80.0), horizon=st.floats(1.0, 600.0))
def test_bess_envelope_never_exceeds_a_limit(p, q, soc, ch, dis, s_live, horizon):
    res = _CFG.resources.bess[0]
    meas = BessMeasurement(device="BESS1", valid=True, soc=soc, p_charge_max_kw=ch,
                           p_discharge_max_kw=dis, s_max_kva=s_live)
    pc, qc, _ = clamp_bess(p, q, meas, res, horizon)
    assert math.isfinite(pc) and math.isfinite(qc)
    tol = 1e-6
    assert -min(dis, s_live, 50.0) - tol <= pc <= min(ch, s_live, 50.0) + tol
    assert pc * pc + qc * qc <= min(s_live, 50.0) ** 2 * (1 + 1e-9) + tol
    soc_end = soc + pc * horizon / 3600 / res.e_kwh
    assert soc_end <= max(soc, res.soc_max) + 1e-9
    assert soc_end >= min(soc, res.soc_min) - 1e-9


@settings(max_examples=300, deadline=None)
@given(l1=_F, l2=_F, extra=_F, faulted=st.booleans())
def test_evcs_envelope_never_exceeds_a_limit(l1, l2, extra, faulted):
    station = _CFG.resources.evcs[0]
    meas = EvcsMeasurement(device="EVCS1", valid=True, plugs=[
        PlugState(plug="P1", status="faulted" if faulted else "charging"),
        PlugState(plug="P2", status="charging")])
    out, _ = clamp_evcs({"P1": l1, "P2": l2, "P9": extra}, meas, station)
    assert set(out) == {"P1", "P2"}
    assert all(0.0 <= v <= 22.0 + 1e-9 for v in out.values())
    assert sum(out.values()) <= 30.0 + 1e-9
    if faulted:
        assert out["P1"] == 0.0


def test_snapshot_is_frozen():
    snap = Snapshot(T0, {}, {}, {}, {})
    with pytest.raises(AttributeError):
        snap.t = T0  # type: ignore[misc]


def test_cycle_is_driven_by_the_manual_clock(rig, arun):
    """Nothing in the cycle sleeps on the wall clock: a whole 5-min slot of cycles."""
    r = rig(_Fixed(5.0), period_s=30.0)
    r.cycle.plan = plan_for(T0)

    async def slot():
        out = []
        for _ in range(10):
            r.publish(pmu_meas(r.clock.now(), 90.0))
            r.publish(bess_meas(r.clock.now()))
            out.append(await r.cycle.run_once())
            r.clock.advance(30.0)
        return out

    results = arun(slot())
    assert [x.controller for x in results] == ["mpc"] * 10
    assert r.cycle.counters == {"cycles": 10, "fallbacks": 0, "clamps": 0}


def test_the_real_mpc_drives_the_cycle(rig, arun):
    """The cycle with the MPC and the state estimator: an MPC decision (no fallback) that
    pulls the GCP toward the plan, within the envelope; the estimate on state/grid and the
    statistics on mpc/solve, as the cycle's result holds them."""
    from evdispatch.controller.realtime.mpc_adapter import MpcController
    from evdispatch.controller.realtime.observer import Observer

    r = rig()
    r.cycle.controller = MpcController(r.cfg)
    r.cycle.observer = Observer(r.cfg)
    _prime(r, p_gcp_kw=80.0, soc=0.5)  # plan 100 kW, GCP at 80 kW: the BESS should charge
    res = arun(r.cycle.run_once())
    assert res.fallback_reason is None, res.fallback_reason
    assert res.controller == "mpc"
    (sp,) = res.setpoints
    assert 0.0 < sp.p_kw <= 50.0 + 1e-9
    (state,) = r.received(GridState)
    assert state.valid and state == res.state
    assert state.p_gcp_kw == pytest.approx(80.0, abs=1.0)
    (msg,) = r.received(SolverStats)
    assert msg.fallback is False and msg.solver == "piqp" and msg == res.stats
    assert msg.n_var and msg.n_con


def test_the_estimate_is_made_and_published_without_a_plan(rig, arun):
    """No plan: the fallback holds the GCP, and the state estimate is still made and
    published (it used to be skipped with the solve)."""
    from evdispatch.controller.realtime.observer import Observer

    r = rig(observer=None)
    r.cycle.observer = Observer(r.cfg)
    r.publish(pmu_meas(r.clock.now(), 70.0))
    r.publish(bess_meas(r.clock.now()))
    res = arun(r.cycle.run_once())
    assert res.fallback_reason.startswith("no dispatch plan")
    (state,) = r.received(GridState)
    assert state.valid and state.p_gcp_kw == pytest.approx(70.0, abs=1.0)
