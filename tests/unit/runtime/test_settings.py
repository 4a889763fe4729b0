"""The settings: one typed class per service read once at start, a bad value named, overrides
over the environment, and docs/configuration.md generated from the classes."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from fusemap.mapping import MapperSettings
from fusemap.runtime import settings as S
from fusemap.runtime.settings import (
    ApiSettings, FusionServiceSettings, MapperServiceSettings, ServiceSettings, SettingsError, env_name, load,
)

REPO = Path(__file__).resolve().parents[3]
DOC = REPO / "docs" / "configuration.md"


def test_the_configuration_doc_is_generated_from_the_settings_classes():
    text = DOC.read_text()
    assert S.with_table(text) == text, \
        "docs/configuration.md is stale: run python -m fusemap.runtime.settings --write docs/configuration.md"
    documented = set(re.findall(r"^\| `(FUSEMAP_[A-Z0-9_]+)` \|", text, re.M))
    declared = {env_name(cls, f) for cls in S.SERVICE_SETTINGS.values() for f in cls.model_fields}
    assert documented == declared


def test_the_module_prints_the_table_and_rewrites_the_block_between_the_markers(tmp_path, capsys):
    assert S.main([]) == 0
    assert capsys.readouterr().out == S.markdown_table()
    doc = tmp_path / "configuration.md"
    doc.write_text(f"# intro\n\n{S.BEGIN}\n| stale | table |\n{S.END}\n\nafter\n")
    assert S.main(["--write", str(doc)]) == 0
    out = doc.read_text()
    assert out.startswith("# intro\n\n" + S.BEGIN) and out.endswith(S.END + "\n\nafter\n")
    assert "stale" not in out and S.markdown_table() in out
    assert S.main(["--write", str(doc)]) == 0 and doc.read_text() == out          # idempotent
    doc.write_text("no markers here\n")
    assert S.main(["--write", str(doc)]) == 1 and doc.read_text() == "no markers here\n"
    assert "BEGIN settings table" in capsys.readouterr().err


@pytest.mark.parametrize("cls, var, value", [
    (FusionServiceSettings, "FUSEMAP_FUSION_THREADS", "0"),
    (FusionServiceSettings, "FUSEMAP_BRANCH_DEADLINE", "soon"),
    (MapperServiceSettings, "FUSEMAP_MAPPER_GRACE", "-1"),
    (ApiSettings, "FUSEMAP_API_PORT", "70000"),
    (ServiceSettings, "FUSEMAP_ZENOH_MODE", "server"),
    (ServiceSettings, "FUSEMAP_LOG_LEVEL", "LOUD"),
])
def test_a_bad_value_raises_settings_error_naming_the_variable(monkeypatch, cls, var, value):
    monkeypatch.setenv(var, value)
    with pytest.raises(SettingsError) as e:
        load(cls)
    assert str(e.value).startswith(f"{var}={value!r}: ") and "\n" not in str(e.value)


def test_a_bad_override_is_named_as_its_variable_too():
    with pytest.raises(SettingsError, match=r"^FUSEMAP_MAPPER_MIN_EXISTENCE=0: "):
        load(MapperServiceSettings, mapper_min_existence=0)


def test_the_mapper_service_defaults_are_the_maps_own():
    # the settings hold plain values (they import nothing of the mapping layer); the mapper builds
    # its MapperSettings from them, so with nothing set it maps exactly as the library does
    s = load(MapperServiceSettings)
    assert (s.mapper_min_existence, s.mapper_size_prior) == (MapperSettings().min_existence,
                                                               MapperSettings().size_prior) == (0.7, True)


def test_overrides_beat_the_environment(monkeypatch):
    monkeypatch.setenv("FUSEMAP_MAPPER_GRACE", "5")
    monkeypatch.setenv("FUSEMAP_INSTANCE", "from-env")
    assert load(MapperServiceSettings).mapper_grace == 5.0
    s = load(MapperServiceSettings, mapper_grace=7, instance="m1", state_dir=None)   # None: not given
    assert (s.mapper_grace, s.instance, s.state_dir) == (7.0, "m1", Path("state/mapper"))
    assert load(MapperServiceSettings).instance_id() == "from-env"
    assert load(MapperServiceSettings).mapper_size_prior is True
    monkeypatch.setenv("FUSEMAP_MAPPER_SIZE_PRIOR", "false")
    assert load(MapperServiceSettings).mapper_size_prior is False


def test_settings_are_read_once_and_frozen(monkeypatch):
    monkeypatch.setenv("FUSEMAP_FUSION_THREADS", "3")
    s = load(FusionServiceSettings)
    monkeypatch.setenv("FUSEMAP_FUSION_THREADS", "5")
    assert s.fusion_threads == 3
    with pytest.raises(Exception):
        s.fusion_threads = 5


def test_env_name_is_the_prefixed_field_and_refuses_unknown_fields():
    assert env_name(ApiSettings, "api_port") == "FUSEMAP_API_PORT"
    assert env_name(ApiSettings, "zenoh_connect") == "FUSEMAP_ZENOH_CONNECT"       # inherited
    with pytest.raises(KeyError, match="no setting 'state_dir'"):
        env_name(ApiSettings, "state_dir")


def test_instance_ids_are_valid_key_chunks():
    assert load(ServiceSettings, instance="a b/c*").instance_id() == "a-b-c-"
    assert load(ServiceSettings, instance="--x").instance_id() == "x"
    assert load(ServiceSettings).instance_id()                                     # hostname-pid


_READ = re.compile(r"""(environ\.get\(|getenv\(|environ\[)\s*["']FUSEMAP_(?![^"']*["']\]\s*=[^=])""")


def test_no_module_but_settings_reads_a_fusemap_variable():
    offenders = []
    for top in ("fusemap", "services", "proto", "bench"):
        for path in (REPO / top).rglob("*.py"):
            if path == REPO / "fusemap" / "runtime" / "settings.py":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if _READ.search(line):
                    offenders.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not offenders, offenders


def test_a_service_with_a_bad_setting_exits_2_with_one_line_naming_it():
    env = {k: v for k, v in os.environ.items() if not k.startswith("FUSEMAP_")}
    env.update(FUSEMAP_MAPPER_GRACE="abc", PYTHONPATH=str(REPO) + os.pathsep + env.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "services.mapper.main"], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "FUSEMAP_MAPPER_GRACE" in lines[0] and "'abc'" in lines[0], p.stderr
