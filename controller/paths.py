"""Where evdispatch finds things outside the package: the data folder and the shipped config.

The data folder (real history sets, never copied into the repository) is behind one setting:
the environment variable ``EVDISPATCH_DATA``; by default ``../shared/data`` next to the
repository checkout.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Root of the source checkout (one level above the ``controller`` package).
REPO_ROOT = Path(__file__).resolve().parents[1]

#: Folder of the shipped configuration (site YAML, register maps, DBC, fitted models).
CONFIG_DIR = REPO_ROOT / "config"

#: Folder of the fitted forecast models written by ``evdispatch train``.
MODELS_DIR = CONFIG_DIR / "models"


def data_dir() -> Path:
    """Return the data folder: ``$EVDISPATCH_DATA`` or ``<repo>/../shared/data``.

    The folder is not checked for existence; callers that need it raise a clear error.
    """
    env = os.environ.get("EVDISPATCH_DATA")
    if env:
        return Path(env).expanduser().resolve()
    return (REPO_ROOT.parent / "shared" / "data").resolve()
