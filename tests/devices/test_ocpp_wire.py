"""The OCPP-J wire of the evcs_ocpp16 driver, checked without the library both sides use.

A charge point written here from the OCPP-J framing rules alone -- ``[2, id, action,
payload]`` (CALL), ``[3, id, payload]`` (CALLRESULT), ``[4, id, code, description,
details]`` (CALLERROR), subprotocol ``ocpp1.6`` -- talks to the driver over a real WebSocket;
every message the driver sends is validated against the OCPP 1.6 JSON schemas shipped in
the ``ocpp`` package (read as files, with jsonschema). Also: security profile 2 (TLS with a
throwaway self-signed certificate made with openssl).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import decimal
import json
import shutil
import ssl
import subprocess
import uuid
from importlib import resources

import jsonschema
import pytest
from websockets.asyncio.client import connect

from evdispatch.messages import EvcsMeasurement
from tests.devices.test_ocpp_driver import CFG, Rig, device, until

SCHEMAS = resources.files("ocpp") / "v16" / "schemas"


def schema(name: str) -> jsonschema.Draft4Validator:
    # decimals, so that multipleOf 0.1 is checked exactly
    return jsonschema.Draft4Validator(json.loads((SCHEMAS / f"{name}.json").read_text(),
                                                 parse_float=decimal.Decimal))


def valid(name: str, payload: dict) -> None:
    data = json.loads(json.dumps(payload), parse_float=decimal.Decimal)
    errors = [e.message for e in schema(name).iter_errors(data)]
    assert not errors, f"{name}: {errors} in {payload}"


class RawChargePoint:
    """A charger from the framing rules: sends CALLs, answers the central system's CALLs."""

    def __init__(self, ws, answers):
        self.ws = ws
        self.answers = answers  # action -> payload of our CALLRESULT, or ("error", code)
        self.calls_in: list[tuple[str, dict]] = []
        self.pending: dict[str, asyncio.Future] = {}
        self.task = asyncio.create_task(self._recv())

    async def _recv(self):
        async for raw in self.ws:
            msg = json.loads(raw)
            assert isinstance(msg, list) and msg[0] in (2, 3, 4), raw
            if msg[0] == 2:
                assert len(msg) == 4 and isinstance(msg[1], str) and len(msg[1]) <= 36
                _, uid, action, payload = msg
                valid(action, payload)  # a CALL of the central system, by its schema
                self.calls_in.append((action, payload))
                answer = self.answers.get(action, ("error", "NotImplemented"))
                if isinstance(answer, tuple):
                    frame = [4, uid, answer[1], f"{action} refused by the test", {}]
                else:
                    frame = [3, uid, answer]
                await self.ws.send(json.dumps(frame))
            else:
                fut = self.pending.pop(msg[1], None)
                assert fut is not None, f"answer to an unknown call: {raw}"
                fut.set_result(msg)

    async def call(self, action: str, payload: dict) -> dict:
        valid(action, payload)  # our own CALL is valid too
        uid = str(uuid.uuid4())
        fut = asyncio.get_running_loop().create_future()
        self.pending[uid] = fut
        await self.ws.send(json.dumps([2, uid, action, payload]))
        msg = await asyncio.wait_for(fut, 20)
        assert msg[0] == 3, f"{action} answered with a CALLERROR: {msg}"
        assert len(msg) == 3 and msg[1] == uid
        valid(f"{action}Response", msg[2])
        return msg[2]

    async def close(self):
        await self.ws.close()
        self.task.cancel()
        await asyncio.gather(self.task, return_exceptions=True)


def auth():
    from websockets.headers import build_authorization_basic

    return {"Authorization": build_authorization_basic("EVCS2-CP1", "sim-only-0123456789")}


