"""Fusion for one frame: Algorithm 1 rectification, depthseg+2d, the size rule, proposal
selection and 3D NMS, fed with ground-truth-derived branch outputs on a rendered frame."""

from __future__ import annotations

import numpy as np
import pytest

from fusemap.types.classes import CLASS_IDS, CLASS_LIST, GEOMETRY_FROM_3D
from fusemap.perception.depthseg import segment_depth
from fusemap.perception.fusion import FusionSettings, fuse_branches, fuse_frame
from fusemap.ops.geometry import backproject, cuboid_from_points, cuboid_volume, intersection_volume, iou_matrix, transform_points
from fusemap.types import Cuboids, Instances2D
from fusemap.sim.world import World

C = len(CLASS_LIST)


@pytest.fixture(scope="module")
def scene():
    world = World.build("house:5", seed=0)
    poses, _ = world.trajectory()
    i = 20
    out = world.render(poses[i], 320, 240, i)
    return world, poses[i], out


def _onehot(cls, conf=0.9):
    p = np.full(C, (1 - conf) / (C - 1), np.float32)
    p[CLASS_IDS[cls]] = conf
    return p / p.sum()


def _oracle_instances(world, out, min_px=150):
    classes = world.instance_classes
    ids = [i for i in np.unique(out.instance) if i and (out.instance == i).sum() >= min_px]
    masks = np.stack([out.instance == i for i in ids])
    probs = np.stack([_onehot(classes[int(i)]) for i in ids])
    return ids, Instances2D(np.zeros((len(ids), 4), np.float32), masks, probs, np.full(len(ids), 0.9, np.float32))


def _gt(world, ids):
    boxes = {o["id"]: o for o in world.ground_truth()["objects"]}
    return np.array([boxes[int(i)]["centroid"] for i in ids]), np.array([boxes[int(i)]["extent"] for i in ids])


def _visible_box(T, K, out, mask):
    return cuboid_from_points(transform_points(T, backproject(np.where(mask, out.true_depth, 0), K)))


def test_algorithm1_keeps_the_objects_own_points_where_a_box_crop_takes_the_background():
    world = World.build("office:5")
    poses, _ = world.trajectory()
    K = world.intrinsics(320, 240)
    ours, naive = [], []
    for i in (10, 30, 60, 90):
        out = world.render(poses[i], 320, 240, i)
        ids, inst = _oracle_instances(world, out)
        rect, timings = fuse_frame(out.depth, K, poses[i], FusionSettings(mode="2d", nms_iou=1.0), instances=inst)
        assert {"depthseg", "rectify", "fuse"} <= set(timings)
        assert len(rect) >= 0.6 * len(ids)
        vis = [_visible_box(poses[i], K, out, m) for m in inst.masks]
        vc, ve = np.array([v[0] for v in vis]), np.array([v[1] for v in vis])
        # share of each rectified box inside the visible part of its own object
        share = intersection_volume(rect.centroids, rect.extents, vc, ve) / cuboid_volume(rect.extents)[:, None]
        ours += list(share.max(axis=1))
        for m, c, e in zip(inst.masks, vc, ve):          # the 2D box's pixels, unsegmented
            ys, xs = np.nonzero(m)
            crop = np.zeros_like(m)
            crop[ys.min():ys.max() + 1, xs.min():xs.max() + 1] = True
            nc, ne = cuboid_from_points(transform_points(poses[i], backproject(np.where(crop, out.depth, 0), K)))
            naive.append(intersection_volume(nc, ne, c, e)[0, 0] / cuboid_volume(ne[None])[0])
    assert np.median(ours) > 0.7 and np.median(naive) < 0.2


