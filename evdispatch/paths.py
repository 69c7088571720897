"""Where evdispatch finds things outside the code: the bundled sites and the data folder.

- The bundled sites (``config/`` of the repository, :mod:`evdispatch.sites` once installed)
  are package data, found with :mod:`importlib.resources`, so a wheel installed anywhere
  finds them. A site file names its register maps, CAN databases and models relative to
  itself (:meth:`~evdispatch.controller.config.SiteConfig.resolve`), so a user's own site
  folder (``evdispatch init DIR``) works the same way.
- The data folder (real history sets, never copied into the repository) is behind one
  setting: ``$EVDISPATCH_DATA``; by default ``../shared/data`` beside a source checkout.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

#: Folder of the bundled site files (site YAMLs, register maps, DBC, fitted models).
CONFIG_DIR = Path(str(resources.files("evdispatch.sites")))

#: The fitted forecast models of the bundled sites (``models/`` beside their YAML files).
MODELS_DIR = CONFIG_DIR / "models"

#: The source checkout holding this package, or None when installed from a wheel.
_checkout = Path(__file__).resolve().parents[1]
REPO_ROOT: Path | None = _checkout if (_checkout / "pyproject.toml").is_file() else None


def bundled_sites() -> list[str]:
    """Names of the bundled sites (``ell`` for ``ell.yaml``), sorted."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def data_dir() -> Path:
    """The data folder: ``$EVDISPATCH_DATA``, else ``../shared/data`` beside the checkout.

    Installed from a wheel without the variable, ``./data`` of the working folder. The
    folder is not checked for existence; callers that need it raise a clear error.
    """
    env = os.environ.get("EVDISPATCH_DATA")
    if env:
        return Path(env).expanduser().resolve()
    if REPO_ROOT is not None:
        return (REPO_ROOT.parent / "shared" / "data").resolve()
    return (Path.cwd() / "data").resolve()
