"""Register maps and the CAN database are part of the site: ``check-config`` validates them.

A malformed map (``type: [int16]``, a missing required register) or a DBC without the
station's messages is a configuration error naming the device's YAML path, exit code 2 and
no traceback, instead of a driver crash at start.
"""

from __future__ import annotations

import shutil

import pytest

from evdispatch.controller.cli import main
from evdispatch.drivers.modbus_map import RegisterMapError, parse_map
from evdispatch.paths import CONFIG_DIR


@pytest.fixture
def site_dir(tmp_path):
    for name in ("ell.yaml", "ell-sim.yaml"):
        shutil.copy(CONFIG_DIR / name, tmp_path / name)
    shutil.copytree(CONFIG_DIR / "registers", tmp_path / "registers")
    shutil.copytree(CONFIG_DIR / "can", tmp_path / "can")
    return tmp_path


def check(path, capsys) -> tuple[int, str]:
    code = main(["check-config", str(path)])
    return code, capsys.readouterr().err


def test_shipped_site_passes(site_dir, capsys):
    assert check(site_dir / "ell-sim.yaml", capsys) == (0, "")


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("type: int32,  scale: 0.01,   unit: kW,   access: r",
         "type: [int32], scale: 0.01,   unit: kW,   access: r", "registers.p_kw.type: ['int32']"),
        ("p_set_kw:           {address: 100",
         "p_set_x:            {address: 100", "lacks required register(s): p_set_kw"),
        ("word_order: big", "word_order: [big]", "word_order: ['big']"),
    ],
)
def test_malformed_register_map_is_exit_2_with_the_device_path(
    site_dir, capsys, old, new, expected
):
    regs = site_dir / "registers" / "bess.yaml"
    text = regs.read_text()
    assert old in text
    regs.write_text(text.replace(old, new, 1))
    code, err = check(site_dir / "ell-sim.yaml", capsys)
    assert code == 2
    assert "devices[0] (BESS1).registers:" in err and expected in err
    assert "Traceback" not in err


def test_dbc_without_a_station_message_is_exit_2(site_dir, capsys):
    dbc = site_dir / "can" / "evcs.dbc"
    lines = dbc.read_text().splitlines()
    first_bo = next(i for i, ln in enumerate(lines) if ln.startswith("BO_ "))
    end = next(i for i in range(first_bo + 1, len(lines)) if not lines[i].strip())
    dbc.write_text("\n".join(lines[:first_bo] + lines[end:]) + "\n")
    code, err = check(site_dir / "ell-sim.yaml", capsys)
    assert code == 2
    assert ".dbc:" in err and "EVCS" in err and "Traceback" not in err


def test_unhashable_type_is_a_map_error_not_a_type_error():
    with pytest.raises(RegisterMapError, match=r"registers.x.type: \['int16'\]"):
        parse_map({"registers": {"x": {"address": 0, "type": ["int16"]}}})
