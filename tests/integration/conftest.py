"""Fixtures of the integration tests: the hosts the in-process API clients name."""

from __future__ import annotations

import pytest

#: the API's own default (localhost) and the hosts the tests' clients send: Starlette's TestClient
#: sends ``testserver``, the ASGI-transport clients ``api`` (their ``base_url="http://api"``)
TEST_TRUSTED_HOSTS = "localhost,testserver,api"


@pytest.fixture(autouse=True)
def api_trusted_hosts(monkeypatch):
    """``FUSEMAP_API_TRUSTED_HOSTS`` for every API a test builds, so clients that never open a
    socket may name their made-up hosts; the default stays loopback only (its test,
    tests/integration/test_api_hosts.py, removes this)."""
    monkeypatch.setenv("FUSEMAP_API_TRUSTED_HOSTS", TEST_TRUSTED_HOSTS)
    return TEST_TRUSTED_HOSTS
