"""The local stack's process table (fusemap/runtime/process_table.py): replica names, the note
of the last stack folder, whether a recorded pid still runs, and that a recorded supervisor pid
counts only while it is a supervisor's process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from fusemap.runtime.process_table import (DEFAULT_DIR, STATE_FILE, default_dir, forget_stack, last_stack, pid_alive,
                                           read_state, remember_stack, service_of, supervisor_pid, write_json)
from tests.waiting import wait_until


def test_a_process_name_is_its_service_and_replica():
    assert [service_of(n) for n in ("mapper-1", "detector2d-12", "router", "api-state", "x-1-2")] == \
        ["mapper", "detector2d", "router", "api-state", "x-1"]


def test_the_last_stack_note_names_a_folder_until_that_stack_is_down(tmp_path):
    assert last_stack(tmp_path) is None and default_dir(tmp_path) == DEFAULT_DIR == Path(".fusemap")
    remember_stack(tmp_path / "a" / ".." / "b", tmp_path)
    assert last_stack(tmp_path) == default_dir(tmp_path) == (tmp_path / "b").resolve()
    forget_stack(tmp_path / "c", tmp_path)                      # another stack: the note stays
    assert last_stack(tmp_path) == (tmp_path / "b").resolve()
    forget_stack(tmp_path / "b", tmp_path)
    assert last_stack(tmp_path) is None and default_dir(tmp_path) == DEFAULT_DIR


def test_the_state_file_is_written_whole_and_read_back(tmp_path):
    assert read_state(tmp_path) is None
    write_json(tmp_path / STATE_FILE, {"url": "http://127.0.0.1:1", "pids": {"router": 7}})
    assert read_state(tmp_path) == {"url": "http://127.0.0.1:1", "pids": {"router": 7}}
    assert sorted(p.name for p in tmp_path.iterdir()) == [STATE_FILE]        # no temporary file left


def test_an_exited_child_is_not_alive_and_a_pid_is_a_supervisor_only_if_it_runs_one():
    p = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    try:
        assert pid_alive(p.pid) and pid_alive(os.getpid())
        assert supervisor_pid({"supervisor": {"pid": p.pid}}) is None              # alive, but not a supervisor
        assert supervisor_pid({}) is None and supervisor_pid(None) is None
    finally:
        p.stdin.close()
    assert wait_until(lambda: not pid_alive(p.pid), 10, what="the child ended (a zombie until reaped)")
    assert supervisor_pid({"supervisor": {"pid": p.pid}}) is None
