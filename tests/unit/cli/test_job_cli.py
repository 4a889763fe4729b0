"""``fusemap job`` against a test API (its answers built with the API's own models): submit,
progress, map table, OMQ, results file, ``--json``, exit codes; ``fusemap --version`` and the help
text of every option; the progress line's bar, rate and ETA."""

from __future__ import annotations

import argparse
import importlib.metadata
import io
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from fusemap.api_models import JobDetail
from fusemap.cli import build_parser, main
from fusemap.cli.job_progress import JobProgress, duration
from tests.unit.cli import api_bodies

OBJECTS = [{"id": 3, "class": "chair", "probability": 0.8123, "centroid": [0.5, -1.25, 0.45],
            "extent": [0.5, 0.55, 0.9], "observations": 7, "first_seq": 0, "last_seq": 1, "label_probs": [0.1, 0.9]}]
MAP_OBJECTS = [{"label_probs": [0.1, 0.9], "centroid": [0.5, -1.25, 0.45], "extent": [0.5, 0.55, 0.9]}]
MAP = {"objects": MAP_OBJECTS, "class_list": ["background", "chair"]}
SCORES = {"OMQ": 0.4567, "avg_pairwise": 0.5, "avg_label": 0.61, "avg_spatial": 0.7, "avg_fp_quality": 0.9,
          "TP": 3, "FP": 1, "FN": 2}


@pytest.fixture
def fake_api():
    """An API whose job j1 completes on its second poll; ``api.refuse`` makes it refuse jobs."""
    seen, polls, config = [], [0], {"refuse": False, "final": "completed", "source": "office:5"}

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *a):
            pass

        def _send(self, code, body):
            data = json.dumps(body).encode()
            self.send_response(code)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_POST(self):
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            seen.append(("POST", self.path, self.headers.get("Authorization"), body))
            if config["refuse"]:
                return self._send(422, {"field": "source", "error": "unknown scene"})
            self._send(202, api_bodies.created("j1"))

        def do_GET(self):
            seen.append(("GET", self.path, self.headers.get("Authorization"), None))
            if self.path == "/v1/jobs/j1":
                polls[0] += 1
                state = config["final"] if polls[0] > 1 else "running"
                return self._send(200, api_bodies.job("j1", state, polls[0], 2, source=config["source"],
                                                      stage_seconds={"fuse": 0.2},
                                                      error="detector died" if state == "failed" else None))
            body = {"/v1/jobs/j1/map/objects": api_bodies.objects(OBJECTS, True),
                    "/v1/jobs/j1/map": api_bodies.object_map(MAP_OBJECTS, MAP["class_list"], 2),
                    "/v1/jobs/j1/evaluation": api_bodies.evaluation(SCORES, 2)}.get(self.path)
            self._send(200, body) if body is not None else self._send(404, {"error": "no route", "field": "path"})

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    server.url, server.seen, server.config = f"http://127.0.0.1:{server.server_port}", seen, config
    yield server
    server.shutdown()
    server.server_close()


