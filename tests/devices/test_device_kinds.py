"""Device kinds as types: what a device is comes from its family's config model, never from
its ``driver`` name, so that a new family touches only its own folder and the registry."""

from __future__ import annotations

import ast
import datetime as dt
from pathlib import Path

import pytest

from evdispatch.controller.config import load_config
from evdispatch.controller.realtime.snapshot import MeasurementCache
from evdispatch.drivers import FAMILIES, device_models, simulator_class
from evdispatch.messages import MESSAGES, DeviceKind, EvcsMeasurement, PlugState
from evdispatch.paths import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[2]
#: Folders whose code must not choose by driver name (the families' own folders may).
SCANNED = ("evdispatch", "controller", "sim_devices", "benchmarks")
#: The registry itself, and the family-neutral driver modules.
NEUTRAL_DRIVER_FILES = ("drivers/config.py", "drivers/base.py", "drivers/evcs_limits.py",
                        "drivers/modbus_map.py")


def _sources() -> list[Path]:
    files = [p for d in SCANNED for p in (ROOT / d).rglob("*.py")]
    return files + [ROOT / f for f in NEUTRAL_DRIVER_FILES]


def _driver_name_uses(tree: ast.AST) -> list[tuple[int, str]]:
    """Comparisons with a family name, dicts keyed by family names, and comparisons of a
    ``.driver`` attribute or ``["driver"]`` item with anything."""
    names = set(FAMILIES)
    found = []

    def is_driver_field(node) -> bool:
        return (isinstance(node, ast.Attribute) and node.attr == "driver") or (
            isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant)
            and node.slice.value == "driver")

    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            parts = [node.left, *node.comparators]
            consts = [p.value for p in parts if isinstance(p, ast.Constant)]
            if any(c in names for c in consts if isinstance(c, str)):
                found.append((node.lineno, "comparison with a driver name"))
            elif any(is_driver_field(p) for p in parts):
                found.append((node.lineno, "comparison of a device's driver field"))
        elif isinstance(node, ast.Dict):
            keys = [k.value for k in node.keys if isinstance(k, ast.Constant)]
            if any(k in names for k in keys if isinstance(k, str)):
                found.append((node.lineno, "dict keyed by driver names"))
    return found


def test_no_code_outside_the_families_chooses_by_driver_name():
    offenders = []
    for path in _sources():
        tree = ast.parse(path.read_text(), filename=str(path))
        offenders += [f"{path.relative_to(ROOT)}:{line}: {what}"
                      for line, what in _driver_name_uses(tree)]
    assert not offenders, "choose by device kind, not driver name:\n" + "\n".join(offenders)


def test_the_scan_finds_what_it_forbids():
    """The check above can fail: each forbidden form is found in a snippet."""
    code = ("if dev.driver == 'x': pass\n"
            "k = {'evcs_can': 1}\n"
            "ok = name != 'pmu_c37118'\n"
            "y = d['driver'] in ('a',)\n")
    lines = [line for line, _ in _driver_name_uses(ast.parse(code))]
    assert lines == [1, 2, 3, 4]


def test_every_family_declares_its_kind_messages_and_simulator():
    models = device_models()
    assert [m.model_fields["driver"].annotation.__args__[0] for m in models] == list(FAMILIES)
    for model in models:
        assert isinstance(model.kind, DeviceKind)
        assert model.kind in MESSAGES
        assert model.simulator is not None
    site = load_config(CONFIG_DIR / "ell-sim-ocpp.yaml")
    for dev in site.devices:
        sim = simulator_class(dev)
        assert callable(getattr(sim, "for_device", None)), sim
        assert dev.measurement_type is MESSAGES[dev.kind][0]
        assert dev.controllable == (dev.kind != DeviceKind.PMU)


def test_devices_of_answers_by_kind_whatever_the_protocol():
    site = load_config(CONFIG_DIR / "ell-sim-ocpp.yaml")
    assert [d.id for d in site.devices_of("evcs")] == ["EVCS1", "EVCS2"]
    assert {d.driver for d in site.devices_of(DeviceKind.EVCS)} == {"evcs_can", "evcs_ocpp16"}
    assert [d.id for d in site.devices_of("bess")] == ["BESS1", "BESS2"]
    assert site.gcp_pmu.id == "PMU-B01"
    with pytest.raises(ValueError):
        site.devices_of("meter")


def test_snapshot_sorts_an_ocpp_station_by_its_message_type():
    """The crash of the bundled OCPP site: the snapshot took the section from a dict of
    driver names, which had no ``evcs_ocpp16`` (KeyError on EVCS2's first measurement)."""
    site = load_config(CONFIG_DIR / "ell-sim-ocpp.yaml")
    t = dt.datetime(2016, 6, 16, 10, tzinfo=dt.UTC)
    cache = MeasurementCache(site, lambda: t)
    meas = EvcsMeasurement(device="EVCS2", valid=True, ts=t, plugs=[
        PlugState(plug="T2-1", status="charging", p_kw=7.0),
        PlugState(plug="T2-2", status="unknown")])
    cache.put("ell/meas/EVCS2", meas)
    # a message of the wrong type for the device is not taken
    cache.put("ell/meas/EVCS1", meas.model_copy(update={"device": "BESS1"}))
    snap = cache.snapshot(5.0)
    assert snap.evcs == {"EVCS2": meas}
    assert "BESS1" not in snap.bess and snap.excluded["BESS1"] == "no measurement yet"