def test_algorithm1_keeps_the_unsegmented_pieces_of_a_large_object():
    # company:5's long tables seen at grazing angles, cut up by chairs and what stands on them:
    # most of a table's top is pieces smaller than a depth segment; the table's mask keeps them
    from fusemap.perception.depthseg import mask_object_pixels
    from fusemap.perception.rectify import fit_box, rectify_instances
    world = World.build("company:5")
    poses, _ = world.trajectory()
    K = world.intrinsics(320, 240)
    boxes = {o["id"]: o for o in world.ground_truth()["objects"]}
    ours, segments_only, on_table = [], [], []
    for i in range(0, len(poses), 10):
        out = world.render(poses[i], 320, 240, i)
        seg = segment_depth(out.depth, K, poses[i])
        ids, inst = _oracle_instances(world, out)
        for k, j in enumerate(ids):
            own = mask_object_pixels(seg, inst.masks[k])
            if world.instance_classes[int(j)] != "table" or own.sum() < 20:
                continue
            vc, ve = _visible_box(poses[i], K, out, inst.masks[k])
            got = rectify_instances(seg, Instances2D(inst.boxes[k:k + 1], inst.masks[k:k + 1], inst.probs[k:k + 1],
                                                     inst.scores[k:k + 1]), 20, 2.0)
            c, e = fit_box(transform_points(poses[i], seg.points_cam[own].astype(np.float64)), 2.0)
            covered = lambda bc, be: intersection_volume(bc, be, vc[None], ve[None])[0, 0] / cuboid_volume(ve[None])[0]
            ours.append(covered(got.centroids, got.extents))
            segments_only.append(covered(c[None], e[None]))
            g = boxes[int(j)]
            on_table.append(intersection_volume(got.centroids, got.extents, np.array([g["centroid"]]),
                                                np.array([g["extent"]]))[0, 0] / cuboid_volume(got.extents)[0])
    assert len(ours) >= 10
    # share of the table's visible part inside its box: the segments alone give a strip
    assert np.median(ours) > 0.4 and np.median(segments_only) < 0.25
    assert np.median(on_table) > 0.8                       # and the box stays on the table


def _small_objects_mapped(rectify, unsegmented) -> tuple[int, list[float]]:
    """Over office:5's frames, the small objects whose ground-truth mask ``unsegmented(seg,
    mask)`` calls too small for depth segmentation, one at a time through ``rectify``: how
    many, and the share of each box made that lies inside the object's ground-truth box."""
    from fusemap.types.classes import SMALL_CLASSES
    world = World.build("office:5")
    poses, _ = world.trajectory()
    K = world.intrinsics(320, 240)
    boxes = {o["id"]: o for o in world.ground_truth()["objects"]}
    tried, inside = 0, []
    for i in range(0, len(poses), 10):
        out = world.render(poses[i], 320, 240, i)
        seg = segment_depth(out.depth, K, poses[i])
        ids, inst = _oracle_instances(world, out, min_px=20)
        for k, j in enumerate(ids):
            if world.instance_classes[int(j)] not in SMALL_CLASSES or not unsegmented(seg, inst.masks[k]):
                continue
            tried += 1
            one = Instances2D(inst.boxes[k:k + 1], inst.masks[k:k + 1], inst.probs[k:k + 1], inst.scores[k:k + 1])
            got = rectify(seg, one, 20, 2.0)
            if len(got):
                g = boxes[int(j)]
                inside.append(float(intersection_volume(got.centroids, got.extents, np.array([g["centroid"]]),
                                                        np.array([g["extent"]]))[0, 0] / cuboid_volume(got.extents)[0]))
    return tried, inside


def test_algorithm1_rectifies_objects_too_small_to_be_a_depth_segment():
    # cups, phones, books of 20-40 pixels: depth segmentation drops segments that small, the
    # mask's own pixels near its median depth still give the object's box
    from fusemap.perception.depthseg import mask_object_pixels
    from fusemap.perception.rectify import rectify_instances
    tried, inside = _small_objects_mapped(rectify_instances, lambda seg, m: mask_object_pixels(seg, m).sum() < 20)
    assert tried >= 15
    assert len(inside) >= 0.5 * tried                      # without the fallback: none
    assert np.median(inside) > 0.5                         # and the boxes are on the objects


def test_depthseg_plus_2d_maps_objects_too_small_to_be_a_depth_segment():
    # the baseline labels segments with masks; a cup's mask labels none (too small to be a
    # segment) and takes its pixels near its median depth, as Algorithm 1 does
    from fusemap.perception.rectify import depthseg_labelled

    def labels_no_segment(seg, mask):
        under = seg.labels[mask]
        return not any((under == lab).sum() >= 0.5 * (seg.labels == lab).sum() for lab in np.unique(under[under > 0]))

    tried, inside = _small_objects_mapped(depthseg_labelled, labels_no_segment)
    assert tried >= 15
    assert len(inside) >= 0.5 * tried                      # without the fallback: none
    assert np.median(inside) > 0.5


def test_depthseg_plus_2d_labels_segments_with_the_masks_over_them(scene):
    world, T, out = scene
    ids, inst = _oracle_instances(world, out)
    fused, _ = fuse_frame(out.depth, world.intrinsics(320, 240), T, FusionSettings(mode="depthseg+2d", nms_iou=1.0),
                          instances=inst)
    assert 3 <= len(fused) <= len(inst)              # at most one object per mask, however many segments it covers
    gc, ge = _gt(world, ids)
    iou = iou_matrix(fused.centroids, fused.extents, gc, ge)
    j = iou.argmax(axis=1)
    agree = [CLASS_LIST[fused.labels[k]] == world.instance_classes[int(ids[j[k]])] for k in range(len(fused)) if iou[k, j[k]] > 0.2]
    assert len(agree) >= 2 and np.mean(agree) > 0.8


