"""The API served by uvicorn answers only the hosts it trusts (``FUSEMAP_API_TRUSTED_HOSTS``): a
request naming another host, as a page does after DNS rebinding, gets 400 with the error body
naming the host and the setting, before any route, the token check or the body is looked at;
every way the API is really reached still works (localhost and loopback addresses, an IP address
such as a pod's, the names the compose file and the Kubernetes manifest set, ``fusemap.client``,
the viewer page)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
import yaml

from fusemap.client import Client
from fusemap.runtime.bus import BusConfig
from services.api.app import create_app
from tests.conftest import serving

REPO = Path(__file__).resolve().parents[2]
VARIABLE = "FUSEMAP_API_TRUSTED_HOSTS"


@pytest.fixture
def served(router, tmp_path, monkeypatch):
    """``serve(trusted=None)``: the API on uvicorn with the trusted hosts given (None: the
    default), yielding (base URL on 127.0.0.1, port)."""
    def serve(trusted: str | None = None):
        if trusted is None:
            monkeypatch.delenv(VARIABLE, raising=False)          # tests/integration/conftest.py sets one
        else:
            monkeypatch.setenv(VARIABLE, trusted)
        app = create_app(bus=BusConfig(mode="client", connect=[router]), data_root=tmp_path / "data", token="t")
        return serving(app)
    return serve


def ask(url: str, method: str, path: str, host: str, **kw) -> httpx.Response:
    with httpx.Client(base_url=url, timeout=20) as c:
        return c.request(method, path, headers={"Host": host, **kw.pop("headers", {})}, **kw)


@pytest.mark.parametrize("method, path", [("GET", "/openapi.json"), ("GET", "/v1/jobs"), ("POST", "/v1/jobs"),
                                          ("DELETE", "/v1/jobs/j1"), ("GET", "/viewer"), ("GET", "/nowhere")])
def test_a_host_it_does_not_trust_gets_400_naming_the_host_and_the_setting(served, method, path):
    with served() as url:
        r = ask(url, method, path, "evil.example", content=b"{not json")
        port = url.rsplit(":", 1)[1]
        with_port = ask(url, method, path, f"evil.example:{port}")
    for answer in (r, with_port):
        assert answer.status_code == 400, answer.text
        body = answer.json()
        assert set(body) == {"error", "field"} and body["field"] == "host"
        assert "'evil.example'" in body["error"] and VARIABLE in body["error"], body


def test_localhost_and_the_loopback_addresses_are_answered(served):
    with served() as url:
        port = url.rsplit(":", 1)[1]
        for host in (f"localhost:{port}", "localhost", f"127.0.0.1:{port}", f"[::1]:{port}", f"LOCALHOST:{port}"):
            r = ask(url, "GET", "/openapi.json", host)
            assert r.status_code == 200, (host, r.text)
        viewer = ask(url, "GET", "/viewer", f"localhost:{port}")
        assert viewer.status_code == 200 and "<html" in viewer.text.lower()


def test_a_pods_address_is_answered_as_kubelet_probes_and_prometheus_send_it(served):
    with served() as url:
        for host in ("10.244.1.7:8000", "[fd00:10:244::7]:8000"):
            assert ask(url, "GET", "/openapi.json", host).status_code == 200, host
        assert ask(url, "GET", "/openapi.json", "0.0.0.0:8000").json()["field"] == "host"


def test_the_names_the_compose_file_and_the_manifest_set_are_answered(served):
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    trusted = compose["services"]["api"]["environment"][VARIABLE]
    with served(trusted) as url:
        for host in ("api:8000", "localhost:8000", "127.0.0.1:8000"):
            assert ask(url, "GET", "/openapi.json", host).status_code == 200, host
        assert ask(url, "GET", "/openapi.json", "evil.example:8000").status_code == 400


def test_a_wildcard_and_a_star_widen_the_hosts(served):
    with served("localhost,*.example.org") as url:
        assert ask(url, "GET", "/openapi.json", "api.example.org").status_code == 200
        assert ask(url, "GET", "/openapi.json", "example.org").status_code == 400
    with served("*") as url:
        assert ask(url, "GET", "/openapi.json", "evil.example").status_code == 200


def test_fusemap_client_reaches_the_api_by_localhost_and_by_its_address(served):
    with served() as url:
        port = url.rsplit(":", 1)[1]
        for base in (url, f"http://localhost:{port}"):
            with Client(base) as api:
                assert api.health().status in ("ok", "degraded"), base
