"""Fixtures of the real-time math tests: the ELL site and its network."""

from __future__ import annotations

import pytest

from evdispatch.controller.paths import CONFIG_DIR


@pytest.fixture(scope="session")
def ell_cfg():
    from evdispatch.controller.config import load_config

    return load_config(CONFIG_DIR / "ell.yaml")


@pytest.fixture(scope="session")
def ell_net(ell_cfg):
    from evdispatch.controller.grid.network import build_network

    return build_network(ell_cfg)
