"""The world as a user drives it: `fusemap sim list | generate | preview`, read back through the
sequence reader and scored with `fusemap eval`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusemap.types.classes import CLASS_IDS, CLASS_LIST
from fusemap.sequence import open_sequence
from fusemap.sequence.images import read_rgb
from fusemap.sim.world import World


def fusemap(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "fusemap", *args], capture_output=True, text=True, timeout=300)
    if check:
        assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "house_1"
    p = fusemap("sim", "generate", "--scene", "house:1", "--seed", "3", "--frames", "6", "--size", "96x72", "--out", str(out))
    return out, p


def test_list_shows_every_scene_with_its_split(capsys):
    p = fusemap("sim", "list")
    rows = [line.split() for line in p.stdout.splitlines()[1:]]
    assert len(rows) == 25
    splits = {r[0]: r[1] for r in rows}
    assert splits["office:1"] == "train" and splits["office:4"] == "val" and splits["office:5"] == "test"
    assert all(int(r[3]) >= 10 for r in rows)


def test_generate_writes_a_sequence_that_reads_back_as_the_world_renders_it(generated):
    out, p = generated
    assert "6/6 frames" in p.stderr                                   # progress is shown
    seq = open_sequence(out)
    world = World.build("house:1", seed=3)
    assert (seq.width, seq.height, len(seq)) == (96, 72, 6)
    assert seq.ground_truth["objects"] == world.ground_truth()["objects"]
    assert seq.metadata["scene"] == "house:1" and seq.metadata["time_of_day"] == "day"
    for frame, expected in zip(seq, world.frames(6, 96, 72)):
        assert np.array_equal(frame.rgb, expected.rgb)
        assert np.abs(frame.depth - expected.depth).max() < 1e-3
        assert np.array_equal(frame.instance, expected.instance)
        assert np.array_equal(frame.semantic, expected.semantic)
        assert np.allclose(frame.T_map_cam, expected.T_map_cam)


def test_generate_is_byte_for_byte_deterministic(generated, tmp_path):
    out, _ = generated
    again = tmp_path / "again"
    fusemap("sim", "generate", "--scene", "house:1", "--seed", "3", "--frames", "6", "--size", "96x72",
            "--out", str(again), "--quiet")
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert len(files) > 15
    for f in files:
        assert (out / f).read_bytes() == (again / f).read_bytes(), f


def test_ground_truth_scored_as_a_map_gets_omq_one_and_a_shifted_map_less(generated, tmp_path):
    out, _ = generated
    gt = json.loads((out / "ground_truth.json").read_text())
    def as_results(shift):
        objs = []
        for o in gt["objects"]:
            probs = [0.0] * len(CLASS_LIST)
            probs[CLASS_IDS[o["class"]]] = 1.0
            objs.append({"label_probs": probs, "centroid": [o["centroid"][0] + shift, *o["centroid"][1:]],
                         "extent": o["extent"]})
        return {"objects": objs, "class_list": list(CLASS_LIST)}
    for shift, name in ((0.0, "exact.json"), (0.05, "shifted.json")):
        (tmp_path / name).write_text(json.dumps(as_results(shift)))
    exact = json.loads(fusemap("eval", "--results", str(tmp_path / "exact.json"), "--ground-truth",
                               str(out / "ground_truth.json"), "--json").stdout)
    shifted = json.loads(fusemap("eval", "--results", str(tmp_path / "shifted.json"), "--ground-truth",
                                 str(out / "ground_truth.json"), "--json").stdout)
    assert exact["OMQ"] == pytest.approx(1.0) and exact["TP"] == len(gt["objects"])
    assert 0.2 < shifted["OMQ"] < 0.95


def test_preview_writes_frames_and_a_top_down_plot(tmp_path):
    png = tmp_path / "p.png"
    fusemap("sim", "preview", "--scene", "miniroom:2", "--out", str(png))
    img = read_rgb(png)
    assert img.shape == (720, 3 * 320 + 720, 3)
    assert img[:, :960].std() > 20 and img[:, 960:].std() > 10


@pytest.mark.parametrize("args, message", [
    (["--scene", "castle:1"], "unknown environment 'castle'"),
    (["--scene", "office:7"], "variation 1..5"),
    (["--scene", "office:1", "--size", "10x10"], "WIDTHxHEIGHT"),
    (["--scene", "office:1", "--size", "big"], "WIDTHxHEIGHT"),
    (["--scene", "office:1", "--frames", "0"], "--frames must be at least 1"),
])
def test_generate_refuses_bad_arguments_with_one_line(args, message, tmp_path):
    p = fusemap("sim", "generate", *args, "--out", str(tmp_path / "x"), check=False)
    assert p.returncode == 2
    assert message in p.stderr and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


def test_generate_will_not_overwrite_a_sequence_unless_asked(generated, tmp_path):
    out = tmp_path / "s"
    base = ["sim", "generate", "--scene", "miniroom:1", "--frames", "2", "--size", "32x24", "--quiet", "--out", str(out)]
    fusemap(*base)
    p = fusemap(*base, check=False)
    assert p.returncode == 2 and "already holds a sequence" in p.stderr
    fusemap(*base, "--overwrite")


def test_generate_with_the_kinect_look_and_clutter_records_them_and_reads_back_as_the_world_renders_it(tmp_path):
    out = tmp_path / "office_4"
    fusemap("sim", "generate", "--scene", "office:4", "--frames", "3", "--size", "96x72", "--quiet",
            "--sensor", "kinect", "--clutter", "--out", str(out))
    seq = open_sequence(out)
    assert seq.metadata["sensor"] == "kinect" and seq.metadata["clutter"] is True
    assert seq.ground_truth["objects"] == World.build("office:4").ground_truth()["objects"]
    for frame, expected in zip(seq, World.build("office:4", sensor="kinect", clutter=True).frames(3, 96, 72)):
        assert np.array_equal(frame.rgb, expected.rgb)
        assert np.abs(frame.depth - expected.depth).max() < 1e-3
    p = fusemap("sim", "preview", "--scene", "office:4", "--sensor", "tof", "--out", str(tmp_path / "p.png"), check=False)
    assert p.returncode == 2 and "invalid choice: 'tof'" in p.stderr
