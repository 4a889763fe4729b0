"""The API reads its configuration only through ApiSettings; a bad setting stops
``python -m services.api.main`` with one line naming the variable and exit status 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from fusemap.runtime.settings import ApiSettings, SettingsError, load
from services.api.app import create_app

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("service, variable, value", [
    ("api", "FUSEMAP_API_PORT", "abc"),
    ("api", "FUSEMAP_API_PORT", "70000"),
    ("api", "FUSEMAP_API_COORDINATOR_TIMEOUT", "0"),
    ("coordinator", "FUSEMAP_JOB_WINDOW", "0"),
    ("coordinator", "FUSEMAP_JOB_STALL_TIMEOUT", "soon"),
    ("coordinator", "FUSEMAP_JOBS_MAX_ACTIVE", "0"),
    ("api", "FUSEMAP_ZENOH_MODE", "satellite"),
    ("coordinator", "FUSEMAP_ZENOH_CONFIG", "/nonexistent/zenoh.json5"),
])
def test_a_bad_setting_stops_the_service_with_one_line_naming_it(tmp_path, service, variable, value):
    env = {k: v for k, v in os.environ.items() if not k.startswith("FUSEMAP_")}
    env.update({"FUSEMAP_DATA_ROOT": str(tmp_path / "data"), "FUSEMAP_JOBS_STATE_DIR": str(tmp_path / "jobs"),
                variable: value})
    r = subprocess.run([sys.executable, "-m", f"services.{service}.main"], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and variable in lines[0] and lines[0].startswith(f"fusemap {service}: error: "), r.stderr
    assert "Traceback" not in r.stderr and not r.stdout


def test_create_app_takes_settings_and_overrides(tmp_path, monkeypatch):
    monkeypatch.setenv("FUSEMAP_API_COORDINATOR_TIMEOUT", "9")
    monkeypatch.setenv("FUSEMAP_INSTANCE", "api-7")
    app = create_app(data_root=tmp_path / "a", token="t")
    s = app.state.settings
    assert (s.api_coordinator_timeout, s.api_token, s.data_root) == (9.0, "t", tmp_path / "a")
    assert app.state.metrics.instance == "api-7" and (tmp_path / "a").is_dir()
    given = load(ApiSettings, data_root=tmp_path / "b", api_coordinator_timeout=5)
    assert create_app(given).state.settings is given
    s = create_app(given, token="u").state.settings
    assert (s.data_root, s.api_coordinator_timeout, s.api_token) == (tmp_path / "b", 5.0, "u")


def test_create_app_refuses_a_bad_setting(tmp_path, monkeypatch):
    monkeypatch.setenv("FUSEMAP_API_COORDINATOR_TIMEOUT", "-1")
    with pytest.raises(SettingsError, match="FUSEMAP_API_COORDINATOR_TIMEOUT"):
        create_app(data_root=tmp_path)


def test_the_coordinator_refuses_a_bad_setting(bus_config, monkeypatch):
    from services.coordinator.main import CoordinatorService

    monkeypatch.setenv("FUSEMAP_JOB_STALL_TIMEOUT", "-1")
    with pytest.raises(SettingsError, match="FUSEMAP_JOB_STALL_TIMEOUT"):
        CoordinatorService(bus=bus_config)


def test_the_api_reads_no_environment_variable_itself():
    for path in (REPO / "services" / "api").rglob("*.py"):
        text = path.read_text()
        assert "os.environ" not in text and "getenv" not in text, path
