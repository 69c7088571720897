"""OCPP 1.6J driver (drivers/evcs_ocpp16) against the charge-point simulator
(sim_devices/ocpp_cp.py) over real WebSockets on 127.0.0.1, zenoh peers on loopback.

The simulator's physics runs on a manual clock (``SimClock(speed=None)``): the test advances
simulated time, so validity and expiry are checked without real sleeps.
"""

from __future__ import annotations

import asyncio
import datetime as dt

import pytest

from evdispatch.bus import keys
from evdispatch.clock import SimClock
from evdispatch.controller.config import load_config
from evdispatch.drivers import driver_class
from evdispatch.drivers.evcs_ocpp16 import EvcsOcpp16Driver
from evdispatch.drivers.evcs_ocpp16.driver import TRIGGER_EVERY_S
from evdispatch.messages import EvcsMeasurement, EvcsSetpoint, Health
from evdispatch.paths import CONFIG_DIR
from evdispatch.sim_devices.ocpp_cp import OcppStationSim
from tests.support.devices import ev_session, until

CFG = load_config(CONFIG_DIR / "ell-sim-ocpp.yaml")
STATION = CFG.resource("EVCS2")  # T2-1, T2-2 of 22 kW (32 A x 3 x 230 V), station 44 kW
V, PHASES = 230.0, 3


def device(port, **kw):
    return CFG.device("EVCS2").model_copy(update={"port": port, "poll_s": 0.05,
                                                  "timeout_s": 3.0, **kw})


def one_ev(clock, plug="T2-2", p_max_kw=22.0, soc=0.3, target=0.9, e_kwh=60.0, hours=2.0):
    return [ev_session(clock, plug, p_max_kw, soc, target, e_kwh, hours)]


class Rig:
    """Simulator + driver (bus ``a``) + a listener and commander on bus ``b``."""

    def __init__(self, bus_pair, dev, sessions=None, *, failsafe_limit_kw=11.0,
                 failsafe_timeout_s=300.0, **sim_kw):
        self.a, self.b = bus_pair
        self.dev = dev
        # the station's fail-safe: the TxDefaultProfile and the longest TxProfile validity
        station = STATION.model_copy(update={"failsafe_limit_kw": failsafe_limit_kw,
                                             "failsafe_timeout_s": failsafe_timeout_s})
        self.station = station
        self.clock = SimClock(speed=None, start=dt.datetime(2026, 6, 1, 8, tzinfo=dt.UTC))
        sim_kw.setdefault("preparing_s", 0.0)
        sim_kw.setdefault("backoff_initial_s", 0.05)
        sim_kw.setdefault("call_timeout_s", 2.0)
        self.sim = OcppStationSim(station, dev, self.clock,
                                  one_ev(self.clock) if sessions is None else sessions, **sim_kw)
        self.driver = EvcsOcpp16Driver(dev, self.a, site_cfg=CFG, station=station,
                                       now=self.clock.now)
        self.meas: list[EvcsMeasurement] = []
        self.health: list[Health] = []

    async def __aenter__(self):
        p = self.a.prefix
        self.subs = [
            self.b.subscribe(keys.meas(p, "EVCS2"), lambda k, m: self.meas.append(m),
                             expected=EvcsMeasurement),
            self.b.subscribe(keys.health(p, "EVCS2"), lambda k, m: self.health.append(m),
                             expected=Health),
        ]
        self.task = asyncio.create_task(self.driver.run())
        await self.sim.start()
        return self

    async def __aexit__(self, *exc):
        self.driver.stop()
        await asyncio.wait_for(self.task, 10)
        await self.sim.stop()
        for s in self.subs:
            s.close()

    async def step(self, dt_s=1.0, n=1):
        """Advance simulated time and the physics, let the I/O run."""
        for _ in range(n):
            self.clock.advance(dt_s)
            self.sim.step(dt_s)
            await asyncio.sleep(0.02)

    def plug(self, m, plug_id="T2-2"):
        return next(p for p in m.plugs if p.plug == plug_id)

    async def charging(self):
        """Let the EV arrive; wait for its transaction and the charger to draw power."""
        await until(lambda: self.driver.links["EVCS2-CP1"].setup_done.is_set()
                    and self.driver.connected, what="charger set up")
        await self.step(1.0)
        await until(lambda: self.sim.plug("T2-2").session is not None
                    and self.sim.charge_points["EVCS2-CP1"].conns[2].transaction_id,
                    what="transaction started")
        await self.step(1.0)
        return await until(lambda: self.meas and self.meas[-1].valid
                           and self.plug(self.meas[-1]).session_id is not None
                           and self.plug(self.meas[-1]).p_kw, what="a charging measurement")

    def setpoint(self, limits_kw, valid_s):
        return EvcsSetpoint(device="EVCS2", limits_kw=limits_kw, ts=self.clock.now(),
                            valid_until=self.clock.now() + dt.timedelta(seconds=valid_s))