def _cuboids(centroids, classes, scores, where, extent=1.0):
    return Cuboids(np.array(centroids, float), np.full((len(classes), 3), extent), np.stack([_onehot(c) for c in classes]),
                   np.array(scores, np.float32), [where] * len(classes), np.arange(len(classes)) + 10)


def _at(cuboids, x):
    """The index of the cuboid centred at x (metres along the map's x axis)."""
    return int(np.flatnonzero(np.isclose(cuboids.centroids[:, 0], x))[0])


def test_fusion_matches_by_geometry_and_takes_geometry_by_size():
    props = _cuboids([[0, 0, 0.5], [3, 0, 0.5], [6, 0, 0.5], [9, 0, 0.5]], ["chair", "chair", "couch", "book"],
                     [0.8, 0.8, 0.8, 0.7], "3d")
    rect = _cuboids([[0.05, 0, 0.5], [3.6, 0, 0.5], [6, 0, 0.5], [9.1, 0, 0.5], [12, 0, 0.5], [15, 0, 0.5]],
                    ["chair", "chair", "toilet", "book", "bottle", "table"], [0.6, 0.9, 0.9, 0.9, 0.5, 0.5], "2d")
    drop = fuse_branches(props, rect, FusionSettings(unconfirmed="drop"), select=True)
    # chair 0, the couch / toilet and the book are one object each (IoU > 0.5, classes play no part);
    # chair 3 (IoU 0.25 with the 2D chair at 3.6) is unconfirmed and dropped; every 2D proposal
    # without a partner stays, the large table too
    assert sorted(drop.provenance.tolist()) == ["2d", "2d", "2d", "both", "both", "both"]
    assert np.allclose(sorted(drop.centroids[:, 0]), [0, 3.6, 6, 9.1, 12, 15])
    chair, book, pair = _at(drop, 0), _at(drop, 9.1), _at(drop, 6)
    assert drop.probs[chair, CLASS_IDS["chair"]] > 0.99              # both said chair: the product is sure
    assert drop.label_names[pair] in ("couch", "toilet") and drop.provenance[pair] == "both"
    assert drop.provenance[book] == "both"                           # a book: thin, 2D geometry
    soft = fuse_branches(props, rect, FusionSettings(unconfirmed="downweight"), select=True)
    assert sorted(soft.provenance) == ["2d", "2d", "2d", "3d", "both", "both", "both"]
    assert soft.scores[_at(soft, 3)] == pytest.approx(0.4)
    fused = fuse_branches(props, rect, FusionSettings(), select=False)
    assert len(fused) == 7 and fused.scores[_at(fused, 3)] == pytest.approx(0.8)


def test_a_2d_only_object_of_a_large_class_survives_and_an_unconfirmed_3d_one_does_not():
    table = _cuboids([[15, 0, 0.5]], ["table"], [0.5], "2d")
    couch = _cuboids([[3, 0, 0.5]], ["couch"], [0.9], "3d")
    for mode in ("fused", "fused+propsel"):
        out = fuse_branches(couch, table, FusionSettings(mode=mode, unconfirmed="drop"), select=mode == "fused+propsel")
        assert "table" in out.label_names
        assert ("couch" in out.label_names) == (mode == "fused")


def test_fused_modes_take_the_3d_geometry_but_a_thin_small_class_s_from_2d(scene):
    """A matched pair's box is the 3D proposal's, but Algorithm 1's for a thin small class (the
    clock on the wall here), which depth segmentation cannot cut from what it hangs on."""
    world, T, out = scene
    ids, inst = _oracle_instances(world, out)
    gc, ge = _gt(world, ids)
    classes = [world.instance_classes[int(i)] for i in ids]
    takes3 = np.array([c in GEOMETRY_FROM_3D for c in classes])
    assert takes3.any() and (~takes3).any() and "clock" in classes
    # the 3D branch proposes every object, exactly at its ground-truth cuboid
    props = Cuboids(gc, ge, np.stack([_onehot(c) for c in classes]), np.full(len(ids), 0.8, np.float32),
                    support=np.full(len(ids), 100))
    K = world.intrinsics(320, 240)
    full, _ = fuse_frame(out.depth, K, T, FusionSettings(mode="fused+propsel", unconfirmed="drop", nms_iou=1.0),
                         instances=inst, proposals=props)
    both = [k for k, p in enumerate(full.provenance) if p == "both"]
    assert both and all(p in ("both", "2d") for p in full.provenance)
    assert {full.label_names[k] for k in both} >= {"clock"}
    giou = iou_matrix(full.centroids, full.extents, gc, ge)
    for k in both:                         # the 3D box itself; for a thin class Algorithm 1's box
        assert (giou[k].max() > 0.999) == (CLASS_LIST[full.labels[k]] in GEOMETRY_FROM_3D)
    only3d, _ = fuse_frame(out.depth, K, T, FusionSettings(mode="3d"), instances=inst, proposals=props)
    assert len(only3d) == len(ids)