def test_raw_charge_point_is_understood_and_answers_match_the_schemas(bus_pair, free_port, arun):
    async def main():
        port = free_port()
        async with Rig(bus_pair, device(port), sessions=[], failsafe_limit_kw=22.0) as rig:
            await asyncio.sleep(0.2)
            await rig.sim.stop()  # only the raw charge point talks to the driver
            answers = {
                "GetConfiguration": {"configurationKey": [
                    {"key": "ChargingScheduleAllowedChargingRateUnit", "readonly": True,
                     "value": "Current"},
                    {"key": "ChargeProfileMaxStackLevel", "readonly": True, "value": "3"}]},
                "ChangeConfiguration": {"status": "Accepted"},
                "SetChargingProfile": {"status": "Accepted"},
                "ClearChargingProfile": {"status": "Accepted"},
            }
            async with connect(f"ws://127.0.0.1:{port}/EVCS2-CP1", subprotocols=["ocpp1.6"],
                               additional_headers=auth(), proxy=None) as ws:
                assert ws.subprotocol == "ocpp1.6"
                cp = RawChargePoint(ws, answers)
                now = rig.clock.now()
                t = now.isoformat().replace("+00:00", "Z")
                boot = await cp.call("BootNotification", {"chargePointVendor": "Raw",
                                                          "chargePointModel": "Wire"})
                assert boot["status"] == "Accepted" and boot["interval"] == 60
                for c in (1, 2):
                    await cp.call("StatusNotification", {"connectorId": c,
                                                         "errorCode": "NoError",
                                                         "status": "Available"})
                # the driver's boot set-up, all by the schemas (checked in _recv)
                await until(lambda: any(a == "SetChargingProfile" for a, _ in cp.calls_in),
                            what="fail-safe profile")
                actions = [a for a, _ in cp.calls_in]
                assert actions[0] == "GetConfiguration"
                failsafe = next(p for a, p in cp.calls_in if a == "SetChargingProfile")
                assert failsafe["connectorId"] == 0
                prof = failsafe["csChargingProfiles"]
                assert prof["chargingProfilePurpose"] == "TxDefaultProfile"
                # the charger allows Current only: 22 kW -> 31.8 A on 3 phases of 230 V
                assert prof["chargingSchedule"]["chargingRateUnit"] == "A"
                assert prof["chargingSchedule"]["chargingSchedulePeriod"][0]["limit"] == \
                    pytest.approx(31.8)
                assert (await cp.call("Heartbeat", {}))["currentTime"]
                assert (await cp.call("Authorize", {"idTag": "TAG1"}))["idTagInfo"]["status"] \
                    == "Accepted"
                await cp.call("StatusNotification", {"connectorId": 2, "errorCode": "NoError",
                                                     "status": "Charging"})
                start = await cp.call("StartTransaction", {"connectorId": 2, "idTag": "TAG1",
                                                           "meterStart": 1000, "timestamp": t})
                tx = start["transactionId"]
                await cp.call("MeterValues", {"connectorId": 2, "transactionId": tx,
                                              "meterValue": [{"timestamp": t, "sampledValue": [
                    {"value": "7.4", "measurand": "Power.Active.Import", "unit": "kW"},
                    {"value": "3.5", "measurand": "Energy.Active.Import.Register",
                     "unit": "kWh"},
                    {"value": "10.7", "measurand": "Current.Import", "phase": "L1",
                     "unit": "A"},
                    {"value": "55", "measurand": "SoC", "unit": "Percent"}]}]})
                m: EvcsMeasurement = await until(
                    lambda: next((x for x in reversed(rig.meas) if x.valid
                                  and rig.plug(x).e_delivered_kwh is not None), None),
                    what="measurement of the raw charger")
                got = rig.plug(m)
                assert (got.status, got.session_id) == ("charging", str(tx))
                assert got.p_kw == pytest.approx(7.4)
                assert got.e_delivered_kwh == pytest.approx(2.5)  # 3.5 kWh - meterStart 1 kWh
                assert got.soc == pytest.approx(0.55)
                # a set-point -> TxProfile in A with the phase count, valid until valid_until
                rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 9.0}, valid_s=60))
                await until(lambda: rig.driver.counters["setpoints_applied"] == 1,
                            what="set-point applied")
                tx_prof = [p for a, p in cp.calls_in if a == "SetChargingProfile"][-1]
                assert tx_prof["connectorId"] == 2
                prof = tx_prof["csChargingProfiles"]
                assert prof["chargingProfilePurpose"] == "TxProfile"
                assert prof["transactionId"] == tx and prof["stackLevel"] <= 3
                period = prof["chargingSchedule"]["chargingSchedulePeriod"][0]
                assert period == {"startPeriod": 0, "limit": 13.0, "numberPhases": 3}
                valid_to = dt.datetime.fromisoformat(prof["validTo"].replace("Z", "+00:00"))
                assert valid_to == rig.clock.now() + dt.timedelta(seconds=60)
                assert prof["chargingSchedule"]["duration"] == 60
                # a CALLERROR from the charger is counted and in health
                answers["SetChargingProfile"] = ("error", "InternalError")
                rig.b.publish(rig.driver.cmd_key, rig.setpoint({"T2-2": 8.0}, valid_s=60))
                await until(lambda: rig.driver.counters["calls_error"] >= 1, what="CallError")
                assert "InternalError" in rig.driver.last_call_failure
                stop = await cp.call("StopTransaction", {"meterStop": 4000, "timestamp": t,
                                                         "transactionId": tx})
                assert "idTagInfo" in stop
                # an unknown action gets a CALLERROR, framed by the rules
                uid = "x1"
                fut = asyncio.get_running_loop().create_future()
                cp.pending[uid] = fut
                await ws.send(json.dumps([2, uid, "NoSuchAction", {}]))
                err = await asyncio.wait_for(fut, 20)
                assert err[0] == 4 and err[1] == uid and isinstance(err[2], str) \
                    and isinstance(err[3], str) and isinstance(err[4], dict)
                assert err[2] in ("NotSupported", "NotImplemented")
                await cp.close()

    arun(main(), timeout=60)


