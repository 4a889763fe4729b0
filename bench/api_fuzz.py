"""Fuzz the REST API with schemathesis against its own OpenAPI document.

    .venv/bin/python bench/api_fuzz.py [--max-examples 25] [--seed 1] [--checks LIST] [--keep DIR]

What runs: the real app (``services.api.app.create_app``) on a real uvicorn and a real zenoh
router, with the real mapper service and, where the tree has it, the real source service; a
stand-in fusion answers every frame with two fused boxes, so synthetic jobs run to the end (their
scene is a tiny pre-rendered sequence: ``fusemap.sim.generate.generate_sequence`` is swapped for a
copy, so a fuzzed ``office:5`` at 1920x1440 costs nothing). Before the run the harness creates
jobs to aim at: a live job with objects in its map and a completed synthetic job with ground truth
(read by the GET operations), more live jobs and a completed one (for cancel and delete). A
schemathesis hook (in this file) sends about half of the generated ``job_id`` values to those
jobs, so the map, object, evaluation, cancel and delete answers are checked against the schema
with content, not only as 404s.

Then ``schemathesis run`` (the CLI, in a subprocess) over every operation of ``/openapi.json``
but the server-sent-event stream, with the token as a header, every check it has but the ones
listed in :data:`NOT_CHECKED` (with why), and prints the cases run, the failures and the
statuses seen. Exit status 0 when there is no failure. ``tests/integration/test_api_fuzz.py`` runs
it bounded (slow).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tests.conftest import free_port  # noqa: E402

TOKEN = "fuzz-token"
EXCLUDED_OPERATIONS = {"map_events": "a text/event-stream that stays open up to 20 s per request"}
NOT_CHECKED = {
    "positive_data_acceptance": "a request valid by the schema may still name no such scene, sequence or "
                                "job (400/403/404/409/422 by design: the schema cannot list what exists)",
}
READ_IDS_ENV, WRITE_IDS_ENV = "FUSEMAP_FUZZ_READ_IDS", "FUSEMAP_FUZZ_WRITE_IDS"
STATUSES_ENV = "FUSEMAP_FUZZ_STATUSES"


# -- the schemathesis hook (imported by the CLI through SCHEMATHESIS_HOOKS=api_fuzz) -------------
def _register_hooks() -> None:
    import schemathesis
    from hypothesis import strategies as st

    read_ids = [i for i in os.environ.get(READ_IDS_ENV, "").split(",") if i]
    write_ids = [i for i in os.environ.get(WRITE_IDS_ENV, "").split(",") if i]

    @schemathesis.hook
    def flatmap_path_parameters(context, path_parameters):
        if not isinstance(path_parameters, dict) or "job_id" not in path_parameters:
            return st.just(path_parameters)
        method = getattr(context.operation, "method", "GET").upper()
        ids = read_ids if method == "GET" else write_ids
        choices = [path_parameters] + [{**path_parameters, "job_id": i} for i in ids]
        return st.sampled_from(choices)

    statuses = os.environ.get(STATUSES_ENV)

    @schemathesis.hook
    def after_call(context, case, response):
        if statuses:
            with open(statuses, "a", encoding="utf-8") as f:
                f.write(f"{case.method.upper()} {case.operation.path} {response.status_code}\n")


if os.environ.get(READ_IDS_ENV) is not None and "schemathesis" in sys.modules:
    _register_hooks()


# -- what the API talks to ----------------------------------------------------------------------
def _fused(job: str, seq: int):
    import numpy as np

    from fusemap.types import CLASS_LIST
    from proto import FusedDetections
    c = len(CLASS_LIST)
    p = np.full((2, c), 0.3 / (c - 1), np.float32)
    p[0, CLASS_LIST.index("chair")] = 0.7
    p[1, CLASS_LIST.index("table")] = 0.7
    p /= p.sum(axis=1, keepdims=True)
    return FusedDetections(job, seq, float(seq), "fused+propsel", np.array([[0.0, 0.0, 0.45], [1.5, 0.5, 0.4]]),
                           np.array([[0.5, 0.5, 0.9], [1.2, 0.8, 0.8]]), p, np.full(2, 0.9, np.float32),
                           ["both", "3d"], timings={"fuse": 0.001}).encode()


class StandInFusion:
    """Answers every job's frames with two fused boxes (a chair and a table), and holds the
    liveliness tokens of fusion and of a worker of each kind (so /health is ok)."""

    def __init__(self, bus):
        from fusemap.runtime.bus import open_session
        from proto import keys
        self.session = open_session(bus)
        self.sub = self.session.declare_subscriber(keys.ALL_JOB_FRAMES, self._on_frame)
        from tests.owners import OwnerKey
        self.owner_key = OwnerKey(self.session, "fusion", "fuzz-fusion")   # its token, and every job handed to it
        live = self.session.liveliness()
        self.tokens = [live.declare_token(keys.worker(kind, f"fuzz-{kind}")) for kind in keys.WORKER_KINDS]

    def _on_frame(self, sample) -> None:
        from fusemap.runtime.bus import payload_bytes, publish
        from proto import FrameMessage, ProtoError, keys
        try:
            msg = FrameMessage.decode(payload_bytes(sample))
        except (ProtoError, ValueError):
            return
        publish(self.session, keys.fused(msg.job), _fused(msg.job, msg.seq))

    def close(self) -> None:
        for token in self.tokens:
            token.undeclare()
        self.sub.undeclare()
        self.owner_key.close()
        self.session.close()


@contextlib.contextmanager
def _tiny_scenes(workdir: Path):
    """Every synthetic scene is one tiny pre-rendered sequence (2 frames, 32x24, with ground truth)."""
    import fusemap.sim.generate as generate
    real = generate.generate_sequence
    template = workdir / "tiny-scene"
    real("miniroom:1", template, 0, 2, (32, 24), "day", overwrite=True, progress=False)
    lock = threading.Lock()

    def copy(scene, out_dir, *args, **kw):
        out = Path(out_dir)
        with lock:
            if out.exists():
                shutil.rmtree(out)
            shutil.copytree(template, out)
        return out

    import services.source.main as source_main      # it holds its own name for the function
    generate.generate_sequence = source_main.generate_sequence = copy
    try:
        yield
    finally:
        generate.generate_sequence = source_main.generate_sequence = real


@contextlib.contextmanager
def serve(workdir: Path):
    """The API and what it talks to; yields (base URL, read ids, write ids)."""
    import httpx
    import uvicorn

    from fusemap.runtime.bus import BusConfig, open_router, open_session, publish, wait_for
    from proto import keys
    from fusemap.runtime.settings import ApiSettings, load
    from services.api.app import create_app
    from services.coordinator.main import CoordinatorService
    from services.mapper.main import MapperService
    from services.source.main import SourceService

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stack = contextlib.ExitStack()
    with stack:
        router = open_router([endpoint])
        stack.callback(router.close)
        bus = BusConfig(mode="client", connect=[endpoint])
        (workdir / "data" / "seqs" / "empty").mkdir(parents=True, exist_ok=True)
        stack.enter_context(_tiny_scenes(workdir))
        mapper = MapperService(state_dir=workdir / "mapper", mapper_grace=3, bus=bus, instance="fuzz-mapper")
        stack.callback(mapper.close)
        source = SourceService(bus=bus, data_root=workdir / "data", instance="fuzz-source")
        stack.callback(source.close)
        fusion = StandInFusion(bus)
        stack.callback(fusion.close)
        # the harness's own six jobs (four live ones stay running) and the fuzzer's: past the
        # default cap of 4 active jobs; beyond 64 a fuzzed POST /jobs gets the documented 429
        coordinator = CoordinatorService(bus=bus, jobs_state_dir=workdir / "jobs", jobs_max_active=64,
                                         job_stall_timeout=3.0, instance="fuzz-coordinator")
        stack.callback(coordinator.close)
        settings = load(ApiSettings, data_root=workdir / "data", api_token=TOKEN, api_cors_origins="http://viewer.example")
        app = create_app(settings, bus=bus)
        port = free_port()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="critical", lifespan="on"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        stack.callback(thread.join, 15)
        stack.callback(setattr, server, "should_exit", True)
        if not wait_for(lambda: server.started, 30):
            raise RuntimeError("the API did not start")
        session = open_session(bus)
        stack.callback(session.close)
        base = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base, timeout=30, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
            def create(body) -> str:
                r = c.post("/v1/jobs", json=body)
                r.raise_for_status()
                return r.json()["id"]

            def ended(job: str) -> bool:
                return c.get(f"/v1/jobs/{job}").json()["state"] in ("completed", "degraded", "failed", "cancelled")

            live = create({"source": "live"})
            writes = [create({"source": "live"}) for _ in range(3)]
            done = create({"source": "office:5", "options": {"frames": 2}})
            done2 = create({"source": "house:3", "mode": "3d"})
            time.sleep(0.5)                           # the mapper hears the start controls first
            for seq in range(3):
                publish(session, keys.fused(live), _fused(live, seq))
            if not wait_for(lambda: c.get(f"/v1/jobs/{live}/map/objects").json().get("count") == 2, 20):
                raise RuntimeError("the live job's map did not fill")
            if not wait_for(lambda: ended(done) and ended(done2), 60):
                raise RuntimeError("the synthetic jobs did not end")
        yield base, [live, done], writes + [done2]


# -- the run --------------------------------------------------------------------------------------
def run(max_examples: int = 25, seed: int = 1, checks: str = "all", keep: Path | None = None,
        max_time: float | None = None, verbose: bool = True, exclude_checks=tuple(NOT_CHECKED)) -> dict:
    """Serve the API, fuzz it; returns {"cases", "failures", "statuses", "operations", "report", "output"}."""
    workdir = Path(tempfile.mkdtemp(prefix="fusemap-fuzz-")) if keep is None else Path(keep)
    workdir.mkdir(parents=True, exist_ok=True)
    report = workdir / "schemathesis.json"
    try:
        with serve(workdir) as (base, read_ids, write_ids):
            skipped = dict(EXCLUDED_OPERATIONS)
            exclude = [a for name in skipped for a in ("--exclude-operation-id", name)]
            command = [sys.executable, "-m", "schemathesis.cli", "run", f"{base}/openapi.json",
                       "--max-examples", str(max_examples), "--seed", str(seed), "--workers", "1",
                       "--checks", checks, *(["--exclude-checks", ",".join(exclude_checks)] if exclude_checks else []),
                       "--header", f"Authorization: Bearer {TOKEN}", "--request-timeout", "20",
                       "--phases", "examples,coverage,fuzzing", "--suppress-health-check", "all",
                       "--report", "json", "--report-json-path", str(report), "--no-color", *exclude]
            if max_time:
                command += ["--max-time", str(int(max_time))]
            statuses = workdir / "statuses.txt"
            statuses.write_text("")
            env = {**os.environ, "SCHEMATHESIS_HOOKS": "api_fuzz", READ_IDS_ENV: ",".join(read_ids),
                   WRITE_IDS_ENV: ",".join(write_ids), STATUSES_ENV: str(statuses),
                   "PYTHONPATH": os.pathsep.join([str(REPO / "bench"), str(REPO), os.environ.get("PYTHONPATH", "")])}
            t0 = time.monotonic()
            done = subprocess.run(command, cwd=workdir, env=env, capture_output=True, text=True, timeout=900)
            seconds = time.monotonic() - t0
        result = summarise(report, done.stdout + done.stderr, statuses)
        result.update(seconds=round(seconds, 1), returncode=done.returncode, output=done.stdout + done.stderr,
                      command=" ".join(command))
        if verbose:
            print(done.stdout[-6000:] + done.stderr[-3000:])
            for op, counts in sorted(result["by_operation"].items()):
                print(f"  {op:50s} {dict(sorted(counts.items()))}")
            print(f"{result['cases']} cases ({result['requests']} requests) over {result['operations']} operations "
                  f"in {seconds:.0f} s; {len(result['failures'])} failures; "
                  f"statuses {dict(sorted(result['statuses'].items()))}")
        return result
    finally:
        if keep is None:
            shutil.rmtree(workdir, ignore_errors=True)


def summarise(report: Path, output: str, statuses: Path | None = None) -> dict:
    """Cases, operations and failures from schemathesis's JSON report (the CLI's own words when
    there is none), and the statuses the API answered (from the after_call hook)."""
    out = {"cases": 0, "requests": 0, "operations": 0, "failures": [], "statuses": collections.Counter(),
           "by_operation": collections.defaultdict(collections.Counter), "report": None}
    if statuses is not None and statuses.is_file():
        for line in statuses.read_text().splitlines():
            method, path, status = line.rsplit(" ", 2)
            out["statuses"][status] += 1
            out["by_operation"][f"{method} {path}"][status] += 1
            out["requests"] += 1
    if not report.is_file():
        out["failures"].append({"title": "no report", "detail": output[-3000:]})
        return out
    doc = json.loads(report.read_text())
    out["report"] = doc
    out["cases"] = int((doc.get("test_cases") or {}).get("generated", 0))
    out["operations"] = int((doc.get("operations") or {}).get("tested", 0))
    out["failures"] = list(doc.get("failures") or [])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--max-examples", type=int, default=25, help="cases per operation and phase (schemathesis -n)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--checks", default="all")
    p.add_argument("--every-check", action="store_true", help=f"also run {', '.join(NOT_CHECKED)}")
    p.add_argument("--max-time", type=float, default=None, help="seconds; fuzzing repeats until spent")
    p.add_argument("--keep", type=Path, default=None, help="keep the work folder (report, state) here")
    args = p.parse_args(argv)
    result = run(args.max_examples, args.seed, args.checks, args.keep, args.max_time,
                 exclude_checks=() if args.every_check else tuple(NOT_CHECKED))
    return 0 if not result["failures"] and result["returncode"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