def test_registry_names_the_ocpp_driver():
    assert driver_class("evcs_ocpp16") is EvcsOcpp16Driver


def test_measurements_follow_the_session(bus_pair, free_port, arun):
    async def main():
        async with Rig(bus_pair, device(free_port())) as rig:
            await rig.sim.wait_connected()
            await rig.charging()
            cp = rig.sim.charge_points["EVCS2-CP1"]
            # the driver set the charger up at boot
            assert cp.config["MeterValueSampleInterval"] == "5"
            assert "SoC" in cp.config["MeterValuesSampledData"]
            failsafe = [p for c, p, _ in cp.profiles if p["chargingProfilePurpose"]
                        == "TxDefaultProfile"]
            assert len(failsafe) == 1 and failsafe[0]["stackLevel"] == 0
            # meter values every 5 s of simulated time
            for _ in range(3):
                await rig.step(5.0)
            plug = rig.sim.plug("T2-2")
            n = rig.driver.counters["meter_values"]
            await rig.step(5.0)
            await until(lambda: rig.driver.counters["meter_values"] > n, what="meter values")
            await asyncio.sleep(0.1)
            m = rig.meas[-1]
            got = rig.plug(m)
            # the fail-safe of 11 kW (TxDefaultProfile, in W) bounds the EV's 22 kW
            assert plug.p_kw == pytest.approx(11.0, abs=0.05)
            assert got.status == "charging"
            assert got.p_kw == pytest.approx(plug.p_kw, abs=0.01)
            assert got.soc == pytest.approx(plug.soc, abs=0.001)
            assert got.e_delivered_kwh == pytest.approx(plug.e_delivered_kwh, abs=0.002)
            assert got.limit_kw == pytest.approx(11.0)
            assert got.session_id == str(cp.conns[2].transaction_id)
            assert got.departure is None  # OCPP 1.6 has none; no dwell configured
            idle = rig.plug(m, "T2-1")
            assert idle.status == "available" and idle.session_id is None
            assert idle.p_kw == 0.0
            # energy balance: delivered = integral of the power over the 22 s stepped
            assert plug.e_delivered_kwh == pytest.approx(11.0 * 22 / 3600, rel=1e-6)

    arun(main(), timeout=60)


