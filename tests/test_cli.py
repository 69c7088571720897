"""The command line's contract: fast start, -v/-q anywhere, one exit-code mapping, init."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest
import yaml

from evdispatch.controller import cli
from evdispatch.controller.config import load_config
from evdispatch.errors import ConfigError, ConvergenceError, DataError, EvDispatchError, SolverError
from evdispatch.paths import CONFIG_DIR

HEAVY = ("numpy", "pandas", "scipy", "zenoh", "pymodbus", "can", "matplotlib", "highspy")


def _evdispatch(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "evdispatch", *args], capture_output=True,
                          text=True, timeout=120, **kw)


@pytest.mark.parametrize("argv", [["--version"], ["--help"]]
                         + [[name, "--help"] for name in cli.COMMANDS])
def test_start_imports_no_heavy_library(argv):
    code = (
        "import sys\nfrom evdispatch.controller.cli import main\n"
        f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
        f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout + out.stderr


def test_every_command_module_defines_its_command():
    import argparse

    for name, (module_name, help_text) in cli.COMMANDS.items():
        module = importlib.import_module(f"evdispatch.controller.commands.{module_name}")
        sub = argparse.ArgumentParser().add_subparsers()
        parser = module.add_parser(sub)
        assert parser.prog.endswith(name), (name, parser.prog)
        assert parser.get_default("func") is module.run
        assert help_text


def test_unknown_command_is_an_error():
    out = _evdispatch("nope")
    assert out.returncode == 2
    assert "invalid choice: 'nope'" in out.stderr


def test_verbose_and_quiet_before_or_after_the_command():
    site = str(CONFIG_DIR / "ell.yaml")
    for args in (["-v", "check-config", site], ["check-config", site, "-v"],
                 ["check-config", site, "-q"], ["-q", "check-config", site, "-vv"]):
        out = _evdispatch(*args)
        assert out.returncode == 0, (args, out.stderr)
        assert "OK" in out.stdout
    ns = cli.build_parser("check-config").parse_args(["-vv", "check-config", site])
    assert ns.verbose == 2 and ns.quiet is False
    ns = cli.build_parser("check-config").parse_args(["check-config", site, "-q"])
    assert ns.quiet is True and ns.verbose == 0


def test_exit_codes_are_mapped_once():
    assert cli.exit_code(SolverError("infeasible")) == 1
    assert cli.exit_code(ConvergenceError("no convergence")) == 1
    assert cli.exit_code(ConfigError(["a: b"])) == 2
    assert cli.exit_code(DataError("bad csv")) == 2
    assert cli.exit_code(EvDispatchError("other")) == 2


def test_bad_config_exits_2_with_its_path(tmp_path):
    raw = yaml.safe_load((CONFIG_DIR / "ell.yaml").read_text())
    raw["resources"]["bess"][0]["e_kwh"] = -1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(raw))
    out = _evdispatch("check-config", str(bad))
    assert out.returncode == 2
    assert "resources.bess[0].e_kwh" in out.stderr and "Traceback" not in out.stderr


def test_ctrl_c_exits_130_with_one_line():
    # SIGINT arrives while the command imports numpy, as a Ctrl-C during a slow start does.
    code = (
        "import builtins, os, signal, sys\n"
        # a shell's background job inherits SIGINT ignored; a terminal's Ctrl-C does not
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "from evdispatch.controller.cli import main\n"
        "real = builtins.__import__\n"
        "def hook(name, *a, **k):\n"
        "    if name == 'numpy':\n"
        "        builtins.__import__ = real\n"
        "        os.kill(os.getpid(), signal.SIGINT)\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = hook\n"
        f"sys.exit(main(['powerflow', '--config', {str(CONFIG_DIR / 'ell.yaml')!r}]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 130, out.stderr
    assert out.stderr == "evdispatch: interrupted\n"


def test_init_writes_a_site_that_loads_and_refuses_to_overwrite(tmp_path):
    dest = tmp_path / "my-site"
    out = _evdispatch("init", str(dest))
    assert out.returncode == 0, out.stderr
    for rel in ("ell.yaml", "ell-sim.yaml", "registers/bess.yaml", "can/evcs.dbc",
                "models/ev-EVCS1.json", "models/load-L1-ELLA.json", "models/pv-analog.json"):
        assert (dest / rel).is_file(), rel
    cfg = load_config(dest / "ell-sim.yaml")
    # the copy finds its own maps and models, not the bundled ones
    assert cfg.models_dir == (dest / "models").resolve()
    assert cfg.resolve("registers/bess.yaml") == (dest / "registers" / "bess.yaml").resolve()
    json.loads((dest / "models" / "pv-analog.json").read_text())
    again = _evdispatch("init", str(dest))
    assert again.returncode == 2 and "not an empty folder" in again.stderr
    unknown = _evdispatch("init", str(tmp_path / "x"), "--site", "nope")
    assert unknown.returncode == 2 and "no bundled site 'nope'" in unknown.stderr
    assert not (tmp_path / "x").exists()


def test_a_missing_extra_is_named_in_one_line(tmp_path):
    """On a base install the numerical commands name the extra to install and exit 2, never
    a ModuleNotFoundError traceback: numpy hidden from a child process by a stub that
    refuses it."""
    import subprocess
    import sys

    hide = tmp_path / "hide"
    hide.mkdir()
    (hide / "sitecustomize.py").write_text(
        "import sys\n"
        "class _Refuse:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'numpy':\n"
        "            raise ModuleNotFoundError(f\"No module named '{name}'\", name=name)\n"
        "sys.meta_path.insert(0, _Refuse())\n")
    from evdispatch.paths import CONFIG_DIR

    env = {**__import__("os").environ, "PYTHONPATH": str(hide)}
    out = subprocess.run([sys.executable, "-m", "evdispatch", "plan", "--config",
                          str(CONFIG_DIR / "ell.yaml"), "--date", "2016-06-16", "--out",
                          str(tmp_path / "p")], capture_output=True, text=True, env=env,
                         timeout=120)
    assert out.returncode == 2, out.stderr
    assert 'pip install "evdispatch[plan]"' in out.stderr
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
