"""``fusemap job``: run a job through the API, follow its progress, report its map and OMQ.

It talks to the API with :class:`fusemap.client.Client`. The API's address and bearer token come
from :class:`fusemap.runtime.settings.ClientSettings` (``FUSEMAP_API``, ``FUSEMAP_API_TOKEN``);
``--api`` overrides the address. While the job runs, its progress is on stderr
(:mod:`fusemap.cli.job_progress`: a bar with the rate and ETA on a terminal, a line every few
seconds in a log).

The map's objects are printed as a table, then OMQ where the source has a ground truth; with
``--json``, stdout is one JSON document instead: the job as ``GET /jobs/{id}`` last gave it, the
map's URL, the evaluation (or null) and the files written. ``--out DIR`` writes ``results.json``
(BenchBot ``object_map``), ``map.png`` (the top-down picture, against the ground truth where
there is one: :mod:`fusemap.viz.mapplot`), ``map.ply`` and ``map.glb`` (one box per object:
:mod:`fusemap.viz.exports`). ``--rerun FILE.rrd`` records the job's frames, detections and map
over time (:mod:`fusemap.cli.job_rerun`).

Exit status: 0 when the job ``completed`` (its map holds every frame the source sent); 1 when it
ended ``degraded`` (its map is complete but lacks some frames: the map, OMQ and files are
reported and written as for a completed job, then a last line on stderr, ``fusemap: warning: job
ID degraded: ...``, names the missing frames); 2 when it could not run, ``failed``, was
``cancelled`` or timed out (one line on stderr, ``fusemap: error: ...``).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fusemap.api_models import Evaluation, JobDetail, JobState, MapObjectList, ObjectEvaluation, ObjectMapDocument
from fusemap.cli.job_progress import JobProgress
from fusemap.client import ApiError, ApiUnreachable, Client, ClientError, JobTimeout
from fusemap.jobs.options import GRAVITY, POSES
from fusemap.perception.modes import MODES
from fusemap.runtime.settings import ClientSettings, load
from fusemap.sim.world import World
from fusemap.viz.mapplot import FP, TP, Judged, write_map_png

if TYPE_CHECKING:
    from fusemap.cli.job_rerun import JobRecorder

MAPPED_STATES = (JobState.COMPLETED, JobState.DEGRADED)   # a job in one of these has a complete map to report
DEGRADED_EXIT = 1                               # the exit status of a job that ended degraded
POLL_SECONDS = 0.5
OUTPUT_FILES = ("results.json", "map.png", "map.ply", "map.glb")


def register(sub) -> None:
    job = sub.add_parser("job", help="run a job through the API and report its map and OMQ",
                         description="Run a job through the API and report its map and OMQ. Exit status: 0 "
                                     "completed; 1 degraded (the map lacks some frames, named on stderr; "
                                     "the map is still reported and written); 2 failed, cancelled, timed out "
                                     "or refused.")
    job.add_argument("--api", default=None, metavar="URL",
                     help="the API's base URL (default: FUSEMAP_API, else http://127.0.0.1:8000)")
    job.add_argument("--source", required=True, help="office:2, a sequence path under the data root, or live")
    job.add_argument("--mode", default="fused+propsel", choices=MODES,
                     help="the pipeline mode (default: %(default)s)")
    job.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                     help="source option (seed=1, frames=60, size=320x240, time=night, pose_noise=odometry); repeat for more")
    job.add_argument("--fusion", action="append", default=[], metavar="KEY=VALUE",
                     help="a fusion setting (options.fusion, the value as JSON: keyframe_translation=0.05, "
                          "keyframe_rotation=5, min_score=0.1; docs/architecture.md); repeat for more")
    job.add_argument("--reader", action="append", default=[], metavar="KEY=VALUE",
                     help="a recording's reader option (options.reader: rgb_topic=/camera/color/image_raw, "
                          "camera=freiburg1, intrinsics=[525,525,319.5,239.5], depth_scale=5000); the value is "
                          "read as JSON where it is JSON, else as text; repeat for more")
    job.add_argument("--poses", default=None, choices=POSES,
                     help="the frames' poses: the recording's, or estimated by RGB-D odometry from the first "
                          "frame's (options.poses; default: recording)")
    job.add_argument("--gravity", default=None, choices=GRAVITY,
                     help="the map frame: the poses' own (recording), or turned so that z is up, 'up' from the "
                          "depth's horizontal planes, TUM's accelerometer.txt (imu) or planes then the "
                          "accelerometer (auto); applied after --poses (options.gravity; default: recording)")
    job.add_argument("--out", default=None, metavar="DIR",
                     help="folder for results.json, map.png (the map over the ground truth), map.ply and map.glb")
    job.add_argument("--rerun", default=None, metavar="FILE.rrd",
                     help="record the job's frames, detections and map over time for rerun (needs rerun-sdk)")
    job.add_argument("--timeout", type=float, default=1800.0, metavar="SECONDS",
                     help="give up waiting for the job after this long (exit 2; default: %(default)g)")
    job.add_argument("--bridge-token-file", default=None, metavar="FILE",
                     help="with --source live: write the job's id and bridge token there (mode 0600; one line, "
                          "'JOB TOKEN'), for the robot bridge that feeds it (its end-of-stream must carry the "
                          "token); without it they are printed on stderr")
    job.add_argument("--json", action="store_true",
                     help="print one JSON document on stdout instead of the table: the job as the API last gave "
                          "it, the map's URL, the evaluation (or null) and the files written")
    job.set_defaults(func=run_job)


class JobError(Exception):
    """A job that could not be submitted or did not complete; the message says why, ``job`` is
    the job as it last was (None when there is none)."""

    def __init__(self, message: str, job: JobDetail | None = None):
        super().__init__(message)
        self.job = job


def _fail(msg: str) -> int:
    print(f"fusemap: error: {msg}", file=sys.stderr)
    return 2


def _option(text: str):
    key, sep, value = text.partition("=")
    if not sep:
        raise ValueError(f"--option takes KEY=VALUE, got {text!r}")
    return key, int(value) if value.lstrip("-").isdigit() else value


def _json_option(flag: str, text: str):
    """``KEY=VALUE`` of ``flag``: (key, the value read as JSON, else the text)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"{flag} takes KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except ValueError:
        return key, value


