"""The site configuration: the shipped files are valid, and every invalid case gives one clear
message naming its YAML path, the bad value and what was expected — all problems at once."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import pydantic
import pytest
import yaml

from evdispatch.controller.config import SiteConfig, load_config, parse_config
from evdispatch.errors import ConfigError
from evdispatch.paths import CONFIG_DIR

ELL = CONFIG_DIR / "ell.yaml"


@pytest.fixture()
def raw() -> dict:
    return yaml.safe_load(ELL.read_text())


def problems_of(doc: dict) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(doc)
    return info.value.problems


def only(doc: dict) -> str:
    found = problems_of(doc)
    assert len(found) == 1, found
    return found[0]


@pytest.mark.parametrize("name", ["ell.yaml", "ell-sim.yaml"])
def test_shipped_configs_are_valid(name):
    cfg = load_config(CONFIG_DIR / name)
    assert isinstance(cfg, SiteConfig)
    assert cfg.slack_bus.id == "B01"
    assert [e.id for e in cfg.resources.evcs] == ["EVCS1", "EVCS2"]
    assert cfg.resources.evcs[0].p_max_kw == 172.5
    assert {b.id: b.e_kwh for b in cfg.resources.bess} == {"BESS1": 300, "BESS2": 25}
    assert sum(p.kwp for p in cfg.resources.pv) == pytest.approx(42.2)
    assert cfg.tz.key == "Europe/Zurich"


def test_sim_config_extends_site_and_replaces_devices():
    site, sim = load_config(CONFIG_DIR / "ell.yaml"), load_config(CONFIG_DIR / "ell-sim.yaml")
    assert sim.grid == site.grid and sim.resources == site.resources
    assert all(getattr(d, "host", "127.0.0.1") == "127.0.0.1" for d in sim.devices)
    assert sim.bus.zenoh.listen == ["tcp/127.0.0.1:17447"]
    assert sim.resolve("registers/bess.yaml") == (CONFIG_DIR / "registers/bess.yaml").resolve()


def test_line_fields_use_yaml_names(raw):
    cfg = parse_config(raw)
    line = cfg.grid.lines[0]
    assert (line.from_bus, line.to_bus) == ("B02", "B05")


def test_unknown_key(raw):
    raw["grid"]["lines"][3]["colour"] = "red"
    assert only(raw) == "grid.lines[3].colour: unknown key (got 'red'; check the spelling)"


def test_missing_required_key(raw):
    del raw["resources"]["bess"][1]["e_kwh"]
    assert only(raw) == "resources.bess[1].e_kwh: missing required key"


def test_wrong_type(raw):
    raw["resources"]["pv"][0]["kwp"] = "thirteen"
    msg = only(raw)
    assert msg.startswith("resources.pv[0].kwp: input should be a valid number")
    assert "(got 'thirteen')" in msg


def test_unknown_bus_reference(raw):
    raw["grid"]["lines"][3]["to"] = "B99"
    msg = only(raw)
    assert msg.startswith("grid.lines[3].to: unknown bus 'B99' (expected one of B01, B02")


def test_unknown_resource_bus(raw):
    raw["resources"]["evcs"][0]["bus"] = "B42"
    assert only(raw).startswith("resources.evcs[0].bus: unknown bus 'B42'")


@pytest.mark.parametrize("n_slack", [0, 2])
def test_exactly_one_slack(raw, n_slack):
    for bus in raw["grid"]["buses"]:
        bus.pop("slack", None)
    for bus in raw["grid"]["buses"][:n_slack]:
        bus["slack"] = True
    msg = only(raw)
    assert msg.startswith("grid.buses: exactly one slack bus (the GCP) is required")
    assert f"(got {n_slack}" in msg


@pytest.mark.parametrize(
    "section, kind",
    [(("grid", "buses"), "bus"), (("grid", "lines"), "branch"),
     (("resources", "bess"), "resource"), (("devices",), "device")],
)
def test_duplicate_id(raw, section, kind):
    node = raw
    for key in section:
        node = node[key]
    dup = node[0]["id"]
    node[1]["id"] = dup
    path = ".".join(section)
    found = problems_of(raw)
    assert f"{path}[1].id: duplicate {kind} id {dup!r} (already used at {path}[0])" in found


def test_duplicate_id_across_resource_kinds(raw):
    raw["resources"]["pv"][0]["id"] = "BESS1"
    found = problems_of(raw)
    assert any("duplicate resource id 'BESS1'" in p for p in found)


@pytest.mark.parametrize(
    "where, key, value",
    [(("grid", "lines", 0), "r_ohm_per_km", 0.0),
     (("grid", "lines", 0), "length_km", -1.0),
     (("grid", "lines", 0), "ampacity_a", 0),
     (("grid", "transformers", 1), "s_kva", 0),
     (("grid", "transformers", 1), "vk_pct", -4.0),
     (("resources", "bess", 0), "s_kva", 0)],
)
def test_non_positive_values(raw, where, key, value):
    node = raw
    for part in where:
        node = node[part]
    node[key] = value
    path = f"{where[0]}.{where[1]}[{where[2]}].{key}"
    assert only(raw) == f"{path}: input should be greater than 0 (got {value!r})"


def test_disconnected_network(raw):
    raw["grid"]["lines"] = [ln for ln in raw["grid"]["lines"] if ln["id"] != "L04-12"]
    msg = only(raw)
    assert msg == ("grid: network is not connected: no path from the slack bus 'B01' to B12")


def test_line_between_voltage_levels(raw):
    raw["grid"]["lines"][0]["from"] = "B01"
    found = problems_of(raw)
    assert any(p.startswith("grid.lines[0]: line joins buses of different voltage") for p in found)


def test_device_without_resource(raw):
    raw["devices"][0]["id"] = "BESS7"
    assert only(raw).startswith(
        "devices[0].id: bess_modbus device 'BESS7' has no resources.bess entry of that id")


def test_unknown_driver(raw):
    raw["devices"][0]["driver"] = "bess_profibus"
    assert only(raw).startswith("devices[0]: unknown driver 'bess_profibus'")


def test_soc_window(raw):
    raw["resources"]["bess"][0]["soc_init"] = 0.95
    assert only(raw).startswith("resources.bess[0]: need soc_min <= soc_init <= soc_max")


def test_all_problems_reported_at_once(raw):
    raw["grid"]["lines"][3]["to"] = "B99"
    raw["grid"]["lines"][0]["length_km"] = 0
    raw["site"]["colour"] = "red"
    raw["resources"]["evcs"][1]["max_active_plugs"] = 5
    found = problems_of(raw)
    assert len(found) == 4, found


def test_yaml_syntax_error_names_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("site: {id: x\ngrid: [\n")
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert "invalid YAML" in str(info.value) and "line" in str(info.value)


def test_extends_missing_base(tmp_path):
    f = tmp_path / "site.yaml"
    f.write_text("extends: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="extends: no such file 'nowhere.yaml'"):
        load_config(f)


def test_config_is_immutable(raw):
    cfg = parse_config(copy.deepcopy(raw))
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        cfg.grid.base_kva = 5


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "evdispatch", *args],
                          capture_output=True, text=True, timeout=60)


def test_check_config_cli_ok():
    res = _cli("check-config", str(ELL))
    assert res.returncode == 0, res.stderr
    assert "12 buses, 8 lines, 3 transformers" in res.stdout
    assert "2 loads, 3 pv, 2 bess, 2 evcs" in res.stdout


def test_check_config_cli_reports_problems(tmp_path, raw):
    raw["grid"]["lines"][3]["to"] = "B99"
    raw["grid"]["buses"][0]["slack"] = False
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(raw))
    res = _cli("check-config", str(bad))
    assert res.returncode == 2
    assert "grid.lines[3].to: unknown bus 'B99'" in res.stderr
    assert "exactly one slack bus" in res.stderr
    assert "Traceback" not in res.stderr


def test_config_dir_is_repo_config():
    assert Path(CONFIG_DIR, "ell.yaml").exists()