@pytest.mark.parametrize("units", ["Power", "Current"])
def test_setpoint_becomes_a_tx_profile_the_charger_obeys_then_expires(
        bus_pair, free_port, arun, units):
    async def main():
        async with Rig(bus_pair, device(free_port()), rate_units=units,
                       failsafe_limit_kw=22.0) as rig:
            await rig.sim.wait_connected()
            await rig.charging()
            assert rig.sim.plug("T2-2").p_kw == pytest.approx(22.0, abs=0.1)  # no fail-safe
            applied = rig.driver.counters["setpoints_applied"]
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 7.0}, valid_s=30))
            await until(lambda: rig.driver.counters["setpoints_applied"] > applied,
                        what="set-point applied")
            cp = rig.sim.charge_points["EVCS2-CP1"]
            tx = [p for c, p, _ in cp.profiles if p["chargingProfilePurpose"] == "TxProfile"]
            assert len(tx) == 1 and tx[0]["transactionId"] == cp.conns[2].transaction_id
            sched = tx[0]["chargingSchedule"]
            unit = "W" if units == "Power" else "A"
            assert sched["chargingRateUnit"] == unit
            period = sched["chargingSchedulePeriod"][0]
            if unit == "A":
                assert period["numberPhases"] == PHASES
                assert period["limit"] == pytest.approx(7000 / (3 * V), abs=0.1)
            else:
                assert period["limit"] == 7000.0
            await rig.step(1.0, n=2)
            p = rig.sim.plug("T2-2").p_kw
            assert p <= 7.0 + 1e-9 and p == pytest.approx(7.0, abs=0.05)
            # below 6 A per phase (4.14 kW) the charger suspends
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 3.0}, valid_s=30))
            await until(lambda: rig.driver.counters["setpoints_applied"] > applied + 1,
                        what="second set-point applied")
            await rig.step(1.0)
            assert rig.sim.plug("T2-2").p_kw == 0.0
            await until(lambda: cp.conns[2].sent_status == "SuspendedEVSE",
                        what="SuspendedEVSE")
            # validity: past valid_until the charger drops the TxProfile by itself and the
            # driver clears it; the TxDefaultProfile (plug rating) is in force again
            await rig.step(31.0)
            await rig.step(1.0)
            await until(lambda: rig.driver.counters["setpoints_expired_active"] == 1,
                        what="expiry seen by the driver")
            await until(lambda: rig.driver.counters["profiles_cleared"] == 1, what="cleared")
            await rig.step(1.0)
            assert rig.sim.plug("T2-2").p_kw == pytest.approx(22.0, abs=0.1)
            assert not [p for c, p, _ in cp.profiles if p["chargingProfilePurpose"] == "TxProfile"]

    arun(main(), timeout=60)


def test_charger_obeys_profile_validity_without_the_driver(bus_pair, free_port, arun):
    """The charger itself ends a TxProfile at its validTo (the controller may be gone)."""
    async def main():
        async with Rig(bus_pair, device(free_port()), failsafe_limit_kw=22.0) as rig:
            await rig.sim.wait_connected()
            await rig.charging()
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 8.0}, valid_s=20))
            await until(lambda: rig.driver.counters["setpoints_applied"] == 1, what="applied")
            rig.driver.stop()  # the central system goes away
            await asyncio.wait_for(rig.task, 10)
            await rig.step(10.0)
            assert rig.sim.plug("T2-2").p_kw == pytest.approx(8.0, abs=0.05)
            await rig.step(11.0)
            assert rig.sim.plug("T2-2").p_kw == pytest.approx(22.0, abs=0.1)
            rig.task = asyncio.create_task(asyncio.sleep(0))

    arun(main(), timeout=60)


def test_disconnect_goes_invalid_at_once_and_profiles_are_resent(bus_pair, free_port, arun):
    async def main():
        async with Rig(bus_pair, device(free_port(), poll_s=5.0), failsafe_limit_kw=22.0) as rig:
            await rig.sim.wait_connected()
            await rig.charging()
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 9.0}, valid_s=120))
            await until(lambda: rig.driver.counters["setpoints_applied"] == 1, what="applied")
            cp = rig.sim.charge_points["EVCS2-CP1"]
            cp.profiles.clear()  # the charger loses its profiles (e.g. a power cut)
            n_meas = len(rig.meas)
            await rig.sim.drop()
            # invalid at once, not at the next poll (5 s)
            await until(lambda: len(rig.meas) > n_meas and not rig.meas[-1].valid,
                        timeout_s=2.0, what="invalid measurement")
            await until(lambda: rig.driver.counters["disconnects"] == 1, what="disconnect")
            # back after the charger's back-off: TxDefault and the TxProfile are re-sent
            await until(lambda: [p for c, p, _ in cp.profiles
                                 if p["chargingProfilePurpose"] == "TxProfile"],
                        what="TxProfile re-sent")
            assert any(p["chargingProfilePurpose"] == "TxDefaultProfile"
                       for c, p, _ in cp.profiles)
            assert rig.sim.counters["connects"] == 2
            await rig.step(1.0)
            assert rig.sim.plug("T2-2").p_kw == pytest.approx(9.0, abs=0.05)

    arun(main(), timeout=60)