def test_a_completed_job_prints_its_map_and_omq_and_writes_results(fake_api, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FUSEMAP_API", fake_api.url + "/")
    monkeypatch.setenv("FUSEMAP_API_TOKEN", "s3cret")
    fake_api.config["source"] = "recorded/seq1"
    code = main(["job", "--source", "recorded/seq1", "--option", "frames=2", "--option", "time=night",
                 "--out", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert code == 0
    assert fake_api.seen[0] == ("POST", "/v1/jobs", "Bearer s3cret",
                                {"source": "recorded/seq1", "mode": "fused+propsel",
                                 "options": {"frames": 2, "time": "night"}})
    assert all(auth == "Bearer s3cret" for _, _, auth, _ in fake_api.seen)
    assert "job j1 running: 1/2 frames fused" in err and "job j1 completed: 2/2 frames fused" in err
    lines = out.splitlines()
    assert lines[1] == "   3  chair           0.81     0.50   -1.25    0.45    0.50   0.55   0.90     7"
    assert lines[2] == "1 objects; per-frame stage seconds: fuse 0.200"
    assert lines[3].startswith("OMQ 0.457  (pairwise 0.500, label 0.610")
    out_dir = tmp_path / "out"
    assert lines[4] == "wrote " + ", ".join(str(out_dir / n) for n in ("results.json", "map.png", "map.ply", "map.glb"))
    doc = json.loads((out_dir / "results.json").read_text())
    assert doc["environment_details"] == [{"name": "recorded/seq1"}]
    assert doc["results"] == MAP
    # a recorded sequence: no ground truth here, so the picture shows the map alone
    assert (out_dir / "map.png").stat().st_size > 10_000
    assert b"comment object 3 chair 0.81" in (out_dir / "map.ply").read_bytes()


def test_the_api_flag_overrides_the_environment_and_no_token_is_sent_without_one(fake_api, capsys, monkeypatch):
    monkeypatch.setenv("FUSEMAP_API", "http://127.0.0.1:9")
    monkeypatch.delenv("FUSEMAP_API_TOKEN", raising=False)
    assert main(["job", "--api", fake_api.url, "--source", "office:5", "--mode", "3d"]) == 0
    assert fake_api.seen[0][2] is None and fake_api.seen[0][3]["mode"] == "3d"


@pytest.mark.parametrize("case, message", [
    ("refused", "fusemap: error: job refused (422): source: unknown scene"),
    ("failed", "fusemap: error: job j1 failed: detector died"),
    ("bad option", "fusemap: error: --option takes KEY=VALUE, got 'frames'"),
    ("unreachable", "fusemap: error: cannot reach the API at http://127.0.0.1:9 ("),
])
def test_a_job_that_cannot_run_exits_2_with_one_line(fake_api, capsys, case, message):
    fake_api.config["refuse"] = case == "refused"
    fake_api.config["final"] = "failed" if case == "failed" else "completed"
    url = "http://127.0.0.1:9/" if case == "unreachable" else fake_api.url
    argv = ["job", "--api", url, "--source", "office:5"] + (["--option", "frames"] if case == "bad option" else [])
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.splitlines()[-1].startswith(message)


def test_json_prints_the_final_job_the_map_url_the_evaluation_and_the_files(fake_api, tmp_path, capsys):
    out_dir = tmp_path / "out"
    assert main(["job", "--api", fake_api.url, "--source", "office:5", "--json", "--out", str(out_dir)]) == 0
    out, err = capsys.readouterr()
    doc = json.loads(out)                                         # stdout is the one JSON document
    assert set(doc) == {"job", "map", "evaluation", "files"}
    assert doc["job"] == api_bodies.job("j1", "completed", 2, 2, stage_seconds={"fuse": 0.2})
    assert doc["map"] == f"{fake_api.url}/v1/jobs/j1/map"
    assert doc["evaluation"] == {**SCORES, "complete": True, "frames": 2, "stale": False}
    assert doc["files"] == [str(out_dir / n) for n in ("results.json", "map.png", "map.ply", "map.glb")]
    assert "job j1 completed: 2/2 frames fused" in err            # the progress stays on stderr


def test_json_of_a_failed_job_is_the_job_and_the_error_line(fake_api, capsys):
    fake_api.config["final"] = "failed"
    assert main(["job", "--api", fake_api.url, "--source", "office:5", "--json"]) == 2
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert doc["job"]["state"] == "failed" and doc["job"]["error"] == "detector died"
    assert (doc["evaluation"], doc["files"]) == (None, [])
    assert err.splitlines()[-1] == "fusemap: error: job j1 failed: detector died"


def test_version_is_the_installed_packages(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out == f"fusemap {importlib.metadata.version('fusemap')}\n"


def parsers(parser, path=("fusemap",)):
    """``(command path, parser)`` of the command line and every subcommand under it."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helped = {a.dest for a in action._choices_actions}
            for name, sub in action.choices.items():
                assert name in helped, f"{' '.join(path)} {name} has no help line"
                yield from parsers(sub, path + (name,))


def test_every_option_of_every_command_has_help_text():
    missing = [f"{' '.join(path)} {a.option_strings[0] if a.option_strings else a.dest}"
               for path, p in parsers(build_parser()) for a in p._actions
               if not a.help and a.dest != "help" and not a.__class__.__name__.startswith("_SubParsers")]
    assert missing == []
    job = dict(parsers(build_parser()))[("fusemap", "job")].format_help()
    for words in ("--api URL", "--mode {3d,2d,depthseg+2d,fused,fused+propsel}", "--timeout SECONDS", "--json"):
        assert words in job, words


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def detail(state: str, fused: int, total: int | None, failed: int = 0):
    body = api_bodies.job("j1", state, fused, total)
    body["frames"]["failed"] = failed
    return JobDetail.model_validate(body)


def test_the_progress_line_on_a_terminal_has_a_bar_a_rate_and_an_eta():
    stream, clock = io.StringIO(), Clock()
    progress = JobProgress(stream, tty=True, clock=clock)
    progress.update(detail("queued", 0, 40))
    clock.now += 2
    progress.update(detail("running", 4, 40))                      # the rate is counted from here
    clock.now += 4
    progress.update(detail("running", 16, 40, failed=1))
    clock.now += 9
    progress.update(detail("completed", 40, 40))
    progress.close()
    lines = stream.getvalue().split("\r")[1:]
    assert lines[0] == "job j1 queued: [------------------------] 0/40 frames fused (0 s)\x1b[K"
    assert lines[1] == "job j1 running: [##----------------------] 4/40 frames fused (2 s)\x1b[K"
    assert lines[2] == ("job j1 running: [#########---------------] 16/40 frames fused, 1 failed, 3.0 frames/s, "
                        "ETA 8 s (6 s)\x1b[K")
    assert lines[3] == "job j1 completed: [########################] 40/40 frames fused (15 s)\x1b[K\n"


def test_the_progress_in_a_log_is_a_line_per_state_and_every_few_seconds():
    stream, clock = io.StringIO(), Clock()
    progress = JobProgress(stream, tty=False, interval=5.0, clock=clock)
    for t, fused in ((0, 0), (1, 2), (2, 4), (6, 12), (7, 14)):
        clock.now = 100.0 + t
        progress.update(detail("running", fused, None))             # a live job: no total, no ETA
    clock.now = 108.0
    progress.update(detail("completed", 16, 16))
    progress.close()
    assert stream.getvalue().splitlines() == [
        "job j1 running: 0/? frames fused (0 s)",
        "job j1 running: 12/? frames fused, 2.0 frames/s (6 s)",
        "job j1 completed: 16/16 frames fused (8 s)",
    ]


@pytest.mark.parametrize("seconds, words", [(8.4, "8 s"), (125, "2 min 05 s"), (3720, "1 h 02 min")])
def test_durations_read_as_people_say_them(seconds, words):
    assert duration(seconds) == words
