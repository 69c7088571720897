"""Fixtures of the real-time tests: the ELL site and its network (the shared fixtures are in
tests/conftest.py, the small site of many tests in tests/support/sites.py)."""

from __future__ import annotations

import pytest

from evdispatch.controller.config import parse_config
from evdispatch.paths import CONFIG_DIR
from tests.support.sites import site_dict  # noqa: F401 - the tests of this folder use it


@pytest.fixture
def site():
    """The small site's SiteConfig (no file)."""
    return parse_config(site_dict())


@pytest.fixture(scope="session")
def ell_cfg():
    from evdispatch.controller.config import load_config

    return load_config(CONFIG_DIR / "ell.yaml")


@pytest.fixture(scope="session")
def ell_net(ell_cfg):
    from evdispatch.physics.network import build_network

    return build_network(ell_cfg)
