"""``fusemap up | down | status | health`` without a stack coming up: every option has help text,
``up`` names what is wrong with its compose file before starting anything, and ``status`` and
``down`` without ``--dir`` act on the stack folder ``up`` noted in ``./.fusemap/last-stack``
(here a recorded stack of one real process, started without a supervisor), and ``status`` says
when the stack's API does not answer for who owns which running job (tests/integration/
test_health_owners.py runs it against a real API)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from fusemap.cli import build_parser, main
from fusemap.runtime.compose import FILE_NAMES
from fusemap.runtime.process_table import STATE_FILE, pid_alive, read_state, remember_stack, write_json
from tests.waiting import wait_until

STACK_COMMANDS = ("up", "down", "status", "health")


def subcommands() -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return {name: sub.choices[name] for name in STACK_COMMANDS}


def test_every_option_of_the_stack_commands_has_help_text():
    for name, parser in subcommands().items():
        options = [a for a in parser._actions if a.option_strings and a.dest != "help"]
        assert options, name
        for a in options:
            assert a.help and a.help != argparse.SUPPRESS, (name, a.option_strings)
    up = {a.dest: a for a in subcommands()["up"]._actions}
    assert up["file"].option_strings == ["--file", "-f"] and up["router"].metavar == "ENDPOINT"


def test_up_names_a_missing_compose_file_and_an_unknown_service(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["up"]) == 2
    assert capsys.readouterr().err == (f"fusemap: error: no compose file in {tmp_path} (looked for "
                                       f"{', '.join(FILE_NAMES)}); run where docker-compose.yml is, or name it "
                                       "with --file\n")
    assert main(["up", "--file", "elsewhere.yml"]) == 2
    assert capsys.readouterr().err == f"fusemap: error: {tmp_path / 'elsewhere.yml'}: no such compose file\n"
    (tmp_path / "compose.yml").write_text("services:\n  one:\n    command: [python, -c, pass]\n")
    assert main(["up", "--scale", "two=2"]) == 2
    assert capsys.readouterr().err == "fusemap: error: unknown service(s) ['two']; services are ['one']\n"
    assert not (tmp_path / ".fusemap").exists()              # nothing started, nothing noted


@pytest.fixture
def recorded(tmp_path):
    """A stack folder recording one live process (its own session, as the stack starts them)."""
    root = tmp_path / "stack"
    root.mkdir()
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], start_new_session=True)
    write_json(root / STATE_FILE, {"url": "http://127.0.0.1:18123", "router": "tcp/127.0.0.1:17447",
                                   "pids": {"sleeper-1": p.pid}})
    yield root, p
    if p.poll() is None:
        p.kill()
    p.wait(timeout=10)


def test_status_and_down_without_dir_act_on_the_stack_up_noted_here(recorded, tmp_path, monkeypatch, capsys):
    root, p = recorded
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    assert main(["status"]) == 1                              # nothing noted here yet: .fusemap
    assert capsys.readouterr().out == "no stack recorded in .fusemap ('fusemap up' starts one; --dir names another folder)\n"

    assert remember_stack(root) == Path(".fusemap", "last-stack")
    assert (here / ".fusemap" / "last-stack").read_text() == f"{root}\n"
    assert main(["status"]) == 1                              # no supervisor: nothing is restarted
    out = capsys.readouterr().out.splitlines()
    assert out[:2] == [f"stack {root}: http://127.0.0.1:18123, router tcp/127.0.0.1:17447",
                       "supervisor: none (started without 'fusemap up': nothing is restarted)"]
    assert out[3].split() == ["sleeper", "sleeper-1", str(p.pid), "yes", "-", "-", "-"]
    # nothing answers on the recorded API's port: who owns which running job is not known
    assert out[4:] == ["running jobs by owner: unknown (the API at http://127.0.0.1:18123 did not answer in 3 s)"]
    assert main(["status", "--dir", str(root)]) == 1
    assert capsys.readouterr().out.splitlines() == out

    assert main(["down"]) == 0
    assert capsys.readouterr().out == "stopped 1 processes\n"
    assert wait_until(lambda: not pid_alive(p.pid), 10, what="the recorded process stopped")
    assert read_state(root) is None and not (here / ".fusemap" / "last-stack").exists()
    assert main(["down"]) == 0
    assert capsys.readouterr().out == "no stack recorded in .fusemap\n"


def test_down_keeps_the_note_of_another_stack(recorded, tmp_path, monkeypatch, capsys):
    """``fusemap down --dir OTHER`` leaves the note of the stack ``up`` started here."""
    root, _ = recorded
    monkeypatch.chdir(tmp_path)
    remember_stack(root)
    assert main(["down", "--dir", str(tmp_path / "other")]) == 0
    assert capsys.readouterr().out == f"no stack recorded in {tmp_path / 'other'}\n"
    assert (tmp_path / ".fusemap" / "last-stack").read_text() == f"{root}\n"
