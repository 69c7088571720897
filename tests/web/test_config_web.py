"""The ``web`` section of the site schema, the token file's rules and which routes exist."""

from __future__ import annotations

import os

import pytest

from evdispatch.controller.config import parse_config
from evdispatch.controller.web.app import create_app, read_tokens
from evdispatch.errors import ConfigError
from tests.support.sites import site_dict


def test_web_section_defaults_off_and_bad_listen():
    without = {k: v for k, v in site_dict().items() if k != "web"}  # no section: the default
    assert parse_config(without).web.listen == "127.0.0.1:8080"
    assert parse_config({**site_dict(), "web": None}).web is None
    cfg = parse_config({**site_dict(), "web": {"listen": "[::1]:0", "read_only": True}})
    assert cfg.web.read_only and cfg.web.listen == "[::1]:0"
    for bad in ({"listen": "localhost"}, {"listen": "127.0.0.1:8080", "colour": 1},
                {"client_queue": 1}):
        with pytest.raises(ConfigError, match="web"):
            parse_config({**site_dict(), "web": bad})


def test_token_file_must_be_private_and_well_formed(tmp_path):
    path = tmp_path / "tokens"
    path.write_text("# operators\nalice:0123456789abcdef0123\n")
    os.chmod(path, 0o644)
    with pytest.raises(PermissionError, match="0600"):
        read_tokens(path)
    os.chmod(path, 0o600)
    assert read_tokens(path) == {"alice": "0123456789abcdef0123"}
    path.write_text("alice:short\n")
    with pytest.raises(ValueError, match="name:token"):
        read_tokens(path)


class _Hub:
    source = "daemon"
    store = None

    def __init__(self):
        self.cfg = parse_config(site_dict())
        self.overrides = object()


def _writes(app) -> set[tuple[str, str]]:
    return {(r.path, m) for r in app.routes for m in (getattr(r, "methods", None) or ())
            if m in ("POST", "DELETE")}


@pytest.mark.parametrize(("read_only", "tokens", "writable"), [
    (False, {"op": "x" * 20}, True), (True, {"op": "x" * 20}, False), (False, None, False)])
def test_write_routes_exist_only_with_tokens_and_not_read_only(read_only, tokens, writable):
    app = create_app(_Hub(), read_only=read_only, tokens=tokens)
    try:
        got = _writes(app)
        assert bool(got) is writable
        if writable:
            assert got == {("/api/v1/login", "POST"), ("/api/v1/overrides", "POST"),
                           ("/api/v1/overrides/{oid}", "DELETE")}
    finally:
        app.state.query_pool.shutdown()