def test_setpoint_in_force_is_resent_before_the_charger_copy_lapses(bus_pair, free_port, arun):
    async def main():
        dev = device(free_port())
        async with Rig(bus_pair, dev, failsafe_limit_kw=22.0, failsafe_timeout_s=20.0) as rig:
            await rig.sim.wait_connected()
            await rig.charging()
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 10.0}, valid_s=600))
            await until(lambda: rig.driver.counters["setpoints_applied"] == 1, what="applied")
            cp = rig.sim.charge_points["EVCS2-CP1"]
            first = [p for c, p, _ in cp.profiles if p["chargingProfilePurpose"] == "TxProfile"]
            assert first[0]["chargingSchedule"]["duration"] == 20  # capped at the station's failsafe_timeout_s
            n = rig.sim.counters["profiles_installed"]
            for _ in range(12):  # 60 s of simulated time: three re-sends at least
                await rig.step(5.0)
                await asyncio.sleep(0.1)
                assert rig.sim.plug("T2-2").p_kw == pytest.approx(10.0, abs=0.05)
            assert rig.sim.counters["profiles_installed"] >= n + 3

    arun(main(), timeout=60)


def test_rejected_and_unanswered_calls_are_counted_and_in_health(bus_pair, free_port, arun):
    async def main():
        async with Rig(bus_pair, device(free_port()), failsafe_limit_kw=22.0) as rig:
            await rig.sim.wait_connected()
            await rig.charging()
            rig.sim.reject.add("SetChargingProfile")
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 7.0}, valid_s=60))
            await until(lambda: rig.driver.counters["calls_rejected"] >= 1, what="rejected")
            assert rig.driver.counters["setpoints_applied"] == 0
            assert "SetChargingProfile: Rejected" in rig.driver.last_call_failure
            await until(lambda: rig.health and rig.health[-1].status == "degraded",
                        what="degraded health")
            assert rig.health[-1].counters["calls_rejected"] >= 1
            rig.sim.reject.clear()
            rig.sim.silent.add("SetChargingProfile")
            rig.driver.active = None
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 8.0}, valid_s=60))
            await until(lambda: rig.driver.counters["calls_timeout"] >= 1, what="timeout")
            rig.sim.silent.clear()
            await until(lambda: rig.driver.counters["setpoints_applied"] >= 1, what="recovered")

    arun(main(), timeout=60)


def test_wrong_password_and_unknown_id_are_refused_at_the_handshake(bus_pair, free_port, arun):
    async def main():
        async with Rig(bus_pair, device(free_port())) as rig:
            rig.sim.password["EVCS2-CP1"] = "not-the-right-password"
            await until(lambda: rig.driver.counters["handshakes_refused"] >= 2, what="refusals")
            assert rig.sim.counters["connects"] == 0
            assert rig.sim.counters["connect_errors"] >= 2
            assert rig.driver.counters["handshakes"] == 0
            assert not [m for m in rig.meas if m.valid]
            from websockets.asyncio.client import connect
            from websockets.exceptions import InvalidStatus
            from websockets.headers import build_authorization_basic

            url = f"ws://127.0.0.1:{rig.dev.port}/NOT-A-CHARGER"
            auth = {"Authorization": build_authorization_basic("NOT-A-CHARGER",
                                                               "sim-only-0123456789")}
            with pytest.raises(InvalidStatus) as err:
                async with connect(url, subprotocols=["ocpp1.6"], additional_headers=auth,
                                   proxy=None):
                    pass
            assert err.value.response.status_code == 404
            # the right password: accepted
            del rig.sim.password["EVCS2-CP1"]
            await rig.sim.wait_connected()
            await until(lambda: rig.meas and rig.meas[-1].valid, what="valid measurement")

    arun(main(), timeout=60)


