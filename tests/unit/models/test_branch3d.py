"""The 3D branch: committed models, empty and huge inputs, bad inputs, the eval-3d command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusemap.types.classes import CLASS_LIST
from fusemap.ops.geometry import GeometryError, iou_matrix
from fusemap.models import pointcls, votenet
from fusemap.models.branch3d import Branch3D, default_model_path
from fusemap.models.onnx_runtime import ModelError
from fusemap.types import Cuboids

METHODS = ("segments", "votenet")


@pytest.fixture(scope="module")
def test_frame():
    from fusemap.sim.world import World

    world = World.build("house:5", 0)        # test split; frame 32 shows 8 objects
    poses, _ = world.trajectory()
    i = 32
    K = world.intrinsics(320, 240)
    out = world.render(poses[i], 320, 240, i)
    return out.depth, K, poses[i], out.instance, world.ground_truth()["objects"], out.rgb


@pytest.fixture(scope="module")
def branches():
    return {m: Branch3D(m) for m in METHODS}


@pytest.mark.parametrize("method", METHODS)
def test_committed_model_detects_objects_on_a_test_frame(method, branches, test_frame):
    depth, K, T, inst, gt, rgb = test_frame
    p = branches[method].predict(depth, K, T, rgb=rgb)
    assert isinstance(p, Cuboids) and branches[method].method == method and set(p.provenance) == {"3d"}
    assert len(p) >= 3
    assert p.centroids.shape == p.extents.shape == (len(p), 3)
    assert p.probs.shape == (len(p), len(CLASS_LIST))
    assert np.allclose(p.probs.sum(1), 1, atol=1e-3)
    assert (p.support >= 0).all() and (p.scores > 0).all()
    # at least a few visible objects are found with the right class at 3D IoU 0.25
    visible = set(np.unique(inst[depth > 0]).tolist())
    objs = [o for o in gt if o["id"] in visible and (inst == o["id"]).sum() >= 100]
    ious = iou_matrix(p.centroids, p.extents, [o["centroid"] for o in objs], [o["extent"] for o in objs])
    labels = [p.class_list[i] for i in p.labels]
    hits = {j for i in range(len(p)) for j in range(len(objs)) if ious[i, j] > 0.25 and labels[i] == objs[j]["class"]}
    assert len(hits) >= MIN_HITS[method], (len(hits), len(objs))


MIN_HITS = {"segments": 3, "votenet": 1}    # measured when committed: 6 and 2 of 8


def test_segment_classifier_on_empty_and_huge_segments():
    clf = pointcls.PointClassifier(default_model_path("segments"))
    pts, feats, c, e, s = pointcls.segment_inputs([], 0.0, np.zeros(3))
    probs, box = clf(pts, feats)
    assert probs.shape == (0, 31) and box.shape == (0, 6)
    rng = np.random.default_rng(0)
    huge = rng.uniform(-1, 1, (1_000_000, 3))
    tiny = np.array([[0.1, 0.2, 0.3]])
    pts, feats, c, e, s = pointcls.segment_inputs([huge, tiny], 0.0, np.zeros(3))
    probs, box = clf(pts, feats)
    assert probs.shape == (2, 31) and np.all(np.isfinite(probs)) and np.all(np.isfinite(box))
    cc, ee = pointcls.decode_boxes(box, c, e, s)
    assert np.all(np.isfinite(cc)) and np.all(ee > 0)


def test_votenet_on_empty_and_huge_clouds():
    net = votenet.VoteNet(default_model_path("votenet"))
    for P in (np.zeros((0, 3)), np.zeros((5, 3))):
        c, e, p, s, n = net.detect(P, 0.0, np.zeros(3))
        assert c.shape == (0, 3) and p.shape == (0, 31)
    rng = np.random.default_rng(0)
    huge = rng.uniform([-3, -3, 0], [3, 3, 2], (1_000_000, 3))
    c, e, p, s, n = net.detect(huge, 0.0, np.zeros(3))
    assert c.shape[1] == 3 and np.all(np.isfinite(c)) and np.all(e > 0)
    few = rng.uniform(0, 0.3, (40, 3))            # fewer points than seeds
    net.detect(few, 0.0, np.zeros(3))


@pytest.mark.parametrize("method", METHODS)
def test_full_size_frame(method, branches, test_frame):
    depth, K, T, *_ = test_frame
    big = np.repeat(np.repeat(depth, 2, 0), 2, 1)            # 640x480
    from fusemap.ops.geometry import scale_intrinsics

    p = branches[method].predict(big, scale_intrinsics(K, 2, 2), T)
    assert len(p) == len(branches[method].predict(depth, K, T))    # as many objects as at 320x240


@pytest.mark.parametrize("method", METHODS)
def test_bad_inputs(method, branches, test_frame):
    b = branches[method]
    depth, K, T, *_ = test_frame
    with pytest.raises(GeometryError, match="depth"):
        b.predict(depth[None], K, T)
    with pytest.raises(GeometryError, match="dtype"):
        b.predict(depth.astype(np.int32), K, T)
    with pytest.raises(GeometryError, match="K"):
        b.predict(depth, K[:2], T)
    bad = T.copy()
    bad[:3, :3] = bad[:3, :3] * 1.5
    with pytest.raises(GeometryError, match="T_map_cam.*rigid"):
        b.predict(depth, K, bad)
    with pytest.raises(GeometryError, match="T_map_cam"):
        b.predict(depth, K, T[:3])
    with pytest.raises(GeometryError, match="rgb"):
        b.predict(depth, K, T, rgb=np.zeros((5, 5, 3), np.uint8))
    # no return at all: empty, not an error
    for d in (np.zeros_like(depth), np.full_like(depth, np.nan)):
        p = b.predict(d, K, T)
        assert len(p) == 0 and p.probs.shape == (0, len(CLASS_LIST))
    # NaN is no return: the same as 0
    d = depth.copy()
    d[:, :40] = np.nan
    z = depth.copy()
    z[:, :40] = 0
    pn, pz = b.predict(d, K, T), b.predict(z, K, T)
    assert len(pn) == len(pz) and np.allclose(pn.centroids, pz.centroids)
    # uint16 millimetres are accepted
    assert len(b.predict((depth * 1000).round().astype(np.uint16), K, T)) >= 1


def test_model_file_missing_or_of_the_wrong_kind(tmp_path):
    with pytest.raises(ModelError, match="no such model file"):
        Branch3D("segments", model_path=tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="not a loadable"):
        Branch3D("votenet", model_path=junk)
    with pytest.raises(ModelError, match="wrong kind"):
        Branch3D("segments", model_path=default_model_path("votenet"))
    with pytest.raises(ModelError, match="wrong kind"):
        Branch3D("votenet", model_path=default_model_path("segments"))
    with pytest.raises(ValueError, match="method"):
        Branch3D("pointpillars")


def test_eval_3d_cli_json(capsys):
    from fusemap.cli import main

    assert main(["models", "eval-3d", "--split", "val", "--frames-per-scene", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 5 and set(res["methods"]) == set(METHODS)
    for r in res["methods"].values():
        assert 0 <= r["all"]["mAP@0.25"] <= 1
        assert r["ms_per_frame"] > 0                  # a timing: only its sign is certain
        assert set(r) >= {"small", "large", "all"}