def test_no_ocpp_subprotocol_is_refused(bus_pair, free_port, arun):
    from websockets.exceptions import InvalidStatus

    async def main():
        port = free_port()
        async with Rig(bus_pair, device(port), sessions=[]) as rig:
            await rig.sim.stop()
            await asyncio.sleep(0.1)
            with pytest.raises(InvalidStatus) as err:
                async with connect(f"ws://127.0.0.1:{port}/EVCS2-CP1",
                                   additional_headers=auth(), proxy=None):
                    pass
            assert err.value.response.status_code == 400

    arun(main(), timeout=60)


@pytest.fixture
def self_signed(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    cert, key = tmp_path / "cs.pem", tmp_path / "cs.key"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True)
    return cert, key


def test_security_profile_2_tls(bus_pair, free_port, arun, self_signed):
    cert, key = self_signed

    async def main():
        dev = device(free_port(), security_profile=2, tls_cert=str(cert), tls_key=str(key))
        async with Rig(bus_pair, dev) as rig:
            await rig.sim.wait_connected()
            await rig.charging()
            assert rig.sim.charge_points["EVCS2-CP1"].url().startswith("wss://")
            # plain ws:// to a TLS server does not get a WebSocket
            with pytest.raises(Exception):  # noqa: B017 (any handshake failure)
                async with connect(f"ws://127.0.0.1:{dev.port}/EVCS2-CP1",
                                   subprotocols=["ocpp1.6"], additional_headers=auth(),
                                   proxy=None, open_timeout=2):
                    pass
            # TLS without the password is refused too (profile 2 = TLS + basic auth)
            ctx = ssl.create_default_context(cafile=str(cert))
            from websockets.exceptions import InvalidStatus

            with pytest.raises(InvalidStatus) as err:
                async with connect(f"wss://127.0.0.1:{dev.port}/EVCS2-CP1",
                                   subprotocols=["ocpp1.6"], ssl=ctx, proxy=None):
                    pass
            assert err.value.response.status_code == 401

    arun(main(), timeout=60)


def test_config_rejects_inconsistent_ocpp_devices():
    from evdispatch.controller.config import parse_config
    from evdispatch.errors import ConfigError

    raw = CFG.model_dump(by_alias=True, exclude_none=True)
    dev = next(d for d in raw["devices"] if d["id"] == "EVCS2")
    dev["security_profile"] = 2
    dev["charge_points"][0]["connectors"] = {1: "T2-1", 2: "T2-9"}
    dev["charge_points"][0].pop("password")
    with pytest.raises(ConfigError) as err:
        parse_config(raw)
    text = str(err.value)
    assert "tls_cert: required for security_profile 2" in text
    assert "password: required for security_profile 2" in text
    assert "unknown plug 'T2-9'" in text