def test_a_charger_that_reports_one_connector_is_served_and_asked_for_the_other(
        bus_pair, free_port, arun):
    """A charge point that never sends connector 1's status by itself: connector 2 is
    measured and gets its TxProfile at once, connector 1 is ``unknown`` (health degraded,
    naming it) until the driver's TriggerMessage brings its status."""
    async def main():
        async with Rig(bus_pair, device(free_port())) as rig:
            rig.sim.quiet_status.add(1)
            await rig.sim.wait_connected()
            await rig.charging()
            m = rig.meas[-1]
            assert rig.plug(m, "T2-1").status == "unknown"
            assert rig.plug(m).status == "charging"
            await until(lambda: rig.health and "connector 1" in rig.health[-1].detail,
                        what="health naming the unreported connector")
            assert rig.health[-1].status == "degraded"
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 9.0}, valid_s=60))
            await until(lambda: rig.driver.counters["setpoints_applied"] >= 1,
                        what="TxProfile on the reported connector")
            cp = rig.sim.charge_points["EVCS2-CP1"]
            tx = [p for c, p, _ in cp.profiles if c == 2
                  and p["chargingProfilePurpose"] == "TxProfile"]
            assert len(tx) == 1
            await rig.step(1.0)
            assert rig.sim.plug("T2-2").p_kw == pytest.approx(9.0, abs=0.05)
            assert rig.sim.counters["triggers"] == 0  # not before TRIGGER_EVERY_S
            await rig.step(1.0, n=int(TRIGGER_EVERY_S))
            await until(lambda: rig.sim.counters["triggers"] >= 1, what="TriggerMessage")
            await rig.step(1.0)
            await until(lambda: rig.meas and rig.plug(rig.meas[-1], "T2-1").status
                        == "available", what="connector 1 reported")
            await until(lambda: rig.health and rig.health[-1].status == "ok",
                        what="health ok again")
            assert rig.driver.counters["triggers_sent"] >= 1

    arun(main(), timeout=60)


def test_a_transaction_without_readings_gets_its_meter_values_triggered(
        bus_pair, free_port, arun):
    async def main():
        async with Rig(bus_pair, device(free_port())) as rig:
            rig.sim.quiet_meter.add(2)
            await rig.sim.wait_connected()
            await until(lambda: rig.driver.links["EVCS2-CP1"].setup_done.is_set(),
                        what="charger set up")
            await rig.step(1.0)
            await until(lambda: rig.sim.charge_points["EVCS2-CP1"].conns[2].transaction_id,
                        what="transaction started")
            await rig.step(1.0, n=3)
            assert rig.plug(rig.meas[-1]).p_kw is None  # the charger has sent no reading
            # two sample intervals (2 x 5 s) after the start and 10 s after the set-up
            await rig.step(1.0, n=12)
            m = await until(lambda: rig.meas and rig.plug(rig.meas[-1]).p_kw and rig.meas[-1],
                            what="triggered meter values")
            assert rig.plug(m).p_kw == pytest.approx(rig.sim.plug("T2-2").p_kw, abs=0.05)
            assert rig.driver.counters["triggers_sent"] >= 1

    arun(main(), timeout=60)


def test_a_restarted_driver_adopts_the_running_transaction(bus_pair, free_port, arun):
    """OCPP sends no StartTransaction again after a reconnection: the new driver takes the
    transaction from the MeterValues that name it, and the set-point reaches it."""
    async def main():
        async with Rig(bus_pair, device(free_port())) as rig:
            await rig.sim.wait_connected()
            await rig.charging()
            tx = rig.sim.charge_points["EVCS2-CP1"].conns[2].transaction_id
            rig.driver.stop()
            await asyncio.wait_for(rig.task, 10)
            rig.driver = EvcsOcpp16Driver(rig.dev, rig.a, site_cfg=CFG, station=rig.station,
                                          now=rig.clock.now)
            rig.task = asyncio.create_task(rig.driver.run())
            await until(lambda: rig.driver.links["EVCS2-CP1"].setup_done.is_set(),
                        what="the charger set up by the new driver")
            assert rig.driver.links["EVCS2-CP1"].connectors[2].transaction_id is None
            await rig.step(5.0, n=2)  # the charger's periodic MeterValues name the transaction
            await until(lambda: rig.driver.counters["transactions_adopted"] == 1,
                        what="transaction adopted")
            assert rig.driver.links["EVCS2-CP1"].connectors[2].transaction_id == tx
            rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 7.0}, valid_s=60))
            await until(lambda: rig.driver.counters["setpoints_applied"] >= 1,
                        what="set-point applied")
            cp = rig.sim.charge_points["EVCS2-CP1"]
            prof = next(p for c, p, _ in cp.profiles
                        if c == 2 and p["chargingProfilePurpose"] == "TxProfile")
            assert prof["transactionId"] == tx
            await rig.step(1.0)
            assert rig.sim.plug("T2-2").p_kw == pytest.approx(7.0, abs=0.05)

    arun(main(), timeout=60)
