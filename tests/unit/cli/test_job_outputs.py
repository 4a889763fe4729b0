"""``fusemap job --out`` and ``--rerun`` on a synthetic scene against a test API (its answers
built with the API's own models: tests/unit/cli/api_bodies.py): the picture
against the scene's ground truth, the PLY and glTF with one box per object of
``/map/objects``, and a rerun recording of the map over time (polled from the API when there is
no bus) with the frames rendered again locally."""

from __future__ import annotations

import json
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import trimesh

import fusemap.viz.mapplot as mapplot
from fusemap.cli import main
from fusemap.eval import evaluate
from fusemap.sim.world import World
from fusemap.types import CLASS_LIST
from fusemap.viz.rerun_log import logged_boxes, recording_summary
from PIL import Image
from tests.unit.cli import api_bodies

SCENE, FRAMES = "office:5", 2


def map_objects() -> list[dict]:
    """A map of office:5: every other ground-truth object found (2 cm off), two false positives."""
    gt = World.build(SCENE, 0, "day").ground_truth()["objects"]
    rows = []
    for k, o in enumerate(gt[::2] + [{"class": "tv", "centroid": [0.0, -3.9, 1.2], "extent": [1.0, 0.1, 0.6]},
                                     {"class": "mouse", "centroid": [2.0, 2.0, 2.8], "extent": [1.2, 1.3, 0.1]}]):
        p = np.full(len(CLASS_LIST), 0.2 / (len(CLASS_LIST) - 1))
        p[CLASS_LIST.index(o["class"])] = 0.8
        rows.append({"id": 100 + k, "class": o["class"], "probability": 0.8,
                     "centroid": [float(x) + 0.02 for x in o["centroid"]], "extent": [float(x) for x in o["extent"]],
                     "observations": 3, "first_seq": 0, "last_seq": 1, "label_probs": p.tolist()})
    return rows


OBJECTS = map_objects()


def evaluation_objects(results: dict, gt: dict) -> dict:
    """``GET /jobs/{id}/evaluation/objects`` as the API gives it: each ground-truth object matched
    or missed, each map object matched (with its qualities) or a false positive."""
    r = evaluate(results, gt)
    by_gt = {p.gt_index: p for p in r.pairs}
    by_prop = {p.proposal_index: p for p in r.pairs}
    return {**r.scores(),
            "ground_truth": [{"index": g, "id": o["id"], "class": o["class"], "centroid": o["centroid"],
                              "extent": o["extent"], "status": "matched" if g in by_gt else "missed",
                              "object_id": OBJECTS[by_gt[g].proposal_index]["id"] if g in by_gt else None}
                             for g, o in enumerate(gt["objects"])],
            "objects": [{"id": o["id"], "status": "matched", "gt_index": by_prop[i].gt_index,
                         "pairwise": by_prop[i].pairwise, "label": by_prop[i].label, "spatial": by_prop[i].spatial}
                        if i in by_prop else {"id": o["id"], "status": "false_positive", "cost": 0.0}
                        for i, o in enumerate(OBJECTS)],
            "complete": True, "frames": FRAMES}


@pytest.fixture
def fake_api():
    """Job j1 runs for two polls, the map growing, then completes."""
    polls = [0]
    seen = []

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
            seen.append(("POST", self.path))
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            self.server.source = body["source"]
            self._send(202, api_bodies.created("j1"))

        def do_GET(self):
            seen.append(("GET", self.path))
            if self.path == "/v1/jobs/j1":
                polls[0] += 1
                fused = min(polls[0], FRAMES)
                return self._send(200, api_bodies.job("j1", "completed" if polls[0] > 2 else "running", fused, FRAMES,
                                                      source=self.server.source, stage_seconds={"fuse": 0.1}))
            if self.path == "/v1/jobs/j1/map/objects":
                rows = OBJECTS if polls[0] > 1 else OBJECTS[:5]
                return self._send(200, api_bodies.objects(rows, polls[0] > 2))
            if self.path == "/v1/jobs/j1/map":
                return self._send(200, api_bodies.object_map(
                    [{k: o[k] for k in ("label_probs", "centroid", "extent")} for o in OBJECTS], list(CLASS_LIST),
                    FRAMES))
            if self.path == "/v1/jobs/j1/evaluation":
                return self._send(200, api_bodies.evaluation(evaluate(self.server.results, self.server.gt).scores(),
                                                             FRAMES))
            if self.path == "/v1/jobs/j1/evaluation/objects" and self.server.serves_evaluation:
                return self._send(200, evaluation_objects(self.server.results, self.server.gt))
            if self.path == "/v1/jobs/j1/trajectory" and self.server.serves_evaluation:
                eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
                return self._send(200, {"job": "j1", "count": FRAMES, "frames": FRAMES, "complete": True,
                                        "poses": [{"seq": k, "position": [k, -1.0, 1.1], "T_map_cam": eye}
                                                  for k in range(FRAMES)]})
            self._send(404, {"error": "no", "field": "path"})

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.gt = World.build(SCENE, 0, "day").ground_truth()
    server.results = {"objects": [{k: o[k] for k in ("label_probs", "centroid", "extent")} for o in OBJECTS],
                      "class_list": list(CLASS_LIST)}
    threading.Thread(target=server.serve_forever, daemon=True).start()
    server.url, server.seen, server.serves_evaluation = f"http://127.0.0.1:{server.server_port}", seen, False
    yield server
    server.shutdown()
    server.server_close()


