"""Fixtures of the grid tests: the ELL network and test networks built in code."""

from __future__ import annotations

import pytest

from evdispatch.paths import CONFIG_DIR

ELL_YAML = CONFIG_DIR / "ell.yaml"


@pytest.fixture(scope="session")
def ell_cfg():
    from evdispatch.controller.config import load_config

    return load_config(ELL_YAML)


@pytest.fixture(scope="session")
def ell_net(ell_cfg):
    from evdispatch.physics.network import build_network

    return build_network(ell_cfg)
