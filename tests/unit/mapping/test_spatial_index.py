"""The mapper's spatial index: a prefilter that never changes the map.

The same frames go through a map that compares every detection with every object (and counts
misses, merges and drops over every object: ``use_index = False``, the mapper before the index)
and one that looks only at what the index returns; the two maps must be identical after every
frame and at the end: ids, voxels, boxes, label sums, hits, misses, sightings, what each frame
reported changed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusemap.mapping import ObjectMap
from fusemap.mapping.spatial import BoxIndex, frustum_bounds
from fusemap.mapping.visibility import visible_points
from fusemap.ops.geometry import intrinsics_for_fov
from fusemap.types import Camera, DepthView
from tests.bench_scripts import load_script

BENCH = Path(__file__).resolve().parents[3] / "bench"


@pytest.fixture(scope="module")
def bench():
    return load_script(BENCH / "bench_mapper.py", "bench_mapper_for_tests")


def reference_and_indexed():
    ref, fast = ObjectMap("j"), ObjectMap("j")
    ref.use_index = False
    return ref, fast


def assert_same(ref: ObjectMap, fast: ObjectMap) -> None:
    a, b = ref.to_dict(), fast.to_dict()
    assert [o["id"] for o in a["objects"]] == [o["id"] for o in b["objects"]]
    assert a == b
    sa, sb = ref.snapshot(), fast.snapshot()
    assert np.array_equal(sa.ids, sb.ids)
    assert np.array_equal(sa.centroids, sb.centroids) and np.array_equal(sa.extents, sb.extents)
    assert np.array_equal(sa.probs, sb.probs)
    assert ref.existence() == fast.existence()
    assert ref.changes() == fast.changes()


def run_both(frames, finish: bool = True) -> tuple[ObjectMap, int]:
    """The reference and the indexed map after ``frames``; the ids the frames removed."""
    ref, fast = reference_and_indexed()
    removed = 0
    for seq, (det, T, view) in enumerate(frames):
        change = ref.integrate(seq, det, pose=T, view=view)
        assert change == fast.integrate(seq, det, pose=T, view=view)
        assert_same(ref, fast)
        removed += len(change.removed)
    if finish:
        assert ref.finish() == fast.finish()
        assert_same(ref, fast)
    return ref, removed


def test_room_stream_maps_are_identical(bench):
    """The bench's room: partial views, spurious detections, pieces that merge, misses that drop."""
    room = bench.Room(30, np.random.default_rng(3))
    ref, removed = run_both([room.frame(seq) for seq in range(50)])
    assert len(ref.objects) >= 20 and removed >= 10
    assert any(o.misses for o in ref.objects.values())


def test_corridor_stream_maps_are_identical(bench):
    """The building case: objects leave the view behind the camera and the map grows past it."""
    corridor = bench.Corridor(120, np.random.default_rng(4))
    corridor.step = 1.0                                  # walk 60 m of it in 60 frames
    ref, _ = run_both([corridor.frame(seq) for seq in range(60)])
    assert len(ref.objects) >= 25


def test_maps_without_views_and_reloaded_are_identical(bench):
    """Frames without a view (no misses), and a map reloaded mid-stream (its index rebuilt)."""
    frames = [(det, None, None) for det in bench.distinct_frames(200, 25, np.random.default_rng(5))]
    ref, _ = run_both(frames[:4], finish=False)
    fast = ObjectMap.from_dict(ref.to_dict())
    ref = ObjectMap.from_dict(ref.to_dict())
    ref.use_index = False
    for seq, (det, _, _) in enumerate(frames[4:], start=4):
        assert ref.integrate(seq, det) == fast.integrate(seq, det)
    assert_same(ref, fast)
    assert len(fast.objects) == 200
    assert ref.finish() == fast.finish()
    assert_same(ref, fast)


def test_box_index_returns_every_box_that_meets_a_query():
    rng = np.random.default_rng(0)
    index, boxes = BoxIndex(cell=1.0), {}
    for i in range(300):
        lo = rng.uniform(-20, 20, 3)
        boxes[i] = (lo, lo + rng.uniform(0.01, 4.0, 3))
        index.put(i, *boxes[i])
    for i in range(0, 300, 3):                           # moved
        lo = rng.uniform(-20, 20, 3)
        boxes[i] = (lo, lo + rng.uniform(0.01, 4.0, 3))
        index.put(i, *boxes[i])
    for i in range(1, 300, 7):                           # removed
        index.discard(i)
        del boxes[i]
    assert len(index) == len(boxes)
    for _ in range(200):
        lo = rng.uniform(-25, 25, 3)
        hi = lo + rng.uniform(0.0, 30.0, 3)
        expected = sorted(i for i, (a, b) in boxes.items() if np.all(a <= hi) and np.all(b >= lo))
        assert index.query(lo, hi) == expected
    assert index.query(np.full(3, -np.inf), np.full(3, np.inf)) == sorted(boxes)
    assert index.query(np.array([1.0, 1, 1]), np.array([0.0, 0, 0])) == []


def test_a_box_too_wide_for_the_grid_is_found_without_filling_it():
    """A bad detection's box a kilometre wide is in no cell (it would be a million of them), yet
    every query that meets it returns it, and it moves and goes like any other."""
    index = BoxIndex(cell=1.0)
    index.put(1, np.array([0.1, 0.1, 0]), np.array([0.9, 0.9, 1]))
    index.put(2, np.array([-500.0, -500, 0]), np.array([500.0, 500, 2]))
    assert len(index._cells) == 1
    assert index.query(np.array([300.0, 300, 1]), np.array([301.0, 301, 1])) == [2]
    assert index.query(np.array([0.5, 0.5, 0.5]), np.array([0.6, 0.6, 0.6])) == [1, 2]
    assert index.query(np.array([0.5, 0.5, 5.0]), np.array([0.6, 0.6, 6.0])) == []      # above it
    index.put(2, np.array([10.1, 10.1, 0]), np.array([10.9, 10.9, 1]))               # now a small one
    assert index.query(np.array([300.0, 300, 1]), np.array([301.0, 301, 1])) == [] and len(index._cells) == 2
    index.discard(2)
    assert index.query(np.full(3, -np.inf), np.full(3, np.inf)) == [1]


def test_frustum_bounds_hold_every_point_a_view_can_see():
    rng = np.random.default_rng(1)
    K = intrinsics_for_fov(160, 120, 90.0)
    for _ in range(20):
        yaw, pitch = rng.uniform(-np.pi, np.pi), rng.uniform(-0.6, 0.6)
        f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        T = np.eye(4)
        T[:3, :3] = np.stack([r, np.cross(f, r), f], axis=1)
        T[:3, 3] = rng.uniform(-5, 5, 3)
        depth = rng.uniform(0.2, 6.0, (120, 160)).astype(np.float32)
        depth[rng.random(depth.shape) < 0.3] = 0.0
        view = DepthView(depth, Camera(K, T))
        P = T[:3, 3] + rng.uniform(-12, 12, (20000, 3))
        seen, _ = visible_points(P, view, 0.15)
        lo, hi = frustum_bounds(view, 0.15)
        assert seen.sum() >= 20
        assert np.all((P[seen] >= lo) & (P[seen] <= hi))
    assert frustum_bounds(DepthView(np.zeros((120, 160), np.float32), Camera(K, np.eye(4))), 0.15) is None