def run(fake_api, *extra, monkeypatch):
    monkeypatch.setenv("FUSEMAP_ROUTER", "tcp/127.0.0.1:9")         # no bus: the recorder polls the API
    monkeypatch.setattr("fusemap.cli.job.POLL_SECONDS", 0.01)
    return main(["job", "--api", fake_api.url, "--source", SCENE, "--option", f"frames={FRAMES}",
                 "--option", "size=64x48", "--option", "time=day", *extra])


def test_out_writes_the_picture_and_both_3d_files(fake_api, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert run(fake_api, "--out", str(out), monkeypatch=monkeypatch) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out / 'results.json'}, {out / 'map.png'}, {out / 'map.ply'}, {out / 'map.glb'}" in printed
    scores = evaluate(fake_api.results, fake_api.gt)
    # one thin book, 2 cm wide, moved 2 cm, no longer overlaps its ground truth
    assert (scores.TP, scores.FP, scores.FN) == (23, 3, 25)
    w, h = Image.open(out / "map.png").size
    assert w > 1500 and h > 600
    scene = trimesh.load(out / "map.glb")
    assert sorted(scene.graph.nodes_geometry) == sorted(f"{o['id']} {o['class']} 0.80" for o in OBJECTS)
    mesh = trimesh.load(out / "map.ply", process=False)
    assert len(mesh.split(only_watertight=False)) == len(OBJECTS) == 26


def test_the_picture_is_judged_against_the_scenes_ground_truth(fake_api, tmp_path, capsys, monkeypatch):
    calls = []
    real = mapplot.write_map_png

    def spy(path, objects, ground_truth=None, **kw):
        judged = real(path, objects, ground_truth, **kw)
        calls.append((judged, ground_truth, kw))
        return judged

    monkeypatch.setattr("fusemap.cli.job.write_map_png", spy)
    assert run(fake_api, "--out", str(tmp_path), monkeypatch=monkeypatch) == 0
    (judged, gt, kw), = calls
    assert len(gt["objects"]) == 48 and kw["scene"] == SCENE and kw["mode"] == "fused+propsel"
    assert (judged.scores["TP"], judged.scores["FP"], judged.scores["FN"]) == (23, 3, 25)
    assert judged.kinds[-2:] == ["fp", "fp"] and judged.kinds.count("tp") == 23 and len(judged.missed) == 25
    assert kw["room"] == pytest.approx((10.569, 8.429), abs=1e-3) and kw["camera_path"].shape == (FRAMES, 2)


def test_a_recorded_sequence_is_judged_by_the_apis_evaluation_objects(fake_api, tmp_path, capsys, monkeypatch):
    """Where the API serves the evaluation object by object, the picture takes the ground truth
    and the verdicts from it (any source, not only a synthetic scene) and the trajectory's path."""
    fake_api.serves_evaluation = True
    calls = []
    real = mapplot.write_map_png
    monkeypatch.setattr("fusemap.cli.job.write_map_png", lambda *a, **kw: calls.append((a, kw)) or real(*a, **kw))
    monkeypatch.setenv("FUSEMAP_ROUTER", "tcp/127.0.0.1:9")
    monkeypatch.setattr("fusemap.cli.job.POLL_SECONDS", 0.01)
    assert main(["job", "--api", fake_api.url, "--source", "seqs/office5", "--out", str(tmp_path)]) == 0
    ((path, objects, gt), kw), = calls
    assert len(gt["objects"]) == 48 and gt["objects"][0]["class"] == fake_api.gt["objects"][0]["class"]
    judged = kw["judged"]
    assert (judged.scores["TP"], judged.scores["FP"], judged.scores["FN"]) == (23, 3, 25)
    assert judged.kinds.count("tp") == 23 and len(judged.missed) == 25 and len(judged.quality) == 23
    assert kw["camera_path"].tolist() == [[0.0, -1.0], [1.0, -1.0]] and "room" not in kw
    # the same verdicts as judging here against the scene's own ground truth
    local = mapplot.judge(objects, fake_api.gt)
    assert judged.kinds == local.kinds and judged.missed == local.missed and judged.matched == local.matched


def test_rerun_records_the_map_over_time_and_the_frames(fake_api, tmp_path, capsys, monkeypatch):
    pytest.importorskip("rerun")
    rrd = tmp_path / "job.rrd"
    assert run(fake_api, "--rerun", str(rrd), monkeypatch=monkeypatch) == 0
    out, err = capsys.readouterr()
    assert "no bus at tcp/127.0.0.1:9" in err
    assert f"wrote {rrd} ({FRAMES} frames, 0 detection sets, 3 maps)" in out
    maps = logged_boxes(rrd)
    # polled while running: 5 objects after frame 0, all 26 after frame 1; the final map after the last frame
    assert {k: len(v) for k, v in maps.items()} == {0: 5, 1: 26, 2: 26}
    assert maps[2][0] == f"{OBJECTS[0]['id']} {OBJECTS[0]['class']} 0.80"
    rows = recording_summary(rrd)
    assert rows["/world/camera/image/rgb"] == FRAMES and rows["/world/camera/image/depth"] == FRAMES
    assert rows["/world/ground_truth"] == 1 and rows["/world/room"] == 1
    assert rrd.stat().st_size > 10_000


def test_rerun_without_rerun_sdk_fails_before_submitting(fake_api, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    assert run(fake_api, "--rerun", str(tmp_path / "x.rrd"), monkeypatch=monkeypatch) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "fusemap: error: --rerun needs rerun-sdk: pip install rerun-sdk"
    assert not any(method == "POST" for method, _ in fake_api.seen)
