"""The layering the code's docstrings state, checked on every module's imports (ast).

- The contract (``evdispatch/*.py``) imports nothing of the project but the contract.
- The neutral physics (``evdispatch/physics``) imports the contract and itself.
- A device family imports the contract, the neutral driver modules and its own family;
  the neutral driver modules import the contract and each other.
- Simulators import the contract, the physics and the drivers' codecs, maps and config
  models, never a driver module and never the controller.
- The controller reaches drivers and simulators only at its composition roots (the
  commands and the HIL, which hand the registry to the daemon); the site schema takes the
  families' config models from the registry and the neutral driver modules.

Imports under ``if TYPE_CHECKING:`` are left out: they name types for readers and checkers
and create no dependency when the code runs.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Repository folder -> package of the import root (pyproject's package-dir).
PACKAGES = {"evdispatch": "evdispatch", "controller": "evdispatch.controller",
            "drivers": "evdispatch.drivers", "sim_devices": "evdispatch.sim_devices"}
CONTRACT = ("evdispatch.bus", "evdispatch.clock", "evdispatch.errors", "evdispatch.messages",
            "evdispatch.paths", "evdispatch")
NEUTRAL_DRIVERS = ("evdispatch.drivers", "evdispatch.drivers.base", "evdispatch.drivers.config",
                   "evdispatch.drivers.modbus_map", "evdispatch.drivers.evcs_limits",
                   "evdispatch.drivers.c37118")
#: Controller modules that compose the system: they may import the registry and simulators.
COMPOSITION_ROOTS = ("evdispatch.controller.commands", "evdispatch.controller.hil",
                     "evdispatch.controller.cli")


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT)
    parts = [PACKAGES[rel.parts[0]], *rel.parts[1:]]
    parts[-1] = parts[-1].removesuffix(".py")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module) of every project import in ``source`` (relative ones resolved;
    ``from pkg import name`` counted as ``pkg.name``, which may be a module or a name)."""
    tree = ast.parse(source)
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    package = module if is_package else module.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join([*anchor, base]) if base else ".".join(anchor)
            out += [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return [(ln, name) for ln, name in out if name.split(".")[0] == "evdispatch"]


def _under(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _family(name: str) -> str | None:
    """The device family package of ``name`` (``evdispatch.drivers.evcs_can``), if any."""
    parts = name.split(".")
    if len(parts) >= 3 and parts[:2] == ["evdispatch", "drivers"]:
        fam = ".".join(parts[:3])
        if (ROOT / "drivers" / parts[2]).is_dir() and not _under(fam, NEUTRAL_DRIVERS[1:]):
            return fam
    return None


def violation(module: str, imported: str) -> str | None:
    """Why ``module`` may not import ``imported`` (None if it may)."""
    if module in CONTRACT[:-1] or module == "evdispatch":
        ok = imported in CONTRACT or imported.rsplit(".", 1)[0] in CONTRACT
        return None if ok else "the contract imports only the contract"
    if _under(module, ("evdispatch.physics",)):
        return None if _under(imported, ("evdispatch.physics", *CONTRACT[:-1])) else \
            "the physics imports only the contract"
    if _under(module, ("evdispatch.drivers",)):
        own = _family(module)
        target = _family(imported)
        if _under(imported, ("evdispatch.controller", "evdispatch.sim_devices")):
            return "drivers import only the contract and the drivers"
        if target is not None and target != own and module != "evdispatch.drivers":
            return f"a driver module imports another family ({target})"
        return None
    if _under(module, ("evdispatch.sim_devices",)):
        if _under(imported, ("evdispatch.controller",)):
            return "simulators never import the controller"
        if imported.endswith(".driver") or ".driver." in imported:
            return "simulators import codecs and maps, never a driver"
        return None
    if _under(module, ("evdispatch.controller",)):
        if _under(module, COMPOSITION_ROOTS):
            return None
        if _under(imported, ("evdispatch.sim_devices",)):
            return "the controller reaches simulators only from its commands and the HIL"
        if _under(imported, ("evdispatch.drivers",)):
            neutral = _under(imported, NEUTRAL_DRIVERS[1:]) or imported in (
                "evdispatch.drivers", "evdispatch.drivers.device_models",
                "evdispatch.drivers.raw_entries")
            if module == "evdispatch.controller.config" and neutral:
                return None
            return "the controller reaches drivers only through the registry the run " \
                   "command hands the daemon"
        return None
    return None


def _modules():
    for folder in PACKAGES:
        for path in sorted((ROOT / folder).rglob("*.py")):
            if ".venv" not in path.parts and "static" not in path.parts:
                yield path


def test_every_module_keeps_to_its_layer():
    found = []
    for path in _modules():
        mod = module_name(path)
        for line, imported in imports_of(path.read_text(), mod, path.name == "__init__.py"):
            why = violation(mod, imported)
            if why:
                found.append(f"{path.relative_to(ROOT)}:{line}: {imported}: {why}")
    assert not found, "layering broken:\n" + "\n".join(found)


@pytest.mark.parametrize("module, source, bad", [
    ("evdispatch.messages", "from evdispatch.controller import config", True),
    ("evdispatch.messages", "from evdispatch.errors import ConfigError", False),
    ("evdispatch.sim_devices.plant", "from evdispatch.controller.grid import lopf", True),
    ("evdispatch.sim_devices.plant", "from evdispatch.physics import loadflow", False),
    ("evdispatch.sim_devices.evcs", "from evdispatch.drivers.evcs_can.driver import X", True),
    ("evdispatch.sim_devices.evcs", "from evdispatch.drivers.evcs_can.codec import X", False),
    ("evdispatch.drivers.evcs_can.driver", "from evdispatch.drivers.evcs_ocpp16 import codec",
     True),
    ("evdispatch.drivers.evcs_can.driver", "from evdispatch.drivers.evcs_limits import X",
     False),
    ("evdispatch.controller.daemon", "from evdispatch import drivers", True),
    ("evdispatch.controller.daemon", "import evdispatch.sim_devices.site", True),
    ("evdispatch.controller.config", "from evdispatch.drivers.evcs_ocpp16.codec import M",
     True),
    ("evdispatch.controller.commands.run", "from evdispatch import drivers", False),
    ("evdispatch.controller.realtime.mpc", "from ..grid import lopf", False),
    ("evdispatch.physics.network", "from evdispatch.controller import config", True),
    ("evdispatch.sim_devices.site",
     "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from evdispatch.controller"
     ".config import SiteConfig", False),
])
def test_the_check_can_fail(module, source, bad):
    """The rule catches a forbidden import (and lets an allowed one pass)."""
    got = [violation(module, name) for _, name in imports_of(source, module)]
    assert any(got) is bad, got