def _unreachable(e: ApiUnreachable) -> JobError:
    return JobError(f"cannot reach the API at {e.url} ({e.reason}); is the stack up ('fusemap up')?")


def _submit(api: Client, source: str, mode: str, options: dict, token_file: str | None = None) -> str:
    """POST the job; its id. JobError when the API cannot be reached or refuses it. A live job's
    id and bridge token go to ``token_file`` (or stderr)."""
    try:
        created = api.create_job(source, mode, options)
        if created.bridge_token:
            _hand_over(created.id, created.bridge_token, token_file)
        return created.id
    except ApiUnreachable as e:
        raise _unreachable(e) from None
    except ApiError as e:
        raise JobError(f"job refused ({e.status}): {e.field}: {e.error}") from None
    except ClientError as e:
        raise JobError(f"job refused: {e}") from None


def _hand_over(job_id: str, token: str, path: str | None) -> None:
    """A live job's id and bridge token, for its bridge: written to ``path`` (created 0600, replaced
    whole, so a bridge never reads half of it), or printed on stderr."""
    if path is None:
        print(f"live job {job_id}: bridge token {token}", file=sys.stderr, flush=True)
        return
    target = Path(path)
    part = target.with_name(target.name + ".part")
    fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{job_id} {token}\n")
    os.replace(part, target)


def _wait(api: Client, job_id: str, timeout: float, on_poll=None) -> JobDetail:
    """The job once it has ended (or JobError when it failed, was cancelled, or had not ended
    after ``timeout`` seconds), its progress shown on stderr and ``on_poll(api, job)`` called on
    every poll."""
    progress = JobProgress()

    def poll(job: JobDetail) -> None:
        progress.update(job)
        if on_poll is not None:
            on_poll(api, job)

    try:
        job = api.wait_for_job(job_id, timeout=timeout, poll=POLL_SECONDS, on_progress=poll)
    except JobTimeout as e:
        raise JobError(f"job {job_id} {e.job.state.value}: timed out after {timeout:g} s", e.job) from None
    except ApiUnreachable as e:
        raise _unreachable(e) from None
    except ClientError as e:
        raise JobError(f"job {job_id}: {e}") from None
    finally:
        progress.close()
    if job.state not in MAPPED_STATES:
        raise JobError(f"job {job_id} {job.state.value}: {job.error or 'no reason given'}", job)
    return job


