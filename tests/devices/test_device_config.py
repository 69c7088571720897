"""The device families' configuration models: typed, strict, and light to import."""

from __future__ import annotations

import subprocess
import sys

import pytest
from pydantic import ValidationError

from evdispatch.controller.config import load_config
from evdispatch.drivers.config import bundled_file, resolve_file
from evdispatch.drivers.pmu_c37118.config import PmuDevice
from evdispatch.paths import CONFIG_DIR


def test_site_schema_imports_no_protocol_library():
    """check-config on an edge host: the site schema and its device models import neither
    pymodbus nor python-can nor cantools (the drivers import them on first use)."""
    code = (
        "import sys\n"
        "from evdispatch.controller.config import load_config\n"
        f"cfg = load_config({str(CONFIG_DIR / 'ell-sim.yaml')!r})\n"
        "from evdispatch.drivers.evcs_can import EvcsCanDevice, config\n"
        "print(sorted(m for m in ('can', 'cantools', 'pymodbus') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert out.strip() == "[]"


def test_device_models_are_the_site_schema():
    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    kinds = {d.id: type(d).__module__ for d in cfg.devices}
    assert kinds["BESS1"] == "evdispatch.drivers.bess_modbus.config"
    assert kinds["EVCS1"] == "evdispatch.drivers.evcs_can.config"
    assert kinds["PMU-B01"] == "evdispatch.drivers.pmu_c37118.config"
    with pytest.raises(ValidationError, match="poll_s"):  # a PMU's period is 1/publish_hz
        PmuDevice(id="P", driver="pmu_c37118", host="h", idcode=1, bus="B01", poll_s=0.1)
    assert PmuDevice(id="P", driver="pmu_c37118", host="h", idcode=1, bus="B01",
                     publish_hz=25.0).poll_s == pytest.approx(0.04)


def test_relative_files_resolve_against_the_site_or_the_bundle(tmp_path):
    cfg = load_config(CONFIG_DIR / "ell-sim.yaml")
    assert resolve_file("can/evcs.dbc", cfg) == (CONFIG_DIR / "can" / "evcs.dbc").resolve()
    assert resolve_file("can/evcs.dbc") == bundled_file("can/evcs.dbc")
    assert bundled_file("can/evcs.dbc").is_file()
    assert resolve_file(tmp_path / "x.dbc", cfg) == tmp_path / "x.dbc"
