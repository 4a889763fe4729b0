"""The one-process pipeline: one detector pass per frame, fused and mapped per mode, the same
functions the services use."""

from __future__ import annotations

import numpy as np
import pytest

from fusemap.mapping import ObjectMap
from fusemap.perception.fusion import VIEW_STEP, FusionSettings, fuse_frame
from fusemap.pipeline import Pipeline
from fusemap.sim.world import World


class Counting:
    """A real model that counts its calls."""

    def __init__(self, model):
        self.model, self.calls = model, 0

    def predict(self, *a, **kw):
        self.calls += 1
        return self.model.predict(*a, **kw)

    def detect(self, *a, **kw):                 # the 3D branch's proposals with its segmentation
        self.calls += 1
        return self.model.detect(*a, **kw)


@pytest.fixture(scope="module")
def frames():
    return list(World.build("office:5", 0, "day").frames(5, 320, 240))


def test_each_branch_runs_once_per_frame_and_each_mode_gets_its_map(frames):
    from fusemap.models.registry import load_2d, load_3d

    d2, d3 = Counting(load_2d()), Counting(load_3d())
    results = Pipeline(modes=("3d", "2d", "fused+propsel"), detector2d=d2, detector3d=d3).run(frames, job="t")
    assert d2.calls == len(frames) and d3.calls == len(frames)
    assert set(results) == {"3d", "2d", "fused+propsel"}
    for mode, res in results.items():
        assert res.frames == len(frames) and res.map.complete
        assert {"mapper", "fusion"} <= set(res.stage_seconds)
    # what the committed models make of these five frames (the same on every run: the models and
    # the scene are deterministic); the fused+propsel map is checked object by object below
    assert {mode: len(res.map.objects) for mode, res in results.items()} == {"3d": 8, "2d": 9, "fused+propsel": 15}
    assert "detector2d" not in results["3d"].stage_seconds and "detector3d" not in results["2d"].stage_seconds

    # the same map by hand, with fusion and the mapper as the services call them
    d2.calls = d3.calls = 0
    by_hand = ObjectMap("t")
    settings = FusionSettings(mode="fused+propsel")
    for f in frames:
        fused, _ = fuse_frame(f.depth, f.K, f.T_map_cam, settings, d2.predict(f.rgb, f.depth),
                              d3.predict(f.depth, f.K, f.T_map_cam, rgb=f.rgb))
        by_hand.integrate(f.seq, fused, pose=f.T_map_cam, view=f.view(VIEW_STEP))
    by_hand.finish()
    a, b = results["fused+propsel"].map.snapshot(), by_hand.snapshot()
    assert a.ids.tolist() == b.ids.tolist() and np.allclose(a.centroids, b.centroids) and np.allclose(a.probs, b.probs)


def test_each_frame_is_segmented_once_and_fuses_as_if_fusion_segmented_it(frames, monkeypatch):
    """Algorithm 1 reuses the 3D branch's depth segmentation: one segment_depth per frame, and
    (at 320x240, where the branch works on the full frame) the same fused detections."""
    from fusemap.models import branch3d
    from fusemap.models.registry import load_2d, load_3d
    from fusemap.perception import depthseg, fusion

    calls = []

    def counting(*a, **kw):
        calls.append(1)
        return depthseg.segment_depth(*a, **kw)

    d2, d3 = load_2d(), load_3d()
    expected = []
    for f in frames:
        inst, props = d2.predict(f.rgb, f.depth), d3.predict(f.depth, f.K, f.T_map_cam)
        expected.append({m: fuse_frame(f.depth, f.K, f.T_map_cam, FusionSettings(mode=m), inst, props)[0]
                         for m in ("fused", "fused+propsel", "2d")})
    fused = {}
    original = fusion.fuse_frame

    def keep(depth, K, T, settings, *a, **kw):
        out = original(depth, K, T, settings, *a, **kw)
        fused.setdefault(settings.mode, []).append(out[0])
        return out

    monkeypatch.setattr(branch3d, "segment_depth", counting)
    monkeypatch.setattr(fusion, "segment_depth", counting)
    monkeypatch.setattr("fusemap.pipeline.fuse_frame", keep)
    Pipeline(modes=("fused", "fused+propsel", "2d"), detector2d=d2, detector3d=load_3d()).run(frames, job="t")
    assert len(calls) == len(frames)
    for m in ("fused", "fused+propsel", "2d"):
        for a, b in zip(fused[m], (e[m] for e in expected)):
            assert len(a) == len(b) and np.array_equal(a.centroids, b.centroids) and np.array_equal(a.extents, b.extents)
            assert np.array_equal(a.probs, b.probs) and np.array_equal(a.support, b.support)