def _print_map(objects: MapObjectList, job: JobDetail) -> None:
    """The map's objects as a table, their count and the job's per-frame stage times."""
    print(f"{'id':>4}  {'class':14} {'p':>5} {'centroid (m)':>24}  {'extent (m)':>20}  {'obs':>4}")
    for o in objects.objects:
        c = " ".join(f"{x:7.2f}" for x in o.centroid)
        e = " ".join(f"{x:6.2f}" for x in o.extent)
        print(f"{o.id:>4}  {o.class_:14} {o.probability:5.2f} {c:>24}  {e:>20}  {o.observations:>4}")
    print(f"{objects.count} objects; per-frame stage seconds: "
          + ", ".join(f"{k} {v:.3f}" for k, v in job.stage_seconds_per_frame.items()))


def _print_scores(scores: Evaluation) -> None:
    s = scores
    print(f"OMQ {s.OMQ:.3f}  (pairwise {s.avg_pairwise:.3f}, label {s.avg_label:.3f}, spatial {s.avg_spatial:.3f}, "
          f"FP quality {s.avg_fp_quality:.3f}; TP {s.TP}, FP {s.FP}, FN {s.FN})")


def _results_document(source: str, results: ObjectMapDocument) -> dict:
    """The map as a BenchBot ``object_map`` results file."""
    return {"task_details": {"name": "semantic_slam:passive:ground_truth", "results_format": "object_map"},
            "environment_details": [{"name": source}],
            "results": {"objects": [o.model_dump(mode="json") for o in results.objects],
                        "class_list": results.class_list}}


def _is_synthetic_scene(source: str) -> bool:
    return ":" in source and "/" not in source


def _world(source: str, options: dict) -> World | None:
    """The synthetic scene a job ran on (None for any other source): it gives the ground
    truth, the room and the camera path, as the source service built them."""
    if not _is_synthetic_scene(source):
        return None
    return World.build(source, int(options.get("seed", 0)), options.get("time"))


def _rows(objects: MapObjectList) -> list[dict]:
    """The map's objects as the JSON rows the pictures, exports and recording take."""
    return [o.model_dump(mode="json", by_alias=True) for o in objects.objects]


def judged_by_api(body: ObjectEvaluation, objects: list[dict], class_list: list[str]):
    """The ground truth and the verdict of each map object from the API's evaluation object by
    object, for the picture; ``(None, None)`` where it does not line up with ``objects`` (another
    snapshot of the map: judged here instead)."""
    gt = {"objects": [{"class": g.class_, "id": g.id, "centroid": g.centroid, "extent": g.extent}
                      for g in body.ground_truth], "class_list": list(class_list)}
    index = {o["id"]: i for i, o in enumerate(objects)}
    if sorted(index) != sorted(v.id for v in body.objects):
        return None, None
    kinds, matched, quality = [FP] * len(objects), {}, {}
    for v in body.objects:
        i = index[v.id]
        if v.status in ("matched", "group"):
            kinds[i] = TP
        if v.status == "matched":
            matched[i], quality[i] = int(v.gt_index), float(v.pairwise)
    missed = [g.index for g in body.ground_truth if g.status == "missed"]
    scores = body.model_dump(include={"OMQ", "avg_pairwise", "avg_label", "avg_spatial", "avg_fp_quality",
                                      "TP", "FP", "FN"})
    return gt, Judged(kinds, missed, matched, quality, scores)


def _api_evaluation(api: Client, job_id: str, objects: list[dict], class_list: list[str]):
    """:func:`judged_by_api` of ``GET /jobs/{id}/evaluation/objects``; ``(None, None)`` where the
    API does not answer it."""
    try:
        return judged_by_api(api.get_evaluation_objects(job_id), objects, class_list)
    except ClientError:
        return None, None


def _api_camera_path(api: Client, job_id: str):
    """The camera's x, y at each frame the mapper integrated (``GET /jobs/{id}/trajectory``), or None."""
    try:
        poses = api.trajectory(job_id).poses
    except ClientError:
        return None
    return np.array([p.position[:2] for p in poses], np.float64) if poses else None


def _write_outputs(out: Path, source: str, mode: str, options: dict, results: ObjectMapDocument, objects: list[dict],
                   ground_truth: dict | None, world, frames: int | None, camera_path=None, judged=None) -> list[Path]:
    """``results.json``, ``map.png``, ``map.ply`` and ``map.glb`` under ``out`` (their paths); the
    camera path is the synthetic scene's, else ``camera_path``; ``judged`` is the API's evaluation."""
    from fusemap.viz.exports import write_exports  # lazy: trimesh, only --out writes the 3D files

    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(_results_document(source, results), indent=1))
    picture = {"scene": source, "mode": mode, "frames": frames, "class_list": results.class_list,
               "camera_path": camera_path, "judged": judged}
    if world is not None:
        picture["room"] = (world.room.width, world.room.depth)
        picture["camera_path"] = world.trajectory(options.get("frames"))[0][:, :2, 3]
    write_map_png(out / "map.png", objects, ground_truth, **picture)
    write_exports(out, objects)
    return [out / name for name in OUTPUT_FILES]


