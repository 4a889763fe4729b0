"""bench/bench_real.py end to end on the committed TUM RGB-D sample (five real frames of
freiburg1_rpy) against the hand-built ground truth of that desk, and the ground truth itself."""

import json
from pathlib import Path

import numpy as np

from fusemap.eval import evaluate
from fusemap.eval.formats import load_ground_truth
from fusemap.sequence import open_sequence
from tests.bench_scripts import load_bench

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "tests" / "data" / "tum_freiburg1_rpy"
GROUND_TRUTH = REPO / "bench" / "real" / "fr1_rpy_ground_truth.json"


def load_script():
    return load_bench("bench_real")


def test_the_ground_truth_of_the_desk_is_a_benchbot_document_of_its_objects():
    gt = load_ground_truth(GROUND_TRUTH)
    doc = json.loads(GROUND_TRUTH.read_text())["ground_truth"]
    classes = sorted(o["class"] for o in doc["objects"])
    assert classes == sorted(["tv"] * 3 + ["keyboard", "mouse", "cup", "chair", "person"] + ["book"] * 4 + ["table"] * 2)
    regions = json.loads(GROUND_TRUTH.read_text())["regions"]
    bench = load_script()
    assert bench.inside(np.array([o["centroid"] for o in doc["objects"]]), regions).all()   # complete where scored
    assert not bench.inside(np.array([[-2.0, 2.0, 1.0], [0.0, 0.0, 2.5]]), regions).any()       # the shelves, the ceiling
    assert evaluate({"objects": [{"label_probs": [float(n == o["class"]) for n in doc["class_list"]],
                                  "centroid": o["centroid"], "extent": o["extent"]} for o in doc["objects"]],
                     "class_list": doc["class_list"]}, gt).OMQ > 0.99
    for o in doc["objects"]:                  # on the desk or the floor of an office, metres
        assert 0.0 < o["centroid"][2] < 1.5 and all(0.02 < e < 2.0 for e in o["extent"]), o


def test_bench_real_maps_each_half_in_every_mode_and_scores_it(tmp_path, capsys):
    bench = load_script()
    out = tmp_path / "real.json"
    assert bench.main(["--sequence", str(SAMPLE), "--step", "1", "--json", str(out), "--pictures", str(tmp_path)]) == 0
    assert (tmp_path / "map_in.png").stat().st_size > 10000 and (tmp_path / "map_out.png").is_file()
    text = capsys.readouterr().out
    assert "half 'in' (frames 0..1, 2 mapped" in text and "half 'out' (frames 2..4, 3 mapped" in text
    doc = json.loads(out.read_text())
    assert set(doc["halves"]) == {"in", "out"}
    n_gt = len(json.loads(GROUND_TRUTH.read_text())["ground_truth"]["objects"])
    for half in doc["halves"].values():
        assert set(half["modes"]) == {"3d", "2d", "depthseg+2d", "fused", "fused+propsel"}
        for mode, r in half["modes"].items():
            assert r["TP"] + r["FN"] == n_gt and r["TP"] + r["FP"] == r["scored"] <= r["objects"], (mode, r)
            assert sum(r["provenance"].values()) == r["objects"] == sum(r["classes"].values())
            assert 0.0 <= r["OMQ"] <= 1.0 and 0.0 <= r["desk_share"] <= 1.0
        assert set(half["modes"]["3d"]["provenance"]) <= {"3d"} and set(half["modes"]["2d"]["provenance"]) <= {"2d"}


def test_the_tum_sample_opens_and_maps():
    seq = open_sequence(SAMPLE)
    assert (len(seq), seq.width, seq.height, seq.metadata["camera"]) == (5, 640, 480, "freiburg1")
    bench = load_script()
    results = bench.Pipeline(modes=("fused+propsel",)).run(iter(seq), job="sample")
    objects = results["fused+propsel"].map.snapshot()
    assert results["fused+propsel"].frames == 5
    assert len(objects) == 17                # what the committed models make of the five frames (every run; 21 with the 2D model at 640x480)
    cameras = [f.T_map_cam[:3, 3] for f in seq]
    near = [min(((c - o) ** 2).sum() ** 0.5 for c in cameras) for o in objects.centroids]
    assert max(near) < 5.0                   # the map lies in the room the camera saw
