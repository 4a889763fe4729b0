"""The global map: association across frames, partial views, label fusion, pruning, persistence;
scored with OMQ against ground truth."""

from __future__ import annotations

import numpy as np

from fusemap.types.classes import CLASS_IDS, CLASS_LIST
from fusemap.eval import evaluate
from fusemap.mapping import ObjectMap
from fusemap.types import Cuboids
from fusemap.sim.world import World

C = len(CLASS_LIST)


def _onehot(cls, conf=0.8):
    p = np.full(C, (1 - conf) / (C - 1))
    p[CLASS_IDS[cls]] = conf
    return p


def _noisy_detections(gt, rng, frame_share=0.6, noise=0.03, partial=0.3):
    """One frame's detections of the ground truth: a random subset, jittered, some partial."""
    cs, es, ps, ss = [], [], [], []
    for o in gt["objects"]:
        if rng.random() > frame_share:
            continue
        c, e = np.array(o["centroid"]), np.array(o["extent"])
        lo, hi = c - e / 2, c + e / 2
        if rng.random() < partial:                      # a partial view: one side cut off
            ax = rng.integers(0, 2)
            hi[ax] -= rng.uniform(0.1, 0.4) * e[ax]
        lo += rng.normal(0, noise, 3)
        hi += rng.normal(0, noise, 3)
        cs.append((lo + hi) / 2), es.append(np.abs(hi - lo)), ps.append(_onehot(o["class"])), ss.append(0.9)
    return Cuboids(np.array(cs).reshape(-1, 3), np.array(es).reshape(-1, 3), np.array(ps).reshape(-1, C), np.array(ss))


def test_repeated_noisy_partial_views_build_a_map_close_to_ground_truth():
    gt = World.build("house:1").ground_truth()
    large = {"objects": [o for o in gt["objects"] if np.prod(o["extent"]) > 0.01], "class_list": gt["class_list"]}
    rng = np.random.default_rng(0)
    m = ObjectMap("j")
    for seq in range(40):
        m.integrate(seq, _noisy_detections(large, rng))
    m.finish()
    r = evaluate(m.object_map(), large)
    assert r.OMQ > 0.6 and r.FN <= 2 and r.FP <= 3
    # one frame alone scores far worse
    single = ObjectMap("k")
    single.integrate(0, _noisy_detections(large, np.random.default_rng(1)))
    one = evaluate(single.object_map(), large)
    assert one.OMQ < r.OMQ - 0.1 and one.FN > r.FN


def test_a_frame_integrated_twice_counts_once_and_labels_fuse():
    m = ObjectMap("j")
    c, e = np.array([[0, 0, 0.5]]), np.array([[1.0, 1.0, 1.0]])
    m.integrate(0, Cuboids(c, e, _onehot("chair", 0.6)[None], [1.0]))
    m.integrate(0, Cuboids(c, e, _onehot("chair", 0.6)[None], [1.0]))
    m.integrate(1, Cuboids(c + 0.05, e, _onehot("couch", 0.5)[None] * 0 + (_onehot("chair", 0.5) + _onehot("couch", 0.5)) / 2, [1.0]))
    objs = m.snapshot()
    assert len(objs) == 1 and objs.observations.tolist() == [2] and m.frames == 2
    assert objs.label_names == ["chair"] and m.objects[int(objs.ids[0])].probs[CLASS_IDS["couch"]] > 0.1


def test_objects_of_other_classes_or_places_stay_apart():
    m = ObjectMap("j")
    e = np.array([[0.5, 0.5, 0.5]])
    for seq in range(3):
        m.integrate(seq, Cuboids([[0, 0, 0.25]], e, _onehot("chair")[None], [0.9]))
        m.integrate(100 + seq, Cuboids([[0, 0, 0.25]], e, _onehot("toilet")[None], [0.9]))
        m.integrate(200 + seq, Cuboids([[3, 3, 0.25]], e, _onehot("chair")[None], [0.9]))
    m.finish()
    assert sorted(m.snapshot().label_names) == ["chair", "chair", "toilet"]


def test_the_map_survives_a_save_and_load(tmp_path):
    rng = np.random.default_rng(2)
    gt = World.build("office:1").ground_truth()
    m = ObjectMap("j")
    for seq in range(5):
        m.integrate(seq, _noisy_detections(gt, rng))
    m.save(tmp_path / "j.json")
    back = ObjectMap.load(tmp_path / "j.json")
    assert back.object_map() == m.object_map() and back.seqs == m.seqs and back.next_id == m.next_id
    back.integrate(5, _noisy_detections(gt, rng))
    assert back.frames == 6


def test_the_completed_map_hardly_depends_on_the_order_frames_arrived_in():
    gt = World.build("apartment:2").ground_truth()
    rng = np.random.default_rng(5)
    frames = [(seq, _noisy_detections(gt, rng)) for seq in range(25)]
    in_order, shuffled = ObjectMap("a"), ObjectMap("b")
    for seq, det in frames:
        in_order.integrate(seq, det)
    for k in np.random.default_rng(6).permutation(len(frames)):
        shuffled.integrate(frames[k][0], frames[k][1])
    in_order.finish()
    shuffled.finish()
    a, b = evaluate(in_order.object_map(), gt), evaluate(shuffled.object_map(), gt)
    assert len(in_order.objects) > 5 and abs(len(in_order.objects) - len(shuffled.objects)) <= 2
    assert abs(a.OMQ - b.OMQ) < 0.03


def _one(cls, conf, score, branch, at=(1.0, 2.0, 0.4)):
    return Cuboids(np.array([at]), np.array([[0.4, 0.4, 0.8]]), _onehot(cls, conf)[None], [score], provenance=[branch])


def test_an_object_one_branch_sees_once_and_unsure_does_not_enter_the_map():
    for score, branch in ((0.45, "2d"), (0.45, "3d"), (0.95, "2d"), (0.95, "both")):
        m = ObjectMap("j")
        m.integrate(0, _one("chair", 0.5, score, branch))
        assert len(m.snapshot()) == 1                      # it is tracked while the job runs ...
        m.finish()
        assert len(m.snapshot()) == 0, (score, branch)     # ... and not kept: one sighting is not enough
    m = ObjectMap("j")                                     # repeated confident views are
    for seq in range(3):
        m.integrate(seq, _one("chair", 0.8, 0.9, "2d"))
    m.finish()
    (p,) = m.snapshot().probs
    assert len(m.snapshot()) == 1 and CLASS_LIST[int(np.argmax(p))] == "chair"