def test_a_missing_branch_contributes_nothing_and_settings_are_checked(scene):
    world, T, out = scene
    K = world.intrinsics(320, 240)
    fused, _ = fuse_frame(out.depth, K, T, FusionSettings(), instances=None, proposals=None)
    assert len(fused) == 0
    with pytest.raises(ValueError, match="unknown fusion option 'iou'"):
        FusionSettings.from_options({"iou": 0.3})
    with pytest.raises(ValueError, match="mode must be one of"):
        FusionSettings.from_options({"mode": "magic"})
    assert FusionSettings.from_options({"mode": "3d", "nms_iou": 1}).nms_iou == 1.0


def test_a_given_segmentation_is_used_and_one_on_a_work_grid_takes_the_masks_on_that_grid(scene, monkeypatch):
    from fusemap.perception import fusion
    from fusemap.perception.depthseg import work_grid
    from fusemap.perception.rectify import rectify_instances

    world, T, out = scene
    _, inst = _oracle_instances(world, out)
    settings = FusionSettings(mode="2d")
    K = world.intrinsics(320, 240)
    own, _ = fuse_frame(out.depth, K, T, settings, inst)
    full = segment_depth(out.depth, K, T)
    monkeypatch.setattr(fusion, "segment_depth", lambda *a, **kw: pytest.fail("segmented again"))
    given, timings = fuse_frame(out.depth, K, T, settings, inst, segmentation=full)
    assert "depthseg" not in timings and np.array_equal(given.centroids, own.centroids)
    assert np.array_equal(given.extents, own.extents) and np.array_equal(given.support, own.support)

    d2, K2 = work_grid(out.depth, K, 2)
    grid = segment_depth(d2, K2, T)
    grid.stride = 2
    on_grid, _ = fuse_frame(out.depth, K, T, settings, inst, segmentation=grid)
    by_hand = rectify_instances(grid, Instances2D(inst.boxes / 2, inst.masks[:, ::2, ::2], inst.probs, inst.scores),
                                5, settings.trim_percentile)           # min_points 20 full-resolution pixels
    assert len(on_grid) == len(by_hand) > 3 and np.array_equal(np.sort(on_grid.support), np.sort(by_hand.support * 4))
    iou = iou_matrix(on_grid.centroids, on_grid.extents, own.centroids, own.extents).max(axis=1)
    assert np.median(iou) > 0.5                                      # the same objects, from a coarser grid
    small = Instances2D(inst.boxes, inst.masks[:, :100], inst.probs, inst.scores)
    with pytest.raises(ValueError, match="grid"):
        fuse_frame(out.depth[:100], K, T, settings, small, segmentation=grid)


@pytest.mark.parametrize("options, words", [
    ({"trim_percentile": 150.0}, "'trim_percentile' must be a number in [0, 50)"),
    ({"min_points": -1}, "'min_points' must be a number in [1, 1e+06]"),
    ({"downweight": float("nan")}, "'downweight' must be a number in [0, 1]"),
    ({"nms_iou": 1e308}, "'nms_iou' must be a number in (0, 1]"),
    ({"propsel_iou": 0.0}, "'propsel_iou' must be a number in (0, 1]"),
    ({"min_score": -0.5}, "'min_score' must be a number in [0, 1]"),
])
def test_fusion_settings_refuse_what_the_api_refuses(options, words):
    """A start control from the bus gets the API's ranges too (the fusion service builds the
    job's settings with from_options): a value out of range is refused, naming it."""
    with pytest.raises(ValueError) as e:
        FusionSettings.from_options(options)
    assert words in str(e.value)
    assert FusionSettings.from_options({"trim_percentile": 0.0, "min_points": 1, "nms_iou": 1.0}).nms_iou == 1.0
