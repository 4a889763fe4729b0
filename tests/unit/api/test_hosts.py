"""The rules of the API's trusted hosts (``services/api/hosts.py``, ``FUSEMAP_API_TRUSTED_HOSTS``):
the host of a Host header without its port or IPv6 brackets, a name matched exactly or under a
``*.`` wildcard, ``*`` for any, any IP address, and the setting's entries checked when it is read."""

from __future__ import annotations

import pytest

from fusemap.runtime.settings import ApiSettings, SettingsError, load
from services.api.hosts import host_of, is_trusted, refusal

DEFAULT = load(ApiSettings).trusted_hosts()


@pytest.mark.parametrize("header, host", [
    ("localhost", "localhost"),
    ("localhost:8000", "localhost"),
    ("LocalHost:8000", "localhost"),
    ("localhost.:8000", "localhost"),                 # the fully qualified spelling of the same name
    ("localhost:", "localhost"),                      # an empty port is allowed by RFC 9110
    ("127.0.0.1:8000", "127.0.0.1"),
    ("[::1]:8000", "::1"),
    ("[::1]", "::1"),
    ("api.fusemap.svc:8000", "api.fusemap.svc"),
])
def test_the_host_of_a_header_is_lowercase_without_its_port_or_brackets(header, host):
    assert host_of(header) == host


@pytest.mark.parametrize("header", [None, "", ":8000", "localhost:http", "[::1", "[::1]8000", "[::1]:x",
                                    "evil.example@localhost", "a b", "local\u00e9host", "localhost:80:80"])
def test_a_missing_or_malformed_host_header_has_no_host(header):
    assert host_of(header) is None


def test_the_default_trusts_localhost_and_the_loopback_addresses_only():
    assert DEFAULT == ["localhost"]
    for header in ("localhost:8000", "127.0.0.1:8000", "[::1]:8000", "localhost"):
        assert is_trusted(host_of(header), DEFAULT), header
    for header in ("evil.example", "evil.example:8000", "localhost.evil.example", "evillocalhost", "api"):
        assert not is_trusted(host_of(header), DEFAULT), header


def test_a_wildcard_trusts_every_name_under_its_domain_but_not_the_domain_itself():
    hosts = load(ApiSettings, api_trusted_hosts="*.Example.org").trusted_hosts()
    assert hosts == ["*.example.org"]
    assert is_trusted(host_of("api.example.org:443"), hosts)
    assert is_trusted(host_of("a.b.example.org"), hosts)
    assert not is_trusted(host_of("example.org"), hosts)
    assert not is_trusted(host_of("badexample.org"), hosts)
    assert not is_trusted(host_of("example.org.evil.example"), hosts)


def test_a_star_trusts_any_host():
    hosts = load(ApiSettings, api_trusted_hosts="localhost, *").trusted_hosts()
    assert is_trusted("evil.example", hosts) and is_trusted("localhost", hosts)


def test_an_ip_address_is_trusted_whatever_the_list_says_but_not_the_unspecified_one():
    # DNS rebinding needs a name the attacker owns: no page can make a browser send another
    # host's address as Host. Kubelet probes and Prometheus reach a pod by its address.
    hosts = load(ApiSettings, api_trusted_hosts="localhost").trusted_hosts()
    for header in ("10.1.2.3:8000", "[fd00::7]:8000", "127.0.0.1", "[::1]"):
        assert is_trusted(host_of(header), hosts), header
    # browsers route 0.0.0.0 to this host ("0.0.0.0 day"): it passes only when listed
    for header in ("0.0.0.0:8000", "[::]:8000"):
        assert not is_trusted(host_of(header), hosts), header
    assert is_trusted(host_of("0.0.0.0:8000"), load(ApiSettings, api_trusted_hosts="0.0.0.0").trusted_hosts())


def test_the_setting_is_read_from_its_variable_and_ipv6_entries_may_have_brackets(monkeypatch):
    monkeypatch.setenv("FUSEMAP_API_TRUSTED_HOSTS", " localhost , api ,[::]")
    assert load(ApiSettings).trusted_hosts() == ["localhost", "api", "::"]


@pytest.mark.parametrize("value", ["localhost:8000", "http://localhost", "*example.org", "a.*.org", "**",
                                   "ex ample.org", "*.", ""])
def test_a_bad_entry_stops_the_api_naming_the_variable(monkeypatch, value):
    monkeypatch.setenv("FUSEMAP_API_TRUSTED_HOSTS", value)
    with pytest.raises(SettingsError, match="FUSEMAP_API_TRUSTED_HOSTS"):
        load(ApiSettings)


def test_the_refusal_names_the_host_and_the_setting():
    words = refusal("evil.example:8000")
    assert "'evil.example'" in words and "FUSEMAP_API_TRUSTED_HOSTS" in words
    assert "Host header" in refusal(None) and "FUSEMAP_API_TRUSTED_HOSTS" in refusal(None)
    assert repr("x" * 100) not in refusal("x" * 1000)              # a long header is cut short