def _recorder(path: str, router: str, source: str) -> JobRecorder:
    """The ``--rerun`` recorder; JobError without rerun-sdk (before the job is submitted)."""
    from fusemap.cli.job_rerun import JobRecorder  # lazy: rerun-sdk and trimesh, --rerun only
    from fusemap.viz.rerun_log import RerunMissing  # lazy: trimesh, --rerun only

    try:
        return JobRecorder(path, router, name=f"fusemap job {source}")
    except RerunMissing as e:
        raise JobError(str(e)) from None


def _report(job: JobDetail, api: Client, scores: Evaluation | None, files: list[Path]) -> dict:
    """What ``--json`` prints."""
    return {"job": job.model_dump(mode="json", by_alias=True), "map": f"{api.url}/v1/jobs/{job.id}/map",
            "evaluation": scores.model_dump(mode="json") if scores is not None else None,
            "files": [str(p) for p in files]}


def run_job(args) -> int:
    try:
        options = dict(_option(o) for o in args.option)
        if args.reader:
            options["reader"] = dict(_json_option("--reader", o) for o in args.reader)
        if args.fusion:
            options["fusion"] = dict(_json_option("--fusion", o) for o in args.fusion)
        if args.poses is not None:
            options["poses"] = args.poses
        if args.gravity is not None:
            options["gravity"] = args.gravity
        settings = load(ClientSettings)
    except ValueError as e:
        return _fail(str(e))
    with Client(settings.api if args.api is None else args.api, settings.api_token) as api:
        recorder = None
        try:
            recorder = _recorder(args.rerun, settings.router, args.source) if args.rerun else None
            job_id = _submit(api, args.source, args.mode, options, args.bridge_token_file)
            if recorder is not None:
                recorder.follow(job_id)
            job = _wait(api, job_id, args.timeout, on_poll=recorder.poll if recorder is not None else None)
        except JobError as e:
            if recorder is not None:
                recorder.close()
            if args.json and e.job is not None:
                print(json.dumps(_report(e.job, api, None, []), indent=1))
            return _fail(str(e))
        try:
            return _finish(args, api, job, options, recorder)
        except ClientError as e:                      # the map or its files could not be had
            if recorder is not None and not recorder.closed:
                recorder.close()
            return _fail(str(_unreachable(e)) if isinstance(e, ApiUnreachable) else f"job {job.id}: {e}")


def _finish(args, api: Client, job: JobDetail, options: dict, recorder: JobRecorder | None) -> int:
    """Report a job that ended with a complete map: table or JSON, files, recording; its exit status."""
    objects = api.list_objects(job.id)
    rows = _rows(objects)
    results = api.get_map(job.id)
    scores = api.get_evaluation(job.id) if job.has_ground_truth else None
    if not args.json:
        _print_map(objects, job)
        if scores is not None:
            _print_scores(scores)
    world = _world(args.source, options) if (args.out or recorder is not None) else None
    # the ground truth: the API's where it serves it (any source), else a synthetic scene's own
    ground_truth, judged = (_api_evaluation(api, job.id, rows, results.class_list)
                            if job.has_ground_truth and (args.out or recorder is not None) else (None, None))
    if ground_truth is None and world is not None:
        ground_truth = world.ground_truth()
    files: list[Path] = []
    if args.out:
        seen = recorder.camera_path() if recorder is not None else None
        if world is None and seen is None:
            seen = _api_camera_path(api, job.id)
        files = _write_outputs(Path(args.out), args.source, args.mode, options, results, rows, ground_truth,
                               world, job.frames.fused, seen, judged)
        if not args.json:
            print("wrote " + ", ".join(str(p) for p in files))
    if recorder is not None:
        recorder.finish(job, rows, ground_truth, world, options)
        files.append(Path(recorder.path))
        n = recorder.counts
        if not args.json:
            print(f"wrote {recorder.path} ({n['frames']} frames, {n['detections']} detection sets, {n['maps']} maps)")
    if args.json:
        print(json.dumps(_report(job, api, scores, files), indent=1))
    if job.state is JobState.DEGRADED:
        print(f"fusemap: warning: job {job.id} degraded: {job.error}", file=sys.stderr)
        return DEGRADED_EXIT
    return 0
