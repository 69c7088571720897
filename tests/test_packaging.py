"""The distribution: one import root, every package listed, and a wheel that works anywhere.

The wheel test builds the wheel from this checkout, installs it into a fresh virtual
environment (its dependencies taken from the test environment, so no network is needed) and
runs ``init``, ``check-config`` and a small ``plan`` from an empty folder: the bundled site
files must come from the installed package, not from the checkout.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pandas as pd
import pytest

from evdispatch.paths import REPO_ROOT

pytestmark = pytest.mark.skipif(REPO_ROOT is None, reason="needs the source checkout")


def _pyproject() -> dict:
    return tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_listed_and_mapped():
    tool = _pyproject()["tool"]["setuptools"]
    listed, mapping = set(tool["packages"]), tool["package-dir"]
    found = set()
    for name, folder in mapping.items():
        root = REPO_ROOT / folder
        for init in root.rglob("__init__.py"):
            rel = init.parent.relative_to(root)
            if "__pycache__" in rel.parts:
                continue
            found.add(".".join([name, *rel.parts]) if rel.parts else name)
    assert found == listed, f"unlisted: {sorted(found - listed)}, stale: {sorted(listed - found)}"
    assert all(n == "evdispatch" or n.startswith("evdispatch.") for n in listed)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    # setuptools stages the wheel in the checkout's build/: removed again unless it was there
    staging = REPO_ROOT / "build"
    ours = not staging.exists()
    try:
        subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir",
                        str(out), str(REPO_ROOT)], check=True, capture_output=True, timeout=600)
        (whl,) = out.glob("evdispatch-*.whl")
        yield whl
    finally:
        if ours:
            shutil.rmtree(staging, ignore_errors=True)


def test_wheel_has_one_root_and_the_site_files(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    roots = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert roots == {"evdispatch"}
    for rel in ("sites/ell.yaml", "sites/ell-sim.yaml", "sites/registers/bess.yaml",
                "sites/can/evcs.dbc", "sites/models/ev-EVCS1.json",
                "sites/models/load-L1-ELLA.json", "sites/models/pv-analog.json",
                "controller/cli.py", "drivers/base.py", "sim_devices/plant.py", "messages.py"):
        assert f"evdispatch/{rel}" in names, rel


@pytest.mark.slow
def test_wheel_installed_elsewhere_inits_checks_and_plans(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    bin_dir = venv / "bin"
    site = subprocess.run([str(bin_dir / "python"), "-c",
                           "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    # The test environment's libraries, not its editable evdispatch (a .pth inside an added
    # folder is not executed, so the editable finder stays out).
    Path(site, "_test_env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(bin_dir / "python"), "-m", "pip", "install", "-q", "--no-deps",
                    "--no-index", str(wheel)], check=True, timeout=300)
    work = tmp_path / "empty"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "EVDISPATCH_DATA")}
    env["MPLBACKEND"] = "Agg"

    def run(*args):
        return subprocess.run([str(bin_dir / "evdispatch"), *args], cwd=work, env=env,
                              capture_output=True, text=True, timeout=900)

    where = subprocess.run([str(bin_dir / "python"), "-c",
                            "import evdispatch.sites as s; print(s.__file__)"], cwd=work,
                           env=env, capture_output=True, text=True, check=True).stdout
    assert where.startswith(site), where
    out = run("init", "my-site")
    assert out.returncode == 0, out.stderr
    out = run("check-config", "my-site/ell-sim.yaml")
    assert out.returncode == 0 and "8 devices" in out.stdout, out.stderr
    out = run("plan", "--config", "my-site/ell.yaml", "--date", "2016-06-16",
              "--scenarios", "1x1x1", "--no-evaluate", "--no-figures", "--out", "plan")
    assert out.returncode == 0, out.stderr
    plan = pd.read_csv(work / "plan" / "plan.csv")
    assert len(plan) == 288 and plan["p_disp_kw"].notna().all()
